"""Issue 27's acceptance lines for a policy, checked on an envelope sweep's cells (run once, after
the choice: `scenarios/envelope.toml`, test seeds 0-2).

Per envelope point (demand rate per road x CAV share, the points with a CAV share >= 0.3):

* safety: the policy's breaches (every CAV that entered: ``breaches + breaches_not_counted``)
  and collisions, summed over the point's runs: the line is 0 at every point;
* infeasibility: the policy's infeasible steps per run (every CAV that entered:
  ``infeasible_total + infeasible_not_counted``) against the best of ``scheduled`` and every
  *safe* preset at that point (0 breaches and 0 collisions there); the line: at most the
  best, and at most 0.6 x the best wherever the best is above 1 step per run.

Per demand level (the points' means over the shares and seeds): the policy's ½u² and fuel
against ``scheduled``'s, and its travel time against the schedule's: the line is ½u² and
fuel below the schedule's at a travel time within +-0.2 % of it. (The ≥ 3 % gap to the
schedule front needs the front on the same seeds: ``studies/headroom.py --final``.)

Prints a table per line and ONE line of JSON with every verdict. Reads only.

    .venv/bin/python studies/rl_acceptance.py results/envelope [--policy rl] [--reference scheduled]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

RATE, SHARE = "demand.rate_main_vps", "demand.cav_share"
PRESETS = ("conservative", "moderately-conservative", "moderately-aggressive", "aggressive")
TRAVEL_TOL = 0.002  # equal travel time: within +-0.2 %
INFEASIBLE_RATIO, INFEASIBLE_FLOOR = 0.6, 1.0  # <= 0.6 x the best wherever the best > 1 per run


def per_point(cells, policy: str, reference: str):
    """A row per (rate, share) point with share >= 0.3: the policy's and the best safe
    baseline's counts per run, and the verdicts."""
    import pandas as pd

    ok = cells[(cells.status == "ok") & (cells[SHARE] >= 0.3)].copy()
    ok["breaches_all"] = ok.breaches + ok.breaches_not_counted.fillna(0)
    ok["infeasible_all"] = ok.infeasible_total + ok.infeasible_not_counted.fillna(0)
    g = ok.groupby([RATE, SHARE, "controller"]).agg(
        runs=("seed", "size"),
        breaches=("breaches_all", "sum"),
        collisions=("collisions", "sum"),
        infeasible=("infeasible_all", "mean"),
    )
    rows = []
    for (rate, share), pt in g.groupby(level=[0, 1]):
        pt = pt.droplevel([0, 1])
        if policy not in pt.index:
            continue
        base = pt.loc[[c for c in (reference, *PRESETS) if c in pt.index]]
        safe = base[(base.breaches == 0) & (base.collisions == 0)]
        best = float(safe.infeasible.min()) if len(safe) else float("nan")
        me = pt.loc[policy]
        limit = best * INFEASIBLE_RATIO if best > INFEASIBLE_FLOOR else best
        rows.append({
            "rate_vps": rate, "cav_share": share, "runs": int(me.runs),
            "breaches": int(me.breaches), "collisions": int(me.collisions),
            "infeasible": float(me.infeasible), "best_safe_baseline": best,
            "best_by": ",".join(safe.index[safe.infeasible == best]) if len(safe) else "",
            "safe": bool(me.breaches == 0 and me.collisions == 0),
            "infeasible_ok": bool(me.infeasible <= limit + 1e-12),
        })  # fmt: skip
    return pd.DataFrame(rows)


def per_level(cells, policy: str, reference: str):
    """A row per demand level: the policy's and the reference's means over the level's runs
    (shares >= 0.3), the relative differences [%] and the verdict. Where the cells have the
    admission wait, also where the travel time goes: the wait's difference [s] and the time
    in the zone (travel time less the wait) [%]."""
    import pandas as pd

    ok = cells[(cells.status == "ok") & (cells[SHARE] >= 0.3)].copy()
    cols = ["travel_time_s_mean", "half_u2_mean", "fuel_ml_mean"]
    wait = "admission_wait_s_mean" in ok.columns
    if wait:
        ok["zone_s"] = ok.travel_time_s_mean - ok.admission_wait_s_mean
        cols += ["admission_wait_s_mean", "zone_s"]
    m = ok.groupby([RATE, "controller"])[cols].mean()
    rows = []
    for rate in sorted(ok[RATE].unique()):
        if (rate, policy) not in m.index or (rate, reference) not in m.index:
            continue
        me, ref = m.loc[(rate, policy)], m.loc[(rate, reference)]
        keys = ("travel_time_s_mean", "half_u2_mean", "fuel_ml_mean")
        d = {k: 100.0 * (me[k] / ref[k] - 1.0) for k in keys}
        rows.append({
            "rate_vps": rate,
            "travel_s": round(float(me.travel_time_s_mean), 3),
            "travel_pct": round(d["travel_time_s_mean"], 2),
            "half_u2_pct": round(d["half_u2_mean"], 2),
            "fuel_pct": round(d["fuel_ml_mean"], 2),
            "equal_travel": bool(abs(d["travel_time_s_mean"]) <= 100 * TRAVEL_TOL),
            "ok": bool(abs(d["travel_time_s_mean"]) <= 100 * TRAVEL_TOL
                       and d["half_u2_mean"] < 0 and d["fuel_ml_mean"] < 0),
        })  # fmt: skip
        if wait:
            rows[-1]["wait_s_diff"] = round(float(me.admission_wait_s_mean - ref.admission_wait_s_mean), 3)
            rows[-1]["zone_pct"] = round(100.0 * (me.zone_s / ref.zone_s - 1.0), 2)
    return pd.DataFrame(rows)


def _markdown(df) -> str:
    """A pipe table of ``df`` (no tabulate needed)."""
    if not len(df):
        return "(none)"

    def cell(v) -> str:
        return f"{v:.2f}" if isinstance(v, float) else str(v)

    lines = ["| " + " | ".join(df.columns) + " |", "|" + "---|" * len(df.columns)]
    lines += ["| " + " | ".join(cell(v) for v in row) + " |" for row in df.itertuples(index=False)]
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sweep", type=Path, help="an envelope sweep folder (its cells.csv)")
    ap.add_argument("--policy", default="rl")
    ap.add_argument("--reference", default="scheduled")
    args = ap.parse_args()
    path = args.sweep / "cells.csv"
    if not path.is_file():
        print(f"rl_acceptance.py: {path}: no such file (a sweep folder?)", file=sys.stderr)
        raise SystemExit(2)
    import pandas as pd

    cells = pd.read_csv(path)
    missing = [c for c in (args.policy, args.reference) if c not in set(cells.controller)]
    if missing:
        print(f"rl_acceptance.py: {path}: no cells of controller {', '.join(missing)}", file=sys.stderr)
        raise SystemExit(2)
    pts, lvl = per_point(cells, args.policy, args.reference), per_level(cells, args.policy, args.reference)
    print(_markdown(pts))
    print()
    print(_markdown(lvl))
    verdict = {
        "sweep": str(args.sweep),
        "policy": args.policy,
        "points": len(pts),
        "safe_everywhere": bool(pts.safe.all()),
        "breaches": int(pts.breaches.sum()),
        "collisions": int(pts.collisions.sum()),
        "infeasible_ok_points": int(pts.infeasible_ok.sum()),
        "infeasible_failed": [
            {
                "rate_vps": r.rate_vps,
                "cav_share": r.cav_share,
                "infeasible": r.infeasible,
                "best_safe_baseline": r.best_safe_baseline,
            }
            for r in pts[~pts.infeasible_ok].itertuples()
        ],
        "levels_ok": int(lvl.ok.sum()),
        "levels": len(lvl),
        "travel_pct_by_level": dict(zip(lvl.rate_vps.astype(str), lvl.travel_pct, strict=True)),
        "half_u2_pct_by_level": dict(zip(lvl.rate_vps.astype(str), lvl.half_u2_pct, strict=True)),
        "fuel_pct_by_level": dict(zip(lvl.rate_vps.astype(str), lvl.fuel_pct, strict=True)),
    }
    print(json.dumps(verdict))


if __name__ == "__main__":
    main()
