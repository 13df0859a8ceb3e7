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

Kills (`kills`): ``run`` (tiny.toml, 12 vehicles, ``--steps``: steps.csv streams as it
runs), ``sweep`` (6 cells of 3 vehicles, 2
workers) and ``train`` (a 300-step SAC run with a checkpoint every 50 steps) get SIGINT,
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

    .venv/bin/python benchmarks/faults.py [--seed 0] [--kills 10 5 5]   # ends with one JSON line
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
from cavmerge.sweep import TIMING_COLUMNS

ROOT = Path(__file__).resolve().parent.parent
TINY = ROOT / "scenarios" / "tiny.toml"
RUN_TIMING = {"solve_ms_median", "solve_ms_p95", "wall_s", "solve_ms"}
SIGNALS = (signal.SIGINT, signal.SIGKILL, signal.SIGTERM)  # in turn, per target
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
    "bad init theta": '[sac]\ninit_theta = "bogus"\n',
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
        for cmd in ("check", "run") if i % 3 == 0 else ("check",):  # `run` validates the same way
            argv = [cmd, "s.toml"] + (["--out", "out"] if cmd == "run" else [])
            cases.append(Case(f"{cmd}: scenario {label}", argv, {"s.toml": text}))
    for label, rows in ARRIVALS_BAD.items():
        scen = TINY.read_text().replace("[demand]\n", '[demand]\narrivals_csv = "arr.csv"\n')
        files = {"arr.csv": rows, "s.toml": scen}
        for cmd in ("check", "run"):
            argv = [cmd, "s.toml"] + (["--out", "out"] if cmd == "run" else [])
            cases.append(Case(f"{cmd}: arrivals {label}", argv, files))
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
    cases += [Case(label, argv, files) for label, argv, files in paths]
    for label, text in SWEEP_BAD.items():
        cases.append(
            Case(f"sweep: {label}", ["sweep", "w.toml", "--out", "out"], {"w.toml": text.format(base=base)})
        )
    good_sweep = {"w.toml": SWEEP.format(base=base)}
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
    for label, text in TRAIN_BAD.items():
        cfg = TRAIN_CONFIG.format(scenario=base, steps=TRAIN_STEPS)
        cfg = text + cfg if not text.startswith("[") else cfg + text
        if label == "not TOML":
            cfg = text
        cases.append(Case(f"train: {label}", ["train", "t.toml", "--out", "out"], {"t.toml": _dedupe(cfg)}))
    good_train = {"t.toml": TRAIN_CONFIG.format(scenario=base, steps=TRAIN_STEPS)}
    cases += [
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
    cells = "cell_id,controller,seed,status,error,travel_time_s_mean\nc0,aggressive,0,ok,,10.0\n"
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
    cases += [Case(label, argv, files_all) for label, argv in flags]
    # read-only output folders (real subprocesses) and a sample of the above as subprocesses too
    ro = [
        Case("run: --out read-only", ["run", "s.toml", "--out", "ro/out"], tiny, ("ro",), "ro"),
        Case("sweep: --out read-only", ["sweep", "w.toml", "--out", "ro/out"], good_sweep, ("ro",), "ro"),
        Case("train: --out read-only", ["train", "t.toml", "--out", "ro/out"], good_train, ("ro",), "ro"),
        Case("table: folder read-only", ["table", "ro"], {"ro/cells.csv": cells}, (), "ro"),
        Case("plot: folder read-only", ["plot", "ro"], {"ro/cells.csv": cells}, (), "ro"),
    ]
    cases += ro
    for c in cases[:: max(1, len(cases) // 12)]:
        cases.append(Case(c.command + " (subprocess)", c.argv, c.files, c.folders, c.read_only, True))
    return cases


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


def _csv_values(path: Path, timing: set[str] | frozenset[str]) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return [{k: v for k, v in r.items() if k not in timing} for r in csv.DictReader(f)]


def _files(folder: Path) -> set[str]:
    return {str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file() and "tb" not in p.parts}


class Job:
    """One CLI invocation in ``cwd`` with its own temp dir (``TMPDIR``)."""

    def __init__(self, argv: list[str], cwd: Path, tmpdir: Path) -> None:
        env = {**os.environ, "TMPDIR": str(tmpdir)}
        env["PYTHONPATH"] = str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")
        self.t0 = time.perf_counter()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "cavmerge.cli", *argv],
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
            into.append(line)

    def finish(self, timeout: float = 900) -> tuple[int, str, str, float]:
        self.proc.wait(timeout=timeout)
        for r in self._readers:
            r.join(timeout=60)
        return self.proc.returncode, "".join(self._out), "".join(self._err), time.perf_counter() - self.t0

    def signal_too_late(self) -> bool:
        """Whether the signal came after the command had printed its result (its work done)."""
        return self.signal_at is not None and self.result_at is not None and self.result_at <= self.signal_at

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
        self.signal_at = time.perf_counter()
        if sig == signal.SIGKILL:
            os.killpg(self.proc.pid, signal.SIGKILL)
        else:
            self.proc.send_signal(sig)
        return True


@dataclass
class Target:
    name: str
    argv: Callable[[bool], list[str]]  # resume? -> command line
    can_resume: Callable[[Path], bool]  # (out) -> whether the rerun takes --resume
    check: Callable[[Path, Path], str]  # (out, reference out) -> "" if it ends as the reference


def kill_battery(targets: list[tuple[Target, int]], work: Path, rng: random.Random, tally: Tally) -> None:
    for target, n in targets:
        ref_dir = work / f"ref-{target.name}"
        ref_dir.mkdir()
        tmpdir = work / f"tmp-{target.name}"
        tmpdir.mkdir()
        rc, _, err, wall = Job(target.argv(False), ref_dir, tmpdir).finish()
        assert rc == 0, f"the reference {target.name} failed: {err[-800:]}"
        print(f"reference {target.name}: {wall:.1f} s", flush=True)
        done = 0
        while done < n:
            sig = SIGNALS[done % len(SIGNALS)]
            cwd = work / f"{target.name}-{done}-{sig.name}"
            cwd.mkdir()
            delay = rng.uniform(0.2 if sig == signal.SIGKILL else SIGNAL_FROM_S, wall)
            job = Job(target.argv(False), cwd, tmpdir)
            if not job.kill_at(delay, sig):
                _, _, _, took = job.finish()
                shutil.rmtree(cwd)
                # it ended before the moment drawn: draw again, within the wall time it took
                # now (the machine's load changes; the reference's may be far longer)
                wall = min(wall, took)
                continue
            rc, _, err, _ = job.finish()
            tally.kills += 1
            done += 1
            note = f"{target.name} {sig.name} at {delay:.2f} s: exit {rc}"
            out = cwd / "out"
            finished = _ends_as(target, out, ref_dir / "out")  # already as the uninterrupted run
            if sig != signal.SIGKILL:
                # a signal after the command printed its result is too late to stop anything
                # (exit 0, the output complete); one that came earlier must stop it
                late = rc == 0 and job.signal_too_late() and finished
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
            rerun = not finished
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


def _ends_as(target: Target, out: Path, ref: Path) -> bool:
    """Whether ``out`` already ends as the uninterrupted run's ``ref`` (nothing to rerun)."""
    try:
        return out.is_dir() and target.check(out, ref) == ""
    except (OSError, ValueError, KeyError):
        return False


def targets(work: Path, n_run: int, n_sweep: int, n_train: int) -> list[tuple[Target, int]]:
    scen = work / "tiny25.toml"
    scen.write_text(TINY.read_text().replace("n_vehicles = 6", "n_vehicles = 12"))
    sweep = work / "sweep.toml"
    sweep.write_text(SWEEP.format(base=TINY.as_posix()))
    cfg = work / "train.toml"
    cfg.write_text(TRAIN_CONFIG.format(scenario=TINY.as_posix(), steps=TRAIN_STEPS))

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
        if info["steps"] != TRAIN_STEPS or not (out / "policy.zip").is_file():
            return f"training ended at {info['steps']} steps, policy.zip {(out / 'policy.zip').is_file()}"
        return ""

    def train_resumable(out: Path) -> bool:
        return any((out / "checkpoints").glob("sac_*_steps.zip")) if out.is_dir() else False

    return [
        (
            Target(
                "run",
                lambda r: ["run", str(scen), "--out", "out", "--steps", "--quiet"],
                lambda o: False,
                same_run,
            ),
            n_run,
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
                lambda r: ["train", str(cfg), "--quiet", *(["--resume", "out"] if r else ["--out", "out"])],
                train_resumable,
                trained,
            ),
            n_train,
        ),
    ]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed", type=int, default=0, help="seed of the kill moments")
    ap.add_argument("--kills", type=int, nargs=3, default=(10, 5, 5), metavar=("RUN", "SWEEP", "TRAIN"))
    ap.add_argument("--no-kills", action="store_true", help="bad inputs only")
    args = ap.parse_args()
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="cavmerge-faults-") as tmp:
        work = Path(tmp)
        cases = bad_cases(work)
        clean, failures = 0, []
        per: dict[str, list[int]] = {}
        for case in cases:
            ok, why = run_case(case, work)
            clean += ok
            cmd = case.argv[0] if case.argv else "(none)"
            per.setdefault(cmd, [0, 0])
            per[cmd][0] += 1
            per[cmd][1] += ok
            if not ok:
                failures.append(f"{case.command}: {why}")
        t_bad = time.perf_counter() - t0
        print(
            f"bad inputs: {clean}/{len(cases)} clean errors in {t_bad:.1f} s; per command (cases, clean): {per}"  # noqa: E501
        )
        for f in failures:
            print("  NOT CLEAN:", f)
        tally = Tally()
        if not args.no_kills:
            rng = random.Random(args.seed)
            kill_battery(targets(work, *args.kills), work, rng, tally)
    wall = time.perf_counter() - t0
    print(
        json.dumps(
            {
                "bad_inputs": len(cases),
                "clean_errors": clean,
                "kills": tally.kills,
                "lost_or_changed_results": tally.lost_or_changed,
                "leftover_files": tally.leftover,
                "wrong_exit_codes": tally.wrong_exit,
                "signals_after_the_result": tally.late,
                "wall_s": round(wall, 1),
                "bad_inputs_wall_s": round(t_bad, 1),
            }
        )
    )


if __name__ == "__main__":
    main()
