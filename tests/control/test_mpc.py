"""The MPC-CBF in closed loop with the plant (`dynamics.plant_step`) (real CasADi solves, no mocks)."""

import json
import os
from pathlib import Path

import numpy as np
import pytest

from cavmerge.control import barriers as bf
from cavmerge.control.dynamics import VehicleLimits, plant_step
from cavmerge.control.geometry import MergeGeometry, boundary_margins
from cavmerge.control.mpc import MPC, MPCSettings
from cavmerge.control.prediction import merge_neighbour, predict_states
from cavmerge.control.theta import preset

GEOM = MergeGeometry()
LIM = VehicleLimits()
PRM = bf.BarrierParams()
THETA = preset("moderately-conservative")
DT = 0.2
GOLDEN_DIR = Path(__file__).parent / "golden"
GOLDEN_SOLVERS = ("sqp", "fatrop")  # the default path and the one behind it


def golden_path(solver: str) -> Path:
    return GOLDEN_DIR / f"mpc_steps_{solver}.json"


@pytest.fixture(scope="module")
def mpc():
    return MPC(GEOM, LIM, PRM, MPCSettings())


def start(road, s=0.0, v=10.0):
    return np.array([*GEOM.point(road, s), GEOM.heading(road, s), v])


def s_of(road, x):
    return GEOM.arc_length(road, x[0], x[1])


@pytest.mark.parametrize("road", ["main", "merge"])
@pytest.mark.parametrize("v0", [5.0, 10.0, 15.0])
def test_single_vehicle_reaches_the_exit_inside_the_lane(mpc, road, v0):
    x = start(road, v=v0)
    mpc.reset()
    margins, steps = [], 0
    while s_of(road, x) < GEOM.total_length(road):
        r = mpc.solve("ego", x, road, THETA)
        assert r.success and not r.infeasible, r.status
        assert np.all(r.u >= LIM.u_lower) and np.all(r.u <= LIM.u_upper)
        x = plant_step(x, r.u, DT, LIM)
        margins.extend(boundary_margins(GEOM, road, x[0], x[1]))
        steps += 1
        assert steps < 200
    assert min(margins) > 0.0  # inside both boundaries on the real trajectory
    assert abs(x[3] - LIM.v_des_mps) < 0.5  # settled near v_des
    assert abs(GEOM.project(road, x[0], x[1])[1]) < 0.05  # on the lane centre at the end


def test_follower_keeps_rear_end_barrier_when_leader_brakes_hard(mpc):
    road = "merge"
    ego, s_lead, v_lead = start(road, 5.0, 12.0), 30.0, 12.0
    mpc.reset()
    b_real, feasible, v_ego = [], [], []
    for k in range(40):
        lead = np.array([*GEOM.point(road, s_lead), GEOM.heading(road, s_lead), v_lead])
        ip = predict_states(GEOM, road, lead, mpc.settings.horizon, DT)
        r = mpc.solve("ego", ego, road, THETA, ip=ip)
        feasible.append(not r.infeasible)
        ego = plant_step(ego, r.u, DT, LIM)
        a_lead = -5.0 if k * DT >= 1.0 else 0.0  # full braking from t = 1 s to standstill
        v_next = max(v_lead + a_lead * DT, 0.0)
        s_lead += 0.5 * (v_lead + v_next) * DT
        v_lead = v_next
        lead = np.array([*GEOM.point(road, s_lead), GEOM.heading(road, s_lead), v_lead])
        b_real.append(bf.rear_end(ego, lead, PRM))
        v_ego.append(ego[3])
    assert v_lead == 0.0 and min(v_ego) < 3.0  # the leader stopped and the follower braked
    b_feasible = [b for b, ok in zip(b_real, feasible, strict=True) if ok]
    assert len(b_feasible) >= 0.9 * len(b_real)
    assert min(b_feasible) >= -1e-6


def test_two_vehicles_from_the_two_roads_cross_mp_with_merge_barrier(mpc):
    """A (main) and B (merge) arrive 0.5 s apart at 12 m/s; FIFO puts A first, B yields.

    (Exactly simultaneous arrivals start outside the safe set: b_merge = -delta at s = 0.)
    """
    xa, xb = start("main", 6.0, 12.0), start("merge", 0.0, 12.0)
    mpc.reset()
    N = mpc.settings.horizon
    b_merge_at_mp = None
    for _ in range(150):
        ra = mpc.solve("A", xa, "main", THETA)
        b_past = s_of("merge", xb) > GEOM.merge.arc_length_m
        if b_past:  # after MP, A is B's leader on the exit
            rb = mpc.solve("B", xb, "merge", THETA, ip=predict_states(GEOM, "main", xa, N, DT))
        else:
            rb = mpc.solve("B", xb, "merge", THETA, ic=merge_neighbour(GEOM, "main", xa, N, DT))
        assert not ra.infeasible and not rb.infeasible
        xa_next, xb_next = plant_step(np.stack([xa, xb]), np.stack([ra.u, rb.u]), DT, LIM)
        d_b = GEOM.distance_to_mp("merge", *xb[:2])
        d_b_next = GEOM.distance_to_mp("merge", *xb_next[:2])
        if d_b > 0 >= d_b_next:  # B crosses MP during this step: interpolate b to d_B = 0
            w = d_b / (d_b - d_b_next)
            R, L = GEOM.merge.radius_m, GEOM.merge.arc_length_m
            b0 = bf.merge(xb, GEOM.distance_to_mp("main", *xa[:2]), R, L, PRM, np)
            b1 = bf.merge(xb_next, GEOM.distance_to_mp("main", *xa_next[:2]), R, L, PRM, np)
            b_merge_at_mp = (1 - w) * b0 + w * b1
        xa, xb = xa_next, xb_next
        if s_of("merge", xb) > GEOM.total_length("merge"):
            break
    assert b_merge_at_mp is not None, "B never crossed MP"
    assert b_merge_at_mp >= -1e-6


def test_infeasible_case_returns_fallback_and_never_raises(mpc):
    road = "merge"
    ego = start(road, 40.0, 15.0)
    lead = start(road, 48.0, 0.0)  # standing 8 m ahead at 15 m/s: no input saves b_rear
    ip = predict_states(GEOM, road, lead, mpc.settings.horizon, DT)
    mpc.reset()
    r = mpc.solve("ego", ego, road, THETA, ip=ip)
    assert r.infeasible and r.success
    assert "rear" in r.violated and r.reason.startswith("slack:")
    assert r.fallback == "least_violation"
    assert r.slacks["rear"] > mpc.settings.slack_tol
    assert np.all(r.u >= LIM.u_lower) and np.all(r.u <= LIM.u_upper)
    assert r.u[0] == pytest.approx(LIM.a_min_mps2, abs=1e-3)  # brakes as hard as allowed

    braking = MPC(GEOM, LIM, PRM, MPCSettings(fallback="brake"))
    rb = braking.solve("ego", ego, road, THETA, ip=ip)
    assert rb.infeasible and rb.fallback == "brake" and rb.u[0] == LIM.a_min_mps2


def test_solver_failure_is_data_not_an_exception(mpc):
    bad = np.array([np.nan, 0.0, np.pi, 10.0])
    r = mpc.solve("nan", bad, "main", THETA)
    assert r.infeasible and not r.success
    assert r.reason.startswith("solver:")
    assert r.fallback == "brake"
    assert np.all(np.isfinite(r.u)) and np.all(r.u >= LIM.u_lower) and np.all(r.u <= LIM.u_upper)


def test_absent_neighbour_has_no_constraint_and_a_far_one_does_not_bind(mpc):
    """An absent neighbour's barrier is switched off (NaN, zero slack); a lead 40 m ahead
    is in the problem (finite b_rear > 0) and leaves the input unchanged up to the
    solver's acceptable tolerance (2e-2)."""
    road = "main"
    ego = start(road, 20.0, 12.0)
    mpc.reset()
    free = mpc.solve("a", ego, road, THETA)
    mpc.reset()
    assert np.isnan(free.cbf["zeta_rear"]) and np.isnan(free.cbf["b_merge"])
    assert free.slacks["rear"] < 1e-6 and free.slacks["merge"] < 1e-6
    ip = predict_states(GEOM, road, start(road, 60.0, 12.0), mpc.settings.horizon, DT)
    with_lead = mpc.solve("b", ego, road, THETA, ip=ip)
    assert np.isfinite(with_lead.cbf["zeta_rear"]) and with_lead.cbf["b_rear"] > 0
    # a lead 40 m ahead does not bind (equal up to the solver's acceptable tolerance)
    assert np.allclose(with_lead.u, free.u, atol=2e-2), (with_lead.u, free.u)


def _golden_run(mpc):
    mpc.reset()
    xa, xb = start("main", 0.0, 11.0), start("merge", 5.0, 13.0)
    N = mpc.settings.horizon
    rows = []
    for _ in range(6):
        ra = mpc.solve("A", xa, "main", THETA)
        rb = mpc.solve("B", xb, "merge", THETA, ic=merge_neighbour(GEOM, "main", xa, N, DT))
        rows.append({"u_a": ra.u.tolist(), "u_b": rb.u.tolist(), "b_merge": rb.cbf["b_merge"]})
        xa, xb = plant_step(np.stack([xa, xb]), np.stack([ra.u, rb.u]), DT, LIM)
    rows.append({"x_a": xa.tolist(), "x_b": xb.tolist()})
    return rows


def test_the_default_solver_has_a_golden_run():
    assert MPCSettings().solver in GOLDEN_SOLVERS


@pytest.mark.parametrize("solver", GOLDEN_SOLVERS)
def test_golden_closed_loop_steps(solver):
    """A few closed-loop steps of two vehicles against a stored run of each solver (they
    stop at different points of the flat free-road problem, docs/control.md). The test only
    reads the golden files; after an intended change regenerate them with
    ``python -m tests.control.regenerate_golden`` and say why in the commit."""
    if os.environ.get("CAVMERGE_UPDATE_GOLDEN"):
        pytest.fail("the golden test never rewrites its file: run python -m tests.control.regenerate_golden")
    rows = _golden_run(MPC(GEOM, LIM, PRM, MPCSettings(solver=solver)))
    golden = json.loads(golden_path(solver).read_text())
    assert len(rows) == len(golden)
    for got, want in zip(rows, golden, strict=True):
        for key in want:
            assert np.allclose(got[key], want[key], atol=1e-4), (key, got[key], want[key])


def test_state_barriers_inside_lets_the_merge_gain_decide_outside_the_safe_set():
    """An ego entering outside the merge safe set (i_c level with it on the other road, but
    faster): with the predicted-state barriers "always" no θ is feasible (b_merge cannot be
    >= 0 after 0.2 s); with "inside" the merge CBF alone decides, so a small merge gain is
    feasible and a large one is not. The rebuilt IPOPT reference agrees on every verdict."""
    from dataclasses import replace

    from cavmerge.control.reference import solve_reference

    ego, other = start("merge", 20.0, 8.0), start("main", 20.0, 14.0)
    L, R = GEOM.merge.arc_length_m, GEOM.merge.radius_m
    b0 = bf.merge(ego, GEOM.distance_to_mp("main", *other[:2]), R, L, PRM, np)
    assert -7.0 < b0 < -4.0
    slow, fast = replace(THETA, alpha_merge=0.5), replace(THETA, alpha_merge=5.0)
    verdicts = {}
    for mode in ("always", "inside"):
        m = MPC(GEOM, LIM, PRM, MPCSettings(state_barriers=mode))
        ic = merge_neighbour(GEOM, "main", other, m.settings.horizon, DT)
        for label, theta in (("slow", slow), ("fast", fast)):
            m.reset()
            r = m.solve("ego", ego, "merge", theta, ic=ic)
            ref = solve_reference(m, ego, "merge", theta, ic=ic)
            assert r.success
            assert ref.success == (not r.infeasible), (mode, label, r.reason, ref.status)
            verdicts[mode, label] = r.infeasible
            if r.infeasible:
                assert "merge" in r.violated
    assert verdicts == {
        ("always", "slow"): True,
        ("always", "fast"): True,
        ("inside", "slow"): False,
        ("inside", "fast"): True,
    }


def test_buffered_solver_call_equals_the_plain_call(mpc):
    """`_Problem.call` (NumPy buffers) returns the plain call's numbers and its own stats."""
    name = "fatrop"  # the NLP solver behind the default sqp path
    plain, buffered = mpc.problem.solver(name), mpc.problem.call(name)
    cases = []
    for road, s, lead in (("merge", 30.0, 45.0), ("main", 0.0, None)):
        x0 = start(road, s, 12.0)
        guess = mpc._initial_guess(object(), road, x0)
        ip = (
            None
            if lead is None
            else predict_states(GEOM, road, start(road, lead, 8.0), mpc.settings.horizon, DT)
        )
        cases.append((guess, mpc.parameters(x0, road, THETA, ip, None, guess)))
    for guess, p in cases:
        want = plain(guess, p).full().ravel()
        want_stats = plain.stats()
        got = buffered(guess, p)
        assert np.array_equal(np.isnan(got), np.isnan(want))
        assert np.array_equal(got[~np.isnan(got)], want[~np.isnan(want)])
        # the buffer's stats are those of its own last call
        assert buffered.stats()["iter_count"] == want_stats["iter_count"] > 0
        assert buffered.stats()["return_status"] == want_stats["return_status"]


# ------------------------------------------------------------------ "sqp" fast path
@pytest.fixture(scope="module")
def sqp():
    return MPC(GEOM, LIM, PRM, MPCSettings(solver="sqp"))


def _closed_loop_pair(fast, slow, steps=12):
    """A follower behind a braking leader: both MPCs solve every step (``fast`` drives)."""
    road = "merge"
    x, lead = start(road, 10.0, 13.0), start(road, 28.0, 9.0)
    fast.reset(), slow.reset()
    rows = []
    for k in range(steps):
        ip = predict_states(GEOM, road, lead, fast.settings.horizon, DT)
        rf = fast.solve("ego", x, road, THETA, ip=ip)
        rs = slow.solve("ego", x, road, THETA, ip=ip)
        rows.append((rf, rs))
        x = plant_step(x, rf.u, DT, LIM)
        lead = plant_step(lead, np.array([-4.0 if k < 6 else 0.0, 0.0]), DT, LIM)
    return rows


def test_sqp_agrees_with_fatrop_and_passes_the_same_check(sqp, mpc):
    """The fast path's verdicts equal fatrop's; an accepted "sqp" solution is feasible for
    the full NLP (our own check) and its input is close to fatrop's (both local solutions
    to tolerance: fatrop stops at its acceptable level)."""
    rows = _closed_loop_pair(sqp, mpc)
    assert sum(rf.solver == "sqp" for rf, _ in rows) >= len(rows) - 2  # the fast path decides
    for rf, rs in rows:
        assert rf.success and rs.success
        assert rf.infeasible == rs.infeasible, (rf.reason, rs.reason)
        assert rf.solver in ("sqp", "fatrop", "ipopt") and rf.status.startswith(f"{rf.solver}:")
        if rf.solver == "sqp":
            assert np.allclose(rf.u, rs.u, atol=5e-2), (rf.u, rs.u)
            # the plan is the RK4 recursion of its inputs (the states were eliminated)
            F = sqp.problem.F
            for h in range(sqp.settings.horizon):
                nxt = np.asarray(F(rf.plan_x[h], rf.plan_u[h])).ravel()
                assert np.allclose(rf.plan_x[h + 1], nxt, atol=1e-9)


def test_sqp_infeasible_step_is_decided_with_slacks(sqp):
    """A stopped leader 8 m ahead at 15 m/s: the problem without slacks has no solution, the
    slack problem (still the fast path, or fatrop behind it) reports the rear-end slack."""
    road = "merge"
    ego, lead = start(road, 40.0, 15.0), start(road, 48.0, 0.0)
    ip = predict_states(GEOM, road, lead, sqp.settings.horizon, DT)
    sqp.reset()
    r = sqp.solve("ego", ego, road, THETA, ip=ip)
    assert r.success and r.infeasible and "rear" in r.violated
    assert r.fallback == "least_violation"
    assert r.u[0] == pytest.approx(LIM.a_min_mps2, abs=1e-3)


def test_sqp_falls_back_to_fatrop_when_it_does_not_converge():
    """With one SQP iteration allowed the fast path cannot converge from a cold start:
    fatrop decides (status and solver say so) and the result is fatrop's."""
    cold = MPC(GEOM, LIM, PRM, MPCSettings(solver="sqp", sqp_max_iter=1))
    ref = MPC(GEOM, LIM, PRM, MPCSettings(solver="fatrop"))
    x0 = start("main", 20.0, 12.0)
    r, want = cold.solve("a", x0, "main", THETA), ref.solve("a", x0, "main", THETA)
    assert r.success and r.solver == "fatrop" and r.status.startswith("fatrop:")
    assert np.allclose(r.u, want.u, atol=1e-6)
    assert r.iterations > want.iterations  # the SQP's iteration counts too


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_sqp_stops_on_a_non_finite_step_and_fatrop_decides(sqp, bad):
    """A QP step that is not finite (a fake daqp: the one stand-in here, real otherwise) ends the
    SQP's Python loop with ``non_finite`` at that iteration; the solve falls back to fatrop,
    which decides."""
    import types

    sqp.reset()
    x0 = start("main", 20.0, 12.0)
    want = sqp.solve("a", x0, "main", THETA)
    fast = sqp.problem.sqp(True)
    real = fast._daqp

    def broken(H, f, A, bu, bl, sense, dual_start=None):
        x, fval, flag, info = real.solve(H, f, A, bu, bl, sense, dual_start=dual_start)
        x = np.array(x)
        x[3] = bad
        return x, fval, flag, info

    fast._daqp = types.SimpleNamespace(solve=broken)
    kernel, fast.kernel = fast.kernel, None  # the Python loop (the compiled one: test_sqp_kernel.py)
    try:
        w0 = np.zeros(fast.nw)
        lam0 = np.zeros(fast.nw + fast.rows.size)
        p = sqp.parameters(x0, "main", THETA, None, None, sqp._initial_guess(object(), "main", x0))
        status, w, _, k = fast.run(w0, lam0, p)
        assert status == "non_finite" and k == 1 and not np.isfinite(w).all()
        sqp.reset()
        r = sqp.solve("a", x0, "main", THETA)
        assert r.success and r.solver == "fatrop" and np.allclose(r.u, want.u, atol=1e-4)
    finally:
        fast._daqp = real
        fast.kernel = kernel


@pytest.mark.parametrize(
    ("key", "value"), [("solver", "osqp"), ("sqp_max_iter", 0), ("sqp_max_iter", 2.5), ("sqp_step_tol", 0.0)]
)
def test_bad_sqp_settings_name_key_and_value(key, value):
    from cavmerge.errors import ConfigError

    with pytest.raises(
        ConfigError, match=rf"^mpc\.{key} .*{value!r}$" if key == "solver" else rf"^mpc\.{key} "
    ):
        MPCSettings(**{key: value})
