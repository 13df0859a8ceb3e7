"""Where the paper run's wall time goes: the compiled solver, SUMO, and the Python around them.

Issue 28 asks for a share of the run's wall time inside the compiled solver. This script
splits one paper run (``scenarios/paper.toml``, moderately-conservative, seed 0, the MPC
built before the clock starts, as ``benchmarks/paper_child.py`` does) into exclusive parts,
each timed by a wrapper around the calls that leave Python:

* ``compiled_solver_s``: the compiled solver code -- the SQP kernel's C calls
  (`control.sqp_kernel`: derivatives, QPs, loop and check), every buffered CasADi call
  (`control.mpc._BufferedCall`: fatrop, IPOPT, the Python loop's derivatives and check) and
  every ``daqp.solve`` (the Python loop's QPs);
* ``compiled_other_s``: the viability kernel's C calls (the safety filter and admission,
  `control.viability_kernel`);
* ``sumo_s``: every libsumo call (``moveToXY``, ``simulationStep``, the reads, the start);
* ``python_s``: the rest of the wall time (the co-simulation, the MPC's parameters and
  results, the safety filter's Python, metrics, CSV writing).

``compiled_share`` is ``compiled_solver_s / wall_s``; ``share_bound_without_python`` is
``compiled_solver_s / (compiled_solver_s + compiled_other_s + sumo_s)``: the share the run
would have if every line of its Python cost nothing. The wrappers add ~0.5 us per call
(``calls`` in the JSON), so the parts are a little above their cost in an untimed run; an
untimed run of the same scenario is made first in the same process (``untimed_wall_s``).

    .venv/bin/python benchmarks/run_split.py [--controller moderately-conservative] [--seed 0]

Prints a table of the parts and ONE line of JSON.
"""

from __future__ import annotations

import argparse
import collections
import json
import tempfile
import time
from pathlib import Path

from cavmerge.config import load_scenario
from cavmerge.control import mpc as mpc_mod
from cavmerge.control import sqp_kernel, viability_kernel
from cavmerge.run import experiment
from cavmerge.scenarios import PAPER

SUMO_DOMAINS = ("vehicle", "simulation", "lane", "edge", "route", "vehicletype", "junction", "person")


class Timers:
    def __init__(self) -> None:
        self.s: collections.Counter[str] = collections.Counter()
        self.calls = 0

    def wrap(self, fn, part: str):
        clock = time.perf_counter

        def call(*a, **k):
            t0 = clock()
            try:
                return fn(*a, **k)
            finally:
                self.s[part] += clock() - t0
                self.calls += 1

        return call


def instrument(t: Timers, problem: mpc_mod._Problem) -> None:
    """Wrap every call into compiled code and into SUMO with ``t``'s timers: the calls
    ``problem`` already holds, and those built later (their constructors hooked)."""
    import daqp
    import libsumo

    daqp.solve = t.wrap(daqp.solve, "compiled_solver")

    def wrap_buffered(call: mpc_mod._BufferedCall) -> None:
        call._eval = t.wrap(call._eval, "compiled_solver")

    def wrap_kernel(kernel: sqp_kernel.SQPKernel) -> None:
        kernel._run = t.wrap(kernel._run, "compiled_solver")
        kernel._finish = t.wrap(kernel._finish, "compiled_solver")
        kernel._solve = t.wrap(kernel._solve, "compiled_solver")

    for call in problem._calls.values():
        wrap_buffered(call)
    for sqp in problem._sqp.values():
        wrap_buffered(sqp.derivs)
        wrap_buffered(sqp.finish)
        if sqp.kernel is not None:
            wrap_kernel(sqp.kernel)
    binit, kinit = mpc_mod._BufferedCall.__init__, sqp_kernel.SQPKernel.__init__

    def buffered_init(self, fun):
        binit(self, fun)
        wrap_buffered(self)

    def kernel_init(self, *a, **k):
        kinit(self, *a, **k)
        wrap_kernel(self)

    mpc_mod._BufferedCall.__init__ = buffered_init
    sqp_kernel.SQPKernel.__init__ = kernel_init
    lib = viability_kernel.kernel()
    if lib is not None:
        lib.cavmerge_viable = t.wrap(lib.cavmerge_viable, "compiled_other")
        lib.cavmerge_bisect = t.wrap(lib.cavmerge_bisect, "compiled_other")
        lib.cavmerge_filter = t.wrap(lib.cavmerge_filter, "compiled_other")
    for domain in SUMO_DOMAINS:
        cls = getattr(libsumo, domain, None)
        for name in [n for n in vars(cls) if not n.startswith("_")] if cls is not None else []:
            fn = getattr(cls, name)
            if callable(fn):
                setattr(cls, name, staticmethod(t.wrap(fn, "sumo")))
    for name in ("start", "simulationStep", "close", "load"):
        setattr(libsumo, name, t.wrap(getattr(libsumo, name), "sumo"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--controller", default="moderately-conservative")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    sc = load_scenario(PAPER)

    def run() -> tuple[float, object]:
        with tempfile.TemporaryDirectory(prefix="cavmerge_split_") as tmp:
            t0 = time.perf_counter()
            res = experiment.run_scenario(
                sc,
                controller=args.controller,
                seed=args.seed,
                out_dir=Path(tmp) / "run",
                steps=False,
                quiet=True,
            )
            return time.perf_counter() - t0, res

    mpc = mpc_mod.MPC(sc.geometry_params(), sc.limits(), sc.barrier_params(), sc.mpc_settings())
    mpc.problem.prepare(mpc.settings.solver)
    for hard in (True, False):
        mpc.problem.sqp(hard)
    untimed_wall, _ = run()  # untimed: the same run before the wrappers
    timers = Timers()
    instrument(timers, mpc.problem)
    wall, res = run()
    compiled, other, sumo = (timers.s[k] for k in ("compiled_solver", "compiled_other", "sumo"))
    python = wall - compiled - other - sumo
    vsteps = int(sum(int(v["steps"]) for v in res.vehicles))
    out = {
        "controller": args.controller,
        "seed": args.seed,
        "vehicle_steps": vsteps,
        "untimed_wall_s": round(untimed_wall, 3),
        "wall_s": round(wall, 3),
        "compiled_solver_s": round(compiled, 3),
        "compiled_other_s": round(other, 3),
        "sumo_s": round(sumo, 3),
        "python_s": round(python, 3),
        "compiled_share": round(compiled / wall, 3),
        "share_bound_without_python": round(compiled / (compiled + other + sumo), 3),
        "calls": timers.calls,
        "sqp_kernel": mpc.problem.sqp(True).kernel is not None,
    }
    for part in ("compiled_solver", "compiled_other", "sumo", "python"):
        v = out[f"{part}_s"]
        print(
            f"{part:16s} {v:7.3f} s  {100 * v / wall:5.1f} %  ({1e6 * v / vsteps:6.1f} us per vehicle-step)"
        )
    print(
        f"wall {wall:.3f} s timed, {untimed_wall:.3f} s untimed; compiled share {out['compiled_share']:.3f}, "
        f"{out['share_bound_without_python']:.3f} if the Python cost nothing"
    )
    print(json.dumps(out))


if __name__ == "__main__":
    main()
