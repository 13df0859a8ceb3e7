"""Wall time of the paper-scale co-simulation: `scenarios/paper.toml`, in this process.

What it measures:

* build: the MPC-CBF's NLP built and its primary solver JIT-compiled (~7-10 s; ~1 s
  when the compiled solver is already in ~/.cache/cavmerge/jit), timed on its own BEFORE
  the run, with the scenario's settings. `cavmerge.control.mpc._problem`
  is cached per process, so the run's `MPC` (equal settings) reuses this solver and the
  run itself compiles nothing;
* the run: `cavmerge.experiment.run_scenario(..., steps=False, quiet=True)` into a
  temporary folder (SUMO network + routes + start, the co-simulation to the end,
  metrics and CSV writing), timed around the call; with ``--repeat`` the median over
  the repeats (all in this process, all reusing the compiled solver);
* before the first step: from the call to `run_scenario` to the first
  `MergeSimulation.step` (network, routes, SUMO start), the build excluded;
* vehicle-steps: the sum of the ``steps`` column of vehicles.csv (the rows of the
  vehicles that left the CZ), and vehicle-steps per second of the run's wall time;
* from the run's summary: MPC solve time median / p95 [ms], collisions, breaches,
  infeasible steps in total.

Prints a few readable lines, then ONE line of JSON: ``wall_s`` and ``run_wall_s`` are
the run's median wall time (compiled solver reused), ``wall_incl_build_s`` adds the
build, ``target_wall_s`` is the target for ``wall_s``.

``--solvers sqp,fatrop`` runs the scenario once per ``mpc.solver`` in this process
(the repeats interleaved: solver 1, solver 2, solver 1, ...) and adds ``solvers``
(per solver: wall, vehicle-steps/s, solve times, breaches, infeasible steps) and
``vehicle_steps_per_s_ratio`` (each solver's rate over the first one's) to the JSON;
the top-level numbers are the first solver's. The load average (``uptime``) at the
start and the end is in the JSON too: the machine may be shared.

    .venv/bin/python benchmarks/run_paper.py [--controller moderately-conservative] [--seed 0] [--repeat 1]
        [--solvers sqp,fatrop]   (without it: the scenario's solver, the default sqp)
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

from cavmerge import experiment
from cavmerge.config import load_scenario
from cavmerge.control.mpc import MPC, SOLVERS

SCENARIO = Path(__file__).resolve().parent.parent / "scenarios" / "paper.toml"
TARGET_WALL_S = 20.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--controller", default="moderately-conservative")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--solvers", default="", help="mpc.solver values, comma-separated")
    args = ap.parse_args()
    if args.repeat < 1:
        ap.error("--repeat must be >= 1")
    names = [n.strip() for n in args.solvers.split(",") if n.strip()] or [load_scenario(SCENARIO).mpc.solver]
    for n in names:
        if n not in SOLVERS or names.count(n) > 1:
            ap.error(f"--solvers: unknown or repeated solver {n!r} ({', '.join(SOLVERS)})")
    load_start = os.getloadavg()[0]

    scenarios = {n: load_scenario(SCENARIO, {"mpc.solver": n}) for n in names}
    builds: dict[str, float] = {}
    for n, sc in scenarios.items():
        t0 = time.perf_counter()
        mpc = MPC(sc.geometry_params(), sc.limits(), sc.barrier_params(), sc.mpc_settings())
        mpc.problem.prepare(mpc.settings.solver)
        builds[n] = time.perf_counter() - t0
        print(f"built + compiled the MPC ({n}, jit={mpc.settings.jit}) in {builds[n]:.2f} s")

    # time from the run_scenario call to the first co-simulation step (SUMO start etc.)
    sim_cls = experiment.MergeSimulation
    original_step = sim_cls.step
    first_step_at: list[float] = []

    def timed_step(self: experiment.MergeSimulation) -> None:
        if not first_step_at:
            first_step_at.append(time.perf_counter())
        original_step(self)

    walls: dict[str, list[float]] = {n: [] for n in names}
    before_first: dict[str, list[float]] = {n: [] for n in names}
    results: dict = {}
    sim_cls.step = timed_step  # type: ignore[method-assign]
    try:
        for k in range(args.repeat):
            for n, sc in scenarios.items():
                first_step_at.clear()
                with tempfile.TemporaryDirectory(prefix="cavmerge_bench_") as tmp:
                    t0 = time.perf_counter()
                    results[n] = experiment.run_scenario(
                        sc,
                        controller=args.controller,
                        seed=args.seed,
                        out_dir=Path(tmp) / "run",
                        steps=False,
                        quiet=True,
                    )
                    walls[n].append(time.perf_counter() - t0)
                before_first[n].append(first_step_at[0] - t0 if first_step_at else float("nan"))
                print(
                    f"run {k + 1}/{args.repeat} ({n}): {walls[n][-1]:.2f} s "
                    f"({before_first[n][-1]:.2f} s before 1st step)"
                )
    finally:
        sim_cls.step = original_step  # type: ignore[method-assign]

    per_solver = {}
    for n in names:
        s = results[n].summary
        wall = statistics.median(walls[n])
        vsteps = int(sum(int(v["steps"]) for v in results[n].vehicles))
        per_solver[n] = {
            "run_wall_s": round(wall, 3),
            "build_s": round(builds[n], 3),
            "vehicle_steps": vsteps,
            "vehicle_steps_per_s": round(vsteps / wall, 1),
            "solve_ms_median": round(float(s["solve_ms_median"]), 3),
            "solve_ms_p95": round(float(s["solve_ms_p95"]), 3),
            "collisions": int(s["collisions"]),
            "breaches": int(s["breaches"]),
            "infeasible_total": int(s["infeasible_total"]),
        }
    first = names[0]
    res, build_s = results[first], builds[first]
    walls_first, before_first_first = walls[first], before_first[first]

    s = res.summary
    run_wall = statistics.median(walls_first)
    vsteps = int(sum(int(v["steps"]) for v in res.vehicles))
    out = {
        "wall_s": round(run_wall, 3),
        "build_s": round(build_s, 3),
        "run_wall_s": round(run_wall, 3),
        "wall_incl_build_s": round(build_s + run_wall, 3),
        "before_first_step_s": round(statistics.median(before_first_first), 3),
        "repeat": args.repeat,
        "controller": args.controller,
        "seed": args.seed,
        "n_vehicles": int(s["n_vehicles"]),
        "vehicle_steps": vsteps,
        "vehicle_steps_per_s": round(vsteps / run_wall, 1),
        "solve_ms_median": round(float(s["solve_ms_median"]), 3),
        "solve_ms_p95": round(float(s["solve_ms_p95"]), 3),
        "collisions": int(s["collisions"]),
        "breaches": int(s["breaches"]),
        "infeasible_total": int(s["infeasible_total"]),
        "target_wall_s": TARGET_WALL_S,
        "solver": first,
        "solvers": per_solver,
        "vehicle_steps_per_s_ratio": {
            n: round(per_solver[n]["vehicle_steps_per_s"] / per_solver[first]["vehicle_steps_per_s"], 3)
            for n in names
        },
        "load_avg_start": round(load_start, 2),
        "load_avg_end": round(os.getloadavg()[0], 2),
    }
    print(
        f"{args.controller} seed {args.seed}: {out['n_vehicles']} vehicles, {vsteps} vehicle-steps; "
        f"wall {run_wall:.2f} s (median of {args.repeat}), {build_s + run_wall:.2f} s including the build; "
        f"{out['vehicle_steps_per_s']:.1f} vehicle-steps/s"
    )
    print(
        f"solve {out['solve_ms_median']:.2f} ms median, {out['solve_ms_p95']:.2f} ms p95; "
        f"collisions {out['collisions']}, breaches {out['breaches']}, infeasible {out['infeasible_total']}"
    )
    if len(names) > 1:
        for n, st in per_solver.items():
            print(
                f"{n:8s}: {st['vehicle_steps_per_s']:.1f} vehicle-steps/s "
                f"({out['vehicle_steps_per_s_ratio'][n]:.2f}x {first}), solve {st['solve_ms_median']:.2f} ms "
                f"median, breaches {st['breaches']}, infeasible {st['infeasible_total']}"
            )
    print(f"load average: {out['load_avg_start']} at the start, {out['load_avg_end']} at the end")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
