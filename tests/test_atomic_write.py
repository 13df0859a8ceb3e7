"""Atomic writes, tested by making them fail halfway: the old file stays whole, no partial
or temporary file is left. A plain ``open(path, "w")`` fails every test here (it truncates
the old file before the failing write, and needs no rename)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from cavmerge.io import atomic_save, atomic_stream, atomic_write

OLD = "time_s,v_mps\n0.0,1.0\n"
NEW = "time_s,v_mps\n" + "0.2,2.0\n" * 20_000  # larger than one write buffer
UNENCODABLE = NEW + "\ud800"  # a lone surrogate: encoding fails after the first buffers


def _save_write(path: Path, text: str) -> None:
    """`atomic_save` with a library-style writer that writes the temporary path itself."""
    atomic_save(lambda tmp: Path(tmp).write_text(text), path)


def _stream_write(path: Path, text: str) -> None:
    """`atomic_stream` written in pieces, as a run streams its steps.csv."""
    with atomic_stream(path) as f:
        for k in range(0, len(text), 10_000):
            f.write(text[k : k + 10_000])
        f.commit()


# the one text writer every module uses (cavmerge.io), its twin for libraries' own savers, and
# the writer of a file that grows as the work goes
WRITERS = [
    pytest.param(atomic_write, id="atomic_write"),
    pytest.param(_save_write, id="atomic_save"),
    pytest.param(_stream_write, id="atomic_stream"),
]


def _folder_after(path: Path) -> list[str]:
    return sorted(p.name for p in path.parent.iterdir())


@pytest.mark.parametrize("write", WRITERS)
def test_write_replaces_the_file(tmp_path, write):
    path = tmp_path / "steps.csv"
    path.write_text(OLD)
    write(path, NEW)
    assert path.read_text() == NEW
    assert _folder_after(path) == ["steps.csv"]


@pytest.mark.parametrize("write", WRITERS)
def test_a_write_that_fails_halfway_leaves_the_old_file(tmp_path, write):
    path = tmp_path / "steps.csv"
    path.write_text(OLD)
    with pytest.raises(UnicodeEncodeError):
        write(path, UNENCODABLE)
    assert path.read_text() == OLD
    assert _folder_after(path) == ["steps.csv"]  # no partial temporary file


@pytest.mark.parametrize("write", WRITERS)
def test_a_failing_rename_leaves_the_old_file(tmp_path, write, monkeypatch):
    path = tmp_path / "steps.csv"
    path.write_text(OLD)
    calls = []

    def broken_replace(src, dst):
        calls.append((Path(src).parent, Path(dst)))
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", broken_replace)
    with pytest.raises(OSError, match="No space left"):
        write(path, NEW)
    assert calls == [(tmp_path, path)]  # the new text went to a file beside it, then a rename
    assert path.read_text() == OLD
    assert _folder_after(path) == ["steps.csv"]


@pytest.mark.parametrize("write", WRITERS)
def test_a_failing_first_write_creates_no_file(tmp_path, write):
    path = tmp_path / "sub" / "steps.csv"
    with pytest.raises(UnicodeEncodeError):
        write(path, UNENCODABLE)
    # (atomic_stream makes the folder only at the commit: there is none)
    assert not path.exists() and (not path.parent.exists() or list(path.parent.iterdir()) == [])


def test_fsync_failure_leaves_the_old_file(tmp_path, monkeypatch):
    """The data is on disk before the rename: a failing fsync stops the write."""
    path = tmp_path / "steps.csv"
    path.write_text(OLD)

    def broken_fsync(fd):
        raise OSError(5, "Input/output error")

    monkeypatch.setattr(os, "fsync", broken_fsync)
    with pytest.raises(OSError, match="Input/output"):
        atomic_write(path, NEW)
    assert path.read_text() == OLD
    assert _folder_after(path) == ["steps.csv"]
