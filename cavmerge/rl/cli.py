"""The ``train`` subcommand: parses its arguments and calls `cavmerge.rl.train.train`.

`add_train_parser` adds it to cavmerge's subcommands (``cavmerge train CONFIG ...``;
`cavmerge.cli` owns the exit codes: 0 done, 2 bad input (one line on stderr), 130
interrupted by Ctrl-C, 143 by SIGTERM (either way a checkpoint of the step reached is
saved, its path printed, the envs' temporary folders removed; ``--resume`` continues)).
This module imports nothing of `cavmerge.cli`, so the two do not import each other.
"""

from __future__ import annotations

import argparse
import signal
import sys
from typing import Any


def _train(args: argparse.Namespace) -> int:
    from cavmerge.rl.train import TrainingInterrupted, one_line, train

    try:
        res = train(
            args.config,
            args.out,
            steps=args.steps,
            seed=args.seed,
            resume=args.resume,
            device=args.device,
            quiet=args.quiet,
            command=sys.argv,
        )
    except TrainingInterrupted as exc:
        r = exc.result
        by = "" if exc.signum == signal.SIGINT else f" by {signal.Signals(exc.signum).name}"
        print(
            f"cavmerge: interrupted{by} at step {r.steps_end}; checkpoint {r.checkpoint} saved, continue "
            f"with --resume {r.out_dir}",
            file=sys.stderr,
        )
        return 128 + exc.signum
    print(one_line(res))
    return 0


def add_train_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``train`` to an ``add_subparsers()`` object; returns its parser."""
    p = subparsers.add_parser(
        "train",
        help="train a SAC policy that tunes θ (three-vehicle or study episodes) and write its folder",
    )
    p.add_argument("config", help="training config (TOML), e.g. configs/train_sac.toml")
    p.add_argument(
        "--out",
        metavar="DIR",
        help="training folder (default: results/train-<name>-seed<S>; with --resume: the resumed folder)",
    )
    p.add_argument(
        "--steps", type=int, metavar="N", help="total env steps to reach (default: train.total_steps)"
    )
    p.add_argument("--seed", type=int, metavar="S", help="seed (default: the config's)")
    p.add_argument(
        "--resume",
        metavar="DIR",
        help="continue the training folder DIR from its latest checkpoint (model, replay buffer, step count)",
    )
    p.add_argument("--device", help="torch device: cpu, cuda, cuda:N or auto (default: the config's, cpu)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_train)
    return p
