"""MPC-CBF solve time and verdicts: cavmerge's prebuilt MPC vs the reference formulation.

A fixed closed-loop scenario of 500 control steps (episodes of one ego CAV with a
leader that brakes hard and a vehicle merging from the other road; θ changes every
step like an RL policy's action, a random walk in [-1, 1]^13). At each step the same
problem is solved twice, in this process:

* ours: `cavmerge.control.mpc.MPC.solve` (NLP built once, JIT, warm start); one `MPC`
  per primary solver of ``--solvers`` (``mpc.solver``; default ``sqp,fatrop``: the
  default fast path beside the fatrop path that was the default until 2026-12-18), each
  solving the same problem of every step, side by side, warm-started from its own
  previous solution; the first one drives the plant;
* reference: a fresh ``casadi.Opti`` with hard CBFs and default IPOPT, rebuilt every
  step, seeded with the same initial guess (`cavmerge.control.reference`).

The plant (`dynamics.plant_step`) is driven by our input. The closed loop runs first with our
MPC(s) alone (timed as a controller runs), recording every step's problem; the
reference then solves each recorded step (so its garbage does not pollute our
timings). Prints median / p95 of both (the full call, parameter set-up included), the
ratio, the feasibility verdicts and where they differ, then ONE line of JSON. Per
solver also: the Python overhead of a call (the full call minus the solver loop that
`MPCResult.solve_ms` times: parameters, warm start, result), the share of steps that
left the primary solver (its solution not accepted: the retry solver or a failure),
the verdicts that differ from the reference's, and the load average (``uptime``) at
the start and at the end (the machine is shared; compare only numbers of one run). And
the first solver's call alone on the recorded problems, plain (CasADi matrices in and
out) against through NumPy buffers as `MPC.solve` calls it (alternating the order).

    python benchmarks/mpc_solve.py [--steps 500] [--seed 0] [--solvers sqp,fatrop,ipopt] [--sqp-max-iter N]
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

from cavmerge.control.dynamics import VehicleLimits, plant_step
from cavmerge.control.geometry import MergeGeometry
from cavmerge.control.mpc import MPC, SOLVERS, MPCSettings
from cavmerge.control.prediction import MergeNeighbour, predict_along_lane, predict_distance_to_mp
from cavmerge.control.reference import solve_reference
from cavmerge.control.theta import Theta


def closed_loop(
    mpcs: dict[str, MPC], steps: int, seed: int, cpu: dict[str, list[float]] | None = None
) -> tuple[dict, list, int, int]:
    """The benchmark's closed loop: ``steps`` steps, every MPC of ``mpcs`` solving each one.

    The first MPC drives the plant. Returns ``(side, recorded, merges_active, episodes)``:
    ``side[name]`` the (wall ms, `MPCResult`) of every step, ``recorded`` every step's
    problem ``(x, road, theta, ip, ic, guess, result of the first)``. ``cpu``, if given,
    gets the thread CPU time [ms] of every solve per MPC (robust to a loaded machine).
    """
    rng = np.random.default_rng(seed)
    first = next(iter(mpcs))
    mpc = mpcs[first]
    geom, lim = mpc.geometry, mpc.limits
    N, dt = mpc.settings.horizon, mpc.settings.dt_s
    side: dict[str, list[tuple[float, object]]] = {n: [] for n in mpcs}  # (wall ms, result)
    recorded: list = []
    merges_active = 0
    action = np.zeros(Theta.size())
    episode = 0
    while len(recorded) < steps:
        road = ("merge", "main")[episode % 2]
        other = "main" if road == "merge" else "merge"
        key = ("ego", episode)
        v0 = rng.uniform(8, 14)
        x = np.array([*geom.point(road, 0.0), geom.heading(road, 0.0), v0])
        s_lead, v_lead = rng.uniform(18, 30), rng.uniform(8, 14)
        brake_t, brake_a = rng.uniform(0.5, 3.0), rng.uniform(-5.0, -3.0)
        s_c = geom.road(other).arc_length_m - (geom.road(road).arc_length_m - rng.uniform(-2, 12))
        v_c = rng.uniform(10, 14)
        for k in range(90):
            if len(recorded) >= steps:
                break
            t = k * dt
            action = np.clip(action + rng.normal(0.0, 0.3, Theta.size()), -1, 1)
            theta = Theta.from_action(action)
            ip = predict_along_lane(geom, road, s_lead, v_lead, N, dt)
            s_ego = geom.arc_length(road, x[0], x[1])
            ic = None
            if s_ego < geom.road(road).arc_length_m and s_c < geom.road(other).arc_length_m + 5:
                d, v = predict_distance_to_mp(geom, other, s_c, v_c, N, dt)
                ic = MergeNeighbour(d, v)
                merges_active += 1
            guess = mpc._initial_guess(key, road, x)
            for n, m in mpcs.items():
                t0, c0 = time.thread_time(), time.perf_counter()
                r = m.solve(key, x, road, theta, ip, ic)
                side[n].append(((time.perf_counter() - c0) * 1e3, r))
                if cpu is not None:
                    cpu.setdefault(n, []).append((time.thread_time() - t0) * 1e3)
            res = side[first][-1][1]
            recorded.append((x.copy(), road, theta, ip, ic, guess, res))
            x = plant_step(x, res.u, dt, lim)
            a_lead = brake_a if brake_t <= t < brake_t + 2.0 else 0.0
            v_next = max(v_lead + a_lead * dt, 0.0)
            s_lead += 0.5 * (v_lead + v_next) * dt
            v_lead = v_next
            s_c += v_c * dt
            if geom.arc_length(road, x[0], x[1]) >= geom.total_length(road):
                break
        for m in mpcs.values():
            m.reset(key)
        episode += 1

    return side, recorded, merges_active, episode


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--solvers", default="sqp,fatrop", help="comma-separated mpc.solver values; the first drives"
    )
    ap.add_argument("--sqp-max-iter", type=int, default=None, help="mpc.sqp_max_iter (default: ours)")
    args = ap.parse_args()
    names = [n.strip() for n in args.solvers.split(",") if n.strip()]
    for n in names:
        if n not in SOLVERS:
            ap.error(f"--solvers: unknown solver {n!r} ({', '.join(SOLVERS)})")
    if len(set(names)) != len(names) or not names:
        ap.error(f"--solvers: give each solver once, got {args.solvers!r}")
    load_start = os.getloadavg()[0]

    geom = MergeGeometry()
    lim = VehicleLimits()
    extra = {} if args.sqp_max_iter is None else {"sqp_max_iter": args.sqp_max_iter}
    mpcs = {n: MPC(geom, lim, settings=MPCSettings(solver=n, **extra)) for n in names}
    mpc = mpcs[names[0]]
    t0 = time.perf_counter()
    for m in mpcs.values():
        m.problem.prepare(m.settings.solver)
    print(f"built + compiled the MPC(s) once in {time.perf_counter() - t0:.1f} s")

    cpu: dict[str, list[float]] = {}
    side, recorded, merges_active, episode = closed_loop(mpcs, args.steps, args.seed, cpu)
    ours_ms = [w for w, _ in side[names[0]]]

    # the solver call alone, plain (CasADi matrices in and out) vs through NumPy buffers
    # (what MPC.solve uses), on the recorded problems, the order alternating step by step
    # (of the first NLP solver: "sqp" is no single call)
    pb = mpc.problem
    call_name = next((n for n in names if n != "sqp"), "fatrop")
    plain, buffered = pb.solver(call_name), pb.call(call_name)
    call_ms: dict[str, list[float]] = {"plain": [], "buffered": []}
    for step, (x, road, theta, ip, ic, guess, _) in enumerate(recorded):
        p = mpc.parameters(x, road, theta, ip, ic, guess)
        order = [("plain", plain), ("buffered", buffered)]
        for label, fn in order if step % 2 == 0 else order[::-1]:
            c0 = time.perf_counter()
            _ = fn(guess, p).full() if label == "plain" else fn(guess, p)
            call_ms[label].append((time.perf_counter() - c0) * 1e3)

    print(f"closed loop done; solving the {len(recorded)} steps the reference way ...")
    ref_ms, ours_inf, ref_inf = [], [], []
    mismatches: list[tuple[int, str, str]] = []
    for step, (x, road, theta, ip, ic, guess, res) in enumerate(recorded):
        ref_res = solve_reference(mpc, x, road, theta, ip, ic, guess=guess)
        ref_ms.append(ref_res.solve_ms)
        ours_inf.append(res.infeasible)
        ref_inf.append(not ref_res.success)
        if res.infeasible != (not ref_res.success):
            mismatches.append((step, res.reason or res.status, ref_res.status))

    ours = np.array(ours_ms)
    ref = np.array(ref_ms)
    n = len(ours)
    per_solver = {}
    for name, rows in side.items():
        wall = np.array([w for w, _ in rows])
        inner = np.array([r.solve_ms for _, r in rows])
        left = sum(r.solver != name for _, r in rows)
        differ = sum(r.infeasible != ri for (_, r), ri in zip(rows, ref_inf, strict=True))
        per_solver[name] = {
            "median_ms": round(float(np.median(wall)), 3),
            "p95_ms": round(float(np.percentile(wall, 95)), 3),
            "cpu_median_ms": round(float(np.median(cpu[name])), 3),
            "cpu_p95_ms": round(float(np.percentile(cpu[name], 95)), 3),
            "python_overhead_median_ms": round(float(np.median(wall - inner)), 3),
            "left_primary_share": round(left / n, 4),
            "infeasible": int(sum(r.infeasible for _, r in rows)),
            "verdict_mismatch": int(differ),
            "iterations_median": float(np.median([r.iterations for _, r in rows])),
        }
    out = {
        "steps": n,
        "median_ms": round(float(np.median(ours)), 3),
        "p95_ms": round(float(np.percentile(ours, 95)), 3),
        "rebuild_median_ms": round(float(np.median(ref)), 2),
        "rebuild_p95_ms": round(float(np.percentile(ref, 95)), 2),
        "speedup": round(float(np.median(ref) / np.median(ours)), 1),
        "infeasible_ours": int(np.sum(ours_inf)),
        "infeasible_reference": int(np.sum(ref_inf)),
        "verdict_mismatch": len(mismatches),
        "merge_active_steps": merges_active,
        "episodes": episode,
        "solvers": per_solver,
        "call_plain_median_ms": round(float(np.median(call_ms["plain"])), 3),
        "call_buffered_median_ms": round(float(np.median(call_ms["buffered"])), 3),
        "call_saving_median_ms": round(
            float(np.median(np.subtract(call_ms["plain"], call_ms["buffered"]))), 3
        ),
        "load_avg_start": round(load_start, 2),
        "load_avg_end": round(os.getloadavg()[0], 2),
    }
    print(f"steps: {n} in {episode} episodes, merge constraint active in {merges_active}")
    print(f"ours      : median {out['median_ms']:.3f} ms  p95 {out['p95_ms']:.3f} ms")
    print(f"reference : median {out['rebuild_median_ms']:.2f} ms  p95 {out['rebuild_p95_ms']:.2f} ms")
    print(f"speed-up (median): {out['speedup']}x")
    print(
        f"infeasible steps: ours {out['infeasible_ours']}, reference {out['infeasible_reference']}; "
        f"verdicts differ in {len(mismatches)} steps ({100 * len(mismatches) / n:.1f}%)"
    )
    for step, ours_s, ref_s in mismatches[:10]:
        print(f"  step {step}: ours {ours_s!r} reference {ref_s!r}")
    for name, st in per_solver.items():
        print(
            f"{name:8s}: median {st['median_ms']:.3f} ms  p95 {st['p95_ms']:.3f} ms  "
            f"(thread CPU {st['cpu_median_ms']:.3f} / {st['cpu_p95_ms']:.3f} ms)  "
            f"python overhead {st['python_overhead_median_ms']:.3f} ms  "
            f"left the primary solver {100 * st['left_primary_share']:.1f}%  "
            f"verdicts differ from the reference {st['verdict_mismatch']}"
        )
    print(
        f"{call_name} solver call alone: plain {out['call_plain_median_ms']:.3f} ms, through NumPy buffers "
        f"{out['call_buffered_median_ms']:.3f} ms (median saving {out['call_saving_median_ms']:.3f} ms)"
    )
    print(f"load average: {out['load_avg_start']} at the start, {out['load_avg_end']} at the end")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
