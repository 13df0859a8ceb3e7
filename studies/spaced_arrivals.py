"""How many infeasible steps are left when no arrival comes close behind one on the other road?

The paper protocol's infeasible steps come from arrivals (docs/results.md, "Where the
infeasible steps come from"): with FIFO by entry every infeasible step of every baseline is
in the run that starts at a vehicle's arrival, close behind the vehicle of the other road
it must follow through MP. This script measures what is left without such arrivals. It does
not change the protocol; it asks what a protocol with an admission rule would give.

Per seed it draws one Poisson arrival table (rate ``--rate`` per road, v0 ~ U[5, 15] m/s,
from ``numpy.random.default_rng(seed)``; enough vehicles for ``n_vehicles``) and runs
the baselines on ``scenarios/paper.toml`` with ``sequencing = "fifo_entry"`` and each
table variant:

* ``gap 0`` -- the table as drawn (a control: the same kind of traffic as SUMO's flows);
* ``gap G`` -- every arrival delayed, in time order, until at least G s after the latest
  arrival on the other road (and not before the previous one on its own road): an
  "admission" rule applied to the schedule. Travel time counts from the delayed
  schedule, so compare travel times within a variant only.

SUMO still inserts a vehicle only when its road's entry is free, so the entries into the
CZ can come close together again even when the schedule keeps them apart.

Table arrivals get their v0 capped at the safe arrival speed behind the vehicle ahead, as
Poisson arrivals do (`MergeSimulation(cap_table_v0=True)`), so a run is a `MergeSimulation`
of its own (not `evaluate`'s `run_scenario`), in the evaluation's worker pool
(`cavmerge.study.evaluation.pool_map`), ``--workers`` at a time. Prints a row per variant and
controller and ONE JSON line.

    .venv/bin/python studies/spaced_arrivals.py [--seeds 0 1 ...] [--gaps 0 1 2] [--workers 2] [--scenario S]
"""

from __future__ import annotations

import argparse
import json
import statistics

from cavmerge.scenarios import PAPER
from cavmerge.study.evaluation import pool_map

BASELINES = ("conservative", "moderately-conservative", "moderately-aggressive", "aggressive")


def draw_table(seed: int, rate: float, n_per_road: int, gap_s: float) -> list[tuple[float, str, float]]:
    """(time, road, v0) rows in time order, with the cross-road gap applied."""
    import numpy as np

    rng = np.random.default_rng(seed)
    rows = []
    for road in ("main", "merge"):
        t = np.cumsum(rng.exponential(1.0 / rate, n_per_road))
        v0 = rng.uniform(5.0, 15.0, n_per_road)
        rows += [(float(ti), road, float(vi)) for ti, vi in zip(t, v0, strict=True)]
    rows.sort()
    if gap_s <= 0:
        return rows
    out: list[tuple[float, str, float]] = []
    last = {"main": -1e9, "merge": -1e9}
    for t, road, v0 in rows:
        other = "merge" if road == "main" else "main"
        t = max(t, last[other] + gap_s, last[road])
        last[road] = t
        out.append((t, road, v0))
    out.sort()
    return out


def one_run(job: tuple[int, str, float, float, str]) -> dict:
    seed, controller, gap_s, rate, scenario = job
    from cavmerge.config import load_scenario
    from cavmerge.controllers import BaselineController
    from cavmerge.cosim.demand import Arrival
    from cavmerge.cosim.simulation import MergeSimulation
    from cavmerge.run.experiment import summarise
    from cavmerge.run.metrics import StepTally

    sc = load_scenario(scenario, {"sequencing": "fifo_entry"})
    table = draw_table(seed, rate, sc.demand.n_vehicles + 10, gap_s)
    arrivals = [Arrival(round(t, 3), road, v0) for t, road, v0 in table]  # type: ignore[arg-type]
    tally = StepTally(sc.mpc.dt_s)
    sim = MergeSimulation(
        sc, BaselineController(controller), seed, arrivals=arrivals, cap_table_v0=True, recorders=[tally.add]
    )
    with sim:
        sim.run_to_end()
    _, s = summarise(sim, tally, controller, seed, 0.0)
    keys = ("infeasible_total", "infeasible_at_entry", "breaches", "collisions", "travel_time_s_mean",
            "half_u2_mean", "fuel_ml_mean", "n_vehicles")  # fmt: skip
    return {"seed": seed, "controller": controller, "gap_s": gap_s, **{k: s[k] for k in keys}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=list(range(10)))
    ap.add_argument("--gaps", type=float, nargs="+", default=[0.0, 1.0, 2.0])
    ap.add_argument("--rate", type=float, default=0.3, help="arrivals per second and road")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--scenario", default=str(PAPER), help="default: scenarios/paper.toml")
    args = ap.parse_args()
    if args.rate <= 0 or any(g < 0 for g in args.gaps):
        ap.error("--rate must be > 0 and --gaps >= 0")
    jobs = [(s, c, g, args.rate, args.scenario) for g in args.gaps for c in BASELINES for s in args.seeds]
    rows = pool_map(one_run, jobs, args.workers)
    out: dict[str, dict[str, dict[str, float]]] = {}
    print("gap [s]  controller                 infeasible/run (from arrival)  breaches  travel [s] ½u²  fuel")
    for g in args.gaps:
        for c in BASELINES:
            rs = [r for r in rows if r["gap_s"] == g and r["controller"] == c]

            def mean(k: str, rs: list[dict] = rs) -> float:
                return round(statistics.fmean(r[k] for r in rs), 3)

            cell = {k: mean(k) for k in ("infeasible_total", "infeasible_at_entry", "travel_time_s_mean",
                                         "half_u2_mean", "fuel_ml_mean")}  # fmt: skip
            cell["breaches"] = sum(r["breaches"] for r in rs)
            cell["collisions"] = sum(r["collisions"] for r in rs)
            out.setdefault(f"gap_{g:g}", {})[c] = cell
            print(
                f"{g:6.1f}   {c:25s}  {cell['infeasible_total']:8.1f} ({cell['infeasible_at_entry']:6.1f})"
                f"          {cell['breaches']:4d}      {cell['travel_time_s_mean']:6.2f}  "
                f"{cell['half_u2_mean']:5.2f}  {cell['fuel_ml_mean']:5.2f}"
            )
    print(json.dumps({"seeds": len(args.seeds), "rate_vps": args.rate, "sequencing": "fifo_entry", **out}))


if __name__ == "__main__":
    main()
