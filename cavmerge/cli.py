"""Command line: parses arguments and calls one function; no logic lives here.

Exit codes: 0 success, 2 bad input (one line on stderr naming the problem, no traceback).
"""

from __future__ import annotations

import argparse
import sys

from cavmerge.errors import CavmergeError


def _controllers(_: argparse.Namespace) -> int:
    from cavmerge.control.theta import PRESETS

    for name, theta in PRESETS.items():
        print(f"{name:26s} baseline, fixed linear class-K; rear/merge alpha = {theta.alpha_rear:g}")
    return 0


def _run(args: argparse.Namespace) -> int:
    raise CavmergeError(
        "the SUMO co-simulation is not implemented yet (issue: 'The SUMO co-simulation and "
        "`cavmerge run`'); only the control core is available"
    )


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="cavmerge", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)
    sub.add_parser("controllers", help="list the controller names").set_defaults(func=_controllers)
    run = sub.add_parser("run", help="run one merge scenario in SUMO")
    run.add_argument("scenario")
    run.set_defaults(func=_run)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except CavmergeError as exc:
        print(f"cavmerge: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
