"""The ``"sqp"`` fast path's iteration loop compiled: the same iterates, no Python per iteration.

`mpc._CondensedSQP.run` iterates a Gauss-Newton SQP: one compiled CasADi call (Hessian,
gradient, constraints, Jacobian), the QP's bounds, one daqp QP, the step and its test. At
~4.7 iterations a solve, the Python of that loop and of daqp's wrapper (its arrays, its
result dictionary) cost about as much as the compiled work (issue 28). This module holds
the same loop in C, in one shared library with the CasADi-generated C code of the
derivatives, and calls daqp's own C functions (``daqp_dual_init_active``, then
``daqp_quadprog``, with ``daqp_default_settings``) from the installed daqp module: exactly
what ``daqp.solve(H, f, A, bupper, blower, sense, dual_start=lam)`` runs, on the same
memory layout. Every other value is the same IEEE double operation as the NumPy loop's (a
bound minus the iterate, ``w + d``, the largest ``|d|``), and the derivatives are compiled
with the flags of CasADi's JIT (``solver_cache.jit_options``), so the iterates are the
Python loop's bit for bit (``tests/control/test_sqp_kernel.py`` checks it on recorded
solves and on a whole run).

Built once per machine and SQP problem with the C compiler CasADi's JIT uses (``gcc`` /
``cc``), cached beside the JIT cache (``$CAVMERGE_CACHE_DIR/kernels`` or
``~/.cache/cavmerge/kernels``, keyed by the source, the flags and daqp's version), loaded
with ctypes. daqp's structures are declared here as daqp's ``types.h`` / ``api.h`` define
them, for the daqp versions in `DAQP_VERSIONS` (the lock pins one); with another daqp
version, without a compiler, when the build fails, or with ``CAVMERGE_SQP_KERNEL=0``,
`kernel_for` returns None and the Python loop runs.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import ctypes
    from collections.abc import Callable

    import casadi as ca

log = logging.getLogger(__name__)

# the daqp versions whose DAQPProblem / DAQPResult layout and entry points LOOP_SOURCE declares
DAQP_VERSIONS = ("0.11.0",)
# CasADi's JIT flags (`solver_cache.jit_options`), so the derivatives round as the JIT's do
FLAGS = ("-O3", "-shared", "-fPIC")

# status codes of cavmerge_sqp_run, in `_CondensedSQP.run`'s words
STATUS = {0: "Solve_Succeeded", 1: "qp_infeasible", 2: "qp_failed", 3: "non_finite", 4: "max_iter"}

LOOP_SOURCE = r"""
/* ---- the SQP loop (cavmerge/control/sqp_kernel.py) ---- */
#include <math.h>
#include <stdlib.h>
#include <string.h>

/* daqp 0.11.0: csrc/include/types.h (DAQPProblem), api.h (DAQPResult), c_float = double */
typedef struct {
    int n; int m; int ms;
    double *H; double *f; double *A; double *bupper; double *blower;
    int *sense; int *break_points; int nh; int problem_type;
} cm_DAQPProblem;
typedef struct {
    double *x; double *lam; double fval; double soft_slack;
    int exitflag; int iter; int nodes; double solve_time; double setup_time;
} cm_DAQPResult;
typedef void (*cm_quadprog_t)(cm_DAQPResult *, cm_DAQPProblem *, void *);
typedef void (*cm_dual_init_t)(cm_DAQPProblem *, double *);

typedef struct {
    int nw, ng, max_iter;
    double step_tol;
    const double *ubw, *lbw, *ubg, *lbg;
    cm_quadprog_t quadprog;
    cm_dual_init_t dual_init;
    void *settings;
    const casadi_real **arg;
    casadi_real **res;
    casadi_int *iw;
    casadi_real *wk;
    double *out, *upper, *lower, *d, *lam_new, *w_in;
    int *sense;
    /* cavmerge_sqp_solve's data (cavmerge_sqp_setup): the variables' places in the NLP's
       vector v (iw) and their bound multipliers' sources in the previous (lam_g, lam_x) (src_w,
       at iw) and rows' (src_g, at rows); for the hard problem the slacks' places and
       z = rho_w + Js_T lam_rows (Js_T: n_sl x ng, row-major) */
    int nv, ngf, n_sl, n_check, hard;
    const long long *iw_v, *src_w, *src_g, *rows, *islack;
    const double *rho_w, *Js_T;
    double verify_tol;
    double *w_run, *lam_run;
} cm_sqp;

CASADI_SYMBOL_EXPORT void cavmerge_sqp_free(void *handle) {
    cm_sqp *s = (cm_sqp *)handle;
    if (!s) return;
    free(s->arg); free(s->res); free(s->iw); free(s->wk); free(s->out); free(s->upper);
    free(s->lower); free(s->d); free(s->lam_new); free(s->w_in); free(s->sense);
    free(s->w_run); free(s->lam_run); free(s);
}

CASADI_SYMBOL_EXPORT void *cavmerge_sqp_new(int nw, int ng, int max_iter, double step_tol,
        const double *ubw, const double *lbw, const double *ubg, const double *lbg,
        void *quadprog, void *dual_init, void *settings) {
    casadi_int sz_arg, sz_res, sz_iw, sz_w;
    int m = nw + ng, n_out = nw * nw + nw + ng + ng * nw;
    cm_sqp *s = (cm_sqp *)calloc(1, sizeof(cm_sqp));
    if (!s) return 0;
    casadi_int f_arg, f_res, f_iw, f_w;
    derivs_work(&sz_arg, &sz_res, &sz_iw, &sz_w);
    finish_work(&f_arg, &f_res, &f_iw, &f_w);  /* one workspace for both */
    if (f_arg > sz_arg) sz_arg = f_arg;
    if (f_res > sz_res) sz_res = f_res;
    if (f_iw > sz_iw) sz_iw = f_iw;
    if (f_w > sz_w) sz_w = f_w;
    s->nw = nw; s->ng = ng; s->max_iter = max_iter; s->step_tol = step_tol;
    s->ubw = ubw; s->lbw = lbw; s->ubg = ubg; s->lbg = lbg;
    s->quadprog = (cm_quadprog_t)quadprog; s->dual_init = (cm_dual_init_t)dual_init;
    s->settings = settings;
    s->arg = (const casadi_real **)calloc(sz_arg > 2 ? sz_arg : 2, sizeof(casadi_real *));
    s->res = (casadi_real **)calloc(sz_res > 1 ? sz_res : 1, sizeof(casadi_real *));
    s->iw = (casadi_int *)calloc(sz_iw > 0 ? sz_iw : 1, sizeof(casadi_int));
    s->wk = (casadi_real *)calloc(sz_w > 0 ? sz_w : 1, sizeof(casadi_real));
    s->out = (double *)calloc(n_out, sizeof(double));
    s->upper = (double *)calloc(m, sizeof(double));
    s->lower = (double *)calloc(m, sizeof(double));
    s->d = (double *)calloc(nw, sizeof(double));
    s->lam_new = (double *)calloc(m, sizeof(double));
    s->w_in = (double *)calloc(nw, sizeof(double));
    s->sense = (int *)calloc(m, sizeof(int));
    s->w_run = (double *)calloc(nw, sizeof(double));
    s->lam_run = (double *)calloc(m, sizeof(double));
    if (!s->arg || !s->res || !s->iw || !s->wk || !s->out || !s->upper || !s->lower || !s->d
            || !s->lam_new || !s->w_in || !s->sense || !s->w_run || !s->lam_run) {
        cavmerge_sqp_free(s);
        return 0;
    }
    return s;
}

/* the derivatives alone, into out (n_out values): for the tests */
CASADI_SYMBOL_EXPORT int cavmerge_sqp_derivs(void *handle, const double *w, const double *p, double *out) {
    cm_sqp *s = (cm_sqp *)handle;
    s->arg[0] = w; s->arg[1] = p; s->res[0] = out;
    return derivs(s->arg, s->res, s->iw, s->wk, 0);
}

/* the check at w: [v; g(v); cbf(v); violation] of the full NLP, into out */
CASADI_SYMBOL_EXPORT int cavmerge_sqp_finish(void *handle, const double *w, const double *p, double *out) {
    cm_sqp *s = (cm_sqp *)handle;
    s->arg[0] = w; s->arg[1] = p; s->res[0] = out;
    return finish(s->arg, s->res, s->iw, s->wk, 0);
}

/* `_CondensedSQP.run`: SQP from w (in place) and lam (daqp's order [bounds of w; rows], in
   place); p: the NLP's parameters. Returns a STATUS code; *iters: the iterations, *flag:
   daqp's exit flag of the last QP. */
CASADI_SYMBOL_EXPORT int cavmerge_sqp_run(void *handle, const double *p, double *w, double *lam,
        int *iters, int *flag) {
    cm_sqp *s = (cm_sqp *)handle;
    int nw = s->nw, ng = s->ng, m = nw + ng, k, i;
    double *H = s->out, *grad = s->out + nw * nw, *g = grad + nw, *J = g + ng;
    cm_DAQPProblem qp;
    cm_DAQPResult r;
    for (k = 1; k <= s->max_iter; ++k) {
        double step = 0.0;
        int finite = 1;
        memcpy(s->w_in, w, nw * sizeof(double));
        s->arg[0] = s->w_in; s->arg[1] = p; s->res[0] = s->out;
        if (derivs(s->arg, s->res, s->iw, s->wk, 0)) { *iters = k; *flag = 0; return 2; }
        for (i = 0; i < nw; ++i) { s->upper[i] = s->ubw[i] - w[i]; s->lower[i] = s->lbw[i] - w[i]; }
        for (i = 0; i < ng; ++i) { s->upper[nw + i] = s->ubg[i] - g[i]; s->lower[nw + i] = s->lbg[i] - g[i]; }
        /* what daqp.solve(H, grad, J, upper, lower, sense, dual_start=lam) hands daqp's C */
        qp.n = nw; qp.m = m; qp.ms = m - ng;
        qp.H = H; qp.f = grad; qp.A = J; qp.bupper = s->upper; qp.blower = s->lower;
        memset(s->sense, 0, m * sizeof(int));
        qp.sense = s->sense; qp.break_points = 0; qp.nh = 0; qp.problem_type = 0;
        memset(&r, 0, sizeof(r));
        r.x = s->d; r.lam = s->lam_new;
        s->dual_init(&qp, lam);
        s->quadprog(&r, &qp, s->settings);
        *flag = r.exitflag;
        if (r.exitflag != 1) { *iters = k; return r.exitflag == -1 ? 1 : 2; }
        memcpy(lam, s->lam_new, m * sizeof(double));
        for (i = 0; i < nw; ++i) {
            double a = fabs(s->d[i]);
            w[i] += s->d[i];
            if (!(a <= 1.79769313486231570815e308)) finite = 0;  /* NaN or inf */
            else if (a > step) step = a;
        }
        if (!finite) { *iters = k; return 3; }
        if (step <= s->step_tol) { *iters = k; return 0; }
    }
    *iters = s->max_iter;
    return 4;
}

CASADI_SYMBOL_EXPORT void cavmerge_sqp_setup(void *handle, int nv, int ngf, int n_check, int hard,
        const long long *iw_v, const long long *src_w, const long long *src_g, const long long *rows,
        int n_sl, const long long *islack, const double *rho_w, const double *Js_T, double verify_tol) {
    cm_sqp *s = (cm_sqp *)handle;
    s->nv = nv; s->ngf = ngf; s->n_check = n_check; s->hard = hard;
    s->iw_v = iw_v; s->src_w = src_w; s->src_g = src_g; s->rows = rows;
    s->n_sl = n_sl; s->islack = islack; s->rho_w = rho_w; s->Js_T = Js_T; s->verify_tol = verify_tol;
}

/* One problem's part of `MPC._solve_sqp`: the SQP from guess (v) at iw and the previous
   multipliers shifted (lam_g, lam_x; NULL: zeros), then on success the new multipliers
   scattered into new_g (ngf) and new_x (nv) (zeroed here), for the hard problem the slacks'
   bound multipliers z = rho_w + Js_T lam_rows (all >= 0, else 2: the slack problem is needed;
   new_x at the slacks = -z), and the check into check (n_check). Returns 0 accepted, 1 the SQP
   did not succeed (*st: its STATUS code), 2 slacks needed, 3 the check failed. */
CASADI_SYMBOL_EXPORT int cavmerge_sqp_solve(void *handle, const double *p, const double *guess,
        const double *lam_g, const double *lam_x, double *new_g, double *new_x, double *check,
        int *st, int *iters, int *flag) {
    cm_sqp *s = (cm_sqp *)handle;
    int nw = s->nw, ng = s->ng, i, j;
    double *w = s->w_run, *lam = s->lam_run, zmin = 0.0;
    for (i = 0; i < nw; ++i) w[i] = guess[s->iw_v[i]];
    if (lam_g && lam_x) {
        for (i = 0; i < nw; ++i) lam[i] = lam_x[s->src_w[i]];
        for (i = 0; i < ng; ++i) lam[nw + i] = lam_g[s->src_g[i]];
    } else {
        memset(lam, 0, (nw + ng) * sizeof(double));
    }
    *st = cavmerge_sqp_run(handle, p, w, lam, iters, flag);
    if (*st != 0) return 1;
    memset(new_g, 0, s->ngf * sizeof(double));
    memset(new_x, 0, s->nv * sizeof(double));
    for (i = 0; i < ng; ++i) new_g[s->rows[i]] = lam[nw + i];
    for (i = 0; i < nw; ++i) new_x[s->iw_v[i]] = lam[i];
    if (s->hard) {
        for (i = 0; i < s->n_sl; ++i) {
            double acc = 0.0, z;  /* Js_T is 0/1 with at most two ones a row: exact in any order */
            for (j = 0; j < ng; ++j) acc += s->Js_T[i * ng + j] * lam[nw + j];
            z = s->rho_w[i] + acc;
            if (i == 0 || z < zmin) zmin = z;
            new_x[s->islack[i]] = -z;
        }
        if (s->n_sl > 0 && zmin < 0.0) return 2;
    }
    s->arg[0] = w; s->arg[1] = p; s->res[0] = check;
    if (finish(s->arg, s->res, s->iw, s->wk, 0)) return 3;
    for (i = 0; i < s->nv + s->ngf; ++i)
        if (!isfinite(check[i])) return 3;
    return check[s->n_check - 1] <= s->verify_tol ? 0 : 3;
}
"""


def _daqp() -> tuple[ctypes.CDLL, str] | None:
    """daqp's extension module loaded as a C library (its C entry points), or None."""
    import ctypes

    try:
        from importlib.metadata import version

        import daqp

        ver = version("daqp")
    except Exception:  # no daqp, or no metadata: the Python loop
        return None
    if ver not in DAQP_VERSIONS:
        log.info("daqp %s is not one the SQP kernel declares (%s): Python loop", ver, DAQP_VERSIONS)
        return None
    try:
        lib = ctypes.CDLL(str(daqp.__file__))
        for name in ("daqp_quadprog", "daqp_dual_init_active", "daqp_default_settings"):
            getattr(lib, name)
    except (OSError, AttributeError) as exc:
        log.warning("daqp's C entry points not found (%s): Python loop", exc)
        return None
    return lib, ver


def source(derivs: ca.Function, finish: ca.Function) -> str:
    """The kernel's C source: the SQP's derivatives and its check (SX Functions named
    ``derivs`` and ``finish``) generated by CasADi, then the loop."""
    import casadi as ca

    for f, name in ((derivs, "derivs"), (finish, "finish")):
        if f.name() != name:
            raise ValueError(f"the SQP kernel's {name} must be a Function named {name!r}, not {f.name()!r}")
    cg = ca.CodeGenerator("cavmerge_sqp.c", {"with_header": False})
    cg.add(derivs)
    cg.add(finish)
    return cg.dump() + LOOP_SOURCE


def _build(
    code: str | Callable[[], str], daqp_version: str, source_id: str | None = None
) -> ctypes.CDLL | None:
    """The kernel of ``code`` (or of what ``source_id`` names, ``code`` writing it when called)
    from the cache, or built now; None where it cannot be had."""
    from cavmerge.control import c_build

    return c_build.build("sqp", code, FLAGS, _load, "the SQP kernel", key=daqp_version, source_id=source_id)


def source_id(derivs: ca.Function, finish: ca.Function) -> str:
    """What determines `source`'s text: the two Functions (serialised), the loop and CasADi's
    version (its code generator), as a digest."""
    import hashlib

    import casadi as ca

    h = hashlib.sha256()
    for part in (derivs.serialize(), finish.serialize(), LOOP_SOURCE, ca.__version__):
        h.update(part.encode())
        h.update(b"|")
    return h.hexdigest()


def _load(path: Path) -> ctypes.CDLL | None:
    import ctypes

    try:
        lib = ctypes.CDLL(str(path))
    except OSError as exc:
        log.warning("could not load the SQP kernel %s (%s)", path, exc)
        return None
    d, i, p = ctypes.c_double, ctypes.c_int, ctypes.c_void_p
    lib.cavmerge_sqp_new.argtypes = [i, i, i, d, p, p, p, p, p, p, p]
    lib.cavmerge_sqp_new.restype = p
    lib.cavmerge_sqp_run.argtypes = [p, p, p, p, p, p]
    lib.cavmerge_sqp_run.restype = i
    lib.cavmerge_sqp_setup.argtypes = [p, i, i, i, i, p, p, p, p, i, p, p, p, d]
    lib.cavmerge_sqp_setup.restype = None
    lib.cavmerge_sqp_solve.argtypes = [p] * 11
    lib.cavmerge_sqp_solve.restype = i
    lib.cavmerge_sqp_free.argtypes = [p]
    lib.cavmerge_sqp_free.restype = None
    lib.cavmerge_sqp_derivs.argtypes = [p, p, p, p]
    lib.cavmerge_sqp_derivs.restype = i
    lib.cavmerge_sqp_finish.argtypes = [p, p, p, p]
    lib.cavmerge_sqp_finish.restype = i
    return lib


class SQPKernel:
    """One SQP problem's compiled loop: ``run(w, lam, p)`` as `mpc._CondensedSQP.run` returns it.

    Holds the bound vectors and daqp's settings it points to (alive as long as it is)."""

    def __init__(
        self, lib: ctypes.CDLL, daqp_lib: ctypes.CDLL, nw: int, ng: int, max_iter: int, step_tol: float,
        bounds: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray], n_finish: int,
    ) -> None:  # fmt: skip
        import ctypes

        self._lib = lib
        self._run = lib.cavmerge_sqp_run  # (attributes: a benchmark may wrap them)
        self._finish = lib.cavmerge_sqp_finish
        self._n_finish = n_finish
        self.nw, self.ng, self.max_iter = nw, ng, max_iter
        self._bounds = tuple(np.ascontiguousarray(b, dtype=float) for b in bounds)  # ubw, lbw, ubg, lbg
        self._settings = ctypes.create_string_buffer(512)  # > sizeof(DAQPSettings), filled by daqp
        daqp_lib.daqp_default_settings(self._settings)
        self._handle = lib.cavmerge_sqp_new(
            nw, ng, max_iter, float(step_tol), *(b.ctypes.data for b in self._bounds),
            ctypes.cast(daqp_lib.daqp_quadprog, ctypes.c_void_p).value,
            ctypes.cast(daqp_lib.daqp_dual_init_active, ctypes.c_void_p).value,
            ctypes.addressof(self._settings),
        )  # fmt: skip
        if not self._handle:
            raise MemoryError("the SQP kernel could not allocate its workspace")
        self._p = np.zeros(0)
        self._iters = ctypes.c_int(0)
        self._flag = ctypes.c_int(0)
        self._st = ctypes.c_int(0)
        self._iters_ref, self._flag_ref = ctypes.byref(self._iters), ctypes.byref(self._flag)
        self._st_ref = ctypes.byref(self._st)
        self._solve = lib.cavmerge_sqp_solve
        self._buf: tuple[tuple[np.ndarray, ...], tuple[int, ...]] | None = None  # `_buffers`

    def setup(
        self, nv: int, ngf: int, iw: np.ndarray, src_w: np.ndarray, src_g: np.ndarray, rows: np.ndarray,
        verify_tol: float, slacks: tuple[np.ndarray, np.ndarray, np.ndarray] | None,
    ) -> None:  # fmt: skip
        """The data `solve` needs: the NLP's sizes (``nv`` variables, ``ngf`` constraints), the
        variables' places ``iw`` in v, their multipliers' sources in the previous (lam_x, lam_g)
        (``src_w``, ``src_g``), the inequality rows, the check's tolerance, and for the hard
        problem ``(islack, rho_w, Js_T)`` (`mpc._CondensedSQP`)."""
        i64 = [np.ascontiguousarray(a, dtype=np.int64) for a in (iw, src_w, src_g, rows)]
        if slacks is not None:
            islack = np.ascontiguousarray(slacks[0], dtype=np.int64)
            rho_w, Js_T = (np.ascontiguousarray(a, dtype=float) for a in slacks[1:])
            if Js_T.shape != (islack.size, self.ng) or rho_w.shape != (islack.size,):
                raise ValueError("the SQP kernel's slack data do not match its rows")
        else:
            islack, rho_w, Js_T = np.zeros(0, dtype=np.int64), np.zeros(0), np.zeros(0)
        self._setup = (*i64, islack, rho_w, Js_T)  # kept alive: the C side points into them
        self._nv, self._ngf = nv, ngf
        self._buf = None
        self._lib.cavmerge_sqp_setup(
            self._handle, nv, ngf, self._n_finish, int(slacks is not None),
            *(a.ctypes.data for a in i64), islack.size, islack.ctypes.data, rho_w.ctypes.data,
            Js_T.ctypes.data, float(verify_tol),
        )  # fmt: skip

    def solve(
        self, guess: np.ndarray, p: np.ndarray, lam: tuple[np.ndarray, np.ndarray] | None
    ) -> tuple[int, str, int, np.ndarray, np.ndarray, np.ndarray]:
        """One problem's part of `MPC._solve_sqp` (after `setup`): ``(verdict, SQP status,
        iterations, new lam_g, new lam_x, check)``; verdict 0 accepted, 1 the SQP did not
        succeed (its status says how), 2 the hard problem needs the slacks, 3 the check failed.
        ``lam``: the previous solution's (lam_g, lam_x), or None (zeros)."""
        buf = self._buf
        if buf is None or buf[0][0].size != p.size:
            buf = self._buf = self._buffers(p.size)
        (p_in, g_in, lg_in, lx_in, new_g, new_x, check), addr = buf
        # into buffers whose addresses are known: an array's ``.ctypes.data`` costs ~3 us
        p_in[:] = p
        g_in[:] = guess
        a_lg = a_lx = None
        if lam is not None:
            lg_in[:], lx_in[:] = lam
            a_lg, a_lx = addr[2], addr[3]
        verdict = self._solve(
            self._handle, addr[0], addr[1], a_lg, a_lx, addr[4], addr[5], addr[6],
            self._st_ref, self._iters_ref, self._flag_ref,
        )  # fmt: skip
        status = STATUS[self._st.value]
        if self._st.value == 2:
            status = f"qp_failed({self._flag.value})"
        return verdict, status, self._iters.value, new_g.copy(), new_x.copy(), check.copy()

    def _buffers(self, n_p: int) -> tuple[tuple[np.ndarray, ...], tuple[int, ...]]:
        """`solve`'s arrays (p, guess, lam_g, lam_x in; new lam_g, new lam_x, check out) and
        their addresses, for ``n_p`` parameters (after `setup`)."""
        sizes = (n_p, self._nv, self._ngf, self._nv, self._ngf, self._nv, self._n_finish)
        arrays = tuple(np.zeros(n) for n in sizes)
        return arrays, tuple(a.ctypes.data for a in arrays)

    def __del__(self) -> None:
        handle, self._handle = getattr(self, "_handle", None), None
        if handle:
            self._lib.cavmerge_sqp_free(handle)

    def derivs(self, w: np.ndarray, p: np.ndarray) -> np.ndarray:
        """The compiled derivatives ``[vec H; grad; g; vec J^T]`` at ``w`` (for the tests)."""
        nw, ng = self.nw, self.ng
        out = np.zeros(nw * nw + nw + ng + ng * nw)
        w, p = np.ascontiguousarray(w, dtype=float), np.ascontiguousarray(p, dtype=float)
        if self._lib.cavmerge_sqp_derivs(self._handle, w.ctypes.data, p.ctypes.data, out.ctypes.data) != 0:
            raise RuntimeError("the SQP kernel's derivatives failed")
        return out

    def finish(self, w: np.ndarray, p: np.ndarray) -> np.ndarray:
        """The compiled check at ``w``: ``[v; g(v); cbf(v); violation]`` (a fresh array)."""
        out = np.empty(self._n_finish)
        w, p = np.ascontiguousarray(w, dtype=float), np.ascontiguousarray(p, dtype=float)
        if self._finish(self._handle, w.ctypes.data, p.ctypes.data, out.ctypes.data) != 0:
            out[:] = np.nan  # (an SX Function returns 0: not reached)
        return out

    def run(self, w: np.ndarray, lam: np.ndarray, p: np.ndarray) -> tuple[str, np.ndarray, np.ndarray, int]:
        """``(status, w, lam, iterations)`` of the SQP from ``w`` and ``lam`` (fresh arrays)."""
        w = np.array(w, dtype=float)  # copies: the loop updates them in place
        lam = np.array(lam, dtype=float)
        p = np.ascontiguousarray(p, dtype=float)
        code = self._run(
            self._handle, p.ctypes.data, w.ctypes.data, lam.ctypes.data, self._iters_ref, self._flag_ref
        )
        status = STATUS[code]
        if code == 2:
            status = f"qp_failed({self._flag.value})"
        return status, w, lam, self._iters.value


def kernel_for(
    derivs: ca.Function, finish: ca.Function, nw: int, ng: int, max_iter: int, step_tol: float,
    bounds: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
) -> SQPKernel | None:  # fmt: skip
    """The compiled loop of the SQP whose derivatives are ``derivs`` (``(w, p) -> [vec H; grad;
    g; vec J^T]``) and whose check is ``finish`` (``(w, p) -> [v; g; cbf; violation]``), or None
    (off, no compiler, another daqp, a failed build): then the Python loop."""
    if os.environ.get("CAVMERGE_SQP_KERNEL", "1") == "0":
        return None
    found = _daqp()
    if found is None:
        return None
    daqp_lib, ver = found
    lib = _build(lambda: source(derivs, finish), ver, source_id(derivs, finish))
    if lib is None:
        return None
    return SQPKernel(lib, daqp_lib, nw, ng, max_iter, step_tol, bounds, finish.numel_out(0))
