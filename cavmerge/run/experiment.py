"""One run of a scenario: co-simulate, compute the metrics, write a self-contained folder.

The run folder (SPEC §10):

* ``run.json``     -- resolved scenario, command line, versions, seed, git commit, wall
  time: everything that regenerates the run (written last: its presence marks a
  finished run);
* ``scenario.toml`` -- the scenario file as given;
* ``vehicles.csv`` -- one row per vehicle that left the CZ (`metrics.VEHICLE_COLUMNS`);
* ``summary.csv``  -- one row for the run (`metrics.SUMMARY_COLUMNS`);
* ``steps.csv``    -- with ``steps=True``: one row per vehicle-step (`steplog.STEP_COLUMNS`).

Every file is written to a temporary name and renamed into place, the summaries only
after the simulation has finished; the step rows are not kept in memory but streamed, as
the run goes, to a file without a name yet (`steplog`, `io.atomic_stream`) and to the
metrics tally (`metrics.StepTally`), so memory does not grow with the run's length. The
files go to a stage folder beside the run folder, which takes the run folder's place in
one step once it is complete (`io.replace_folder`): a run that is killed, interrupted or
fails leaves no CSV, no run folder it made, and an earlier run in its folder as it was (a
killed run's stage is removed by the next run with that folder). Same scenario + seed gives
identical CSVs, except the wall-clock timing columns (``solve_ms``, ``solve_ms_*``,
``wall_s``).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
import sys
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cavmerge.rl  # noqa: F401  (registers controller rl; no torch until one is built)
from cavmerge import controllers
from cavmerge import scenarios as packaged_scenarios
from cavmerge.config import SEED_MAX, Scenario, load_scenario
from cavmerge.control.mpc import MPC
from cavmerge.controllers import Controller
from cavmerge.cosim.bridge import BACKENDS, SUMO_OUTPUT_FILES, Backend, SumoBridge, SumoError
from cavmerge.cosim.simulation import MergeSimulation, scenario_vehicle_types
from cavmerge.errors import ConfigError
from cavmerge.interrupts import deferred_sigint, raise_if_interrupted
from cavmerge.io import (
    RUN_FILES,
    atomic_write,
    check_run_dir,
    frame,
    git_commit,
    read_table,
    recover_stale_stages,
    remove_stale_temporaries,
    replace_folder,
    rows_csv_text,
    stage_path,
    versions,
)
from cavmerge.run.metrics import SUMMARY_COLUMNS, VEHICLE_COLUMNS, StepTally, run_summary
from cavmerge.run.steplog import STEP_COLUMNS, StepLog, step_log, steps_frame
from cavmerge.run.visual import STATE_RGB, vehicle_state

log = logging.getLogger(__name__)

__all__ = ["STEP_COLUMNS", "RunResult", "run_scenario", "steps_frame", "summarise"]


if TYPE_CHECKING:
    import pandas as pd


class LazyFrames(Mapping[str, "pd.DataFrame"]):
    """A run's tables as DataFrames, each built at its first access (`io.frame`): a run
    whose caller reads none (``cavmerge run``) never loads pandas (issue 28)."""

    def __init__(self, builders: dict[str, Callable[[], pd.DataFrame]]) -> None:
        self._builders = builders
        self._built: dict[str, pd.DataFrame] = {}

    def __getitem__(self, name: str) -> pd.DataFrame:
        if name not in self._built:
            self._built[name] = self._builders[name]()
        return self._built[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._builders)

    def __len__(self) -> int:
        return len(self._builders)


@dataclass(frozen=True)
class RunResult:
    out_dir: Path
    summary: dict[str, Any]
    vehicles: list[dict[str, Any]]
    # the run's tables as written (``vehicles``, ``summary``; ``steps`` with ``return_steps``)
    frames: Mapping[str, pd.DataFrame] = field(default_factory=dict, repr=False)


def default_out_dir(sc: Scenario, controller: str, seed: int) -> Path:
    return Path("results") / f"{sc.name}-{controller}-seed{seed}"


def summarise(
    sim: MergeSimulation, steps: StepTally, controller: str, seed: int, wall_s: float
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Per-vehicle metrics (of the first ``n_target`` finished vehicles) and the run summary
    of a finished simulation whose step rows ``steps`` has gathered (one of its recorders);
    collisions are SUMO's colliding pairs of the whole run, one per pair.

    The summary's means are over those finished vehicles; what happened to every other CAV
    that entered (finished after them, or still in the CZ at the end) is counted apart
    (``cavs_not_counted``, ``infeasible_not_counted``, ``breaches_not_counted``), so that no
    infeasible step or breach of a run is missing from its summary; ``in_zone_at_cap`` counts
    the vehicles still in the CZ when the run stopped at the time cap before ``n_target`` had
    left (a deadlock or a queue that did not clear: a failure, not a result). Breaches,
    collisions and a stop at the cap are also said on stderr (`report_safety`)."""
    vehicles = steps.vehicle_metrics(sim.finished[: sim.n_target])
    summary = run_summary(vehicles, steps, controller, seed, wall_s)
    summary["collisions"] = len(sim.collision_pairs)
    rest = [v for v in (*sim.finished[sim.n_target :], *sim.vehicles.values()) if v.is_cav]
    others = steps.vehicle_metrics(rest)
    summary["cavs_not_counted"] = len(others)
    summary["infeasible_not_counted"] = int(sum(m["infeasible_steps"] for m in others))
    summary["breaches_not_counted"] = int(sum(m["breaches"] for m in others))
    summary["in_zone_at_cap"] = len(sim.vehicles) if len(sim.finished) < sim.n_target else 0
    summary["theta_fallback_tried"] = sim.theta_fallback_counts["first_infeasible"]
    summary["theta_fallback_rescued"] = sim.theta_fallback_counts["rescued"]
    report_safety(summary, [*vehicles, *others], sim.collision_pairs)
    return vehicles, summary


def report_safety(
    summary: dict[str, Any], vehicles: Sequence[dict[str, Any]], pairs: set[tuple[str, str]]
) -> None:
    """Say on stderr what a run's summary holds of breaches, collisions and vehicles left in
    the CZ at the end: a safety failure is printed, not only written."""
    head = f"cavmerge: warning: {summary['controller']} seed {summary['seed']}:"
    breaches = summary["breaches"] + summary["breaches_not_counted"]
    if breaches:
        who = ", ".join(m["vehicle_id"] for m in vehicles if m["is_cav"] and m["breaches"])
        print(f"{head} {breaches} barrier breach(es) by {who}", file=sys.stderr)
    if pairs:
        shown = ", ".join(f"{a}/{b}" for a, b in sorted(pairs))
        print(f"{head} {len(pairs)} collision(s): {shown}", file=sys.stderr)
    if summary["in_zone_at_cap"]:
        print(
            f"{head} stopped at the time cap with {summary['in_zone_at_cap']} vehicle(s) still in the "
            "control zone (a queue that did not clear: not a result)",
            file=sys.stderr,
        )


def run_scenario(
    scenario: str | Path | Scenario,
    controller: str | Controller | None = None,
    seed: int | None = None,
    out_dir: str | Path | None = None,
    steps: bool = False,
    quiet: bool = True,
    command: Sequence[str] | None = None,
    policy: str | Path | None = None,
    mpc: MPC | None = None,
    gui: bool = False,
    sumo_backend: Backend | None = None,
    return_steps: bool = False,
    sumo_outputs: Sequence[str] | None = None,
) -> RunResult:
    """Run one scenario to the end and write its run folder; returns the summary.

    ``controller``: a registered name (`cavmerge.controllers`; default the scenario's) or a
    controller object (anything with ``name`` and ``thetas(views)``); ``mpc``: the MPC-CBF
    to solve with (default: the scenario's, built once per process); ``gui``: watch it in
    sumo-gui (TraCI), the CAVs coloured by `vehicle_state`; ``sumo_backend``:
    ``"libsumo"`` (default without ``gui``) or ``"traci"``; ``return_steps``: also return
    the steps table (``frames["steps"]``, read back from the file the run streamed it to;
    that file stays as ``steps.csv`` only with ``steps``). Memory does not grow with the
    run: its step rows go to disk and to the metrics tally as it goes. ``sumo_outputs``: SUMO's
    own XML outputs to write into the run folder (any of ``fcd``, ``tripinfo``, ``emission``;
    replaces the scenario's ``[sumo] outputs``), as ``sumo_<kind>.xml``.

    In phases: the inputs checked (`_backend`, `_scenario_of`, `_controller_of`), the run
    (`_simulate`), its metrics (`summarise`), the run folder's files (`_meta`, `_files`)."""
    backend = _backend(gui, sumo_backend)
    sc, source_text, source_path = _scenario_of(scenario)
    ctrl, ctrl_name = _controller_of(controller, sc, policy, source_path)
    if sumo_outputs is not None:
        sc = _with_sumo_outputs(sc, sumo_outputs)
    seed = sc.seed if seed is None else int(seed)
    if not 0 <= seed <= SEED_MAX:
        raise ConfigError(f"--seed must be in [0, {SEED_MAX}] (SUMO's seed range), got {seed}")
    out = Path(out_dir) if out_dir is not None else default_out_dir(sc, ctrl_name, seed)
    # before any work: a run must not end in an unwritable folder, nor in one that is not its own
    check_run_dir(out_dir if out_dir is not None else out)

    # Ctrl-C stops between two steps (see `cavmerge.interrupts`); once the folder is
    # complete (its writer's last check), a Ctrl-C comes too late to undo the run
    record = steps or return_steps
    with deferred_sigint(raise_pending=False), _run_folder(out, record) as (stage, log):
        t0 = time.perf_counter()
        tally = StepTally((mpc.settings if mpc is not None else sc.mpc).dt_s)  # the MPC's step
        recorders = [tally.add] if log is None else [tally.add, log.add]
        # SUMO's own outputs go to a scratch folder of this run, read back into the run folder's files
        from cavmerge.io import temporary_dir

        scratch = temporary_dir("cavmerge_sumo_") if sc.sumo.outputs else None
        sim = MergeSimulation(
            sc, ctrl, seed, mpc=mpc, bridge=SumoBridge(backend=backend, gui=gui), recorders=recorders,
            work_dir=None if scratch is None else Path(scratch.name),
        )  # fmt: skip
        _simulate(sim, quiet, gui)
        wall = time.perf_counter() - t0
        raise_if_interrupted()

        vehicles, summary = summarise(sim, tally, ctrl_name, seed, wall)
        meta = _meta(sim, ctrl, ctrl_name, seed, command, steps, backend, wall, len(vehicles))
        tables = {"vehicles": (VEHICLE_COLUMNS, vehicles), "summary": (SUMMARY_COLUMNS, [summary])}
        files = _files(tables, source_text, scratch, sc.sumo.outputs, meta)
        _write_run_folder(out, stage, files, log if steps else None)
        builders = {name: partial(frame, *table) for name, table in tables.items()}
        if return_steps:
            assert log is not None
            table = read_table(out / "steps.csv") if steps else log.table()
            builders["steps"] = lambda: table
    return RunResult(out, summary, vehicles, LazyFrames(builders))


def _backend(gui: bool, sumo_backend: Backend | None) -> Backend:
    """The SUMO backend of a run (``traci`` for ``gui``, else ``libsumo``), checked."""
    backend = sumo_backend or ("traci" if gui else "libsumo")
    if backend not in BACKENDS:
        raise ConfigError(f"--sumo-backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if gui and backend != "traci":
        raise ConfigError("--gui runs sumo-gui over TraCI: drop --sumo-backend libsumo")
    if gui and sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
        raise ConfigError(
            "--gui needs a display and DISPLAY is not set; without one, record the run with --steps "
            "and animate it (cavmerge plot RUN --animate), or use a virtual display (xvfb-run)"
        )
    return backend


def _scenario_of(scenario: str | Path | Scenario) -> tuple[Scenario, str, str]:
    """(the scenario, its file's text, its path): a `Scenario` as it is (no file), a path or a
    packaged name ("paper", "tiny") loaded."""
    if isinstance(scenario, Scenario):
        return scenario, "", ""
    path = packaged_scenarios.resolve(scenario)
    return load_scenario(path), Path(path).read_text(), str(path)


def _controller_of(
    controller: str | Controller | None, sc: Scenario, policy: str | Path | None, source_path: str
) -> tuple[Controller, str]:
    """(the controller, its name): a registered name built (default: the scenario's), or an object."""
    if controller is not None and not isinstance(controller, str):
        return controller, controller.name
    if controller is None:
        controllers.check_name(sc.controller, f"{source_path or sc.name}: controller")
    name = controller or sc.controller
    return controllers.make(name, sc, policy), name


def _simulate(sim: MergeSimulation, quiet: bool, gui: bool) -> None:
    """The solver's one-off build (JIT compile, or load from the cache: a phase of its own, so
    that the vehicles bar's rate and ETA measure the run alone), then the run to its end."""
    with _progress(1, quiet, "MPC build", "solver") as bar:
        sim.mpc.problem.prepare(sim.mpc.settings.solver)
        if bar is not None:
            bar.update(1)
    with sim, _progress(sim.n_target, quiet, "vehicles", "veh") as bar:
        try:
            sim.run_to_end(progress=bar, on_step=_Colours(sim) if gui else None)
        except sim.bridge.lost_errors as exc:
            raise SumoError(
                f"SUMO ended at t = {sim.time_s:.1f} s ({exc}): was sumo-gui closed? Nothing was written"
            ) from None


def _meta(
    sim: MergeSimulation,
    ctrl: Controller,
    ctrl_name: str,
    seed: int,
    command: Sequence[str] | None,
    steps: bool,
    backend: Backend,
    wall: float,
    finished: int,
) -> dict[str, Any]:
    """run.json's content."""
    sc = sim.sc
    return {
        "command": list(command) if command is not None else None,
        "scenario": sc.resolved(),
        "controller": ctrl_name,
        "policy": str(getattr(ctrl, "policy_path", "") or "") or None,
        "seed": seed,
        "steps_csv": steps,
        "sumo_backend": backend,
        # the emission class of every vType: SUMO's fuel (fuel_sumo_mg, the SUMO outputs) is its model's
        "sumo_emission_class": scenario_vehicle_types(sc).emission_class,
        "sumo_outputs": {kind: SUMO_OUTPUT_FILES[kind] for kind in sc.sumo.outputs},
        "versions": versions(),
        "git_commit": git_commit(),
        "wall_s": wall,
        "simulated_s": sim.time_s,
        "vehicles_finished": finished,
        "time_cap_reached": finished < sim.n_target,
    }


def _files(
    tables: dict[str, Any], source_text: str, scratch: Any, kinds: Sequence[str], meta: dict[str, Any]
) -> dict[str, str]:
    """The run folder's files by name (steps.csv aside: streamed), run.json last; ``tables``:
    name -> (columns, rows)."""
    files = {f"{name}.csv": rows_csv_text(*tables[name]) for name in ("vehicles", "summary")}
    if source_text:
        files["scenario.toml"] = source_text
    if scratch is not None:  # the extra files handed to the writer: SUMO's XML, complete at its close
        files.update(_sumo_files(Path(scratch.name), kinds))
        scratch.cleanup()
    files["run.json"] = json.dumps(meta, indent=2) + "\n"  # last: it marks a finished run
    return files


def _with_sumo_outputs(sc: Scenario, kinds: Sequence[str]) -> Scenario:
    """``sc`` with ``[sumo] outputs = kinds`` (``--sumo-output``), checked as the scenario key is."""
    from pydantic import ValidationError

    from cavmerge.config import SumoConfig

    try:
        table = SumoConfig(outputs=tuple(kinds))
    except ValidationError:
        raise ConfigError(
            f"--sumo-output {','.join(kinds)!r}: give each of fcd, tripinfo, emission at most once, "
            "comma separated"
        ) from None
    return sc.model_copy(update={"sumo": table})


def _sumo_files(folder: Path, kinds: Sequence[str]) -> dict[str, str]:
    """The run folder's ``sumo_<kind>.xml`` texts from the scratch ``folder`` SUMO wrote them in."""
    out = {}
    for kind, path in SumoBridge.output_paths(folder, kinds).items():
        if not path.is_file():
            raise SumoError(f"SUMO did not write its {kind} output ({path}); nothing was written")
        out[SUMO_OUTPUT_FILES[kind]] = path.read_text(encoding="utf-8")
    return out


@contextlib.contextmanager
def _run_folder(out: Path, record: bool) -> Iterator[tuple[Path, StepLog | None]]:
    """(the stage: the folder beside ``out`` the run's files are written to, made only when
    they are; the `StepLog` of its steps when ``record``).

    What a process killed in ``out`` left is tidied first (`io.recover_stale_stages`,
    stale temporary files). Until `_write_run_folder` puts the stage in ``out``'s place,
    ``out`` is not touched; if the run fails or is interrupted, the stage goes and an
    earlier run in ``out`` stays as it was."""
    recover_stale_stages(out)
    remove_stale_temporaries(out)
    stage = stage_path(out)
    try:
        if not record:
            yield stage, None
        else:
            with step_log(stage / "steps.csv") as log:
                yield stage, log
    finally:
        shutil.rmtree(stage, ignore_errors=True)  # gone already when the run put it in place


@contextlib.contextmanager
def _progress(total: int, quiet: bool, desc: str, unit: str) -> Iterator[Any]:
    """A tqdm bar (``desc``, counting ``unit``), or None when ``quiet``: no tqdm object at all,
    since even a disabled one creates a multiprocessing lock, which a sweep worker that is
    stopped by Ctrl-C would leave to the resource tracker (a "leaked semaphore" warning)."""
    if quiet:
        yield None
        return
    from tqdm import tqdm  # imported here: a progress bar only for runs

    with tqdm(total=total, desc=desc, unit=unit, file=sys.stderr) as bar:
        yield bar


def _write_run_folder(out: Path, stage: Path, files: dict[str, str], log: StepLog | None) -> None:
    """Write a run folder's files into ``stage`` (``run.json`` last; ``log``: commit it as
    ``steps.csv`` before that), then put the complete stage in ``out``'s place at once
    (`io.replace_folder`: an earlier run there is replaced only now, whole). A Ctrl-C
    before that (SIGINT deferred) stops the run with ``out`` as it was; after it, the run
    is complete and the signal too late."""
    stage.mkdir(parents=True, exist_ok=True)
    for name, text in files.items():
        if name == "run.json" and log is not None:
            log.commit()
        atomic_write(stage / name, text)
    raise_if_interrupted()
    replace_folder(stage, out, own=RUN_FILES)


class _Colours:
    """Colours the vehicles in sumo-gui by `vehicle_state` after every step (sends only changes)."""

    def __init__(self, sim: MergeSimulation) -> None:
        self.sim = sim
        self.shown: dict[str, str] = {}

    def __call__(self) -> None:
        for vid, veh in self.sim.vehicles.items():
            last = self.sim.last_step(vid)
            res = None if last is None else last.result
            if veh.is_cav and res is None:
                continue  # admitted in this step: no solve yet
            state = vehicle_state(veh.is_cav, bool(res and res.infeasible), (res and res.fallback) or "")
            if self.shown.get(vid) != state:
                self.sim.bridge.set_colour(vid, (*STATE_RGB[state], 255))
                self.shown[vid] = state
