"""Geometry of the merge (SPEC §1): reference values, queries and primitives."""

import math

import numpy as np
import pytest

from cavmerge.control.geometry import Arc, MergeGeometry, boundary_margins, quadric
from cavmerge.errors import ConfigError

GEOM = MergeGeometry()


def test_reference_origins_and_lengths():
    assert GEOM.main.origin == pytest.approx((104.528, 5.478), abs=2e-3)
    assert GEOM.merge.origin == pytest.approx((86.603, 50.0), abs=2e-3)
    assert GEOM.main.angle_rad == pytest.approx(math.radians(6.0), rel=1e-4)
    assert GEOM.merge.angle_rad == pytest.approx(math.radians(60.0), rel=1e-4)
    assert GEOM.total_length("main") == pytest.approx(144.72)


@pytest.mark.parametrize("road", ["main", "merge"])
@pytest.mark.parametrize("s", [0.0, 13.0, 60.0, 104.0, 104.72, 110.0, 144.0])
def test_point_project_round_trip(road, s):
    x, y = GEOM.point(road, s)
    s2, off = GEOM.project(road, x, y)
    assert s2 == pytest.approx(s, abs=1e-9)
    assert off == pytest.approx(0.0, abs=1e-9)
    assert GEOM.distance_to_mp(road, x, y) == pytest.approx(GEOM.road(road).arc_length_m - s, abs=1e-9)


@pytest.mark.parametrize("road", ["main", "merge"])
def test_heading_is_the_tangent(road):
    for s in (1.0, 50.0, 103.0, 120.0):
        h = 1e-4
        p0, p1 = np.array(GEOM.point(road, s - h)), np.array(GEOM.point(road, s + h))
        d = p1 - p0
        assert math.atan2(d[1], d[0]) % (2 * math.pi) == pytest.approx(
            GEOM.heading(road, s) % (2 * math.pi), abs=1e-6
        )
    assert GEOM.heading(road, GEOM.road(road).arc_length_m) == pytest.approx(math.pi)


@pytest.mark.parametrize("road", ["main", "merge"])
@pytest.mark.parametrize("s", [5.0, 70.0, 120.0])
@pytest.mark.parametrize("offset", [-2.0, 0.0, 1.5, 2.4])
def test_boundary_quadrics_are_metre_margins(road, s, offset):
    """The normalised circle barriers equal the distance m to the edge up to m^2 / (2 r)."""
    x, y = GEOM.point(road, s)
    psi = GEOM.heading(road, s)
    # unit normal towards the inner ("left", SPEC naming) side: towards the arc's centre
    nx, ny = math.sin(psi), -math.cos(psi)
    px, py = x + offset * nx, y + offset * ny
    _, off = GEOM.project(road, px, py)
    assert off == pytest.approx(offset, abs=1e-9)
    seg = GEOM.segment(road, s)
    left, right = boundary_margins(GEOM, road, px, py)
    r = GEOM.road(road).radius_m - GEOM.half_lane_m
    assert quadric(seg.left, px, py) == pytest.approx(left, abs=left**2 / (2 * r) + 1e-9)
    assert quadric(seg.right, px, py) == pytest.approx(right, abs=right**2 / (2 * r) + 1e-9)
    assert seg.kind == ("line" if s > GEOM.road(road).arc_length_m else "arc")


@pytest.mark.parametrize(
    "kwargs, key",
    [
        (dict(main=Arc(-1.0, 10.0)), "main.radius_m"),
        (dict(merge=Arc(100.0, 0.0)), "merge.arc_length_m"),
        (dict(merge=Arc(100.0, 200.0)), "pi/2"),
        (dict(exit_length_m=0.0), "exit_length_m"),
        (dict(lane_width_m=-5.0), "lane_width_m"),
        (dict(merge=Arc(1000.0, 50.0)), "must differ"),
        (dict(boundary_margin_m=3.0), "boundary_margin_m"),
    ],
)
def test_inconsistent_geometry_is_refused(kwargs, key):
    with pytest.raises(ConfigError, match=key.replace("(", r"\(")):
        MergeGeometry(**kwargs)
