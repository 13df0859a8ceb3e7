"""The Python API: run a scenario, or load a run or a sweep folder, as pandas DataFrames.

In a notebook::

    import cavmerge

    run = cavmerge.run_scenario("scenarios/tiny.toml", controller="aggressive", seed=3)
    run.summary                                   # one row: summary.csv
    run.vehicles[["vehicle_id", "travel_time_s"]] # one row per vehicle: vehicles.csv
    run.steps.query("infeasible == 1")            # one row per vehicle-step: steps.csv
    run.folder                                    # the run folder it wrote

    cells = cavmerge.load_sweep("results/rate_sweep")   # cells.csv + typed grid values
    cells.groupby(["controller", "demand.rate_main_vps"])["travel_time_s_mean"].agg(["mean", "std"])

The CLI (`cavmerge run`, `cavmerge table`, ...) calls the same functions. Every table
has the columns of its CSV (docs/reference.md, "CSV columns"); flags are 0/1 integers, a missing
number is NaN and a missing id (``ip_id``, ``ic_id``, ``violated``, ``fallback``) is ``""``.
Importing :mod:`cavmerge` stays light: this module (and pandas, SUMO, CasADi) is loaded
on the first use of one of these names.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from cavmerge.errors import ConfigError
from cavmerge.io import read_table

if TYPE_CHECKING:  # pandas loads with the first table (`read_table`, `load_sweep`): not for `summary_line`
    import pandas as pd

    from cavmerge.config import Scenario
    from cavmerge.controllers import Controller

__all__ = ["Run", "load_run", "load_sweep", "run_scenario", "summary_line"]

SweepLevel = Literal["cells", "vehicles", "steps"]


@dataclass(frozen=True)
class Run:
    """One run: its folder and its tables (those of its CSVs)."""

    folder: Path
    vehicles: pd.DataFrame  # vehicles.csv: one row per vehicle that left the CZ
    summary: pd.DataFrame  # summary.csv: one row
    steps: pd.DataFrame | None  # steps.csv: one row per vehicle-step (None: not recorded)
    meta: dict[str, Any] = field(default_factory=dict, repr=False)  # run.json

    @property
    def summary_row(self) -> pd.Series:
        """The summary as one Series (``run.summary_row["travel_time_s_mean"]``)."""
        return self.summary.iloc[0]


def run_scenario(
    scenario: str | Path | Scenario,
    *,
    controller: str | Controller | None = None,
    seed: int | None = None,
    out: str | Path | None = None,
    steps: bool = False,
    progress: bool = False,
    policy: str | Path | None = None,
    gui: bool = False,
    sumo_backend: Literal["libsumo", "traci"] | None = None,
    command: Sequence[str] | None = None,
    sumo_outputs: Sequence[str] | None = None,
) -> Run:
    """Run one scenario (a file, a packaged name such as ``"paper"`` or ``"tiny"``, or a
    `Scenario`) to the end, write its run folder and return its tables.

    ``controller``: a registered name (`cavmerge.controllers`) or a controller object;
    ``controller``/``seed``: the scenario's unless given; ``out``: the run folder
    (default ``results/<scenario>-<controller>-seed<N>``); ``steps``: also write
    ``steps.csv`` (the returned ``steps`` table is there either way: the run streams its
    steps to a file, read back at the end; `cavmerge run` does not read it); ``progress``: a
    progress bar on stderr; ``policy``: the policy file of ``controller="rl"``;
    ``gui``: watch the run in sumo-gui (over TraCI; needs a display); ``sumo_backend``:
    how SUMO is driven, ``"libsumo"`` (in process, the default) or ``"traci"`` (the
    ``sumo`` binary over a socket: same CSVs, slower); ``sumo_outputs``: SUMO's own XML
    outputs into the run folder (any of ``"fcd"``, ``"tripinfo"``, ``"emission"``; default the
    scenario's ``[sumo] outputs``), as ``sumo_<kind>.xml``.
    Bad input raises `cavmerge.errors.ConfigError` before anything is run or written.
    """
    from cavmerge.run.experiment import run_scenario as _run

    res = _run(
        scenario,
        controller=controller,
        seed=seed,
        out_dir=out,
        steps=steps,
        quiet=not progress,
        command=command,
        policy=policy,
        gui=gui,
        sumo_backend=sumo_backend,
        return_steps=True,
        sumo_outputs=sumo_outputs,
    )
    meta = json.loads((res.out_dir / "run.json").read_text())
    return Run(res.out_dir, res.frames["vehicles"], res.frames["summary"], res.frames["steps"], meta)


def load_run(folder: str | Path) -> Run:
    """The tables of a finished run folder (``cavmerge run``, or a sweep's ``cells/<id>``)."""
    d = Path(folder)
    if not (d / "run.json").is_file():
        raise ConfigError(f"{d}: not a finished run folder (no run.json); give the --out of `cavmerge run`")
    steps = d / "steps.csv"
    return Run(
        folder=d,
        vehicles=read_table(d / "vehicles.csv"),
        summary=read_table(d / "summary.csv"),
        steps=read_table(steps) if steps.is_file() else None,
        meta=json.loads((d / "run.json").read_text()),
    )


def load_sweep(folder: str | Path, level: SweepLevel = "cells") -> pd.DataFrame:
    """A sweep folder (the ``--out`` of ``cavmerge sweep``) as one table, ready for
    ``groupby`` over its grid keys. (`cavmerge.study.sweep.load_sweep` is another thing: it
    reads and validates a sweep *file*.)

    ``level="cells"``: ``cells.csv`` (one row per cell: id, grid keys, status, error,
    summary), the grid columns holding the values of the sweep file (from
    ``sweep.json``, typed as there) rather than their text. ``"vehicles"`` /
    ``"steps"``: the ``vehicles.csv`` / ``steps.csv`` of every finished cell, each row
    prefixed with its cell's ``cell_id``, grid values, ``controller`` and ``seed``
    (``steps`` needs a sweep run with ``--steps``). The sweep's ``sweep.json`` is in
    ``.attrs["sweep"]``.
    """
    import pandas as pd

    from cavmerge.study.table import read_cells

    d = Path(folder)
    if level not in ("cells", "vehicles", "steps"):
        raise ConfigError(f"level must be 'cells', 'vehicles' or 'steps', got {level!r}")
    read_cells(d)  # the error of a folder that is not a sweep
    meta = json.loads((d / "sweep.json").read_text()) if (d / "sweep.json").is_file() else {}
    cells = read_table(d / "cells.csv")
    keys = [k for k in meta.get("keys", []) if k in cells.columns]
    if keys:
        grid = pd.DataFrame(
            [{"cell_id": c["cell_id"], **c["values"]} for c in meta.get("cells", [])],
            columns=["cell_id", *keys],
        )
        order = list(cells.columns)
        cells = cells.drop(columns=keys).merge(grid, on="cell_id", how="left")[order]
    if level == "cells":
        cells.attrs["sweep"] = meta
        return cells
    ok = cells[cells["status"] == "ok"]
    head = ["cell_id", *keys, *(c for c in ("controller", "seed") if c not in keys)]
    parts = []
    for _, cell in ok.iterrows():
        path = d / "cells" / str(cell["cell_id"]) / f"{level}.csv"
        if not path.is_file():
            raise ConfigError(f"{path}: missing; {level}.csv is written by a sweep run with --{level}")
        table = read_table(path)
        for k in reversed(head):
            table.insert(0, k, [cell[k]] * len(table))
        parts.append(table)
    if not parts:
        raise ConfigError(f"{d}: cells.csv has no finished (status ok) cell yet")
    out = pd.concat(parts, ignore_index=True)
    out.attrs["sweep"] = meta
    return out


def summary_line(summary: pd.Series | dict[str, Any], folder: str | Path) -> str:
    """The one line `cavmerge run` prints: the run's headline numbers with their units."""
    s = summary
    return (
        f"{s['controller']} seed {s['seed']}: {s['n_vehicles']} CAVs; travel time "
        f"{s['travel_time_s_mean']:.2f} ± {s['travel_time_s_std']:.2f} s (mean±sample std); "
        f"½u² {s['half_u2_mean']:.2f} m²/s³; fuel {s['fuel_ml_mean']:.2f} mL; "
        f"infeasible {s['infeasible_total']} steps ({s['infeasible_at_entry']} from arrival); "
        f"breaches {s['breaches']}; collisions {s['collisions']}; "
        f"MPC solve {s['solve_ms_median']:.2f} ms median; wall {s['wall_s']:.1f} s -> {folder}"
    )
