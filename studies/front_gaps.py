"""The points of one `studies/headroom.py` study against the schedule front of another.

`studies/headroom.py` measures each named controller against the schedule front of its own
study. This puts every controller of a SECOND study (a policy, or schedules at other gains:
the chaos study's g = 0.499, 0.501, ...) against the FIRST study's front, on the same runs
(rate, CAV share, seed: the runs must be the family's). Per demand level: the front (the
schedules of the family that no other beats in both mean travel time and mean ½u²), each
point's gap to it [%] (`headroom.front_gap_pct`: how far above (+) or below (-) the front's
½u² at the point's travel time; none outside the front's travel range widened by 0.2 %), the
gap of the family's own gain schedule (g = 0.5, c_v = 1) to its own front, and per point the
mean of its gaps over the levels (none if a level had none), and its pooled gap: the point of
all its runs against the front of the family's points over all runs (the envelope's pooled
front, as `studies/headroom.py` gives it). Issue 27's front line is read as either at -3 % or
below.

With ``--leave-one-seed-out`` the same again with each seed left out in turn (the front made
anew from the family's other runs), and per point and level the range of its gaps over those
subsets (``loo``: min, max; the mean's too): how much one seed of the runs moves the reading.

A level where the schedule sits far above its own front, or where moving the schedule's gain
by 0.2 % moves its gap by more than the line's 3 %, is a level whose gap the runs do not
resolve (docs/results.md, "How finely the front line can be read").

Prints a table and ONE line of JSON. Reads only.

    .venv/bin/python studies/front_gaps.py results/headroom_rule4 results/headroom_chaos
        [--specs "schedule g=0.499 cv=1" ...]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

KEYS = ["rate_vps", "cav_share", "seed"]
ITSELF = "scheduled (the family's own)"


def _headroom():
    """studies/headroom.py as a module (its front and gap functions: one definition), imported
    as the studies import each other (headroom.py its theta_oracle)."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import headroom

    return headroom


def _front_gaps(hr, fam, points, names: list[str], itself: str) -> tuple[list[str], dict]:
    """The front of the schedule runs ``fam`` (their means per spec) and the gap to it of each of
    ``names`` in ``points`` and of ``itself``, a point of that front's own table (None without runs)."""
    m = fam.groupby("spec", as_index=False)[list(hr.METRICS)].mean()
    on = m[hr.pareto(list(zip(m.travel_time_s_mean, m.half_u2_mean, strict=True)))]

    def gap(runs):
        if not len(runs):
            return None
        return hr.front_gap_pct(on, float(runs.travel_time_s_mean.mean()), float(runs.half_u2_mean.mean()))

    out = {s: gap(points[points.spec == s]) for s in names}
    out[ITSELF] = gap(m[m.spec == itself])
    return sorted(on.spec), out


def gaps(family_runs, point_runs, specs: list[str] | None = None) -> dict:
    """Each spec of ``point_runs`` (all but the oracle, or ``specs``) against the front of
    ``family_runs``' schedules, level by level (module doc). Raises ValueError for a spec with
    no runs or with runs the family does not have."""
    hr = _headroom()
    fam = family_runs[family_runs.spec.str.startswith("schedule")]
    if not len(fam):
        raise ValueError("the family study has no schedule runs")
    names = specs if specs else [s for s in dict.fromkeys(point_runs.spec) if s != "oracle"]
    grid = set(map(tuple, fam[fam.spec == fam.spec.iloc[0]][KEYS].itertuples(index=False)))
    for s in names:
        mine = point_runs[point_runs.spec == s]
        if not len(mine):
            raise ValueError(f"no runs of {s!r}")
        off = set(map(tuple, mine[KEYS].itertuples(index=False))) - grid
        if off:
            raise ValueError(f"{s!r} has {len(off)} runs the family does not have, e.g. {sorted(off)[0]}")
    itself = hr.spec_name(hr.SCHEDULE_G, hr.SCHEDULE_CV)
    levels: dict = {}
    out: dict = {s: {} for s in [*names, ITSELF]}
    for rate in sorted(fam.rate_vps.unique()):
        key = f"{rate:g}"
        levels[key], by_spec = _front_gaps(
            hr, fam[fam.rate_vps == rate], point_runs[point_runs.rate_vps == rate], names, itself
        )
        for s, g in by_spec.items():
            out[s][key] = g
    means = {
        s: None if not g or any(v is None for v in g.values()) else round(sum(g.values()) / len(g), 2)
        for s, g in out.items()
    }
    _, pooled = _front_gaps(hr, fam, point_runs, names, itself)
    return {"front": levels, "gap_pct": out, "gap_pct_mean_over_levels": means, "pooled_gap_pct": pooled}


def leave_one_seed_out(family_runs, point_runs, specs: list[str] | None = None) -> dict:
    """`gaps` with each seed of the family left out in turn: per point, per level and for the
    mean over the levels, the [min, max] of its gaps over those subsets (None where a subset
    gave none: that subset's point lay outside its front's travel range)."""
    seeds = sorted(int(s) for s in family_runs.seed.unique())
    if len(seeds) < 2:
        raise ValueError("leaving a seed out needs runs of two seeds at least")
    subsets = [
        gaps(family_runs[family_runs.seed != s], point_runs[point_runs.seed != s], specs) for s in seeds
    ]

    def span(values: list) -> list | None:
        return None if any(v is None for v in values) else [min(values), max(values)]

    out: dict = {}
    for spec in subsets[0]["gap_pct"]:
        by_level = {k: span([o["gap_pct"][spec][k] for o in subsets]) for k in subsets[0]["gap_pct"][spec]}
        by_level["mean"] = span([o["gap_pct_mean_over_levels"][spec] for o in subsets])
        by_level["pooled"] = span([o["pooled_gap_pct"][spec] for o in subsets])
        out[spec] = by_level
    return {"seeds_left_out": seeds, "loo": out}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("family", type=Path, help="the studies/headroom.py folder whose schedules make the front")
    ap.add_argument("points", type=Path, help="the studies/headroom.py folder of the points")
    ap.add_argument("--specs", nargs="+", metavar="LABEL", help="only these points (default: all)")
    ap.add_argument(
        "--leave-one-seed-out", action="store_true", help="also the range of each gap with one seed left out"
    )
    args = ap.parse_args()
    paths = [d / "runs.csv" for d in (args.family, args.points)]
    for path in paths:
        if not path.is_file():
            print(
                f"front_gaps.py: {path}: no such file (a studies/headroom.py --out folder?)", file=sys.stderr
            )
            sys.exit(2)
    import pandas as pd

    family, points = (pd.read_csv(p) for p in paths)
    try:
        out = gaps(family, points, args.specs)
        if args.leave_one_seed_out:
            out.update(leave_one_seed_out(family, points, args.specs))
    except ValueError as exc:
        print(f"front_gaps.py: {paths[1]}: {exc}", file=sys.stderr)
        sys.exit(2)
    keys = list(out["front"])
    print(f"gap to the schedule front of {args.family} [% of its ½u²] by veh/s per road:")
    print(f"  {'':32s}" + "".join(f"{k:>9s}" for k in keys) + "     mean   pooled")
    fmt = lambda v: f"{v:+9.2f}" if v is not None else f"{'—':>9s}"
    for s, g in out["gap_pct"].items():
        tail = fmt(out["gap_pct_mean_over_levels"][s]) + fmt(out["pooled_gap_pct"][s])
        print(f"  {s:32s}" + "".join(fmt(g[k]) for k in keys) + tail)
    for k, on in out["front"].items():
        print(f"  front at {k} veh/s: {', '.join(on)}")
    if "loo" in out:
        rng = lambda v: f"{v[0]:+.1f}..{v[1]:+.1f}".rjust(13) if v else f"{'—':>13s}"
        print(f"  with one of the seeds {out['seeds_left_out']} left out, the range of each gap:")
        print(f"  {'':32s}" + "".join(f"{k:>13s}" for k in [*keys, "mean", "pooled"]))
        for s, g in out["loo"].items():
            print(f"  {s:32s}" + "".join(rng(g[k]) for k in [*keys, "mean", "pooled"]))
    print(json.dumps(out))


if __name__ == "__main__":
    main()
