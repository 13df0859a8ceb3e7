"""The ``train`` and ``policy`` subcommands: parse their arguments and call
`cavmerge.rl.train.train` / `cavmerge.rl.release`.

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


def _check(args: argparse.Namespace) -> int:
    """``--check``: the config validated (its scenario too) and printed resolved, as the
    training folder's config.toml would hold it; nothing is trained or written."""
    from cavmerge.io import toml_text
    from cavmerge.rl.train_config import load_train_config, with_overrides

    cfg = with_overrides(load_train_config(args.config), steps=args.steps, seed=args.seed, device=args.device)
    print(toml_text(cfg.resolved(str(cfg.scenario) if cfg.scenario is not None else "")), end="")
    return 0


def _train(args: argparse.Namespace) -> int:
    from cavmerge.rl.checkpoints import list_checkpoints
    from cavmerge.rl.train import TrainingInterrupted, one_line, train

    if args.check:
        return _check(args)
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
        exact = [c.steps for c in list_checkpoints(r.out_dir / "checkpoints") if c.exact]
        again = f" (exactly, from step {exact[-1]}: its newest exact checkpoint)" if exact else ""
        print(
            f"cavmerge: interrupted{by} at step {r.steps_end}; checkpoint {r.checkpoint} saved, continue "
            f"with --resume {r.out_dir}{again}",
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
        help="continue the training folder DIR from its latest checkpoint (model, replay buffer, step count; "
        "a fleet training: from its newest exact checkpoint, as if never stopped)",
    )
    p.add_argument("--device", help="torch device: cpu, cuda, cuda:N or auto (default: the config's, cpu)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument(
        "--check",
        action="store_true",
        help="validate CONFIG (and its scenario), print it resolved (TOML, as config.toml would hold it), "
        "train nothing",
    )
    p.set_defaults(func=_train)
    return p


def _policy_reach(args: argparse.Namespace) -> int:
    from cavmerge.rl.release import reach_copies

    for path in reach_copies(args.checkpoints, args.reach, args.fields):
        print(path)
    return 0


def _policy_average(args: argparse.Namespace) -> int:
    from cavmerge.rl.release import average_copy

    print(average_copy(args.checkpoints))
    return 0


def _policy_fallback(args: argparse.Namespace) -> int:
    from cavmerge.errors import ConfigError
    from cavmerge.rl.controller import write_fallback

    if args.out.resolve() == args.policy.resolve():
        raise ConfigError(f"--out {args.out}: the policy file itself; write the copy elsewhere")
    print(write_fallback(args.policy, args.out, on=not args.off))
    return 0


def _policy_select(args: argparse.Namespace) -> int:
    import json

    from cavmerge.errors import ConfigError
    from cavmerge.rl.release import SCHEDULE, candidates, measure, read_rows, report

    if args.combine is not None:
        print(json.dumps(report(read_rows(args.combine), args.travel_ref, args.schedule_tol)))
        return 0
    if args.every < 1:
        raise ConfigError(f"--every must be >= 1, got {args.every}")
    pols = candidates(args.folders, args.every) + list(args.extra)
    if args.schedule_tol is not None and SCHEDULE not in pols:
        pols.append(SCHEDULE)
    if not pols:
        raise ConfigError("no candidates: no checkpoints in the folders given, and no --extra")
    cands = measure(pols, args.scenario, args.seeds, args.workers)
    for c in cands:
        print(json.dumps(c), flush=True)
    print(json.dumps(report(cands, args.travel_ref, args.schedule_tol, args.seeds)))
    return 0


def _policy_ship(args: argparse.Namespace) -> int:
    import json

    from cavmerge.rl.release import SHIPPED, read_rows, ship, shipping_record

    into = args.into or SHIPPED
    cands = read_rows(args.combine)
    ckpt, run, doc = shipping_record(cands, args.travel_ref, args.schedule_tol, args.note)
    print(json.dumps({k: doc[k] for k in ("chosen", "steps", "run")}))
    print(f"{len(cands)} candidates")
    if not args.dry_run:
        ship(ckpt, run, doc, into)
        print(f"shipped {ckpt} -> {into}")
    return 0


def add_policy_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``policy reach|average|fallback|select|ship`` (`cavmerge.rl.release`) to an
    ``add_subparsers()`` object."""
    from pathlib import Path

    from cavmerge.rl.release import SEEDS  # the module imports no torch, SUMO or CasADi

    p = subparsers.add_parser(
        "policy", help="policy release: reach copies of checkpoints, the validation rule, shipping its choice"
    )
    sub = p.add_subparsers(dest="policy_command", required=True, parser_class=type(p))
    rch = sub.add_parser("reach", help="copies of checkpoints that move a share of their trained reach")
    rch.add_argument("checkpoints", type=Path, nargs="+", help="training runs' checkpoints/sac_<N>_steps.zip")
    rch.add_argument("--reach", type=float, nargs="+", required=True, metavar="KAPPA",
                     help="the shares κ of the reach, in (0, 1]")  # fmt: skip
    rch.add_argument("--fields", nargs="+", metavar="FIELD",
                     help="move only these of the policy's fields (default: all)")  # fmt: skip
    rch.set_defaults(func=_policy_reach)
    avg = sub.add_parser("average", help="the weight average of consecutive checkpoints of one training run")
    avg.add_argument("checkpoints", type=Path, nargs="+",
                     help="two or more equally spaced checkpoints/sac_<N>_steps.zip of one run")  # fmt: skip
    avg.set_defaults(func=_policy_average)
    fb = sub.add_parser(
        "fallback", help="a copy of a policy run with the θ fallback on infeasible solves (or without it)"
    )
    fb.add_argument("policy", type=Path, help="a policy file (policy.zip, a checkpoint or a copy)")
    fb.add_argument("--out", type=Path, required=True, help="the copy to write")
    fb.add_argument("--off", action="store_true", help="the copy without the fallback")
    fb.set_defaults(func=_policy_fallback)

    sel = sub.add_parser("select", help="run candidates on the validation seeds; the rule's choice (JSON)")
    sel.add_argument("folders", type=Path, nargs="*", help="training folders (checkpoints/sac_*_steps.zip)")
    sel.add_argument("--extra", nargs="*", default=[], metavar="POLICY",
                     help="more candidate policy files (or 'scheduled')")  # fmt: skip
    sel.add_argument("--every", type=int, default=1, metavar="K",
                     help="every k-th checkpoint, counted from the last")  # fmt: skip
    sel.add_argument("--seeds", type=int, nargs="+", default=list(SEEDS), metavar="S",
                     help="validation seeds (default 100-109; 0-9 refused)")  # fmt: skip
    sel.add_argument("--scenario", default="paper", help="scenario file or packaged name (default: paper)")
    sel.add_argument("--workers", type=int, default=2, metavar="N", help="runs at once (0: in this process)")
    sel.add_argument("--combine", nargs="*", type=Path, metavar="ROWS",
                     help="apply the rule to the candidate rows of earlier runs' output (JSON lines), "
                     "running nothing")  # fmt: skip

    ship = sub.add_parser("ship", help="copy the rule's choice and its training record into the package")
    ship.add_argument("--combine", nargs="+", type=Path, required=True, metavar="ROWS",
                      help="select's output (JSON lines)")  # fmt: skip
    ship.add_argument("--note", default="", help="a note for chosen.json")
    ship.add_argument("--dry-run", action="store_true", help="print the choice, write nothing")
    ship.add_argument("--into", type=Path, metavar="DIR",
                      help="the folder to ship into (default: cavmerge/policies/sac)")  # fmt: skip
    for q in (sel, ship):
        q.add_argument("--travel-ref", type=float, required=q is ship, metavar="S",
                       help="travel time reference [s]: the best safe preset's on these seeds")  # fmt: skip
        q.add_argument("--schedule-tol", type=float, metavar="TOL",
                       help="rule 2: the travel time allowed above the schedule's, a share")  # fmt: skip
    sel.set_defaults(func=_policy_select)
    ship.set_defaults(func=_policy_ship)
    return p
