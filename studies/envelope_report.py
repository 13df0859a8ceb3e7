"""The envelope study's acceptance totals, from one or more (finished or partial) sweep
folders of `scenarios/envelope.toml` (e.g. a folder per controller group).

The per-point tables and heat maps are the product's own (`cavmerge table DIR --by
demand.rate_main_vps,demand.cav_share`, `cavmerge plot DIR --y demand.cav_share`); this
script writes both into the first folder unless ``--no-files``, and prints ONE line of JSON:
cells read, and per controller over the points with CAV share >= 0.3 (the acceptance's
region) the totals of breaches (every CAV that entered), collisions (pairs, every vehicle)
and vehicles left in the zone at the time cap; the all-human column's collisions; and the
lowest ratio of a controller's mean throughput through MP to the all-human reference's at
the same demand, and the points below 0.99 of it (``--tolerance``) with both values.

    .venv/bin/python studies/envelope_report.py results/envelope [MORE_FOLDERS ...] [--no-files]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pandas as pd

from cavmerge.study.plot import heatmap_values, plot_heatmaps
from cavmerge.study.table import read_cells, with_throughput, write_table

RATE, SHARE = "demand.rate_main_vps", "demand.cav_share"


def totals(values: pd.DataFrame, tolerance: float = 0.01) -> dict:
    """The acceptance's totals of `heatmap_values` over the grid; the throughput against the
    all-human reference at the same demand as a ratio, the points below ``1 - tolerance``
    listed (below saturation both equal the demand, and the ratio's noise is the last
    crossing's time: ~0.1-0.3 %)."""
    region = values[values[SHARE] >= 0.3]
    per = region.groupby("controller")[["breaches", "collisions", "stuck", "runs"]].sum().astype(int)
    hdv = values[values[SHARE] == 0.0]
    ref = hdv.groupby(RATE)["throughput"].mean()  # the same runs under every controller's name
    ratio = region["throughput"] / region[RATE].map(ref)
    low = region.assign(ratio=ratio)[ratio < 1.0 - tolerance]
    short = [
        {"controller": r.controller, "rate": r[RATE], "share": r[SHARE], "vph": round(r.throughput, 1),
         "all_hdv_vph": round(float(ref[r[RATE]]), 1), "ratio": round(r.ratio, 4)}
        for _, r in low.iterrows()
    ]  # fmt: skip
    return {
        "share_ge_0.3": per.to_dict(orient="index"),
        "all_hdv_collisions": int(hdv["collisions"].sum()),
        "all_hdv_runs": int(hdv["runs"].sum()),
        "throughput_ratio_min": region.assign(ratio=ratio)
        .groupby("controller")["ratio"]
        .min()
        .round(4)
        .to_dict(),
        f"throughput_below_{1 - tolerance:g}_of_all_hdv": short,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder", type=Path, help="a sweep folder of the envelope grid")
    ap.add_argument("more", type=Path, nargs="*", help="more sweep folders of the same grid")
    ap.add_argument("--no-files", action="store_true", help="only the JSON line (no table, no heat maps)")
    ap.add_argument("--tolerance", type=float, default=0.01, help="throughput ratio below 1 - this is listed")
    args = ap.parse_args()
    folders = (args.folder, *args.more)
    cells = pd.concat([with_throughput(read_cells(f)[0], f) for f in folders], ignore_index=True)
    values = heatmap_values(cells, RATE, SHARE)
    if not args.no_files:
        for f in folders:
            write_table(f, by=f"{RATE},{SHARE}")
            plot_heatmaps(f, f, x=RATE, y=SHARE)
    print(json.dumps({"cells": int((cells["status"] == "ok").sum()), **totals(values, args.tolerance)}))


if __name__ == "__main__":
    main()
