"""Choose the `scheduled` controller's settings on the validation seeds (100-109) only.

Runs `scenarios/paper.toml` (the default protocol; ``--scenario``) for every (base preset,
factor) of the grid below on the validation seeds (`cavmerge.study.evaluation.evaluate`, ``--workers``
at a time), and prints one row per
candidate and ONE line of JSON with every candidate's totals and the chosen one. Rule
(fixed before looking at any number): among the candidates with 0 breaches and 0 collisions,
the fewest infeasible steps; ties (within 1 step per run) by the lower ½u² + polynomial fuel
(mean per vehicle). The test seeds (0-9) are never run here.

    .venv/bin/python studies/tune_scheduled.py [--seeds 100 ... 109] [--workers 2] [--scenario S]
"""

from __future__ import annotations

import argparse
import json
from functools import partial
from pathlib import Path

from cavmerge.controllers import ScheduledController
from cavmerge.scenarios import PAPER
from cavmerge.study.evaluation import evaluate

BASES = ("conservative", "moderately-conservative")
FACTORS = (1.0, 1.5, 2.0, 3.0)
KEYS = ("infeasible_total", "breaches", "collisions", "travel_time_s_mean", "half_u2_mean", "fuel_ml_mean")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=list(range(100, 110)))
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--scenario", type=Path, default=PAPER, help="default: scenarios/paper.toml")
    args = ap.parse_args()
    if any(0 <= s <= 9 for s in args.seeds):
        ap.error("the test seeds 0-9 are not for tuning")
    grid = {f"{b} x{f}": partial(ScheduledController, base=b, factor=f) for b in BASES for f in FACTORS}
    rows = evaluate(args.scenario, grid, args.seeds, workers=args.workers).to_dict("records")
    n = len(args.seeds)
    cands = []
    for b in BASES:
        for f in FACTORS:
            rs = [r for r in rows if r["controller"] == f"{b} x{f}"]
            c = {"base": b, "factor": f}
            for k in KEYS:
                tot = sum(r[k] for r in rs)
                c[k] = tot / n if k.endswith("_mean") or k == "infeasible_total" else tot
            cands.append(c)
            print(json.dumps(c))
    safe = [c for c in cands if c["breaches"] == 0 and c["collisions"] == 0]
    best_inf = min(c["infeasible_total"] for c in safe)
    close = [c for c in safe if c["infeasible_total"] <= best_inf + 1.0]
    chosen = min(close, key=lambda c: c["half_u2_mean"] + c["fuel_ml_mean"])
    print(json.dumps({"seeds": args.seeds, "candidates": cands, "chosen": chosen}))


if __name__ == "__main__":
    main()
