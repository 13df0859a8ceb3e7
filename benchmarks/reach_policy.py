"""Write copies of a residual policy run with a share κ of its trained reach (its actions a
become κ·a) and, with ``--fields``, moving only some of its fields
(`cavmerge.rl.controller.write_reach`), as candidates for `select_policy.py`.

    .venv/bin/python benchmarks/reach_policy.py results/train-residual-s/checkpoints/sac_15000_steps.zip \\
        --reach 0.2 0.35 0.5 [--fields alpha_rear alpha_merge]

Each copy is ``<run>/reach/sac_<N>_steps_reach<κ>[_<field>+<field>].zip`` beside the run's
checkpoints (so that `ship_policy.py` finds the training run it came from); prints the paths.
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

from cavmerge.rl.controller import write_reach


def reach_path(ckpt: Path, reach: float, fields: list[str] | None = None) -> Path:
    m = re.fullmatch(r"sac_(\d+)_steps\.zip", ckpt.name)
    if m is None or ckpt.parent.name != "checkpoints":
        raise SystemExit(f"reach_policy: {ckpt} is not a training run's checkpoints/sac_<N>_steps.zip")
    tail = "_" + "+".join(fields) if fields else ""
    return ckpt.parent.parent / "reach" / f"sac_{m.group(1)}_steps_reach{reach:.2f}{tail}.zip"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoints", type=Path, nargs="+")
    ap.add_argument("--reach", type=float, nargs="+", required=True)
    ap.add_argument("--fields", nargs="+", default=None, help="move only these of the policy's fields")
    args = ap.parse_args()
    for ckpt in args.checkpoints:
        for k in args.reach:
            out = reach_path(ckpt, k, args.fields)
            out.parent.mkdir(exist_ok=True)
            print(write_reach(ckpt, out, k, args.fields))


if __name__ == "__main__":
    main()
