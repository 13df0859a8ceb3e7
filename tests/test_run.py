"""`cavmerge run` end to end on real SUMO: CSV schema, determinism, metrics from steps.csv."""

import csv
import itertools
import json
import math
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "scenarios" / "tiny.toml"
TIMING = {"solve_ms", "solve_ms_median", "solve_ms_p95", "wall_s"}

VEHICLE_REQUIRED = (
    "vehicle_id, road, is_cav, arrival_time_s, exit_time_s, travel_time_s, time_to_merge_s, half_u2, fuel_ml, "
    "fuel_sumo_mg, infeasible_steps, min_b_rear, b_merge_at_mp, min_boundary_margin_m, collisions"
).split(", ")
STEPS_REQUIRED = (
    "time_s, vehicle_id, road, x_m, y_m, psi_rad, v_mps, a_mps2, steer_rad, ip_id, ic_id, status, infeasible, "
    "solve_ms, b_rear, b_merge, b_left, b_right"
).split(", ")
SUMMARY_REQUIRED = (
    "controller, seed, n_vehicles, travel_time_s_mean, travel_time_s_std, half_u2_mean, half_u2_std, fuel_ml_mean, "
    "fuel_ml_std, fuel_sumo_mg_mean, infeasible_total, breaches, collisions, solve_ms_median, solve_ms_p95, wall_s"
).split(", ")


def run_cli(scenario, out, *extra, cwd=None):
    p = subprocess.run(
        [sys.executable, "-m", "cavmerge.cli", "run", str(scenario), "--out", str(out), "--quiet", *extra],
        capture_output=True, text=True, timeout=600, cwd=cwd or tempfile.gettempdir(),
    )  # fmt: skip
    assert p.returncode == 0, p.stderr
    return p


def from_inside(values):
    """The values from the first one >= -1e-6 on."""
    k = next((i for i, v in enumerate(values) if v >= -1e-6), len(values))
    return values[k:]


def read(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("runs")
    p = run_cli(TINY, base / "a", "--steps", "--seed", "3")
    run_cli(TINY, base / "b", "--steps", "--seed", "3")
    return base / "a", base / "b", p.stdout


def test_run_folder_has_the_files_and_columns(two_runs):
    a, _, stdout = two_runs
    assert sorted(x.name for x in a.iterdir()) == [
        "run.json",
        "scenario.toml",
        "steps.csv",
        "summary.csv",
        "vehicles.csv",
    ]
    assert len(stdout.strip().splitlines()) == 1 and "seed 3" in stdout  # the one-line summary
    for name, required in (
        ("vehicles.csv", VEHICLE_REQUIRED),
        ("steps.csv", STEPS_REQUIRED),
        ("summary.csv", SUMMARY_REQUIRED),
    ):
        header = read(a / name)[0].keys()
        assert set(required) <= set(header), set(required) - set(header)
    steps_header = read(a / "steps.csv")[0].keys()
    assert any(c.startswith("theta_alpha_rear") for c in steps_header)
    meta = json.loads((a / "run.json").read_text())
    assert meta["seed"] == 3 and meta["controller"] == "moderately-conservative"
    assert meta["scenario"]["demand"]["n_vehicles"] == 6 and "casadi" in meta["versions"]
    assert meta["command"][1:3] == ["run", str(TINY)]
    vehicles = read(a / "vehicles.csv")
    assert len(vehicles) == 6 and not list(a.glob(".*tmp"))


def test_same_seed_gives_identical_csvs(two_runs):
    a, b, _ = two_runs
    for name in ("vehicles.csv", "summary.csv", "steps.csv"):
        ra, rb = read(a / name), read(b / name)
        assert len(ra) == len(rb) > 0
        for x, y in zip(ra, rb, strict=True):
            assert {k: v for k, v in x.items() if k not in TIMING} == {
                k: v for k, v in y.items() if k not in TIMING
            }


def fuel_poly(v, a):
    w = (0.1569, 0.02450, -7.415e-4, 5.975e-5)
    r = (0.07224, 0.09681, 0.001075)
    return (
        w[0] + w[1] * v + w[2] * v**2 + w[3] * v**3 + ((r[0] + r[1] * v + r[2] * v**2) * a if a > 0 else 0.0)
    )


def test_metrics_recomputed_from_steps_equal_vehicles(two_runs):
    a, _, _ = two_runs
    steps = read(a / "steps.csv")
    dt = 0.2
    for veh in read(a / "vehicles.csv"):
        rows = sorted(
            (r for r in steps if r["vehicle_id"] == veh["vehicle_id"]), key=lambda r: float(r["time_s"])
        )
        assert len(rows) == int(veh["steps"]) > 10
        f = {
            k: float(veh[k])
            for k in ("half_u2", "fuel_ml", "fuel_sumo_mg", "min_b_rear", "min_boundary_margin_m")
        }
        assert f["half_u2"] == pytest.approx(
            sum(0.5 * float(r["a_mps2"]) ** 2 * dt for r in rows), rel=1e-9, abs=1e-12
        )
        assert f["fuel_ml"] == pytest.approx(
            sum(fuel_poly(float(r["v_mps"]), float(r["a_mps2"])) * dt for r in rows), rel=1e-9
        )
        assert f["fuel_sumo_mg"] == pytest.approx(sum(float(r["fuel_sumo_mg"]) for r in rows), rel=1e-9)
        assert f["fuel_sumo_mg"] > 0
        assert int(veh["infeasible_steps"]) == sum(r["infeasible"] == "1" for r in rows)
        flags = [r["infeasible"] == "1" for r in rows]
        lead = [*flags, False].index(False)  # the unbroken run from the first step
        assert int(veh["infeasible_at_entry"]) == lead <= int(veh["infeasible_steps"])
        assert int(veh["collisions"]) == sum(int(r["collisions"]) for r in rows)
        # safety values count from the first state inside the safe set on (entries outside it are
        # entry effects, unsafe_at_entry_*)
        b_rear = from_inside([float(r["b_rear"]) for r in rows if r["b_rear"] != "nan"])
        assert (math.isnan(f["min_b_rear"]) and not b_rear) or f["min_b_rear"] == pytest.approx(min(b_rear))
        margins = from_inside([min(float(r["b_left"]), float(r["b_right"])) for r in rows])
        assert f["min_boundary_margin_m"] == pytest.approx(min(margins))
        for b in ("rear", "merge", "left", "right"):
            first = float(rows[0][f"b_{b}"])
            assert int(veh[f"unsafe_at_entry_{b}"]) == int(first < -1e-6)
        # MP crossing: b_merge interpolated to d = 0 between the two samples around MP
        for r0, r1 in itertools.pairwise(rows):
            d0, d1 = float(r0["d_mp_m"]), float(r1["d_mp_m"])
            if d0 > 0 >= d1:
                w = d0 / (d0 - d1)
                t_mp = float(r0["time_s"]) + w * dt
                assert float(veh["time_to_merge_s"]) == pytest.approx(
                    t_mp - float(veh["arrival_time_s"]), abs=1e-9
                )
                if r0["b_merge"] != "nan":
                    want = (1 - w) * float(r0["b_merge"]) + w * float(r1["b_merge"])
                    assert float(veh["b_merge_at_mp"]) == pytest.approx(want, rel=1e-9, abs=1e-12)
        assert float(veh["travel_time_s"]) == pytest.approx(
            float(veh["exit_time_s"]) - float(veh["arrival_time_s"])
        )
        assert 5.0 < float(veh["travel_time_s"]) < 60.0
        assert float(rows[0]["time_s"]) >= float(veh["arrival_time_s"]) - 1e-9  # insertion delay counts


def test_summary_aggregates_the_vehicles(two_runs):
    a, _, _ = two_runs
    veh = [v for v in read(a / "vehicles.csv") if v["is_cav"] == "1"]
    s = read(a / "summary.csv")[0]
    tt = [float(v["travel_time_s"]) for v in veh]
    assert int(s["n_vehicles"]) == len(veh)
    assert float(s["travel_time_s_mean"]) == pytest.approx(sum(tt) / len(tt))
    assert int(s["infeasible_total"]) == sum(int(v["infeasible_steps"]) for v in veh)
    assert int(s["breaches"]) == sum(int(v["breaches"]) for v in veh)


def test_a_different_seed_gives_different_traffic(two_runs, tmp_path):
    a, _, _ = two_runs
    run_cli(TINY, tmp_path / "c", "--seed", "4")
    arr_a = [v["arrival_time_s"] for v in read(a / "vehicles.csv")]
    arr_c = [v["arrival_time_s"] for v in read(tmp_path / "c" / "vehicles.csv")]
    assert arr_a != arr_c


@pytest.mark.parametrize("sequencing", ["fifo", "fifo_entry"])
def test_fifo_entry_queues_a_delayed_insertion_behind_the_vehicles_already_in(tmp_path, sequencing):
    """Two merge-road arrivals 0.1 s apart: SUMO inserts the second only once the first has
    left room, after a main-road arrival scheduled later. FIFO by scheduled arrival puts
    it ahead of the main-road vehicle, whose i_c switches to it once it appears; FIFO by
    entry queues it behind."""
    (tmp_path / "arr.csv").write_text("time_s,road,v0_mps\n0.0,merge,10\n0.1,merge,10\n0.4,main,10\n")
    (tmp_path / "s.toml").write_text(
        f'name = "q"\nsequencing = "{sequencing}"\n[demand]\narrivals_csv = "arr.csv"\nn_vehicles = 3\n'
    )
    run_cli(tmp_path / "s.toml", tmp_path / "out", "--steps", cwd=tmp_path)
    veh = sorted(read(tmp_path / "out" / "vehicles.csv"), key=lambda v: float(v["arrival_time_s"]))
    first, late, main = (v["vehicle_id"] for v in veh)
    assert float(veh[1]["depart_time_s"]) > float(veh[2]["depart_time_s"])  # the delayed insertion
    steps = read(tmp_path / "out" / "steps.csv")
    main_ic = [r["ic_id"] for r in steps if r["vehicle_id"] == main and float(r["d_mp_m"]) > 0]
    late_ic = {r["ic_id"] for r in steps if r["vehicle_id"] == late and float(r["d_mp_m"]) > 0}
    if sequencing == "fifo":
        assert main_ic[0] == first and main_ic[-1] == late and late_ic == {""}
    else:
        assert set(main_ic) == {first} and late_ic == {main}


def test_arrival_table_and_mixed_traffic(tmp_path):
    """An explicit arrival table is replayed exactly; human drivers are neighbours too."""
    (tmp_path / "arr.csv").write_text(
        "time_s,road,v0_mps,cav\n0.0,main,12,1\n0.6,merge,11,0\n2.0,main,13,1\n3.0,merge,10,1\n"
    )
    (tmp_path / "s.toml").write_text('name = "table"\n[demand]\narrivals_csv = "arr.csv"\nn_vehicles = 4\n')
    run_cli(tmp_path / "s.toml", tmp_path / "out", "--steps", cwd=tmp_path)
    veh = {v["vehicle_id"]: v for v in read(tmp_path / "out" / "vehicles.csv")}
    assert len(veh) == 4
    assert sorted(float(v["arrival_time_s"]) for v in veh.values()) == pytest.approx([0.0, 0.6, 2.0, 3.0])
    assert sorted(v["is_cav"] for v in veh.values()) == ["0", "1", "1", "1"]
    steps = read(tmp_path / "out" / "steps.csv")
    human = next(v["vehicle_id"] for v in veh.values() if v["is_cav"] == "0")
    assert all(r["status"] == "human" for r in steps if r["vehicle_id"] == human)
    # the human driver is someone's i_p or i_c: CAVs treat it like any vehicle
    assert any(human in (r["ip_id"], r["ic_id"]) for r in steps)
    first = {r["vehicle_id"]: float(r["v_mps"]) for r in reversed(steps)}
    assert first[next(k for k, v in veh.items() if float(v["arrival_time_s"]) == 0.0)] == pytest.approx(12.0)


def test_infeasible_at_entry_counts_only_the_run_from_the_first_step():
    from types import SimpleNamespace

    from cavmerge.run.metrics import infeasible_at_entry

    def rows(*flags):
        return [SimpleNamespace(infeasible=f) for f in flags]

    assert infeasible_at_entry(rows(True, True, False, True)) == 2
    assert infeasible_at_entry(rows(False, True, True)) == 0
    assert infeasible_at_entry(rows(True, True)) == 2
    assert infeasible_at_entry([]) == 0


def test_no_infeasible_step_or_breach_of_a_run_is_missing_from_its_summary(tmp_path):
    """The summary's means are over the first n_vehicles CAVs to finish; every other CAV that
    entered (still in the CZ at the end) is counted apart, so that the totals of the summary
    add up to the totals of steps.csv."""
    run_cli(TINY, tmp_path / "r", "--seed", "3", "--steps")
    steps = [r for r in read(tmp_path / "r" / "steps.csv") if r["is_cav"] == "1"]
    counted = {v["vehicle_id"] for v in read(tmp_path / "r" / "vehicles.csv") if v["is_cav"] == "1"}
    s = read(tmp_path / "r" / "summary.csv")[0]
    rest = {r["vehicle_id"] for r in steps} - counted
    assert rest, "tiny seed 3 ends with CAVs still in the zone"
    assert int(s["cavs_not_counted"]) == len(rest)
    assert int(s["infeasible_total"]) + int(s["infeasible_not_counted"]) == sum(
        r["infeasible"] == "1" for r in steps
    )
    assert int(s["infeasible_not_counted"]) == sum(
        r["infeasible"] == "1" for r in steps if r["vehicle_id"] in rest
    )
    assert int(s["breaches_not_counted"]) >= 0
