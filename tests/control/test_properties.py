"""Laws the physics gives, checked on many generated cases (hypothesis, fixed seeds):
geometry round trips, Lie derivatives against finite differences, barrier monotonicity,
the θ map and its inverse, the plant's flow property."""

import math

import casadi as ca
import numpy as np
import pytest
from hypothesis import assume, given
from hypothesis import strategies as st

from cavmerge.control import barriers as bf
from cavmerge.control.dynamics import VehicleLimits, drift_and_input_matrix, plant_step
from cavmerge.control.geometry import ROADS, MergeGeometry, boundary_margins, quadric
from cavmerge.control.theta import Theta, ThetaBounds

GEOM = MergeGeometry()
LIM = VehicleLimits()
PRM = bf.BarrierParams()
roads = st.sampled_from(ROADS)


# ------------------------------------------------------------------ geometry
@given(road=roads, s=st.floats(-10.0, 150.0), d=st.floats(-2.4, 2.4))
def test_point_and_offset_round_trip(road, s, d):
    """(s, d) -> point -> (s, d): arc length and signed offset are recovered."""
    x, y = GEOM.point(road, s)
    psi = GEOM.heading(road, s)
    px, py = x + d * math.sin(psi), y - d * math.cos(psi)  # d > 0 towards the inner side
    assume(not (s > GEOM.road(road).arc_length_m and px >= 0.0))  # the exit begins at x < 0
    s2, d2 = GEOM.project(road, px, py)
    assert s2 == pytest.approx(s, abs=1e-9)
    assert d2 == pytest.approx(d, abs=1e-9)
    left, right = boundary_margins(GEOM, road, px, py)
    assert left == pytest.approx(GEOM.half_lane_m - d, abs=1e-9)
    assert right == pytest.approx(GEOM.half_lane_m + d, abs=1e-9)
    assert GEOM.distance_to_mp(road, px, py) == pytest.approx(GEOM.road(road).arc_length_m - s, abs=1e-9)


@given(road=roads, s=st.floats(0.0, 144.0))
def test_point_to_s_to_point(road, s):
    x, y = GEOM.point(road, s)
    assert GEOM.point(road, GEOM.arc_length(road, x, y)) == pytest.approx((x, y), abs=1e-9)


@given(road=roads, s=st.floats(0.5, 143.0), h=st.floats(1e-3, 0.4))
def test_centre_line_has_unit_speed_along_its_heading(road, s, h):
    (x0, y0), (x1, y1) = GEOM.point(road, s - h), GEOM.point(road, s + h)
    chord = math.hypot(x1 - x0, y1 - y0)
    assert chord == pytest.approx(2 * h, rel=1e-4)  # arc length parametrisation
    mid = GEOM.heading(road, s)
    assert math.atan2(y1 - y0, x1 - x0) % (2 * math.pi) == pytest.approx(
        mid % (2 * math.pi), abs=h / 50 + 1e-9
    )


@given(road=roads, s=st.floats(0.0, 144.0), d=st.floats(-2.4, 2.4), backoff=st.floats(0.0, 0.5))
def test_boundary_quadrics_are_signed_distances_to_first_order(road, s, d, backoff):
    x, y = GEOM.point(road, s)
    psi = GEOM.heading(road, s)
    px, py = x + d * math.sin(psi), y - d * math.cos(psi)
    seg = GEOM.segment(road, s, backoff)
    h = GEOM.half_lane_m - backoff
    r = GEOM.road(road).radius_m - GEOM.half_lane_m
    for coeffs, dist in ((seg.left, h - d), (seg.right, h + d)):
        assert quadric(coeffs, px, py) == pytest.approx(dist, abs=dist**2 / (2 * r) + 1e-9)
        assert (quadric(coeffs, px, py) >= 0) == (dist >= 0) or abs(dist) < 1e-9


# --------------------------------------------------------- Lie derivatives
_x, _u = ca.SX.sym("x", 4), ca.SX.sym("u", 2)
_f, _g = drift_and_input_matrix(_x, LIM.wheelbase_m)
_xdot = _f + ca.mtimes(_g, _u)
_o = ca.SX.sym("o", 4)  # the other vehicle's state (rear) or (d_c, v_c, -, -) (merge)
_R, _L = GEOM.merge.radius_m, GEOM.merge.arc_length_m
_SEG = GEOM.segment("merge", 40.0)
_BARRIERS = {
    "rear": (bf.rear_end(_x, _o, PRM), ca.vertcat(_o[3] * ca.cos(_o[2]), _o[3] * ca.sin(_o[2]), 0, 0)),
    "rear_xy": (
        bf.rear_end(_x, _o, bf.BarrierParams(rear_frame="xy")),
        ca.vertcat(_o[3] * ca.cos(_o[2]), _o[3] * ca.sin(_o[2]), 0, 0),
    ),
    "merge": (bf.merge(_x, _o[0], _R, _L, PRM), ca.vertcat(-_o[1], 0, 0, 0)),
    "left": (bf.boundary(_x, _SEG.left), ca.DM.zeros(4)),
    "right": (bf.boundary(_x, _SEG.right), ca.DM.zeros(4)),
    "heading_clf": (
        (_x[2] - bf.heading_reference(_x, _SEG.radius_m, _SEG.is_line, 8.0)) ** 2,
        ca.DM.zeros(4),
    ),
}
_FUNS = {}
for _name, (_b, _odot) in _BARRIERS.items():
    _motion = [(_x, _xdot), (_o, _odot)]
    _FUNS[_name] = ca.Function(_name, [_x, _o, _u], [_b, bf.time_derivative(_b, _motion), _xdot, _odot])


@pytest.mark.parametrize("name", sorted(_BARRIERS))
@given(
    s=st.floats(5.0, 100.0),
    d=st.floats(-2.0, 2.0),
    v=st.floats(1.0, 19.0),
    dpsi=st.floats(-0.3, 0.3),
    gap=st.floats(5.0, 50.0),
    vo=st.floats(0.0, 19.0),
    u=st.tuples(st.floats(-5.0, 4.0), st.floats(-0.7, 0.7)),
)
def test_lie_derivative_is_the_rate_along_the_motion(name, s, d, v, dpsi, gap, vo, u):
    """d/dt b by AD equals (b(z + h zdot) - b(z - h zdot)) / 2h along the joint motion."""
    x, y = GEOM.point("merge", s)
    psi = GEOM.heading("merge", s)
    xe = np.array([x + d * math.sin(psi), y - d * math.cos(psi), psi + dpsi, v])
    so = s + gap
    xo = (
        np.array([gap, vo, 0.0, 0.0])
        if name == "merge"
        else np.array([*GEOM.point("merge", so), GEOM.heading("merge", so), vo])
    )
    F = _FUNS[name]
    _, rate, xdot, odot = (np.asarray(r).ravel() for r in F(xe, xo, u))
    h = 1e-6
    plus = float(F(xe + h * xdot, xo + h * odot, u)[0])
    minus = float(F(xe - h * xdot, xo - h * odot, u)[0])
    assert rate[0] == pytest.approx((plus - minus) / (2 * h), rel=1e-5, abs=1e-5)


# ------------------------------------------------------ barrier monotonicity
@given(gap=st.floats(0.1, 80.0), more=st.floats(0.01, 20.0), v=st.floats(0.0, 20.0), dv=st.floats(0.01, 5.0))
def test_rear_end_grows_with_the_gap_and_falls_with_speed(gap, more, v, dv):
    lead = np.array([-gap, 0.0, math.pi, 10.0])
    ego = np.array([0.0, 0.0, math.pi, v])
    b = bf.rear_end(ego, lead, PRM)
    assert bf.rear_end(ego, np.array([-gap - more, 0.0, math.pi, 10.0]), PRM) > b
    assert bf.rear_end(np.array([0.0, 0.0, math.pi, v + dv]), lead, PRM) < b
    assert b == pytest.approx(gap**2 / PRM.ellipse_a2_s2 - v**2, rel=1e-12, abs=1e-12)


@given(s=st.floats(0.0, 104.0), ds=st.floats(0.01, 0.7), d_c=st.floats(-20.0, 120.0), v=st.floats(0.0, 20.0))
def test_merge_barrier_monotonicity(s, ds, d_c, v):
    """b2 falls as the ego nears MP, as i_c falls behind (larger d_c) and as the ego speeds up."""

    def b(s_, d_c_, v_):
        x, y = GEOM.point("merge", s_)
        return bf.merge(np.array([x, y, GEOM.heading("merge", s_), v_]), d_c_, _R, _L, PRM, np)

    base = b(s, d_c, v)
    assert b(min(s + ds, _L), d_c, v) < base
    assert b(s, d_c + 1.0, v) == pytest.approx(base - 1.0, abs=1e-9)
    assert b(s, d_c, v + 1.0) == pytest.approx(base - PRM.phi_r_s * s / _L, abs=1e-9)


@given(road=roads, s=st.floats(0.0, 144.0), d=st.floats(-2.4, 2.4), step=st.floats(0.01, 1.0))
def test_boundary_barriers_grow_away_from_their_edge(road, s, d, step):
    seg = GEOM.segment(road, s)
    x, y = GEOM.point(road, s)
    psi = GEOM.heading(road, s)

    def at(off):
        return np.array([x + off * math.sin(psi), y - off * math.cos(psi), psi, 10.0])

    assert bf.boundary(at(d - step), seg.left) > bf.boundary(at(d), seg.left)  # away from the inner edge
    assert bf.boundary(at(d + step), seg.right) > bf.boundary(at(d), seg.right)


@pytest.mark.parametrize("family", sorted(bf.CLASS_K))
@given(p=st.floats(0.1, 5.0), b=st.floats(-10.0, 10.0), db=st.floats(1e-3, 5.0))
def test_class_k_is_increasing_and_odd(family, p, b, db):
    a = bf.class_k(family)
    assert a(p, b + db) > a(p, b)
    assert a(p, -b) == pytest.approx(-a(p, b), abs=1e-12)
    if abs(b) > 1e-6:  # (below that p b^3 underflows to 0)
        assert (a(p, b) > 0) == (b > 0)


# -------------------------------------------------------------------- θ map
actions = st.lists(st.floats(-1.0, 1.0), min_size=Theta.size(), max_size=Theta.size())


@given(a=actions)
def test_theta_map_inverse(a):
    a = np.array(a)
    th = Theta.from_action(a)
    assert th.to_action() == pytest.approx(a, abs=1e-12)
    assert np.allclose(Theta.from_action(th.to_action()).to_array(), th.to_array(), rtol=1e-12)
    ThetaBounds().check(th)


@given(a=actions, i=st.integers(0, Theta.size() - 1), da=st.floats(1e-3, 1.0))
def test_theta_map_is_increasing_field_by_field(a, i, da):
    a = np.array(a)
    b = a.copy()
    b[i] = min(a[i] + da, 1.0)
    assume(b[i] > a[i])
    ta, tb = Theta.from_action(a).to_array(), Theta.from_action(b).to_array()
    assert tb[i] > ta[i]
    assert np.array_equal(np.delete(ta, i), np.delete(tb, i))


@given(
    lo=st.floats(0.01, 1.0),
    width=st.floats(0.01, 10.0),
    a=st.floats(-1.0, 1.0),
)
def test_theta_map_with_overridden_bounds(lo, width, a):
    bounds = ThetaBounds(overrides=(("c_psi", lo, lo + width),))
    act = np.zeros(Theta.size())
    act[Theta.names().index("c_psi")] = a
    th = Theta.from_action(act, bounds)
    assert th.c_psi == pytest.approx(lo + 0.5 * (a + 1) * width, rel=1e-12)
    assert th.to_action(bounds)[Theta.names().index("c_psi")] == pytest.approx(a, abs=1e-9)


# ------------------------------------------------------------ plant flow
@given(
    v=st.floats(0.0, 20.0),
    u=st.tuples(st.floats(-5.0, 4.0), st.floats(-0.7, 0.7)),
    t1=st.floats(0.01, 0.3),
    t2=st.floats(0.01, 0.3),
)
def test_plant_flow_property(v, u, t1, t2):
    """Integrating t1 then t2 with u held equals integrating t1 + t2 (stops included)."""
    x0 = np.array([10.0, 2.0, 3.0, v])
    u = np.array(u)
    twice = plant_step(plant_step(x0, u, t1, LIM), u, t2, LIM)
    once = plant_step(x0, u, t1 + t2, LIM)
    assert twice == pytest.approx(once, abs=1e-7)
    assert once[3] >= 0.0
