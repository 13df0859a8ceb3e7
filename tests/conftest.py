"""Suite-wide checks: the tests leave the repository as they found it, and run in any order.

* Repository guard: `git status` (untracked and ignored files included) is taken when
  the session starts and again when it ends; any entry that appeared -- a rewritten
  committed file, a ``jit_tmp*.c`` of CasADi, a stray output folder -- fails the run
  (exit status 1, the entries listed). Byte-code caches are the only exception.
  Skipped where the tests do not run from a git checkout.
* ``--random-order SEED``: shuffles the modules, and the tests inside each module, with
  ``random.Random(SEED)`` (module-scoped fixtures stay shared), to show that no test
  depends on another's state. docs/testing.md says how it is run.
* Hypothesis: no example database, and its folder (its constants cache) in
  ``.pytest_cache/hypothesis`` (git-ignored; not ``./.hypothesis``, nor the temporary
  directory), fixed seeds (``derandomize``), so a run is repeatable; no per-example
  deadline (the first CasADi call of a process is slow).
* Temporary directory guard: the session's ``tmp_path`` folders live in one folder of its
  own (``--basetemp``, unless given), where Ray's session folders go too (``RAY_TMPDIR``),
  removed when the session ends; the temp dir's entries new since the start are then
  listed, and fail the run under ``CI`` (the machine is CI's alone; on a shared machine
  another process's files would be counted too, so there they are only reported).
  torch makes its compile cache folder (``torchinductor_<user>``) in the temp dir when
  ``torch._dynamo`` is first imported, which an in-process test's first optimiser does:
  when the collected tests imported torch, it is imported once after collection with that
  folder in the session's own (``TORCHINDUCTOR_CACHE_DIR`` set for the import only, so the
  CLI subprocesses the tests start still show whether they leave one).
"""

from __future__ import annotations

import os
import random
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
from hypothesis import settings
from hypothesis.configuration import set_hypothesis_home_dir

ROOT = Path(__file__).resolve().parents[1]
_IGNORED_PARTS = ("__pycache__/", ".pytest_cache/", ".ruff_cache/")
_STATUS_KEY = pytest.StashKey[set[str] | None]()
_TEMP_KEY = pytest.StashKey[set[str]]()
_OWN_BASETEMP = pytest.StashKey[Path]()

set_hypothesis_home_dir(ROOT / ".pytest_cache" / "hypothesis")  # not ./.hypothesis, not the temp dir
settings.register_profile("cavmerge", database=None, derandomize=True, deadline=None, max_examples=60)
# fewer examples per property for benchmarks/mutations.py, which runs the tests once per mutant
settings.register_profile("mutation", parent=settings.get_profile("cavmerge"), max_examples=12)
settings.load_profile(os.environ.get("CAVMERGE_HYPOTHESIS_PROFILE", "cavmerge"))


def _repo_status() -> set[str] | None:
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        return None
    p = subprocess.run(
        ["git", "status", "--porcelain", "--ignored=matching", "--untracked-files=all"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=False,
    )
    if p.returncode != 0:
        return None
    return {line for line in p.stdout.splitlines() if not any(part in line for part in _IGNORED_PARTS)}


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption(
        "--random-order",
        type=int,
        default=None,
        metavar="SEED",
        help="shuffle test modules and the tests inside each module with this seed",
    )


def _temp_entries() -> set[str]:
    return set(os.listdir(tempfile.gettempdir()))


@pytest.hookimpl(tryfirst=True)  # before pytest's tmpdir plugin reads --basetemp
def pytest_configure(config: pytest.Config) -> None:
    """Before anything is made in the temp dir: its entries now, and the session's own basetemp."""
    config.stash[_TEMP_KEY] = _temp_entries()
    if config.option.basetemp is None and not hasattr(config, "workerinput"):
        own = Path(tempfile.mkdtemp(prefix="cavmerge-pytest-"))
        config.option.basetemp = str(own / "t")
        config.stash[_OWN_BASETEMP] = own
        os.environ["RAY_TMPDIR"] = str(own)  # a local Ray's session folders (sweep --backend ray)


def pytest_unconfigure(config: pytest.Config) -> None:
    own = config.stash.get(_OWN_BASETEMP, None)
    if own is not None:
        shutil.rmtree(own, ignore_errors=True)


def _mp_socket_dir(name: str) -> bool:
    """multiprocessing's own ``pymp-*`` folder holding only the socket its resource sharer
    listens on while a spawned worker is handed a pipe end (`rl.fleet.ParallelFleet`): this
    process removes its own at exit, after this check; one of a process a test killed stays.
    Not a file of cavmerge's; any other content still counts."""
    folder = Path(tempfile.gettempdir()) / name
    if not (name.startswith("pymp-") and folder.is_dir()):
        return False
    return all(f.name.startswith("listener-") and f.is_socket() for f in folder.iterdir())


def new_temp_entries(before: set[str], settle_s: float = 3.0) -> list[str]:
    """Temp dir entries that were not there when the session started and are still there
    ``settle_s`` later (a process a test started may still be removing its own; pytest's
    ``pytest-of-<user>`` excepted: it holds the numbered folders of other sessions)."""
    left = {e for e in _temp_entries() - before if not e.startswith("pytest-of-") and not _mp_socket_dir(e)}
    deadline = time.monotonic() + settle_s
    while left and time.monotonic() < deadline:
        time.sleep(0.2)
        left &= _temp_entries()
    return sorted(left)


def pytest_collection_finish(session: pytest.Session) -> None:
    """torch's compile cache folder made in the session's own folder (module doc)."""
    if (
        "torch" not in sys.modules
        or "torch._dynamo" in sys.modules
        or os.environ.get("TORCHINDUCTOR_CACHE_DIR")
    ):
        return
    own = session.config.stash.get(_OWN_BASETEMP, None)
    if own is None:  # --basetemp given, or an xdist worker: a folder of its own, removed at the end
        own = Path(tempfile.mkdtemp(prefix="cavmerge-pytest-torch-"))
        session.config.stash[_OWN_BASETEMP] = own
    os.environ["TORCHINDUCTOR_CACHE_DIR"] = str(own / "torch_cache")
    try:
        import torch._dynamo  # noqa: F401
    finally:
        os.environ.pop("TORCHINDUCTOR_CACHE_DIR", None)


def pytest_sessionstart(session: pytest.Session) -> None:
    session.config.stash[_STATUS_KEY] = _repo_status()


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    seed = config.getoption("--random-order")
    if seed is None:
        return
    rng = random.Random(seed)
    modules: dict[str, list[pytest.Item]] = {}
    for item in items:
        modules.setdefault(item.nodeid.split("::")[0], []).append(item)
    order = list(modules)
    rng.shuffle(order)
    items[:] = []
    for name in order:
        group = modules[name]
        rng.shuffle(group)
        items.extend(group)


def pytest_report_header(config: pytest.Config) -> str | None:
    seed = config.getoption("--random-order")
    return None if seed is None else f"random order: --random-order {seed}"


def new_repo_entries(before: set[str] | None) -> list[str]:
    """`git status` entries that were not there when the session started."""
    after = _repo_status()
    if before is None or after is None:
        return []
    return sorted(after - before)


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    entries = new_repo_entries(session.config.stash.get(_STATUS_KEY, None))
    if entries:
        reporter = session.config.pluginmanager.get_plugin("terminalreporter")
        lines = ["the tests changed the repository (git status entries new since the start):", *entries]
        if reporter is not None:
            reporter.write_line("\n".join(lines), red=True)
        session.exitstatus = pytest.ExitCode.TESTS_FAILED
    own = session.config.stash.get(_OWN_BASETEMP, None)
    if own is not None:
        shutil.rmtree(own, ignore_errors=True)
    left = new_temp_entries(session.config.stash.get(_TEMP_KEY, set()))
    if left:
        reporter = session.config.pluginmanager.get_plugin("terminalreporter")
        ci = bool(os.environ.get("CI"))
        lines = [
            f"{'' if ci else 'warning: '}new entries in the temp dir {tempfile.gettempdir()} since the start"
            + ("" if ci else " (other processes on this machine count too)")
            + ":",
            *left,
        ]
        if reporter is not None:
            reporter.write_line("\n".join(lines), red=ci, yellow=not ci)
        if ci:
            session.exitstatus = pytest.ExitCode.TESTS_FAILED


@pytest.fixture(scope="session")
def tiny_with_vehicles(tmp_path_factory: pytest.TempPathFactory):
    """``n -> path``: scenarios/tiny.toml with ``n`` vehicles instead of 6 (a run long enough
    to be stopped part-way: tiny's 6 take < 1 s), one file per ``n`` for the session."""
    tiny = ROOT / "scenarios" / "tiny.toml"
    made: dict[int, Path] = {}

    def make(n: int) -> Path:
        if n not in made:
            text = tiny.read_text()
            assert "n_vehicles = 6\n" in text
            path = tmp_path_factory.mktemp("scenario") / f"tiny{n}.toml"
            path.write_text(text.replace("n_vehicles = 6\n", f"n_vehicles = {n}\n"))
            made[n] = path
        return made[n]

    return make
