"""Parallel speed-up of `cavmerge sweep` (local backend): the same sweep with 1 and 2 workers.

The sweep: `scenarios/tiny.toml` with ``demand.n_vehicles`` = ``--vehicles`` (default
12) over 2 controllers x ``--cells``/2 seeds (default 8 cells), run by
`cavmerge.study.sweep.run_sweep` into a fresh temporary folder for each worker count (nothing
is resumed). Each worker count is timed around the whole `run_sweep` call, so the
worker processes' start-up (spawn, imports, loading the compiled MPC) counts.

What it prints: per worker count the sweep's wall time and the sum of the cells' own
wall times (``cell_wall_s``, the work), then the speed-up wall(1) / wall(2), then ONE
line of JSON (``speedup``, ``target_speedup`` = 1.8 on a 2-core machine). The cells'
non-timing values of the two sweeps are also compared (``same_values``).

The machine's own ceiling is measured too (``machine_speedup``): the same number of
pure-Python CPU-bound tasks (no I/O, no shared state) in a spawn pool of 1 and of 2
processes. On a virtual machine whose vCPUs share physical cores with other guests
this is well below 2, and no sweep can beat it; ``efficiency`` = speedup /
machine_speedup. A second ceiling uses the project's own numerics as the task
(``numeric_speedup``: 8 tasks of 600 MPC-CBF solves and plant steps each, compiled
CasADi + NumPy, no SUMO and no I/O): what two processes of this kind of work get from the machine.

    .venv/bin/python benchmarks/sweep_scaling.py [--vehicles 12] [--cells 8] [--workers 1 2]
"""

from __future__ import annotations

import argparse
import csv
import json
import multiprocessing
import os
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from cavmerge.study.sweep import TIMING_COLUMNS, run_sweep

TINY = Path(__file__).resolve().parent.parent / "scenarios" / "tiny.toml"
TARGET_SPEEDUP = 1.8  # wall(1 worker) / wall(2 workers) on a 2-core machine


def sweep_text(n_vehicles: int, n_cells: int) -> str:
    seeds = list(range(max(1, n_cells // 2)))
    return (
        f'base = "{TINY}"\nname = "scaling"\n\n[overrides]\ndemand.n_vehicles = {n_vehicles}\n\n'
        f'[grid]\ncontroller = ["conservative", "aggressive"]\nseed = {seeds}\n'
    )


def _burn(n: int) -> float:
    """Pure-Python CPU work; returns its wall time [s]."""
    t0 = time.perf_counter()
    acc = 0
    for i in range(n):
        acc += i * i % 7
    return time.perf_counter() - t0


def _pool_speedup(
    task: Callable[[int], float], warm: int, n: int, workers: tuple[int, int], tasks: int
) -> tuple[float, float, float]:
    """``(wall(lo), wall(hi), wall(lo) / wall(hi))`` of ``tasks`` calls ``task(n)`` in spawn
    pools of ``workers`` processes (each pool started and warmed with ``task(warm)`` first)."""
    ctx = multiprocessing.get_context("spawn")
    walls = []
    for w in workers:
        with ctx.Pool(w) as pool:
            pool.map(task, [warm] * w)  # start the processes (and load the solver) before timing
            t0 = time.perf_counter()
            pool.map(task, [n] * tasks, chunksize=1)
            walls.append(time.perf_counter() - t0)
    return walls[0], walls[1], walls[0] / walls[1]


def machine_speedup(
    workers: tuple[int, int], tasks: int = 8, n: int = 12_000_000
) -> tuple[float, float, float]:
    """``(wall(lo), wall(hi), wall(lo) / wall(hi))`` of ``tasks`` CPU-bound tasks in spawn pools."""
    return _pool_speedup(_burn, 1000, n, workers, tasks)


def _solve_many(n: int) -> float:
    """``n`` MPC-CBF solves of the benchmark's kind (compiled CasADi + NumPy, no SUMO, no
    I/O): a follower behind a leader, θ changing every solve; returns the wall time [s]."""
    import numpy as np

    from cavmerge.control.dynamics import VehicleLimits, plant_step
    from cavmerge.control.geometry import MergeGeometry
    from cavmerge.control.mpc import MPC
    from cavmerge.control.prediction import predict_along_lane
    from cavmerge.control.theta import Theta

    geom, lim = MergeGeometry(), VehicleLimits()
    mpc = MPC(geom, lim)
    mpc.problem.prepare(mpc.settings.solver)  # load/compile before timing
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    done = 0
    while done < n:
        x = np.array([*geom.point("main", 0.0), geom.heading("main", 0.0), 12.0])
        s_lead = 20.0
        mpc.reset()
        for _ in range(60):
            if done >= n:
                break
            ip = predict_along_lane(geom, "main", s_lead, 10.0, mpc.settings.horizon, mpc.settings.dt_s)
            theta = Theta.from_action(rng.uniform(-1, 1, Theta.size()))
            res = mpc.solve("ego", x, "main", theta, ip, None)
            x = plant_step(x, res.u, mpc.settings.dt_s, lim)
            s_lead += 10.0 * mpc.settings.dt_s
            done += 1
    return time.perf_counter() - t0


def numeric_speedup(workers: tuple[int, int], tasks: int = 8, n: int = 600) -> tuple[float, float, float]:
    """Like `machine_speedup` with the project's own numerics (MPC solves) as the task."""
    return _pool_speedup(_solve_many, 1, n, workers, tasks)


def read(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicles", type=int, default=12, help="demand.n_vehicles of each cell")
    ap.add_argument("--cells", type=int, default=8, help="cells (2 controllers x cells/2 seeds)")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    args = ap.parse_args()

    results: dict[int, dict[str, float]] = {}
    rows: dict[int, list[dict[str, str]]] = {}
    with tempfile.TemporaryDirectory(prefix="cavmerge_scaling_") as tmp:
        sweep = Path(tmp) / "scaling.toml"
        sweep.write_text(sweep_text(args.vehicles, args.cells))
        for w in args.workers:
            out = Path(tmp) / f"w{w}"
            t0 = time.perf_counter()
            res = run_sweep(sweep, out, workers=w, quiet=True)
            wall = time.perf_counter() - t0
            rows[w] = read(out / "cells.csv")
            work = sum(float(r["cell_wall_s"]) for r in rows[w])
            results[w] = {"wall_s": wall, "cells_wall_sum_s": work, "ok": res.n_ok, "failed": res.n_failed}
            print(
                f"{w} worker(s): {res.n_ok}/{res.n_cells} cells ok, {wall:.1f} s wall, {work:.1f} s cell work"
            )
    lo, hi = min(args.workers), max(args.workers)
    speedup = results[lo]["wall_s"] / results[hi]["wall_s"]
    m_lo, m_hi, ceiling = machine_speedup((lo, hi))
    print(
        f"machine ceiling (CPU-bound tasks): {m_lo:.1f} s with {lo}, {m_hi:.1f} s with {hi} processes, "
        f"{ceiling:.2f}x"
    )
    n_lo, n_hi, numeric = numeric_speedup((lo, hi))
    print(
        f"numeric ceiling (MPC solves, no SUMO/I-O): {n_lo:.1f} s with {lo}, {n_hi:.1f} s with {hi} "
        f"processes, {numeric:.2f}x"
    )
    strip = [[{k: v for k, v in r.items() if k not in TIMING_COLUMNS} for r in rows[w]] for w in args.workers]
    same = all(s == strip[0] for s in strip)
    print(f"speed-up {lo} -> {hi} workers: {speedup:.2f}x (target >= {TARGET_SPEEDUP}x); same values: {same}")
    print(
        json.dumps(
            {
                "benchmark": "sweep_scaling",
                "cells": args.cells,
                "vehicles_per_cell": args.vehicles,
                "cpus": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
                **{f"wall_s_{w}_workers": round(results[w]["wall_s"], 3) for w in args.workers},
                **{
                    f"cell_work_s_{w}_workers": round(results[w]["cells_wall_sum_s"], 3) for w in args.workers
                },
                "speedup": round(speedup, 3),
                "target_speedup": TARGET_SPEEDUP,
                "machine_speedup": round(ceiling, 3),
                "efficiency": round(speedup / ceiling, 3),
                "numeric_speedup": round(numeric, 3),
                "numeric_efficiency": round(speedup / numeric, 3),
                "same_values": same,
            }
        )
    )


if __name__ == "__main__":
    main()
