"""Command line: parses arguments and calls one function; no logic lives here.

Exit codes: 0 success, 2 bad input (one line on stderr naming the problem, no
traceback, nothing written), 130 stopped by Ctrl-C (SIGINT), 143 stopped by SIGTERM
(the same clean stop as Ctrl-C, `cavmerge.interrupts`).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
from pathlib import Path
from typing import Any, NoReturn

from cavmerge.errors import CavmergeError, ConfigError
from cavmerge.interrupts import by_signal, exit_code, sigterm_raises
from cavmerge.rl.cli import add_policy_parser, add_train_parser  # imports no torch

EXIT_BROKEN_PIPE = 141  # 128 + SIGPIPE: the reader of stdout went away (`_reader_gone`)


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:  # one line, exit 2 (argparse prints usage too)
        self.exit(2, f"{self.prog}: error: {message}\n")


def _controllers(_: argparse.Namespace) -> int:
    from cavmerge import controllers

    for name in controllers.names():
        print(f"{name:26s} {controllers.describe(name)}")
    return 0


def _check(args: argparse.Namespace) -> int:
    from cavmerge import controllers
    from cavmerge import scenarios as packaged
    from cavmerge.config import load_scenario

    sc = load_scenario(packaged.resolve(args.scenario))
    controllers.check_name(sc.controller, f"{args.scenario}: controller")
    print(json.dumps(sc.resolved(), indent=2))
    return 0


def _scenarios(_: argparse.Namespace) -> int:
    from cavmerge import scenarios as packaged

    for e in packaged.catalog():
        print(f"{e.name:34s} {e.kind:8s} {e.about}")
    return 0


def _run(args: argparse.Namespace) -> int:
    from cavmerge.api import summary_line
    from cavmerge.run.experiment import run_scenario  # not the API's: no tables read back into memory

    res = run_scenario(
        args.scenario,
        controller=args.controller,
        seed=args.seed,
        out_dir=args.out,
        steps=args.steps,
        quiet=args.quiet,
        command=sys.argv,
        policy=args.policy,
        gui=args.gui,
        sumo_backend=args.sumo_backend,
        sumo_outputs=args.sumo_output,
    )
    print(summary_line(res.summary, res.out_dir))
    return 0


def _sweep(args: argparse.Namespace) -> int:
    from cavmerge import scenarios as packaged
    from cavmerge.study.sweep import one_line, run_sweep

    try:
        res = run_sweep(
            packaged.resolve(args.sweep, "sweep file"),
            args.out,
            workers=args.workers,
            backend=args.backend,
            ray_address=args.ray_address,
            resume=args.resume,
            steps=args.steps,
            quiet=args.quiet,
            command=sys.argv,
        )
    except KeyboardInterrupt as exc:
        print(
            f"cavmerge: interrupted{by_signal(exc)}; finished cells are kept, run the same command to resume",
            file=sys.stderr,
        )
        return exit_code(exc)
    print(one_line(res))
    return 1 if res.n_failed else 0


def _table(args: argparse.Namespace) -> int:
    from cavmerge.study.table import write_table

    for path in write_table(args.dir, by=args.by):
        print(path)
    return 0


def _plot(args: argparse.Namespace) -> int:
    from cavmerge.study.plot import plot_folder

    for path in plot_folder(
        args.dir, x=args.x, time_s=args.time, vehicles=args.vehicles, out_dir=args.out,
        animate=args.animate, stride=args.stride, y=args.y,
    ):  # fmt: skip
        print(path)
    return 0


def _version() -> str:
    """``cavmerge 0.1.0`` and, where the package runs from a git checkout, `` (commit SHA[+dirty])``."""
    from cavmerge.io import git_commit
    from cavmerge.version import __version__

    commit = git_commit()
    return f"cavmerge {__version__}" + (f" (commit {commit})" if commit else "")


class _Version(argparse.Action):
    """``--version``: the version line, made only when asked (it runs git)."""

    def __init__(self, option_strings: list[str], dest: str, help: str | None = None) -> None:
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, help=help)

    def __call__(self, parser: argparse.ArgumentParser, *_: object) -> None:
        print(_version())
        parser.exit(0)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="cavmerge", description="RL-tuned MPC-CBF for CAVs at a merge, co-simulated in SUMO")
    p.add_argument("-v", "--verbose", action="store_true", help="log at INFO level")
    p.add_argument("--version", action=_Version, help="print the version (and git commit) and exit")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    sub.add_parser("controllers", help="list the controller names").set_defaults(func=_controllers)
    sub.add_parser(
        "scenarios", help="list the packaged scenario and sweep files (their names work as SCENARIO)"
    ).set_defaults(func=_scenarios)
    chk = sub.add_parser("check", help="validate a scenario and print the resolved config")
    chk.add_argument("scenario", help="scenario file (TOML) or packaged name (cavmerge scenarios)")
    chk.set_defaults(func=_check)
    _add_run_parser(sub)
    _add_study_parsers(sub)
    add_train_parser(sub)
    add_policy_parser(sub)
    return p


def _add_run_parser(sub: Any) -> None:
    """``run``."""
    run = sub.add_parser("run", help="run one merge scenario in SUMO and write its run folder")
    run.add_argument("scenario", help="scenario file (TOML) or packaged name, e.g. paper, tiny")
    run.add_argument("--controller", help="controller name (default: the scenario's)")
    run.add_argument("--seed", type=int, help="seed of SUMO and of the run's RNG (default: the scenario's)")
    run.add_argument("--out", help="run folder (default: results/<scenario>-<controller>-seed<N>)")
    run.add_argument("--steps", action="store_true", help="also write steps.csv (one row per vehicle-step)")
    run.add_argument("--quiet", action="store_true", help="no progress bar")
    run.add_argument("--policy", help="policy file for --controller rl (default: the shipped policy)")
    run.add_argument(
        "--gui", action="store_true", help="watch the run in sumo-gui (TraCI; CAVs coloured by MPC state)"
    )
    run.add_argument(
        "--sumo-backend",
        choices=("libsumo", "traci"),
        help="how SUMO runs (default libsumo; --gui: traci)",
    )
    run.add_argument(
        "--sumo-output",
        type=lambda text: [k.strip() for k in text.split(",") if k.strip()],
        metavar="KINDS",
        help="SUMO's own XML into the run folder, comma separated: fcd, tripinfo, emission "
        "(default: the scenario's [sumo] outputs; '' for none)",
    )
    run.set_defaults(func=_run)


def _add_study_parsers(sub: Any) -> None:
    """``sweep``, ``table`` and ``plot``."""
    swp = sub.add_parser("sweep", help="run a grid of scenarios (a sweep file) in parallel into one folder")
    swp.add_argument(
        "sweep", help="sweep file (TOML: base scenario, [overrides], [grid], [zip]) or packaged name"
    )
    swp.add_argument("--out", required=True, help="sweep folder (cells/, cells.csv, sweep.json)")
    swp.add_argument(
        "--workers", type=int, help="cells run at once (default: the CPUs; Ray cluster: its CPUs)"
    )
    swp.add_argument("--backend", choices=("local", "ray"), default="local", help="process pool or Ray tasks")
    swp.add_argument("--ray-address", help="address of a running Ray cluster (with --backend ray)")
    swp.add_argument("--resume", action="store_true", help="continue the sweep in --out (must exist)")
    swp.add_argument("--steps", action="store_true", help="also write steps.csv in every cell")
    swp.add_argument("--quiet", action="store_true", help="no progress bar")
    swp.set_defaults(func=_sweep)
    tab = sub.add_parser("table", help="the paper's Table I from a sweep folder: table.csv and table.md")
    tab.add_argument("dir", help="sweep folder (with cells.csv)")
    tab.add_argument(
        "--by",
        help="one table per value of this cells.csv column (e.g. demand.rate_main_vps), or per "
        "combination of several (comma separated), written to table_by_COLUMN.md and .csv (table.md "
        "stays as it is)",
    )
    tab.set_defaults(func=_table)
    plt = sub.add_parser("plot", help="PNG figures of a sweep folder or of a run folder with steps.csv")
    plt.add_argument(
        "dir", help="sweep folder (cells.csv), run folder (steps.csv) or training folder (progress.csv)"
    )
    plt.add_argument("--x", help="sweep: x axis, a cells.csv column (default: total arrival rate [veh/s])")
    plt.add_argument(
        "--y",
        help="sweep: heat maps over --x (default demand.rate_main_vps) x this cells.csv column "
        "(e.g. demand.cav_share), one PNG per metric, a panel per controller",
    )
    plt.add_argument(
        "--time",
        type=float,
        help="run: time of the snapshot [s] (default: the first infeasible step, else the time with the "
        "most vehicles)",
    )
    plt.add_argument(
        "--vehicles",
        help="run: vehicle ids for the CBF and theta panels, comma separated (default: the two CAVs with the "
        "most infeasible steps)",
    )
    plt.add_argument("--out", help="folder for the PNGs (default: DIR)")
    plt.add_argument(
        "--animate", action="store_true", help="run: an animated GIF of the run (and MP4 where ffmpeg is)"
    )
    plt.add_argument("--stride", type=int, default=1, help="--animate: one frame every N steps (default 1)")
    plt.set_defaults(func=_plot)


_SWEEP_KEYS = ("base", "overrides", "grid", "zip")  # a sweep file's keys; no scenario has them


def _refuse_a_sweep_file(scenario: str) -> None:
    """`run` and `check` take a scenario: given a sweep file, say so (one line) instead of
    listing its keys as unknown scenario keys. A file that cannot be read or parsed is
    left to the scenario loader's own message."""
    from cavmerge.io import read_toml

    path = Path(scenario)
    try:
        from cavmerge import scenarios as packaged  # a packaged name ("rate_sweep") too

        path = packaged.resolve(scenario)
    except (ImportError, CavmergeError):
        pass
    try:
        data = read_toml(path, "scenario file")
    except CavmergeError:
        return
    if any(key in data for key in _SWEEP_KEYS):
        raise ConfigError(
            f"{scenario}: this is a sweep file (keys base, [overrides], [grid], [zip]), not a scenario: "
            f"use cavmerge sweep {scenario} --out DIR"
        )


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s"
    )
    try:
        if getattr(args, "out", None) == "":  # Path("") is the working directory: never meant
            raise ConfigError("--out '': an empty path; give a folder")
        if args.command in ("run", "check"):
            _refuse_a_sweep_file(args.scenario)
        with sigterm_raises():  # SIGTERM stops as Ctrl-C does (exit 143), with the same clean-up
            return int(args.func(args))
    except CavmergeError as exc:
        print(f"cavmerge: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:
        print(f"cavmerge: interrupted{by_signal(exc)}; nothing of this run was written", file=sys.stderr)
        return exit_code(exc)


def _reader_gone() -> NoReturn:
    """The reader of stdout went away (``cavmerge check X | head -n 1``): end quietly, as a
    command killed by SIGPIPE does, with exit code 141 (128 + SIGPIPE) and no traceback;
    what is still buffered for stdout goes to /dev/null (else the shutdown's flush fails
    again and Python prints "Exception ignored ... BrokenPipeError")."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())
    os.close(devnull)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)
    sys.exit(EXIT_BROKEN_PIPE)


def entry() -> None:
    """The ``cavmerge`` command: `main`, then exit with its code. After a Ctrl-C (130) or a
    SIGTERM (143) the process ends at once (``os._exit``, the output flushed, everything
    already unwound): a C extension interrupted in its import (CasADi) can otherwise make
    the interpreter die by SIGINT during its shutdown, whatever code main returned. After
    any other code, a signal during the shutdown is ignored (the command has finished)."""
    try:
        try:
            rc = main()
        finally:  # (also after --help) here, not in the interpreter's shutdown: a closed pipe is seen now
            sys.stdout.flush()
    except BrokenPipeError:
        _reader_gone()
    if rc in (130, 143):
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(rc)
    # the work is done and its result printed: a Ctrl-C or SIGTERM now is too late to stop
    # anything, and must not turn the interpreter's shutdown (CasADi, SUMO, torch: a second
    # or so) into a death by that signal with the output complete; the exit code stands
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)
    sys.exit(rc)


if __name__ == "__main__":
    entry()
