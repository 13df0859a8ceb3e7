"""The co-simulation's traffic logic as pure functions: no SUMO, no solver.

`simulation.MergeSimulation` binds these to its vehicles and its scenario; each is a
function of the vehicles' book-keeping (`Vehicle`) and the merge geometry only, so it is
tested on hand-placed vehicles (``tests/cosim/test_traffic.py``).

* the order through MP (`order_key`, `in_order`): FIFO by scheduled arrival (``"fifo"``),
  FIFO by entry into the CZ (``"fifo_entry"``), or shortest distance to MP first (``"sdf"``);
* the neighbours of each vehicle (`neighbours`, `neighbours_of`): i_p, the nearest vehicle
  ahead on its own path (`path_position`), and i_c, the vehicle just ahead of it in the
  order if that one comes from the other road and it has not passed MP yet;
* the leader's point of the rear-end barrier (`rear_point`, `rear_bumper`): SUMO's
  positions are FRONT bumpers;
* the arc-length advance of one step (`advance`): the next sample's arc length, the MP
  crossing and the CZ exit, both interpolated within the step.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from cavmerge.control.entry import EntryCheck
from cavmerge.control.geometry import MergeGeometry, RoadName

Sequencing = Literal["fifo", "fifo_entry", "sdf"]
Neighbours = tuple["Vehicle | None", "Vehicle | None"]  # (i_p, i_c)


@dataclass
class Vehicle:
    """Book-keeping of one vehicle in the CZ."""

    vid: str
    road: RoadName
    is_cav: bool
    arrival_s: float  # scheduled (Poisson / table) arrival = CZ arrival time of the metrics [s]
    depart_s: float  # SUMO's actual insertion time [s]
    x: np.ndarray  # current state (x, y, psi, v)
    u_prev: np.ndarray = field(default_factory=lambda: np.zeros(2))
    s_m: float = 0.0  # arc length travelled [m]
    d_prev_m: float = math.inf  # distance to MP at the previous sample [m]
    mp_s: float | None = None  # MP crossing time (interpolated) [s]
    exit_s: float | None = None  # CZ exit time (interpolated) [s]
    collisions: int = 0
    admission_wait_s: float = 0.0  # [s] held at the origin by the entry admission
    fez_time_s: float = math.nan  # [s] time in the feasibility enforcement zone (entry.mode "fez")
    entry: EntryCheck | None = None  # the entry contract's values at its first state in the CZ


# ------------------------------------------------------------------ the order
def order_key(v: Vehicle, sequencing: Sequencing, geom: MergeGeometry) -> tuple:
    """Position in the order through MP (smaller first): FIFO by scheduled arrival (ties by
    insertion, then id), FIFO by entry into the CZ (SUMO's insertion time, ties by scheduled
    arrival, then id), or SDF by distance to MP (ties by id).

    With ``"fifo"`` a vehicle whose insertion SUMO delayed (the lane at its road's start
    still occupied) keeps its scheduled place and can take it ahead of a vehicle of the
    other road that is already well inside the CZ -- which then finds itself far outside
    its merge safe set. ``"fifo_entry"`` queues it behind, as a coordinator that assigns
    the order when a vehicle enters the CZ would."""
    if sequencing == "fifo":
        return (v.arrival_s, v.depart_s, v.vid)
    if sequencing == "fifo_entry":
        return (v.depart_s, v.arrival_s, v.vid)
    return (geom.road(v.road).arc_length_m - v.s_m, v.vid)


def in_order(vehicles: Iterable[Vehicle], sequencing: Sequencing, geom: MergeGeometry) -> list[Vehicle]:
    """``vehicles`` in the order through MP."""
    return sorted(vehicles, key=lambda v: order_key(v, sequencing, geom))


# ------------------------------------------------------------- the neighbours
def path_position(ego: Vehicle, other: Vehicle, geom: MergeGeometry) -> float | None:
    """``other``'s arc length along ``ego``'s path [m], or None if it is not on it (a vehicle
    of the other road is on it only once both are on the exit)."""
    L_other = geom.road(other.road).arc_length_m
    L_ego = geom.road(ego.road).arc_length_m
    if other.road == ego.road:
        return other.s_m
    if other.s_m > L_other and ego.s_m > L_ego:  # both on the exit
        return L_ego + (other.s_m - L_other)
    return None


def _ip_ic(
    ego: Vehicle, k: int, order: Sequence[Vehicle], vs: Sequence[Vehicle], L: dict[str, float]
) -> Neighbours:
    """i_p: the nearest vehicle ahead on ``ego``'s path (`path_position`, inlined over the roads'
    arc lengths ``L`` by id: the same comparisons of the same doubles); i_c: ``order[k - 1]``
    if it comes from the other road and ``ego`` has not passed MP (``order[k]`` is ``ego``)."""
    ip, best = None, math.inf
    s_ego, L_ego, road = ego.s_m, L[ego.vid], ego.road
    past = s_ego > L_ego
    for other in vs:
        if other is ego:
            continue
        if other.road == road:
            p = other.s_m
        elif past and other.s_m > L[other.vid]:  # both on the exit
            p = L_ego + (other.s_m - L[other.vid])
        else:
            continue
        if s_ego < p < best:
            ip, best = other, p
    ic = None
    if k > 0 and order[k - 1].road != road and ego.d_prev_m > 0.0:
        ic = order[k - 1]
    return ip, ic


def _lengths(vs: Sequence[Vehicle], geom: MergeGeometry) -> dict[str, float]:
    return {v.vid: geom.road(v.road).arc_length_m for v in vs}


def neighbours(
    vehicles: Iterable[Vehicle], sequencing: Sequencing, geom: MergeGeometry
) -> dict[str, Neighbours]:
    """(i_p, i_c) of every vehicle, by id, in the order through MP."""
    vs = list(vehicles)
    order = in_order(vs, sequencing, geom)
    L = _lengths(vs, geom)
    return {ego.vid: _ip_ic(ego, k, order, vs, L) for k, ego in enumerate(order)}


def neighbours_of(
    ego: Vehicle, vehicles: Sequence[Vehicle], sequencing: Sequencing, geom: MergeGeometry
) -> Neighbours:
    """(i_p, i_c) of ``ego`` among ``vehicles`` (which holds ``ego``)."""
    order = in_order(vehicles, sequencing, geom)
    k = next(k for k, v in enumerate(order) if v is ego)
    return _ip_ic(ego, k, order, vehicles, _lengths(vehicles, geom))


# ---------------------------------------------------------------- the bumpers
def rear_bumper(states: np.ndarray, length_m: float) -> np.ndarray:
    """States (..., 4) with the position moved from the front to the rear bumper, ``length_m``
    back along each state's heading."""
    return _moved_back(np.array(states, dtype=float, copy=True), length_m)


def _moved_back(out: np.ndarray, length_m: float) -> np.ndarray:
    """``out`` (..., 4) with its positions moved ``length_m`` back along its headings, in place."""
    out[..., 0] -= length_m * np.cos(out[..., 2])
    out[..., 1] -= length_m * np.sin(out[..., 2])
    return out


def rear_point(geom: MergeGeometry, road: RoadName, states: np.ndarray, length_m: float) -> np.ndarray:
    """The leader's point in the rear-end barrier: its rear bumper (+ clearance: ``length_m``)
    moved back along the LANE tangent, with the tangent as heading (the frame of the gap).

    SUMO places the rear bumper ``length`` behind the front along the lane, whatever the
    vehicle's yaw; using the lane tangent here keeps our gap equal to SUMO's even for a
    leader that stands at an angle (a creeping vehicle, say)."""
    out = np.array(states, dtype=float, copy=True)
    flat = out.reshape(-1, 4)
    # Python floats (the same doubles): the geometry's scalar math without NumPy scalars' overhead
    flat[:, 2] = geom.headings_at(road, flat[:, :2].tolist())
    return _moved_back(out, length_m)  # `rear_bumper` of its own copy


# ----------------------------------------------------------------- the advance
@dataclass(frozen=True)
class Progress:
    """A vehicle's book-keeping over one step (`advance`)."""

    s_m: float  # arc length at the next sample [m]
    d_prev_m: float  # distance to MP at the sample the step started from [m]
    mp_s: float | None  # MP crossing time if MP lies within this step, interpolated [s]
    exit_s: float | None  # CZ exit time if the end of the exit lies within this step [s]


def advance(
    geom: MergeGeometry, road: RoadName, s_m: float, x_next: np.ndarray, t_s: float, dt_s: float
) -> Progress:
    """One step of a vehicle at arc length ``s_m`` at time ``t_s`` to the state ``x_next`` at
    ``t_s + dt_s``: crossing and exit times linear in the arc length within the step."""
    L = geom.road(road).arc_length_m
    total = geom.total_length(road)
    s_next = geom.arc_length(road, x_next[0], x_next[1])
    d_now, d_next = L - s_m, L - s_next
    mp_s = t_s + dt_s * d_now / (d_now - d_next) if d_now > 0 >= d_next else None
    exit_s = t_s + dt_s * (total - s_m) / max(s_next - s_m, 1e-12) if s_next >= total else None
    return Progress(s_m=s_next, d_prev_m=d_now, mp_s=mp_s, exit_s=exit_s)


def unwrap_near(psi: float, ref: float) -> float:
    """``psi`` shifted by a multiple of 2 pi to lie within pi of ``ref``."""
    return psi + 2 * math.pi * round((ref - psi) / (2 * math.pi))
