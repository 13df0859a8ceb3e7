"""The training envs' settings, a training config's ``[env]`` table: two pydantic models.

``[env] episodes`` picks the model: ``"hand"`` is `HandEnvConfig` (`ThreeVehicleMergeEnv`:
episodes drawn by hand, the paper's reward), ``"study"`` (the default) and ``"fleet"`` are
`StudyEnvConfig` (`StudyMergeEnv`: episodes from full co-simulation runs, the reward in the
study's units; ``"fleet"``: every CAV of such runs an agent, `cavmerge.rl.fleet`).
Five keys are both envs' (`_EnvConfig`); every other key belongs to one env, and a key of
the other one is refused. The defaults of `StudyEnvConfig` are run r2's design
(``configs/train_sac_residual_r2.toml``: a residual on the gain schedule's base; the shipped
policy's fleet run sets its own keys), those of `HandEnvConfig`
the paper's three-vehicle setting. Each range is a field constraint or validator, so a bad
value is one line naming the key and the value (`config.one_line_error`), in a file and in
code alike; `env_config` builds either from a mapping.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from pydantic import Field, ValidationError, WrapValidator, field_validator, model_validator

from cavmerge import controllers
from cavmerge.config import StrictModel, one_line_error, settings_error
from cavmerge.controllers import ActionSettings
from cavmerge.errors import ConfigError

EPISODES: tuple[str, ...] = ("hand", "study", "fleet")
_ACTION = ActionSettings()  # the residual map's defaults live there (one place)


def _range(lo: float = 0.0, hi: float = math.inf):
    """A validator of ``[low, high]`` pairs with ``lo <= low <= high <= hi``, both finite."""

    def check(v: tuple[float, float]) -> tuple[float, float]:
        a, b = v
        if not (math.isfinite(a) and math.isfinite(b) and lo <= a <= b <= hi):
            raise ValueError(f"must be [low, high] with {lo:g} <= low <= high <= {hi:g}")
        return v

    return check


def _pair(
    default: tuple[float, float], description: str, allowed: str = "[low, high], 0 <= low <= high"
) -> Any:
    return Field(default, strict=False, description=description, json_schema_extra={"allowed": allowed})


class _EnvConfig(StrictModel):
    """The keys both envs read."""

    max_episode_steps: int = Field(
        150, ge=1, description="truncation after this many steps (150 x 0.2 s = 30 s)"
    )
    termination_penalty: float = Field(
        100.0,
        ge=0,
        allow_inf_nan=False,
        description="extra penalty when a breach (a failure) ends the episode",
    )
    obs_margin_m: float = Field(
        5.0,
        ge=0,
        allow_inf_nan=False,
        description="observation: the CZ's bounding box widened by this on every side [m]",
    )
    obs_heading_margin_rad: float = Field(
        0.5,
        ge=0,
        allow_inf_nan=False,
        description="observation: the heading range widened by this on both sides [rad]",
    )

    def action_settings(self) -> ActionSettings:
        """How this env's actions become θ (recorded in the policy file)."""
        return controllers.ABSOLUTE


class HandEnvConfig(_EnvConfig):
    """``[env]`` with ``episodes = "hand"``: `ThreeVehicleMergeEnv` (one ego, its i_p and i_c
    drawn per episode; the paper's reward with normalised terms weighted by β; the action is
    θ through the affine map onto the θ bounds)."""

    episodes: Literal["hand"] = Field("hand", description='three-vehicle episodes drawn by hand ("hand")')
    infeasible_penalty: float = Field(
        10.0, ge=0, allow_inf_nan=False, description="I_inf per infeasible or breaching step (>> Σβ = 5)"
    )
    beta_accel: float = Field(1.0, ge=0, le=1, description="β1, on (a / a_s)² (paper: in [0, 1])")
    beta_steer: float = Field(1.0, ge=0, le=1, description="β2, on (φ / φ_s)²")
    beta_speed: float = Field(1.0, ge=0, le=1, description="β3, on ((v - v_des) / v_s)²")
    beta_heading: float = Field(1.0, ge=0, le=1, description="β4, on ((ψ - ψ_des) / ψ_s)²")
    beta_fuel: float = Field(1.0, ge=0, le=1, description="β5, on f_v / f_s")
    p_ip: float = Field(0.75, ge=0, le=1, description="probability that i_p exists")
    p_ic: float = Field(0.75, ge=0, le=1, description="probability that i_c exists")
    p_human: float = Field(
        0.5, ge=0, le=1, description="probability that a neighbour is human-driven (else an MPC-CBF CAV)"
    )
    v0_mps: tuple[float, float] = _pair(
        (5.0, 15.0), "initial speeds ~ U[low, high] (paper) [m/s]; <= vehicle.v_max_mps"
    )
    headway_s: tuple[float, float] = _pair(
        (1.2, 4.0),
        "arrival of i_p -> ego ~ U[low, high] [s]",
        "[low, high], low >= merge_headway_min_s + 0.2",
    )
    merge_headway_min_s: float = Field(
        1.0,
        ge=0,
        allow_inf_nan=False,
        description=(
            "i_c arrives at least this long before the ego (at v0 >= 5 m/s it is then past δ = "
            "3.74 m: the ego enters inside the merge safe set) [s]"
        ),
    )
    ego_lateral_offset_m: float = Field(
        0.3, ge=0, allow_inf_nan=False, description="ego's lateral offset at entry ~ U[-x, x] [m]"
    )
    ego_heading_offset_rad: float = Field(
        0.03, ge=0, allow_inf_nan=False, description="ego's heading offset at entry ~ U[-x, x] [rad]"
    )
    human_speed_mps: tuple[float, float] = _pair(
        (9.0, 15.0),
        "human desired speed ~ U[low, high] [m/s]",
        "[low, high], 0 < low <= high <= vehicle.v_des_mps",
    )
    human_sigma: tuple[float, float] = _pair(
        (0.0, 0.8), "Krauss imperfection ~ U[low, high]", "[low, high], 0 <= low <= high <= 1"
    )
    human_tau_s: tuple[float, float] = _pair(
        (0.8, 1.5), "Krauss time headway ~ U[low, high] [s]", "[low, high], 0 < low <= high"
    )
    neighbour_theta_spread: float = Field(
        0.5, ge=0, allow_inf_nan=False, description="MPC neighbour: a preset's action ± U[this], per field"
    )
    noise_accel_mps2: tuple[float, float] = _pair(
        (0.0, 0.3), "std of the MPC neighbour's acceleration noise ~ U[low, high] [m/s²]"
    )
    noise_steer_rad: tuple[float, float] = _pair(
        (0.0, 0.005), "std of its steering noise ~ U[low, high] [rad]"
    )

    _ranges = field_validator("v0_mps", "headway_s", "noise_accel_mps2", "noise_steer_rad")(_range())
    _sigma = field_validator("human_sigma")(_range(hi=1.0))

    @field_validator("human_speed_mps", "human_tau_s")
    @classmethod
    def _positive_range(cls, v: tuple[float, float]) -> tuple[float, float]:
        _range()(v)
        if not v[0] > 0:
            raise ValueError("must be [low, high] with 0 < low <= high")
        return v

    @model_validator(mode="after")
    def _room_for_ic(self) -> HandEnvConfig:
        if self.headway_s[0] < self.merge_headway_min_s + 0.2:
            raise settings_error(
                f"env.headway_s low end ({self.headway_s[0]} s) must leave room for i_c between i_p and "
                f"the ego: >= merge_headway_min_s + 0.2 s = {self.merge_headway_min_s + 0.2:g} s"
            )
        return self


class StudyEnvConfig(_EnvConfig):
    """``[env]`` with ``episodes = "study"`` (the default): `StudyMergeEnv` (each episode's
    ego is the next CAV to enter the CZ of a continuous co-simulation run on a training
    seed; the reward in the study's units). The defaults are run r2's (configs/train_sac_residual_r2.toml)."""

    episodes: Literal["study", "fleet"] = Field(
        "study",
        description=(
            "episodes from full co-simulation runs of the scenario (study: one ego per episode; fleet: "
            "every CAV an agent over the [fleet] envelope, `cavmerge.rl.fleet`, cavmerge train only)"
        ),
    )
    infeasible_penalty: float = Field(
        50.0, ge=0, allow_inf_nan=False, description="per infeasible step of the ego"
    )
    study_seeds: tuple[int, int] = Field(
        (1000, 100_999),
        strict=False,
        description="SUMO seeds of the training runs, [low, high] inclusive (no validation or test seed)",
        json_schema_extra={"allowed": "[low, high], 0 <= low <= high"},
    )
    study_behaviours: tuple[str, ...] = Field(
        ("conservative", "moderately-conservative", "moderately-aggressive", "aggressive", "scheduled"),
        strict=False,
        min_length=1,
        description="the other CAVs' controller in a run (registry names; one drawn per run) ...",
    )
    p_self: float = Field(
        0.5, ge=0, le=1, description="... or, with this probability, the policy being trained"
    )
    w_half_u2: float = Field(1.0, ge=0, allow_inf_nan=False, description="reward: per m²/s³ of ½ a² dt")
    w_fuel: float = Field(3.0, ge=0, allow_inf_nan=False, description="reward: per mL of polynomial fuel")
    w_action: float = Field(
        0.0,
        ge=0,
        allow_inf_nan=False,
        description=(
            "reward: per s of the action's Σ a_i² over all its entries (each in [-1, 1]; with the "
            "residual map a = 0 is the zero action, and entries outside residual_fields, which move "
            "nothing, are charged too): the cost of moving θ (0: none)"
        ),
    )
    w_time: float = Field(
        20.0,
        ge=0,
        allow_inf_nan=False,
        description='reward: per s of the time term (with time_price = "budget" the price\'s start)',
    )
    time_cost: Literal["per_step", "progress"] = Field(
        "progress",
        description=(
            "the time term per step: dt (per_step: the episode's sum is its time in the CZ) or "
            "dt - Δs / v_des (progress: the time lost against v_des, paid at the step that loses it)"
        ),
    )
    w_others_time: float = Field(
        0.0,
        ge=0,
        allow_inf_nan=False,
        description=(
            "reward: the time the ego costs the CAVs behind it and the next entrants, at this share "
            "of the time price (0: not counted)"
        ),
    )
    others_waits: Literal["first", "all"] = Field(
        "first",
        description=(
            "w_others_time: per road whose next entrant waits, dt once (first: the queue's head) or "
            "dt for every vehicle waiting in its queue (all)"
        ),
    )
    time_price: Literal["fixed", "budget"] = Field(
        "budget",
        description=(
            "the time term's weight: w_time throughout (fixed), or a Lagrange multiplier that "
            "`cavmerge train` moves at every evaluation towards the first evaluation's time lost (budget)"
        ),
    )
    time_price_rate: float = Field(
        4.0,
        ge=0,
        allow_inf_nan=False,
        description="budget: price x exp(rate x relative excess) per evaluation",
    )
    time_price_max: float = Field(
        500.0, ge=0, allow_inf_nan=False, description="budget: the price's upper clip"
    )
    fuel_price: Literal["fixed", "budget"] = Field(
        "fixed",
        description=(
            "the fuel term's weight: w_fuel throughout (fixed), or a Lagrange multiplier that "
            "`cavmerge train` moves with the time price, holding the mean fuel of the runs of "
            '[fleet] budget = "runs" to the gain schedule\'s on the same runs (budget)'
        ),
    )
    fuel_price_rate: float = Field(
        4.0,
        ge=0,
        allow_inf_nan=False,
        description="fuel_price = budget: price x exp(rate x relative excess) per check",
    )
    fuel_budget_pct: float = Field(
        0.0,
        gt=-50,
        le=50,
        allow_inf_nan=False,
        description="fuel_price = budget: the fuel held to the schedule's on the runs plus this many %",
    )
    time_budget_pct: float = Field(
        0.0,
        gt=-50,
        le=50,
        allow_inf_nan=False,
        description=(
            '[fleet] budget = "runs": the travel time held to the schedule\'s on the runs plus this many %'
        ),
    )
    action_map: controllers.ActionMode = Field(
        _ACTION.action_map, description="how an action becomes θ: the affine map (absolute) or a residual"
    )
    residual_base: str = Field(_ACTION.residual_base, description="residual: the controller whose θ it moves")
    residual_scale: float = Field(
        _ACTION.residual_scale,
        allow_inf_nan=False,
        description="residual: θ_i = base_i x residual_scale ** a_i",
        json_schema_extra={"allowed": "> 1"},
    )
    residual_fields: tuple[str, ...] = Field(
        _ACTION.residual_fields, strict=False, description="residual: the θ fields it moves (empty: all 13)"
    )
    residual_on: controllers.ResidualOn = Field(
        _ACTION.residual_on,
        description=(
            "residual: it moves the base controller's θ (theta) or the gain schedule's own base θ, "
            "which then goes through the schedule's state rule (base)"
        ),
    )
    residual_base_gain: float | None = Field(
        _ACTION.residual_base_gain,
        gt=0,
        allow_inf_nan=False,
        description=(
            "residual_on = base: the schedule's base rear-end and merge gain (unset: the "
            "conservative preset's 0.5); the zero action is the schedule of that gain"
        ),
    )

    @field_validator("study_seeds")
    @classmethod
    def _seeds(cls, v: tuple[int, int]) -> tuple[int, int]:
        if not 0 <= v[0] <= v[1]:
            raise ValueError("must be [low, high] with 0 <= low <= high")
        return v

    @field_validator("study_behaviours")
    @classmethod
    def _behaviours(cls, v: tuple[str, ...]) -> tuple[str, ...]:
        for name in v:
            if name == "rl":  # (first: `rl` is registered only once cavmerge.rl is imported)
                raise ValueError("'rl' (a shipped policy) is not a behaviour; use p_self")
            if name not in controllers.names():
                raise ValueError(
                    f"unknown controller {name!r}; choose one of: {', '.join(controllers.names())}"
                )
        return v

    @model_validator(mode="after")
    def _consistent(self) -> StudyEnvConfig:
        try:
            self.action_settings()  # the map's own checks (their message names the key)
        except ConfigError as exc:
            raise settings_error(str(exc)) from None
        if self.time_price == "budget" and not (0 < self.w_time <= self.time_price_max):
            raise settings_error(
                f"env.time_price = 'budget' starts from env.w_time, which must be in (0, time_price_max = "
                f"{self.time_price_max:g}], got {self.w_time:g}"
            )
        if self.fuel_price == "budget" and not (0 < self.w_fuel <= self.time_price_max):
            raise settings_error(
                f"env.fuel_price = 'budget' starts from env.w_fuel, which must be in (0, time_price_max = "
                f"{self.time_price_max:g}], got {self.w_fuel:g}"
            )
        if self.others_waits == "all" and self.w_others_time == 0:
            raise settings_error(
                "env.others_waits = 'all' counts the waits that env.w_others_time charges: it needs "
                "env.w_others_time > 0 (got 0)"
            )
        if self.fuel_price == "budget" and self.time_price != "budget":
            raise settings_error(
                "env.fuel_price = 'budget' is moved with the time price: it needs env.time_price = 'budget'"
            )
        return self

    def action_settings(self) -> ActionSettings:
        return ActionSettings(
            self.action_map,
            self.residual_base,
            self.residual_scale,
            self.residual_fields,
            self.residual_on,
            self.residual_base_gain,
        )


_MODELS: dict[str, type[HandEnvConfig] | type[StudyEnvConfig]] = {
    "hand": HandEnvConfig,
    "study": StudyEnvConfig,
    "fleet": StudyEnvConfig,  # the study env's settings; every CAV an agent (`cavmerge.rl.fleet`)
}


def _validate(values: Any, handler: Any) -> HandEnvConfig | StudyEnvConfig:
    """A ``[env]`` table -> the model its ``episodes`` names (default "study"); a key of the
    other env, or an unknown ``episodes``, is refused by name."""
    if isinstance(values, (HandEnvConfig, StudyEnvConfig)):
        return values
    if not isinstance(values, dict):
        return handler(values)  # pydantic's own "must be a table"
    episodes = values.get("episodes", "study")
    if episodes not in _MODELS:
        raise settings_error(
            f"env.episodes must be one of {', '.join(map(repr, EPISODES))} (got {episodes!r})"
        )
    model = _MODELS[episodes]
    for key in values:
        other = next((e for e, m in _MODELS.items() if m is not model and key in m.model_fields), None)
        if key not in model.model_fields and other is not None:
            raise settings_error(f"env.{key}: a key of episodes = {other!r}, not of episodes = {episodes!r}")
    return model.model_validate(values)


EnvConfig = Annotated[HandEnvConfig | StudyEnvConfig, WrapValidator(_validate)]


class _EnvTable(StrictModel):
    env: EnvConfig = Field(default_factory=StudyEnvConfig)


def env_config(values: dict[str, Any] | None = None, **overrides: Any) -> HandEnvConfig | StudyEnvConfig:
    """The env settings of ``values`` (a ``[env]`` table) with ``overrides``; `ConfigError`
    naming ``env.<key>`` and the value otherwise."""
    try:
        return _EnvTable.model_validate({"env": {**(values or {}), **overrides}}).env
    except ValidationError as exc:
        raise ConfigError(one_line_error(exc)) from None
