"""Another git revision's tree for the benchmarks' ``--against REV`` (run_paper.py,
train_throughput.py): a temporary worktree of it, and a child process that runs on it."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def git(*args: str, cwd: Path = ROOT) -> str:
    return subprocess.run(["git", *args], cwd=cwd, check=True, capture_output=True, text=True).stdout.strip()


@contextmanager
def worktree(rev: str) -> Iterator[tuple[Path, str]]:
    """(the tree, its commit) of ``rev`` in a temporary git worktree, removed afterwards."""
    commit = git("rev-parse", "--verify", f"{rev}^{{commit}}")
    tmp = Path(tempfile.mkdtemp(prefix="cavmerge_against_"))
    tree = tmp / "tree"
    try:
        git("worktree", "add", "--detach", str(tree), commit)
        yield tree, commit
    finally:
        if tree.exists():
            subprocess.run(["git", "worktree", "remove", "--force", str(tree)], cwd=ROOT, capture_output=True)
        shutil.rmtree(tmp, ignore_errors=True)


def child_json(args: Sequence[str], tree: Path, what: str) -> dict:
    """Run ``python ARGS`` with ``tree``'s cavmerge first on the path; its last stdout line
    (JSON, with the ``cavmerge`` package it imported, checked to be ``tree``'s)."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    proc = subprocess.run([sys.executable, *args], env=env, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"{what} on {tree} failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    rec = json.loads(proc.stdout.strip().splitlines()[-1])
    if Path(rec["cavmerge"]) != (tree / "cavmerge").resolve():
        raise SystemExit(f"the {what} on {tree} imported cavmerge from {rec['cavmerge']}")
    return rec
