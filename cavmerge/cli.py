"""Command line: parses arguments and calls one function; no logic lives here.

Exit codes: 0 success, 2 bad input (one line on stderr naming the problem, no
traceback, nothing written).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from typing import NoReturn

from cavmerge.errors import CavmergeError


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:  # one line, exit 2 (argparse prints usage too)
        self.exit(2, f"{self.prog}: error: {message}\n")


def _controllers(_: argparse.Namespace) -> int:
    from cavmerge.control.theta import PRESETS

    for name, theta in PRESETS.items():
        print(f"{name:26s} baseline: fixed linear class-K, rear-end/merge alpha = {theta.alpha_rear:g}")
    return 0


def _check(args: argparse.Namespace) -> int:
    from cavmerge.config import load_scenario

    sc = load_scenario(args.scenario)
    print(json.dumps(sc.resolved(), indent=2))
    return 0


def _run(args: argparse.Namespace) -> int:
    from cavmerge.experiment import one_line, run_scenario

    res = run_scenario(
        args.scenario,
        controller=args.controller,
        seed=args.seed,
        out_dir=args.out,
        steps=args.steps,
        quiet=args.quiet,
        command=sys.argv,
    )
    print(one_line(res))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="cavmerge", description="RL-tuned MPC-CBF for CAVs at a merge, co-simulated in SUMO")
    p.add_argument("-v", "--verbose", action="store_true", help="log at INFO level")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    sub.add_parser("controllers", help="list the controller names").set_defaults(func=_controllers)
    chk = sub.add_parser("check", help="validate a scenario and print the resolved config")
    chk.add_argument("scenario")
    chk.set_defaults(func=_check)
    run = sub.add_parser("run", help="run one merge scenario in SUMO and write its run folder")
    run.add_argument("scenario", help="scenario file (TOML)")
    run.add_argument("--controller", help="controller name (default: the scenario's)")
    run.add_argument("--seed", type=int, help="seed of SUMO and of the run's RNG (default: the scenario's)")
    run.add_argument("--out", help="run folder (default: results/<scenario>-<controller>-seed<N>)")
    run.add_argument("--steps", action="store_true", help="also write steps.csv (one row per vehicle-step)")
    run.add_argument("--quiet", action="store_true", help="no progress bar")
    run.set_defaults(func=_run)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s"
    )
    try:
        return int(args.func(args))
    except CavmergeError as exc:
        print(f"cavmerge: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("cavmerge: interrupted; nothing of this run was written", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
