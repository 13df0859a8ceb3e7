"""How far can ANY choice of θ cut the infeasible steps of the paper protocol? A greedy oracle.

For each seed, two runs of a scenario (default `scenarios/paper.toml`, 50 CAVs) with a baseline preset
(``--base``, default the best baseline of the paper protocol, moderately-aggressive):

* ``base``: the preset as it is (exactly `cavmerge run ... --controller BASE`);
* ``oracle``: the same, except that whenever a CAV's solve with the preset's θ is
  infeasible, the same step is solved again with each candidate θ in turn and the first
  feasible solution is applied (its warm start kept; if none is feasible, the preset's
  least-violation solution is applied as in ``base``). Candidates: the preset with the
  merge gain at its lower / upper bound, with the rear-end and merge gains at the lower /
  upper bound, every gain at the lower / upper bound, the preset with the lowest merge
  gain and the lowest / highest input weights, the four presets, and ``--random`` θ
  drawn uniformly through `Theta.from_action` (seeded).

With ``--rule GAIN:DIST`` the second run is not the oracle but a hand rule: the preset,
with the merge gain set to GAIN while the ego is outside the merge safe set (b_merge < 0
against its i_c, computed from what the controller sees) and more than DIST m before MP
(a state-dependent θ of the kind the RL policy could learn; meant for ``inside``).

The oracle sees the step it is in, and picks per vehicle per step among ~30 θ, so it is
a strong (not a strict: it is greedy) bound on what a θ policy -- the RL controller --
can do about infeasibility with this MPC. ``--scenario`` (default ``scenarios/paper.toml``,
the default protocol) and, overriding its keys, ``--entry`` (``entry.mode``),
``--state-barriers`` (``mpc.state_barriers``) and ``--sequencing``.

The runs go through `cavmerge.study.evaluation.evaluate`, ``--workers`` at a time. Prints a
row per seed, totals, and ONE line of JSON: the totals, the ratio oracle / base of the
infeasible steps, and the issue's target ratio (0.5).

    .venv/bin/python studies/theta_oracle.py [--seeds 0 1 2 ...] [--base moderately-aggressive]
        [--scenario S] [--entry open] [--state-barriers always] [--sequencing fifo] [--random 20]
        [--rule GAIN:DIST] [--workers 2]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from functools import partial
from pathlib import Path

from cavmerge.scenarios import PAPER
from cavmerge.study.evaluation import Setup, evaluate

TARGET_RATIO = 0.5  # issue 4: RL's total infeasibility <= 50 % of the best baseline's


def candidates(base_name: str, n_random: int, bounds) -> list:
    """The candidates around the preset ``base_name`` (`cavmerge.control.theta.fallback_candidates`)."""
    from cavmerge.control.theta import PRESETS, fallback_candidates

    return fallback_candidates(PRESETS[base_name], n_random, bounds)


class MergeGainRule:
    """The preset, with ``alpha_merge = gain`` while outside the merge safe set and more
    than ``dist_m`` before MP (a `simulation.Controller`)."""

    def __init__(self, base_name: str, gain: float, dist_m: float, sc) -> None:
        from cavmerge.control.theta import PRESETS

        self.name = base_name
        self.base = PRESETS[base_name]
        self.low = dataclasses.replace(self.base, alpha_merge=gain)
        self.dist_m = dist_m
        self.geom, self.barrier = sc.geometry_params(), sc.barrier_params()

    def thetas(self, views):
        import numpy as np

        from cavmerge.control import barriers as bf

        out = []
        for v in views:
            theta = self.base
            if v.ic is not None and v.ic_road is not None:
                road = self.geom.road(v.road)
                d_i = self.geom.distance_to_mp(v.road, *v.x[:2])
                d_c = self.geom.distance_to_mp(v.ic_road, *v.ic[:2])
                b = bf.merge(v.x, d_c, road.radius_m, road.arc_length_m, self.barrier, np)
                if b < 0 and d_i > self.dist_m:
                    theta = self.low
            out.append(theta)
        return out


def oracle_mpc(sc, cands: list, counts: dict):
    """The scenario's MPC, except that an infeasible solve is tried again with each candidate
    θ in turn (every candidate from the same warm start) and the first feasible one kept."""
    from cavmerge.control.mpc import MPC

    class OracleMPC(MPC):
        def solve(self, key, x0, road, theta, ip=None, ic=None):
            res = super().solve(key, x0, road, theta, ip, ic)
            if not res.infeasible:
                return res
            counts["first_infeasible"] += 1
            warm = self._warm.get(key)
            for cand in cands:
                self._warm[key] = warm
                alt = super().solve(key, x0, road, cand, ip, ic)
                if not alt.infeasible:
                    counts["rescued"] += 1
                    return alt
            self._warm[key] = warm
            return res

    return OracleMPC(sc.geometry_params(), sc.limits(), sc.barrier_params(), sc.mpc_settings())


class Oracle:
    """The oracle run (a controller factory for `evaluate`): the preset, solved by `oracle_mpc`,
    its counts (``first_infeasible``, ``rescued``) the run's extra columns."""

    def __init__(self, base_name: str, n_random: int) -> None:
        self.base_name, self.n_random = base_name, n_random

    def __call__(self, sc) -> Setup:
        counts = {"first_infeasible": 0, "rescued": 0}
        mpc = oracle_mpc(sc, candidates(self.base_name, self.n_random, sc.theta_bounds_params()), counts)
        return Setup(self.base_name, mpc=mpc, columns=lambda: dict(counts))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=list(range(10)))
    ap.add_argument("--base", default="moderately-aggressive")
    ap.add_argument("--scenario", type=Path, default=PAPER, help="default: scenarios/paper.toml")
    ap.add_argument("--state-barriers", choices=["always", "inside"], default=None)
    ap.add_argument("--sequencing", choices=["fifo", "fifo_entry", "sdf"], default=None)
    ap.add_argument("--entry", choices=["admission", "open", "fez"], default=None)
    ap.add_argument("--random", type=int, default=20)
    ap.add_argument("--rule", default=None, help="GAIN:DIST: a hand rule instead of the oracle")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    rule = None
    if args.rule is not None:
        try:
            gain, dist = (float(x) for x in args.rule.split(":"))
        except ValueError:
            ap.error(f"--rule must be GAIN:DIST, got {args.rule!r}")
        rule = (gain, dist)

    overrides = {
        k: v
        for k, v in (
            ("mpc.state_barriers", args.state_barriers),
            ("sequencing", args.sequencing),
            ("entry.mode", args.entry),
        )
        if v is not None
    }
    from cavmerge.config import load_scenario

    sc = load_scenario(args.scenario, overrides)
    second_run = Oracle(args.base, args.random) if rule is None else partial(MergeGainRule, args.base, *rule)
    df = evaluate(args.scenario, {"base": args.base, "second": second_run}, args.seeds, overrides=overrides,
                  workers=args.workers)  # fmt: skip
    counts = ["first_infeasible", "rescued"]  # the oracle's (0 for the base and a rule)
    df[counts] = df.reindex(columns=counts).fillna(0).astype(int)
    by = {(r["seed"], r["controller"] == "second"): r for r in df.to_dict("records")}
    second = f"rule {args.rule}" if rule else f"oracle, {args.random} random candidates"
    print(
        f"base {args.base}, entry {sc.entry.mode}, state_barriers {sc.mpc.state_barriers}, sequencing"
        f" {sc.sequencing}, second run: {second}"
    )
    print("seed  infeasible base -> second   (first-try infeasible, rescued)   breaches base/second")
    for s in args.seeds:
        b, o = by[s, False], by[s, True]
        print(
            f"{s:4d}  {b['infeasible_total']:6d} -> {o['infeasible_total']:6d}"
            f"   ({o['first_infeasible']:5d}, {o['rescued']:5d})   {b['breaches']}/{o['breaches']}"
        )

    def total(key: str, oracle: bool) -> float:
        return sum(by[s, oracle][key] for s in args.seeds)

    n = len(args.seeds)
    out = {
        "base": args.base,
        "second": "rule " + args.rule if rule else "oracle",
        "entry": sc.entry.mode,
        "state_barriers": sc.mpc.state_barriers,
        "sequencing": sc.sequencing,
        "seeds": len(args.seeds),
        "infeasible_per_run_base": total("infeasible_total", False) / n,
        "infeasible_per_run_oracle": total("infeasible_total", True) / n,
        "ratio": round(total("infeasible_total", True) / max(total("infeasible_total", False), 1), 3),
        "target_ratio": TARGET_RATIO,
        "rescued_share": round(total("rescued", True) / max(total("first_infeasible", True), 1), 3),
        "breaches_base": total("breaches", False),
        "breaches_oracle": total("breaches", True),
        "collisions_oracle": total("collisions", True),
        "travel_s_base": round(total("travel_time_s_mean", False) / n, 3),
        "travel_s_oracle": round(total("travel_time_s_mean", True) / n, 3),
        "half_u2_base": round(total("half_u2_mean", False) / n, 3),
        "half_u2_oracle": round(total("half_u2_mean", True) / n, 3),
        "fuel_ml_base": round(total("fuel_ml_mean", False) / n, 3),
        "fuel_ml_oracle": round(total("fuel_ml_mean", True) / n, 3),
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
