"""Wall time of `cavmerge plot RUN --animate` on a paper-scale run (50 CAVs).

What it measures, in this process:

* the run: ``cavmerge run scenarios/paper.toml --steps`` (`cavmerge.api.run_scenario`)
  into a temporary folder, once (or ``--run DIR``: an existing run folder with steps.csv);
* the animation: `cavmerge.study.animate.animate_run` on that folder (read steps.csv, draw
  every frame, write run.gif, and run.mp4 where ffmpeg is on PATH), ``--repeat`` times;
  the median, and the frames, vehicle-steps and file sizes.

Target: under 60 s for the animation of a 50-CAV run (issue 14). Prints a few
readable lines, then ONE line of JSON.

    .venv/bin/python benchmarks/animate.py [--run DIR] [--stride 1] [--repeat 3]
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import pandas as pd

from cavmerge.api import run_scenario
from cavmerge.scenarios import PAPER
from cavmerge.study.animate import animate_run

TARGET_S = 60.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, help="run folder with steps.csv (default: run paper.toml now)")
    ap.add_argument("--stride", type=int, default=1)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    if args.repeat < 1:
        ap.error("--repeat must be >= 1")
    with tempfile.TemporaryDirectory(prefix="cavmerge_bench_anim_") as tmp:
        run_dir = args.run
        run_s = None
        if run_dir is None:
            t0 = time.perf_counter()
            run_dir = run_scenario(PAPER, out=Path(tmp) / "run", steps=True).folder
            run_s = time.perf_counter() - t0
            print(f"ran {PAPER.name} with --steps in {run_s:.1f} s")
        steps = pd.read_csv(run_dir / "steps.csv")
        times = []
        for _ in range(args.repeat):
            out = Path(tmp) / "anim"
            shutil.rmtree(out, ignore_errors=True)
            t0 = time.perf_counter()
            paths = animate_run(run_dir, out, stride=args.stride)
            times.append(time.perf_counter() - t0)
        sizes = {p.name: p.stat().st_size for p in paths}
    med = statistics.median(times)
    n_frames = -(-steps["time_s"].nunique() // args.stride)
    cavs = int(steps.loc[steps["is_cav"] == 1, "vehicle_id"].nunique())
    print(f"{cavs} CAVs, {len(steps)} vehicle-steps, {n_frames} frames (stride {args.stride})")
    print(f"animation: median {med:.2f} s over {args.repeat} (target < {TARGET_S:.0f} s); files {sizes}")
    result = {
        "animate_s_median": med,
        "animate_s": times,
        "frames": n_frames,
        "vehicle_steps": len(steps),
        "cavs": cavs,
        "files_bytes": sizes,
        "run_s": run_s,
        "target_s": TARGET_S,
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
