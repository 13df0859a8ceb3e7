"""The compiled SQP loop (`control.sqp_kernel`) against the Python loop it replaces: bit for bit.

Real CasADi functions, the real daqp (its C entry points), real MPC solves in closed loop;
the one stand-in is a QP routine that spoils one step (to reach the non-finite branch).
"""

import ctypes
import shutil

import numpy as np
import pytest

from cavmerge.control import sqp_kernel
from cavmerge.control.dynamics import plant_step
from cavmerge.control.mpc import MPC, MPCSettings
from cavmerge.control.prediction import predict_states

from .test_mpc import DT, GEOM, LIM, PRM, THETA, start

pytestmark = pytest.mark.skipif(
    shutil.which("gcc") is None and shutil.which("cc") is None, reason="the kernel needs a C compiler"
)


@pytest.fixture(scope="module")
def fast():
    return MPC(GEOM, LIM, PRM, MPCSettings(solver="sqp"))


def _python_run(sqp, w, lam, p):
    """`_CondensedSQP.run` through its Python loop (the kernel set aside for one call)."""
    kernel, sqp.kernel = sqp.kernel, None
    try:
        return sqp.run(w, lam, p)
    finally:
        sqp.kernel = kernel


def _recorded(mpc, steps=14):
    """(hard, w, lam, p) of every SQP run of a closed loop behind a braking leader (both problems)."""
    calls = []
    for hard in (True, False):
        sqp = mpc.problem.sqp(hard)
        original = sqp.run

        def record(w, lam, p, _hard=hard, _run=original):
            calls.append((_hard, w.copy(), lam.copy(), p.copy()))
            return _run(w, lam, p)

        sqp.run = record
    try:
        road = "merge"
        x, lead = start(road, 10.0, 14.0), start(road, 24.0, 9.0)
        mpc.reset()
        for k in range(steps):
            ip = predict_states(GEOM, road, lead, mpc.settings.horizon, DT)
            r = mpc.solve("ego", x, road, THETA, ip=ip)
            x = plant_step(x, r.u, DT, LIM)
            lead = plant_step(lead, np.array([-6.0 if k < 8 else 0.0, 0.0]), DT, LIM)
    finally:
        for hard in (True, False):
            del mpc.problem.sqp(hard).run  # the class's method again
    return calls


def test_the_kernel_is_built_and_used_where_a_compiler_is(fast):
    for hard in (True, False):
        assert isinstance(fast.problem.sqp(hard).kernel, sqp_kernel.SQPKernel)


@pytest.mark.parametrize("hard", [True, False], ids=["hard", "slack"])
def test_derivatives_and_check_equal_the_casadi_functions_bit_for_bit(fast, hard):
    """The kernel's generated C of the derivatives equals the JIT-compiled Function, and its
    check the Function `MPC._solve_sqp` used before it, at random points, to the last bit."""
    sqp = fast.problem.sqp(hard)
    rng = np.random.default_rng(7)
    x0 = start("main", 20.0, 12.0)
    p0 = fast.parameters(x0, "main", THETA, None, None, fast._initial_guess(object(), "main", x0))
    for _ in range(20):
        w = rng.uniform(-0.5, 0.5, sqp.nw)
        p = p0 * rng.uniform(0.9, 1.1, p0.size)
        assert np.array_equal(sqp.kernel.derivs(w, p), sqp.derivs(w, p))
        assert np.array_equal(sqp.kernel.finish(w, p), sqp.finish(w, p), equal_nan=True)


def test_the_kernel_runs_the_python_loops_iterates_bit_for_bit(fast):
    """Every SQP of a closed loop (the hard problem, and the slack problem where the leader
    brakes too hard) from the same w, multipliers and parameters: the same status, the same
    iteration count, the same iterate and multipliers to the last bit."""
    calls = _recorded(fast)
    assert {hard for hard, *_ in calls} == {True, False}  # both problems were solved
    statuses = set()
    for hard, w, lam, p in calls:
        sqp = fast.problem.sqp(hard)
        got, want = sqp.kernel.run(w, lam, p), _python_run(sqp, w, lam, p)
        statuses.add(want[0])
        assert got[0] == want[0] and got[3] == want[3], (hard, got[0], want[0], got[3], want[3])
        assert np.array_equal(got[1], want[1]) and np.array_equal(got[2], want[2])
    assert "Solve_Succeeded" in statuses


def test_the_iteration_cap_stops_both_loops_alike():
    """With one iteration allowed a cold start does not converge: ``max_iter`` after 1 in both."""
    one = MPC(GEOM, LIM, PRM, MPCSettings(solver="sqp", sqp_max_iter=1))
    sqp = one.problem.sqp(True)
    x0 = start("main", 20.0, 12.0)
    guess = one._initial_guess(object(), "main", x0)
    p = one.parameters(x0, "main", THETA, None, None, guess)
    w, lam = guess[sqp.iw], np.zeros(sqp.nw + sqp.rows.size)
    got, want = sqp.kernel.run(w, lam, p), _python_run(sqp, w, lam, p)
    assert got[0] == want[0] == "max_iter" and got[3] == want[3] == 1
    assert np.array_equal(got[1], want[1])


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_a_non_finite_qp_step_ends_the_compiled_loop(fast, bad):
    """A QP routine that spoils one component of the first step (a ctypes stand-in for
    ``daqp_quadprog`` that calls the real one): the kernel stops with ``non_finite`` after
    one iteration, as the Python loop does (tests/control/test_mpc.py)."""
    sqp = fast.problem.sqp(True)
    real = sqp_kernel._daqp()
    assert real is not None
    daqp_lib = real[0]
    proto = ctypes.CFUNCTYPE(None, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p)
    quadprog = ctypes.cast(daqp_lib.daqp_quadprog, proto)

    class Result(ctypes.Structure):  # daqp's DAQPResult, as the kernel's C declares it
        _fields_ = [("x", ctypes.POINTER(ctypes.c_double)), ("lam", ctypes.c_void_p)]

    def spoiled(res, qp, settings):
        quadprog(res, qp, settings)
        ctypes.cast(res, ctypes.POINTER(Result)).contents.x[3] = bad

    callback = proto(spoiled)

    class Lib:  # daqp's entry points, one of them replaced
        daqp_default_settings = daqp_lib.daqp_default_settings
        daqp_dual_init_active = daqp_lib.daqp_dual_init_active
        daqp_quadprog = callback

    k = sqp.kernel
    spoilt = sqp_kernel.SQPKernel(
        k._lib,
        Lib,
        k.nw,
        k.ng,
        k.max_iter,
        1e-4,
        k._bounds,
        k._n_finish,  # type: ignore[arg-type]
    )
    x0 = start("main", 20.0, 12.0)
    guess = fast._initial_guess(object(), "main", x0)
    p = fast.parameters(x0, "main", THETA, None, None, guess)
    status, w, _, iters = spoilt.run(guess[sqp.iw], np.zeros(sqp.nw + sqp.rows.size), p)
    assert status == "non_finite" and iters == 1 and not np.isfinite(w).all()
    # the real routine on the same problem converges
    assert k.run(guess[sqp.iw], np.zeros(sqp.nw + sqp.rows.size), p)[0] == "Solve_Succeeded"


def test_no_kernel_where_it_is_switched_off_or_daqp_is_another_version(monkeypatch, fast):
    """``CAVMERGE_SQP_KERNEL=0``, or a daqp whose structures the kernel does not declare: None,
    and the MPC runs the Python loop (the same results, `test_mpc.py`)."""
    sqp = fast.problem.sqp(True)
    args = (sqp.nw, sqp.rows.size, 40, 1e-4, (sqp.ubw, sqp.lbw, sqp.ubg, sqp.lbg))
    import casadi as ca

    w, p = ca.SX.sym("w", 2), ca.SX.sym("p", 1)
    derivs, finish = ca.Function("derivs", [w, p], [w * p]), ca.Function("finish", [w, p], [w])
    monkeypatch.setenv("CAVMERGE_SQP_KERNEL", "0")
    assert sqp_kernel.kernel_for(derivs, finish, *args) is None
    monkeypatch.setenv("CAVMERGE_SQP_KERNEL", "1")
    monkeypatch.setattr(sqp_kernel, "DAQP_VERSIONS", ("0.0.1",))
    assert sqp_kernel.kernel_for(derivs, finish, *args) is None
    with pytest.raises(ValueError, match="named 'derivs'"):
        sqp_kernel.source(ca.Function("other", [w, p], [w]), finish)
