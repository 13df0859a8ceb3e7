"""Two named controllers of one `studies/headroom.py` study, compared run by run.

For controllers A and B (``spec`` names in the study's ``runs.csv``: a policy label, ``rl``,
``schedule g=0.5 cv=1``, ...) on the runs both have (rate, share, seed): per metric
(``half_u2_mean``, ``fuel_ml_mean``, ``travel_time_s_mean``) the mean over those runs of B's
relative difference to A [%], the standard error of that mean over the seeds (the spread of
the per-seed means / sqrt(number of seeds): how much the validation seeds alone move it),
the per-level means, and the infeasible steps of each. A difference many standard errors
from 0 is not the seeds' noise (docs/results.md, "A rerun of the shipped training").

Per demand level also (``levels``): the mean, its standard error over the seeds, the spread
of one run's difference (``run_sd_pct``: the sample standard deviation over that level's
runs) and, for the travel time, what that spread means for a line of ``+-band`` % on a grid of
``grid_runs`` runs per level (default +-0.2 % on 15 runs: issue 27's equal-travel-time line on
the envelope grid, 5 CAV shares x 3 seeds): ``grid_se_pct`` = run_sd / sqrt(grid_runs) and
``p_in_band_if_equal``, the chance that such a level mean lands within the band for a
controller whose travel time is B's in expectation (normal approximation).

Prints a table and ONE line of JSON. Reads only.

    .venv/bin/python studies/paired_runs.py results/headroom_rerun_3ed01f8 c600k c600k_rerun
        [--band 0.2] [--grid-runs 15]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

KEYS = ["rate_vps", "cav_share", "seed"]
METRICS = ("half_u2_mean", "fuel_ml_mean", "travel_time_s_mean")


def _se_over_seeds(rel) -> float:
    """The standard error of ``rel``'s mean over the seeds: the spread of the per-seed means /
    sqrt(number of seeds) (nan with one seed)."""
    per_seed = rel.groupby(level="seed").mean()
    return float(per_seed.std(ddof=1)) / math.sqrt(len(per_seed)) if len(per_seed) > 1 else math.nan


def _levels(rel, band: float, grid_runs: int, travel: bool) -> dict:
    """Per demand level: mean, its SE over the seeds, one run's spread (and the band's odds)."""
    out = {}
    for rate, lv in rel.groupby(level="rate_vps"):
        se = _se_over_seeds(lv)
        sd = float(lv.std(ddof=1)) if len(lv) > 1 else math.nan
        row = {"mean_pct": round(float(lv.mean()), 3), "se_pct": None if math.isnan(se) else round(se, 3),
               "run_sd_pct": None if math.isnan(sd) else round(sd, 3), "runs": len(lv)}  # fmt: skip
        if travel and not math.isnan(sd):
            grid_se = sd / math.sqrt(grid_runs)
            row["grid_se_pct"] = round(grid_se, 3)
            row["p_in_band_if_equal"] = (
                1.0 if grid_se == 0 else round(math.erf(band / grid_se / math.sqrt(2)), 3)
            )
        out[f"{rate:g}"] = row
    return out


def compare(runs, a: str, b: str, band: float = 0.2, grid_runs: int = 15) -> dict:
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
        se = _se_over_seeds(rel)
        mean = float(rel.mean())
        out[m] = {
            "diff_pct": round(mean, 2),
            "se_pct": None if math.isnan(se) else round(se, 2),
            "z": None if math.isnan(se) or se == 0 else round(mean / se, 1),
            "by_rate_pct": {
                f"{r:g}": round(float(v), 1) for r, v in rel.groupby(level="rate_vps").mean().items()
            },
            "levels": _levels(rel, band, grid_runs, m == "travel_time_s_mean"),
        }
    out["infeasible"] = {a: int(left.infeasible_total.sum()), b: int(right.infeasible_total.sum())}
    out["band_pct"], out["grid_runs"] = band, grid_runs
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("study", type=Path, help="a studies/headroom.py --out folder (its runs.csv)")
    ap.add_argument("a")
    ap.add_argument("b")
    ap.add_argument("--band", type=float, default=0.2, help="the travel-time line, +- this many %% (0.2)")
    ap.add_argument(
        "--grid-runs", type=int, default=15, help="runs per level of the grid the line is read on"
    )
    args = ap.parse_args()
    if not (args.band > 0 and math.isfinite(args.band)):
        ap.error(f"--band: {args.band} is not a positive number of %")
    if args.grid_runs < 1:
        ap.error(f"--grid-runs: {args.grid_runs} is not a positive number of runs")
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
        out = compare(runs, args.a, args.b, args.band, args.grid_runs)
    except ValueError as exc:
        print(f"paired_runs.py: {path}: {exc}", file=sys.stderr)
        sys.exit(2)
    print(f"{args.b} against {args.a} on {out['runs']} runs (seeds {out['seeds']}):")
    for m in METRICS:
        r = out[m]
        levels = ", ".join(f"{k}: {v:+.1f}" for k, v in r["by_rate_pct"].items())
        print(f"  {m:20s} {r['diff_pct']:+.2f} % +- {r['se_pct']} (z {r['z']}); by veh/s {levels}")
    print(f"  infeasible steps     {out['infeasible']}")
    print(
        f"  travel time by level (mean +- SE over the seeds; one run's sd; on {args.grid_runs} runs "
        f"per level the SE and the odds of +-{args.band:g} % for an equal controller):"
    )
    for k, r in out["travel_time_s_mean"]["levels"].items():
        print(
            f"    {k} veh/s: {r['mean_pct']:+.2f} +- {r['se_pct']} %, run sd {r['run_sd_pct']} %, "
            f"grid SE {r.get('grid_se_pct')} %, p {r.get('p_in_band_if_equal')}"
        )
    print(json.dumps(out))


if __name__ == "__main__":
    main()
