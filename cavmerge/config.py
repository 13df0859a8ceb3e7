"""Scenario files (TOML) validated into one frozen, typed config (pydantic).

Unknown keys are refused, every number has its unit in the key name and a range, and
paths resolve relative to the scenario file (never the working directory). A scenario
converts into the control core's dataclasses with `Scenario.geometry_params()`,
`Scenario.limits()`, `Scenario.barrier_params()`, `Scenario.mpc_settings()` and
`Scenario.theta_bounds_params()`.

Each setting is defined once. The tables the control core reads (``[geometry]``,
``[vehicle]``, ``[barriers]``, ``[mpc]``, ``[theta_bounds]``) are made from its dataclasses
(`settings_model`): their keys, types and defaults are the dataclass fields, their ranges
the dataclass's own checks (run once, by pydantic's validator, with the same message as
for a dataclass built in code). Only the keys the core does not read (``vehicle.length_m``,
``barriers.rear_clearance_m``) and the other tables are declared here.

Every problem becomes a `ConfigError` whose message is one line naming the file, the
key, the value and what is allowed (`one_line_error`); the sweep and training files use the
same base model (`StrictModel`) and formatter.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, ClassVar, Literal, get_origin, get_type_hints

from pydantic import BaseModel, ConfigDict, Field, ValidationError, create_model, model_validator
from pydantic.fields import FieldInfo
from pydantic_core import PydanticCustomError

from cavmerge.control.barriers import BarrierParams
from cavmerge.control.dynamics import VehicleLimits
from cavmerge.control.geometry import Arc, MergeGeometry
from cavmerge.control.mpc import MPCSettings
from cavmerge.control.theta import ThetaBounds
from cavmerge.errors import ConfigError
from cavmerge.io import read_toml

SEED_MAX = 2**31 - 1  # SUMO's --seed is a C int


class StrictModel(BaseModel):
    """The base of every validated file's model (scenario, sweep, training config).

    strict: a TOML value must have the key's type ("yes", 0 or "0.3" are not a bool or a
    number; an integer is a float); paths and [lower, upper] pairs convert from TOML's
    strings and arrays (their fields say strict=False)."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True, validate_default=True)


_SETTINGS_ERROR = "settings"  # pydantic error type of a control dataclass's own check


def settings_error(message: str) -> PydanticCustomError:
    """A model validator's error whose ``message`` names its keys itself (``env.headway_s
    ...``): `one_line_error` shows it as it is, not under the model's location."""
    return PydanticCustomError(_SETTINGS_ERROR, "{message}", {"message": message})


class SettingsModel(StrictModel):
    """A table made from a control dataclass (`settings_model`); `params()` builds it."""

    _params_type: ClassVar[type]
    _only_here: ClassVar[frozenset[str]] = frozenset()  # keys the dataclass does not have

    @model_validator(mode="after")
    def _dataclass_checks(self) -> SettingsModel:
        try:
            self.params()
        except ConfigError as exc:  # the dataclass's message names the key and its range
            raise settings_error(str(exc)) from None
        return self

    def params(self) -> Any:
        """The control dataclass of this table (nested tables converted too)."""
        values = {
            k: v.params() if isinstance(v, SettingsModel) else v for k, v in self if k not in self._only_here
        }
        return self._params_type(**values)


def settings_model(
    name: str,
    params_type: type,
    doc: str,
    *,
    exclude: frozenset[str] = frozenset(),
    nested: dict[str, type[SettingsModel]] | None = None,
    only_here: dict[str, tuple[str | None, Any, FieldInfo]] | None = None,
    describe: dict[str, str] | None = None,
    allowed: dict[str, str] | None = None,
    module: str = __name__,
) -> type[SettingsModel]:
    """The pydantic model of a scenario table made from the control dataclass ``params_type``.

    Its keys are the dataclass fields (in their order) less ``exclude`` (settings that are
    no scenario keys), with the dataclass's types and defaults; a field whose value is
    another dataclass becomes the table ``nested[name]``. ``only_here`` adds keys the
    dataclass does not have: ``name -> (after, type, Field(...))``, placed after the field
    ``after`` (None: first). ``describe`` gives each dataclass field its one-line description
    and ``allowed`` the range its dataclass checks, in words (both shown in docs/reference.md,
    `tools/gen_reference.py`). ``name`` is the model's name in ``module`` (for pickle)."""
    hints = get_type_hints(params_type)
    nested, only_here, describe, allowed = nested or {}, only_here or {}, describe or {}, allowed or {}
    defs: dict[str, Any] = {}

    def add_after(after: str | None) -> None:
        for key, (pos, tp, info) in only_here.items():
            if pos == after:
                defs[key] = (tp, info)

    add_after(None)
    for f in dataclasses.fields(params_type):
        if f.name in exclude:
            continue
        tp, default = hints[f.name], f.default
        if f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        if f.name in nested:
            tp = nested[f.name]
            if default is not dataclasses.MISSING:
                default = tp(**dataclasses.asdict(default))
        lax = get_origin(tp) is tuple  # a TOML array
        default = ... if default is dataclasses.MISSING else default
        extra = {"allowed": allowed[f.name]} if f.name in allowed else None
        lax_kw = {"strict": False} if lax else {}
        defs[f.name] = (
            tp,
            Field(default, description=describe.get(f.name), json_schema_extra=extra, **lax_kw),
        )
        add_after(f.name)
    model = create_model(name, __base__=SettingsModel, __doc__=doc, __module__=module, **defs)
    model._params_type = params_type
    model._only_here = frozenset(only_here)
    return model


ArcConfig = settings_model(
    "ArcConfig",
    Arc,
    "``[geometry.main]``, ``[geometry.merge]``: one approach road, a circular arc ending tangent at MP.",
    describe={
        "radius_m": "arc radius of the road [m]",
        "arc_length_m": "arc length from the road's origin to MP [m]",
    },
    allowed={
        "radius_m": "> 0, > the usable half lane width, differs from the other road's",
        "arc_length_m": "> 0, arc_length_m / radius_m < π/2",
    },
)
GeometryConfig = settings_model(
    "GeometryConfig",
    MergeGeometry,
    "``[geometry]`` (SPEC §1); defaults are the reference geometry: two arcs ending tangent at "
    "MP, then one straight exit lane.",
    nested={"main": ArcConfig, "merge": ArcConfig},
    describe={
        "main": "the main road (a table)",
        "merge": "the merging road (a table)",
        "exit_length_m": "straight exit lane after MP [m]",
        "lane_width_m": "lane width [m]",
        "boundary_margin_m": (
            "vehicle half width subtracted from each side of the lane (0: the vehicle is its centre) [m]"
        ),
    },
    allowed={"exit_length_m": "> 0", "lane_width_m": "> 0", "boundary_margin_m": "[0, lane_width_m / 2)"},
)


class DemandConfig(StrictModel):
    """SPEC §3: Poisson arrivals per road (SUMO flows) or an explicit arrival table."""

    rate_main_vps: float = Field(0.3, ge=0, le=5, description="Poisson arrival rate on the main road [veh/s]")
    rate_merge_vps: float = Field(
        0.3,
        ge=0,
        le=5,
        description=(
            "Poisson arrival rate on the merging road [veh/s]; the two rates must sum to > 0 "
            "unless arrivals_csv is given"
        ),
    )
    n_vehicles: int = Field(
        50,
        ge=1,
        le=100_000,
        description=(
            "the run ends when this many vehicles have left the CZ (with Poisson demand also the "
            "cap of arrivals per road)"
        ),
    )
    v0_min_mps: float = Field(
        5.0, ge=0, description="initial speed v0 ~ U[v0_min, v0_max] (Poisson demand) [m/s]; <= v0_max_mps"
    )
    v0_max_mps: float = Field(15.0, ge=0, description="upper end of the initial speed range [m/s]")
    cav_share: float = Field(
        1.0,
        ge=0,
        le=1,
        description="share of CAVs among the arrivals; the rest are human-driven (SUMO's Krauss model)",
    )
    arrivals_csv: Path | None = Field(
        None,
        strict=False,
        description=(
            "explicit arrival table instead of the Poisson flows (relative to the scenario file): "
            "columns time_s, road (main/merge), v0_mps, optional lateral_offset_m, "
            "heading_offset_rad, cav (1/0, default 1)"
        ),
    )
    time_cap_s: float = Field(3600.0, gt=0, description="the run also ends at this simulated time [s]")

    @model_validator(mode="after")
    def _consistent(self) -> DemandConfig:
        if self.v0_min_mps > self.v0_max_mps:
            raise ValueError(f"v0_min_mps ({self.v0_min_mps}) must be <= v0_max_mps ({self.v0_max_mps})")
        if self.arrivals_csv is None and self.rate_main_vps + self.rate_merge_vps <= 0:
            raise ValueError("rate_main_vps + rate_merge_vps must be > 0 veh/s (or give arrivals_csv)")
        return self


VehicleConfig = settings_model(
    "VehicleConfig",
    VehicleLimits,
    "``[vehicle]``: SPEC §2 limits (kinematic bicycle model), and the vehicle's length in SUMO.",
    describe={
        "l_f_m": "centre of mass to front axle [m]",
        "l_r_m": "centre of mass to rear axle [m]",
        "a_min_mps2": "lowest acceleration (strongest braking) [m/s²]",
        "a_max_mps2": "highest acceleration [m/s²]",
        "steer_max_rad": "steering bound, |φ| <= steer_max [rad]",
        "v_min_mps": "lower speed bound (speed CBF) [m/s]",
        "v_max_mps": "upper speed bound (speed CBF); the CAVs' max speed in SUMO [m/s]",
        "v_des_mps": "desired speed (speed CLF); the human drivers' max speed in SUMO [m/s]",
    },
    allowed={
        "l_f_m": "> 0",
        "l_r_m": "> 0",
        "a_min_mps2": "< 0",
        "a_max_mps2": "> 0",
        "steer_max_rad": "(0, π/2)",
        "v_min_mps": ">= 0, < v_des_mps",
        "v_max_mps": ">= v_des_mps",
        "v_des_mps": "> v_min_mps, <= v_max_mps",
    },
    only_here={
        "length_m": (
            "v_des_mps",
            float,
            Field(
                3.0,
                gt=0,
                le=20,
                description=(
                    "vehicle length in SUMO [m]; the rear-end barrier runs from the follower's front "
                    "to the leader's rear bumper; 3 m keeps the merge spacing (δ = 3.74 m) overlap-free"
                ),
            ),
        ),
        "hdv_predicted_decel_mps2": (
            "v_des_mps",
            float,
            Field(
                2.0,
                ge=0,
                le=20,
                description=(
                    "a CAV's MPC predicts a human-driven neighbour braking at this rate [m/s^2] "
                    "(SUMO's speed noise sigma x accel = 2 m/s^2)"
                ),
            ),
        ),
    },
)
BarrierConfig = settings_model(
    "BarrierConfig",
    BarrierParams,
    "``[barriers]`` (SPEC §4): the barriers' constants, and the co-simulation's rear clearance.",
    describe={
        "ellipse_a2_s2": "rear-end ellipse a_e², longitudinal axis [s²]",
        "ellipse_b2_s2": "rear-end ellipse b_e², lateral axis [s²]",
        "phi_r_s": "merge reaction time at MP, Φ(s) = φ_r s / L [s]",
        "delta_m": "minimum merge distance δ [m]",
        "class_k": "class-K family of every CBF and HOCBF",
        "rear_frame": (
            "rear-end barrier: the gap along the leader's heading (Δ_long²/a_e² − v², lane) or SPEC's "
            "x-y ellipse (xy: lets a CAV swerve to the lane edge to gain b1; docs/control.md)"
        ),
    },
    allowed={"ellipse_a2_s2": "> 0", "ellipse_b2_s2": "> 0", "phi_r_s": ">= 0", "delta_m": ">= 0"},
    only_here={
        "rear_clearance_m": (
            "delta_m",
            float,
            Field(
                0.4,
                ge=0,
                description="rear-end barrier: standstill clearance behind the leader's rear bumper [m]",
            ),
        )
    },
)
# MPCSettings' solver internals: settings of the code, not of a scenario
MPC_INTERNAL = frozenset(
    {
        "boundary_slack_factor",
        "verify_tol",
        "max_iter",
        "fatrop_max_iter",
        "fatrop_tol_acceptable",
        "tol",
        "sqp_max_iter",
        "sqp_step_tol",
    }
)
MPCConfig = settings_model(
    "MPCConfig",
    MPCSettings,
    "``[mpc]`` (SPEC §5): the MPC-CBF's settings, and the co-simulation's safety filter.",
    exclude=MPC_INTERNAL,
    describe={
        "horizon": "prediction horizon N [steps]",
        "dt_s": "MPC step = co-simulation step = SUMO step length [s]",
        "solver": (
            "primary solver: sqp (default since 2026-12-18) = a warm-started Gauss-Newton SQP on the "
            "condensed problem (daqp QPs) with fatrop then IPOPT behind it when it does not converge "
            "or fails the check; fatrop = fatrop + JIT, IPOPT retrying from a cold start; ipopt = "
            "IPOPT, fatrop retrying (docs/control.md)"
        ),
        "slack_weight": "exact-penalty weight ρ per unit of CBF violation",
        "slack_tol": "a slack above this marks the (vehicle, step) infeasible",
        "jit": "JIT-compile the primary solver (only if a C compiler is found; ~7 s once per process)",
        "heading_lookahead_m": "look-ahead of the heading CLF reference [m]",
        "w_lateral": "cost weight on the lateral offset² (not learnt) [1/m²]",
        "barrier_backoff": (
            "the barriers on the predicted states must hold with this margin (b_rear in m²/s², "
            "b_merge in m), so that a plan does not ride on the edge of a safe set"
        ),
        "boundary_backoff_m": (
            "the MPC's road boundaries lie this far inside the lane (the metrics use the lane edge) [m]"
        ),
        "heading_error_max_rad": "hard bound on |ψ − lane tangent| on stages 1..N−1 [rad]",
        "fallback": (
            "input applied on an infeasible step: the least-violation solution, the previous plan's "
            "next input, or maximum braking with lane-keeping steer"
        ),
        "state_barriers": (
            "the barriers themselves (b >= 0) on the predicted states of stages 1..N−1, beside the CBF "
            "conditions (a guard against the 0.2 s discretisation): inside = each only while it holds "
            "at the current state (an ego outside a safe set returns at the rate its CBF condition and "
            "class-K gain set, the paper's problem); always = at every stage (docs/control.md)"
        ),
    },
    allowed={
        "horizon": "an integer in [1, 50]",
        "dt_s": "(0, 1]",
        "slack_weight": "> 0",
        "slack_tol": "> 0",
        "heading_lookahead_m": "> 0",
        "w_lateral": ">= 0",
        "barrier_backoff": ">= 0",
        "boundary_backoff_m": "[0, 1)",
        "heading_error_max_rad": "(0, π/2)",
    },
    only_here={
        "safety_filter": (
            "state_barriers",
            bool,
            Field(
                True,
                description=(
                    "apply the MPC's input only if the CAV can still brake to a stop keeping its "
                    "barriers after it, else the largest acceleration down to a_min that can (the "
                    "backup, fallback = backup in steps.csv; docs/method.md §3.1); false: the MPC's "
                    "input as it is"
                ),
            ),
        )
    },
)


class EntryConfig(StrictModel):
    """SPEC §3: how a vehicle enters the CZ at its road's origin.

    ``admission`` (default): inserted only when its entry state meets the contract -- inside
    the rear-end and merge safe sets against its i_p and i_c, and the first-step CBF
    conditions satisfiable for some θ within the bounds -- else it waits at the origin
    (the wait counts in its travel time); ``open``: inserted as SUMO allows, no check (an
    arrival may start outside a safe set; its v0 is capped to start inside the rear-end
    safe set); ``fez``: a feasibility enforcement zone of ``fez_length_m`` before the
    origin, where a longitudinal planner brings the vehicle into the contract (its time
    there is reported apart)."""

    mode: Literal["admission", "open", "fez"] = Field(
        "admission",
        description=(
            "admission = a vehicle waits at its origin (FIFO per road, the wait counts in its travel "
            "time) until its entry passes the check; open = inserted as SUMO allows (the old "
            "default; v0 capped to start inside the rear-end safe set); fez = a feasibility "
            "enforcement zone before the origin, in which an IDM planner follows the nearer of the "
            "same-road leader and the other road's predecessor (mapped by distance to MP)"
        ),
    )
    check: Literal["viable", "contract"] = Field(
        "viable",
        description=(
            "admission test: viable = can brake to a stop keeping its barriers while its neighbours "
            "brake (every vehicle; CAVs also the contract); contract = the contract only (CAVs)"
        ),
    )
    fez_length_m: float = Field(
        60.0,
        gt=0,
        le=1000,
        description="length of the FEZ before each origin (mode = fez; its time is fez_time_s) [m]",
    )


class SumoConfig(StrictModel):
    """``[sumo]``: SUMO's own XML outputs, written into the run folder as ``sumo_<kind>.xml``
    (``--sumo-output`` replaces the list): ``fcd`` (every vehicle's pose and speed each
    step), ``tripinfo`` (one trip per vehicle, with its emission device's totals),
    ``emission`` (every vehicle's emissions and fuel each step)."""

    outputs: tuple[Literal["fcd", "tripinfo", "emission"], ...] = Field(
        (),
        strict=False,
        description=(
            "SUMO's XML outputs written into the run folder as sumo_<kind>.xml (--sumo-output "
            "replaces the list)"
        ),
    )

    @model_validator(mode="after")
    def _once(self) -> SumoConfig:
        if len(set(self.outputs)) != len(self.outputs):
            raise ValueError(f"each output at most once (got {list(self.outputs)})")
        return self


ThetaBoundsConfig = settings_model(
    "ThetaBoundsConfig",
    ThetaBounds,
    "``[theta_bounds]`` (SPEC §6): bounds of θ for the affine map from an RL action in [−1, 1]¹³ "
    "(`Theta.from_action`); the baseline controllers use fixed θ and ignore them.",
    exclude=frozenset({"overrides"}),
    describe={
        "gains": "[lower, upper] of the class-K gains and CLF rates (θ_c) [1/s]",
        "weights": "[lower, upper] of the cost and penalty weights (θ_o, θ_e)",
    },
    allowed={"gains": "[lower, upper], 0 < lower < upper", "weights": "[lower, upper], 0 < lower < upper"},
)


class Scenario(StrictModel):
    """One scenario file."""

    name: str = Field(
        "scenario",
        pattern=r"^[A-Za-z0-9_][A-Za-z0-9_.+-]*$",
        max_length=100,
        description=(
            "scenario name: letters, digits, _ . + - (a name, not a path); the default run folder "
            "is results/<name>-<controller>-seed<N>"
        ),
    )
    seed: int = Field(
        0, ge=0, le=SEED_MAX, description="default seed: SUMO --seed and the run's RNG (--seed overrides)"
    )
    controller: str = Field(
        "moderately-conservative",
        description="default controller, a name from cavmerge controllers (--controller overrides)",
    )
    sequencing: Literal["fifo", "fifo_entry", "sdf"] = Field(
        "fifo_entry",
        description=(
            "order through MP: first in first out by the real entry into the CZ (fifo_entry), by "
            "scheduled arrival (fifo, the old default), or shortest distance to MP first (sdf; the "
            "only one allowed with human drivers, demand.cav_share < 1)"
        ),
    )
    geometry: GeometryConfig = GeometryConfig()
    demand: DemandConfig = DemandConfig()
    vehicle: VehicleConfig = VehicleConfig()
    barriers: BarrierConfig = BarrierConfig()
    mpc: MPCConfig = MPCConfig()
    theta_bounds: ThetaBoundsConfig = ThetaBoundsConfig()
    entry: EntryConfig = EntryConfig()
    sumo: SumoConfig = SumoConfig()

    @model_validator(mode="after")
    def _an_order_human_drivers_keep(self) -> Scenario:
        # SUMO's human drivers keep their own right of way at MP (a zipper), which a FIFO order
        # does not predict: with them, the CAVs' order must be by distance to MP
        if self.sequencing != "sdf" and self.demand.cav_share < 1.0:
            raise settings_error(
                f"sequencing = {self.sequencing!r} with demand.cav_share = {self.demand.cav_share:g} < 1: "
                "human drivers take MP in their own order, not in a FIFO one (breaches and collisions "
                "at high demand); use sequencing = 'sdf' with human drivers (docs/method.md §3.1)"
            )
        return self

    def geometry_params(self) -> MergeGeometry:
        return self.geometry.params()

    def limits(self) -> VehicleLimits:
        return self.vehicle.params()

    def barrier_params(self) -> BarrierParams:
        return self.barriers.params()

    def mpc_settings(self) -> MPCSettings:
        return self.mpc.params()

    def theta_bounds_params(self) -> ThetaBounds:
        return self.theta_bounds.params()

    def resolved(self) -> dict[str, Any]:
        """JSON-ready resolved config (absolute paths)."""
        return self.model_dump(mode="json")


_MESSAGES = {  # pydantic's error types whose words a TOML user reads better this way
    "extra_forbidden": "unknown key",
    "bool_type": "must be true or false",
    "int_type": "must be an integer",
    "float_type": "must be a number",
    "string_type": "must be a string",
    "dict_type": "must be a table",
    "missing": "is required",
}


_BOUNDS = {  # pydantic's range error types: (the words, the bound's key in the error's ctx)
    "greater_than": (">", "gt"),
    "greater_than_equal": (">=", "ge"),
    "less_than": ("<", "lt"),
    "less_than_equal": ("<=", "le"),
}


def _pydantic_words(e: Any) -> str:
    """pydantic's message in the project's words: a range as ``must be >= 0`` (not "Input
    should be greater than or equal to 0"), a choice as ``must be one of 'a', 'b'``; any
    other "Input should be ..." as "must be ..."."""
    ctx = e.get("ctx") or {}
    if e["type"] in _BOUNDS:
        words, key = _BOUNDS[e["type"]]
        bound = ctx.get(key)
        if isinstance(bound, float) and bound.is_integer():
            bound = int(bound)  # >= 0, as the README writes it, not >= 0.0
        return f"must be {words} {bound}"
    if e["type"] == "literal_error" and "expected" in ctx:
        return f"must be one of {ctx['expected'].replace(' or ', ', ')}"
    if e["type"] in ("tuple_type", "list_type"):
        return "must be a list"
    msg = str(e["msg"]).removeprefix("Value error, ")
    return "must be " + msg.removeprefix("Input should be ") if msg.startswith("Input should be ") else msg


def one_line_error(err: ValidationError) -> str:
    """A pydantic error as one line: ``key: what is wrong (got value)``, the problems joined
    by ``; `` (each once)."""
    parts = []
    for e in err.errors():
        loc = ".".join(str(x) for x in e["loc"]) or "(top level)"
        if e["type"] == _SETTINGS_ERROR:  # the control dataclass's message names its keys
            msg = e["msg"]
            parts.append(msg if not e["loc"] or msg.startswith(loc) else f"{loc}: {msg}")
            continue
        msg = _MESSAGES.get(e["type"]) or _pydantic_words(e)
        if e["type"] == "string_pattern_mismatch" and e["loc"] == ("name",):
            msg = "must be a name of letters, digits, _ . + - (not a path)"
        got = e.get("input")
        shown = "" if e["type"] == "extra_forbidden" or isinstance(got, dict) else f" (got {got!r})"
        parts.append(f"{loc}: {msg}{shown}")
    return "; ".join(dict.fromkeys(parts))


def parse_scenario(data: dict[str, Any], source: str = "scenario", base_dir: Path | None = None) -> Scenario:
    """Validate a scenario mapping; relative paths resolve against ``base_dir``."""
    try:
        sc = Scenario.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(f"{source}: {one_line_error(exc)}") from None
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
