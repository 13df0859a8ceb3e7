"""The feasibility enforcement zone (FEZ) before each origin (``entry.mode = "fez"``).

The control-zone literature (Zhang, Cassandras & Malikopoulos, ACC 2017) puts a zone
before the control zone in which a vehicle is brought into a state from which the CZ's
constraints can be met. Here it is a straight stretch of ``fez_length_m`` before each
road's origin, outside the SUMO network, in which every vehicle follows a longitudinal
planner: the Intelligent Driver Model (Treiber et al., 2000) towards its drawn initial
speed v0, against the NEARER of two leaders --

* the same-road leader (the vehicle ahead in the FEZ, or the last one that entered the
  CZ on this road), gap to its rear bumper (+ clearance), time gap ``T_REAR_S``: the
  rear-end barrier needs ``gap >= sqrt(a_e²) v``;
* the other road's predecessor through MP, mapped onto this road by distance to MP,
  gap ``d_i - d_c`` (front to front, as the merge barrier measures it), standstill
  distance δ + ``S0_M`` and time gap ``T_MERGE_S``: at the origin the merge barrier is
  ``d_i - d_c - δ`` and its first-step condition needs a margin that grows with v².

The planner is pure (no SUMO): `idm_acceleration` and `advance` are plain functions;
`cavmerge.cosim.simulation` keeps the FEZ's vehicles and inserts each one into SUMO at the
origin with the speed it reached. Whether its entry then meets the contract is checked
and reported (``entry_contract_ok``, ``unsafe_at_entry_*``), not assumed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

S0_M = 2.0  # [m] IDM standstill distance (added to δ against the merge predecessor)
T_REAR_S = 1.5  # [s] IDM time gap to the same-road leader
T_MERGE_S = 1.0  # [s] IDM time gap to the other road's predecessor (mapped by distance to MP)
B_COMFORT_MPS2 = 3.0  # [m/s^2] IDM comfortable deceleration
DELTA_EXP = 4.0  # IDM free-road exponent


@dataclass
class FezVehicle:
    """A vehicle in the FEZ of ``road``: position ``p_m`` relative to the origin (< 0)."""

    vid: str
    road: str
    p_m: float  # [m] along the road's extension before the origin (origin = 0)
    v_mps: float
    v_des_mps: float  # the planner's desired speed (its drawn initial speed)


def idm_acceleration(
    v: float, v_des: float, gap_m: float, v_lead: float, s0_m: float, t_gap_s: float, a_max: float
) -> float:
    """IDM: ``a_max [1 - (v/v_des)^4 - (s*/gap)^2]`` with
    ``s* = s0 + v T + v (v - v_lead) / (2 sqrt(a_max b))``."""
    free = 1.0 - (v / max(v_des, 0.1)) ** DELTA_EXP
    if math.isinf(gap_m):
        return a_max * free
    s_star = s0_m + max(0.0, v * t_gap_s + v * (v - v_lead) / (2.0 * math.sqrt(a_max * B_COMFORT_MPS2)))
    return a_max * (free - (s_star / max(gap_m, 1e-3)) ** 2)


def acceleration(
    veh: FezVehicle,
    rear_gap_m: float,
    rear_v: float,
    merge_gap_m: float,
    merge_v: float,
    delta_m: float,
    a_min: float,
    a_max: float,
) -> float:
    """The planner's input: the IDM against the nearer (more demanding) of the two leaders,
    clipped to the control box (``math.inf`` gap: no such leader)."""
    a = min(
        idm_acceleration(veh.v_mps, veh.v_des_mps, rear_gap_m, rear_v, S0_M, T_REAR_S, a_max),
        idm_acceleration(veh.v_mps, veh.v_des_mps, merge_gap_m, merge_v, delta_m + S0_M, T_MERGE_S, a_max),
    )
    return min(max(a, a_min), a_max)


def advance(veh: FezVehicle, a: float, dt: float, v_max: float) -> None:
    """One step of ``dt`` with ``a`` held (speed kept in [0, v_max], no reversing)."""
    v_next = min(max(veh.v_mps + a * dt, 0.0), v_max)
    veh.p_m += 0.5 * (veh.v_mps + v_next) * dt
    veh.v_mps = v_next
