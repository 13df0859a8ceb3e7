"""Metrics per vehicle and per run (SPEC §9), computed from the recorded vehicle-steps.

Every metric comes from the real trajectories (`cosim.simulation.StepRow`, the content of
``steps.csv``), one row per vehicle and 0.2 s step, the input held over the step:

* travel time = CZ exit - CZ arrival (the scheduled Poisson/table arrival, so SUMO's
  insertion delay counts); time to merge = MP crossing - arrival (both crossings
  interpolated within their step);
* ½u² = sum of ½ a² dt; polynomial fuel (Kamal model, (ref) coefficients) = sum of
  f_v(v, a) dt with v at the start of the step. Cruise fuel counts always; the
  acceleration term only while a > 0. (The reference counts nothing at all while
  a < 0; we keep the engine's cruise consumption, which the model defines for v.)
* SUMO fuel = SUMO's emission device (HBEFA4/default) on the speed and acceleration we
  wrote, summed over the steps in the CZ [mg];
* infeasible steps, in total and per safety constraint (``solver`` when no solution);
  ``infeasible_at_entry`` counts those of them in the unbroken run of infeasible steps
  that begins at the vehicle's first step in the CZ (0 if its first solve is feasible):
  mostly an arrival that starts outside a safe set (or just inside and closing fast),
  typically within δ of the vehicle from the other road it must follow through MP, which
  no θ makes feasible at once (at s = 0 the merge barrier's derivative does not depend on
  the input): this part of the total measures the arrival process and the physics of the
  return (braking) more than the tuning of the controller;
* entry (SPEC §9): ``admission_wait_s`` (held at the origin by the admission,
  ``entry.mode = "admission"``), ``fez_time_s`` (time in the feasibility enforcement
  zone, ``"fez"``), ``unsafe_at_entry_<b>`` (1 if the first state in the CZ lies outside
  the safe set of barrier b) and ``entry_contract_ok`` (the entry contract of
  `control.entry` at that state: safe sets and first-step CBF conditions satisfiable);
* safety: min b_rear to the real i_p, b_merge interpolated to the MP crossing against
  the real i_c, min exact boundary margin [m], SUMO collisions, each over the states
  from the vehicle's first state inside that barrier's safe set on (an arrival outside
  a safe set is an entry effect, counted by ``unsafe_at_entry``, until it is inside). A
  breach is a value below -1e-6; ``breaches`` counts (vehicle, constraint) pairs that
  breached.

Run summaries are over the CAVs (mean, sample std (ddof 1) over vehicles; totals).

A run gathers its metrics as it goes (`StepTally`: per vehicle, sums, counts, minima and
the MP crossing, one step row at a time), so no step row has to be kept in memory; the
functions over row lists (`vehicle_metrics`, `since_inside`, ...) give the same values
from recorded rows.
"""

from __future__ import annotations

import itertools
import math
from array import array
from collections.abc import Iterable, Sequence
from typing import Any

from cavmerge.control.mpc import SAFETY

POLY_OMEGA = (0.1569, 0.02450, -7.415e-4, 5.975e-5)  # (ref) cruise [mL/s, mL/m, mL s/m^2, mL s^2/m^3]
POLY_R = (0.07224, 0.09681, 0.001075)  # (ref) acceleration term [mL s/m, mL s^2/m^2, mL s^3/m^3]
BREACH_TOL = 1e-6
ENTRY_BARRIERS = ("rear", "merge", "left", "right")  # step-row columns b_<name>

VEHICLE_COLUMNS = (
    "vehicle_id", "road", "is_cav", "arrival_time_s", "depart_time_s", "mp_time_s", "exit_time_s",
    "travel_time_s", "time_to_merge_s", "half_u2", "fuel_ml", "fuel_sumo_mg", "infeasible_steps",
    *(f"infeasible_{c}" for c in (*SAFETY, "solver")), "infeasible_at_entry",
    "admission_wait_s", "fez_time_s", *(f"unsafe_at_entry_{b}" for b in ENTRY_BARRIERS), "entry_contract_ok",
    "min_b_rear", "b_merge_at_mp", "min_boundary_margin_m", "collisions", "breaches", "steps",
)  # fmt: skip

SUMMARY_COLUMNS = (
    "controller", "seed", "n_vehicles", "travel_time_s_mean", "travel_time_s_std", "time_to_merge_s_mean",
    "half_u2_mean", "half_u2_std", "fuel_ml_mean", "fuel_ml_std", "fuel_sumo_mg_mean", "fuel_sumo_mg_std",
    "traffic_n_vehicles", "traffic_travel_time_s_mean", "traffic_half_u2_mean", "traffic_fuel_ml_mean",
    "infeasible_total", *(f"infeasible_{c}" for c in (*SAFETY, "solver")), "infeasible_at_entry",
    "admission_wait_s_mean", "admission_wait_s_max", "fez_time_s_mean", "unsafe_at_entry",
    "entry_contract_violations", "breaches", "collisions",
    "cavs_not_counted", "infeasible_not_counted", "breaches_not_counted", "in_zone_at_cap",
    "theta_fallback_tried", "theta_fallback_rescued",
    "min_b_rear", "min_b_merge_at_mp", "min_boundary_margin_m", "solve_ms_median", "solve_ms_p95",
    "wall_s",
)  # fmt: skip


# docs/reference.md's tables (`tools/gen_reference.py`): column -> (unit, meaning), in column order
VEHICLE_COLUMN_DOCS: dict[str, tuple[str, str]] = {
    "vehicle_id": ("–", "SUMO vehicle id"),
    "road": ("–", "main or merge"),
    "is_cav": ("0/1", "1 for a CAV, 0 for a human-driven vehicle"),
    "arrival_time_s": (
        "s",
        "scheduled arrival (the CZ arrival of the metrics; fez: the arrival at the origin)",
    ),
    "depart_time_s": ("s", "the actual entry into the CZ (SUMO's insertion)"),
    "mp_time_s": ("s", "MP crossing time, interpolated within its step (nan if none)"),
    "exit_time_s": ("s", "CZ exit time, interpolated within its step"),
    "travel_time_s": ("s", "exit − arrival (SUMO's insertion delay and the admission wait count)"),
    "time_to_merge_s": ("s", "MP crossing − arrival"),
    "half_u2": ("m²/s³", "Σ ½ a² dt over the vehicle's steps"),
    "fuel_ml": ("mL", "polynomial (Kamal) fuel, Σ f(v, a) dt with v at the start of the step"),
    "fuel_sumo_mg": (
        "mg",
        "SUMO's emission device (HBEFA4/default) on the speed and acceleration written to SUMO, "
        "summed over the steps in the CZ but the one the vehicle leaves it in",
    ),
    "infeasible_steps": ("steps", "steps whose MPC-CBF was infeasible"),
    **{
        f"infeasible_{c}": (
            "steps",
            f"infeasible steps whose {c} slack exceeded mpc.slack_tol (a step can count for several)",
        )
        for c in SAFETY
    },
    "infeasible_solver": ("steps", "infeasible steps without a solution (solver failure)"),
    "infeasible_at_entry": (
        "steps",
        "the part of infeasible_steps in the unbroken run of infeasible steps from the vehicle's first "
        "step in the CZ: mostly an arrival that starts outside a safe set, or just inside and closing "
        "fast, which no θ makes feasible at once",
    ),
    "admission_wait_s": (
        "s",
        "time held at the origin by the admission (entry.mode = admission; 0 otherwise)",
    ),
    "fez_time_s": ("s", "time in the feasibility enforcement zone (entry.mode = fez; nan otherwise)"),
    **{
        f"unsafe_at_entry_{b}": (
            "0/1",
            f"the first state in the CZ lies outside the {b} barrier's safe set (b < −1e-6)",
        )
        for b in ENTRY_BARRIERS
    },
    "entry_contract_ok": (
        "0/1",
        "the entry contract held at the first state in the CZ (`control.entry`: inside the rear-end and "
        "merge safe sets, first-step CBF conditions satisfiable for some θ within the bounds; checked for "
        "every vehicle, enforced for CAVs under admission)",
    ),
    "min_b_rear": (
        "m²/s²",
        "minimum rear-end barrier b1 to the real i_p, from the first state inside its safe set on (nan if "
        "never one)",
    ),
    "b_merge_at_mp": (
        "m",
        "merge barrier b2 against the real i_c, interpolated to the MP crossing (nan if no i_c, or never "
        "inside the merge safe set before MP)",
    ),
    "min_boundary_margin_m": (
        "m",
        "minimum exact distance to the left or right road boundary, from the first state inside the lane on",
    ),
    "collisions": ("–", "SUMO-reported collisions the vehicle took part in (the vehicles it collided with)"),
    "breaches": ("–", "how many of min_b_rear, b_merge_at_mp, min_boundary_margin_m are below −1e-6"),
    "steps": ("steps", "number of recorded vehicle-steps (its rows in steps.csv)"),
}

SUMMARY_COLUMN_DOCS: dict[str, tuple[str, str]] = {
    "controller": ("–", "controller name"),
    "seed": ("–", "seed of the run"),
    "n_vehicles": ("veh", "CAVs that left the CZ (among the first demand.n_vehicles vehicles to leave)"),
    "travel_time_s_mean": ("s", "travel time, mean over the CAVs"),
    "travel_time_s_std": ("s", "travel time, sample std (ddof 1) over the CAVs"),
    "time_to_merge_s_mean": ("s", "time to merge, mean"),
    "half_u2_mean": ("m²/s³", "½u², mean"),
    "half_u2_std": ("m²/s³", "½u², sample std"),
    "fuel_ml_mean": ("mL", "polynomial fuel, mean"),
    "fuel_ml_std": ("mL", "polynomial fuel, sample std"),
    "fuel_sumo_mg_mean": ("mg", "SUMO fuel, mean"),
    "fuel_sumo_mg_std": ("mg", "SUMO fuel, sample std"),
    "traffic_n_vehicles": (
        "veh",
        "every vehicle that left the CZ, CAVs and human-driven (the first demand.n_vehicles to leave)",
    ),
    "traffic_travel_time_s_mean": ("s", "travel time, mean over every vehicle of traffic_n_vehicles"),
    "traffic_half_u2_mean": ("m²/s³", "½u², mean over every vehicle of traffic_n_vehicles"),
    "traffic_fuel_ml_mean": (
        "mL",
        "polynomial fuel, mean over every vehicle of traffic_n_vehicles (with human drivers: what the CAVs' "
        "driving costs or saves the others shows here, not in fuel_ml_mean)",
    ),
    "infeasible_total": ("steps", "Σ infeasible_steps"),
    **{f"infeasible_{c}": ("steps", f"Σ of the vehicles' infeasible_{c}") for c in (*SAFETY, "solver")},
    "infeasible_at_entry": ("steps", "Σ of the vehicles' infeasible_at_entry"),
    "admission_wait_s_mean": ("s", "admission wait, mean"),
    "admission_wait_s_max": ("s", "admission wait, maximum"),
    "fez_time_s_mean": ("s", "time in the FEZ, mean (nan unless entry.mode = fez)"),
    "unsafe_at_entry": (
        "–",
        "Σ of the unsafe_at_entry_* columns: (vehicle, barrier) pairs that entered outside the safe set",
    ),
    "entry_contract_violations": ("veh", "CAVs whose entry did not meet the contract"),
    "breaches": ("–", "Σ breaches: (vehicle, constraint) pairs that breached"),
    "collisions": (
        "–",
        "colliding pairs SUMO reported during the run, one event per pair (all vehicles, human-driven "
        "included)",
    ),
    "cavs_not_counted": (
        "veh",
        "CAVs that entered but are not among the first n_vehicles to leave (still in the CZ at the end, or "
        "left later)",
    ),
    "infeasible_not_counted": (
        "steps",
        "their infeasible steps: infeasible_total + infeasible_not_counted is every infeasible CAV step of "
        "the run",
    ),
    "breaches_not_counted": ("–", "their breaches"),
    "in_zone_at_cap": (
        "veh",
        "vehicles still in the CZ when the run stopped at time_cap_s before n_vehicles had left (a deadlock "
        "or "
        "a queue that did not clear: a failure, not a result; also said on stderr)",
    ),
    "theta_fallback_tried": (
        "steps",
        "CAV steps whose solve with the controller's θ was infeasible and were solved again with its θ "
        "fallback (rl with theta_fallback on; 0 for every other controller), every CAV of the run",
    ),
    "theta_fallback_rescued": (
        "steps",
        "of those, the steps a fallback θ made feasible (each counts as feasible in infeasible_total; "
        "tried - rescued are infeasible)",
    ),
    "min_b_rear": ("m²/s²", "minimum of the vehicles' min_b_rear"),
    "min_b_merge_at_mp": ("m", "minimum of the vehicles' b_merge_at_mp"),
    "min_boundary_margin_m": ("m", "minimum of the vehicles' min_boundary_margin_m"),
    "solve_ms_median": ("ms", "median MPC solve time of these CAVs (timing)"),
    "solve_ms_p95": ("ms", "95th percentile of the MPC solve times (timing)"),
    "wall_s": (
        "s",
        "wall time of the simulation, from its set-up (SUMO start) to its end, metrics and writing excluded "
        "(timing)",
    ),
}


def fuel_rate_ml_s(v: float, a: float) -> float:
    """Kamal polynomial fuel rate [mL/s]: cruise always, acceleration term for a > 0."""
    w0, w1, w2, w3 = POLY_OMEGA
    r0, r1, r2 = POLY_R
    cruise = w0 + w1 * v + w2 * v * v + w3 * v**3
    accel = (r0 + r1 * v + r2 * v * v) * a if a > 0 else 0.0
    return cruise + accel


def _min(values: Iterable[float]) -> float:
    vals = [v for v in values if not math.isnan(v)]
    return min(vals) if vals else math.nan


def value_at_mp(d0_m: float, b0: float, d1_m: float, b1: float) -> float:
    """``b`` linearly interpolated to d_MP = 0 between a sample at distance ``d0_m`` > 0 to MP
    and the next one at ``d1_m`` <= 0; NaN if MP is not between them or either b is NaN (no
    vehicle merged ahead from the other road)."""
    if not d0_m > 0 >= d1_m or math.isnan(b0) or math.isnan(b1):
        return math.nan
    w = d0_m / (d0_m - d1_m)
    return (1 - w) * b0 + w * b1


def merge_value_at_crossing(rows: Sequence[Any]) -> float:
    """b_merge linearly interpolated to d_MP = 0 between the two samples around MP."""
    for r0, r1 in itertools.pairwise(rows):
        if r0.d_mp_m > 0 >= r1.d_mp_m:
            return value_at_mp(r0.d_mp_m, r0.b_merge, r1.d_mp_m, r1.b_merge)
    return math.nan


def since_inside(values: Sequence[float]) -> list[float]:
    """The values from the first one inside the safe set (>= -BREACH_TOL) on, NaNs dropped: a
    breach counts only once the vehicle has been inside that barrier's safe set (an arrival
    that starts outside is an entry effect, `unsafe_at_entry`, not a breach)."""
    vals = [v for v in values if not math.isnan(v)]
    for k, v in enumerate(vals):
        if v >= -BREACH_TOL:
            return vals[k:]
    return []


def merge_at_mp_since_inside(rows: Sequence[Any]) -> float:
    """`merge_value_at_crossing`, or NaN if the vehicle was never inside the merge safe set
    before MP (then its value at MP is an entry effect, not a breach)."""
    before = [r.b_merge for r in rows if r.d_mp_m > 0]
    return merge_value_at_crossing(rows) if since_inside(before) else math.nan


def unsafe_at_entry(rows: Sequence[Any], barrier: str) -> int:
    """1 if the first state in the CZ (first row, time order) lies outside the safe set of
    ``b_<barrier>`` (NaN, no neighbour: inside), else 0."""
    if not rows:
        return 0
    return _outside(getattr(rows[0], f"b_{barrier}"))


def _outside(b: float) -> int:
    return int(not math.isnan(b) and b < -BREACH_TOL)


def infeasible_at_entry(rows: Sequence[Any]) -> int:
    """Length of the unbroken run of infeasible steps that starts at the first row (time order)."""
    n = 0
    for r in rows:
        if not r.infeasible:
            break
        n += 1
    return n


class _MinSinceInside:
    """`_min(since_inside(values))`, one value at a time."""

    __slots__ = ("inside", "value")

    def __init__(self) -> None:
        self.inside = False
        self.value = math.nan

    def add(self, v: float) -> None:
        if math.isnan(v):
            return
        if not self.inside:
            if v < -BREACH_TOL:
                return
            self.inside, self.value = True, v
        elif v < self.value:  # as `min`: the first of equal values stays
            self.value = v


class Breaches:
    """The breach detector: one vehicle's real safety values, one sample at a time in time
    order, breached as the metrics define it (module doc): ``b_rear`` and the boundary margin
    ``min(b_left, b_right)`` once their minimum since the vehicle was first inside that safe
    set falls below ``-BREACH_TOL``; ``b_merge`` when its value interpolated to the MP crossing
    is below it after a sample inside before MP. Each constraint breaches at most once per
    vehicle. The metrics (`VehicleSteps`, over the step rows), the study env and the
    three-vehicle env (over the ego's states) use this one class."""

    __slots__ = ("_crossed", "_margin", "_merge_at_mp", "_merge_inside", "_prev", "_rear")

    NAMES = ("rear", "merge", "boundary")  # what `add` returns (the env's ``info["breached"]``)

    def __init__(self) -> None:
        self._rear = _MinSinceInside()
        self._margin = _MinSinceInside()
        self._merge_inside = False  # inside the merge safe set at a sample before MP
        self._crossed = False
        self._merge_at_mp = math.nan
        self._prev: tuple[float, float] | None = None  # (d_mp_m, b_merge) of the last sample

    def add(self, d_mp_m: float, b_rear: float, b_merge: float, b_left: float, b_right: float) -> list[str]:
        """The next sample: [m] to MP, b_rear [m^2/s^2], b_merge, b_left, b_right [m] (NaN: no
        neighbour). Returns the constraints (`NAMES`) that breach at this sample."""
        out = []
        if _crosses(self._rear, b_rear):
            out.append("rear")
        d, b = d_mp_m, b_merge
        if d > 0 and not math.isnan(b) and b >= -BREACH_TOL:
            self._merge_inside = True
        if self._prev is not None and not self._crossed and self._prev[0] > 0 >= d:
            self._crossed = True
            self._merge_at_mp = value_at_mp(*self._prev, d, b)
            if self.b_merge_at_mp < -BREACH_TOL:
                out.append("merge")
        self._prev = (d, b)
        if _crosses(self._margin, min(b_left, b_right)):
            out.append("boundary")
        return out

    @property
    def min_b_rear(self) -> float:
        return self._rear.value

    @property
    def min_boundary_margin_m(self) -> float:
        return self._margin.value

    @property
    def b_merge_at_mp(self) -> float:
        """`merge_at_mp_since_inside` of the samples added."""
        return self._merge_at_mp if self._merge_inside else math.nan


def _crosses(m: _MinSinceInside, v: float) -> bool:
    """Add ``v`` to ``m``; True if its minimum since inside falls below -BREACH_TOL now."""
    before = m.value
    m.add(v)
    return m.value < -BREACH_TOL and not before < -BREACH_TOL


class VehicleSteps:
    """What the metrics of one vehicle need of its steps, gathered one step (row) at a time
    in time order: sums, counts, minima and the MP crossing, no row kept. The only part that
    grows with the vehicle's time in the CZ is ``solve_ms`` (8 bytes a solved step), kept
    for the run's exact solve-time median and 95th percentile."""

    __slots__ = (
        "_leading",
        "breaches",
        "collisions",
        "dt",
        "fuel_ml",
        "fuel_sumo_mg",
        "half_u2",
        "infeasible",
        "infeasible_at_entry",
        "infeasible_steps",
        "solve_ms",
        "steps",
        "unsafe_at_entry",
    )  # fmt: skip

    def __init__(self, dt: float) -> None:
        self.dt = dt
        self.steps = 0
        # sums start at the int 0 as `sum` does (a vehicle without steps has 0, not 0.0)
        self.half_u2: float = 0
        self.fuel_ml: float = 0
        self.fuel_sumo_mg: float = 0
        self.collisions = 0
        self.infeasible_steps = 0
        self.infeasible = {c: 0 for c in (*SAFETY, "solver")}
        self.infeasible_at_entry = 0
        self._leading = True  # still in the run of infeasible steps from the first one
        self.unsafe_at_entry = dict.fromkeys(ENTRY_BARRIERS, 0)
        self.breaches = Breaches()
        self.solve_ms = array("d")

    def add(self, r: Any) -> None:
        """One step row of this vehicle (the next in time)."""
        dt = self.dt
        if self.steps == 0:
            for b in ENTRY_BARRIERS:
                self.unsafe_at_entry[b] = _outside(getattr(r, f"b_{b}"))
        self.steps += 1
        self.half_u2 += 0.5 * r.a_mps2**2 * dt
        self.fuel_ml += fuel_rate_ml_s(r.v_mps, r.a_mps2) * dt
        self.fuel_sumo_mg += r.fuel_sumo_mg
        self.collisions += r.collisions
        if r.infeasible:
            self.infeasible_steps += 1
            for n in r.violated.split("|") if r.violated else ["solver"]:
                self.infeasible[n] += 1
            if self._leading:
                self.infeasible_at_entry += 1
        else:
            self._leading = False
        self.breaches.add(r.d_mp_m, r.b_rear, r.b_merge, r.b_left, r.b_right)
        if not math.isnan(r.solve_ms):
            self.solve_ms.append(r.solve_ms)

    @property
    def min_b_rear(self) -> float:
        return self.breaches.min_b_rear

    @property
    def min_boundary_margin_m(self) -> float:
        return self.breaches.min_boundary_margin_m

    @property
    def b_merge_at_mp(self) -> float:
        """`merge_at_mp_since_inside` of the rows added."""
        return self.breaches.b_merge_at_mp


class StepTally:
    """The metrics' state of a run, per vehicle (`VehicleSteps`), fed the step rows as the
    run goes (``add``: e.g. a `MergeSimulation` recorder): the step rows themselves need
    not be kept."""

    def __init__(self, dt: float) -> None:
        self.dt = dt
        self.by_vehicle: dict[str, VehicleSteps] = {}

    def add(self, rows: Iterable[Any]) -> None:
        """Rows of one step (or more, in time order per vehicle)."""
        for r in rows:
            acc = self.by_vehicle.get(r.vehicle_id)
            if acc is None:
                acc = self.by_vehicle[r.vehicle_id] = VehicleSteps(self.dt)
            acc.add(r)

    @classmethod
    def of(cls, rows: Iterable[Any], dt: float) -> StepTally:
        """The tally of recorded rows in any order (sorted by time per vehicle)."""
        tally = cls(dt)
        tally.add(sorted(rows, key=lambda r: r.time_s))
        return tally

    def steps_of(self, vid: str) -> VehicleSteps:
        return self.by_vehicle.get(vid) or VehicleSteps(self.dt)

    def vehicle_metrics(self, vehicles: Sequence[Any]) -> list[dict[str, Any]]:
        """One dict per vehicle (columns `VEHICLE_COLUMNS`)."""
        return [_vehicle_row(veh, self.steps_of(veh.vid)) for veh in vehicles]


def _vehicle_row(veh: Any, vs: VehicleSteps) -> dict[str, Any]:
    m = {
        "vehicle_id": veh.vid,
        "road": veh.road,
        "is_cav": int(veh.is_cav),
        "arrival_time_s": veh.arrival_s,
        "depart_time_s": veh.depart_s,
        "mp_time_s": math.nan if veh.mp_s is None else veh.mp_s,
        "exit_time_s": math.nan if veh.exit_s is None else veh.exit_s,
        "travel_time_s": math.nan if veh.exit_s is None else veh.exit_s - veh.arrival_s,
        "time_to_merge_s": math.nan if veh.mp_s is None else veh.mp_s - veh.arrival_s,
        "half_u2": vs.half_u2,
        "fuel_ml": vs.fuel_ml,
        "fuel_sumo_mg": vs.fuel_sumo_mg,
        "infeasible_steps": vs.infeasible_steps,
        **{f"infeasible_{c}": n for c, n in vs.infeasible.items()},
        "infeasible_at_entry": vs.infeasible_at_entry,
        "admission_wait_s": veh.admission_wait_s,
        "fez_time_s": veh.fez_time_s,
        **{f"unsafe_at_entry_{b}": n for b, n in vs.unsafe_at_entry.items()},
        "entry_contract_ok": math.nan if veh.entry is None else int(veh.entry.ok),
        "min_b_rear": vs.min_b_rear,
        "b_merge_at_mp": vs.b_merge_at_mp,
        "min_boundary_margin_m": vs.min_boundary_margin_m,
        "collisions": vs.collisions,
        "steps": vs.steps,
    }
    m["breaches"] = sum(
        1 for k in ("min_b_rear", "b_merge_at_mp", "min_boundary_margin_m") if m[k] < -BREACH_TOL
    )
    return m


def vehicle_metrics(vehicles: Sequence[Any], rows: Sequence[Any], dt: float) -> list[dict[str, Any]]:
    """One dict per vehicle (columns `VEHICLE_COLUMNS`) from recorded step rows (a run
    gathers them as it goes: `StepTally`)."""
    return StepTally.of(rows, dt).vehicle_metrics(vehicles)


def solve_ms_stats(steps: StepTally, vids: Iterable[str]) -> tuple[float, float]:
    """(median, 95th percentile) [ms] of the solve times of vehicles ``vids``' steps (NaN for
    none): the values of pandas' ``median`` and ``quantile(0.95)`` (linear), from one float
    array of them all, partitioned in place. A run of 5000 vehicles has ~600k solve times:
    as a list of Python floats and the copies pandas makes of it, they were the largest part
    of its peak memory (~25 MB at the very end; the soak of docs/reliability.md)."""
    import numpy as np

    arrays = [np.frombuffer(steps.steps_of(vid).solve_ms) for vid in vids]
    if not arrays:
        return math.nan, math.nan
    solve = np.concatenate(arrays)
    del arrays  # the views lock the tally's arrays against appends
    if not solve.size:
        return math.nan, math.nan
    median = float(np.median(solve, overwrite_input=True))
    return median, float(np.percentile(solve, 95.0, overwrite_input=True))


def column_stat(values: Sequence[Any], how: str) -> float:
    """``mean``, ``std`` (sample, ddof 1), ``min`` or ``max`` of one column's values (None and
    NaN left out; NaN when nothing, or one value for ``std``, is left): the doubles of pandas'
    ``Series.astype(float)`` reductions (its nanops without bottleneck: NaN set to 0, one
    float64 ``sum``, divided by the count; the variance in two passes), without pandas on a
    run's path (issue 28). tests/test_metrics.py compares the two."""
    import numpy as np

    x = np.array([math.nan if v is None else float(v) for v in values], dtype=np.float64)
    mask = np.isnan(x)
    count = np.float64(x.size - int(mask.sum()))
    if how in ("min", "max"):  # NaN set to the other end, as pandas does
        np.putmask(x, mask, math.inf if how == "min" else -math.inf)
        return float(getattr(x, how)()) if count else math.nan
    np.putmask(x, mask, 0.0)
    if how == "mean":
        return float(x.sum(dtype=np.float64) / count) if count else math.nan
    if how != "std":
        raise ValueError(f"unknown statistic {how!r}")
    if count <= 1:
        return math.nan
    sqr = (x.sum(dtype=np.float64) / count - x) ** 2
    np.putmask(sqr, mask, 0.0)
    return float(np.sqrt(sqr.sum(dtype=np.float64) / (count - np.float64(1))))


def count_collisions(vehicle_rows: Iterable[dict[str, Any]]) -> int:
    """Colliding pairs among ``vehicle_rows``, one event per pair: each vehicle's
    ``collisions`` is the number of distinct vehicles it collided with, so a pair is counted
    twice over the rows of both."""
    return sum(int(m["collisions"]) for m in vehicle_rows) // 2


def run_summary(
    vehicle_rows: Sequence[dict[str, Any]],
    steps: StepTally,
    controller: str,
    seed: int,
    wall_s: float,
) -> dict[str, Any]:
    """One summary row (columns `SUMMARY_COLUMNS`) over the CAVs of a run (``steps``: the
    run's `StepTally`, for the solve times of those CAVs' steps)."""
    cav = [m for m in vehicle_rows if m["is_cav"]]
    solve_median, solve_p95 = solve_ms_stats(steps, {m["vehicle_id"] for m in cav})

    def stat(column: str, how: str, rows: Sequence[dict[str, Any]] = cav) -> float:
        """``how`` of ``column`` over ``rows`` (the CAVs by default); NaNs left out, NaN when
        nothing is left."""
        return column_stat([m.get(column) for m in rows], how)

    def total(column: str) -> int:
        return int(sum(v for m in cav if (v := m.get(column)) is not None and v == v))

    s = {
        "controller": controller,
        "seed": seed,
        "n_vehicles": len(cav),
        "travel_time_s_mean": stat("travel_time_s", "mean"),
        "travel_time_s_std": stat("travel_time_s", "std"),
        "time_to_merge_s_mean": stat("time_to_merge_s", "mean"),
        "half_u2_mean": stat("half_u2", "mean"),
        "half_u2_std": stat("half_u2", "std"),
        "fuel_ml_mean": stat("fuel_ml", "mean"),
        "fuel_ml_std": stat("fuel_ml", "std"),
        "fuel_sumo_mg_mean": stat("fuel_sumo_mg", "mean"),
        "fuel_sumo_mg_std": stat("fuel_sumo_mg", "std"),
        # the traffic: every vehicle of the rows, the human drivers' included
        "traffic_n_vehicles": len(vehicle_rows),
        "traffic_travel_time_s_mean": stat("travel_time_s", "mean", vehicle_rows),
        "traffic_half_u2_mean": stat("half_u2", "mean", vehicle_rows),
        "traffic_fuel_ml_mean": stat("fuel_ml", "mean", vehicle_rows),
        "infeasible_total": total("infeasible_steps"),
        **{f"infeasible_{c}": total(f"infeasible_{c}") for c in (*SAFETY, "solver")},
        "infeasible_at_entry": total("infeasible_at_entry"),
        "admission_wait_s_mean": stat("admission_wait_s", "mean"),
        "admission_wait_s_max": stat("admission_wait_s", "max"),
        "fez_time_s_mean": stat("fez_time_s", "mean"),
        "unsafe_at_entry": int(sum(total(f"unsafe_at_entry_{b}") for b in ENTRY_BARRIERS)),
        "entry_contract_violations": sum(1 for m in cav if m.get("entry_contract_ok") == 0),
        "breaches": total("breaches"),
        # colliding pairs: each vehicle row counts the pairs it is in (`experiment.summarise`
        # sets SUMO's pairs of the whole run, human drivers' included)
        "collisions": count_collisions(vehicle_rows),
        # filled by `experiment.summarise`: the CAVs that entered but are not among the first
        # n_vehicles to finish (0 here: a summary of given vehicle rows only), and the vehicles
        # left in the CZ when a run stopped at its time cap
        "cavs_not_counted": 0,
        "infeasible_not_counted": 0,
        "breaches_not_counted": 0,
        "in_zone_at_cap": 0,
        "theta_fallback_tried": 0,  # (`experiment.summarise`: the simulation's counts)
        "theta_fallback_rescued": 0,
        "min_b_rear": stat("min_b_rear", "min"),
        "min_b_merge_at_mp": stat("b_merge_at_mp", "min"),
        "min_boundary_margin_m": stat("min_boundary_margin_m", "min"),
        "solve_ms_median": solve_median,
        "solve_ms_p95": solve_p95,
        "wall_s": wall_s,
    }
    return s
