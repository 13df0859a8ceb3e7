"""The same MPC-CBF formulated "the reference way", for verdicts and speed comparisons.

What the paper's authors do every control step: build a fresh ``casadi.Opti`` with
the numbers of this step baked in, *hard* CBF constraints (no slacks), and solve it
with IPOPT's default options. A step is *infeasible* for the reference when IPOPT
does not report success.

The constraints are written here a second time, independently of `mpc.stage_function`
and of `barriers`: every barrier from the paper's formula, every Lie derivative
expanded by hand (`stage_terms`), the RK4 step of the vehicle model re-written. Only
the numbers are shared with `mpc.MPC` -- θ, ``x_0`` and the per-stage parameter rows
of `MPC.parameters` (neighbour predictions, on/off flags, boundary quadrics) -- so a
wrong formula in either formulation shows as a differing verdict in
``benchmarks/mpc_solve.py`` and as differing values in
``tests/control/test_stage_function.py``.

Only benchmarks and tests use it: it is ~100x slower than `mpc.MPC`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from cavmerge.control.barriers import BarrierParams
from cavmerge.control.dynamics import NU, NX, VehicleLimits
from cavmerge.control.mpc import MPC, MPCSettings
from cavmerge.control.params import STAGE, stages
from cavmerge.control.prediction import MergeNeighbour
from cavmerge.control.theta import Theta


def _alpha(family: str, p: Any, b: Any) -> Any:
    """Class-K function p b, p b |b| or p b^3 (written out again, see `barriers.CLASS_K`)."""
    if family == "linear":
        return p * b
    if family == "quadratic":
        return p * b * ca.fabs(b)
    if family == "cubic":
        return p * b * b * b
    raise ValueError(f"unknown class-K family {family!r}")


def _d_alpha(family: str, p: Any, b: Any) -> Any:
    """d alpha / d b (for the second-order HOCBF's chain rule)."""
    if family == "linear":
        return p
    if family == "quadratic":
        return 2 * p * ca.fabs(b)
    return 3 * p * b * b


def stage_terms(
    x: Any,
    u: Any,
    e: Any,
    row: Any,
    theta: Any,
    road: Any,
    limits: VehicleLimits,
    prm: BarrierParams,
    settings: MPCSettings,
) -> dict[str, Any]:
    """Every constraint and cost term of one stage, by hand (CasADi MX/SX/DM or floats).

    ``row`` is one per-stage parameter row of `MPC.parameters` (its fields named by
    `params.STAGE`: i_p's state, rear on/off, d_c, v_c, merge on/off, left and right
    quadrics, is_line, radius),
    ``theta`` the 13 θ values, ``road`` (radius, arc length) of the ego's road.
    Returns the CBF/HOCBF conditions (``>= 0``, already multiplied by their on/off
    flag), the barriers themselves (rear and merge less the back-off), the heading
    error, the two CLF conditions (``<= 0``) and the stage cost.
    """
    th = dict(zip(Theta.names(), [theta[i] for i in range(Theta.size())], strict=True))
    px, py, psi, v = x[0], x[1], x[2], x[3]
    a, steer = u[0], u[1]
    wb = limits.l_f_m + limits.l_r_m
    c, s = ca.cos(psi), ca.sin(psi)
    xd, yd, psid = v * c, v * s, v * steer / wb  # the bicycle model of SPEC §2
    xdd = a * c - v * s * psid
    ydd = a * s + v * c * psid
    fam = prm.class_k

    # rear end: b1 = D^2 / a_e^2 - v^2 (lane) or dx^2 / a_e^2 + dy^2 / b_e^2 - v^2 (xy)
    ip = row[STAGE["ip"]]
    lx, ly, lpsi, lv = ip[0], ip[1], ip[2], ip[3]
    dx, dy = px - lx, py - ly
    dxd, dyd = xd - lv * ca.cos(lpsi), yd - lv * ca.sin(lpsi)  # the leader keeps its heading
    if prm.rear_frame == "xy":
        b_rear = dx * dx / prm.ellipse_a2_s2 + dy * dy / prm.ellipse_b2_s2 - v * v
        b_rear_dot = 2 * dx * dxd / prm.ellipse_a2_s2 + 2 * dy * dyd / prm.ellipse_b2_s2 - 2 * v * a
    else:
        D = dx * ca.cos(lpsi) + dy * ca.sin(lpsi)
        Dd = dxd * ca.cos(lpsi) + dyd * ca.sin(lpsi)
        b_rear = D * D / prm.ellipse_a2_s2 - v * v
        b_rear_dot = 2 * D * Dd / prm.ellipse_a2_s2 - 2 * v * a
    z_rear = b_rear_dot + _alpha(fam, th["alpha_rear"], b_rear)

    # merge: b2 = d_i - d_c - phi_r (L - d_i) / L v - delta, d_i = R atan2(x, R - y)
    R, L = road[0], road[1]
    d_c, v_c = row[STAGE["d_c"]], row[STAGE["v_c"]]
    q = R - py
    d_i = R * ca.atan2(px, q)
    d_i_dot = R * (xd * q + px * yd) / (px * px + q * q)
    b_merge = d_i - d_c - prm.phi_r_s * (L - d_i) / L * v - prm.delta_m
    b_merge_dot = d_i_dot + v_c - prm.phi_r_s / L * ((L - d_i) * a - d_i_dot * v)
    z_merge = b_merge_dot + _alpha(fam, th["alpha_merge"], b_merge)

    # road boundaries: quadric k |p|^2 + n . p + e, relative degree 2
    def boundary(k: Any, nx: Any, ny: Any, e0: Any, p1: Any, p2: Any) -> tuple[Any, Any]:
        b = k * (px * px + py * py) + nx * px + ny * py + e0
        gx, gy = 2 * k * px + nx, 2 * k * py + ny
        bd = gx * xd + gy * yd
        bdd = 2 * k * (xd * xd + yd * yd) + gx * xdd + gy * ydd
        z1 = bd + _alpha(fam, p1, b)
        z1d = bdd + _d_alpha(fam, p1, b) * bd
        return b, z1d + _alpha(fam, p2, z1)

    left, right = row[STAGE["left"]], row[STAGE["right"]]
    b_left, z_left = boundary(left[0], left[1], left[2], left[3], th["alpha1_left"], th["alpha2_left"])
    b_right, z_right = boundary(
        right[0], right[1], right[2], right[3], th["alpha1_right"], th["alpha2_right"]
    )

    # speed bounds: vdot = a
    z_vmin = a + _alpha(fam, th["alpha_speed"], v - limits.v_min_mps)
    z_vmax = -a + _alpha(fam, th["alpha_speed"], limits.v_max_mps - v)

    # CLFs: V_v = (v - v_des)^2, V_psi = (psi - psi_ref)^2, psi_ref = tangent + atan(offset / la)
    is_line, rad = row[STAGE["seg_line"]], row[STAGE["seg_r"]]
    la = settings.heading_lookahead_m
    qa = rad - py
    rho = ca.sqrt(px * px + qa * qa)
    rho_dot = (px * xd - qa * yd) / rho
    tangent = is_line * np.pi + (1 - is_line) * (np.pi + ca.atan2(px, qa))
    tangent_dot = (1 - is_line) * (xd * qa + px * yd) / (rho * rho)
    offset = is_line * py + (1 - is_line) * (rad - rho)
    offset_dot = is_line * yd - (1 - is_line) * rho_dot
    psi_ref = tangent + ca.atan(offset / la)
    psi_ref_dot = tangent_dot + (offset_dot / la) / (1 + (offset / la) ** 2)
    err_v, err_psi = v - limits.v_des_mps, psi - psi_ref
    clf_v = 2 * err_v * a + th["c_v"] * err_v**2 - e[0]
    clf_psi = 2 * err_psi * (psid - psi_ref_dot) + th["c_psi"] * err_psi**2 - e[1]

    rear_on, merge_on = row[STAGE["rear_on"]], row[STAGE["merge_on"]]
    eps = settings.barrier_backoff
    cost = (
        th["w_accel"] * a * a
        + th["w_steer"] * steer * steer
        + th["w_ev"] * e[0] * e[0]
        + th["w_epsi"] * e[1] * e[1]
        + settings.w_lateral * offset * offset
    )
    return {
        "safety": [rear_on * z_rear, merge_on * z_merge, z_left, z_right, z_vmin, z_vmax],
        "barrier": [rear_on * (b_rear - eps), merge_on * (b_merge - eps), b_left, b_right],
        "heading_error": psi - tangent,
        "clf": [clf_v, clf_psi],
        "cost": cost,
    }


def rk4(x: Any, u: Any, dt: float, wheelbase: float) -> Any:
    """One RK4 step of the bicycle model (written out again, see `dynamics.rk4_step`)."""

    def f(z: Any) -> Any:
        return ca.vertcat(z[3] * ca.cos(z[2]), z[3] * ca.sin(z[2]), z[3] * u[1] / wheelbase, u[0])

    k1 = f(x)
    k2 = f(x + dt / 2 * k1)
    k3 = f(x + dt / 2 * k2)
    k4 = f(x + dt * k3)
    return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


@dataclass(frozen=True)
class ReferenceResult:
    u: np.ndarray  # (2,) first input (NaN when IPOPT failed)
    success: bool
    status: str
    solve_ms: float  # build + solve wall time [ms]


def solve_reference(
    mpc: MPC,
    x0: np.ndarray,
    road: str,
    theta: Theta,
    ip: np.ndarray | None = None,
    ic: MergeNeighbour | None = None,
    guess: np.ndarray | None = None,
    max_iter: int = 3000,
) -> ReferenceResult:
    """Build an ``Opti`` for this one step and solve it with default IPOPT.

    ``guess``: primal vector in `mpc`'s layout to seed the states and inputs (the same
    forward simulation `mpc` would start from, if None).
    """
    t0 = time.perf_counter()
    pb = mpc.problem
    N = pb.N
    x0 = np.asarray(x0, dtype=float)
    if guess is None:
        guess = mpc._initial_guess(object(), road, x0)
    p = mpc.parameters(x0, road, theta, ip, ic, guess)
    th, road_p = p[pb.layout["theta"]], p[pb.layout["road"]]
    stage_p = stages(p, N)
    lim, st = mpc.limits, mpc.settings

    def terms(x: Any, u: Any, e: Any, h: int) -> dict[str, Any]:
        return stage_terms(x, u, e, stage_p[h], th, road_p, lim, mpc.barrier, st)

    # MPCSettings.state_barriers = "inside": a predicted b >= 0 only while it holds at x_0
    hold = [True] * 4
    if st.state_barriers == "inside":
        now = terms(x0, np.zeros(NU), np.zeros(2), 0)["barrier"]
        hold = [float(now[0]) + st.barrier_backoff >= 0, float(now[1]) + st.barrier_backoff >= 0]
        hold += [float(now[2]) >= 0, float(now[3]) >= 0]

    opti = ca.Opti()
    X = opti.variable(NX, N + 1)
    U = opti.variable(NU, N)
    E = opti.variable(2, N)
    J = 0
    opti.subject_to(X[:, 0] == x0)
    for h in range(N):
        opti.subject_to(X[:, h + 1] == rk4(X[:, h], U[:, h], st.dt_s, lim.l_f_m + lim.l_r_m))
        opti.subject_to(opti.bounded(lim.a_min_mps2, U[0, h], lim.a_max_mps2))
        opti.subject_to(opti.bounded(-lim.steer_max_rad, U[1, h], lim.steer_max_rad))
        t = terms(X[:, h], U[:, h], E[:, h], h)
        if h >= 1:
            psi_max = st.heading_error_max_rad
            opti.subject_to(opti.bounded(-psi_max, t["heading_error"], psi_max))
        rear_on, merge_on = stage_p[h][STAGE["rear_on"]] > 0, stage_p[h][STAGE["merge_on"]] > 0
        for j, on in enumerate((rear_on, merge_on, True, True, True, True)):
            if on:
                opti.subject_to(t["safety"][j] >= 0)
                if h >= 1 and j < 4 and hold[j]:
                    opti.subject_to(t["barrier"][j] >= 0)
        opti.subject_to(t["clf"][0] <= 0)
        opti.subject_to(t["clf"][1] <= 0)
        J += t["cost"]
        opti.set_initial(X[:, h], guess[pb.ix[h]])
        opti.set_initial(U[:, h], guess[pb.iw[h]][:NU])
    opti.set_initial(X[:, N], guess[pb.ix[N]])
    opti.minimize(J)
    opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes", "max_iter": max_iter})
    try:
        sol = opti.solve()
        u = np.asarray(sol.value(U[:, 0])).ravel()
        status = opti.stats()["return_status"]
        ok = bool(opti.stats()["success"])
    except RuntimeError:
        u = np.full(NU, np.nan)
        status = opti.stats().get("return_status", "exception")
        ok = False
    return ReferenceResult(u=u, success=ok, status=str(status), solve_ms=(time.perf_counter() - t0) * 1e3)
