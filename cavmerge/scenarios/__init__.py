"""The scenario and sweep files that ship inside the package (``cavmerge/scenarios/``).

In a checkout the folder is also reachable as ``scenarios/`` (a relative symlink), so
``scenarios/paper.toml`` and ``paper`` name the same file. A name is the file's path
under this folder without ``.toml`` (``paper``, ``tiny``, ``open/paper``,
``generalisation/lane4``); `resolve` turns a name or a path into a file, `catalog`
lists them all (`cavmerge scenarios`). Files refer to one another (a sweep's ``base``,
``demand.arrivals_csv``) relative to themselves, so they work from the installed package too.
"""

from __future__ import annotations

import re
import tomllib
from dataclasses import dataclass
from pathlib import Path

from cavmerge.errors import ConfigError

HERE = Path(__file__).resolve().parent
PAPER = HERE / "paper.toml"  # the default protocol's scenario (the scripts' default, `evaluate`'s "paper")

__all__ = ["HERE", "PAPER", "Entry", "catalog", "names", "resolve"]


@dataclass(frozen=True)
class Entry:
    """One packaged file: its name, kind (``scenario`` or ``sweep``), path and one line about it."""

    name: str
    kind: str
    path: Path
    about: str


def names() -> list[str]:
    """Every packaged name, sorted (``generalisation/cav70``, ..., ``tiny``)."""
    return sorted(p.relative_to(HERE).with_suffix("").as_posix() for p in HERE.rglob("*.toml"))


def _about(text: str) -> str:
    """The file's leading comment block, to its first full stop (at most 110 characters)."""
    words: list[str] = []
    for line in text.splitlines():
        if not line.startswith("#"):
            break
        words.append(line.lstrip("#").strip())
    about = " ".join(w for w in words if w)
    end = re.search(r"(?<!Fig)\.(\s|$)", about)  # "Fig. 3" does not end it
    if end:
        about = about[: end.start() + 1]
    return about if len(about) <= 110 else about[:107].rstrip() + "..."


def catalog() -> list[Entry]:
    """Every packaged file, sorted by name; a file with a ``base`` key is a sweep file."""
    out = []
    for name in names():
        path = HERE / f"{name}.toml"
        text = path.read_text(encoding="utf-8")
        kind = "sweep" if "base" in tomllib.loads(text) else "scenario"
        out.append(Entry(name, kind, path, _about(text)))
    return out


def resolve(scenario: str | Path, what: str = "scenario file") -> Path:
    """``scenario`` as a file: an existing file as given, else a packaged name (``paper``,
    ``tiny.toml``, ``open/paper``; a folder of that name does not hide it); neither is a
    one-line `ConfigError`."""
    if not str(scenario).strip():
        raise ConfigError(f"{what}: an empty name; give a file or a packaged name (cavmerge scenarios)")
    p = Path(scenario)
    if p.is_file():
        return p
    text = str(scenario).removesuffix(".toml")
    if text and not p.is_absolute() and ".." not in Path(text).parts:
        packaged = HERE / f"{text}.toml"
        if packaged.is_file():
            return packaged  # also where a folder of that name is in the way (a run folder "tiny")
    if p.exists():
        return p  # a folder: the loader says so
    raise ConfigError(
        f"{what} not found: {p} (nor a packaged name; `cavmerge scenarios` lists them: "
        f"{', '.join(n for n in names() if '/' not in n)}, ...)"
    )
