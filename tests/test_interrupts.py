"""Ctrl-C stops: `run`, `train` and `sweep` in a real subprocess get SIGINT part-way.

A run interrupted at any moment (before the simulation, early, late: most of a run's
time is MPC solves, where CasADi used to swallow the signal) exits 130 and writes
nothing; a training stops with a checkpoint of the step reached and says where it is
(SIGTERM too: exit 143), leaving nothing in the temp dir, and ``--resume`` continues it;
a sweep keeps its finished cells and prints no resource-tracker warning.
"""

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "scenarios" / "tiny.toml"
_RUNNING: list[subprocess.Popen] = []  # the CLI subprocesses of the test running now


def _default_sigint() -> None:
    """The child starts as from a terminal: SIGINT at its default, even if this (pytest)
    process ignores it (an ignored SIGINT is inherited through exec, and cavmerge rightly
    keeps it ignored, as in a background job of a non-interactive shell)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


class Watched:
    """A CLI subprocess whose stderr is read as it comes (tqdm writes with '\\r').

    Every one is killed when its test ends (`_no_child_left`): a test that fails while
    waiting (no progress on a loaded machine) must not leave a 100000-step training behind.
    """

    def __init__(self, *args: str, cwd: Path, tmpdir: Path | None = None) -> None:
        env = None if tmpdir is None else {**os.environ, "TMPDIR": str(tmpdir)}
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "cavmerge.cli", *args],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=cwd, env=env,
            preexec_fn=_default_sigint, start_new_session=True,  # its own group: see `interrupt`
        )  # fmt: skip
        _RUNNING.append(self.proc)
        self.err = b""
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        while chunk := self.proc.stderr.read1(4096):  # type: ignore[union-attr]
            self.err += chunk

    def progress(self) -> int:
        """The last ``N`` of tqdm's ``N/TOTAL`` on stderr (-1 before the bar shows)."""
        found = re.findall(rb"(\d+)/\d+ \[", self.err)
        return int(found[-1]) if found else -1

    def wait_for(self, n: int, timeout: float = 240) -> None:
        self.wait_until(lambda: self.progress() >= n, f"progress {n}", timeout)

    def wait_until(self, done, what: str, timeout: float = 240) -> None:
        deadline = time.monotonic() + timeout
        while not done():
            assert self.proc.poll() is None, f"ended before {what}: {self.err.decode()[-500:]}"
            assert time.monotonic() < deadline, f"no {what} in {timeout} s"
            time.sleep(0.02)

    def interrupt(self, sig: int = signal.SIGINT, group: bool = False) -> tuple[int, str, str]:
        """Send ``sig`` to the command (``group``: to its process group, children included,
        as a terminal's Ctrl-C or a batch scheduler's SIGTERM does); (exit code, stdout, stderr)."""
        if group:
            os.killpg(self.proc.pid, sig)
        else:
            self.proc.send_signal(sig)
        try:
            rc = self.proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            pytest.fail(f"still running 60 s after {signal.Signals(sig).name}: {self.err.decode()[-500:]}")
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


@pytest.fixture(scope="module")
def long_tiny(tiny_with_vehicles) -> Path:
    """tiny.toml with 25 vehicles: a few seconds of simulation, most of it MPC solves."""
    return tiny_with_vehicles(25)


@pytest.mark.parametrize("at_vehicle", [-1, 0, 3, 12, 22])
def test_sigint_stops_a_run_and_writes_nothing(long_tiny, tmp_path, at_vehicle):
    out = tmp_path / "run"
    if at_vehicle < 0:
        # before the simulation: SUMO starting, the MPC loading. Waiting for the log line,
        # not a fixed time: a SIGINT before cavmerge's `main` runs (the interpreter still
        # starting, on a loaded machine) is Python's traceback, outside what cavmerge handles
        w = Watched("-v", "run", str(long_tiny), "--out", str(out), cwd=tmp_path)
        w.wait_until(lambda: b"starting SUMO" in w.err, "'starting SUMO'")
    else:
        w = Watched("run", str(long_tiny), "--out", str(out), cwd=tmp_path)
        w.wait_for(at_vehicle)
    rc, stdout, stderr = w.interrupt()
    assert rc == 130, stderr[-800:]
    assert "interrupted; nothing of this run was written" in stderr
    assert "Traceback" not in stderr and stdout == ""
    assert not out.exists() and not (out / "run.json").exists()


TRAIN = """\
name = "tiny"
scenario = "{scenario}"
seed = 3
[train]
total_steps = 100000
eval_freq_steps = {eval_freq}
eval_episodes = 1
checkpoint_freq_steps = 100000
log_interval_episodes = 1
[sac]
net_arch = [16, 16]
batch_size = 16
buffer_size = 2000
learning_starts = 250
[env]
episodes = "hand"
max_episode_steps = 40
"""


@pytest.mark.slow
@pytest.mark.parametrize(("eval_freq", "at_step"), [(0, 100), (0, 300), (150, 200)])
def test_sigint_stops_training_with_a_checkpoint_and_says_where(tmp_path, eval_freq, at_step):
    """Before ``learning_starts`` (250) an env step is mostly MPC solves; after, also updates."""
    cfg = tmp_path / "train.toml"
    cfg.write_text(TRAIN.format(scenario=TINY.as_posix(), eval_freq=eval_freq))
    out = tmp_path / "train"
    tmpdir = tmp_path / "tmp"  # the command's own temp dir: nothing may be left there
    tmpdir.mkdir()
    w = Watched("train", str(cfg), "--out", str(out), cwd=tmp_path, tmpdir=tmpdir)
    w.wait_for(at_step)
    rc, _, stderr = w.interrupt()
    assert rc == 130, stderr[-800:]
    m = re.search(r"interrupted at step (\d+); checkpoint (\S+) saved, continue with --resume (\S+)", stderr)
    assert m, stderr[-800:]
    step, ckpt = int(m.group(1)), Path(m.group(2))
    assert at_step <= step < 100_000 and ckpt.is_file() and ckpt.name == f"sac_{step}_steps.zip"
    assert Path(m.group(3)) == out
    info = json.loads((out / "train.json").read_text())
    assert info["invocations"][-1]["interrupted"] is True and info["steps"] == step
    assert not (out / "policy.zip").exists()
    assert "Traceback" not in stderr
    assert sorted(p.name for p in tmpdir.iterdir()) == []  # no cavmerge_env_*, no torch cache


def _spawned_children(pid: int) -> list[int]:
    """The multiprocessing "spawn" children of ``pid`` (not its resource tracker)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            ppid = int(stat.read_text().rsplit(")", 1)[1].split()[1])
            cmd = (stat.parent / "cmdline").read_bytes()
        except (OSError, ValueError, IndexError):
            continue  # gone meanwhile
        if ppid == pid and b"spawn_main" in cmd and b"resource_tracker" not in cmd:
            out.append(int(stat.parent.name))
    return out


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc (Linux)")
def test_sigint_while_the_eval_env_child_starts_prints_no_traceback(tmp_path):
    """A Ctrl-C to the process group while the evaluation env's child process is starting
    (SubprocVecEnv's constructor waits for it): before the fix the parent raised inside that
    constructor and the child printed a ConnectionResetError traceback."""
    cfg = tmp_path / "train.toml"
    cfg.write_text(TRAIN.format(scenario=TINY.as_posix(), eval_freq=150))
    tmpdir = tmp_path / "tmp"
    tmpdir.mkdir()
    w = Watched("train", str(cfg), "--out", str(tmp_path / "train"), cwd=tmp_path, tmpdir=tmpdir)
    w.wait_until(lambda: _spawned_children(w.proc.pid), "the eval env's child", timeout=120)
    time.sleep(0.5)  # inside its imports (they take seconds), the parent waiting in the constructor
    rc, stdout, stderr = w.interrupt(group=True)
    assert rc == 130 and stdout == "", stderr[-800:]
    assert "Traceback" not in stderr and "Error" not in stderr, stderr[-2000:]
    assert stderr.strip().splitlines()[-1].startswith("cavmerge: interrupted"), stderr[-800:]
    assert sorted(p.name for p in tmpdir.iterdir()) == []


SWEEP = """
base = "{base}"
[overrides]
demand.n_vehicles = 3
[grid]
seed = [{seeds}]
"""
# enough cells that the sweep is still running 0.5 s after its first cell (6 tiny cells
# could all finish by then on a fast machine with warm caches, and the Ctrl-C came too late)
SWEEP_SEEDS = ", ".join(str(s) for s in range(60))


def test_sigint_stops_a_sweep_without_warnings(tmp_path):
    sweep = tmp_path / "s.toml"
    sweep.write_text(SWEEP.format(base=TINY.as_posix(), seeds=SWEEP_SEEDS))
    out = tmp_path / "out"
    w = Watched("sweep", str(sweep), "--out", str(out), "--workers", "2", cwd=tmp_path)
    w.wait_for(1)
    time.sleep(0.5)  # the next cells are in flight
    rc, _, stderr = w.interrupt()
    assert rc == 130, stderr[-800:]
    lines = [ln for ln in re.split(r"[\r\n]", stderr) if ln.strip() and not re.search(r"cells:", ln)]
    assert lines == ["cavmerge: interrupted; finished cells are kept, run the same command to resume"], lines
    assert (out / "sweep.json").is_file() and not list(out.rglob(".*.tmp"))


@pytest.mark.slow
@pytest.mark.parametrize(
    ("sig", "eval_freq", "group"),
    [(signal.SIGTERM, 0, False), (signal.SIGTERM, 150, True)],
    ids=["SIGTERM", "SIGTERM-to-the-group-with-an-eval-child"],
)
def test_a_stopped_training_keeps_its_checkpoint_leaves_no_temp_folder_and_resumes(
    tmp_path, sig, eval_freq, group
):
    """SIGTERM stops a training as Ctrl-C does (exit 143 rather than 130): the checkpoint
    of the step reached is saved and named, and nothing is left in the temp dir (the
    envs' ``cavmerge_env_*`` folders, the eval child's included, and torch's cache
    folder); ``--resume`` then continues from that checkpoint, again leaving nothing."""
    cfg = tmp_path / "train.toml"
    cfg.write_text(TRAIN.format(scenario=TINY.as_posix(), eval_freq=eval_freq))
    out = tmp_path / "train"
    tmpdir = tmp_path / "tmp"  # the commands' own temp dir: whatever they leave there is seen
    tmpdir.mkdir()
    w = Watched("train", str(cfg), "--out", str(out), cwd=tmp_path, tmpdir=tmpdir)
    w.wait_for(200)  # after the first evaluation (150): the eval child holds its folder
    rc, _, stderr = w.interrupt(sig, group=group)
    assert rc == 128 + sig, stderr[-800:]
    by = " by SIGTERM" if sig == signal.SIGTERM else ""
    m = re.search(
        rf"interrupted{by} at step (\d+); checkpoint (\S+) saved, continue with --resume (\S+)", stderr
    )
    assert m, stderr[-800:]
    step, ckpt = int(m.group(1)), Path(m.group(2))
    assert 200 <= step < 100_000 and ckpt.is_file() and ckpt.name == f"sac_{step}_steps.zip"
    assert (ckpt.parent / f"sac_replay_buffer_{step}_steps.pkl").is_file()
    assert json.loads((out / "train.json").read_text())["invocations"][-1]["interrupted"] is True
    assert "Traceback" not in stderr
    assert sorted(p.name for p in tmpdir.iterdir()) == []
    if group:  # the resume (one case: each start costs ~20 s)
        p = subprocess.run(
            [sys.executable, "-m", "cavmerge.cli", "train", str(cfg), "--resume", str(out),
             "--steps", str(step + 30), "--quiet"],
            capture_output=True, text=True, timeout=600, cwd=tmp_path, env={**os.environ, "TMPDIR": str(tmpdir)},
        )  # fmt: skip
        assert p.returncode == 0, p.stderr[-800:]
        assert f"steps {step} -> {step + 30}" in p.stdout
        ckpts = sorted(p.name for p in (out / "checkpoints").glob("*.zip"))
        # the interrupt's checkpoint, no longer the newest, went
        assert ckpts == [f"sac_{step + 30}_steps.zip"]
        assert sorted(p.name for p in tmpdir.iterdir()) == []


def test_sigterm_is_deferred_like_sigint_and_gives_its_own_exit_code():
    """In-process, fast: inside `deferred_sigint` a SIGTERM only records; it is raised at
    the next check as `Interrupted` with exit code 143 (SIGINT: 130); `sigterm_raises`
    makes it raise at once outside, and restores the handler after."""
    from cavmerge.interrupts import (
        Interrupted,
        deferred_sigint,
        exit_code,
        raise_if_interrupted,
        sigterm_raises,
    )

    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(Interrupted) as caught, deferred_sigint():
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.01)  # the handler runs in the main thread between bytecodes
        raise_if_interrupted()
    assert caught.value.signum == signal.SIGTERM and exit_code(caught.value) == 143
    assert exit_code(KeyboardInterrupt()) == 130 and exit_code(Interrupted(signal.SIGINT)) == 130
    assert signal.getsignal(signal.SIGTERM) is before
    if before is signal.SIG_DFL:
        with pytest.raises(Interrupted) as caught, sigterm_raises():
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(1)
        assert exit_code(caught.value) == 143
        assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL
