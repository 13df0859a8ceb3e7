"""Barrier functions, Lie derivatives by AD, HOCBF structure, class-K families (SPEC §4)."""

import casadi as ca
import numpy as np
import pytest

from cavmerge.control import barriers as bf
from cavmerge.control.dynamics import VehicleLimits, drift_and_input_matrix
from cavmerge.control.geometry import MergeGeometry

GEOM = MergeGeometry()
LIM = VehicleLimits()
PRM = bf.BarrierParams()


def state(road, s, offset=0.0, v=10.0, dpsi=0.0):
    x, y = GEOM.point(road, s)
    psi = GEOM.heading(road, s)
    return np.array([x + offset * np.sin(psi), y - offset * np.cos(psi), psi + dpsi, v])


# ------------------------------------------------------------------ safe / unsafe
def test_rear_end_sign():
    ego = state("merge", 30.0, v=10.0)
    far = state("merge", 50.0, v=10.0)  # 20 m ahead: 400/1.5 - 100 > 0
    near = state("merge", 36.0, v=10.0)  # 6 m ahead: 36/1.5 - 100 < 0
    assert bf.rear_end(ego, far, PRM) > 0
    assert bf.rear_end(ego, near, PRM) < 0
    assert bf.rear_end(state("merge", 30.0, v=0.0), near, PRM) > 0  # standing still is safe


def test_merge_sign():
    ego = state("merge", 60.0, v=10.0)  # d_i = 44.72
    s_ego = 60.0
    phi = PRM.phi_r_s * s_ego / GEOM.merge.arc_length_m
    d_i = GEOM.merge.arc_length_m - s_ego
    safe_dc = d_i - phi * 10.0 - PRM.delta_m - 1.0
    unsafe_dc = d_i - phi * 10.0 - PRM.delta_m + 1.0
    R, L = GEOM.merge.radius_m, GEOM.merge.arc_length_m
    assert bf.merge(ego, safe_dc, R, L, PRM, np) == pytest.approx(1.0, abs=1e-9)
    assert bf.merge(ego, unsafe_dc, R, L, PRM, np) == pytest.approx(-1.0, abs=1e-9)


@pytest.mark.parametrize("road", ["main", "merge"])
@pytest.mark.parametrize("s", [10.0, 80.0, 125.0])
def test_boundaries_sign(road, s):
    seg = GEOM.segment(road, s)
    for off, left_ok, right_ok in [
        (0.0, True, True),
        (2.4, True, True),
        (-2.4, True, True),
        (2.7, False, True),
        (-2.7, True, False),
    ]:
        x = state(road, s, offset=off)
        assert (bf.boundary(x, seg.left) >= 0) == left_ok, off
        assert (bf.boundary(x, seg.right) >= 0) == right_ok, off


def test_speed_sign():
    assert bf.speed_min(np.array([0, 0, 0, 3.0]), 0.0) > 0
    assert bf.speed_min(np.array([0, 0, 0, -0.1]), 0.0) < 0
    assert bf.speed_max(np.array([0, 0, 0, 19.0]), 20.0) > 0
    assert bf.speed_max(np.array([0, 0, 0, 21.0]), 20.0) < 0


# ------------------------------------------------------------ Lie derivatives
def _fd_along(fun, z, zdot, h=1e-6):
    return (fun(z + h * zdot) - fun(z - h * zdot)) / (2 * h)


def _ego_motion():
    x = ca.SX.sym("x", 4)
    u = ca.SX.sym("u", 2)
    f, g = drift_and_input_matrix(x, LIM.wheelbase_m)
    return x, u, f + ca.mtimes(g, u)


CASES = ["rear", "merge", "left_arc", "right_arc", "left_line", "v_max"]


@pytest.mark.parametrize("case", CASES)
def test_lie_derivatives_match_finite_differences(case):
    """d/dt b by AD equals the central difference along the joint motion (1e-6 rel.)."""
    x, u, xdot = _ego_motion()
    xo = ca.SX.sym("xo", 4)  # the other vehicle (rear) or [d_c, v_c, -, -] (merge)
    xo_dot = ca.vertcat(xo[3] * ca.cos(xo[2]), xo[3] * ca.sin(xo[2]), 0, 0)
    R, L = GEOM.merge.radius_m, GEOM.merge.arc_length_m
    if case == "rear":
        b = bf.rear_end(x, xo, PRM)
    elif case == "merge":
        b = bf.merge(x, xo[0], R, L, PRM)
        xo_dot = ca.vertcat(-xo[1], 0, 0, 0)
    elif case.endswith("arc"):
        b = bf.boundary(x, getattr(GEOM.segment("merge", 40.0), case.split("_")[0]))
    elif case == "left_line":
        b = bf.boundary(x, GEOM.segment("merge", 120.0).left)
    else:
        b = bf.speed_max(x, LIM.v_max_mps)
    motion = [(x, xdot), (xo, xo_dot)]
    b1 = bf.time_derivative(b, motion)
    b2 = bf.time_derivative(b1, motion)
    z = ca.vertcat(x, xo)
    zdot = ca.vertcat(xdot, xo_dot)
    F = ca.Function("F", [z, u], [b, b1, b2, zdot])
    rng = np.random.default_rng(3)
    for _ in range(5):
        zv = np.concatenate(
            [
                state(
                    "merge",
                    rng.uniform(5, 100),
                    rng.uniform(-2, 2),
                    rng.uniform(3, 18),
                    rng.uniform(-0.2, 0.2),
                ),
                state("merge", rng.uniform(5, 100), 0.0, rng.uniform(3, 18)),
            ]
        )
        if case == "merge":
            zv[4:6] = (rng.uniform(0, 80), rng.uniform(3, 18))
        uv = rng.uniform([-5, -0.7], [4, 0.7])
        _, d1, d2, zd = (np.asarray(o).ravel() for o in F(zv, uv))
        fd1 = _fd_along(lambda q, uv=uv: float(F(q, uv)[0]), zv, zd)
        fd2 = _fd_along(lambda q, uv=uv: float(F(q, uv)[1]), zv, zd)
        assert d1[0] == pytest.approx(fd1, rel=1e-6, abs=1e-7)
        assert d2[0] == pytest.approx(fd2, rel=1e-6, abs=1e-6)


def test_hocbf_boundary_has_input_in_zeta2_only():
    x, u, xdot = _ego_motion()
    p1, p2 = ca.SX.sym("p1"), ca.SX.sym("p2")
    alpha = bf.class_k("linear")
    for coeffs in (
        GEOM.segment("main", 50.0).left,
        GEOM.segment("merge", 50.0).right,
        GEOM.segment("merge", 130.0).left,
    ):
        b = bf.boundary(x, coeffs)
        _z0, z1, z2 = bf.hocbf(b, [lambda q: alpha(p1, q), lambda q: alpha(p2, q)], [(x, xdot)])
        assert not ca.depends_on(z1, u)
        assert ca.depends_on(z2, u)
        assert bf.relative_degree(b, [(x, xdot)], u) == 2
    xo = ca.SX.sym("xo", 4)
    assert bf.relative_degree(bf.rear_end(x, xo, PRM), [(x, xdot)], u) == 1
    assert bf.relative_degree(bf.speed_min(x, 0.0), [(x, xdot)], u) == 1


@pytest.mark.parametrize("name", sorted(bf.CLASS_K))
def test_class_k_families(name):
    a = bf.class_k(name)
    bs = np.linspace(-3, 3, 61)
    vals = np.array([a(2.0, b) for b in bs])
    assert a(2.0, 0.0) == 0.0
    assert np.all(np.diff(vals) > 0)
    sym = ca.SX.sym("b")
    assert float(ca.Function("a", [sym], [a(2.0, sym)])(1.5)) == pytest.approx(a(2.0, 1.5))


def test_unknown_class_k_is_refused():
    from cavmerge.errors import ConfigError

    with pytest.raises(ConfigError, match="class-K"):
        bf.BarrierParams(class_k="sigmoid")


def test_heading_reference_points_back_to_the_centreline():
    for road, s in (("merge", 50.0), ("main", 90.0), ("main", 130.0)):
        seg = GEOM.segment(road, s)
        on = state(road, s)
        assert bf.heading_reference(on, seg.radius_m, seg.is_line, 8.0, np) == pytest.approx(
            GEOM.heading(road, s), abs=1e-9
        )
        inner = state(road, s, offset=1.0)  # towards the inner side -> steer outwards (heading up)
        assert bf.heading_reference(inner, seg.radius_m, seg.is_line, 8.0, np) > GEOM.heading(road, s)
