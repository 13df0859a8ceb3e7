"""`params`: the parameter vector's layout, packing and unpacking, by exact index and value.

Pure (no MPC is built): every index below is counted by hand from the field widths, and
the NLP's stage rows elsewhere (`tests/control/test_stage_function.py`'s ``KNOWN_ROW``)
are written against these same positions."""

import casadi as ca
import numpy as np
import pytest

from cavmerge.control.params import STAGE, Layout, pack, problem_layout, stages
from cavmerge.control.theta import Theta

LAY = Layout((("a", 2), ("b", 1), ("c", 3), ("d", 1)))


def test_a_scalar_field_is_an_int_and_a_vector_field_a_slice():
    assert LAY["a"] == slice(0, 2) and LAY["b"] == 2 and LAY["c"] == slice(3, 6) and LAY["d"] == 6
    assert type(LAY["b"]) is int and type(LAY["d"]) is int
    assert LAY.size == 7
    assert LAY.names() == ("a", "b", "c", "d")
    # one field of width 1 first: index 0, the next starts at 1
    one = Layout((("x", 1), ("y", 2)))
    assert one["x"] == 0 and one["y"] == slice(1, 3) and one.size == 3


def test_a_missing_field_is_a_key_error_naming_the_fields():
    with pytest.raises(KeyError) as info:
        LAY["e"]
    assert info.value.args == ("no parameter 'e' in ('a', 'b', 'c', 'd')",)
    assert info.value.__cause__ is None and info.value.__suppress_context__


def test_duplicate_or_empty_fields_are_rejected():
    with pytest.raises(AssertionError, match=r"^duplicate field in \['a', 'b', 'a'\]$"):
        Layout((("a", 1), ("b", 2), ("a", 3)))
    with pytest.raises(AssertionError):
        Layout((("a", 1), ("b", 0)))
    Layout((("a", 1), ("b", 1)))  # width 1 is allowed


def test_unpack_reads_every_field_of_numpy_and_casadi_vectors():
    v = np.arange(7.0) * 10
    got = LAY.unpack(v)
    assert list(got) == ["a", "b", "c", "d"]
    assert got["a"].tolist() == [0.0, 10.0] and got["b"] == 20.0
    assert got["c"].tolist() == [30.0, 40.0, 50.0] and got["d"] == 60.0
    sym = ca.SX.sym("p", 7)
    s = LAY.unpack(sym)
    f = ca.Function("f", [sym], [s["c"], s["b"]])
    c, b = f(v)
    assert np.asarray(c).ravel().tolist() == [30.0, 40.0, 50.0] and float(b) == 20.0


def test_pack_orders_by_the_layout_and_makes_floats():
    v = pack(LAY, d=7, c=np.array([[4, 5, 6]]), b=3, a=(1, 2))
    assert v.dtype == np.float64 and v.shape == (7,)
    assert v.tolist() == [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0]
    assert LAY.unpack(v)["c"].tolist() == [4.0, 5.0, 6.0]


def test_pack_names_the_missing_and_the_unknown_fields():
    with pytest.raises(AssertionError, match=r"^pack: fields \['d'\] missing or unknown$"):
        pack(LAY, a=[1, 2], b=3, c=[4, 5, 6])
    with pytest.raises(AssertionError, match=r"^pack: fields \['e'\] missing or unknown$"):
        pack(LAY, a=[1, 2], b=3, c=[4, 5, 6], d=7, e=8)
    with pytest.raises(AssertionError, match=r"^pack: fields \['d', 'e'\] missing or unknown$"):
        pack(LAY, a=[1, 2], b=3, c=[4, 5, 6], e=8)


def test_the_stage_row_positions():
    want = {
        "ip": slice(0, 4), "rear_on": 4, "d_c": 5, "v_c": 6, "merge_on": 7,
        "left": slice(8, 12), "right": slice(12, 16), "seg_line": 16, "seg_r": 17,
    }  # fmt: skip
    assert {n: STAGE[n] for n in STAGE.names()} == want
    assert STAGE.size == 18


@pytest.mark.parametrize("horizon", [1, 3])
def test_the_problem_vector_positions(horizon):
    lay = problem_layout(horizon)
    n = Theta.size()
    assert n == 13
    assert lay.names() == ("theta", "x0", "road", "stages")
    assert lay["theta"] == slice(0, 13) and lay["x0"] == slice(13, 17) and lay["road"] == slice(17, 19)
    assert lay["stages"] == slice(19, 19 + 18 * horizon)
    assert lay.size == 19 + 18 * horizon


def test_stages_are_the_stage_major_blocks_at_the_end():
    horizon = 3
    lay = problem_layout(horizon)
    p = np.arange(lay.size, dtype=float)
    st = stages(p, horizon)
    assert st.shape == (3, 18)
    assert st[0, 0] == 19.0 and st[0, 17] == 36.0 and st[1, 0] == 37.0 and st[2, 17] == lay.size - 1
    np.testing.assert_array_equal(st.ravel(), p[19:])
    # a list is taken as well, and a block's field is indexed by name
    st2 = stages(list(p), horizon)
    np.testing.assert_array_equal(st2[:, STAGE["merge_on"]], [19 + 7, 37 + 7, 55 + 7])
    # packed by name, read back by name
    theta, x0, road = np.arange(13.0), np.array([1.0, 2, 3, 4]), np.array([50.0, 40.0])
    rows = np.arange(54.0).reshape(3, 18) + 100
    q = pack(lay, stages=rows, road=road, x0=x0, theta=theta)
    np.testing.assert_array_equal(stages(q, horizon), rows)
    np.testing.assert_array_equal(q[lay["x0"]], x0)
    np.testing.assert_array_equal(q[lay["road"]], road)
