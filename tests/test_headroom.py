"""studies/headroom.py: the schedule front, the gap to it, and a real (tiny) study."""

import json
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

from tests.scripts import load_script

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "studies" / "headroom.py"


def _study():
    return load_script(SCRIPT, "headroom_study")


def test_the_front_is_the_points_no_other_beats_in_both() -> None:
    h = _study()
    pts = [(10.0, 5.0), (11.0, 4.0), (11.5, 4.5), (12.0, 3.0), (10.0, 5.5)]
    assert h.pareto(pts) == [True, True, False, True, False]


def test_the_gap_is_measured_at_equal_travel_time_on_the_front() -> None:
    h = _study()
    on = pd.DataFrame({"travel_time_s_mean": [12.0, 10.0], "half_u2_mean": [3.0, 5.0]})
    assert h.front_gap_pct(on, 11.0, 3.6) == pytest.approx(-10.0)  # front at 11 s: 4.0
    assert h.front_gap_pct(on, 10.0, 5.5) == pytest.approx(10.0)
    assert h.front_gap_pct(on, 12.02, 3.0) == pytest.approx(0.0)  # within 0.2 % beyond the end
    assert h.front_gap_pct(on, 12.1, 3.0) is None  # slower than any schedule
    assert h.front_gap_pct(on, 9.9, 5.0) is None


@pytest.mark.slow
def test_a_tiny_study_writes_its_tables_and_refuses_test_seeds(tmp_path: Path) -> None:
    out = tmp_path / "hr"
    cmd = [
        sys.executable,
        str(SCRIPT),
        "--out",
        str(out),
        "--scenario",
        str(ROOT / "scenarios" / "tiny.toml"),
    ]
    cmd += ["--rates", "0.3", "--shares", "1.0", "--seeds", "100", "--gains", "0.35", "--cv", "--random", "1"]
    cmd += ["--controllers", "rl"]  # the shipped policy: registered in a fresh process too
    from cavmerge.rl.controller import DEFAULT_POLICY, write_fallback

    off = write_fallback(DEFAULT_POLICY, tmp_path / "off.zip", on=False)  # the shipped one without it
    p = subprocess.run(
        [*cmd, "--fallback-policies", f"fb={off}"], capture_output=True, text=True, timeout=600
    )
    assert p.returncode == 0, p.stderr[-2000:]
    res = json.loads(p.stdout.strip().splitlines()[-1])
    runs = pd.read_csv(out / "runs.csv")
    # g 0.35 and the shipped 0.5 (c_v 1), the oracle, the shipped policy, the study's θ
    # fallback around it: one run each
    assert sorted(runs.spec) == ["fb", "oracle", "rl", "schedule g=0.35 cv=1", "schedule g=0.5 cv=1"]
    assert res["runs"] == 5 and res["breaches"] == 0 and res["collisions"] == 0
    # the study's θ fallback is the shipped rl controller's own (the same run)
    metrics = ["infeasible_total", "travel_time_s_mean", "half_u2_mean", "fuel_ml_mean"]
    fb, rl = runs[runs.spec == "fb"].iloc[0], runs[runs.spec == "rl"].iloc[0]
    assert fb[metrics].tolist() == rl[metrics].tolist() and fb.rescued <= fb.first_infeasible
    # both counted by the simulation (the run summary's theta_fallback_* columns)
    assert [fb.first_infeasible, fb.rescued] == [rl.first_infeasible, rl.rescued]
    already = subprocess.run(
        [*cmd[:3], str(tmp_path / "y"), "--fallback-policies", f"x={DEFAULT_POLICY}"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert already.returncode == 2 and "runs with the θ fallback already" in already.stderr
    assert {"front.csv", "headroom.csv", "front.png", "runs.csv"} <= {f.name for f in out.iterdir()}
    # the oracle never has more infeasible steps than the schedule it starts from
    assert res["infeasible_oracle"] <= res["infeasible_schedule"]
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert again.returncode == 2 and "--resume" in again.stderr
    bad = subprocess.run([*cmd[:3], str(tmp_path / "x"), "--seeds", "3"], capture_output=True, text=True)
    assert bad.returncode == 2 and "validation seeds" in bad.stderr


def test_final_runs_the_front_and_the_policy_on_test_seeds_without_the_oracle(tmp_path: Path) -> None:
    """--final: the one measurement after a choice: test seeds only, no oracle runs."""
    out = tmp_path / "final"
    cmd = [sys.executable, str(SCRIPT), "--out", str(out), "--scenario", str(ROOT / "scenarios" / "tiny.toml"),
           "--rates", "0.3", "--shares", "1.0", "--gains", "0.35", "--cv", "--controllers", "rl", "--final"]  # fmt: skip
    p = subprocess.run([*cmd, "--seeds", "200"], capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    res = json.loads(p.stdout.strip().splitlines()[-1])
    runs = pd.read_csv(out / "runs.csv")
    assert sorted(runs.spec) == ["rl", "schedule g=0.35 cv=1", "schedule g=0.5 cv=1"]
    assert res["seeds"] == [200] and res["infeasible_oracle"] is None and res["oracle_ratio"] is None
    assert res["infeasible_schedule"] == int(runs[runs.spec == "schedule g=0.5 cv=1"].infeasible_total.sum())
    bad = subprocess.run(
        [*cmd[:3], str(tmp_path / "x"), *cmd[4:], "--seeds", "100"], capture_output=True, text=True
    )
    assert bad.returncode == 2 and "not test seeds" in bad.stderr and not (tmp_path / "x").exists()
