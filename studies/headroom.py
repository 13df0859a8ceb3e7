"""Where can any θ still beat the gain schedule? The headroom over the envelope (issue 27, item 4).

Two questions, asked at every point of an envelope grid (demand rate per road x CAV share,
``scenarios/paper.toml`` with the envelope's ``sequencing = "sdf"``) on the VALIDATION seeds
(default 100, 101: nothing here is a test result):

* **Infeasibility.** The θ oracle (``studies/theta_oracle.py``) with the schedule as its
  base: the ``scheduled`` controller's θ first; whenever a CAV's solve with it is
  infeasible, the same step is solved again with each candidate θ in turn (the schedule's
  base preset moved to the gain bounds, the four presets, ``--random`` random θ) and the
  first feasible one is kept. ``oracle`` / ``schedule`` infeasible steps is the most a
  per-step θ choice can cut them by (a greedy bound, not a strict one).
* **The ½u²-travel trade.** A family of schedules: the schedule (base rear-end and merge
  gain ``g``, speed-CLF rate ``c_v``, factor 1.5) at every ``--gains`` x ``--cv``
  (default g in 0.25 .. 1.0 at c_v = 1, the shipped schedule g = 0.5, and c_v in 0.5, 2 at
  g = 0.5: the range the residual policy's fields move in at scale 2). Each schedule is a
  point (mean travel time, mean ½u²) per demand level and over the envelope; the lower-left
  envelope of those points is the **schedule front**, the fair comparison for a learned θ
  (a policy that only trades travel time for smoothness lies on it; one that beats it lies
  below it at equal travel time).

Writes into ``--out``: ``runs.csv`` (a row per run, appended as runs finish: ``--resume``
continues a stopped study), ``front.csv`` (each schedule's means per demand level and over
the envelope, ``on_front`` marking the front's points), ``headroom.csv`` (schedule vs oracle
infeasible steps per point) and ``front.png`` (a panel per demand level and the envelope
mean). Prints the totals and ONE line of JSON.

    python studies/headroom.py --out results/headroom [--rates 0.1 0.2 ...] [--shares 1.0 0.7 0.3]
        [--seeds 100 101] [--gains 0.25 0.35 0.5 0.7 1.0] [--cv 0.5 2.0] [--random 10]
        [--controllers rl moderately-aggressive] [--policies LABEL=PATH ...]
        [--fallback-policies LABEL=PATH ...] [--workers 2] [--resume]

``--controllers`` adds registered controllers (the shipped ``rl`` policy, presets) and
``--policies LABEL=PATH`` policy files (checkpoints, run as the ``rl`` controller) at the same
points; each gets its ``front_gap_pct``: its ½u² against the front's at its travel time (the
front linear between its points), in %, per demand level and over the envelope (negative:
below the front; issue 27 asks a learned policy for <= -3 % over the envelope).

``--fallback-policies LABEL=PATH``: policy files run as the ``rl`` controller with its **θ
fallback** on (a copy of the file written with it, `cavmerge policy fallback`, in a scratch
folder removed after): whenever a CAV's solve with the policy's θ is infeasible, the same
step is solved again (from the same warm start) with the θ of the policy's zero action (the
schedule its residual moves), then with each of the oracle's candidates in its order (its
ten random θ whatever ``--random``), and the first feasible one is kept (docs/method.md
§7); ``first_infeasible`` counts the policy's infeasible solves, ``rescued`` those the
fallback made feasible (the run summary's ``theta_fallback_tried`` and
``theta_fallback_rescued``), and ``infeasible_total`` the steps infeasible after it.

``--final``: the one measurement after a choice (issue 27's acceptance), on TEST seeds
(0-9, 200-229; validation seeds refused then) and without the oracle: the front and the
chosen policy at the same points and seeds. Not for choosing anything.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import cavmerge.rl  # noqa: F401  (registers controller rl; no torch until one is built)
from cavmerge.scenarios import PAPER
from cavmerge.study.evaluation import Case, Setup, evaluate_cases

SCHEDULE_G, SCHEDULE_CV = 0.5, 1.0  # the shipped schedule's base (conservative)
METRICS = ("infeasible_total", "breaches", "collisions", "travel_time_s_mean", "half_u2_mean", "fuel_ml_mean")
KEY = ("spec", "rate_vps", "cav_share", "seed")
TRAVEL_TOL = 0.002  # "equal travel time" (issue 27): within 0.2 %


def spec_name(g: float | None, cv: float | None, controller: str | None = None) -> str:
    if controller is not None:
        return controller
    return "oracle" if g is None else f"schedule g={g:g} cv={cv:g}"


class Family:
    """A controller factory for `evaluate_cases`: a schedule of the family (``g``, ``cv``),
    with ``g`` None the oracle around the shipped schedule, or a registered controller
    (``named``, as `cavmerge run` builds it; ``LABEL=PATH``: the ``rl`` controller with
    that policy file); the oracle's counts (``first_infeasible``,
    ``rescued``; 0 for the others) are the run's extra columns."""

    def __init__(
        self,
        g: float | None,
        cv: float | None,
        n_random: int,
        named: str | None = None,
    ) -> None:
        self.g, self.cv, self.n_random, self.named = g, cv, n_random, named

    def __call__(self, sc) -> Setup:
        from cavmerge.control.theta import preset
        from cavmerge.controllers import ScheduledController

        base = preset("conservative")
        counts = {"first_infeasible": 0, "rescued": 0}
        mpc = None
        if self.named is not None and "=" in self.named:  # LABEL=PATH: the rl controller with that policy
            from cavmerge.controllers import make

            controller = make("rl", sc, policy=self.named.partition("=")[2])
        elif self.named is not None:
            controller = self.named
        elif self.g is None:
            sys.path.insert(0, str(Path(__file__).resolve().parent))
            from theta_oracle import candidates, oracle_mpc

            mpc = oracle_mpc(sc, candidates("conservative", self.n_random, sc.theta_bounds_params()), counts)
            controller = ScheduledController(sc, base)
        else:
            theta = replace(base, alpha_rear=self.g, alpha_merge=self.g, c_v=self.cv)
            controller = ScheduledController(sc, theta)
        return Setup(controller, mpc=mpc, columns=lambda: dict(counts))


def point(rate: float, share: float) -> dict:
    """The scenario keys of an envelope point."""
    return {
        "sequencing": "sdf",
        "demand.rate_main_vps": rate,
        "demand.rate_merge_vps": rate,
        "demand.cav_share": share,
    }


def runs_row(run: dict) -> dict:
    """A runs.csv row from `evaluate_cases`'s row."""
    return {
        "spec": run["controller"],
        **{k: run[k] for k in ("g", "cv", "rate_vps", "cav_share", "seed")},
        **{k: run[k] for k in METRICS},
        # every CAV that entered: also those after the first n_vehicles to leave
        "breaches": run["breaches"] + run["breaches_not_counted"],
        # the oracle's counts, or the rl controller's own θ fallback's (the run summary's)
        "first_infeasible": run["first_infeasible"] + run["theta_fallback_tried"],
        "rescued": run["rescued"] + run["theta_fallback_rescued"],
    }


def run_cases(cases: list[Case], rows: list[dict], runs_path: Path, total: int, workers: int) -> None:
    """Every case through `evaluate_cases`, each finished run appended to ``rows`` and runs.csv."""
    import pandas as pd

    from cavmerge.io import atomic_write, csv_text

    def record(run: dict) -> None:
        row = runs_row(run)
        rows.append(row)
        atomic_write(runs_path, csv_text(pd.DataFrame(rows)))
        if row["breaches"] or row["collisions"]:
            print(
                f"SAFETY: {row['spec']} at {row['rate_vps']} veh/s, share {row['cav_share']}, seed"
                f" {row['seed']}: {row['breaches']} breaches, {row['collisions']} collisions"
            )
        print(
            f"{len(rows)}/{total} {row['spec']} "
            f"{row['rate_vps']} {row['cav_share']} s{row['seed']}: "
            f"infeasible {row['infeasible_total']}, "
            f"travel {row['travel_time_s_mean']:.3f}, ½u² {row['half_u2_mean']:.3f}",
            flush=True,
        )

    evaluate_cases(cases, workers=workers, on_row=record)


def pareto(points: list[tuple[float, float]]) -> list[bool]:
    """Which (travel, ½u²) points no other point beats in both (lower is better)."""
    return [not any(t2 <= t and u2 <= u and (t2, u2) != (t, u) for t2, u2 in points) for t, u in points]


def front_gap_pct(on, travel: float, half_u2: float) -> float | None:
    """How far (in % of the front's ½u²) a point lies above (+) or below (-) the schedule
    front at its travel time: the front linear between its points, and flat for up to 0.2 %
    of travel time beyond its ends (the issue's "equal travel time"); further out, None (no
    schedule drives that fast or slow)."""
    import numpy as np

    on = on.sort_values("travel_time_s_mean")
    t, u = on.travel_time_s_mean.to_numpy(), on.half_u2_mean.to_numpy()
    if not t[0] * (1 - TRAVEL_TOL) <= travel <= t[-1] * (1 + TRAVEL_TOL):
        return None
    ref = float(np.interp(travel, t, u))
    return round(100.0 * (half_u2 - ref) / ref, 2)


def _mean_or_none(values) -> float | None:
    """The mean of a column of gaps, None if any level had none (outside its front)."""
    return None if values.isna().any() else round(float(values.mean()), 2)


def summarise(runs, out: Path) -> dict:
    import pandas as pd

    from cavmerge.io import atomic_write, csv_text

    fam = runs[runs.spec.str.startswith("schedule")]
    named = runs[~runs.spec.str.startswith("schedule") & (runs.spec != "oracle")]
    rows = []
    for level, part in [
        *((f"{r:g}", fam[fam.rate_vps == r]) for r in sorted(fam.rate_vps.unique())),
        ("envelope", fam),
    ]:
        m = part.groupby(["spec", "g", "cv"], as_index=False)[list(METRICS)].mean()
        m.insert(0, "rate_vps", level)
        m["on_front"] = pareto(list(zip(m.travel_time_s_mean, m.half_u2_mean, strict=True)))
        m["front_gap_pct"] = float("nan")
        rows.append(m)
        others = named if level == "envelope" else named[named.rate_vps == float(level)]
        if len(others):
            o = others.groupby("spec", as_index=False)[list(METRICS)].mean()
            o.insert(0, "rate_vps", level)
            o["on_front"] = False
            on = m[m.on_front]
            o["front_gap_pct"] = [
                front_gap_pct(on, t, u) for t, u in zip(o.travel_time_s_mean, o.half_u2_mean, strict=True)
            ]
            rows.append(o)
    front = pd.concat(rows, ignore_index=True)
    atomic_write(out / "front.csv", csv_text(front))
    shipped = runs[runs.spec == spec_name(SCHEDULE_G, SCHEDULE_CV)]
    both = shipped.merge(
        runs[runs.spec == "oracle"], on=["rate_vps", "cav_share", "seed"], suffixes=("", "_oracle")
    )
    head = both.groupby(["rate_vps", "cav_share"], as_index=False)[
        ["infeasible_total", "infeasible_total_oracle", "rescued_oracle", "first_infeasible_oracle"]
    ].sum()
    atomic_write(out / "headroom.csv", csv_text(head))
    _plot(front, out / "front.png")
    env = front[front.rate_vps == "envelope"]
    env_fam = env[env.spec.str.startswith("schedule")]
    return {
        "runs": len(runs),
        "points": int(runs.groupby(["rate_vps", "cav_share"]).ngroups),
        "seeds": sorted(int(s) for s in runs.seed.unique()),
        "breaches": int(runs.breaches.sum()),
        "collisions": int(runs.collisions.sum()),
        # (without oracle runs, --final: the schedule's own total, no oracle numbers)
        "infeasible_schedule": int((both if len(both) else shipped).infeasible_total.sum()),
        "infeasible_oracle": int(both.infeasible_total_oracle.sum()) if len(both) else None,
        "oracle_ratio": (
            round(both.infeasible_total_oracle.sum() / max(both.infeasible_total.sum(), 1), 3)
            if len(both)
            else None
        ),
        "named_envelope": {
            r.spec: {
                "travel_s": round(r.travel_time_s_mean, 3),
                "half_u2": round(r.half_u2_mean, 3),
                "front_gap_pct": None if pd.isna(r.front_gap_pct) else r.front_gap_pct,
            }
            for r in env[~env.spec.str.startswith("schedule")].itertuples()
        },
        # the gap at each demand level against that level's front, averaged over the levels
        "named_gap_pct_mean_over_levels": {
            spec: _mean_or_none(g.front_gap_pct)
            for spec, g in front[
                (front.rate_vps != "envelope") & ~front.spec.str.startswith("schedule")
            ].groupby("spec")
        },
        "front_envelope": [
            {"spec": r.spec, "travel_s": round(r.travel_time_s_mean, 3), "half_u2": round(r.half_u2_mean, 3)}
            for r in env_fam[env_fam.on_front].sort_values("travel_time_s_mean").itertuples()
        ],
    }


def _plot(front, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cavmerge.io import atomic_save

    levels = list(dict.fromkeys(front.rate_vps))
    cols = min(4, len(levels))
    fig, axes = plt.subplots(
        -(-len(levels) // cols),
        cols,
        figsize=(3.6 * cols, 3.2 * -(-len(levels) // cols)),
        squeeze=False,
        layout="constrained",
    )
    for ax, level in zip(axes.flat, levels, strict=False):
        part = front[front.rate_vps == level]
        others = part[~part.spec.str.startswith("schedule")]
        part = part[part.spec.str.startswith("schedule")]
        on = part[part.on_front].sort_values("travel_time_s_mean")
        for r in others.itertuples():
            ax.scatter([r.travel_time_s_mean], [r.half_u2_mean], marker="x", color="black", zorder=4)
            ax.annotate(r.spec, (r.travel_time_s_mean, r.half_u2_mean), fontsize=6, xytext=(3, 3),
                        textcoords="offset points")  # fmt: skip
        ax.plot(on.travel_time_s_mean, on.half_u2_mean, "-", color="0.6", zorder=1, label="schedule front")
        for cv, marker in zip(sorted(part.cv.unique()), "os^v", strict=False):
            p = part[part.cv == cv]
            sc = ax.scatter(
                p.travel_time_s_mean,
                p.half_u2_mean,
                c=p.g,
                cmap="viridis",
                marker=marker,
                vmin=front.g.min(),
                vmax=front.g.max(),
                label=f"c_v = {cv:g}",
                zorder=2,
            )
        ship = part[(part.g == SCHEDULE_G) & (part.cv == SCHEDULE_CV)]
        ax.scatter(
            ship.travel_time_s_mean,
            ship.half_u2_mean,
            s=120,
            facecolors="none",
            edgecolors="red",
            label="shipped schedule",
            zorder=3,
        )
        ax.set_title("over the envelope" if level == "envelope" else f"{level} veh/s per road")
        ax.set_xlabel("mean travel time [s]")
        ax.set_ylabel("mean ½u² [m²/s³]")
    for ax in list(axes.flat)[len(levels) :]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=7)
    fig.colorbar(sc, ax=axes, label="base rear-end and merge gain g [1/s]", shrink=0.6)
    atomic_save(lambda p: fig.savefig(p, dpi=110, format="png"), path)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--scenario", type=Path, default=PAPER)
    ap.add_argument("--rates", type=float, nargs="+", default=[0.1, 0.2, 0.3, 0.4, 0.5, 0.6])
    ap.add_argument("--shares", type=float, nargs="+", default=[1.0, 0.7, 0.3])
    ap.add_argument("--seeds", type=int, nargs="+", default=[100, 101])
    ap.add_argument("--gains", type=float, nargs="+", default=[0.25, 0.35, 0.5, 0.7, 1.0])
    ap.add_argument(
        "--cv", type=float, nargs="*", default=[0.5, 2.0], help="c_v values at g = 0.5 (c_v = 1 always)"
    )
    ap.add_argument("--random", type=int, default=10, help="random θ candidates of the oracle")
    ap.add_argument(
        "--controllers", nargs="*", default=[], help="registered controllers run beside the family (e.g. rl)"
    )
    ap.add_argument(
        "--policies", nargs="*", default=[], metavar="LABEL=PATH", help="policy files run as controller rl"
    )
    ap.add_argument(
        "--fallback-policies",
        nargs="*",
        default=[],
        metavar="LABEL=PATH",
        help="policy files run as controller rl with the θ fallback (a measurement)",
    )
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--resume", action="store_true", help="keep the runs already in OUT/runs.csv")
    ap.add_argument("--final", action="store_true", help="the one run after a choice: test seeds, no oracle")
    args = ap.parse_args()
    if args.final:
        bad = [s for s in args.seeds if not (0 <= s <= 9 or 200 <= s <= 229)]
        if bad:
            ap.error(f"--seeds: {bad} are not test seeds (0-9, 200-229), which --final is for")
    else:
        bad = [s for s in args.seeds if not 100 <= s <= 109]
        if bad:
            ap.error(f"--seeds: {bad} are not validation seeds (100-109); the headroom is measured on those")
    import pandas as pd

    from cavmerge.controllers import check_name
    from cavmerge.errors import ConfigError

    try:
        for c in args.controllers:
            check_name(c, "--controllers")
    except ConfigError as exc:
        ap.error(str(exc))
    for p in [*args.policies, *args.fallback_policies]:
        label, _, path = p.partition("=")
        if not (label and path) or label.startswith("schedule") or label == "oracle":
            ap.error(f"--policies: {p!r} is not LABEL=PATH (a label of its own)")
        if not Path(path).is_file():
            ap.error(f"--policies: {path}: no such policy file")
    for p in args.fallback_policies:
        from cavmerge.rl.controller import load_policy

        path = p.partition("=")[2]
        try:
            on = load_policy(path).theta_fallback
        except ConfigError as exc:
            ap.error(f"--fallback-policies: {exc}")
        if on:
            ap.error(f"--fallback-policies: {path} runs with the θ fallback already; give it with --policies")
    args.out.mkdir(parents=True, exist_ok=True)
    runs_path = args.out / "runs.csv"
    if runs_path.exists() and not args.resume:
        ap.error(f"--out: {runs_path} exists; pass --resume to continue it")
    done = pd.read_csv(runs_path) if runs_path.exists() else pd.DataFrame(columns=[*KEY])
    have = {tuple(r) for r in done[list(KEY)].itertuples(index=False)}
    # the shipped schedule always (the oracle's base), then the family, then the oracle
    specs = [(SCHEDULE_G, SCHEDULE_CV), *((g, SCHEDULE_CV) for g in args.gains)]
    specs += [*((SCHEDULE_G, cv) for cv in args.cv), *([] if args.final else [(None, None)])]
    specs = [(g, cv, None) for g, cv in dict.fromkeys(specs)]
    specs += [(None, None, c) for c in args.controllers]
    from cavmerge.io import temporary_dir

    with temporary_dir("cavmerge_headroom_") as scratch:
        policies = [(p.partition("=")[0], Path(p.partition("=")[2]).resolve()) for p in args.policies]
        if args.fallback_policies:  # each a copy with the θ fallback on, for this study only
            from cavmerge.rl.controller import write_fallback

            for i, p in enumerate(args.fallback_policies):
                label, _, path = p.partition("=")
                policies.append((label, write_fallback(path, Path(scratch) / f"fallback_{i}.zip")))
        specs += [(None, None, f"{label}={path}") for label, path in policies]
        cases = [
            Case(
                Family(g, cv, args.random, named),
                seed,
                args.scenario.resolve(),
                point(r, s),
                label=spec_name(g, cv, named and named.partition("=")[0]),
                columns={"g": g, "cv": cv, "rate_vps": r, "cav_share": s},
            )
            for r in args.rates
            for s in args.shares
            for seed in args.seeds
            for g, cv, named in specs
            if (spec_name(g, cv, named and named.partition("=")[0]), r, s, seed) not in have
        ]
        print(f"{len(cases)} runs to do ({len(have)} kept), {args.workers} workers", flush=True)
        rows = done.to_dict("records")
        try:
            run_cases(cases, rows, runs_path, len(have) + len(cases), args.workers)
        except KeyboardInterrupt:
            print(f"interrupted: {len(rows)} runs kept in {runs_path} (--resume continues)", file=sys.stderr)
            sys.exit(130)
    out = summarise(pd.DataFrame(rows), args.out)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
