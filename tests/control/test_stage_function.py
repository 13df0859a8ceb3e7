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
        assert barrier_holds(np.array(b), eps).tolist() == want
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
