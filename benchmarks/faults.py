"""Reliability battery: generated bad inputs for every command, and kills at random moments.

Bad inputs (`bad_inputs`): every scenario key mutated by type and by range (plus an
unknown key per table), each through ``cavmerge check`` and every third also through
``cavmerge run``; broken
arrival-table rows (``check`` and ``run``); broken sweep files and sweep flags; broken
training configs and ``train`` flags; bad ``table`` and ``plot`` folders and flags; bad
paths on both sides (missing, a folder as a file, a path under a file, read-only
output folders: a read-only bind mount in a private mount namespace when run as root);
unknown and malformed flags of every command. Each case runs in a fresh folder and
counts as a clean error (`clean_errors`) when it exits 2 with exactly one line on
stderr (``...: error: ...``), no traceback, and nothing in the folder written or
changed. Most cases call `cavmerge.cli.main` in this process (it returns the exit code
the command line gets; argparse's exits are caught); the read-only cases and a sample of
the others run as real ``python -m cavmerge.cli`` subprocesses.

Output folders (issue 31): ``--out ""``, ``.``, ``..``, a folder beside a README, a
foreign folder, /proc and /sys, a sweep file given to ``run`` and ``check``; a clean error
is also in the project's words (not pydantic's "Input should be ...") and, for /proc,
names the right reason (not "No such file or directory").

Broken pipes (`broken_pipes`): every command that prints (each subcommand, ``--help``,
``--version``; ``run --controller rl`` among them, so torch is loaded) runs with stdout a
pipe whose reader is gone; it must exit 141 (argparse's help and version: 0) with nothing
on stderr, its work done, and nothing left in its temp dir (`quiet_broken_pipes`).

Kills (`kills`): ``run`` (tiny.toml, 12 vehicles, ``--steps``: steps.csv streams as it
runs), ``rerun`` (the same run over the reference's finished run in its ``--out``: every
second kill is sent in the write phase, held open by `SLOW_WRITE`; afterwards ``--out``
must hold the earlier run byte for byte or the complete new one, else it counts in
``lost_or_changed_results``), ``sweep`` (6 cells of 3 vehicles, 2
workers) and ``train`` (a 300-step SAC run, 120 with a budget, with a checkpoint every
sixth of it) get SIGINT,
SIGKILL or SIGTERM (in turn) at a uniformly random moment of an uninterrupted run's wall
time (seeded: ``--seed``; SIGINT and SIGTERM from `SIGNAL_FROM_S` on: before that the
interpreter itself is still starting, and a signal then is Python's, not cavmerge's).
SIGKILL goes to the process group (a sweep's workers too), SIGINT and SIGTERM to the
command. SIGINT must exit 130, SIGTERM 143, and a run must then have written nothing; a signal
that comes after the command printed its result line (its work done, the interpreter
shutting down) is too late to stop anything: exit 0 with the complete output is right
then (counted as ``signals_after_the_result``; a signal before that line that still ends
in exit 0 is a wrong exit code).
After every kill the same command is run again (``--resume`` for a sweep or training
that has something to resume; not at all where the output already ends as the
uninterrupted run's) and must end as an uninterrupted run does:
``lost_or_changed_results`` counts the ones that did not (a run's vehicles.csv,
summary.csv and steps.csv, a sweep's cells.csv, timing columns aside, must equal the reference; a
training must reach its 300 steps with ``policy.zip``: SAC training is not
bit-identical across a resume, see `cavmerge.rl.train`). ``leftover_files`` counts the
files that are there after the rerun and not in the reference run's folder (temporary
files, half files; TensorBoard's one event file per invocation excepted), in the working
directory, and in the private temp dir of the commands (a killed process's scratch
folder must be gone once the next one has started). ``wrong_exit_codes`` counts
interrupted commands that did not exit 130 (SIGINT) or 143 (SIGTERM).

Budget (``--budget-s``, default 900 s): the bad inputs are taken round-robin over their
families (each family's cases shuffled by ``--seed``) until 35 % of the budget is spent and
at least `MIN_BAD_INPUTS` ran; then the broken pipes; then the kills round-robin over the
targets, the ``--kills`` quotas first and then more of each while one more fits (2.5 times
the target's reference wall time). The JSON line records what was covered (cases of how
many generated, families, kills per target and per signal). ``--full``: every case and
``--kills`` (default 10 6 5 5) with no budget, as before. The battery runs in a working
directory and a temp dir of its own (every command's temp dir is its own too) and counts
whatever is left in either at the end as ``leftover_files``, torch's caches included.

    .venv/bin/python benchmarks/faults.py [--seed 0] [--budget-s 900 | --full] [--kills 5 6 4 5]
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import io
import json
import logging
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import tomllib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cavmerge import cli
from cavmerge.config import Scenario, set_dotted
from cavmerge.io import toml_text
from cavmerge.study.sweep import TIMING_COLUMNS

ROOT = Path(__file__).resolve().parent.parent
TINY = ROOT / "scenarios" / "tiny.toml"
RUN_TIMING = {"solve_ms_median", "solve_ms_p95", "wall_s", "solve_ms"}
SIGNALS = (signal.SIGINT, signal.SIGKILL, signal.SIGTERM)  # in turn, per target
PYDANTIC_WORDS = ("Input should be", "validation error", "For further information visit")
MIN_BAD_INPUTS = 150  # with a budget: at least this many, whatever the time
SIGNAL_FROM_S = 3.0  # SIGINT / SIGTERM no earlier: the interpreter's start is not cavmerge's
TRAIN_STEPS = 300

TRAIN_CONFIG = """\
name = "faults"
scenario = "{scenario}"
seed = 5
[train]
total_steps = {steps}
eval_freq_steps = 0
checkpoint_freq_steps = 50
keep_checkpoints = 3
log_interval_episodes = 1
progress_bar = false
[sac]
net_arch = [16, 16]
batch_size = 16
buffer_size = 1000
learning_starts = 100
[env]
episodes = "hand"
max_episode_steps = 40
"""

SWEEP = """\
base = "{base}"
[overrides]
demand.n_vehicles = 3
[grid]
controller = ["aggressive", "conservative"]
seed = [0, 1, 2]
"""


# ----------------------------------------------------------------- bad inputs
@dataclass
class Case:
    """One bad input: files to create in a fresh folder, then a command line there."""

    command: str
    argv: list[str]  # relative paths resolve in the case folder ({dir} is replaced by it)
    files: dict[str, str | bytes] = field(default_factory=dict)
    folders: tuple[str, ...] = ()
    read_only: str | None = None  # a folder (relative) made read-only for the command
    subprocess: bool = False
    family: str = ""  # the kind of bad input (`--budget-s` samples every family)


def _tiny() -> dict[str, Any]:
    return tomllib.loads(TINY.read_text())


def _bad_values(key: str, default: Any, meta: list[Any]) -> list[Any]:
    """Values of the wrong type, and values just outside the key's range."""
    out: list[Any] = []
    if isinstance(default, bool):
        out += ["yes", 1]
    elif isinstance(default, int):
        out += [1.5, "3", True]
    elif isinstance(default, float):
        out += ["0.3", True]
    elif isinstance(default, str):
        out += [5, "no-such-value" if key not in ("name",) else "../escaped"]
    elif isinstance(default, list):
        out += ["x", [1.0]]
    elif default is None:
        out += [5, "missing.csv"]
    for m in meta:  # annotated_types bounds of the field
        for attr, step in (("ge", -1), ("gt", 0), ("le", 1), ("lt", 0)):
            bound = getattr(m, attr, None)
            if isinstance(bound, int | float) and not isinstance(bound, bool):
                if isinstance(default, int) and not isinstance(default, bool):
                    out.append(int(bound) + step if attr in ("ge", "le") else int(bound))
                else:
                    out.append(float(bound) + step if attr in ("ge", "le") else float(bound))
    return out


def _scenario_keys(default: Any, prefix: str = "") -> Iterator[tuple[str, Any, list[Any]]]:
    for name, f in type(default).model_fields.items():
        value = getattr(default, name)
        if hasattr(type(value), "model_fields"):
            yield from _scenario_keys(value, f"{prefix}{name}.")
        else:
            if isinstance(value, tuple):
                value = list(value)
            if isinstance(value, Path):
                value = str(value)
            yield f"{prefix}{name}", value, list(f.metadata)


def scenario_mutations() -> list[tuple[str, dict[str, Any]]]:
    out = []
    tables: set[str] = set()
    for key, default, meta in _scenario_keys(Scenario()):
        if key == "controller":
            bad = [5, "no-such-controller"]
        else:
            bad = _bad_values(key, default, meta)
        for v in bad:
            data = _tiny()
            set_dotted(data, key, v)
            out.append((f"{key} = {v!r}", data))
        tables.add(key.rsplit(".", 1)[0] if "." in key else "")
    for t in sorted(tables):
        data = _tiny()
        set_dotted(data, f"{t}.no_such_key" if t else "no_such_key", 1)
        out.append((f"unknown key in [{t or 'top'}]", data))
    return out


ARRIVALS_BAD = {
    "bad road": "time_s,road,v0_mps\n0.0,main,10\n1.0,sideways,10\n",
    "negative time": "time_s,road,v0_mps\n-1.0,main,10\n",
    "text speed": "time_s,road,v0_mps\n0.0,main,fast\n",
    "negative speed": "time_s,road,v0_mps\n0.0,merge,-3\n",
    "nan time": "time_s,road,v0_mps\nnan,main,10\n",
    "too many fields": "time_s,road,v0_mps\n0.0,main,10,4,5,6,7\n",
    "missing column": "time_s,road\n0.0,main\n",
    "unknown column": "time_s,road,v0_mps,colour\n0.0,main,10,red\n",
    "empty file": "",
    "header only": "time_s,road,v0_mps\n",
    "bad cav flag": "time_s,road,v0_mps,cav\n0.0,main,10,maybe\n",
    "bad offset": "time_s,road,v0_mps,lateral_offset_m\n0.0,main,10,left\n",
}

SWEEP_BAD = {
    "not TOML": "base = \n",
    "unknown top key": 'base = "{base}"\nbogus = 1\n',
    "no base": "[grid]\nseed = [0, 1]\n",
    "base not found": 'base = "nowhere.toml"\n',
    "grid not a list": 'base = "{base}"\n[grid]\nseed = 3\n',
    "empty list": 'base = "{base}"\n[grid]\nseed = []\n',
    "value twice": 'base = "{base}"\n[grid]\nseed = [1, 1]\n',
    "zip lengths": 'base = "{base}"\n[zip]\ndemand.rate_main_vps = [0.1, 0.2]\ndemand.rate_merge_vps = [0.1]\n',  # noqa: E501
    "key twice": 'base = "{base}"\n[overrides]\nseed = 1\n[grid]\nseed = [0, 1]\n',
    "unknown controller": 'base = "{base}"\n[grid]\ncontroller = ["aggressive", "bogus"]\n',
    "bad cell": 'base = "{base}"\n[grid]\nmpc.horizon = [5, 0]\n',
    "unknown scenario key": 'base = "{base}"\n[grid]\ndemand.bogus = [1, 2]\n',
    "negative seed cell": 'base = "{base}"\n[grid]\nseed = [0, -1]\n',
    "name not a string": 'base = "{base}"\nname = 5\n',
}

TRAIN_BAD = {
    "unknown key": "bogus = 1\n",
    "total steps 0": "[train]\ntotal_steps = 0\n",
    "batch size text": '[sac]\nbatch_size = "x"\n',
    "unknown env key": "[env]\nbogus = 1\n",
    "scenario missing": 'scenario = "nowhere.toml"\n',
    "env key of the other env": '[env]\nepisodes = "hand"\nw_fuel = 1.0\n',
    "bad ent coef": '[sac]\nent_coef = "often"\n',
    "negative seed": "seed = -1\n",
    "bad net arch": "[sac]\nnet_arch = [0, 16]\n",
    "not TOML": "[train\n",
}


def bad_cases(tmp: Path) -> list[Case]:
    cases: list[Case] = []
    base = TINY.as_posix()
    for i, (label, data) in enumerate(scenario_mutations()):
        text = toml_text(data)
        table = label.split(" ")[0].rsplit(".", 1)[0] if "." in label.split(" ")[0] else "top"
        if label.startswith("unknown key"):
            table = "unknown keys"
        for cmd in ("check", "run") if i % 3 == 0 else ("check",):  # `run` validates the same way
            argv = [cmd, "s.toml"] + (["--out", "out"] if cmd == "run" else [])
            cases.append(Case(f"{cmd}: scenario {label}", argv, {"s.toml": text}, family=f"{cmd}: [{table}]"))
    for label, rows in ARRIVALS_BAD.items():
        scen = TINY.read_text().replace("[demand]\n", '[demand]\narrivals_csv = "arr.csv"\n')
        files = {"arr.csv": rows, "s.toml": scen}
        for cmd in ("check", "run"):
            argv = [cmd, "s.toml"] + (["--out", "out"] if cmd == "run" else [])
            cases.append(Case(f"{cmd}: arrivals {label}", argv, files, family=f"{cmd}: arrivals"))
    tiny = {"s.toml": TINY.read_text()}
    paths = [
        ("run: scenario missing", ["run", "nowhere.toml"], {}),
        ("run: scenario is a folder", ["run", "sub"], {"sub/x": "x"}),
        ("run: scenario not TOML", ["run", "s.toml"], {"s.toml": "a = = 1\n"}),
        ("run: scenario binary", ["run", "s.toml"], {"s.toml": b"\xff\xfe\x00\x01"}),
        ("check: scenario missing", ["check", "nowhere.toml"], {}),
        ("check: scenario is a folder", ["check", "sub"], {"sub/x": "x"}),
        ("run: --out under a file", ["run", "s.toml", "--out", "f/sub"], {**tiny, "f": "x"}),
        ("run: --out is a file", ["run", "s.toml", "--out", "f"], {**tiny, "f": "x"}),
        ("run: --seed too large", ["run", "s.toml", "--seed", "2147483648", "--out", "o"], tiny),
        ("run: --seed negative", ["run", "s.toml", "--seed", "-3", "--out", "o"], tiny),
        ("run: --controller unknown", ["run", "s.toml", "--controller", "bogus", "--out", "o"], tiny),
        ("run: --policy for a baseline", ["run", "s.toml", "--policy", "p.zip", "--out", "o"], tiny),
        (
            "run: --policy not a policy",
            ["run", "s.toml", "--controller", "rl", "--policy", "s.toml", "--out", "o"],
            tiny,
        ),
    ]
    cases += [Case(label, argv, files, family="run/check: paths") for label, argv, files in paths]
    sweep_file = {"w.toml": SWEEP.format(base=base)}
    folders = [  # issue 31: a run folder is a folder of its own; the reason named right; a sweep file
        ("run: --out empty", ["run", "s.toml", "--out", ""], tiny),
        ("run: --out the working directory", ["run", "s.toml", "--out", "."], tiny),
        ("run: --out ./", ["run", "s.toml", "--out", "./"], tiny),
        ("run: --out above the working directory", ["run", "s.toml", "--out", ".."], tiny),
        (
            "run: --out results beside a README",
            ["run", "s.toml", "--out", "results"],
            {**tiny, "results/README.md": "x"},
        ),
        ("run: --out a foreign folder", ["run", "s.toml", "--out", "o"], {**tiny, "o/notes.txt": "x"}),
        (
            "run: --out a folder with a foreign run.json",
            ["run", "s.toml", "--out", "o"],
            {**tiny, "o/run.json": "{}", "o/x.txt": "x"},
        ),
        ("run: --out /proc/x", ["run", "s.toml", "--out", "/proc/x"], tiny),
        ("run: --out /sys/x", ["run", "s.toml", "--out", "/sys/x"], tiny),
        ("run: a sweep file", ["run", "w.toml", "--out", "o"], sweep_file),
        ("check: a sweep file", ["check", "w.toml"], sweep_file),
        ("sweep: --out empty", ["sweep", "w.toml", "--out", ""], sweep_file),
        (
            "plot: --out empty",
            ["plot", "d", "--out", ""],
            {
                "d/cells.csv": "cell_id,controller,seed,status,error,travel_time_s_mean\n"
                "c0,aggressive,0,ok,,10.0\n"
            },
        ),
    ]
    cases += [Case(label, argv, files, family="output folders") for label, argv, files in folders]
    for label, text in SWEEP_BAD.items():
        files = {"w.toml": text.format(base=base)}
        cases.append(
            Case(f"sweep: {label}", ["sweep", "w.toml", "--out", "out"], files, family="sweep: file")
        )
    good_sweep = {"w.toml": SWEEP.format(base=base)}
    n_before = len(cases)
    cases += [
        Case("sweep: file missing", ["sweep", "nowhere.toml", "--out", "out"]),
        Case("sweep: --out under a file", ["sweep", "w.toml", "--out", "f/sub"], {**good_sweep, "f": "x"}),
        Case(
            "sweep: --out another sweep's",
            ["sweep", "w.toml", "--out", "o"],
            {**good_sweep, "o/sweep.json": '{"fingerprint": "other"}'},
        ),
        Case(
            "sweep: --out a foreign folder", ["sweep", "w.toml", "--out", "o"], {**good_sweep, "o/x.txt": "x"}
        ),
        Case("sweep: --resume nothing", ["sweep", "w.toml", "--out", "o", "--resume"], good_sweep),
        Case("sweep: --workers 0", ["sweep", "w.toml", "--out", "o", "--workers", "0"], good_sweep),
        Case(
            "sweep: --ray-address without ray",
            ["sweep", "w.toml", "--out", "o", "--ray-address", "x:1"],
            good_sweep,
        ),
        Case("sweep: --backend bogus", ["sweep", "w.toml", "--out", "o", "--backend", "bogus"], good_sweep),
        Case(
            "sweep: sweep.json corrupt",
            ["sweep", "w.toml", "--out", "o"],
            {**good_sweep, "o/sweep.json": "{"},
        ),
    ]
    for c in cases[n_before:]:
        c.family = "sweep: folders and flags"
    for label, text in TRAIN_BAD.items():
        cfg = TRAIN_CONFIG.format(scenario=base, steps=TRAIN_STEPS)
        cfg = text + cfg if not text.startswith("[") else cfg + text
        if label == "not TOML":
            cfg = text
        cfg_files = {"t.toml": _dedupe(cfg)}
        cases.append(
            Case(f"train: {label}", ["train", "t.toml", "--out", "out"], cfg_files, family="train: config")
        )
    good_train = {"t.toml": TRAIN_CONFIG.format(scenario=base, steps=TRAIN_STEPS)}
    n_before = len(cases)
    cases += [
        Case("train: --out empty", ["train", "t.toml", "--out", ""], good_train),
        Case("train: config missing", ["train", "nowhere.toml"]),
        Case("train: --steps 0", ["train", "t.toml", "--steps", "0", "--out", "o"], good_train),
        Case("train: --seed negative", ["train", "t.toml", "--seed", "-1", "--out", "o"], good_train),
        Case("train: --device bogus", ["train", "t.toml", "--device", "quantum", "--out", "o"], good_train),
        Case("train: --resume missing", ["train", "t.toml", "--resume", "nowhere"], good_train),
        Case(
            "train: --resume no checkpoint", ["train", "t.toml", "--resume", "r"], {**good_train, "r/x": "x"}
        ),
        Case("train: --out under a file", ["train", "t.toml", "--out", "f/sub"], {**good_train, "f": "x"}),
    ]
    for c in cases[n_before:]:
        c.family = "train: folders and flags"
    cells = "cell_id,controller,seed,status,error,travel_time_s_mean\nc0,aggressive,0,ok,,10.0\n"
    n_before = len(cases)
    cases += [
        Case("table: folder missing", ["table", "nowhere"]),
        Case("table: not a sweep folder", ["table", "d"], {"d/x.txt": "x"}),
        Case("table: --by unknown column", ["table", "d", "--by", "bogus"], {"d/cells.csv": cells}),
        Case("table: no finished cell", ["table", "d"], {"d/cells.csv": cells.replace(",ok,", ",failed,")}),
        Case("plot: folder missing", ["plot", "nowhere"]),
        Case("plot: empty folder", ["plot", "d"], folders=("d",)),
        Case("plot: run folder without steps", ["plot", "d"], {"d/run.json": "{}"}),
        Case("plot: --x unknown column", ["plot", "d", "--x", "bogus"], {"d/cells.csv": cells}),
        Case("plot: --out under a file", ["plot", "d", "--out", "f/png"], {"d/cells.csv": cells, "f": "x"}),
        Case("plot: steps without run.json", ["plot", "d"], {"d/steps.csv": "time_s,vehicle_id\n0.0,a\n"}),
    ]
    for c in cases[n_before:]:
        c.family = "table and plot"
    flags = [
        ("controllers: unknown flag", ["controllers", "--bogus"]),
        ("check: unknown flag", ["check", "s.toml", "--bogus"]),
        ("run: unknown flag", ["run", "s.toml", "--bogus"]),
        ("run: --seed not a number", ["run", "s.toml", "--seed", "abc"]),
        ("run: no scenario", ["run"]),
        ("sweep: no --out", ["sweep", "w.toml"]),
        ("sweep: --workers not a number", ["sweep", "w.toml", "--out", "o", "--workers", "two"]),
        ("table: unknown flag", ["table", "d", "--bogus"]),
        ("plot: --time not a number", ["plot", "d", "--time", "noon"]),
        ("train: --steps not a number", ["train", "t.toml", "--steps", "many"]),
        ("no command", []),
        ("unknown command", ["fly"]),
    ]
    files_all = {**tiny, **good_sweep, **good_train, "d/cells.csv": cells}
    cases += [Case(label, argv, files_all, family="flags") for label, argv in flags]
    # read-only output folders (real subprocesses) and a sample of the above as subprocesses too
    ro = [
        Case("run: --out read-only", ["run", "s.toml", "--out", "ro/out"], tiny, ("ro",), "ro"),
        Case("sweep: --out read-only", ["sweep", "w.toml", "--out", "ro/out"], good_sweep, ("ro",), "ro"),
        Case("train: --out read-only", ["train", "t.toml", "--out", "ro/out"], good_train, ("ro",), "ro"),
        Case("table: folder read-only", ["table", "ro"], {"ro/cells.csv": cells}, (), "ro"),
        Case("plot: folder read-only", ["plot", "ro"], {"ro/cells.csv": cells}, (), "ro"),
    ]
    for c in ro:
        c.family = "read-only folders"
    cases += ro
    for c in cases[:: max(1, len(cases) // 12)]:
        cases.append(
            Case(c.command + " (subprocess)", c.argv, c.files, c.folders, c.read_only, True, "subprocess")
        )
    return cases


def sample_cases(cases: list[Case], rng: random.Random) -> list[Case]:
    """Every case, in an order that visits every family first and then goes round them
    again (each family's cases shuffled): a budget that stops part-way has sampled all
    the families, and each about as deeply as the others."""
    by_family: dict[str, list[Case]] = {}
    for c in cases:
        by_family.setdefault(c.family or c.command.split(":")[0], []).append(c)
    for group in by_family.values():
        rng.shuffle(group)
    order: list[Case] = []
    while any(by_family.values()):
        for group in by_family.values():
            if group:
                order.append(group.pop())
    return order


def _dedupe(text: str) -> str:
    """A training config with a table given twice merged (the mutation's table wins)."""
    try:
        tomllib.loads(text)
        return text
    except tomllib.TOMLDecodeError:
        head, _, extra = text.rpartition("\n[")
        table, _, body = ("[" + extra).partition("\n")
        return head.replace(table + "\n", table + "\n" + body, 1) if table in head else text


def _snapshot(folder: Path) -> dict[str, tuple[int, int]]:
    return {
        str(p.relative_to(folder)): (p.stat().st_size, p.stat().st_mtime_ns) if p.is_file() else (-1, 0)
        for p in folder.rglob("*")
    }


def _in_process(argv: list[str]) -> tuple[int, str]:
    err = io.StringIO()
    logging.root.handlers.clear()  # `cli.main`'s basicConfig binds to the stderr of now
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            code = cli.main(argv)
        except SystemExit as exc:  # argparse
            code = int(exc.code or 0)
    return code, err.getvalue()


def _subprocess(argv: list[str], cwd: Path, read_only: Path | None) -> tuple[int, str]:
    cmd = [sys.executable, "-m", "cavmerge.cli", *argv]
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    if read_only is not None and os.geteuid() == 0:
        quoted = " ".join("'" + a.replace("'", "'\\''") + "'" for a in cmd)
        ro = str(read_only)
        script = f"mount --bind '{ro}' '{ro}' && mount -o remount,bind,ro '{ro}' && exec {quoted}"
        p = subprocess.run(
            ["unshare", "-m", "sh", "-c", script], capture_output=True, text=True, cwd=cwd, env=env
        )
    elif read_only is not None:
        read_only.chmod(0o555)
        try:
            p = subprocess.run(cmd, capture_output=True, text=True, cwd=cwd, env=env)
        finally:
            read_only.chmod(0o755)
    else:
        p = subprocess.run(cmd, capture_output=True, text=True, cwd=cwd, env=env)
    return p.returncode, p.stderr


def run_case(case: Case, tmp: Path) -> tuple[bool, str]:
    folder = Path(tempfile.mkdtemp(prefix="case-", dir=tmp))
    for name, content in case.files.items():
        path = folder / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(content) if isinstance(content, bytes) else path.write_text(content)
    for name in case.folders:
        (folder / name).mkdir(parents=True, exist_ok=True)
    before = _snapshot(folder)
    read_only = folder / case.read_only if case.read_only else None
    old = os.getcwd()
    try:
        if case.subprocess or read_only is not None:
            code, err = _subprocess(case.argv, folder, read_only)
        else:
            os.chdir(folder)
            code, err = _in_process(case.argv)
    finally:
        os.chdir(old)
    lines = err.strip().splitlines()
    written = sorted(set(_snapshot(folder).items()) - set(before.items()))
    problems = []
    if code != 2:
        problems.append(f"exit {code}")
    if len(lines) != 1 or ": error: " not in lines[0] or "Traceback" in err:
        problems.append(f"stderr {err.strip()[-300:]!r}")
    elif any(words in lines[0] for words in PYDANTIC_WORDS):  # the project's words, not pydantic's
        problems.append(f"pydantic's words: {lines[0][-200:]!r}")
    elif "/proc" in " ".join(case.argv) and "No such file or directory" in lines[0]:  # the wrong reason
        problems.append(f"wrong reason: {lines[0][-200:]!r}")
    if written:
        problems.append(f"wrote {[w[0] for w in written][:5]}")
    shutil.rmtree(folder, ignore_errors=True)
    return not problems, "; ".join(problems) or (lines[0] if lines else "")


# ---------------------------------------------------------------------- kills
@dataclass
class Tally:
    kills: int = 0
    late: int = 0  # SIGINT / SIGTERM after the command's result line (exit 0 accepted)
    lost_or_changed: int = 0
    leftover: int = 0
    wrong_exit: int = 0
    notes: list[str] = field(default_factory=list)
    per_target: dict[str, int] = field(default_factory=dict)
    by_signal: dict[str, int] = field(default_factory=dict)


def _csv_values(path: Path, timing: set[str] | frozenset[str]) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return [{k: v for k, v in r.items() if k not in timing} for r in csv.DictReader(f)]


def _files(folder: Path) -> set[str]:
    return {str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file() and "tb" not in p.parts}


class Job:
    """One CLI invocation in ``cwd`` with its own temp dir (``TMPDIR``); ``wrapper``: run
    it through that Python text instead of ``-m cavmerge.cli`` (e.g. `SLOW_WRITE`)."""

    def __init__(self, argv: list[str], cwd: Path, tmpdir: Path, wrapper: str | None = None) -> None:
        env = {**os.environ, "TMPDIR": str(tmpdir)}
        env["PYTHONPATH"] = str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")
        head = ["-c", wrapper] if wrapper else ["-m", "cavmerge.cli"]
        self.t0 = time.perf_counter()
        self.proc = subprocess.Popen(
            [sys.executable, *head, *argv],
            cwd=cwd,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            start_new_session=True,
            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),  # as from a terminal
        )
        self.signal_at: float | None = None  # when `kill_at` sent its signal
        self.result_at: float | None = None  # when the command printed its result line (stdout)
        self._out: list[str] = []
        self._err: list[str] = []
        self.err_at: list[float] = []  # when each stderr line came
        self._readers = [
            threading.Thread(target=self._read, args=(self.proc.stdout, self._out, True), daemon=True),
            threading.Thread(target=self._read, args=(self.proc.stderr, self._err, False), daemon=True),
        ]
        for r in self._readers:
            r.start()

    def _read(self, pipe: Any, into: list[str], stamp: bool) -> None:
        for line in pipe:
            if stamp and self.result_at is None:
                self.result_at = time.perf_counter()
            if not stamp:
                self.err_at.append(time.perf_counter())
            into.append(line)

    def finish(self, timeout: float = 900) -> tuple[int, str, str, float]:
        self.proc.wait(timeout=timeout)
        for r in self._readers:
            r.join(timeout=60)
        return self.proc.returncode, "".join(self._out), "".join(self._err), time.perf_counter() - self.t0

    def signal_too_late(self, done_marker: str = "") -> bool:
        """Whether the signal came after the command had printed its result, or after the
        stderr line ``done_marker`` that says its work is done (a training's checkpoint of
        its last step: from there on its closing writes run to their end, by design)."""
        if self.signal_at is None:
            return False
        if self.result_at is not None and self.result_at <= self.signal_at:
            return True
        if done_marker:
            lines = list(zip(self.err_at, self._err, strict=False))
            return any(done_marker in line and at <= self.signal_at for at, line in lines)
        return False

    def _send(self, sig: int) -> None:
        self.signal_at = time.perf_counter()
        if sig == signal.SIGKILL:
            os.killpg(self.proc.pid, signal.SIGKILL)
        else:
            self.proc.send_signal(sig)

    def kill_at(self, delay: float, sig: int) -> bool:
        """Send ``sig`` after ``delay`` s (SIGKILL: to the whole process group, workers
        included); False if the command had ended before."""
        deadline = self.t0 + delay
        while time.perf_counter() < deadline:
            if self.proc.poll() is not None:
                return False
            time.sleep(0.01)
        if self.proc.poll() is not None:
            return False
        self._send(sig)
        return True

    def kill_on(self, marker: str, sig: int, timeout: float = 600) -> bool:
        """Send ``sig`` once ``marker`` is on stderr; False if the command ended before."""
        deadline = time.perf_counter() + timeout
        while not any(marker in line for line in list(self._err)):
            if self.proc.poll() is not None or time.perf_counter() > deadline:
                return False
            time.sleep(0.01)
        self._send(sig)
        return True


# the real CLI with the write of run.json (the run's last file) paused for 3 s after it says
# so on stderr: a rerun's write phase, held open for a signal (it takes milliseconds)
SLOW_WRITE = """\
import sys, time
import cavmerge.run.experiment as ex
real = ex.atomic_write
def slow(path, text):
    if str(path).endswith("run.json"):
        sys.stderr.write("WRITING run.json\\n"); sys.stderr.flush()
        time.sleep(3)
    return real(path, text)
ex.atomic_write = slow
from cavmerge.cli import entry
sys.argv[0] = "cavmerge"
entry()
"""
WRITE_MARKER = "WRITING run.json"


@dataclass
class Target:
    name: str
    argv: Callable[[bool], list[str]]  # resume? -> command line
    can_resume: Callable[[Path], bool]  # (out) -> whether the rerun takes --resume
    check: Callable[[Path, Path], str]  # (out, reference out) -> "" if it ends as the reference
    over_a_finished_run: bool = False  # the reference's finished run is in ``out`` before the command
    write_phase_every: int = 0  # every N-th kill (from the 2nd) waits for `WRITE_MARKER`
    reference_of: str = ""  # use that target's reference run
    done_marker: str = ""  # a stderr line that says the work is done (a signal after it: too late)


def _tree(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def kill_battery(
    targets: list[tuple[Target, int]],
    work: Path,
    rng: random.Random,
    tally: Tally,
    deadline: float | None = None,
) -> None:
    """Kill each target ``n`` times (round-robin over the targets, so a ``deadline`` that
    stops it part-way has covered each); with a ``deadline``, the kills go on round-robin
    past ``n`` while there is time for one more (2.5 times the target's reference)."""
    refs: dict[str, tuple[Path, Path, float]] = {}
    for target, _ in targets:
        if target.reference_of:
            refs[target.name] = refs[target.reference_of]
            continue
        ref_dir = work / f"ref-{target.name}"
        ref_dir.mkdir()
        tmpdir = work / f"tmp-{target.name}"
        tmpdir.mkdir()
        rc, _, err, wall = Job(target.argv(False), ref_dir, tmpdir).finish()
        assert rc == 0, f"the reference {target.name} failed: {err[-800:]}"
        print(f"reference {target.name}: {wall:.1f} s", flush=True)
        refs[target.name] = (ref_dir, tmpdir, wall)
    done = {t.name: 0 for t, _ in targets}
    walls = {t.name: refs[t.name][2] for t, _ in targets}
    while True:
        started = False
        for target, n in targets:
            if deadline is None and done[target.name] >= n:
                continue
            if deadline is not None:
                if time.perf_counter() + 2.5 * refs[target.name][2] + 5 > deadline:
                    continue
                if done[target.name] >= n and any(done[t.name] < m for t, m in targets):
                    continue  # the quotas first, then more of each while time is left
            started = True
            walls[target.name] = _one_kill(
                target, done[target.name], refs[target.name], walls[target.name], work, rng, tally
            )
            done[target.name] += 1
        if not started:
            break
    tally.per_target = {name: n for name, n in done.items()}


def _one_kill(
    target: Target,
    i: int,
    ref: tuple[Path, Path, float],
    wall: float,
    work: Path,
    rng: random.Random,
    tally: Tally,
) -> float:
    """One kill of ``target`` and its rerun; returns the wall time to draw the next moment in."""
    ref_dir, tmpdir, _ = ref
    sig = SIGNALS[i % len(SIGNALS)]
    at_write = bool(target.write_phase_every) and i % target.write_phase_every == 1
    while True:
        cwd = work / f"{target.name}-{i}-{sig.name}"
        cwd.mkdir()
        before: dict[str, bytes] = {}
        if target.over_a_finished_run:
            shutil.copytree(ref_dir / "out", cwd / "out")
            before = _tree(cwd / "out")
        if at_write:
            job = Job(target.argv(False), cwd, tmpdir, wrapper=SLOW_WRITE)
            moment = "in the write phase"
            sent = job.kill_on(WRITE_MARKER, sig)
        else:
            delay = rng.uniform(0.2 if sig == signal.SIGKILL else SIGNAL_FROM_S, wall)
            job = Job(target.argv(False), cwd, tmpdir)
            moment = f"at {delay:.2f} s"
            sent = job.kill_at(delay, sig)
        if sent:
            break
        _, _, _, took = job.finish()
        shutil.rmtree(cwd)
        # it ended before the moment drawn: draw again, within the wall time it took
        # now (the machine's load changes; the reference's may be far longer)
        wall = min(wall, took)
    rc, _, _, _ = job.finish()
    tally.kills += 1
    tally.by_signal[f"{target.name} {sig.name}"] = tally.by_signal.get(f"{target.name} {sig.name}", 0) + 1
    note = f"{target.name} {sig.name} {moment}: exit {rc}"
    out = cwd / "out"
    finished = _ends_as(target, out, ref_dir / "out")  # already as the uninterrupted run
    if target.over_a_finished_run and not (out.is_dir() and (_tree(out) == before or finished)):
        tally.lost_or_changed += 1  # the earlier finished run is gone or changed, and no new one
        note += ", THE EARLIER RUN WAS LOST OR CHANGED"
    if sig != signal.SIGKILL:
        # a signal after the command printed its result is too late to stop anything
        # (exit 0, the output complete); one that came earlier must stop it
        late = rc == 0 and job.signal_too_late(target.done_marker) and finished
        if late:
            tally.late += 1
            note += " (after its result line: too late, finished)"
        elif rc != 128 + sig:
            tally.wrong_exit += 1
            note += f" (expected {128 + sig})"
        if target.name == "run" and out.exists() and not late:
            tally.leftover += len(_files(out)) or 1
            note += ", wrote files"
    resume = target.can_resume(out)
    rerun = not finished or target.over_a_finished_run  # over a finished run: the user runs it again
    rc2, _, err2, _ = Job(target.argv(resume), cwd, tmpdir).finish() if rerun else (0, "", "", 0.0)
    if rc2 not in (0,):
        tally.lost_or_changed += 1
        note += f"; rerun exit {rc2}: {err2.strip()[-200:]}"
    else:
        bad = target.check(out, ref_dir / "out")
        if bad:
            tally.lost_or_changed += 1
            note += f"; {bad}"
    extra = sorted(_files(out) - _files(ref_dir / "out")) if out.exists() else []
    extra += sorted(p.name for p in cwd.iterdir() if p.name != "out")
    extra += sorted(p.name for p in tmpdir.iterdir())
    if extra:
        tally.leftover += len(extra)
        note += f"; left over: {extra[:6]}"
    again = ("--resume" if resume else "same command") + " again" if rerun else "finished, no rerun"
    tally.notes.append(note + f" ({again})")
    print(tally.notes[-1], flush=True)
    shutil.rmtree(cwd, ignore_errors=True)
    return wall


def _ends_as(target: Target, out: Path, ref: Path) -> bool:
    """Whether ``out`` already ends as the uninterrupted run's ``ref`` (nothing to rerun)."""
    try:
        return out.is_dir() and target.check(out, ref) == ""
    except (OSError, ValueError, KeyError):
        return False


def targets(
    work: Path, n_run: int, n_rerun: int, n_sweep: int, n_train: int, train_steps: int = TRAIN_STEPS
) -> list[tuple[Target, int]]:
    scen = work / "tiny25.toml"
    scen.write_text(TINY.read_text().replace("n_vehicles = 6", "n_vehicles = 12"))
    sweep = work / "sweep.toml"
    sweep.write_text(SWEEP.format(base=TINY.as_posix()))
    cfg = work / "train.toml"
    cfg.write_text(
        TRAIN_CONFIG.format(scenario=TINY.as_posix(), steps=train_steps).replace(
            "checkpoint_freq_steps = 50", f"checkpoint_freq_steps = {max(10, train_steps // 6)}"
        )
    )

    def same_run(out: Path, ref: Path) -> str:
        for f in ("vehicles.csv", "summary.csv", "steps.csv"):
            if _csv_values(out / f, RUN_TIMING) != _csv_values(ref / f, RUN_TIMING):
                return f"{f} differs from the uninterrupted run"
        return "" if (out / "run.json").is_file() else "no run.json"

    def same_sweep(out: Path, ref: Path) -> str:
        if _csv_values(out / "cells.csv", TIMING_COLUMNS) != _csv_values(ref / "cells.csv", TIMING_COLUMNS):
            return "cells.csv differs from the uninterrupted sweep"
        return ""

    def trained(out: Path, ref: Path) -> str:
        info = json.loads((out / "train.json").read_text())
        if info["steps"] != train_steps or not (out / "policy.zip").is_file():
            return f"training ended at {info['steps']} steps, policy.zip {(out / 'policy.zip').is_file()}"
        return ""

    def train_resumable(out: Path) -> bool:
        return any((out / "checkpoints").glob("sac_*_steps.zip")) if out.is_dir() else False

    def run_argv(r: bool) -> list[str]:
        return ["run", str(scen), "--out", "out", "--steps", "--quiet"]

    return [
        (Target("run", run_argv, lambda o: False, same_run), n_run),
        (
            Target(
                "rerun",
                run_argv,
                lambda o: False,
                same_run,
                over_a_finished_run=True,
                write_phase_every=2,
                reference_of="run",
            ),
            n_rerun,
        ),
        (
            Target(
                "sweep",
                lambda r: [
                    "sweep",
                    str(sweep),
                    "--out",
                    "out",
                    "--workers",
                    "2",
                    "--quiet",
                    *(["--resume"] * r),
                ],
                lambda o: (o / "sweep.json").is_file(),
                same_sweep,
            ),
            n_sweep,
        ),
        (
            Target(
                "train",
                lambda r: [
                    "-v",
                    "train",
                    str(cfg),
                    "--quiet",
                    *(["--resume", "out"] if r else ["--out", "out"]),
                ],
                train_resumable,
                trained,
                # -v: the last step's checkpoint is logged; a signal after it is too late
                done_marker=f"checkpoint at step {train_steps}:",
            ),
            n_train,
        ),
    ]


# ----------------------------------------------------------------- broken pipes
def _cells_csv() -> str:
    """A small cells.csv of three finished cells (every summary column), for ``table``."""
    from cavmerge.run.metrics import SUMMARY_COLUMNS

    cols = ["cell_id", "demand.rate_main_vps", "controller", "seed", "status", "error"]
    cols += [c for c in SUMMARY_COLUMNS if c not in cols]
    lines = [",".join(cols)]
    for i, (ctl, rate) in enumerate([("aggressive", 0.3), ("aggressive", 0.5), ("conservative", 0.3)]):
        row = dict.fromkeys(cols, "1.0")
        row.update({"cell_id": f"c{i}", "demand.rate_main_vps": str(rate), "controller": ctl})
        row.update({"seed": "0", "status": "ok", "error": ""})
        lines.append(",".join(row[c] for c in cols))
    return "\n".join(lines) + "\n"


def pipe_battery(work: Path) -> tuple[int, int, list[str]]:
    """Every command that prints, with stdout a pipe whose reader is gone (``cavmerge ... |
    head -n 1`` once head has exited): each must end quietly, exit 141 (argparse's own
    ``--help`` and ``--version`` print and exit 0) with nothing on stderr, its work done,
    and leave nothing in the temp dir. Returns (commands, quiet ones, notes)."""
    where = work / "pipes"
    tmpdir = work / "tmp-pipes"
    where.mkdir()
    tmpdir.mkdir()
    (where / "cells").mkdir()
    (where / "cells" / "cells.csv").write_text(_cells_csv())
    (where / "sweep.toml").write_text(
        f'base = "{TINY.as_posix()}"\n[overrides]\ndemand.n_vehicles = 2\n[grid]\nseed = [0, 1]\n'
    )
    (where / "train.toml").write_text(TRAIN_CONFIG.format(scenario=TINY.as_posix(), steps=60))
    commands = sorted(cli.build_parser()._subparsers._group_actions[0].choices)  # type: ignore[union-attr]
    lines: list[list[str]] = [["--help"], ["run", "--help"]]
    if "--version" in cli.build_parser()._option_string_actions:
        lines.append(["--version"])
    lines += [
        ["controllers"],
        ["check", str(TINY)],
        ["run", str(TINY), "--out", "run", "--quiet", "--steps", "--controller", "rl"],  # torch too
        ["table", "cells"],
        ["table", "cells", "--by", "demand.rate_main_vps"],
        ["plot", "run", "--out", "png"],
        ["sweep", "sweep.toml", "--out", "swept", "--quiet", "--workers", "2"],
        ["train", "train.toml", "--out", "trained", "--quiet"],
    ]
    if "scenarios" in commands:
        lines.append(["scenarios"])
    missing = sorted(set(commands) - {a[0] for a in lines})
    assert not missing, f"commands without a broken-pipe case: {missing}"
    quiet, notes = 0, []
    env = {**os.environ, "TMPDIR": str(tmpdir)}
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")
    for argv in lines:
        r, w = os.pipe()
        os.close(r)
        try:
            p = subprocess.run(
                [sys.executable, "-m", "cavmerge.cli", *argv], stdout=w, stderr=subprocess.PIPE,
                cwd=where, env=env, text=True, timeout=600,
            )  # fmt: skip
        finally:
            os.close(w)
        expected = (0, 141) if "--help" in argv or "--version" in argv else (141,)
        ok = p.returncode in expected and p.stderr == ""
        quiet += ok
        notes.append(
            f"{' '.join(argv[:3])}: exit {p.returncode}" + ("" if ok else f" NOT QUIET: {p.stderr[-300:]!r}")
        )
    done = {"run": (where / "run" / "run.json").is_file(), "swept": (where / "swept" / "cells.csv").is_file()}
    done["trained"] = (where / "trained" / "policy.zip").is_file()
    if not all(done.values()):
        notes.append(f"NOT DONE before the broken pipe: {[k for k, v in done.items() if not v]}")
        quiet = min(quiet, len(lines) - 1)
    left = sorted(p.name for p in tmpdir.iterdir())
    if left:
        notes.append(f"LEFT IN THE TEMP DIR: {left}")
        quiet = min(quiet, len(lines) - 1)
    return len(lines), quiet, notes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed", type=int, default=0, help="seed of the kill moments and of the sampling")
    ap.add_argument(
        "--budget-s", type=float, default=900.0,
        help="wall-time budget (default 900 s): every family of bad inputs and every kill target "
        "sampled round-robin until it is spent; --full: no budget, everything",
    )  # fmt: skip
    ap.add_argument("--full", action="store_true", help="the whole battery, no budget (--kills as given)")
    ap.add_argument(
        "--kills", type=int, nargs=4, default=None, metavar=("RUN", "RERUN", "SWEEP", "TRAIN"),
        help="kills per target (default: --full 10 6 5 5; with a budget the least per target, 5 6 4 5)",
    )  # fmt: skip
    ap.add_argument("--no-kills", action="store_true", help="bad inputs only")
    args = ap.parse_args()
    budget = None if args.full else args.budget_s
    kills = args.kills or ((10, 6, 5, 5) if args.full else (5, 6, 4, 5))
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="cavmerge-faults-") as tmp:
        work = Path(tmp)
        # everything runs with a temp dir and a working directory of its own, compared at the end
        own_tmp = work / "tmp-battery"
        own_tmp.mkdir()
        os.environ["TMPDIR"] = str(own_tmp)
        tempfile.tempdir = None
        home = os.getcwd()
        cwd = work / "cwd"
        cwd.mkdir()
        os.chdir(cwd)
        rng = random.Random(args.seed)
        cases = bad_cases(work)
        order = sample_cases(cases, rng) if budget is not None else cases
        families = {c.family or c.command.split(":")[0] for c in cases}
        stop_bad = None if budget is None else t0 + 0.35 * budget
        clean, failures, ran = 0, [], []
        per: dict[str, list[int]] = {}
        for case in order:
            if stop_bad is not None and time.perf_counter() > stop_bad and len(ran) >= MIN_BAD_INPUTS:
                break
            ok, why = run_case(case, work)
            ran.append(case)
            clean += ok
            cmd = case.argv[0] if case.argv else "(none)"
            per.setdefault(cmd, [0, 0])
            per[cmd][0] += 1
            per[cmd][1] += ok
            if not ok:
                failures.append(f"{case.command}: {why}")
        t_bad = time.perf_counter() - t0
        covered = {c.family or c.command.split(":")[0] for c in ran}
        print(
            f"bad inputs: {clean}/{len(ran)} clean errors (of {len(cases)} generated; {len(covered)} of "
            f"{len(families)} families) in {t_bad:.1f} s; per command (cases, clean): {per}",
            flush=True,
        )
        for f in failures:
            print("  NOT CLEAN:", f)
        n_pipes, quiet_pipes, pipe_notes = pipe_battery(work)
        for n in pipe_notes:
            print("broken pipe:", n, flush=True)
        tally = Tally()
        if not args.no_kills:
            deadline = None if budget is None else t0 + budget
            kill_battery(
                targets(work, *kills, train_steps=TRAIN_STEPS if budget is None else 120),
                work,
                rng,
                tally,
                deadline,
            )
        os.chdir(home)
        left = sorted(p.name for p in own_tmp.iterdir()) + sorted(p.name for p in cwd.iterdir())
        if left:
            print("left in the battery's own temp dir / working directory:", left)
        tally.leftover += len(left)
    wall = time.perf_counter() - t0
    print(
        json.dumps(
            {
                "bad_inputs": len(ran),
                "clean_errors": clean,
                "bad_input_families": f"{len(covered)}/{len(families)}",
                "generated": len(cases),
                "broken_pipes": n_pipes,
                "quiet_broken_pipes": quiet_pipes,
                "kills": tally.kills,
                "kills_per_target": tally.per_target,
                "kills_per_signal": tally.by_signal,
                "lost_or_changed_results": tally.lost_or_changed,
                "leftover_files": tally.leftover,
                "wrong_exit_codes": tally.wrong_exit,
                "signals_after_the_result": tally.late,
                "budget_s": budget,
                "wall_s": round(wall, 1),
                "bad_inputs_wall_s": round(t_bad, 1),
            }
        )
    )


if __name__ == "__main__":
    main()
