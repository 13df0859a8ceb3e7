"""The co-simulation core's public accessors and inputs, on real SUMO runs (`MergeSimulation.last_step`,
the agents of `MergeSimulation.step`, an injected MPC's step)."""

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from cavmerge.config import load_scenario
from cavmerge.control.mpc import MPC
from cavmerge.control.theta import PRESETS
from cavmerge.controllers import make
from cavmerge.cosim.simulation import MergeSimulation

TINY = Path(__file__).resolve().parents[2] / "scenarios" / "tiny.toml"


def test_last_step_is_what_the_step_did_to_each_cav():
    sc = load_scenario(TINY, {"demand.cav_share": 0.5, "demand.n_vehicles": 4, "sequencing": "sdf"})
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


def test_an_agents_theta_is_passed_to_the_step_and_the_controller_sees_the_others():
    sc = load_scenario(TINY, {"demand.n_vehicles": 3})
    seen: list[list[str]] = []

    class Spy:  # the conservative preset, recording whom it is asked for
        name = "spy"

        def __init__(self) -> None:
            self.inner = make("conservative", sc)

        def thetas(self, views):
            seen.append([v.vid for v in views])
            return self.inner.thetas(views)

    mine = PRESETS["aggressive"]
    with MergeSimulation(sc, Spy(), seed=1) as sim:
        while not any(v.is_cav for v in sim.vehicles.values()):
            sim.step()
        ego = next(vid for vid, v in sim.vehicles.items() if v.is_cav)
        asked: list[str] = []
        for _ in range(3):
            seen.clear()
            sim.step(agents={ego: lambda view: asked.append(view.vid) or mine})
            assert sim.last_step(ego).theta == mine
            assert all(ego not in ids for ids in seen)
            others = [r.vehicle_id for r in sim.last_rows if r.is_cav and r.vehicle_id != ego]
            assert all(sim.last_step(o).theta == sim.controller.inner.theta for o in others)
        assert asked == [ego] * 3


def test_the_step_and_horizon_are_those_of_an_injected_mpc():
    sc = load_scenario(TINY, {"demand.n_vehicles": 2})
    mpc = MPC(
        sc.geometry_params(),
        sc.limits(),
        sc.barrier_params(),
        replace(sc.mpc_settings(), dt_s=0.25, horizon=6),
    )
    with MergeSimulation(sc, make("conservative", sc), seed=1, mpc=mpc) as sim:
        assert (sim.dt, sim.N) == (0.25, 6) != (sc.mpc.dt_s, sc.mpc.horizon)
        times = []
        for _ in range(4):
            sim.step()
            times.append(sim.time_s)
        assert np.diff(times) == pytest.approx([0.25] * 3)  # SUMO steps the MPC's dt
