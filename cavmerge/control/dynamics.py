"""The vehicle model (SPEC §2, paper eq. VehicleDynamics): one definition for MPC and plant.

State ``x = (x, y, psi, v)`` [m, m, rad, m/s], input ``u = (a, phi)`` [m/s^2, rad]::

    xdot = v cos(psi),  ydot = v sin(psi),  psidot = v phi / (l_f + l_r),  vdot = a

`rhs` is written once against an array namespace (CasADi or NumPy), so the MPC's
RK4 predictor (CasADi SX) and the plant (scipy ``solve_ivp`` on NumPy arrays,
vectorised over all vehicles) evaluate the very same expressions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from types import ModuleType
from typing import TYPE_CHECKING, Any

import numpy as np

from cavmerge.errors import ConfigError
from cavmerge.lazy import lazy_module

if TYPE_CHECKING:
    import casadi as ca
else:
    ca = lazy_module("casadi")  # loaded at first use: `cavmerge check` never needs it

NX = 4  # state dimension
NU = 2  # input dimension
STATE_NAMES = ("x_m", "y_m", "psi_rad", "v_mps")
INPUT_NAMES = ("a_mps2", "steer_rad")


@dataclass(frozen=True)
class VehicleLimits:
    """Vehicle parameters and limits (paper values; (ref) l_f = l_r = 0.39 m)."""

    l_f_m: float = 0.39  # [m] centre of mass to front axle
    l_r_m: float = 0.39  # [m] centre of mass to rear axle
    a_min_mps2: float = -5.0  # [m/s^2]
    a_max_mps2: float = 4.0  # [m/s^2]
    steer_max_rad: float = math.pi / 4  # [rad] |phi| <= steer_max
    v_min_mps: float = 0.0  # [m/s]
    v_max_mps: float = 20.0  # [m/s]
    v_des_mps: float = 15.0  # [m/s]

    def __post_init__(self) -> None:
        if not (self.l_f_m > 0 and self.l_r_m > 0):
            raise ConfigError(
                f"vehicle.l_f_m and vehicle.l_r_m must be > 0 m, got {self.l_f_m}, {self.l_r_m}"
            )
        if not self.a_min_mps2 < 0 < self.a_max_mps2:
            raise ConfigError(
                f"vehicle needs a_min_mps2 < 0 < a_max_mps2, got {self.a_min_mps2}, {self.a_max_mps2}"
            )
        if not 0 < self.steer_max_rad < math.pi / 2:
            raise ConfigError(f"vehicle.steer_max_rad must be in (0, pi/2), got {self.steer_max_rad}")
        if not 0 <= self.v_min_mps < self.v_des_mps <= self.v_max_mps:
            raise ConfigError(
                "vehicle needs 0 <= v_min_mps < v_des_mps <= v_max_mps, got "
                f"{self.v_min_mps}, {self.v_des_mps}, {self.v_max_mps}"
            )

    @property
    def wheelbase_m(self) -> float:
        return self.l_f_m + self.l_r_m

    @property
    def u_lower(self) -> np.ndarray:
        return np.array([self.a_min_mps2, -self.steer_max_rad])

    @property
    def u_upper(self) -> np.ndarray:
        return np.array([self.a_max_mps2, self.steer_max_rad])

    def clip_input(self, u: np.ndarray) -> np.ndarray:
        """Input clipped to the control box."""
        return np.clip(np.asarray(u, dtype=float), self.u_lower, self.u_upper)


def rhs(x: Any, u: Any, wheelbase: float, xp: ModuleType) -> Any:
    """Right-hand side f(x) + g(x) u, for ``xp`` = casadi or numpy.

    With NumPy, ``x`` may be (4,) or (4, n) and ``u`` (2,) or (2, n): n vehicles at once.
    """
    psi, v = x[2], x[3]
    a, phi = u[0], u[1]
    terms = (v * xp.cos(psi), v * xp.sin(psi), v * phi / wheelbase, a)
    if xp is ca:
        return ca.vertcat(*terms)
    return np.stack(np.broadcast_arrays(*terms))


def drift_and_input_matrix(x: ca.SX, wheelbase: float) -> tuple[ca.SX, ca.SX]:
    """``f(x)`` and ``g(x)`` of the control-affine form, derived from `rhs` by AD."""
    u = ca.SX.sym("u", NU)
    xdot = rhs(x, u, wheelbase, ca)
    g = ca.jacobian(xdot, u)
    f = ca.substitute(xdot, u, ca.DM.zeros(NU))
    return f, g


def rk4_step(x: Any, u: Any, dt: float, wheelbase: float) -> Any:
    """One RK4 step of length ``dt`` with ``u`` held (symbolic, for the MPC)."""
    k1 = rhs(x, u, wheelbase, ca)
    k2 = rhs(x + dt / 2 * k1, u, wheelbase, ca)
    k3 = rhs(x + dt / 2 * k2, u, wheelbase, ca)
    k4 = rhs(x + dt * k3, u, wheelbase, ca)
    return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def plant_step(
    x0: np.ndarray, u: np.ndarray, dt: float, limits: VehicleLimits, rtol: float = 1e-8
) -> np.ndarray:
    """Integrate the plant over ``dt`` with ``u`` held (scipy DOP853).

    ``x0`` (4,) with ``u`` (2,) for one vehicle, or (n, 4) with (n, 2) for n vehicles
    integrated together in one call. The speed is kept in ``[0, v_max]`` by the
    integration: a braking vehicle stops at v = 0 instead of reversing (the hold
    of ``a < 0`` ends at standstill, as in SUMO).
    """
    x0 = np.asarray(x0, dtype=float)
    u = np.asarray(u, dtype=float)
    single = x0.ndim == 1
    X = np.atleast_2d(x0).T.copy()  # (4, n)
    U = np.atleast_2d(u).T.copy()  # (2, n)
    wb = limits.wheelbase_m
    # A vehicle that would reach v < 0 within dt brakes only until it stops.
    t_stop = np.where(U[0] < 0, X[3] / np.maximum(-U[0], 1e-12), np.inf)
    stops = t_stop < dt
    if np.any(stops):
        out = np.empty_like(X)
        for idx in np.flatnonzero(stops):
            xi = _integrate(X[:, [idx]], U[:, [idx]], float(t_stop[idx]), wb, rtol)
            xi[3] = 0.0
            out[:, idx] = xi[:, 0]
        keep = np.flatnonzero(~stops)
        if keep.size:
            out[:, keep] = _integrate(X[:, keep], U[:, keep], dt, wb, rtol)
        X = out
    else:
        X = _integrate(X, U, dt, wb, rtol)
    return X[:, 0] if single else X.T


def _integrate(X: np.ndarray, U: np.ndarray, dt: float, wb: float, rtol: float) -> np.ndarray:
    if dt <= 0:
        return X.copy()
    from scipy.integrate import solve_ivp  # here: scipy.integrate takes ~0.8 s to import

    n = X.shape[1]

    def f(_t: float, z: np.ndarray) -> np.ndarray:
        return rhs(z.reshape(NX, n), U, wb, np).ravel()

    sol = solve_ivp(f, (0.0, dt), X.ravel(), method="DOP853", rtol=rtol, atol=1e-9)
    if not sol.success:  # pragma: no cover - DOP853 on this smooth ODE does not fail
        raise RuntimeError(f"plant integration failed: {sol.message}")
    return sol.y[:, -1].reshape(NX, n)
