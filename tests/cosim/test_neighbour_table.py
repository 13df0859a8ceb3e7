"""The safety filter's neighbour search from one table per step (`simulation._NeighbourTable`)
against its loop over the vehicles: the same i_p and the same merge neighbours, value for value.

Random vehicle sets on both roads and the exit (ties in the order's distances included), every
sequencing; the simulation is built (its geometry, barrier, limits, vehicle types) but SUMO is
not started: the search reads only the book-keeping.
"""

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from cavmerge.config import load_scenario
from cavmerge.controllers import make
from cavmerge.cosim.simulation import MergeSimulation, _NeighbourTable
from cavmerge.cosim.traffic import Vehicle

TINY = Path(__file__).resolve().parents[2] / "scenarios" / "tiny.toml"


def _vehicles(sim, rng, n):
    vs = {}
    for k in range(n):
        road = "main" if rng.random() < 0.5 else "merge"
        L = sim.geom.road(road).arc_length_m
        # some past MP (on the exit), some at MP, some at the same place (ties), the rest anywhere
        s = float(rng.choice([rng.uniform(0.0, L + 30.0), 40.0, L, L + 5.0]))
        x, y = sim.geom.point(road, min(s, L))
        state = np.array([x, y, sim.geom.heading(road, min(s, L)), rng.uniform(0.0, 15.0)])
        vid = f"{road}.{k}"
        vs[vid] = Vehicle(
            vid, road, bool(rng.random() < 0.7), rng.uniform(0, 9), rng.uniform(0, 9), state, s_m=s
        )
    return vs


@pytest.mark.parametrize("sequencing", ["sdf", "fifo", "fifo_entry"])
def test_the_table_finds_the_loops_neighbours(sequencing):
    share = 0.7 if sequencing == "sdf" else 1.0  # (fifo needs all CAVs)
    sc = load_scenario(TINY, {"sequencing": sequencing, "demand.cav_share": share})
    sim = MergeSimulation(sc, make("conservative", sc), seed=0)
    rng = np.random.default_rng(11)
    found = {"ip": 0, "ics": 0}
    for _ in range(40):
        sim.vehicles = _vehicles(sim, rng, int(rng.integers(1, 14)))
        sim._memo.clear()
        # some CAVs already solved this step (their held acceleration enters the search's result)
        applied = {
            vid: SimpleNamespace(u=np.array([rng.uniform(-5, 2), 0.0]))  # (the search reads u only)
            for vid in list(sim.vehicles)[::3]
            if sim.vehicles[vid].is_cav
        }
        for veh in sim.vehicles.values():
            sim._table = None
            want = sim._braking_neighbours(veh, applied)
            sim._table = _NeighbourTable(list(sim.vehicles.values()), sim.geom, sim._order_key)
            got = sim._braking_neighbours(veh, applied)
            sim._table = None
            assert got == want, (veh.vid, got, want)
            found["ip"] += want[0] is not None
            found["ics"] += len(want[1])
    assert found["ip"] > 50 and found["ics"] > 50  # both kinds of neighbour were compared
