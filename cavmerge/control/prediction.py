"""Neighbour prediction over the MPC horizon (SPEC §5): constant speed along the lane.

A neighbour (i_p or i_c) seen at arc length ``s0`` on road ``road`` with speed ``v0`` is
predicted to keep ``v0`` and stay on its lane centre: at stage ``h`` it is at
``s0 + v0 h dt`` with the lane's tangent heading. Human-driven vehicles and CAVs are
predicted the same way (a CAV's own last plan is not used: it is what the other CAV
intends, not what it will do after its next re-plan).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cavmerge.control.geometry import MergeGeometry, RoadName


@dataclass(frozen=True)
class MergeNeighbour:
    """i_c as the merge CBF sees it: distance to MP and speed at stages 0..N-1."""

    d_m: np.ndarray  # (N,) [m]
    v_mps: np.ndarray  # (N,) [m/s]


def predict_along_lane(
    geom: MergeGeometry, road: RoadName, s0: float, v0: float, horizon: int, dt: float
) -> np.ndarray:
    """States (horizon, 4) of a constant-speed vehicle at stages 0..horizon-1."""
    out = np.empty((horizon, 4))
    for h in range(horizon):
        s = s0 + v0 * h * dt
        x, y = geom.point(road, s)
        out[h] = (x, y, geom.heading(road, s), v0)
    return out


def predict_distance_to_mp(
    geom: MergeGeometry, road: RoadName, s0: float, v0: float, horizon: int, dt: float
) -> tuple[np.ndarray, np.ndarray]:
    """(d, v) of a constant-speed vehicle at stages 0..horizon-1: d = L - s [m], v [m/s]."""
    length = geom.road(road).arc_length_m
    h = np.arange(horizon)
    return length - (s0 + v0 * h * dt), np.full(horizon, float(v0))


def predict_states(
    geom: MergeGeometry, road: RoadName, state: np.ndarray, horizon: int, dt: float
) -> np.ndarray:
    """`predict_along_lane` from a measured state (x, y, psi, v) on ``road``."""
    s0 = geom.arc_length(road, float(state[0]), float(state[1]))
    return predict_along_lane(geom, road, s0, float(state[3]), horizon, dt)


def merge_neighbour(
    geom: MergeGeometry, road: RoadName, state: np.ndarray, horizon: int, dt: float
) -> MergeNeighbour:
    """`MergeNeighbour` of a vehicle measured at ``state`` on ``road``."""
    s0 = geom.arc_length(road, float(state[0]), float(state[1]))
    d, v = predict_distance_to_mp(geom, road, s0, float(state[3]), horizon, dt)
    return MergeNeighbour(d, v)
