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
  from its first step in the CZ (``infeasible_at_entry``, see `cavmerge.run.metrics`): an
  arrival that starts outside (or just inside and closing on) a safe set, which no θ
  makes feasible at once.
* Ave. admission wait [s]: mean ± std over the runs of each run's mean wait at the origin
  (``entry.mode = "admission"``; it is part of the travel time).
* Entries outside a safe set, entry contract violations: summed over the runs (0 under
  admission unless the contract failed; see `cavmerge.control.entry`).
* Breaches, collisions: summed over the runs (``table.csv`` also has mean and std); a
  breach counts only after the vehicle has been inside that barrier's safe set. The
  breaches of the CAVs that entered after the first ``n_vehicles`` had left (outside the
  means) have a row of their own, and so have the vehicles a run left in the CZ when it
  stopped at its time cap (a deadlock, not a result): every vehicle that entered counts.

* Throughput through MP [veh/h]: mean ± std over the runs of each run's `throughput_vph`
  (every vehicle of the run's vehicles.csv that crossed MP, human drivers too, over the
  time from the first arrival to the last crossing; read from each cell's vehicles.csv).

The std over runs is the sample standard deviation (ddof = 1; ``nan`` for one run).
``--by KEY`` writes one block per value of a ``cells.csv`` column (e.g.
``demand.rate_main_vps``), into files of its own: ``table_by_KEY.md`` and ``.csv``;
``--by KEY1,KEY2`` one block per combination (e.g. rate x CAV share for the envelope).
``table.csv`` is tidy for analysis: columns ``[KEY, ...] item, stat, <controllers>`` with
stat ``mean``, ``std``, ``sum`` and ``n`` (runs).
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Iterable
from pathlib import Path
from typing import Literal

import pandas as pd

from cavmerge.errors import ConfigError
from cavmerge.io import atomic_write, check_output_dir, csv_text

GROUP_SEP = "|"  # joins the values of several --by keys into one group label
PAPER_ORDER = ("conservative", "moderately-conservative", "moderately-aggressive", "aggressive")
STATS = ("mean", "std", "sum", "n")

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
    # the safety of every CAV that entered: those past the first n_vehicles to leave too
    (
        "breaches_not_counted",
        "… breaches of CAVs past the first n_vehicles [Σ over runs]",
        "breaches_not_counted",
        "sum",
    ),
    ("collisions", "Collisions [Σ over runs]", "collisions", "sum"),
    # every vehicle that crossed MP, human drivers too (`throughput_vph`, from vehicles.csv)
    ("throughput", "Throughput through MP [veh/h]", "throughput_vph", "mean_std"),
    ("in_zone_at_cap", "Vehicles left in the CZ at the time cap [Σ over runs]", "in_zone_at_cap", "sum"),
)


def throughput_vph(arrival_s: Iterable[float], mp_s: Iterable[float]) -> float:
    """Vehicles through MP per hour [veh/h]: the vehicles that crossed MP (``mp_s`` not NaN)
    over the time from the first arrival to the last crossing; NaN below two crossings."""
    arrivals = [float(a) for a in arrival_s]
    crossed = [float(t) for t in mp_s if not math.isnan(float(t))]
    if len(crossed) < 2 or not arrivals:
        return math.nan
    span = max(crossed) - min(arrivals)
    return 3600.0 * len(crossed) / span if span > 0 else math.nan


def with_throughput(cells: pd.DataFrame, sweep_dir: str | Path) -> pd.DataFrame:
    """``cells`` (text) with a ``throughput_vph`` column from each ok cell's vehicles.csv
    (`throughput_vph`; ``""`` where the cell has none)."""
    d = Path(sweep_dir)
    out = cells.copy()
    values = []
    for cid, status in zip(cells.get("cell_id", []), cells.get("status", []), strict=True):
        path = d / "cells" / str(cid) / "vehicles.csv"
        if status != "ok" or not path.is_file():
            values.append("")
            continue
        v = pd.read_csv(path, usecols=["arrival_time_s", "mp_time_s"])
        values.append(repr(throughput_vph(v["arrival_time_s"], v["mp_time_s"])))
    out["throughput_vph"] = values
    return out


def by_keys(by: str | None) -> list[str]:
    """The ``--by`` keys: none, one, or several separated by commas."""
    return [k.strip() for k in by.split(",") if k.strip()] if by else []


def read_cells(sweep_dir: str | Path) -> tuple[pd.DataFrame, dict]:
    """``cells.csv`` as text (every field as written, an empty one as ``""``) and the content
    of ``sweep.json`` ({} if absent). `cavmerge.load_sweep` gives the typed table."""
    d = Path(sweep_dir)
    path = d / "cells.csv"
    if not path.is_file():
        raise ConfigError(f"{d}: no cells.csv; give a sweep folder (cavmerge sweep SWEEP.toml --out DIR)")
    cells = pd.read_csv(path, dtype=str, keep_default_na=False)
    meta_path = d / "sweep.json"
    meta = json.loads(meta_path.read_text()) if meta_path.is_file() else {}
    return cells, meta


def controller_order(names: Iterable[str]) -> list[str]:
    """The paper's baselines first (in its order), then the others in order of appearance."""
    seen = list(dict.fromkeys(names))
    return [c for c in PAPER_ORDER if c in seen] + [c for c in seen if c not in PAPER_ORDER]


def numeric(cells: pd.DataFrame, columns: Iterable[str]) -> pd.DataFrame:
    """Those columns of a text table as floats (``""``, ``nan``, non-numbers and a column
    the table lacks: NaN)."""
    return cells.reindex(columns=list(columns)).apply(pd.to_numeric, errors="coerce").astype(float)


def _group_key(value: str) -> tuple[int, float, str]:
    try:
        return (0, float(value), value)
    except ValueError:
        return (1, 0.0, value)


def _cell_text(mean: float, std: float, total: float, n: float, shown: Shown) -> str:
    if n == 0:
        return "–"
    if shown == "sum":
        return f"{total:g}"
    if math.isnan(std):
        return f"{mean:.2f}"
    return f"{mean:.2f} ± {std:.2f}"


def build_table(cells: pd.DataFrame, by: str | None = None) -> tuple[list[str], pd.DataFrame, pd.DataFrame]:
    """``(controllers, table, failed)`` of a text ``cells.csv`` (`read_cells`).

    ``table``: index ``(group, item, stat)`` (group ``""`` without ``by``; stat in `STATS`),
    one column per controller; over the ok cells of each (group, controller), NaN values
    left out: mean, sample std (ddof 1), sum (NaN when no value) and n.
    ``failed``: index group, one column per controller, the cells not ok.
    """
    keys = by_keys(by)
    for key in keys:
        if len(cells) and key not in cells.columns:
            cols = [c for c in cells.columns if c not in ("status", "error", "cell_id")]
            raise ConfigError(
                f"--by {key!r}: not a column of cells.csv; choose one of: {', '.join(cols[:12])} …"
            )
    ok_mask = cells["status"] == "ok" if len(cells) else pd.Series(dtype=bool)
    if not ok_mask.any():
        raise ConfigError("cells.csv has no finished (status ok) cell yet")
    controllers = controller_order(cells["controller"])
    group = cells[keys].agg(GROUP_SEP.join, axis=1) if keys else pd.Series("", index=cells.index)
    groups = sorted(set(group), key=lambda g: tuple(_group_key(v) for v in g.split(GROUP_SEP)))
    item_of = {col: item for item, _, col, _ in ITEMS}
    values = numeric(cells, item_of).rename(columns=item_of)
    by_cell = values[ok_mask].groupby([group[ok_mask].rename("group"), cells["controller"][ok_mask]])
    agg = pd.concat(
        {
            "mean": by_cell.mean(),
            "std": by_cell.std(ddof=1),
            "sum": by_cell.sum(min_count=1),
            "n": by_cell.count().astype(float),
        },
        names=["stat"],
    )  # index (stat, group, controller), one column per item
    long = (
        agg.rename_axis(columns="item")
        .melt(ignore_index=False)
        .reset_index()
        .pivot(index=["group", "item", "stat"], columns="controller", values="value")
    )
    items = list(item_of.values())
    full = pd.MultiIndex.from_product([groups, items, STATS], names=["group", "item", "stat"])
    table = long.reindex(index=full, columns=controllers)
    n_rows = table.index.get_level_values("stat") == "n"
    table.loc[n_rows] = table.loc[n_rows].fillna(0.0)
    failed = (
        cells[~ok_mask]
        .groupby([group[~ok_mask].rename("group"), "controller"])
        .size()
        .unstack("controller")
        .reindex(index=groups, columns=controllers)
        .fillna(0)
        .astype(int)
    )
    return controllers, table.astype(float), failed


def table_stem(by: str | None) -> str:
    """The file name (without suffix) of a table: ``table``, or ``table_by_<KEY>`` with
    ``--by KEY``, so a table by one key never overwrites the plain one or another key's."""
    return "table" if not by else "table_by_" + re.sub(r"[^A-Za-z0-9_.+-]", "_", by)


def write_table(sweep_dir: str | Path, by: str | None = None) -> list[Path]:
    """Write ``table.csv`` and ``table.md`` (with ``by``: ``table_by_<by>.csv`` and ``.md``,
    `table_stem`) into the sweep folder; returns their paths."""
    d = Path(sweep_dir)
    cells, meta = read_cells(d)
    check_output_dir(d, "sweep folder")
    cells = with_throughput(cells, d)
    controllers, table, failed = build_table(cells, by)
    keys = by_keys(by)
    labels = {item: label for item, label, _, _ in ITEMS}
    shown = {item: s for item, _, _, s in ITEMS}

    tidy = table.rename_axis(columns=None).reset_index()
    if keys:  # one column per --by key, in front
        split = tidy["group"].str.split(GROUP_SEP, expand=True, regex=False)
        tidy = pd.concat([split.set_axis(keys, axis=1), tidy.drop(columns="group")], axis=1)
    else:
        tidy = tidy.drop(columns="group")
    csv_path = d / f"{table_stem(by)}.csv"
    atomic_write(csv_path, csv_text(tidy))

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
    for g, per_group in table.groupby(level="group", sort=False):
        lines.append("")
        if keys:
            lines += [
                "## " + ", ".join(f"{k} = {v}" for k, v in zip(keys, g.split(GROUP_SEP), strict=True)),
                "",
            ]
        lines.append("| Item | " + " | ".join(controllers) + " |")
        lines.append("|---" * (len(controllers) + 1) + "|")
        for item in labels:
            st = per_group.xs(item, level="item").droplevel("group")
            cells_md = [_cell_text(*(st.at[k, c] for k in STATS), shown[item]) for c in controllers]
            lines.append(f"| {labels[item]} | " + " | ".join(cells_md) + " |")
        # the ok runs: counted by collisions, which every run has (an all-human run has no CAV
        # travel time)
        n_runs = per_group.xs(("collisions", "n"), level=("item", "stat")).iloc[0]
        runs = [
            f"{int(n_runs[c])}" + (f" ({failed.at[g, c]} failed)" if failed.at[g, c] else "")
            for c in controllers
        ]
        lines.append("| Runs | " + " | ".join(runs) + " |")
    md_path = d / f"{table_stem(by)}.md"
    atomic_write(md_path, "\n".join(lines) + "\n")
    return [csv_path, md_path]
