"""SAC training of the θ policy (SPEC §8): ``cavmerge train``.

A training config (TOML, `load_train_config`; e.g. ``configs/train_sac_residual_r2.toml``,
the shipped policy's) holds every setting; unknown keys are refused, paths resolve relative
to the config file. Every default is the shipped policy's design (`cavmerge/policies/sac/`:
study episodes, a residual on the gain schedule's base, its SAC hyperparameters), so an
empty config trains that design; ``configs/train_sac.toml`` is the paper's three-vehicle
setting. The keys::

    name = "sac"                       # run name (default folder results/train-<name>-seed<S>)
    scenario = "../scenarios/paper.toml"  # optional: geometry, vehicle, MPC, θ bounds (default: paper)
    seed = 0                           # torch, numpy, the action space and the training env
    device = "cpu"                     # torch device: cpu, cuda, cuda:N or auto
    torch_threads = 1                  # torch.set_num_threads

    [train]    total_steps, eval_freq_steps, eval_episodes, eval_seed, checkpoint_freq_steps,
               keep_checkpoints, log_interval_episodes, progress_bar
    [sac]      net_arch, actor_lr, critic_lr, ent_coef_lr, batch_size, buffer_size,
               learning_starts, train_freq_steps, gradient_steps, gamma, tau, ent_coef,
               target_entropy, target_update_interval, init_log_std, actor_delay_updates
    [env]      the env's settings: episodes = "study" (default) takes the keys of
               `StudyEnvConfig`, episodes = "hand" those of `HandEnvConfig`
               (`cavmerge.env.settings`; docs/reference.md lists both)

The algorithm is stable-baselines3's SAC with actor and critics of ``net_arch`` (paper:
2 x 512) and two learning rates (paper: 1e-5 actor, 1e-4 critic): SB3 drives every
optimiser from one schedule and rewrites the optimisers' rates on every training call,
so `DualRateSAC` overrides that one hook to hold the actor's and the critics' optimisers
at their own constant rates (saved in the model, so a loaded checkpoint keeps them);
SB3's ``learning_rate`` schedule (``ent_coef_lr``) then only drives the entropy
coefficient's optimiser (with ``ent_coef = "auto"``).

A residual policy (``[env] action_map = "residual"``, the default): the action moves the
``residual_base`` controller's θ (the gain schedule) field by field by ``residual_scale **
a_i`` (`controllers.ActionMap`); the actor starts with mean action 0 (the base controller
exactly), ``init_log_std`` sets its first exploration noise, and ``actor_delay_updates``
holds the actor while the critics first learn its value.

Terminal states are never bootstrapped: the env keeps ``terminated`` (exit, breach) and
``truncated`` (time limit) apart, SB3's VecEnv writes ``truncated and not terminated`` to
``info["TimeLimit.truncated"]`` and the terminal observation to
``info["terminal_observation"]``, and the replay buffer (``handle_timeout_termination``)
stores ``done`` with a ``timeout`` flag, so the critic's target is ``r + γ (1 - done +
done·timeout) Q'``: it bootstraps through a time limit, never through an exit or a breach.

Processes: libsumo runs one SUMO per process, so the training env runs in this process
(`DummyVecEnv`) and the evaluation env in a child process (`SubprocVecEnv`, ``spawn``).
Evaluation (``eval_freq_steps``): ``eval_episodes`` deterministic episodes, the eval env
re-seeded with ``eval_seed`` before every evaluation, so every evaluation sees the same
episodes and the curve compares like with like.

The training folder (``--out DIR``):

* ``config.toml``, ``scenario.toml`` -- the resolved config and scenario of the latest
  invocation (``cavmerge train DIR/config.toml`` repeats the run);
* ``command.txt`` -- one line per invocation (the first, then every ``--resume``);
* ``progress.csv`` -- SB3's logger: ``time/``, ``rollout/`` (episode return and length,
  success rate), ``train/`` (losses, entropy coefficient, the three learning rates),
  ``eval/``, ``mpc/infeasible_rate`` (share of env steps whose MPC was infeasible since the
  previous row), ``mpc/infeasible_steps`` and ``safety/breaches`` (totals since step 0),
  ``safety/breach_rate`` and ``reward/<term>`` (mean weighted reward terms per step),
  ``train/time_price`` (``time_price = "budget"``, `TimeBudgetCallback`); appended to on
  ``--resume``;
* ``tb/`` -- the same in TensorBoard event files;
* ``checkpoints/sac_<N>_steps.zip`` + ``sac_replay_buffer_<N>_steps.pkl`` -- every
  ``checkpoint_freq_steps`` env steps (at multiples of it, counted from step 0), at the
  end and on Ctrl-C; the last ``keep_checkpoints`` are kept; written to a temporary
  name and renamed (the buffer first), so a killed run leaves no half checkpoint;
* ``eval/evaluations.npz``, ``eval/best_model.zip`` -- SB3's evaluation record;
* ``policy.zip`` -- the final model (SB3 zip; `cavmerge.rl.controller.load_policy`);
* ``train.json`` -- one entry per invocation (steps from/to, wall time [s], steps/s,
  device, versions, git commit) and the totals.

``--resume DIR`` loads DIR's latest checkpoint (model with its step count and
optimiser states, replay buffer) and trains on to ``train.total_steps`` (``--steps``);
the config must equal DIR's ``config.toml`` except ``train.total_steps``, ``device``,
``torch_threads``, ``train.progress_bar`` and ``fleet.workers``. The resumed training env is seeded from
(seed, step count), so it does not replay the episodes of step 0; a resumed run is a
continuation, not bit-identical to an uninterrupted one (the episode in progress at the
checkpoint is dropped and the RNG streams differ).
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import pickle
import re
import shutil
import signal
import sys
import time
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from pydantic import Field, ValidationError, field_validator, model_validator
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, CheckpointCallback, EvalCallback
from stable_baselines3.common.logger import CSVOutputFormat, Logger, TensorBoardOutputFormat
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv

from cavmerge.config import Scenario, StrictModel, flatten_dotted, load_scenario, one_line_error
from cavmerge.env import StudyEnvConfig, StudyMergeEnv, ThreeVehicleMergeEnv
from cavmerge.env.settings import EnvConfig, HandEnvConfig
from cavmerge.errors import ConfigError
from cavmerge.interrupts import deferred_sigint, exit_code, raise_if_interrupted
from cavmerge.io import (
    atomic_save,
    atomic_write,
    check_output_dir,
    git_commit,
    read_toml,
    remove_stale_temporaries,
    scratch_env_dir,
    versions,
)
from cavmerge.io import toml_text as scenario_toml
from cavmerge.rl.sac import DualRateSAC

log = logging.getLogger(__name__)

CKPT_PREFIX = "sac"
_CKPT_RE = re.compile(rf"^{CKPT_PREFIX}_(\d+)_steps\.zip$")
EVAL_STREAM = 1  # SeedSequence stream of the default evaluation seed
RESUME_STREAM = 2  # SeedSequence stream of a resumed training env's seed
# keys that may differ between a run's config.toml and the config of its --resume
RESUME_MAY_CHANGE = ("train.total_steps", "train.progress_bar", "device", "torch_threads", "fleet.workers")
THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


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
    defaults are the shipped policy's (the paper's: configs/train_sac.toml)."""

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
        ("fifo_entry", "sdf"), strict=False, min_length=1, description="orders through MP, one drawn per run"
    )
    workers: int = Field(
        0, ge=0, le=64, description="collection worker processes (0: the collector runs in this process)"
    )

    @field_validator("rate_vps", "cav_share", "lane_width_m", "merge_radius_m")
    @classmethod
    def _range(cls, v: tuple[float, float]) -> tuple[float, float]:
        if not (math.isfinite(v[0]) and math.isfinite(v[1]) and 0 <= v[0] <= v[1]):
            raise ValueError(f"must be [low, high] with 0 <= low <= high, got {list(v)}")
        return v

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


def resolve_device(spec: str) -> torch.device:
    """The torch device ``spec`` names (``auto``: CUDA if available, else CPU)."""
    if spec == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(spec)
    except (RuntimeError, ValueError):
        raise ConfigError(f"device: unknown torch device {spec!r}; use cpu, cuda, cuda:N or auto") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(
            f"device: {spec!r} asked for, but this torch ({torch.__version__}) sees no CUDA GPU"
        )
    if dev.type not in ("cpu", "cuda"):
        raise ConfigError(f"device: {spec!r} is not supported; use cpu, cuda, cuda:N or auto")
    return dev


# -------------------------------------------------------------------- algorithm
@dataclass(frozen=True)
class EnvFactory:
    """Builds one training/evaluation env (picklable, for `SubprocVecEnv`).

    ``ignore_sigint``: the process that builds the env ignores Ctrl-C and SIGTERM from then
    on (an eval env's child process: the signal, sent to the whole process group, stops the
    training process, which closes the child and with it the child's temporary folder)."""

    scenario: Scenario
    config: HandEnvConfig | StudyEnvConfig
    ignore_sigint: bool = False

    def __call__(self) -> Monitor:
        if self.ignore_sigint:
            signal.signal(signal.SIGINT, signal.SIG_IGN)
            signal.signal(signal.SIGTERM, signal.SIG_IGN)
        if isinstance(self.config, StudyEnvConfig):  # fleet: evaluated on study episodes of the base
            study = self.config.model_copy(update={"episodes": "study"})
            return Monitor(StudyMergeEnv(self.scenario, config=study))
        return Monitor(ThreeVehicleMergeEnv(self.scenario, config=self.config))


def model_class(cfg: TrainConfig) -> type[DualRateSAC]:
    """`FleetSAC` for ``[env] episodes = "fleet"``, else `DualRateSAC`."""
    if cfg.env_config().episodes == "fleet":
        from cavmerge.rl.fleet import FleetSAC

        return FleetSAC
    return DualRateSAC


def train_env_of(cfg: TrainConfig, scenario: Scenario, env_cfg: HandEnvConfig | StudyEnvConfig) -> VecEnv:
    """The training env: the study or three-vehicle env in this process (`DummyVecEnv`), or
    for ``episodes = "fleet"`` the `FleetCollector` of the envelope (`FleetVecEnv`)."""
    if env_cfg.episodes == "fleet":
        from cavmerge.rl.fleet import FleetCollector, FleetVecEnv, ParallelFleet

        envelope, w = cfg.fleet.envelope(), cfg.fleet.workers
        if w > 0:
            return FleetVecEnv(ParallelFleet(scenario, env_cfg, w, envelope=envelope, seed=cfg.seed))
        return FleetVecEnv(FleetCollector(scenario, env_cfg, envelope=envelope, seed=cfg.seed))
    return DummyVecEnv([EnvFactory(scenario, env_cfg)])


def build_model(cfg: TrainConfig, env: VecEnv, device: torch.device | str = "cpu") -> DualRateSAC:
    """A fresh `DualRateSAC` with every hyperparameter from ``cfg`` (seeded by ``cfg.seed``)."""
    s = cfg.sac
    arch = list(s.net_arch)
    model = model_class(cfg)(
        "MlpPolicy",
        env,
        actor_lr=s.actor_lr,
        critic_lr=s.critic_lr,
        learning_rate=s.ent_coef_lr,
        buffer_size=s.buffer_size,
        learning_starts=s.learning_starts,
        batch_size=s.batch_size,
        tau=s.tau,
        gamma=s.gamma,
        train_freq=(s.train_freq_steps, "step"),
        gradient_steps=s.gradient_steps,
        ent_coef=s.ent_coef,
        target_entropy=s.target_entropy,
        target_update_interval=s.target_update_interval,
        policy_kwargs={"net_arch": {"pi": arch, "qf": arch}},
        seed=cfg.seed,
        device=device,
        verbose=0,
    )
    ec = cfg.env_config()
    actions = ec.action_settings()
    if actions.action_map == "residual":  # the zero action is the base controller
        start_at_theta(model, np.zeros(model.action_space.shape))
    start_log_std(model, s.init_log_std)
    model.actor_delay_updates = s.actor_delay_updates
    model.action_settings = actions.as_dict()
    model.observation_settings = {
        "obs_margin_m": ec.obs_margin_m,
        "obs_heading_margin_rad": ec.obs_heading_margin_rad,
    }
    return model


def start_at_theta(model: SAC, action: np.ndarray) -> None:
    """Make the actor's mean action ``action`` (in [-1, 1]) for every observation (a
    residual policy: 0, its base controller's θ): the output layer's bias is atanh(action)
    (SB3 squashes the mean with tanh) and its weights are scaled by 1e-2, so the mean hardly
    depends on the observation at first but every layer still gets gradients."""
    mu = model.actor.mu
    target = torch.as_tensor(np.clip(action, -0.995, 0.995), dtype=mu.bias.dtype, device=mu.bias.device)
    with torch.no_grad():
        mu.weight.mul_(1e-2)
        mu.bias.copy_(torch.atanh(target))


def start_log_std(model: SAC, value: float) -> None:
    """Make the actor's (pre-tanh) log std ``value`` for every observation at first (bias
    ``value``, weights scaled by 1e-2): a small exploration noise around the start."""
    layer = model.actor.log_std
    with torch.no_grad():
        layer.weight.mul_(1e-2)
        layer.bias.fill_(float(value))


# -------------------------------------------------------------------- callbacks
class AppendingCSVOutputFormat(CSVOutputFormat):
    """SB3's CSV writer that continues an existing file (its header) instead of truncating it."""

    def __init__(self, filename: str | Path) -> None:
        path = Path(filename)
        if not (path.is_file() and path.stat().st_size > 0):
            super().__init__(str(path))
            return
        self.file = path.open("r+")
        header = self.file.readline().rstrip("\n")
        self.keys = header.split(",") if header else []
        self.separator = ","
        self.quotechar = '"'
        self.file.seek(0, os.SEEK_END)


class EnvStatsCallback(BaseCallback):
    """``mpc/``, ``safety/`` and ``reward/`` keys from the training env's ``info``."""

    def _on_step(self) -> bool:
        model = self.model
        assert isinstance(model, DualRateSAC)
        for info in self.locals["infos"]:
            infeasible, breach = bool(info.get("infeasible", False)), bool(info.get("breach", False))
            model.mpc_infeasible_steps += int(infeasible)
            model.safety_breaches += int(breach)
            self.logger.record_mean("mpc/infeasible_rate", float(infeasible))
            self.logger.record_mean("safety/breach_rate", float(breach))
            for k, v in info.get("reward_terms", {}).items():
                self.logger.record_mean(f"reward/{k}", float(v))
        self.logger.record("mpc/infeasible_steps", model.mpc_infeasible_steps)
        self.logger.record("safety/breaches", model.safety_breaches)
        return True


def time_budget_eval_config(cfg: StudyEnvConfig) -> StudyEnvConfig:
    """The eval env's settings under ``time_price = "budget"``: its reward is minus the
    ego's time term alone, so that an evaluation's mean reward is minus the time lost per
    episode (what the budget holds)."""
    return cfg.model_copy(
        update={
            "w_half_u2": 0.0, "w_fuel": 0.0, "w_time": 1.0, "infeasible_penalty": 0.0,
            "termination_penalty": 0.0, "time_price": "fixed",
        }
    )  # fmt: skip


class TimeBudgetCallback(BaseCallback):
    """The time price as a Lagrange multiplier (``[env] time_price = "budget"``), moved after
    every evaluation (SB3's ``callback_after_eval``).

    The eval env's reward is minus the ego's time lost (`time_budget_eval_config`) and it
    is re-seeded before every evaluation, so evaluations compare the policy in the same
    situations. The first evaluation -- for a residual policy whose actor is still held
    (``actor_delay_updates``), its base controller -- sets the budget ``B`` (the time lost
    per episode); each later one with time lost ``m`` sets
    ``w <- clip(w * exp(rate * (m - B) / B), 0, time_price_max)`` and gives it to the
    training env (`StudyMergeEnv.set_time_price`): a policy that loses more time than the
    budget pays more for it until it does not. The state (price, budget, every
    evaluation) is saved with the model (``model.time_budget``), so a resumed run carries
    on; logged as ``train/time_price``, ``train/time_budget``, ``train/time_lost_eval``.
    """

    def __init__(self, cfg: StudyEnvConfig) -> None:
        super().__init__()
        self.cfg = cfg

    def state(self) -> dict[str, Any]:
        model = self.model
        if not isinstance(getattr(model, "time_budget", None), dict):
            model.time_budget = {"price": float(self.cfg.w_time), "budget": None, "evaluations": []}
        return model.time_budget

    def apply(self) -> None:
        """Give the training env the current price (at the start, and after a resume)."""
        self.training_env.env_method("set_time_price", self.state()["price"])

    def _init_callback(self) -> None:
        self.apply()

    def _on_step(self) -> bool:  # called by the eval callback after each evaluation
        st, cfg = self.state(), self.cfg
        parent = self.parent
        assert isinstance(parent, EvalCallback)
        lost = -float(parent.last_mean_reward)
        if st["budget"] is None:
            st["budget"] = lost
        else:
            rel = (lost - st["budget"]) / max(abs(st["budget"]), 1e-6)
            st["price"] = float(
                np.clip(st["price"] * np.exp(cfg.time_price_rate * rel), 0.0, cfg.time_price_max)
            )
            self.apply()
        st["evaluations"].append([int(self.num_timesteps), lost, st["price"]])
        self.logger.record("train/time_price", st["price"])
        self.logger.record("train/time_budget", st["budget"])
        self.logger.record("train/time_lost_eval", lost)
        return True


class StopOnInterrupt(BaseCallback):
    """Raise the Ctrl-C that `deferred_sigint` held back, after the env step it arrived in
    (CasADi would otherwise consume it inside an MPC solve and training would go on)."""

    def _on_step(self) -> bool:
        raise_if_interrupted()
        return True


class StepCheckpoints(CheckpointCallback):
    """Model + replay buffer at every multiple of ``save_freq`` env steps (counted from
    step 0, also across ``--resume``), atomically; keeps the newest ``keep``.

    A checkpoint off that schedule (of a Ctrl-C, or at a total not a multiple of it) is
    kept only while it is the newest: once a run resumed from it writes the next one, the
    folder holds what an uninterrupted run's does. A replay buffer whose model zip never
    came (killed between the two renames) goes too."""

    def __init__(self, save_freq: int, save_path: Path, keep: int, keep_policies_every: int = 0) -> None:
        super().__init__(save_freq, str(save_path), name_prefix=CKPT_PREFIX, save_replay_buffer=True)
        self.keep = keep
        self.keep_policies_every = keep_policies_every
        self.last_saved_step = -1

    def _on_step(self) -> bool:
        if self.num_timesteps % self.save_freq == 0:
            self.save(self.model)
        return True

    def save(self, model: Any) -> Path:
        """Save ``model``'s checkpoint at its current step (once per step); the model's path."""
        self.num_timesteps = int(model.num_timesteps)
        model_path = Path(self._checkpoint_path(extension="zip"))
        if self.last_saved_step == self.num_timesteps:
            return model_path
        buffer_path = Path(self._checkpoint_path("replay_buffer_", extension="pkl"))
        atomic_save(model.save_replay_buffer, buffer_path)
        atomic_save(model.save, model_path)  # the model's zip marks a complete checkpoint
        self.last_saved_step = self.num_timesteps
        log.info("checkpoint at step %d: %s", self.num_timesteps, model_path)
        found = list_checkpoints(Path(self.save_path))
        off_schedule = [c for c in found[:-1] if c.steps % self.save_freq != 0]
        every = self.keep_policies_every
        for old in off_schedule + [c for c in found if c not in off_schedule][: -self.keep]:
            if not (every and old.steps % every == 0):  # a selection candidate keeps its policy
                old.model.unlink(missing_ok=True)
            old.replay_buffer.unlink(missing_ok=True)
        for buf in Path(self.save_path).glob(f"{CKPT_PREFIX}_replay_buffer_*_steps.pkl"):
            m = re.fullmatch(rf"{CKPT_PREFIX}_replay_buffer_(\d+)_steps\.pkl", buf.name)
            if m and not (Path(self.save_path) / f"{CKPT_PREFIX}_{m.group(1)}_steps.zip").exists():
                buf.unlink(missing_ok=True)
        return model_path


class SeededEvalCallback(EvalCallback):
    """SB3's `EvalCallback` at multiples of ``eval_freq`` env steps, the eval env re-seeded
    with ``seed`` before every evaluation; continues an existing ``evaluations.npz``."""

    def __init__(self, eval_env: VecEnv, seed: int, **kwargs: Any) -> None:
        super().__init__(eval_env, **kwargs)
        self.seed = seed

    def _init_callback(self) -> None:
        super()._init_callback()
        path = None if self.log_path is None else Path(self.log_path + ".npz")
        if path is not None and path.is_file():
            with np.load(path) as old:
                keep = old["timesteps"] <= self.model.num_timesteps
                self.evaluations_timesteps = [int(t) for t in old["timesteps"][keep]]
                self.evaluations_results = [list(r) for r in old["results"][keep]]
                self.evaluations_length = [list(r) for r in old["ep_lengths"][keep]]
                if "successes" in old and len(old["successes"]) == len(keep):
                    self.evaluations_successes = [list(r) for r in old["successes"][keep]]
            if self.evaluations_results:
                self.best_mean_reward = float(max(np.mean(r) for r in self.evaluations_results))

    def _on_step(self) -> bool:
        self.n_calls = self.num_timesteps  # one env: evaluations at multiples of eval_freq steps
        if self.eval_freq > 0 and self.num_timesteps % self.eval_freq == 0:
            self.eval_env.seed(self.seed)
        return super()._on_step()


class ProgressBarCallback(BaseCallback):
    """A tqdm bar over env steps on stderr (SB3's own bar needs ``rich``)."""

    def __init__(self) -> None:
        super().__init__()
        self.bar: Any = None

    def _on_training_start(self) -> None:
        from tqdm import tqdm

        self.bar = tqdm(
            total=int(self.locals["total_timesteps"]),
            initial=int(self.model.num_timesteps),
            desc="train",
            unit="step",
            file=sys.stderr,
            dynamic_ncols=True,
        )

    def _on_step(self) -> bool:
        self.bar.update(self.training_env.num_envs)
        return True

    def _on_training_end(self) -> None:
        if self.bar is not None:
            self.bar.close()


# ------------------------------------------------------------------ checkpoints
@dataclass(frozen=True)
class Checkpoint:
    steps: int  # env steps trained when it was written
    model: Path  # the model's zip
    replay_buffer: Path  # its replay buffer (pickle)


def list_checkpoints(folder: Path) -> list[Checkpoint]:
    """The complete checkpoints (model zip and replay buffer) in ``folder``, oldest first."""
    out = []
    for p in folder.glob(f"{CKPT_PREFIX}_*_steps.zip") if folder.is_dir() else ():
        m = _CKPT_RE.match(p.name)
        if m is None:
            continue
        n = int(m.group(1))
        buf = folder / f"{CKPT_PREFIX}_replay_buffer_{n}_steps.pkl"
        if buf.is_file():
            out.append(Checkpoint(n, p, buf))
    return sorted(out, key=lambda c: c.steps)


def latest_checkpoint(run_dir: Path) -> Checkpoint:
    """The newest complete checkpoint of a training folder (or of its ``checkpoints/``)."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ConfigError(f"--resume {run_dir}: no such folder")
    folder = run_dir / "checkpoints" if (run_dir / "checkpoints").is_dir() else run_dir
    found = list_checkpoints(folder)
    if not found:
        raise ConfigError(
            f"--resume {run_dir}: no complete checkpoint ({CKPT_PREFIX}_<N>_steps.zip with its "
            f"{CKPT_PREFIX}_replay_buffer_<N>_steps.pkl) in {folder}"
        )
    return found[-1]


def _check_resumable(cfg: TrainConfig, scenario: Scenario, run_dir: Path) -> None:
    """Refuse a ``--resume`` whose config differs from the run's (beyond `RESUME_MAY_CHANGE`)."""
    old_path = run_dir / "config.toml"
    if not old_path.is_file():
        raise ConfigError(f"--resume {run_dir}: no config.toml (not a training folder written by train)")
    old = load_train_config(old_path)
    if old.load_scenario() != scenario:
        raise ConfigError(
            f"--resume {run_dir}: the scenario differs from the run's scenario.toml; "
            f"resume with its own config: {old_path}"
        )
    new_flat, old_flat = flatten_dotted(cfg.resolved()), flatten_dotted(old.resolved())
    for key in sorted(set(new_flat) | set(old_flat)):
        if key in RESUME_MAY_CHANGE:
            continue
        if new_flat.get(key) != old_flat.get(key):
            raise ConfigError(
                f"--resume {run_dir}: {key} = {new_flat.get(key)!r} differs from the run's "
                f"{old_flat.get(key)!r} (config.toml); only {', '.join(RESUME_MAY_CHANGE)} may change"
            )


# ------------------------------------------------------------------------ train
@dataclass(frozen=True)
class TrainResult:
    out_dir: Path
    steps_start: int  # env steps of the model when this invocation began (0, or the checkpoint's)
    steps_end: int  # env steps when it ended
    wall_s: float  # wall time of the training loop [s]
    policy: Path  # the final model
    checkpoint: Path  # the last checkpoint (model zip)
    interrupted: bool = False


class TrainingInterrupted(KeyboardInterrupt):
    """Ctrl-C (or SIGTERM) during training; a checkpoint of the step reached was saved
    first, and the envs closed (their temporary folders removed)."""

    def __init__(self, result: TrainResult, signum: int = signal.SIGINT) -> None:
        super().__init__(f"interrupted at step {result.steps_end}")
        self.result = result
        self.signum = int(signum)


def default_out_dir(cfg: TrainConfig) -> Path:
    return Path("results") / f"train-{cfg.name}-seed{cfg.seed}"


def make_logger(out: Path) -> Logger:
    """SB3 logger to ``out/progress.csv`` (appended to) and TensorBoard ``out/tb/``."""
    return Logger(
        folder=str(out),
        output_formats=[
            AppendingCSVOutputFormat(out / "progress.csv"),
            TensorBoardOutputFormat(str(out / "tb")),
        ],
    )


def _write_train_json(out: Path, entry: dict[str, Any]) -> None:
    path = out / "train.json"
    runs: list[dict[str, Any]] = []
    if path.is_file():
        try:
            runs = list(json.loads(path.read_text()).get("invocations", []))
        except (json.JSONDecodeError, AttributeError):
            log.warning("%s is not valid JSON; starting a new record", path)
    runs.append(entry)
    doc = {
        "steps": entry["steps_end"],
        "wall_s_total": round(sum(r["wall_s"] for r in runs), 3),
        "invocations": runs,
    }
    atomic_write(path, json.dumps(doc, indent=2) + "\n")


def train(
    config: str | Path | TrainConfig,
    out_dir: str | Path | None = None,
    *,
    steps: int | None = None,
    seed: int | None = None,
    resume: str | Path | None = None,
    device: str | None = None,
    quiet: bool = True,
    command: Sequence[str] | None = None,
) -> TrainResult:
    """Train (or, with ``resume``, continue training) SAC and write the training folder.

    ``steps`` is the total env-step count to reach (``train.total_steps``), also when
    resuming. Raises `ConfigError` for bad input before anything is written, and
    `TrainingInterrupted` on Ctrl-C or SIGTERM (after saving a checkpoint and closing
    the envs). Nothing is left in the temp dir (`torch_cache_scratch`).
    """
    with torch_cache_scratch():
        return _train(config, out_dir, steps, seed, resume, device, quiet, command)


@contextlib.contextmanager
def torch_cache_scratch() -> Iterator[None]:
    """torch makes its compile cache folder, ``$TMPDIR/torchinductor_<user>``, when the
    first optimiser is built (it imports ``torch._dynamo``) and leaves it, empty, in the
    temp dir. Unless ``TORCHINDUCTOR_CACHE_DIR`` is set, it points at a scratch folder of
    this process (`cavmerge.io.scratch_env_dir`: a killed process's is removed by the next)."""
    with scratch_env_dir("TORCHINDUCTOR_CACHE_DIR", "cavmerge_torch_"):
        yield


def _train(
    config: str | Path | TrainConfig,
    out_dir: str | Path | None,
    steps: int | None,
    seed: int | None,
    resume: str | Path | None,
    device: str | None,
    quiet: bool,
    command: Sequence[str] | None,
) -> TrainResult:
    cfg = config if isinstance(config, TrainConfig) else load_train_config(config)
    cfg = with_overrides(cfg, steps=steps, seed=seed, device=device)
    scenario = cfg.load_scenario()
    dev = resolve_device(cfg.device)
    ckpt: Checkpoint | None = None
    if resume is not None:
        resume_dir = Path(resume)
        ckpt = latest_checkpoint(resume_dir)
        _check_resumable(cfg, scenario, resume_dir)
        if ckpt.steps >= cfg.train.total_steps:
            raise ConfigError(
                f"--resume {resume_dir}: its latest checkpoint is at step {ckpt.steps} >= total steps "
                f"{cfg.train.total_steps}; pass --steps N with N > {ckpt.steps} to train on"
            )
        out = Path(out_dir) if out_dir is not None else resume_dir
        if out.resolve() != resume_dir.resolve() and (out / "config.toml").exists():
            raise ConfigError(
                f"--out {out} already holds another training run; resume into {resume_dir} itself "
                "(leave --out out) or choose an empty --out"
            )
    else:
        out = Path(out_dir) if out_dir is not None else default_out_dir(cfg)
        if (out / "config.toml").exists() and list_checkpoints(out / "checkpoints"):
            raise ConfigError(
                f"--out {out} already holds a training run; continue it with --resume {out}, "
                "or choose another --out"
            )
    check_output_dir(out)
    env_cfg = cfg.env_config()
    train_env = train_env_of(cfg, scenario, env_cfg)  # the env's own checks raise ConfigError here
    eval_env: VecEnv | None = None
    logger: Logger | None = None
    try:
        torch.set_num_threads(cfg.torch_threads)
        if ckpt is None:
            model = build_model(cfg, train_env, dev)
        else:
            model = _load_checkpoint(ckpt, train_env, dev, model_class(cfg))
            model.set_random_seed(
                int(np.random.SeedSequence([cfg.seed, RESUME_STREAM, ckpt.steps]).generate_state(1)[0])
            )
            log.info("resumed from %s (step %d)", ckpt.model, ckpt.steps)

        # study episodes: the other CAVs follow the policy being trained in a share of them
        for e in getattr(train_env, "envs", []):
            if isinstance(e.unwrapped, StudyMergeEnv):
                e.unwrapped.set_behaviour_policy(lambda obs, m=model: m.predict(obs, deterministic=True)[0])
        if ckpt is None:  # a run stopped before its first checkpoint left nothing to continue
            for name in ("progress.csv", "train.json", "command.txt"):
                (out / name).unlink(missing_ok=True)
            for name in ("tb", "eval"):
                shutil.rmtree(out / name, ignore_errors=True)
        for folder in (out, out / "checkpoints", out / "eval"):  # of a process killed while saving
            remove_stale_temporaries(folder)
        out.mkdir(parents=True, exist_ok=True)
        atomic_write(out / "scenario.toml", scenario_toml(scenario.resolved()))
        atomic_write(out / "config.toml", scenario_toml(cfg.resolved("scenario.toml")))
        cmd = " ".join(command) if command is not None else "(python API) cavmerge.rl.train.train"
        with (out / "command.txt").open("a") as f:
            f.write(cmd + "\n")
        logger = make_logger(out)
        model.set_logger(logger)
        start = int(model.num_timesteps)
        checkpoints = StepCheckpoints(
            cfg.train.checkpoint_freq_steps,
            out / "checkpoints",
            cfg.train.keep_checkpoints,
            cfg.train.keep_policies_every_steps,
        )
        callbacks: list[BaseCallback] = [StopOnInterrupt(), EnvStatsCallback(), checkpoints]
        budgeted = isinstance(env_cfg, StudyEnvConfig) and env_cfg.time_price == "budget"
        budget = TimeBudgetCallback(env_cfg) if budgeted else None
        if cfg.train.eval_freq_steps > 0:
            for var in THREAD_ENV:  # the eval env's process inherits them
                os.environ.setdefault(var, str(cfg.torch_threads))
            eval_cfg = env_cfg if budget is None else time_budget_eval_config(budget.cfg)
            eval_factory = EnvFactory(scenario, eval_cfg, ignore_sigint=True)
            # the child starts with Ctrl-C blocked (the mask survives exec; its env then ignores
            # it), so a Ctrl-C to the terminal's process group while it imports prints nothing
            # (the resource tracker first: starting it unblocks SIGINT in this process)
            from multiprocessing import resource_tracker

            resource_tracker.ensure_running()
            # and here a Ctrl-C only sets a flag, raised once the env is built and can be
            # closed: SIGINT is not always still blocked in this process while the child
            # starts, and an exception inside SubprocVecEnv's constructor would leave its
            # worker a half-read pipe (it printed a ConnectionResetError traceback)
            with deferred_sigint():
                mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
                try:
                    eval_env = SubprocVecEnv([eval_factory], start_method="spawn")
                finally:
                    signal.pthread_sigmask(signal.SIG_SETMASK, mask)
            callbacks.append(
                SeededEvalCallback(
                    eval_env,
                    seed=cfg.eval_seed(),
                    callback_after_eval=budget,
                    n_eval_episodes=cfg.train.eval_episodes,
                    eval_freq=cfg.train.eval_freq_steps,
                    log_path=str(out / "eval"),
                    best_model_save_path=str(out / "eval"),
                    deterministic=True,
                    verbose=0,
                )
            )
        if cfg.train.progress_bar and not quiet:
            callbacks.append(ProgressBarCallback())
        t0 = time.perf_counter()
        interrupted = False
        signum = int(signal.SIGINT)
        try:
            with deferred_sigint(), warnings.catch_warnings():
                # in-process training env, eval env in a subprocess (libsumo: one SUMO per process)
                warnings.filterwarnings("ignore", message="Training and eval env are not of the same type")
                model.learn(
                    total_timesteps=cfg.train.total_steps - start,
                    callback=CallbackList(callbacks),
                    log_interval=cfg.train.log_interval_episodes,
                    reset_num_timesteps=ckpt is None,
                    progress_bar=False,
                )
        except KeyboardInterrupt as exc:  # SIGINT or SIGTERM (`cavmerge.interrupts`)
            interrupted = True
            signum = exit_code(exc) - 128
        wall = time.perf_counter() - t0
        if interrupted and int(model.num_timesteps) >= cfg.train.total_steps:
            interrupted = False  # it came after the last step: nothing was left to stop
        # the closing writes and clean-up run to their end whatever signal comes now; one that
        # comes here, after the last step, is too late to stop anything (the training is done)
        with deferred_sigint(raise_pending=False):
            last = checkpoints.save(model)
            policy = out / "policy.zip"
            if not interrupted:
                atomic_save(model.save, policy)
            end = int(model.num_timesteps)
            _write_train_json(
                out,
                {
                    "command": cmd,
                    "resumed_from": None if ckpt is None else str(ckpt.model),
                    "steps_start": start,
                    "steps_end": end,
                    "wall_s": round(wall, 3),
                    "steps_per_s": round((end - start) / wall, 3) if wall > 0 else None,
                    "interrupted": interrupted,
                    "device": str(dev),
                    "torch_threads": cfg.torch_threads,
                    "seed": cfg.seed,
                    "learning_rates": model.learning_rates(),
                    "safety_breaches_total": model.safety_breaches,
                    "mpc_infeasible_steps_total": model.mpc_infeasible_steps,
                    "versions": versions(),
                    "git_commit": git_commit(),
                },
            )
            _close(logger, eval_env, train_env)
        result = TrainResult(out, start, end, wall, policy, last, interrupted)
        if interrupted:
            raise TrainingInterrupted(result, signum)
        return result
    finally:
        _close(logger, eval_env, train_env)  # again, if an error or a signal came earlier


def _close(logger: Logger | None, *envs: VecEnv | None) -> None:
    """Close the logger and the envs (their SUMO, their temporary folders; again: no-op)."""
    if logger is not None:
        logger.close()
    for env in envs:
        if env is not None:
            try:
                env.close()
            except (OSError, EOFError) as exc:  # a child killed by Ctrl-C has no pipe left
                log.warning("closing an env failed: %s", exc)


def _load_checkpoint(
    ckpt: Checkpoint, env: VecEnv, device: torch.device, cls: type[DualRateSAC] = DualRateSAC
) -> DualRateSAC:
    """A checkpoint's model with its replay buffer, on ``env``; `ConfigError` if unreadable."""
    try:
        model = cls.load(ckpt.model, env=env, device=device)
        model.load_replay_buffer(ckpt.replay_buffer)
    except (
        ValueError,
        KeyError,
        OSError,
        EOFError,
        RuntimeError,
        AssertionError,
        pickle.UnpicklingError,
    ) as exc:
        raise ConfigError(f"--resume: checkpoint {ckpt.model} cannot be loaded: {_short(exc)}") from None
    return model


def _short(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or "(no message)"
    return f"{type(exc).__name__}: {text}"[:300]


def one_line(res: TrainResult) -> str:
    n = res.steps_end - res.steps_start
    rate = n / res.wall_s if res.wall_s > 0 else math.nan
    return (
        f"SAC: steps {res.steps_start} -> {res.steps_end} in {res.wall_s:.1f} s ({rate:.1f} steps/s), "
        f"policy {res.policy}, checkpoint {res.checkpoint}"
    )
