"""The θ fallback: a CAV whose MPC-CBF is infeasible with its controller's θ is solved again,
from the same warm start, with the controller's fallback θ in turn, the first feasible one
kept (`MPC.solve_first_feasible`, `MergeSimulation._solve_with_fallback`). Real CasADi
solves and real SUMO runs."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cavmerge.config import load_scenario
from cavmerge.control import barriers as bf
from cavmerge.control.dynamics import VehicleLimits
from cavmerge.control.geometry import MergeGeometry
from cavmerge.control.mpc import MPC, MPCSettings
from cavmerge.control.prediction import predict_states
from cavmerge.control.theta import preset
from cavmerge.controllers import make
from cavmerge.cosim.simulation import MergeSimulation
from cavmerge.run.experiment import summarise
from cavmerge.run.metrics import StepTally
from cavmerge.scenarios import PAPER

GEOM = MergeGeometry()


def _closing(gap_m: float) -> tuple[np.ndarray, np.ndarray]:
    """An ego at 15 m/s with a leader standing ``gap_m`` ahead on the merge road: at 30 m the
    conservative and moderately conservative gains are infeasible, the aggressive ones not."""

    def at(s: float, v: float) -> np.ndarray:
        return np.array([*GEOM.point("merge", s), GEOM.heading("merge", s), v])

    return at(40.0, 15.0), predict_states(GEOM, "merge", at(40.0 + gap_m, 0.0), 5, 0.2)


@pytest.fixture(scope="module")
def mpc() -> MPC:
    return MPC(GEOM, VehicleLimits(), bf.BarrierParams(), MPCSettings())


def test_the_first_feasible_theta_is_kept_from_the_first_warm_start(mpc: MPC) -> None:
    ego, ip = _closing(30.0)
    asked = []

    def fallbacks():
        asked.append(1)
        return [preset("moderately-conservative"), preset("aggressive"), preset("moderately-aggressive")]

    mpc.reset()
    res, i = mpc.solve_first_feasible("e", ego, "merge", preset("conservative"), fallbacks, ip=ip)
    assert i == 2 and not res.infeasible and asked == [1]
    mpc.reset()  # the same solve from the same (cold) warm start gives the same input
    alone = mpc.solve("e", ego, "merge", preset("aggressive"), ip=ip)
    np.testing.assert_array_equal(res.u, alone.u)
    # a feasible θ is solved once; the fallback is not asked for
    mpc.reset()
    res, i = mpc.solve_first_feasible("e", ego, "merge", preset("aggressive"), fallbacks, ip=ip)
    assert i == 0 and not res.infeasible and asked == [1]


def test_when_none_is_feasible_the_first_result_and_its_warm_start_stand(mpc: MPC) -> None:
    ego, ip = _closing(10.0)  # nothing is feasible 10 m behind a standing leader at 15 m/s
    mpc.reset()
    res, i = mpc.solve_first_feasible(
        "e", ego, "merge", preset("conservative"), lambda: [preset("aggressive")], ip=ip
    )
    first = MPC(GEOM, VehicleLimits(), bf.BarrierParams(), MPCSettings())
    alone = first.solve("e", ego, "merge", preset("conservative"), ip=ip)
    assert i is None and res.infeasible
    np.testing.assert_array_equal(res.u, alone.u)
    # the next solve starts from the first θ's warm start, as if no fallback had been tried
    nxt = mpc.solve("e", ego, "merge", preset("conservative"), ip=ip)
    np.testing.assert_array_equal(nxt.u, first.solve("e", ego, "merge", preset("conservative"), ip=ip).u)
    # no fallback θ at all: the first result, as a plain solve gives it
    mpc.reset()
    res, i = mpc.solve_first_feasible("e", ego, "merge", preset("conservative"), lambda: [], ip=ip)
    assert i is None and res.infeasible
    np.testing.assert_array_equal(res.u, alone.u)


class _RandomWithFallback:
    """The ``random`` controller (θ uniform within the bounds: often infeasible), with a
    θ fallback of ``fallbacks``; counts the views it was asked about."""

    name = "random"

    def __init__(self, sc, fallbacks) -> None:
        self.inner, self.fallbacks, self.asked = make("random", sc), list(fallbacks), []

    def thetas(self, views):
        return self.inner.thetas(views)

    def fallback_thetas(self, view):
        self.asked.append(view.vid)
        return list(self.fallbacks)


def _comparable(summary: dict) -> dict:
    """A run summary without its solve timings, its fallback counts (and NaNs, which compare
    unequal)."""
    return {
        k: v
        for k, v in summary.items()
        if "solve_ms" not in k and "theta_fallback" not in k and not (isinstance(v, float) and math.isnan(v))
    }


def _run(sc, controller):
    tally = StepTally(sc.mpc.dt_s)
    rows: list = []
    with MergeSimulation(sc, controller, 1, recorders=[tally.add, rows.extend]) as sim:
        sim.run_to_end()
        _vehicles, summary = summarise(sim, tally, "random", 1, 0.0)
    return sim, summary, rows


def test_a_run_with_the_fallback_rescues_its_infeasible_steps_and_counts_them() -> None:
    sc = load_scenario(
        PAPER, {"demand.n_vehicles": 8, "demand.rate_main_vps": 0.4, "demand.rate_merge_vps": 0.4}
    )
    _plain_sim, plain, _ = _run(sc, make("random", sc))
    # no fallback θ: the same run, step for step
    none = _RandomWithFallback(sc, [])
    none_sim, same, _ = _run(sc, none)
    assert _comparable(same) == _comparable(plain) and none_sim.theta_fallback_counts["rescued"] == 0
    assert plain["infeasible_total"] > 0 and none_sim.theta_fallback_counts["first_infeasible"] == len(
        none.asked
    )
    # the summary's columns are the simulation's counts: 0 without a fallback, tried = asked
    assert (plain["theta_fallback_tried"], plain["theta_fallback_rescued"]) == (0, 0)
    assert (same["theta_fallback_tried"], same["theta_fallback_rescued"]) == (len(none.asked), 0)

    strong = preset("aggressive")
    ctrl = _RandomWithFallback(sc, [preset("conservative"), strong])
    sim, summary, rows = _run(sc, ctrl)
    counts = sim.theta_fallback_counts
    assert counts["first_infeasible"] == len(ctrl.asked) > 0
    assert 0 < counts["rescued"] <= counts["first_infeasible"]
    left = summary["infeasible_total"] + summary["infeasible_not_counted"]
    assert left == counts["first_infeasible"] - counts["rescued"]
    assert (summary["theta_fallback_tried"], summary["theta_fallback_rescued"]) == (
        counts["first_infeasible"],
        counts["rescued"],
    )
    assert left < plain["infeasible_total"] + plain["infeasible_not_counted"]
    # a rescued step records the θ it was solved with (a fallback's), and is feasible
    fallback_thetas = {tuple(sorted(t.as_dict().items())) for t in ctrl.fallbacks}
    used = [r for r in rows if r.is_cav and tuple(sorted(r.theta.items())) in fallback_thetas]
    assert len(used) == counts["rescued"] and all(not r.infeasible for r in used)
    assert summary["breaches"] == 0 and summary["collisions"] == 0
