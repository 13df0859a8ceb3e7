"""`entry.check_entry` and `EntryCheck` at exact values (no SUMO): the contract's four numbers
at states away from the road's origin, worked out with NumPy from the paper's formulas
(rear end: D² / a_e² - v², merge: d_i - d_c - φ_r (L - d_i) / L v - δ) and their time
derivatives at full braking, never through `barriers` or CasADi."""

import math

import numpy as np
import pytest

from cavmerge.control.barriers import BarrierParams
from cavmerge.control.dynamics import VehicleLimits
from cavmerge.control.entry import CONTRACT_TOL, EntryCheck, check_entry

R, L = 50.0, 40.0  # a road's radius and arc length to MP [m]
X = np.array([12.0, 1.5, math.pi + 0.25, 5.0])  # (x, y, psi, v), off the centre line
LEAD = np.array([4.0, 0.3, math.pi + 0.1, 7.0])  # i_p's rear point state


def _rear(x, lead, prm, a, gain, frame):
    px, py, psi, v = x
    lx, ly, lpsi, lv = lead
    dx, dy = px - lx, py - ly
    dxd = v * math.cos(psi) - lv * math.cos(lpsi)
    dyd = v * math.sin(psi) - lv * math.sin(lpsi)
    if frame == "xy":
        b = dx**2 / prm.ellipse_a2_s2 + dy**2 / prm.ellipse_b2_s2 - v**2
        bd = 2 * dx * dxd / prm.ellipse_a2_s2 + 2 * dy * dyd / prm.ellipse_b2_s2 - 2 * v * a
    else:
        d = dx * math.cos(lpsi) + dy * math.sin(lpsi)
        dd = dxd * math.cos(lpsi) + dyd * math.sin(lpsi)
        b = d * d / prm.ellipse_a2_s2 - v**2
        bd = 2 * d * dd / prm.ellipse_a2_s2 - 2 * v * a
    return b, bd + gain * b


def _merge(x, d_c, v_c, prm, a, gain):
    px, py, psi, v = x
    q = R - py
    d_i = R * math.atan2(px, q)
    d_i_dot = R * (v * math.cos(psi) * q + px * v * math.sin(psi)) / (px * px + q * q)
    b = d_i - d_c - prm.phi_r_s * (L - d_i) / L * v - prm.delta_m
    bd = d_i_dot + v_c - prm.phi_r_s / L * ((L - d_i) * a - d_i_dot * v)
    return b, bd + gain * b


@pytest.mark.parametrize("frame", ["lane", "xy"])
def test_both_neighbours_at_exact_values(frame):
    prm = BarrierParams(ellipse_a2_s2=1.7, ellipse_b2_s2=0.8, phi_r_s=1.1, delta_m=2.5, rear_frame=frame)
    lim = VehicleLimits(a_min_mps2=-3.5)
    gain = 2.5
    d_c, v_c = -12.0, 6.0
    c = check_entry(X, R, L, lim, prm, gain, LEAD, (d_c, v_c))
    b_rear, z_rear = _rear(X, LEAD, prm, -3.5, gain, frame)
    b_merge, z_merge = _merge(X, d_c, v_c, prm, -3.5, gain)
    assert c.b_rear == pytest.approx(b_rear, rel=1e-12, abs=1e-12)
    assert c.zeta_rear == pytest.approx(z_rear, rel=1e-12, abs=1e-12)
    assert c.b_merge == pytest.approx(b_merge, rel=1e-12, abs=1e-12)
    assert c.zeta_merge == pytest.approx(z_merge, rel=1e-12, abs=1e-12)
    assert all(type(v) is float for v in (c.b_rear, c.zeta_rear, c.b_merge, c.zeta_merge))
    # the numbers are distinct and not trivially zero (a swapped output would show)
    assert len({round(v, 6) for v in (b_rear, z_rear, b_merge, z_merge)}) == 4


def test_the_checks_brake_fully_and_take_the_largest_gain():
    """The braking enters through ``a_min`` (-2 v a_min in the rear term, the merge term's
    -φ_r (L - d_i) a / L), the gain multiplies b: each moves its condition as written."""
    prm = BarrierParams()
    d_c, v_c = -12.0, 6.0
    for a_min, gain in ((-5.0, 1.0), (-2.0, 1.0), (-2.0, 4.0)):
        c = check_entry(X, R, L, VehicleLimits(a_min_mps2=a_min), prm, gain, LEAD, (d_c, v_c))
        assert c.zeta_rear == pytest.approx(_rear(X, LEAD, prm, a_min, gain, "lane")[1], rel=1e-12)
        assert c.zeta_merge == pytest.approx(_merge(X, d_c, v_c, prm, a_min, gain)[1], rel=1e-12)


def test_a_missing_neighbour_is_nan_and_does_not_change_the_other():
    prm = BarrierParams()
    lim = VehicleLimits()
    both = check_entry(X, R, L, lim, prm, 2.0, LEAD, (-12.0, 6.0))
    rear = check_entry(X, R, L, lim, prm, 2.0, LEAD, None)
    merge = check_entry(X, R, L, lim, prm, 2.0, None, (-12.0, 6.0))
    none = check_entry(X, R, L, lim, prm, 2.0, None, None)
    assert (rear.b_rear, rear.zeta_rear) == (both.b_rear, both.zeta_rear)
    assert math.isnan(rear.b_merge) and math.isnan(rear.zeta_merge)
    assert (merge.b_merge, merge.zeta_merge) == (both.b_merge, both.zeta_merge)
    assert math.isnan(merge.b_rear) and math.isnan(merge.zeta_rear)
    assert all(math.isnan(v) for v in (none.b_rear, none.zeta_rear, none.b_merge, none.zeta_merge))
    assert none.ok and none.rear_ok and none.merge_ok


def test_the_state_may_be_a_list_and_the_leader_an_array_of_ints():
    prm = BarrierParams()
    lim = VehicleLimits()
    lead = np.array([4, 0, 3, 7])  # ints: taken as floats
    c = check_entry(list(X), R, L, lim, prm, 2.0, lead, (-12.0, 6.0))
    assert c.b_rear == pytest.approx(_rear(X, lead.astype(float), prm, -5.0, 2.0, "lane")[0], rel=1e-12)


def test_the_verdict_at_the_tolerance():
    tol = CONTRACT_TOL
    assert tol == 1e-9
    nan = float("nan")
    assert EntryCheck(-tol, -tol, -tol, -tol).ok  # on the slack: holds
    for bad in (
        EntryCheck(-2 * tol, 1.0, 1.0, 1.0),
        EntryCheck(1.0, -2 * tol, 1.0, 1.0),
    ):
        assert not bad.rear_ok and bad.merge_ok and not bad.ok
    for bad in (
        EntryCheck(1.0, 1.0, -2 * tol, 1.0),
        EntryCheck(1.0, 1.0, 1.0, -2 * tol),
    ):
        assert bad.rear_ok and not bad.merge_ok and not bad.ok
    # a missing neighbour (NaN b) passes whatever its zeta
    assert EntryCheck(nan, -5.0, 1.0, 1.0).rear_ok and EntryCheck(1.0, 1.0, nan, -5.0).merge_ok
    assert type(EntryCheck(nan, nan, nan, nan).ok) is bool


def test_the_verdict_of_real_checks():
    """Inside both sets and braking can keep them: ok; with i_c 1 m ahead of the ego (d_c = d_i - 1) it
    leaves the merge set (b < 0): not ok, the rear verdict unchanged."""
    prm = BarrierParams()
    lim = VehicleLimits()
    good = check_entry(X, R, L, lim, prm, 2.0, LEAD, (-12.0, 6.0))
    assert good.b_rear > 0 and good.b_merge > 0 and good.ok
    d_i = R * math.atan2(X[0], R - X[1])
    close = check_entry(X, R, L, lim, prm, 2.0, LEAD, (d_i - 1.0, 6.0))
    assert close.b_merge < 0 and not close.merge_ok and close.rear_ok and not close.ok
