"""Small C libraries built once per machine and cached beside the JIT cache (the compiled kernels).

`build` compiles a C source with the compiler CasADi's JIT uses (``gcc`` / ``cc``) into
``$CAVMERGE_CACHE_DIR/kernels`` or ``~/.cache/cavmerge/kernels``, keyed by the source, the
flags, the machine and what else the caller names, writes it atomically (a copy renamed into
place, so concurrent processes never load half a file), and hands the path to the caller's
loader. Without a compiler, or when the build fails, None: the caller's NumPy / Python path
decides. A read-only cache does not stop a run: the library is loaded from the scratch folder.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

log = logging.getLogger(__name__)

T = TypeVar("T")


def cache_dir() -> Path:
    base = os.environ.get("CAVMERGE_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "cavmerge"
    )
    return Path(base) / "kernels"


def build(
    stem: str, source: str | Callable[[], str], flags: tuple[str, ...], load: Callable[[Path], T | None],
    what: str, key: str = "", source_id: str | None = None,
) -> T | None:  # fmt: skip
    """``load(path)`` of ``source`` compiled with ``flags`` (from the cache, or built now), or
    None where there is no compiler or the build fails (``what``: the library's name in the
    warnings, e.g. "the SQP kernel"; ``key``: more that the cached build depends on).

    ``source_id``: what determines the source, standing in for it in the cache key, with
    ``source`` a callable that writes it only when it must be compiled (the SQP kernel's
    generated C costs ~0.15 s to write, its Functions' serialisation ~0.02 s)."""
    import hashlib
    import platform
    import shutil
    import subprocess

    from cavmerge.io import temporary_dir

    cc = shutil.which("gcc") or shutil.which("cc")
    if cc is None:
        return None
    if source_id is None and callable(source):
        source = source()
    ident = source if source_id is None else f"id:{source_id}"
    digest = hashlib.sha256(f"{ident}|{flags}|{platform.machine()}|{key}".encode()).hexdigest()[:20]
    path = cache_dir() / f"{stem}_{digest}.so"
    if not path.is_file():
        with temporary_dir("cavmerge_kernel_") as tmp:
            src, lib = Path(tmp) / f"{stem}.c", Path(tmp) / f"{stem}.so"
            src.write_text(source() if callable(source) else source)
            cmd = [cc, *flags, "-o", str(lib), str(src), "-lm"]
            proc = subprocess.run(cmd, capture_output=True, text=True)
            if proc.returncode != 0:
                log.warning("%s did not compile (the fallback path is used): %s", what, proc.stderr[-500:])
                return None
            try:
                path.parent.mkdir(parents=True, exist_ok=True)
                tmp_path = path.with_suffix(f".{os.getpid()}.tmp")
                shutil.copyfile(lib, tmp_path)
                os.replace(tmp_path, path)
            except OSError as exc:  # a read-only cache: load it from the scratch folder
                log.warning("could not cache %s at %s (%s)", what, path, exc)
                return load(lib)
    return load(path)
