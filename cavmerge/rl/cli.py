"""The ``train`` subcommand: parses its arguments and calls `cavmerge.rl.train.train`.

`add_train_parser` adds it to cavmerge's subcommands (``cavmerge train CONFIG ...``).
``python -m cavmerge.rl.cli train CONFIG ...`` runs it alone, with the same exit codes
as ``cavmerge``: 0 done, 2 bad input (one line on stderr), 130 interrupted (a
checkpoint of the step reached is saved; ``--resume`` continues from it).
"""

from __future__ import annotations

import argparse
import logging
import sys
from typing import Any, NoReturn

from cavmerge.errors import CavmergeError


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
        print(
            f"cavmerge: interrupted at step {r.steps_end}; checkpoint {r.checkpoint} saved, continue "
            f"with --resume {r.out_dir}",
            file=sys.stderr,
        )
        return 130
    print(one_line(res))
    return 0


def add_train_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``train`` to an ``add_subparsers()`` object; returns its parser."""
    p = subparsers.add_parser(
        "train", help="train the SAC policy that tunes θ (three-vehicle env) and write its training folder"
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


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:  # one line, exit 2
        self.exit(2, f"{self.prog}: error: {message}\n")


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``python -m cavmerge.rl.cli`` (``cavmerge train`` once wired in)."""
    p = _Parser(prog="cavmerge", description="SAC training of cavmerge's θ policy")
    p.add_argument("-v", "--verbose", action="store_true", help="log at INFO level")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    add_train_parser(sub)
    args = p.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s"
    )
    try:
        return int(args.func(args))
    except CavmergeError as exc:
        print(f"cavmerge: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
