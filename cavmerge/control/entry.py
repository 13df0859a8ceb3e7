"""The entry contract of the control zone (SPEC §3): may a vehicle enter the CZ now?

CBF invariance holds only from a state inside the safe set, and the control-zone
literature guarantees a feasible entry by design. A vehicle at its road's origin with
state ``x`` meets the contract when, against its i_p (the leader's rear point, as the
MPC sees it) and its i_c (distance to MP and speed):

* it lies inside the rear-end and the merge safe sets: ``b_rear >= 0``, ``b_merge >= 0``;
* the first-step CBF conditions ``db/dt + alpha(b) >= 0`` are satisfiable for SOME θ
  within the bounds and some input within the box. Both conditions are affine in the
  acceleration with a negative coefficient (braking makes them easier) and grow with the
  gain while ``b >= 0``, so it suffices to check them at full braking ``a = a_min`` and
  the largest gain. At the origin (``s = 0``) the merge barrier's Φ(s) is 0 and its
  derivative ``v_c - v_i - (φ_r / L) v_i²`` does not depend on the input at all: an ego
  that closes on its i_c too fast cannot be made feasible by any θ, which is why such an
  entry must wait.

The road boundaries and the speed bounds hold at every entry (centre of the lane, lane
heading, v0 in the speed range), so they are not checked.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import casadi as ca
import numpy as np

from cavmerge.control import barriers as bf
from cavmerge.control.dynamics import NU, NX, VehicleLimits, drift_and_input_matrix

CONTRACT_TOL = 1e-9  # numerical slack of the checks (values are in m^2/s^2 and m)


@dataclass(frozen=True)
class EntryCheck:
    """The contract's values at one candidate entry state (NaN: no such neighbour)."""

    b_rear: float  # [m^2/s^2]
    zeta_rear: float  # best first-step rear-end CBF condition [m^2/s^3]
    b_merge: float  # [m]
    zeta_merge: float  # best first-step merge CBF condition [m/s]

    @property
    def rear_ok(self) -> bool:
        return bool(
            np.isnan(self.b_rear) or (self.b_rear >= -CONTRACT_TOL and self.zeta_rear >= -CONTRACT_TOL)
        )

    @property
    def merge_ok(self) -> bool:
        return bool(
            np.isnan(self.b_merge) or (self.b_merge >= -CONTRACT_TOL and self.zeta_merge >= -CONTRACT_TOL)
        )

    @property
    def ok(self) -> bool:
        return self.rear_ok and self.merge_ok


@lru_cache(maxsize=8)
def _contract_function(barrier: bf.BarrierParams, wheelbase_m: float) -> ca.Function:
    x = ca.SX.sym("x", NX)
    u = ca.SX.sym("u", NU)
    xp = ca.SX.sym("xp", NX)
    d_c, v_c, radius, length, gain = (ca.SX.sym(n) for n in ("d_c", "v_c", "radius", "length", "gain"))
    f, g = drift_and_input_matrix(x, wheelbase_m)
    ego = (x, f + ca.mtimes(g, u))
    xp_dot = ca.vertcat(xp[3] * ca.cos(xp[2]), xp[3] * ca.sin(xp[2]), 0, 0)
    alpha = bf.class_k(barrier.class_k)
    b_rear = bf.rear_end(x, xp, barrier)
    z_rear = bf.hocbf(b_rear, [lambda b: alpha(gain, b)], [ego, (xp, xp_dot)])[-1]
    b_merge = bf.merge(x, d_c, radius, length, barrier)
    z_merge = bf.hocbf(b_merge, [lambda b: alpha(gain, b)], [ego, (d_c, -v_c)])[-1]
    return ca.Function(
        "entry_contract",
        [x, u, xp, d_c, v_c, radius, length, gain],
        [ca.vertcat(b_rear, z_rear, b_merge, z_merge)],
    )


def check_entry(
    x: np.ndarray,
    radius_m: float,
    length_m: float,
    limits: VehicleLimits,
    barrier: bf.BarrierParams,
    gain_max: float,
    ip_rear: np.ndarray | None,
    ic: tuple[float, float] | None,
) -> EntryCheck:
    """The contract at the ego state ``x`` (x, y, psi, v) on a road of ``radius_m`` and
    ``length_m``; ``ip_rear``: i_p's rear point state (as the MPC's rear-end barrier sees it),
    ``ic``: i_c's (distance to MP [m], speed [m/s]); ``gain_max``: the θ bounds' largest gain."""
    fun = _contract_function(barrier, limits.wheelbase_m)
    u = np.array([limits.a_min_mps2, 0.0])
    xp = np.asarray(ip_rear, dtype=float) if ip_rear is not None else np.asarray(x, dtype=float)
    d_c, v_c = ic if ic is not None else (0.0, 0.0)
    out = np.asarray(fun(x, u, xp, d_c, v_c, radius_m, length_m, gain_max)).ravel()
    nan = float("nan")
    return EntryCheck(
        b_rear=float(out[0]) if ip_rear is not None else nan,
        zeta_rear=float(out[1]) if ip_rear is not None else nan,
        b_merge=float(out[2]) if ic is not None else nan,
        zeta_merge=float(out[3]) if ic is not None else nan,
    )
