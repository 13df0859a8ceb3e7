"""Ship the checkpoint that the validation rule chooses: copy it and its training run's
record into ``cavmerge/policies/sac/`` and write ``chosen.json`` (every candidate, the rule,
the choice).

    .venv/bin/python benchmarks/ship_policy.py --combine results/select/*.jsonl --travel-ref 12.28 \\
        [--note "..."] [--dry-run]

The choice is `select_policy.choose` over the candidate rows of the given JSON lines
(`select_policy.py`'s output): nothing here picks by hand, and nothing runs the test seeds.
The chosen checkpoint must be ``<run>/checkpoints/sac_<N>_steps.zip`` (or a copy of one
with a reach κ or fewer fields, ``<run>/reach/sac_<N>_steps_reach<κ>[_<fields>].zip``,
`reach_policy.py`) of a
training folder that still holds its ``config.toml``, ``scenario.toml``, ``progress.csv``, ``train.json``
and ``command.txt``; ``training.png`` is drawn from that folder (`cavmerge.plot`). Files
are written atomically; ``--dry-run`` prints the choice and writes nothing.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(Path(__file__).resolve().parent))

from select_policy import SEEDS, choose  # noqa: E402

SHIPPED = ROOT / "cavmerge" / "policies" / "sac"
RUN_FILES = ("config.toml", "scenario.toml", "progress.csv", "train.json", "command.txt")
RULE = (
    "validation seeds 100-109 only; among candidates with 0 breaches and 0 collisions, those within 1 "
    "infeasible step per run of the fewest; among them the lowest half_u2 + fuel with a travel time within "
    "1 % of the travel reference (the fastest safe preset's {ref} s); fixed before the runs"
)
RULE_2 = (
    "validation seeds 100-109 only (rule 2, fixed 2026-12-17 before its candidates ran): the gain schedule's "
    "row is the reference; among candidates with 0 breaches, 0 collisions, no more infeasible steps per run "
    "than the schedule, a travel time at most {tol} (a share) above the schedule's and within 1 % of the "
    "travel reference ({ref} s), and half_u2 and fuel each below the schedule's, the lowest half_u2 + fuel"
)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--combine", nargs="+", type=Path, required=True)
    ap.add_argument("--travel-ref", type=float, required=True)
    ap.add_argument("--schedule-tol", type=float, default=None, help="rule 2 (select_policy.py)")
    ap.add_argument("--note", default="")
    ap.add_argument("--dry-run", action="store_true")
    args = ap.parse_args()
    rows = [json.loads(line) for f in args.combine for line in f.read_text().splitlines() if line.strip()]
    cands = list({r["policy"]: r for r in rows if "policy" in r}.values())
    chosen = choose(cands, args.travel_ref, args.schedule_tol)
    if chosen is None:
        sys.exit("ship_policy: no candidate meets the rule")
    ckpt = Path(chosen["policy"])
    m = re.fullmatch(r"sac_(\d+)_steps(?:_reach([0-9.]+)(?:_([a-z_+]+))?)?\.zip", ckpt.name)
    if m is None or ckpt.parent.name != ("reach" if m.group(2) else "checkpoints"):
        sys.exit(f"ship_policy: the chosen {ckpt} is not a training run's checkpoint (or its reach copy)")
    run = ckpt.parent.parent
    missing = [n for n in RUN_FILES if not (run / n).is_file()] + ([] if ckpt.is_file() else [ckpt.name])
    if missing:
        sys.exit(f"ship_policy: {run}: missing {', '.join(missing)}")
    command = (run / "command.txt").read_text().splitlines()[0]
    config = re.search(r"train (\S+\.toml)", command)
    seed = re.search(r"--seed (\d+)", command)
    doc = {
        "seeds": list(SEEDS),
        "travel_ref": args.travel_ref,
        "candidates": cands,
        "chosen": chosen,
        "rule": (
            RULE.format(ref=args.travel_ref)
            if args.schedule_tol is None
            else RULE_2.format(ref=args.travel_ref, tol=args.schedule_tol)
        ),
        "steps": int(m.group(1)),
        "reach": float(m.group(2)) if m.group(2) else 1.0,
        "fields": m.group(3).split("+") if m.group(3) else None,  # None: every field it was trained on
        "run": f"{run} ({config.group(1) if config else '?'}{f', --seed {seed.group(1)}' if seed else ''})",
        "config": config.group(1) if config else None,
        "seed": int(seed.group(1)) if seed else None,
        "note": args.note,
        # the MPC solver the rows were measured with (rows of before 2026-12-18 do not say)
        "mpc_solver": next((c["mpc_solver"] for c in cands if c.get("mpc_solver")), None),
    }
    print(json.dumps({k: doc[k] for k in ("chosen", "steps", "run")}))
    print(f"{len(cands)} candidates")
    if args.dry_run:
        return
    from cavmerge.io import atomic_write
    from cavmerge.plot import plot_training

    for name in RUN_FILES:
        atomic_write(SHIPPED / name, (run / name).read_text())
    with tempfile.TemporaryDirectory() as tmp:
        shutil.copyfile(ckpt, Path(tmp) / "policy.zip")
        Path(tmp, "policy.zip").replace(SHIPPED / "policy.zip.new")
    (SHIPPED / "policy.zip.new").replace(SHIPPED / "policy.zip")
    with tempfile.TemporaryDirectory() as tmp:
        png = plot_training(run, Path(tmp))
        shutil.copyfile(png, SHIPPED / "training.png.new")
    (SHIPPED / "training.png.new").replace(SHIPPED / "training.png")
    atomic_write(SHIPPED / "chosen.json", json.dumps(doc, indent=1) + "\n")
    print(f"shipped {ckpt} -> {SHIPPED}")


if __name__ == "__main__":
    main()
