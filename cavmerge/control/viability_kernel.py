"""The braking-viability check (`entry.braking_viable_many`) compiled: the same verdicts, no NumPy calls.

The safety filter asks for a viability verdict for every CAV at every step (and a bisection's
64 at once where the MPC's input fails): each a few dozen NumPy calls on ~100 samples, so
their overhead, not the arithmetic, was a third of a paper run's wall time (issue 28). This
module holds the same check in C: per row, the samples ``j * VIABILITY_SAMPLE_S`` for ``j <
ceil(t_stop / VIABILITY_SAMPLE_S)`` and ``t_stop`` (what ``np.arange`` gives), every value by
the same IEEE double operations in the same order as the NumPy expressions of `entry` (C's
``+ - * /`` and comparisons are NumPy's element by element; compiled with
``-ffp-contract=off``, so no fused multiply-add changes a rounding), and a row's verdict the
moment one sample fails. So each verdict is the NumPy check's, bit for bit in every value it
compares (``tests/control/test_viability_batch.py`` checks it against the NumPy path and
the scalar reference).

Built once per machine with the C compiler CasADi's JIT uses (``gcc`` / ``cc``), cached beside
the JIT cache (``$CAVMERGE_CACHE_DIR/kernels`` or ``~/.cache/cavmerge/kernels``, keyed by the
source and the flags), loaded with ctypes. Without a compiler, when the build fails, or with
``CAVMERGE_VIABILITY_KERNEL=0``, `viable_rows` returns None and the NumPy path decides. Inputs
that are not all finite go to the NumPy path too (its minimum / maximum propagate NaN, C's
comparisons do not).
"""

from __future__ import annotations

import logging
import math
import os
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import numpy as np

if TYPE_CHECKING:  # the build's and the loader's modules are imported at the first check
    import ctypes

    from cavmerge.control.barriers import BarrierParams


class Braking(Protocol):
    """What the kernel reads of an `entry.Braking` (named here: `entry` imports this module)."""

    pos_m: float
    v_mps: float
    decel_mps2: float
    hold_mps2: float | None


log = logging.getLogger(__name__)

FLAGS = ("-O2", "-ffp-contract=off", "-fno-fast-math", "-shared", "-fPIC")

SOURCE = r"""
#include <math.h>

/* np.minimum / np.maximum of two finite doubles */
static double mn(double a, double b) { return a < b ? a : b; }
static double mx(double a, double b) { return a > b ? a : b; }

/* a motion of entry._hold_then_brake / entry._motion: hold `hold` from v0 until t_hold, then
   brake at dec; lim = v1 / dec (computed once: the same double at every sample) */
typedef struct { double v0, hold, t_hold, v1, dec, lim; int braking; } motion_t;

static double dist_at(const motion_t *m, double t) {
    if (m->braking) { /* entry._motion without a hold: tb = min(t, v / dec) */
        double tb = mn(t, m->lim);
        return m->v0 * tb - 0.5 * m->dec * tb * tb;
    }
    double th = mn(t, m->t_hold);
    double tb = mn(mx(t - m->t_hold, 0.0), m->lim);
    return m->v0 * th + 0.5 * m->hold * th * th + m->v1 * tb - 0.5 * m->dec * tb * tb;
}
static double speed_at(const motion_t *m, double t) {
    double th = mn(t, m->t_hold);
    double tb = mn(mx(t - m->t_hold, 0.0), m->lim);
    return t < m->t_hold ? m->v0 + m->hold * th : mx(m->v1 - m->dec * tb, 0.0);
}
static motion_t holding(double v0, double hold, double travel, double dec) {
    motion_t m;
    m.v0 = v0; m.hold = hold; m.dec = dec; m.braking = 0;
    m.t_hold = travel;
    if (hold < 0 && v0 + hold * m.t_hold < 0) m.t_hold = v0 / -hold;
    m.v1 = v0 + hold * m.t_hold;
    m.lim = m.v1 / dec;
    return m;
}
/* a neighbour nb = (pos, v, decel, hold, has_hold) */
static motion_t neighbour(const double *nb, double travel) {
    if (nb[4] != 0.0 && travel > 0) return holding(nb[1], nb[3], travel, nb[2]);
    motion_t m;
    m.v0 = nb[1]; m.hold = 0.0; m.t_hold = 0.0; m.v1 = nb[1]; m.dec = nb[2]; m.braking = 1;
    m.lim = nb[1] / nb[2];
    return m;
}

typedef struct {
    double s, L, dec, travel, ic_rear, a2, phi, delta, margin, tol, step, v0, t_nb;
    int has_ip, n_nb;
    const double *nb;
    motion_t ms[64];
} check_t;

/* one sample: 1 if it breaks a barrier */
static int sample_bad(const check_t *c, const motion_t *ego, double t) {
    double travelled = dist_at(ego, t), v = speed_at(ego, t);
    int i = 0;
    if (c->has_ip) {
        double gap = c->nb[0] + dist_at(&c->ms[0], t) - (c->s + travelled) - c->margin;
        if (gap < 0 || gap * gap / c->a2 - v * v < -c->tol) return 1;
        i = 1;
    }
    double d = c->L - (c->s + travelled);
    for (; i < c->n_nb; i++) {
        double d_c = c->nb[5 * i] - dist_at(&c->ms[i], t);
        if (d > 0) {
            double b = d - d_c - c->phi * (c->L - d) / c->L * v - c->delta - c->margin;
            if (b < -c->tol) return 1;
        } else {
            double gap = (d - d_c) - c->ic_rear - c->margin;
            if (gap < 0 || gap * gap / c->a2 - v * v < -c->tol) return 1;
        }
    }
    return 0;
}

/* the verdict of one acceleration held over travel: its samples j * step, j < ceil(t_stop / step)
   (np.arange's), and t_stop */
static int row_viable(const check_t *c, double hold) {
    motion_t ego = holding(c->v0, hold, c->travel, c->dec);
    double t_stop = mx(c->travel + mx(c->v0 + mx(hold, 0.0) * c->travel, 0.0) / c->dec, c->t_nb);
    double n = ceil(t_stop / c->step);
    for (long j = 0; j < (long)n; j++)
        if (sample_bad(c, &ego, 0.0 + (double)j * c->step)) return 0;
    return !sample_bad(c, &ego, t_stop);
}

static int setup(check_t *c, double s, double v0, double L, double dec, const double *bp, double travel,
                 double ic_rear, int has_ip, int n_nb, const double *nb) {
    if (n_nb > 64) return -1;
    c->s = s; c->v0 = v0; c->L = L; c->dec = dec; c->travel = travel; c->ic_rear = ic_rear;
    c->a2 = bp[0]; c->phi = bp[1]; c->delta = bp[2]; c->margin = bp[3]; c->tol = bp[4]; c->step = bp[5];
    c->has_ip = has_ip; c->n_nb = n_nb; c->nb = nb;
    c->t_nb = -INFINITY;
    for (int i = 0; i < n_nb; i++) {
        c->ms[i] = neighbour(nb + 5 * i, travel);
        c->t_nb = mx(c->t_nb, travel + nb[5 * i + 1] / nb[5 * i + 2] + 1.0);
    }
    return 0;
}

/* lo if lo is not viable, else `bisections` halvings of [lo, hi], each keeping the upper half when
   its midpoint 0.5 * (a + b) is viable */
static double bisect_rows(const check_t *c, double lo, double hi, int bisections) {
    if (!row_viable(c, lo)) return lo;
    for (int i = 0; i < bisections; i++) {
        double mid = 0.5 * (lo + hi);
        if (row_viable(c, mid)) lo = mid; else hi = mid;
    }
    return lo;
}

/* entry.braking_viable_many: out[r] = 1 if acceleration acc[r] is viable. bp = (ellipse a2, phi_r,
   delta, margin, tol, sample step); nb: n_nb rows of 5 (i_p first if has_ip, then i_c's) */
int cavmerge_viable(int k, const double *acc, double s, double v0, double L, double dec, const double *bp,
                    double travel, double ic_rear, int has_ip, int n_nb, const double *nb,
                    unsigned char *out) {
    check_t c;
    if (setup(&c, s, v0, L, dec, bp, travel, ic_rear, has_ip, n_nb, nb)) return -1;
    for (int r = 0; r < k; r++) out[r] = (unsigned char)row_viable(&c, acc[r]);
    return 0;
}

/* entry.bisect_viable: lo if lo is not viable, else `bisections` halvings of [lo, hi], each keeping
   the upper half when its midpoint 0.5 * (a + b) is viable; the result in *res */
int cavmerge_bisect(double lo, double hi, int bisections, double s, double v0, double L, double dec,
                    const double *bp, double travel, double ic_rear, int has_ip, int n_nb,
                    const double *nb, double *res) {
    check_t c;
    if (setup(&c, s, v0, L, dec, bp, travel, ic_rear, has_ip, n_nb, nb)) return -1;
    *res = bisect_rows(&c, lo, hi, bisections);
    return 0;
}

/* the safety filter's question in one call: *viable = whether a0 is viable; when it is not, *res =
   cavmerge_bisect(lo, a0, bisections) on the same neighbours (else *res = a0) */
int cavmerge_filter(double a0, double lo, int bisections, double s, double v0, double L, double dec,
                    const double *bp, double travel, double ic_rear, int has_ip, int n_nb,
                    const double *nb, unsigned char *viable, double *res) {
    check_t c;
    if (setup(&c, s, v0, L, dec, bp, travel, ic_rear, has_ip, n_nb, nb)) return -1;
    *viable = (unsigned char)row_viable(&c, a0);
    *res = *viable ? a0 : bisect_rows(&c, lo, a0, bisections);
    return 0;
}
"""

_lib: ctypes.CDLL | bool | None = False  # False: not tried yet; None: unavailable


def _build() -> ctypes.CDLL | None:
    """The compiled kernel, from the cache or built now; None where it cannot be had."""
    from cavmerge.control import c_build

    return c_build.build("viability", SOURCE, FLAGS, _load, "the viability kernel")


def _load(path: Path) -> ctypes.CDLL | None:
    import ctypes

    try:
        lib = ctypes.CDLL(str(path))
    except OSError as exc:
        log.warning("could not load the viability kernel %s (%s)", path, exc)
        return None
    d, i, p = ctypes.c_double, ctypes.c_int, ctypes.c_void_p
    common = [d, d, d, d, p, d, d, i, i, p]  # s, v0, L, decel, bp, travel, ic_rear, has_ip, n_nb, nb
    lib.cavmerge_viable.argtypes = [i, p, *common, p]
    lib.cavmerge_bisect.argtypes = [d, d, i, *common, p]
    lib.cavmerge_filter.argtypes = [d, d, i, *common, p, p]
    lib.cavmerge_viable.restype = lib.cavmerge_bisect.restype = lib.cavmerge_filter.restype = i
    return lib


def kernel() -> ctypes.CDLL | None:
    """The loaded kernel (built at the first call of the process), or None."""
    global _lib
    if _lib is False:
        _lib = None if os.environ.get("CAVMERGE_VIABILITY_KERNEL", "1") == "0" else _build()
    return _lib  # type: ignore[return-value]


@lru_cache(maxsize=16)
def _barrier_row(
    barrier: BarrierParams, margin_m: float, tol: float, sample_s: float
) -> tuple[np.ndarray, int]:
    """The kernel's constants (and their address: the array lives in this cache)."""
    bp = np.array([barrier.ellipse_a2_s2, barrier.phi_r_s, barrier.delta_m, margin_m, tol, sample_s])
    return bp, bp.ctypes.data


def _arguments(
    s_m: float, v_mps: float, length_m: float, decel_mps2: float, barrier: BarrierParams,
    ip: Braking | None, ics: tuple[Braking, ...], travel_s: float, ic_rear_m: float,
    constants: tuple[float, float, float],
) -> tuple | None:  # fmt: skip
    """The kernel's common arguments (and the arrays they point into, kept alive), or None when
    the NumPy path must decide (more than 64 neighbours, a non-finite input: its sum is not
    finite, which an overflow would also give, only sending a check to the NumPy path)."""
    nbs = ((ip,) if ip is not None else ()) + tuple(ics)
    if len(nbs) > 64:
        return None
    flat = [
        x
        for n in nbs
        for x in (n.pos_m, n.v_mps, n.decel_mps2, n.hold_mps2 or 0.0, float(n.hold_mps2 is not None))
    ]
    if not math.isfinite(sum(flat) + s_m + v_mps + length_m + decel_mps2 + travel_s + ic_rear_m):
        return None
    nb, nb_address = _scratch()[0]
    nb[: len(flat)] = flat  # a buffer whose address is known (an array's ``.ctypes.data``: ~3 us)
    bp, bp_address = _barrier_row(barrier, *constants)
    args = (s_m, v_mps, length_m, decel_mps2, bp_address, travel_s, ic_rear_m, ip is not None, len(nbs))
    return (*args, nb_address), (nb, bp)


@lru_cache(maxsize=1)
def _scratch() -> tuple[tuple[np.ndarray, int], tuple[np.ndarray, int], tuple[np.ndarray, int]]:
    """The one-call buffers and their addresses: the neighbours' rows (64 x 5), one
    acceleration or result (a double), one verdict (a byte). One process, one thread at a
    time: each call fills them before its C call and reads them right after it."""
    arrays = (np.zeros(64 * 5), np.zeros(1), np.zeros(1, dtype=np.uint8))
    return tuple((a, a.ctypes.data) for a in arrays)  # type: ignore[return-value]


def _ready(
    finite: bool, s_m: float, v_mps: float, length_m: float, decel_mps2: float, barrier: BarrierParams,
    ip: Braking | None, ics: tuple[Braking, ...], travel_s: float, ic_rear_m: float,
    constants: tuple[float, float, float],
) -> tuple[ctypes.CDLL, tuple] | None:  # fmt: skip
    """(the kernel, its common arguments `_arguments`) for a call whose own inputs are
    ``finite``, or None: no kernel, a non-finite input, more than 64 neighbours."""
    lib = kernel()
    if lib is None or not finite:
        return None
    packed = _arguments(s_m, v_mps, length_m, decel_mps2, barrier, ip, ics, travel_s, ic_rear_m, constants)
    return None if packed is None else (lib, packed)


def viable_rows(
    s_m: float, v_mps: float, length_m: float, decel_mps2: float, barrier: BarrierParams,
    ip: Braking | None, ics: tuple[Braking, ...], travel_s: float, accels: np.ndarray,
    ic_rear_m: float, constants: tuple[float, float, float],
) -> np.ndarray | None:  # fmt: skip
    """`entry.braking_viable_many`'s verdicts (k,) from the kernel, or None (no kernel, a
    non-finite input, more than 64 neighbours): then the NumPy path decides. ``constants``:
    (margin [m], tolerance, sample spacing [s]) of the check."""
    acc = np.ascontiguousarray(accels, dtype=float)
    ready = _ready(bool(np.isfinite(acc).all()), s_m, v_mps, length_m, decel_mps2, barrier, ip, ics,
                   travel_s, ic_rear_m, constants)  # fmt: skip
    if ready is None:
        return None
    lib, packed = ready
    out = np.zeros(acc.size, dtype=np.uint8)
    if lib.cavmerge_viable(acc.size, acc.ctypes.data, *packed[0], out.ctypes.data) != 0:
        return None
    return out.view(bool)


def viable_one(
    s_m: float, v_mps: float, length_m: float, decel_mps2: float, barrier: BarrierParams,
    ip: Braking | None, ics: tuple[Braking, ...], travel_s: float, accel: float,
    ic_rear_m: float, constants: tuple[float, float, float],
) -> bool | None:  # fmt: skip
    """`viable_rows` for the one acceleration ``accel`` (the safety filter's first question,
    without the arrays of a batch): its verdict, or None (as `viable_rows`)."""
    ready = _ready(math.isfinite(accel), s_m, v_mps, length_m, decel_mps2, barrier, ip, ics, travel_s,
                   ic_rear_m, constants)  # fmt: skip
    if ready is None:
        return None
    lib, packed = ready
    _, (acc, acc_address), (out, out_address) = _scratch()
    acc[0] = accel
    if lib.cavmerge_viable(1, acc_address, *packed[0], out_address) != 0:
        return None
    return bool(out[0])


def bisect(
    s_m: float, v_mps: float, length_m: float, decel_mps2: float, barrier: BarrierParams,
    ip: Braking | None, ics: tuple[Braking, ...], travel_s: float, lo: float, hi: float,
    bisections: int, ic_rear_m: float, constants: tuple[float, float, float],
) -> float | None:  # fmt: skip
    """`entry.bisect_viable`'s result from the kernel (the sequential bisection: ``bisections + 1``
    rows checked, not the whole tree), or None (as `viable_rows`)."""
    ready = _ready(math.isfinite(lo) and math.isfinite(hi), s_m, v_mps, length_m, decel_mps2, barrier,
                   ip, ics, travel_s, ic_rear_m, constants)  # fmt: skip
    if ready is None:
        return None
    lib, packed = ready
    res, res_address = _scratch()[1]
    if lib.cavmerge_bisect(lo, hi, bisections, *packed[0], res_address) != 0:
        return None
    return float(res[0])


def filter_accel(
    s_m: float, v_mps: float, length_m: float, decel_mps2: float, barrier: BarrierParams,
    ip: Braking | None, ics: tuple[Braking, ...], travel_s: float, accel: float, lo: float,
    bisections: int, ic_rear_m: float, constants: tuple[float, float, float],
) -> tuple[bool, float] | None:  # fmt: skip
    """`viable_one` for ``accel`` and, when it is not viable, `bisect` from ``lo`` to it, in one
    call: ``(viable, the bisection's result, or accel when viable)``, or None (as `viable_rows`)."""
    ready = _ready(math.isfinite(accel) and math.isfinite(lo), s_m, v_mps, length_m, decel_mps2, barrier,
                   ip, ics, travel_s, ic_rear_m, constants)  # fmt: skip
    if ready is None:
        return None
    lib, packed = ready
    _, (res, res_address), (out, out_address) = _scratch()
    if lib.cavmerge_filter(accel, lo, bisections, *packed[0], out_address, res_address) != 0:
        return None
    return bool(out[0]), float(res[0])
