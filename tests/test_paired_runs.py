"""studies/paired_runs.py: two controllers of one headroom study compared run by run, on a
made-up runs table whose differences are known (a fast unit test of the arithmetic; the
study's own tables come from real runs in tests/test_headroom.py)."""

import json
import math
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

from tests.scripts import load_script

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "studies" / "paired_runs.py"
PR = load_script(SCRIPT, "paired_runs_study")


def _runs() -> pd.DataFrame:
    rows = []
    # B is A with ½u² +10 % on seed 100 and +20 % on seed 101 (per-seed means 10 and 20),
    # fuel +1 % everywhere, travel equal; one run of A has no partner in B
    for rate in (0.1, 0.5):
        for seed, up in ((100, 1.1), (101, 1.2)):
            base = {"rate_vps": rate, "cav_share": 1.0, "seed": seed, "travel_time_s_mean": 10.0 + rate}
            rows.append(
                {**base, "spec": "A", "half_u2_mean": 4.0, "fuel_ml_mean": 12.0, "infeasible_total": 0}
            )
            rows.append(
                {
                    **base,
                    "spec": "B",
                    "half_u2_mean": 4.0 * up,
                    "fuel_ml_mean": 12.12,
                    "infeasible_total": int(rate == 0.5),
                }
            )
    rows.append({"spec": "A", "rate_vps": 0.3, "cav_share": 1.0, "seed": 100, "travel_time_s_mean": 11.0,
                 "half_u2_mean": 9.0, "fuel_ml_mean": 13.0, "infeasible_total": 7})  # fmt: skip
    return pd.DataFrame(rows)


def test_the_differences_and_their_standard_error_over_the_seeds():
    out = PR.compare(_runs(), "A", "B")
    assert out["runs"] == 4 and out["seeds"] == [100, 101]  # the unpaired run is left out
    h = out["half_u2_mean"]
    assert h["diff_pct"] == pytest.approx(15.0)
    # per-seed means 10 and 20: sample std 7.07, / sqrt(2) = 5
    assert h["se_pct"] == pytest.approx(5.0) and h["z"] == pytest.approx(3.0)
    assert h["by_rate_pct"] == {"0.1": pytest.approx(15.0), "0.5": pytest.approx(15.0)}
    assert out["fuel_ml_mean"]["diff_pct"] == pytest.approx(1.0) and out["fuel_ml_mean"]["se_pct"] == 0.0
    assert out["fuel_ml_mean"]["z"] is None  # no spread: no z
    assert out["travel_time_s_mean"]["diff_pct"] == 0.0
    assert out["infeasible"] == {"A": 0, "B": 2}  # over the paired runs only


def test_per_level_spread_and_the_odds_of_a_travel_time_band():
    runs = _runs()
    # B's travel time at 0.5 veh/s: -1 % on seed 100, +3 % on seed 101 (mean +1, run sd 2.83)
    for seed, f in ((100, 0.99), (101, 1.03)):
        at = (runs.spec == "B") & (runs.rate_vps == 0.5) & (runs.seed == seed)
        runs.loc[at, "travel_time_s_mean"] *= f
    out = PR.compare(runs, "A", "B", band=0.5, grid_runs=8)
    lv = out["travel_time_s_mean"]["levels"]
    assert lv["0.1"] == {"mean_pct": 0.0, "se_pct": 0.0, "run_sd_pct": 0.0, "runs": 2, "grid_se_pct": 0.0,
                         "p_in_band_if_equal": 1.0}  # fmt: skip
    sd = math.sqrt(8.0)  # the two runs' differences -1 and +3
    assert lv["0.5"]["mean_pct"] == pytest.approx(1.0)
    assert lv["0.5"]["run_sd_pct"] == pytest.approx(sd, abs=1e-3)
    assert lv["0.5"]["se_pct"] == pytest.approx(2.0)  # per-seed means -1, +3: sd 2.83 / sqrt(2)
    assert lv["0.5"]["grid_se_pct"] == pytest.approx(1.0, abs=1e-3)  # 2.83 / sqrt(8)
    assert lv["0.5"]["p_in_band_if_equal"] == pytest.approx(0.383, abs=1e-3)  # P(|Z| < 0.5)
    assert "p_in_band_if_equal" not in out["half_u2_mean"]["levels"]["0.5"]  # travel time only
    assert out["half_u2_mean"]["levels"]["0.1"]["se_pct"] == pytest.approx(5.0)
    assert out["band_pct"] == 0.5 and out["grid_runs"] == 8


def test_no_common_run_is_an_error():
    runs = _runs()
    runs.loc[runs.spec == "B", "seed"] = 105
    with pytest.raises(ValueError, match="no run in common"):
        PR.compare(runs, "A", "B")


def test_the_cli_prints_one_json_line_and_refuses_bad_input(tmp_path):
    _runs().to_csv(tmp_path / "runs.csv", index=False)
    p = subprocess.run([sys.executable, str(SCRIPT), str(tmp_path), "A", "B"], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout.strip().splitlines()[-1])
    assert math.isclose(out["half_u2_mean"]["diff_pct"], 15.0)
    for args, msg in (
        ([str(tmp_path), "A", "C"], "no runs of 'C'"),
        ([str(tmp_path / "x"), "A", "B"], "no such file"),
        ([str(tmp_path), "A", "B", "--band", "-1"], "--band: -1.0"),
        ([str(tmp_path), "A", "B", "--grid-runs", "0"], "--grid-runs: 0"),
    ):
        p = subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True)
        assert p.returncode == 2 and msg in p.stderr and "Traceback" not in p.stderr
