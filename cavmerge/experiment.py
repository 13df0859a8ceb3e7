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

import csv
import io
import json
import logging
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from cavmerge import __version__, controllers
from cavmerge.config import Scenario, load_scenario
from cavmerge.control.mpc import MPC
from cavmerge.control.theta import Theta
from cavmerge.controllers import Controller
from cavmerge.errors import ConfigError
from cavmerge.metrics import SUMMARY_COLUMNS, VEHICLE_COLUMNS, run_summary, vehicle_metrics
from cavmerge.simulation import MergeSimulation, StepRow

log = logging.getLogger(__name__)

STEP_COLUMNS = (
    "time_s", "vehicle_id", "road", "is_cav", "x_m", "y_m", "psi_rad", "v_mps", "a_mps2", "steer_rad",
    "s_m", "d_mp_m", "ip_id", "ic_id", "status", "infeasible", "violated", "fallback", "solve_ms",
    "b_rear", "b_merge", "b_left", "b_right", "fuel_sumo_mg", "collisions",
    *(f"theta_{n}" for n in Theta.names()),
)  # fmt: skip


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


def atomic_write(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file in the same folder + rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", newline="") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _step_dict(r: StepRow) -> dict[str, Any]:
    d = {c: getattr(r, c) for c in STEP_COLUMNS if not c.startswith("theta_")}
    for n in Theta.names():
        d[f"theta_{n}"] = r.theta.get(n, math.nan)
    return d


def versions() -> dict[str, str]:
    out = {"cavmerge": __version__, "python": platform.python_version()}
    for pkg in ("eclipse-sumo", "libsumo", "casadi", "numpy", "scipy", "torch", "stable-baselines3"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            continue
    return out


def git_commit() -> str:
    """Commit of the package's checkout (``+dirty`` if modified), or '' outside git."""
    here = Path(__file__).resolve().parent
    try:
        sha = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, check=True, timeout=10
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=here, capture_output=True, text=True, check=True, timeout=10,
        ).stdout.strip()  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return ""
    return sha + ("+dirty" if dirty else "")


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
    controller: str | Controller | None = None,
    seed: int | None = None,
    out_dir: str | Path | None = None,
    steps: bool = False,
    quiet: bool = True,
    command: Sequence[str] | None = None,
    policy: str | Path | None = None,
    mpc: MPC | None = None,
) -> RunResult:
    """Run one scenario to the end and write its run folder; returns the summary.

    ``controller``: a registered name (`cavmerge.controllers`; default the scenario's) or a
    controller object (anything with ``name`` and ``thetas(views)``); ``mpc``: the MPC-CBF
    to solve with (default: the scenario's, built once per process)."""
    source_text, source_path = "", ""
    if isinstance(scenario, Scenario):
        sc = scenario
    else:
        sc = load_scenario(scenario)
        source_text, source_path = Path(scenario).read_text(), str(scenario)
    if controller is None or isinstance(controller, str):
        if controller is None:
            controllers.check_name(sc.controller, f"{source_path or sc.name}: controller")
        ctrl_name = controller or sc.controller
        ctrl: Controller = controllers.make(ctrl_name, sc, policy)
    else:
        ctrl, ctrl_name = controller, controller.name
    seed = sc.seed if seed is None else int(seed)
    if seed < 0:
        raise ConfigError(f"--seed must be >= 0, got {seed}")
    out = Path(out_dir) if out_dir is not None else default_out_dir(sc, ctrl_name, seed)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out} exists and is not a folder")

    t0 = time.perf_counter()
    sim = MergeSimulation(sc, ctrl, seed, mpc=mpc)
    from tqdm import tqdm  # imported here: a progress bar only for runs

    with sim, tqdm(total=sim.n_target, desc="vehicles", unit="veh", disable=quiet, file=sys.stderr) as bar:
        bar.total = sim.n_target
        sim.run_to_end(progress=bar)
    wall = time.perf_counter() - t0

    vehicles, summary = summarise(sim, ctrl_name, seed, wall)
    atomic_write(out / "vehicles.csv", csv_text(VEHICLE_COLUMNS, vehicles))
    atomic_write(out / "summary.csv", csv_text(SUMMARY_COLUMNS, [summary]))
    if steps:
        atomic_write(out / "steps.csv", csv_text(STEP_COLUMNS, [_step_dict(r) for r in sim.rows]))
    else:  # a steps.csv of an earlier run in this folder would not belong to this one
        (out / "steps.csv").unlink(missing_ok=True)
    if source_text:
        atomic_write(out / "scenario.toml", source_text)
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
    atomic_write(out / "run.json", json.dumps(meta, indent=2) + "\n")
    return RunResult(out, summary, vehicles)


def one_line(res: RunResult) -> str:
    s = res.summary
    return (
        f"{s['controller']} seed {s['seed']}: {s['n_vehicles']} CAVs, travel "
        f"{s['travel_time_s_mean']:.2f}±{s['travel_time_s_std']:.2f} s, ½u² {s['half_u2_mean']:.2f}, "
        f"fuel {s['fuel_ml_mean']:.2f} mL, infeasible {s['infeasible_total']}, breaches {s['breaches']}, "
        f"collisions {s['collisions']}, solve {s['solve_ms_median']:.2f} ms median, "
        f"wall {s['wall_s']:.1f} s -> {res.out_dir}"
    )
