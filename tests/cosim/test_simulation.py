"""The co-simulation core's public accessors, on a real SUMO run (`MergeSimulation.last_step`)."""

from pathlib import Path

import numpy as np

from cavmerge.config import load_scenario
from cavmerge.controllers import make
from cavmerge.cosim.simulation import MergeSimulation

TINY = Path(__file__).resolve().parents[2] / "scenarios" / "tiny.toml"


def test_last_step_is_what_the_step_did_to_each_cav():
    sc = load_scenario(TINY, {"demand.cav_share": 0.5, "demand.n_vehicles": 4})
    sim = MergeSimulation(sc, make("conservative", sc), seed=2)
    seen = {"cav": 0, "human": 0, "left": 0}
    with sim:
        while not sim.done:
            sim.step()
            for row in sim.last_rows:
                last = sim.last_step(row.vehicle_id)
                if not row.is_cav:
                    assert last is None
                    seen["human"] += 1
                    continue
                seen["cav"] += 1
                assert last.row is row and last.result.status == row.status
                assert np.array_equal(last.u, last.result.u)  # no input perturbation
                assert (row.a_mps2, row.steer_rad) == (last.u[0], last.u[1])
                veh = sim.vehicles.get(row.vehicle_id)
                if veh is not None:
                    assert np.array_equal(veh.x, last.x_next)  # the next sample is the plant's state
                else:  # it left the CZ in this step: the plant's state lies past the end of the exit
                    seen["left"] += 1
                    road = row.road
                    s_end = sim.geom.arc_length(road, last.x_next[0], last.x_next[1])
                    assert s_end >= sim.geom.total_length(road) > row.s_m
    assert seen["cav"] > 100 and seen["human"] > 10 and seen["left"] >= 1
