"""Exact values of the vehicle model, the geometry, the neighbour prediction and θ, and the
boundaries of every validated range (the value on the boundary and just past it).

Expected numbers are worked out by hand from SPEC §1-§6 (never through the code under
test), so a changed operator, constant or branch shows as a different number."""

import math

import casadi as ca
import numpy as np
import pytest

from cavmerge.control.barriers import BarrierParams
from cavmerge.control.dynamics import VehicleLimits, drift_and_input_matrix, plant_step, rhs
from cavmerge.control.geometry import Arc, MergeGeometry, lane_points, quadric
from cavmerge.control.prediction import (
    merge_neighbour,
    predict_along_lane,
    predict_distance_to_mp,
    predict_states,
)
from cavmerge.control.theta import GAIN_BOUNDS, WEIGHT_BOUNDS, Theta, ThetaBounds, preset
from cavmerge.errors import ConfigError

LIM = VehicleLimits()
GEOM = MergeGeometry()
WB = 0.78


# ------------------------------------------------------------------ dynamics
def test_rhs_values_numpy_and_casadi():
    x, u = np.array([1.0, 2.0, 0.3, 10.0]), np.array([1.5, 0.2])
    want = [10 * math.cos(0.3), 10 * math.sin(0.3), 10 * 0.2 / WB, 1.5]
    assert rhs(x, u, WB, np) == pytest.approx(want, abs=1e-12)
    assert np.asarray(rhs(ca.DM(x), ca.DM(u), WB, ca)).ravel() == pytest.approx(want, abs=1e-12)
    X = np.stack([x, x + 1]).T  # (4, 2): two vehicles
    out = rhs(X, np.stack([u, u]).T, WB, np)
    assert out.shape == (4, 2) and out[:, 0] == pytest.approx(want, abs=1e-12)


def test_control_affine_parts():
    x = ca.SX.sym("x", 4)
    f, g = drift_and_input_matrix(x, WB)
    F = ca.Function("fg", [x], [f, g])
    fv, gv = (np.asarray(o) for o in F([1.0, 2.0, 0.3, 10.0]))
    assert fv.ravel() == pytest.approx([10 * math.cos(0.3), 10 * math.sin(0.3), 0.0, 0.0], abs=1e-12)
    assert gv == pytest.approx(np.array([[0, 0], [0, 0], [0, 10 / WB], [1, 0]]), abs=1e-12)


def test_plant_on_a_circle_is_exact():
    """Constant speed and steer: a circle of radius wb / phi, to 1e-10 m."""
    x0, phi, v, dt = np.array([5.0, -1.0, 0.4, 8.0]), 0.1, 8.0, 0.7
    w = v * phi / WB
    r = v / w
    psi = 0.4 + w * dt
    want = [5.0 + r * (math.sin(psi) - math.sin(0.4)), -1.0 - r * (math.cos(psi) - math.cos(0.4)), psi, v]
    assert plant_step(x0, np.array([0.0, phi]), dt, LIM) == pytest.approx(want, abs=1e-10)


def test_plant_straight_with_acceleration():
    x = plant_step(np.array([0.0, 0.0, 0.0, 2.0]), np.array([0.5, 0.0]), 0.4, LIM)
    assert x == pytest.approx([2.0 * 0.4 + 0.5 * 0.5 * 0.16, 0.0, 0.0, 2.2], abs=1e-12)
    x = plant_step(np.array([0.0, 0.0, 0.0, 0.0]), np.array([0.5, 0.0]), 0.2, LIM)  # from rest
    assert x == pytest.approx([0.5 * 0.5 * 0.04, 0.0, 0.0, 0.1], abs=1e-12)


def test_plant_gentle_braking_stops_at_the_right_place():
    # a = -0.5 from 0.05 m/s stops after 0.1 s and 0.0025 m; the rest of dt stands still
    x = plant_step(np.array([0.0, 0.0, 0.0, 0.05]), np.array([-0.5, 0.0]), 0.2, LIM)
    assert x[3] == 0.0 and x[0] == pytest.approx(0.05**2 / (2 * 0.5), abs=1e-12)
    still = plant_step(np.array([1.0, 2.0, 0.5, 0.0]), np.array([-5.0, 0.3]), 0.2, LIM)
    assert still.tolist() == [1.0, 2.0, 0.5, 0.0]


def test_plant_mixed_batch_stopping_and_moving():
    X = np.array([[0.0, 0.0, 0.0, 0.05], [0.0, 0.0, 0.0, 2.0]])
    U = np.array([[-0.5, 0.0], [0.5, 0.0]])
    out = plant_step(X, U, 0.2, LIM)
    assert out[0] == pytest.approx([0.0025, 0.0, 0.0, 0.0], abs=1e-12)
    assert out[1] == pytest.approx([0.41, 0.0, 0.0, 2.1], abs=1e-12)


@pytest.mark.parametrize(
    ("kwargs", "ok"),
    [
        (dict(l_f_m=0.0), False),
        (dict(l_r_m=0.0), False),
        (dict(l_f_m=0.01, l_r_m=0.01), True),
        (dict(a_min_mps2=0.0), False),
        (dict(a_max_mps2=0.0), False),
        (dict(a_min_mps2=-0.5, a_max_mps2=0.5), True),
        (dict(steer_max_rad=0.0), False),
        (dict(steer_max_rad=0.5), True),
        (dict(steer_max_rad=1.5), True),
        (dict(steer_max_rad=math.pi / 2), False),
        (dict(v_min_mps=-0.1), False),
        (dict(v_min_mps=0.5), True),
        (dict(v_min_mps=15.0), False),
        (dict(v_des_mps=20.0), True),
        (dict(v_des_mps=20.5), False),
    ],
)
def test_vehicle_limits_ranges(kwargs, ok):
    if ok:
        VehicleLimits(**kwargs)
    else:
        with pytest.raises(
            ConfigError, match=r"^vehicle(\.| needs )(l_f_m|a_min_mps2|steer_max_rad|0 <= v_min_mps)"
        ):
            VehicleLimits(**kwargs)


def test_integer_inputs_are_integrated_as_floats():
    # a stop inside the step: the state is written into a float array, not truncated to ints
    x = plant_step([0, 0, 0, 1], [-5, 0], 0.3, LIM)
    assert x.dtype == float and x == pytest.approx([0.1, 0.0, 0.0, 0.0], abs=1e-12)
    assert Theta(*range(1, 14)).to_array().dtype == float


def test_vehicle_limits_values():
    assert LIM.wheelbase_m == pytest.approx(0.78)
    assert LIM.u_lower.tolist() == [-5.0, -math.pi / 4] and LIM.u_upper.tolist() == [4.0, math.pi / 4]
    assert (LIM.v_min_mps, LIM.v_max_mps, LIM.v_des_mps) == (0.0, 20.0, 15.0)
    assert LIM.clip_input([-9, 0.1]).tolist() == [-5.0, 0.1]


# ------------------------------------------------------------------ geometry
def test_point_heading_and_projection_values():
    R, L = 100.0, 104.72
    g = (L - 40.0) / R
    assert GEOM.point("merge", 40.0) == pytest.approx((R * math.sin(g), R * (1 - math.cos(g))), abs=1e-12)
    assert GEOM.heading("merge", 40.0) == pytest.approx(math.pi + g, abs=1e-12)
    assert GEOM.point("merge", L + 7.0) == pytest.approx((-7.0, 0.0), abs=1e-12)
    assert GEOM.heading("merge", L + 7.0) == math.pi
    px, py = 98.0 * math.sin(g), R - 98.0 * math.cos(g)  # 2 m inside the centre line
    assert GEOM.project("merge", px, py) == pytest.approx((40.0, 2.0), abs=1e-12)
    assert GEOM.project("merge", -3.0, -0.5) == pytest.approx((L + 3.0, -0.5), abs=1e-12)
    assert GEOM.distance_to_mp("merge", -3.0, 0.0) == pytest.approx(-3.0, abs=1e-12)


def test_segment_coefficients_and_backoff():
    seg = GEOM.segment("merge", 50.0, backoff_m=0.5)
    h = 2.5 - 0.5
    r_in, r_out = 100.0 - h, 100.0 + h
    assert seg.kind == "arc" and seg.is_line == 0.0 and seg.radius_m == 100.0
    assert seg.left == pytest.approx((1 / (2 * r_in), 0.0, -100.0 / r_in, (100.0**2 - r_in**2) / (2 * r_in)))
    assert seg.right == pytest.approx(
        (-1 / (2 * r_out), 0.0, 100.0 / r_out, (r_out**2 - 100.0**2) / (2 * r_out))
    )
    # on the centre line both boundaries are ~h away; at MP itself the exit's lines apply
    x, y = GEOM.point("merge", 50.0)
    assert quadric(seg.left, x, y) == pytest.approx(h, abs=h**2 / (2 * r_in))
    line = GEOM.segment("merge", GEOM.merge.arc_length_m, backoff_m=0.5)
    assert line.kind == "line" and line.is_line == 1.0
    assert line.left == (0.0, 0.0, -1.0, h) and line.right == (0.0, 0.0, 1.0, h)


def test_quadric_value():
    assert quadric((0.5, 2.0, -3.0, 4.0), 1.0, 2.0) == pytest.approx(2.5)
    assert quadric((0.0, -1.0, 0.5, 0.0), 3.0, 2.0) == pytest.approx(-2.0)


def test_lane_points():
    pts = lane_points(GEOM, "merge", step_m=1.0)
    total = GEOM.total_length("merge")
    assert len(pts) == math.ceil(total) + 1
    assert pts[0] == pytest.approx(GEOM.merge.origin) and pts[-1] == pytest.approx((-40.0, 0.0))
    steps = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    assert steps.max() <= 1.0 and steps.min() > 0.99 * total / (len(pts) - 1)
    assert len(lane_points(GEOM, "main")) == len(pts)  # 1 m by default, both 144.72 m long
    assert len(lane_points(GEOM, "main", step_m=500.0)) == 2


def test_arc_and_geometry_basics():
    arc = Arc(radius_m=50.0, arc_length_m=25.0)
    assert arc.angle_rad == 0.5 and arc.centre == (0.0, 50.0)
    assert arc.origin == pytest.approx((50 * math.sin(0.5), 50 * (1 - math.cos(0.5))))
    g = MergeGeometry(boundary_margin_m=0.4)
    assert g.half_lane_m == pytest.approx(2.1) and g.mp == (0.0, 0.0)
    with pytest.raises(ConfigError, match="road must be 'main' or 'merge', got 'side'"):
        g.road("side")


@pytest.mark.parametrize(
    ("kwargs", "ok"),
    [
        (dict(main=Arc(0.0, 10.0)), False),
        (dict(main=Arc(0.5, 0.5), lane_width_m=0.5), True),
        (dict(merge=Arc(100.0, 0.5)), True),
        (dict(merge=Arc(100.0, 0.0)), False),
        (dict(merge=Arc(2.0, 2.0), lane_width_m=1.0), True),
        (dict(merge=Arc(2.0 / math.pi, 1.0), lane_width_m=0.5), False),  # exactly a quarter circle
        (dict(merge=Arc(2.5, 1.0)), False),  # radius = half the lane
        (dict(merge=Arc(2.6, 1.0)), True),
        (dict(exit_length_m=0.5), True),
        (dict(exit_length_m=0.0), False),
        (dict(lane_width_m=0.5), True),
        (dict(lane_width_m=0.0), False),
        (dict(boundary_margin_m=2.4), True),
        (dict(boundary_margin_m=2.5), False),
        (dict(lane_width_m=6.0, boundary_margin_m=2.9), True),
        (dict(boundary_margin_m=-0.1), False),
        (dict(merge=Arc(1000.0 * (1 + 1e-6), 50.0)), True),
        (dict(merge=Arc(1000.0 * (1 + 1e-12), 50.0)), False),
    ],
)
def test_geometry_ranges(kwargs, ok):
    if ok:
        MergeGeometry(**kwargs)
    else:
        with pytest.raises(ConfigError, match=r"^geometry"):
            MergeGeometry(**kwargs)


def test_geometry_messages():
    with pytest.raises(ConfigError, match=r"^geometry\.lane_width_m must be > 0 m, got 0.0"):
        MergeGeometry(lane_width_m=0.0)
    with pytest.raises(ConfigError, match=r"must exceed half the usable lane width \(2.5 m\)"):
        MergeGeometry(merge=Arc(2.5, 1.0))
    with pytest.raises(ConfigError, match=r"must differ \(equal radii put both roads on one circle\)"):
        MergeGeometry(merge=Arc(1000.0, 50.0))


# ---------------------------------------------------------------- prediction
def test_constant_speed_prediction_values():
    out = predict_along_lane(GEOM, "merge", 10.0, 5.0, 3, 0.2)
    for h, s in enumerate((10.0, 11.0, 12.0)):
        assert out[h] == pytest.approx([*GEOM.point("merge", s), GEOM.heading("merge", s), 5.0], abs=1e-12)
    d, v = predict_distance_to_mp(GEOM, "main", 100.0, 10.0, 4, 0.2)
    assert d == pytest.approx([4.72, 2.72, 0.72, -1.28]) and v.tolist() == [10.0] * 4
    state = np.array([*GEOM.point("main", 30.0), 2.0, 7.0])  # a heading off the lane is not used
    assert predict_states(GEOM, "main", state, 2, 0.5) == pytest.approx(
        predict_along_lane(GEOM, "main", 30.0, 7.0, 2, 0.5), abs=1e-9
    )
    nb = merge_neighbour(GEOM, "main", state, 2, 0.5)
    assert nb.d_m == pytest.approx([74.72, 71.22]) and nb.v_mps.tolist() == [7.0, 7.0]


# ----------------------------------------------------------------------- θ
def test_theta_values_and_map():
    assert GAIN_BOUNDS == (0.1, 5.0) and WEIGHT_BOUNDS == (1e-4, 1.0)
    n = Theta.size()
    assert n == 13 and Theta.names()[0] == "alpha_rear" and Theta.names()[-1] == "w_epsi"
    mid = Theta.from_action(np.zeros(n))
    assert mid.alpha_rear == pytest.approx(2.55) and mid.w_accel == pytest.approx(0.50005)
    low = Theta.from_action(np.full(n, -1.5))  # clipped to -1
    assert low.alpha_rear == pytest.approx(0.1) and low.w_epsi == pytest.approx(1e-4)
    assert Theta.from_action([-1] * n).to_array().dtype == float
    th = preset("aggressive")
    assert th.to_action()[0] == pytest.approx(2 * (4.0 - 0.1) / 4.9 - 1)
    assert th.replace(alpha_rear=2.0).alpha_rear == 2.0 and th.replace().alpha_rear == 4.0
    assert th.as_dict()["w_steer"] == 0.1 and list(th.as_dict()) == list(Theta.names())
    assert Theta.from_array(th.to_array()) == th
    with pytest.raises(ValueError, match="θ needs 13 values, got 12"):
        Theta.from_array(np.ones(12))


def test_theta_groups_of_every_field():
    groups = {n: Theta.group(n) for n in Theta.names()}
    assert [n for n, g in groups.items() if g == "o"] == ["w_accel", "w_steer"]
    assert [n for n, g in groups.items() if g == "e"] == ["w_ev", "w_epsi"]
    assert sum(g == "c" for g in groups.values()) == 9


@pytest.mark.parametrize(
    ("kwargs", "ok"),
    [
        (dict(gains=(0.0, 1.0)), False),
        (dict(gains=(1.0, 1.0)), False),
        (dict(gains=(0.01, 0.02)), True),
        (dict(weights=(0.0, 1.0)), False),
        (dict(weights=(0.5, 0.5)), False),
        (dict(overrides=(("alpha_rear", 0.0, 1.0),)), False),
        (dict(overrides=(("alpha_rear", 1.0, 1.0),)), False),
        (dict(overrides=(("alpha_rear", 0.01, 0.02),)), True),
    ],
)
def test_theta_bounds_ranges(kwargs, ok):
    if ok:
        ThetaBounds(**kwargs)
    else:
        with pytest.raises(
            ConfigError, match=r"theta_bounds\.(gains|weights|alpha_rear) must satisfy 0 < lower"
        ):
            ThetaBounds(**kwargs)


def test_theta_bounds_check_includes_the_bounds():
    b = ThetaBounds()
    b.check(Theta.from_action(-np.ones(Theta.size())))
    b.check(Theta.from_action(np.ones(Theta.size())))
    with pytest.raises(ConfigError, match=r"theta\.alpha_rear must be in \[0.1, 5.0\], got 5.5"):
        b.check(preset("aggressive").replace(alpha_rear=5.5))
    with pytest.raises(ConfigError, match="unknown baseline 'x'; choose one of: conservative, moderately"):
        preset("x")


def test_barrier_params_defaults():
    p = BarrierParams()
    assert (p.class_k, p.rear_frame) == ("linear", "lane")
