"""The rule that chooses the policy trained over the envelope, applied to a headroom study.

The rule was fixed in docs/results.md ("The rule that will choose the policy trained over
the envelope", issue 27 item 5) before any candidate ran. Given the folder of one
`studies/headroom.py` invocation that ran the candidates (``--policies LABEL=PATH``) and
the shipped policy (``--controllers rl``) beside the schedule family on validation seeds:

1. eligible: 0 breaches and 0 collisions in the candidate's runs; no more infeasible steps
   in total than the shipped schedule (g = 0.5, c_v = 1) on the same runs (rate, share,
   seed); a gap to the front defined at every demand level (``front_gap_pct`` in
   ``front.csv``: its travel time within that level's front, ±0.2 %);
2. chosen: the eligible candidate with the lowest gap averaged over the demand levels;
3. shipped only if that gap is below 0 and below the shipped policy's (same invocation).

Rule 3 (``--max-travel-pct PCT``) adds to 1: a travel time over the envelope at most PCT %
above the shipped schedule's. Rule 4 (``--no-shipped-bar``, with rule 3's PCT = 1) takes
candidates only from training runs that their command reproduces, and drops the bar of
3's second half: the shipped policy came from a run that cannot be reproduced (issue
27's last line), so its row is reported beside the choice but does not stop it.
Rule 5 (``--max-fuel-pct PCT``) adds the same line for fuel. Rule 9
(``--max-level-travel-pct PCT``) adds a travel time line at EVERY demand level: the median
over the level's runs of the candidate's travel time over the shipped schedule's on the
same run (rate, share, seed) at most 1 + PCT / 100 -- a median, so that the few runs where
the schedule jams (−24 % at 0.5–0.6 veh/s with 30 % CAVs on seeds 100–104) do not hide a
policy that is slower at every other run of that level. Rule 13 (``--theta-fallback``):
the candidates ran with the θ fallback, and the choice ships with it on. Rule 14
(``--level-line``) adds issue 27's per-level acceptance line on the validation seeds: at
EVERY demand level the means over the level's runs have the candidate's travel time within
±0.2 % of the shipped schedule's on the same runs and its ½u² and fuel below the schedule's.

Prints one row per candidate (and the shipped policy, for reference) and ONE line of JSON
with the verdict. Reads only; writes nothing -- unless ``--ship`` is given with the
candidates' checkpoints (``--policies LABEL=PATH``, as the study ran them): then, if the
verdict ships, the chosen checkpoint and its training run's record go into the package's
policy folder (`cavmerge.rl.release.ship`, atomic writes) with ``chosen.json`` (the study,
its seeds, every candidate's row, the rule, the choice). A verdict that does not ship
writes nothing and exits 1.

    .venv/bin/python studies/select_envelope.py results/headroom_select_4c372b7 \
        --candidates c250k c500k c750k c1m
    .venv/bin/python studies/select_envelope.py results/headroom_select2_b185bd3 \
        --candidates c750k c850k c900k c950k c1m --ship \
        --policies c950k=results/train-fleet/checkpoints/sac_950000_steps.zip ...
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

RULE = (
    "issue 27's envelope rule (docs/results.md), fixed before its candidates ran; validation seeds only: "
    "eligible = 0 breaches, 0 collisions, no more infeasible steps than the shipped schedule (g = 0.5, "
    "c_v = 1) on the same runs, a gap to the schedule front defined at every demand level; chosen = the "
    "lowest gap averaged over the levels; shipped only if that gap is below 0 and below the shipped "
    "policy's in the same study"
)
RULE_3 = (
    "; rule 3 (--max-travel-pct): eligible also only with a travel time over the envelope at most "
    "{pct:g} % above the shipped schedule's"
)
RULE_4 = (
    "; rule 4 (--no-shipped-bar): the candidates are only policies of training runs that their "
    "command reproduces (uninterrupted, or resumed exactly), and the shipped policy, whose run cannot be "
    "reproduced, is reported but is no bar: shipped if the gap is below 0"
)
RULE_5 = (
    "; rule 5 (--max-fuel-pct with --no-shipped-bar): the candidates are only policies of training runs "
    "that their command reproduces; eligible also only with a fuel use over the envelope at most {pct:g} % "
    "above the shipped schedule's; the shipped policy, which fails that line, is reported but is no bar: "
    "shipped if the gap is below 0"
)
RULE_9 = (
    "; rule 9 (--max-level-travel-pct): eligible also only if at every demand level the median over the "
    "level's runs of the travel time over the shipped schedule's on the same run is at most {pct:g} % above 1"
)
RULE_13 = (
    "; rule 13 (--theta-fallback): the candidates ran with the θ fallback (an infeasible solve with the "
    "policy's θ solved again with its zero action's θ, then the θ oracle's candidates), and the choice "
    "ships with it on"
)
RULE_14 = (
    "; rule 14 (--level-line): eligible also only if at every demand level the means over the level's "
    "runs have the travel time within +-{pct:g} % of the shipped schedule's on the same runs and the "
    "½u² and the fuel below its (issue 27's acceptance line, on validation seeds)"
)
RULE_14_SE = (
    " (--level-line-se): the travel time within +-{pct:g} % or within {k:g} standard errors of that "
    "level's paired mean (the spread of its per-seed means of the runs' relative differences / "
    "sqrt(seeds)), whichever is wider"
)
SCHEDULE = "schedule g=0.5 cv=1"  # the shipped `scheduled` controller in headroom.py's names
KEYS = ["rate_vps", "cav_share", "seed"]
LEVEL_TRAVEL_TOL_PCT = 0.2  # rule 14: "equal travel time" (issue 27), as studies/rl_acceptance.py


def level_travel_pct(runs, label: str) -> dict[str, float | None]:
    """Per demand level of the schedule's runs: the median over its runs of 100 x (the travel
    time of ``label`` over the shipped schedule's on the same run - 1) [%] (rule 9); None at a
    level where ``label`` has no run (which fails the rule)."""
    own = runs[runs.spec == label][[*KEYS, "travel_time_s_mean"]]
    sched = runs[runs.spec == SCHEDULE][[*KEYS, "travel_time_s_mean"]]
    paired = own.merge(sched, on=KEYS, suffixes=("", "_schedule"))
    paired["pct"] = 100.0 * (paired.travel_time_s_mean / paired.travel_time_s_mean_schedule - 1.0)
    levels = sorted(set(runs[runs.spec == SCHEDULE].rate_vps.tolist()))
    by = {r: g.pct for r, g in paired.groupby("rate_vps")}
    return {f"{r:g}": round(float(by[r].median()), 2) if r in by else None for r in levels}


def _se_over_seeds(rel) -> float:
    """`studies/paired_runs.py`'s standard error over the seeds (one definition), imported as the
    studies import each other."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from paired_runs import _se_over_seeds

    return _se_over_seeds(rel)


def level_line(
    runs, label: str, tol_pct: float = LEVEL_TRAVEL_TOL_PCT, se_k: float | None = None
) -> dict[str, dict | None]:
    """Per demand level of the schedule's runs (rule 14): the means over the level's runs of
    ``label`` and of the shipped schedule on the same runs, their relative differences [%]
    (``travel_pct``, ``half_u2_pct``, ``fuel_pct``) and ``ok``: travel within +-``tol_pct`` %,
    ½u² and fuel below (`studies/rl_acceptance.py`'s per-level line); None at a level where
    ``label`` has no run (which fails the rule).

    With ``se_k`` (``--level-line-se``, a reading of the line the busy levels' runs can decide,
    docs/results.md "How finely the level line can be read") the travel band is the wider of
    +-``tol_pct`` % and ``se_k`` standard errors of the level's paired mean: the sample spread
    of its per-seed means of the runs' relative travel differences [%] / sqrt(seeds) (0 with
    one seed); each level then also gives ``band_pct``."""
    cols = ["travel_time_s_mean", "half_u2_mean", "fuel_ml_mean"]
    own = runs[runs.spec == label][[*KEYS, *cols]]
    sched = runs[runs.spec == SCHEDULE][[*KEYS, *cols]]
    paired = own.merge(sched, on=KEYS, suffixes=("", "_schedule"))
    levels = sorted(set(runs[runs.spec == SCHEDULE].rate_vps.tolist()))
    out: dict[str, dict | None] = {}
    for rate in levels:
        g = paired[paired.rate_vps == rate]
        if not len(g):
            out[f"{rate:g}"] = None
            continue
        d = {c: 100.0 * (float(g[c].mean()) / float(g[f"{c}_schedule"].mean()) - 1.0) for c in cols}
        band = tol_pct
        if se_k is not None:
            rel = 100.0 * (g.travel_time_s_mean / g.travel_time_s_mean_schedule - 1.0)
            se = _se_over_seeds(rel.set_axis(g.seed.rename("seed")))  # nan with one seed
            band = max(tol_pct, se_k * (0.0 if math.isnan(se) else se))
        out[f"{rate:g}"] = {
            "travel_pct": round(d["travel_time_s_mean"], 2),
            "half_u2_pct": round(d["half_u2_mean"], 2),
            "fuel_pct": round(d["fuel_ml_mean"], 2),
            **({"band_pct": round(band, 3)} if se_k is not None else {}),
            "ok": bool(
                abs(d["travel_time_s_mean"]) <= band and d["half_u2_mean"] < 0 and d["fuel_ml_mean"] < 0
            ),
        }
    return out


def candidate_row(
    runs,
    front,
    label: str,
    max_travel_pct: float | None = None,
    max_fuel_pct: float | None = None,
    max_level_travel_pct: float | None = None,
    level_line_on: bool = False,
    level_line_se: float | None = None,
) -> dict:
    """The rule's inputs for one named controller of the study; with ``max_travel_pct`` (rule
    3) also eligible only with a travel time over the envelope at most that many % above the
    shipped schedule's in the same study, with ``max_fuel_pct`` (rule 5) the same for fuel,
    with ``max_level_travel_pct`` (rule 9) only with `level_travel_pct` at most that at every
    demand level, with ``level_line_on`` (rule 14) only with `level_line` ok at every level (its
    travel band widened by ``level_line_se`` standard errors where given)."""
    own = runs[runs.spec == label]
    sched = runs[runs.spec == SCHEDULE].merge(own[KEYS], on=KEYS)
    levels = front[(front.spec == label) & (front.rate_vps != "envelope")]
    gaps = {str(r.rate_vps): (None if math.isnan(r.front_gap_pct) else float(r.front_gap_pct))
            for r in levels.itertuples()}  # fmt: skip
    defined = bool(len(gaps)) and all(g is not None for g in gaps.values())
    env = front[(front.spec == label) & (front.rate_vps == "envelope")]
    row = {
        "label": label,
        "runs": len(own),
        "breaches": int(own.breaches.sum()),
        "collisions": int(own.collisions.sum()),
        "infeasible": int(own.infeasible_total.sum()),
        "infeasible_schedule": int(sched.infeasible_total.sum()),
        "gap_pct_by_level": gaps,
        "gap_pct_mean_over_levels": round(sum(gaps.values()) / len(gaps), 2) if defined else None,
        "travel_s": round(float(env.travel_time_s_mean.iloc[0]), 3) if len(env) else None,
        "half_u2": round(float(env.half_u2_mean.iloc[0]), 3) if len(env) else None,
        "fuel_ml": round(float(env.fuel_ml_mean.iloc[0]), 3) if len(env) else None,
    }
    why = []
    if not len(own):
        why.append("no runs")
    if row["breaches"] or row["collisions"]:
        why.append(f"{row['breaches']} breaches, {row['collisions']} collisions")
    if row["infeasible"] > row["infeasible_schedule"]:
        why.append(f"{row['infeasible']} infeasible steps > the schedule's {row['infeasible_schedule']}")
    if not defined:
        missing = [lv for lv, g in gaps.items() if g is None]
        why.append(f"no gap at {', '.join(missing) or 'any level'} veh/s (outside that level's front)")
    ref = front[(front.spec == SCHEDULE) & (front.rate_vps == "envelope")]
    lines = (("travel", "travel_s", "travel_time_s_mean", max_travel_pct, "travel time"),
             ("fuel", "fuel_ml", "fuel_ml_mean", max_fuel_pct, "fuel"))  # fmt: skip
    for name, key, col, limit, what in lines:
        if limit is None:
            continue
        ref_v = float(ref[col].iloc[0]) if len(ref) else math.nan
        pct = 100.0 * (row[key] / ref_v - 1.0) if row[key] is not None else math.nan
        row[f"{name}_pct_vs_schedule"] = None if math.isnan(pct) else round(pct, 2)
        if not pct <= limit:
            why.append(f"{what} {pct:+.2f} % over the schedule's (more than {limit:g} %)")
    if max_level_travel_pct is not None:
        by_level = row["travel_pct_by_level"] = level_travel_pct(runs, label)
        over = [
            f"{lv} ({'no run' if pct is None else f'{pct:+.2f} %'})"
            for lv, pct in by_level.items()
            if pct is None or not pct <= max_level_travel_pct
        ]
        if over or not by_level:
            why.append(
                f"median travel time over the schedule's above +{max_level_travel_pct:g} % at "
                f"{', '.join(over) or 'every level (no paired runs)'} veh/s"
            )
    if level_line_on:
        line = row["level_line"] = level_line(runs, label, se_k=level_line_se)
        bad = []
        for lv, v in line.items():
            if v is None:
                bad.append(f"{lv} (no run)")
            elif not v["ok"]:
                bad.append(f"{lv} (travel {v['travel_pct']:+.2f} %, ½u² {v['half_u2_pct']:+.2f} %, "
                           f"fuel {v['fuel_pct']:+.2f} %)")  # fmt: skip
        if bad or not line:
            band = f"+-{LEVEL_TRAVEL_TOL_PCT:g} %" + (f" or {level_line_se:g} SE" if level_line_se else "")
            why.append(
                f"not at the schedule's travel time ({band}) with less ½u² and fuel at "
                f"{', '.join(bad) or 'every level (no paired runs)'} veh/s"
            )
    row["eligible"] = not why
    row["why_not"] = "; ".join(why)
    return row


def select(
    runs,
    front,
    candidates: list[str],
    shipped: str = "rl",
    max_travel_pct: float | None = None,
    shipped_bar: bool = True,
    max_fuel_pct: float | None = None,
    max_level_travel_pct: float | None = None,
    level_line_on: bool = False,
    level_line_se: float | None = None,
) -> dict:
    """The rule's verdict: every candidate's row, the chosen one and whether it ships (with
    ``shipped_bar`` False, rule 4: the shipped policy's row is reported, not a bar)."""
    limits = (max_travel_pct, max_fuel_pct, max_level_travel_pct, level_line_on, level_line_se)
    rows = [candidate_row(runs, front, c, *limits) for c in candidates]
    ref = candidate_row(runs, front, shipped, *limits)
    eligible = [r for r in rows if r["eligible"]]
    chosen = min(eligible, key=lambda r: r["gap_pct_mean_over_levels"]) if eligible else None
    ship, reason = False, "no candidate is eligible"
    if chosen is not None:
        gap, ref_gap = chosen["gap_pct_mean_over_levels"], ref["gap_pct_mean_over_levels"]
        if gap >= 0:
            reason = f"{chosen['label']}'s gap {gap:+.2f} % is not below 0"
        elif not shipped_bar:
            ship, reason = True, f"{chosen['label']}: gap {gap:+.2f} % < 0 (rule 4: no shipped-policy bar)"
        elif ref_gap is not None and gap >= ref_gap:
            reason = (
                f"{chosen['label']}'s gap {gap:+.2f} % is not below the shipped policy's {ref_gap:+.2f} %"
            )
        else:
            ship, reason = True, f"{chosen['label']}: gap {gap:+.2f} % < 0 and < the shipped policy's"
    return {
        "candidates": rows,
        "shipped_policy": ref,
        "chosen": None if chosen is None else chosen["label"],
        "ships": ship,
        "reason": reason,
    }


def _table(verdict: dict) -> str:
    head = (
        "| candidate | runs | breaches / collisions | infeasible (schedule) | gap by level [%] "
        "| mean gap [%] | eligible |"
    )
    lines = [head, "|---|---:|---:|---:|---|---:|---|"]
    for r in [*verdict["candidates"], verdict["shipped_policy"]]:
        gaps = ", ".join("—" if g is None else f"{g:+.1f}" for g in r["gap_pct_by_level"].values())
        mean = "—" if r["gap_pct_mean_over_levels"] is None else f"{r['gap_pct_mean_over_levels']:+.2f}"
        ok = "yes" if r["eligible"] else f"no: {r['why_not']}"
        lines.append(
            f"| {r['label']} | {r['runs']} | {r['breaches']} / {r['collisions']} | "
            f"{r['infeasible']} ({r['infeasible_schedule']}) | {gaps} | {mean} | {ok} |"
        )
    return "\n".join(lines)


def _usage_error(msg: str) -> None:
    print(f"select_envelope.py: {msg}", file=sys.stderr)
    raise SystemExit(2)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("study", type=Path, help="a studies/headroom.py output folder")
    ap.add_argument("--candidates", nargs="+", required=True, metavar="LABEL")
    ap.add_argument("--shipped", default="rl", help="the shipped policy's label in the study")
    ap.add_argument("--max-travel-pct", type=float, metavar="PCT",
                    help="rule 3: eligible only within PCT %% of the schedule's travel time")  # fmt: skip
    ap.add_argument("--max-fuel-pct", type=float, metavar="PCT",
                    help="rule 5: eligible only within PCT %% of the schedule's fuel")  # fmt: skip
    ap.add_argument("--max-level-travel-pct", type=float, metavar="PCT",
                    help="rule 9: eligible only within PCT %% of the schedule's travel time at every "
                         "demand level (median of the paired runs)")  # fmt: skip
    ap.add_argument("--no-shipped-bar", action="store_true",
                    help="rule 4: the shipped policy (its run not reproducible) is no bar")  # fmt: skip
    ap.add_argument("--policies", nargs="+", default=[], metavar="LABEL=PATH",
                    help="the candidates' checkpoints (for --ship)")  # fmt: skip
    ap.add_argument("--ship", action="store_true", help="ship the verdict's choice (if it ships)")
    ap.add_argument("--into", type=Path, metavar="DIR", help="where to ship (default: the package's folder)")
    ap.add_argument("--level-line", action="store_true",
                    help="rule 14: eligible only at the schedule's travel time (+-0.2 %%) with less ½u² and "
                    "fuel at every demand level (means over the level's runs)")  # fmt: skip
    ap.add_argument("--level-line-se", type=float, metavar="K",
                    help="with --level-line: the travel band the wider of +-0.2 %% and K standard errors of "
                    "the level's paired mean (a reading the busy levels can decide; not issue 27's as "
                    "written)")  # fmt: skip
    ap.add_argument("--theta-fallback", action="store_true",
                    help="ship the choice run with the θ fallback (rule 13: candidates measured with "
                    "studies/headroom.py --fallback-policies)")  # fmt: skip
    args = ap.parse_args()
    policies = {}
    for item in args.policies:
        label, sep, path = item.partition("=")
        if not sep or not label or not path:
            _usage_error(f"--policies {item!r}: expected LABEL=PATH")
        if not Path(path).is_file():
            _usage_error(f"--policies {label}={path}: no such file")
        policies[label] = Path(path)
    if args.ship and not policies:
        _usage_error("--ship needs --policies LABEL=PATH for the candidates")
    if args.level_line_se is not None:
        if not args.level_line:
            _usage_error("--level-line-se widens rule 14's band: give --level-line too")
        if not (math.isfinite(args.level_line_se) and args.level_line_se > 0):
            _usage_error(
                f"--level-line-se: {args.level_line_se:g} is not a positive number of standard errors"
            )
    if args.max_fuel_pct is not None and not args.no_shipped_bar:
        _usage_error("--max-fuel-pct is rule 5, which has no shipped-policy bar: give --no-shipped-bar too")
    for name in ("runs.csv", "front.csv"):
        if not (args.study / name).is_file():
            _usage_error(f"{args.study / name}: no such file (a headroom.py folder?)")
    import pandas as pd

    runs = pd.read_csv(args.study / "runs.csv")
    front = pd.read_csv(args.study / "front.csv", dtype={"rate_vps": str})
    front["rate_vps"] = [v if v == "envelope" else f"{float(v):g}" for v in front.rate_vps]
    unknown = [c for c in [*args.candidates, args.shipped] if c not in set(runs.spec)]
    if unknown:
        _usage_error(f"{args.study / 'runs.csv'}: no runs of {', '.join(unknown)}")
    verdict = select(
        runs,
        front,
        args.candidates,
        args.shipped,
        args.max_travel_pct,
        not args.no_shipped_bar,
        args.max_fuel_pct,
        args.max_level_travel_pct,
        args.level_line,
        args.level_line_se,
    )
    print(_table(verdict))
    print(json.dumps(verdict))
    if args.ship:
        rule = RULE if args.max_travel_pct is None else RULE + RULE_3.format(pct=args.max_travel_pct)
        if args.max_fuel_pct is not None:
            rule += RULE_5.format(pct=args.max_fuel_pct)
        elif args.no_shipped_bar:
            rule += RULE_4
        if args.max_level_travel_pct is not None:
            rule += RULE_9.format(pct=args.max_level_travel_pct)
        if args.level_line:
            rule += RULE_14.format(pct=LEVEL_TRAVEL_TOL_PCT)
            if args.level_line_se is not None:
                rule += RULE_14_SE.format(pct=LEVEL_TRAVEL_TOL_PCT, k=args.level_line_se)
        if args.theta_fallback:
            rule += RULE_13
        seeds = sorted(set(runs.seed))
        raise SystemExit(_ship(verdict, policies, args.study, seeds, args.into, rule, args.theta_fallback))


def _ship(
    verdict: dict,
    policies: dict,
    study: Path,
    seeds: list,
    into: Path | None,
    rule: str,
    theta_fallback: bool = False,
) -> int:
    from cavmerge.config import load_scenario
    from cavmerge.errors import ConfigError
    from cavmerge.rl.release import SHIPPED, envelope_shipping_record, ship

    if not verdict["ships"]:
        print(f"select_envelope.py: nothing shipped: {verdict['reason']}", file=sys.stderr)
        return 1
    solver = load_scenario(Path(__file__).resolve().parents[1] / "scenarios" / "paper.toml").mpc.solver
    try:
        ckpt, run, doc = envelope_shipping_record(verdict, policies, study, seeds, rule, solver)
    except ConfigError as exc:
        _usage_error(str(exc))
    ship(ckpt, run, doc, into or SHIPPED, theta_fallback)
    print(f"shipped {ckpt} -> {into or SHIPPED}{' (with the θ fallback)' if theta_fallback else ''}")
    return 0


if __name__ == "__main__":
    main()
