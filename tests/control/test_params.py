"""The NLP's parameters by name: `MPC.parameters` writes, `stage_function` reads the same
fields (`params.STAGE`), and each named field acts on the constraint it names."""

import numpy as np
import pytest

from cavmerge.control import barriers as bf
from cavmerge.control.dynamics import NU, VehicleLimits
from cavmerge.control.geometry import MergeGeometry
from cavmerge.control.mpc import MPC, NE, MPCSettings, stage_function
from cavmerge.control.params import STAGE, Layout, pack, problem_layout, stages
from cavmerge.control.prediction import merge_neighbour, predict_states
from cavmerge.control.theta import Theta, preset

GEOM = MergeGeometry()
THETA = preset("moderately-conservative")


def test_layout_indexes_are_consecutive_and_named_once():
    lay = Layout((("a", 2), ("b", 1), ("c", 3)))
    assert lay.size == 6 and lay["a"] == slice(0, 2) and lay["b"] == 2 and lay["c"] == slice(3, 6)
    v = pack(lay, c=[4, 5, 6], a=[0, 1], b=3)  # order of the keywords does not matter
    assert v.tolist() == [0, 1, 3, 4, 5, 6]
    assert lay.unpack(v)["c"].tolist() == [4, 5, 6] and lay.unpack(v)["b"] == 3
    with pytest.raises(KeyError, match="no parameter 'd'"):
        lay["d"]
    with pytest.raises(AssertionError):
        pack(lay, a=[0, 1], b=3)
    with pytest.raises(AssertionError):
        Layout((("a", 1), ("a", 2)))
    assert problem_layout(5).size == Theta.size() + 4 + 2 + 5 * STAGE.size


def test_parameters_are_written_by_name():
    mpc = MPC(GEOM)
    road, N = "merge", mpc.settings.horizon
    x0 = np.array([*GEOM.point(road, 20.0), GEOM.heading(road, 20.0), 10.0])
    lead = np.array([*GEOM.point(road, 40.0), GEOM.heading(road, 40.0), 9.0])
    ip = predict_states(GEOM, road, lead, N, 0.2)
    ic = merge_neighbour(
        GEOM, "main", np.array([*GEOM.point("main", 30.0), GEOM.heading("main", 30.0), 12.0]), N, 0.2
    )
    guess = mpc._initial_guess(object(), road, x0)
    p = mpc.parameters(x0, road, THETA, ip, ic, guess)
    lay = mpc.problem.layout
    assert p.size == lay.size
    assert np.allclose(p[lay["theta"]], THETA.to_array()) and np.allclose(p[lay["x0"]], x0)
    assert np.allclose(p[lay["road"]], [GEOM.merge.radius_m, GEOM.merge.arc_length_m])
    st = stages(p, N)
    assert np.allclose(st[:, STAGE["ip"]], ip) and np.all(st[:, STAGE["rear_on"]] == 1)
    assert np.allclose(st[:, STAGE["d_c"]], ic.d_m) and np.all(st[:, STAGE["merge_on"]] == 1)
    assert np.all(st[:, STAGE["seg_line"]] == 0) and np.allclose(st[:, STAGE["seg_r"]], GEOM.merge.radius_m)
    free = stages(mpc.parameters(x0, road, THETA, None, None, guess), N)
    assert np.all(free[:, STAGE["rear_on"]] == 0) and np.all(free[:, STAGE["merge_on"]] == 0)


def test_each_stage_field_acts_on_the_constraint_it_names():
    """Switching a neighbour on/off by name switches exactly that CBF row of `stage_function`."""
    mpc = MPC(GEOM)
    road = "merge"
    x0 = np.array([*GEOM.point(road, 20.0), GEOM.heading(road, 20.0), 10.0])
    lead = np.array([*GEOM.point(road, 30.0), GEOM.heading(road, 30.0), 9.0])
    ic = merge_neighbour(
        GEOM, "main", np.array([*GEOM.point("main", 30.0), GEOM.heading("main", 30.0), 12.0]), 5, 0.2
    )
    guess = mpc._initial_guess(object(), road, x0)
    p = mpc.parameters(x0, road, THETA, predict_states(GEOM, road, lead, 5, 0.2), ic, guess)
    row = stages(p, 5)[0]
    fn = stage_function(VehicleLimits(), bf.BarrierParams(), MPCSettings())
    args = (x0, np.zeros(NU), np.zeros(NE))

    def safety(r):
        return np.asarray(fn(*args, r, THETA.to_array(), p[mpc.problem.layout["road"]])[0]).ravel()

    on = safety(row)
    assert on[0] != 0 and on[1] != 0
    off = row.copy()
    off[STAGE["rear_on"]] = 0
    assert safety(off)[0] == 0 and np.allclose(safety(off)[1:], on[1:])
    off = row.copy()
    off[STAGE["merge_on"]] = 0
    assert safety(off)[1] == 0 and np.allclose(safety(off)[[0, 2, 3, 4, 5]], on[[0, 2, 3, 4, 5]])
    moved = row.copy()
    moved[STAGE["left"]] = moved[STAGE["left"]] + np.array([0, 0, 0, 1.0])  # left boundary moved
    assert safety(moved)[2] != on[2] and np.allclose(safety(moved)[[0, 1, 3, 4, 5]], on[[0, 1, 3, 4, 5]])
