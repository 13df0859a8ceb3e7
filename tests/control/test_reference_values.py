"""`reference` (the hand-expanded formulation) against values from a third path.

* `_alpha`, `_d_alpha` and `rk4` against the formulas written out in NumPy.
* `stage_terms`: every barrier, CBF/HOCBF condition and CLF condition against its
  *definition* -- the barrier written as a plain function of the state (and of time, for
  the neighbours' motion), its time derivatives taken by 5-point central finite
  differences along the bicycle model's motion under the held input -- at states on an arc
  and on the exit line, in both rear-end frames and for every class-K family. Nothing here
  goes through `barriers`, `mpc` or CasADi AD; a wrong term, factor or sign in the
  hand-expanded Lie derivatives shows as a differing number.
* `solve_reference`: a handful of horizon-2 IPOPT solves (~0.1 s each) where one
  constraint decides the answer (an input bound, the heading bound, a CBF, the
  "inside" rule, the iteration cap)."""

import math
import time
from dataclasses import replace

import casadi as ca
import numpy as np
import pytest

from cavmerge.control.barriers import BarrierParams
from cavmerge.control.dynamics import VehicleLimits
from cavmerge.control.geometry import MergeGeometry
from cavmerge.control.mpc import MPC, MPCSettings
from cavmerge.control.params import STAGE, stages
from cavmerge.control.prediction import MergeNeighbour, predict_states
from cavmerge.control.reference import _alpha, _d_alpha, rk4, solve_reference, stage_terms
from cavmerge.control.theta import Theta, preset

# ------------------------------------------------------------------ class-K functions


@pytest.mark.parametrize("b", [-2.0, -0.5, 0.0, 0.7, 3.0])
def test_alpha_and_its_derivative(b):
    p = 1.7
    assert float(_alpha("linear", p, b)) == pytest.approx(p * b, abs=1e-15)
    assert float(_alpha("quadratic", p, b)) == pytest.approx(p * b * abs(b), abs=1e-15)
    assert float(_alpha("cubic", p, b)) == pytest.approx(p * b**3, abs=1e-14)
    assert float(_d_alpha("linear", p, b)) == p
    assert float(_d_alpha("quadratic", p, b)) == pytest.approx(2 * p * abs(b), abs=1e-15)
    assert float(_d_alpha("cubic", p, b)) == pytest.approx(3 * p * b * b, abs=1e-14)
    # the derivative is the derivative (central difference)
    h = 1e-6
    for fam in ("linear", "quadratic", "cubic"):
        if fam == "quadratic" and b == 0.0:
            continue
        fd = (float(_alpha(fam, p, b + h)) - float(_alpha(fam, p, b - h))) / (2 * h)
        assert float(_d_alpha(fam, p, b)) == pytest.approx(fd, rel=1e-6, abs=1e-8), fam


def test_alpha_rejects_an_unknown_family_and_works_on_symbols():
    with pytest.raises(ValueError, match=r"^unknown class-K family 'square'$"):
        _alpha("square", 1.0, 1.0)
    b = ca.SX.sym("b")
    f = ca.Function("f", [b], [_alpha("quadratic", 2.0, b), _d_alpha("quadratic", 2.0, b)])
    a, d = f(-3.0)
    assert float(a) == -18.0 and float(d) == 12.0


# ------------------------------------------------------------------------------- rk4


def _f(z, u, wb):
    return np.array([z[3] * math.cos(z[2]), z[3] * math.sin(z[2]), z[3] * u[1] / wb, u[0]])


def _rk4_numpy(x, u, dt, wb):
    k1 = _f(x, u, wb)
    k2 = _f(x + dt / 2 * k1, u, wb)
    k3 = _f(x + dt / 2 * k2, u, wb)
    k4 = _f(x + dt * k3, u, wb)
    return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def _flow(x, u, t, wb, steps=200):
    """The bicycle model's state after ``t`` (>= or < 0) with ``u`` held: fine RK4."""
    h = t / steps
    for _ in range(steps):
        x = _rk4_numpy(x, u, h, wb)
    return x


def test_rk4_straight_is_exact():
    # psi constant, v linear in t: x(t) = x0 + (v t + a t^2 / 2) (cos, sin); RK4 is exact
    x0, u, dt = np.array([1.0, -2.0, 0.3, 8.0]), np.array([1.5, 0.0]), 0.2
    got = np.asarray(rk4(ca.DM(x0), u, dt, 0.8)).ravel()
    s = 8.0 * dt + 1.5 * dt**2 / 2
    np.testing.assert_allclose(got, [1.0 + s * math.cos(0.3), -2.0 + s * math.sin(0.3), 0.3, 8.0 + 1.5 * dt])


@pytest.mark.parametrize(
    "x0,u,dt,wb",
    [
        ([1.0, -2.0, 0.3, 8.0], [1.5, 0.2], 0.2, 0.8),
        ([-3.0, 4.0, math.pi + 0.1, 12.0], [-4.0, -0.1], 0.25, 0.7),
    ],
)
def test_rk4_turning_equals_rk4_written_in_numpy(x0, u, dt, wb):
    x0, u = np.array(x0), np.array(u)
    got = np.asarray(rk4(ca.DM(x0), u, dt, wb)).ravel()
    np.testing.assert_allclose(got, _rk4_numpy(x0, u, dt, wb), rtol=1e-13, atol=1e-13)
    # and it is a 4th-order step of the model: within dt^5-ish of the fine flow
    np.testing.assert_allclose(got, _flow(x0, u, dt, wb), rtol=0, atol=1e-4)
    assert np.abs(got - x0).max() > 0.5  # the step moved: the comparison is not empty


# ------------------------------------------------------------------------ stage_terms

LIM = VehicleLimits(l_f_m=0.35, l_r_m=0.45, v_min_mps=1.0, v_max_mps=19.0, v_des_mps=14.0)
SET = MPCSettings(heading_lookahead_m=7.0, barrier_backoff=0.07, w_lateral=0.6, jit=False)
THETA = dict(zip(Theta.names(), [0.5 + 0.1 * i for i in range(Theta.size())], strict=True))
ROAD = (50.0, 40.0)  # the ego road's radius and arc length to MP
LEFT = (0.01, 0.3, -0.2, 2.0)  # boundary quadrics (kappa, n_x, n_y, e); any numbers will do
RIGHT = (-0.02, -0.1, 0.4, 2.5)


def _row(lead, d_c, v_c, is_line, seg_r, rear_on=1.0, merge_on=1.0):
    row = np.zeros(STAGE.size)
    row[STAGE["ip"]] = lead
    row[STAGE["rear_on"]], row[STAGE["d_c"]], row[STAGE["v_c"]] = rear_on, d_c, v_c
    row[STAGE["merge_on"]] = merge_on
    row[STAGE["left"]], row[STAGE["right"]] = LEFT, RIGHT
    row[STAGE["seg_line"]], row[STAGE["seg_r"]] = is_line, seg_r
    return row


def _alpha_np(fam, p, b):
    return {"linear": p * b, "quadratic": p * b * abs(b), "cubic": p * b**3}[fam]


def _d1(fun, h=2e-3):
    return (-fun(2 * h) + 8 * fun(h) - 8 * fun(-h) + fun(-2 * h)) / (12 * h)


def _d2(fun, h=2e-3):
    return (-fun(2 * h) + 16 * fun(h) - 30 * fun(0.0) + 16 * fun(-h) - fun(-2 * h)) / (12 * h * h)


def _definitions(x, u, e, row, prm):
    """Every output of `stage_terms` from its definition (finite differences in time)."""
    wb = LIM.l_f_m + LIM.l_r_m
    th, fam = THETA, prm.class_k
    R, L = ROAD
    lead = row[STAGE["ip"]]
    d_c, v_c = row[STAGE["d_c"]], row[STAGE["v_c"]]
    is_line, rad = row[STAGE["seg_line"]], row[STAGE["seg_r"]]
    la = SET.heading_lookahead_m
    cache = {}

    def at(t):  # the ego's state after t
        if t not in cache:
            cache[t] = _flow(np.array(x, dtype=float), u, t, wb, steps=20)
        return cache[t]

    def b_rear(t):
        z = at(t)
        lx = lead[0] + lead[3] * math.cos(lead[2]) * t  # the leader keeps heading and speed
        ly = lead[1] + lead[3] * math.sin(lead[2]) * t
        dx, dy = z[0] - lx, z[1] - ly
        if prm.rear_frame == "xy":
            return dx * dx / prm.ellipse_a2_s2 + dy * dy / prm.ellipse_b2_s2 - z[3] ** 2
        d = dx * math.cos(lead[2]) + dy * math.sin(lead[2])
        return d * d / prm.ellipse_a2_s2 - z[3] ** 2

    def b_merge(t):
        z = at(t)
        d_i = R * math.atan2(z[0], R - z[1])
        return d_i - (d_c - v_c * t) - prm.phi_r_s * (L - d_i) / L * z[3] - prm.delta_m

    def quadric(c):
        return lambda t: c[0] * (at(t)[0] ** 2 + at(t)[1] ** 2) + c[1] * at(t)[0] + c[2] * at(t)[1] + c[3]

    def hocbf2(b, p1, p2):
        b0, b1, b2 = b(0.0), _d1(b), _d2(b)
        d_alpha = {"linear": p1, "quadratic": 2 * p1 * abs(b0), "cubic": 3 * p1 * b0 * b0}[fam]
        return b2 + d_alpha * b1 + _alpha_np(fam, p2, b1 + _alpha_np(fam, p1, b0))

    def tangent(z):
        return math.pi if is_line else math.pi + math.atan2(z[0], rad - z[1])

    def offset(z):
        return z[1] if is_line else rad - math.hypot(z[0], rad - z[1])

    def err_psi(t):
        z = at(t)
        return z[2] - (tangent(z) + math.atan(offset(z) / la))

    v = x[3]
    err_v = v - LIM.v_des_mps
    z_rear = _d1(b_rear) + _alpha_np(fam, th["alpha_rear"], b_rear(0.0))
    z_merge = _d1(b_merge) + _alpha_np(fam, th["alpha_merge"], b_merge(0.0))
    z_left = hocbf2(quadric(LEFT), th["alpha1_left"], th["alpha2_left"])
    z_right = hocbf2(quadric(RIGHT), th["alpha1_right"], th["alpha2_right"])
    z_vmin = u[0] + _alpha_np(fam, th["alpha_speed"], v - LIM.v_min_mps)
    z_vmax = -u[0] + _alpha_np(fam, th["alpha_speed"], LIM.v_max_mps - v)
    clf_v = _d1(lambda t: (at(t)[3] - LIM.v_des_mps) ** 2) + th["c_v"] * err_v**2 - e[0]
    clf_psi = _d1(lambda t: err_psi(t) ** 2) + th["c_psi"] * err_psi(0.0) ** 2 - e[1]
    cost = (
        th["w_accel"] * u[0] ** 2
        + th["w_steer"] * u[1] ** 2
        + th["w_ev"] * e[0] ** 2
        + th["w_epsi"] * e[1] ** 2
        + SET.w_lateral * offset(x) ** 2
    )
    ron, mon, eps = row[STAGE["rear_on"]], row[STAGE["merge_on"]], SET.barrier_backoff
    return {
        "safety": [ron * z_rear, mon * z_merge, z_left, z_right, z_vmin, z_vmax],
        "barrier": [
            ron * (b_rear(0.0) - eps),
            mon * (b_merge(0.0) - eps),
            quadric(LEFT)(0.0),
            quadric(RIGHT)(0.0),
        ],
        "heading_error": x[2] - tangent(x),
        "clf": [clf_v, clf_psi],
        "cost": cost,
    }


# (x, u, e, lead, d_c, v_c, is_line, seg_r): on an arc before MP, on the exit after it
ARC = ([9.0, 1.2, math.pi + 0.25, 9.0], [0.8, 0.12], [0.3, -0.4], [1.0, 0.1, math.pi + 0.05, 7.0], -6.0, 8.0, 0.0, 45.0)  # fmt: skip
LINE = ([-6.0, 0.4, math.pi - 0.08, 11.0], [-1.3, -0.2], [-0.6, 0.25], [-18.0, -0.3, math.pi + 0.02, 9.5], -25.0, 10.0, 1.0, 45.0)  # fmt: skip


def _stage_terms(case, prm, **flags):
    x, u, e, lead, d_c, v_c, is_line, seg_r = case
    row = _row(lead, d_c, v_c, is_line, seg_r, **flags)
    theta = np.array([THETA[n] for n in Theta.names()])
    got = stage_terms(np.array(x), np.array(u), np.array(e), row, theta, np.array(ROAD), LIM, prm, SET)
    return got, _definitions(np.array(x), np.array(u), np.array(e), row, prm)


@pytest.mark.parametrize(
    "case,frame,family",
    [
        (ARC, "lane", "linear"),
        (ARC, "xy", "quadratic"),
        (ARC, "lane", "cubic"),
        (LINE, "xy", "linear"),
        (LINE, "lane", "quadratic"),
    ],
    ids=["arc-lane-linear", "arc-xy-quadratic", "arc-lane-cubic", "line-xy-linear", "line-lane-quadratic"],
)
def test_stage_terms_are_their_definitions(case, frame, family):
    prm = BarrierParams(
        ellipse_a2_s2=1.7, ellipse_b2_s2=0.8, phi_r_s=1.1, delta_m=2.5, class_k=family, rear_frame=frame
    )
    got, want = _stage_terms(case, prm)
    assert set(got) == {"safety", "barrier", "heading_error", "clf", "cost"}
    for k in ("safety", "barrier", "clf"):
        g = np.array([float(v) for v in got[k]])
        assert g.shape == (len(want[k]),), k
        np.testing.assert_allclose(g, want[k], rtol=1e-7, atol=1e-7, err_msg=k)
    for k in ("heading_error", "cost"):
        assert float(got[k]) == pytest.approx(want[k], rel=1e-12, abs=1e-12), k
    # the case is not degenerate: every barrier away from 0, every term non-zero
    assert all(abs(v) > 0.05 for v in want["barrier"]) and all(abs(v) > 0.05 for v in want["safety"])


def test_switched_off_neighbours_zero_their_rows_only():
    prm = BarrierParams(class_k="linear")
    on, _ = _stage_terms(ARC, prm)
    off, _ = _stage_terms(ARC, prm, rear_on=0.0, merge_on=0.0)
    assert [float(v) for v in off["safety"][:2]] == [0.0, 0.0]
    assert [float(v) for v in off["barrier"][:2]] == [0.0, 0.0]
    np.testing.assert_array_equal([float(v) for v in off["safety"][2:]], [float(v) for v in on["safety"][2:]])
    np.testing.assert_array_equal(
        [float(v) for v in off["barrier"][2:]], [float(v) for v in on["barrier"][2:]]
    )


def test_stage_terms_at_the_known_stage_of_the_mpc_test():
    """The exit-line stage whose every output `test_stage_function` works out by hand
    (for `mpc.stage_function`): the reference gives the same numbers."""
    from tests.control.test_stage_function import (
        KNOWN_E,
        KNOWN_ROAD,
        KNOWN_ROW,
        KNOWN_THETA,
        KNOWN_U,
        KNOWN_X,
        _known_values,
    )

    theta = np.array([KNOWN_THETA[n] for n in Theta.names()])
    got = stage_terms(
        np.array(KNOWN_X), np.array(KNOWN_U), np.array(KNOWN_E), np.array(KNOWN_ROW), theta,
        np.array(KNOWN_ROAD), VehicleLimits(), BarrierParams(), MPCSettings(),
    )  # fmt: skip
    want = _known_values()
    for k in ("safety", "barrier", "clf"):
        np.testing.assert_allclose([float(v) for v in got[k]], want[k], rtol=1e-12, atol=1e-12, err_msg=k)
    assert float(got["heading_error"]) == pytest.approx(want["heading_error"][0], abs=1e-12)
    assert float(got["cost"]) == pytest.approx(want["cost"][0], abs=1e-12)


# -------------------------------------------------------------------- solve_reference

GEOM = MergeGeometry()
THETA_MC = preset("moderately-conservative")


def _mpc(limits=None, geometry=GEOM, **settings):
    return MPC(
        geometry, limits or VehicleLimits(), BarrierParams(), MPCSettings(horizon=2, jit=False, **settings)
    )


@pytest.fixture(scope="module")
def mpc():
    return _mpc()


def _on(road, s, v, dpsi=0.0, offset=0.0):
    px, py = GEOM.point(road, s)
    psi = GEOM.heading(road, s)
    return np.array([px + offset * math.sin(psi), py - offset * math.cos(psi), psi + dpsi, v])


def test_a_free_road_solve_succeeds_and_matches_the_mpc(mpc):
    x0 = _on("merge", 20.0, 10.0)
    t0 = time.perf_counter()
    r = solve_reference(mpc, x0, "merge", THETA_MC)
    wall_ms = (time.perf_counter() - t0) * 1e3
    assert r.success is True and r.status == "Solve_Succeeded"
    assert r.u.shape == (2,) and np.isfinite(r.u).all()
    assert 0.5 * wall_ms <= r.solve_ms <= wall_ms
    mpc.reset()
    m = mpc.solve("ego", x0, "merge", THETA_MC)
    assert not m.infeasible
    np.testing.assert_allclose(r.u, m.u, atol=1e-4)
    # the same with the MPC's own first guess given explicitly, and from a list
    g = mpc._initial_guess(object(), "merge", x0)
    np.testing.assert_allclose(solve_reference(mpc, list(x0), "merge", THETA_MC, guess=g).u, r.u, atol=1e-7)


@pytest.mark.parametrize("v0,bound", [(3.0, "a_max"), (19.5, "a_min")])
def test_the_acceleration_bounds_hold(v0, bound):
    lim = VehicleLimits(a_min_mps2=-0.3, a_max_mps2=0.2)
    r = solve_reference(_mpc(lim), _on("main", 30.0, v0), "main", THETA_MC)
    assert r.success
    want = 0.2 if bound == "a_max" else -0.3
    assert r.u[0] == pytest.approx(want, abs=1e-6)


@pytest.mark.parametrize("side", [1.0, -1.0])
def test_the_steering_bound_holds(side):
    lim = VehicleLimits(steer_max_rad=0.05)
    x0 = _on("main", 150.0, 10.0, dpsi=side * 0.2)  # on the exit, heading off the lane
    r = solve_reference(_mpc(lim), x0, "main", THETA_MC)
    assert r.success
    assert r.u[1] == pytest.approx(-side * 0.05, abs=1e-7)  # turning back at full lock


@pytest.mark.parametrize("side", [1.0, -1.0])
def test_the_heading_bound_from_stage_one(side):
    """Steering all but locked (on a 60 m wide exit, whose boundaries do not bind), the
    heading error after one step is the one at x_0: 0.45 rad is out of the 0.4 bound
    (infeasible), 0.35 within it; with a 0.6 bound 0.45 is feasible too (the bound,
    nothing else, made it infeasible)."""
    lim = VehicleLimits(steer_max_rad=0.001)
    wide = MergeGeometry(lane_width_m=60.0)
    far = _on("main", 150.0, 10.0, dpsi=side * 0.45)
    near = _on("main", 150.0, 10.0, dpsi=side * 0.35)
    assert not solve_reference(_mpc(lim, wide), far, "main", THETA_MC).success
    assert solve_reference(_mpc(lim, wide), near, "main", THETA_MC).success
    assert solve_reference(_mpc(lim, wide, heading_error_max_rad=0.6), far, "main", THETA_MC).success


def test_a_close_leader_makes_the_rear_end_cbf_decide(mpc):
    """Inside the rear-end set but closing: the rear CBF binds at stage 0 (its condition 0),
    and the first input brakes harder than on a free road."""
    x0 = _on("main", 20.0, 12.0)
    lead = _on("main", 36.0, 9.0)
    ip = predict_states(GEOM, "main", lead, 2, 0.2)
    r = solve_reference(mpc, x0, "main", THETA_MC, ip=ip)
    free = solve_reference(mpc, x0, "main", THETA_MC)
    assert r.success and free.success and r.u[0] < free.u[0] - 0.5
    p = mpc.parameters(x0, "main", THETA_MC, ip, None, mpc._initial_guess(object(), "main", x0))
    row = p[mpc.problem.layout["stages"]][: STAGE.size]
    t = stage_terms(x0, r.u, np.zeros(2), row, THETA_MC.to_array(), p[mpc.problem.layout["road"]],
                    mpc.limits, mpc.barrier, mpc.settings)  # fmt: skip
    assert float(t["barrier"][0]) > 0 and float(t["safety"][0]) == pytest.approx(0.0, abs=1e-6)
    mpc.reset()
    np.testing.assert_allclose(r.u, mpc.solve("ego", x0, "main", THETA_MC, ip=ip).u, atol=1e-4)


def test_a_close_merging_vehicle_makes_the_merge_cbf_decide(mpc):
    x0 = _on("merge", 20.0, 12.0)
    d_i = GEOM.merge.arc_length_m - 20.0
    ic = MergeNeighbour(np.array([d_i - 10.0, d_i - 10.0 - 0.2 * 9.0]), np.array([9.0, 9.0]))
    r = solve_reference(mpc, x0, "merge", THETA_MC, ic=ic)
    free = solve_reference(mpc, x0, "merge", THETA_MC)
    assert r.success and r.u[0] < free.u[0] - 0.5
    p = mpc.parameters(x0, "merge", THETA_MC, None, ic, mpc._initial_guess(object(), "merge", x0))
    row = p[mpc.problem.layout["stages"]][: STAGE.size]
    t = stage_terms(x0, r.u, np.zeros(2), row, THETA_MC.to_array(), p[mpc.problem.layout["road"]],
                    mpc.limits, mpc.barrier, mpc.settings)  # fmt: skip
    assert float(t["barrier"][1]) > 0 and float(t["safety"][1]) == pytest.approx(0.0, abs=1e-6)


def test_inside_lets_the_rear_gain_decide_outside_the_rear_safe_set():
    """6.0 m behind a leader at its own speed: outside the rear-end set. "always" demands
    b_rear >= 0 after one step (out of reach); "inside" drops that while b_rear(x_0) < 0, so
    a slow return (small gain) is feasible and a fast one is not."""
    x0 = _on("main", 20.0, 12.0)
    ip = predict_states(GEOM, "main", _on("main", 26.0, 12.0), 2, 0.2)
    slow, fast = replace(THETA_MC, alpha_rear=0.1), replace(THETA_MC, alpha_rear=5.0)
    verdicts = {}
    for mode in ("always", "inside"):
        m = _mpc(state_barriers=mode)
        for label, th in (("slow", slow), ("fast", fast)):
            verdicts[mode, label] = solve_reference(m, x0, "main", th, ip=ip).success
    assert verdicts == {
        ("always", "slow"): False,
        ("always", "fast"): False,
        ("inside", "slow"): True,
        ("inside", "fast"): False,
    }


def test_a_failed_solve_is_nan_and_says_why(mpc):
    x0 = _on("merge", 20.0, 10.0)
    r = solve_reference(mpc, x0, "merge", THETA_MC, max_iter=1)
    assert r.success is False and r.status == "Maximum_Iterations_Exceeded"
    assert r.u.shape == (2,) and np.isnan(r.u).all()
    assert solve_reference(mpc, x0, "merge", THETA_MC, max_iter=50).success


def test_the_speed_bounds_decide_when_they_bind():
    """v_max: with v_des = v_max = 20 and a weak speed gain the v_max CBF caps the
    acceleration at alpha (v_max - v) (its condition 0). v_min: braking for a close leader
    (a ~ -2.2) is infeasible when the v_min CBF allows only a >= -alpha (v - v_min) = -1, feasible with a gain
    that allows the braking."""
    lim = VehicleLimits(v_des_mps=20.0, v_max_mps=20.0)
    x0 = _on("main", 30.0, 19.8)
    r = solve_reference(_mpc(lim), x0, "main", replace(THETA_MC, alpha_speed=0.05))
    assert r.success and r.u[0] == pytest.approx(0.05 * 0.2, abs=1e-5)
    x0 = _on("main", 20.0, 12.0)
    ip = predict_states(GEOM, "main", _on("main", 35.0, 9.0), 2, 0.2)
    low = _mpc(VehicleLimits(v_min_mps=11.0))
    assert solve_reference(_mpc(), x0, "main", THETA_MC, ip=ip).success
    assert not solve_reference(low, x0, "main", THETA_MC, ip=ip).success  # a >= -1 is not enough
    assert solve_reference(low, x0, "main", replace(THETA_MC, alpha_speed=10.0), ip=ip).success


def test_a_heading_error_is_corrected_as_the_mpc_does(mpc):
    # the heading CLF (relaxed by e_psi at a cost) decides the steering
    # (steering made expensive, so the relaxation e_psi is used and the CLF binds)
    x0 = _on("main", 150.0, 10.0, dpsi=0.1)
    theta = replace(THETA_MC, w_steer=50.0)
    r = solve_reference(mpc, x0, "main", theta)
    mpc.reset()
    m = mpc.solve("ego", x0, "main", theta)
    assert r.success and r.u[1] < -0.003
    # fatrop stops within ~2e-4 of IPOPT here; the CLF relaxed by 1 moves the steering by 2e-3
    np.testing.assert_allclose(r.u, m.u, atol=5e-4)


def test_the_mpcs_warm_starts_are_not_used(mpc):
    """The reference starts from the MPC's cold guess whatever the MPC has stored, under
    any key (a warm start from far away would change the stage parameters it is built on)."""
    x0 = _on("merge", 20.0, 10.0)
    mpc.reset()
    cold = solve_reference(mpc, x0, "merge", THETA_MC)
    for key in (None, "ego"):
        assert not mpc.solve(key, _on("merge", 150.0, 10.0), "merge", THETA_MC).infeasible
        r = solve_reference(mpc, x0, "merge", THETA_MC)
        assert r.success and np.allclose(r.u, cold.u, atol=1e-9), key
    mpc.reset()


def test_a_solve_prints_nothing(mpc, capfd):
    solve_reference(mpc, _on("merge", 20.0, 10.0), "merge", THETA_MC)
    out, err = capfd.readouterr()
    assert out == "" and err == ""


def test_solve_ms_is_the_wall_time_of_build_and_solve(mpc, monkeypatch):
    import cavmerge.control.reference as ref

    ticks = iter([100.0, 100.25])
    monkeypatch.setattr(ref.time, "perf_counter", lambda: next(ticks))
    assert solve_reference(mpc, _on("merge", 20.0, 10.0), "merge", THETA_MC).solve_ms == 250.0


# The "inside" rule at each set's boundary: b_j(x_0) = 0 exactly (the set's boundary: the
# predicted-state barrier holds, as under "always") and 1e-7 outside it (it is dropped).
# The barriers: the rear-end ellipse with a_e^2 = 1 (b = D^2 - v^2), the merge barrier with
# phi_r = delta = 0 (b = d_i - d_c), the exit's boundaries at y = +-2.4; back-off 0.5; weak
# boundary gains, so the predicted-state barrier is what the solve runs into.
EXACT = BarrierParams(ellipse_a2_s2=1.0, phi_r_s=0.0, delta_m=0.0)
WEAK = replace(THETA_MC, alpha1_left=0.1, alpha2_left=0.1, alpha1_right=0.1, alpha2_right=0.1)


def _at_boundary(which, out):
    """(x0, road, ip, ic) with b_which(x0) = 0, or ``out`` (1e-7) outside."""
    if which == "rear":
        x0 = np.array([-40.0, 0.0, math.pi, 12.0])
        lx = -52.0 + out  # D = 12 = v
        return x0, "main", np.array([[lx, 0.0, math.pi, 12.0], [lx - 2.4, 0.0, math.pi, 12.0]]), None
    if which == "merge":
        x0 = _on("merge", 20.0, 10.0)
        R = GEOM.merge.radius_m
        d_c = R * math.atan2(x0[0], R - x0[1]) + out  # d_i, the way `stage_terms` computes it
        return x0, "merge", None, MergeNeighbour(np.array([d_c, d_c - 0.2 * 12.0]), np.array([12.0, 12.0]))
    y = (2.4 + out) * (1 if which == "left" else -1)
    return np.array([-40.0, y, math.pi - 0.05 * np.sign(y), 12.0]), "main", None, None


@pytest.mark.parametrize("which", ["rear", "merge", "left", "right"])
def test_inside_holds_each_state_barrier_from_the_boundary_on(which):
    m_in, m_always = (
        MPC(
            GEOM,
            VehicleLimits(),
            EXACT,
            MPCSettings(horizon=2, jit=False, barrier_backoff=0.5, state_barriers=s),
        )
        for s in ("inside", "always")
    )
    j = ["rear", "merge", "left", "right"].index(which)
    x0, road, ip, ic = _at_boundary(which, 0.0)
    p = m_in.parameters(x0, road, WEAK, ip, ic, m_in._initial_guess(object(), road, x0))
    now = stage_terms(x0, np.zeros(2), np.zeros(2), stages(p, 2)[0], WEAK.to_array(), p[17:19],
                      m_in.limits, EXACT, m_in.settings)["barrier"]  # fmt: skip
    assert float(now[j]) + (0.5 if j < 2 else 0.0) == 0.0  # exactly on the boundary
    on = solve_reference(m_in, x0, road, WEAK, ip=ip, ic=ic)
    always = solve_reference(m_always, x0, road, WEAK, ip=ip, ic=ic)
    outside = solve_reference(m_in, *_at_boundary(which, 1e-7)[:2], WEAK, *_at_boundary(which, 1e-7)[2:])
    # on the boundary "inside" is "always"; a hair outside the barrier is dropped: it changes
    assert on.success == always.success and np.allclose(on.u, always.u, atol=1e-6, equal_nan=True)
    if on.success:  # the rear end: the predicted b_rear - back-off is 0 at stage 1 (it binds)
        x1 = np.asarray(rk4(ca.DM(x0), on.u, 0.2, m_in.limits.wheelbase_m)).ravel()
        b1 = stage_terms(x1, np.zeros(2), np.zeros(2), stages(p, 2)[1], WEAK.to_array(), p[17:19],
                         m_in.limits, EXACT, m_in.settings)["barrier"]  # fmt: skip
        assert float(b1[j]) == pytest.approx(0.0, abs=1e-6)
    assert on.success != outside.success or np.abs(on.u - outside.u).max() > 0.05
