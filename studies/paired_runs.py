"""Two named controllers of one `studies/headroom.py` study, compared run by run.

For controllers A and B (``spec`` names in the study's ``runs.csv``: a policy label, ``rl``,
``schedule g=0.5 cv=1``, ...) on the runs both have (rate, share, seed): per metric
(``half_u2_mean``, ``fuel_ml_mean``, ``travel_time_s_mean``) the mean over those runs of B's
relative difference to A [%], the standard error of that mean over the seeds (the spread of
the per-seed means / sqrt(number of seeds): how much the validation seeds alone move it),
the per-level means, and the infeasible steps of each. A difference many standard errors
from 0 is not the seeds' noise (docs/results.md, "A rerun of the shipped training").

Prints a table and ONE line of JSON. Reads only.

    .venv/bin/python studies/paired_runs.py results/headroom_rerun_3ed01f8 c600k c600k_rerun
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

KEYS = ["rate_vps", "cav_share", "seed"]
METRICS = ("half_u2_mean", "fuel_ml_mean", "travel_time_s_mean")


def compare(runs, a: str, b: str) -> dict:
    """The paired comparison of ``b`` against ``a`` (module doc) from a ``runs.csv`` table."""
    left = runs[runs.spec == a].set_index(KEYS)
    right = runs[runs.spec == b].set_index(KEYS)
    both = left.index.intersection(right.index).sort_values()
    if not len(both):
        raise ValueError(f"{a!r} and {b!r} have no run in common")
    left, right = left.loc[both], right.loc[both]
    seeds = sorted({k[2] for k in both})
    out: dict = {"a": a, "b": b, "runs": len(both), "seeds": [int(s) for s in seeds]}
    for m in METRICS:
        rel = 100.0 * (right[m] - left[m]) / left[m]
        per_seed = rel.groupby(level="seed").mean()
        se = float(per_seed.std(ddof=1)) / math.sqrt(len(per_seed)) if len(per_seed) > 1 else math.nan
        mean = float(rel.mean())
        out[m] = {
            "diff_pct": round(mean, 2),
            "se_pct": None if math.isnan(se) else round(se, 2),
            "z": None if math.isnan(se) or se == 0 else round(mean / se, 1),
            "by_rate_pct": {
                f"{r:g}": round(float(v), 1) for r, v in rel.groupby(level="rate_vps").mean().items()
            },
        }
    out["infeasible"] = {a: int(left.infeasible_total.sum()), b: int(right.infeasible_total.sum())}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("study", type=Path, help="a studies/headroom.py --out folder (its runs.csv)")
    ap.add_argument("a")
    ap.add_argument("b")
    args = ap.parse_args()
    path = args.study / "runs.csv"
    if not path.is_file():
        print(f"paired_runs.py: {path}: no such file (a studies/headroom.py --out folder?)", file=sys.stderr)
        sys.exit(2)
    import pandas as pd

    runs = pd.read_csv(path)
    for name in (args.a, args.b):
        if not (runs.spec == name).any():
            print(f"paired_runs.py: {path}: no runs of {name!r}", file=sys.stderr)
            sys.exit(2)
    try:
        out = compare(runs, args.a, args.b)
    except ValueError as exc:
        print(f"paired_runs.py: {path}: {exc}", file=sys.stderr)
        sys.exit(2)
    print(f"{args.b} against {args.a} on {out['runs']} runs (seeds {out['seeds']}):")
    for m in METRICS:
        r = out[m]
        levels = ", ".join(f"{k}: {v:+.1f}" for k, v in r["by_rate_pct"].items())
        print(f"  {m:20s} {r['diff_pct']:+.2f} % +- {r['se_pct']} (z {r['z']}); by veh/s {levels}")
    print(f"  infeasible steps     {out['infeasible']}")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
