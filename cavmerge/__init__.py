"""cavmerge: RL-tuned MPC-CBF control of connected and automated vehicles at a merge.

The Python API (`cavmerge.api`, loaded on first use so that ``import cavmerge`` stays
light): `run_scenario`, `load_run`, `load_sweep`, `Run`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from cavmerge.version import __version__ as __version__

__all__ = ["Run", "load_run", "load_sweep", "run_scenario"]

if TYPE_CHECKING:
    from cavmerge.api import Run, load_run, load_sweep, run_scenario


def __dir__() -> list[str]:
    """The API (`__all__`), `__version__` and the module's own dunder names; the API's names
    load on first use (`__getattr__`), so they are not in the module's globals before."""
    return sorted({*__all__, "__version__", *(n for n in globals() if n.startswith("__"))})


def __getattr__(name: str) -> Any:
    if name in __all__:
        from cavmerge import api

        return getattr(api, name)
    raise AttributeError(f"module 'cavmerge' has no attribute {name!r}")
