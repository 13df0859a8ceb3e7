"""Geometry of the two-road merge (SPEC §1), as parameters.

Both roads are circular arcs that end at the merge point MP = (0, 0) tangent to
the x-axis, with their centre at (0, R) above MP; vehicles drive towards -x and
turn clockwise (their heading decreases from pi + L/R to pi at MP). After MP one
straight exit lane follows y = 0 from x = 0 to x = -exit_length.

Arc length conventions (one place for all of them):

* ``s``  -- arc length travelled from the road's origin (0 at the origin, ``L`` at
  MP, ``L + exit_length`` at the end of the exit);
* ``d``  -- arc length still to go to MP, ``d = L - s`` (negative once past MP).

Road boundaries (SPEC §4 naming): ``left`` is the *inner* side of the curves (the
side of the centre, +y near MP), ``right`` the *outer* side. On an arc the left
boundary is the circle of radius ``R - w/2 + margin`` (stay outside it), the right
boundary the circle of radius ``R + w/2 - margin`` (stay inside it); on the exit
they are the lines ``y = w/2 - margin`` and ``y = -(w/2 - margin)``. ``margin`` is
the optional vehicle half width subtracted from the lane (default 0, as the
reference, which treats the vehicle as its centre point).

Every boundary is returned as the coefficients ``(kappa, n_x, n_y, e)`` of the
quadric ``b(p) = kappa |p|^2 + n . p + e`` with ``b >= 0`` inside the lane; circle
barriers are divided by ``2 r`` so that ``b`` is close to the signed distance to the
boundary in metres on arcs and lines alike. The MPC takes those four numbers per
stage as parameters, so the same NLP serves arcs and the exit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

from cavmerge.errors import ConfigError
from cavmerge.lazy import lazy_module

if TYPE_CHECKING:
    import numpy as np
else:
    np = lazy_module("numpy")  # loaded at first use: `cavmerge check` never needs it

RoadName = Literal["main", "merge"]
ROADS: tuple[RoadName, RoadName] = ("main", "merge")


@dataclass(frozen=True)
class Arc:
    """One approach road: an arc of radius ``radius_m`` ending tangent at MP."""

    radius_m: float  # [m]
    arc_length_m: float  # [m] origin -> MP

    @property
    def angle_rad(self) -> float:
        """Angle subtended by the arc [rad]."""
        return self.arc_length_m / self.radius_m

    @property
    def centre(self) -> tuple[float, float]:
        """Centre of the arc [m]."""
        return (0.0, self.radius_m)

    @property
    def origin(self) -> tuple[float, float]:
        """The road's origin O (start of the control zone) [m]."""
        g = self.angle_rad
        return (self.radius_m * math.sin(g), self.radius_m * (1.0 - math.cos(g)))


@dataclass(frozen=True)
class Segment:
    """The boundary primitives and heading reference that apply at one ``s``.

    ``kind`` is ``"arc"`` (circle centre ``(0, radius_m)``) or ``"line"`` (the exit).
    ``left``/``right`` are quadric coefficients ``(kappa, n_x, n_y, e)`` (see module doc).
    """

    kind: Literal["arc", "line"]
    radius_m: float  # [m] radius of the arc (the road's radius also on the line, unused)
    left: tuple[float, float, float, float]
    right: tuple[float, float, float, float]

    @property
    def is_line(self) -> float:
        """1.0 on the exit line, 0.0 on an arc (the MPC's blend flag)."""
        return 1.0 if self.kind == "line" else 0.0


@dataclass(frozen=True)
class MergeGeometry:
    """The merge: two arcs and an exit. Defaults are the reference geometry (SPEC §1)."""

    main: Arc = Arc(radius_m=1000.0, arc_length_m=104.72)
    merge: Arc = Arc(radius_m=100.0, arc_length_m=104.72)
    exit_length_m: float = 40.0  # [m]
    lane_width_m: float = 5.0  # [m]
    boundary_margin_m: float = 0.0  # [m] vehicle half width subtracted from each side

    def __post_init__(self) -> None:
        for name in ROADS:
            arc = self.road(name)
            if not arc.radius_m > 0:
                raise ConfigError(f"geometry.{name}.radius_m must be > 0 m, got {arc.radius_m}")
            if not arc.arc_length_m > 0:
                raise ConfigError(f"geometry.{name}.arc_length_m must be > 0 m, got {arc.arc_length_m}")
            if not arc.angle_rad < math.pi / 2:
                raise ConfigError(
                    f"geometry.{name}: arc_length_m/radius_m must be < pi/2 rad (a quarter "
                    f"circle), got {arc.angle_rad:.3f} rad"
                )
            if not self.half_lane_m < arc.radius_m:
                raise ConfigError(
                    f"geometry.{name}.radius_m ({arc.radius_m} m) must exceed half the usable "
                    f"lane width ({self.half_lane_m} m)"
                )
        if not self.exit_length_m > 0:
            raise ConfigError(f"geometry.exit_length_m must be > 0 m, got {self.exit_length_m}")
        if not self.lane_width_m > 0:
            raise ConfigError(f"geometry.lane_width_m must be > 0 m, got {self.lane_width_m}")
        if not 0 <= self.boundary_margin_m < self.lane_width_m / 2:
            raise ConfigError(
                f"geometry.boundary_margin_m must be in [0, lane_width_m/2) m, got {self.boundary_margin_m}"
            )
        if math.isclose(self.main.radius_m, self.merge.radius_m, rel_tol=1e-9):
            raise ConfigError(
                "geometry: main.radius_m and merge.radius_m must differ (equal radii put both "
                "roads on one circle)"
            )

    # ----------------------------------------------------------------- basics
    @property
    def half_lane_m(self) -> float:
        """Usable half width of the lane [m] (lane_width/2 - margin)."""
        return self.lane_width_m / 2.0 - self.boundary_margin_m

    @property
    def mp(self) -> tuple[float, float]:
        """The merge point [m]."""
        return (0.0, 0.0)

    def road(self, name: RoadName) -> Arc:
        if name == "main":
            return self.main
        if name == "merge":
            return self.merge
        raise ConfigError(f"road must be 'main' or 'merge', got {name!r}")

    def total_length(self, name: RoadName) -> float:
        """Arc length from the road's origin to the end of the exit [m]."""
        return self.road(name).arc_length_m + self.exit_length_m

    # ------------------------------------------------------------- s <-> pose
    def point(self, name: RoadName, s: float) -> tuple[float, float]:
        """Lane-centre point at arc length ``s`` from the road's origin [m].

        ``s`` beyond the end of the exit extrapolates along the exit line; ``s < 0``
        extrapolates along the arc.
        """
        arc = self.road(name)
        if s <= arc.arc_length_m:
            g = (arc.arc_length_m - s) / arc.radius_m
            return (arc.radius_m * math.sin(g), arc.radius_m * (1.0 - math.cos(g)))
        return (-(s - arc.arc_length_m), 0.0)

    def heading(self, name: RoadName, s: float) -> float:
        """Tangent heading of the lane centre at ``s`` [rad], pi at MP and on the exit."""
        arc = self.road(name)
        if s <= arc.arc_length_m:
            return math.pi + (arc.arc_length_m - s) / arc.radius_m
        return math.pi

    def project(self, name: RoadName, x: float, y: float) -> tuple[float, float]:
        """``(s, offset)`` of a point: arc length travelled and signed offset [m].

        ``offset`` > 0 towards the left (inner) boundary, as ``b_left`` shrinks.
        Points with x >= 0 are projected on the road's arc, points with x < 0 on the exit.
        """
        arc = self.road(name)
        if x >= 0.0:
            g = math.atan2(x, arc.radius_m - y)
            rho = math.hypot(x, arc.radius_m - y)
            return arc.arc_length_m - arc.radius_m * g, arc.radius_m - rho
        return arc.arc_length_m - x, y

    def arc_length(self, name: RoadName, x: float, y: float) -> float:
        """Arc length travelled from the origin, ``s`` [m]."""
        return self.project(name, x, y)[0]

    def before_mp(self, name: RoadName, x: float, y: float) -> bool:
        """``arc_length(name, x, y) < L``: whether a point lies before MP (the same doubles as
        `project`'s, in one call: the MPC asks it for every stage of every solve)."""
        arc = self.road(name)
        L = arc.arc_length_m
        if x >= 0.0:
            return L - arc.radius_m * math.atan2(x, arc.radius_m - y) < L
        return L - x < L

    def arc_lengths(self, name: RoadName, points: list[list[float]]) -> list[float]:
        """``arc_length(name, x, y)`` of every ``[x, y, ...]`` of ``points`` (the same doubles, in
        one loop: a plan's states)."""
        arc = self.road(name)
        L, R = arc.arc_length_m, arc.radius_m
        return [L - R * math.atan2(p[0], R - p[1]) if p[0] >= 0.0 else L - p[0] for p in points]

    def headings_at(self, name: RoadName, points: list[list[float]]) -> list[float]:
        """``heading(name, arc_length(name, x, y))`` of every ``[x, y, ...]`` of ``points`` (the
        same doubles as those two calls, in one loop: the leaders' rear points of a step)."""
        arc = self.road(name)
        L, R = arc.arc_length_m, arc.radius_m
        return [math.pi + (L - s) / R if s <= L else math.pi for s in self.arc_lengths(name, points)]

    def distance_to_mp(self, name: RoadName, x: float, y: float) -> float:
        """Arc length still to go to MP, ``d`` [m] (negative past MP)."""
        return self.road(name).arc_length_m - self.arc_length(name, x, y)

    # ----------------------------------------------------------- primitives
    def segment(self, name: RoadName, s: float, backoff_m: float = 0.0) -> Segment:
        """Boundary primitives and heading reference that apply at ``s`` on road ``name``.

        ``backoff_m`` moves both boundaries inwards (a controller's safety margin).
        """
        arc = self.road(name)
        h = self.half_lane_m - backoff_m
        if s < arc.arc_length_m:
            r_in = arc.radius_m - h
            r_out = arc.radius_m + h
            c = arc.radius_m  # centre (0, c)
            # b_left = (|p - C|^2 - r_in^2) / (2 r_in); b_right = (r_out^2 - |p - C|^2) / (2 r_out)
            left = (1 / (2 * r_in), 0.0, -c / r_in, (c * c - r_in * r_in) / (2 * r_in))
            right = (-1 / (2 * r_out), 0.0, c / r_out, (r_out * r_out - c * c) / (2 * r_out))
            return Segment("arc", arc.radius_m, left, right)
        return Segment("line", arc.radius_m, (0.0, 0.0, -1.0, h), (0.0, 0.0, 1.0, h))


def quadric(coeffs: tuple[float, float, float, float], x: float, y: float) -> float:
    """Value of a boundary quadric ``kappa |p|^2 + n . p + e`` at (x, y)."""
    k, nx, ny, e = coeffs
    return k * (x * x + y * y) + nx * x + ny * y + e


def boundary_margins(geom: MergeGeometry, name: RoadName, x: float, y: float) -> tuple[float, float]:
    """Exact distances [m] to the left and right boundaries (>= 0 inside the lane)."""
    _, off = geom.project(name, x, y)
    h = geom.half_lane_m
    return h - off, h + off


def lane_points(geom: MergeGeometry, name: RoadName, step_m: float = 1.0) -> np.ndarray:
    """Lane-centre polyline of a road from its origin to the end of the exit, (n, 2) [m]."""
    total = geom.total_length(name)
    n = max(2, math.ceil(total / step_m) + 1)
    return np.array([geom.point(name, s) for s in np.linspace(0.0, total, n)])
