"""Candidate solve paths for the MPC-CBF on the benchmark's steps (issue 13; docs/control.md).

Records the closed loop of `benchmarks/mpc_solve.py` (500 steps, fatrop drives), then
solves every recorded problem again with each trial, in this process. Each trial is
warm-started from its OWN shifted previous solution of the same episode (primal, and
the multipliers where the method takes them); a solution counts when the method reports
convergence and it passes our own check (`MPCSettings.verify_tol`). Per trial: median /
p95 of the solve, iterations, the share of steps without an accepted solution (these
would leave the fast path for the fallback solver) and, on the accepted ones, the
verdicts (a slack above ``slack_tol``) that differ from fatrop's. ONE line of JSON.

Trials (``--trials``, comma-separated):

* ``fatrop``: today's path, for comparison (its own warm start, as here);
* ``sqp-piqp``, ``sqp-qpoases``, ``sqp-daqp``: CasADi ``sqpmethod`` (exact Hessian,
  eigen-clipped, JIT), the named QP solver;
* ``ss-exact``, ``ss-objective``: an SQP written here, single shooting (the states
  eliminated by the RK4 recursion: 50 variables, 60 rows), JIT-compiled derivatives,
  the Lagrangian Hessian (or the objective's only) eigen-clipped when Cholesky fails,
  the dense QP by ``daqp`` (pip package; ``pip install daqp``) warm-started from the
  shifted multipliers, at most 8 iterations, full steps;
* ``ipopt-warm``: IPOPT with ``warm_start_init_point`` and ``mu_init = 1e-4``;
* ``fatrop-scaled``: fatrop on the slacks scaled by 1e-3.

    python benchmarks/solver_trials.py [--steps 500] [--seed 0] [--trials fatrop,sqp-piqp,ss-exact]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Callable

import casadi as ca
import numpy as np
from mpc_solve import closed_loop

from cavmerge.control import solver_cache
from cavmerge.control.dynamics import NU, NX, VehicleLimits
from cavmerge.control.geometry import MergeGeometry
from cavmerge.control.mpc import MPC, NE, NS, NW, MPCSettings, _converged, _Problem, condense

TRIALS = (
    "fatrop",
    "sqp-piqp",
    "sqp-qpoases",
    "sqp-daqp",
    "ss-exact",
    "ss-objective",
    "ipopt-warm",
    "fatrop-scaled",
)
# a trial: (guess v, lam_g, lam_x, p) -> (v, lam_g, lam_x, converged, iterations)
Trial = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray], tuple]


class Shift:
    """The previous solution of a vehicle, shifted by one stage (primal and multipliers)."""

    def __init__(self, pb: _Problem) -> None:
        N = pb.N
        self.pb = pb
        # rows per stage in the NLP's order (see _Problem: dynamics, [x0], safety,
        # [barriers, heading], clf)
        sizes0 = {"dyn": NX, "x0": NX, "safety": NS, "clf": 2}
        sizes = {"dyn": NX, "safety": NS, "barrier": 4, "heading": 1, "clf": 2}
        blocks, r = [], 0
        for h in range(N):
            b = {}
            for name, n in (sizes0 if h == 0 else sizes).items():
                b[name] = np.arange(r, r + n)
                r += n
            blocks.append(b)
        assert r == pb.ng, (r, pb.ng)
        self.src = np.arange(pb.ng)
        for h in range(N):
            nxt = blocks[min(h + 1, N - 1)]
            for name, idx in blocks[h].items():
                self.src[idx] = nxt[name] if name in nxt else blocks[0][name]
        self.stage = np.minimum(np.arange(1, N + 1), N - 1)

    def primal(self, v: np.ndarray, x0: np.ndarray) -> np.ndarray:
        pb = self.pb
        out = np.zeros(pb.nv)
        out[pb.ix_all[:-1]] = v[pb.ix_all[1:]]
        out[pb.iw_all] = v[pb.iw_all[self.stage]]
        out[pb.ix[pb.N]] = v[pb.ix[pb.N]]
        out[pb.ix[0]] = x0
        return out

    def lam_g(self, lam: np.ndarray) -> np.ndarray:
        return lam[self.src]

    def lam_x(self, lam: np.ndarray) -> np.ndarray:
        out = np.zeros_like(lam)
        out[self.pb.iw_all] = lam[self.pb.iw_all[self.stage]]
        return out


def nlpsol_trial(pb: _Problem, name: str, plugin: str, opts: dict, scale: np.ndarray | None = None) -> Trial:
    nlp = pb.nlp
    D = np.ones(pb.nv) if scale is None else scale
    if scale is not None:  # v = D v~
        vs = ca.SX.sym("v", pb.nv)
        nlp = {
            "x": vs,
            "p": nlp["p"],
            "f": ca.substitute(nlp["f"], nlp["x"], vs * D),
            "g": ca.substitute(nlp["g"], nlp["x"], vs * D),
        }
    jit = {k: v for k, v in solver_cache.jit_options().items() if k != "jit_serialize"}
    with solver_cache.scratch_dir():
        S = ca.nlpsol(name, plugin, nlp, {"print_time": False, "error_on_fail": False, **opts, **jit})
    lbx, ubx = pb.lbx / D, pb.ubx / D

    def run(v, lg, lx, p):
        sol = S(x0=v / D, p=p, lbx=lbx, ubx=ubx, lbg=pb.lbg, ubg=pb.ubg, lam_g0=lg, lam_x0=lx * D)
        st = S.stats()
        ok = _converged(st) or st.get("return_status") == "Solve_Succeeded"
        v = sol["x"].full().ravel() * D
        return (
            v,
            sol["lam_g"].full().ravel(),
            sol["lam_x"].full().ravel() / D,
            ok,
            int(st.get("iter_count", 0)),
        )

    return run


def sqpmethod_trial(pb: _Problem, qp: str) -> Trial:
    qopts: dict = {"print_time": False, "error_on_fail": False}
    if qp == "qpoases":
        qopts.update(printLevel="none", sparse=False)
    opts = {
        "qpsol": qp,
        "qpsol_options": qopts,
        "print_header": False,
        "print_iteration": False,
        "print_status": False,
        "max_iter": 30,
        "tol_pr": 1e-6,
        "tol_du": 1e-3,
        "hessian_approximation": "exact",
        "convexify_strategy": "eigen-clip",
        "convexify_margin": 1e-6,
        "min_step_size": 1e-12,
    }
    return nlpsol_trial(pb, f"sqp_{qp}", "sqpmethod", opts)


def single_shooting_trial(pb: _Problem, exact: bool, max_iter: int = 8, step_tol: float = 1e-6) -> Trial:
    import daqp  # only this trial needs it

    nw = pb.N * NW
    V, P, f, G = pb.nlp["x"], pb.nlp["p"], pb.nlp["f"], pb.nlp["g"]
    w, v_of_w = condense(pb, NW)
    ineq = [i for i, eq in enumerate(pb.equality) if not eq]
    ng = len(ineq)
    fs = ca.substitute(f, V, v_of_w)
    gs = ca.substitute(G[ineq], V, v_of_w)
    lam = ca.SX.sym("lam", ng)
    H = ca.hessian(fs + (ca.dot(lam, gs) if exact else 0), w)[0]
    out = ca.vertcat(ca.vec(ca.densify(H)), ca.gradient(fs, w), gs, ca.vec(ca.densify(ca.jacobian(gs, w))))
    jit = {k: v for k, v in solver_cache.jit_options().items() if k != "jit_serialize"}
    with solver_cache.scratch_dir():
        derivs = ca.Function("ss_derivs", [w, lam, P], [out], jit)
        states = ca.Function("ss_states", [w, P], [v_of_w], jit)
    iw = pb.iw_all.ravel()
    big = 1e30
    lbw, ubw = np.maximum(pb.lbx[iw], -big), np.minimum(pb.ubx[iw], big)
    lbg, ubg = np.maximum(pb.lbg[ineq], -big), np.minimum(pb.ubg[ineq], big)
    sense = np.zeros(nw + ng, dtype=np.int32)
    nH = nw * nw
    rows = np.array(ineq)

    def run(v, lg_full, lx_full, p):
        wv, lg, lw = v[iw].copy(), lg_full[rows].copy(), lx_full[iw].copy()
        for k in range(max_iter):
            o = np.asarray(derivs(wv, lg, p)).ravel()
            Hm = o[:nH].reshape(nw, nw)
            gf, gv = o[nH : nH + nw], o[nH + nw : nH + nw + ng]
            J = np.ascontiguousarray(o[nH + nw + ng :].reshape(nw, ng).T)
            try:
                np.linalg.cholesky(Hm)
            except np.linalg.LinAlgError:
                ev, Q = np.linalg.eigh(Hm)
                Hm = (Q * np.maximum(ev, 1e-6 * max(1.0, ev.max()))) @ Q.T
            d, _, flag, info = daqp.solve(
                Hm,
                gf,
                J,
                np.concatenate([ubw - wv, ubg - gv]),
                np.concatenate([lbw - wv, lbg - gv]),
                sense,
                dual_start=np.concatenate([lw, lg]),
            )
            if flag != 1:
                break
            lam_all = np.asarray(info["lam"])
            lw, lg = lam_all[:nw], lam_all[nw:]
            wv = wv + d
            if np.abs(d).max() <= step_tol:
                out_lg, out_lx = np.zeros(pb.ng), np.zeros(pb.nv)
                out_lg[rows], out_lx[iw] = lg, lw
                return np.asarray(states(wv, p)).ravel(), out_lg, out_lx, True, k + 1
        return v, lg_full, lx_full, False, max_iter

    return run


def make_trial(pb: _Problem, name: str, settings: MPCSettings) -> Trial:
    fatrop_opts = {
        "structure_detection": "auto",
        "equality": pb.equality,
        "debug": False,
        "fatrop": {
            "print_level": 0,
            "max_iter": settings.fatrop_max_iter,
            "tol": settings.tol,
            "tol_acceptable": settings.fatrop_tol_acceptable,
            "acceptable_iter": 1,
            "linsol_increased_accuracy": False,
        },
    }
    if name == "fatrop":
        return nlpsol_trial(pb, "trial_fatrop", "fatrop", fatrop_opts)
    if name == "fatrop-scaled":
        D = np.ones(pb.nv)
        D[pb.iw_all[:, NU + NE :].ravel()] = 1e-3
        return nlpsol_trial(pb, "trial_fatrop_scaled", "fatrop", fatrop_opts, scale=D)
    if name.startswith("sqp-"):
        return sqpmethod_trial(pb, name.removeprefix("sqp-"))
    if name.startswith("ss-"):
        return single_shooting_trial(pb, exact=name == "ss-exact")
    assert name == "ipopt-warm"
    ipopt = {
        "print_level": 0,
        "sb": "yes",
        "max_iter": settings.max_iter,
        "tol": settings.tol,
        "warm_start_init_point": "yes",
        "mu_init": 1e-4,
        "warm_start_bound_push": 1e-9,
        "warm_start_mult_bound_push": 1e-9,
        "warm_start_slack_bound_push": 1e-9,
        "warm_start_bound_frac": 1e-9,
        "warm_start_slack_bound_frac": 1e-9,
        "acceptable_tol": 1e-3,
        "acceptable_iter": 1,
    }
    return nlpsol_trial(pb, "trial_ipopt", "ipopt", {"ipopt": ipopt})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--trials", default="fatrop,sqp-piqp,ss-exact,ss-objective")
    args = ap.parse_args()
    names = [n.strip() for n in args.trials.split(",") if n.strip()]
    bad = [n for n in names if n not in TRIALS]
    if bad or not names:
        ap.error(f"--trials: unknown {bad} (choose from {', '.join(TRIALS)})")
    load_start = os.getloadavg()[0]

    mpc = MPC(MergeGeometry(), VehicleLimits())
    pb, st = mpc.problem, mpc.settings
    _, recorded, _, _ = closed_loop({"fatrop": mpc}, args.steps, args.seed)
    print(f"recorded {len(recorded)} steps")
    shift = Shift(pb)
    # every episode starts at s = 0 of its road (and moves at >= 8 m/s from there)
    starts = np.cumsum([mpc.geometry.arc_length(road, x[0], x[1]) < 1e-9 for x, road, *_ in recorded])
    out: dict = {"steps": len(recorded), "trials": {}}
    for name in names:
        trial = make_trial(pb, name, st)
        warm: dict = {}
        ms, its, refused, differ = [], [], 0, 0
        for i, (x, road, theta, ip, ic, guess, res) in enumerate(recorded):
            p = mpc.parameters(x, road, theta, ip, ic, guess)
            prev = warm.get(starts[i])
            if prev is not None:
                v0, lg0, lx0 = shift.primal(prev[0], x), shift.lam_g(prev[1]), shift.lam_x(prev[2])
            else:
                v0, lg0, lx0 = guess, np.zeros(pb.ng), np.zeros(pb.nv)
            t0 = time.perf_counter()
            v, lg, lx, conv, k = trial(v0, lg0, lx0, p)
            ms.append((time.perf_counter() - t0) * 1e3)
            its.append(k)
            g = np.asarray(pb.post_fun(v, p)[0]).ravel()
            viol = max(
                float(np.max(np.maximum(pb.lbg - g, 0) + np.maximum(g - pb.ubg, 0))),
                float(np.max(np.maximum(pb.lbx - v, 0) + np.maximum(v - pb.ubx, 0))),
            )
            if not (conv and np.all(np.isfinite(v)) and viol <= st.verify_tol):
                warm.pop(starts[i], None)
                refused += 1
                continue
            warm[starts[i]] = (v, lg, lx)
            infeasible = bool(np.any(v[pb.iw_all][:, NU + NE :] > st.slack_tol))
            differ += infeasible != res.infeasible
        arr = np.array(ms)
        row = {
            "median_ms": round(float(np.median(arr)), 3),
            "p95_ms": round(float(np.percentile(arr, 95)), 3),
            "iterations_median": float(np.median(its)),
            "not_accepted_share": round(refused / len(recorded), 4),
            "verdicts_differ_from_fatrop": int(differ),
        }
        out["trials"][name] = row
        print(
            f"{name:14s}: median {row['median_ms']:.3f} ms  p95 {row['p95_ms']:.3f} ms  "
            f"iterations {row['iterations_median']:.0f}  "
            f"not accepted {100 * row['not_accepted_share']:.1f}%  "
            f"verdicts differ from fatrop (accepted steps) {differ}"
        )
    out["load_avg_start"] = round(load_start, 2)
    out["load_avg_end"] = round(os.getloadavg()[0], 2)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
