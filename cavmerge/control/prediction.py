"""Neighbour prediction over the MPC horizon (SPEC §5): along the lane, at constant speed or
braking.

A neighbour (i_p or i_c) seen at arc length ``s0`` on road ``road`` with speed ``v0`` is
predicted to stay on its lane centre with the lane's tangent heading and to move at a
constant acceleration ``accel <= 0`` until it stands: at stage ``h`` it is at
``s0 + v0 t + accel t^2 / 2`` (t = h dt, up to its stop). A CAV not yet solved this step is
predicted at constant speed (``accel = 0``; a CAV solved before it is predicted by its fresh
plan, `cosim.simulation`); a human driver braking at ``vehicle.hdv_predicted_decel_mps2``
(its speed noise and car-following can slow it at any step, and braking is the conservative
side for both barriers: a leader that brakes is nearer, an i_c that brakes reaches MP later).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from cavmerge.control.geometry import MergeGeometry, RoadName
from cavmerge.lazy import lazy_module

if TYPE_CHECKING:
    import numpy as np
else:
    np = lazy_module("numpy")  # loaded at first use: `cavmerge check` never needs it


@dataclass(frozen=True)
class MergeNeighbour:
    """i_c as the merge CBF sees it: distance to MP and speed at stages 0..N-1."""

    d_m: np.ndarray  # (N,) [m]
    v_mps: np.ndarray  # (N,) [m/s]


def _travel(v0: float, accel: float, horizon: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """(distance, speed) at stages 0..horizon-1 at constant ``accel <= 0`` to a stop."""
    t = np.arange(horizon) * dt
    if accel < 0:
        t = np.minimum(t, v0 / -accel)
    return v0 * t + 0.5 * accel * t * t, np.maximum(v0 + accel * t, 0.0)


def predict_along_lane(
    geom: MergeGeometry, road: RoadName, s0: float, v0: float, horizon: int, dt: float, accel: float = 0.0
) -> np.ndarray:
    """States (horizon, 4) at stages 0..horizon-1 of a vehicle at constant speed (``accel = 0``)
    or braking at ``accel < 0`` to a stop."""
    dist, v = _travel(v0, accel, horizon, dt)
    out = np.empty((horizon, 4))
    for h in range(horizon):
        s = s0 + dist[h]
        x, y = geom.point(road, s)
        out[h] = (x, y, geom.heading(road, s), v[h])
    return out


def predict_distance_to_mp(
    geom: MergeGeometry, road: RoadName, s0: float, v0: float, horizon: int, dt: float, accel: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """(d, v) at stages 0..horizon-1 (constant speed, or braking at ``accel < 0``): d = L - s [m]."""
    length = geom.road(road).arc_length_m
    dist, v = _travel(v0, accel, horizon, dt)
    return length - (s0 + dist), v if accel < 0 else np.full(horizon, float(v0))


def predict_states(
    geom: MergeGeometry, road: RoadName, state: np.ndarray, horizon: int, dt: float, accel: float = 0.0
) -> np.ndarray:
    """`predict_along_lane` from a measured state (x, y, psi, v) on ``road``."""
    s0 = geom.arc_length(road, float(state[0]), float(state[1]))
    return predict_along_lane(geom, road, s0, float(state[3]), horizon, dt, accel)


def merge_neighbour(
    geom: MergeGeometry, road: RoadName, state: np.ndarray, horizon: int, dt: float, accel: float = 0.0
) -> MergeNeighbour:
    """`MergeNeighbour` of a vehicle measured at ``state`` on ``road``."""
    s0 = geom.arc_length(road, float(state[0]), float(state[1]))
    d, v = predict_distance_to_mp(geom, road, s0, float(state[3]), horizon, dt, accel)
    return MergeNeighbour(d, v)
