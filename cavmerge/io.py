"""Files in and out: the one atomic writer, the one TOML reader and writer, provenance.

Every file cavmerge writes goes through `atomic_write` (text), `atomic_stream` (text
written as the work goes, e.g. a run's steps.csv) or `atomic_save` (a library's own
``save(path)``): the data goes to a temporary file in the target's folder and is renamed
into place, so a reader (or a run killed half way) never sees half a file. The file gets
the mode the user's umask gives a new file (``0666 & ~umask``, the mode ``open()`` would
give it), not `tempfile.mkstemp`'s private ``0600``: results on a shared machine or
cluster are readable by whoever the user lets read their files.

`read_toml` is the one TOML reader (a missing or unparsable file is a one-line
`ConfigError`), `toml_text` the one writer (of a resolved config: tables, numbers,
strings, booleans, lists). `versions` and `git_commit` record what produced a result.

This module imports nothing of cavmerge but `errors` and the version string, so every
layer may use it.
"""

from __future__ import annotations

import csv
import ctypes
import errno
import fnmatch
import io as io_module
import json
import math
import os
import re
import shutil
import subprocess
import sys
import tempfile
import threading
import tomllib
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

from cavmerge.errors import ConfigError
from cavmerge.version import __version__

if TYPE_CHECKING:
    import pandas as pd

_UMASK_LOCK = threading.Lock()


def file_mode() -> int:
    """The mode a new file gets under this process's umask (``0666 & ~umask``)."""
    with _UMASK_LOCK:  # os.umask can only be read by setting it
        mask = os.umask(0o022)
        os.umask(mask)
    return 0o666 & ~mask


@contextmanager
def _temporary_beside(path: Path, suffix: str = "") -> Iterator[Path]:
    """A fresh temporary name in ``path``'s folder (``.NAME.XXXX.tmpSUFFIX``), removed
    unless renamed away."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=f".tmp{suffix}", dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
    finally:
        Path(tmp).unlink(missing_ok=True)


class AtomicStream:
    """A text file written piece by piece, that appears under its name only at `commit`
    (`atomic_stream`). Where the system allows it (Linux: ``O_TMPFILE``), the file has no
    name at all until then, so a process killed meanwhile leaves nothing behind; elsewhere
    it is a temporary file in the target's folder (``.NAME.XXXX.tmp``)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.committed = False
        fd = _unnamed_file(path.parent)
        if fd is not None:
            self.tmp: Path | None = None
        else:
            path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
            self.tmp = Path(tmp)
        self._file: TextIO = os.fdopen(fd, "w", encoding="utf-8", newline="")

    @property
    def data_path(self) -> str:
        """A path to read what was written so far (after `flush`)."""
        if self.committed:
            return str(self.path)
        return str(self.tmp) if self.tmp is not None else f"/proc/self/fd/{self._file.fileno()}"

    def write(self, text: str) -> None:
        self._file.write(text)

    def flush(self) -> None:
        self._file.flush()

    def commit(self) -> Path:
        """Sync the file, give it the umask's mode and put it in place as ``path``."""
        self._file.flush()
        os.fsync(self._file.fileno())
        os.fchmod(self._file.fileno(), file_mode())
        if self.tmp is None:  # give the unnamed file a temporary name, then rename it
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.tmp = self._name_beside()
        os.replace(self.tmp, self.path)
        self.committed = True
        return self.path

    def _name_beside(self) -> Path:
        """A temporary name in the target's folder for the unnamed file: a hard link
        (``linkat`` through /proc, following the link), or a copy where linking fails."""
        folder = os.open(self.path.parent, os.O_RDONLY | os.O_DIRECTORY)
        try:
            while True:
                name = f".{self.path.name}.{_token()}.tmp"
                try:  # a dir fd makes os.link call linkat(AT_SYMLINK_FOLLOW); link() would not follow
                    os.link(self.data_path, name, dst_dir_fd=folder, follow_symlinks=True)
                except FileExistsError:
                    continue
                except OSError:
                    break
                return self.path.parent / name
        finally:
            os.close(folder)
        fd, tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=".tmp", dir=self.path.parent)
        with open(fd, "wb") as dst, open(self.data_path, "rb") as src:
            shutil.copyfileobj(src, dst)
            dst.flush()
            os.fsync(dst.fileno())
        os.chmod(tmp, file_mode())
        return Path(tmp)

    def close(self) -> None:
        """Close the file; without `commit`, remove it (an unnamed one is gone with it)."""
        self._file.close()
        if not self.committed and self.tmp is not None:
            self.tmp.unlink(missing_ok=True)


def _unnamed_file(folder: Path) -> int | None:
    """A file descriptor of a new file without a name (Linux ``O_TMPFILE``) on the file
    system of ``folder`` (or of its nearest existing ancestor: ``folder`` is made only at
    the commit), or None where that is not available."""
    flag = getattr(os, "O_TMPFILE", None)
    if flag is None or not os.path.isdir("/proc/self/fd"):  # the commit links it through /proc
        return None
    where = folder
    while not where.exists() and where.parent != where:
        where = where.parent
    try:
        return os.open(where, flag | os.O_WRONLY, 0o666)
    except OSError:  # the file system does not support it (or `where` is no folder)
        return None


@contextmanager
def atomic_stream(path: str | Path) -> Iterator[AtomicStream]:
    """A file that is written as the work goes (``write``, UTF-8, newlines as given) and
    appears as ``path`` only at ``commit``, complete. Leaving the block without ``commit``
    (an exception, a Ctrl-C) removes what was written; so does a kill, where the file has
    no name until the commit (Linux), else `remove_stale_temporaries` of the next run."""
    stream = AtomicStream(Path(path))
    try:
        yield stream
    finally:
        stream.close()


def atomic_write(path: str | Path, text: str) -> Path:
    """Write ``text`` (UTF-8, newlines as given) to ``path`` through a temporary file in the
    same folder and a rename; the file's mode follows the umask. Returns ``path``."""
    path = Path(path)
    with _temporary_beside(path) as tmp:
        with open(tmp, "w", encoding="utf-8", newline="") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, file_mode())
        os.replace(tmp, path)
    return path


def atomic_save(save: Callable[[Path], None], path: str | Path) -> Path:
    """``save(tmp)`` (a library's own writer, e.g. SB3's ``model.save``), then rename ``tmp``
    to ``path``; the file's mode follows the umask. Returns ``path``.

    ``tmp`` keeps ``path``'s suffix: some writers append one when it is missing."""
    path = Path(path)
    with _temporary_beside(path, path.suffix) as tmp:
        save(tmp)
        os.chmod(tmp, file_mode())
        os.replace(tmp, path)
    return path


def remove_stale_temporaries(folder: Path) -> None:
    """Remove the temporary files `atomic_write` leaves behind when a process is killed."""
    if folder.is_dir():
        for tmp in folder.glob(".*.tmp*"):
            if tmp.is_file():
                tmp.unlink(missing_ok=True)


# ------------------------------------------------------------------- CSV tables
# pandas is imported inside these functions: the modules that only write text stay light
def frame(columns: Sequence[str], rows: Sequence[dict[str, Any]]) -> pd.DataFrame:
    """A table of ``rows`` with exactly ``columns`` (in that order); booleans become 0/1
    integers, as the CSV holds them."""
    import pandas as pd

    df = pd.DataFrame.from_records(list(rows), columns=list(columns)) if rows else empty_frame(columns)
    flags = [c for c in df.columns if df[c].dtype == bool]
    return df.astype(dict.fromkeys(flags, "int64")) if flags else df


def empty_frame(columns: Sequence[str]) -> pd.DataFrame:
    import pandas as pd

    return pd.DataFrame({c: pd.Series(dtype=object) for c in columns})


def csv_text(df: pd.DataFrame, header: bool = True) -> str:
    """The CSV text of a table: a header line (unless ``header=False``), ``\\n`` line ends,
    floats as their shortest round-trip text (Python's ``repr``), ``nan`` for NaN, no index."""
    return df.to_csv(index=False, header=header, lineterminator="\n", na_rep="nan")


def rows_csv_text(columns: Sequence[str], rows: Sequence[dict[str, Any]]) -> str:
    """``csv_text(frame(columns, rows))`` without pandas, the same bytes: each column typed as
    pandas types it -- booleans only: ``1``/``0``; integers only: ints; integers and floats
    (NaN or None among them): floats, shortest round-trip text (``1`` -> ``1.0``), ``nan``;
    strings (None among them): as they are, ``nan`` for None. A column of any other mix
    (booleans with None, strings with numbers) goes through pandas, as before. tests/
    test_io_values.py compares the two on such tables."""
    names = list(columns)
    cols = [[row.get(c) for row in rows] for c in names]
    cells = [_column_cells(col) for col in cols]
    if any(c is None for c in cells):
        return csv_text(frame(columns, rows))
    out = io_module.StringIO()
    writer = csv.writer(out, lineterminator="\n")  # QUOTE_MINIMAL, as pandas' writer
    writer.writerow(names)
    writer.writerows(zip(*cells, strict=True))
    return out.getvalue()


def _column_cells(values: list[Any]) -> list[str] | None:
    """The CSV fields of one column as pandas writes it, or None for a mix `rows_csv_text`
    leaves to pandas."""
    kinds = {_kind(v) for v in values}
    if kinds == {"b"}:
        return ["1" if v else "0" for v in values]
    if kinds == {"i"}:
        return [str(int(v)) for v in values]
    if kinds <= {"i", "f", "null"}:
        return ["nan" if v is None or math.isnan(v) else repr(float(v)) for v in values]
    if kinds <= {"s", "null"}:
        return ["nan" if v is None else v for v in values]
    return None


def _kind(v: Any) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool) or type(v).__name__ in ("bool", "bool_"):  # numpy.bool too (no NumPy import)
        return "b"
    if isinstance(v, int) or (type(v).__module__ == "numpy" and type(v).__name__.startswith(("int", "uint"))):
        return "i"
    if isinstance(v, float):  # numpy.float64 is a float
        return "f"
    return "s" if isinstance(v, str) else "other"


def read_table(path: str | Path) -> pd.DataFrame:
    """A CSV written by cavmerge as a DataFrame: ``nan`` is NaN, an empty field stays ``""``
    (ids such as ``ip_id`` are empty when there is none), numbers are parsed."""
    import pandas as pd

    return pd.read_csv(path, keep_default_na=False, na_values=["nan"])


# ------------------------------------------------------------------------ TOML
def read_toml(path: str | Path, what: str) -> dict[str, Any]:
    """The mapping in a TOML file; a missing or unparsable file is a one-line `ConfigError`
    (``what`` names the file's role, e.g. ``"scenario file"``)."""
    return read_toml_text(path, what)[0]


def read_toml_text(path: str | Path, what: str) -> tuple[dict[str, Any], str]:
    """`read_toml`, and the text the mapping was parsed from (the file is read once)."""
    p = Path(path)
    if p.is_dir():
        raise ConfigError(f"{what} {p} is a folder; give a TOML file")
    if not p.is_file():
        raise ConfigError(f"{what} not found: {p}")
    try:
        text = p.read_text(encoding="utf-8")
        return tomllib.loads(text), text
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{p}: not valid TOML: {str(exc).splitlines()[0]}") from None
    except OSError as exc:
        raise ConfigError(f"{what} {p} cannot be read: {exc.strerror or exc}") from None


def _toml_value(v: Any, where: str) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)  # a JSON string is a valid TOML basic string
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x, where) for x in v) + "]"
    raise TypeError(f"{where}: cannot write {type(v).__name__} {v!r} as TOML")


def toml_text(resolved: dict[str, Any]) -> str:
    """A TOML text of a nested mapping (e.g. `Scenario.resolved`); ``None`` values are left out."""
    lines: list[str] = []

    def table(d: dict[str, Any], prefix: str) -> None:
        subs = []
        for k, v in d.items():
            if v is None:
                continue
            if isinstance(v, dict):
                subs.append((k, v))
            else:
                lines.append(f"{k} = {_toml_value(v, prefix + k)}")
        for k, v in subs:
            lines.append("")
            lines.append(f"[{prefix}{k}]")
            table(v, f"{prefix}{k}.")

    table(resolved, "")
    return "\n".join(lines) + "\n"


def _token() -> str:
    """8 random hex digits: a scratch name's unique part."""
    return os.urandom(4).hex()


# ------------------------------------------------------------------ provenance
def versions() -> dict[str, str]:
    """Versions of cavmerge, Python and the libraries a result depends on (where installed)."""
    import platform  # here: with importlib.metadata ~30 ms of every CLI start (`cavmerge check`)
    from importlib import metadata

    out = {"cavmerge": __version__, "python": platform.python_version()}
    for pkg in (
        "eclipse-sumo",
        "libsumo",
        "casadi",
        "numpy",
        "scipy",
        "pandas",
        "torch",
        "stable-baselines3",
    ):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            continue
    return out


def git_commit() -> str:
    """Commit of the package's checkout (``+dirty`` if modified), or '' outside git."""
    here = Path(__file__).resolve().parent
    try:
        sha = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, check=True, timeout=10
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=here, capture_output=True, text=True, check=True, timeout=10,
        ).stdout.strip()  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return ""
    return sha + ("+dirty" if dirty else "")


def check_output_dir(path: str | Path, flag: str = "--out") -> Path:
    """Refuse, before any work, an output folder that cannot be written: an empty path
    (``--out ""``: it would be the working directory), one that is a file, lies under a
    file, or whose nearest existing folder is not writable (probed with a real temporary
    file, so read-only mounts and ACLs count too). Returns ``path``."""
    if not str(path).strip():
        raise ConfigError(f"{flag} {str(path)!r}: an empty path; give a folder")
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"{flag} {out}: exists and is not a folder")
    probe_dir = out
    while not probe_dir.exists():
        parent = probe_dir.parent
        if parent == probe_dir:
            break
        probe_dir = parent
    if probe_dir.exists() and not probe_dir.is_dir():
        raise ConfigError(f"{flag} {out}: {probe_dir} is a file, not a folder")
    try:
        fd, tmp = tempfile.mkstemp(prefix=".cavmerge-probe-", dir=probe_dir)
    except OSError as exc:
        raise ConfigError(f"{flag} {out}: {_why_not_writable(probe_dir, exc)}") from None
    os.close(fd)
    os.unlink(tmp)
    return out


def _why_not_writable(folder: Path, exc: OSError) -> str:
    """Why no file can be made in the existing ``folder`` (``exc``: the probe's error), in
    words that name the real cause: the errno alone misleads on virtual file systems (a
    new file in /proc fails with ENOENT, "No such file or directory", for a folder that
    exists); elsewhere it is said as it is (``cannot write in X (Permission denied)``)."""
    fstype = _fs_type(folder)
    if fstype in _VIRTUAL_FS:
        return f"{folder} is on a {fstype} file system (the kernel's): no files can be written there"
    if exc.errno == errno.ENOENT and folder.is_dir():
        return f"{folder} does not accept new files ({fstype or 'unknown'} file system)"
    return f"cannot write in {folder} ({exc.strerror or exc})"


_VIRTUAL_FS = {"proc", "sysfs", "cgroup", "cgroup2", "debugfs", "securityfs", "configfs", "pstore", "bpf"}


def _fs_type(folder: Path) -> str:
    """The file system type of ``folder`` (its longest mount point in /proc/self/mounts),
    or '' where that cannot be read."""
    try:
        where = folder.resolve()
        best, kind = "", ""
        with open("/proc/self/mounts", encoding="utf-8", errors="replace") as f:
            for line in f:
                fields = line.split()
                if len(fields) < 3:
                    continue
                point = fields[1].replace("\\040", " ")
                inside = where == Path(point) or Path(point) in where.parents
                if inside and len(point) >= len(best):
                    best, kind = point, fields[2]
        return kind
    except OSError:
        return ""


# --------------------------------------------------------------- run folders
# a run folder's own files (glob patterns): what a new run there replaces, or drops if it
# does not write it; anything else in the folder (e.g. cavmerge plot's PNGs) is kept
RUN_FILES = ("run.json", "scenario.toml", "vehicles.csv", "summary.csv", "steps.csv", "sumo_*.xml")
_STAGE = re.compile(r"^\.(?P<name>.+)\.cavmerge-(?P<kind>new|old)-(?P<pid>\d+)-[0-9a-f]+$")


def is_run_folder(folder: Path) -> bool:
    """Whether ``folder`` is empty or a cavmerge run folder: its ``run.json`` is a run's
    (a JSON object with ``scenario`` and ``controller``), or every entry is a run's file
    (a run folder whose run.json is not written yet) or a temporary of one."""
    entries = [e for e in folder.iterdir() if not _is_temporary(e.name)]
    if not entries:
        return True
    marker = folder / "run.json"
    if marker.is_file():
        try:
            meta = json.loads(marker.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            meta = None
        if isinstance(meta, dict) and "scenario" in meta and "controller" in meta:
            return True
    return all(e.is_file() and _is_own(e.name, RUN_FILES) for e in entries)


def _is_own(name: str, own: Sequence[str]) -> bool:
    return any(fnmatch.fnmatchcase(name, pattern) for pattern in own)


def _is_temporary(name: str) -> bool:
    return name.startswith(".") and ".tmp" in name


def check_run_dir(path: str | Path, flag: str = "--out") -> Path:
    """`check_output_dir`, and a run folder must be a folder of its own: not the working
    directory (nor a folder holding it), and, if it exists and is not empty, a cavmerge run
    folder (`is_run_folder`), whose run a new run replaces (`replace_folder`). Returns it."""
    out = check_output_dir(path, flag)
    here = Path.cwd().resolve()
    where = out.resolve()
    if where == here:
        raise ConfigError(
            f"{flag} {str(path)!r}: the working directory; a run folder must be a folder of its own "
            "(e.g. results/NAME)"
        )
    if where in here.parents:
        raise ConfigError(f"{flag} {out}: holds the working directory; give a folder of its own")
    if out.is_dir() and not is_run_folder(out):
        raise ConfigError(
            f"{flag} {out}: a folder that is not empty and holds no cavmerge run (no run.json); "
            "give a new or empty folder, or an earlier run's folder to replace"
        )
    return out


def _real(out: Path) -> Path:
    """``out``, or the folder it links to: a run replaces the folder, not the link."""
    return out.resolve() if out.is_symlink() else out


def stage_path(out: Path) -> Path:
    """The name of a new folder beside ``out`` (hidden, with this process's id) in which a
    run writes its files before `replace_folder` puts it in ``out``'s place."""
    out = _real(out)
    return out.parent / f".{out.name}.cavmerge-new-{os.getpid()}-{_token()}"


def recover_stale_stages(out: Path) -> None:
    """Tidy up after a process killed while it replaced ``out`` (`replace_folder`): a
    stage of a dead process is removed; an earlier run it had moved aside (where the
    system has no atomic exchange) is put back if ``out`` is missing, else removed."""
    out = _real(out)
    parent = out.parent
    if not parent.is_dir():
        return
    for entry in parent.glob(f".{glob_escape(out.name)}.cavmerge-*"):
        m = _STAGE.match(entry.name)
        if not m or m["name"] != out.name or _process_alive(int(m["pid"])):
            continue
        if m["kind"] == "old" and not out.exists():
            os.rename(entry, out)
        else:
            shutil.rmtree(entry, ignore_errors=True)


def glob_escape(name: str) -> str:
    """``name`` with the glob pattern characters made literal."""
    return re.sub(r"([*?\[])", r"[\1]", name)


def replace_folder(stage: Path, out: Path, own: Sequence[str] = RUN_FILES) -> None:
    """Put the complete folder ``stage`` in ``out``'s place, atomically: where ``out``
    exists, the two are exchanged in one step (Linux ``renameat2(RENAME_EXCHANGE)``) and
    the earlier folder, now under the stage's name, is removed; a kill at any moment
    leaves either the earlier folder or the new one as ``out``, never neither or half of
    one. The entries of the earlier folder that are not the run's own files (``own``, glob
    patterns: e.g. the PNGs of ``cavmerge plot``) are carried over, as hard links, first.
    Where ``out`` is a symbolic link to a folder, that folder is replaced (the link stays)."""
    out = _real(out)
    _fsync_dir(stage)
    if not out.exists():
        os.rename(stage, out)
        _fsync_dir(out.parent)
        return
    for entry in out.iterdir():
        if _is_own(entry.name, own) or _is_temporary(entry.name) or (stage / entry.name).exists():
            continue
        if entry.is_dir() and not entry.is_symlink():
            shutil.copytree(entry, stage / entry.name, symlinks=True, copy_function=_link_or_copy)
        else:
            _link_or_copy(entry, stage / entry.name)
    if _exchange(stage, out):
        shutil.rmtree(stage, ignore_errors=True)  # the earlier folder, under the stage's name now
    else:
        aside = out.parent / f".{out.name}.cavmerge-old-{os.getpid()}-{_token()}"
        os.rename(out, aside)  # a kill between the two renames: `recover_stale_stages` puts it back
        os.rename(stage, out)
        shutil.rmtree(aside, ignore_errors=True)
    _fsync_dir(out.parent)


def _link_or_copy(src: str | Path, dst: str | Path) -> None:
    try:
        os.link(src, dst, follow_symlinks=False)
    except OSError:
        shutil.copy2(src, dst, follow_symlinks=False)


def _exchange(a: Path, b: Path) -> bool:
    """Exchange the paths ``a`` and ``b`` atomically; False where the system cannot."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        renameat2 = ctypes.CDLL(None, use_errno=True).renameat2
    except (OSError, AttributeError):  # glibc < 2.28, musl without it
        return False
    at_fdcwd, rename_exchange = -100, 2
    if renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.EOPNOTSUPP):  # kernel or file system without it
        return False
    raise OSError(err, os.strerror(err), str(b))


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextmanager
def scratch_env_dir(variable: str, prefix: str) -> Iterator[None]:
    """Inside the block the environment variable ``variable`` names a scratch folder of
    this process (`temporary_dir`, removed at the end; a killed process's is removed by
    the next), unless it is set already: for a library that otherwise leaves a folder in
    the temp dir (torch's compile cache, ``TORCHINDUCTOR_CACHE_DIR``)."""
    if os.environ.get(variable):
        yield
        return
    with temporary_dir(prefix) as folder:
        os.environ[variable] = folder
        try:
            yield
        finally:
            os.environ.pop(variable, None)


def temporary_dir(prefix: str) -> tempfile.TemporaryDirectory[str]:
    """A `tempfile.TemporaryDirectory` named ``<prefix><pid>-XXXX``; first removes the
    scratch folders of this kind (``cavmerge_<word>_<pid>-...``, any prefix) whose process
    is gone (killed with SIGKILL, so it could not clean up), so a killed run's scratch
    does not stay in the temp dir for good."""
    base = Path(tempfile.gettempdir())
    pattern = re.compile(r"^cavmerge_[a-z]+_(\d+)-")
    for entry in base.glob("cavmerge_*"):
        m = pattern.match(entry.name)
        if m and entry.is_dir() and not _process_alive(int(m.group(1))):
            shutil.rmtree(entry, ignore_errors=True)
    return tempfile.TemporaryDirectory(prefix=f"{prefix}{os.getpid()}-")


def _process_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):
        return True  # another user's process, or cannot tell: keep its folder
    return True
