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


def _closed_loop(mpc, steps=14):
    """Every MPCResult of a closed loop behind a hard-braking leader (the slack problem too),
    with the warm-start multipliers kept after each step."""
    road = "merge"
    x, lead = start(road, 10.0, 14.0), start(road, 24.0, 9.0)
    mpc.reset()
    out = []
    for k in range(steps):
        ip = predict_states(GEOM, road, lead, mpc.settings.horizon, DT)
        r = mpc.solve("ego", x, road, THETA, ip=ip)
        out.append((r, mpc._warm["ego"].lam if "ego" in mpc._warm else None))
        x = plant_step(x, r.u, DT, LIM)
        lead = plant_step(lead, np.array([-6.0 if k < 8 else 0.0, 0.0]), DT, LIM)
    return out


class _KernelsOff:
    """Both SQP problems of ``mpc`` on their Python paths inside the block; ``runs`` records
    every (hard, w, lam, p) the Python loop starts from."""

    def __init__(self, mpc):
        self.sqps = [mpc.problem.sqp(hard) for hard in (True, False)]
        self.runs = []

    def __enter__(self):
        self.kernels = [sqp.kernel for sqp in self.sqps]
        for sqp in self.sqps:
            sqp.kernel = None
            run = sqp.run

            def record(w, lam, p, _hard=sqp.hard, _run=run):
                self.runs.append((_hard, w.copy(), lam.copy(), p.copy()))
                return _run(w, lam, p)

            sqp.run = record
        return self

    def __exit__(self, *exc):
        for sqp, kernel in zip(self.sqps, self.kernels, strict=True):
            sqp.kernel = kernel
            del sqp.run  # the class's method again


def test_the_kernel_is_built_and_used_where_a_compiler_is(fast):
    for hard in (True, False):
        assert isinstance(fast.problem.sqp(hard).kernel, sqp_kernel.SQPKernel)
    # the Python loop's JIT-compiled derivatives are built only when asked for
    mpc = MPC(GEOM, LIM, PRM, MPCSettings(solver="sqp"))
    r = mpc.solve("ego", start("main", 20.0, 12.0), "main", THETA)
    assert r.success and r.solver == "sqp"
    sqp = mpc.problem.sqp(True)
    assert sqp._derivs is None
    assert sqp.derivs is sqp._derivs is not None and sqp._H.shape == (sqp.nw, sqp.nw)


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


def test_the_kernel_gives_the_python_paths_results_bit_for_bit(fast):
    """The same closed loop with the compiled steps and with the Python ones: every result
    (input, plan, status, iterations, slacks, barrier values) and every warm-start multiplier
    equal to the last bit; both problems were solved, by the kernel in the first loop."""
    solved = []
    for hard in (True, False):
        kernel = fast.problem.sqp(hard).kernel
        kernel.solve = lambda *a, _k=kernel, _h=hard: solved.append(_h) or type(_k).solve(_k, *a)
    try:
        compiled = _closed_loop(fast)
    finally:
        for hard in (True, False):
            del fast.problem.sqp(hard).kernel.solve
    with _KernelsOff(fast) as off:
        python = _closed_loop(fast)
    assert set(solved) == {True, False} and {h for h, *_ in off.runs} == {True, False}
    assert any(r.solver == "sqp" and r.infeasible for r, _ in compiled)  # the slack problem decided
    for (a, lam_a), (b, lam_b) in zip(compiled, python, strict=True):
        assert (a.status, a.solver, a.iterations, a.infeasible, a.violated) == (
            b.status, b.solver, b.iterations, b.infeasible, b.violated
        )  # fmt: skip
        assert np.array_equal(a.u, b.u) and np.array_equal(a.plan_x, b.plan_x)
        for d_a, d_b in ((a.slacks, b.slacks), (a.cbf, b.cbf)):  # (NaN where a barrier is off)
            assert d_a.keys() == d_b.keys()
            assert np.array_equal(list(d_a.values()), list(d_b.values()), equal_nan=True)
        assert (lam_a is None) == (lam_b is None)
        if lam_a is not None:
            assert all(np.array_equal(x, y) for x, y in zip(lam_a, lam_b, strict=True))


def test_the_kernel_runs_the_python_loops_iterates_bit_for_bit(fast):
    """Every SQP the Python path started in a closed loop (both problems), from the same w,
    multipliers and parameters: the same status, iteration count, iterate and multipliers."""
    with _KernelsOff(fast) as off:
        _closed_loop(fast)
    statuses = set()
    for hard, w, lam, p in off.runs:
        sqp = fast.problem.sqp(hard)
        got, want = sqp.kernel.run(w, lam, p), _python_run(sqp, w, lam, p)
        statuses.add(want[0])
        assert got[0] == want[0] and got[3] == want[3], (hard, got[0], want[0], got[3], want[3])
        assert np.array_equal(got[1], want[1]) and np.array_equal(got[2], want[2])
    assert "Solve_Succeeded" in statuses


@pytest.mark.parametrize("margin", [1.0, -1.0], ids=["slacks-needed", "hard-point-kept"])
def test_the_slacks_multiplier_test_decides_as_numpy_does(fast, margin):
    """The hard problem's exact-penalty test in C: with the penalty ``rho_w`` moved so that the
    smallest slack multiplier ``rho_w + Js_T lam_rows`` (NumPy's, from the Python loop's
    solution) is -1 the kernel says the slack problem is needed (verdict 2); at +1 it keeps
    the hard point (verdict 0) with the slacks' multipliers -z, to the last bit."""
    pb, sqp = fast.problem, fast.problem.sqp(True)
    x0 = start("main", 20.0, 12.0)
    guess = fast._initial_guess(object(), "main", x0)
    p = fast.parameters(x0, "main", THETA, None, None, guess)
    st, _, lam, _ = _python_run(sqp, guess[sqp.iw], np.zeros(sqp.nw + sqp.rows.size), p)
    assert st == "Solve_Succeeded"
    z = sqp.rho_w + sqp.Js_T @ lam[sqp.nw :]
    rho = sqp.rho_w - (z.min() + margin)  # the smallest multiplier becomes -margin
    k = sqp.kernel
    moved = sqp_kernel.SQPKernel(k._lib, sqp_kernel._daqp()[0], k.nw, k.ng, k.max_iter, sqp.step_tol,
                                 k._bounds, k._n_finish)  # fmt: skip
    moved.setup(pb.nv, pb.ng, sqp.iw, sqp.lam_src_w, sqp.lam_src_g, sqp.rows, fast.settings.verify_tol,
                (sqp.islack, rho, sqp.Js_T))  # fmt: skip
    verdict, status, _, _, new_x, _ = moved.solve(guess, p, None)
    assert status == "Solve_Succeeded"
    if margin > 0:
        assert verdict == 2
    else:
        assert verdict == 0
        assert np.array_equal(new_x[sqp.islack], -(rho + sqp.Js_T @ lam[sqp.nw :]))


@pytest.mark.parametrize("tol", [1e-4, -1.0], ids=["passes", "fails"])
def test_the_check_decides_with_its_tolerance(fast, tol):
    """The own check in C: the largest violation of the full NLP against ``verify_tol`` --
    accepted at the settings' 1e-4, failed (verdict 3) at a tolerance nothing meets; the check's
    values are those of the CasADi Function at the same point either way."""
    pb, sqp = fast.problem, fast.problem.sqp(True)
    x0 = start("main", 20.0, 12.0)
    guess = fast._initial_guess(object(), "main", x0)
    p = fast.parameters(x0, "main", THETA, None, None, guess)
    k = sqp.kernel
    strict = sqp_kernel.SQPKernel(k._lib, sqp_kernel._daqp()[0], k.nw, k.ng, k.max_iter, sqp.step_tol,
                                  k._bounds, k._n_finish)  # fmt: skip
    strict.setup(pb.nv, pb.ng, sqp.iw, sqp.lam_src_w, sqp.lam_src_g, sqp.rows, tol,
                 (sqp.islack, sqp.rho_w, sqp.Js_T))  # fmt: skip
    verdict, status, _, _, _, check = strict.solve(guess, p, None)
    _, w, _, _ = _python_run(sqp, guess[sqp.iw], np.zeros(sqp.nw + sqp.rows.size), p)
    assert status == "Solve_Succeeded" and verdict == (0 if tol > 0 else 3)
    assert np.array_equal(check, sqp.finish(w, p), equal_nan=True)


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
