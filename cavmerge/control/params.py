"""The MPC-CBF's parameter vector, named in one place (SPEC §5; do-mpc's ``struct_symSX``).

The NLP's parameter vector is ``[theta, x0, road, stage_0, ..., stage_{N-1}]`` and every
stage block is laid out by `STAGE`. Everything that writes or reads these numbers --
`mpc.MPC.parameters` (packing), `mpc.stage_function` (unpacking the CasADi symbols),
`reference.solve_reference` and any other solver -- indexes them by name here:
``row[STAGE["merge_on"]] = 1.0`` or ``p[STAGE["left"]]``. Adding a parameter is one
line in `STAGE` (and its writer in `MPC.parameters`).

An index is an ``int`` for a scalar field and a ``slice`` for a vector one, so the same
name indexes a CasADi vector, a NumPy row or (after ``[:, ...]``) a NumPy block of rows.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from cavmerge.control.dynamics import NX
from cavmerge.control.theta import Theta
from cavmerge.lazy import lazy_module

if TYPE_CHECKING:
    import numpy as np
else:
    np = lazy_module("numpy")  # loaded at first use: `cavmerge check` never needs it


@dataclass(frozen=True)
class Layout:
    """Named consecutive fields of a flat parameter vector: ``(name, width)`` each."""

    fields: tuple[tuple[str, int], ...]

    def __post_init__(self) -> None:
        names = [n for n, _ in self.fields]
        assert len(set(names)) == len(names), f"duplicate field in {names}"
        assert all(w >= 1 for _, w in self.fields)
        index: dict[str, int | slice] = {}
        start = 0
        for n, w in self.fields:
            index[n] = start if w == 1 else slice(start, start + w)
            start += w
        object.__setattr__(self, "_index", index)

    @property
    def size(self) -> int:
        return sum(w for _, w in self.fields)

    def names(self) -> tuple[str, ...]:
        return tuple(n for n, _ in self.fields)

    def __getitem__(self, name: str) -> int | slice:
        try:
            return self._index[name]  # type: ignore[attr-defined]
        except KeyError:
            raise KeyError(f"no parameter {name!r} in {self.names()}") from None

    def unpack(self, vec: Any) -> dict[str, Any]:
        """``{name: vec[index]}`` for a CasADi vector or a 1-D NumPy array."""
        return {n: vec[self[n]] for n in self.names()}


# One stage's parameters (the neighbours' predictions at that stage, the boundary
# primitives of the road at the stage's predicted position; `geometry.Segment`).
STAGE = Layout(
    (
        ("ip", NX),  # predicted state (x, y, psi, v) of the vehicle ahead in the lane
        ("rear_on", 1),  # 1: a vehicle ahead exists, the rear-end CBF is on; 0: off
        ("d_c", 1),  # [m] predicted distance to MP of the merging neighbour i_c
        ("v_c", 1),  # [m/s] its predicted speed
        ("merge_on", 1),  # 1: the merge CBF is on at this stage; 0: off
        ("left", 4),  # left boundary quadric (kappa, n_x, n_y, e) of `geometry.Segment`
        ("right", 4),  # right boundary quadric
        ("seg_line", 1),  # 1: the stage's segment is the exit line, 0: an arc
        ("seg_r", 1),  # [m] the arc's radius (the lane tangent and heading reference)
    )
)


def problem_layout(horizon: int) -> Layout:
    """The whole parameter vector of an NLP with ``horizon`` stages."""
    return Layout(
        (
            ("theta", Theta.size()),  # θ in `Theta.names()` order
            ("x0", NX),  # the measured state
            ("road", 2),  # the ego road's radius [m] and arc length to MP [m]
            ("stages", horizon * STAGE.size),  # `STAGE` blocks, stage-major
        )
    )


def pack(layout: Layout, **values: Any) -> np.ndarray:
    """The flat vector of ``layout`` from one array per field (every field given)."""
    missing = set(layout.names()) ^ set(values)
    assert not missing, f"pack: fields {sorted(missing)} missing or unknown"
    return np.concatenate([np.asarray(values[n], dtype=float).ravel() for n in layout.names()])


def stages(p: np.ndarray, horizon: int) -> np.ndarray:
    """The ``(horizon, STAGE.size)`` stage blocks of a numeric parameter vector."""
    return np.asarray(p)[problem_layout(horizon)["stages"]].reshape(horizon, STAGE.size)
