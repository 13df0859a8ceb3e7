"""The vehicle model (SPEC §2, paper eq. VehicleDynamics): one definition for MPC and plant.

State ``x = (x, y, psi, v)`` [m, m, rad, m/s], input ``u = (a, phi)`` [m/s^2, rad]::

    xdot = v cos(psi),  ydot = v sin(psi),  psidot = v phi / (l_f + l_r),  vdot = a

`rhs` is written once against an array namespace (CasADi or NumPy): the MPC's RK4
predictor (CasADi SX) evaluates it. The plant (`plant_step`) is the exact solution of the
same ODE with the input held: ``v = v0 + a t`` and ``psi = psi0 + (phi / wheelbase)(v0 t +
a t^2 / 2)`` in closed form, the position by Gauss-Legendre quadrature of ``v cos psi``,
``v sin psi`` (`PLANT_NODES` nodes per panel of at most `PLANT_PANEL_RAD` of turning), all
vehicles at once in NumPy. It agrees with scipy's ``solve_ivp`` of `rhs` at a tight
tolerance to ~1e-12 m over a step (`PLANT_TOL_M` is what the tests hold it to,
``tests/control/test_dynamics.py``), and replaced ``solve_ivp`` (DOP853, rtol 1e-8, whose
own error was ~3e-8 m per step) in 2026-12 (issue 28: 10x less time, no SciPy import).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from types import ModuleType
from typing import TYPE_CHECKING, Any

from cavmerge.errors import ConfigError
from cavmerge.lazy import lazy_module

if TYPE_CHECKING:
    import casadi as ca
    import numpy as np
else:
    ca = lazy_module("casadi")  # loaded at first use: `cavmerge check` never needs it
    np = lazy_module("numpy")  # (and numpy: check's config is made of these dataclasses)

NX = 4  # state dimension
NU = 2  # input dimension
STATE_NAMES = ("x_m", "y_m", "psi_rad", "v_mps")
INPUT_NAMES = ("a_mps2", "steer_rad")
PLANT_NODES = 16  # Gauss-Legendre nodes per panel of the plant's position integrals
PLANT_PANEL_RAD = 1.0  # [rad] a panel's largest heading change (more panels on a longer turn)
PLANT_TOL_M = 1e-9  # [m] the plant against solve_ivp of `rhs` (rtol 1e-12), per 0.2-s step


@functools.cache
def _gauss_legendre() -> tuple[np.ndarray, np.ndarray]:
    """The nodes and weights of `PLANT_NODES`-point Gauss-Legendre on [-1, 1] (at first use)."""
    return np.polynomial.legendre.leggauss(PLANT_NODES)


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
        """Input clipped to the control box (NaN stays NaN)."""
        u = np.asarray(u, dtype=float)
        if u.shape == (2,):  # one input: np.clip's values (min(max(.)), NaN kept) without its overhead
            a, steer = u.tolist()
            lim = self.steer_max_rad
            return np.array([min(max(a, self.a_min_mps2), self.a_max_mps2), min(max(steer, -lim), lim)])
        return np.clip(u, self.u_lower, self.u_upper)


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


def plant_step(x0: np.ndarray, u: np.ndarray, dt: float, limits: VehicleLimits) -> np.ndarray:
    """The plant over ``dt`` with ``u`` held: the exact solution of `rhs` (module doc).

    ``x0`` (4,) with ``u`` (2,) for one vehicle, or (n, 4) with (n, 2) for n vehicles
    integrated together in one call. A braking vehicle stops at v = 0 instead of reversing
    (the hold of ``a < 0`` ends at standstill, as in SUMO) and stands for the rest of the step.
    """
    x0 = np.asarray(x0, dtype=float)
    u = np.asarray(u, dtype=float)
    single = x0.ndim == 1
    X, U = np.atleast_2d(x0), np.atleast_2d(u)
    v0, psi0 = X[:, 3], X[:, 2]
    a, k = U[:, 0], U[:, 1] / limits.wheelbase_m  # k: heading change per metre travelled
    # a vehicle that would reach v < 0 within dt brakes only until it stops
    t_stop = np.where(a < 0, v0 / np.maximum(-a, 1e-12), np.inf)
    stops = t_stop < dt
    T = np.maximum(np.minimum(dt, t_stop), 0.0)  # how long each vehicle moves

    def travelled(t: np.ndarray) -> np.ndarray:  # arc length at times t (n, ...) [m]
        return v0[:, None] * t + 0.5 * a[:, None] * t * t

    s_end = travelled(T[:, None])[:, 0]
    # panels enough for the sharpest turn the limits allow over dt (so a vehicle's result does not
    # depend on the others integrated with it), or for this call's sharpest if that is sharper
    turn = max(
        (limits.v_max_mps + limits.a_max_mps2 * dt) * limits.steer_max_rad / limits.wheelbase_m * dt,
        float(np.max(np.abs(k * s_end), initial=0.0)),
    )
    panels = max(1, math.ceil(turn / PLANT_PANEL_RAD))
    # nodes and weights of `panels` equal panels of [0, T], each with the Gauss-Legendre rule
    gl_nodes, gl_weights = _gauss_legendre()
    frac = ((np.arange(panels)[:, None] + 0.5 * (gl_nodes[None, :] + 1.0)) / panels).ravel()
    tau = T[:, None] * frac[None, :]
    w = (0.5 / panels) * T[:, None] * np.tile(gl_weights, panels)[None, :]
    speed = v0[:, None] + a[:, None] * tau
    psi = psi0[:, None] + k[:, None] * travelled(tau)
    out = np.empty_like(X)
    out[:, 0] = X[:, 0] + np.sum(w * speed * np.cos(psi), axis=1)
    out[:, 1] = X[:, 1] + np.sum(w * speed * np.sin(psi), axis=1)
    out[:, 2] = psi0 + k * s_end
    out[:, 3] = np.where(stops, 0.0, v0 + a * T)
    return out[0] if single else out
