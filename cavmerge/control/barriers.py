"""Barrier functions, HOCBFs and CLFs (SPEC §4), built symbolically with CasADi.

Every barrier ``b(x_i, x_other) >= 0`` is written once, against an array namespace
(``casadi`` for the MPC, ``numpy`` for the safety metrics on real trajectories).
Lie derivatives are never hand-expanded: `time_derivative` differentiates an
expression along the ego's dynamics *and* the other vehicle's motion with CasADi
forward-mode AD (``jtimes``), and `hocbf` builds

    zeta_0 = b,   zeta_i = d/dt zeta_{i-1} + alpha_i(zeta_{i-1}),   i = 1..m

for any relative degree m; the constraint is ``zeta_m >= 0``.

Class-K families (`CLASS_K`): ``linear`` p b (default), ``quadratic`` p b|b| and
``cubic`` p b^3 -- all strictly increasing with alpha(0) = 0 on the whole real line,
and C^1 or smoother, as an HOCBF of relative degree 2 requires of alpha_1.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from types import ModuleType
from typing import TYPE_CHECKING, Any, Literal, get_args

from cavmerge.errors import ConfigError
from cavmerge.lazy import lazy_module

if TYPE_CHECKING:
    import casadi as ca
    import numpy as np
else:
    ca = lazy_module("casadi")  # loaded at first use: `cavmerge check` never needs it
    np = lazy_module("numpy")  # (and numpy: check's config is made of these dataclasses)

ClassK = Callable[[Any, Any], Any]
ClassKName = Literal["linear", "quadratic", "cubic"]
RearFrame = Literal["lane", "xy"]


def _quadratic(p: Any, b: Any) -> Any:
    return p * b * (ca.fabs(b) if isinstance(b, ca.SX | ca.MX) else np.abs(b))


CLASS_K: dict[str, ClassK] = {
    "linear": lambda p, b: p * b,
    "quadratic": _quadratic,
    "cubic": lambda p, b: p * b**3,
}
assert tuple(CLASS_K) == get_args(ClassKName)


def class_k(name: str) -> ClassK:
    try:
        return CLASS_K[name]
    except KeyError:
        raise ConfigError(f"unknown class-K family {name!r}; choose one of: {', '.join(CLASS_K)}") from None


@dataclass(frozen=True)
class BarrierParams:
    """Constants of the barriers ((ref) values)."""

    ellipse_a2_s2: float = 1.5  # [s^2] rear-end ellipse, longitudinal (x) axis
    ellipse_b2_s2: float = 1.0  # [s^2] rear-end ellipse, lateral (y) axis
    phi_r_s: float = 1.2  # [s] merge reaction time at MP
    delta_m: float = 3.74  # [m] minimum merge distance
    class_k: ClassKName = "linear"  # class-K family of every CBF and HOCBF
    rear_frame: RearFrame = "lane"  # "lane" (gap along the leader's heading) or "xy" (SPEC's ellipse)

    def __post_init__(self) -> None:
        if not (self.ellipse_a2_s2 > 0 and self.ellipse_b2_s2 > 0):
            raise ConfigError("barriers.ellipse_a2_s2 and ellipse_b2_s2 must be > 0 s^2")
        if not self.phi_r_s >= 0:
            raise ConfigError(f"barriers.phi_r_s must be >= 0 s, got {self.phi_r_s}")
        if not self.delta_m >= 0:
            raise ConfigError(f"barriers.delta_m must be >= 0 m, got {self.delta_m}")
        class_k(self.class_k)
        if self.rear_frame not in ("lane", "xy"):
            raise ConfigError(f"barriers.rear_frame must be 'lane' or 'xy', got {self.rear_frame!r}")


def _atan2(xp: ModuleType) -> Callable[[Any, Any], Any]:
    return ca.atan2 if xp is ca else np.arctan2


# ------------------------------------------------------------------ barriers
def rear_end(xi: Any, xp_: Any, prm: BarrierParams) -> Any:
    """Rear-end barrier b1 [m^2/s^2] of ego ``xi`` behind ``xp_`` (both (x, y, psi, v)).

    ``rear_frame="xy"`` (SPEC): (x_i - x_p)^2 / a_e^2 + (y_i - y_p)^2 / b_e^2 - v_i^2.
    ``rear_frame="lane"`` (default): (Δ_long)^2 / a_e^2 - v_i^2 with Δ_long the gap
    along the leader's heading. In one lane a lateral offset does not separate two
    vehicles (SUMO, like the road, sees them in the same lane), and with the x-y
    ellipse an MPC pushed by the speed CLF swerves to the lane edge to "gain" b1 and
    can pass a slow leader; on the exit (y = 0, heading pi) both forms are the same.
    """
    dx = xi[0] - xp_[0]
    dy = xi[1] - xp_[1]
    if prm.rear_frame == "xy":
        return dx * dx / prm.ellipse_a2_s2 + dy * dy / prm.ellipse_b2_s2 - xi[3] * xi[3]
    cos, sin = (
        (ca.cos, ca.sin)
        if isinstance(xi, ca.SX | ca.MX) or isinstance(xp_, ca.SX | ca.MX)
        else (np.cos, np.sin)
    )
    d_long = dx * cos(xp_[2]) + dy * sin(xp_[2])
    return d_long * d_long / prm.ellipse_a2_s2 - xi[3] * xi[3]


def distance_to_mp_on_arc(xi: Any, radius: Any, xp: ModuleType = ca) -> Any:
    """d = R atan2(x, R - y): arc length to MP on an arc of centre (0, R) [m]."""
    return radius * _atan2(xp)(xi[0], radius - xi[1])


def merge(xi: Any, d_c: Any, radius: Any, length: Any, prm: BarrierParams, xp: ModuleType = ca) -> Any:
    """b2 = d_i - d_c - Phi(s_i) v_i - delta, Phi(s) = phi_r s / L_i  [m]."""
    d_i = distance_to_mp_on_arc(xi, radius, xp)
    s_i = length - d_i
    return d_i - d_c - prm.phi_r_s * s_i / length * xi[3] - prm.delta_m


def boundary(xi: Any, coeffs: Any) -> Any:
    """Boundary quadric kappa |p|^2 + n . p + e (see `geometry`), ~ metres to the edge."""
    x, y = xi[0], xi[1]
    return coeffs[0] * (x * x + y * y) + coeffs[1] * x + coeffs[2] * y + coeffs[3]


def speed_min(xi: Any, v_min: float) -> Any:
    return xi[3] - v_min


def speed_max(xi: Any, v_max: float) -> Any:
    return v_max - xi[3]


# -------------------------------------------------------- CLF references
def heading_reference(xi: Any, radius: Any, is_line: Any, lookahead_m: float, xp: ModuleType = ca) -> Any:
    """psi_ref: lane tangent at the vehicle's position plus a look-ahead to the centreline.

    On an arc of centre (0, R) the tangent is ``pi + atan2(x, R - y)``; on the exit it
    is ``pi``. ``psi_ref = tangent + atan(offset / lookahead)`` with `lateral_offset`,
    so a vehicle off the centre line is steered back to it. ``is_line`` (0/1) picks
    the primitive exactly.
    """
    atan = ca.atan if xp is ca else np.arctan
    offset = lateral_offset(xi, radius, is_line, xp)
    arc_tangent = np.pi + _atan2(xp)(xi[0], radius - xi[1])
    tangent = is_line * np.pi + (1 - is_line) * arc_tangent
    return tangent + atan(offset / lookahead_m)


def lateral_offset(xi: Any, radius: Any, is_line: Any, xp: ModuleType = ca) -> Any:
    """Signed offset from the lane centre towards the left (inner) side [m]."""
    x, y = xi[0], xi[1]
    rho = xp.sqrt(x * x + (radius - y) * (radius - y))
    return is_line * y + (1 - is_line) * (radius - rho)


# ----------------------------------------------------- Lie derivatives, HOCBF
Motion = Sequence[tuple["ca.SX", "ca.SX"]]  # (symbol, its time derivative) pairs


def time_derivative(expr: ca.SX, motion: Motion) -> ca.SX:
    """d/dt expr = sum_k (d expr / d z_k) zdot_k, by forward-mode AD."""
    out = ca.SX(0)
    for z, zdot in motion:
        if ca.depends_on(expr, z):
            out = out + ca.jtimes(expr, z, zdot)
    return out


def hocbf(b: ca.SX, alphas: Sequence[Callable[[ca.SX], ca.SX]], motion: Motion) -> list[ca.SX]:
    """[zeta_0, ..., zeta_m] with zeta_i = d/dt zeta_{i-1} + alphas[i-1](zeta_{i-1})."""
    zetas = [b]
    for alpha in alphas:
        zetas.append(time_derivative(zetas[-1], motion) + alpha(zetas[-1]))
    return zetas


def relative_degree(b: ca.SX, motion: Motion, u: ca.SX, max_degree: int = 6) -> int:
    """Number of time derivatives of ``b`` until the input ``u`` appears."""
    expr = b
    for m in range(1, max_degree + 1):
        expr = time_derivative(expr, motion)
        if ca.depends_on(expr, u):
            return m
    raise ValueError(f"input does not appear within {max_degree} derivatives")


def clf_constraint(V: ca.SX, rate: Any, relax: Any, motion: Motion) -> ca.SX:
    """CLF condition as ``g <= 0``: L_f V + L_g V u + rate V - e."""
    return time_derivative(V, motion) + rate * V - relax
