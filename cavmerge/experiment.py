"""One run of a scenario: co-simulate, compute the metrics, write a self-contained folder.

The run folder (SPEC §10):

* ``run.json``     -- resolved scenario, command line, versions, seed, git commit, wall
  time: everything that regenerates the run (written last: its presence marks a
  finished run);
* ``scenario.toml`` -- the scenario file as given;
* ``vehicles.csv`` -- one row per vehicle that left the CZ (`metrics.VEHICLE_COLUMNS`);
* ``summary.csv``  -- one row for the run (`metrics.SUMMARY_COLUMNS`);
* ``steps.csv``    -- with ``steps=True``: one row per vehicle-step (`STEP_COLUMNS`).

Every file is written to a temporary name and renamed into place, and only after the
simulation has finished, so a killed run leaves no half CSV. Same scenario + seed gives
identical CSVs, except the wall-clock timing columns (``solve_ms``, ``solve_ms_*``,
``wall_s``).
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import logging
import math
import shutil
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cavmerge.config import SEED_MAX, Scenario, load_scenario
from cavmerge.control.theta import PRESETS, Theta
from cavmerge.errors import ConfigError
from cavmerge.interrupts import deferred_sigint, raise_if_interrupted
from cavmerge.io import atomic_write, check_output_dir, git_commit, remove_stale_temporaries, versions
from cavmerge.metrics import SUMMARY_COLUMNS, VEHICLE_COLUMNS, run_summary, vehicle_metrics
from cavmerge.simulation import BaselineController, Controller, MergeSimulation, StepRow

log = logging.getLogger(__name__)

STEP_COLUMNS = (
    "time_s", "vehicle_id", "road", "is_cav", "x_m", "y_m", "psi_rad", "v_mps", "a_mps2", "steer_rad",
    "s_m", "d_mp_m", "ip_id", "ic_id", "status", "infeasible", "violated", "fallback", "solve_ms",
    "b_rear", "b_merge", "b_left", "b_right", "fuel_sumo_mg", "collisions",
    *(f"theta_{n}" for n in Theta.names()),
)  # fmt: skip


def controller_names() -> list[str]:
    return [*PRESETS, "rl"]


def make_controller(
    name: str, scenario: Scenario | None = None, policy: str | Path | None = None
) -> Controller:
    """The controller called ``name``: a baseline preset, or ``rl`` (θ per CAV per step
    from a trained SAC policy: ``policy``, default the shipped one)."""
    if name in PRESETS:
        if policy is not None:
            raise ConfigError("--policy is only for --controller rl")
        return BaselineController(name)
    if name == "rl":
        from cavmerge.rl.controller import RLController  # torch only for this controller

        return RLController(Path(policy) if policy is not None else None, scenario or Scenario())
    raise ConfigError(f"unknown controller {name!r}; choose one of: {', '.join(controller_names())}")


@dataclass(frozen=True)
class RunResult:
    out_dir: Path
    summary: dict[str, Any]
    vehicles: list[dict[str, Any]]


def _fmt(v: Any) -> str:
    """Deterministic text: shortest round-trip floats, 0/1 for booleans."""
    if isinstance(v, bool | np.bool_):
        return str(int(v))
    if isinstance(v, float | np.floating):
        return "nan" if math.isnan(v) else repr(float(v))
    if isinstance(v, np.integer):
        return str(int(v))
    return str(v)


def csv_text(columns: Sequence[str], rows: Sequence[dict[str, Any]]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    for r in rows:
        w.writerow([_fmt(r[c]) for c in columns])
    return buf.getvalue()


def _step_dict(r: StepRow) -> dict[str, Any]:
    d = {c: getattr(r, c) for c in STEP_COLUMNS if not c.startswith("theta_")}
    for n in Theta.names():
        d[f"theta_{n}"] = r.theta.get(n, math.nan)
    return d


def default_out_dir(sc: Scenario, controller: str, seed: int) -> Path:
    return Path("results") / f"{sc.name}-{controller}-seed{seed}"


def summarise(
    sim: MergeSimulation, controller: str, seed: int, wall_s: float
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Per-vehicle metrics (of the first ``n_target`` finished vehicles) and the run summary
    of a finished simulation; collisions are SUMO's pairs of the whole run."""
    vehicles = vehicle_metrics(sim.finished[: sim.n_target], sim.rows, sim.dt)
    summary = run_summary(vehicles, sim.rows, controller, seed, wall_s)
    summary["collisions"] = len(sim.collision_pairs)
    return vehicles, summary


def run_scenario(
    scenario: str | Path | Scenario,
    controller: str | None = None,
    seed: int | None = None,
    out_dir: str | Path | None = None,
    steps: bool = False,
    quiet: bool = True,
    command: Sequence[str] | None = None,
    policy: str | Path | None = None,
) -> RunResult:
    """Run one scenario to the end and write its run folder; returns the summary."""
    source_text = ""
    if isinstance(scenario, Scenario):
        sc = scenario
    else:
        sc = load_scenario(scenario)
        source_text = Path(scenario).read_text()
    ctrl_name = controller or sc.controller
    if controller is None and ctrl_name not in controller_names():
        raise ConfigError(
            f"{scenario if not isinstance(scenario, Scenario) else sc.name}: controller: unknown controller "
            f"{ctrl_name!r}; choose one of: {', '.join(controller_names())}"
        )
    ctrl = make_controller(ctrl_name, sc, policy)
    seed = sc.seed if seed is None else int(seed)
    if not 0 <= seed <= SEED_MAX:
        raise ConfigError(f"--seed must be in [0, {SEED_MAX}] (SUMO's seed range), got {seed}")
    out = Path(out_dir) if out_dir is not None else default_out_dir(sc, ctrl_name, seed)
    check_output_dir(out)  # before any work: a run must not end in an unwritable folder

    # Ctrl-C stops between two steps (see `cavmerge.interrupts`); once the folder is
    # complete (its writer's last check), a Ctrl-C comes too late to undo the run
    with deferred_sigint(raise_pending=False):
        t0 = time.perf_counter()
        sim = MergeSimulation(sc, ctrl, seed)
        with sim, _progress(sim.n_target, quiet) as bar:
            sim.run_to_end(progress=bar)
        wall = time.perf_counter() - t0
        raise_if_interrupted()

        vehicles, summary = summarise(sim, ctrl_name, seed, wall)
        meta = {
            "command": list(command) if command is not None else None,
            "scenario": sc.resolved(),
            "controller": ctrl_name,
            "policy": str(getattr(ctrl, "policy_path", "") or "") or None,
            "seed": seed,
            "steps_csv": steps,
            "versions": versions(),
            "git_commit": git_commit(),
            "wall_s": wall,
            "simulated_s": sim.time_s,
            "vehicles_finished": len(vehicles),
            "time_cap_reached": len(vehicles) < sim.n_target,
        }
        files = {
            "vehicles.csv": csv_text(VEHICLE_COLUMNS, vehicles),
            "summary.csv": csv_text(SUMMARY_COLUMNS, [summary]),
        }
        if steps:
            files["steps.csv"] = csv_text(STEP_COLUMNS, [_step_dict(r) for r in sim.rows])
        if source_text:
            files["scenario.toml"] = source_text
        files["run.json"] = json.dumps(meta, indent=2) + "\n"  # last: it marks a finished run
        _write_run_folder(out, files)
    return RunResult(out, summary, vehicles)


@contextlib.contextmanager
def _progress(total: int, quiet: bool) -> Iterator[Any]:
    """A tqdm bar over the finished vehicles, or None when ``quiet``: no tqdm object at all,
    since even a disabled one creates a multiprocessing lock, which a sweep worker that is
    stopped by Ctrl-C would leave to the resource tracker (a "leaked semaphore" warning)."""
    if quiet:
        yield None
        return
    from tqdm import tqdm  # imported here: a progress bar only for runs

    with tqdm(total=total, desc="vehicles", unit="veh", file=sys.stderr) as bar:
        yield bar


def _write_run_folder(out: Path, files: dict[str, str]) -> None:
    """Write a run folder's files (``run.json`` last); a Ctrl-C meanwhile (SIGINT deferred)
    takes them out again, and the folder too if this run created it."""
    created = not out.exists()
    (out / "run.json").unlink(missing_ok=True)  # the folder is not a finished run until the end
    remove_stale_temporaries(out)  # of a run killed while writing here
    if "steps.csv" not in files:  # a steps.csv of an earlier run in this folder would not belong
        (out / "steps.csv").unlink(missing_ok=True)
    try:
        for name, text in files.items():
            atomic_write(out / name, text)
        raise_if_interrupted()
    except KeyboardInterrupt:
        if created:
            shutil.rmtree(out, ignore_errors=True)
        else:
            for name in files:
                (out / name).unlink(missing_ok=True)
        raise


def one_line(res: RunResult) -> str:
    s = res.summary
    return (
        f"{s['controller']} seed {s['seed']}: {s['n_vehicles']} CAVs, travel "
        f"{s['travel_time_s_mean']:.2f}±{s['travel_time_s_std']:.2f} s (mean±sample std), "
        f"½u² {s['half_u2_mean']:.2f} m²/s³, fuel {s['fuel_ml_mean']:.2f} mL, "
        f"infeasible {s['infeasible_total']} steps, breaches {s['breaches']}, "
        f"collisions {s['collisions']}, solve {s['solve_ms_median']:.2f} ms median, "
        f"wall {s['wall_s']:.1f} s -> {res.out_dir}"
    )
