"""`cavmerge sweep`, `table` and `plot` end to end on real SUMO (cells of 3 vehicles).

The local sweep (2 rates x 2 controllers x 2 seeds, 2 worker processes) is the
reference: the Ray backend and a SIGKILLed-then-resumed sweep must give the same rows
and values (timing columns aside).
"""

import contextlib
import csv
import dataclasses
import functools
import io
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest

from cavmerge import cli
from cavmerge.config import parse_scenario
from cavmerge.study import sweep as sweep_mod
from cavmerge.study.sweep import TIMING_COLUMNS, CellTask, load_sweep, run_cell

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "scenarios" / "tiny.toml"

SWEEP = """
base = "{base}"
name = "small"

[overrides]
demand.n_vehicles = 3

[grid]
controller = ["aggressive", "conservative"]
seed = [0, 1]

[zip]
demand.rate_main_vps = [0.3, 0.5]
demand.rate_merge_vps = [0.3, 0.5]
"""


def write_sweep(folder: Path, text: str = SWEEP, name: str = "small.toml") -> Path:
    """A sweep file in ``folder`` whose base is tiny.toml, relative to the sweep file."""
    path = folder / name
    path.write_text(text.format(base=os.path.relpath(TINY, folder)))
    return path


def sweep_cli(*args, env=None, check=True, timeout=600, cwd=None):
    p = subprocess.run(
        [sys.executable, "-m", "cavmerge.cli", "sweep", *map(str, args), "--quiet"],
        capture_output=True, text=True, timeout=timeout, env=env, cwd=cwd or tempfile.gettempdir(),
    )  # fmt: skip
    if check:
        assert p.returncode == 0, p.stderr
    return p


def read(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def values(rows):
    """Rows without the timing columns."""
    return [{k: v for k, v in r.items() if k not in TIMING_COLUMNS} for r in rows]


@pytest.fixture(scope="module")
def local_sweep(tmp_path_factory):
    base = tmp_path_factory.mktemp("sweep")
    sweep = write_sweep(base)
    p = sweep_cli(sweep, "--out", base / "out", "--workers", "2")
    return sweep, base / "out", p.stdout


def test_local_sweep_writes_one_row_and_folder_per_cell(local_sweep):
    sweep, out, stdout = local_sweep
    rows = read(out / "cells.csv")
    assert len(rows) == 8 and "8 ok, 0 failed" in stdout
    assert [r["status"] for r in rows] == ["ok"] * 8 and all(r["error"] == "" for r in rows)
    header = list(rows[0])
    assert header[:8] == [
        "cell_id", "controller", "seed", "demand.rate_main_vps", "demand.rate_merge_vps",
        "status", "error", "cell_wall_s",
    ]  # fmt: skip
    assert {"travel_time_s_mean", "half_u2_mean", "fuel_ml_mean", "infeasible_total", "wall_s"} <= set(header)
    # grid order, the zipped rates vary together
    assert [(r["controller"], r["seed"], r["demand.rate_main_vps"]) for r in rows[:3]] == [
        ("aggressive", "0", "0.3"), ("aggressive", "0", "0.5"), ("aggressive", "1", "0.3"),
    ]  # fmt: skip
    assert all(r["demand.rate_main_vps"] == r["demand.rate_merge_vps"] for r in rows)
    assert len({r["cell_id"] for r in rows}) == 8
    for r in rows:
        cell = out / "cells" / r["cell_id"]
        assert {"run.json", "summary.csv", "vehicles.csv", "scenario.toml", "cell.json"} <= {
            f.name for f in cell.iterdir()
        }
        summary = read(cell / "summary.csv")[0]
        assert summary["travel_time_s_mean"] == r["travel_time_s_mean"]
        meta = json.loads((cell / "run.json").read_text())
        assert meta["controller"] == r["controller"] and meta["seed"] == int(r["seed"])
        assert meta["scenario"]["demand"]["n_vehicles"] == 3
        assert meta["scenario"]["demand"]["rate_main_vps"] == float(r["demand.rate_main_vps"])
        assert len(read(cell / "vehicles.csv")) == 3
        # the cell's scenario.toml is the resolved scenario: `cavmerge run` on it repeats the cell
        sc = parse_scenario(tomllib.loads((cell / "scenario.toml").read_text()))
        assert sc.resolved() == meta["scenario"]
    meta = json.loads((out / "sweep.json").read_text())
    # scenarios/ is a link to cavmerge/scenarios: the recorded base is the resolved path
    assert meta["sweep_toml"] == sweep.read_text() and meta["base_scenario"] == str(TINY.resolve())
    assert meta["grid"]["controller"] == ["aggressive", "conservative"]
    assert [c["cell_id"] for c in meta["cells"]] == [r["cell_id"] for r in rows]
    inv = meta["invocations"][0]
    assert inv["backend"] == "local" and inv["workers"] == 2 and "casadi" in inv["versions"]
    assert inv["command"][1:3] == ["sweep", str(sweep)]
    assert not list(out.rglob(".*.tmp"))


def test_rerun_skips_finished_cells(local_sweep):
    sweep, out, _ = local_sweep
    before = (out / "cells.csv").read_text()
    n_before = len(json.loads((out / "sweep.json").read_text())["invocations"])
    # the same sweep, named by another path (relative, from its folder)
    p = sweep_cli(sweep.name, "--out", out, "--resume", cwd=sweep.parent)
    assert "8 cells (8 finished before): 8 ok" in p.stdout
    assert (out / "cells.csv").read_text() == before
    assert len(json.loads((out / "sweep.json").read_text())["invocations"]) == n_before + 1


@pytest.mark.slow
def test_ray_backend_gives_the_same_numbers(local_sweep, tmp_path):
    sweep, out, _ = local_sweep
    sweep_cli(sweep, "--out", tmp_path / "ray", "--backend", "ray", "--workers", "2")
    ray_rows, local_rows = read(tmp_path / "ray" / "cells.csv"), read(out / "cells.csv")
    assert len(ray_rows) == 8
    assert values(ray_rows) == values(local_rows)
    assert json.loads((tmp_path / "ray" / "sweep.json").read_text())["invocations"][0]["backend"] == "ray"


@pytest.mark.slow
def test_sigkilled_sweep_resumes_to_the_uninterrupted_result(local_sweep, tmp_path):
    sweep, reference, _ = local_sweep
    out = tmp_path / "killed"
    proc = subprocess.Popen(
        [sys.executable, "-m", "cavmerge.cli", "sweep", str(sweep), "--out", str(out), "--workers", "1", "--quiet"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True, cwd=tmp_path,
    )  # fmt: skip
    n_rows, deadline = 0, time.monotonic() + 300
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            if (out / "cells.csv").is_file():
                n_rows = len(read(out / "cells.csv"))
                if n_rows >= 1:
                    break
            time.sleep(0.05)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    assert 1 <= n_rows < 8, "the sweep was not caught part-way"
    p = sweep_cli(sweep, "--out", out, "--resume", "--workers", "2")
    assert "8 ok, 0 failed" in p.stdout
    rows = read(out / "cells.csv")
    assert len(rows) == len({r["cell_id"] for r in rows}) == 8
    assert values(rows) == values(read(reference / "cells.csv"))
    assert sorted(d.name for d in (out / "cells").iterdir()) == sorted(r["cell_id"] for r in rows)
    assert all((out / "cells" / r["cell_id"] / "run.json").is_file() for r in rows)
    assert not list(out.rglob(".*.tmp"))


FAIL_SWEEP = """
base = "{base}"

[overrides]
demand.n_vehicles = 3
controller = "moderately-conservative"

[grid]
seed = [0, 1]
"""


BROKEN_TOML = "[demand\n"  # what the failing cell's worker gets instead of its scenario


def fail_seed_1(task: CellTask):
    """A cell runner (picklable: module level) whose cell seed=1 fails inside `run_cell`."""
    if task.cell_id == "seed=1":
        task = dataclasses.replace(task, scenario_toml=BROKEN_TOML)
    return run_cell(task)


@pytest.fixture(scope="module")
def failed_sweep(tmp_path_factory):
    """A 2-cell sweep whose cell seed=1 fails in its worker (injected runner), with steps.csv."""
    base = tmp_path_factory.mktemp("fail")
    sweep = write_sweep(base, FAIL_SWEEP, "fail.toml")
    mp = pytest.MonkeyPatch()
    mp.setattr(sweep_mod, "run_sweep", functools.partial(sweep_mod.run_sweep, cell_runner=fail_seed_1))
    stdout = io.StringIO()
    try:
        with contextlib.redirect_stdout(stdout):
            code = cli.main(["sweep", str(sweep), "--out", str(base / "out"), "--steps", "--quiet"])
    finally:
        mp.undo()
    return sweep, base / "out", (code, stdout.getvalue())


def test_a_failing_cell_is_recorded_and_the_others_finish(failed_sweep):
    _, out, (code, stdout) = failed_sweep
    assert code == 1
    assert "1 ok, 1 failed" in stdout
    rows = {r["cell_id"]: r for r in read(out / "cells.csv")}
    assert rows["seed=0"]["status"] == "ok" and rows["seed=1"]["status"] == "failed"
    assert "TOML" in rows["seed=1"]["error"] and "\n" not in rows["seed=1"]["error"]
    assert rows["seed=1"]["travel_time_s_mean"] == "nan" and rows["seed=1"]["seed"] == "1"
    assert (out / "cells" / "seed=1" / "error.txt").is_file()
    assert not (out / "cells" / "seed=1" / "run.json").exists()
    assert (out / "cells" / "seed=0" / "steps.csv").is_file()


def test_rerun_retries_the_failed_cell(failed_sweep, tmp_path):
    sweep, out, _ = failed_sweep
    import shutil

    again = tmp_path / "again"
    shutil.copytree(out, again)
    p = sweep_cli(sweep, "--out", again, "--steps")
    assert "2 cells (1 finished before): 2 ok, 0 failed" in p.stdout
    rows = read(again / "cells.csv")
    assert [r["status"] for r in rows] == ["ok", "ok"]
    assert not (again / "cells" / "seed=1" / "error.txt").exists()


def test_table_has_the_papers_rows(local_sweep, capsys):
    _, out, _ = local_sweep
    assert cli.main(["table", str(out)]) == 0
    md = (out / "table.md").read_text()
    for row in (
        "Ave. travel time",
        "Ave. ½u²",
        "Ave. fuel consumption",
        "Total infeasibility",
        "… of it from arrival",
        "Breaches",
        "Collisions",
    ):
        assert f"| {row}" in md
    assert "| Item | conservative | aggressive |" in md  # the paper's column order
    table = read(out / "table.csv")
    assert list(table[0]) == ["item", "stat", "conservative", "aggressive"]
    cells = read(out / "cells.csv")
    tt = [float(r["travel_time_s_mean"]) for r in cells if r["controller"] == "aggressive"]
    mean = next(r for r in table if r["item"] == "travel_time" and r["stat"] == "mean")
    assert float(mean["aggressive"]) == pytest.approx(sum(tt) / len(tt))
    n = next(r for r in table if r["item"] == "travel_time" and r["stat"] == "n")
    assert n["conservative"] == "4.0"
    plain = (out / "table.md").read_bytes()
    assert cli.main(["table", str(out), "--by", "demand.rate_main_vps"]) == 0
    assert (out / "table.md").read_bytes() == plain  # a table --by has files of its own
    md = (out / "table_by_demand.rate_main_vps.md").read_text()
    assert "## demand.rate_main_vps = 0.3" in md and "## demand.rate_main_vps = 0.5" in md
    assert cli.main(["table", str(out), "--by", "nope"]) == 2
    assert "--by 'nope'" in capsys.readouterr().err


def test_table_by_two_keys_and_the_throughput_row(local_sweep):
    _, out, _ = local_sweep
    assert cli.main(["table", str(out), "--by", "demand.rate_main_vps,seed"]) == 0
    md = (out / "table_by_demand.rate_main_vps_seed.md").read_text()
    assert "## demand.rate_main_vps = 0.3, seed = 0" in md and "## demand.rate_main_vps = 0.5, seed = 1" in md
    assert "| Throughput through MP [veh/h]" in md
    table = read(out / "table_by_demand.rate_main_vps_seed.csv")
    assert list(table[0])[:4] == ["demand.rate_main_vps", "seed", "item", "stat"]
    cells = read(out / "cells.csv")
    one = next(
        r
        for r in cells
        if r["controller"] == "aggressive" and r["seed"] == "1" and r["demand.rate_main_vps"] == "0.5"
    )
    vehicles = read(out / "cells" / one["cell_id"] / "vehicles.csv")
    arrivals = [float(v["arrival_time_s"]) for v in vehicles]
    crossings = [float(v["mp_time_s"]) for v in vehicles if v["mp_time_s"] not in ("", "nan")]
    want = 3600.0 * len(crossings) / (max(crossings) - min(arrivals))
    row = next(
        r for r in table
        if (r["demand.rate_main_vps"], r["seed"], r["item"], r["stat"]) == ("0.5", "1", "throughput", "mean")
    )  # fmt: skip
    assert float(row["aggressive"]) == pytest.approx(want)


def test_throughput_counts_the_crossings_over_first_arrival_to_last_crossing():
    from cavmerge.study.table import throughput_vph

    assert throughput_vph([0.0, 2.0, 4.0], [10.0, 12.0, float("nan")]) == pytest.approx(3600.0 * 2 / 12.0)
    assert np.isnan(throughput_vph([0.0], [5.0]))  # one crossing: no rate


def test_plot_heatmaps_one_png_per_metric_with_the_points_values(local_sweep, tmp_path):
    from cavmerge.study.plot import HEATMAP_METRICS, heatmap_values
    from cavmerge.study.table import read_cells, with_throughput

    _, out, _ = local_sweep
    assert cli.main(["plot", str(out), "--y", "seed", "--out", str(tmp_path)]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        f"heatmap_{m[0]}.png" for m in HEATMAP_METRICS
    )
    cells, _ = read_cells(out)
    values = heatmap_values(with_throughput(cells, out), "demand.rate_main_vps", "seed")
    assert len(values) == 8 and set(values["runs"]) == {1}
    rows = read(out / "cells.csv")
    one = next(
        r
        for r in rows
        if r["controller"] == "conservative" and r["seed"] == "0" and r["demand.rate_main_vps"] == "0.3"
    )
    got = values[
        (values["controller"] == "conservative")
        & (values["seed"] == 0)
        & (values["demand.rate_main_vps"] == 0.3)
    ]
    assert got["travel_time"].iloc[0] == pytest.approx(float(one["travel_time_s_mean"]))
    assert got["breaches"].iloc[0] == int(one["breaches"]) + int(one["breaches_not_counted"])
    assert cli.main(["plot", str(out), "--y", "nope"]) == 2


def _plotted_lines(monkeypatch):
    """Record, for every figure saved, each axes' y label and its labelled lines' data."""
    from matplotlib.figure import Figure

    saved = {}
    real = Figure.savefig

    def spy(fig, path, *args, **kwargs):
        panels = {}
        for ax in fig.axes:
            lines = {ln.get_label(): ln for ln in ax.get_lines() if not ln.get_label().startswith("_")}
            # errorbar: the label is on the container, the data line is its first line
            lines.update({c.get_label(): c.lines[0] for c in ax.containers if hasattr(c, "has_yerr")})
            panels[ax.get_ylabel()] = {
                k: (list(ln.get_xdata()), list(ln.get_ydata())) for k, ln in lines.items()
            }
        name = Path(path).name  # figures are saved atomically: `.NAME.XXXX.tmp.png`, then renamed
        m = re.fullmatch(r"\.(.+)\.[^.]+\.tmp\.png", name)
        saved[m.group(1) if m else name] = panels
        return real(fig, path, *args, **kwargs)

    monkeypatch.setattr(Figure, "savefig", spy)
    return saved


def test_plot_sweep_and_run_folders(local_sweep, failed_sweep, tmp_path, monkeypatch):
    from matplotlib.image import imread

    from cavmerge.study.plot import SWEEP_METRICS

    _, out, _ = local_sweep
    saved = _plotted_lines(monkeypatch)
    assert cli.main(["plot", str(out), "--out", str(tmp_path / "s")]) == 0
    png = tmp_path / "s" / "metrics_vs_rate_total_vps.png"
    image = imread(png)
    assert image.ndim == 3 and image.shape[0] > 400 and image.shape[1] > 800
    assert len(np.unique(image.reshape(-1, image.shape[2]), axis=0)) > 50  # not a blank canvas
    # every panel plots, per controller, the mean over seeds of cells.csv's column at each total rate
    cells = read(out / "cells.csv")
    panels = saved[png.name]
    for col, label in SWEEP_METRICS:
        for ctrl in ("aggressive", "conservative"):
            by_rate = {}
            for r in cells:
                if r["controller"] == ctrl:
                    rate = float(r["demand.rate_main_vps"]) + float(r["demand.rate_merge_vps"])
                    by_rate.setdefault(rate, []).append(float(r[col]))
            xs, ys = panels[label][ctrl]
            assert xs == pytest.approx(sorted(by_rate)), (col, ctrl)
            assert ys == pytest.approx([np.mean(by_rate[x]) for x in sorted(by_rate)], nan_ok=True), (
                col,
                ctrl,
            )
    assert cli.main(["plot", str(out), "--x", "seed", "--out", str(tmp_path / "s")]) == 0
    assert (tmp_path / "s" / "metrics_vs_seed.png").is_file()
    _, fout, _ = failed_sweep
    cell = fout / "cells" / "seed=0"
    assert cli.main(["plot", str(cell), "--out", str(tmp_path / "r")]) == 0
    for name in ("snapshot.png", "inputs.png", "cbf.png", "theta.png"):
        assert (tmp_path / "r" / name).stat().st_size > 20_000, name
    # the barrier panels plot steps.csv's values of the chosen CAVs against time
    from cavmerge.study.plot import CBF_COLUMNS

    steps = read(cell / "steps.csv")
    for col, label in CBF_COLUMNS:
        lines = saved["cbf.png"][label]
        assert lines, label
        for vid, (xs, ys) in lines.items():
            rows = [r for r in steps if r["vehicle_id"] == vid]
            assert xs == pytest.approx([float(r["time_s"]) for r in rows]), (label, vid)
            assert ys == pytest.approx([float(r[col]) for r in rows], nan_ok=True), (label, vid)
    assert cli.main(["plot", str(out / "cells" / read(out / "cells.csv")[0]["cell_id"])]) == 2  # no steps.csv


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('base = "{base}"\nnope = 1\n', "nope: unknown key"),
        ("[grid]\nseed = [1]\n", "base: is required"),
        ('base = "{base}"\nname = 3\n', "name: must be a string (got 3)"),
        ('base = "{base}"\ngrid = 3\n', "grid: must be a table (got 3)"),
        ('base = "missing.toml"\n', "scenario file not found"),
        ('base = "{base}"\n[grid]\ndemand.rate_mian_vps = [0.1]\n', "demand.rate_mian_vps: unknown key"),
        ('base = "{base}"\n[grid]\ndemand.rate_main_vps = [0.1, 9.0]\n', "rate_main_vps=9.0"),
        ('base = "{base}"\n[grid]\ncontroller = ["conservative", "nope"]\n', "unknown controller 'nope'"),
        ('base = "{base}"\n[grid]\nseed = 3\n', "grid.seed: must be a non-empty list"),
        ('base = "{base}"\n[grid]\nseed = [1, 1]\n', "listed twice"),
        ('base = "{base}"\n[zip]\nseed = [1, 2]\ndemand.cav_share = [1.0]\n', "same length"),
        ('base = "{base}"\n[grid]\nseed = [-1]\n', "seed"),
        ('base = "{base}"\n[grid\n', "not valid TOML"),
    ],
)
def test_bad_sweep_file_exits_2_with_one_line_and_writes_nothing(tmp_path, capsys, text, message):
    sweep = write_sweep(tmp_path, text, "bad.toml")
    assert cli.main(["sweep", str(sweep), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("cavmerge: error: ") and message in err, err
    assert not (tmp_path / "out").exists()


def test_bad_sweep_file_through_the_cli(tmp_path):
    sweep = write_sweep(tmp_path, 'base = "{base}"\n[grid]\nmpc.horizon = [5, 0]\n', "bad.toml")
    p = sweep_cli(sweep, "--out", tmp_path / "out", check=False, timeout=120)
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1, p.stderr
    assert "cell horizon=0" in p.stderr and "mpc.horizon" in p.stderr
    assert not (tmp_path / "out").exists()


def test_a_folder_of_another_sweep_is_refused(local_sweep, tmp_path, capsys):
    _, out, _ = local_sweep
    other = write_sweep(tmp_path, FAIL_SWEEP, "other.toml")
    assert cli.main(["sweep", str(other), "--out", str(out)]) == 2
    assert "holds another sweep" in capsys.readouterr().err
    assert cli.main(["sweep", str(other), "--out", str(tmp_path / "new"), "--resume"]) == 2
    assert "holds no sweep" in capsys.readouterr().err


def test_cell_ids_are_readable_and_deterministic(tmp_path):
    plan = load_sweep(write_sweep(tmp_path))
    again = load_sweep(tmp_path / "small.toml")
    assert [c.cell_id for c in plan.cells] == [c.cell_id for c in again.cells]
    assert plan.cells[0].cell_id == "controller=aggressive__seed=0__rate_main_vps=0.3__rate_merge_vps=0.3"
    assert plan.fingerprint == again.fingerprint


def test_shipped_studies_validate():
    table = load_sweep(ROOT / "scenarios" / "paper_table.toml")
    assert len(table.cells) == 60 and table.grid["seed"] == list(range(10))
    assert table.grid["controller"] == [
        "conservative", "moderately-conservative", "moderately-aggressive", "aggressive", "scheduled", "rl",
    ]  # fmt: skip
    rates = load_sweep(ROOT / "scenarios" / "rate_sweep.toml")
    assert len(rates.cells) == 6 * 5 * 3
    old = load_sweep(ROOT / "scenarios" / "open" / "paper_table.toml")
    assert len(old.cells) == 50 and old.grid["controller"] == [
        c for c in table.grid["controller"] if c != "scheduled"
    ]
    inside = load_sweep(ROOT / "scenarios" / "open" / "paper_table_inside.toml")
    assert len(inside.cells) == 40 and inside.grid["seed"] == list(range(10))
    assert all(c.overrides["mpc.state_barriers"] == "inside" for c in inside.cells)
    for name, over in (
        ("paper_table_entry", {"sequencing": "fifo_entry"}),
        ("paper_table_entry_inside", {"sequencing": "fifo_entry", "mpc.state_barriers": "inside"}),
    ):
        plan = load_sweep(ROOT / "scenarios" / "open" / f"{name}.toml")
        assert len(plan.cells) == 50 and plan.grid["controller"] == old.grid["controller"]
        assert all(c.overrides[k] == v for c in plan.cells for k, v in over.items())
