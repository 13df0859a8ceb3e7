"""Wall time of the paper-scale co-simulation: `scenarios/paper.toml`, in this process.

What it measures:

* build: the MPC-CBF's NLP built and its primary solver JIT-compiled (~7-10 s; ~1 s
  when the compiled solver is already in ~/.cache/cavmerge/jit), timed on its own BEFORE
  the run, with the scenario's settings. `cavmerge.control.mpc._problem`
  is cached per process, so the run's `MPC` (equal settings) reuses this solver and the
  run itself compiles nothing;
* the run: `cavmerge.run.experiment.run_scenario(..., steps=False, quiet=True)` into a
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

``--against REV`` (issue 28) compares this tree with the git revision REV (e.g. the main
commit before a change): it makes a temporary git worktree of REV, then runs
`benchmarks/paper_child.py` (one timed run of the paper scenario per process, the MPC built
before the clock starts) alternately on this tree and on REV's (this, REV, REV, this, ...:
``--repeat`` pairs), each in a fresh process with ``PYTHONPATH`` at its tree. Its JSON line
gives per tree the median wall time, vehicle-steps per second, the share of the wall time
inside the compiled solver code (``compiled_share``: the compiled CasADi calls and daqp's QPs,
timed by wrappers) and inside the MPC solver path as ``MPCResult.solve_ms`` times it
(``solve_share``), and the counts; then ``speedup_vs_against`` (this tree's vehicle-steps/s
over REV's, wall time) and ``cpu_speedup_vs_against`` (the same per second of the run's process
CPU time: on a shared machine the wall time is mostly time-slicing, the CPU time much less
so), ``speedup_pairs`` (each pair's REV wall time over this tree's: the two runs of a pair
are adjacent in time, so a machine that speeds up and slows down under other tenants' load
moves both) with its median ``speedup_pairs_median``, ``speedup_best`` (the fastest run of
REV over the fastest of this tree: the least disturbed of each), ``counts_equal``
(infeasible steps, breaches, collisions), and
``vehicles_csv_byte_equal`` / ``vehicles_csv_max_abs_diff`` (the first runs' vehicles.csv of
the two trees). Uncommitted changes of this tree are timed as they are (``this_dirty``).

    .venv/bin/python benchmarks/run_paper.py [--controller moderately-conservative] [--seed 0] [--repeat 1]
        [--solvers sqp,fatrop]   (without it: the scenario's solver, the default sqp)
        [--against REV]          (one solver only)
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import trees  # benchmarks/trees.py, beside this script

from cavmerge.config import load_scenario
from cavmerge.control.mpc import MPC, SOLVERS
from cavmerge.run import experiment
from cavmerge.scenarios import PAPER

ROOT = Path(__file__).resolve().parent.parent
SCENARIO = PAPER  # the default protocol (`cavmerge.scenarios.PAPER`)
CHILD = ROOT / "benchmarks" / "paper_child.py"
TARGET_WALL_S = 20.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--controller", default="moderately-conservative")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--solvers", default="", help="mpc.solver values, comma-separated")
    ap.add_argument("--against", default="", help="a git revision to compare this tree with")
    args = ap.parse_args()
    if args.repeat < 1:
        ap.error("--repeat must be >= 1")
    names = [n.strip() for n in args.solvers.split(",") if n.strip()] or [load_scenario(SCENARIO).mpc.solver]
    for n in names:
        if n not in SOLVERS or names.count(n) > 1:
            ap.error(f"--solvers: unknown or repeated solver {n!r} ({', '.join(SOLVERS)})")
    if args.against:
        if len(names) > 1:
            ap.error("--against compares one solver: give at most one in --solvers")
        print(json.dumps(against(args.against, names[0], args.controller, args.seed, args.repeat)))
        return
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


def _child(tree: Path, out: Path, solver: str, controller: str, seed: int) -> dict:
    """One timed run in a fresh process on ``tree`` (`benchmarks/paper_child.py`)."""
    args = [str(CHILD), "--scenario", str(tree / "scenarios" / "paper.toml"), "--out", str(out)]
    args += ["--solver", solver, "--controller", controller, "--seed", str(seed)]
    return trees.child_json(args, tree, "run")


def _vehicles_diff(a: Path, b: Path) -> tuple[bool, float]:
    """(byte-equal, largest absolute difference of the numeric columns) of two vehicles.csv."""
    import pandas as pd

    if a.read_bytes() == b.read_bytes():
        return True, 0.0
    A, B = pd.read_csv(a), pd.read_csv(b)
    if list(A.columns) != list(B.columns) or len(A) != len(B):
        return False, float("inf")
    worst = 0.0
    for c in A.columns:
        if pd.api.types.is_numeric_dtype(A[c]) and pd.api.types.is_numeric_dtype(B[c]):
            d = (A[c].astype(float) - B[c].astype(float)).abs().max()
            worst = max(worst, float(d) if d == d else 0.0)
        elif not A[c].equals(B[c]):
            return False, float("inf")
    return False, worst


def _summary(recs: list[dict]) -> dict:
    wall = statistics.median(r["wall_s"] for r in recs)
    first = recs[0]
    return {
        "run_wall_s": round(wall, 3),
        "walls_s": [round(r["wall_s"], 3) for r in recs],
        "vehicle_steps": first["vehicle_steps"],
        "vehicle_steps_per_s": round(first["vehicle_steps"] / wall, 1),
        "run_cpu_s": round(statistics.median(r["cpu_s"] for r in recs), 3),
        "vehicle_steps_per_cpu_s": round(
            first["vehicle_steps"] / statistics.median(r["cpu_s"] for r in recs), 1
        ),
        "compiled_share": round(statistics.median(r["compiled_s"] / r["wall_s"] for r in recs), 3),
        "solve_share": round(statistics.median(r["solve_s"] / r["wall_s"] for r in recs), 3),
        "solve_ms_median": round(statistics.median(r["solve_ms_median"] for r in recs), 3),
        "solve_ms_p95": round(statistics.median(r["solve_ms_p95"] for r in recs), 3),
        "collisions": first["collisions"],
        "breaches": first["breaches"],
        "infeasible_total": first["infeasible_total"],
        "counts_stable": len({(r["collisions"], r["breaches"], r["infeasible_total"]) for r in recs}) == 1,
    }


def against(rev: str, solver: str, controller: str, seed: int, repeat: int) -> dict:
    """This tree against git revision ``rev``: runs alternated, one process each (module doc)."""
    load_start = os.getloadavg()[0]
    recs: dict[str, list[dict]] = {"this": [], "against": []}
    with trees.worktree(rev) as (base_tree, commit), tempfile.TemporaryDirectory() as tmp_runs:
        runs = Path(tmp_runs)
        tree_of = {"this": ROOT, "against": base_tree}
        for k in range(repeat):
            for label in ("this", "against") if k % 2 == 0 else ("against", "this"):
                out = runs / f"{label}-{k}"
                recs[label].append(_child(tree_of[label], out, solver, controller, seed))
                print(f"run {k + 1}/{repeat} ({label}): {recs[label][-1]['wall_s']:.2f} s", file=sys.stderr)
        equal, max_diff = _vehicles_diff(
            runs / "this-0" / "vehicles.csv", runs / "against-0" / "vehicles.csv"
        )
    this, base = _summary(recs["this"]), _summary(recs["against"])
    counts = ("collisions", "breaches", "infeasible_total")
    # each pair's two runs are adjacent in time: their ratio sees the same machine (module doc)
    pairs = [b["wall_s"] / t["wall_s"] for t, b in zip(recs["this"], recs["against"], strict=True)]
    best = min(r["wall_s"] for r in recs["against"]) / min(r["wall_s"] for r in recs["this"])
    return {
        "against": rev,
        "against_commit": commit,
        "this_commit": trees.git("rev-parse", "HEAD"),
        "this_dirty": bool(trees.git("status", "--porcelain", "--untracked-files=no")),
        "solver": solver,
        "controller": controller,
        "seed": seed,
        "repeat": repeat,
        "this": this,
        "against_run": base,
        "speedup_vs_against": round(this["vehicle_steps_per_s"] / base["vehicle_steps_per_s"], 3),
        "cpu_speedup_vs_against": round(this["vehicle_steps_per_cpu_s"] / base["vehicle_steps_per_cpu_s"], 3),
        "speedup_pairs": [round(r, 3) for r in pairs],
        "speedup_pairs_median": round(statistics.median(pairs), 3),
        "speedup_best": round(best, 3),
        "compiled_share": this["compiled_share"],
        "solve_share": this["solve_share"],
        "counts_equal": all(this[c] == base[c] for c in counts),
        "vehicles_csv_byte_equal": equal,
        "vehicles_csv_max_abs_diff": max_diff,
        "load_avg_start": round(load_start, 2),
        "load_avg_end": round(os.getloadavg()[0], 2),
    }


if __name__ == "__main__":
    main()
