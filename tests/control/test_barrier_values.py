"""Exact values of every barrier, CLF, HOCBF and Φ(s), against numbers worked out by hand.

Each expected value is written from the paper's formula with literal numbers (never
through `barriers`), so an inverted factor, a swapped axis, a constant Φ or a wrong
sign changes a number here. Both array namespaces (NumPy for the metrics, CasADi for
the MPC) are checked where a function has both paths.
"""

import math

import casadi as ca
import numpy as np
import pytest

from cavmerge.control import barriers as bf
from cavmerge.control.dynamics import drift_and_input_matrix
from cavmerge.errors import ConfigError

WB = 0.78  # [m] wheelbase of the (ref) vehicle
PRM = bf.BarrierParams(ellipse_a2_s2=2.0, ellipse_b2_s2=0.5)  # unequal axes: a swap shows
XY = bf.BarrierParams(ellipse_a2_s2=2.0, ellipse_b2_s2=0.5, rear_frame="xy")


def cas(fun, *args):
    """``fun`` evaluated through CasADi SX symbols (the MPC's path)."""
    syms = [ca.SX.sym(f"a{i}", np.size(a)) for i, a in enumerate(args)]
    f = ca.Function("f", syms, [fun(*syms)])
    return float(f(*[np.atleast_1d(np.asarray(a, dtype=float)) for a in args]))


EGO = np.array([3.0, 1.0, math.pi, 4.0])
LEAD = np.array([-2.0, 0.0, math.pi / 3, 5.0])


# ---------------------------------------------------------------- rear end
def test_rear_end_xy_ellipse_value():
    # dx = 5, dy = 1: 25 / 2 + 1 / 0.5 - 4^2
    want = 25 / 2 + 1 / 0.5 - 16
    assert bf.rear_end(EGO, LEAD, XY) == pytest.approx(want, abs=1e-12)
    assert cas(lambda a, b: bf.rear_end(a, b, XY), EGO, LEAD) == pytest.approx(want, abs=1e-12)


def test_rear_end_lane_frame_value():
    # gap along the leader's heading pi/3: 5 cos(pi/3) + 1 sin(pi/3)
    d_long = 5 * 0.5 + 1 * math.sqrt(3) / 2
    want = d_long**2 / 2 - 16
    assert bf.rear_end(EGO, LEAD, PRM) == pytest.approx(want, abs=1e-12)
    assert cas(lambda a, b: bf.rear_end(a, b, PRM), EGO, LEAD) == pytest.approx(want, abs=1e-12)
    # the ego's own heading and the leader's speed do not enter b1
    other = EGO.copy()
    other[2] = 0.3
    lead = LEAD.copy()
    lead[3] = 0.0
    assert bf.rear_end(other, lead, PRM) == pytest.approx(want, abs=1e-12)


def test_rear_end_frames_agree_on_the_exit():
    ego, lead = np.array([-3.0, 0.0, math.pi, 6.0]), np.array([-10.0, 0.0, math.pi, 6.0])
    assert bf.rear_end(ego, lead, PRM) == pytest.approx(49 / 2 - 36, abs=1e-12)
    assert bf.rear_end(ego, lead, XY) == pytest.approx(49 / 2 - 36, abs=1e-12)


# ------------------------------------------------------------------ merge
R, L = 100.0, 104.72


def on_arc(g, v, rho=R):
    """State on the circle of radius ``rho`` about (0, R), at angle ``g`` before MP."""
    return np.array([rho * math.sin(g), R - rho * math.cos(g), math.pi + g, v])


def test_distance_to_mp_on_arc_is_r_times_angle():
    assert bf.distance_to_mp_on_arc(on_arc(0.3, 1.0), R, np) == pytest.approx(30.0, abs=1e-12)
    assert cas(lambda x: bf.distance_to_mp_on_arc(x, R), on_arc(0.3, 1.0)) == pytest.approx(30.0, abs=1e-12)
    assert bf.distance_to_mp_on_arc(on_arc(-0.05, 1.0), R, np) == pytest.approx(-5.0, abs=1e-12)


@pytest.mark.parametrize(
    ("g", "phi"),
    [
        (L / R, 0.0),  # at the origin, s = 0: Phi = 0
        (0.3, 1.2 * (L - 30.0) / L),  # Phi(s) = phi_r s / L
        (0.0, 1.2),  # at MP, s = L: Phi = phi_r
    ],
)
def test_merge_value_and_phi(g, phi):
    prm = bf.BarrierParams(phi_r_s=1.2, delta_m=3.74)
    x, d_c = on_arc(g, 10.0), 5.0
    d_i = R * g
    want = d_i - d_c - phi * 10.0 - 3.74
    assert bf.merge(x, d_c, R, L, prm, np) == pytest.approx(want, abs=1e-9)
    assert cas(lambda a: bf.merge(a, d_c, R, L, prm), x) == pytest.approx(want, abs=1e-9)


def test_merge_reaction_time_and_distance_enter_once():
    x = on_arc(0.3, 10.0)
    base = bf.merge(x, 5.0, R, L, bf.BarrierParams(phi_r_s=0.0, delta_m=0.0), np)
    assert base == pytest.approx(25.0, abs=1e-9)
    assert bf.merge(x, 5.0, R, L, bf.BarrierParams(phi_r_s=0.0, delta_m=2.0), np) == pytest.approx(23.0)
    phi_only = bf.merge(x, 5.0, R, L, bf.BarrierParams(phi_r_s=2.0, delta_m=0.0), np)
    assert phi_only == pytest.approx(25.0 - 2.0 * (L - 30.0) / L * 10.0, abs=1e-9)


# ------------------------------------------------------ boundary, speed
def test_boundary_quadric_value():
    x = np.array([1.0, 2.0, 0.0, 0.0])
    coeffs = (0.5, 2.0, -3.0, 4.0)
    assert bf.boundary(x, coeffs) == pytest.approx(0.5 * 5 + 2 - 6 + 4, abs=1e-12)
    assert cas(lambda a: bf.boundary(a, coeffs), x) == pytest.approx(2.5, abs=1e-12)


def test_speed_barriers_value():
    x = np.array([0.0, 0.0, 0.0, 3.0])
    assert bf.speed_min(x, 1.0) == pytest.approx(2.0)
    assert bf.speed_max(x, 20.0) == pytest.approx(17.0)


# ------------------------------------------------ CLF references
def test_heading_reference_and_offset_on_an_arc():
    g = 0.2
    on = on_arc(g, 5.0)
    inner = on_arc(g, 5.0, rho=98.0)  # 2 m towards the centre
    assert bf.lateral_offset(on, R, 0.0, np) == pytest.approx(0.0, abs=1e-12)
    assert bf.lateral_offset(inner, R, 0.0, np) == pytest.approx(2.0, abs=1e-12)
    assert cas(lambda a: bf.lateral_offset(a, R, 0.0), inner) == pytest.approx(2.0, abs=1e-12)
    assert bf.heading_reference(on, R, 0.0, 8.0, np) == pytest.approx(math.pi + g, abs=1e-12)
    want = math.pi + g + math.atan(2.0 / 8.0)
    assert bf.heading_reference(inner, R, 0.0, 8.0, np) == pytest.approx(want, abs=1e-12)
    assert cas(lambda a: bf.heading_reference(a, R, 0.0, 8.0), inner) == pytest.approx(want, abs=1e-12)


def test_heading_reference_and_offset_on_the_exit():
    x = np.array([-5.0, 0.5, math.pi, 10.0])
    assert bf.lateral_offset(x, R, 1.0, np) == pytest.approx(0.5, abs=1e-12)
    want = math.pi + math.atan(0.5 / 4.0)
    assert bf.heading_reference(x, R, 1.0, 4.0, np) == pytest.approx(want, abs=1e-12)
    assert cas(lambda a: bf.heading_reference(a, R, 1.0, 4.0), x) == pytest.approx(want, abs=1e-12)


# ---------------------------------------------- Lie derivatives, CLF, HOCBF
def ego_motion():
    x, u = ca.SX.sym("x", 4), ca.SX.sym("u", 2)
    f, g = drift_and_input_matrix(x, WB)
    return x, u, [(x, f + ca.mtimes(g, u))]


def evaluate(expr, syms, values):
    return float(ca.Function("f", syms, [expr])(*values))


def test_speed_clf_value():
    x, u, motion = ego_motion()
    e, c = ca.SX.sym("e"), ca.SX.sym("c")
    g = bf.clf_constraint((x[3] - 15.0) ** 2, c, e, motion)
    # 2 (v - 15) a + c (v - 15)^2 - e at v = 10, a = 1, c = 0.5, e = 0.2
    got = evaluate(g, [x, u, c, e], [[0, 0, 0, 10.0], [1.0, 0.3], 0.5, 0.2])
    assert got == pytest.approx(2 * (-5) * 1 + 0.5 * 25 - 0.2, abs=1e-12)


def test_heading_clf_value_on_the_exit():
    x, u, motion = ego_motion()
    psi_ref = bf.heading_reference(x, R, 1.0, 8.0)
    g = bf.clf_constraint((x[2] - psi_ref) ** 2, 1.5, 0.1, motion)
    xv, uv = [-5.0, 0.5, math.pi + 0.1, 10.0], [0.0, 0.2]
    err = 0.1 - math.atan(0.5 / 8.0)
    psi_dot = 10.0 * 0.2 / WB
    ref_dot = (10.0 * math.sin(math.pi + 0.1) / 8.0) / (1 + (0.5 / 8.0) ** 2)
    want = 2 * err * (psi_dot - ref_dot) + 1.5 * err**2 - 0.1
    assert evaluate(g, [x, u], [xv, uv]) == pytest.approx(want, rel=1e-12)


def test_speed_hocbf_value():
    x, u, motion = ego_motion()
    _z0, z1 = bf.hocbf(bf.speed_min(x, 1.0), [lambda b: 0.7 * b], motion)
    assert evaluate(z1, [x, u], [[0, 0, 0, 4.0], [-2.0, 0.0]]) == pytest.approx(-2.0 + 0.7 * 3.0)
    _, zmax = bf.hocbf(bf.speed_max(x, 20.0), [lambda b: 0.7 * b], motion)
    assert evaluate(zmax, [x, u], [[0, 0, 0, 4.0], [-2.0, 0.0]]) == pytest.approx(2.0 + 0.7 * 16.0)


def test_rear_end_cbf_value_hand_expanded():
    x, u, motion = ego_motion()
    xp = ca.SX.sym("xp", 4)
    xp_dot = ca.vertcat(xp[3] * ca.cos(xp[2]), xp[3] * ca.sin(xp[2]), 0, 0)
    z0, z1 = bf.hocbf(bf.rear_end(x, xp, PRM), [lambda b: 0.8 * b], [*motion, (xp, xp_dot)])
    ego, lead, a = [3.0, 1.0, math.pi - 0.1, 4.0], list(LEAD), -1.5
    cp, sp = math.cos(LEAD[2]), math.sin(LEAD[2])
    D = 5 * cp + 1 * sp
    dx_dot = 4.0 * math.cos(math.pi - 0.1) - 5.0 * cp
    dy_dot = 4.0 * math.sin(math.pi - 0.1) - 5.0 * sp
    b = D**2 / 2.0 - 16.0
    b_dot = 2 * D * (dx_dot * cp + dy_dot * sp) / 2.0 - 2 * 4.0 * a
    assert evaluate(z0, [x, xp], [ego, lead]) == pytest.approx(b, rel=1e-12)
    assert evaluate(z1, [x, u, xp], [ego, [a, 0.1], lead]) == pytest.approx(b_dot + 0.8 * b, rel=1e-12)


def test_merge_cbf_value_hand_expanded():
    x, u, motion = ego_motion()
    d_c, v_c = ca.SX.sym("d_c"), ca.SX.sym("v_c")
    prm = bf.BarrierParams(phi_r_s=1.2, delta_m=3.74)
    _, z1 = bf.hocbf(bf.merge(x, d_c, R, L, prm), [lambda b: 0.6 * b], [*motion, (d_c, -v_c)])
    g, v, a, dc, vc = 0.3, 10.0, 0.5, 5.0, 8.0
    px, py = R * math.sin(g), R * (1 - math.cos(g))
    psi = math.pi + g
    xdot, ydot = v * math.cos(psi), v * math.sin(psi)
    d_i = R * g
    d_i_dot = R * (xdot * (R - py) + px * ydot) / (px**2 + (R - py) ** 2)  # d/dt R atan2(x, R - y)
    b = d_i - dc - 1.2 * (L - d_i) / L * v - 3.74
    b_dot = d_i_dot + vc - 1.2 / L * ((L - d_i) * a - d_i_dot * v)
    got = evaluate(z1, [x, u, d_c, v_c], [[px, py, psi, v], [a, 0.2], dc, vc])
    assert d_i_dot == pytest.approx(-v, rel=1e-12)  # on the centre line d shrinks at speed v
    assert got == pytest.approx(b_dot + 0.6 * b, rel=1e-12)


def test_boundary_hocbf_value_hand_expanded():
    x, u, motion = ego_motion()
    k, nx, ny, e = 0.004, 0.1, -0.9, 2.0
    _, z1, z2 = bf.hocbf(bf.boundary(x, (k, nx, ny, e)), [lambda b: 0.5 * b, lambda b: 2.0 * b], motion)
    px, py, psi, v, a, phi = 3.0, 1.5, math.pi + 0.05, 9.0, -1.0, 0.1
    xd, yd, psid = v * math.cos(psi), v * math.sin(psi), v * phi / WB
    xdd = a * math.cos(psi) - v * math.sin(psi) * psid
    ydd = a * math.sin(psi) + v * math.cos(psi) * psid
    b = k * (px**2 + py**2) + nx * px + ny * py + e
    bd = (2 * k * px + nx) * xd + (2 * k * py + ny) * yd
    bdd = 2 * k * (xd**2 + yd**2) + (2 * k * px + nx) * xdd + (2 * k * py + ny) * ydd
    args = [[px, py, psi, v], [a, phi]]
    assert evaluate(z1, [x, u], args) == pytest.approx(bd + 0.5 * b, rel=1e-12)
    assert evaluate(z2, [x, u], args) == pytest.approx(bdd + 0.5 * bd + 2.0 * (bd + 0.5 * b), rel=1e-12)


def test_relative_degree_of_a_barrier_without_input_raises():
    x, u, motion = ego_motion()
    with pytest.raises(ValueError, match="input does not appear within 2 derivatives"):
        bf.relative_degree(x[0] * 0 + 1.0, motion, u, max_degree=2)
    with pytest.raises(ValueError, match="within 6 derivatives"):  # the default cap
        bf.relative_degree(x[0] * 0 + 1.0, motion, u)
    assert bf.relative_degree(x[0], motion, u, max_degree=2) == 2  # the cap itself is reached
    with pytest.raises(ValueError, match="within 1 derivatives"):  # and not passed
        bf.relative_degree(x[0], motion, u, max_degree=1)


# ------------------------------------------------------------- class K
def test_class_k_values_and_odd_symmetry():
    assert bf.class_k("linear")(2.0, -1.5) == pytest.approx(-3.0)
    assert bf.class_k("quadratic")(2.0, -1.5) == pytest.approx(-4.5)  # p b |b|
    assert bf.class_k("quadratic")(2.0, 1.5) == pytest.approx(4.5)
    assert bf.class_k("cubic")(2.0, -1.5) == pytest.approx(-6.75)
    assert cas(lambda b: bf.class_k("quadratic")(2.0, b), -1.5) == pytest.approx(-4.5)
    with pytest.raises(ConfigError, match="linear, quadratic, cubic"):
        bf.class_k("sigmoid")


@pytest.mark.parametrize(
    ("kwargs", "key"),
    [
        (dict(ellipse_a2_s2=0.0), "ellipse"),
        (dict(ellipse_b2_s2=-1.0), "ellipse"),
        (dict(ellipse_b2_s2=0.0), "ellipse"),
        (dict(ellipse_a2_s2=0.0, ellipse_b2_s2=0.0), "ellipse"),
        (dict(phi_r_s=-0.1), "phi_r_s"),
        (dict(delta_m=-1.0), "delta_m"),
        (dict(rear_frame="polar"), "rear_frame"),
    ],
)
def test_barrier_params_are_validated(kwargs, key):
    with pytest.raises(ConfigError, match=rf"^barriers\.{key}"):
        bf.BarrierParams(**kwargs)


def test_barrier_params_accept_the_bounds():
    bf.BarrierParams(ellipse_a2_s2=0.5, ellipse_b2_s2=0.5, phi_r_s=0.5, delta_m=0.5)
    p = bf.BarrierParams(phi_r_s=0.0, delta_m=0.0, class_k="cubic", rear_frame="xy")
    assert (p.phi_r_s, p.delta_m, p.class_k, p.rear_frame) == (0.0, 0.0, "cubic", "xy")
    assert bf.BarrierParams().ellipse_a2_s2 == 1.5 and bf.BarrierParams().ellipse_b2_s2 == 1.0
    assert bf.BarrierParams().phi_r_s == 1.2 and bf.BarrierParams().delta_m == 3.74
