"""How much a state-dependent θ could change against `scheduled`: hand-made variants of the
`scheduled` controller on validation seeds (an exploration that set up the RL runs j-q; the
test seeds 0-9 are refused).

A variant is one or more parts joined by ``+`` (at most one of global / shape):
``global:F`` multiplies every CAV's c_v by F (it only slides along the time / ½u²
trade-off); ``shape:K`` gives each CAV the c_v under which the relaxed speed CLF's
first-step optimum (a (w_a + 4 w_ev Δv²) = 2 w_ev c Δv³, Δv = v_des - v) is the
acceleration sqrt(2 K Δv) (capped at 4 m/s²) -- the energy-optimal profile that reaches
v_des with a linearly falling acceleration, gentle far from v_des and firm near it --
clipped to the θ bounds; ``shape:K@V`` the same towards the speed V < v_des (c_v at its
lower bound above V); ``alpha:F`` multiplies the schedule's base rear-end and merge gains
(its floors, conservative's 0.5) by F. Prints one JSON row per (variant, seed) as its run ends
(`cavmerge.study.evaluation.evaluate` on ``scenarios/paper.toml`` or ``--scenario``) and then ONE
line with the means per variant.

    .venv/bin/python studies/cv_shape.py --variants global:1 global:0.7 shape:0.35 alpha:0.6+global:1.1 \\
        --seeds 100 101 102 [--workers 2] [--scenario S]
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from cavmerge.scenarios import PAPER
from cavmerge.study.evaluation import evaluate

KEYS = ("infeasible_total", "breaches", "collisions", "travel_time_s_mean", "half_u2_mean", "fuel_ml_mean")
A_CAP = 4.0  # [m/s²] the vehicle's acceleration bound


class Variant:
    """The schedule's θ with its base gains and c_v changed by the variant's parts."""

    def __init__(self, scenario: Any, spec: str) -> None:
        from cavmerge.controllers import ScheduledController

        self.inner = ScheduledController(scenario)
        self.name = "scheduled"
        self.v_des = scenario.limits().v_des_mps
        self.lo, self.hi = scenario.theta_bounds.gains
        self.cv: tuple[str, float, float] = ("global", 1.0, self.v_des)
        for kind, p, v_target in parse(spec):
            if kind == "alpha":  # the schedule's base rear-end / merge gains scaled (its floors)
                b = self.inner.base
                self.inner.base = replace(b, alpha_rear=b.alpha_rear * p, alpha_merge=b.alpha_merge * p)
            else:
                self.cv = (kind, p, self.v_des if v_target is None else v_target)

    def c_v(self, base: Any, v: float) -> float:
        kind, p, v_target = self.cv
        dv = self.v_des - v
        if kind == "global":
            c = base.c_v * p
        elif dv <= 1e-3:
            c = base.c_v
        elif v >= v_target:
            c = self.lo
        else:
            a = min(np.sqrt(2 * p * (v_target - v)), A_CAP)
            c = a * (base.w_accel / base.w_ev + 4 * dv * dv) / (2 * dv**3)
        return float(np.clip(c, self.lo, self.hi))

    def thetas(self, views: Any) -> list[Any]:
        return [
            replace(th, c_v=self.c_v(th, float(v.x[3])))
            for v, th in zip(views, self.inner.thetas(views), strict=True)
        ]


def parse(spec: str) -> list[tuple[str, float, float | None]]:
    """``kind:P[@V]`` parts joined by ``+``; ValueError for a bad one."""
    parts = []
    for part in spec.split("+"):
        kind, _, rest = part.partition(":")
        p, _, vt = rest.partition("@")
        if kind not in ("global", "shape", "alpha") or (vt and kind != "shape"):
            raise ValueError(part)
        parts.append((kind, float(p), float(vt) if vt else None))
    if sum(k != "alpha" for k, _, _ in parts) > 1:
        raise ValueError(spec)
    return parts


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variants", nargs="+", default=["global:1", "global:0.7", "global:1.4", "shape:0.35"])
    ap.add_argument("--seeds", type=int, nargs="+", default=[100, 101, 102])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--scenario", type=Path, default=PAPER, help="default: scenarios/paper.toml")
    args = ap.parse_args()
    if any(0 <= s <= 9 for s in args.seeds):
        ap.error("the test seeds 0-9 are not for exploring")
    for v in args.variants:
        try:
            parse(v)
        except ValueError:
            ap.error(f"--variants: {v!r} is not parts global:F, shape:K[@V], alpha:F joined by +")

    def row_of(run: dict) -> dict:
        return {"variant": run["controller"], "seed": run["seed"], **{k: float(run[k]) for k in KEYS}}

    variants = {v: partial(Variant, spec=v) for v in args.variants}
    df = evaluate(args.scenario, variants, args.seeds, workers=args.workers,
                  on_row=lambda run: print(json.dumps(row_of(run)), flush=True))  # fmt: skip
    rows = [row_of(run) for run in df.to_dict("records")]  # variants x seeds, in that order
    means = {}
    for name in args.variants:
        rs = [r for r in rows if r["variant"] == name]
        means[name] = {key: round(float(np.mean([r[key] for r in rs])), 4) for key in KEYS}
    print(json.dumps({"seeds": args.seeds, "means": means}))


if __name__ == "__main__":
    main()
