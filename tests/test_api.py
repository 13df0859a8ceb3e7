"""The pandas tables and the Python API on real runs: the writers give the bytes of the
hand-written formatter they replaced, the API's DataFrames equal the CSVs, `load_sweep`
joins the grid values, `build_table` agrees with numpy, `import cavmerge` stays light."""

import csv
import io
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import cavmerge
from cavmerge import cli
from cavmerge.config import load_scenario
from cavmerge.control.theta import Theta
from cavmerge.controllers import make as make_controller
from cavmerge.cosim.simulation import MergeSimulation
from cavmerge.errors import ConfigError
from cavmerge.io import csv_text, frame
from cavmerge.run.experiment import STEP_COLUMNS, steps_frame, summarise
from cavmerge.run.metrics import SUMMARY_COLUMNS, VEHICLE_COLUMNS, StepTally
from cavmerge.study.sweep import run_sweep
from cavmerge.study.table import build_table, read_cells

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "scenarios" / "tiny.toml"


# ---- the formatter the pandas writers replaced (cavmerge before pandas), as the reference
def _old_fmt(v):
    if isinstance(v, bool | np.bool_):
        return str(int(v))
    if isinstance(v, float | np.floating):
        return "nan" if math.isnan(v) else repr(float(v))
    if isinstance(v, np.integer):
        return str(int(v))
    return str(v)


def _old_csv_text(columns, rows):
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    for r in rows:
        w.writerow([_old_fmt(r[c]) for c in columns])
    return buf.getvalue()


def _old_step_dict(r):
    d = {c: getattr(r, c) for c in STEP_COLUMNS if not c.startswith("theta_")}
    for n in Theta.names():
        d[f"theta_{n}"] = r.theta.get(n, math.nan)
    return d


def test_pandas_writers_give_the_bytes_of_the_old_formatter():
    # the contract-only admission: tiny's seed 2 then has infeasible steps (1s in the flags)
    sc = load_scenario(TINY, {"entry.check": "contract"})
    rows: list = []
    tally = StepTally(sc.mpc.dt_s)
    sim = MergeSimulation(sc, make_controller(sc.controller, sc), seed=2, recorders=[rows.extend, tally.add])
    with sim:
        sim.run_to_end()
    vehicles, summary = summarise(sim, tally, sc.controller, 2, wall_s=1.25)
    assert len(vehicles) == 6 and len(rows) > 300
    assert any(r.infeasible for r in rows) and any(not r.ip_id for r in rows)  # 1s and ""s
    assert csv_text(frame(VEHICLE_COLUMNS, vehicles)) == _old_csv_text(VEHICLE_COLUMNS, vehicles)
    assert csv_text(frame(SUMMARY_COLUMNS, [summary])) == _old_csv_text(SUMMARY_COLUMNS, [summary])
    old_steps = _old_csv_text(STEP_COLUMNS, [_old_step_dict(r) for r in rows])
    assert csv_text(steps_frame(rows)) == old_steps
    assert csv_text(frame(VEHICLE_COLUMNS, [])) == _old_csv_text(VEHICLE_COLUMNS, [])  # header only


@pytest.fixture(scope="module")
def api_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("api") / "run"
    return cavmerge.run_scenario(TINY, controller="aggressive", seed=3, out=out, steps=True)


def test_api_dataframes_equal_the_csvs(api_run):
    run = api_run
    assert run.folder.is_dir() and run.meta["controller"] == "aggressive" and run.meta["seed"] == 3
    again = cavmerge.load_run(run.folder)
    for name in ("vehicles", "summary", "steps"):
        mem, disk = getattr(run, name), getattr(again, name)
        assert list(mem.columns) == list(disk.columns)
        pd.testing.assert_frame_equal(mem, disk, check_dtype=False)
        raw = pd.read_csv(run.folder / f"{name}.csv", dtype=str, keep_default_na=False)
        assert len(raw) == len(mem) > 0
    assert list(run.vehicles.columns) == list(VEHICLE_COLUMNS)
    assert list(run.steps.columns) == list(STEP_COLUMNS)
    assert run.summary_row["n_vehicles"] == 6 and run.summary_row["controller"] == "aggressive"
    # numbers are numbers, flags 0/1, absent ids ""
    assert run.steps["infeasible"].isin([0, 1]).all() and run.steps["x_m"].dtype == float
    assert (run.steps["ip_id"] == "").any()
    per = run.steps.groupby("vehicle_id").size()
    assert (run.vehicles.set_index("vehicle_id")["steps"] == per[run.vehicles["vehicle_id"]]).all()


def test_load_run_refuses_a_folder_that_is_not_a_run(tmp_path):
    with pytest.raises(ConfigError, match=r"no run\.json"):
        cavmerge.load_run(tmp_path)


def test_import_cavmerge_is_light():
    code = (
        "import sys, cavmerge; heavy = {'pandas', 'casadi', 'libsumo', 'torch', 'matplotlib'} & set(sys.modules);"
        "assert not heavy, heavy; assert callable(cavmerge.load_run) and 'cavmerge.api' in sys.modules;"
        "assert 'pandas' not in sys.modules"  # pandas with the first table (issue 28: not for `cavmerge run`)
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env={**os.environ})
    assert p.returncode == 0, p.stderr


SWEEP = """
base = "{base}"
name = "api"
[overrides]
demand.n_vehicles = 3
[grid]
controller = ["aggressive", "conservative"]
demand.rate_main_vps = [0.3, 0.5]
"""


@pytest.fixture(scope="module")
def sweep_dir(tmp_path_factory):
    base = tmp_path_factory.mktemp("sweep")
    (base / "s.toml").write_text(SWEEP.format(base=TINY.as_posix()))
    res = run_sweep(base / "s.toml", base / "out", workers=2, steps=True, quiet=True)
    assert res.n_ok == 4
    return base / "out"


def test_load_sweep_joins_the_grid_values(sweep_dir):
    cells = cavmerge.load_sweep(sweep_dir)
    assert len(cells) == 4 and cells.attrs["sweep"]["name"] == "api"
    assert list(cells.columns[:3]) == ["cell_id", "controller", "demand.rate_main_vps"]
    assert sorted(cells["demand.rate_main_vps"].unique()) == [0.3, 0.5]
    assert set(cells["controller"]) == {"aggressive", "conservative"}
    raw = list(csv.DictReader(open(sweep_dir / "cells.csv", newline="")))
    for r, (_, c) in zip(raw, cells.iterrows(), strict=True):
        assert r["cell_id"] == c["cell_id"] and float(r["travel_time_s_mean"]) == c["travel_time_s_mean"]
    g = cells.groupby("controller")["travel_time_s_mean"].mean()
    want = np.mean([float(r["travel_time_s_mean"]) for r in raw if r["controller"] == "aggressive"])
    assert g["aggressive"] == pytest.approx(want)

    veh = cavmerge.load_sweep(sweep_dir, level="vehicles")
    assert len(veh) == 4 * 3 and {"cell_id", "demand.rate_main_vps", "controller", "seed"} <= set(veh.columns)
    one = cells["cell_id"].iloc[0]
    mine = pd.read_csv(sweep_dir / "cells" / one / "vehicles.csv")
    assert veh[veh["cell_id"] == one]["travel_time_s"].tolist() == mine["travel_time_s"].tolist()
    steps = cavmerge.load_sweep(sweep_dir, level="steps")
    assert steps.groupby("cell_id").size().sum() == len(steps) > 4 * 3 * 10
    with pytest.raises(ConfigError, match="level"):
        cavmerge.load_sweep(sweep_dir, level="nope")
    with pytest.raises(ConfigError, match=r"no cells\.csv"):
        cavmerge.load_sweep(sweep_dir / "cells")


def test_build_table_agrees_with_numpy():
    """Mean, sample std, sum (of the non-NaN values) and n per group and controller, the
    failed cells counted apart and left out, a controller with no ok cell all NaN / 0."""
    rows = [
        ("a", "ok", "0.1", "10.0", "1"), ("a", "ok", "0.1", "12.5", "0"), ("a", "ok", "0.1", "nan", "2"),
        ("a", "failed", "0.1", "nan", "nan"), ("b", "ok", "0.1", "9.0", "0"),
        ("a", "ok", "0.2", "11.0", "0"), ("b", "failed", "0.2", "", ""),
    ]  # fmt: skip
    cells = pd.DataFrame(rows, columns=["controller", "status", "rate", "travel_time_s_mean", "breaches"])
    controllers, table, failed = build_table(cells, by="rate")
    assert controllers == ["a", "b"]
    t = table["a"]
    assert t[("0.1", "travel_time", "mean")] == pytest.approx(np.mean([10.0, 12.5]))
    assert t[("0.1", "travel_time", "std")] == pytest.approx(np.std([10.0, 12.5], ddof=1))
    assert t[("0.1", "travel_time", "n")] == 2 and t[("0.1", "breaches", "sum")] == 3
    assert math.isnan(table["b"][("0.1", "travel_time", "std")])  # one run: no std
    assert (
        math.isnan(table["b"][("0.2", "travel_time", "mean")])
        and table["b"][("0.2", "travel_time", "n")] == 0
    )
    assert math.isnan(table["a"][("0.1", "fuel", "sum")])  # no column, no value: NaN, not 0
    assert failed.loc["0.1"].tolist() == [1, 0] and failed.loc["0.2"].tolist() == [0, 1]


def test_table_cli_on_a_real_sweep(sweep_dir):
    assert cli.main(["table", str(sweep_dir), "--by", "demand.rate_main_vps"]) == 0
    table = pd.read_csv(sweep_dir / "table_by_demand.rate_main_vps.csv")  # --by: files of its own
    cells, _ = read_cells(sweep_dir)
    assert list(table.columns) == ["demand.rate_main_vps", "item", "stat", "conservative", "aggressive"]
    sel = cells[(cells["controller"] == "aggressive") & (cells["demand.rate_main_vps"] == "0.5")]
    row = table[
        (table["demand.rate_main_vps"] == 0.5) & (table["item"] == "fuel") & (table["stat"] == "mean")
    ]
    assert row["aggressive"].iloc[0] == pytest.approx(sel["fuel_ml_mean"].astype(float).mean())
