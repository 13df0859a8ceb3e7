"""The co-simulation core: SUMO hosts the traffic, every CAV runs its own MPC-CBF.

One `MergeSimulation` per process (libsumo runs one simulation per process). Each
step of ``dt`` (0.2 s):

1. new departures get our book-keeping; a CAV is taken over from SUMO and gets its
   initial speed v0 ~ U[v0_min, v0_max] from the run's seeded RNG (human-driven
   vehicles get it too, then SUMO's car-following drives them);
2. the order through MP (FIFO by scheduled arrival; FIFO by entry, i.e. SUMO's
   insertion, with ``sequencing = "fifo_entry"``; or SDF by distance to MP) and,
   per vehicle, i_p (the nearest vehicle ahead in its lane: of its own road -- also on
   the exit -- and, once the ego itself is past MP, any vehicle ahead on the exit; before
   that, a vehicle of the other road is the merge barrier's business) and
   i_c (the vehicle immediately ahead of it in the order, if it comes from the other
   road, kept until the first sample at or past MP);
3. the controller gives each CAV its θ; the CAVs' MPC-CBFs are solved in the order
   through MP, leaders first (one prebuilt NLP for all, warm-started per vehicle), and a
   neighbour that is a CAV already solved this step is predicted by its fresh plan
   (CAVs are connected: they share plans), any other one at constant speed along its
   lane (`control.prediction`);
4. the plant integrates all CAVs at once (`dynamics.plant_step`), the poses go to SUMO, SUMO
   steps (human drivers move, fuel and collisions are computed);
5. a vehicle whose arc length passes the end of the exit has left the CZ (the exit
   time is interpolated within the step) and is removed from SUMO.

Every vehicle-step becomes one `StepRow` (what ``steps.csv`` holds), from which
`metrics` computes everything; safety values are on the REAL trajectories: b_rear to
the real i_p, b_merge to the real i_c, exact boundary margins in metres. The rows of
each step go to the simulation's recorders (a run's metrics tally and steps.csv writer);
only the last step's are kept (``last_rows``), so memory does not grow with the run.

Positions are SUMO's: the FRONT bumper. The paper's vehicles are points; SUMO's have a
length (``vehicle.length_m``), so the rear-end barrier is taken from the follower's
front bumper to the leader's REAR bumper (front minus the length along its heading), in
the MPC and in the metrics alike: b_rear >= 0 then means no overlap at any speed. The
default length is 3 m: the merge barrier's spacing at MP (phi_r v + delta, front to
front, delta = 3.74 m (ref)) must leave no overlap at standstill and must satisfy the
rear-end barrier once the merged vehicle becomes i_p, which holds for length <= delta
- 0.02 v; SUMO's default 5-m car would overlap at MP below ~1 m/s. A clearance of
``barriers.rear_clearance_m`` (0.4 m) is added behind the leader's rear bumper: SUMO
measures bumper gaps along the lane, ours along the leader's heading, and in a slow
queue the two differ by ~0.1 m (length 3 m + 0.4 m still fits the merge spacing up to
17 m/s).
"""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from cavmerge.config import Scenario
from cavmerge.control import barriers as bf
from cavmerge.control.dynamics import plant_step
from cavmerge.control.entry import Braking, EntryCheck, braking_viable, check_entry, filter_viable
from cavmerge.control.geometry import MergeGeometry, RoadName, boundary_margins
from cavmerge.control.mpc import MPC, MPCResult
from cavmerge.control.prediction import MergeNeighbour, merge_neighbour, predict_states
from cavmerge.control.theta import Theta
from cavmerge.controllers import Controller, VehicleView
from cavmerge.cosim import fez
from cavmerge.cosim.bridge import SumoBridge
from cavmerge.cosim.demand import (
    Arrival,
    PoissonDemand,
    VehicleTypes,
    load_arrivals_csv,
    write_arrival_routes,
    write_poisson_routes,
)
from cavmerge.cosim.fez import FezVehicle
from cavmerge.cosim.network import build_network
from cavmerge.cosim.traffic import (
    Progress,
    Vehicle,
    advance,
    neighbours,
    neighbours_of,
    order_key,
    path_position,
    rear_point,
    unwrap_near,
)
from cavmerge.errors import ConfigError
from cavmerge.interrupts import raise_if_interrupted
from cavmerge.io import temporary_dir

log = logging.getLogger(__name__)

FILTER_BISECTIONS = 6  # the safety filter's search for the largest safe acceleration (to ~0.14 m/s^2)

SUMO_EXTRA_ARGS = (
    # a collision is a physical overlap of two vehicle bodies (SUMO's default also
    # counts any gap below the car-following minGap of 2.5 m as a collision)
    "--collision.mingap-factor", "0",
    # SUMO warns of an "emergency stop" for every controlled vehicle near the end of its
    # route (we remove it there ourselves)
    "--no-warnings", "true",
)  # fmt: skip


@dataclass
class Entrant:
    """A vehicle due at its road's origin that is not in the CZ yet (waiting, or inserted
    into SUMO and due to depart in its next step)."""

    vid: str
    road: RoadName
    is_cav: bool
    type_id: str
    scheduled_s: float  # its Poisson / table arrival [s]
    first_depart_s: float  # SUMO's first insertion [s]
    v0_mps: float
    lateral_offset_m: float | None = None
    heading_offset_rad: float | None = None


@dataclass
class StepRow:
    """One vehicle-step: the state at ``time_s`` and the input held until the next step."""

    time_s: float
    vehicle_id: str
    road: str
    is_cav: bool
    x_m: float
    y_m: float
    psi_rad: float
    v_mps: float
    a_mps2: float
    steer_rad: float
    s_m: float
    d_mp_m: float
    ip_id: str
    ic_id: str
    status: str
    infeasible: bool
    violated: str
    fallback: str
    solve_ms: float
    b_rear: float
    b_merge: float
    b_left: float
    b_right: float
    fuel_sumo_mg: float = 0.0
    collisions: int = 0
    theta: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class CavStep:
    """What the last step did to one CAV (`MergeSimulation.last_step`)."""

    row: StepRow  # its step row (the state at the start of the step, as steps.csv holds it)
    result: MPCResult  # its MPC solve
    u: np.ndarray  # the input the plant integrated (after ``perturb_input``, clipped)
    x_next: np.ndarray  # the plant state at the end of the step (also if it left the CZ then)
    theta: Theta  # the θ its MPC was given


InputPerturbation = Callable[[str, np.ndarray], np.ndarray]
ThetaOf = Callable[[VehicleView], Theta]  # an agent's θ from its view (`MergeSimulation.step`)
Neighbours = tuple[Vehicle | None, Vehicle | None]  # (i_p, i_c) of a vehicle
RowRecorder = Callable[[list[StepRow]], None]  # gets the rows of every step, once


def scenario_vehicle_types(scenario: Scenario) -> VehicleTypes:
    """The SUMO vehicle types of a scenario (CAV and human-driven)."""
    v = scenario.vehicle
    return VehicleTypes(
        length_m=v.length_m,
        accel_mps2=v.a_max_mps2,
        decel_mps2=-v.a_min_mps2,
        cav_max_speed_mps=v.v_max_mps,
        human_max_speed_mps=v.v_des_mps,
    )


class _NeighbourTable:
    """The vehicles of one step as flat lists, for the safety filter's neighbour search of every
    CAV (`MergeSimulation._braking_neighbours`): the same choices as its loop over the vehicles
    (`traffic.path_position` and the order through MP), by the same double operations, with
    the order through MP ranked once per step instead of its key asked for every pair."""

    def __init__(self, vs: list[Vehicle], geom: MergeGeometry, order_key: Callable[[Vehicle], tuple]) -> None:
        self.vs = vs
        self.index = {v.vid: i for i, v in enumerate(vs)}
        self.road = [v.road for v in vs]
        self.s = [v.s_m for v in vs]
        self.L = [geom.road(v.road).arc_length_m for v in vs]
        order = sorted(range(len(vs)), key=lambda i: order_key(vs[i]))  # keys are unique (ids)
        self.rank = [0] * len(vs)
        for r, i in enumerate(order):
            self.rank[i] = r

    def braking(self, veh: Vehicle, L: float) -> tuple[Vehicle | None, list[Vehicle]]:
        """(``veh``'s i_p: the nearest vehicle ahead on its path, or None (the first of equals, in
        the vehicles' order); the vehicles off its path ahead of it in the order while it is
        before MP, in the vehicles' order)."""
        i = self.index[veh.vid]
        s_i, road_i, rank_i = veh.s_m, self.road[i], self.rank[i]
        past, before = s_i > L, s_i < L
        lead, best = None, math.inf
        others = []
        for j, (road_j, s_j, L_j) in enumerate(zip(self.road, self.s, self.L, strict=True)):
            if j == i:
                continue
            if road_j == road_i:
                pos = s_j
            elif past and s_j > L_j:  # both on the exit
                pos = L + (s_j - L_j)
            else:
                if before and self.rank[j] < rank_i:
                    others.append(self.vs[j])
                continue
            if s_i < pos < best:
                lead, best = self.vs[j], pos
        return lead, others


class MergeSimulation:
    """A merge scenario co-simulated in SUMO; `run_to_end` or `step` until `done`.

    Optional keyword arguments (all off by default; `cavmerge run` uses none of them):

    * ``arrivals``: an arrival table given in memory, used instead of the scenario's
      demand (Poisson flows or ``demand.arrivals_csv``);
    * ``vehicle_types``: the SUMO vehicle types to write instead of the scenario's
      (`scenario_vehicle_types`), e.g. other human-driver parameters;
    * ``perturb_input``: ``(vid, u) -> u`` applied to every CAV's MPC input before
      the plant (e.g. actuation noise); the result is clipped to the control box and
      is what the plant integrates and the step rows record;
    * ``cap_table_v0``: also cap a table arrival's v0 at the safe arrival speed (as
      Poisson arrivals are), so that no arrival starts outside the rear-end safe set;
    * ``bridge``: the (not yet started) `SumoBridge` to run SUMO with (default: libsumo);
    * ``recorders``: called with the rows (`StepRow`) of every step once it is complete
      (e.g. `metrics.StepTally.add`, `steplog.StepLog.add`, or a list's ``extend`` to keep
      them all); the simulation itself keeps only the last step's, ``last_rows``.
    """

    def __init__(
        self,
        scenario: Scenario,
        controller: Controller,
        seed: int,
        work_dir: Path | None = None,
        mpc: MPC | None = None,
        *,
        arrivals: Sequence[Arrival] | None = None,
        vehicle_types: VehicleTypes | None = None,
        perturb_input: InputPerturbation | None = None,
        cap_table_v0: bool = False,
        bridge: SumoBridge | None = None,
        recorders: Sequence[RowRecorder] = (),
    ) -> None:
        self.sc = scenario
        self.controller = controller
        self.seed = int(seed)
        self.geom = scenario.geometry_params()
        self.limits = scenario.limits()
        self.barrier = scenario.barrier_params()
        self.mpc = mpc or MPC(self.geom, self.limits, self.barrier, scenario.mpc_settings())
        # the step and the horizon are the MPC's (an injected one's, not the scenario's)
        self.dt = self.mpc.settings.dt_s
        self.N = self.mpc.settings.horizon
        # the rear-end barrier's leader point: its rear bumper plus a standstill clearance
        self.length_m = scenario.vehicle.length_m + scenario.barriers.rear_clearance_m
        self.rng = np.random.default_rng(self.seed)
        self._tmp = temporary_dir("cavmerge_run_") if work_dir is None else None
        self.work_dir = Path(work_dir) if work_dir is not None else Path(self._tmp.name)
        self.bridge = bridge if bridge is not None else SumoBridge()  # e.g. SumoBridge("front", "traci")
        self.vehicles: dict[str, Vehicle] = {}
        self.finished: list[Vehicle] = []
        self.recorders = list(recorders)
        self.last_rows: list[StepRow] = []  # the rows of the last step, in the order of `vehicles`
        self.collision_pairs: set[tuple[str, str]] = set()  # distinct colliding pairs (ids sorted)
        # a controller's θ fallback: its CAVs' solves infeasible with their θ, and those of them
        # a fallback θ made feasible (`_solve_with_fallback`)
        self.theta_fallback_counts = {"first_infeasible": 0, "rescued": 0}
        self.n_target = scenario.demand.n_vehicles
        self.time_s = 0.0
        self._started = False
        self._arrivals = None if arrivals is None else list(arrivals)
        self._vehicle_types = vehicle_types
        self.perturb_input = perturb_input
        self.cap_table_v0 = cap_table_v0
        self._admit_pending = True  # the departures of the last SUMO step are still to take over
        # entry admission: vehicles waiting at each origin (FIFO per road), and those inserted
        # into SUMO that depart in its next step
        self.waiting: dict[RoadName, deque[Entrant]] = {"main": deque(), "merge": deque()}
        self._inserted: dict[str, Entrant] = {}
        # entry.mode "fez": the vehicles in each road's feasibility enforcement zone
        self.fez: dict[RoadName, list[FezVehicle]] = {"main": [], "merge": []}
        self._fez_entrants: dict[str, Entrant] = {}
        self.gain_max = scenario.theta_bounds.gains[1]
        self._last: dict[str, CavStep] = {}  # the last step of each CAV solved in it (`last_step`)
        # current-state values asked for many times a step (each CAV's neighbours, filter, rows), by
        # (kind, road, the state's bytes): a pure function of its key, so a hit is the same value;
        # emptied at every step
        self._memo: dict[tuple[object, ...], object] = {}
        self._table: _NeighbourTable | None = None  # during `_solve_cavs` only

    # ------------------------------------------------------------- lifecycle
    def start(self) -> None:
        net = build_network(self.geom)
        routes = self.work_dir / "demand.rou.xml"
        d = self.sc.demand
        if self._arrivals is not None:
            if not self._arrivals:
                raise ConfigError("the arrival table given to MergeSimulation has no rows")
            self.n_target = min(self.n_target, len(self._arrivals))
            write_arrival_routes(routes, self._arrivals, self._vtypes())
        elif d.arrivals_csv is not None:
            arrivals: list[Arrival] = load_arrivals_csv(d.arrivals_csv)
            if not arrivals:
                raise ConfigError(f"demand.arrivals_csv: {d.arrivals_csv} has no rows")
            self.n_target = min(self.n_target, len(arrivals))
            write_arrival_routes(routes, arrivals, self._vtypes())
        else:
            write_poisson_routes(
                routes,
                PoissonDemand(
                    d,
                    max_vehicles_per_road=d.n_vehicles,
                    # SUMO checks the insertion gap at this speed; the real v0 is set just after
                    depart_speed_mps=d.v0_min_mps,
                ),
                self._vtypes(),
            )
        self.bridge.start(
            net,
            routes,
            seed=self.seed,
            step_length=self.dt,
            extra_args=SUMO_EXTRA_ARGS,
            # SUMO's own XML outputs (`[sumo] outputs`) in the scratch folder, for the run folder's writer
            outputs=self.bridge.output_paths(self.work_dir, self.sc.sumo.outputs),
        )
        self.time_s = self.bridge.time
        # no warm start carries over from a run before (an MPC given to several runs: a
        # vehicle id of this run may have been solved in the last one)
        self.mpc.reset()
        self._started = True
        self._admit_pending = True

    def _vtypes(self) -> VehicleTypes:
        return self._vehicle_types or scenario_vehicle_types(self.sc)

    def close(self) -> None:
        if self._started:
            self.bridge.close()
            self._started = False
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None

    def __enter__(self) -> MergeSimulation:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def done(self) -> bool:
        return len(self.finished) >= self.n_target or self.time_s >= self.sc.demand.time_cap_s

    def run_to_end(self, progress: object | None = None, on_step: Callable[[], None] | None = None) -> None:
        """Step until N vehicles have left the CZ or the time cap; ``progress``: a tqdm bar;
        ``on_step``: called after every step (e.g. to colour the vehicles in sumo-gui)."""
        while not self.done:
            before = len(self.finished)
            self.step()
            raise_if_interrupted()  # a Ctrl-C deferred during the step (`cavmerge.interrupts`)
            if on_step is not None:
                on_step()
            if progress is not None and len(self.finished) > before:
                progress.update(min(len(self.finished), self.n_target) - before)  # type: ignore[attr-defined]

    # ------------------------------------------------------------------ step
    def admit(self) -> None:
        """Take over the vehicles SUMO inserted in its last step (once; `step` does it too).

        Call it between steps to see new arrivals in `vehicles` and `view` before the next
        `step` controls them."""
        if not self._started:
            raise RuntimeError("MergeSimulation.admit() before start()")
        if self._admit_pending:
            self._admit_pending = False
            self._admit()
            if self.sc.entry.mode == "admission":
                self._release()

    def _admit(self) -> None:
        lo, hi = self.sc.demand.v0_min_mps, self.sc.demand.v0_max_mps
        mode = self.sc.entry.mode
        entering: list[tuple[Vehicle, Entrant]] = []
        for dep in self.bridge.departed():
            ent = self._inserted.pop(dep.vid, None)
            if ent is None:  # a new arrival (one v0 draw per arrival, in SUMO's insertion order)
                v0 = float(self.rng.uniform(lo, hi)) if dep.v0_mps is None else float(dep.v0_mps)
                ent = Entrant(
                    vid=dep.vid,
                    road=dep.road,
                    is_cav=dep.is_cav,
                    type_id=dep.type_id,
                    scheduled_s=dep.scheduled_s,
                    first_depart_s=dep.depart_s,
                    v0_mps=v0,
                    lateral_offset_m=dep.lateral_offset_m,
                    heading_offset_rad=dep.heading_offset_rad,
                )
                # a CAV under admission keeps its v0 and waits instead; any other arrival's v0
                # is capped so that it starts inside the rear-end safe set
                if not (mode == "admission" and ent.is_cav) and (dep.v0_mps is None or self.cap_table_v0):
                    x, y, _, s0 = self._entry_pose(ent, self.bridge.pose(ent.vid))
                    ent.v0_mps = min(v0, self._safe_arrival_speed(ent.road, x, y, s0))
                if mode == "fez":  # it arrives at the start of the FEZ, not at the origin
                    self.bridge.withdraw(ent.vid)
                    self._enter_fez(ent)
                    continue
                queue = self.waiting[ent.road]
                if mode == "admission" and queue:  # behind those already waiting on its road
                    self.bridge.withdraw(ent.vid)
                    queue.append(ent)
                    continue
            entering.append((self._entering_vehicle(ent, dep.depart_s, self.bridge.pose(ent.vid)), ent))
        # in the order through MP, so that each entry is checked against all that are ahead of it
        for veh, ent in sorted(entering, key=lambda pair: self._order_key(pair[0])):
            ip, ic = self._neighbours_of(veh, [*self.vehicles.values(), veh])
            veh.entry = self._contract(veh, ip, ic)
            if mode == "admission" and not self._admissible(veh):  # wait, first in its road's queue
                self.bridge.withdraw(veh.vid)
                self.waiting[veh.road].appendleft(ent)
                continue
            self._fez_entrants.pop(veh.vid, None)
            if veh.is_cav:
                self.bridge.take_control(veh.vid, v_mps=float(veh.x[3]))
            else:
                self.bridge.set_speed_now(veh.vid, float(veh.x[3]))
            self.vehicles[veh.vid] = veh

    def _release(self) -> None:
        """Insert the first waiting vehicle of each road whose entry now meets the contract
        (it departs in the next SUMO step, where `_admit` checks it once more)."""
        for road, queue in self.waiting.items():
            if not queue or any(e.road == road for e in self._inserted.values()):
                continue
            ent = queue[0]
            veh = self._entering_vehicle(ent, self.time_s)
            veh.entry = self._contract(veh, *self._neighbours_of(veh, [*self.vehicles.values(), veh]))
            if self._admissible(veh):
                queue.popleft()
                self.bridge.insert(ent.vid, road, ent.type_id, self.sc.demand.v0_min_mps)
                self._inserted[ent.vid] = ent

    # ------------------------------------------------------------------ FEZ
    def _enter_fez(self, ent: Entrant) -> None:
        self._fez_entrants[ent.vid] = ent
        p0 = -self.sc.entry.fez_length_m
        self.fez[ent.road].append(FezVehicle(ent.vid, ent.road, p0, ent.v0_mps, ent.v0_mps))

    def _fez_leaders(self, f: FezVehicle) -> tuple[float, float, float, float]:
        """(rear gap [m], its leader's speed, merge gap [m], its predecessor's speed) of FEZ
        vehicle ``f`` (`cavmerge.cosim.fez`); ``inf`` gaps where there is no such vehicle."""
        road, other = f.road, ("merge" if f.road == "main" else "main")

        # (position along the road from its origin [m], speed) of every vehicle of a road
        def on(r: str) -> list[tuple[float, float, str]]:
            pts = [(v.s_m, float(v.x[3]), v.vid) for v in self.vehicles.values() if v.road == r]
            pts += [(0.0, e.v0_mps, e.vid) for e in self._inserted.values() if e.road == r]
            return pts + [(g.p_m, g.v_mps, g.vid) for g in self.fez[r] if g is not f]

        ahead = [pv for pv in on(road) if pv[0] > f.p_m]
        rear_gap, rear_v = math.inf, 0.0
        if ahead:
            pos, rear_v, _ = min(ahead)
            rear_gap = pos - self.length_m - f.p_m
        L_r, L_o = self.geom.road(road).arc_length_m, self.geom.road(other).arc_length_m
        d_f = L_r - f.p_m
        # the predecessor: nearest ahead by distance to MP; level with f, the one that comes
        # first in the order through MP (ties by id, as the order key breaks them)
        preds = [(L_o - pos, v) for pos, v, vid in on(other) if (L_o - pos, vid) < (d_f, f.vid)]
        merge_gap, merge_v = math.inf, 0.0
        if preds:
            d_c, merge_v = max(preds)
            merge_gap = d_f - d_c
        return rear_gap, rear_v, merge_gap, merge_v

    def _fez_step(self) -> None:
        """Advance every FEZ vehicle by one step (inputs from the states now), then insert into
        SUMO those that reached their origin (they appear in the CZ at the next state)."""
        lim = self.limits
        accel = {
            f.vid: fez.acceleration(
                f, *self._fez_leaders(f), self.barrier.delta_m, lim.a_min_mps2, lim.a_max_mps2
            )
            for fs in self.fez.values()
            for f in fs
        }
        for road, fs in self.fez.items():
            for f in list(fs):
                fez.advance(f, accel[f.vid], self.dt, lim.v_max_mps)
                if f.p_m >= 0.0:
                    fs.remove(f)
                    ent = self._fez_entrants[f.vid]
                    ent.v0_mps = f.v_mps
                    self.bridge.insert(
                        f.vid, road, ent.type_id, self.sc.demand.v0_min_mps, depart_pos_m=f.p_m
                    )
                    self._inserted[f.vid] = ent

    def _admissible(self, veh: Vehicle) -> bool:
        """Admission. ``entry.check = "viable"`` (default): every entering vehicle, CAV or human
        driver, enters only when it can brake to a stop keeping its barriers while its
        neighbours brake as hard as they may (`control.entry.braking_viable`), a CAV also when
        its entry meets the contract; ``"contract"``: a CAV when it meets the contract, a human
        driver as soon as it is first in its road's queue."""
        if self.sc.entry.check == "contract":
            return not veh.is_cav or (veh.entry is not None and veh.entry.ok)
        if veh.is_cav and not (veh.entry is not None and veh.entry.ok):
            return False
        return self._viable(veh)

    def _decel(self, v: Vehicle) -> float:
        """The hardest braking [m/s^2, > 0] vehicle ``v`` may do: a CAV's control box, a human
        driver's emergency deceleration (SUMO's ``emergencyDecel``)."""
        return -self.limits.a_min_mps2 if v.is_cav else self._vtypes().emergency_decel_mps2

    def _braking_neighbours(
        self, veh: Vehicle, applied: dict[str, MPCResult] | None = None
    ) -> tuple[Braking | None, tuple[Braking, ...]]:
        """(its i_p: the nearest vehicle ahead on ``veh``'s path, `traffic.path_position`; every
        vehicle of the other road ahead of ``veh`` in the order, also one already past MP,
        while ``veh`` is before MP), as `braking_viable` takes them; ``applied``: the results of the
        CAVs already solved this step, whose input over the step is known."""
        applied = applied or {}

        def hold(o: Vehicle) -> float | None:  # its acceleration over this step, once solved
            res = applied.get(o.vid)
            return None if res is None else float(res.u[0])

        L = self.geom.road(veh.road).arc_length_m
        table = self._table
        if table is not None and veh.vid in table.index:
            lead, others = table.braking(veh, L)
        else:
            lead, best = None, math.inf
            key = self._order_key(veh)
            others = []
            for o in self.vehicles.values():
                if o is veh:
                    continue
                pos = path_position(veh, o, self.geom)  # i_p's definition: same road, or both on the exit
                if pos is not None:
                    if veh.s_m < pos < best:
                        lead, best = o, pos
                elif veh.s_m < L and self._order_key(o) < key:  # the merge barrier's, also past MP
                    others.append(o)
        ics = []
        memo = self._memo  # a merge predecessor's Braking is the same for every ego of the step
        for o in others:
            h = hold(o)
            key = ("ic", o.vid, h)
            b = memo.get(key)
            if b is None:
                L_o = self.geom.road(o.road).arc_length_m
                b = memo[key] = Braking(L_o - o.s_m, self._lane_speed(o.road, o.x), self._decel(o), h)
            ics.append(b)  # type: ignore[arg-type]
        ip = None
        if lead is not None:  # the gap as the rear-end barrier measures it (along the leader's heading)
            gap = self._rear_gap(veh, lead.road, lead.x)
            ip = Braking(veh.s_m + gap, self._lane_speed(lead.road, lead.x), self._decel(lead), hold(lead))
        return ip, tuple(ics)

    def _lane_speed(self, road: RoadName, x: np.ndarray) -> float:
        """The speed along its lane [m/s] of a vehicle of ``road`` in state ``x``: v cos(heading -
        lane tangent), its progress (memoised per state, `_memo`)."""
        key = ("lane", road, x.tobytes())
        v = self._memo.get(key) if x.dtype == np.float64 else None
        if v is None:
            xf = x.tolist()
            tangent = self.geom.heading(road, self.geom.arc_length(road, xf[0], xf[1]))
            v = self._memo[key] = xf[3] * max(math.cos(xf[2] - tangent), 0.0)
        return v  # type: ignore[return-value]

    def _rear_gap(self, veh: Vehicle, road: RoadName, x: np.ndarray) -> float:
        """The gap [m] from ``veh``'s front to the rear point of a leader of ``road`` in state
        ``x``, as the rear-end barrier measures it (along the leader's lane heading)."""
        b = float(bf.rear_end(veh.x, self._rear_point(road, x), self.barrier))
        return math.sqrt(max(b + float(veh.x[3]) ** 2, 0.0) * self.barrier.ellipse_a2_s2)

    def _viable(
        self,
        veh: Vehicle,
        accel_mps2: float | None = None,
        neighbours: tuple[Braking | None, tuple[Braking, ...]] | None = None,
    ) -> bool:
        """`braking_viable` for ``veh``: braking now, or after holding ``accel_mps2`` for one
        step; ``neighbours``: its `_braking_neighbours` (found here if not given)."""
        ip, ics = self._braking_neighbours(veh) if neighbours is None else neighbours
        return braking_viable(
            veh.s_m, float(veh.x[3]), self.geom.road(veh.road).arc_length_m, -self.limits.a_min_mps2,
            self.barrier, ip, ics,
            travel_s=0.0 if accel_mps2 is None else self.dt, accel_mps2=accel_mps2 or 0.0,
            ic_rear_m=self.length_m,
        )  # fmt: skip

    def _safety_filter(self, veh: Vehicle, res: MPCResult, applied: dict[str, MPCResult]) -> MPCResult:
        """The backup (``mpc.safety_filter = true``): the MPC's input is applied when the ego
        can still brake to a stop after it, keeping its barriers while its neighbours brake
        (`braking_viable`; ``applied``: the results of the CAVs solved before it this step);
        else the largest acceleration down to ``a_min`` that keeps that (bisection), with
        lane-keeping steer, marked ``fallback = "backup"``; on an infeasible step whose
        least-violation solution passes, its acceleration with lane-keeping steer (also
        ``"backup"``): that solution's steer is not held by the boundary barriers. From a
        state that passes, braking always passes again (a neighbour that brakes later or less
        is only further ahead), so a CAV that entered viable keeps its barriers whatever θ and
        the MPC's verdict, under the assumptions of docs/method.md §3.1."""
        a_min = self.limits.a_min_mps2
        a0 = float(res.u[0])
        nb = self._braking_neighbours(veh, applied)  # once: the bisection only moves the ego's input
        # is a0 viable, and if not, the largest viable acceleration (viability is monotone in
        # the acceleration: a bisection), in one call (`entry.filter_viable`)
        viable, a = filter_viable(
            veh.s_m, float(veh.x[3]), self.geom.road(veh.road).arc_length_m, -a_min, self.barrier, nb,
            self.dt, a0, a_min, FILTER_BISECTIONS, self.length_m,
        )  # fmt: skip
        if viable:
            if res.fallback != "least_violation":
                return res
            # an infeasible step's steer is not held by the boundary barriers (the least-violation
            # solution trades them against the violated condition): its acceleration, with
            # lane-keeping steer (a CAV entering closing on its i_c swerved 2.5 m to the left edge
            # over three such steps and crossed it by 0.16 m)
            a = a0
        # the backup's steer keeps the lane (the braking fallback's): the MPC's steer was chosen
        # for its own acceleration and plan, which the trimmed input no longer follows
        steer = float(self.mpc.brake_input(veh.road, veh.x)[1])
        # "backup" on the MPC's own solution (least-violation or not); after a fallback that had
        # no solution (brake, shifted_previous, creep), both are named
        fb = "backup" if res.fallback in (None, "least_violation") else f"{res.fallback}+backup"
        return replace(res, u=self.limits.clip_input(np.array([a, steer])), fallback=fb)

    def _entry_pose(
        self, ent: Entrant, sumo_pose: tuple[float, float, float, float] | None = None
    ) -> tuple[float, float, float, float]:
        """(x, y, psi, s) of ``ent`` entering the CZ: at SUMO's departure pose if given (its
        front bumper on the origin), else at the road's origin; on the lane centre with the
        lane's heading, or moved by a table's lateral / heading offset."""
        if sumo_pose is None:
            s0 = 0.0
            x, y = self.geom.point(ent.road, s0)
        else:
            x, y = sumo_pose[0], sumo_pose[1]
            s0 = self.geom.arc_length(ent.road, x, y)
        h = self.geom.heading(ent.road, s0)
        if ent.lateral_offset_m or ent.heading_offset_rad:
            px, py = self.geom.point(ent.road, s0)
            off = ent.lateral_offset_m or 0.0
            return px + off * math.sin(h), py - off * math.cos(h), h + (ent.heading_offset_rad or 0.0), s0
        return x, y, h, s0

    def _entering_vehicle(
        self, ent: Entrant, now_s: float, sumo_pose: tuple[float, float, float, float] | None = None
    ) -> Vehicle:
        """``ent`` as a vehicle entering the CZ at ``now_s`` (its entry contract's values only
        where `_release` asks for them: `_admit` checks a batch in the order through MP)."""
        x, y, psi, s0 = self._entry_pose(ent, sumo_pose)
        veh = Vehicle(
            vid=ent.vid,
            road=ent.road,
            is_cav=ent.is_cav,
            arrival_s=ent.scheduled_s,
            depart_s=now_s,
            x=np.array([x, y, psi, ent.v0_mps]),
            s_m=s0,
            d_prev_m=self.geom.road(ent.road).arc_length_m - s0,
            admission_wait_s=now_s - ent.first_depart_s,
        )
        if ent.vid in self._fez_entrants:  # the CZ's metrics start at the origin; the FEZ is apart
            veh.fez_time_s, veh.arrival_s, veh.admission_wait_s = now_s - ent.scheduled_s, now_s, 0.0
        return veh

    def _contract(self, veh: Vehicle, ip: Vehicle | None, ic: Vehicle | None) -> EntryCheck:
        arc = self.geom.road(veh.road)
        return check_entry(
            veh.x,
            arc.radius_m,
            arc.arc_length_m,
            self.limits,
            self.barrier,
            self.gain_max,
            None if ip is None else self._rear_point(ip.road, ip.x),
            None if ic is None else (self.geom.road(ic.road).arc_length_m - ic.s_m, float(ic.x[3])),
        )

    def _safe_arrival_speed(self, road: RoadName, x: float, y: float, s0: float) -> float:
        """Highest speed [m/s] at which a new arrival starts inside the rear-end safe set.

        A Poisson arrival's v0 ~ U[v0_min, v0_max] is capped at 80% of the speed where b_rear to
        the nearest vehicle ahead on its road is 0 (SUMO's own insertion check only keeps
        the vehicles from overlapping): an arrival cannot start already unsafe.
        """
        ahead = [v for v in self.vehicles.values() if v.road == road and v.s_m > s0]
        if not ahead:
            return math.inf
        lead_veh = min(ahead, key=lambda v: v.s_m)
        lead = self._rear_point(lead_veh.road, lead_veh.x)
        at_rest = np.array([x, y, self.geom.heading(road, s0), 0.0])
        return 0.8 * math.sqrt(max(float(bf.rear_end(at_rest, lead, self.barrier)), 0.0))

    def _rear_point(self, road: RoadName, states: np.ndarray) -> np.ndarray:
        """The leader's point in the rear-end barrier (`traffic.rear_point`); a single state's is
        memoised (`_memo`: the rear-end gap, the view and the step row of a step ask for it), and
        a fresh copy returned."""
        if states.shape != (4,) or states.dtype != np.float64:
            return rear_point(self.geom, road, states, self.length_m)
        key = ("rear", road, states.tobytes())
        rp = self._memo.get(key)
        if rp is None:
            rp = self._memo[key] = rear_point(self.geom, road, states, self.length_m)
        return rp.copy()  # type: ignore[union-attr]

    def _order_key(self, v: Vehicle) -> tuple:
        """Position in the order through MP (`traffic.order_key`, the scenario's sequencing)."""
        return order_key(v, self.sc.sequencing, self.geom)

    def _predicted_accel(self, other: Vehicle) -> float:
        """The constant acceleration [m/s^2] ``other`` is predicted at when it has no plan of this
        step (`control.prediction`): 0 for a CAV, braking for a human driver."""
        return 0.0 if other.is_cav else -self.sc.vehicle.hdv_predicted_decel_mps2

    def _plan(self, other: Vehicle, results: dict[str, MPCResult]) -> np.ndarray | None:
        """``other``'s fresh MPC plan of this step, states at stages 0..N-1, if it has one."""
        res = results.get(other.vid)
        if res is None:
            return None
        key = ("finite", other.vid)  # the step's results do not change once solved
        finite = self._memo.get(key)
        if finite is None or finite[0] is not res:
            finite = self._memo[key] = (res, bool(np.isfinite(res.plan_x).all()))
        return res.plan_x[: self.N] if finite[1] else None

    def _predict(self, ip: Vehicle | None, results: dict[str, MPCResult]) -> np.ndarray | None:
        """i_p's REAR bumper over the horizon: its plan if it is a CAV solved this step, else
        constant speed along its lane."""
        if ip is None:
            return None
        plan = self._plan(ip, results)
        if plan is None:
            plan = predict_states(self.geom, ip.road, ip.x, self.N, self.dt, self._predicted_accel(ip))
        return self._rear_point(ip.road, plan)

    def _merge_pred(self, ic: Vehicle | None, results: dict[str, MPCResult]) -> MergeNeighbour | None:
        """i_c's distance to MP and speed over the horizon (plan or constant speed)."""
        if ic is None:
            return None
        plan = self._plan(ic, results)
        if plan is None:
            return merge_neighbour(self.geom, ic.road, ic.x, self.N, self.dt, self._predicted_accel(ic))
        L = self.geom.road(ic.road).arc_length_m
        d = np.array([L - s for s in self.geom.arc_lengths(ic.road, plan[:, :2].tolist())])
        return MergeNeighbour(d, plan[:, 3].copy())

    def neighbours(self) -> dict[str, Neighbours]:
        """(i_p, i_c) of every vehicle in the CZ now, by id (None: none)."""
        return self._neighbours()

    def _neighbours(self) -> dict[str, tuple[Vehicle | None, Vehicle | None]]:
        """(i_p, i_c) of every vehicle in the CZ (`traffic.neighbours`)."""
        return neighbours(self.vehicles.values(), self.sc.sequencing, self.geom)

    def _neighbours_of(self, ego: Vehicle, vs: Sequence[Vehicle]) -> tuple[Vehicle | None, Vehicle | None]:
        """(i_p, i_c) of ``ego`` among ``vs`` (which holds ``ego``)."""
        return neighbours_of(ego, vs, self.sc.sequencing, self.geom)

    def _view(self, v: Vehicle, ip: Vehicle | None, ic: Vehicle | None) -> VehicleView:
        return VehicleView(
            vid=v.vid,
            road=v.road,
            x=v.x.copy(),
            u_prev=v.u_prev.copy(),
            ip=None if ip is None else ip.x.copy(),
            ic=None if ic is None else ic.x.copy(),
            ic_road=None if ic is None else ic.road,
            time_s=self.time_s,
            ip_id=None if ip is None else ip.vid,
            ic_id=None if ic is None else ic.vid,
            ip_rear=None if ip is None else self._rear_point(ip.road, ip.x),
            ic_d_mp_m=None if ic is None else self.geom.road(ic.road).arc_length_m - ic.s_m,
        )

    def view(self, vid: str, neighbours: Mapping[str, Neighbours] | None = None) -> VehicleView:
        """What the controller sees of vehicle ``vid`` (in the CZ) at the current state
        (``neighbours``: `neighbours()` of the current state, if already at hand)."""
        ip, ic = (neighbours if neighbours is not None else self._neighbours())[vid]
        return self._view(self.vehicles[vid], ip, ic)

    def _safety(self, veh: Vehicle, ip: Vehicle | None, ic: Vehicle | None) -> dict[str, float]:
        """Real safety values of ``veh``'s current state (NaN for an absent neighbour)."""
        left, right = boundary_margins(self.geom, veh.road, veh.x[0], veh.x[1])
        b_merge = math.nan
        if ic is not None:
            d_c = self.geom.road(ic.road).arc_length_m - ic.s_m
            arc = self.geom.road(veh.road)
            b_merge = float(bf.merge(veh.x, d_c, arc.radius_m, arc.arc_length_m, self.barrier, np))
        b_rear = (
            math.nan
            if ip is None
            else float(bf.rear_end(veh.x, self._rear_point(ip.road, ip.x), self.barrier))
        )
        return {"b_rear": b_rear, "b_merge": b_merge, "b_left": left, "b_right": right}

    def safety(self, vid: str, neighbours: Mapping[str, Neighbours] | None = None) -> dict[str, float]:
        """``b_rear`` [m^2/s^2] to the real i_p, ``b_merge`` [m] to the real i_c, ``b_left``,
        ``b_right`` [m] of vehicle ``vid`` (in the CZ) now, as the step rows hold them
        (``neighbours``: `neighbours()` of the current state, if already at hand)."""
        ip, ic = (neighbours if neighbours is not None else self._neighbours())[vid]
        return self._safety(self.vehicles[vid], ip, ic)

    def step(self, agents: Mapping[str, ThetaOf] | None = None) -> None:
        """One co-simulation step of ``dt``, in its named phases: admission; the CAVs' θ, MPC
        solves and safety filter (`_solve_cavs`); the inputs applied (`_applied`); the step rows
        (`_rows`); the FEZ; the plant and the poses to SUMO (`_plant`); SUMO's step; collisions
        (`_count_collisions`); every vehicle moved to the next sample (`_advance_all`); the
        recorders. ``agents``: the θ of some CAVs by id, from their view (an env's ego: its
        action), instead of the controller's; the controller gets the other CAVs' views."""
        if not self._started:
            raise RuntimeError("MergeSimulation.step() before start()")
        self._memo.clear()  # bounded: one step's states (a hit is exact at any time)
        self.admit()
        t = self.time_s
        nb = self._neighbours()
        cavs = [v for v in self.vehicles.values() if v.is_cav]
        results, theta_of = self._solve_cavs(cavs, nb, agents or {})
        applied = self._applied(results)
        rows = self._rows(t, nb, results, applied, theta_of)
        if self.sc.entry.mode == "fez":
            self._fez_step()
        plant_next = self._plant(cavs, applied)
        self.bridge.step()
        self._admit_pending = True
        self.time_s = self.bridge.time
        self._count_collisions(rows)
        done = self._advance_all(t, rows, plant_next)
        self._last = {
            vid: CavStep(rows[vid], res, applied[vid], plant_next[vid], theta_of[vid])
            for vid, res in results.items()
        }
        self.last_rows = done
        for record in self.recorders:
            record(done)

    def _solve_cavs(
        self,
        cavs: list[Vehicle],
        nb: dict[str, tuple[Vehicle | None, Vehicle | None]],
        agents: Mapping[str, ThetaOf],
    ) -> tuple[dict[str, MPCResult], dict[str, Theta]]:
        """θ for every CAV (its agent's, else the controller's), then their MPC-CBFs in the order
        through MP, leaders first (a neighbour solved before is predicted by its fresh plan), each
        through the safety filter when it is on: (results by id, θ by id)."""
        views = [self._view(v, *nb[v.vid]) for v in cavs]
        ctrl_views = [v for v in views if v.vid not in agents]
        thetas = self.controller.thetas(ctrl_views) if ctrl_views else []
        theta_of = dict(zip((v.vid for v in ctrl_views), thetas, strict=True))
        theta_of.update({v.vid: agents[v.vid](v) for v in views if v.vid in agents})
        # a controller's θ fallback (the rl controller's, where its policy file asks for it):
        # the θ to try, in turn, when a CAV's solve with its θ is infeasible
        fallback = getattr(self.controller, "fallback_thetas", None)
        view_of = {v.vid: v for v in ctrl_views} if fallback is not None else {}
        results: dict[str, MPCResult] = {}
        # the vehicles and their states are fixed until the plant step: the safety filter's
        # neighbour search reads them from one table for all CAVs
        if self.sc.mpc.safety_filter:  # (its only reader)
            self._table = _NeighbourTable(list(self.vehicles.values()), self.geom, self._order_key)
        try:
            for veh in sorted(cavs, key=lambda v: self._order_key(v)):  # leaders first
                ip, ic = nb[veh.vid]
                ip_pred, ic_pred = self._predict(ip, results), self._merge_pred(ic, results)
                if veh.vid in view_of:
                    res = self._solve_with_fallback(veh, theta_of, view_of[veh.vid], ip_pred, ic_pred)
                else:
                    res = self.mpc.solve(veh.vid, veh.x, veh.road, theta_of[veh.vid], ip_pred, ic_pred)
                if self.sc.mpc.safety_filter:
                    res = self._safety_filter(veh, res, results)
                results[veh.vid] = res
        finally:
            self._table = None
        return results, theta_of

    def _solve_with_fallback(
        self, veh: Vehicle, theta_of: dict[str, Theta], view: VehicleView, ip_pred, ic_pred
    ) -> MPCResult:
        """The CAV's solve with its θ; when infeasible, with each θ of the controller's
        ``fallback_thetas(view)`` in turn (`MPC.solve_first_feasible`), the first feasible one
        kept and recorded as the step's θ; counted in ``theta_fallback_counts``."""
        tried: list[Theta] = []

        def fallbacks() -> list[Theta]:
            tried.extend(self.controller.fallback_thetas(view))
            return tried

        res, i = self.mpc.solve_first_feasible(
            veh.vid, veh.x, veh.road, theta_of[veh.vid], fallbacks, ip_pred, ic_pred
        )
        if i != 0:
            self.theta_fallback_counts["first_infeasible"] += 1
        if i:
            self.theta_fallback_counts["rescued"] += 1
            theta_of[veh.vid] = tried[i - 1]
        return res

    def _applied(self, results: dict[str, MPCResult]) -> dict[str, np.ndarray]:
        """The input each CAV's plant integrates: its result's, through ``perturb_input`` (clipped)."""
        applied: dict[str, np.ndarray] = {vid: res.u for vid, res in results.items()}
        if self.perturb_input is not None:
            for vid, u in applied.items():
                applied[vid] = self.limits.clip_input(self.perturb_input(vid, u.copy()))
        return applied

    def _rows(
        self,
        t: float,
        nb: dict[str, tuple[Vehicle | None, Vehicle | None]],
        results: dict[str, MPCResult],
        applied: dict[str, np.ndarray],
        theta_of: dict[str, Theta],
    ) -> dict[str, StepRow]:
        """Every vehicle's `StepRow` of the step starting at ``t`` (its state, the input held,
        the MPC's verdict, the real safety values), by id."""
        rows: dict[str, StepRow] = {}
        for veh in self.vehicles.values():
            ip, ic = nb[veh.vid]
            res = results.get(veh.vid)
            u = applied[veh.vid] if res is not None else np.array([self.bridge.acceleration(veh.vid), np.nan])
            safety = self._safety(veh, ip, ic)
            theta = theta_of[veh.vid].as_dict() if res is not None else {}
            rows[veh.vid] = StepRow(
                time_s=round(t, 6),
                vehicle_id=veh.vid,
                road=veh.road,
                is_cav=veh.is_cav,
                x_m=float(veh.x[0]),
                y_m=float(veh.x[1]),
                psi_rad=float(veh.x[2]),
                v_mps=float(veh.x[3]),
                a_mps2=float(u[0]),
                steer_rad=float(u[1]),
                s_m=veh.s_m,
                d_mp_m=self.geom.road(veh.road).arc_length_m - veh.s_m,
                ip_id="" if ip is None else ip.vid,
                ic_id="" if ic is None else ic.vid,
                status="human" if res is None else res.status,
                infeasible=False if res is None else res.infeasible,
                violated="" if res is None else "|".join(res.violated),
                fallback="" if res is None or res.fallback is None else res.fallback,
                solve_ms=math.nan if res is None else res.solve_ms,
                b_rear=safety["b_rear"],
                b_merge=safety["b_merge"],
                b_left=safety["b_left"],
                b_right=safety["b_right"],
                theta=theta,
            )
        return rows

    def _plant(self, cavs: list[Vehicle], applied: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """All CAVs integrated at once over the step (`dynamics.plant_step`), their poses written
        to SUMO: the next plant state by id."""
        plant_next: dict[str, np.ndarray] = {}
        if cavs:
            X = np.stack([v.x for v in cavs])
            U = np.stack([applied[v.vid] for v in cavs])
            X_next = plant_step(X, U, self.dt, self.limits)
            for veh, xn, u in zip(cavs, X_next, U, strict=True):
                plant_next[veh.vid] = xn
                veh.u_prev = u.copy()
                self.bridge.set_pose(veh.vid, xn[0], xn[1], xn[2], xn[3])
        return plant_next

    def _count_collisions(self, rows: dict[str, StepRow]) -> None:
        """One event per colliding pair: SUMO reports an overlap at every step it lasts, and the
        row of the step it begins counts it, for each of the two."""
        for col in self.bridge.collisions():
            pair = tuple(sorted((col.collider, col.victim)))
            if pair in self.collision_pairs:
                continue
            self.collision_pairs.add(pair)  # type: ignore[arg-type]
            for vid in pair:
                if vid in rows:
                    rows[vid].collisions += 1
                if vid in self.vehicles:
                    self.vehicles[vid].collisions += 1

    def _advance_all(
        self, t: float, rows: dict[str, StepRow], plant_next: dict[str, np.ndarray]
    ) -> list[StepRow]:
        """SUMO's fuel into the rows, then every vehicle to its next sample (a CAV's plant state,
        a human driver's SUMO pose; one SUMO let arrive leaves): the step's rows, in order.

        The step a vehicle leaves the CZ in counts no SUMO fuel: a human driver SUMO let arrive
        cannot be read any more, and a CAV's is not counted either (its pose at the end of
        that step is past the end of the exit, where SUMO holds it at the end of its route)."""
        gone = set(self.bridge.arrived())
        done: list[StepRow] = []
        for veh in list(self.vehicles.values()):
            row = rows[veh.vid]
            done.append(row)
            if veh.is_cav:
                x_next = plant_next[veh.vid]
            elif veh.vid in gone:
                x_next = None
            else:
                x_next = np.array(self.bridge.pose(veh.vid))
                x_next[2] = unwrap_near(x_next[2], veh.x[2])
            p = None if x_next is None else advance(self.geom, veh.road, veh.s_m, x_next, t, self.dt)
            leaves = veh.vid in gone or (veh.is_cav and p is not None and p.exit_s is not None)
            row.fuel_sumo_mg = 0.0 if leaves else self.bridge.fuel_rate_mgps(veh.vid) * self.dt
            self._advance(veh, t, x_next, p, gone)
        return done

    def last_step(self, vid: str) -> CavStep | None:
        """CAV ``vid``'s last step (its row, MPC result, applied input and next plant state), or
        None if it was not controlled in the last step (a human driver, a new arrival)."""
        return self._last.get(vid)

    def _advance(
        self, veh: Vehicle, t: float, x_next: np.ndarray | None, p: Progress | None, gone: set[str]
    ) -> None:
        """Move book-keeping to the next sample ``x_next`` (``p``: `traffic.advance` to it; both
        None for a vehicle SUMO let arrive); MP crossing and CZ exit."""
        if p is None:  # a human-driven vehicle SUMO let arrive at the end of its route
            veh.exit_s = t + self.dt
            self._finish(veh)
            return
        if p.mp_s is not None and veh.mp_s is None:
            veh.mp_s = p.mp_s
        veh.d_prev_m = p.d_prev_m
        if p.exit_s is not None:
            veh.exit_s = p.exit_s
            if veh.vid not in gone:
                self.bridge.remove(veh.vid)
            self._finish(veh)
            return
        veh.x = x_next
        veh.s_m = p.s_m

    def _finish(self, veh: Vehicle) -> None:
        self.mpc.reset(veh.vid)
        del self.vehicles[veh.vid]
        self.finished.append(veh)
