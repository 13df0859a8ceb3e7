"""Studies: a grid of runs ("cells") over scenario keys, run in parallel, one tidy CSV.

A sweep file (TOML) names a base scenario and the keys to vary::

    base = "paper.toml"            # the base scenario, relative to this file
    name = "rate_sweep"            # optional (default: the file's stem)

    [overrides]                    # optional: applied to every cell
    demand.n_vehicles = 20

    [grid]                         # the Cartesian product of these lists
    controller = ["conservative", "aggressive"]
    seed = [0, 1, 2]
    demand.cav_share = [1.0, 0.5]

    [zip]                          # optional: lists of one length that vary together,
    demand.rate_main_vps = [0.1, 0.2]   # one axis of the product (here: equal rates
    demand.rate_merge_vps = [0.1, 0.2]  # on both roads)

Every key is a dotted scenario key (docs/reference.md, "Scenario keys"); ``controller`` and
``seed`` are the scenario's own top-level keys. Everything is validated before any run:
the sweep file's own keys, the controller names, and every cell's scenario
(`load_scenario` with the cell's overrides), so a typo exits with one error line and
writes nothing.

Output folder (``--out DIR``):

* ``sweep.json``  -- the sweep file's text, the resolved grid, the cells, the base
  scenario resolved, a fingerprint of every cell's resolved scenario, and one entry per
  invocation (command, backend, workers, versions, git commit);
* ``cells/<cell-id>/`` -- one run folder per cell (`experiment.run_scenario`'s files;
  its ``scenario.toml`` is the cell's fully resolved scenario, controller and seed
  included, so ``cavmerge run cells/<id>/scenario.toml`` repeats the cell), plus
  ``cell.json`` (id and grid values) and, for a failed cell, ``error.txt`` (traceback);
* ``cells.csv``   -- one row per cell in grid order (`cells_columns`): ``cell_id``, the
  grid keys, ``status`` (``ok``/``failed``), ``error`` (one line), ``cell_wall_s``
  (wall time of the cell in its worker, timing) and `metrics.SUMMARY_COLUMNS`.

A cell is finished iff its folder has ``run.json`` and ``cells.csv`` has its row with
status ``ok``. Running the same command again (or with ``--resume``) skips the finished
cells and runs the rest, failed ones included. ``cells.csv`` is rewritten atomically
(temporary file + rename) after every cell, in grid order and with one row per cell, so
a sweep killed at any point and resumed ends with the same rows and values as an
uninterrupted one (timing columns aside). A folder holding a different sweep (another
grid or a changed base scenario) is refused; one holding only the lock file (a sweep
killed before it wrote ``sweep.json``) counts as empty. The folder is inspected again
once the lock is held, so of two sweeps started at once the second is told that another
sweep is writing.

Parallelism: libsumo runs one simulation per process, so every cell runs in a worker
*process*, never a thread. Backend ``local``: the worker pool of `cavmerge.study.evaluation`
(which `evaluation.evaluate` runs its runs in too): a `concurrent.futures.ProcessPoolExecutor`
with the ``spawn`` start method, at most ``workers`` cells in flight; a worker runs its
cells one after another (the MPC is built once per process). Backend ``ray``: one Ray
task per cell (``num_cpus=1``, ``max_calls=1``: a fresh worker process per cell),
against a local Ray started with ``num_cpus=workers`` or an existing cluster
(``ray_address``). Workers run with one BLAS/OpenMP/torch thread each.

The driver is the only writer: a worker runs its cell in a temporary folder and sends
the files back, so on a Ray cluster only the driver's file system needs ``DIR`` (every
node needs cavmerge installed, and any ``demand.arrivals_csv`` at the same path).

``run_sweep(..., cell_runner=...)`` takes the function that runs one cell in a worker
(default `run_cell`; it must be picklable, i.e. defined at module level), so a test can
make chosen cells fail without any hook in this module.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import itertools
import json
import logging
import math
import os
import re
import socket
import sys
import time
import tomllib
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal

import pandas as pd
from pydantic import Field, ValidationError

import cavmerge.rl  # noqa: F401  (registers controller rl; no torch until one is built)
from cavmerge import controllers
from cavmerge.config import (
    Scenario,
    StrictModel,
    flatten_dotted,
    load_scenario,
    one_line_error,
    parse_scenario,
)
from cavmerge.errors import ConfigError
from cavmerge.io import (
    atomic_write,
    check_output_dir,
    csv_text,
    git_commit,
    read_toml_text,
    versions,
)
from cavmerge.io import toml_text as scenario_toml
from cavmerge.run.metrics import SUMMARY_COLUMNS
from cavmerge.study.evaluation import THREAD_ENV, CellOutcome, CellTask, run_cell, run_cells, thread_env
from cavmerge.study.evaluation import one_line as _one_line

log = logging.getLogger(__name__)

Backend = Literal["local", "ray"]

STATUS_COLUMNS = ("status", "error", "cell_wall_s")
# docs/reference.md's table of cells.csv (`tools/gen_reference.py`): column -> (unit, meaning)
CELL_COLUMN_DOCS: dict[str, tuple[str, str]] = {
    "cell_id": ("–", "the cell's id: key=value per grid key joined by __ (its folder cells/<cell_id>/)"),
    "<grid keys>": ("–", "the grid's dotted keys, in sweep-file order (booleans 0/1, lists as JSON)"),
    "status": ("–", "ok or failed"),
    "error": ("–", "one line, empty when ok"),
    "cell_wall_s": ("s", "wall time of the cell in its worker (timing)"),
}
TIMING_COLUMNS = frozenset({"solve_ms_median", "solve_ms_p95", "wall_s", "cell_wall_s"})
_MAX_ID_LEN = 120


# --------------------------------------------------------------------- the plan
@dataclass(frozen=True)
class Cell:
    """One run of the sweep: the grid values and the resolved scenario they give."""

    cell_id: str
    values: dict[str, Any]  # grid key -> value (the row's grid columns)
    overrides: dict[str, Any]  # every override applied to the base (fixed + grid)
    scenario_toml: str  # the cell's fully resolved scenario (controller and seed inside)


@dataclass(frozen=True)
class SweepPlan:
    """A validated sweep file: its base, grid and every cell."""

    path: Path  # the sweep file (absolute)
    text: str  # its content
    name: str
    base: Path  # the base scenario (absolute)
    base_resolved: dict[str, Any]  # the base scenario with the fixed overrides, resolved
    fixed: dict[str, Any]  # [overrides]
    grid: dict[str, list[Any]]  # [grid], dotted keys
    zipped: dict[str, list[Any]]  # [zip], dotted keys
    keys: tuple[str, ...]  # grid columns of cells.csv, in file order (zip keys last)
    cells: tuple[Cell, ...]
    fingerprint: str  # SHA-256 over every cell's id and resolved scenario (not the paths given)


@dataclass(frozen=True)
class SweepResult:
    out_dir: Path
    n_cells: int
    n_skipped: int  # finished before this invocation
    n_ok: int  # ok after this invocation (all cells)
    n_failed: int  # failed after this invocation (all cells)
    wall_s: float  # wall time of this invocation [s]


class SweepFile(StrictModel):
    """A sweep file's own keys (the module doc); its scenario keys are checked cell by cell by
    the scenario's model."""

    base: str = Field(min_length=1, description="the base scenario file, relative to the sweep file")
    name: str | None = Field(None, min_length=1, description="the sweep's name (default: the file's stem)")
    overrides: dict[str, Any] = Field({}, description="dotted scenario keys applied to every cell")
    grid: dict[str, Any] = Field({}, description="dotted scenario keys -> lists: their product")
    zip: dict[str, Any] = Field({}, description="dotted scenario keys -> lists of one length, varied jointly")


def _flatten(table: dict[str, Any], where: str, prefix: str = "") -> dict[str, Any]:
    """``{"demand": {"rate_main_vps": [...]}}`` -> ``{"demand.rate_main_vps": [...]}``.

    Values that are lists end a key; a table inside a grid (not a list) continues it.
    """
    out: dict[str, Any] = {}
    for k, v in table.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            sub = _flatten(v, where, key + ".")
            if not sub:
                raise ConfigError(f"{where}.{key}: empty table; give a list of values")
            out.update(sub)
        else:
            out[key] = v
    return out


def _slug(value: Any) -> str:
    if isinstance(value, bool):
        text = "true" if value else "false"
    elif isinstance(value, float):
        text = repr(value)
    elif isinstance(value, str | int):
        text = str(value)
    else:
        text = json.dumps(value, separators=(",", ":"), sort_keys=True)
    slug = re.sub(r"[^A-Za-z0-9._+-]+", "-", text).rstrip("-")
    if not text.startswith("-"):  # a minus sign is kept: -5.0 and 5.0 are different cells
        slug = slug.lstrip("-")
    return slug or "-"


def _short_hash(obj: Any, n: int = 8) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:n]


def _labels(keys: Sequence[str]) -> dict[str, str]:
    """Short label per key for cell ids: the last dotted part, unless two keys share it."""
    last = [k.rsplit(".", 1)[-1] for k in keys]
    return {k: (s if last.count(s) == 1 else k) for k, s in zip(keys, last, strict=True)}


def cell_id(values: dict[str, Any], labels: dict[str, str]) -> str:
    """Readable, deterministic id: ``rate_main_vps=0.2__controller=aggressive__seed=0``."""
    if not values:
        return "base"
    text = "__".join(f"{labels[k]}={_slug(v)}" for k, v in values.items())
    if len(text) > _MAX_ID_LEN:
        text = text[: _MAX_ID_LEN - 9].rstrip("_-") + "-" + _short_hash(values)
    return text


def load_sweep(path: str | Path) -> SweepPlan:
    """Read and validate a sweep file and every cell's scenario (nothing is run or written)."""
    p = Path(path)
    data, text = read_toml_text(p, "sweep file")
    try:
        sf = SweepFile.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(f"{p}: {one_line_error(exc)}") from None
    base = (p.resolve().parent / sf.base).resolve()
    if not base.is_file():
        raise ConfigError(f"{p}: base: scenario file not found: {base}")
    name = sf.name or p.stem
    fixed = flatten_dotted(sf.overrides)
    grid = _flatten(sf.grid, "grid")
    zipped = _flatten(sf.zip, "zip")
    for where, table in (("grid", grid), ("zip", zipped)):
        for k, vals in table.items():
            if not isinstance(vals, list) or not vals:
                raise ConfigError(f"{p}: {where}.{k}: must be a non-empty list of values (got {vals!r})")
            seen = [json.dumps(v, sort_keys=True) for v in vals]
            dup = next((v for v, s in zip(vals, seen, strict=True) if seen.count(s) > 1), None)
            if dup is not None:
                raise ConfigError(f"{p}: {where}.{k}: the value {dup!r} is listed twice")
    lengths = {len(v) for v in zipped.values()}
    if len(lengths) > 1:
        shown = ", ".join(f"{k} ({len(v)})" for k, v in zipped.items())
        raise ConfigError(f"{p}: zip: every list must have the same length, got {shown}")
    for a, b, label in ((grid, zipped, "grid and zip"), (fixed, grid, "overrides and grid"),
                        (fixed, zipped, "overrides and zip")):  # fmt: skip
        both = sorted(set(a) & set(b))
        if both:
            raise ConfigError(f"{p}: key {both[0]!r} is in both {label}; give it once")
    named = [("grid.controller", v) for v in grid.get("controller", [])]
    named += [("zip.controller", v) for v in zipped.get("controller", [])]
    named += [("overrides.controller", fixed["controller"])] if "controller" in fixed else []
    for source, v in named:
        controllers.check_name(v, f"{p}: {source}")

    base_sc = load_scenario(base, fixed)
    if "controller" not in fixed and "controller" not in grid and "controller" not in zipped:
        controllers.check_name(base_sc.controller, f"{base}: controller")
    keys = (*grid, *zipped)
    labels = _labels(keys)
    axes: list[list[dict[str, Any]]] = [[{k: v} for v in vals] for k, vals in grid.items()]
    if zipped:
        n = len(next(iter(zipped.values())))
        axes.append([{k: vals[i] for k, vals in zipped.items()} for i in range(n)])
    cells: list[Cell] = []
    ids: dict[str, int] = {}
    for combo in itertools.product(*axes):
        values = {k: v for part in combo for k, v in part.items()}
        values = {k: values[k] for k in keys}  # file order
        overrides = {**fixed, **values}
        try:
            sc = load_scenario(base, overrides)
        except ConfigError as exc:
            raise ConfigError(f"{p}: cell {cell_id(values, labels)}: {exc}") from None
        cid = cell_id(values, labels)
        if cid in ids:  # two values that slug alike: keep ids unique and stable
            cid = f"{cid}-{_short_hash(values)}"
        ids[cid] = len(cells)
        cells.append(Cell(cid, values, overrides, _cell_toml(sc, p, cid)))
    # over ids and resolved scenarios only: the same sweep given by another path matches
    body = [[c.cell_id, c.scenario_toml.split("\n", 1)[1]] for c in cells]
    fingerprint = hashlib.sha256(json.dumps(body).encode()).hexdigest()
    return SweepPlan(
        path=p.resolve(),
        text=text,
        name=name,
        base=base,
        base_resolved=base_sc.resolved(),
        fixed=fixed,
        grid=grid,
        zipped=zipped,
        keys=keys,
        cells=tuple(cells),
        fingerprint=fingerprint,
    )


def _cell_toml(sc: Scenario, sweep: Path, cid: str) -> str:
    text = scenario_toml(sc.resolved())
    again = parse_scenario(tomllib.loads(text), source=f"{sweep}: cell {cid}")
    if again != sc:  # the written scenario must be the one validated
        raise ConfigError(f"{sweep}: cell {cid}: its scenario cannot be written back to TOML exactly")
    return f"# cell {cid} of the sweep {sweep.resolve()}: the fully resolved scenario\n" + text


# ------------------------------------------------------------------- the worker
# ------------------------------------------------------------------ the folder
def cells_columns(plan: SweepPlan) -> list[str]:
    """Columns of ``cells.csv``: id, grid keys, status, error, cell wall time, summary."""
    head = ["cell_id", *plan.keys, *STATUS_COLUMNS]
    return head + [c for c in SUMMARY_COLUMNS if c not in head]


def read_csv(path: Path | io.StringIO) -> list[dict[str, str]]:
    """The rows of a CSV as text, every field as written (an empty one as ``""``)."""
    return pd.read_csv(path, dtype=str, keep_default_na=False).to_dict("records")


def _csv(columns: Sequence[str], rows: Sequence[dict[str, str]]) -> str:
    table = pd.DataFrame.from_records(list(rows), columns=list(columns)).fillna("nan")
    return csv_text(table)


def _text(v: Any) -> str:
    """A grid value as cells.csv text (booleans 0/1, shortest round-trip floats)."""
    if isinstance(v, bool):
        return str(int(v))
    if isinstance(v, float):
        return "nan" if math.isnan(v) else repr(v)
    if isinstance(v, str | int):
        return str(v)
    return json.dumps(v, separators=(",", ":"))


LOCK_FILE = ".sweep.lock"


def _is_lock_or_temporary(p: Path) -> bool:
    return p.is_file() and (p.name == LOCK_FILE or (p.name.startswith(".") and ".tmp" in p.name))


class _SweepDir:
    """The output folder; the driver is its only writer (guarded by a lock file)."""

    def __init__(self, plan: SweepPlan, out: Path, resume: bool) -> None:
        self.plan = plan
        self.out = out
        self.columns = cells_columns(plan)
        self.rows: dict[str, dict[str, str]] = {}
        self.resume = resume
        self.inspect()

    def inspect(self) -> None:
        """Accept the folder (empty, new, or this sweep's) or refuse it; again under the lock.

        A folder that holds only the lock file (and temporary files) is a sweep killed
        before it wrote ``sweep.json``: it counts as empty."""
        out, plan, resume = self.out, self.plan, self.resume
        meta_path = out / "sweep.json"
        if out.exists() and not out.is_dir():
            raise ConfigError(f"--out {out} exists and is not a folder")
        if meta_path.is_file():
            try:
                old = json.loads(meta_path.read_text())
            except json.JSONDecodeError:
                raise ConfigError(f"{meta_path}: not valid JSON; use a new --out folder") from None
            if old.get("fingerprint") != plan.fingerprint:
                raise ConfigError(
                    f"--out {out} holds another sweep ({old.get('sweep_file')}; its grid or base scenario "
                    "differs from this one); use a new --out folder"
                )
            self.meta = old
        elif out.is_dir() and any(not _is_lock_or_temporary(p) for p in out.iterdir()):
            if resume:
                raise ConfigError(f"--resume: {out} holds no sweep (no sweep.json); run without --resume")
            raise ConfigError(
                f"--out {out} is a folder that holds no sweep (no sweep.json); give an empty or new one"
            )
        elif resume and not out.is_dir():
            raise ConfigError(f"--resume: {out} holds no sweep (no such folder); run without --resume")
        else:
            self.meta = {}
        self._load_rows()

    @contextlib.contextmanager
    def locked(self) -> Iterator[None]:
        self.out.mkdir(parents=True, exist_ok=True)
        lock = open(self.out / LOCK_FILE, "w")  # held for the whole sweep
        try:
            try:
                import fcntl

                fcntl.flock(lock.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
            except ImportError:  # not POSIX: no lock
                pass
            except OSError:
                raise ConfigError(f"--out {self.out}: another sweep is writing to this folder") from None
            self.inspect()  # what a sweep that held the lock until now wrote counts
            yield
        finally:
            lock.close()

    def start(self, command: Sequence[str] | None, backend: str, workers: int) -> None:
        """Write sweep.json; load the rows of cells.csv; drop stale temporary files."""
        for tmp in itertools.chain(self.out.glob(".*.tmp"), self.out.glob("cells/*/.*.tmp")):
            tmp.unlink(missing_ok=True)
        plan = self.plan
        invocations = list(self.meta.get("invocations", []))
        now = {
            "command": list(command) if command is not None else None,
            "backend": backend,
            "workers": workers,
            "started": datetime.now(UTC).isoformat(timespec="seconds"),
            "versions": {**versions(), **_ray_version()},
            "git_commit": git_commit(),
        }
        if invocations:
            first = invocations[0]
            for what in ("git_commit", "versions"):
                if first.get(what) != now[what]:
                    log.warning(
                        "%s differs from the sweep's first invocation (%s -> %s): cells run now may not "
                        "match the finished ones; use a new --out folder for a clean sweep",
                        what, first.get(what), now[what],
                    )  # fmt: skip
        invocations.append(now)
        self.meta = {
            "name": plan.name,
            "sweep_file": str(plan.path),
            "sweep_toml": plan.text,
            "base_scenario": str(plan.base),
            "base_resolved": plan.base_resolved,
            "overrides": plan.fixed,
            "grid": plan.grid,
            "zip": plan.zipped,
            "keys": list(plan.keys),
            "cells": [{"cell_id": c.cell_id, "values": c.values} for c in plan.cells],
            "fingerprint": plan.fingerprint,
            "invocations": invocations,
        }
        atomic_write(self.out / "sweep.json", json.dumps(self.meta, indent=2, default=str) + "\n")
        self._load_rows()  # again, now under the lock

    def _load_rows(self) -> None:
        """The rows of an existing cells.csv (of this sweep's cells)."""
        self.rows = {}
        csv_path = self.out / "cells.csv"
        if csv_path.is_file():
            ids = {c.cell_id for c in self.plan.cells}
            for r in read_csv(csv_path):
                if r.get("cell_id") in ids:
                    self.rows[r["cell_id"]] = {c: r.get(c, "nan") for c in self.columns}

    def finished(self, cid: str) -> bool:
        row = self.rows.get(cid)
        return row is not None and row["status"] == "ok" and (self.out / "cells" / cid / "run.json").is_file()

    def record(self, cell: Cell, outcome: CellOutcome) -> None:
        """Write the cell's folder (run.json last), then rewrite cells.csv."""
        folder = self.out / "cells" / cell.cell_id
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "run.json").unlink(missing_ok=True)  # not finished until rewritten
        for old in folder.iterdir():
            if old.is_file() and old.name not in outcome.files and old.name != "cell.json":
                old.unlink()
        atomic_write(
            folder / "cell.json", json.dumps({"cell_id": cell.cell_id, "values": cell.values}) + "\n"
        )
        for fname, text in outcome.files.items():
            if fname != "run.json":
                atomic_write(folder / fname, text)
        row = {c: "nan" for c in self.columns}
        row.update({k: _text(v) for k, v in cell.values.items()})
        row["cell_id"] = cell.cell_id
        sc = tomllib.loads(cell.scenario_toml)
        row["controller"], row["seed"] = str(sc["controller"]), str(sc["seed"])
        row["status"] = "ok" if outcome.ok else "failed"
        row["error"] = outcome.error
        row["cell_wall_s"] = repr(float(outcome.wall_s))
        if outcome.ok:
            summary = read_csv_text(outcome.files["summary.csv"])[0]
            for c in SUMMARY_COLUMNS:
                if c not in cell.values:
                    row[c] = summary.get(c, "nan")
            atomic_write(folder / "run.json", outcome.files["run.json"])
        self.rows[cell.cell_id] = row
        ordered = [self.rows[c.cell_id] for c in self.plan.cells if c.cell_id in self.rows]
        atomic_write(self.out / "cells.csv", _csv(self.columns, ordered))


def read_csv_text(text: str) -> list[dict[str, str]]:
    return read_csv(io.StringIO(text))


def _ray_version() -> dict[str, str]:
    from importlib import metadata

    try:
        return {"ray": metadata.version("ray")}
    except metadata.PackageNotFoundError:
        return {}


# ----------------------------------------------------------------- the backends
OnDone = Callable[[CellOutcome], None]
CellRunner = Callable[[CellTask], CellOutcome]  # runs one cell in a worker (default `run_cell`)


def _died(t: CellTask, exc: BaseException) -> CellOutcome:
    msg = (
        f"a worker process died while this cell was in flight ({_one_line(exc)}); "
        "run the sweep again to retry it"
    )
    return CellOutcome(t.cell_id, False, msg, {"error.txt": msg + "\n"}, math.nan)


def _check_reachable(address: str) -> None:
    """Fail fast (Ray itself retries for minutes) when nothing listens at ``host:port``."""
    hostport = address.removeprefix("ray://")
    host, _, port = hostport.rpartition(":")
    if not host or not port.isdigit():
        return  # "auto" or another form Ray resolves itself
    try:
        socket.create_connection((host, int(port)), timeout=5).close()
    except OSError as exc:
        raise ConfigError(
            f"--ray-address {address}: nothing answers there ({exc.strerror or exc}); start the cluster "
            "with `ray start --head` and give the address it prints"
        ) from None


@dataclass(frozen=True)
class _RaySession:
    remote: Any  # the remote run_cell
    limit: int  # cells in flight at most


@contextlib.contextmanager
def _ray_session(
    workers: int | None, address: str | None, runner: CellRunner | None = None
) -> Iterator[_RaySession]:
    """Connect to (or start) Ray; shut down on exit what was started here."""
    try:
        import ray
    except ImportError:
        raise ConfigError("--backend ray needs Ray: pip install 'cavmerge[study]'") from None
    started = not ray.is_initialized()
    opts: dict[str, Any] = {"num_cpus": 1, "max_calls": 1, "max_retries": 1}
    if started:
        init: dict[str, Any] = {
            "include_dashboard": False,
            "log_to_driver": False,
            "logging_level": logging.WARNING,
        }
        if address:
            _check_reachable(address)
            opts["runtime_env"] = {"env_vars": dict(THREAD_ENV)}  # the cluster's workers: one thread each
            try:
                ray.init(address=address, **init)
            except (ConnectionError, RuntimeError, ValueError) as exc:
                raise ConfigError(
                    f"--ray-address {address}: cannot connect to Ray: {_one_line(exc)}"
                ) from None
        else:
            with thread_env():  # the local workers inherit the environment of the raylet
                ray.init(num_cpus=workers, **init)
    try:
        limit = workers or max(1, int(ray.cluster_resources().get("CPU", 1)))
        yield _RaySession(ray.remote(**opts)(runner or run_cell), limit)
    finally:
        if started:
            ray.shutdown()


def _run_ray(tasks: list[CellTask], session: _RaySession, on_done: OnDone) -> None:
    """One Ray task per cell, each in a fresh worker process; at most ``session.limit`` in flight."""
    import ray
    from ray.exceptions import RayError

    pending = list(reversed(tasks))
    inflight: dict[Any, CellTask] = {}
    try:
        while pending or inflight:
            while pending and len(inflight) < session.limit:
                t = pending.pop()
                inflight[session.remote.remote(t)] = t
            done, _ = ray.wait(list(inflight), num_returns=1)
            for ref in done:
                t = inflight.pop(ref)
                try:
                    outcome = ray.get(ref)
                except RayError as exc:  # the worker process died (run_cell never raises)
                    outcome = _died(t, exc)
                on_done(outcome)
    finally:
        for ref in inflight:
            ray.cancel(ref, force=True)


# ----------------------------------------------------------------------- sweep
def run_sweep(
    sweep: str | Path,
    out_dir: str | Path,
    workers: int | None = None,
    backend: Backend = "local",
    ray_address: str | None = None,
    resume: bool = False,
    steps: bool = False,
    quiet: bool = False,
    command: Sequence[str] | None = None,
    cell_runner: CellRunner | None = None,
) -> SweepResult:
    """Run every unfinished cell of a sweep file into ``out_dir``; returns the counts.

    ``workers``: cells in flight at once (default: the CPUs of this machine; on a Ray
    cluster, its CPUs). ``backend``: ``"local"`` (spawn process pool) or ``"ray"``
    (``ray_address``: an existing cluster, else a local Ray with ``workers`` CPUs).
    ``cell_runner``: runs one `CellTask` in a worker (default `run_cell`).
    """
    t0 = time.perf_counter()
    if backend not in ("local", "ray"):
        raise ConfigError(f"--backend must be 'local' or 'ray', got {backend!r}")
    if workers is not None and workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {workers}")
    if ray_address and backend != "ray":
        raise ConfigError("--ray-address needs --backend ray")
    plan = load_sweep(sweep)
    out = check_output_dir(out_dir)  # also a finished sweep: its sweep.json gets this invocation
    folder = _SweepDir(plan, out, resume)
    by_id = {c.cell_id: c for c in plan.cells}
    n_cpu = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    n_workers = workers or (None if (backend == "ray" and ray_address) else n_cpu)
    todo = [c for c in plan.cells if not folder.finished(c.cell_id)]
    # Ray is connected (or started) before anything is written: a wrong address writes nothing
    use_ray = backend == "ray" and bool(todo)
    session_cm = _ray_session(n_workers, ray_address, cell_runner) if use_ray else contextlib.nullcontext()
    with session_cm as session:
        with folder.locked():
            folder.start(command, backend, n_workers or (session.limit if session else 0))
            todo = [c for c in plan.cells if not folder.finished(c.cell_id)]
            n_skipped = len(plan.cells) - len(todo)
            log.info("sweep %s: %d cells, %d finished before", plan.name, len(plan.cells), n_skipped)
            argv = list(command) if command is not None else None
            tasks = [CellTask(c.cell_id, c.scenario_toml, steps, argv) for c in todo]
            from tqdm import tqdm

            bar = tqdm(
                total=len(plan.cells),
                initial=n_skipped,
                desc="cells",
                unit="cell",
                disable=quiet,
                file=sys.stderr,
            )
            with bar:

                def on_done(outcome: CellOutcome) -> None:
                    folder.record(by_id[outcome.cell_id], outcome)
                    if not outcome.ok:
                        log.warning("cell %s failed: %s", outcome.cell_id, outcome.error)
                    bar.update(1)

                if tasks and session is not None:
                    _run_ray(tasks, session, on_done)
                elif tasks:
                    run_cells(tasks, min(n_workers or 1, len(tasks)), on_done, cell_runner, died=_died)
    n_ok = sum(folder.finished(c.cell_id) for c in plan.cells)
    n_failed = sum(folder.rows.get(c.cell_id, {}).get("status") == "failed" for c in plan.cells)
    return SweepResult(out, len(plan.cells), n_skipped, n_ok, n_failed, time.perf_counter() - t0)


def one_line(res: SweepResult) -> str:
    return (
        f"{res.n_cells} cells ({res.n_skipped} finished before): {res.n_ok} ok, {res.n_failed} failed, "
        f"wall {res.wall_s:.1f} s -> {res.out_dir / 'cells.csv'}"
    )
