"""The one vehicle model: RK4 (MPC) vs solve_ivp (plant) and their consistency."""

import casadi as ca
import numpy as np
import pytest

from cavmerge.control.dynamics import (
    PLANT_TOL_M,
    VehicleLimits,
    drift_and_input_matrix,
    plant_step,
    rhs,
    rk4_step,
)

LIM = VehicleLimits()


def test_control_affine_form_matches_rhs():
    x = ca.SX.sym("x", 4)
    u = ca.SX.sym("u", 2)
    f, g = drift_and_input_matrix(x, LIM.wheelbase_m)
    diff = ca.Function("d", [x, u], [rhs(x, u, LIM.wheelbase_m, ca) - (f + ca.mtimes(g, u))])
    rng = np.random.default_rng(1)
    for _ in range(5):
        assert np.allclose(np.asarray(diff(rng.normal(size=4), rng.normal(size=2))), 0.0, atol=1e-12)


def test_rk4_matches_plant():
    x0 = np.array([50.0, 3.0, 3.3, 12.0])
    u = np.array([1.5, -0.05])
    rk = np.asarray(rk4_step(ca.DM(x0), ca.DM(u), 0.2, LIM.wheelbase_m)).ravel()
    pl = plant_step(x0, u, 0.2, LIM)
    assert np.allclose(rk, pl, atol=1e-5)


def test_plant_vectorised_equals_single():
    X = np.array([[50.0, 3.0, 3.3, 12.0], [10.0, 0.0, np.pi, 5.0], [0.0, 1.0, 3.0, 0.5]])
    U = np.array([[1.0, 0.01], [-2.0, 0.0], [-5.0, 0.1]])
    together = plant_step(X, U, 0.2, LIM)
    for i in range(3):
        assert np.allclose(together[i], plant_step(X[i], U[i], 0.2, LIM), atol=1e-8)


def test_plant_stops_instead_of_reversing():
    x = plant_step(np.array([0.0, 0.0, np.pi, 0.5]), np.array([-5.0, 0.0]), 0.2, LIM)
    assert x[3] == 0.0
    assert x[0] == pytest.approx(-(0.5**2) / (2 * 5.0), abs=1e-8)


def test_limits_validation():
    from cavmerge.errors import ConfigError

    with pytest.raises(ConfigError, match="a_min"):
        VehicleLimits(a_min_mps2=1.0)
    assert np.allclose(LIM.clip_input([9.0, -2.0]), [4.0, -np.pi / 4])


def test_plant_step_is_accurate_to_its_tolerance_over_a_long_turn():
    """A 4 s hold of a = 0.5 m/s² and φ = 0.3 rad from 8 m/s (14 rad of turning): the plant's
    state against a fine classical RK4 of the same right-hand side (20 000 steps, error
    ~1e-13), to `PLANT_TOL_M` (the quadrature's panels follow the turn)."""
    x0, u, T, n = np.array([0.0, 0.0, 0.1, 8.0]), np.array([0.5, 0.3]), 4.0, 20_000
    x, h = x0.copy(), T / n
    for _ in range(n):
        k1 = rhs(x, u, LIM.wheelbase_m, np)
        k2 = rhs(x + h / 2 * k1, u, LIM.wheelbase_m, np)
        k3 = rhs(x + h / 2 * k2, u, LIM.wheelbase_m, np)
        k4 = rhs(x + h * k3, u, LIM.wheelbase_m, np)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    assert np.allclose(plant_step(x0, u, T, LIM), x, rtol=0, atol=PLANT_TOL_M)


def _solve_ivp_step(x0, u, dt):
    """The plant step by scipy's DOP853 on `rhs` at a tight tolerance (the plant before issue 28,
    at rtol 1e-12 instead of 1e-8), stopping at v = 0 as the plant does."""
    from scipy.integrate import solve_ivp

    t_stop = x0[3] / -u[0] if u[0] < 0 else np.inf
    T = min(dt, t_stop)
    out = x0.copy()
    if T > 0:
        f = lambda _t, z: rhs(z, u, LIM.wheelbase_m, np)
        out = solve_ivp(f, (0.0, T), x0, method="DOP853", rtol=1e-12, atol=1e-13).y[:, -1].copy()
    if t_stop < dt:
        out[3] = 0.0
    return out


def test_plant_step_equals_solve_ivp_across_the_control_box():
    """Random states and inputs over the whole box (speeds 0-20 m/s, full steer, full braking:
    stops within the step included), one 0.2-s step: the closed-form plant against solve_ivp,
    every component within `PLANT_TOL_M` (measured: 2.3e-12 m)."""
    rng = np.random.default_rng(28)
    n = 400
    X = np.column_stack(
        [rng.uniform(-40, 105, n), rng.uniform(-3, 50, n), rng.uniform(2.0, 4.5, n), rng.uniform(0, 20, n)]
    )
    X[:40, 3] = rng.uniform(0, 0.5, 40)  # slow: most of these stop within the step
    U = np.column_stack([rng.uniform(-5, 4, n), rng.uniform(-np.pi / 4, np.pi / 4, n)])
    got = plant_step(X, U, 0.2, LIM)
    want = np.array([_solve_ivp_step(X[i], U[i], 0.2) for i in range(n)])
    assert np.abs(got - want).max() <= PLANT_TOL_M
    assert np.sum(got[:, 3] == 0.0) >= 20  # the stop branch was exercised


def test_plant_step_of_one_vehicle_is_bitwise_its_row_in_a_batch():
    """The quadrature does not depend on the other vehicles of the call: same scenario and
    seed give the same CSVs whichever CAVs share a step."""
    rng = np.random.default_rng(1)
    X = np.column_stack(
        [rng.uniform(0, 100, 25), rng.uniform(0, 30, 25), rng.uniform(2, 4, 25), rng.uniform(0, 20, 25)]
    )
    U = np.column_stack([rng.uniform(-5, 4, 25), rng.uniform(-0.7, 0.7, 25)])
    batch = plant_step(X, U, 0.2, LIM)
    assert all(np.array_equal(plant_step(X[i], U[i], 0.2, LIM), batch[i]) for i in range(25))


def test_clip_input_is_np_clip_byte_for_byte():
    """The one-input fast path of `VehicleLimits.clip_input` gives np.clip's bytes: NaN, signed
    zeros, infinities, the box's own edges, random inputs; a batch of inputs goes to np.clip."""
    import itertools

    lim = VehicleLimits()
    special = [np.nan, np.inf, -np.inf, 0.0, -0.0, lim.a_min_mps2, lim.a_max_mps2, lim.steer_max_rad, 9.0]
    special += [-lim.steer_max_rad, -9.0, 0.3]
    rng = np.random.default_rng(3)
    cases = [np.array(p) for p in itertools.product(special, special)] + list(rng.normal(0, 5, (500, 2)))
    for u in cases:
        assert lim.clip_input(u).tobytes() == np.clip(u, lim.u_lower, lim.u_upper).tobytes(), u
    batch = rng.normal(0, 5, (7, 2))
    assert np.array_equal(lim.clip_input(batch), np.clip(batch, lim.u_lower, lim.u_upper))
