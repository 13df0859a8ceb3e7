"""The order through MP and the neighbours it gives (SPEC §5), on hand-placed vehicles.

`MergeSimulation._order_key` and `_neighbours` are called on a bare instance that holds
only what they read (the scenario's ``sequencing``, the geometry and the vehicles), so the
FIFO / SDF keys and the choice of i_p and i_c are checked without SUMO."""

import math
from types import SimpleNamespace

import numpy as np
import pytest

from cavmerge.control.geometry import MergeGeometry
from cavmerge.cosim.simulation import MergeSimulation, Vehicle

GEOM = MergeGeometry()


def veh(vid, road, arrival, depart, s, d_prev=None):
    L = GEOM.road(road).arc_length_m
    x = np.array([*GEOM.point(road, s), GEOM.heading(road, s), 10.0])
    return Vehicle(vid, road, True, arrival, depart, x, s_m=s, d_prev_m=L - s if d_prev is None else d_prev)


def sim(sequencing, *vehicles):
    self = MergeSimulation.__new__(MergeSimulation)
    self.sc = SimpleNamespace(sequencing=sequencing)
    self.geom = GEOM
    self.vehicles = {v.vid: v for v in vehicles}
    return self


def order(s):
    return [v.vid for v in sorted(s.vehicles.values(), key=s._order_key)]


# A: main, scheduled first but inserted late (SUMO held it back), still at the start.
# B: merge, scheduled second, inserted on time, 60 m in. C: main, scheduled last, 20 m in.
VEHICLES = (
    ("A", "main", 1.0, 3.0, 2.0),
    ("B", "merge", 2.0, 2.0, 60.0),
    ("C", "main", 2.5, 2.6, 20.0),
)


@pytest.mark.parametrize(
    ("sequencing", "want"),
    [
        ("fifo", ["A", "B", "C"]),  # by scheduled arrival
        ("fifo_entry", ["B", "C", "A"]),  # by SUMO's insertion time
        ("sdf", ["B", "C", "A"]),  # by distance still to go to MP
    ],
)
def test_order_keys(sequencing, want):
    s = sim(sequencing, *(veh(*v) for v in VEHICLES))
    assert order(s) == want


def test_ties_are_broken_by_the_other_time_then_the_id():
    s = sim(
        "fifo",
        veh("b", "main", 1.0, 2.0, 5.0),
        veh("a", "merge", 1.0, 2.0, 9.0),
        veh("c", "main", 1.0, 1.5, 1.0),
    )
    assert order(s) == ["c", "a", "b"]
    s.sc.sequencing = "fifo_entry"
    s.vehicles["c"].arrival_s = 0.5
    s.vehicles["b"].depart_s = 1.5
    assert order(s) == ["c", "b", "a"]  # depart ties (1.5) broken by arrival
    s.sc.sequencing = "sdf"
    L_main, L_merge = GEOM.main.arc_length_m, GEOM.merge.arc_length_m
    s.vehicles["a"].s_m = L_merge - 10.0
    s.vehicles["b"].s_m = L_main - 10.0
    s.vehicles["c"].s_m = L_main - 30.0
    assert order(s) == ["a", "b", "c"]  # equal distance to MP: by id


def ids(nb):
    return {k: (None if ip is None else ip.vid, None if ic is None else ic.vid) for k, (ip, ic) in nb.items()}


def test_neighbours_follow_the_order():
    """i_c: the vehicle just ahead in the order, if it comes from the other road and the ego
    has not passed MP; i_p: the nearest vehicle ahead on the ego's own path (order aside)."""
    fifo = ids(sim("fifo", *(veh(*v) for v in VEHICLES))._neighbours())
    assert fifo == {"A": ("C", None), "B": (None, "A"), "C": (None, "B")}
    by_entry = ids(sim("fifo_entry", *(veh(*v) for v in VEHICLES))._neighbours())
    assert by_entry == {"B": (None, None), "C": (None, "B"), "A": ("C", None)}


def test_no_merge_neighbour_after_mp_and_leaders_on_the_exit():
    L = GEOM.merge.arc_length_m
    a = veh("a", "main", 1.0, 1.0, GEOM.main.arc_length_m + 10.0, d_prev=-9.0)  # on the exit
    b = veh("b", "merge", 2.0, 2.0, L + 2.0, d_prev=-1.0)  # just past MP, behind a on the exit
    nb = sim("fifo", a, b)._neighbours()
    assert nb["b"][0] is a  # the exit's leader comes from the other road
    assert nb["b"][1] is None  # past MP (d_prev <= 0): no merge constraint
    c = veh("c", "merge", 2.0, 2.0, L - 1.0)
    nb = sim("fifo", a, c)._neighbours()
    assert nb["c"] == (None, a) and math.isfinite(c.d_prev_m)
