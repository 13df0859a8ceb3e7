"""Suite-wide checks: the tests leave the repository as they found it, and run in any order.

* Repository guard: `git status` (untracked and ignored files included) is taken when
  the session starts and again when it ends; any entry that appeared -- a rewritten
  committed file, a ``jit_tmp*.c`` of CasADi, a stray output folder -- fails the run
  (exit status 1, the entries listed). Byte-code caches are the only exception.
  Skipped where the tests do not run from a git checkout.
* ``--random-order SEED``: shuffles the modules, and the tests inside each module, with
  ``random.Random(SEED)`` (module-scoped fixtures stay shared), to show that no test
  depends on another's state. docs/testing.md says how it is run.
* Hypothesis: no example database and its folder in the temporary directory (not
  ``./.hypothesis`` in the repository), fixed
  seeds (``derandomize``), so a run is repeatable; no per-example deadline (the first
  CasADi call of a process is slow).
"""

from __future__ import annotations

import os
import random
import shutil
import subprocess
import tempfile
from pathlib import Path

import pytest
from hypothesis import settings
from hypothesis.configuration import set_hypothesis_home_dir

ROOT = Path(__file__).resolve().parents[1]
_IGNORED_PARTS = ("__pycache__/", ".pytest_cache/", ".ruff_cache/")
_STATUS_KEY = pytest.StashKey[set[str] | None]()

set_hypothesis_home_dir(Path(tempfile.gettempdir()) / "cavmerge_hypothesis")  # not ./.hypothesis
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
