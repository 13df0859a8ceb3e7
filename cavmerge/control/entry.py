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
from typing import TYPE_CHECKING

import numpy as np

from cavmerge.control import barriers as bf
from cavmerge.control import viability_kernel
from cavmerge.control.dynamics import NU, NX, VehicleLimits, drift_and_input_matrix
from cavmerge.lazy import lazy_module

if TYPE_CHECKING:
    import casadi as ca
else:
    ca = lazy_module("casadi")  # loaded at first use: `cavmerge check` never needs it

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


@lru_cache(maxsize=8)
def _contract_call(barrier: bf.BarrierParams, wheelbase_m: float):  # -> mpc._BufferedCall
    """`_contract_function` evaluated through fixed NumPy buffers (the same evaluation as a
    call with CasADi matrices, without building them: ~0.1 ms a call less)."""
    from cavmerge.control.mpc import _BufferedCall

    return _BufferedCall(_contract_function(barrier, wheelbase_m))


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
    contract = _contract_call(barrier, limits.wheelbase_m)
    u = np.array([limits.a_min_mps2, 0.0])
    xp = np.asarray(ip_rear, dtype=float) if ip_rear is not None else np.asarray(x, dtype=float)
    d_c, v_c = ic if ic is not None else (0.0, 0.0)
    out = contract(np.asarray(x, dtype=float), u, xp, d_c, v_c, radius_m, length_m, gain_max)
    nan = float("nan")
    return EntryCheck(
        b_rear=float(out[0]) if ip_rear is not None else nan,
        zeta_rear=float(out[1]) if ip_rear is not None else nan,
        b_merge=float(out[2]) if ic is not None else nan,
        zeta_merge=float(out[3]) if ic is not None else nan,
    )


# ------------------------------------------------------------------ viability
VIABILITY_SAMPLE_S = 0.05  # [s] the braking manoeuvre is checked at this spacing (and at each stop)
# [m] the check's gaps are this much smaller than measured: the manoeuvre is reasoned along
# the lane from the barriers' own gaps, while the ego moves in 2-D (steering) over the step and
# the rear-end barrier measures along the leader's heading (on the 100-m arc the two drift
# apart by ~0.1 m over a step at 20 m of gap: 0.1 m left a breach of -0.002 under random θ)
VIABILITY_MARGIN_M = 0.15
_KERNEL_CONSTANTS = (VIABILITY_MARGIN_M, CONTRACT_TOL, VIABILITY_SAMPLE_S)  # `viability_kernel`'s


@dataclass(frozen=True)
class Braking:
    """A vehicle of a viability check: where it is along its path and how hard it brakes.

    ``pos_m``: the rear-end leader's REAR point (rear bumper + clearance) along the ego's
    path, or, for a merge predecessor, its distance to MP [m]; ``v_mps`` its speed along its
    lane; ``decel_mps2`` (> 0) the hardest braking it may do; ``hold_mps2``: the acceleration
    it holds over the check's first step when that is known (a CAV whose input of this step
    is already chosen), else None: it brakes from now."""

    pos_m: float
    v_mps: float
    decel_mps2: float
    hold_mps2: float | None = None


def _hold_then_brake(
    v0: float, hold: float | np.ndarray, t_hold: float, decel: float, t: np.ndarray, speed: bool = True
) -> tuple[np.ndarray, np.ndarray | None]:
    """(distance travelled, speed) at times ``t`` of a vehicle that holds the acceleration
    ``hold`` for ``t_hold`` (no lower than standstill), then brakes at ``decel`` to a stop
    (``speed=False``: the distance only, the speed None).

    ``hold`` may be a column (k, 1) against times ``t`` (k, m): k manoeuvres at once, each
    row computed by the same floating-point operations as a scalar ``hold`` would be."""
    if isinstance(hold, float | int):
        if hold < 0 and v0 + hold * t_hold < 0:
            t_hold = v0 / -hold
    else:
        stops = (hold < 0) & (v0 + hold * t_hold < 0)
        t_hold = np.where(stops, v0 / np.where(stops, -hold, 1.0), t_hold)
    v1 = v0 + hold * t_hold
    th = np.minimum(t, t_hold)
    tb = np.minimum(np.maximum(t - t_hold, 0.0), v1 / decel)  # np.clip's operations, less overhead
    dist = v0 * th + 0.5 * hold * th * th + v1 * tb - 0.5 * decel * tb * tb
    if not speed:
        return dist, None
    return dist, np.where(t < t_hold, v0 + hold * th, np.maximum(v1 - decel * tb, 0.0))


def _motion(n: Braking, travel_s: float, t: np.ndarray) -> np.ndarray:
    """Distance travelled at times ``t`` (>= 0) by neighbour ``n`` in the check's manoeuvre."""
    if n.hold_mps2 is None or travel_s <= 0:
        # `_hold_then_brake(v, 0, 0, decel, t)`: its hold terms are 0 at t >= 0, the rest the same
        # operations (a zero's sign aside, which no comparison of the check sees)
        tb = np.minimum(t, n.v_mps / n.decel_mps2)
        return n.v_mps * tb - 0.5 * n.decel_mps2 * tb * tb
    return _hold_then_brake(n.v_mps, n.hold_mps2, travel_s, n.decel_mps2, t, speed=False)[0]


def braking_viable(
    s_m: float,
    v_mps: float,
    length_m: float,
    decel_mps2: float,
    barrier: bf.BarrierParams,
    ip: Braking | None,
    ics: tuple[Braking, ...] = (),
    travel_s: float = 0.0,
    accel_mps2: float = 0.0,
    ic_rear_m: float = 0.0,
) -> bool:
    """Whether an ego at arc length ``s_m`` (on a road of arc length ``length_m``) with speed
    ``v_mps`` keeps every barrier while it brakes at ``decel_mps2`` to a stop and its
    neighbours brake as hard as they may (`Braking`): the rear-end barrier to ``ip`` at
    every instant until both stand, the merge barrier to each vehicle of ``ics`` (every
    vehicle of the other road ahead of it in the order) while the ego is before MP, and,
    once the ego is past MP, the rear-end barrier to each of them too (on the exit it is a
    leader of the ego's path; its rear point lies ``ic_rear_m`` behind its front: length plus
    clearance). The merge barrier at MP leaves a gap of φ_r v + δ, which is short of the
    rear-end barrier's sqrt(a_e²) v + ``ic_rear_m`` at high speed (1.2 v + 3.74 m against
    1.22 v + 3.4 m with the defaults): without the last check, a manoeuvre that keeps the
    merge barrier to MP can break the rear-end barrier just past it.

    This is the backup-set condition of the admission (`entry.check = "viable"`): braking
    is always available (the box holds ``a_min``), and a leader that brakes later or less
    hard than assumed is only further ahead, so a state that passes stays one that passes
    while the ego brakes (docs/method.md, "What is guaranteed").

    ``travel_s`` > 0 checks the manoeuvre that first holds ``accel_mps2`` for ``travel_s``
    (the step an input is applied for) and brakes after it, against neighbours that hold
    their own input of the step where it is known and brake after it (else brake from now):
    the safety filter of `cosim.simulation` (is the MPC's input safe to apply?)."""
    if ip is not None or ics:  # the kernel's one-row call (None: the batch path decides)
        verdict = viability_kernel.viable_one(
            s_m, v_mps, length_m, decel_mps2, barrier, ip, tuple(ics), travel_s, float(accel_mps2),
            ic_rear_m, _KERNEL_CONSTANTS,
        )  # fmt: skip
        if verdict is not None:
            return verdict
    return bool(
        braking_viable_many(
            s_m, v_mps, length_m, decel_mps2, barrier, ip, ics, travel_s, np.array([accel_mps2]), ic_rear_m
        )[0]
    )


def braking_viable_many(
    s_m: float,
    v_mps: float,
    length_m: float,
    decel_mps2: float,
    barrier: bf.BarrierParams,
    ip: Braking | None,
    ics: tuple[Braking, ...],
    travel_s: float,
    accels_mps2: np.ndarray,
    ic_rear_m: float = 0.0,
    *,
    compiled: bool = True,
) -> np.ndarray:
    """`braking_viable` for each acceleration of ``accels_mps2`` (k,) held over ``travel_s``:
    a (k,) bool array, in one vectorised evaluation (the safety filter's bisection asks for
    many). Each row is checked at the times `braking_viable` would check it alone
    (``VIABILITY_SAMPLE_S`` apart up to that row's stop, and the stop), with the same
    floating-point operations, so each verdict is the scalar check's. By the compiled kernel
    (`viability_kernel`: the same operations in C, no NumPy call per term) where it is
    available, else (or with ``compiled=False``: the kernel's oracle in the tests) NumPy."""
    neighbours = ((ip,) if ip else ()) + tuple(ics)
    acc = np.asarray(accels_mps2, dtype=float)[:, None]  # (k, 1)
    if not neighbours:  # nothing to keep a barrier to
        return np.ones(acc.shape[0], dtype=bool)
    if compiled:
        out = viability_kernel.viable_rows(
            s_m, v_mps, length_m, decel_mps2, barrier, ip, tuple(ics), travel_s, acc[:, 0], ic_rear_m,
            _KERNEL_CONSTANTS,
        )  # fmt: skip
        if out is not None:
            return out
    t_neighbours = max(travel_s + n.v_mps / n.decel_mps2 + 1.0 for n in neighbours)
    hold: float | np.ndarray
    if acc.shape[0] == 1:  # one row: Python floats where the scalar check had them (fewer NumPy calls)
        hold = float(acc[0, 0])
        t_stop1 = max(travel_s + max(v_mps + max(hold, 0.0) * travel_s, 0.0) / decel_mps2, t_neighbours)
        t = np.append(np.arange(0.0, t_stop1, VIABILITY_SAMPLE_S), t_stop1)[None, :]
    else:
        hold = acc
        t_end = travel_s + np.maximum(v_mps + np.maximum(acc, 0.0) * travel_s, 0.0) / decel_mps2
        t_stop = np.maximum(t_end, t_neighbours)
        # each row's samples: arange(0, its t_stop, VIABILITY_SAMPLE_S) (a prefix of the longest
        # row's: numpy's arange is start + i * step, of length ceil(t_stop / step)), padded with
        # its own t_stop (a repeated sample changes no verdict), then its t_stop
        grid = np.arange(0.0, float(t_stop.max()), VIABILITY_SAMPLE_S)
        t = np.where(np.arange(grid.size) < np.ceil(t_stop / VIABILITY_SAMPLE_S), grid, t_stop)
        t = np.concatenate((t, t_stop), axis=1)
    travelled, v = _hold_then_brake(v_mps, hold, travel_s, decel_mps2, t)
    a2 = barrier.ellipse_a2_s2
    bad = np.zeros(acc.shape[0], dtype=bool)
    if ip is not None:
        gap = ip.pos_m + _motion(ip, travel_s, t) - (s_m + travelled) - VIABILITY_MARGIN_M
        bad |= (gap < 0).any(axis=1) | (gap * gap / a2 - v * v < -CONTRACT_TOL).any(axis=1)
        if bad.all():
            return ~bad
    d = length_m - (s_m + travelled)
    before = d > 0
    for ic in ics:
        d_c = ic.pos_m - _motion(ic, travel_s, t)
        b = d - d_c - barrier.phi_r_s * (length_m - d) / length_m * v - barrier.delta_m - VIABILITY_MARGIN_M
        bad |= ((b < -CONTRACT_TOL) & before).any(axis=1)
        past = ~before  # the ego on the exit: the other-road vehicle is a rear-end leader there
        if past.any():
            gap = (d - d_c) - ic_rear_m - VIABILITY_MARGIN_M
            bad |= ((gap < 0) & past).any(axis=1) | ((gap * gap / a2 - v**2 < -CONTRACT_TOL) & past).any(
                axis=1
            )
        if bad.all():
            break
    return ~bad


def filter_viable(
    s_m: float,
    v_mps: float,
    length_m: float,
    decel_mps2: float,
    barrier: bf.BarrierParams,
    neighbours: tuple[Braking | None, tuple[Braking, ...]],
    travel_s: float,
    accel_mps2: float,
    lo: float,
    bisections: int,
    ic_rear_m: float = 0.0,
    *,
    compiled: bool = True,
) -> tuple[bool, float]:
    """The safety filter's two questions: whether ``accel_mps2`` held over ``travel_s`` is
    viable (`braking_viable`), and when it is not, the largest viable acceleration in
    [``lo``, ``accel_mps2``] (`bisect_viable`): ``(viable, that acceleration, or accel_mps2
    when viable)``. One kernel call where the kernel decides both (the same rows, the same
    results), else the two calls."""
    ip, ics = neighbours
    if compiled and (ip is not None or ics):
        out = viability_kernel.filter_accel(
            s_m, v_mps, length_m, decel_mps2, barrier, ip, tuple(ics), travel_s, float(accel_mps2), lo,
            bisections, ic_rear_m, _KERNEL_CONSTANTS,
        )  # fmt: skip
        if out is not None:
            return out
    viable = braking_viable(
        s_m, v_mps, length_m, decel_mps2, barrier, ip, ics, travel_s=travel_s, accel_mps2=accel_mps2,
        ic_rear_m=ic_rear_m,
    )  # fmt: skip
    if viable:
        return True, accel_mps2
    return False, bisect_viable(
        s_m, v_mps, length_m, decel_mps2, barrier, neighbours, travel_s, lo, accel_mps2, bisections,
        ic_rear_m, compiled=compiled,
    )  # fmt: skip


def bisect_viable(
    s_m: float,
    v_mps: float,
    length_m: float,
    decel_mps2: float,
    barrier: bf.BarrierParams,
    neighbours: tuple[Braking | None, tuple[Braking, ...]],
    travel_s: float,
    lo: float,
    hi: float,
    bisections: int,
    ic_rear_m: float = 0.0,
    *,
    compiled: bool = True,
) -> float:
    """The largest viable acceleration held over ``travel_s`` in [``lo``, ``hi``] by bisection
    (the safety filter's): ``lo`` when ``lo`` itself is not viable; else ``bisections`` halvings,
    each keeping the upper half when its midpoint is viable (`braking_viable` with
    ``neighbours`` = (i_p, the other road's vehicles ahead)).

    Every midpoint the bisection could visit (a tree of 2^bisections - 1, each computed as
    the sequential bisection computes it) is checked with ``lo`` in ONE `braking_viable_many`
    call, then the tree is walked: the sequential bisection's result bit for bit, in one
    vectorised call instead of ``bisections + 1`` (``tests/control/test_viability_batch.py``).
    The compiled kernel (`viability_kernel`, where available and ``compiled``) runs the
    sequential bisection itself: ``bisections + 1`` rows, the same result."""
    ip, ics = neighbours
    if compiled and (ip is not None or ics):
        res = viability_kernel.bisect(
            s_m, v_mps, length_m, decel_mps2, barrier, ip, tuple(ics), travel_s, lo, hi, bisections,
            ic_rear_m, _KERNEL_CONSTANTS,
        )  # fmt: skip
        if res is not None:
            return res
    mids: list[float] = []  # heap order: node j's halves are 2j + 1 (lower) and 2j + 2 (upper)
    bounds = [(lo, hi)]
    for j in range(2**bisections - 1):
        a, b = bounds[j]
        mid = 0.5 * (a + b)
        mids.append(mid)
        bounds += [(a, mid), (mid, b)]
    ok = braking_viable_many(
        s_m, v_mps, length_m, decel_mps2, barrier, ip, ics, travel_s, np.array([lo, *mids]), ic_rear_m,
        compiled=compiled,
    )  # fmt: skip
    if not ok[0]:
        return lo
    j = 0
    for _ in range(bisections):
        if ok[1 + j]:
            lo, j = mids[j], 2 * j + 2
        else:
            j = 2 * j + 1
    return lo
