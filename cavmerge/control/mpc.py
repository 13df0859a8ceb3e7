"""The MPC-CBF (SPEC §5, paper eq. MPC-CBF), built once per process and solved fast.

Formulation (horizon N, step dt; stage h = 0..N-1):

* variables, stage-wise ``[x_0, w_0, x_1, w_1, ..., x_N]`` with
  ``w_h = (a, phi, e_v, e_psi, s_rear, s_merge, s_left, s_right, s_vmin, s_vmax)``;
* dynamics ``x_{h+1} = RK4(x_h, u_h)`` (the model of `dynamics`), ``x_0`` = measured;
* safety, every stage: ``zeta_j(x_h, u_h) + s_j,h >= 0`` for the rear-end CBF, the
  merge CBF, the left/right boundary HOCBFs (relative degree 2) and the two speed
  CBFs, against the neighbours' predicted states at stage h;
* the barriers themselves, ``b_j(x_h) + s_j,h >= 0`` on the predicted states of stages
  1..N-1 (rear-end, merge, boundaries; sharing the CBF slacks), each only while it holds
  at ``x_0`` (``state_barriers = "inside"``, the default; ``"always"``: at every stage);
* CLFs (soft): ``Vdot + c V <= e`` for speed and heading;
* cost ``sum_h w_a a^2 + w_phi phi^2 + w_ev e_v^2 + w_epsi e_psi^2 + w_lat offset^2
  + rho * sum_j s_j,h`` (+ ``1e-2 rho s^2`` for conditioning).

The slacks ``s >= 0`` make an *exact* L1 penalty: with ``rho`` above the constraints'
multipliers the solution equals the hard-constrained one whenever that exists, and
otherwise is the least-violation solution. A (vehicle, step) is **infeasible** when
the hard problem has no solution: some slack exceeds ``slack_tol`` (the constraints
responsible are named in `MPCResult.violated`), or the solver did not converge to a
point that passes our own check (finite, dynamics residual and bound violations
<= ``verify_tol``). The benchmark ``benchmarks/mpc_solve.py`` counts how often this
verdict differs from a hard-constrained reference IPOPT solve.

Everything that changes between solves -- θ, ``x_0``, the ego's road, the neighbours'
predictions and the boundary primitives of each stage (`geometry.Segment`) -- is a
CasADi parameter. A neighbour that is absent, or the merge constraint once the ego
has passed MP, is switched off exactly: a 0/1 parameter multiplies that CBF's
expression, so its row becomes ``0 + s >= 0`` -- met by the slack's own bound at
``s = 0`` and without any influence on the other variables (no far-away dummy vehicle,
and no free row, which fatrop handles badly).

Solvers: ``sqp`` (the default since 2026-12-18, below), ``fatrop``
(structure-exploiting interior point; the default before) or ``ipopt``; if fatrop or
IPOPT as the primary solver fails, the other one retries from a cold start before the
step is declared a solver failure. Measured on 300 closed-loop steps (benchmark scenario),
fatrop with ``tol_acceptable = 1e-3`` converged in 296 and agreed with IPOPT's
verdict in all of them; it may end in a different local minimum than IPOPT (both
pass the check above). JIT compilation (``-O3``, ~7 s once per process) is used when
a C compiler is present.

``sqp`` (the default): a Gauss-Newton SQP on the condensed problem (`_CondensedSQP`, dense
QPs by daqp), warm-started from the shifted plan and its multipliers, first without
the slacks (accepted only where the slacks' multipliers certify that it is also the
exact-penalty problem's point), else with them; a solution is accepted only when the
SQP converged and it passes the same own check. Otherwise fatrop solves the step as
the ``fatrop`` path would (warm), then IPOPT (cold). docs/control.md has the numbers.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Hashable, Sequence
from dataclasses import dataclass, field, replace
from functools import lru_cache
from typing import TYPE_CHECKING, Literal, get_args

from cavmerge.control import barriers as bf
from cavmerge.control import solver_cache
from cavmerge.control.dynamics import NU, NX, VehicleLimits, drift_and_input_matrix, rk4_step
from cavmerge.control.geometry import MergeGeometry, RoadName, Segment
from cavmerge.control.params import STAGE, Layout, problem_layout
from cavmerge.control.prediction import MergeNeighbour
from cavmerge.control.theta import Theta
from cavmerge.errors import ConfigError
from cavmerge.lazy import lazy_module

if TYPE_CHECKING:
    import casadi as ca
    import numpy as np

    from cavmerge.control import sqp_kernel
else:
    ca = lazy_module("casadi")  # loaded at first use: `cavmerge check` never needs it
    np = lazy_module("numpy")  # (and numpy: check's config is made of these dataclasses)

log = logging.getLogger(__name__)

SAFETY = ("rear", "merge", "left", "right", "v_min", "v_max")
NS = len(SAFETY)
NE = 2  # CLF relaxations (e_v, e_psi)
NW = NU + NE + NS  # per-stage "input" block
NPS = STAGE.size  # per-stage parameters (named in `params.STAGE`)
# the stage fields' indices, looked up once (`MPC.parameters` writes them for every stage of every solve)
_IP, _REAR_ON, _D_C, _V_C, _MERGE_ON, _LEFT, _RIGHT, _SEG_LINE, _SEG_R = (
    STAGE[n] for n in ("ip", "rear_on", "d_c", "v_c", "merge_on", "left", "right", "seg_line", "seg_r")
)
_SEG_FIELDS = slice(_LEFT.start, _SEG_R + 1)  # left, right, seg_line, seg_r: consecutive in STAGE
assert (_RIGHT.start, _SEG_LINE, _SEG_R) == (_LEFT.stop, _RIGHT.stop, _SEG_LINE + 1)
Fallback = Literal["least_violation", "shifted_previous", "brake"]  # configurable; "creep" is automatic
FALLBACKS: tuple[str, ...] = get_args(Fallback)
SolverName = Literal["fatrop", "ipopt", "sqp"]
SOLVERS: tuple[str, ...] = get_args(SolverName)
HORIZON_MAX = 50  # stages (the NLP grows with N; beyond this a scenario is a typo)


@dataclass(frozen=True)
class MPCSettings:
    """Settings of the MPC-CBF (structural ones fix the NLP; the rest are per solve).

    The defaults and ranges of the scenario's ``[mpc]`` table (`config.MPCConfig` is made
    from this class); the solver internals (`config.MPC_INTERNAL`) are not scenario keys."""

    horizon: int = 5  # N
    dt_s: float = 0.2  # [s] Δ
    solver: SolverName = "sqp"
    slack_weight: float = 1e6  # ρ, exact-penalty weight per unit of CBF violation
    slack_tol: float = 1e-3  # a slack above this marks the step infeasible
    boundary_slack_factor: float = 100.0  # boundary slacks cost this many times more
    verify_tol: float = 1e-4  # own check of the solution: max residual / bound violation
    max_iter: int = 200  # IPOPT iteration cap
    fatrop_max_iter: int = 60  # fatrop iteration cap (IPOPT retries beyond it)
    fatrop_tol_acceptable: float = 1e-3  # fatrop's acceptable tolerance
    tol: float = 1e-6  # solver tolerance (fatrop fails to converge to 1e-8 here)
    sqp_max_iter: int = 40  # "sqp": Gauss-Newton SQP iteration cap (then fatrop decides)
    sqp_step_tol: float = 1e-4  # "sqp": converged when the largest step component is below this
    jit: bool = True  # JIT-compile the NLP (only if a C compiler is found)
    heading_lookahead_m: float = 8.0  # [m] look-ahead of the heading CLF reference
    w_lateral: float = 0.5  # cost weight on the lateral offset^2 [1/m^2] (not learnt)
    barrier_backoff: float = 0.05  # predicted b_rear [m^2/s^2] and b_merge [m] must be >= this
    boundary_backoff_m: float = 0.1  # [m] the MPC's road boundaries lie this far inside the lane
    heading_error_max_rad: float = 0.4  # [rad] hard bound on |psi - lane tangent|, stages 1..N-1
    fallback: Fallback = "least_violation"  # on infeasibility; see FALLBACKS
    # "inside" (default): each predicted-state barrier b_j >= 0 (stages >= 1, the guard against
    # the 0.2 s discretisation of the CBF condition) only while b_j(x_0) >= 0, so that an ego
    # outside a safe set returns at the rate its CBF condition and class-K gain set (the
    # paper's problem); "always": every predicted-state barrier at every stage >= 1
    state_barriers: Literal["always", "inside"] = "inside"

    def __post_init__(self) -> None:
        if not (isinstance(self.horizon, int) and 1 <= self.horizon <= HORIZON_MAX):
            raise ConfigError(f"mpc.horizon must be an integer in [1, {HORIZON_MAX}], got {self.horizon}")
        if not 0 < self.dt_s <= 1.0:
            raise ConfigError(f"mpc.dt_s must be in (0, 1] s, got {self.dt_s}")
        if self.solver not in SOLVERS:
            raise ConfigError(f"mpc.solver must be one of {SOLVERS}, got {self.solver!r}")
        if self.fallback not in FALLBACKS:
            raise ConfigError(f"mpc.fallback must be one of {FALLBACKS}, got {self.fallback!r}")
        for name in (
            "slack_weight",
            "slack_tol",
            "verify_tol",
            "tol",
            "heading_lookahead_m",
            "heading_error_max_rad",
            "sqp_step_tol",
        ):
            if not getattr(self, name) > 0:
                raise ConfigError(f"mpc.{name} must be > 0, got {getattr(self, name)}")
        if not self.w_lateral >= 0:
            raise ConfigError(f"mpc.w_lateral must be >= 0, got {self.w_lateral}")
        if not self.barrier_backoff >= 0:
            raise ConfigError(f"mpc.barrier_backoff must be >= 0, got {self.barrier_backoff}")
        if not 0 <= self.boundary_backoff_m < 1.0:
            raise ConfigError(f"mpc.boundary_backoff_m must be in [0, 1) m, got {self.boundary_backoff_m}")
        if not self.heading_error_max_rad < math.pi / 2:
            raise ConfigError(f"mpc.heading_error_max_rad must be < pi/2, got {self.heading_error_max_rad}")
        if not self.max_iter >= 1:
            raise ConfigError(f"mpc.max_iter must be >= 1, got {self.max_iter}")
        if not (isinstance(self.sqp_max_iter, int) and self.sqp_max_iter >= 1):
            raise ConfigError(f"mpc.sqp_max_iter must be an integer >= 1, got {self.sqp_max_iter}")


@dataclass(frozen=True)
class MPCResult:
    """Outcome of one solve; ``u`` is what to apply (solution or fallback)."""

    u: np.ndarray  # (2,) [m/s^2, rad], always inside the control box
    status: str  # solver's return status (or the failure)
    success: bool  # solver converged AND the solution passed our own check
    infeasible: bool  # the hard-constrained problem has no solution (or solver failure)
    violated: tuple[str, ...]  # safety constraints whose slack exceeded slack_tol
    reason: str  # "", "slack:<names>" or "solver:<status>"
    iterations: int
    solve_ms: float  # wall time of the solve call(s) [ms]
    slacks: dict[str, float]  # max slack over the horizon, per safety constraint
    cbf: dict[str, float]  # first-step barrier values b and constraint values zeta
    fallback: str | None  # fallback applied, or None
    solver: str  # solver that produced the accepted solution
    plan_x: np.ndarray = field(repr=False)  # (N+1, 4) predicted states
    plan_u: np.ndarray = field(repr=False)  # (N, 2) planned inputs


CBF_NAMES = (
    "b_rear",
    "b_merge",
    "b_left",
    "b_right",
    "zeta_rear",
    "zeta_merge",
    "zeta_left",
    "zeta_right",
    "zeta_v_min",
    "zeta_v_max",
)


def stage_function(limits: VehicleLimits, barrier: bf.BarrierParams, settings: MPCSettings) -> ca.Function:
    """One stage of the MPC-CBF as a CasADi Function (built once, used symbolically).

    Inputs ``(x[4], u[2], e[2], p_stage[18] (`params.STAGE`), theta[13], road[2])``; outputs
    ``safety[6]`` (CBF/HOCBF conditions, ``>= 0`` required; 0 when switched off),
    ``barrier[4]`` (the barriers b_rear, b_merge, b_left, b_right themselves, ``>= 0``
    required on the predicted states of stages 1..N-1), ``heading_error`` (psi minus the
    lane tangent, bounded on stages 1..N-1), ``clf[2]`` (``<= 0`` required),
    ``cost`` (stage cost without slack penalty) and ``cbf[10]`` (barrier and constraint
    values, named by `CBF_NAMES`; NaN for a neighbour's barrier that is switched off).
    """
    alpha = bf.class_k(barrier.class_k)
    xh = ca.SX.sym("x", NX)
    uh = ca.SX.sym("u", NU)
    eh = ca.SX.sym("e", NE)
    p = ca.SX.sym("p_stage", NPS)
    th = ca.SX.sym("theta", Theta.size())
    road = ca.SX.sym("road", 2)
    T = dict(zip(Theta.names(), ca.vertsplit(th), strict=True))
    road_r, road_l = road[0], road[1]
    P = STAGE.unpack(p)
    xp_, rear_on, d_c, v_c, merge_on = P["ip"], P["rear_on"], P["d_c"], P["v_c"], P["merge_on"]
    left, right, seg_line, seg_r = P["left"], P["right"], P["seg_line"], P["seg_r"]

    f_sym, g_sym = drift_and_input_matrix(xh, limits.wheelbase_m)
    ego = (xh, f_sym + ca.mtimes(g_sym, uh))
    xp_dot = ca.vertcat(xp_[3] * ca.cos(xp_[2]), xp_[3] * ca.sin(xp_[2]), 0, 0)

    def gain(name: str):
        return lambda b: alpha(T[name], b)

    b_rear = bf.rear_end(xh, xp_, barrier)
    z_rear = bf.hocbf(b_rear, [gain("alpha_rear")], [ego, (xp_, xp_dot)])[-1]
    b_merge = bf.merge(xh, d_c, road_r, road_l, barrier)
    z_merge = bf.hocbf(b_merge, [gain("alpha_merge")], [ego, (d_c, -v_c)])[-1]
    b_left = bf.boundary(xh, left)
    z_left = bf.hocbf(b_left, [gain("alpha1_left"), gain("alpha2_left")], [ego])[-1]
    b_right = bf.boundary(xh, right)
    z_right = bf.hocbf(b_right, [gain("alpha1_right"), gain("alpha2_right")], [ego])[-1]
    z_vmin = bf.hocbf(bf.speed_min(xh, limits.v_min_mps), [gain("alpha_speed")], [ego])[-1]
    z_vmax = bf.hocbf(bf.speed_max(xh, limits.v_max_mps), [gain("alpha_speed")], [ego])[-1]
    safety = ca.vertcat(rear_on * z_rear, merge_on * z_merge, z_left, z_right, z_vmin, z_vmax)

    V_v = (xh[3] - limits.v_des_mps) ** 2
    psi_ref = bf.heading_reference(xh, seg_r, seg_line, settings.heading_lookahead_m)
    V_psi = (xh[2] - psi_ref) ** 2
    clf = ca.vertcat(
        bf.clf_constraint(V_v, T["c_v"], eh[0], [ego]),
        bf.clf_constraint(V_psi, T["c_psi"], eh[1], [ego]),
    )
    offset = bf.lateral_offset(xh, seg_r, seg_line)
    cost = (
        T["w_accel"] * uh[0] ** 2
        + T["w_steer"] * uh[1] ** 2
        + T["w_ev"] * eh[0] ** 2
        + T["w_epsi"] * eh[1] ** 2
        + settings.w_lateral * offset**2
    )
    # predicted barriers carry a small back-off so that riding an active constraint does
    # not leave the real trajectory at -1e-5 (solver tolerance) instead of >= 0
    eps = settings.barrier_backoff
    barrier = ca.vertcat(rear_on * (b_rear - eps), merge_on * (b_merge - eps), b_left, b_right)
    tangent = seg_line * np.pi + (1 - seg_line) * (np.pi + ca.atan2(xh[0], seg_r - xh[1]))
    heading_error = xh[2] - tangent

    barriers = (b_rear, b_merge, b_left, b_right)
    cbf = _cbf_values(rear_on, merge_on, barriers, (z_rear, z_merge, z_left, z_right, z_vmin, z_vmax))
    return ca.Function(
        "stage",
        [xh, uh, eh, p, th, road],
        [safety, barrier, heading_error, clf, cost, cbf],
        ["x", "u", "e", "p", "theta", "road"],
        ["safety", "barrier", "heading_error", "clf", "cost", "cbf"],
    )


def _cbf_values(rear_on: ca.SX, merge_on: ca.SX, b: tuple, z: tuple) -> ca.SX:
    """The stage's `CBF_NAMES` values: the barriers ``b`` (rear, merge, left, right), then the
    conditions ``z`` (rear, merge, left, right, v_min, v_max); NaN for a neighbour's barrier
    (rear, merge) that is switched off."""

    def when(on: ca.SX, value: ca.SX) -> ca.SX:
        return ca.if_else(on > 0.5, value, np.nan)

    b_rear, b_merge, b_left, b_right = b
    z_rear, z_merge, *z_own = z
    return ca.vertcat(
        when(rear_on, b_rear), when(merge_on, b_merge), b_left, b_right, when(rear_on, z_rear),
        when(merge_on, z_merge), *z_own,
    )  # fmt: skip


def barrier_holds(b_now, backoff: float):
    """0/1 per predicted-state barrier (rear, merge, left, right): does it hold at x_0?

    ``b_now`` is `stage_function`'s ``barrier`` output at x_0 (rear and merge carry the
    back-off ``-backoff``, a switched-off neighbour's row is 0, so it counts as holding).
    Works on CasADi expressions and on NumPy arrays alike."""
    if isinstance(b_now, ca.SX | ca.MX):
        return ca.vertcat(
            ca.if_else(b_now[0] + backoff >= 0, 1, 0),
            ca.if_else(b_now[1] + backoff >= 0, 1, 0),
            ca.if_else(b_now[2] >= 0, 1, 0),
            ca.if_else(b_now[3] >= 0, 1, 0),
        )
    b = np.asarray(b_now, dtype=float).ravel()
    return np.array([b[0] + backoff >= 0, b[1] + backoff >= 0, b[2] >= 0, b[3] >= 0], dtype=float)


class _Problem:
    """The symbolic NLP, its index maps and compiled solvers (one per process and key)."""

    def __init__(
        self,
        limits: VehicleLimits,
        barrier: bf.BarrierParams,
        settings: MPCSettings,
    ) -> None:
        N, dt = settings.horizon, settings.dt_s
        self.N = N
        th = ca.SX.sym("theta", Theta.size())
        x0 = ca.SX.sym("x0", NX)
        road = ca.SX.sym("road", 2)
        stage_p = [ca.SX.sym(f"p{h}", NPS) for h in range(N)]
        T = dict(zip(Theta.names(), ca.vertsplit(th), strict=True))
        P = ca.vertcat(th, x0, road, *stage_p)  # the layout of `params.problem_layout`
        self.layout: Layout = problem_layout(N)
        assert P.numel() == self.layout.size

        X = [ca.SX.sym(f"x{h}", NX) for h in range(N + 1)]
        W = [ca.SX.sym(f"w{h}", NW) for h in range(N)]
        parts = []
        for h in range(N):
            parts += [X[h], W[h]]
        V = ca.vertcat(*parts, X[N])
        self.nv = V.numel()
        stride = NX + NW
        self.ix = [np.arange(h * stride, h * stride + NX) for h in range(N + 1)]
        self.iw = [np.arange(h * stride + NX, (h + 1) * stride) for h in range(N)]
        self.ix_all = np.stack(self.ix)  # (N+1, NX): v[ix_all] = the states
        self.iw_all = np.stack(self.iw)  # (N, NW): v[iw_all] = the stage blocks

        xs = ca.SX.sym("xs", NX)
        us = ca.SX.sym("us", NU)
        self.F = ca.Function("F", [xs, us], [rk4_step(xs, us, dt, limits.wheelbase_m)])
        self.stage = stage_function(limits, barrier, settings)

        J = 0
        g: list[ca.SX] = []
        lbg: list[float] = []
        ubg: list[float] = []
        equality: list[bool] = []
        self.gi_safety: list[np.ndarray] = []
        # per stage, the rows of each kind of constraint (to shift multipliers by a stage)
        self.row_blocks: list[dict[str, np.ndarray]] = [{} for _ in range(N)]
        residuals: list[ca.SX] = []  # cost = |residuals|^2 + the slacks' linear penalty

        def add(expr: ca.SX, lo: float, hi: float, eq: bool, h: int, kind: str) -> np.ndarray:
            start = len(lbg)
            g.append(expr)
            lbg.extend([lo] * expr.numel())
            ubg.extend([hi] * expr.numel())
            equality.extend([eq] * expr.numel())
            self.row_blocks[h][kind] = rows = np.arange(start, len(lbg))
            return rows

        # road boundaries weigh 100x: the least-violation solution of an infeasible step must
        # not buy rear-end or merge margin by leaving the lane
        w_sl = ca.DM([1.0, 1.0, settings.boundary_slack_factor, settings.boundary_slack_factor, 1.0, 1.0])
        # the barriers on the predicted states hold the ego inside the safe sets; with
        # "inside", a barrier already negative at x_0 is switched off (row 0 + s >= 0) and its
        # CBF condition alone governs the return (see MPCSettings.state_barriers)
        hold: ca.SX | None = None
        if settings.state_barriers == "inside":
            b_now = self.stage(x0, ca.DM.zeros(NU), ca.DM.zeros(NE), stage_p[0], th, road)[1]
            hold = barrier_holds(b_now, settings.barrier_backoff)
        cbf_first = None
        for h in range(N):
            uh, eh, sl = W[h][:NU], W[h][NU : NU + NE], W[h][NU + NE :]
            safety, barrier, heading_error, clf, cost, cbf = self.stage(X[h], uh, eh, stage_p[h], th, road)
            # dynamics gap first, then this stage's path constraints (fatrop's order)
            add(X[h + 1] - self.F(X[h], uh), 0.0, 0.0, True, h, "dynamics")
            if h == 0:
                add(X[0] - x0, 0.0, 0.0, True, h, "x0")
                cbf_first = cbf
            self.gi_safety.append(add(safety + sl, 0.0, ca.inf, False, h, "safety"))
            if h >= 1:  # the barriers on the predicted state, sharing the CBFs' slacks
                add((barrier if hold is None else hold * barrier) + sl[:4], 0.0, ca.inf, False, h, "barrier")
                psi_max = settings.heading_error_max_rad
                add(heading_error, -psi_max, psi_max, False, h, "heading")
            add(clf, -ca.inf, 0.0, False, h, "clf")
            J += cost + settings.slack_weight * (ca.dot(w_sl, sl) + 1e-2 * ca.sumsqr(sl))
            # the same cost as |residual|^2 (+ the slacks' linear term): the "sqp" path's
            # Gauss-Newton Hessian (`stage_function`'s cost, term by term)
            ps = STAGE.unpack(stage_p[h])
            residuals += [
                ca.sqrt(T["w_accel"]) * uh[0],
                ca.sqrt(T["w_steer"]) * uh[1],
                ca.sqrt(T["w_ev"]) * eh[0],
                ca.sqrt(T["w_epsi"]) * eh[1],
                math.sqrt(settings.w_lateral) * bf.lateral_offset(X[h], ps["seg_r"], ps["seg_line"]),
                math.sqrt(1e-2 * settings.slack_weight) * sl,
            ]

        G = ca.vertcat(*g)
        self.lbg = np.array(lbg, dtype=float)
        self.ng = len(lbg)
        self.ubg = np.array(ubg, dtype=float)
        self.equality = equality
        self.nlp = {"x": V, "p": P, "f": J, "g": G}
        self.residual = ca.vertcat(*residuals)
        self.slack_weights = settings.slack_weight * np.asarray(w_sl).ravel()  # linear penalty per slack
        # constraint values and first-stage barrier values at a solution, in one call
        self.post_fun = ca.Function("post", [V, P], [G, cbf_first])

        lbx = np.full(self.nv, -np.inf)
        ubx = np.full(self.nv, np.inf)
        for iw in self.iw:
            lbx[iw[:NU]] = limits.u_lower
            ubx[iw[:NU]] = limits.u_upper
            lbx[iw[NU + NE :]] = 0.0
        self.lbx, self.ubx = lbx, ubx
        self.settings = settings
        self._solvers: dict[str, ca.Function] = {}
        self._calls: dict[str, _BufferedCall] = {}
        self._sqp: dict[bool, _CondensedSQP] = {}
        # multipliers shifted by one stage: lam_g[shift_rows] (the last stage keeps its own)
        self.shift_rows = np.arange(self.ng)
        for h in range(N):
            nxt = self.row_blocks[min(h + 1, N - 1)]
            for kind, rows in self.row_blocks[h].items():
                if kind in nxt:
                    self.shift_rows[rows] = nxt[kind]
        self.shift_stage = np.minimum(np.arange(1, N + 1), N - 1)
        # the primal shifted by one stage: v[shift_primal] has x_h <- x_{h+1} (x_N held) and
        # w_h <- w_{h+1} (w_{N-1} held); every index of v is one of these
        self.shift_primal = np.arange(self.nv)
        self.shift_primal[self.ix_all[:-1]] = self.ix_all[1:]
        self.shift_primal[self.iw_all] = self.iw_all[self.shift_stage]
        self.islack_all = self.iw_all[:, NU + NE :].ravel()  # the slacks' places in v

    def prepare(self, primary: SolverName) -> None:
        """Build (JIT-compile) what a solve with primary solver ``primary`` uses first."""
        if primary == "sqp":
            self.sqp(True), self.sqp(False), self.call("fatrop")
        else:
            self.call(primary)

    def sqp(self, hard: bool) -> _CondensedSQP:
        """The ``"sqp"`` fast path's SQP, without (``hard``) or with the slacks."""
        if hard not in self._sqp:
            self._sqp[hard] = _CondensedSQP(self, hard, self.settings)
        return self._sqp[hard]

    def shift_multipliers(self, lam_g: np.ndarray, lam_x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A previous solution's multipliers, shifted by one stage like its primal."""
        out = np.zeros_like(lam_x)
        out[self.iw_all] = lam_x[self.iw_all[self.shift_stage]]
        return lam_g[self.shift_rows], out

    def solver(self, name: SolverName) -> ca.Function:
        """``(x_init, p) -> [x; g(x); cbf(x); violation]``: the solver with its bounds fixed.

        Wrapping saves the per-call conversion of four bound vectors and a second call for
        the check: ``violation`` is the largest bound or constraint violation of the
        solution (for our own check in `MPC.solve`, computed in the same call); ``.stats()`` of the
        wrapper is the inner solver's.
        """
        if name == "sqp":
            raise ValueError("'sqp' is no single NLP solver: `prepare('sqp')` builds its parts")
        if name not in self._solvers:
            inner = self._build(name)
            x_init = ca.MX.sym("x_init", self.nv)
            p = ca.MX.sym("p", self.nlp["p"].numel())
            sol = inner(x0=x_init, p=p, lbx=self.lbx, ubx=self.ubx, lbg=self.lbg, ubg=self.ubg)
            x = sol["x"]
            g, cbf = self.post_fun(x, p)
            # at most one of (lo - z, z - hi) is positive; an infinite bound gives -inf
            violation = ca.fmax(
                ca.mmax(ca.fmax(ca.DM(self.lbg) - g, g - ca.DM(self.ubg))),
                ca.mmax(ca.fmax(ca.DM(self.lbx) - x, x - ca.DM(self.ubx))),
            )
            # one output vector: one conversion to NumPy per call
            out = ca.vertcat(x, g, cbf, violation)
            self._solvers[name] = ca.Function(f"solve_{name}", [x_init, p], [out])
        return self._solvers[name]

    def call(self, name: SolverName) -> _BufferedCall:
        """`solver` ``name`` called through NumPy buffers (no CasADi matrices per call)."""
        if name not in self._calls:
            self._calls[name] = _BufferedCall(self.solver(name))
        return self._calls[name]

    def _build(self, name: SolverName) -> ca.Function:
        s = self.settings
        opts: dict = {"print_time": False, "error_on_fail": False}
        # only the primary solver is JIT-compiled (and fatrop behind "sqp"): the retry
        # solver is rarely used and building it without JIT takes 0.1 s instead of ~7 s
        primary = "fatrop" if s.solver == "sqp" else s.solver
        if s.jit and name == primary and solver_cache.has_compiler():
            opts.update(solver_cache.jit_options())
        if name == "ipopt":
            opts["ipopt"] = {
                "print_level": 0,
                "sb": "yes",
                "max_iter": s.max_iter,
                "tol": s.tol,
                "mu_strategy": "adaptive",
            }
        else:
            opts.update(structure_detection="auto", equality=self.equality, debug=False)
            # fatrop's return_flag 2 ("acceptable") is accepted, then checked by our own check (`MPC.solve`)
            opts["fatrop"] = {
                "print_level": 0,
                "max_iter": s.fatrop_max_iter,
                "tol": s.tol,
                "tol_acceptable": s.fatrop_tol_acceptable,
                "acceptable_iter": 1,
                # fatrop's extra-accurate linear solves cost ~20 % of the solve time here
                # and changed no verdict on the benchmark's 500 steps
                "linsol_increased_accuracy": False,
            }
        nlp_fun = ca.Function("nlp", [self.nlp["x"], self.nlp["p"]], [self.nlp["f"], self.nlp["g"]])
        return solver_cache.build(name, nlp_fun, opts, lambda o: ca.nlpsol(f"mpc_{name}", name, self.nlp, o))


class _BufferedCall:
    """A CasADi Function of dense vectors evaluated in place through NumPy arrays.

    ``Function.buffer`` binds the inputs and the output to fixed memory, so a call
    copies two NumPy vectors in and one out, instead of building CasADi matrices from
    them and back (~0.06-0.13 ms of the ~1.3 ms solve, `benchmarks/mpc_solve.py`).
    One memory per Function: not for concurrent calls from several threads.
    """

    def __init__(self, fun: ca.Function) -> None:
        self.fun = fun
        self._args = [np.zeros(fun.numel_in(i)) for i in range(fun.n_in())]
        self._out = np.zeros(fun.numel_out(0))
        self._buf, self._eval = fun.buffer()
        for i, a in enumerate(self._args):
            self._buf.set_arg(i, memoryview(a))
        self._buf.set_res(0, memoryview(self._out))

    def __call__(self, *args: np.ndarray) -> np.ndarray:
        """The output vector (a fresh copy) for these inputs."""
        for dst, src in zip(self._args, args, strict=True):
            dst[:] = src
        self._eval()
        return self._out.copy()

    def stats(self) -> dict:
        """The statistics of the last call (the buffer's own memory, not ``fun.stats()``)."""
        return self._buf.stats()


def condense(pb: _Problem, nwv: int) -> tuple[ca.SX, ca.SX]:
    """Single shooting: the stage inputs and slacks ``w`` (``nwv`` per stage; with ``nwv <
    NW`` the missing slacks are 0) and the NLP's variable vector as a function of ``w``, the
    states simulated forward from the parameter ``x0`` through the model."""
    w = ca.SX.sym("w", pb.N * nwv)
    blocks = ca.vertsplit(w, nwv)
    if nwv < NW:
        blocks = [ca.vertcat(b, ca.SX.zeros(NW - nwv)) for b in blocks]
    x = pb.nlp["p"][pb.layout["x0"]]
    parts = []
    for h in range(pb.N):
        parts += [x, blocks[h]]
        x = pb.F(x, blocks[h][:NU])
    return w, ca.vertcat(*parts, x)


class _CondensedSQP:
    """The ``"sqp"`` fast path: a Gauss-Newton SQP on the condensed MPC-CBF, QPs by daqp.

    The states are eliminated by the RK4 recursion from ``x_0`` (single shooting), so the
    variables are the stage blocks ``w_h`` only. The Hessian of each QP is the
    Gauss-Newton one of the cost (`_Problem.residual`: always positive definite, no
    convexification), warm-started -- primal and multipliers -- from the shifted previous
    solution; daqp (dual active set) then usually keeps the working set and needs 1-2
    iterations. One JIT-compiled call per SQP iteration gives the Hessian, the gradient,
    the constraints and their Jacobian, through NumPy buffers.

    ``hard=True``: the problem without slacks (20 variables instead of 50, QPs ~3x
    cheaper). Its KKT point is the exact-penalty problem's with all slacks 0 when the
    slacks' bound multipliers ``rho w - (rows' multipliers)`` are all >= 0 (checked in
    `MPC._solve_sqp`); otherwise (or when a QP is infeasible) the slack problem
    (``hard=False``) is solved.
    """

    def __init__(self, pb: _Problem, hard: bool, settings: MPCSettings) -> None:
        import daqp  # the "sqp" path's only dependency beyond CasADi

        self._daqp = daqp
        N = pb.N
        self.hard = hard
        self.nwv = NU + NE if hard else NW  # variables per stage
        self.nw = nw = N * self.nwv
        V, P = pb.nlp["x"], pb.nlp["p"]
        w, v_of_w = condense(pb, self.nwv)
        self.rows = np.flatnonzero(~np.asarray(pb.equality))  # the inequality rows of g
        ng = self.rows.size
        f = ca.substitute(pb.nlp["f"], V, v_of_w)
        g = ca.substitute(pb.nlp["g"][self.rows.tolist()], V, v_of_w)
        r = ca.substitute(pb.residual, V, v_of_w)
        Jr = ca.jacobian(r, w)
        H = 2 * ca.mtimes(Jr.T, Jr)
        # one output vector: vec(H) (symmetric), grad f, g, vec(J^T) (= J row-major)
        derivs = ca.vertcat(
            ca.vec(ca.densify(H)), ca.gradient(f, w), g, ca.vec(ca.densify(ca.jacobian(g, w).T))
        )
        name = f"sqp_{'hard' if hard else 'slack'}"
        fun = ca.Function(name, [w, P], [derivs])
        opts: dict = {}
        if settings.jit and solver_cache.has_compiler():
            opts = solver_cache.jit_options()
        # the Python loop's derivatives (JIT-compiled), built when first asked for (`derivs`):
        # with the kernel only the tests and the benchmarks ask
        self._derivs: _BufferedCall | None = None
        self._derivs_of = (name, fun, opts, lambda o: ca.Function(name, [w, P], [derivs], o))
        self.sl_H = slice(0, nw * nw)
        self.sl_grad = slice(nw * nw, nw * nw + nw)
        self.sl_g = slice(nw * nw + nw, nw * nw + nw + ng)
        self.sl_J = slice(nw * nw + nw + ng, nw * nw + nw + ng + ng * nw)
        self._upper, self._lower = np.empty(nw + ng), np.empty(nw + ng)
        # [x; g(x); cbf(x); violation] of the full NLP at w, as `_Problem.solver` gives it
        vs = v_of_w
        gv, cbf = pb.post_fun(vs, P)
        violation = ca.fmax(
            ca.mmax(ca.fmax(ca.DM(pb.lbg) - gv, gv - ca.DM(pb.ubg))),
            ca.mmax(ca.fmax(ca.DM(pb.lbx) - vs, vs - ca.DM(pb.ubx))),
        )
        check = ca.vertcat(vs, gv, cbf, violation)
        self.finish = _BufferedCall(ca.Function(f"{name}_finish", [w, P], [check]))
        # the variables' places in the NLP's vector, and their bounds (daqp: finite)
        self.iw = pb.iw_all[:, : self.nwv].ravel()
        big = 1e30
        self.lbw, self.ubw = np.maximum(pb.lbx[self.iw], -big), np.minimum(pb.ubx[self.iw], big)
        self.lbg, self.ubg = np.maximum(pb.lbg[self.rows], -big), np.minimum(pb.ubg[self.rows], big)
        self.sense = np.zeros(nw + ng, dtype=np.int32)
        # hard: d g_rows / d slacks (constant 0/1) and the slacks' linear penalty, for the
        # slacks' bound multipliers rho w + J_s^T lam (>= 0: the hard point is the slack one's)
        self.islack = pb.iw_all[:, NU + NE :].ravel()
        if hard:
            Js = ca.Function(
                "Js", [V, P], [ca.jacobian(pb.nlp["g"][self.rows.tolist()], V[self.islack.tolist()])]
            )
            self.Js_T = np.asarray(Js(np.zeros(pb.nv), np.ones(P.numel()))).T.copy()
            self.rho_w = np.tile(pb.slack_weights, N)
        self.max_iter, self.step_tol = settings.sqp_max_iter, settings.sqp_step_tol
        # where the shifted multipliers of this SQP's bounds and rows come from (`MPC._solve_sqp`):
        # shift_multipliers(lam_g, lam_x) has lam_x[lam_src_w] at iw and lam_g[lam_src_g] at rows
        self.lam_src_w = pb.shift_primal[self.iw]
        self.lam_src_g = pb.shift_rows[self.rows]
        self.kernel = self._compiled(pb, settings, ca.Function("derivs", [w, P], [derivs]),
                                     ca.Function("finish", [w, P], [check]))  # fmt: skip
        if self.kernel is None:
            self.derivs  # noqa: B018 -- built now: the Python loop is the path

    @property
    def derivs(self) -> _BufferedCall:
        """The Python loop's derivatives ``(w, p) -> [vec H; grad; g; vec J^T]`` (the JIT's, from
        the disk cache), with `run`'s views of their output memory (fixed: `_BufferedCall`) that
        it hands to daqp: built at the first call (~0.03 s a problem at a CLI start)."""
        if self._derivs is None:
            self._derivs = _BufferedCall(solver_cache.build(*self._derivs_of))
            out, nw = self._derivs._out, self.nw
            self._H, self._grad = out[self.sl_H].reshape(nw, nw), out[self.sl_grad]
            self._g, self._J = out[self.sl_g], out[self.sl_J].reshape(-1, nw)
        return self._derivs

    def _compiled(
        self, pb: _Problem, settings: MPCSettings, derivs: ca.Function, finish: ca.Function
    ) -> sqp_kernel.SQPKernel | None:
        """The same loop and solve steps compiled (`sqp_kernel`: the same iterates and results,
        bit for bit) where the derivatives are compiled too; else None (no compiler, jit off,
        another daqp): `run`'s and `MPC._solve_sqp`'s Python."""
        if not (settings.jit and solver_cache.has_compiler()):
            return None
        from cavmerge.control import sqp_kernel

        bounds = (self.ubw, self.lbw, self.ubg, self.lbg)
        kernel = sqp_kernel.kernel_for(
            derivs, finish, self.nw, self.rows.size, self.max_iter, self.step_tol, bounds
        )
        if kernel is not None:
            kernel.setup(
                pb.nv, pb.ng, self.iw, self.lam_src_w, self.lam_src_g, self.rows, settings.verify_tol,
                (self.islack, self.rho_w, self.Js_T) if self.hard else None,
            )  # fmt: skip
        return kernel

    def run(self, w: np.ndarray, lam: np.ndarray, p: np.ndarray) -> tuple[str, np.ndarray, np.ndarray, int]:
        """SQP from ``w`` and the multipliers ``lam`` (daqp's order: ``[bounds of w; rows]``).

        Returns ``(status, w, lam, iterations)``; status ``"Solve_Succeeded"`` (the last
        step below ``sqp_step_tol``), ``"qp_infeasible"``, ``"qp_failed(<flag>)"`` or
        ``"max_iter"``."""
        if self.kernel is not None:
            return self.kernel.run(w, lam, p)
        nw = self.nw
        call = self.derivs
        call._args[1][:] = p
        w_in = call._args[0]
        H, grad, J, g = self._H, self._grad, self._J, self._g  # views of the call's output memory
        upper, lower = self._upper, self._lower
        ubw, lbw, ubg, lbg = self.ubw, self.lbw, self.ubg, self.lbg
        solve_qp = self._daqp.solve  # looked up per SQP (a benchmark may wrap it)
        sense, step_tol = self.sense, self.step_tol
        w = w.copy()
        for k in range(1, self.max_iter + 1):
            w_in[:] = w
            call._eval()
            np.subtract(ubw, w, out=upper[:nw])
            np.subtract(ubg, g, out=upper[nw:])
            np.subtract(lbw, w, out=lower[:nw])
            np.subtract(lbg, g, out=lower[nw:])
            d, _, flag, info = solve_qp(H, grad, J, upper, lower, sense, dual_start=lam)
            if flag != 1:
                return ("qp_infeasible" if flag == -1 else f"qp_failed({flag})"), w, lam, k
            lam = np.asarray(info["lam"], dtype=float)
            w += d
            step = float(np.abs(d).max())  # NaN or inf iff d (so w: it was finite) is not finite
            if not math.isfinite(step):
                return "non_finite", w, lam, k
            if step <= step_tol:
                return "Solve_Succeeded", w, lam, k
        return "max_iter", w, lam, self.max_iter


@lru_cache(maxsize=8)
def _problem(limits: VehicleLimits, barrier: bf.BarrierParams, settings: MPCSettings) -> _Problem:
    return _Problem(limits, barrier, settings)


if TYPE_CHECKING:  # (only annotations use it: numpy stays unloaded until a solve)
    # an accepted solution: (v, first-stage cbf values, status, solver, its multipliers or None)
    _Accepted = tuple[np.ndarray, np.ndarray, str, str, tuple[np.ndarray, np.ndarray] | None]


@dataclass
class _Warm:
    v: np.ndarray  # primal vector of the last accepted solution
    lam: tuple[np.ndarray, np.ndarray] | None = None  # its (lam_g, lam_x), from "sqp" only


class MPC:
    """The per-process MPC-CBF. One instance serves any number of vehicles.

    ``solve(key, ...)`` warm-starts vehicle ``key`` from the shifted previous accepted
    solution of that key (a failed iterate is never reused) and seeds a new key with a
    forward simulation of lane-keeping at constant speed.
    """

    def __init__(
        self,
        geometry: MergeGeometry | None = None,
        limits: VehicleLimits | None = None,
        barrier: bf.BarrierParams | None = None,
        settings: MPCSettings | None = None,
    ) -> None:
        self.geometry = geometry or MergeGeometry()
        self.limits = limits or VehicleLimits()
        self.barrier = barrier or bf.BarrierParams()
        self.settings = settings or MPCSettings()
        self.problem = _problem(self.limits, self.barrier, self.settings)
        self._warm: dict[Hashable, _Warm] = {}
        self._segments: dict[tuple[RoadName, bool], Segment] = {}
        self._segment_rows: dict[tuple[RoadName, bool], np.ndarray] = {}
        self._lane_segments: dict[tuple[RoadName, bool], Segment] = {}  # `_lane_keep_steer`'s

    # ------------------------------------------------------------ warm start
    def reset(self, key: Hashable | None = None) -> None:
        """Forget the warm start of one vehicle (or of all)."""
        if key is None:
            self._warm.clear()
        else:
            self._warm.pop(key, None)

    def _lane_keep_steer(self, road: RoadName, x: np.ndarray) -> float:
        """Curvature feed-forward plus a heading correction (0 for a non-finite state)."""
        xf = x.tolist()
        if not all(map(math.isfinite, xf)):
            return 0.0
        before = self.geometry.before_mp(road, xf[0], xf[1])
        seg = self._lane_segments.get((road, before))
        if seg is None:  # the lane's primitives before MP and from MP on (no back-off), cached
            L = self.geometry.road(road).arc_length_m
            seg = self._lane_segments[(road, before)] = self.geometry.segment(road, L - 1.0 if before else L)
        wb = self.limits.wheelbase_m
        ff = 0.0 if seg.kind == "line" else -wb / seg.radius_m
        psi_ref = float(
            bf.heading_reference(x, seg.radius_m, seg.is_line, self.settings.heading_lookahead_m, np)
        )
        # turn the heading error away within one step: psi_dot = v phi / wb
        steer = ff + (psi_ref - x[2]) * wb / (self.settings.dt_s * max(x[3], 1.0))
        lim = self.limits.steer_max_rad
        return float(min(max(steer, -lim), lim))  # np.clip's value (NaN stays NaN), without its cost

    def _initial_guess(self, key: Hashable, road: RoadName, x0: np.ndarray) -> np.ndarray:
        pb = self.problem
        warm = self._warm.get(key)
        if warm is not None:
            # states and stage blocks shifted by one stage, the last of each held (the solver
            # fixes the last state in 1 iteration): one gather (`_Problem.shift_primal`)
            v = warm.v[pb.shift_primal]
            v[pb.ix[0]] = x0
            return v
        v = np.zeros(pb.nv)
        x = np.array(x0, dtype=float)
        v[pb.ix[0]] = x
        for h in range(pb.N):
            u = np.array([0.0, self._lane_keep_steer(road, x)])
            v[pb.iw[h]][:NU] = u
            x = np.asarray(pb.F(x, u)).ravel()
            v[pb.ix[h + 1]] = x
        return v

    # ---------------------------------------------------------------- params
    def _segment(self, road: RoadName, s_m: float) -> Segment:
        """The (backed-off) boundary primitives at ``s_m``: one per road and kind, cached."""
        key = (road, s_m < self.geometry.road(road).arc_length_m)
        seg = self._segments.get(key)
        if seg is None:
            seg = self._segments[key] = self.geometry.segment(road, s_m, self.settings.boundary_backoff_m)
        return seg

    def _segment_row(self, road: RoadName, before_mp: bool) -> np.ndarray:
        """`_segment`'s stage fields ``left, right, seg_line, seg_r`` (consecutive in `STAGE`) as
        one row, cached, of a point before MP (``before_mp``) or at/past it: the doubles the
        four field assignments wrote."""
        key = (road, before_mp)
        row = self._segment_rows.get(key)
        if row is None:
            L = self.geometry.road(road).arc_length_m
            seg = self._segment(road, L - 1.0 if before_mp else L)
            row = np.zeros(NPS)
            row[_LEFT], row[_RIGHT] = seg.left, seg.right
            row[_SEG_LINE], row[_SEG_R] = seg.is_line, seg.radius_m
            row = self._segment_rows[key] = row[_SEG_FIELDS].copy()
        return row

    def parameters(
        self,
        x0: np.ndarray,
        road: RoadName,
        theta: Theta,
        ip: np.ndarray | None,
        ic: MergeNeighbour | None,
        v_guess: np.ndarray,
    ) -> np.ndarray:
        """The numeric parameter vector of one solve (`params.problem_layout`, written in place:
        the values `params.pack` would concatenate)."""
        pb = self.problem
        N = pb.N
        geom = self.geometry
        arc = geom.road(road)
        lay = pb.layout
        p = np.zeros(lay.size)
        p[lay["theta"]] = theta.to_array()
        p[lay["x0"]] = x0
        p[lay["road"]] = (arc.radius_m, arc.arc_length_m)
        stages = p[lay["stages"]].reshape(N, NPS)  # a view: the rows are written into p
        if ip is not None:
            stages[:, _IP] = ip[:N]
            stages[:, _REAR_ON] = 1.0
        else:  # a placeholder 100 m behind (its CBF row is switched off)
            stages[:, _IP] = (x0[0] - 100.0, x0[1], x0[2], x0[3])
        # whether the point one step back and the guess's states 0..N-1 lie before MP (Python
        # floats: the same doubles, the geometry's scalar math without NumPy scalars)
        dx, dy = _step_back(x0, self.settings.dt_s)
        before_prev = geom.before_mp(road, float(x0[0] - dx), float(x0[1] - dy))
        ic_d = ic_v = None
        if ic is not None:
            ic_d, ic_v = ic.d_m.tolist(), ic.v_mps.tolist()
        for h, (xh, yh) in enumerate(v_guess[pb.ix_all[:N, :2]].tolist()):
            before = geom.before_mp(road, xh, yh)
            row = stages[h]
            # merge CBF on until the first sample at or past MP (so the crossing itself
            # lies inside a constrained interval): the previous stage is still before MP
            if ic_d is not None and before_prev:
                row[_D_C], row[_V_C], row[_MERGE_ON] = ic_d[h], ic_v[h], 1.0
            row[_SEG_FIELDS] = self._segment_row(road, before)
            before_prev = before
        return p

    # ----------------------------------------------------------------- solve
    def solve(
        self,
        key: Hashable,
        x0: np.ndarray,
        road: RoadName,
        theta: Theta,
        ip: np.ndarray | None = None,
        ic: MergeNeighbour | None = None,
    ) -> MPCResult:
        """Solve the MPC-CBF of vehicle ``key`` at state ``x0`` on ``road`` with ``theta``.

        ``ip``: predicted states (N, 4) of the vehicle ahead in the lane, or None.
        ``ic``: `MergeNeighbour` of the vehicle merging ahead from the other road, or None.
        Never raises on a numerical failure: that is an infeasible result with a fallback.
        """
        pb = self.problem
        x0 = np.asarray(x0, dtype=float)
        guess = self._initial_guess(key, road, x0)
        p = self.parameters(x0, road, theta, ip, ic, guess)
        primary = self.settings.solver
        order: list[SolverName] = {
            "fatrop": ["fatrop", "ipopt"],
            "ipopt": ["ipopt", "fatrop"],
            "sqp": ["sqp", "fatrop", "ipopt"],  # fatrop as the "fatrop" path would, then IPOPT
        }[primary]
        t0 = time.perf_counter()
        iterations = 0
        status = ""
        accepted: _Accepted | None = None
        if not (np.isfinite(p).all() and np.isfinite(guess).all()):
            order, status = [], "invalid_input:non-finite state or parameters"
        for i, name in enumerate(order):
            if name == "sqp":
                accepted, status, k = self._solve_sqp(key, guess, p)
                iterations += k
                if accepted is not None:
                    break
                continue
            # a retry starts cold; fatrop behind "sqp" warm, as the "fatrop" path does
            warm_start = i == 0 or (i == 1 and order[0] == "sqp")
            x_init = guess if warm_start else self._initial_guess(object(), road, x0)
            solve = pb.call(name)
            out = solve(x_init, p)
            n = pb.nv + pb.ng
            v, cbf_val, violation = out[: pb.nv], out[n:-1], out[-1]
            st = solve.stats()
            iterations += int(st.get("iter_count", 0))
            status = _status(name, st)
            # our own check: finite, every constraint and bound met to verify_tol
            if _converged(st) and violation <= self.settings.verify_tol and np.isfinite(out[:n]).all():
                accepted = (v, cbf_val, status, name, None)
                break
        solve_ms = (time.perf_counter() - t0) * 1e3
        res = self._result(key, road, x0, accepted, status, iterations, solve_ms)
        return self._unstick(road, x0, res)

    def solve_first_feasible(
        self,
        key: Hashable,
        x0: np.ndarray,
        road: RoadName,
        theta: Theta,
        fallbacks: Callable[[], Sequence[Theta]],
        ip: np.ndarray | None = None,
        ic: MergeNeighbour | None = None,
    ) -> tuple[MPCResult, int | None]:
        """`solve` with ``theta``; when that is infeasible, with each θ of ``fallbacks()`` in
        turn (called only then), every one from the warm start the first solve had, until one
        is feasible. (the result, 0 for ``theta`` or i for the i-th fallback), or (``theta``'s
        result, None) with its warm start kept when none is feasible."""
        warm = self._warm.get(key)
        first = self.solve(key, x0, road, theta, ip, ic)
        if not first.infeasible:
            return first, 0
        after = self._warm.get(key)
        for i, alt_theta in enumerate(fallbacks(), start=1):
            self._set_warm(key, warm)
            res = self.solve(key, x0, road, alt_theta, ip, ic)
            if not res.infeasible:
                return res, i
        self._set_warm(key, after)
        return first, None

    def _set_warm(self, key: Hashable, warm: _Warm | None) -> None:
        if warm is None:
            self._warm.pop(key, None)
        else:
            self._warm[key] = warm

    def _solve_sqp(
        self, key: Hashable, guess: np.ndarray, p: np.ndarray
    ) -> tuple[_Accepted | None, str, int]:
        """The ``"sqp"`` fast path (`_CondensedSQP`): ``(accepted or None, status, iterations)``.

        The problem without slacks first, unless the previous plan had a slack on; the slack
        problem when that has no solution with all slacks 0. A solution is accepted only
        when the SQP converged AND it passes the same own check as fatrop's (finite, every
        constraint and bound of the full NLP within ``verify_tol``)."""
        pb = self.problem
        s = self.settings
        warm = self._warm.get(key)
        warm_lam = warm.lam if warm is not None else None  # (lam_g, lam_x) of the last solution
        slack_on = warm is not None and bool((guess[pb.islack_all] > 0.0).any())
        iterations, status = 0, ""
        for hard in (False,) if slack_on else (True, False):
            sqp = pb.sqp(hard)
            if sqp.kernel is not None:  # this problem's steps below, compiled (`sqp_kernel`)
                verdict, st, k, new_g, new_x, out = sqp.kernel.solve(guess, p, warm_lam)
                iterations += k
                status = f"sqp:{st}" if not hard else f"sqp:hard:{st}"
                if verdict == 1:
                    if hard and st == "qp_infeasible":
                        continue
                    break
                if verdict == 2:
                    status = "sqp:hard:slack_needed"
                    continue
                if verdict == 3:
                    status = "sqp:check_failed"
                    break
                n = pb.nv + pb.ng
                return (
                    (out[: pb.nv], out[n:-1], "sqp:Solve_Succeeded", "sqp", (new_g, new_x)),
                    status,
                    iterations,
                )
            # the previous multipliers shifted by one stage (`_Problem.shift_multipliers`), only
            # the entries this SQP has: one gather each
            lam0 = (
                np.concatenate((warm_lam[1][sqp.lam_src_w], warm_lam[0][sqp.lam_src_g]))
                if warm_lam is not None
                else np.zeros(sqp.nw + sqp.rows.size)
            )
            st, w, lam, k = sqp.run(guess[sqp.iw], lam0, p)
            iterations += k
            status = f"sqp:{st}" if not hard else f"sqp:hard:{st}"
            if st != "Solve_Succeeded":
                if hard and st == "qp_infeasible":
                    continue  # the slack problem decides
                break
            lam_w, lam_rows = lam[: sqp.nw], lam[sqp.nw :]
            new_g, new_x = np.zeros(pb.ng), np.zeros(pb.nv)
            new_g[sqp.rows], new_x[sqp.iw] = lam_rows, lam_w
            if hard:
                # the slacks' bound multipliers at s = 0: all >= 0 iff this is the slack
                # problem's KKT point too (exact penalty: rho above the rows' multipliers)
                z = sqp.rho_w + sqp.Js_T @ lam_rows
                if z.min() < 0.0:
                    status = "sqp:hard:slack_needed"
                    continue
                new_x[sqp.islack] = -z
            out = sqp.finish(w, p)
            n = pb.nv + pb.ng
            if out[-1] <= s.verify_tol and np.isfinite(out[:n]).all():
                return (
                    (out[: pb.nv], out[n:-1], "sqp:Solve_Succeeded", "sqp", (new_g, new_x)),
                    status,
                    iterations,
                )
            status = "sqp:check_failed"
            break
        return None, status, iterations

    def _unstick(self, road: RoadName, x0: np.ndarray, res: MPCResult) -> MPCResult:
        """Escape the HOCBF standstill deadlock at a road boundary ("creep" fallback).

        A vehicle that came to rest on its (backed-off) boundary while heading into it
        cannot move under the boundary HOCBF (at v = 0 steering has no effect and any
        forward motion lowers b), and stays there for ever. Then: creep at low speed
        with full steering away from the boundary; the heading turns within ~0.2 m of
        travel, well inside ``boundary_backoff_m``.
        """
        if not (res.success and x0[3] < 0.05 and np.nanmax(res.plan_x[:, 3]) < 0.05):
            return res
        seg = self.geometry.segment(
            road, self.geometry.arc_length(road, x0[0], x0[1]), self.settings.boundary_backoff_m
        )
        b_left = float(bf.boundary(x0, seg.left))
        b_right = float(bf.boundary(x0, seg.right))
        if min(b_left, b_right) > 0.02:
            return res
        tangent = np.pi if seg.kind == "line" else np.pi + np.arctan2(x0[0], seg.radius_m - x0[1])
        err = x0[2] - tangent
        # "left" is the inner side (the centre's side, to the right of travel on these
        # clockwise arcs): away from it is a larger heading (phi > 0), from "right" smaller
        turn = 1.0 if b_left < b_right else -1.0
        if abs(err) < 0.02 or np.sign(err) == turn:
            return res  # not heading into the boundary: a real stop (queue, merge), keep it
        u = np.array([min(0.5, self.limits.a_max_mps2), turn * self.limits.steer_max_rad])
        return replace(res, u=self.limits.clip_input(u), fallback="creep")

    def _result(
        self,
        key: Hashable,
        road: RoadName,
        x0: np.ndarray,
        accepted: _Accepted | None,
        status: str,
        iterations: int,
        solve_ms: float,
    ) -> MPCResult:
        pb = self.problem
        N = pb.N
        if accepted is None:
            # solver failure: never warm-start from it; apply a fallback that needs no solution
            prev = self._warm.pop(key, None)
            if self.settings.fallback in ("least_violation", "shifted_previous") and prev is not None:
                u, fb = prev.v[pb.iw[min(1, N - 1)]][:NU].copy(), "shifted_previous"
            else:
                u, fb = self.brake_input(road, x0), "brake"
            nan = float("nan")
            return MPCResult(
                u=self.limits.clip_input(u),
                status=status,
                success=False,
                infeasible=True,
                violated=(),
                reason=f"solver:{status}",
                iterations=iterations,
                solve_ms=solve_ms,
                slacks={n: nan for n in SAFETY},
                cbf={n: nan for n in CBF_NAMES},
                fallback=fb,
                solver="",
                plan_x=np.full((N + 1, NX), nan),
                plan_u=np.full((N, NU), nan),
            )
        v, cbf_val, status, solver, lam = accepted
        prev = self._warm.get(key)
        self._warm[key] = _Warm(v, lam)
        W = v[pb.iw_all]
        slacks = dict(zip(SAFETY, W[:, NU + NE :].max(axis=0).tolist(), strict=True))
        violated = tuple(n for n, s in slacks.items() if s > self.settings.slack_tol)
        u = W[0, :NU].copy()
        fb = None
        if violated and self.settings.fallback != "least_violation":
            fb = self.settings.fallback
            if fb == "shifted_previous" and prev is not None:
                u = prev.v[pb.iw[min(1, N - 1)]][:NU].copy()
            else:
                fb, u = "brake", self.brake_input(road, x0)
        elif violated:
            fb = "least_violation"
        cbf = dict(zip(CBF_NAMES, cbf_val.tolist(), strict=True))
        return MPCResult(
            u=self.limits.clip_input(u),
            status=status,
            success=True,
            infeasible=bool(violated),
            violated=violated,
            reason=("slack:" + ",".join(violated)) if violated else "",
            iterations=iterations,
            solve_ms=solve_ms,
            slacks=slacks,
            cbf=cbf,
            fallback=fb,
            solver=solver,
            plan_x=v[pb.ix_all],
            plan_u=W[:, :NU],
        )

    def brake_input(self, road: RoadName, x0: np.ndarray) -> np.ndarray:
        """The ``brake`` fallback: maximum braking with lane-keeping steer (inside the box)."""
        a = self.limits.a_min_mps2 if x0[3] > 0 else 0.0
        return np.array([a, self._lane_keep_steer(road, x0)])


def _step_back(x: np.ndarray, dt: float) -> tuple[float, float]:
    """Displacement (dx, dy) over the last ``dt`` at the current speed and heading."""
    return (x[3] * np.cos(x[2]) * dt, x[3] * np.sin(x[2]) * dt)


def _converged(stats: dict) -> bool:
    """Solved, or solved to the acceptable level (IPOPT's status, fatrop's flag 2)."""
    if stats.get("success"):
        return True
    if stats.get("return_status") == "Solved_To_Acceptable_Level":
        return True
    inner = stats.get("fatrop")
    return isinstance(inner, dict) and inner.get("return_flag") == 2


def _status(name: str, stats: dict) -> str:
    st = str(stats.get("return_status", "unknown"))
    if name == "fatrop" and not stats.get("success") and isinstance(stats.get("fatrop"), dict):
        inner = stats["fatrop"].get("return_flag", stats["fatrop"].get("return_status"))
        if inner is not None:
            st = f"{st}({inner})"
    return f"{name}:{st}"
