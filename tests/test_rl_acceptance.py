"""studies/rl_acceptance.py: issue 27's acceptance lines on an envelope sweep's cells (a fast
unit test on made-up cells; the sweep's own cells come from real runs in the sweep tests)."""

import json
import subprocess
import sys
from pathlib import Path

import pandas as pd

from tests.scripts import load_script

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "studies" / "rl_acceptance.py"
ACC = load_script(SCRIPT, "rl_acceptance_study")


def _cell(ctrl, rate, share, seed, infeasible=0, breaches=0, travel=12.0, u2=5.0, fuel=13.0, extra=0):
    return {"controller": ctrl, "demand.rate_main_vps": rate, "demand.cav_share": share, "seed": seed,
            "status": "ok", "breaches": breaches, "breaches_not_counted": 0, "collisions": 0,
            "infeasible_total": infeasible, "infeasible_not_counted": extra,
            "travel_time_s_mean": travel, "half_u2_mean": u2, "fuel_ml_mean": fuel}  # fmt: skip


def _cells() -> pd.DataFrame:
    rows = []
    for seed in (0, 1):
        # 0.1 veh/s: the schedule best (0 steps); rl 0 too, smoother at equal travel time
        rows += [_cell("scheduled", 0.1, 1.0, seed), _cell("aggressive", 0.1, 1.0, seed, u2=6.0),
                 _cell("rl", 0.1, 1.0, seed, u2=4.9, fuel=12.9, travel=12.01)]  # fmt: skip
        # 0.5 veh/s: aggressive is best (2 per run) but breaches at seed 1: not safe, so the
        # best safe one is scheduled (4 per run); rl 2 per run <= 0.6 x 4; slower by 1 %
        rows += [_cell("scheduled", 0.5, 1.0, seed, infeasible=4),
                 _cell("aggressive", 0.5, 1.0, seed, infeasible=2, breaches=seed),
                 _cell("rl", 0.5, 1.0, seed, infeasible=1, extra=1, travel=12.12, u2=4.0)]  # fmt: skip
        # a human-only column is outside the acceptance's region
        rows += [_cell("rl", 0.5, 0.0, seed, infeasible=9), _cell("scheduled", 0.5, 0.0, seed)]
    return pd.DataFrame(rows)


def test_points_use_the_best_safe_baseline_and_levels_need_equal_travel_time():
    pts = ACC.per_point(_cells(), "rl", "scheduled")
    assert len(pts) == 2  # share 0.0 left out
    hi = pts[pts.rate_vps == 0.5].iloc[0]
    assert hi.best_safe_baseline == 4.0 and hi.best_by == "scheduled"
    assert hi.infeasible == 2.0 and hi.infeasible_ok  # every CAV's steps: 1 + 1 not counted
    lvl = ACC.per_level(_cells(), "rl", "scheduled").set_index("rate_vps")
    assert lvl.loc[0.1, "ok"] and lvl.loc[0.1, "equal_travel"]
    assert not lvl.loc[0.5, "equal_travel"] and not lvl.loc[0.5, "ok"]  # +1 % travel time


def test_more_infeasible_steps_than_0_6_of_the_best_fail_and_the_command_reports(tmp_path: Path):
    cells = _cells()
    cells.loc[(cells.controller == "rl") & (cells["demand.rate_main_vps"] == 0.5), "infeasible_total"] = 2
    (tmp_path / "sw").mkdir()
    cells.to_csv(tmp_path / "sw" / "cells.csv", index=False)
    p = subprocess.run([sys.executable, str(SCRIPT), str(tmp_path / "sw")], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    v = json.loads(p.stdout.splitlines()[-1])
    assert v["points"] == 2 and v["safe_everywhere"] and v["infeasible_ok_points"] == 1
    assert v["infeasible_failed"] == [
        {"rate_vps": 0.5, "cav_share": 1.0, "infeasible": 3.0, "best_safe_baseline": 4.0}
    ]
    assert v["levels_ok"] == 1 and v["levels"] == 2
    gone = subprocess.run([sys.executable, str(SCRIPT), str(tmp_path / "x")], capture_output=True, text=True)
    assert (
        gone.returncode == 2 and "cells.csv: no such file" in gone.stderr and "Traceback" not in gone.stderr
    )


def test_levels_split_the_travel_time_into_the_wait_and_the_zone_where_the_cells_have_the_wait():
    cells = _cells()
    assert "wait_s_diff" not in ACC.per_level(cells, "rl", "scheduled").columns  # no wait column
    cells["admission_wait_s_mean"] = 1.0
    cells.loc[cells.controller == "rl", "admission_wait_s_mean"] = 1.5  # waits 0.5 s longer
    lvl = ACC.per_level(cells, "rl", "scheduled").set_index("rate_vps")
    assert lvl.loc[0.1, "wait_s_diff"] == 0.5
    # zone: 12.01 - 1.5 = 10.51 against 12.0 - 1.0 = 11.0: 4.45 % less time in the zone
    assert lvl.loc[0.1, "zone_pct"] == round(100 * (10.51 / 11.0 - 1), 2) < 0
