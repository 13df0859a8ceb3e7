"""Compiled CasADi solvers, built once per machine: JIT compilation and its disk cache.

JIT-compiling the MPC-CBF's solver takes ~7 s; the compiled Function is saved with
``jit_serialize = "link"``: the ``.casadi`` file links the compiled library, which is
kept in a folder of the same name beside it. The key hashes the serialised problem
itself, the solver options, the CasADi and Python versions and the machine, so any
change of the formulation, the settings or the limits gets its own entry and a second
process loads it in well under a second. ``CAVMERGE_JIT_CACHE=0`` turns the cache off;
the folder is ``$CAVMERGE_CACHE_DIR/jit`` or ``~/.cache/cavmerge/jit``. The file is
written with `cavmerge.io.atomic_save`; a corrupt or foreign file (or one whose library
is gone) is ignored, rebuilt and replaced; a read-only home only costs the compilation.

Every other file of a compilation (CasADi writes its C source into the working
directory) goes to a scratch folder of `cavmerge.io.temporary_dir`, removed at once:
nothing (``jit_tmp*.c``, ``cavmerge_jit_*``) is left in the working or the temp directory.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import platform
import shutil
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING

from cavmerge.io import atomic_save, temporary_dir
from cavmerge.lazy import lazy_module

if TYPE_CHECKING:
    import casadi as ca
else:
    ca = lazy_module("casadi")  # loaded at first use: `cavmerge check` never needs it

log = logging.getLogger(__name__)

JIT_KEYS = ("jit", "compiler", "jit_options", "jit_serialize")
SCRATCH_PREFIX = "cavmerge_jit_"


@contextlib.contextmanager
def working_dir(folder: str | Path) -> Iterator[None]:
    """Run inside ``folder`` (CasADi's JIT writes its C source into the working directory)."""
    old = os.getcwd()
    os.chdir(folder)
    try:
        yield
    finally:
        os.chdir(old)


@contextlib.contextmanager
def scratch_dir() -> Iterator[str]:
    """Run inside a fresh scratch folder (`cavmerge.io.temporary_dir`), removed at exit;
    yields its path. A Function compiled in it stays usable: its library is loaded by then."""
    with temporary_dir(SCRATCH_PREFIX) as folder, working_dir(folder):
        yield folder


def has_compiler() -> bool:
    return shutil.which("gcc") is not None or shutil.which("cc") is not None


def jit_options() -> dict:
    """CasADi options that JIT-compile a Function with ``-O3`` (saved linking its library)."""
    return {
        "jit": True,
        "compiler": "shell",
        "jit_options": {"flags": ["-O3"], "verbose": False},
        "jit_serialize": "link",
    }


def cache_path(problem: ca.Function, name: str, opts: dict) -> Path | None:
    """Cache file of this exact problem + solver options + CasADi version, or None if off."""
    if os.environ.get("CAVMERGE_JIT_CACHE", "1") == "0":
        return None
    h = hashlib.sha256()
    h.update(problem.serialize().encode())
    h.update(repr(sorted((k, repr(v)) for k, v in opts.items())).encode())
    h.update(f"{ca.__version__}|{name}|{platform.machine()}|{platform.python_version()}".encode())
    base = os.environ.get("CAVMERGE_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "cavmerge"
    )
    return Path(base) / "jit" / f"mpc_{name}_{h.hexdigest()[:20]}.casadi"


def library_dir(path: Path) -> Path | None:
    """The folder beside cache file ``path`` that keeps its compiled library (made here),
    or None if it cannot be made (a read-only cache must not stop a run)."""
    folder = path.with_suffix("")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        log.warning("could not cache the compiled solver at %s (%s)", path, exc)
        return None
    return folder


def load(path: Path | None) -> ca.Function | None:
    if path is None or not path.is_file():
        return None
    try:
        return ca.Function.load(str(path))
    except RuntimeError as exc:  # a corrupt or foreign file, or its library gone: rebuild
        log.warning("ignoring unreadable solver cache %s (%s)", path, exc)
        return None


def save(path: Path | None, fun: ca.Function) -> None:
    if path is None:
        return
    try:
        atomic_save(lambda tmp: fun.save(str(tmp)), path)
    except (OSError, RuntimeError) as exc:  # a read-only home must not stop a run
        log.warning("could not cache the compiled solver at %s (%s)", path, exc)


def build(name: str, problem: ca.Function, opts: dict, make: Callable[[dict], ca.Function]) -> ca.Function:
    """``make(opts)``, from the disk cache when ``opts`` ask for JIT and it was built before.

    ``problem``: a Function of the problem's expressions, only hashed for the cache key.
    Without JIT, just ``make(opts)`` (no cache, no scratch folder). If the JIT
    compilation fails, ``make`` is called again without the JIT options.
    """
    if not opts.get("jit"):
        return make(opts)
    t0 = time.perf_counter()
    path = cache_path(problem, name, opts)
    lib_dir = None
    if path is not None:
        cached = load(path)
        if cached is not None:
            log.debug("loaded the compiled %s solver from the cache", name)
            return cached
        lib_dir = library_dir(path)
        if lib_dir is None:
            path = None
    # every file of the compilation goes to a scratch folder removed right after (the
    # library is loaded by then), or, when cached, the library to ``lib_dir``
    with temporary_dir(SCRATCH_PREFIX) as scratch:
        jit_opts = {**opts["jit_options"], "directory": str(lib_dir or scratch) + os.sep}
        jit_opts["cleanup"] = False  # the scratch folder goes at once, the cached library stays
        # CasADi's C source: removed at exit when cached (a loaded copy leaves an empty
        # placeholder beside the library), else with the scratch folder
        more = {"jit_options": jit_opts, "jit_cleanup": lib_dir is not None}
        try:
            with working_dir(scratch):
                fun = make({**opts, **more})
        except RuntimeError as exc:
            log.warning("JIT compilation failed (%s); building %s without JIT", exc, name)
            return make({k: v for k, v in opts.items() if k not in JIT_KEYS})
    log.debug("built %s solver in %.2f s", name, time.perf_counter() - t0)
    if path is not None and lib_dir is not None:
        for obj in lib_dir.glob("*.o"):  # a linked library's object file is not needed
            if obj.with_suffix(".so").exists():
                obj.unlink(missing_ok=True)
        save(path, fun)
    return fun
