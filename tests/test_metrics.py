"""The metrics of SPEC §9 on hand-made vehicle-steps: exact values, NaN handling, breaches,
the run summary, and additivity over a run split in two (hypothesis).

Rows are plain records with the fields `metrics` reads (the content of steps.csv); the
end-to-end check against real runs is `tests/test_run.py`."""

import math
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from cavmerge.control.mpc import SAFETY
from cavmerge.run import metrics

DT = 0.2
NAN = math.nan


def row(vid="a", t=0.0, v=10.0, a=0.0, infeasible=False, violated="", **kw):
    base = dict(
        vehicle_id=vid, time_s=t, v_mps=v, a_mps2=a, infeasible=infeasible, violated=violated,
        fuel_sumo_mg=0.0, b_rear=NAN, b_merge=NAN, b_left=2.0, b_right=2.0, collisions=0,
        d_mp_m=50.0, solve_ms=1.0,
    )  # fmt: skip
    base.update(kw)
    return SimpleNamespace(**base)


def vehicle(vid="a", road="main", is_cav=True, arrival=1.0, depart=1.5, mp=8.0, exit_=12.0):
    return SimpleNamespace(
        vid=vid, road=road, is_cav=is_cav, arrival_s=arrival, depart_s=depart, mp_s=mp, exit_s=exit_,
        admission_wait_s=0.0, fez_time_s=NAN, entry=None,
    )  # fmt: skip


def one(rows, veh=None):
    (m,) = metrics.vehicle_metrics([veh or vehicle()], rows, DT)
    return m


# ------------------------------------------------------------------- fuel
def test_fuel_rate_values():
    # Kamal polynomial, (ref) coefficients written out: cruise always, accel term for a > 0
    cruise = 0.1569 + 0.02450 * 10 - 7.415e-4 * 100 + 5.975e-5 * 1000
    accel = (0.07224 + 0.09681 * 10 + 0.001075 * 100) * 1.5
    assert metrics.fuel_rate_ml_s(10.0, 1.5) == pytest.approx(cruise + accel, rel=1e-12)
    assert metrics.fuel_rate_ml_s(10.0, -2.0) == pytest.approx(cruise, rel=1e-12)
    assert metrics.fuel_rate_ml_s(10.0, 0.0) == pytest.approx(cruise, rel=1e-12)
    assert metrics.fuel_rate_ml_s(0.0, 0.0) == pytest.approx(0.1569, rel=1e-12)
    assert metrics.fuel_rate_ml_s(0.0, 2.0) == pytest.approx(0.1569 + 0.07224 * 2.0, rel=1e-12)
    assert metrics.fuel_rate_ml_s(0.0, 0.5) == pytest.approx(0.1569 + 0.07224 * 0.5, rel=1e-12)


# ---------------------------------------------------------- one vehicle
def test_vehicle_values():
    rows = [
        row(t=0.0, v=10.0, a=1.0, fuel_sumo_mg=5.0, b_rear=30.0, b_left=1.0, b_right=3.0),
        row(t=0.2, v=10.2, a=-2.0, fuel_sumo_mg=7.0, b_rear=20.0, b_left=2.0, b_right=0.5, collisions=1),
        row(t=0.4, v=9.8, a=0.0, fuel_sumo_mg=1.0, b_rear=NAN, b_left=4.0, b_right=4.0),
    ]
    m = one(rows)
    assert m["vehicle_id"] == "a" and m["road"] == "main" and m["is_cav"] == 1
    assert (m["arrival_time_s"], m["depart_time_s"], m["mp_time_s"], m["exit_time_s"]) == (
        1.0,
        1.5,
        8.0,
        12.0,
    )
    assert m["travel_time_s"] == 11.0 and m["time_to_merge_s"] == 7.0
    assert m["half_u2"] == pytest.approx(0.5 * (1 + 4 + 0) * DT)
    want_fuel = sum(metrics.fuel_rate_ml_s(r.v_mps, r.a_mps2) for r in rows) * DT
    assert m["fuel_ml"] == pytest.approx(want_fuel)
    assert m["fuel_sumo_mg"] == 13.0 and m["collisions"] == 1 and m["steps"] == 3
    assert m["min_b_rear"] == 20.0 and m["min_boundary_margin_m"] == 0.5
    assert math.isnan(m["b_merge_at_mp"]) and m["breaches"] == 0 and m["infeasible_steps"] == 0
    assert set(m) == set(metrics.VEHICLE_COLUMNS)


def test_unfinished_vehicle_has_nan_times_and_no_rows_give_nan_minima():
    m = one([], vehicle(mp=None, exit_=None))
    assert math.isnan(m["travel_time_s"]) and math.isnan(m["time_to_merge_s"])
    assert math.isnan(m["mp_time_s"]) and math.isnan(m["exit_time_s"])
    assert math.isnan(m["min_b_rear"]) and math.isnan(m["min_boundary_margin_m"])
    assert m["steps"] == 0 and m["half_u2"] == 0 and m["breaches"] == 0
    # no first state: inside every safe set (0, as for a NaN barrier), not undefined
    assert [m[f"unsafe_at_entry_{b}"] for b in ("rear", "merge", "left", "right")] == [0, 0, 0, 0]


def test_rows_are_taken_in_time_order_and_by_vehicle():
    rows = [
        row(t=0.4, infeasible=False),
        row(t=0.0, infeasible=True, violated="merge"),
        row("b", t=0.0, infeasible=True, violated="rear"),
        row(t=0.2, infeasible=True, violated="rear|merge"),
    ]
    a, b = metrics.vehicle_metrics([vehicle("a"), vehicle("b")], rows, DT)
    assert a["infeasible_steps"] == 2 and a["infeasible_at_entry"] == 2
    assert a["infeasible_merge"] == 2 and a["infeasible_rear"] == 1 and a["infeasible_solver"] == 0
    assert b["infeasible_steps"] == 1 and b["infeasible_rear"] == 1 and b["steps"] == 1


def test_infeasible_counts_and_the_run_at_entry():
    rows = [
        row(t=0.0, infeasible=True, violated=""),  # no solution at all
        row(t=0.2, infeasible=True, violated="rear"),
        row(t=0.4, infeasible=False),
        row(t=0.6, infeasible=True, violated="left|v_max"),
    ]
    m = one(rows)
    assert m["infeasible_steps"] == 3 and m["infeasible_at_entry"] == 2
    assert m["infeasible_solver"] == 1 and m["infeasible_rear"] == 1
    assert m["infeasible_left"] == 1 and m["infeasible_v_max"] == 1 and m["infeasible_merge"] == 0
    assert metrics.infeasible_at_entry([row(infeasible=False), row(infeasible=True)]) == 0
    run = [row(infeasible=True)] * 3 + [row(infeasible=False), row(infeasible=True)]
    assert metrics.infeasible_at_entry(run) == 3  # the leading run only, one per row
    assert metrics.infeasible_at_entry([]) == 0


def test_value_at_mp_between_two_samples():  # the env's breach check uses it on its own samples
    assert metrics.value_at_mp(3.0, 4.0, -1.0, -4.0) == -2.0  # w = 3/4
    assert metrics.value_at_mp(1.0, 2.0, 0.0, 4.0) == 4.0  # the second sample on MP
    assert math.isnan(metrics.value_at_mp(0.0, 2.0, -1.0, 4.0))  # already on MP: crossed before
    assert math.isnan(metrics.value_at_mp(2.0, 2.0, 1.0, 4.0))  # not yet at MP
    assert math.isnan(metrics.value_at_mp(1.0, NAN, -1.0, 4.0))
    assert math.isnan(metrics.value_at_mp(1.0, 2.0, -1.0, NAN))


def test_merge_value_interpolated_to_mp():
    rows = [
        row(t=0.0, d_mp_m=5.0, b_merge=1.0),
        row(t=0.2, d_mp_m=2.0, b_merge=3.0),
        row(t=0.4, d_mp_m=-1.0, b_merge=6.0),
    ]
    # between d = 2 and d = -1: w = 2/3, b = 3 + 2/3 (6 - 3) = 5
    assert metrics.merge_value_at_crossing(rows) == pytest.approx(5.0)
    exact = [row(d_mp_m=1.0, b_merge=2.0), row(d_mp_m=0.0, b_merge=4.0)]
    assert metrics.merge_value_at_crossing(exact) == pytest.approx(4.0)
    assert math.isnan(
        metrics.merge_value_at_crossing([row(d_mp_m=1.0, b_merge=NAN), row(d_mp_m=-1.0, b_merge=2.0)])
    )
    assert math.isnan(
        metrics.merge_value_at_crossing([row(d_mp_m=1.0, b_merge=2.0), row(d_mp_m=-1.0, b_merge=NAN)])
    )
    assert math.isnan(metrics.merge_value_at_crossing([row(d_mp_m=3.0), row(d_mp_m=1.0)]))  # never crosses
    assert math.isnan(
        metrics.merge_value_at_crossing([row(d_mp_m=0.0, b_merge=1.0), row(d_mp_m=-1.0, b_merge=1.0)])
    )
    m = one([row(t=0.0, d_mp_m=2.0, b_merge=3.0), row(t=0.2, d_mp_m=-1.0, b_merge=6.0)])
    assert m["b_merge_at_mp"] == pytest.approx(5.0)
    # the tally, too, takes a sample exactly on MP as the end of the crossing
    exact_rows = [row(t=0.0, d_mp_m=1.0, b_merge=2.0), row(t=0.2, d_mp_m=0.0, b_merge=4.0)]
    assert one(exact_rows)["b_merge_at_mp"] == 4.0


def test_merge_value_of_the_tally_at_the_edges():
    # inside the merge safe set before MP but never at MP (an unfinished vehicle): NaN, no breach
    m = one([row(t=0.0, d_mp_m=3.0, b_merge=1.0), row(t=0.2, d_mp_m=1.0, b_merge=0.5)])
    assert math.isnan(m["b_merge_at_mp"]) and m["breaches"] == 0
    # "inside before MP" needs d > 0: a sample on MP (d = 0) inside does not count ...
    on_mp = [row(t=0.0, d_mp_m=1.0, b_merge=-1.0), row(t=0.2, d_mp_m=0.0, b_merge=2.0)]
    assert math.isnan(one(on_mp)["b_merge_at_mp"])
    assert math.isnan(metrics.merge_at_mp_since_inside(on_mp))
    # ... and a value at the tolerance (b = -1e-6) is inside: judged at MP, not a breach
    edge = [row(t=0.0, d_mp_m=1.0, b_merge=-1e-6), row(t=0.2, d_mp_m=-1.0, b_merge=-1e-6)]
    m = one(edge)
    assert m["b_merge_at_mp"] == -1e-6 and m["breaches"] == 0
    assert metrics.merge_at_mp_since_inside(edge) == -1e-6


@pytest.mark.parametrize(
    ("kw", "breaches"),
    [
        (dict(b_rear=-1e-6), 0),
        (dict(b_rear=-2e-6), 1),
        (dict(b_left=-2e-6), 1),
        (dict(b_right=-2e-6, b_rear=-1.0), 2),
    ],
)
def test_breaches_count_constraints_below_the_tolerance(kw, breaches):
    assert metrics.BREACH_TOL == 1e-6
    # inside every safe set first; a breach counts only after that (SPEC §9)
    assert one([row(b_rear=5.0), row(t=0.2, **kw), row(t=0.4)])["breaches"] == breaches
    # the same values at the first state are an entry effect, not a breach
    assert one([row(**kw), row(t=0.2, b_rear=5.0)])["breaches"] == 0


def test_the_minima_start_at_the_first_value_at_or_above_the_tolerance():
    # -2e-6 is outside, -1e-6 (the tolerance) inside: the minimum counts from it on
    assert metrics.since_inside([-2e-6, -1e-6, 3.0]) == [-1e-6, 3.0]
    m = one([row(t=0.0, b_rear=-2e-6), row(t=0.2, b_rear=-1e-6), row(t=0.4, b_rear=3.0)])
    assert m["min_b_rear"] == -1e-6 and m["breaches"] == 0
    # as `min`, the first of equal values stays: +0.0 before -0.0 gives +0.0
    assert math.copysign(1.0, metrics._min(metrics.since_inside([0.0, -0.0]))) == 1.0
    m = one([row(t=0.0, b_rear=0.0), row(t=0.2, b_rear=-0.0)])
    assert m["min_b_rear"] == 0.0 and math.copysign(1.0, m["min_b_rear"]) == 1.0


def test_a_merge_breach_counts():
    m = one(
        [row(t=0.0, d_mp_m=3.0, b_merge=1.0), row(t=0.2, d_mp_m=1.0, b_merge=-1.0),
         row(t=0.4, d_mp_m=-1.0, b_merge=-1.0)]
    )  # fmt: skip
    assert m["b_merge_at_mp"] == pytest.approx(-1.0) and m["breaches"] == 1
    # never inside the merge safe set before MP: an entry effect, not judged at MP
    m = one([row(t=0.0, d_mp_m=1.0, b_merge=-1.0), row(t=0.2, d_mp_m=-1.0, b_merge=-1.0)])
    assert math.isnan(m["b_merge_at_mp"]) and m["breaches"] == 0


# ------------------------------------------------------------ run summary
def test_run_summary_values():
    vehs = [
        vehicle("a", exit_=12.0),
        vehicle("b", arrival=2.0, exit_=17.0, mp=None),
        vehicle("h", is_cav=False),
    ]
    rows = [
        row("a", t=0.0, a=1.0, solve_ms=1.0, b_rear=4.0, infeasible=True, violated="rear", collisions=0),
        row("a", t=0.2, a=0.0, solve_ms=3.0, d_mp_m=1.0, b_merge=2.0),
        row("a", t=0.4, a=0.0, solve_ms=NAN, d_mp_m=-1.0, b_merge=0.0),
        row("b", t=0.0, a=2.0, solve_ms=5.0, b_rear=-1.0, b_left=0.3, infeasible=True, violated=""),
        row("b", t=0.2, a=2.0, solve_ms=7.0, collisions=1),
        row("h", t=0.0, a=3.0, solve_ms=100.0, collisions=1, b_rear=-50.0),
    ]
    vm = metrics.vehicle_metrics(vehs, rows, DT)
    s = metrics.run_summary(vm, metrics.StepTally.of(rows, DT), "aggressive", 7, 12.5)
    assert list(s) == list(metrics.SUMMARY_COLUMNS)
    assert (s["controller"], s["seed"], s["n_vehicles"], s["wall_s"]) == ("aggressive", 7, 2, 12.5)
    # the sample std (ddof 1) of 11 s and 15 s
    assert s["travel_time_s_mean"] == pytest.approx(13.0) and s["travel_time_s_std"] == pytest.approx(8**0.5)
    assert s["time_to_merge_s_mean"] == pytest.approx(7.0)  # b never reached MP: left out
    hu = [0.5 * 1 * DT, 0.5 * 8 * DT]
    assert s["half_u2_mean"] == pytest.approx(np.mean(hu)) and s["half_u2_std"] == pytest.approx(
        np.std(hu, ddof=1)
    )
    fuel = [m["fuel_ml"] for m in vm[:2]]
    assert s["fuel_ml_mean"] == pytest.approx(np.mean(fuel)) and s["fuel_ml_std"] == pytest.approx(
        np.std(fuel, ddof=1)
    )
    assert s["fuel_sumo_mg_mean"] == 0.0 and s["fuel_sumo_mg_std"] == 0.0
    # the traffic columns: every vehicle, the human driver h (11 s, ½ 9 DT) included
    assert s["traffic_n_vehicles"] == 3 and s["traffic_travel_time_s_mean"] == pytest.approx(37 / 3)
    assert s["traffic_half_u2_mean"] == pytest.approx((0.5 + 4 + 4.5) * DT / 3)
    assert s["traffic_fuel_ml_mean"] == pytest.approx(np.mean([m["fuel_ml"] for m in vm]))
    assert s["traffic_fuel_ml_mean"] != pytest.approx(s["fuel_ml_mean"])  # h's fuel differs from a's and b's
    assert s["infeasible_total"] == 2 and s["infeasible_rear"] == 1 and s["infeasible_solver"] == 1
    # b starts outside its rear-end safe set and never gets inside: an entry effect, no breach
    assert s["infeasible_at_entry"] == 2 and s["breaches"] == 0 and s["unsafe_at_entry"] == 1
    # one event per colliding pair (b and h: each row counts its partners), human drivers' too
    assert s["collisions"] == 1
    assert s["min_b_rear"] == 4.0 and s["min_b_merge_at_mp"] == pytest.approx(1.0)
    assert s["min_boundary_margin_m"] == pytest.approx(0.3)
    assert s["solve_ms_median"] == pytest.approx(4.0)  # CAV rows only, NaN left out
    assert s["solve_ms_p95"] == pytest.approx(np.percentile([1.0, 3.0, 5.0, 7.0], 95))
    assert all(
        isinstance(s[k], int) for k in ("infeasible_total", "breaches", "collisions", "infeasible_at_entry")
    )
    # no entry contract checked (entry None: NaN) is no violation; the "not counted" columns
    # are `experiment.summarise`'s, 0 in a summary of given rows
    assert s["entry_contract_violations"] == 0
    assert (s["cavs_not_counted"], s["infeasible_not_counted"], s["breaches_not_counted"]) == (0, 0, 0)


def test_entry_contract_ok_and_its_violations():
    vehs = [vehicle(vid) for vid in "abcd"]
    for veh, ok in zip(vehs, (False, False, True), strict=False):
        veh.entry = SimpleNamespace(ok=ok)  # "d": no entry contract checked
    rows = [row(vid) for vid in "abcd"]
    vm = metrics.vehicle_metrics(vehs, rows, DT)
    assert [m["entry_contract_ok"] for m in vm[:3]] == [0, 0, 1] and math.isnan(vm[3]["entry_contract_ok"])
    s = metrics.run_summary(vm, metrics.StepTally.of(rows, DT), "x", 0, 1.0)
    assert s["entry_contract_violations"] == 2


def test_run_summary_without_cavs_is_nan():
    vm = metrics.vehicle_metrics([vehicle("h", is_cav=False)], [row("h")], DT)
    s = metrics.run_summary(vm, metrics.StepTally.of([row("h")], DT), "conservative", 0, 1.0)
    assert s["n_vehicles"] == 0 and s["infeasible_total"] == 0
    assert all(
        math.isnan(s[k]) for k in ("travel_time_s_mean", "fuel_ml_mean", "solve_ms_median", "min_b_rear")
    )


@pytest.mark.parametrize("n", [0, 1, 2, 7, 1000, 1001])
def test_solve_time_stats_are_pandas_median_and_p95(n):
    import pandas as pd

    rng = np.random.default_rng(n)
    tally = metrics.StepTally(DT)
    times = {f"v{k}": rng.lognormal(2.0, 0.5, rng.integers(0, 30)).tolist() for k in range(n)}
    for vid, ts in times.items():
        tally.by_vehicle[vid] = metrics.VehicleSteps(DT)
        tally.by_vehicle[vid].solve_ms.extend(ts)
    got = metrics.solve_ms_stats(tally, [*times, "unknown"])
    every = pd.Series([t for ts in times.values() for t in ts], dtype=float)
    want = (float(every.median()), float(every.quantile(0.95)))
    assert got == want or (every.empty and all(math.isnan(x) for x in got))


def test_solve_time_stats_of_no_vehicle_are_nan():
    got = metrics.solve_ms_stats(metrics.StepTally(DT), [])
    assert len(got) == 2 and all(math.isnan(x) for x in got)


def test_run_summary_memory_is_bounded_by_the_solve_times():
    """The summary's solve-time statistics hold the run's solve times once, as floats (8
    bytes each): a list of Python floats and pandas' copies of it took ~6x that, the largest
    part of a 5000-vehicle run's peak memory (docs/reliability.md, soak)."""
    import tracemalloc

    import pandas  # noqa: F401 -- imported before the measurement (run_summary imports it)

    n_veh, n_steps = 1000, 200
    vehs = [vehicle(f"v{k}") for k in range(n_veh)]
    tally = metrics.StepTally(DT)
    for v in vehs:
        tally.by_vehicle[v.vid] = metrics.VehicleSteps(DT)
        tally.by_vehicle[v.vid].solve_ms.extend(np.linspace(1.0, 9.0, n_steps).tolist())
    vm = tally.vehicle_metrics(vehs)
    data = 8 * n_veh * n_steps  # 1.6 MB
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        s = metrics.run_summary(vm, tally, "aggressive", 0, 1.0)
        peak = tracemalloc.get_traced_memory()[1] - before
    finally:
        tracemalloc.stop()
    assert s["solve_ms_median"] == 5.0
    assert peak < 2.5 * data, f"run_summary took {peak / 1e6:.1f} MB for {data / 1e6:.1f} MB of solve times"


# ------------------------------------------------------ additivity (hypothesis)
step = st.fixed_dictionaries(
    {
        "v": st.floats(0.0, 20.0),
        "a": st.floats(-5.0, 4.0),
        "fuel_sumo_mg": st.floats(0.0, 100.0),
        "b_rear": st.one_of(st.just(NAN), st.floats(-5.0, 50.0)),
        "b_left": st.floats(-1.0, 3.0),
        "b_right": st.floats(-1.0, 3.0),
        "collisions": st.integers(0, 1),
        "violated": st.sampled_from([None, "", "rear", "merge|left", "v_min"]),
    }
)

ADDITIVE = (
    "half_u2", "fuel_ml", "fuel_sumo_mg", "infeasible_steps", "collisions", "steps",
    *(f"infeasible_{c}" for c in (*SAFETY, "solver")),
)  # fmt: skip


@given(steps=st.lists(step, min_size=2, max_size=30), cut=st.integers(1, 29))
def test_metrics_add_up_over_a_run_split_in_two(steps, cut):
    cut = min(cut, len(steps) - 1)
    rows = [
        row(
            t=k * DT, v=s["v"], a=s["a"], fuel_sumo_mg=s["fuel_sumo_mg"], b_rear=s["b_rear"], b_left=s["b_left"],
            b_right=s["b_right"], collisions=s["collisions"], infeasible=s["violated"] is not None,
            violated=s["violated"] or "",
        )
        for k, s in enumerate(steps)
    ]  # fmt: skip
    whole, first, second = one(rows), one(rows[:cut]), one(rows[cut:])
    for k in ADDITIVE:
        assert whole[k] == pytest.approx(first[k] + second[k], rel=1e-12, abs=1e-12), k
    # the minima count from the first value inside the safe set on (SPEC §9), written out here
    for k, values in (
        ("min_b_rear", [r.b_rear for r in rows]),
        ("min_boundary_margin_m", [min(r.b_left, r.b_right) for r in rows]),
    ):
        vals = [v for v in values if not math.isnan(v)]
        inside = [i for i, v in enumerate(vals) if v >= -1e-6]
        if not inside:
            assert math.isnan(whole[k]), k
        else:
            assert whole[k] == min(vals[inside[0] :]), k
            if not math.isnan(first[k]):  # inside already in the first part: the second adds its all
                assert whole[k] == min([first[k], *(v for v in values[cut:] if not math.isnan(v))]), k
    assert whole["infeasible_at_entry"] == (
        first["infeasible_at_entry"] + second["infeasible_at_entry"]
        if first["infeasible_at_entry"] == cut
        else first["infeasible_at_entry"]
    )


def rows_of(**cols):
    n = len(next(iter(cols.values())))
    base = dict(
        b_rear=[math.nan] * n, b_merge=[math.nan] * n, b_left=[1.0] * n, b_right=[1.0] * n, solve_ms=[1.0] * n
    )
    base.update(cols)
    return [SimpleNamespace(**{k: v[i] for k, v in base.items()}) for i in range(n)]


def test_breaches_count_only_after_the_vehicle_was_inside():
    assert metrics.since_inside([-3.0, -1.0, 2.0, -0.5, 1.0]) == [2.0, -0.5, 1.0]
    assert metrics.since_inside([-3.0, -1.0]) == []
    assert metrics.since_inside([math.nan, 0.0, -1.0]) == [0.0, -1.0]
    # merge: never inside before MP -> no value at MP to judge; inside once -> judged
    outside = rows_of(b_merge=[-4.0, -3.0, -2.0], d_mp_m=[1.0, 0.5, -0.5])
    assert math.isnan(metrics.merge_at_mp_since_inside(outside))
    once = rows_of(b_merge=[1.0, -3.0, -2.0], d_mp_m=[1.0, 0.5, -0.5])
    assert metrics.merge_at_mp_since_inside(once) == pytest.approx(-3.0 + 0.5 * 1.0)
    # a whole vehicle: starts outside the rear-end safe set, returns, stays: 0 breaches
    veh = SimpleNamespace(
        vid="a", road="main", is_cav=True, arrival_s=0.0, depart_s=0.0, mp_s=None, exit_s=None,
        admission_wait_s=0.0, fez_time_s=math.nan, entry=None,
    )  # fmt: skip

    def one_vehicle(b_rear):
        rs = rows_of(b_rear=b_rear, d_mp_m=[5.0] * len(b_rear))
        for k, r in enumerate(rs):
            r.__dict__.update(
                vehicle_id="a", time_s=0.2 * k, a_mps2=0.0, v_mps=10.0, fuel_sumo_mg=0.0,
                infeasible=False, violated="", collisions=0,
            )  # fmt: skip
        return metrics.vehicle_metrics([veh], rs, 0.2)[0]

    m = one_vehicle([-5.0, -1.0, 0.5, 2.0])
    assert m["breaches"] == 0 and m["unsafe_at_entry_rear"] == 1 and m["min_b_rear"] == 0.5
    m = one_vehicle([1.0, 3.0, -0.2, 2.0])  # inside, then out: a breach
    assert m["breaches"] == 1 and m["unsafe_at_entry_rear"] == 0 and m["min_b_rear"] == -0.2


def test_unsafe_at_entry_reads_the_first_state():
    assert metrics.unsafe_at_entry(rows_of(b_merge=[-1.0, 2.0]), "merge") == 1
    assert metrics.unsafe_at_entry(rows_of(b_merge=[2.0, -1.0]), "merge") == 0
    assert metrics.unsafe_at_entry(rows_of(b_merge=[math.nan, -1.0]), "merge") == 0
    assert metrics.unsafe_at_entry([], "rear") == 0
    # outside means below -1e-6: the tolerance itself and 0 are inside
    assert metrics.unsafe_at_entry(rows_of(b_merge=[-1e-6]), "merge") == 0
    assert metrics.unsafe_at_entry(rows_of(b_merge=[0.0]), "merge") == 0
    assert metrics.unsafe_at_entry(rows_of(b_merge=[-2e-6]), "merge") == 1
    # the tally reads the same first state, per barrier
    m = one([row(b_rear=-1e-6, b_merge=0.0, b_left=-2e-6, b_right=5e-7), row(t=0.2)])
    assert [m[f"unsafe_at_entry_{b}"] for b in ("rear", "merge", "left", "right")] == [0, 0, 1, 0]


def test_min_ignores_nans_and_is_nan_when_nothing_is_left():
    assert metrics._min([3.0, math.nan, -2.0, 1.0]) == -2.0
    assert metrics._min([2.0]) == 2.0
    assert math.isnan(metrics._min([math.nan, math.nan]))
    assert math.isnan(metrics._min([]))


sample = st.fixed_dictionaries(
    {
        "b_rear": st.one_of(st.just(NAN), st.floats(-3.0, 3.0)),
        "b_merge": st.one_of(st.just(NAN), st.floats(-3.0, 3.0)),
        "b_left": st.floats(-1.0, 2.0),
        "b_right": st.floats(-1.0, 2.0),
    }
)


@given(samples=st.lists(sample, min_size=1, max_size=25), mp_at=st.integers(0, 25))
def test_the_breach_detector_is_the_metrics_breach_count(samples, mp_at):
    # the envs' detector (`Breaches`, fed one state at a time) names each constraint once, at
    # the sample its metric turns into a breach; their number is the vehicle's `breaches`
    rows = [row(t=k * DT, d_mp_m=(mp_at - k) * 1.5 + 0.25, **s) for k, s in enumerate(samples)]
    det = metrics.Breaches()
    named = [
        (k, n)
        for k, r in enumerate(rows)
        for n in det.add(r.d_mp_m, r.b_rear, r.b_merge, r.b_left, r.b_right)
    ]
    m = one(rows)
    assert len(named) == m["breaches"]
    names = [n for _, n in named]
    assert len(set(names)) == len(names) and set(names) <= set(metrics.Breaches.NAMES)
    for k, n in named:  # the metric of the rows up to k is a breach, that of the rows before k not
        key = {"rear": "min_b_rear", "merge": "b_merge_at_mp", "boundary": "min_boundary_margin_m"}[n]
        assert one(rows[: k + 1])[key] < -metrics.BREACH_TOL
        assert k == 0 or not one(rows[:k])[key] < -metrics.BREACH_TOL


@pytest.mark.parametrize("n", [0, 1, 2, 7, 9, 130, 1000])
@pytest.mark.parametrize("how", ["mean", "std", "min", "max"])
def test_column_stat_is_pandas_reduction_to_the_bit(n, how):
    """`metrics.column_stat` (the summary's statistics without pandas) gives the doubles of
    pandas' ``DataFrame(rows)[c].astype(float)`` reductions, None and NaN among the values,
    ints among the floats, for counts around the sum's pairwise blocks."""
    import pandas as pd

    rng = np.random.default_rng(n)
    x = rng.standard_normal(n) * 10.0 ** rng.integers(-3, 4, n)
    values = [
        None if k % 11 == 3 else NAN if k % 13 == 5 else int(v * 100) if k % 3 == 0 else float(v)
        for k, v in enumerate(x)
    ]
    col = pd.DataFrame([{"c": v} for v in values], columns=["c"])["c"].astype(float)
    want = float(col.std(ddof=1) if how == "std" else getattr(col, how)())
    assert repr(metrics.column_stat(values, how)) == repr(want)
    ints = [int(v * 100) for v in x]  # an int column
    col = pd.DataFrame([{"c": v} for v in ints], columns=["c"])["c"].astype(float)
    want = float(col.std(ddof=1) if how == "std" else getattr(col, how)())
    assert repr(metrics.column_stat(ints, how)) == repr(want)
