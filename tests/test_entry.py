"""The entry protocol (SPEC §3, §9): admission, open and FEZ entries, the entry contract,
entry effects reported apart from breaches, and the generalised "inside" MPC problem."""

import csv
import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from cavmerge.config import load_scenario
from cavmerge.control import barriers as bf
from cavmerge.control.dynamics import VehicleLimits
from cavmerge.control.entry import check_entry
from cavmerge.control.geometry import MergeGeometry

ROOT = Path(__file__).resolve().parents[1]
GEOM = MergeGeometry()
LIM = VehicleLimits()
PRM = bf.BarrierParams()

# two CAVs due at their origins at the same instant at the same speed: level with each other,
# so the second in the order starts outside its merge safe set (b_merge = -delta)
LEVEL = "time_s,road,v0_mps\n0.0,main,10\n0.0,merge,10\n"


def read(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def run_table(tmp_path: Path, table: str, mode: str, name: str = "e", extra: str = "") -> Path:
    folder = tmp_path / mode
    folder.mkdir()
    (folder / "arr.csv").write_text(table)
    (folder / "s.toml").write_text(
        f'name = "{name}"\ncontroller = "moderately-aggressive"\n{extra}'
        f'[demand]\narrivals_csv = "arr.csv"\nn_vehicles = {table.count(chr(10)) - 1}\n'
        f'[entry]\nmode = "{mode}"\n'
    )
    out = folder / "out"
    p = subprocess.run(
        [sys.executable, "-m", "cavmerge.cli", "run", str(folder / "s.toml"), "--out", str(out), "--steps", "--quiet"],
        capture_output=True, text=True, timeout=600, cwd=folder,
    )  # fmt: skip
    assert p.returncode == 0, p.stderr
    return out


@pytest.fixture(scope="module")
def level_runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("level")
    return {mode: run_table(tmp, LEVEL, mode) for mode in ("admission", "open", "fez")}


def by_road(out: Path) -> dict[str, dict]:
    return {v["road"]: v for v in read(out / "vehicles.csv")}


def test_a_close_arrival_waits_under_admission(level_runs):
    veh = by_road(level_runs["admission"])
    steps = read(level_runs["admission"] / "steps.csv")
    waits = sorted(float(v["admission_wait_s"]) for v in veh.values())
    assert waits[0] == 0.0 and waits[1] > 0.5  # the second in the order waited at its origin
    late = max(veh.values(), key=lambda v: float(v["admission_wait_s"]))
    # it entered when the contract held: inside both safe sets, nothing infeasible at entry
    first = min((r for r in steps if r["vehicle_id"] == late["vehicle_id"]), key=lambda r: float(r["time_s"]))
    assert float(first["b_merge"]) >= 0.0
    assert float(first["time_s"]) == pytest.approx(float(late["depart_time_s"]))
    assert (
        float(late["depart_time_s"]) - float(late["arrival_time_s"]) >= float(late["admission_wait_s"]) - 1e-9
    )
    for v in veh.values():
        assert v["entry_contract_ok"] == "1" and v["infeasible_at_entry"] == "0"
        assert all(v[f"unsafe_at_entry_{b}"] == "0" for b in ("rear", "merge", "left", "right"))
        # travel time counts from the scheduled arrival, so the wait is part of it
        assert float(v["travel_time_s"]) == pytest.approx(
            float(v["exit_time_s"]) - float(v["arrival_time_s"])
        )
    s = read(level_runs["admission"] / "summary.csv")[0]
    assert float(s["admission_wait_s_max"]) == pytest.approx(waits[1])
    assert float(s["admission_wait_s_mean"]) == pytest.approx(sum(waits) / 2)
    assert s["entry_contract_violations"] == "0" and s["unsafe_at_entry"] == "0" and s["breaches"] == "0"


def test_the_same_arrival_enters_unsafe_under_open_and_is_no_breach(level_runs):
    veh = by_road(level_runs["open"])
    assert all(float(v["admission_wait_s"]) == 0.0 for v in veh.values())
    late = [v for v in veh.values() if v["unsafe_at_entry_merge"] == "1"]
    assert len(late) == 1 and late[0]["entry_contract_ok"] == "0"
    # it started outside its merge safe set: an entry effect, infeasible from its first step
    assert int(late[0]["infeasible_at_entry"]) > 0
    s = read(level_runs["open"] / "summary.csv")[0]
    assert s["unsafe_at_entry"] == "1" and s["entry_contract_violations"] == "1"
    assert int(s["infeasible_at_entry"]) == int(late[0]["infeasible_at_entry"])
    # the first state outside the safe set is not a breach (breach counts after being inside)
    steps = read(level_runs["open"] / "steps.csv")
    rows = sorted(
        (r for r in steps if r["vehicle_id"] == late[0]["vehicle_id"]), key=lambda r: float(r["time_s"])
    )
    assert float(rows[0]["b_merge"]) < 0
    assert late[0]["breaches"] == "0"


def test_the_fez_brings_the_close_arrival_into_the_contract(level_runs):
    veh = by_road(level_runs["fez"])
    for v in veh.values():
        assert v["entry_contract_ok"] == "1" and v["unsafe_at_entry_merge"] == "0"
        assert v["infeasible_at_entry"] == "0" and float(v["admission_wait_s"]) == 0.0
        assert float(v["fez_time_s"]) > 0
    # the FEZ separated the two: one of them took longer through it
    fez = sorted(float(v["fez_time_s"]) for v in veh.values())
    assert fez[1] > fez[0] + 0.3
    # CZ metrics start at the CZ entry; the FEZ time is reported apart
    for v in veh.values():
        assert float(v["arrival_time_s"]) == pytest.approx(float(v["depart_time_s"]), abs=0.2 + 1e-9)
    s = read(level_runs["fez"] / "summary.csv")[0]
    assert float(s["fez_time_s_mean"]) == pytest.approx(sum(fez) / 2)
    assert s["entry_contract_violations"] == "0"


def test_the_contract_at_the_origin_is_the_merge_condition_without_the_input():
    """At s = 0, Φ = 0: b_merge = d_i - d_c - δ and its derivative v_c - v_i - (φ_r / L) v_i²
    (no input); the best first-step condition adds the largest gain times b."""
    x = np.array([*GEOM.point("merge", 0.0), GEOM.heading("merge", 0.0), 12.0])
    L, R = GEOM.merge.arc_length_m, GEOM.merge.radius_m
    for d_c, v_c in ((L - 10.0, 9.0), (L - 4.0, 12.0), (L - 1.0, 15.0)):
        c = check_entry(x, R, L, LIM, PRM, 5.0, None, (d_c, v_c))
        b = L - d_c - PRM.delta_m
        db = v_c - 12.0 - PRM.phi_r_s / L * 12.0**2
        assert c.b_merge == pytest.approx(b, abs=1e-9)
        assert c.zeta_merge == pytest.approx(db + 5.0 * b, abs=1e-9)
        assert c.merge_ok == (b >= 0 and db + 5.0 * b >= 0)
        assert math.isnan(c.b_rear) and c.rear_ok
    # closing fast, just inside: only a large enough gain makes the first step satisfiable
    c_lo = check_entry(x, R, L, LIM, PRM, 0.5, None, (L - 4.5, 6.0))
    c_hi = check_entry(x, R, L, LIM, PRM, 20.0, None, (L - 4.5, 6.0))
    assert c_lo.b_merge > 0 and not c_lo.merge_ok and c_hi.merge_ok


def test_the_rear_contract_takes_full_braking_and_the_largest_gain():
    x = np.array([*GEOM.point("main", 0.0), GEOM.heading("main", 0.0), 12.0])
    for gap in (8.0, 15.0, 30.0):
        lead = np.array([*GEOM.point("main", gap), GEOM.heading("main", gap), 10.0])
        c = check_entry(x, GEOM.main.radius_m, GEOM.main.arc_length_m, LIM, PRM, 5.0, lead, None)
        b = bf.rear_end(x, lead, PRM)
        # d/dt of d_long²/a² - v²: closing at 2 m/s, and -2 v a with a = a_min
        d_long = -float((x[0] - lead[0]) * np.cos(lead[2]) + (x[1] - lead[1]) * np.sin(lead[2]))
        db = (
            2 * d_long * (10.0 - 12.0 * np.cos(x[2] - lead[2])) / PRM.ellipse_a2_s2
            - 2 * 12.0 * LIM.a_min_mps2
        )
        assert c.b_rear == pytest.approx(b, rel=1e-9)
        assert c.zeta_rear == pytest.approx(db + 5.0 * b, rel=1e-6)
        assert c.rear_ok == (b >= 0 and db + 5.0 * b >= 0)


def test_unsafe_at_entry_of_a_run_equals_its_steps(level_runs):
    out = level_runs["open"]
    steps = read(out / "steps.csv")
    for v in read(out / "vehicles.csv"):
        first = min(
            (r for r in steps if r["vehicle_id"] == v["vehicle_id"]), key=lambda r: float(r["time_s"])
        )
        for b in ("rear", "merge", "left", "right"):
            val = float(first[f"b_{b}"])
            assert v[f"unsafe_at_entry_{b}"] == str(int(not math.isnan(val) and val < -1e-6))


def test_inside_generalised_lets_the_rear_gain_decide_outside_the_rear_safe_set():
    """An ego 6 m behind a leader at its own speed starts outside the rear-end safe set. With
    the predicted-state barriers "always", no θ is feasible (b_rear >= 0 after 0.2 s is out of
    reach); with "inside" (default) the rear-end CBF alone decides: a small gain is feasible,
    a large one is not. The IPOPT reference agrees on every verdict."""
    from cavmerge.control.mpc import MPC, MPCSettings
    from cavmerge.control.prediction import predict_states
    from cavmerge.control.reference import solve_reference
    from cavmerge.control.theta import preset
    from cavmerge.cosim.traffic import rear_bumper

    s0 = 20.0
    ego = np.array([*GEOM.point("main", s0), GEOM.heading("main", s0), 12.0])
    lead = np.array([*GEOM.point("main", s0 + 9.4), GEOM.heading("main", s0 + 9.4), 12.0])
    theta = preset("moderately-conservative")
    slow, fast = replace(theta, alpha_rear=0.1), replace(theta, alpha_rear=5.0)
    verdicts = {}
    for mode in ("always", "inside"):
        m = MPC(GEOM, LIM, PRM, MPCSettings(state_barriers=mode))
        ip = rear_bumper(predict_states(GEOM, "main", lead, m.settings.horizon, 0.2), 3.4)
        assert bf.rear_end(ego, ip[0], PRM) < 0
        for label, th in (("slow", slow), ("fast", fast)):
            m.reset()
            r = m.solve("ego", ego, "main", th, ip=ip)
            ref = solve_reference(m, ego, "main", th, ip=ip)
            assert ref.success == (not r.infeasible), (mode, label, r.reason, ref.status)
            verdicts[mode, label] = r.infeasible
    assert verdicts == {
        ("always", "slow"): True,
        ("always", "fast"): True,
        ("inside", "slow"): False,
        ("inside", "fast"): True,
    }


def test_entry_modes_are_validated(tmp_path):
    from cavmerge.errors import ConfigError

    (tmp_path / "s.toml").write_text('[entry]\nmode = "later"\n')
    with pytest.raises(ConfigError, match=r"entry\.mode"):
        load_scenario(tmp_path / "s.toml")
    (tmp_path / "s.toml").write_text("[entry]\nfez_length_m = -1\n")
    with pytest.raises(ConfigError, match=r"entry\.fez_length_m"):
        load_scenario(tmp_path / "s.toml")


PLUGIN = '''
from cavmerge import controllers
from cavmerge.control.theta import preset


class Half:
    """Every CAV the moderately-aggressive θ, with half its merge gain."""

    name = "half"

    def thetas(self, views):
        theta = preset("moderately-aggressive").replace(alpha_merge=1.5)
        return [theta] * len(views)


controllers.register("half", lambda scenario, policy: Half(), "a test controller")
'''


def test_a_controller_registered_outside_the_package_runs_through_the_cli(tmp_path):
    import os

    (tmp_path / "my_ctrls.py").write_text(PLUGIN)
    env = {**os.environ, "CAVMERGE_CONTROLLERS": "my_ctrls"}
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(tmp_path), env.get("PYTHONPATH", "")]))
    listed = subprocess.run(
        [sys.executable, "-m", "cavmerge.cli", "controllers"],
        capture_output=True,
        text=True,
        env=env,
        cwd=tmp_path,
    )
    assert listed.returncode == 0 and "half" in listed.stdout and "a test controller" in listed.stdout
    out = tmp_path / "run"
    p = subprocess.run(
        [sys.executable, "-m", "cavmerge.cli", "run", str(ROOT / "scenarios" / "tiny.toml"), "--controller", "half",
         "--out", str(out), "--steps", "--quiet"],
        capture_output=True, text=True, timeout=600, env=env, cwd=tmp_path,
    )  # fmt: skip
    assert p.returncode == 0, p.stderr
    cav = [r for r in read(out / "steps.csv") if r["is_cav"] == "1"]
    assert cav and {r["theta_alpha_merge"] for r in cav} == {"1.5"}
    assert read(out / "summary.csv")[0]["controller"] == "half"
    # an unknown name is one clean line, naming the flag
    bad = subprocess.run(
        [sys.executable, "-m", "cavmerge.cli", "run", str(ROOT / "scenarios" / "tiny.toml"), "--controller", "nope"],
        capture_output=True, text=True, env=env, cwd=tmp_path,
    )  # fmt: skip
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1 and "nope" in bad.stderr


def test_run_scenario_takes_a_controller_object(tmp_path):
    from cavmerge.controllers import ScheduledController
    from cavmerge.run.experiment import run_scenario

    sc = load_scenario(ROOT / "scenarios" / "tiny.toml")
    res = run_scenario(sc, ScheduledController(sc, "conservative", 2.0), 1, tmp_path / "r", steps=True)
    assert res.summary["controller"] == "scheduled"
    steps = read(tmp_path / "r" / "steps.csv")
    gains = {float(r["theta_alpha_merge"]) for r in steps if r["is_cav"] == "1"}
    assert min(gains) == 0.5  # the base preset's gain while there is room ...


def test_the_schedule_raises_a_gain_only_when_the_state_needs_it():
    from cavmerge.controllers import ScheduledController, VehicleView

    sc = load_scenario(ROOT / "scenarios" / "paper.toml")
    ctrl = ScheduledController(sc, "conservative", 2.0)
    L = GEOM.merge.arc_length_m
    x = np.array([*GEOM.point("merge", 10.0), GEOM.heading("merge", 10.0), 12.0])
    ic = np.array([*GEOM.point("main", 30.0), GEOM.heading("main", 30.0), 12.0])

    def view(ic_d):
        return VehicleView("e", "merge", x, np.zeros(2), None, ic, "main", 0.0, ic_d_mp_m=ic_d)

    far, close, outside = ctrl.thetas([view(L - 40.0), view(L - 10.0 - 5.6), view(L - 5.0)])
    assert far.alpha_merge == 0.5  # plenty of room: the base gain
    # just inside and closing (Φ v grows): a larger gain, factor x the least that makes step 1 feasible
    b = bf.merge(x, L - 15.6, GEOM.merge.radius_m, L, PRM, np)
    assert 0 < b < 1.0 and close.alpha_merge > 0.5
    c = check_entry(x, GEOM.merge.radius_m, L, LIM, PRM, 0.0, None, (L - 15.6, 12.0))
    assert close.alpha_merge == pytest.approx(min(5.0, 2.0 * -c.zeta_merge / c.b_merge))
    assert outside.alpha_merge == 5.0  # outside the safe set: the upper bound
    assert far.w_accel == close.w_accel == ctrl.base.w_accel
