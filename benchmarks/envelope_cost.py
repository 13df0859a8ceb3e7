"""What the operating envelope costs: a 50-vehicle mixed run against a pure-CAV run, and the
envelope sweep's wall time.

* runs: `scenarios/paper.toml` (moderately-conservative, seed 0 by default) with 100 % CAVs
  and with ``--share`` CAVs (human drivers on SUMO's right of way, ``sequencing = "sdf"``,
  as `scenarios/envelope.toml` runs them), alternated in this process, ``--repeat`` times
  each; the median wall time of each and their ratio (the compiled solver is built once
  first and reused by both);
* ``--sweep DIR``: the wall time of a finished ``cavmerge sweep scenarios/envelope.toml
  --out DIR --workers 2`` (from its first invocation's start in ``sweep.json`` to the last
  write of ``cells.csv``), with its cells' count and the sum of their own wall times.

Prints a few readable lines, then ONE line of JSON (``pure_cav_wall_s``, ``mixed_wall_s``,
``mixed_over_pure``, ``sweep_wall_s`` ...). The load average at the start and the end is in
it too: the machine may be shared.

    .venv/bin/python benchmarks/envelope_cost.py [--share 0.5] [--repeat 3] [--sweep results/envelope]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from datetime import datetime
from pathlib import Path

import pandas as pd

from cavmerge.config import load_scenario
from cavmerge.control.mpc import MPC
from cavmerge.run import experiment
from cavmerge.scenarios import PAPER


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--controller", default="moderately-conservative")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--share", type=float, default=0.5, help="CAV share of the mixed run")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--sweep", type=Path, default=None, help="a finished envelope sweep folder")
    args = ap.parse_args()
    load0 = os.getloadavg()[0]
    cases = {
        "pure_cav": load_scenario(PAPER, {"sequencing": "sdf"}),
        "mixed": load_scenario(PAPER, {"sequencing": "sdf", "demand.cav_share": args.share}),
    }
    sc0 = cases["pure_cav"]
    mpc = MPC(sc0.geometry_params(), sc0.limits(), sc0.barrier_params(), sc0.mpc_settings())
    mpc.problem.prepare(mpc.settings.solver)
    walls: dict[str, list[float]] = {k: [] for k in cases}
    steps: dict[str, int] = {}
    with tempfile.TemporaryDirectory(prefix="cavmerge_envelope_cost_") as tmp:
        for rep in range(args.repeat):
            for name, sc in cases.items():
                t0 = time.perf_counter()
                res = experiment.run_scenario(
                    sc,
                    controller=args.controller,
                    seed=args.seed,
                    out_dir=Path(tmp) / f"{name}{rep}",
                    mpc=mpc,
                )
                walls[name].append(time.perf_counter() - t0)
                steps[name] = int(sum(m["steps"] for m in res.vehicles))
    out: dict[str, object] = {
        "controller": args.controller,
        "seed": args.seed,
        "share": args.share,
        "repeat": args.repeat,
        "pure_cav_wall_s": round(statistics.median(walls["pure_cav"]), 3),
        "mixed_wall_s": round(statistics.median(walls["mixed"]), 3),
        "pure_cav_vehicle_steps": steps["pure_cav"],
        "mixed_vehicle_steps": steps["mixed"],
    }
    out["mixed_over_pure"] = round(out["mixed_wall_s"] / out["pure_cav_wall_s"], 3)  # type: ignore[operator]
    pure, mixed = out["pure_cav_wall_s"], out["mixed_wall_s"]
    print(f"pure CAV: {pure} s; {args.share:.0%} CAVs: {mixed} s (median of {args.repeat})")
    if args.sweep is not None:
        meta = json.loads((args.sweep / "sweep.json").read_text())
        cells = pd.read_csv(args.sweep / "cells.csv")
        runs = meta["invocations"]
        started = datetime.fromisoformat(runs[0]["started"]).timestamp()
        # from its first invocation's start to the last write of cells.csv (a resumed sweep's
        # pauses included: run it in one go for the number)
        out["sweep_wall_s"] = round((args.sweep / "cells.csv").stat().st_mtime - started, 1)
        out["sweep_workers"] = sorted({r["workers"] for r in runs})
        out["sweep_invocations"] = len(runs)
        out["sweep_cells"] = len(cells)
        out["sweep_cells_wall_sum_s"] = round(float(cells["cell_wall_s"].sum()), 1)
        wall, workers = out["sweep_wall_s"], out["sweep_workers"]
        print(f"sweep {args.sweep}: {len(cells)} cells, wall {wall} s on {workers} workers")
    out["load_start"], out["load_end"] = round(load0, 2), round(os.getloadavg()[0], 2)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
