"""The one vehicle model: RK4 (MPC) vs solve_ivp (plant) and their consistency."""

import casadi as ca
import numpy as np
import pytest

from cavmerge.control.dynamics import VehicleLimits, drift_and_input_matrix, plant_step, rhs, rk4_step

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
    """A 4 s hold of a = 0.5 m/s² and φ = 0.3 rad from 8 m/s: the plant's state against a
    fine classical RK4 of the same right-hand side (20 000 steps, error ~1e-13), to 1e-6 --
    what ``rtol = 1e-8`` buys (SciPy's default 1e-3 is off by more)."""
    x0, u, T, n = np.array([0.0, 0.0, 0.1, 8.0]), np.array([0.5, 0.3]), 4.0, 20_000
    x, h = x0.copy(), T / n
    for _ in range(n):
        k1 = rhs(x, u, LIM.wheelbase_m, np)
        k2 = rhs(x + h / 2 * k1, u, LIM.wheelbase_m, np)
        k3 = rhs(x + h / 2 * k2, u, LIM.wheelbase_m, np)
        k4 = rhs(x + h * k3, u, LIM.wheelbase_m, np)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    assert np.allclose(plant_step(x0, u, T, LIM), x, rtol=0, atol=1e-6)
