"""The vectorised viability check (issue 28) gives the verdicts of the scalar check it replaced.

`control.entry.braking_viable_many` checks k accelerations in one evaluation and
`braking_viable` is its k = 1 case; the safety filter's bisection
(`MergeSimulation._bisect_viable`) asks for all its midpoints at once. `_reference` below is
`braking_viable` as issue 26 wrote it (593b6d2), one acceleration per call with
``np.arange`` samples, kept here as the oracle: every verdict must be the same, on random
states around the barriers' boundaries."""

import numpy as np
import pytest

from cavmerge.control.barriers import BarrierParams
from cavmerge.control.entry import (
    CONTRACT_TOL,
    VIABILITY_MARGIN_M,
    VIABILITY_SAMPLE_S,
    Braking,
    bisect_viable,
    braking_viable,
    braking_viable_many,
    filter_viable,
)

BARRIER = BarrierParams()
L = 104.72


def _hold_then_brake(v0, hold, t_hold, decel, t):
    if hold < 0 and v0 + hold * t_hold < 0:
        t_hold = v0 / -hold
    v1 = v0 + hold * t_hold
    th = np.minimum(t, t_hold)
    tb = np.clip(t - t_hold, 0.0, v1 / decel)
    dist = v0 * th + 0.5 * hold * th * th + v1 * tb - 0.5 * decel * tb * tb
    speed = np.where(t < t_hold, v0 + hold * th, np.maximum(v1 - decel * tb, 0.0))
    return dist, speed


def _motion(n, travel_s, t):
    if n.hold_mps2 is None or travel_s <= 0:
        return _hold_then_brake(n.v_mps, 0.0, 0.0, n.decel_mps2, t)[0]
    return _hold_then_brake(n.v_mps, n.hold_mps2, travel_s, n.decel_mps2, t)[0]


def _reference(
    s_m, v_mps, length_m, decel_mps2, barrier, ip, ics=(), travel_s=0.0, accel_mps2=0.0, ic_rear_m=0.0
):
    neighbours = ((ip,) if ip else ()) + tuple(ics)
    t_end = travel_s + max(v_mps + max(accel_mps2, 0.0) * travel_s, 0.0) / decel_mps2
    t_stop = max([t_end, *(travel_s + n.v_mps / n.decel_mps2 + 1.0 for n in neighbours)])
    t = np.append(np.arange(0.0, t_stop, VIABILITY_SAMPLE_S), t_stop)
    travelled, v = _hold_then_brake(v_mps, accel_mps2, travel_s, decel_mps2, t)
    a2 = barrier.ellipse_a2_s2
    if ip is not None:
        gap = ip.pos_m + _motion(ip, travel_s, t) - (s_m + travelled) - VIABILITY_MARGIN_M
        if np.any(gap < 0) or np.any(gap * gap / a2 - v * v < -CONTRACT_TOL):
            return False
    d = length_m - (s_m + travelled)
    before = d > 0
    for ic in ics:
        d_c = ic.pos_m - _motion(ic, travel_s, t)
        b = d - d_c - barrier.phi_r_s * (length_m - d) / length_m * v - barrier.delta_m - VIABILITY_MARGIN_M
        if np.any(b[before] < -CONTRACT_TOL):
            return False
        past = ~before
        if np.any(past):
            gap = (d - d_c)[past] - ic_rear_m - VIABILITY_MARGIN_M
            if np.any(gap < 0) or np.any(gap * gap / a2 - v[past] ** 2 < -CONTRACT_TOL):
                return False
    return True


def _case(rng):
    v = float(rng.choice([0.0, rng.uniform(0, 20)]))
    s = float(rng.uniform(0, 140))
    K = BARRIER.ellipse_a2_s2**0.5

    def hold():
        return None if rng.random() < 0.4 else float(rng.uniform(-5, 4))

    ip = None
    if rng.random() < 0.8:
        vl = float(rng.uniform(0, 20))
        ip = Braking(
            s + K * v + rng.normal(0, 3) + VIABILITY_MARGIN_M, vl, float(rng.choice([5.0, 9.0])), hold()
        )
    ics = tuple(
        Braking(L - s + rng.normal(0, 15), float(rng.uniform(0, 20)), 5.0, hold())
        for _ in range(rng.integers(0, 3))
    )
    return s, v, ip, ics


@pytest.mark.parametrize("compiled", [True, False], ids=["kernel", "numpy"])
def test_the_vectorised_check_gives_the_scalar_checks_verdicts(compiled):
    rng = np.random.default_rng(28)
    verdicts = []
    for _ in range(400):
        s, v, ip, ics = _case(rng)
        accels = np.concatenate(([-5.0], rng.uniform(-5, 4, 15), [0.0, 4.0]))
        for travel, rear in ((0.0, 0.0), (0.2, 0.0), (0.0, 3.4), (0.2, 3.4)):
            many = braking_viable_many(
                s, v, L, 5.0, BARRIER, ip, ics, travel, accels, rear, compiled=compiled
            )
            ref = [_reference(s, v, L, 5.0, BARRIER, ip, ics, travel, float(a), rear) for a in accels]
            assert many.tolist() == ref
            args = (s, v, L, 5.0, BARRIER, ip, ics, travel)
            one = [bool(braking_viable_many(*args, [a], rear, compiled=compiled)[0]) for a in accels]
            assert one == ref
            assert [
                braking_viable(s, v, L, 5.0, BARRIER, ip, ics, travel, float(a), rear) for a in accels
            ] == ref
            verdicts += ref
    # both verdicts occur often: the cases straddle the boundary
    assert 0.2 < np.mean(verdicts) < 0.8


@pytest.mark.parametrize("compiled", [True, False], ids=["kernel", "numpy"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_filters_batched_bisection_is_the_sequential_bisection(seed, compiled):
    from cavmerge.cosim import simulation

    rng = np.random.default_rng(seed)
    checked = 0
    for _ in range(200):
        s, v, ip, ics = _case(rng)
        a0 = float(rng.uniform(-5, 4))
        # the filter bisects only when a0 fails: the sequential bisection of issue 26
        if _reference(s, v, L, 5.0, BARRIER, ip, ics, 0.2, a0, 3.4):
            continue
        lo, hi = -5.0, a0
        if _reference(s, v, L, 5.0, BARRIER, ip, ics, 0.2, lo, 3.4):
            for _ in range(simulation.FILTER_BISECTIONS):
                mid = 0.5 * (lo + hi)
                viable = _reference(s, v, L, 5.0, BARRIER, ip, ics, 0.2, mid, 3.4)
                lo, hi = (mid, hi) if viable else (lo, mid)
        n = simulation.FILTER_BISECTIONS
        batched = bisect_viable(s, v, L, 5.0, BARRIER, (ip, ics), 0.2, -5.0, a0, n, 3.4, compiled=compiled)
        assert batched == lo  # bit for bit
        checked += 1
    assert checked > 20


@pytest.mark.parametrize("compiled", [True, False], ids=["kernel", "numpy"])
def test_the_filters_one_call_is_its_check_then_its_bisection(compiled):
    """`filter_viable` (the kernel's one call) answers as `braking_viable` for the input and,
    where that fails, as `bisect_viable` from a_min to it, bit for bit."""
    from cavmerge.cosim import simulation

    rng = np.random.default_rng(5)
    n, seen = simulation.FILTER_BISECTIONS, set()
    for _ in range(300):
        s, v, ip, ics = _case(rng)
        a0 = float(rng.choice([rng.uniform(-5, 4), 0.0, -5.0]))
        viable = braking_viable(s, v, L, 5.0, BARRIER, ip, ics, 0.2, a0, 3.4)
        expect = a0 if viable else bisect_viable(s, v, L, 5.0, BARRIER, (ip, ics), 0.2, -5.0, a0, n, 3.4)
        got = filter_viable(s, v, L, 5.0, BARRIER, (ip, ics), 0.2, a0, -5.0, n, 3.4, compiled=compiled)
        assert got == (viable, expect) and type(got[0]) is bool
        seen.add((viable, expect == -5.0))
    assert seen >= {(True, False), (False, False), (False, True)}  # viable, bisected, and lo itself


def test_the_compiled_kernel_is_built_and_used_where_a_compiler_is():
    """The kernel exists on a machine with a C compiler (else every check above ran NumPy twice),
    and a non-finite input goes to the NumPy path (None from the kernel's wrapper)."""
    import shutil

    from cavmerge.control import viability_kernel

    if shutil.which("gcc") is None and shutil.which("cc") is None:
        pytest.skip("no C compiler: the NumPy path decides")
    assert viability_kernel.kernel() is not None
    ip = Braking(30.0, 10.0, 5.0, None)
    consts = (VIABILITY_MARGIN_M, CONTRACT_TOL, VIABILITY_SAMPLE_S)
    out = viability_kernel.viable_rows(
        0.0, 10.0, L, 5.0, BARRIER, ip, (), 0.2, np.array([0.0, 4.0]), 0.0, consts
    )
    assert out is not None and out.dtype == bool and out.shape == (2,)
    nan_ip = Braking(float("nan"), 10.0, 5.0, None)
    assert (
        viability_kernel.viable_rows(0.0, 10.0, L, 5.0, BARRIER, nan_ip, (), 0.2, np.zeros(1), 0.0, consts)
        is None
    )
