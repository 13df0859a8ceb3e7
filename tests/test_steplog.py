"""Memory that stays flat with the run: the step rows are streamed, never kept.

* `steplog.StepLog` writes, a batch at a time, the bytes `steps_frame` gives for all the
  rows at once (also when a batch holds only vehicles without θ or solve, or numbers
  that are whole);
* a run keeps no step row: on real SUMO, once it ends, only the last step's rows are
  alive (`MergeSimulation.last_rows`), and the streamed metrics (`metrics.StepTally`)
  equal those of the list functions over every row recorded;
* a `cavmerge run --steps` killed (SIGKILL) or interrupted (SIGINT) part-way leaves no
  steps.csv, no temporary file and no run folder; after the kill, the same command again
  gives the steps.csv of an uninterrupted run.
"""

from __future__ import annotations

import gc
import math
import os
import re
import signal
import subprocess
import sys
import time
import weakref
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from cavmerge.config import load_scenario
from cavmerge.controllers import make as make_controller
from cavmerge.cosim.simulation import MergeSimulation, StepRow
from cavmerge.io import csv_text
from cavmerge.run import metrics
from cavmerge.run.steplog import STEP_COLUMNS, step_log, steps_frame

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "scenarios" / "tiny.toml"
NAN = math.nan


def step_row(vid: str, t: float, **kw) -> StepRow:
    base = dict(
        time_s=t, vehicle_id=vid, road="main", is_cav=True, x_m=1.5, y_m=-2.0, psi_rad=0.1, v_mps=10.0,
        a_mps2=0.5, steer_rad=0.0, s_m=3.0, d_mp_m=50.0, ip_id="", ic_id="", status="Solve_Succeeded",
        infeasible=False, violated="", fallback="", solve_ms=12.25, b_rear=NAN, b_merge=NAN, b_left=2.0,
        b_right=2.5, fuel_sumo_mg=31.5, collisions=0, theta={"alpha_rear": 0.5},
    )  # fmt: skip
    base.update(kw)
    return StepRow(**base)


def test_batches_give_the_bytes_of_the_whole_table(tmp_path):
    steps = [
        [step_row("m0", 0.0), step_row("h1", 0.0, is_cav=False, solve_ms=NAN, theta={}, status="human")],
        # a step of humans only: no θ, no solve time in the whole batch
        [step_row("h1", 0.2, is_cav=False, solve_ms=NAN, theta={}, status="human", steer_rad=NAN)],
        # whole numbers given as ints, an infeasible step with its names, ids of neighbours
        [
            step_row(
                "m0",
                0.4,
                x_m=0,
                s_m=7,
                fuel_sumo_mg=0,
                infeasible=True,
                violated="rear|merge",
                fallback="brake",
                ip_id="h1",
                b_rear=-1e-7,
            )
        ],
        [step_row("m2", 0.6, a_mps2=-1 / 3, b_merge=1e-20, d_mp_m=-0.0, collisions=2)],
    ]
    rows = [r for s in steps for r in s]
    path = tmp_path / "steps.csv"
    with step_log(path, batch_rows=2) as log:
        for s in steps:
            log.add(s)
        assert not path.exists()  # not before the commit
        log.commit()
    assert path.read_text() == csv_text(steps_frame(rows))
    assert path.read_text().splitlines()[0] == ",".join(STEP_COLUMNS)
    assert "\n0.4,m0,main,1,0.0," in path.read_text()  # a whole x_m is a float, as in the table
    assert sorted(p.name for p in tmp_path.iterdir()) == ["steps.csv"]


def test_the_log_is_written_without_pandas_in_the_tables_bytes():
    """`steps_csv_text` (the log's writer: no pandas) gives `csv_text(steps_frame(...))`'s
    bytes also for cells pandas treats specially: text with a comma or a quote, a None
    text, NumPy scalars, infinities, -0.0, tiny and huge floats, a θ given in part."""
    import numpy as np

    from cavmerge.run.steplog import steps_csv_text

    rows = [
        step_row('a,"b', 0.0, violated="rear,merge", fallback=None, v_mps=np.float64(3.25),
                 is_cav=np.bool_(True), collisions=np.int64(3), b_rear=math.inf, b_merge=-math.inf,
                 d_mp_m=-0.0, s_m=1e-300, x_m=1.2345678901234567e21, theta={}),
        step_row("b", 0.2, a_mps2=-1 / 3, theta={"alpha_rear": 0.1, "w_accel": np.float32(0.5)}),
    ]  # fmt: skip
    assert steps_csv_text(rows) == csv_text(steps_frame(rows))
    assert steps_csv_text(rows, header=False) == csv_text(steps_frame(rows), header=False)
    assert steps_csv_text([]) == csv_text(steps_frame([]))


def test_a_log_without_commit_leaves_nothing(tmp_path):
    path = tmp_path / "run" / "steps.csv"
    with pytest.raises(KeyError), step_log(path, batch_rows=1) as log:
        log.add([step_row("m0", 0.0), step_row("m0", 0.2)])
        assert log.table()["time_s"].tolist() == [0.0, 0.2]  # what was written, read back
        raise KeyError("the run failed")
    assert list(tmp_path.iterdir()) == []  # no steps.csv, no temporary file, no folder


def test_a_killed_writer_leaves_nothing(tmp_path):
    """SIGKILL while the file streams: it had no name yet, so nothing is left (Linux)."""
    code = (
        "import os, signal, sys\n"
        "from cavmerge.io import atomic_stream\n"
        "with atomic_stream(sys.argv[1]) as f:\n"
        "    f.write('time_s\\n' * 100000); f.flush()\n"
        "    os.kill(os.getpid(), signal.SIGKILL)\n"
    )
    p = subprocess.run([sys.executable, "-c", code, str(tmp_path / "run" / "steps.csv")], cwd=ROOT)
    assert p.returncode == -signal.SIGKILL
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------- the tally against the list functions
row_values = st.fixed_dictionaries(
    {
        "a": st.floats(-5.0, 4.0),
        "b_rear": st.one_of(st.just(NAN), st.floats(-3.0, 30.0)),
        "b_merge": st.one_of(st.just(NAN), st.floats(-3.0, 3.0)),
        "b_left": st.floats(-1.0, 3.0),
        "b_right": st.one_of(st.just(NAN), st.floats(-1.0, 3.0)),
        "d_step": st.floats(0.0, 3.0),
        "infeasible": st.booleans(),
        "solve_ms": st.one_of(st.just(NAN), st.floats(0.1, 50.0)),
    }
)


@given(values=st.lists(row_values, min_size=1, max_size=40), d0=st.floats(-2.0, 30.0))
def test_the_tally_equals_the_functions_over_the_rows(values, d0):
    rows, d = [], d0
    for k, v in enumerate(values):
        rows.append(
            step_row(
                "m0", round(0.2 * k, 6), a_mps2=v["a"], b_rear=v["b_rear"], b_merge=v["b_merge"],
                b_left=v["b_left"], b_right=v["b_right"], d_mp_m=d, infeasible=v["infeasible"],
                violated="rear" if v["infeasible"] and k % 2 else "", solve_ms=v["solve_ms"],
            )
        )  # fmt: skip
        d -= v["d_step"]
    tally = metrics.StepTally(0.2)
    for r in rows:  # one step at a time, as a run feeds it
        tally.add([r])
    vs = tally.steps_of("m0")

    def same(a: float, b: float) -> bool:
        return (math.isnan(a) and math.isnan(b)) or a == b

    assert same(vs.b_merge_at_mp, metrics.merge_at_mp_since_inside(rows))
    assert same(vs.min_b_rear, metrics._min(metrics.since_inside([r.b_rear for r in rows])))
    margins = [min(r.b_left, r.b_right) for r in rows]
    assert same(vs.min_boundary_margin_m, metrics._min(metrics.since_inside(margins)))
    assert vs.infeasible_at_entry == metrics.infeasible_at_entry(rows)
    assert vs.unsafe_at_entry == {b: metrics.unsafe_at_entry(rows, b) for b in metrics.ENTRY_BARRIERS}
    assert vs.half_u2 == sum(0.5 * r.a_mps2**2 * 0.2 for r in rows)  # the same sum, in the same order
    assert vs.steps == len(rows) and vs.infeasible_steps == sum(r.infeasible for r in rows)
    assert list(vs.solve_ms) == [r.solve_ms for r in rows if not math.isnan(r.solve_ms)]


# ---------------------------------------------------------------- real SUMO
def test_a_run_keeps_only_the_last_steps_rows(tmp_path):
    sc = load_scenario(TINY)
    every: list[tuple[str, float]] = []  # (vehicle, time) of every row, from last_rows
    alive: list[weakref.ref[StepRow]] = []
    tally = metrics.StepTally(sc.mpc.dt_s)
    path = tmp_path / "steps.csv"
    with step_log(path, batch_rows=50) as log:
        sim = MergeSimulation(
            sc, make_controller("aggressive", sc), seed=3,
            recorders=[tally.add, log.add, lambda rows: alive.extend(weakref.ref(r) for r in rows)],
        )  # fmt: skip
        with sim:
            while not sim.done:
                t = round(sim.time_s, 6)
                sim.step()
                assert all(r.time_s == t for r in sim.last_rows)  # the rows of this step
                ids = [r.vehicle_id for r in sim.last_rows]
                assert len(ids) == len(set(ids)) == len(sim.last_rows)  # one row per vehicle
                every.extend((r.vehicle_id, r.time_s) for r in sim.last_rows)
        log.commit()
    gc.collect()
    kept = [ref() for ref in alive if ref() is not None]
    assert len(alive) == len(every) > 300
    assert kept and all(any(r is last for last in sim.last_rows) for r in kept)  # nothing else is held
    # what was streamed is every row, in order; the streamed metrics are those of the rows
    table = log.table()
    assert list(zip(table["vehicle_id"], table["time_s"], strict=True)) == every
    want = metrics.vehicle_metrics(sim.finished, _rows_of(table), sc.mpc.dt_s)
    got = tally.vehicle_metrics(sim.finished)
    for w, g in zip(want, got, strict=True):
        assert set(w) == set(g)
        for k in w:
            assert w[k] == g[k] or (isinstance(w[k], float) and math.isnan(w[k]) and math.isnan(g[k])), k


def _rows_of(table):
    """Step rows (the fields the metrics read) back from a steps table."""
    from types import SimpleNamespace

    keep = [c for c in table.columns if not c.startswith("theta_")]
    return [
        SimpleNamespace(**dict(zip(keep, vals, strict=True))) for vals in table[keep].itertuples(index=False)
    ]


def _cli(args: list[str], cwd: Path, tmpdir: Path) -> subprocess.Popen:
    """``cavmerge ARGS`` in ``cwd`` with its own temp dir, SIGINT at its default (a terminal's)."""
    env = {**os.environ, "TMPDIR": str(tmpdir), "PYTHONPATH": str(ROOT)}
    return subprocess.Popen(
        [sys.executable, "-m", "cavmerge.cli", *args], cwd=cwd, env=env, stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )  # fmt: skip


N_LONG = 40  # vehicles: a run long enough to be stopped part-way (tiny's 6 take < 1 s)


@pytest.fixture(scope="module")
def long_run(tiny_with_vehicles) -> list[str]:
    """``cavmerge run`` of tiny.toml with N_LONG vehicles, seed 3, writing steps.csv."""
    return ["run", str(tiny_with_vehicles(N_LONG)), "--out", "out", "--steps", "--seed", "3"]


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory, long_run) -> Path:
    """The steps.csv of the run, uninterrupted."""
    cwd = tmp_path_factory.mktemp("reference")
    proc = _cli([*long_run, "--quiet"], cwd, cwd)
    assert proc.wait(timeout=900) == 0, proc.stderr.read().decode()[-500:]  # type: ignore[union-attr]
    return cwd / "out" / "steps.csv"


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGINT], ids=["SIGKILL", "SIGINT"])
def test_a_run_stopped_while_streaming_leaves_no_steps_csv(uninterrupted, long_run, tmp_path, sig):
    work, tmpdir = tmp_path / "cwd", tmp_path / "tmp"
    work.mkdir()
    tmpdir.mkdir()
    proc = _cli(long_run, work, tmpdir)
    err = b""
    deadline = time.monotonic() + 600
    os.set_blocking(proc.stderr.fileno(), False)  # type: ignore[union-attr]
    # part-way through the vehicles (far from the end, where the simulation closes and
    # removes its scratch folder before the run folder is written)
    while not re.findall(rb"vehicles:.*\b([2-9]|1[0-9])/%d" % N_LONG, err):
        assert proc.poll() is None and time.monotonic() < deadline, err.decode()[-500:]
        err += proc.stderr.read() or b""  # type: ignore[union-attr]
        time.sleep(0.05)
    proc.send_signal(sig)
    rc = proc.wait(timeout=120)
    assert rc == (130 if sig == signal.SIGINT else -signal.SIGKILL)
    assert sorted(work.iterdir()) == []  # no run folder: no steps.csv, no temporary file
    scratch = [p.name for p in tmpdir.iterdir()]
    if sig == signal.SIGINT:
        assert scratch == []
        return
    # a SIGKILL leaves the process's scratch folder (SUMO's inputs) until the next command
    assert len(scratch) == 1 and scratch[0].startswith(f"cavmerge_run_{proc.pid}-"), scratch
    again = _cli([*long_run, "--quiet"], work, tmpdir)  # the same command again
    assert again.wait(timeout=900) == 0, again.stderr.read().decode()[-500:]  # type: ignore[union-attr]
    assert sorted(p.name for p in (work / "out").iterdir()) == [
        "run.json", "scenario.toml", "steps.csv", "summary.csv", "vehicles.csv",
    ]  # fmt: skip
    assert _without_timing(work / "out" / "steps.csv") == _without_timing(uninterrupted)
    assert sorted(tmpdir.iterdir()) == []


def _without_timing(path: Path) -> list[list[str]]:
    lines = [line.split(",") for line in path.read_text().splitlines()]
    k = lines[0].index("solve_ms")
    return [[*line[:k], *line[k + 1 :]] for line in lines]
