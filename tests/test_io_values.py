"""cavmerge.io by exact values: the modes, the TOML text, the error messages, which
temporary files and scratch folders are removed and which are kept.

Pure: everything is written under ``tmp_path`` (the scratch-folder tests point
`tempfile` at a folder of their own), nothing into the repository. Part of the mutation
test subset (benchmarks/mutations.py ``TESTS``)."""

from __future__ import annotations

import fnmatch
import math
import os
import platform
import stat
import tempfile
import tomllib
from importlib import metadata
from pathlib import Path

import pytest

from cavmerge import __version__
from cavmerge import io as cio
from cavmerge.errors import ConfigError

DEAD_PID = 99_999_999  # above Linux's largest pid_max (2**22): no such process
UNNAMED = hasattr(os, "O_TMPFILE") and os.path.isdir("/proc/self/fd")  # Linux: atomic_stream's unnamed file


@pytest.fixture
def umask027():
    old = os.umask(0o027)
    try:
        yield
    finally:
        os.umask(old)


def _mode(p: Path) -> int:
    return stat.S_IMODE(p.stat().st_mode)


# ---------------------------------------------------------------- modes
def test_file_mode_follows_the_umask_and_leaves_it(umask027):
    assert cio.file_mode() == 0o640
    assert cio.file_mode() == 0o640  # reading it did not change it
    assert os.umask(0o022) == 0o027
    assert cio.file_mode() == 0o644
    assert os.umask(0o027) == 0o022


def test_every_writer_gives_the_umask_mode(tmp_path, umask027):
    assert _mode(cio.atomic_write(tmp_path / "a.txt", "a")) == 0o640
    assert _mode(cio.atomic_save(lambda p: Path(p).write_text("b"), tmp_path / "b.zip")) == 0o640
    with cio.atomic_stream(tmp_path / "c.csv") as f:
        f.write("c")
        assert f.commit() == tmp_path / "c.csv"
    assert _mode(tmp_path / "c.csv") == 0o640


def test_atomic_save_keeps_the_suffix_and_returns_the_path(tmp_path):
    seen = []
    out = cio.atomic_save(lambda p: (seen.append(Path(p)), Path(p).write_text("x")), str(tmp_path / "m.zip"))
    assert out == tmp_path / "m.zip" and isinstance(out, Path)
    assert seen[0].parent == tmp_path and seen[0].name.startswith(".m.zip.")
    assert seen[0].name.endswith(".tmp.zip")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.zip"]


def test_atomic_write_makes_the_folder_and_writes_newlines_as_given(tmp_path):
    out = cio.atomic_write(str(tmp_path / "a" / "b" / "t.csv"), "x\r\ny\n")
    assert out == tmp_path / "a" / "b" / "t.csv" and isinstance(out, Path)
    assert out.read_bytes() == b"x\r\ny\n"


# ------------------------------------------------------------ the stream
def test_stream_reads_back_before_and_after_the_commit(tmp_path):
    path = tmp_path / "a" / "b" / "steps.csv"
    with cio.atomic_stream(path) as f:
        f.write("a,b\n")
        f.write("1,2\r\n")
        f.flush()
        assert Path(f.data_path).read_bytes() == b"a,b\n1,2\r\n"
        assert not path.exists()
        if UNNAMED:  # no name at all until the commit: nothing in the folder, not even the folder
            assert f.data_path.startswith("/proc/self/fd/") and list(tmp_path.iterdir()) == []
        inode = os.fstat(f._file.fileno()).st_ino
        f.commit()
        assert path.stat().st_ino == inode  # the written file itself, linked into place, not a copy
        assert f.committed and f.data_path == str(path)
    assert path.read_bytes() == b"a,b\n1,2\r\n"
    assert sorted(p.name for p in path.parent.iterdir()) == ["steps.csv"]


def test_stream_without_an_unnamed_file_uses_a_named_temporary(tmp_path, monkeypatch):
    monkeypatch.setattr(cio, "_unnamed_file", lambda folder: None)
    path = tmp_path / "a" / "b" / "steps.csv"
    with cio.atomic_stream(path) as f:
        f.write("x")
        f.flush()
        tmp = Path(f.data_path)
        assert tmp.parent == path.parent and tmp.name.startswith(".steps.csv.") and tmp.name.endswith(".tmp")
        assert tmp.read_text() == "x"
    assert not tmp.exists() and not path.exists()  # left without commit: removed
    with cio.atomic_stream(path) as f:
        f.write("y")
        f.commit()
    assert path.read_text() == "y" and sorted(p.name for p in path.parent.iterdir()) == ["steps.csv"]


@pytest.mark.skipif(not UNNAMED, reason="no O_TMPFILE here")
def test_unnamed_file_lives_on_the_nearest_existing_folder(tmp_path):
    for folder in (tmp_path, tmp_path / "no" / "such"):
        fd = cio._unnamed_file(folder)
        assert fd is not None
        try:
            assert os.readlink(f"/proc/self/fd/{fd}").startswith(str(tmp_path) + "/")
            os.write(fd, b"w")  # opened for writing
        finally:
            os.close(fd)
    assert list(tmp_path.iterdir()) == []
    f = tmp_path / "file"
    f.write_text("")
    assert cio._unnamed_file(f) is None  # a file is no folder


@pytest.mark.skipif(not UNNAMED, reason="no O_TMPFILE here")
def test_commit_retries_a_taken_name_and_copies_where_linking_fails(tmp_path, monkeypatch, umask027):
    names = iter(["aaaa", "bbbb", "cccc"])
    monkeypatch.setattr(cio, "_token", lambda: next(names))
    (tmp_path / ".s.csv.aaaa.tmp").write_text("taken")
    with cio.atomic_stream(tmp_path / "s.csv") as f:
        f.write("linked")
        inode = os.fstat(f._file.fileno()).st_ino
        f.commit()
    assert (tmp_path / "s.csv").stat().st_ino == inode  # linked under the next free name, not copied
    assert (tmp_path / "s.csv").read_text() == "linked"
    assert (tmp_path / ".s.csv.aaaa.tmp").read_text() == "taken"
    assert sorted(p.name for p in tmp_path.iterdir()) == [".s.csv.aaaa.tmp", "s.csv"]
    (tmp_path / ".s.csv.aaaa.tmp").unlink()

    def no_link(*a, **k):
        raise OSError(18, "Invalid cross-device link")

    monkeypatch.setattr(cio.os, "link", no_link)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "no-such-tmp"))  # the copy goes beside the target
    made = []
    mkstemp = tempfile.mkstemp
    monkeypatch.setattr(tempfile, "mkstemp", lambda **k: made.append(mkstemp(**k)) or made[-1])
    with cio.atomic_stream(tmp_path / "t.csv") as f:
        f.write("copied")
        f.commit()
    # a name remove_stale_temporaries would find, had the copy been killed
    assert len(made) == 1 and fnmatch.fnmatch(Path(made[0][1]).name, ".t.csv.*.tmp")
    assert Path(made[0][1]).parent == tmp_path
    assert (tmp_path / "t.csv").read_text() == "copied" and _mode(tmp_path / "t.csv") == 0o640
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.csv", "t.csv"]


# ------------------------------------------------------ stale temporaries
def test_remove_stale_temporaries_removes_only_hidden_tmp_files(tmp_path):
    for name in [".a.csv.x1.tmp", ".m.zip.x2.tmp.zip", "a.csv", "keep.tmp", ".hidden"]:
        (tmp_path / name).write_text("")
    (tmp_path / ".d.x.tmp").mkdir()
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / ".b.csv.x3.tmp").write_text("")
    cio.remove_stale_temporaries(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == [".d.x.tmp", ".hidden", "a.csv", "keep.tmp", "sub"]
    assert (tmp_path / "sub" / ".b.csv.x3.tmp").exists()  # not recursive
    cio.remove_stale_temporaries(tmp_path / "missing")  # no folder: nothing to do
    cio.remove_stale_temporaries(tmp_path / "a.csv")  # a file: nothing to do
    assert (tmp_path / "a.csv").exists()


# --------------------------------------------------------------- tables
def test_frame_csv_text_and_read_table(tmp_path):
    df = cio.frame(
        ["id", "ok", "x"], [{"x": 0.1, "ok": True, "id": "A"}, {"x": math.nan, "ok": False, "id": ""}]
    )
    assert list(df.columns) == ["id", "ok", "x"] and str(df["ok"].dtype) == "int64"
    assert cio.csv_text(df) == "id,ok,x\nA,1,0.1\n,0,nan\n"
    assert cio.csv_text(df, header=False) == "A,1,0.1\n,0,nan\n"
    assert cio.csv_text(cio.frame(["a", "b"], [{"a": 1.0, "b": 2}])) == "a,b\n1.0,2\n"
    empty = cio.frame(["a", "b"], [])
    assert list(empty.columns) == ["a", "b"] and len(empty) == 0
    assert [str(t) for t in empty.dtypes] == ["object", "object"]
    assert cio.csv_text(empty) == "a,b\n"
    p = tmp_path / "t.csv"
    p.write_text("id,x,n\nA,nan,1\n,2.5,\n")
    back = cio.read_table(p)
    assert list(back["id"]) == ["A", ""] and math.isnan(back["x"][0]) and back["x"][1] == 2.5
    assert list(back["n"]) == ["1", ""]  # an empty field stays "", not NaN


# ----------------------------------------------------------------- TOML
def test_toml_text_by_exact_text():
    resolved = {
        "name": 'q"é',
        "n": 3,
        "on": True,
        "off": False,
        "f": 0.1,
        "big": 1e300,
        "nan": math.nan,
        "pinf": math.inf,
        "ninf": -math.inf,
        "skip": None,
        "xs": [1, 2.5, "a", True],
        "tu": (0,),
        "empty": [],
        "sub": {"k": -2, "deep": {"z": "w"}, "none": None},
        "after": {},
    }
    text = cio.toml_text(resolved)
    assert text == (
        'name = "q\\"é"\n'
        "n = 3\n"
        "on = true\n"
        "off = false\n"
        "f = 0.1\n"
        "big = 1e+300\n"
        "nan = nan\n"
        "pinf = inf\n"
        "ninf = -inf\n"
        'xs = [1, 2.5, "a", true]\n'
        "tu = [0]\n"
        "empty = []\n"
        "\n"
        "[sub]\n"
        "k = -2\n"
        "\n"
        "[sub.deep]\n"
        'z = "w"\n'
        "\n"
        "[after]\n"
    )
    back = tomllib.loads(text)
    assert back["sub"]["deep"] == {"z": "w"} and back["name"] == 'q"é' and math.isnan(back["nan"])


def test_toml_text_refuses_what_toml_cannot_hold():
    with pytest.raises(TypeError) as e:
        cio.toml_text({"a": {"b": [1, object]}})
    assert str(e.value) == "a.b: cannot write type <class 'object'> as TOML"
    with pytest.raises(TypeError) as e:
        cio.toml_text({"c": {1, 2}})
    assert str(e.value) == "c: cannot write set {1, 2} as TOML"


def test_read_toml_values_and_errors(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text('a = 1\n[t]\nb = "é"\n', encoding="utf-8")
    assert cio.read_toml(p, "scenario file") == {"a": 1, "t": {"b": "é"}}
    assert cio.read_toml_text(str(p), "scenario file") == ({"a": 1, "t": {"b": "é"}}, 'a = 1\n[t]\nb = "é"\n')
    with pytest.raises(ConfigError) as e:
        cio.read_toml(tmp_path, "scenario file")
    assert str(e.value) == f"scenario file {tmp_path} is a folder; give a TOML file"
    with pytest.raises(ConfigError) as e:
        cio.read_toml(tmp_path / "none.toml", "sweep file")
    assert str(e.value) == f"sweep file not found: {tmp_path / 'none.toml'}"
    bad = tmp_path / "bad.toml"
    bad.write_text("a = \n")
    with pytest.raises(ConfigError) as e:
        cio.read_toml(bad, "scenario file")
    with pytest.raises(tomllib.TOMLDecodeError) as why:
        tomllib.loads("a = \n")
    assert str(e.value) == f"{bad}: not valid TOML: {str(why.value).splitlines()[0]}"
    assert "\n" not in str(e.value)
    assert e.value.__cause__ is None and e.value.__suppress_context__
    latin = tmp_path / "latin.toml"
    latin.write_bytes(b'a = "\xe9"\n')
    with pytest.raises(ConfigError) as e:
        cio.read_toml(latin, "scenario file")
    assert str(e.value).startswith(f"{latin}: not valid TOML: ")


def test_read_toml_unreadable_file(tmp_path, monkeypatch):
    p = tmp_path / "s.toml"
    p.write_text("a = 1\n")

    def denied(self, *a, **k):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(Path, "read_text", denied)  # (root reads a mode-000 file)
    with pytest.raises(ConfigError) as e:
        cio.read_toml(p, "scenario file")
    assert str(e.value) == f"scenario file {p} cannot be read: Permission denied"
    assert e.value.__cause__ is None and e.value.__suppress_context__


# --------------------------------------------------------- output folder
def test_check_output_dir_accepts_a_new_or_existing_folder_and_leaves_no_probe(tmp_path):
    assert cio.check_output_dir(tmp_path) == tmp_path
    out = cio.check_output_dir(str(tmp_path / "a" / "b"))
    assert out == tmp_path / "a" / "b" and isinstance(out, Path)
    assert list(tmp_path.iterdir()) == []  # nothing made, the probe removed


def test_check_output_dir_messages(tmp_path):
    f = tmp_path / "f"
    f.write_text("")
    with pytest.raises(ConfigError) as e:
        cio.check_output_dir(f)
    assert str(e.value) == f"--out {f}: exists and is not a folder"
    with pytest.raises(ConfigError) as e:
        cio.check_output_dir(f / "x" / "y", flag="--dir")
    assert str(e.value) == f"--dir {f / 'x' / 'y'}: {f} is a file, not a folder"
    assert e.value.__cause__ is None


def test_check_output_dir_refuses_a_folder_it_cannot_write_in(tmp_path, monkeypatch):
    seen = []

    def denied(*a, **k):
        seen.append((k.get("prefix"), k.get("dir")))
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(tempfile, "mkstemp", denied)  # (root writes in a mode-500 folder)
    with pytest.raises(ConfigError) as e:
        cio.check_output_dir(tmp_path / "new" / "x", flag="--out-dir")
    assert (
        str(e.value) == f"--out-dir {tmp_path / 'new' / 'x'}: cannot write in {tmp_path} (Permission denied)"
    )
    assert e.value.__cause__ is None and e.value.__suppress_context__
    assert seen == [(".cavmerge-probe-", tmp_path)]  # a hidden probe in the nearest existing folder
    monkeypatch.setattr(tempfile, "mkstemp", lambda *a, **k: (_ for _ in ()).throw(OSError("odd")))
    with pytest.raises(ConfigError) as e:
        cio.check_output_dir(tmp_path)
    assert str(e.value) == f"--out {tmp_path}: cannot write in {tmp_path} (odd)"


# ------------------------------------------------------- scratch folders
def test_temporary_dir_removes_only_dead_processes_scratch(tmp_path, monkeypatch):
    base = tmp_path / "tmp"
    base.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(base))
    me = os.getpid()
    gone = [f"cavmerge_run_{DEAD_PID}-abc", f"cavmerge_sweep_{DEAD_PID}-x"]
    kept = [
        f"cavmerge_run_{me}-mine",  # this process
        "cavmerge_run_1-init",  # a live process (another user's, to a normal user)
        f"cavmerge_Run_{DEAD_PID}-a",  # not the pattern: upper case
        f"cavmerge_run_{DEAD_PID}x-a",  # not the pattern: no dash after the pid
        f"cavmerge__{DEAD_PID}-a",  # not the pattern: no word
        f"xcavmerge_run_{DEAD_PID}-a",
        f"other_run_{DEAD_PID}-a",
    ]
    for name in gone + kept:
        (base / name).mkdir()
        (base / name / "f").write_text("")
    (base / f"cavmerge_run_{DEAD_PID}-file").write_text("")  # a file, not a folder: kept
    (tmp_path / "target").mkdir()
    (base / f"cavmerge_run_{DEAD_PID}-link").symlink_to(tmp_path / "target")  # rmtree refuses it: ignored
    kept.append(f"cavmerge_run_{DEAD_PID}-link")
    with cio.temporary_dir("cavmerge_test_") as d:
        assert Path(d).parent == base and Path(d).name.startswith(f"cavmerge_test_{me}-")
        left = sorted(p.name for p in base.iterdir())
        assert left == sorted([*kept, f"cavmerge_run_{DEAD_PID}-file", Path(d).name])


def test_process_alive():
    assert cio._process_alive(os.getpid())
    assert cio._process_alive(1)  # init: alive (PermissionError to a normal user)
    assert not cio._process_alive(DEAD_PID)


def test_process_alive_when_kill_cannot_tell(monkeypatch):
    def kill(pid, sig, err):
        raise err

    for err, alive in [
        (PermissionError(1, "x"), True),
        (OSError(22, "x"), True),
        (ProcessLookupError(3, "x"), False),
    ]:
        monkeypatch.setattr(cio.os, "kill", lambda pid, sig, e=err: kill(pid, sig, e))
        assert cio._process_alive(12345) is alive
    calls = []
    monkeypatch.setattr(cio.os, "kill", lambda pid, sig: calls.append((pid, sig)))
    assert cio._process_alive(12345) is True
    assert calls == [(12345, 0)]


# ----------------------------------------------------------- provenance
def test_versions_lists_what_is_installed():
    v = cio.versions()
    assert v["cavmerge"] == __version__ and v["python"] == platform.python_version()
    expected = {"cavmerge", "python"}
    for pkg in [
        "eclipse-sumo",
        "libsumo",
        "casadi",
        "numpy",
        "scipy",
        "pandas",
        "torch",
        "stable-baselines3",
    ]:
        try:
            assert v[pkg] == metadata.version(pkg)
            expected.add(pkg)
        except metadata.PackageNotFoundError:
            assert pkg not in v
    assert set(v) == expected
    assert list(v)[:2] == ["cavmerge", "python"]


def test_versions_goes_on_past_a_missing_library(monkeypatch):
    def version(pkg):
        if pkg == "eclipse-sumo":
            raise metadata.PackageNotFoundError(pkg)
        return "1.0"

    monkeypatch.setattr(metadata, "version", version)  # versions() imports it when called
    v = cio.versions()
    assert list(v) == [
        "cavmerge", "python", "libsumo", "casadi", "numpy", "scipy", "pandas", "torch", "stable-baselines3"
    ]  # fmt: skip
    assert {v[k] for k in list(v)[2:]} == {"1.0"}


def test_rows_csv_text_is_frame_csv_text_byte_for_byte():
    """The run's writer without pandas (`io.rows_csv_text`) gives the bytes of pandas' (`csv_text`
    of `frame`) for every column kind: ints, floats over the whole exponent range (NaN, ±0, ±inf,
    ints among them), ints with None (floats), booleans (NumPy's too), strings that need quoting,
    strings with None, NumPy scalars, a missing column, a mix left to pandas, no rows."""
    import numpy as np

    rng = np.random.default_rng(28)
    n = 400
    special = [0.0, -0.0, 1e16, 9999999999999998.0, 1e-4, 9.999e-5, math.inf, -math.inf, 0.1 + 0.2, 5e-324]
    floats = [
        *special,
        *(rng.standard_normal(n - len(special)) * 10.0 ** rng.integers(-30, 30, n - len(special))),
    ]
    rows = [
        {
            "i": k - 200,
            "f": float(x),
            "f_nan": math.nan if k % 7 == 0 else float(x),
            "f_int": k if k % 2 else float(x),  # ints among floats: 3 -> 3.0
            "i_none": None if k % 5 == 0 else k,
            "b": bool(k % 2) if k % 3 else np.bool_(k % 2),
            "s": ("a,b", 'q"uote', "", "line\nbreak", "plain")[k % 5],
            "s_none": None if k % 4 == 0 else f"v{k}",
            "np_f": np.float64(x),
            "np_i": np.int64(k),
            "mixed": True if k % 2 else None,  # left to pandas
            "none": None,
        }
        for k, x in enumerate(floats)
    ]
    columns = [*rows[0], "missing"]
    assert cio.rows_csv_text(columns, rows) == cio.csv_text(cio.frame(columns, rows))
    for c in columns:  # each column alone: no other column's fallback hides it
        assert cio.rows_csv_text([c], rows) == cio.csv_text(cio.frame([c], rows)), c
    assert cio.rows_csv_text(columns, []) == cio.csv_text(cio.frame(columns, []))
