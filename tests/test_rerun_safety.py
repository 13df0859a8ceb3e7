"""Issue 31: a rerun never destroys a finished run; every output path is checked; a
closed pipe ends a command quietly; nothing of torch is left in the temp dir; errors in
the project's words.

The rerun tests run the real CLI (SUMO through libsumo, CasADi) in a subprocess over an
earlier finished run of the same scenario and seed in the same ``--out``, and send SIGINT
at each phase of the rerun: while it starts, in the MPC build, mid-run, as the last
vehicle leaves, and in the write phase (held open there by a wrapper that pauses before
``run.json``). Afterwards the earlier run's files are byte-identical, or (a signal too
late to stop anything: exit 0) replaced by the complete new run, never by nothing.
"""

from __future__ import annotations

import csv
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from cavmerge import cli
from cavmerge import io as cio

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "scenarios" / "tiny.toml"
TIMING = {"solve_ms", "solve_ms_median", "solve_ms_p95", "wall_s"}
_RUNNING: list[subprocess.Popen] = []

# the real CLI, with `atomic_write` of run.json paused for 3 s after saying so on stderr:
# a window in the write phase for the signal (the rest of the write takes milliseconds)
_SLOW_WRITE = """\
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


class Child:
    """``cavmerge ARGS`` in a subprocess (own process group, SIGINT at its default, as from
    a terminal) with its own temp dir; stderr is read as it comes."""

    def __init__(self, args: list[str], cwd: Path, tmpdir: Path, slow_write: bool = False) -> None:
        head = ["-c", _SLOW_WRITE] if slow_write else ["-m", "cavmerge.cli"]
        self.proc = subprocess.Popen(
            [sys.executable, *head, *args],
            cwd=cwd,
            env={**os.environ, "TMPDIR": str(tmpdir)},
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            start_new_session=True,
            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
        )
        _RUNNING.append(self.proc)
        self.err = b""
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        while chunk := self.proc.stderr.read1(4096):  # type: ignore[union-attr]
            self.err += chunk

    def progress(self) -> int:
        found = re.findall(rb"vehicles:\s+\d+%\|[^|]*\|\s*(\d+)/\d+", self.err)
        return int(found[-1]) if found else -1

    def wait_until(self, done, what: str, timeout: float = 240) -> None:
        deadline = time.monotonic() + timeout
        while not done():
            assert self.proc.poll() is None, f"ended before {what}: {self.err.decode()[-600:]}"
            assert time.monotonic() < deadline, f"no {what} in {timeout} s"
            time.sleep(0.01)

    def finish(self, sig: int | None = None) -> tuple[int, str, str]:
        if sig is not None:
            self.proc.send_signal(sig)
        try:
            rc = self.proc.wait(timeout=120)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            pytest.fail(f"still running 120 s after the signal: {self.err.decode()[-600:]}")
        out = self.proc.stdout.read().decode()  # type: ignore[union-attr]
        self._reader.join(timeout=10)
        return rc, out, self.err.decode()


@pytest.fixture(autouse=True)
def _no_child_left():
    yield
    while _RUNNING:
        proc = _RUNNING.pop()
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def _tree(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` (hidden ones too) and its bytes."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return [{k: v for k, v in r.items() if k not in TIMING} for r in csv.DictReader(f)]


N_VEHICLES = 25


@pytest.fixture(scope="module")
def finished_run(tiny_with_vehicles, tmp_path_factory) -> tuple[Path, Path]:
    """(scenario, the folder of its finished run, ``--steps``, with a plot PNG beside it)."""
    scenario = tiny_with_vehicles(N_VEHICLES)
    where = tmp_path_factory.mktemp("reference")
    tmpdir = tmp_path_factory.mktemp("tmpdir")
    rc, _, err = Child(["run", str(scenario), "--out", "run", "--steps"], where, tmpdir).finish()
    assert rc == 0, err[-800:]
    (where / "run" / "figure.png").write_bytes(b"not the run's: kept")
    return scenario, where / "run"


# (phase, what to wait for in the rerun's stderr before SIGINT)
PHASES = {
    "start": lambda c: b"starting SUMO" in c.err,
    "mpc-build": lambda c: b"MPC build" in c.err,
    "mid-run": lambda c: c.progress() >= N_VEHICLES // 2,
    "last-vehicle": lambda c: c.progress() >= N_VEHICLES,
    "write": lambda c: b"WRITING run.json" in c.err,
}


@pytest.mark.parametrize("phase", list(PHASES))
def test_an_interrupted_rerun_leaves_the_finished_run_as_it_was(finished_run, tmp_path, phase):
    scenario, reference = finished_run
    work = tmp_path / "work"
    tmpdir = tmp_path / "tmp"
    work.mkdir()
    tmpdir.mkdir()
    shutil.copytree(reference, work / "run")
    before = _tree(work / "run")
    args = ["-v", "run", str(scenario), "--out", "run", "--steps"]
    child = Child(args, work, tmpdir, slow_write=phase == "write")
    child.wait_until(lambda: PHASES[phase](child), phase)
    rc, out, err = child.finish(signal.SIGINT)
    assert "Traceback" not in err, err[-800:]
    after = _tree(work / "run")
    if rc == 130:
        assert "nothing of this run was written" in err and out == ""
        assert after == before  # byte for byte, the PNG beside it too
    else:  # too late to stop anything: the complete new run, never less
        assert phase == "last-vehicle" and rc == 0, (rc, err[-800:])
        assert set(after) == set(before)
        for name in ("vehicles.csv", "summary.csv", "steps.csv"):
            assert _rows(work / "run" / name) == _rows(reference / name)
        assert json.loads(after["run.json"])["vehicles_finished"] == N_VEHICLES
        assert after["figure.png"] == before["figure.png"]
    assert sorted(p.name for p in work.iterdir()) == ["run"]  # no stage beside it
    assert list(tmpdir.iterdir()) == []


def test_a_finished_rerun_replaces_the_run_whole_and_keeps_files_not_its_own(finished_run, tmp_path):
    _, reference = finished_run
    shutil.copytree(reference, tmp_path / "run")
    (tmp_path / "run" / "steps.csv").unlink()
    (tmp_path / "run" / "summary.csv").write_text("an older run's\n")
    assert cli.main(["run", str(TINY), "--out", str(tmp_path / "run"), "--quiet"]) == 0
    names = sorted(p.name for p in (tmp_path / "run").iterdir())
    assert names == ["figure.png", "run.json", "scenario.toml", "summary.csv", "vehicles.csv"]
    assert json.loads((tmp_path / "run" / "run.json").read_text())["scenario"]["name"] == "tiny"
    assert (tmp_path / "run" / "figure.png").read_bytes() == b"not the run's: kept"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


# ------------------------------------------------------ replace_folder (fast, no SUMO)
def _stage_with(out: Path, files: dict[str, str]) -> Path:
    stage = cio.stage_path(out)
    stage.mkdir(parents=True)
    for name, text in files.items():
        (stage / name).write_text(text)
    return stage


@pytest.mark.parametrize("exchange", [True, False], ids=["renameat2", "two-renames"])
def test_replace_folder_swaps_in_the_stage(tmp_path, monkeypatch, exchange):
    if not exchange:
        monkeypatch.setattr(cio, "_exchange", lambda a, b: False)
    out = tmp_path / "run"
    out.mkdir()
    for name in ("run.json", "steps.csv", "vehicles.csv", "plot.png"):
        (out / name).write_text(f"old {name}")
    (out / "sub").mkdir()
    (out / "sub" / "x.png").write_text("old x")
    stage = _stage_with(out, {"run.json": "new", "vehicles.csv": "new v"})
    cio.replace_folder(stage, out)
    assert _tree(out) == {
        "plot.png": b"old plot.png",
        "run.json": b"new",
        "sub/x.png": b"old x",
        "vehicles.csv": b"new v",
    }  # steps.csv is the run's own: the new run wrote none
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


def test_replace_folder_into_a_new_folder(tmp_path):
    out = tmp_path / "a" / "run"
    stage = _stage_with(out, {"run.json": "new"})
    cio.replace_folder(stage, out)
    assert _tree(out) == {"run.json": b"new"} and sorted(p.name for p in out.parent.iterdir()) == ["run"]


def test_replace_folder_through_a_link_replaces_the_folder_it_links_to(tmp_path):
    real = tmp_path / "store" / "run"
    real.mkdir(parents=True)
    (real / "run.json").write_text("old")
    link = tmp_path / "run"
    link.symlink_to(real)
    stage = cio.stage_path(link)
    assert stage.parent == real.parent
    stage.mkdir()
    (stage / "run.json").write_text("new")
    cio.replace_folder(stage, link)
    assert link.is_symlink() and (link / "run.json").read_text() == "new"
    assert sorted(p.name for p in real.parent.iterdir()) == ["run"]


def test_a_kill_between_the_two_renames_is_undone_by_the_next_run(tmp_path):
    out = tmp_path / "run"
    dead = _dead_pid()
    aside = tmp_path / f".run.cavmerge-old-{dead}-abcd1234"  # the earlier run, moved aside
    aside.mkdir()
    (aside / "run.json").write_text("old")
    stage = tmp_path / f".run.cavmerge-new-{dead}-abcd1234"  # the new run, not yet in place
    stage.mkdir()
    alive = tmp_path / f".run.cavmerge-new-{os.getpid()}-abcd1234"  # a running process's stage
    alive.mkdir()
    cio.recover_stale_stages(out)
    assert _tree(out) == {"run.json": b"old"}
    assert sorted(p.name for p in tmp_path.iterdir()) == [alive.name, "run"]


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


# ---------------------------------------------------------------- item 2: --out
def _one_line_exit_2(capsys, argv: list[str]) -> str:
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("cavmerge: error: "), err
    return err[0]


@pytest.mark.parametrize(
    "out, message",
    [
        ("", "--out '': an empty path"),
        (".", "--out '.': the working directory"),
        ("results", "--out results: a folder that is not empty and holds no cavmerge run"),
        ("..", "holds the working directory"),
    ],
)
def test_a_run_folder_must_be_a_folder_of_its_own(tmp_path, monkeypatch, capsys, out, message):
    here = tmp_path / "here"
    (here / "results").mkdir(parents=True)
    (here / "results" / "README.md").write_text("results of the study\n")
    monkeypatch.chdir(here)
    before = _tree(tmp_path)
    assert message in _one_line_exit_2(capsys, ["run", str(TINY), "--out", out, "--quiet"])
    assert _tree(tmp_path) == before


def test_sweep_plot_and_train_refuse_an_empty_out(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    sweep = tmp_path / "w.toml"
    sweep.write_text(f'base = "{TINY.as_posix()}"\n[grid]\nseed = [0, 1]\n')
    _cells_csv(tmp_path / "d")
    for argv in (["sweep", str(sweep)], ["plot", "d"], ["train", str(ROOT / "configs" / "train_sac.toml")]):
        assert "--out '': an empty path" in _one_line_exit_2(capsys, [*argv, "--out", ""])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d", "w.toml"]


def test_an_empty_folder_or_a_run_folder_without_run_json_is_a_run_folder(tmp_path):
    assert cio.is_run_folder(tmp_path)
    (tmp_path / ".vehicles.csv.1234.tmp").write_text("x")  # a killed writer's temporary
    (tmp_path / "vehicles.csv").write_text("x")
    (tmp_path / "sumo_fcd.xml").write_text("x")
    assert cio.is_run_folder(tmp_path)
    (tmp_path / "notes.txt").write_text("mine")
    assert not cio.is_run_folder(tmp_path)
    (tmp_path / "run.json").write_text(json.dumps({"scenario": {}, "controller": "x"}))
    assert cio.is_run_folder(tmp_path)
    (tmp_path / "run.json").write_text("{}")  # not a run's run.json
    assert not cio.is_run_folder(tmp_path)


# ------------------------------------------------------------ item 3: broken pipes
def _closed_pipe(args: list[str], cwd: Path, tmpdir: Path) -> tuple[int, str]:
    """Run ``cavmerge ARGS`` with stdout a pipe whose reader is gone: (exit code, stderr)."""
    r, w = os.pipe()
    os.close(r)
    try:
        p = subprocess.run(
            [sys.executable, "-m", "cavmerge.cli", *args],
            stdout=w,
            stderr=subprocess.PIPE,
            cwd=cwd,
            env={**os.environ, "TMPDIR": str(tmpdir)},
            text=True,
            timeout=600,
        )
    finally:
        os.close(w)
    return p.returncode, p.stderr


def _cells_csv(folder: Path) -> None:
    from cavmerge.run.metrics import SUMMARY_COLUMNS

    cols = ["cell_id", "demand.rate_main_vps", "controller", "seed", "status", "error"]
    cols += [c for c in SUMMARY_COLUMNS if c not in cols]
    lines = [",".join(cols)]
    for i, (ctl, rate) in enumerate([("aggressive", 0.3), ("aggressive", 0.5), ("conservative", 0.3)]):
        row = dict.fromkeys(cols, "1.0")
        row.update({"cell_id": f"c{i}", "demand.rate_main_vps": str(rate), "controller": ctl})
        row.update({"seed": "0", "status": "ok", "error": ""})
        lines.append(",".join(row[c] for c in cols))
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "cells.csv").write_text("\n".join(lines) + "\n")


@pytest.mark.slow
def test_every_printing_command_ends_quietly_when_its_reader_goes_away(tmp_path):
    tmpdir = tmp_path / "tmp"
    tmpdir.mkdir()
    _cells_csv(tmp_path / "sweep")
    sweep = tmp_path / "w.toml"
    sweep.write_text(f'base = "{TINY.as_posix()}"\n[overrides]\ndemand.n_vehicles = 2\n[grid]\nseed = [0]\n')
    commands = [
        ["controllers"],
        ["check", str(ROOT / "scenarios" / "paper.toml")],
        ["run", str(TINY), "--out", "run", "--quiet", "--steps"],
        ["table", "sweep"],
        ["table", "sweep", "--by", "demand.rate_main_vps"],
        ["plot", "run", "--out", "png"],
        ["sweep", str(sweep), "--out", "swept", "--quiet", "--workers", "1"],
    ]
    for args in commands:
        rc, err = _closed_pipe(args, tmp_path, tmpdir)
        assert (rc, err) == (141, ""), (args, rc, err[-800:])
    assert (tmp_path / "run" / "run.json").is_file()  # the run was complete before its line
    assert list(tmpdir.iterdir()) == []


# ------------------------------------------------------------ item 4: torch caches
def test_an_rl_run_leaves_nothing_in_the_temp_dir(tmp_path):
    tmpdir = tmp_path / "tmp"
    tmpdir.mkdir()
    rc, _, err = Child(
        ["run", str(TINY), "--controller", "rl", "--out", "run", "--quiet"], tmp_path, tmpdir
    ).finish()
    assert rc == 0, err[-800:]
    assert sorted(p.name for p in tmpdir.iterdir()) == []  # no torchinductor_<user>
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run", "tmp"]


# ------------------------------------------------------------ item 5: messages
def test_a_folder_of_the_kernel_is_named_as_such(capsys):
    line = _one_line_exit_2(capsys, ["run", str(TINY), "--out", "/proc/x"])
    assert "No such file or directory" not in line
    assert "--out /proc/x: /proc is on a proc file system" in line


def test_range_errors_in_the_projects_words(tmp_path, capsys):
    scen = tmp_path / "s.toml"
    scen.write_text(TINY.read_text().replace("rate_main_vps = 0.4", "rate_main_vps = -1"))
    line = _one_line_exit_2(capsys, ["check", str(scen)])
    assert line == f"cavmerge: error: {scen}: demand.rate_main_vps: must be >= 0 (got -1)"
    scen.write_text(TINY.read_text() + '\n[mpc]\nsolver = "fast"\n')
    line = _one_line_exit_2(capsys, ["check", str(scen)])
    assert "mpc.solver: must be one of 'fatrop', 'ipopt', 'sqp' (got 'fast')" in line
    assert "Input should" not in line


def test_run_on_a_sweep_file_says_so(tmp_path, capsys):
    sweep = tmp_path / "w.toml"
    sweep.write_text(
        f'base = "{TINY.as_posix()}"\n[overrides]\nseed = 1\n[grid]\ncontroller = ["aggressive"]\n'
    )
    for cmd in (["run", str(sweep), "--out", str(tmp_path / "o")], ["check", str(sweep)]):
        line = _one_line_exit_2(capsys, cmd)
        assert "this is a sweep file" in line and f"use cavmerge sweep {sweep}" in line
        assert "unknown key" not in line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["w.toml"]


def test_table_by_writes_files_of_its_own(tmp_path, capsys):
    _cells_csv(tmp_path)
    assert cli.main(["table", str(tmp_path)]) == 0
    plain = _tree(tmp_path)
    assert cli.main(["table", str(tmp_path), "--by", "demand.rate_main_vps"]) == 0
    printed = capsys.readouterr().out.split()
    assert printed[-2:] == [
        str(tmp_path / "table_by_demand.rate_main_vps.csv"),
        str(tmp_path / "table_by_demand.rate_main_vps.md"),
    ]
    after = _tree(tmp_path)
    assert {k: after[k] for k in plain} == plain  # table.md and table.csv untouched
    assert "## demand.rate_main_vps = 0.3" in after["table_by_demand.rate_main_vps.md"].decode()
