"""The same MPC-CBF formulated "the reference way", for verdicts and speed comparisons.

What the paper's authors do every control step: build a fresh ``casadi.Opti`` with
the numbers of this step baked in, *hard* CBF constraints (no slacks), and solve it
with IPOPT's default options. Here it uses the very same stage expressions as
`mpc.MPC` (`mpc.stage_function`) and the same parameters, so the two problems differ
only in the slacks and in being rebuilt. A step is *infeasible* for the reference
when IPOPT does not report success.

Only benchmarks and tests use it: it is ~100x slower than `mpc.MPC`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from cavmerge.control.dynamics import NU, NX
from cavmerge.control.mpc import MPC, NE, barrier_holds
from cavmerge.control.params import STAGE, stages
from cavmerge.control.prediction import MergeNeighbour
from cavmerge.control.theta import Theta


@dataclass(frozen=True)
class ReferenceResult:
    u: np.ndarray  # (2,) first input (NaN when IPOPT failed)
    success: bool
    status: str
    solve_ms: float  # build + solve wall time [ms]


def solve_reference(
    mpc: MPC,
    x0: np.ndarray,
    road: str,
    theta: Theta,
    ip: np.ndarray | None = None,
    ic: MergeNeighbour | None = None,
    guess: np.ndarray | None = None,
    max_iter: int = 3000,
) -> ReferenceResult:
    """Build an ``Opti`` for this one step and solve it with default IPOPT.

    ``guess``: primal vector in `mpc`'s layout to seed the states and inputs (the same
    forward simulation `mpc` would start from, if None).
    """
    t0 = time.perf_counter()
    pb = mpc.problem
    N = pb.N
    x0 = np.asarray(x0, dtype=float)
    if guess is None:
        guess = mpc._initial_guess(object(), road, x0)
    p = mpc.parameters(x0, road, theta, ip, ic, guess)
    th, road_p = p[pb.layout["theta"]], p[pb.layout["road"]]
    stage_p = stages(p, N)
    lim = mpc.limits
    hold = np.ones(4)  # MPCSettings.state_barriers: "inside" drops a predicted b >= 0 that fails now
    if mpc.settings.state_barriers == "inside":
        b_now = np.asarray(pb.stage(x0, np.zeros(NU), np.zeros(NE), stage_p[0], th, road_p)[1]).ravel()
        hold = barrier_holds(b_now, mpc.settings.barrier_backoff)

    opti = ca.Opti()
    X = opti.variable(NX, N + 1)
    U = opti.variable(NU, N)
    E = opti.variable(NE, N)
    J = 0
    opti.subject_to(X[:, 0] == x0)
    for h in range(N):
        opti.subject_to(X[:, h + 1] == pb.F(X[:, h], U[:, h]))
        opti.subject_to(opti.bounded(lim.u_lower[0], U[0, h], lim.u_upper[0]))
        opti.subject_to(opti.bounded(lim.u_lower[1], U[1, h], lim.u_upper[1]))
        safety, barrier, heading_error, clf, cost, _ = pb.stage(
            X[:, h], U[:, h], E[:, h], stage_p[h], th, road_p
        )
        if h >= 1:
            psi_max = mpc.settings.heading_error_max_rad
            opti.subject_to(opti.bounded(-psi_max, heading_error, psi_max))
        rear_on, merge_on = stage_p[h][STAGE["rear_on"]] > 0, stage_p[h][STAGE["merge_on"]] > 0
        for j, on in enumerate((rear_on, merge_on, True, True, True, True)):
            if on:
                opti.subject_to(safety[j] >= 0)
                if h >= 1 and j < 4 and hold[j] > 0.5:
                    opti.subject_to(barrier[j] >= 0)
        opti.subject_to(clf <= 0)
        J += cost
        opti.set_initial(X[:, h], guess[pb.ix[h]])
        opti.set_initial(U[:, h], guess[pb.iw[h]][:NU])
    opti.set_initial(X[:, N], guess[pb.ix[N]])
    opti.minimize(J)
    opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes", "max_iter": max_iter})
    try:
        sol = opti.solve()
        u = np.asarray(sol.value(U[:, 0])).ravel()
        status = opti.stats()["return_status"]
        ok = bool(opti.stats()["success"])
    except RuntimeError:
        u = np.full(NU, np.nan)
        status = opti.stats().get("return_status", "exception")
        ok = False
    return ReferenceResult(u=u, success=ok, status=str(status), solve_ms=(time.perf_counter() - t0) * 1e3)
