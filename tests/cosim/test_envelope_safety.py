"""The envelope-safety mechanisms (issue 26): viable admission, human drivers at a zipper MP,
the safety filter (the backup) and collisions counted once per pair.

The unit tests check `control.entry.braking_viable` on hand-made states; the others run real
SUMO through libsumo and real CasADi solves on short scenarios."""

from pathlib import Path

import numpy as np
import pytest

from cavmerge.config import load_scenario
from cavmerge.control.barriers import BarrierParams
from cavmerge.control.entry import VIABILITY_MARGIN_M, Braking, braking_viable
from cavmerge.controllers import make
from cavmerge.cosim import simulation as sim_module
from cavmerge.cosim.demand import Arrival
from cavmerge.cosim.simulation import MergeSimulation
from cavmerge.run.experiment import summarise
from cavmerge.run.metrics import StepTally

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "scenarios" / "paper.toml"
L = 104.72
BARRIER = BarrierParams()
K = BARRIER.ellipse_a2_s2**0.5  # the rear-end barrier's time headway [s]


# ---------------------------------------------------------------- braking_viable
def test_following_at_the_barrier_boundary_at_equal_speed_is_viable():
    v = 12.0
    at_boundary = Braking(K * v + VIABILITY_MARGIN_M + 1e-6, v, 5.0)
    assert braking_viable(0.0, v, L, 5.0, BARRIER, at_boundary)
    # a human leader may brake at 9 m/s^2: still viable (1.22 s of headway covers it)
    assert braking_viable(0.0, v, L, 5.0, BARRIER, Braking(at_boundary.pos_m, v, 9.0))
    # a hair inside the boundary is not
    assert not braking_viable(0.0, v, L, 5.0, BARRIER, Braking(K * v - 0.01, v, 5.0))


def test_inside_the_safe_set_but_closing_fast_is_not_viable():
    # b_rear = 20^2 / 1.5 - 15^2 = 41.7 > 0: inside the safe set, yet no braking keeps it
    gap, v, v_lead = 20.0, 15.0, 2.0
    assert gap**2 / BARRIER.ellipse_a2_s2 - v**2 > 0
    assert not braking_viable(0.0, v, L, 5.0, BARRIER, Braking(gap, v_lead, 5.0))
    # the same gap behind a leader at the ego's speed is viable
    assert braking_viable(0.0, v, L, 5.0, BARRIER, Braking(gap, v, 5.0))


def test_merge_entry_closing_on_the_other_roads_vehicle_is_not_viable():
    # at the origin (b_merge = 104.72 - 100 - 0 - 3.74 = 0.98 >= 0), both at 15 m/s: the
    # merge barrier's Phi(s) v term grows faster than the gap once the ego moves
    ic = Braking(100.0, 15.0, 5.0)
    assert L - 100.0 - BARRIER.delta_m > 0
    assert not braking_viable(0.0, 15.0, L, 5.0, BARRIER, None, (ic,))
    assert braking_viable(0.0, 15.0, L, 5.0, BARRIER, None, (Braking(60.0, 15.0, 5.0),))


def test_past_mp_the_other_roads_vehicle_is_a_rear_end_leader():
    # the ego 1 m before MP at 12 m/s, the other road's vehicle at 12 m/s past MP, 1 m beyond
    # the merge barrier's boundary. Holding +4 m/s^2 for the step then braking keeps the merge
    # barrier to MP, but past MP the vehicle ahead is its rear-end leader, and the merge
    # barrier's gap at MP (phi_r v + delta = 1.2 v + 3.74 m) is short of the rear-end barrier's
    # (1.22 v + length and clearance, 3.4 m) at the speed the throttle adds
    v, d, rear = 12.0, 1.0, 3.4
    phi = BARRIER.phi_r_s * (L - d) / L * v
    ic = Braking(-(phi + BARRIER.delta_m + VIABILITY_MARGIN_M - d) - 1.0, v, 5.0)
    throttle = dict(travel_s=0.2, accel_mps2=4.0)
    assert braking_viable(L - d, v, L, 5.0, BARRIER, None, (ic,), **throttle)  # the merge barrier alone
    assert not braking_viable(L - d, v, L, 5.0, BARRIER, None, (ic,), **throttle, ic_rear_m=rear)
    # braking through the step instead keeps both: the backup the safety filter applies
    assert braking_viable(
        L - d, v, L, 5.0, BARRIER, None, (ic,), travel_s=0.2, accel_mps2=-5.0, ic_rear_m=rear
    )


def test_holding_an_input_first_is_monotone_in_the_acceleration():
    lead = Braking(K * 12.0 + 1.0, 12.0, 5.0, hold_mps2=0.0)
    held = [braking_viable(0.0, 12.0, L, 5.0, BARRIER, lead, (), 0.2, a) for a in (-5.0, 0.0, 2.0, 4.0)]
    assert held[0] and held[1]
    assert held == sorted(held, reverse=True)  # once not viable, more throttle never is
    assert not held[-1]


# ------------------------------------------------------------ on a real SUMO run
def _run(sc, controller, seed, **kw):
    tally = StepTally(sc.mpc.dt_s)
    rows: list = []
    sim = MergeSimulation(sc, make(controller, sc), seed, recorders=[tally.add, rows.extend], **kw)
    with sim:
        sim.run_to_end()
        vehicles, summary = summarise(sim, tally, controller, seed, 0.0)
    return sim, vehicles, summary, rows


def test_a_cav_that_would_enter_closing_fast_on_its_ic_waits():
    # a merge-road CAV enters slowly; a main-road one arrives just after at 15 m/s: the first-step
    # contract passes (its condition at the largest gain holds), but it could not brake behind
    # the other in time while both brake: the viable admission holds it longer at its origin
    arrivals = [Arrival(0.0, "merge", 6.0), Arrival(0.4, "main", 15.0)]
    waits = {}
    for check in ("viable", "contract"):
        sc = load_scenario(PAPER, {"demand.n_vehicles": 2, "entry.check": check, "demand.time_cap_s": 120.0})
        _sim, vehicles, summary, _rows = _run(sc, "moderately-conservative", 0, arrivals=arrivals)
        waits[check] = {m["vehicle_id"]: m["admission_wait_s"] for m in vehicles}
        if check == "viable":
            assert summary["breaches"] == 0 and summary["collisions"] == 0
    main = "arr00001"  # the table's second row
    assert waits["viable"][main] > waits["contract"][main] + 0.5


def test_human_drivers_keep_sumos_right_of_way_and_nothing_collides():
    sc = load_scenario(PAPER, {"demand.cav_share": 0.7, "demand.n_vehicles": 20, "sequencing": "sdf"})
    tally = StepTally(sc.mpc.dt_s)
    sim = MergeSimulation(sc, make("moderately-conservative", sc), 0, recorders=[tally.add])
    modes = set()
    with sim:
        while not sim.done:
            sim.step()
            for vid, veh in sim.vehicles.items():
                if not veh.is_cav:
                    modes.add(sim.bridge._sumo.vehicle.getSpeedMode(vid))
        _vehicles, summary = summarise(sim, tally, "moderately-conservative", 0, 0.0)
    assert modes == {31}  # SUMO's own driver: junction right of way kept (no mode-23 override)
    assert summary["collisions"] == 0 and summary["breaches"] == 0
    assert summary["breaches_not_counted"] == 0 and summary["in_zone_at_cap"] == 0


def test_the_backup_keeps_every_barrier_under_random_theta():
    # θ uniform within the bounds at every step (what RL exploration does): the MPC is often
    # infeasible; with the safety filter every such step applies a braking backup
    sc = load_scenario(
        PAPER, {"demand.n_vehicles": 16, "demand.rate_main_vps": 0.4, "demand.rate_merge_vps": 0.4,
                "mpc.safety_filter": True},
    )  # fmt: skip
    _sim, _vehicles, summary, rows = _run(sc, "random", 1)
    backup = [r for r in rows if r.fallback == "backup"]
    assert backup and summary["infeasible_total"] > 0
    # an infeasible step's least-violation steer is never applied: its boundary barriers do not
    # hold it (the filter keeps its acceleration if viable, with lane-keeping steer)
    assert not [r for r in rows if r.fallback == "least_violation"]
    assert any(r.infeasible and r.fallback == "backup" for r in rows)
    assert summary["breaches"] == 0 and summary["breaches_not_counted"] == 0 and summary["collisions"] == 0


@pytest.mark.slow
def test_past_mp_check_removes_the_breach_traced_on_the_envelope(monkeypatch):
    # random θ at 0.6 veh/s per road, seed 2 (envelope grid): merge.21 was let through at
    # +4 m/s^2 just before MP and broke the rear-end barrier to the main road's vehicle ahead of
    # it once past MP (b_rear = -5.0). Without the past-MP check the breach is back.
    sc = load_scenario(
        PAPER, {"sequencing": "sdf", "demand.rate_main_vps": 0.6, "demand.rate_merge_vps": 0.6}
    )
    summary = _run(sc, "random", 2)[2]
    assert summary["breaches"] + summary["breaches_not_counted"] == 0 and summary["collisions"] == 0
    full = sim_module.braking_viable
    monkeypatch.setattr(sim_module, "braking_viable", lambda *a, **k: full(*a, **{**k, "ic_rear_m": 0.0}))
    # the safety filter asks its check and bisection in one call: ic_rear_m is its 11th argument
    both = sim_module.filter_viable
    monkeypatch.setattr(sim_module, "filter_viable", lambda *a, **k: both(*a[:10], 0.0, **k))
    assert _run(sc, "random", 2)[2]["breaches"] > 0


@pytest.mark.slow
def test_an_mpc_given_to_several_runs_carries_no_warm_start_over(tmp_path):
    # a pure-CAV run, then a 50 %-CAV run with the same MPC object (benchmarks/envelope_cost.py
    # does that): the second equals a fresh run. Before the reset at start, merge.24 got the last
    # run's warm start, three infeasible steps followed and their least-violation steer took it
    # 0.16 m over the left edge.
    from cavmerge.control.mpc import MPC
    from cavmerge.run.experiment import run_scenario

    pure = load_scenario(PAPER, {"sequencing": "sdf"})
    mixed = load_scenario(PAPER, {"sequencing": "sdf", "demand.cav_share": 0.5})
    mpc = MPC(pure.geometry_params(), pure.limits(), pure.barrier_params(), pure.mpc_settings())
    run_scenario(pure, controller="moderately-conservative", seed=0, out_dir=tmp_path / "a", mpc=mpc)
    shared = run_scenario(
        mixed, controller="moderately-conservative", seed=0, out_dir=tmp_path / "b", mpc=mpc
    )
    fresh = run_scenario(mixed, controller="moderately-conservative", seed=0, out_dir=tmp_path / "c")
    import pandas as pd

    b, c = (pd.read_csv(tmp_path / d / "vehicles.csv") for d in ("b", "c"))
    timing = [col for col in b.columns if col.startswith("solve_ms")]
    pd.testing.assert_frame_equal(b.drop(columns=timing), c.drop(columns=timing))
    assert shared.summary["breaches"] == fresh.summary["breaches"] == 0


def test_a_collision_counts_once_per_pair_in_vehicles_and_summary():
    # the second CAV is driven at full throttle into the first (input perturbations): SUMO reports the
    # overlap at every step it lasts; the run counts it once, for each of the two
    arrivals = [Arrival(0.0, "main", 5.0), Arrival(2.0, "main", 15.0)]
    sc = load_scenario(PAPER, {"demand.n_vehicles": 2, "entry.check": "contract", "demand.time_cap_s": 60.0})

    def floor_it(vid, u):  # the first coasts at 5 m/s, the second drives into it
        return np.array([4.0 if vid == ids[1] else 0.0, u[1]])

    ids = ["arr00000", "arr00001"]

    sim, vehicles, summary, rows = _run(
        sc, "moderately-conservative", 0, arrivals=arrivals, perturb_input=floor_it
    )
    assert len(sim.collision_pairs) == 1 and summary["collisions"] == 1
    per_vehicle = {m["vehicle_id"]: m["collisions"] for m in vehicles}
    assert sorted(per_vehicle.values()) == [1, 1]
    assert sum(per_vehicle.values()) == 2 * summary["collisions"]
    assert sum(r.collisions for r in rows) == 2  # one step row each, the step it began


@pytest.mark.parametrize("controller", ["random"])
def test_random_controller_is_reproducible(controller):
    sc = load_scenario(ROOT / "scenarios" / "tiny.toml", {"demand.n_vehicles": 3})
    a = _run(sc, controller, 4)[3]
    b = _run(sc, controller, 4)[3]
    assert [r.theta for r in a] == [r.theta for r in b] and any(r.theta for r in a)
