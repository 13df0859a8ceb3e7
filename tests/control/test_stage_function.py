"""The MPC's stage (`mpc.stage_function`: barriers by formula, Lie derivatives by AD) equals
the reference's hand-expanded stage (`reference.stage_terms`) at random states, inputs,
neighbours, θ and road primitives -- for both rear-end frames and every class-K family.

The two are written independently (see `cavmerge.control.reference`), so a wrong sign,
factor or derivative in either shows here as a differing number."""

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cavmerge.control.barriers import CLASS_K, BarrierParams
from cavmerge.control.dynamics import VehicleLimits
from cavmerge.control.geometry import MergeGeometry
from cavmerge.control.mpc import MPCSettings, barrier_holds, stage_function
from cavmerge.control.reference import rk4, stage_terms
from cavmerge.control.theta import Theta, ThetaBounds

GEOM = MergeGeometry()
LIM = VehicleLimits()
SETTINGS = MPCSettings()


@pytest.fixture()
def stage():
    """``stage(prm)``: `stage_function` for ``prm``, built once per test (not per example).

    Deliberately not cached across tests: a cache filled by one test would hide a changed
    `stage_function` from the next one (and from mutation testing)."""
    built = {}

    def get(prm):
        if prm not in built:
            built[prm] = stage_function(LIM, prm, SETTINGS)
        return built[prm]

    return get


def _row(road, s_seg, lead, rear_on, d_c, v_c, merge_on):
    seg = GEOM.segment(road, s_seg, SETTINGS.boundary_backoff_m)
    return np.array([*lead, rear_on, d_c, v_c, merge_on, *seg.left, *seg.right, seg.is_line, seg.radius_m])


case = st.fixed_dictionaries(
    {
        "road": st.sampled_from(["main", "merge"]),
        "s": st.floats(1.0, 140.0),
        "offset": st.floats(-2.0, 2.0),
        "dpsi": st.floats(-0.3, 0.3),
        "v": st.floats(0.5, 19.0),
        "u": st.tuples(st.floats(-5.0, 4.0), st.floats(-0.7, 0.7)),
        "e": st.tuples(st.floats(-2.0, 2.0), st.floats(-2.0, 2.0)),
        "lead_gap": st.floats(3.0, 60.0),
        "lead_v": st.floats(0.0, 19.0),
        "d_c": st.floats(-10.0, 100.0),
        "v_c": st.floats(0.0, 19.0),
        "rear_on": st.sampled_from([0.0, 1.0]),
        "merge_on": st.sampled_from([0.0, 1.0]),
        "action": st.lists(st.floats(-1.0, 1.0), min_size=Theta.size(), max_size=Theta.size()),
    }
)


def _inputs(c):
    road, s = c["road"], c["s"]
    px, py = GEOM.point(road, s)
    psi = GEOM.heading(road, s)
    x = np.array(
        [px + c["offset"] * math.sin(psi), py - c["offset"] * math.cos(psi), psi + c["dpsi"], c["v"]]
    )
    sl = s + c["lead_gap"]
    lead = np.array([*GEOM.point(road, sl), GEOM.heading(road, sl), c["lead_v"]])
    row = _row(road, s, lead, c["rear_on"], c["d_c"], c["v_c"], c["merge_on"])
    theta = Theta.from_action(np.array(c["action"]), ThetaBounds()).to_array()
    arc = GEOM.road(road)
    return x, np.array(c["u"]), np.array(c["e"]), row, theta, np.array([arc.radius_m, arc.arc_length_m])


def _compare(stage, prm, c):
    x, u, e, row, theta, road = _inputs(c)
    safety, barrier, heading_error, clf, cost, _ = (
        np.asarray(o).ravel() for o in stage(prm)(x, u, e, row, theta, road)
    )
    ref = stage_terms(x, u, e, row, theta, road, LIM, prm, SETTINGS)
    want = {
        "safety": np.array([float(v) for v in ref["safety"]]),
        "barrier": np.array([float(v) for v in ref["barrier"]]),
        "heading_error": float(ref["heading_error"]),
        "clf": np.array([float(v) for v in ref["clf"]]),
        "cost": float(ref["cost"]),
    }
    got = {
        "safety": safety,
        "barrier": barrier,
        "heading_error": heading_error[0],
        "clf": clf,
        "cost": cost[0],
    }
    for k in want:
        assert np.allclose(got[k], want[k], rtol=1e-9, atol=1e-9), (k, got[k], want[k])


@pytest.mark.parametrize("frame", ["lane", "xy"])
@settings(suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(c=case)
def test_stage_equals_the_hand_expanded_reference(stage, frame, c):
    _compare(
        stage,
        BarrierParams(rear_frame=frame, ellipse_a2_s2=1.7, ellipse_b2_s2=0.8, phi_r_s=1.1, delta_m=3.0),
        c,
    )


@pytest.mark.parametrize("family", sorted(set(CLASS_K) - {"linear"}))
@settings(suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(c=case)
def test_stage_equals_the_reference_for_every_class_k(stage, family, c):
    _compare(stage, BarrierParams(class_k=family), c)


def test_switched_off_neighbours_leave_zero_rows_and_nan_values(stage):
    prm = BarrierParams()
    c = dict(
        road="merge", s=30.0, offset=0.3, dpsi=0.05, v=9.0, u=(0.5, 0.1), e=(0.0, 0.0), lead_gap=10.0,
        lead_v=9.0, d_c=20.0, v_c=9.0, rear_on=0.0, merge_on=0.0, action=[0.0] * Theta.size(),
    )  # fmt: skip
    x, u, e, row, theta, road = _inputs(c)
    safety, barrier, _, _, _, cbf = (np.asarray(o).ravel() for o in stage(prm)(x, u, e, row, theta, road))
    assert safety[0] == 0.0 and safety[1] == 0.0 and barrier[0] == 0.0 and barrier[1] == 0.0
    assert np.isnan(cbf[[0, 1, 4, 5]]).all() and np.isfinite(cbf[[2, 3, 6, 7, 8, 9]]).all()
    row[4] = row[7] = 1.0
    safety, barrier, _, _, _, cbf = (np.asarray(o).ravel() for o in stage(prm)(x, u, e, row, theta, road))
    assert np.isfinite(cbf).all()
    # the cbf output: b values, then the conditions (the ones the MPC constrains)
    assert cbf[0] == pytest.approx(barrier[0] + SETTINGS.barrier_backoff)
    assert cbf[1] == pytest.approx(barrier[1] + SETTINGS.barrier_backoff)
    assert cbf[2:4] == pytest.approx(barrier[2:4])
    assert cbf[4:10] == pytest.approx(safety)


def test_barrier_holds_on_numbers_and_symbols():
    import casadi as ca

    eps = 0.05
    cases = [
        ([-eps, -eps, 0.0, 0.0], [1, 1, 1, 1]),  # on the boundary of every set: holds
        ([-eps - 1e-9, 1.0, 1.0, 1.0], [0, 1, 1, 1]),
        ([1.0, -eps - 1e-9, 1.0, 1.0], [1, 0, 1, 1]),
        ([1.0, 1.0, -1e-9, 1.0], [1, 1, 0, 1]),
        ([1.0, 1.0, 1.0, -1e-9], [1, 1, 1, 0]),
    ]
    sym = ca.SX.sym("b", 4)
    f = ca.Function("h", [sym], [barrier_holds(sym, eps)])
    for b, want in cases:
        got = barrier_holds(np.array(b), eps)
        assert got.dtype == float and got.tolist() == want
        # the stage's numeric output is a (4, 1) column (a DM): same answer
        assert barrier_holds(ca.DM(b), eps).tolist() == want
        assert np.asarray(f(b)).ravel().tolist() == want


@given(
    x=st.tuples(st.floats(-50, 50), st.floats(-50, 50), st.floats(-4, 4), st.floats(0, 20)),
    u=st.tuples(st.floats(-5, 4), st.floats(-0.78, 0.78)),
)
def test_the_mpc_predictor_is_the_reference_rk4(x, u):
    import casadi as ca

    from cavmerge.control.dynamics import rk4_step

    xs, us = ca.SX.sym("x", 4), ca.SX.sym("u", 2)
    got = ca.Function("F", [xs, us], [rk4_step(xs, us, 0.2, LIM.wheelbase_m)])(x, u)
    want = ca.Function("R", [xs, us], [rk4(xs, us, 0.2, LIM.l_f_m + LIM.l_r_m)])(x, u)
    assert np.allclose(np.asarray(got).ravel(), np.asarray(want).ravel(), rtol=1e-12, atol=1e-12)


# ------------------------------------------- exact values at one known stage (by hand)
# The ego on the exit line (y = 0, heading pi), 12 m behind its leader, before an i_c;
# every number below is the paper's formula with these literals, never `barriers` or
# `reference`: an off-by-one index, a wrong gain or a swapped output shows here even
# where the random comparison above draws no example that reaches it.
KNOWN_THETA = {
    "alpha_rear": 0.5, "alpha_merge": 0.6, "alpha_speed": 0.7, "alpha1_left": 0.8,
    "alpha2_left": 0.9, "alpha1_right": 1.1, "alpha2_right": 1.2, "c_v": 1.3, "c_psi": 1.4,
    "w_accel": 2.0, "w_steer": 3.0, "w_ev": 4.0, "w_epsi": 5.0,
}  # fmt: skip
KNOWN_X = [-4.0, 0.5, math.pi + 0.1, 9.0]  # (x, y, psi, v)
KNOWN_U, KNOWN_E = [1.0, 0.05], [0.3, -0.2]  # (a, phi), (e_v, e_psi)
KNOWN_ROAD = [50.0, 40.0]  # the ego road's radius and arc length to MP [m]
# row of `params.STAGE`: i_p (x, y, psi, v), rear on, d_c, v_c, merge on, left and right
# quadrics of the exit (y <= 1.5, y >= -1.5), is_line, radius
KNOWN_ROW = [-16.0, 0.0, math.pi, 8.0, 1.0, -20.0, 7.0, 1.0, 0, 0, -1, 1.5, 0, 0, 1, 1.5, 1.0, 50.0]


def _known_values():
    """The stage's outputs at the known input, worked out from the formulas."""
    v, a, phi, wb = 9.0, 1.0, 0.05, 0.78
    c, s = -math.cos(0.1), -math.sin(0.1)  # cos, sin of psi = pi + 0.1
    xd, yd, psid = v * c, v * s, v * phi / wb
    ydd = a * s + v * c * psid
    # rear end (lane frame, leader heading pi): D = -(x - x_p) = -12, D' = -(xd + 8)
    b_rear = 144 / 1.5 - 81  # = 15
    z_rear = 2 * -12 * -(xd + 8) / 1.5 - 2 * v * a + 0.5 * b_rear
    # merge: d_i = R atan2(x, R - y); b2 = d_i - d_c - 1.2 (L - d_i) / L v - 3.74
    d_i = 50 * math.atan2(-4.0, 49.5)
    d_i_dot = 50 * (xd * 49.5 + -4.0 * yd) / (16 + 49.5**2)
    b_merge = d_i + 20 - 1.2 * (40 - d_i) / 40 * v - 3.74
    z_merge = d_i_dot + 7 - 1.2 / 40 * ((40 - d_i) * a - d_i_dot * v) + 0.6 * b_merge
    # boundaries 1.5 - y and y + 1.5, relative degree 2: b'' + a1 b' + a2 (b' + a1 b)
    b_left, b_right = 1.0, 2.0
    z_left = -ydd + 0.8 * -yd + 0.9 * (-yd + 0.8 * b_left)
    z_right = ydd + 1.1 * yd + 1.2 * (yd + 1.1 * b_right)
    z_vmin, z_vmax = a + 0.7 * (v - 0.0), -a + 0.7 * (20.0 - v)
    # CLFs: V_v = (v - 15)^2; psi_ref = pi + atan(y / 8) on the exit
    clf_v = 2 * (v - 15) * a + 1.3 * (v - 15) ** 2 - 0.3
    err = 0.1 - math.atan(0.5 / 8)
    ref_dot = (yd / 8) / (1 + (0.5 / 8) ** 2)
    clf_psi = 2 * err * (psid - ref_dot) + 1.4 * err**2 + 0.2
    cost = 2 * 1.0 + 3 * 0.05**2 + 4 * 0.3**2 + 5 * 0.2**2 + 0.5 * 0.5**2
    safety = [z_rear, z_merge, z_left, z_right, z_vmin, z_vmax]
    return {
        "safety": safety,
        "barrier": [b_rear - 0.05, b_merge - 0.05, b_left, b_right],
        "heading_error": [0.1],
        "clf": [clf_v, clf_psi],
        "cost": [cost],
        "cbf": [b_rear, b_merge, b_left, b_right, *safety],
    }


def _known_inputs(**row_changes):
    row = list(KNOWN_ROW)
    for name, value in row_changes.items():
        row[{"rear_on": 4, "merge_on": 7}[name]] = value
    theta = [KNOWN_THETA[n] for n in Theta.names()]
    return {"x": KNOWN_X, "u": KNOWN_U, "e": KNOWN_E, "p": row, "theta": theta, "road": KNOWN_ROAD}


def test_stage_values_at_a_known_state(stage):
    assert LIM.wheelbase_m == 0.78 and LIM.v_max_mps == 20.0 and LIM.v_des_mps == 15.0
    assert (SETTINGS.heading_lookahead_m, SETTINGS.w_lateral, SETTINGS.barrier_backoff) == (8.0, 0.5, 0.05)
    f = stage(BarrierParams())
    # called by the documented names, outputs read by name
    assert f.name_in() == ["x", "u", "e", "p", "theta", "road"]
    assert f.name_out() == ["safety", "barrier", "heading_error", "clf", "cost", "cbf"]
    got = {k: np.asarray(v).ravel() for k, v in f(**_known_inputs()).items()}
    want = _known_values()
    assert set(got) == set(want)
    for k in want:
        np.testing.assert_allclose(got[k], want[k], rtol=1e-12, atol=1e-12, err_msg=k)
    # both neighbours switched off: their rows are 0, their values NaN, the rest unchanged
    off = {k: np.asarray(v).ravel() for k, v in f(**_known_inputs(rear_on=0.0, merge_on=0.0)).items()}
    np.testing.assert_array_equal(off["safety"][:2], [0.0, 0.0])
    np.testing.assert_array_equal(off["barrier"][:2], [0.0, 0.0])
    assert np.isnan(off["cbf"][[0, 1, 4, 5]]).all()
    for k, idx in (("safety", [2, 3, 4, 5]), ("barrier", [2, 3]), ("cbf", [2, 3, 6, 7, 8, 9])):
        np.testing.assert_allclose(off[k][idx], np.asarray(want[k])[idx], rtol=1e-12, atol=1e-12, err_msg=k)
    for k in ("heading_error", "clf", "cost"):
        np.testing.assert_allclose(off[k], want[k], rtol=1e-12, atol=1e-12, err_msg=k)


def test_stage_heading_error_and_offset_on_an_arc(stage):
    # on the arc of centre (0, 50): the point at radius 49.6 and angle 0.3 from MP, heading
    # 0.05 above the tangent pi + 0.3; its offset 50 - 49.6 = 0.4 m costs 0.5 * 0.4^2
    rho, beta = 49.6, 0.3
    inputs = _known_inputs()
    inputs["x"] = [rho * math.sin(beta), 50.0 - rho * math.cos(beta), math.pi + beta + 0.05, 9.0]
    inputs["u"], inputs["e"] = [0.0, 0.0], [0.0, 0.0]
    inputs["p"][16] = 0.0  # an arc primitive of radius 50
    out = stage(BarrierParams())(**inputs)
    assert float(out["heading_error"]) == pytest.approx(0.05, abs=1e-12)
    assert float(out["cost"]) == pytest.approx(0.5 * 0.4**2, abs=1e-12)
