"""Choose an RL checkpoint on the validation seeds (100-109) only, and report every candidate.

Each checkpoint (``sac_<N>_steps.zip`` of the given training folders, and any extra policy
files) runs `scenarios/paper.toml` (the default protocol) as controller ``rl`` on the
validation seeds; one row of JSON per candidate (means over the seeds of the runs' means;
infeasible steps per run; breaches and collisions summed), then ONE line with all of them
and the chosen one. Rule, fixed before looking at any number: among the candidates with 0
breaches and 0 collisions, those within 1 infeasible step per run of the fewest; among them
the lowest ½u² + polynomial fuel whose travel time is within 1 % of ``--travel-ref`` (the best
safe preset's validation travel time; without it, the lowest travel time among them). The
test seeds 0-9 are never run here.

    .venv/bin/python benchmarks/select_policy.py results/train-study [--extra P.zip ...]
        [--travel-ref 12.3] [--every 2] [--workers 2]
    .venv/bin/python benchmarks/select_policy.py --combine OUT1.jsonl OUT2.jsonl --travel-ref 12.28

``--combine`` applies the same rule to the candidate rows that earlier invocations printed
(runs nothing), so that candidates measured at different times are chosen among together.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import re
import tempfile
from pathlib import Path

SCENARIO = Path(__file__).resolve().parent.parent / "scenarios" / "paper.toml"
SEEDS = tuple(range(100, 110))
KEYS = ("infeasible_total", "breaches", "collisions", "travel_time_s_mean", "half_u2_mean", "fuel_ml_mean")


def one(job: tuple[str, int]) -> dict:
    policy, seed = job
    import torch

    torch.set_num_threads(1)
    from cavmerge import controllers
    from cavmerge.config import load_scenario
    from cavmerge.experiment import run_scenario

    sc = load_scenario(SCENARIO)
    with tempfile.TemporaryDirectory() as tmp:
        ctrl = controllers.make("rl", sc, policy)
        s = run_scenario(sc, ctrl, seed, Path(tmp) / "run").summary
    return {"policy": policy, "seed": seed, **{k: s[k] for k in KEYS}}


def candidates(folders: list[Path], every: int) -> list[str]:
    out = []
    for d in folders:
        ckpts = sorted(
            (int(m.group(1)), p)
            for p in (d / "checkpoints").glob("sac_*_steps.zip")
            if (m := re.fullmatch(r"sac_(\d+)_steps\.zip", p.name))
        )
        out += [str(p) for i, (_, p) in enumerate(ckpts) if (len(ckpts) - 1 - i) % every == 0]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folders", type=Path, nargs="*")
    ap.add_argument("--extra", nargs="*", default=[])
    ap.add_argument("--travel-ref", type=float, default=None)
    ap.add_argument("--every", type=int, default=1, help="every k-th checkpoint, counted from the last")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument(
        "--combine",
        nargs="*",
        type=Path,
        default=None,
        help="apply the rule to the candidate rows of earlier runs' output (JSON lines), running nothing",
    )
    args = ap.parse_args()
    if args.combine is not None:
        rows = [json.loads(line) for f in args.combine for line in f.read_text().splitlines() if line.strip()]
        cands = list({r["policy"]: r for r in rows if "policy" in r}.values())
        report(cands, args.travel_ref)
        return
    pols = candidates(args.folders, args.every) + list(args.extra)
    if not pols:
        ap.error("no checkpoints found")
    jobs = [(p, s) for p in pols for s in SEEDS]
    with multiprocessing.get_context("spawn").Pool(args.workers, maxtasksperchild=5) as pool:
        rows = pool.map(one, jobs, chunksize=1)
    n = len(SEEDS)
    cands = []
    for p in pols:
        rs = [r for r in rows if r["policy"] == p]
        c = {"policy": p}
        for k in KEYS:
            tot = sum(r[k] for r in rs)
            c[k] = round(tot / n, 4) if k.endswith("_mean") or k == "infeasible_total" else tot
        cands.append(c)
        print(json.dumps(c), flush=True)
    report(cands, args.travel_ref)


def choose(cands: list[dict], travel_ref: float | None) -> dict | None:
    """The rule of the module doc over candidate rows."""
    safe = [c for c in cands if c["breaches"] == 0 and c["collisions"] == 0]
    if not safe:
        return None
    best = min(c["infeasible_total"] for c in safe)
    close = [c for c in safe if c["infeasible_total"] <= best + 1.0]
    ok = [c for c in close if c["travel_time_s_mean"] <= 1.01 * travel_ref] if travel_ref is not None else []
    if ok:
        return min(ok, key=lambda c: c["half_u2_mean"] + c["fuel_ml_mean"])
    return min(close, key=lambda c: c["travel_time_s_mean"])


def report(cands: list[dict], travel_ref: float | None) -> None:
    chosen = choose(cands, travel_ref)
    print(json.dumps({"seeds": list(SEEDS), "travel_ref": travel_ref, "candidates": cands, "chosen": chosen}))


if __name__ == "__main__":
    main()
