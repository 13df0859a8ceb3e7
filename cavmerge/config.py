"""Scenario files (TOML) validated into one frozen, typed config (pydantic).

Unknown keys are refused, every number has its unit in the key name and a range, and
paths resolve relative to the scenario file (never the working directory). A scenario
converts into the control core's dataclasses with `Scenario.geometry_params()`,
`Scenario.limits()`, `Scenario.barrier_params()`, `Scenario.mpc_settings()` and
`Scenario.theta_bounds_params()`.

Every problem becomes a `ConfigError` whose message is one line naming the file, the
key, the value and what is allowed.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from cavmerge.control.barriers import BarrierParams
from cavmerge.control.dynamics import VehicleLimits
from cavmerge.control.geometry import Arc, MergeGeometry
from cavmerge.control.mpc import MPCSettings
from cavmerge.control.theta import ThetaBounds
from cavmerge.errors import ConfigError
from cavmerge.io import read_toml

SEED_MAX = 2**31 - 1  # SUMO's --seed is a C int


class _Model(BaseModel):
    # strict: a TOML value must have the key's type ("yes", 0 or "0.3" are not a bool or a
    # number; an integer is a float); paths and [lower, upper] pairs convert from TOML's
    # strings and arrays (their fields say strict=False)
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True, validate_default=True)


class ArcConfig(_Model):
    radius_m: float = Field(gt=0, description="arc radius [m]")
    arc_length_m: float = Field(gt=0, description="arc length from the origin to MP [m]")


class GeometryConfig(_Model):
    """SPEC §1; defaults are the reference geometry."""

    main: ArcConfig = ArcConfig(radius_m=1000.0, arc_length_m=104.72)
    merge: ArcConfig = ArcConfig(radius_m=100.0, arc_length_m=104.72)
    exit_length_m: float = Field(40.0, gt=0, description="straight exit after MP [m]")
    lane_width_m: float = Field(5.0, gt=0, description="lane width [m]")
    boundary_margin_m: float = Field(0.0, ge=0, description="vehicle half width subtracted [m]")

    @model_validator(mode="after")
    def _consistent(self) -> GeometryConfig:
        try:
            self.to_geometry()
        except ConfigError as exc:
            raise ValueError(str(exc).removeprefix("geometry")) from None
        return self

    def to_geometry(self) -> MergeGeometry:
        return MergeGeometry(
            main=Arc(self.main.radius_m, self.main.arc_length_m),
            merge=Arc(self.merge.radius_m, self.merge.arc_length_m),
            exit_length_m=self.exit_length_m,
            lane_width_m=self.lane_width_m,
            boundary_margin_m=self.boundary_margin_m,
        )


class DemandConfig(_Model):
    """SPEC §3: Poisson arrivals per road (SUMO flows) or an explicit arrival table."""

    rate_main_vps: float = Field(0.3, ge=0, le=5, description="Poisson rate, main road [veh/s]")
    rate_merge_vps: float = Field(0.3, ge=0, le=5, description="Poisson rate, merging road [veh/s]")
    n_vehicles: int = Field(50, ge=1, le=100_000, description="the run ends when this many have left")
    v0_min_mps: float = Field(5.0, ge=0, description="initial speed ~ U[v0_min, v0_max] [m/s]")
    v0_max_mps: float = Field(15.0, ge=0, description="[m/s]")
    cav_share: float = Field(1.0, ge=0, le=1, description="share of CAVs; the rest are human-driven")
    arrivals_csv: Path | None = Field(
        None,
        strict=False,
        description="explicit arrivals: time_s, road, v0_mps[, lateral_offset_m, heading_offset_rad]",
    )
    time_cap_s: float = Field(3600.0, gt=0, description="the run also ends at this simulated time [s]")

    @model_validator(mode="after")
    def _consistent(self) -> DemandConfig:
        if self.v0_min_mps > self.v0_max_mps:
            raise ValueError(f"v0_min_mps ({self.v0_min_mps}) must be <= v0_max_mps ({self.v0_max_mps})")
        if self.arrivals_csv is None and self.rate_main_vps + self.rate_merge_vps <= 0:
            raise ValueError("rate_main_vps + rate_merge_vps must be > 0 veh/s (or give arrivals_csv)")
        return self


class VehicleConfig(_Model):
    """SPEC §2 limits."""

    l_f_m: float = Field(0.39, gt=0)
    l_r_m: float = Field(0.39, gt=0)
    a_min_mps2: float = Field(-5.0, lt=0)
    a_max_mps2: float = Field(4.0, gt=0)
    steer_max_rad: float = Field(math.pi / 4, gt=0, lt=math.pi / 2)
    v_min_mps: float = Field(0.0, ge=0)
    v_max_mps: float = Field(20.0, gt=0)
    v_des_mps: float = Field(15.0, gt=0)
    length_m: float = Field(
        3.0,
        gt=0,
        le=20,
        description="vehicle length [m]; 3 m keeps the paper's delta = 3.74 m collision-free",
    )

    @model_validator(mode="after")
    def _consistent(self) -> VehicleConfig:
        if not self.v_min_mps < self.v_des_mps <= self.v_max_mps:
            raise ValueError("needs v_min_mps < v_des_mps <= v_max_mps")
        return self


class BarrierConfig(_Model):
    ellipse_a2_s2: float = Field(1.5, gt=0, description="rear-end ellipse a_e^2 [s^2]")
    ellipse_b2_s2: float = Field(1.0, gt=0, description="rear-end ellipse b_e^2 [s^2]")
    phi_r_s: float = Field(1.2, ge=0, description="merge reaction time at MP [s]")
    delta_m: float = Field(3.74, ge=0, description="minimum merge distance [m]")
    rear_clearance_m: float = Field(
        0.4, ge=0, description="rear-end barrier: standstill clearance behind the leader's rear bumper [m]"
    )
    class_k: Literal["linear", "quadratic", "cubic"] = "linear"
    rear_frame: Literal["lane", "xy"] = Field(
        "lane", description="rear-end gap along the lane, or SPEC's x-y ellipse"
    )


class MPCConfig(_Model):
    horizon: int = Field(5, ge=1, le=50)
    dt_s: float = Field(0.2, gt=0, le=1.0, description="MPC step = co-simulation step [s]")
    solver: Literal["fatrop", "ipopt"] = "fatrop"
    slack_weight: float = Field(1e6, gt=0)
    slack_tol: float = Field(1e-3, gt=0)
    jit: bool = True
    heading_lookahead_m: float = Field(8.0, gt=0)
    w_lateral: float = Field(0.5, ge=0, description="cost weight on the lateral offset^2 [1/m^2]")
    barrier_backoff: float = Field(0.05, ge=0, description="predicted b_rear [m^2/s^2], b_merge [m] >= this")
    boundary_backoff_m: float = Field(0.1, ge=0, lt=1.0, description="MPC boundaries inside the lane by [m]")
    heading_error_max_rad: float = Field(0.4, gt=0, lt=math.pi / 2, description="|psi - tangent| bound [rad]")
    fallback: Literal["least_violation", "shifted_previous", "brake"] = "least_violation"
    state_barriers: Literal["always", "inside"] = Field(
        "inside",
        description="each predicted b >= 0 at stages >= 1 only while that b >= 0 now, or always",
    )


class EntryConfig(_Model):
    """SPEC §3: how a vehicle enters the CZ at its road's origin.

    ``admission`` (default): inserted only when its entry state meets the contract -- inside
    the rear-end and merge safe sets against its i_p and i_c, and the first-step CBF
    conditions satisfiable for some θ within the bounds -- else it waits at the origin
    (the wait counts in its travel time); ``open``: inserted as SUMO allows, no check (an
    arrival may start outside a safe set; its v0 is capped to start inside the rear-end
    safe set); ``fez``: a feasibility enforcement zone of ``fez_length_m`` before the
    origin, where a longitudinal planner brings the vehicle into the contract (its time
    there is reported apart)."""

    mode: Literal["admission", "open", "fez"] = "admission"
    fez_length_m: float = Field(60.0, gt=0, le=1000, description="length of the FEZ before each origin [m]")


class ThetaBoundsConfig(_Model):
    gains: tuple[float, float] = Field(
        (0.1, 5.0), strict=False, description="[lower, upper] of every class-K gain [1/s]"
    )
    weights: tuple[float, float] = Field(
        (1e-4, 1.0), strict=False, description="[lower, upper] of every weight [-]"
    )

    @model_validator(mode="after")
    def _consistent(self) -> ThetaBoundsConfig:
        for label, (lo, hi) in (("gains", self.gains), ("weights", self.weights)):
            if not 0 < lo < hi:
                raise ValueError(f"{label} must satisfy 0 < lower < upper, got [{lo}, {hi}]")
        return self


class Scenario(_Model):
    """One scenario file."""

    name: str = Field(
        "scenario",
        pattern=r"^[A-Za-z0-9_][A-Za-z0-9_.+-]*$",
        max_length=100,
        description="run name: letters, digits, _ . + - (a name, not a path: no / or ..)",
    )
    seed: int = Field(0, ge=0, le=SEED_MAX, description="default seed (SUMO --seed and the run's RNG)")
    controller: str = Field("moderately-conservative", description="default controller name")
    sequencing: Literal["fifo", "fifo_entry", "sdf"] = Field(
        "fifo_entry", description="order through MP: FIFO by entry into the CZ, by scheduled arrival, or SDF"
    )
    geometry: GeometryConfig = GeometryConfig()
    demand: DemandConfig = DemandConfig()
    vehicle: VehicleConfig = VehicleConfig()
    barriers: BarrierConfig = BarrierConfig()
    mpc: MPCConfig = MPCConfig()
    theta_bounds: ThetaBoundsConfig = ThetaBoundsConfig()
    entry: EntryConfig = EntryConfig()

    def geometry_params(self) -> MergeGeometry:
        return self.geometry.to_geometry()

    def limits(self) -> VehicleLimits:
        return VehicleLimits(**self.vehicle.model_dump(exclude={"length_m"}))

    def barrier_params(self) -> BarrierParams:
        return BarrierParams(**self.barriers.model_dump(exclude={"rear_clearance_m"}))

    def mpc_settings(self) -> MPCSettings:
        return MPCSettings(**self.mpc.model_dump())

    def theta_bounds_params(self) -> ThetaBounds:
        return ThetaBounds(gains=self.theta_bounds.gains, weights=self.theta_bounds.weights)

    def resolved(self) -> dict[str, Any]:
        """JSON-ready resolved config (absolute paths)."""
        return self.model_dump(mode="json")


_MESSAGES = {  # pydantic's error types whose words a TOML user reads better this way
    "extra_forbidden": "unknown key",
    "bool_type": "must be true or false",
    "int_type": "must be an integer",
    "float_type": "must be a number",
    "string_type": "must be a string",
}


def _one_line(err: ValidationError) -> str:
    parts = []
    for e in err.errors():
        loc = ".".join(str(x) for x in e["loc"]) or "(top level)"
        msg = _MESSAGES.get(e["type"], e["msg"].removeprefix("Value error, "))
        if e["type"] == "string_pattern_mismatch" and e["loc"] == ("name",):
            msg = "must be a name of letters, digits, _ . + - (not a path)"
        got = e.get("input")
        shown = "" if e["type"] == "extra_forbidden" or isinstance(got, dict) else f" (got {got!r})"
        parts.append(f"{loc}: {msg}{shown}")
    return "; ".join(parts)


def parse_scenario(data: dict[str, Any], source: str = "scenario", base_dir: Path | None = None) -> Scenario:
    """Validate a scenario mapping; relative paths resolve against ``base_dir``."""
    try:
        sc = Scenario.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(f"{source}: {_one_line(exc)}") from None
    csv = sc.demand.arrivals_csv
    if csv is not None:
        path = csv if csv.is_absolute() else (base_dir or Path.cwd()) / csv
        path = path.resolve()
        if not path.is_file():
            raise ConfigError(f"{source}: demand.arrivals_csv: file not found: {path}")
        from cavmerge.cosim.demand import load_arrivals_csv  # (no SUMO: the CSV's rows only)

        load_arrivals_csv(path)  # every row now, as `run` will read them: `check` sees them too
        sc = sc.model_copy(update={"demand": sc.demand.model_copy(update={"arrivals_csv": path})})
    return sc


def load_scenario(path: str | Path, overrides: dict[str, Any] | None = None) -> Scenario:
    """Read and validate a scenario file; ``overrides`` maps dotted keys to values."""
    p = Path(path)
    data = read_toml(p, "scenario file")
    for key, value in (overrides or {}).items():
        set_dotted(data, key, value)
    return parse_scenario(data, source=str(p), base_dir=p.resolve().parent)


def set_dotted(data: dict[str, Any], key: str, value: Any) -> None:
    """``set_dotted(d, "demand.rate_main_vps", 0.2)`` (creates tables on the way)."""
    parts = key.split(".")
    node = data
    for part in parts[:-1]:
        nxt = node.setdefault(part, {})
        if not isinstance(nxt, dict):
            raise ConfigError(f"override {key!r}: {part!r} is not a table")
        node = nxt
    node[parts[-1]] = value


def flatten_dotted(table: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"demand": {"rate_main_vps": 0.2}}`` -> ``{"demand.rate_main_vps": 0.2}`` (inverse of
    `set_dotted` applied key by key)."""
    out: dict[str, Any] = {}
    for k, v in table.items():
        if isinstance(v, dict):
            out.update(flatten_dotted(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out
