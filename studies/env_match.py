"""How well do the training envs' episodes match the study's situations? (SPEC §7)

For the study (full `cavmerge run`s of ``scenarios/paper.toml`` on training seeds), for the
study env (``env.episodes = "study"``) and for the hand-made three-vehicle env (the
``HandEnvConfig`` defaults), every ego's state at its entry into the CZ and its
infeasible steps are collected with the same controller (``--controller``, a registry
name: its θ drives the study's CAVs and each env's ego), and compared:

* entry barriers b_rear [m²/s²] and b_merge [m] (first state in the CZ; NaN: no neighbour),
  entry speed [m/s], gap to i_p along the lane at entry [m];
* the share of infeasible steps.

For each quantity: the means and the two-sample Kolmogorov-Smirnov statistic (and its
p-value) of each env against the study; for the infeasible share, the two-proportion z
statistic. Prints a row per quantity and ONE line of JSON.

    .venv/bin/python studies/env_match.py [--study-seeds 1000 1001 1002] [--episodes 40]
        [--controller scheduled]
"""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
from scipy import stats

import cavmerge.rl  # noqa: F401  (registers controller rl: --controller rl)
from cavmerge.scenarios import PAPER

QUANTITIES = ("b_rear", "b_merge", "v_entry", "gap_ip")


def entry_values(sim, all_rows, vid: str) -> dict[str, float]:
    """A vehicle's entry state from the simulation's step rows (its first row)."""
    rows = [r for r in all_rows if r.vehicle_id == vid]
    first = min(rows, key=lambda r: r.time_s)
    gap = math.nan
    if first.ip_id:
        ip = next((r for r in all_rows if r.vehicle_id == first.ip_id and r.time_s == first.time_s), None)
        if ip is not None and ip.road == first.road:
            gap = ip.s_m - first.s_m - sim.length_m
    return {"b_rear": first.b_rear, "b_merge": first.b_merge, "v_entry": first.v_mps, "gap_ip": gap}


def study(seeds: list[int], controller: str) -> tuple[dict[str, list[float]], int, int]:
    from cavmerge import controllers
    from cavmerge.config import load_scenario
    from cavmerge.cosim.simulation import MergeSimulation

    sc = load_scenario(PAPER)
    vals: dict[str, list[float]] = {q: [] for q in QUANTITIES}
    inf = steps = 0
    for seed in seeds:
        rows: list = []
        sim = MergeSimulation(sc, controllers.make(controller, sc), seed, recorders=[rows.extend])
        with sim:
            sim.run_to_end()
            for veh in sim.finished:
                if veh.is_cav:
                    for q, v in entry_values(sim, rows, veh.vid).items():
                        vals[q].append(v)
            cav_rows = [r for r in rows if r.is_cav]
            inf += sum(r.infeasible for r in cav_rows)
            steps += len(cav_rows)
    return vals, inf, steps


def env_episodes(kind: str, episodes: int, controller: str) -> tuple[dict[str, list[float]], int, int]:
    from cavmerge import controllers
    from cavmerge.config import load_scenario
    from cavmerge.env import StudyEnvConfig, StudyMergeEnv, ThreeVehicleMergeEnv

    sc = load_scenario(PAPER)
    if kind == "study_env":
        cfg = StudyEnvConfig(action_map="absolute", p_self=0.0, study_behaviours=(controller,))
        env = StudyMergeEnv(sc, cfg)
    else:
        env = ThreeVehicleMergeEnv(sc)
    ctrl = controllers.make(controller, sc)
    vals: dict[str, list[float]] = {q: [] for q in QUANTITIES}
    inf = steps = 0
    try:
        for ep in range(episodes):
            env.reset(seed=10_000 + ep if (kind != "study_env" or ep == 0) else None)
            sim = env.simulation
            ego = env.episode["ego_id"] if kind == "study_env" else env._ego_id
            first = True
            while True:
                theta = ctrl.thetas([sim.view(ego)])[0]
                _, _, term, trunc, info = env.step(theta.to_action(env.theta_bounds).astype(np.float32))
                inf += int(info["infeasible"])
                steps += 1
                if first:  # the ego's first step row (its entry state) exists after its first step
                    for q, v in entry_values(sim, sim.last_rows, ego).items():
                        vals[q].append(v)
                    first = False
                if term or trunc:
                    break
    finally:
        env.close()
    return vals, inf, steps


def compare(a: list[float], b: list[float]) -> dict[str, float]:
    a_, b_ = [x for x in a if not math.isnan(x)], [x for x in b if not math.isnan(x)]
    if len(a_) < 2 or len(b_) < 2:
        return {"n_study": len(a_), "n_env": len(b_), "ks": math.nan, "p": math.nan}
    ks = stats.ks_2samp(a_, b_)
    return {
        "n_study": len(a_),
        "n_env": len(b_),
        "mean_study": round(float(np.mean(a_)), 3),
        "mean_env": round(float(np.mean(b_)), 3),
        "ks": round(float(ks.statistic), 3),
        "p": float(f"{ks.pvalue:.3g}"),
    }


def two_proportions(k1: int, n1: int, k2: int, n2: int) -> float:
    p = (k1 + k2) / max(n1 + n2, 1)
    se = math.sqrt(max(p * (1 - p) * (1 / max(n1, 1) + 1 / max(n2, 1)), 1e-300))
    return round((k1 / max(n1, 1) - k2 / max(n2, 1)) / se, 3)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--study-seeds", type=int, nargs="+", default=[1000, 1001, 1002])
    ap.add_argument("--episodes", type=int, default=40)
    ap.add_argument("--controller", default="scheduled")
    args = ap.parse_args()
    ref, ref_inf, ref_steps = study(args.study_seeds, args.controller)
    out: dict = {
        "controller": args.controller,
        "study_seeds": args.study_seeds,
        "episodes": args.episodes,
    }
    out["study"] = {"infeasible_share": round(ref_inf / max(ref_steps, 1), 5), "cav_steps": ref_steps}
    for kind in ("study_env", "hand_env"):
        vals, inf, steps = env_episodes(kind, args.episodes, args.controller)
        out[kind] = {q: compare(ref[q], vals[q]) for q in QUANTITIES}
        out[kind]["infeasible_share"] = round(inf / max(steps, 1), 5)
        out[kind]["infeasible_share_z"] = two_proportions(inf, steps, ref_inf, ref_steps)
        for q in QUANTITIES:
            print(kind, q, out[kind][q])
        print(
            kind,
            "infeasible share",
            out[kind]["infeasible_share"],
            "study",
            out["study"]["infeasible_share"],
        )
    print(json.dumps(out))


if __name__ == "__main__":
    main()
