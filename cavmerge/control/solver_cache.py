"""Compiled CasADi solvers, built once per machine: JIT compilation and its disk cache.

JIT-compiling the MPC-CBF's solver takes ~7 s; the compiled Function (its code
embedded, ``jit_serialize = "embed"``) is saved under a key that hashes the serialised
problem itself, the solver options, the CasADi and Python versions and the machine, so
any change of the formulation, the settings or the limits gets its own entry and a
second process loads it in well under a second. ``CAVMERGE_JIT_CACHE=0`` turns the
cache off; the folder is ``$CAVMERGE_CACHE_DIR/jit`` or ``~/.cache/cavmerge/jit``.
A corrupt or foreign file is ignored, rebuilt and replaced; a read-only home only
costs the compilation.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import platform
import shutil
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import casadi as ca

log = logging.getLogger(__name__)

JIT_KEYS = ("jit", "compiler", "jit_options", "jit_serialize")


@contextlib.contextmanager
def scratch_dir() -> Iterator[None]:
    """Run inside a fresh temporary directory (CasADi removes its JIT files at exit)."""
    old = os.getcwd()
    os.chdir(tempfile.mkdtemp(prefix="cavmerge_jit_"))
    try:
        yield
    finally:
        os.chdir(old)


def has_compiler() -> bool:
    return shutil.which("gcc") is not None or shutil.which("cc") is not None


def jit_options() -> dict:
    """CasADi options that JIT-compile a Function with ``-O3`` (and embed the code when saved)."""
    return {
        "jit": True,
        "compiler": "shell",
        "jit_options": {"flags": ["-O3"], "verbose": False},
        "jit_serialize": "embed",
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


def load(path: Path | None) -> ca.Function | None:
    if path is None or not path.is_file():
        return None
    try:
        return ca.Function.load(str(path))
    except RuntimeError as exc:  # a corrupt or foreign file: rebuild and replace it
        log.warning("ignoring unreadable solver cache %s (%s)", path, exc)
        return None


def save(path: Path | None, fun: ca.Function) -> None:
    if path is None:
        return
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=path.name, suffix=".tmp", dir=path.parent)
        os.close(fd)
        fun.save(tmp)
        os.replace(tmp, path)
    except (OSError, RuntimeError) as exc:  # a read-only home must not stop a run
        log.warning("could not cache the compiled solver at %s (%s)", path, exc)


def build(name: str, problem: ca.Function, opts: dict, make: Callable[[dict], ca.Function]) -> ca.Function:
    """``make(opts)``, from the disk cache when ``opts`` ask for JIT and it was built before.

    ``problem``: a Function of the problem's expressions, only hashed for the cache key.
    If the JIT compilation fails, ``make`` is called again without the JIT options.
    """
    jit = bool(opts.get("jit"))
    path = cache_path(problem, name, opts) if jit else None
    cached = load(path)
    if cached is not None:
        log.debug("loaded the compiled %s solver from the cache", name)
        return cached
    t0 = time.perf_counter()
    try:
        with scratch_dir():  # JIT writes its C source and objects into the CWD
            fun = make(opts)
    except RuntimeError as exc:
        if not jit:
            raise
        log.warning("JIT compilation failed (%s); building %s without JIT", exc, name)
        return make({k: v for k, v in opts.items() if k not in JIT_KEYS})
    log.debug("built %s solver in %.2f s", name, time.perf_counter() - t0)
    if jit:
        save(path, fun)
    return fun
