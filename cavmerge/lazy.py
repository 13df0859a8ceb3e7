"""Modules loaded on first use, so that a command that never uses them never pays for them.

``ca = lazy_module("casadi")`` binds ``ca`` to the module object that ``import casadi``
gives everywhere (it is put in ``sys.modules``), but its code runs only at the first
attribute access (`importlib.util.LazyLoader`). So `cavmerge check` and ``--help``, whose
imports reach the control dataclasses (`config` is made from them), start without CasADi
(~0.3 s); a run loads it at its first symbolic expression. Identity checks such as
``xp is ca`` hold, before and after the load. A module that is already imported is returned
as it is.
"""

from __future__ import annotations

import importlib.util
import sys
from types import ModuleType


def lazy_module(name: str) -> ModuleType:
    """The module ``name``, its code run at the first attribute access (or an ``import`` of it)."""
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.find_spec(name)
    if spec is None or spec.loader is None:
        raise ImportError(f"no module named {name!r}")
    loader = importlib.util.LazyLoader(spec.loader)
    spec.loader = loader
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    loader.exec_module(module)
    return module
