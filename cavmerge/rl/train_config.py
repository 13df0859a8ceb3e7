"""The training config (TOML, ``cavmerge train CONFIG``): `TrainConfig` and its tables
(`TrainSettings`, `SACSettings`, `FleetSettings`), `load_train_config`, `parse_train_config`,
`with_overrides`. The keys and what they do: `cavmerge.rl.train` (module doc) and
docs/reference.md."""

from __future__ import annotations

import logging
import math
import re
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import Field, Strict, ValidationError, field_validator, model_validator

from cavmerge.config import Scenario, StrictModel, load_scenario, one_line_error, settings_error
from cavmerge.env import StudyEnvConfig
from cavmerge.env.settings import EnvConfig, HandEnvConfig
from cavmerge.errors import ConfigError
from cavmerge.io import (
    read_toml,
)

log = logging.getLogger(__name__)


EVAL_STREAM = 1  # SeedSequence stream of the default evaluation seed


# ----------------------------------------------------------------------- config
class TrainSettings(StrictModel):
    """``[train]``: length, evaluation, checkpoints and logging (counts in env steps)."""

    total_steps: int = Field(25_000, ge=1, description="env steps of the whole run (paper: 300 000)")
    eval_freq_steps: int = Field(2_500, ge=0, description="evaluate every this many env steps (0: never)")
    eval_episodes: int = Field(20, ge=1, description="episodes per evaluation")
    eval_seed: int | None = Field(None, ge=0, description="eval env seed (default: derived from seed)")
    checkpoint_freq_steps: int = Field(2_500, ge=1, description="checkpoint every this many env steps")
    keep_checkpoints: int = Field(20, ge=1, description="checkpoints kept (the newest)")
    keep_policies_every_steps: int = Field(
        0,
        ge=0,
        description="also keep the model zip (not its replay buffer) of every checkpoint at a multiple of "
        "this many env steps: the candidates of a selection (0: none; a multiple of checkpoint_freq_steps)",
    )
    log_interval_episodes: int = Field(10, ge=1, description="a progress.csv row every this many episodes")
    progress_bar: bool = Field(True, description="show a progress bar (--quiet turns it off)")

    @model_validator(mode="after")
    def _policies_on_the_checkpoint_schedule(self) -> TrainSettings:
        every, freq = self.keep_policies_every_steps, self.checkpoint_freq_steps
        if every % freq != 0:
            raise ValueError(
                f"keep_policies_every_steps = {every} is not a multiple of checkpoint_freq_steps = {freq}"
            )
        return self


class SACSettings(StrictModel):
    """``[sac]``: the algorithm's hyperparameters (SB3 names; rates in 1/update); the
    defaults are run r2's (configs/train_sac_residual_r2.toml; the shipped policy's run:
    configs/train_sac_fleet.toml; the paper's: configs/train_sac.toml)."""

    net_arch: tuple[int, ...] = Field(
        (256, 256),
        strict=False,
        min_length=1,
        description="hidden units, actor and critics (paper: 512, 512)",
    )
    actor_lr: float = Field(1.5e-5, gt=0, le=1, description="actor learning rate (paper: 1e-5)")
    critic_lr: float = Field(3e-4, gt=0, le=1, description="critic learning rate (paper: 1e-4)")
    ent_coef_lr: float = Field(3e-4, gt=0, le=1, description="entropy-coefficient learning rate")
    batch_size: int = Field(256, ge=1, description="transitions per gradient update")
    buffer_size: int = Field(30_000, ge=1, description="replay buffer capacity [transitions]")
    learning_starts: int = Field(1_000, ge=0, description="uniformly random actions for this many steps")
    train_freq_steps: int = Field(2, ge=1, description="a training call every this many env steps")
    gradient_steps: int = Field(1, ge=1, description="gradient updates per training call")
    gamma: float = Field(0.97, gt=0, le=1, description="discount per step (0.2 s)")
    tau: float = Field(0.005, gt=0, le=1, description="target-network Polyak coefficient")
    ent_coef: str | float = Field("auto_0.001", description='"auto", "auto_<initial>" or a fixed value > 0')
    target_entropy: str | float = Field(-5.0, description='"auto" (-|A|) or a number')
    target_update_interval: int = Field(1, ge=1, description="gradient updates per target update")
    init_log_std: float = Field(
        -1.5, ge=-20, le=2, description="the actor's first log std (pre-tanh), for every observation"
    )
    actor_delay_updates: int = Field(
        2_600,
        ge=0,
        description="gradient updates with the actor held (rate 0) while the critics learn its value",
    )

    @field_validator("net_arch")
    @classmethod
    def _positive_layers(cls, v: tuple[int, ...]) -> tuple[int, ...]:
        if any(n < 1 for n in v):
            raise ValueError(f"every layer needs >= 1 unit, got {list(v)}")
        return v

    @field_validator("ent_coef")
    @classmethod
    def _ent_coef(cls, v: str | float) -> str | float:
        if isinstance(v, str):
            if v == "auto":
                return v
            m = re.fullmatch(r"auto_(.+)", v)
            try:
                ok = m is not None and float(m.group(1)) > 0
            except ValueError:
                ok = False
            if not ok:
                raise ValueError(f'must be "auto", "auto_<initial value > 0>" or a number > 0, got {v!r}')
        elif not (math.isfinite(v) and v > 0):
            raise ValueError(f"a fixed entropy coefficient must be > 0, got {v}")
        return v

    @field_validator("target_entropy")
    @classmethod
    def _target_entropy(cls, v: str | float) -> str | float:
        if isinstance(v, str) and v != "auto":
            raise ValueError(f'must be "auto" or a number, got {v!r}')
        if not isinstance(v, str) and not math.isfinite(v):
            raise ValueError(f"must be finite, got {v}")
        return v

    @property
    def updates_per_step(self) -> float:
        """Update-to-data ratio: gradient updates per env step."""
        return self.gradient_steps / self.train_freq_steps


class FleetSettings(StrictModel):
    """``[fleet]``: the operating envelope of ``[env] episodes = "fleet"`` (`cavmerge.rl.fleet`):
    each co-simulation run draws its point uniformly from these ranges (inclusive)."""

    rate_vps: tuple[float, float] = Field((0.1, 0.6), strict=False, description="demand per road [veh/s]")
    cav_share: tuple[float, float] = Field((0.3, 1.0), strict=False, description="share of CAVs")
    lane_width_m: tuple[float, float] = Field((4.0, 5.0), strict=False, description="lane width [m]")
    merge_radius_m: tuple[float, float] = Field(
        (70.0, 100.0), strict=False, description="merging road's radius [m]"
    )
    sequencing: tuple[Literal["fifo", "fifo_entry", "sdf"], ...] = Field(
        ("sdf",),
        strict=False,
        min_length=1,
        description="orders through MP, one drawn per run (a FIFO order only for runs of CAVs alone)",
    )
    workers: int = Field(
        0, ge=0, le=64, description="collection worker processes (0: the collector runs in this process)"
    )
    budget: Literal["eval", "runs"] = Field(
        "eval",
        description='with [env] time_price = "budget", what the budget holds: "eval" the eval env\'s ego '
        'time lost (the other CAVs on their study behaviour); "runs" the mean travel time of full '
        "co-simulation runs with EVERY CAV on the policy at budget_points, against the gain schedule's "
        "on the same runs (measured every train.eval_freq_steps)",
    )
    budget_points: tuple[Annotated[tuple[float, float], Strict(False)], ...] = Field(
        ((0.1, 1.0), (0.2, 0.7), (0.3, 0.3), (0.4, 1.0), (0.5, 0.7), (0.6, 0.3)),
        strict=False,
        min_length=1,
        description='budget = "runs": the (demand per road [veh/s], CAV share) points of its runs',
    )
    budget_seeds: tuple[int, ...] = Field(
        (1000,), strict=False, min_length=1, description='budget = "runs": its runs\' seeds (training seeds)'
    )
    budget_per: Literal["envelope", "level"] = Field(
        "envelope",
        description='budget = "runs": one time (and fuel) price held over all the runs (envelope), or one '
        "per demand level of budget_points, each held by that level's runs, a run paying the linear "
        "interpolation of the levels' prices at its rate (level)",
    )
    budget_stat: Literal["mean", "paired_median"] = Field(
        "mean",
        description='budget = "runs": what is held to the schedule\'s -- the mean over the runs of each '
        "run's mean travel time (and fuel) (mean), or the median over the runs of the policy's over the "
        "schedule's on the same run (paired_median: a few runs where one of them jams do not move it)",
    )

    @field_validator("budget_points")
    @classmethod
    def _points(cls, v: tuple[tuple[float, float], ...]) -> tuple[tuple[float, float], ...]:
        for rate, share in v:
            if not (math.isfinite(rate) and rate > 0 and math.isfinite(share) and 0 < share <= 1):
                raise ValueError(f"each point must be [rate > 0, 0 < share <= 1], got {[rate, share]}")
        return v

    @field_validator("budget_seeds")
    @classmethod
    def _training_seeds(cls, v: tuple[int, ...]) -> tuple[int, ...]:
        held = [s for s in v if 0 <= s <= 9 or 100 <= s <= 109 or 200 <= s <= 229 or s < 0]
        if held:
            raise ValueError(
                f"{held} are validation (100-109), test (0-9, 200-229) or negative seeds; use training seeds"
            )
        return v

    @field_validator("rate_vps", "cav_share", "lane_width_m", "merge_radius_m")
    @classmethod
    def _range(cls, v: tuple[float, float]) -> tuple[float, float]:
        if not (math.isfinite(v[0]) and math.isfinite(v[1]) and 0 <= v[0] <= v[1]):
            raise ValueError(f"must be [low, high] with 0 <= low <= high, got {list(v)}")
        return v

    @model_validator(mode="after")
    def _fifo_only_without_human_drivers(self) -> FleetSettings:
        fifo = [q for q in self.sequencing if q != "sdf"]
        if fifo and self.cav_share[0] < 1.0:
            raise settings_error(
                f"fleet.sequencing: {fifo[0]!r} with fleet.cav_share down to {self.cav_share[0]:g}: a FIFO "
                "order is refused with human drivers (they keep their own order at MP); use ['sdf']"
            )
        return self

    def envelope(self) -> Any:
        from cavmerge.rl.fleet import Envelope

        return Envelope(
            self.rate_vps, self.cav_share, self.lane_width_m, self.merge_radius_m, self.sequencing
        )


class TrainConfig(StrictModel):
    """One training config file (see the module doc)."""

    name: str = Field("sac", pattern=r"^[A-Za-z0-9_.-]+$", description="run name")
    scenario: Path | None = Field(
        None, strict=False, description="scenario file (TOML), relative to the config"
    )
    seed: int = Field(0, ge=0, le=2**32 - 1, description="seed of the training run (--seed overrides)")
    device: str = Field("cpu", min_length=1, description="torch device: cpu, cuda, cuda:N, auto")
    torch_threads: int = Field(1, ge=1, le=1024, description="torch.set_num_threads")
    train: TrainSettings = TrainSettings()
    sac: SACSettings = SACSettings()
    fleet: FleetSettings = FleetSettings()
    env: EnvConfig = Field(
        default_factory=StudyEnvConfig,
        description='the training env: a table of the keys of episodes = "study", "fleet" or "hand" (below)',
    )

    def env_config(self) -> HandEnvConfig | StudyEnvConfig:
        """The env settings (``[env]``, validated)."""
        return self.env

    def load_scenario(self) -> Scenario:
        return Scenario() if self.scenario is None else load_scenario(self.scenario)

    def eval_seed(self) -> int:
        """The eval env's seed: ``train.eval_seed``, or drawn from (seed, `EVAL_STREAM`)."""
        if self.train.eval_seed is not None:
            return self.train.eval_seed
        return int(np.random.SeedSequence([self.seed, EVAL_STREAM]).generate_state(1)[0])

    def resolved(self, scenario_file: str = "scenario.toml") -> dict[str, Any]:
        """The TOML-ready resolved config (env settings in full, the eval seed drawn);
        ``scenario`` names ``scenario_file`` (the resolved scenario written beside it)."""
        d = self.model_dump(mode="json")
        d["scenario"] = scenario_file
        d["train"]["eval_seed"] = self.eval_seed()
        d["sac"]["net_arch"] = list(self.sac.net_arch)
        d["fleet"] = {k: list(v) if isinstance(v, (list, tuple)) else v for k, v in d["fleet"].items()}
        return d


def parse_train_config(
    data: dict[str, Any], source: str = "config", base_dir: Path | None = None
) -> TrainConfig:
    """Validate a config mapping; a relative ``scenario`` resolves against ``base_dir``."""
    try:
        cfg = TrainConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(f"{source}: {one_line_error(exc)}") from None
    env = cfg.env_config()
    if isinstance(env, StudyEnvConfig):  # training seeds never meet validation / test seeds
        from cavmerge.rl.fleet import check_training_seeds

        try:
            check_training_seeds(env.study_seeds, "env.study_seeds")
        except ConfigError as exc:
            raise ConfigError(f"{source}: {exc}") from None
    if isinstance(env, StudyEnvConfig) and env.time_price == "budget" and cfg.train.eval_freq_steps == 0:
        raise ConfigError(
            f"{source}: env.time_price = 'budget' is measured at the evaluations: train.eval_freq_steps "
            "must be > 0, got 0"
        )
    if (
        isinstance(env, StudyEnvConfig)
        and env.fuel_price == "budget"
        and not (env.episodes == "fleet" and cfg.fleet.budget == "runs")
    ):
        raise ConfigError(
            f"{source}: env.fuel_price = 'budget' is held to the runs of a fleet training: it needs "
            "env.episodes = 'fleet' and fleet.budget = 'runs'"
        )
    if (
        isinstance(env, StudyEnvConfig)
        and env.time_budget_pct != 0
        and not (env.time_price == "budget" and env.episodes == "fleet" and cfg.fleet.budget == "runs")
    ):
        raise ConfigError(
            f"{source}: env.time_budget_pct = {env.time_budget_pct!r} moves the budget of a fleet "
            "training's runs: it needs env.time_price = 'budget', env.episodes = 'fleet' and "
            "fleet.budget = 'runs'"
        )
    if cfg.scenario is not None:
        path = cfg.scenario if cfg.scenario.is_absolute() else (base_dir or Path.cwd()) / cfg.scenario
        path = path.resolve()
        if not path.is_file():
            raise ConfigError(f"{source}: scenario: file not found: {path}")
        cfg = cfg.model_copy(update={"scenario": path})
        cfg.load_scenario()  # validated now, with the scenario file's name in the message
    return cfg


def load_train_config(path: str | Path) -> TrainConfig:
    """Read and validate a training config file (TOML)."""
    p = Path(path)
    data = read_toml(p, "training config")
    return parse_train_config(data, source=str(p), base_dir=p.resolve().parent)


def with_overrides(
    cfg: TrainConfig, steps: int | None = None, seed: int | None = None, device: str | None = None
) -> TrainConfig:
    """``cfg`` with the command line's ``--steps``, ``--seed`` and ``--device`` (validated)."""
    if steps is not None and steps < 1:
        raise ConfigError(f"--steps must be >= 1 env step, got {steps}")
    if seed is not None and not 0 <= seed <= 2**32 - 1:
        raise ConfigError(f"--seed must be in [0, 2**32 - 1], got {seed}")
    if device is not None and not device.strip():
        raise ConfigError("--device must name a torch device (cpu, cuda, cuda:N, auto)")
    train = cfg.train if steps is None else cfg.train.model_copy(update={"total_steps": int(steps)})
    update: dict[str, Any] = {"train": train}
    if seed is not None:
        update["seed"] = int(seed)
    if device is not None:
        update["device"] = device.strip()
    return cfg.model_copy(update=update)
