"""studies/front_gaps.py: points of one study against another study's schedule front, on a
made-up runs table whose fronts and gaps are known (a fast unit test of the arithmetic; the
front itself comes from real runs in tests/test_headroom.py)."""

import json
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

from tests.scripts import load_script

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "studies" / "front_gaps.py"
FG = load_script(SCRIPT, "front_gaps_study")

# per level: (spec, travel, ½u²) of the family; at 0.5 veh/s the schedule (g 0.5) is beaten in
# both by g = 1 and lies above the line between g = 1 and g = 0.25
FAMILY = {
    0.1: [("schedule g=0.25 cv=1", 10.2, 3.0), ("schedule g=0.5 cv=1", 10.0, 4.0), ("schedule g=1 cv=1", 9.9, 5.0)],
    0.5: [("schedule g=0.25 cv=1", 10.0, 3.0), ("schedule g=0.5 cv=1", 9.9, 4.5), ("schedule g=1 cv=1", 9.8, 4.0)],
}  # fmt: skip
# the points: P between the front's points, Q faster than any schedule, R only at 0.1
POINTS = {
    0.1: [("P", 10.1, 3.3), ("Q", 9.0, 3.0), ("R", 10.0, 3.6)],
    0.5: [("P", 9.9, 3.15), ("Q", 9.8, 4.4)],
}


def _table(spec_rows: dict, seeds=(100, 101), shift=None) -> pd.DataFrame:
    """The rows at each seed; ``shift`` {seed: d} adds d to every ½u² of that seed."""
    rows = []
    for rate, specs in spec_rows.items():
        for seed in seeds:
            for spec, t, u in specs:
                rows.append({"spec": spec, "rate_vps": rate, "cav_share": 1.0, "seed": seed,
                             "travel_time_s_mean": t, "half_u2_mean": u + (shift or {}).get(seed, 0.0),
                             "fuel_ml_mean": 12.0, "infeasible_total": 0, "breaches": 0, "collisions": 0})  # fmt: skip
    return pd.DataFrame(rows)


def test_each_point_against_the_other_studys_front():
    out = FG.gaps(_table(FAMILY), _table(POINTS))
    assert out["front"]["0.1"] == ["schedule g=0.25 cv=1", "schedule g=0.5 cv=1", "schedule g=1 cv=1"]
    assert out["front"]["0.5"] == ["schedule g=0.25 cv=1", "schedule g=1 cv=1"]  # g 0.5 beaten
    g = out["gap_pct"]
    # P at 0.1: the front at 10.1 s is 3.5 (between 4.0 at 10.0 and 3.0 at 10.2): 3.3 is -5.71 %
    assert g["P"]["0.1"] == pytest.approx(-5.71) and g["P"]["0.5"] == pytest.approx(-10.0)
    assert g["Q"]["0.1"] is None  # 9.0 s: faster than the front by more than 0.2 %
    assert g["Q"]["0.5"] == pytest.approx(10.0)  # at the front's end, 4.0
    assert g["R"] == {"0.1": pytest.approx(-10.0), "0.5": None}  # no runs at 0.5
    # the family's own schedule: on its front at 0.1, 4.5 against the front's 3.5 at 0.5
    assert g[FG.ITSELF] == {"0.1": 0.0, "0.5": pytest.approx(28.57)}
    assert out["gap_pct_mean_over_levels"] == {"P": pytest.approx(-7.86, abs=0.01), "Q": None, "R": None,
                                               FG.ITSELF: pytest.approx(14.29, abs=0.01)}  # fmt: skip
    # pooled over both levels: the family's points (9.85, 4.5), (9.95, 4.25), (10.1, 3.0), all on
    # the front; P's runs (10.0 s, 3.225) against 3.833 there, R's (10.0, 3.6), Q's 9.4 s outside
    assert out["pooled_gap_pct"] == {"P": pytest.approx(-15.87, abs=0.01), "Q": None,
                                     "R": pytest.approx(-6.09, abs=0.01), FG.ITSELF: 0.0}  # fmt: skip


def test_only_the_named_points_and_runs_off_the_familys_grid_refused():
    out = FG.gaps(_table(FAMILY), _table(POINTS), ["P"])
    assert list(out["gap_pct"]) == ["P", FG.ITSELF]
    with pytest.raises(ValueError, match="no runs of 'S'"):
        FG.gaps(_table(FAMILY), _table(POINTS), ["S"])
    with pytest.raises(ValueError, match="runs the family does not have"):
        FG.gaps(_table(FAMILY), _table(POINTS, seeds=(100, 105)))


def test_leaving_a_seed_out_gives_the_range_of_each_gap():
    # seed 101's ½u² of P +0.35 above seed 100's: P's means are (3.3, 3.65) at 0.1 and the
    # gap with one seed left out is that seed's alone
    family = _table(FAMILY)
    points = _table({0.1: POINTS[0.1][:1], 0.5: POINTS[0.5][:1]}, shift={101: 0.35})
    out = FG.leave_one_seed_out(family, points)
    assert out["seeds_left_out"] == [100, 101]
    p = out["loo"]["P"]
    assert p["0.1"] == [pytest.approx(-5.71), pytest.approx(4.29)]  # 3.65 against 3.5 (seed 100 out)
    assert p["0.5"] == [pytest.approx(-10.0), pytest.approx(0.0)]
    assert p["mean"] == [pytest.approx(-7.86, abs=0.01), pytest.approx(2.14, abs=0.01)]
    assert p["pooled"] == [pytest.approx(-15.87, abs=0.01), pytest.approx(-6.74, abs=0.01)]
    with pytest.raises(ValueError, match="two seeds"):
        FG.leave_one_seed_out(_table(FAMILY, seeds=(100,)), _table(POINTS, seeds=(100,)))


def test_the_cli_prints_one_json_line_and_refuses_bad_input(tmp_path):
    fam, pts = tmp_path / "fam", tmp_path / "pts"
    fam.mkdir(), pts.mkdir()
    _table(FAMILY).to_csv(fam / "runs.csv", index=False)
    _table(POINTS).to_csv(pts / "runs.csv", index=False)
    p = subprocess.run([sys.executable, str(SCRIPT), str(fam), str(pts), "--leave-one-seed-out"],
                       capture_output=True, text=True)  # fmt: skip
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout.strip().splitlines()[-1])
    assert out["gap_pct"]["P"]["0.1"] == pytest.approx(-5.71) and out["loo"]["P"]["0.1"] == [-5.71, -5.71]
    assert "+28.57" in p.stdout
    for args, msg in (
        ([str(fam), str(tmp_path / "x")], "no such file"),
        ([str(fam), str(pts), "--specs", "S"], "no runs of 'S'"),
    ):
        p = subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True)
        assert p.returncode == 2 and msg in p.stderr and "Traceback" not in p.stderr
