"""The paper's Table I from a sweep folder: ``table.csv`` and ``table.md``.

Layout (paper Table I): one row per item, one column per controller, the baselines in
the paper's order (`PAPER_ORDER`) and then any other controller (e.g. ``rl``) in the
order of ``cells.csv``. Only cells with status ``ok`` count; every such cell is one run.

* Ave. travel time [s], Ave. ½u² [m²/s³], Ave. fuel consumption [mL]: mean ± std over
  the runs (seeds) of each run's mean over its CAVs (``*_mean`` of ``summary.csv``).
* Total infeasibility [steps]: mean ± std over the runs of each run's
  ``infeasible_total`` (infeasible (vehicle, step) solves of the run). The paper gives
  one number per controller; ``table.csv`` also has the sum over the runs.
* … of it from arrival: the part of it in each vehicle's unbroken run of infeasible steps
  from its first step in the CZ (``infeasible_at_entry``, see `cavmerge.metrics`): an
  arrival that starts outside (or just inside and closing on) a safe set, which no θ
  makes feasible at once.
* Ave. admission wait [s]: mean ± std over the runs of each run's mean wait at the origin
  (``entry.mode = "admission"``; it is part of the travel time).
* Entries outside a safe set, entry contract violations: summed over the runs (0 under
  admission unless the contract failed; see `cavmerge.control.entry`).
* Breaches, collisions: summed over the runs (``table.csv`` also has mean and std); a
  breach counts only after the vehicle has been inside that barrier's safe set.

The std over runs is the sample standard deviation (ddof = 1; ``nan`` for one run).
``--by KEY`` writes one block per value of a ``cells.csv`` column (e.g.
``demand.rate_main_vps``). ``table.csv`` is tidy for analysis: columns ``[KEY,] item,
stat, <controllers>`` with stat ``mean``, ``std``, ``sum`` and ``n`` (runs).
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Literal

import numpy as np

from cavmerge.errors import ConfigError
from cavmerge.io import atomic_write, check_output_dir

PAPER_ORDER = ("conservative", "moderately-conservative", "moderately-aggressive", "aggressive")

Shown = Literal["mean_std", "sum"]


# (item id, label, cells.csv column, what table.md shows)
ITEMS: tuple[tuple[str, str, str, Shown], ...] = (
    ("travel_time", "Ave. travel time [s]", "travel_time_s_mean", "mean_std"),
    ("half_u2", "Ave. ½u² [m²/s³]", "half_u2_mean", "mean_std"),
    ("fuel", "Ave. fuel consumption [mL]", "fuel_ml_mean", "mean_std"),
    ("infeasibility", "Total infeasibility [steps per run]", "infeasible_total", "mean_std"),
    ("infeasibility_at_entry", "… of it from arrival [steps per run]", "infeasible_at_entry", "mean_std"),
    ("admission_wait", "Ave. admission wait [s]", "admission_wait_s_mean", "mean_std"),
    ("unsafe_at_entry", "Entries outside a safe set [Σ over runs]", "unsafe_at_entry", "sum"),
    ("contract_violations", "Entry contract violations [Σ over runs]", "entry_contract_violations", "sum"),
    ("breaches", "Breaches [Σ over runs]", "breaches", "sum"),
    ("collisions", "Collisions [Σ over runs]", "collisions", "sum"),
)


def read_cells(sweep_dir: str | Path) -> tuple[list[dict[str, str]], dict]:
    """The rows of ``cells.csv`` and the content of ``sweep.json`` ({} if absent)."""
    d = Path(sweep_dir)
    path = d / "cells.csv"
    if not path.is_file():
        raise ConfigError(f"{d}: no cells.csv; give a sweep folder (cavmerge sweep SWEEP.toml --out DIR)")
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    meta_path = d / "sweep.json"
    meta = json.loads(meta_path.read_text()) if meta_path.is_file() else {}
    return rows, meta


def controller_order(names: Sequence[str]) -> list[str]:
    """The paper's baselines first (in its order), then the others in order of appearance."""
    seen = list(dict.fromkeys(names))
    return [c for c in PAPER_ORDER if c in seen] + [c for c in seen if c not in PAPER_ORDER]


def _floats(rows: Sequence[dict[str, str]], col: str) -> list[float]:
    vals = [float(r[col]) for r in rows if r.get(col) not in (None, "")]
    return [v for v in vals if not math.isnan(v)]


def stats(values: Sequence[float]) -> dict[str, float]:
    """mean, sample std (ddof 1; nan for one value), sum and n of the non-nan values."""
    v = np.asarray(values, dtype=float)
    n = len(v)
    return {
        "mean": float(v.mean()) if n else math.nan,
        "std": float(v.std(ddof=1)) if n > 1 else math.nan,
        "sum": float(v.sum()) if n else math.nan,
        "n": float(n),
    }


def _group_key(value: str) -> tuple[int, float, str]:
    try:
        return (0, float(value), value)
    except ValueError:
        return (1, 0.0, value)


def _num(v: float) -> str:
    return "nan" if math.isnan(v) else repr(float(v))


def _cell_text(s: dict[str, float], shown: Shown) -> str:
    if s["n"] == 0:
        return "–"
    if shown == "sum":
        return f"{s['sum']:g}"
    if math.isnan(s["std"]):
        return f"{s['mean']:.2f}"
    return f"{s['mean']:.2f} ± {s['std']:.2f}"


def build_table(
    rows: Sequence[dict[str, str]], by: str | None = None
) -> tuple[list[str], dict[str, dict[str, dict[str, dict[str, float]]]], dict[str, dict[str, int]]]:
    """``(controllers, {group: {item: {controller: stats}}}, {group: {controller: failed}})``."""
    if rows and by is not None and by not in rows[0]:
        cols = [c for c in rows[0] if c not in ("status", "error", "cell_id")]
        raise ConfigError(f"--by {by!r}: not a column of cells.csv; choose one of: {', '.join(cols[:12])} …")
    ok = [r for r in rows if r.get("status") == "ok"]
    if not ok:
        raise ConfigError("cells.csv has no finished (status ok) cell yet")
    controllers = controller_order([r["controller"] for r in rows])
    groups = sorted({r[by] for r in rows} if by else {""}, key=_group_key)
    out: dict[str, dict[str, dict[str, dict[str, float]]]] = {}
    failed: dict[str, dict[str, int]] = {}
    for g in groups:
        grows = [r for r in ok if by is None or r[by] == g]
        out[g] = {
            item: {c: stats(_floats([r for r in grows if r["controller"] == c], col)) for c in controllers}
            for item, _, col, _ in ITEMS
        }
        failed[g] = {
            c: sum(
                r.get("status") != "ok" and r["controller"] == c and (by is None or r[by] == g) for r in rows
            )
            for c in controllers
        }
    return controllers, out, failed


def write_table(sweep_dir: str | Path, by: str | None = None) -> list[Path]:
    """Write ``table.csv`` and ``table.md`` into the sweep folder; returns their paths."""
    d = Path(sweep_dir)
    rows, meta = read_cells(d)
    check_output_dir(d, "sweep folder")
    controllers, table, failed = build_table(rows, by)
    labels = {item: label for item, label, _, _ in ITEMS}
    shown = {item: s for item, _, _, s in ITEMS}

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow([*([by] if by else []), "item", "stat", *controllers])
    for g, items in table.items():
        for item, per in items.items():
            for stat in ("mean", "std", "sum", "n"):
                w.writerow([*([g] if by else []), item, stat, *(_num(per[c][stat]) for c in controllers)])
    csv_path = d / "table.csv"
    atomic_write(csv_path, buf.getvalue())

    name = meta.get("name", d.name)
    lines = [
        f"# Table I — {name}",
        "",
        "Mean ± std (sample std, ddof 1) over the runs (seeds) of each run's mean over its CAVs. "
        "Total infeasibility: mean ± std over the runs of each run's count of infeasible "
        "(vehicle, step) MPC solves (`infeasible_total`; the sum over the runs is in table.csv); "
        "“of it from arrival”: the part in each vehicle's unbroken run of infeasible steps from its "
        "first step in the CZ (`infeasible_at_entry`). "
        "Breaches and collisions: summed over the runs. Only cells with status ok count.",
    ]
    for g, items in table.items():
        lines.append("")
        if by:
            lines += [f"## {by} = {g}", ""]
        lines.append("| Item | " + " | ".join(controllers) + " |")
        lines.append("|---" * (len(controllers) + 1) + "|")
        for item, per in items.items():
            cells = [_cell_text(per[c], shown[item]) for c in controllers]
            lines.append(f"| {labels[item]} | " + " | ".join(cells) + " |")
        n_runs = [f"{int(items['travel_time'][c]['n'])}" for c in controllers]
        runs = [
            n + (f" ({failed[g][c]} failed)" if failed[g][c] else "")
            for n, c in zip(n_runs, controllers, strict=True)
        ]
        lines.append("| Runs | " + " | ".join(runs) + " |")
    md_path = d / "table.md"
    atomic_write(md_path, "\n".join(lines) + "\n")
    return [csv_path, md_path]
