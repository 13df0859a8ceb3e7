"""One timed run of `scenarios/paper.toml` for `benchmarks/run_paper.py --against` (a child process).

Run with ``PYTHONPATH`` at the source tree to time (this tree, or a git worktree of the
revision it is compared against): it imports only ``cavmerge`` API that both have
(`config.load_scenario`, `control.mpc.MPC`, `experiment.run_scenario`), so the same file
times an older tree too. It builds the MPC first (untimed, as ``run_paper.py`` does), then
times one `run_scenario` call into ``--out``, and prints ONE line of JSON: the run's wall
time and the process's CPU time over it, vehicle-steps, the summary's counts, and the time
spent inside compiled code of the solver: every evaluation of a compiled CasADi function through NumPy buffers
(``control.mpc._BufferedCall``: the SQP's derivatives and check, fatrop, IPOPT), every
daqp QP solve, and every call of the compiled SQP loop and check (``control.sqp_kernel``:
its derivatives, QPs and loop in one C call), timed by wrappers installed here (~0.3 us per
call, in both trees alike), and the sum of the MPC results' own ``solve_ms`` (the solver
path, its Python included).

    PYTHONPATH=TREE python benchmarks/paper_child.py --scenario TREE/scenarios/paper.toml --out DIR
        [--controller moderately-conservative] [--seed 0] [--solver sqp]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def _instrument() -> dict[str, float]:
    """Wrap the compiled calls of the solver with timers; returns the running totals."""
    import daqp

    from cavmerge.control import mpc as mpc_mod

    tot = {"compiled_s": 0.0, "solve_ms_sum": 0.0, "compiled_calls": 0}
    clock = time.perf_counter

    def timed(fn):
        def call(*a, **k):
            t0 = clock()
            try:
                return fn(*a, **k)
            finally:
                tot["compiled_s"] += clock() - t0
                tot["compiled_calls"] += 1

        return call

    daqp.solve = timed(daqp.solve)
    init = mpc_mod._BufferedCall.__init__

    def buffered_init(self, fun):
        init(self, fun)
        self._eval = timed(self._eval)

    mpc_mod._BufferedCall.__init__ = buffered_init
    try:  # the SQP loop compiled (`control.sqp_kernel`, issue 28): its C call, loop and QPs in one
        from cavmerge.control import sqp_kernel
    except ImportError:  # an older tree
        sqp_kernel = None
    if sqp_kernel is not None:
        kinit = sqp_kernel.SQPKernel.__init__

        def kernel_init(self, *a, **k):
            kinit(self, *a, **k)
            self._run = timed(self._run)
            self._finish = timed(self._finish)
            self._solve = timed(self._solve)

        sqp_kernel.SQPKernel.__init__ = kernel_init
    solve = mpc_mod.MPC.solve

    def timed_solve(self, *a, **k):
        res = solve(self, *a, **k)
        tot["solve_ms_sum"] += float(res.solve_ms)
        return res

    mpc_mod.MPC.solve = timed_solve
    return tot


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--controller", default="moderately-conservative")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--solver", default="")
    args = ap.parse_args()
    tot = _instrument()
    import cavmerge
    from cavmerge.config import load_scenario
    from cavmerge.control.mpc import MPC

    # the package layout of the tree measured (cavmerge/run/ since 29c; before it the run was
    # cavmerge/experiment.py): chosen by its files, since the editable install's finder
    # would otherwise lend an older tree this checkout's cavmerge.run
    if (Path(cavmerge.__file__).parent / "run" / "experiment.py").is_file():
        from cavmerge.run import experiment
    else:
        from cavmerge import experiment  # type: ignore[no-redef]

    sc = load_scenario(Path(args.scenario), {"mpc.solver": args.solver} if args.solver else {})
    mpc = MPC(sc.geometry_params(), sc.limits(), sc.barrier_params(), sc.mpc_settings())
    mpc.problem.prepare(mpc.settings.solver)
    for k in tot:
        tot[k] = 0  # the build's calls are not the run's
    t0, c0 = time.perf_counter(), time.process_time()
    res = experiment.run_scenario(
        sc, controller=args.controller, seed=args.seed, out_dir=Path(args.out), steps=False, quiet=True
    )
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    s = res.summary
    out = {
        "cavmerge": str(Path(cavmerge.__file__).resolve().parent),
        "wall_s": wall,
        "cpu_s": cpu,
        "vehicle_steps": int(sum(int(v["steps"]) for v in res.vehicles)),
        "solve_ms_median": float(s["solve_ms_median"]),
        "solve_ms_p95": float(s["solve_ms_p95"]),
        "collisions": int(s["collisions"]),
        "breaches": int(s["breaches"]),
        "infeasible_total": int(s["infeasible_total"]),
        "compiled_s": tot["compiled_s"],
        "compiled_calls": int(tot["compiled_calls"]),
        "solve_s": tot["solve_ms_sum"] / 1e3,
    }
    sys.stdout.write(json.dumps(out) + "\n")


if __name__ == "__main__":
    main()
