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
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

import pandas as pd

from cavmerge import __version__
from cavmerge.config import Scenario, load_scenario
from cavmerge.control.theta import PRESETS, Theta
from cavmerge.cosim.bridge import BACKENDS, Backend, SumoBridge, SumoError
from cavmerge.errors import ConfigError
from cavmerge.metrics import SUMMARY_COLUMNS, VEHICLE_COLUMNS, run_summary, vehicle_metrics
from cavmerge.simulation import BaselineController, Controller, MergeSimulation, StepRow

log = logging.getLogger(__name__)

STEP_COLUMNS = (
    "time_s", "vehicle_id", "road", "is_cav", "x_m", "y_m", "psi_rad", "v_mps", "a_mps2", "steer_rad",
    "s_m", "d_mp_m", "ip_id", "ic_id", "status", "infeasible", "violated", "fallback", "solve_ms",
    "b_rear", "b_merge", "b_left", "b_right", "fuel_sumo_mg", "collisions",
    *(f"theta_{n}" for n in Theta.names()),
)  # fmt: skip


# what a vehicle's MPC did in a step, as sumo-gui and the animation colour it
STATE_RGB: dict[str, tuple[int, int, int]] = {
    "feasible": (31, 119, 180),  # blue: the MPC-CBF solved with every constraint
    "infeasible": (214, 39, 40),  # red: no solution with hard constraints; least violation applied
    "fallback": (255, 127, 14),  # orange: no solution at all; a fallback input (brake, ...) applied
    "human": (150, 150, 150),  # grey: driven by SUMO
}


def vehicle_state(is_cav: bool, infeasible: bool, fallback: str) -> str:
    """``feasible``, ``infeasible``, ``fallback`` or ``human`` (see `STATE_RGB`) of one
    vehicle-step (the ``is_cav``, ``infeasible`` and ``fallback`` of steps.csv)."""
    if not is_cav:
        return "human"
    if fallback and fallback != "least_violation":
        return "fallback"
    return "infeasible" if infeasible else "feasible"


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
    # the run's tables as written (``vehicles``, ``summary``; ``steps`` also when not written)
    frames: dict[str, pd.DataFrame] = field(default_factory=dict, repr=False)


def frame(columns: Sequence[str], rows: Sequence[dict[str, Any]]) -> pd.DataFrame:
    """A table of ``rows`` with exactly ``columns`` (in that order); booleans become 0/1
    integers, as the CSV holds them."""
    df = pd.DataFrame.from_records(list(rows), columns=list(columns)) if rows else _empty(columns)
    flags = [c for c in df.columns if df[c].dtype == bool]
    return df.astype(dict.fromkeys(flags, "int64")) if flags else df


def _empty(columns: Sequence[str]) -> pd.DataFrame:
    return pd.DataFrame({c: pd.Series(dtype=object) for c in columns})


def csv_text(df: pd.DataFrame) -> str:
    """The CSV text of a table: a header line, ``\\n`` line ends, floats as their shortest
    round-trip text (Python's ``repr``), ``nan`` for NaN, no index."""
    return df.to_csv(index=False, lineterminator="\n", na_rep="nan")


def read_table(path: str | Path) -> pd.DataFrame:
    """A CSV written by cavmerge as a DataFrame: ``nan`` is NaN, an empty field stays ``""``
    (ids such as ``ip_id`` are empty when there is none), numbers are parsed."""
    return pd.read_csv(path, keep_default_na=False, na_values=["nan"])


def steps_frame(rows: Sequence[StepRow]) -> pd.DataFrame:
    """One row per vehicle-step (`STEP_COLUMNS`); θ is NaN for a vehicle without one."""
    if not rows:
        return _empty(STEP_COLUMNS)
    plain = [c for c in STEP_COLUMNS if not c.startswith("theta_")]
    cols: dict[str, list[Any]] = {c: [getattr(r, c) for r in rows] for c in plain}
    for n in Theta.names():
        cols[f"theta_{n}"] = [r.theta.get(n, math.nan) for r in rows]
    df = pd.DataFrame(cols, columns=list(STEP_COLUMNS))
    flags = [c for c in df.columns if df[c].dtype == bool]
    return df.astype(dict.fromkeys(flags, "int64"))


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


def versions() -> dict[str, str]:
    out = {"cavmerge": __version__, "python": platform.python_version()}
    for pkg in ("eclipse-sumo", "libsumo", "casadi", "numpy", "scipy", "pandas", "torch",
                "stable-baselines3"):  # fmt: skip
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
    controller: str | None = None,
    seed: int | None = None,
    out_dir: str | Path | None = None,
    steps: bool = False,
    quiet: bool = True,
    command: Sequence[str] | None = None,
    policy: str | Path | None = None,
    gui: bool = False,
    sumo_backend: Backend | None = None,
) -> RunResult:
    """Run one scenario to the end and write its run folder; returns the summary.

    ``gui``: watch it in sumo-gui (TraCI), the CAVs coloured by `vehicle_state`;
    ``sumo_backend``: ``"libsumo"`` (default without ``gui``) or ``"traci"``.
    """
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
    source_text = ""
    if isinstance(scenario, Scenario):
        sc = scenario
    else:
        sc = load_scenario(scenario)
        source_text = Path(scenario).read_text()
    ctrl_name = controller or sc.controller
    ctrl = make_controller(ctrl_name, sc, policy)
    seed = sc.seed if seed is None else int(seed)
    if seed < 0:
        raise ConfigError(f"--seed must be >= 0, got {seed}")
    out = Path(out_dir) if out_dir is not None else default_out_dir(sc, ctrl_name, seed)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out} exists and is not a folder")

    t0 = time.perf_counter()
    sim = MergeSimulation(sc, ctrl, seed, bridge=SumoBridge(backend=backend, gui=gui))
    from tqdm import tqdm  # imported here: a progress bar only for runs

    # the one-off solver build (JIT compile, or load from the cache) is a phase of its own,
    # so that the vehicles bar's rate and ETA measure the run alone
    with tqdm(total=1, desc="MPC build", unit="solver", disable=quiet, file=sys.stderr) as bar:
        sim.mpc.problem.solver(sim.mpc.settings.solver)
        bar.update(1)
    with sim, tqdm(total=sim.n_target, desc="vehicles", unit="veh", disable=quiet, file=sys.stderr) as bar:
        bar.total = sim.n_target
        try:
            sim.run_to_end(progress=bar, on_step=_Colours(sim) if gui else None)
        except sim.bridge.lost_errors as exc:
            raise SumoError(
                f"SUMO ended at t = {sim.time_s:.1f} s ({exc}): was sumo-gui closed? Nothing was written"
            ) from None
    wall = time.perf_counter() - t0

    vehicles, summary = summarise(sim, ctrl_name, seed, wall)
    frames = {
        "vehicles": frame(VEHICLE_COLUMNS, vehicles),
        "summary": frame(SUMMARY_COLUMNS, [summary]),
        "steps": steps_frame(sim.rows),
    }
    atomic_write(out / "vehicles.csv", csv_text(frames["vehicles"]))
    atomic_write(out / "summary.csv", csv_text(frames["summary"]))
    if steps:
        atomic_write(out / "steps.csv", csv_text(frames["steps"]))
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
        "sumo_backend": backend,
        "versions": versions(),
        "git_commit": git_commit(),
        "wall_s": wall,
        "simulated_s": sim.time_s,
        "vehicles_finished": len(vehicles),
        "time_cap_reached": len(vehicles) < sim.n_target,
    }
    atomic_write(out / "run.json", json.dumps(meta, indent=2) + "\n")
    return RunResult(out, summary, vehicles, frames)


class _Colours:
    """Colours the vehicles in sumo-gui by `vehicle_state` after every step (sends only changes)."""

    def __init__(self, sim: MergeSimulation) -> None:
        self.sim = sim
        self.shown: dict[str, str] = {}

    def __call__(self) -> None:
        for vid, veh in self.sim.vehicles.items():
            res = self.sim.last_results.get(vid)
            if veh.is_cav and res is None:
                continue  # admitted in this step: no solve yet
            state = vehicle_state(veh.is_cav, bool(res and res.infeasible), (res and res.fallback) or "")
            if self.shown.get(vid) != state:
                self.sim.bridge.set_colour(vid, (*STATE_RGB[state], 255))
                self.shown[vid] = state
