"""The co-simulation's traffic logic on hand-placed vehicles, without SUMO (`cosim.traffic`).

Reference geometry: both arcs 104.72 m to MP, a 40 m exit (MP at x = 0, the exit along
-x at y = 0, heading pi).
"""

import math

import numpy as np
import pytest

from cavmerge.control.geometry import MergeGeometry
from cavmerge.cosim import traffic as tr
from cavmerge.cosim.traffic import Vehicle

GEOM = MergeGeometry()
L = 104.72  # [m] each road's arc length to MP
TOTAL = L + 40.0  # [m] to the end of the exit


def veh(vid, road, s, depart=0.0, arrival=0.0, d_prev=None, psi=None):
    x = np.array([*GEOM.point(road, s), GEOM.heading(road, s) if psi is None else psi, 10.0])
    d = L - s if d_prev is None else d_prev
    return Vehicle(vid, road, True, arrival, depart, x, s_m=s, d_prev_m=d)


def names(nb):
    return {k: (None if ip is None else ip.vid, None if ic is None else ic.vid) for k, (ip, ic) in nb.items()}


def test_order_keys_are_the_documented_tuples():
    v = veh("a", "merge", 4.72, depart=3.0, arrival=1.5)
    assert tr.order_key(v, "fifo", GEOM) == (1.5, 3.0, "a")
    assert tr.order_key(v, "fifo_entry", GEOM) == (3.0, 1.5, "a")
    key = tr.order_key(v, "sdf", GEOM)
    assert key[1] == "a" and key[0] == pytest.approx(100.0, abs=1e-12)


def test_in_order_sorts_by_the_key_and_keeps_equal_keys_apart_by_id():
    vs = [
        veh("c", "main", 10.0, depart=2.0),
        veh("b", "merge", 50.0, depart=2.0),
        veh("a", "main", 5.0, depart=1.0),
    ]
    assert [v.vid for v in tr.in_order(vs, "fifo_entry", GEOM)] == ["a", "b", "c"]
    assert [v.vid for v in tr.in_order(vs, "sdf", GEOM)] == ["b", "c", "a"]


def test_path_position_on_the_own_road_and_on_the_exit_only():
    ego = veh("e", "main", 50.0)
    assert tr.path_position(ego, veh("o", "main", 70.0), GEOM) == 70.0
    assert tr.path_position(ego, veh("o", "main", 20.0), GEOM) == 20.0  # behind: the caller's business
    assert tr.path_position(ego, veh("o", "merge", 110.0), GEOM) is None  # ego not on the exit yet
    on_exit = veh("e", "main", L + 5.0)
    assert tr.path_position(on_exit, veh("o", "merge", L + 8.0), GEOM) == pytest.approx(L + 8.0, abs=1e-12)
    assert tr.path_position(on_exit, veh("o", "merge", 90.0), GEOM) is None  # other before MP


def test_neighbours_of_four_vehicles_by_entry():
    # entry order D, B, C, A; main: A (10 m) behind B (40 m); merge: C (30 m) behind D (60 m)
    vs = [
        veh("A", "main", 10.0, depart=3.0),
        veh("B", "main", 40.0, depart=1.0),
        veh("C", "merge", 30.0, depart=2.0),
        veh("D", "merge", 60.0, depart=0.5),
    ]
    nb = tr.neighbours(vs, "fifo_entry", GEOM)
    assert list(nb) == ["D", "B", "C", "A"]  # in the order through MP
    assert names(nb) == {"D": (None, None), "B": (None, "D"), "C": ("D", "B"), "A": ("B", "C")}
    # the same vehicles by distance to MP: D (44.72), B (64.72), C (74.72), A (94.72)
    assert names(tr.neighbours(vs, "sdf", GEOM)) == names(nb)


def test_i_p_is_the_nearest_ahead_and_no_i_c_once_past_mp():
    a, b = veh("a", "main", 60.0, depart=1.0), veh("b", "main", 30.0, depart=2.0)
    ego = veh("e", "main", 5.0, depart=3.0)
    assert tr.neighbours_of(ego, [a, b, ego], "fifo_entry", GEOM) == (b, None)
    m = veh("m", "merge", 90.0, depart=2.5)  # just ahead of the ego in the order, other road
    assert tr.neighbours_of(ego, [a, b, m, ego], "fifo_entry", GEOM) == (b, m)
    past = veh("p", "main", L + 1.0, depart=3.0, d_prev=-0.5)  # past MP: the merge barrier is done
    lead = veh("x", "merge", L + 6.0, depart=2.9, d_prev=-5.0)  # ahead of it on the exit
    assert tr.neighbours_of(past, [lead, past], "fifo_entry", GEOM) == (lead, None)


def test_rear_bumper_moves_back_along_the_heading():
    states = np.array([[10.0, 5.0, 0.0, 3.0], [10.0, 5.0, math.pi, 3.0], [10.0, 5.0, math.pi / 2, 3.0]])
    out = tr.rear_bumper(states, 2.0)
    np.testing.assert_allclose(out, [[8.0, 5.0, 0.0, 3.0], [12.0, 5.0, math.pi, 3.0], [10.0, 3.0, math.pi / 2, 3.0]],
                               atol=1e-12)  # fmt: skip
    assert states[0, 0] == 10.0  # a copy: the input is kept


def test_rear_point_uses_the_lane_tangent_not_the_yaw():
    # on the exit (heading pi): a leader yawed by 0.5 rad still has its rear 3.4 m behind along +x
    x, y = GEOM.point("main", L + 10.0)
    out = tr.rear_point(GEOM, "main", np.array([x, y, math.pi + 0.5, 7.0]), 3.4)
    np.testing.assert_allclose(out, [x + 3.4, 0.0, math.pi, 7.0], atol=1e-12)
    # on the merging arc: the tangent at its own arc length, for every stage of a plan
    plan = np.array([veh("c", "merge", s, psi=0.0).x for s in (30.0, 31.0)])
    out = tr.rear_point(GEOM, "merge", plan, 2.0)
    for row, s in zip(out, (30.0, 31.0), strict=True):
        h = GEOM.heading("merge", s)
        px, py = GEOM.point("merge", s)
        np.testing.assert_allclose(row, [px - 2.0 * math.cos(h), py - 2.0 * math.sin(h), h, 10.0], atol=1e-9)


@pytest.mark.parametrize(
    ("s_m", "s_next", "mp_s", "exit_s"),
    [
        (10.0, 12.0, None, None),  # inside the arc
        (100.0, 106.0, 10.0 + 0.2 * (L - 100.0) / 6.0, None),  # MP at 4.72 of the 6 m
        (140.0, 150.0, None, 10.0 + 0.2 * (TOTAL - 140.0) / 10.0),  # the end of the exit at 4.72 of 10 m
        (L, L + 1.0, None, None),  # on MP at the start of the step: crossed before
    ],
)
def test_advance_interpolates_crossing_and_exit_in_the_arc_length(s_m, s_next, mp_s, exit_s):
    x_next = np.array([*GEOM.point("main", s_next), math.pi, 5.0])
    p = tr.advance(GEOM, "main", s_m, x_next, 10.0, 0.2)
    assert p.s_m == pytest.approx(s_next, abs=1e-9)
    assert p.d_prev_m == pytest.approx(L - s_m, abs=1e-12)
    assert (p.mp_s is None) == (mp_s is None) and (p.exit_s is None) == (exit_s is None)
    if mp_s is not None:
        assert p.mp_s == pytest.approx(mp_s, abs=1e-9)
    if exit_s is not None:
        assert p.exit_s == pytest.approx(exit_s, abs=1e-9)


def test_unwrap_near():
    assert tr.unwrap_near(-3.1, 3.1) == pytest.approx(2 * math.pi - 3.1, abs=1e-12)
    assert tr.unwrap_near(0.1, 0.2) == 0.1
    assert tr.unwrap_near(7.0, 0.0) == pytest.approx(7.0 - 2 * math.pi, abs=1e-12)


# ------------------------------------------------ the edges, by exact values (issue 16)
def test_i_p_skips_a_vehicle_level_with_the_ego_and_keeps_the_first_of_equals():
    ego = veh("e", "main", 20.0, depart=3.0)
    level = veh("l", "main", 20.0, depart=1.0)  # same arc length: not ahead
    assert tr.neighbours_of(ego, [level, ego], "fifo_entry", GEOM) == (None, None)
    first, second = veh("f", "main", 50.0, depart=1.0), veh("s", "main", 50.0, depart=2.0)
    ip, _ = tr.neighbours_of(ego, [first, second, ego], "fifo_entry", GEOM)
    assert ip is first  # two at the same place ahead: the first of ``vehicles``


def test_no_i_c_for_a_vehicle_that_was_on_mp_at_the_last_sample():
    lead = veh("m", "merge", 90.0, depart=1.0)
    on_mp = veh("e", "main", L, depart=2.0, d_prev=0.0)
    assert tr.neighbours_of(on_mp, [lead, on_mp], "fifo_entry", GEOM) == (None, None)
    before = veh("e", "main", L - 0.01, depart=2.0, d_prev=0.01)
    assert tr.neighbours_of(before, [lead, before], "fifo_entry", GEOM) == (None, lead)


def test_neighbours_of_by_distance_uses_the_geometry():
    a, b = veh("a", "main", 30.0, depart=1.0), veh("b", "merge", 60.0, depart=2.0)
    assert tr.neighbours_of(a, [a, b], "sdf", GEOM) == (None, b)  # b is nearer MP: first
    assert tr.neighbours_of(b, [a, b], "sdf", GEOM) == (None, None)


def test_path_position_at_mp_exactly_is_not_on_the_exit():
    on_exit = veh("e", "main", L + 5.0)
    assert tr.path_position(on_exit, veh("o", "merge", L), GEOM) is None
    at_mp = veh("e", "main", L)
    assert tr.path_position(at_mp, veh("o", "merge", L + 3.0), GEOM) is None


def test_bumpers_take_integer_states_and_keep_the_input():
    out = tr.rear_bumper(np.array([[10, 5, 0, 3]]), 2.0)
    assert out.dtype == float and out.tolist() == [[8.0, 5.0, 0.0, 3.0]]
    x, y = GEOM.point("main", L + 10.0)
    states = np.array([x, y, math.pi + 0.5, 7.0])
    tr.rear_point(GEOM, "main", states, 3.4)
    assert states.tolist() == [x, y, math.pi + 0.5, 7.0]  # a copy: the input is kept
    out = tr.rear_point(GEOM, "main", np.array([-10, 0, 3, 7]), 2)  # integers, on the exit
    np.testing.assert_allclose(out, [-8.0, 0.0, math.pi, 7.0], atol=1e-12)


@pytest.mark.parametrize(
    ("s_m", "x_next", "s_next", "mp_s", "exit_s"),
    [
        (L - 0.5, (0.0, 0.0), L, 10.2, None),  # ends exactly on MP: crossed at the step's end
        (L - 0.5, (-0.25, 0.0), L + 0.25, 10.0 + 0.2 * 0.5 / 0.75, None),  # starts 0.5 m before MP
        (TOTAL - 0.5, (-40.0, 0.0), TOTAL, None, 10.2),  # ends exactly at the exit's end, 0.5 m step
    ],
)
def test_advance_at_the_ends_of_a_step(s_m, x_next, s_next, mp_s, exit_s):
    p = tr.advance(GEOM, "main", s_m, np.array([*x_next, math.pi, 5.0]), 10.0, 0.2)
    assert p.s_m == pytest.approx(s_next, abs=1e-12)
    assert p.mp_s == (None if mp_s is None else pytest.approx(mp_s, abs=1e-12))
    assert p.exit_s == (None if exit_s is None else pytest.approx(exit_s, abs=1e-12))


def test_unwrap_near_by_a_full_turn():
    assert tr.unwrap_near(0.0, 4.0) == pytest.approx(2 * math.pi, abs=1e-12)  # 4 rad: nearer 2 pi than 0
    assert tr.unwrap_near(0.0, -4.0) == pytest.approx(-2 * math.pi, abs=1e-12)
