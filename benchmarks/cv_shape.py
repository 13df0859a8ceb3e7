"""How much ½u² a speed-CLF rate that depends on the state could save: hand-made variants
of the `scheduled` controller on validation seeds (an exploration that set up the RL runs
j-o; the test seeds 0-9 are refused).

Variants (``KIND:P``): ``global:F`` multiplies every CAV's c_v by F (it only slides along
the time / ½u² trade-off); ``shape:K`` gives each CAV the c_v under which the relaxed speed
CLF's first-step optimum (a (w_a + 4 w_ev Δv²) = 2 w_ev c Δv³, Δv = v_des - v) is the
acceleration sqrt(2 K Δv) (capped at 4 m/s²) -- the energy-optimal profile that reaches
v_des with a linearly falling acceleration, gentle far from v_des and firm near it --
clipped to the θ bounds. Prints one JSON row per (variant, seed) and then ONE line with
the means per variant.

    .venv/bin/python benchmarks/cv_shape.py --variants global:1 global:0.7 global:1.4 shape:0.35 \\
        --seeds 100 101 102 [--workers 2]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import tempfile
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

SCENARIO = Path(__file__).resolve().parent.parent / "scenarios" / "paper.toml"
KEYS = ("infeasible_total", "breaches", "collisions", "travel_time_s_mean", "half_u2_mean", "fuel_ml_mean")
A_CAP = 4.0  # [m/s²] the vehicle's acceleration bound


class Variant:
    """The schedule's θ with c_v replaced by the variant's (rear-end/merge gains as scheduled)."""

    def __init__(self, scenario: Any, kind: str, p: float) -> None:
        from cavmerge.controllers import ScheduledController

        self.inner = ScheduledController(scenario)
        self.kind, self.p = kind, p
        self.name = "scheduled"
        self.v_des = scenario.limits().v_des_mps
        self.lo, self.hi = scenario.theta_bounds.gains

    def c_v(self, base: Any, v: float) -> float:
        dv = self.v_des - v
        if self.kind == "global":
            c = base.c_v * self.p
        elif dv <= 1e-3:
            c = base.c_v
        else:
            a = min(np.sqrt(2 * self.p * dv), A_CAP)
            c = a * (base.w_accel / base.w_ev + 4 * dv * dv) / (2 * dv**3)
        return float(np.clip(c, self.lo, self.hi))

    def thetas(self, views: Any) -> list[Any]:
        return [
            replace(th, c_v=self.c_v(th, float(v.x[3])))
            for v, th in zip(views, self.inner.thetas(views), strict=True)
        ]


def one(job: tuple[str, float, int]) -> dict:
    kind, p, seed = job
    from cavmerge.config import load_scenario
    from cavmerge.experiment import run_scenario

    sc = load_scenario(SCENARIO)
    with tempfile.TemporaryDirectory() as tmp:
        s = run_scenario(sc, Variant(sc, kind, p), seed, Path(tmp) / "run").summary
    return {"variant": f"{kind}:{p:g}", "seed": seed, **{k: float(s[k]) for k in KEYS}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variants", nargs="+", default=["global:1", "global:0.7", "global:1.4", "shape:0.35"])
    ap.add_argument("--seeds", type=int, nargs="+", default=[100, 101, 102])
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    if any(0 <= s <= 9 for s in args.seeds):
        ap.error("the test seeds 0-9 are not for exploring")
    variants = []
    for v in args.variants:
        kind, _, p = v.partition(":")
        if kind not in ("global", "shape"):
            ap.error(f"--variants: {v!r} is not global:F or shape:K")
        try:
            variants.append((kind, float(p)))
        except ValueError:
            ap.error(f"--variants: {v!r} is not global:F or shape:K")
    jobs = [(k, p, s) for k, p in variants for s in args.seeds]
    rows = []
    with multiprocessing.get_context("spawn").Pool(args.workers, maxtasksperchild=4) as pool:
        for r in pool.imap(one, jobs):
            rows.append(r)
            print(json.dumps(r), flush=True)
    means = {}
    for k, p in variants:
        name = f"{k}:{p:g}"
        rs = [r for r in rows if r["variant"] == name]
        means[name] = {key: round(float(np.mean([r[key] for r in rs])), 4) for key in KEYS}
    print(json.dumps({"seeds": args.seeds, "means": means}))


if __name__ == "__main__":
    main()
