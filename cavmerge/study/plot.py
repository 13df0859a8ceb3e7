"""Figures (PNG, matplotlib Agg) from the CSVs of a sweep folder or of a run folder.

Only the files a sweep or run wrote are read (``cells.csv`` + ``sweep.json``;
``steps.csv`` + ``run.json``), never a simulation.

Sweep folder (``cells.csv``) -> ``metrics_vs_<x>.png``: average travel time, ½u², fuel,
infeasible steps, breaches and collisions per run against ``x``, one line per
controller (and per value of any other grid key except the seed), each point the mean
over the runs (seeds) at that ``x`` with the sample std as error bar. ``x`` defaults to
the total arrival rate ``rate_total_vps`` = ``demand.rate_main_vps`` +
``demand.rate_merge_vps`` [veh/s] (a rate that is not a grid key is the base
scenario's, from ``sweep.json``); any numeric ``cells.csv`` column can be chosen.

Run folder with ``steps.csv`` (``cavmerge run --steps``) -> the panels of the paper's
Fig. 3/4:

* ``snapshot.png`` -- the merge (lane centrelines and edges from
  `cavmerge.control.geometry`) with every vehicle at one time (a rectangle of the
  scenario's length and `VEHICLE_WIDTH_M`, centred on its (x, y), turned by ψ; CAVs
  blue, human-driven grey, infeasible at that step red) and its last 3 s of track;
* ``inputs.png``   -- acceleration and steering of every CAV over time against their bounds;
* ``cbf.png``      -- b_rear, b_merge, b_left, b_right over time for the chosen vehicles;
* ``theta.png``    -- θ over time for the chosen vehicles: class-K gains and CLF rates
  (``theta_alpha*``, ``theta_c_*``), and the weights (``theta_w_*``, log scale).

Defaults: the chosen vehicles are the two CAVs with the most infeasible steps (ties:
the lowest b_merge); the snapshot time is the first infeasible step, else the time with
the most vehicles in the control zone.
"""

from __future__ import annotations

import json
import math
import re
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from cavmerge.errors import ConfigError
from cavmerge.io import atomic_save, check_output_dir
from cavmerge.run.visual import VEHICLE_WIDTH_M
from cavmerge.study.table import ITEMS, controller_order, numeric, read_cells, with_throughput

TRAIL_S = 3.0  # track drawn behind each vehicle in the snapshot [s]
DPI = 120
RATE_KEYS = ("demand.rate_main_vps", "demand.rate_merge_vps")
SWEEP_METRICS = (
    *((col, label.replace("Total infeasibility", "Infeasible")) for _, label, col, _ in ITEMS[:4]),
    ("breaches", "Breaches [per run]"),
    ("collisions", "Collisions [per run]"),
)
CBF_COLUMNS = (
    ("b_rear", "b_rear, rear-end [m²/s²]"),
    ("b_merge", "b_merge, safe merging [m]"),
    ("b_left", "b_left, left boundary [m]"),
    ("b_right", "b_right, right boundary [m]"),
)


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_folder(
    folder: str | Path,
    x: str | None = None,
    time_s: float | None = None,
    vehicles: str | Sequence[str] | None = None,
    out_dir: str | Path | None = None,
    animate: bool = False,
    stride: int = 1,
    y: str | None = None,
) -> list[Path]:
    """Figures of a sweep folder (``cells.csv``) or a run folder (``steps.csv``); their paths.

    A sweep with ``y``: heat maps over ``x`` x ``y`` (`plot_heatmaps`) instead of the lines.

    ``animate``: instead, the animation of a run folder (`cavmerge.study.animate`, ``stride``:
    one frame every N recorded steps)."""
    d = Path(folder)
    out = Path(out_dir) if out_dir is not None else d
    if d.is_dir():  # (a missing folder is reported below)
        check_output_dir(out)
    if animate:
        if (d / "cells.csv").is_file() or (d / "progress.csv").is_file():
            raise ConfigError(f"--animate: {d} is not a run folder; give a run folder with steps.csv")
        from cavmerge.study.animate import animate_run

        return animate_run(d, out, stride=stride)
    if (d / "cells.csv").is_file():
        if y is not None:
            return plot_heatmaps(d, out, x=x, y=y)
        return [plot_sweep(d, out, x=x)]
    if (d / "steps.csv").is_file():
        ids = vehicles.split(",") if isinstance(vehicles, str) else vehicles
        return plot_run(d, out, time_s=time_s, vehicles=ids)
    if (d / "progress.csv").is_file():
        return [plot_training(d, out)]
    if (d / "run.json").is_file():
        raise ConfigError(f"{d}: this run folder has no steps.csv; run it with --steps to plot it")
    raise ConfigError(
        f"{d}: neither a sweep folder (cells.csv), a run folder with steps.csv "
        "nor a training folder (progress.csv)"
    )


# ----------------------------------------------------------------- training
# (column of progress.csv, panel title); rollout/ columns are per logging interval, eval/
# columns per evaluation (the same seeded episodes every time)
TRAINING_PANELS = (
    (("rollout/ep_rew_mean", "eval/mean_reward"), "episode return"),
    (("rollout/success_rate", "eval/success_rate"), "share of episodes reaching the exit"),
    (("mpc/infeasible_rate", "safety/breach_rate"), "infeasible / breaching steps (share)"),
    (("train/actor_loss", "train/critic_loss"), "losses"),
    (("train/ent_coef",), "entropy coefficient"),
    (("rollout/ep_len_mean", "eval/mean_ep_length"), "episode length [steps]"),
)


def _smooth(y: np.ndarray, n: int) -> np.ndarray:
    """Trailing moving average over ``n`` points (NaN-free input)."""
    if n <= 1 or len(y) < n:
        return y
    c = np.cumsum(np.insert(y, 0, 0.0))
    head = c[1:n] / np.arange(1, n)
    return np.concatenate([head, (c[n:] - c[:-n]) / n])


def plot_training(folder: Path, out: Path) -> Path:
    """Training curves of a ``cavmerge train`` folder (from its progress.csv) -> training.png."""
    rows = _text_rows(folder / "progress.csv")
    if not rows:
        raise ConfigError(f"{folder / 'progress.csv'} has no rows yet")
    steps = _col(rows, "time/total_timesteps")
    plt = _pyplot()
    fig, axes = plt.subplots(2, 3, figsize=(15, 7.5))
    for ax, (cols, title) in zip(axes.ravel(), TRAINING_PANELS, strict=True):
        for col in cols:
            y = _col(rows, col)
            ok = np.isfinite(y) & np.isfinite(steps)
            if not ok.any():
                continue
            xs, ys = steps[ok], y[ok]
            if col.startswith("eval/"):
                ax.plot(xs, ys, "o-", ms=3, label=col)
            else:
                colour = "C0" if col == cols[0] else "C1"
                ax.plot(xs, ys, lw=0.5, alpha=0.35, color=colour)
                ax.plot(xs, _smooth(ys, 20), lw=1.5, color=colour, label=f"{col} (avg of 20)")
        ax.set_title(title)
        ax.set_xlabel("env steps")
        ax.grid(alpha=0.3)
        if ax.lines:
            ax.legend(fontsize=7)
    fig.suptitle(f"cavmerge train: {folder.name}")
    fig.tight_layout()
    out.mkdir(parents=True, exist_ok=True)
    path = out / "training.png"
    atomic_save(lambda tmp: fig.savefig(tmp, dpi=110), path)
    plt.close(fig)
    return path


# ------------------------------------------------------------------- sweeps
def _fnum(text: str | None) -> float:
    try:
        return float(text) if text not in (None, "") else math.nan
    except ValueError:
        return math.nan


def _base_value(meta: dict, key: str) -> float:
    node: Any = meta.get("base_resolved", {})
    for part in key.split("."):
        node = node.get(part, {}) if isinstance(node, dict) else {}
    return float(node) if isinstance(node, int | float) else math.nan


def sweep_x(cells: pd.DataFrame, meta: dict, x: str | None) -> tuple[str, str, pd.Series]:
    """``(name, axis label, values)`` of the x axis per row of a text cells.csv."""
    if x is None or x == "rate_total_vps":
        parts = [
            numeric(cells, [k])[k] if k in cells.columns else pd.Series(_base_value(meta, k), cells.index)
            for k in RATE_KEYS
        ]
        return "rate_total_vps", "total arrival rate, main + merging road [veh/s]", parts[0] + parts[1]
    if x not in cells.columns:
        cols = ", ".join(c for c in cells.columns if c not in ("cell_id", "status", "error"))
        raise ConfigError(f"--x {x!r}: not a column of cells.csv; choose rate_total_vps or one of: {cols}")
    vals = numeric(cells, [x])[x]
    if vals.isna().all():
        raise ConfigError(f"--x {x!r}: the column is not numeric")
    return x, x, vals


def plot_sweep(folder: Path, out: Path, x: str | None = None) -> Path:
    """``metrics_vs_<x>.png``: each metric against ``x``, a line per controller, error bars."""
    cells, meta = read_cells(folder)
    ok = cells[cells["status"] == "ok"]
    if ok.empty:
        raise ConfigError(f"{folder}: cells.csv has no finished (status ok) cell yet")
    xname, xlabel, xs = sweep_x(ok, meta, x)
    skip = {"seed", "controller", xname, *(RATE_KEYS if xname == "rate_total_vps" else ())}
    other = [k for k in meta.get("keys", []) if k not in skip and k in ok.columns]
    rank = {c: i for i, c in enumerate(controller_order(ok["controller"]))}
    metrics = [col for col, _ in SWEEP_METRICS]
    data = numeric(ok, metrics).assign(
        _rank=ok["controller"].map(rank), controller=ok["controller"], **{k: ok[k] for k in other}, _x=xs
    )
    series_keys = ["_rank", "controller", *other]
    by_point = data.groupby([*series_keys, "_x"], sort=True)[metrics]
    mean = by_point.mean()
    std = by_point.std(ddof=1).fillna(0.0)  # one run at a point: no error bar
    plt = _pyplot()
    fig, axes = plt.subplots(2, 3, figsize=(15, 8), constrained_layout=True)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    series = mean.index.droplevel("_x").unique()
    for ax, (col, label) in zip(axes.flat, SWEEP_METRICS, strict=True):
        for i, key in enumerate(series):
            m, sd = mean.loc[key, col], std.loc[key, col]
            name = ", ".join(
                [key[1], *(f"{k.rsplit('.', 1)[-1]}={v}" for k, v in zip(other, key[2:], strict=True))]
            )
            ax.errorbar(
                m.index, m.to_numpy(), yerr=sd.to_numpy(), marker="o", capsize=3, label=name,
                color=colours[i % len(colours)],
            )  # fmt: skip
        ax.set_xlabel(xlabel)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes.flat[0].legend(fontsize=8)
    n_runs = int(by_point.size().max())
    fig.suptitle(f"{meta.get('name', folder.name)}: mean ± std over runs (up to {n_runs} per point)")
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"metrics_vs_{re.sub(r'[^A-Za-z0-9_.-]+', '_', xname)}.png"
    atomic_save(lambda tmp: fig.savefig(tmp, dpi=DPI), path)
    plt.close(fig)
    return path


# (name, title, cells.csv columns summed per run, how the runs of a point combine)
HEATMAP_METRICS: tuple[tuple[str, str, tuple[str, ...], str], ...] = (
    ("collisions", "collisions [Σ over runs, pairs, every vehicle]", ("collisions",), "sum"),
    (
        "breaches",
        "breaches [Σ over runs, every CAV that entered]",
        ("breaches", "breaches_not_counted"),
        "sum",
    ),
    ("stuck", "vehicles left in the CZ at the time cap [Σ over runs]", ("in_zone_at_cap",), "sum"),
    (
        "infeasible",
        "infeasible steps [per run, every CAV that entered]",
        ("infeasible_total", "infeasible_not_counted"),
        "mean",
    ),
    ("travel_time", "travel time, waits included [s]", ("travel_time_s_mean",), "mean"),
    ("fuel", "fuel [mL]", ("fuel_ml_mean",), "mean"),
    ("half_u2", "½u² [m²/s³]", ("half_u2_mean",), "mean"),
    ("throughput", "throughput through MP [veh/h, every vehicle]", ("throughput_vph",), "mean"),
    ("admission_wait", "admission wait [s]", ("admission_wait_s_mean",), "mean"),
)


def heatmap_values(cells: pd.DataFrame, x: str, y: str) -> pd.DataFrame:
    """Per (controller, x, y) of the ok cells of a text cells.csv (with ``throughput_vph``,
    `table.with_throughput`): one column per `HEATMAP_METRICS` name and ``runs``."""
    ok = cells[cells["status"] == "ok"]
    cols = sorted({c for _, _, parts, _ in HEATMAP_METRICS for c in parts})
    vals = numeric(ok, cols)
    data = pd.DataFrame({"controller": ok["controller"], x: numeric(ok, [x])[x], y: numeric(ok, [y])[y]})
    for name, _, parts, _ in HEATMAP_METRICS:
        per_run = vals[list(parts)]
        data[name] = per_run.sum(axis=1, min_count=len(parts))
    g = data.groupby(["controller", x, y], sort=False)
    out = pd.DataFrame(
        {
            name: g[name].sum(min_count=1) if how == "sum" else g[name].mean()
            for name, _, _, how in HEATMAP_METRICS
        }
    )
    out["runs"] = g.size()
    return out.reset_index()


def plot_heatmaps(folder: Path, out: Path, x: str | None, y: str) -> list[Path]:
    """``heatmap_<metric>.png`` for each of `HEATMAP_METRICS`: ``y`` (rows) x ``x`` (columns,
    default ``demand.rate_main_vps``), one panel per controller, each point's value written in
    its square (empty: no finished run there)."""
    cells, meta = read_cells(folder)
    x = x or RATE_KEYS[0]
    for key, flag in ((x, "--x"), (y, "--y")):
        if key not in cells.columns:
            cols = ", ".join(c for c in cells.columns if c not in ("cell_id", "status", "error"))
            raise ConfigError(f"{flag} {key!r}: not a column of cells.csv; choose one of: {cols}")
    if not (cells["status"] == "ok").any():
        raise ConfigError(f"{folder}: cells.csv has no finished (status ok) cell yet")
    table = heatmap_values(with_throughput(cells, folder), x, y)
    ctrls = controller_order(table["controller"])
    xs, ys = sorted(table[x].unique()), sorted(table[y].unique(), reverse=True)
    plt = _pyplot()
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, title, _, _ in HEATMAP_METRICS:
        width = max(2.7 * len(ctrls) + 0.6, 5.0)
        fig, axes = plt.subplots(1, len(ctrls), figsize=(width, 3.2), squeeze=False, layout="constrained")
        grid_all = [
            table[table["controller"] == c]
            .pivot(index=y, columns=x, values=name)
            .reindex(index=ys, columns=xs)
            for c in ctrls
        ]
        finite = np.concatenate([g.to_numpy(dtype=float).ravel() for g in grid_all])
        finite = finite[np.isfinite(finite)]
        lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
        for ax, ctrl, grid in zip(axes[0], ctrls, grid_all, strict=True):
            arr = grid.to_numpy(dtype=float)
            im = ax.imshow(arr, aspect="auto", cmap="viridis", vmin=lo, vmax=hi if hi > lo else lo + 1)
            ax.set_xticks(range(len(xs)), [f"{v:g}" for v in xs], fontsize=7)
            ax.set_yticks(range(len(ys)), [f"{v:g}" for v in ys], fontsize=7)
            ax.set_title(ctrl, fontsize=8)
            ax.set_xlabel(x, fontsize=7)
            for (i, j), v in np.ndenumerate(arr):
                if np.isfinite(v):
                    text = f"{v:.0f}" if abs(v) >= 100 else f"{v:.3g}"
                    ax.text(j, i, text, ha="center", va="center", fontsize=5.5, color="w")
        axes[0][0].set_ylabel(y, fontsize=7)
        fig.colorbar(im, ax=axes[0].tolist(), shrink=0.8)
        fig.suptitle(f"{meta.get('name', folder.name)}: {title}", fontsize=8)
        path = out / f"heatmap_{name}.png"
        atomic_save(lambda tmp, f=fig: f.savefig(tmp, dpi=DPI), path)
        plt.close(fig)
        paths.append(path)
    return paths


# --------------------------------------------------------------------- runs
def _text_rows(path: Path) -> list[dict[str, str]]:
    """The rows of a CSV, every field as its text (an empty one as ``""``)."""
    return pd.read_csv(path, dtype=str, keep_default_na=False).to_dict("records")


def _read_steps(path: Path) -> dict[str, list[dict[str, str]]]:
    """steps.csv rows (as text) per vehicle, in time order."""
    steps = pd.read_csv(path, dtype=str, keep_default_na=False)
    steps = steps.iloc[np.argsort(steps["time_s"].astype(float).to_numpy(), kind="stable")]
    return {str(vid): g.to_dict("records") for vid, g in steps.groupby("vehicle_id", sort=False)}


def _col(rows: Sequence[dict[str, str]], name: str) -> np.ndarray:
    return np.array([_fnum(r.get(name)) for r in rows])


def choose_vehicles(per: dict[str, list[dict[str, str]]], n: int = 2) -> list[str]:
    """The ``n`` CAVs with the most infeasible steps (ties: the lowest b_merge, then id)."""

    def rank(vid: str) -> tuple:
        rows = per[vid]
        bm = _col(rows, "b_merge")
        low = float(np.nanmin(bm)) if np.isfinite(bm).any() else math.inf
        return (-sum(r["infeasible"] == "1" for r in rows), low, vid)

    cavs = [v for v, rows in per.items() if rows and rows[0].get("is_cav") == "1"]
    return sorted(cavs, key=rank)[:n]


def snapshot_time(per: dict[str, list[dict[str, str]]]) -> float:
    """The first infeasible step, else the sample time with the most vehicles."""
    infeasible = [float(r["time_s"]) for rows in per.values() for r in rows if r["infeasible"] == "1"]
    if infeasible:
        return min(infeasible)
    counts: dict[float, int] = defaultdict(int)
    for rows in per.values():
        for r in rows:
            counts[round(float(r["time_s"]), 6)] += 1
    return max(counts, key=lambda t: (counts[t], -t))


def _geometry(meta: dict) -> Any:
    from cavmerge.config import GeometryConfig

    return GeometryConfig.model_validate(meta["scenario"]["geometry"]).params()


def plot_run(
    folder: Path, out: Path, time_s: float | None = None, vehicles: Sequence[str] | None = None
) -> list[Path]:
    """The four PNGs of a run folder with steps.csv (see the module docstring)."""
    per = _read_steps(folder / "steps.csv")
    if not per:
        raise ConfigError(f"{folder}/steps.csv has no rows")
    meta = json.loads((folder / "run.json").read_text()) if (folder / "run.json").is_file() else {}
    if "scenario" not in meta:
        raise ConfigError(
            f"{folder}: run.json with the resolved scenario is needed for the geometry and bounds"
        )
    chosen = [v.strip() for v in vehicles if v.strip()] if vehicles else choose_vehicles(per)
    unknown = [v for v in chosen if v not in per]
    if unknown:
        raise ConfigError(
            f"--vehicles: no vehicle {unknown[0]!r} in steps.csv; ids: {', '.join(sorted(per)[:20])}"
        )
    t_snap = snapshot_time(per) if time_s is None else float(time_s)
    if time_s is not None:
        t_lo = min(float(rows[0]["time_s"]) for rows in per.values())
        t_hi = max(float(rows[-1]["time_s"]) for rows in per.values())
        if not t_lo <= t_snap <= t_hi:
            raise ConfigError(
                f"--time {time_s:g}: steps.csv covers {t_lo:g} s to {t_hi:g} s; give a time in it"
            )
    title = f"{meta.get('controller', '')}, seed {meta.get('seed', '')} ({folder.name})"
    out.mkdir(parents=True, exist_ok=True)
    plt = _pyplot()
    paths = [
        _snapshot(plt, per, meta, chosen, t_snap, title, out / "snapshot.png"),
        _inputs(plt, per, meta, chosen, title, out / "inputs.png"),
        _cbf(plt, per, chosen, title, out / "cbf.png"),
        _theta(plt, per, chosen, title, out / "theta.png"),
    ]
    return paths


def _snapshot(
    plt: Any, per: dict, meta: dict, chosen: Sequence[str], t: float, title: str, path: Path
) -> Path:
    from matplotlib.patches import Polygon

    geom = _geometry(meta)
    length = float(meta["scenario"].get("vehicle", {}).get("length_m", 5.0))
    half_w = geom.lane_width_m / 2
    fig, ax = plt.subplots(figsize=(12, 6.5), constrained_layout=True)
    for road in ("main", "merge"):
        s = np.linspace(0.0, geom.total_length(road), 400)
        pts = np.array([geom.point(road, si) for si in s])
        psi = np.array([geom.heading(road, si) for si in s])
        normal = np.stack([-np.sin(psi), np.cos(psi)], axis=1)
        ax.plot(pts[:, 0], pts[:, 1], color="0.6", lw=0.8, ls="--")
        for side in (-1, 1):
            edge = pts + side * half_w * normal
            ax.plot(edge[:, 0], edge[:, 1], color="0.2", lw=1.2)
    ax.plot([0], [0], marker="x", color="k")
    ax.annotate("MP", (0, 0), textcoords="offset points", xytext=(4, -12))
    shown = 0
    for vid, rows in per.items():
        times = np.array([float(r["time_s"]) for r in rows])
        i = int(np.argmin(np.abs(times - t)))
        if not times[0] - 1e-6 <= t <= times[-1] + 1e-6:
            continue  # not in the control zone at t
        r = rows[i]
        x, y, psi = float(r["x_m"]), float(r["y_m"]), float(r["psi_rad"])
        c, s_ = math.cos(psi), math.sin(psi)
        corners = [
            (x + dx * c - dy * s_, y + dx * s_ + dy * c)
            for dx, dy in ((length / 2, VEHICLE_WIDTH_M / 2), (length / 2, -VEHICLE_WIDTH_M / 2),
                           (-length / 2, -VEHICLE_WIDTH_M / 2), (-length / 2, VEHICLE_WIDTH_M / 2))
        ]  # fmt: skip
        cav = r.get("is_cav") == "1"
        face = "tab:red" if r["infeasible"] == "1" else ("tab:blue" if cav else "0.6")
        ax.add_patch(Polygon(corners, closed=True, fc=face, ec="k", lw=1.5 if vid in chosen else 0.5))
        trail = [j for j in range(i + 1) if times[j] >= t - TRAIL_S]
        ax.plot(
            _col([rows[j] for j in trail], "x_m"), _col([rows[j] for j in trail], "y_m"), color=face, lw=1
        )
        ax.annotate(vid, (x, y), textcoords="offset points", xytext=(0, 8), ha="center", fontsize=8,
                    fontweight="bold" if vid in chosen else "normal")  # fmt: skip
        shown += 1
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(
        f"{title}: t = {t:.1f} s, {shown} vehicles (blue CAV, grey human-driven, red infeasible at this step)"
    )
    ax.grid(alpha=0.2)
    atomic_save(lambda tmp: fig.savefig(tmp, dpi=DPI), path)
    plt.close(fig)
    return path


def _inputs(plt: Any, per: dict, meta: dict, chosen: Sequence[str], title: str, path: Path) -> Path:
    veh = meta["scenario"].get("vehicle", {})
    bounds = {
        "a_mps2": (veh.get("a_min_mps2", -5.0), veh.get("a_max_mps2", 4.0)),
        "steer_rad": (-veh.get("steer_max_rad", math.pi / 4), veh.get("steer_max_rad", math.pi / 4)),
    }
    fig, axes = plt.subplots(2, 1, figsize=(12, 7), sharex=True, constrained_layout=True)
    panels = (("a_mps2", "acceleration a [m/s²]"), ("steer_rad", "steering φ [rad]"))
    for ax, (col, label) in zip(axes, panels, strict=True):
        for vid, rows in per.items():
            if rows[0].get("is_cav") != "1":
                continue
            em = vid in chosen
            ax.plot(_col(rows, "time_s"), _col(rows, col), lw=1.8 if em else 0.7, alpha=1 if em else 0.5,
                    label=vid if em else None)  # fmt: skip
        for b in bounds[col]:
            ax.axhline(b, color="tab:red", ls="--", lw=1)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(title="chosen", fontsize=8)
    axes[0].set_title(f"{title}: inputs of every CAV and their bounds (red dashes)")
    axes[1].set_xlabel("time [s]")
    atomic_save(lambda tmp: fig.savefig(tmp, dpi=DPI), path)
    plt.close(fig)
    return path


def _cbf(plt: Any, per: dict, chosen: Sequence[str], title: str, path: Path) -> Path:
    fig, axes = plt.subplots(2, 2, figsize=(12, 7), sharex=True, constrained_layout=True)
    for ax, (col, label) in zip(axes.flat, CBF_COLUMNS, strict=True):
        for vid in chosen:
            rows = per[vid]
            t, b = _col(rows, "time_s"), _col(rows, col)
            (line,) = ax.plot(t, b, label=vid)
            bad = np.array([r["infeasible"] == "1" for r in rows])
            if bad.any():
                ax.plot(t[bad], b[bad], "x", color=line.get_color(), ms=5)
        ax.axhline(0.0, color="k", lw=0.8)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel("time [s]")
    axes[0, 0].legend(fontsize=8)
    fig.suptitle(f"{title}: barrier values on the real trajectories (x: infeasible step; safe set b >= 0)")
    atomic_save(lambda tmp: fig.savefig(tmp, dpi=DPI), path)
    plt.close(fig)
    return path


def _theta(plt: Any, per: dict, chosen: Sequence[str], title: str, path: Path) -> Path:
    cols = [c for c in next(iter(per.values()))[0] if c.startswith("theta_")]
    gains = [c for c in cols if c.startswith(("theta_alpha", "theta_c_"))]
    weights = [c for c in cols if c not in gains]
    n = max(1, len(chosen))
    fig, axes = plt.subplots(
        n, 2, figsize=(13, 3.2 * n + 0.8), sharex=True, squeeze=False, constrained_layout=True
    )
    for row, vid in zip(axes, chosen, strict=False):
        rows = per[vid]
        t = _col(rows, "time_s")
        for ax, group, label in (
            (row[0], gains, "class-K gains, CLF rates [1/s]"),
            (row[1], weights, "weights"),
        ):
            for c in group:
                ax.plot(t, _col(rows, c), label=c.removeprefix("theta_"))
            ax.set_ylabel(f"{vid}: {label}")
            ax.grid(alpha=0.3)
        if weights:
            row[1].set_yscale("log")
        row[0].legend(fontsize=7, ncol=3)
        row[1].legend(fontsize=7, ncol=2)
    for ax in axes[-1]:
        ax.set_xlabel("time [s]")
    fig.suptitle(f"{title}: θ over time")
    atomic_save(lambda tmp: fig.savefig(tmp, dpi=DPI), path)
    plt.close(fig)
    return path
