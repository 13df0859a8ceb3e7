"""One evaluation runner: runs of a scenario for controllers x seeds in worker processes, one table.

    from cavmerge.study.evaluation import evaluate

    df = evaluate("paper", ["conservative", "scheduled"], seeds=range(100, 103), workers=2)
    df.groupby("controller")[["travel_time_s_mean", "infeasible_total"]].mean()

``controllers`` are registry names, controller objects (anything with ``name`` and
``thetas(views)``), or factories ``f(scenario) -> Controller`` (called in the worker with
the scenario of the run); a factory may also return a `Setup` (the controller, the MPC to
solve with, extra columns read after the run). Objects and factories travel to the
workers by pickle, so they must be defined at module level (a class, a function, a
``functools.partial`` of one). Given as a mapping ``{label: controller}``, the labels name
the rows; given as a list, a name or the object's ``name`` does. `evaluate_cases` runs any
list of `Case`s (a controller and a seed on a scenario with overrides, the row's own
columns) in one pool: a grid over scenario keys, or what a resumed study still needs.

The table has a row per (controller, seed), controllers in the order given and seeds
within each: ``controller`` (the label), ``seed``, the run's `metrics.SUMMARY_COLUMNS` and
a `Setup`'s extra columns. Every run is `experiment.run_scenario` in a temporary folder,
removed after it (nothing is written elsewhere).

The worker pool is also the sweep's (`cavmerge.study.sweep`, backend ``local``): libsumo runs one
simulation per process, so every run goes to a worker *process* of a ``spawn``
`ProcessPoolExecutor` (at most ``workers`` in flight; a worker runs its runs one after
another, the MPC built once per process and its warm starts reset at every start), with
one BLAS/OpenMP/torch thread each (`limit_threads`). A Ctrl-C stops the workers
(SIGKILL) and is raised; ``check`` (called every half second while runs are in flight)
may raise to stop them the same way (training's deferred Ctrl-C).
``workers=0`` runs everything in this process, one run after another.
"""

from __future__ import annotations

import contextlib
import logging
import math
import multiprocessing
import os
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import pandas as pd

import cavmerge.rl  # noqa: F401  (registers controller rl; no torch until one is built)
from cavmerge.errors import ConfigError
from cavmerge.interrupts import deferred_sigint
from cavmerge.io import temporary_dir

if TYPE_CHECKING:
    from cavmerge.config import Scenario
    from cavmerge.control.mpc import MPC
    from cavmerge.controllers import Controller

log = logging.getLogger(__name__)

THREAD_ENV = {
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "NUMEXPR_NUM_THREADS": "1",
    "VECLIB_MAXIMUM_THREADS": "1",
}
CHECK_EVERY_S = 0.5  # [s] how often ``check`` is called while runs are in flight


@dataclass
class Setup:
    """What a controller factory may return instead of a bare controller.

    ``controller``: a registry name or a controller object; ``mpc``: the MPC-CBF to solve
    with (default: the scenario's); ``columns``: called after the run, its items are
    extra columns of the run's row (e.g. counts an instrumented MPC kept)."""

    controller: str | Controller
    mpc: MPC | None = None
    columns: Callable[[], Mapping[str, Any]] | None = None


# a registry name, a controller object, or a factory ``f(scenario) -> Controller | Setup``
ControllerSpec = Any


@dataclass(frozen=True)
class CellTask:
    """What a worker needs to run one run (picklable): a sweep's cell or an evaluation's run."""

    cell_id: str
    scenario_toml: str  # the fully resolved scenario
    steps: bool
    command: list[str] | None
    controller: ControllerSpec = None  # None: the scenario's own (a sweep's cells)
    seed: int | None = None  # None: the scenario's
    files: bool = True  # send the run folder's files back (a sweep); else the summary only


@dataclass(frozen=True)
class CellOutcome:
    """What a worker sends back: the run folder's files and summary, or the error."""

    cell_id: str
    ok: bool
    error: str  # one line ('' when ok)
    files: dict[str, str]  # file name -> text (run folder, or error.txt)
    wall_s: float  # wall time of the run in its worker [s]
    summary: dict[str, Any] = field(default_factory=dict)  # the run's summary and a Setup's columns


# ------------------------------------------------------------------- the worker
def limit_threads() -> None:
    """One BLAS/OpenMP/torch thread in this process.

    The `THREAD_ENV` variables are set for libraries loaded from now on (torch reads
    ``OMP_NUM_THREADS`` when it is imported: one intra-op thread); a torch that is
    already imported gets ``torch.set_num_threads(1)``. torch is not imported here just
    for that: it costs ~2 s per worker process and the baseline controllers never use it.
    """
    for k, v in THREAD_ENV.items():
        os.environ.setdefault(k, v)
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(1)


def one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or "(no message)"
    return f"{type(exc).__name__}: {text}"[:500]


def _setup(spec: ControllerSpec, sc: Scenario) -> Setup:
    """The run's `Setup` from a name, an object or a factory (called here, in the worker)."""
    if isinstance(spec, str) or hasattr(spec, "thetas"):
        return Setup(spec)
    made = spec(sc)
    return made if isinstance(made, Setup) else Setup(made)


def run_cell(task: CellTask) -> CellOutcome:
    """Run one run in a temporary folder (in a worker process); never raises.

    A failed run is data: any exception of the run is caught here, whatever its type,
    and sent back as a one-line error plus the traceback (``error.txt``).
    """
    from cavmerge.config import load_scenario
    from cavmerge.run.experiment import run_scenario

    limit_threads()
    t0 = time.perf_counter()
    try:
        with temporary_dir("cavmerge_cell_") as tmp:
            scen = Path(tmp) / "scenario.toml"
            scen.write_text(task.scenario_toml)
            out = Path(tmp) / "run"
            if task.controller is None:  # the scenario's own controller; its file goes in the folder
                setup, scenario = Setup(None), scen  # type: ignore[arg-type]
            else:
                scenario = load_scenario(scen)
                setup = _setup(task.controller, scenario)
            res = run_scenario(
                scenario, setup.controller, task.seed, out, steps=task.steps, quiet=True,
                command=task.command, mpc=setup.mpc,
            )  # fmt: skip
            files = (
                {f.name: f.read_text() for f in sorted(out.iterdir()) if f.is_file()} if task.files else {}
            )
        summary = {**res.summary, **(setup.columns() if setup.columns is not None else {})}
        return CellOutcome(task.cell_id, True, "", files, time.perf_counter() - t0, summary)
    except Exception as exc:  # a failed run is data: recorded, never swallowed
        return CellOutcome(
            task.cell_id,
            False,
            one_line(exc),
            {"error.txt": traceback.format_exc()},
            time.perf_counter() - t0,
        )


def _pool_initializer() -> None:
    # Ctrl-C is the driver's to handle: it stops the workers (see `run_pool`)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    limit_threads()
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")


# --------------------------------------------------------------------- the pool
@contextlib.contextmanager
def thread_env() -> Iterator[None]:
    """Set `THREAD_ENV` in this process's environment (inherited by the workers it starts)."""
    saved = {k: os.environ.get(k) for k in THREAD_ENV}
    os.environ.update(THREAD_ENV)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


@contextlib.contextmanager
def _workers_ignore_sigint() -> Iterator[None]:
    """SIGINT ignored while worker processes are started: they inherit it through ``exec``,
    so a Ctrl-C (sent to the whole process group) cannot hit one while it imports, before
    `_pool_initializer` runs. The driver ignores it only for these few milliseconds."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)


T = TypeVar("T")
R = TypeVar("R")


def run_pool(
    tasks: Sequence[T],
    runner: Callable[[T], R],
    workers: int,
    on_done: Callable[[T, R], None],
    died: Callable[[T, BaseException], R],
    check: Callable[[], None] | None = None,
) -> None:
    """``runner(task)`` for every task in a spawn process pool, at most ``workers`` in flight;
    ``on_done(task, result)`` in this process as each ends (in the order they end). A
    worker that dies fails its task and those in flight with it (``died(task, exc)``); the
    rest run in a new pool. An exception here (a Ctrl-C, or one ``check`` raised) kills
    this pool's workers and is raised."""
    pending = list(reversed(tasks))
    ctx = multiprocessing.get_context("spawn")
    while pending:
        before = set(multiprocessing.active_children())
        with thread_env():
            pool = ProcessPoolExecutor(workers, mp_context=ctx, initializer=_pool_initializer)
        inflight: dict[Future[R], T] = {}
        try:
            broken = False
            while (pending or inflight) and not broken:
                while pending and len(inflight) < workers:
                    t = pending.pop()
                    with _workers_ignore_sigint():  # a submit may start a worker process
                        inflight[pool.submit(runner, t)] = t
                done, _ = wait(inflight, timeout=None if check is None else CHECK_EVERY_S,
                               return_when=FIRST_COMPLETED)  # fmt: skip
                if check is not None:
                    check()
                for fut in done:
                    t = inflight.pop(fut)
                    try:
                        result = fut.result()
                    except BrokenProcessPool as exc:
                        broken = True
                        result = died(t, exc)
                    on_done(t, result)
            for fut, t in list(inflight.items()):  # the pool broke: these died with it
                try:
                    result = fut.result()
                except BrokenProcessPool as exc:
                    result = died(t, exc)
                inflight.pop(fut)
                on_done(t, result)
            # a Ctrl-C while the idle workers exit is raised once they have: an interrupted
            # `Thread.join` (CPython 3.11, bpo-45274) marks the pool's manager thread ended
            # while it runs, and it then outlives the exit holding the pool's semaphores
            # (the resource tracker warns about them)
            with deferred_sigint():
                pool.shutdown(wait=True)
        except BaseException:  # interrupted (Ctrl-C): stop this pool's workers, keep what is done
            # SIGKILL, not SIGTERM: a worker inside a run records SIGTERM and would stop only
            # at its next step boundary (`cavmerge.interrupts`), and may then wait for more
            # work; the tasks in flight are abandoned either way (a killed run's scratch
            # folder goes at the next `io.temporary_dir`)
            with deferred_sigint(raise_pending=False):  # (a second Ctrl-C cannot cut this short)
                for proc in set(multiprocessing.active_children()) - before:
                    proc.kill()
                    proc.join(timeout=10)
                    _remove_scratch_of(proc.pid)
                # then join the pool's own thread and queues: an abandoned pool leaves its
                # semaphores to the resource tracker, which warns about them at exit
                pool.shutdown(wait=True, cancel_futures=True)
            raise


def _remove_scratch_of(pid: int | None) -> None:
    """A killed worker's scratch folders (`io.temporary_dir`: ``cavmerge_<what>_<pid>-*``)."""
    import glob
    import shutil
    import tempfile

    if pid is not None:
        for path in glob.glob(os.path.join(tempfile.gettempdir(), f"cavmerge_*_{pid}-*")):
            shutil.rmtree(path, ignore_errors=True)


def died(task: CellTask, exc: BaseException) -> CellOutcome:
    """The outcome of a run whose worker process died."""
    msg = f"a worker process died while this run was in flight ({one_line(exc)}); run it again to retry it"
    return CellOutcome(task.cell_id, False, msg, {"error.txt": msg + "\n"}, math.nan)


def run_cells(
    tasks: Sequence[CellTask],
    workers: int,
    on_done: Callable[[CellOutcome], None],
    runner: Callable[[CellTask], CellOutcome] | None = None,
    check: Callable[[], None] | None = None,
    died: Callable[[CellTask, BaseException], CellOutcome] = died,
) -> None:
    """Every task through ``runner`` (default `run_cell`): in the pool, or in this process
    with ``workers=0``; ``on_done(outcome)`` as each ends (``died``: the outcome of a task
    whose worker died)."""
    run = runner or run_cell
    if workers == 0:
        for t in tasks:
            if check is not None:
                check()
            on_done(run(t))
        return
    run_pool(tasks, run, workers, lambda _t, outcome: on_done(outcome), died, check)


# ------------------------------------------------------------------- evaluate
def _labelled(specs: Sequence[ControllerSpec] | Mapping[str, ControllerSpec]) -> dict[str, ControllerSpec]:
    """``{label: controller}``; a list's labels are the names (a name, or the object's ``name``)."""
    from cavmerge import controllers as registry

    if isinstance(specs, Mapping):
        out = dict(specs)
    else:
        out = {}
        for spec in specs:
            label = spec if isinstance(spec, str) else getattr(spec, "name", None)
            if not isinstance(label, str):
                raise TypeError(f"evaluate: {spec!r} has no name; give {{label: controller}} instead")
            if label in out:
                raise ValueError(f"evaluate: the controller {label!r} is given twice; label them")
            out[label] = spec
    if not out:
        raise ValueError("evaluate: no controllers given")
    for label, spec in out.items():
        if isinstance(spec, str):
            registry.check_name(spec, f"evaluate: controller {label!r}")
    return out


def _scenario_text(scenario: str | Path | Scenario, overrides: Mapping[str, Any] | None) -> str:
    """The scenario, resolved, as the TOML text its workers read (checked to read back equal)."""
    from cavmerge import scenarios as packaged
    from cavmerge.config import Scenario, load_scenario, parse_scenario
    from cavmerge.io import toml_text

    if isinstance(scenario, Scenario):
        if overrides:
            raise TypeError(
                "evaluate: overrides go with a scenario file; apply them to the Scenario yourself"
            )
        sc = scenario
    else:
        sc = load_scenario(packaged.resolve(scenario), dict(overrides or {}))
    import tomllib

    text = toml_text(sc.resolved())
    if parse_scenario(tomllib.loads(text), source=f"evaluate: {sc.name}") != sc:
        raise ConfigError(f"evaluate: the scenario {sc.name} cannot be written back to TOML exactly")
    return text


@dataclass(frozen=True)
class Case:
    """One run of `evaluate_cases`: a controller and a seed on a scenario (a file, a packaged
    name or a `Scenario`; ``overrides``: dotted keys applied to the file), the row's label
    (default: the controller's name) and columns of its own (e.g. the point of a grid)."""

    controller: ControllerSpec
    seed: int
    scenario: str | Path | Scenario = "paper"
    overrides: Mapping[str, Any] = field(default_factory=dict)
    label: str | None = None
    columns: Mapping[str, Any] = field(default_factory=dict)


def evaluate(
    scenario: str | Path | Scenario,
    controllers: Sequence[ControllerSpec] | Mapping[str, ControllerSpec],
    seeds: Iterable[int],
    *,
    overrides: Mapping[str, Any] | None = None,
    workers: int = 1,
    on_row: Callable[[dict[str, Any]], None] | None = None,
    check: Callable[[], None] | None = None,
) -> pd.DataFrame:
    """Run ``scenario`` (a file, a packaged name such as ``"paper"``, or a `Scenario`; with
    ``overrides``: dotted keys applied to the file) for every controller and seed; the table
    of the module doc. ``workers``: runs in flight at once (0: in this process);
    ``on_row(row)``: called with each run's row as it ends; ``check``: see the module doc.
    A failed run raises `EvaluationError` (its traceback in the notes) once the others
    in flight have ended."""
    labelled = _labelled(controllers)
    cases = [
        Case(spec, int(s), scenario, dict(overrides or {}), label)
        for label, spec in labelled.items()
        for s in seeds
    ]
    return evaluate_cases(cases, workers=workers, on_row=on_row, check=check)


def evaluate_cases(
    cases: Sequence[Case],
    *,
    workers: int = 1,
    on_row: Callable[[dict[str, Any]], None] | None = None,
    check: Callable[[], None] | None = None,
) -> pd.DataFrame:
    """`evaluate` of any list of runs (scenarios, controllers and seeds need not make a
    product: a grid over scenario keys, the runs a resumed study still needs), in one pool;
    a row per case in their order: ``controller`` (the label), ``seed``, the case's
    ``columns``, the summary and a `Setup`'s columns."""
    if workers < 0:
        raise ConfigError(f"evaluate: workers must be >= 0, got {workers}")
    texts: dict[str, str] = {}  # one resolved TOML per distinct scenario and overrides
    tasks: list[CellTask] = []
    meta: dict[str, tuple[str, Case]] = {}  # task id -> (label, case)
    for i, c in enumerate(cases):
        (label,) = _labelled({c.label: c.controller} if c.label is not None else [c.controller])
        key = repr((c.scenario if isinstance(c.scenario, str | Path) else id(c.scenario),
                    sorted(c.overrides.items())))  # fmt: skip
        if key not in texts:
            texts[key] = _scenario_text(c.scenario, c.overrides)
        tid = f"{label} seed {c.seed} (run {i})"
        tasks.append(CellTask(tid, texts[key], False, None, c.controller, int(c.seed), files=False))
        meta[tid] = (label, c)
    rows: dict[str, dict[str, Any]] = {}
    failed: dict[str, CellOutcome] = {}

    def done(outcome: CellOutcome) -> None:
        if not outcome.ok:
            failed[outcome.cell_id] = outcome
            return
        label, c = meta[outcome.cell_id]
        row = {"controller": label, "seed": int(c.seed), **c.columns, **outcome.summary}
        row["controller"], row["seed"] = label, int(c.seed)
        rows[outcome.cell_id] = row
        if on_row is not None:
            on_row(row)

    run_cells(tasks, min(workers, len(tasks)), done, check=check)
    if failed:
        first = next(failed[t.cell_id] for t in tasks if t.cell_id in failed)
        err = EvaluationError(f"evaluate: {first.cell_id} failed: {first.error}")
        err.add_note(first.files.get("error.txt", ""))
        raise err
    return pd.DataFrame.from_records([rows[t.cell_id] for t in tasks])


class EvaluationError(RuntimeError):
    """A run of `evaluate` failed (a fault of the run, not of the input)."""


def pool_map(fn: Callable[[T], R], jobs: Sequence[T], workers: int) -> list[R]:
    """``[fn(job) for job in jobs]`` in the worker pool (``fn`` at module level), in the jobs'
    order; for a study whose run is not `experiment.run_scenario`. A worker that dies
    raises `EvaluationError`."""
    results: dict[int, R] = {}
    indexed = list(enumerate(jobs))

    def gone(job: tuple[int, T], exc: BaseException) -> R:
        raise EvaluationError(f"pool_map: a worker process died running job {job[0]} ({one_line(exc)})")

    run_pool(indexed, _Indexed(fn), max(1, min(workers, len(indexed))),
             lambda job, r: results.__setitem__(job[0], r), gone)  # fmt: skip
    return [results[i] for i, _ in indexed]


@dataclass(frozen=True)
class _Indexed:
    """``fn`` applied to the job of an ``(index, job)`` pair (picklable)."""

    fn: Callable[[Any], Any]

    def __call__(self, pair: tuple[int, Any]) -> Any:
        return self.fn(pair[1])
