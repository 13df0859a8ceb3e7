"""SAC training of the θ policy (SPEC §8): ``cavmerge train``.

A training config (TOML, `load_train_config`; e.g. ``configs/train_sac_fleet.toml``, the
shipped policy's run) holds every setting; unknown keys are refused, paths resolve relative
to the config file. Every default is run r2's design (``configs/train_sac_residual_r2.toml``,
the policy shipped until 2026-12-24: study episodes, a residual on the gain schedule's base,
its SAC hyperparameters), so an empty config trains that short design; the shipped policy's
10^6-transition fleet run sets its own keys (``configs/train_sac_fleet.toml``);
``configs/train_sac.toml`` is the paper's three-vehicle setting. The keys::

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

``--resume DIR`` loads a checkpoint of DIR (model with its step count and optimiser
states, replay buffer) and trains on to ``train.total_steps`` (``--steps``); the config
must equal DIR's ``config.toml`` except ``train.total_steps``, ``device``,
``torch_threads``, ``train.progress_bar`` and ``fleet.workers``.

* A fleet training (``episodes = "fleet"``) resumes EXACTLY: its scheduled checkpoints
  carry the state that continues the run bit for bit (``sac_state_<N>_steps.pkl``,
  `FleetSAC.exact_state`: every RNG of the learner, the transitions fetched but not yet
  stored, the rollout's place, and each collector's current co-simulation run as a
  journal -- its start's RNG state, its time and fuel prices and every policy action -- that is
  replayed to rebuild SUMO's state, checked against a fingerprint). ``--resume`` starts
  from the newest exact checkpoint written with the same ``fleet.workers``, removes the
  checkpoints and progress.csv rows after it (a stop's), and collects what came after it
  again, as the run collected it: a stopped and resumed run ends with the uninterrupted
  run's networks and replay buffer (``tests/rl/test_fleet.py``), on the same machine,
  versions and ``torch_threads``. A Ctrl-C therefore costs the work since the last
  scheduled checkpoint.
* Otherwise (a study or three-vehicle env, a fleet checkpoint without its state, or other
  ``fleet.workers``) it resumes from the newest complete checkpoint, its training env
  seeded from (seed, step count), so it does not replay the episodes of step 0: a
  continuation, not bit-identical to an uninterrupted run (the episode in progress at the
  checkpoint is dropped and the RNG streams differ).
"""

from __future__ import annotations

import contextlib
import datetime
import json
import logging
import math
import os
import shutil
import signal
import time
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.logger import Logger, TensorBoardOutputFormat
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv

from cavmerge.config import Scenario
from cavmerge.env import StudyEnvConfig, StudyMergeEnv, ThreeVehicleMergeEnv
from cavmerge.env.settings import HandEnvConfig
from cavmerge.errors import ConfigError
from cavmerge.interrupts import deferred_sigint, exit_code
from cavmerge.io import (
    atomic_save,
    atomic_write,
    check_output_dir,
    git_commit,
    remove_stale_temporaries,
    scratch_env_dir,
    versions,
)
from cavmerge.io import toml_text as scenario_toml
from cavmerge.rl.callbacks import (
    AppendingCSVOutputFormat,
    EnvStatsCallback,
    ProgressBarCallback,
    RunsBudgetCallback,
    SeededEvalCallback,
    StepCheckpoints,
    StopOnInterrupt,
    TimeBudgetCallback,
    time_budget_eval_config,
)
from cavmerge.rl.checkpoints import (
    RESUME_STREAM,
    Checkpoint,
    _check_resumable,
    _load_checkpoint,
    latest_checkpoint,
    list_checkpoints,
    read_exact_state,
    resume_checkpoint,
)
from cavmerge.rl.sac import DualRateSAC
from cavmerge.rl.train_config import TrainConfig, load_train_config, with_overrides

log = logging.getLogger(__name__)

THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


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
    """Add ``entry`` (one invocation) to ``out/train.json``. An invocation writes a ``"running"``
    entry at each checkpoint and replaces it with its ``"finished"`` / ``"interrupted"`` one at
    its end (the same ``started_at``); a ``"running"`` entry of another invocation is one whose
    process was killed after that checkpoint: it is kept, marked ``"killed"``."""
    path = out / "train.json"
    runs: list[dict[str, Any]] = []
    if path.is_file():
        try:
            runs = list(json.loads(path.read_text()).get("invocations", []))
        except (json.JSONDecodeError, AttributeError):
            log.warning("%s is not valid JSON; starting a new record", path)
    if runs and runs[-1].get("status") == "running":
        if runs[-1].get("started_at") == entry.get("started_at"):
            runs.pop()  # this invocation's own record of its last checkpoint
        else:
            runs[-1] = {**runs[-1], "status": "killed", "interrupted": True}
    runs.append(entry)
    doc = {
        "steps": entry["steps_end"],
        "wall_s_total": round(sum(r["wall_s"] for r in runs), 3),
        "invocations": runs,
    }
    atomic_write(path, json.dumps(doc, indent=2) + "\n")


def _invocation(
    model: DualRateSAC,
    cfg: TrainConfig,
    cmd: str,
    ckpt: Checkpoint | None,
    dev: torch.device,
    start: int,
    wall: float,
    status: str,
    started: tuple[str, str],
) -> dict[str, Any]:
    """train.json's entry of this invocation at the model's current step; ``started`` is the
    UTC time and the git commit of the checkout when it started (a commit made while it runs
    is not the code it ran)."""
    end = int(model.num_timesteps)
    started_at, commit = started
    return {
        "command": cmd,
        "resumed_from": None if ckpt is None else str(ckpt.model),
        "started_at": started_at,
        "status": status,
        "steps_start": start,
        "steps_end": end,
        "wall_s": round(wall, 3),
        "steps_per_s": round((end - start) / wall, 3) if wall > 0 else None,
        "interrupted": status == "interrupted",
        "device": str(dev),
        "torch_threads": cfg.torch_threads,
        "seed": cfg.seed,
        "learning_rates": model.learning_rates(),
        "safety_breaches_total": model.safety_breaches,
        "mpc_infeasible_steps_total": model.mpc_infeasible_steps,
        "versions": versions(),
        "git_commit": commit,
    }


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
    """The training in its phases: the config and the folder (`_resolve_folder`), the envs and
    the model (`_model`), the folder's files (`_prepare_folder`), the callbacks (`_callbacks`),
    SB3's learn loop (`_learn`) and the closing writes (`_finish`)."""
    cfg = config if isinstance(config, TrainConfig) else load_train_config(config)
    cfg = with_overrides(cfg, steps=steps, seed=seed, device=device)
    scenario = cfg.load_scenario()
    dev = resolve_device(cfg.device)
    ckpt, out = _resolve_folder(cfg, scenario, out_dir, resume)
    check_output_dir(out)
    env_cfg = cfg.env_config()
    train_env = train_env_of(cfg, scenario, env_cfg)  # the env's own checks raise ConfigError here
    eval_env: VecEnv | None = None
    logger: Logger | None = None
    try:
        torch.set_num_threads(cfg.torch_threads)
        model, exact = _model(cfg, train_env, dev, ckpt)
        cmd = _prepare_folder(cfg, scenario, out, ckpt, command)
        logger = make_logger(out)
        model.set_logger(logger)
        start = int(model.num_timesteps)
        started = (datetime.datetime.now(datetime.UTC).isoformat(timespec="milliseconds"), git_commit())
        t_start = time.perf_counter()

        def running(_steps: int) -> None:  # at each checkpoint: what a kill after it leaves
            wall = time.perf_counter() - t_start
            _write_train_json(out, _invocation(model, cfg, cmd, ckpt, dev, start, wall, "running", started))

        checkpoints = StepCheckpoints(
            cfg.train.checkpoint_freq_steps,
            out / "checkpoints",
            cfg.train.keep_checkpoints,
            cfg.train.keep_policies_every_steps,
            on_saved=running,
        )
        budgeted = isinstance(env_cfg, StudyEnvConfig) and env_cfg.time_price == "budget"
        runs_budget = budgeted and env_cfg.episodes == "fleet" and cfg.fleet.budget == "runs"
        budget = TimeBudgetCallback(env_cfg) if budgeted and not runs_budget else None
        if cfg.train.eval_freq_steps > 0:
            eval_cfg = env_cfg if budget is None else time_budget_eval_config(budget.cfg)
            eval_env = _eval_env(cfg, scenario, eval_cfg)
        runs = None
        if runs_budget:  # held to full runs with every CAV on the policy, not to the eval env
            f = cfg.fleet
            # the base scenario as the folder holds it (its file: the points are overrides of it)
            runs = RunsBudgetCallback(env_cfg, out / "scenario.toml", f.budget_points, f.budget_seeds,
                                      cfg.train.eval_freq_steps, max(1, f.workers), out,
                                      stat=f.budget_stat, per=f.budget_per)  # fmt: skip
        callbacks = _callbacks(cfg, out, checkpoints, eval_env, budget, quiet, runs)
        wall, interrupted, signum = _learn(model, cfg, callbacks, start, ckpt is not None, exact)
        # the closing writes and clean-up run to their end whatever signal comes now; one that
        # comes here, after the last step, is too late to stop anything (the training is done)
        with deferred_sigint(raise_pending=False):
            result = _finish(model, cfg, out, checkpoints, cmd, ckpt, dev, start, wall, interrupted, started)
            _close(logger, eval_env, train_env)
        if interrupted:
            raise TrainingInterrupted(result, signum)
        return result
    finally:
        _close(logger, eval_env, train_env)  # again, if an error or a signal came earlier


def _resolve_folder(
    cfg: TrainConfig, scenario: Scenario, out_dir: str | Path | None, resume: str | Path | None
) -> tuple[Checkpoint | None, Path]:
    """(the checkpoint to resume from or None, the training folder); `ConfigError` for a
    folder that holds another run, a finished one, or one that is not resumable."""
    if resume is None:
        out = Path(out_dir) if out_dir is not None else default_out_dir(cfg)
        if (out / "config.toml").exists() and list_checkpoints(out / "checkpoints"):
            raise ConfigError(
                f"--out {out} already holds a training run; continue it with --resume {out}, "
                "or choose another --out"
            )
        return None, out
    resume_dir = Path(resume)
    latest_checkpoint(resume_dir)  # (a clear error for a folder without one)
    _check_resumable(cfg, scenario, resume_dir)
    ckpt, newest = resume_checkpoint(resume_dir, cfg.fleet.workers)
    if ckpt.exact and ckpt is not newest:
        log.info(
            "resuming exactly from step %d (the newest checkpoint, at step %d, is not an exact "
            "one: the transitions after %d are collected again, as the run collected them)",
            ckpt.steps, newest.steps, ckpt.steps,
        )  # fmt: skip
    elif not ckpt.exact and cfg.env_config().episodes == "fleet":
        log.warning("resuming from step %d without an exact state: a continuation", ckpt.steps)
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
    return ckpt, out


def _model(
    cfg: TrainConfig, train_env: VecEnv, dev: torch.device, ckpt: Checkpoint | None
) -> tuple[DualRateSAC, dict[str, Any] | None]:
    """A fresh model, or the checkpoint's: from an exact one with its state taken (the
    collector rebuilt; the state is returned for its RNGs, restored just before ``learn``),
    else its env seeded from (seed, step count); in study episodes the other CAVs follow it
    in a share of them."""
    exact = None
    if ckpt is None:
        model = build_model(cfg, train_env, dev)
    else:
        model = _load_checkpoint(ckpt, train_env, dev, model_class(cfg))
        if ckpt.state is not None:
            exact = read_exact_state(ckpt.state)
            model.restore_exact(exact)  # type: ignore[attr-defined]
        else:
            model.set_random_seed(
                int(np.random.SeedSequence([cfg.seed, RESUME_STREAM, ckpt.steps]).generate_state(1)[0])
            )
        log.info("resumed from %s (step %d%s)", ckpt.model, ckpt.steps, ", exact" if exact else "")
    for e in getattr(train_env, "envs", []):
        if isinstance(e.unwrapped, StudyMergeEnv):
            e.unwrapped.set_behaviour_policy(lambda obs, m=model: m.predict(obs, deterministic=True)[0])
    return model, exact


def _prepare_folder(
    cfg: TrainConfig, scenario: Scenario, out: Path, ckpt: Checkpoint | None, command: Sequence[str] | None
) -> str:
    """The training folder before the first step: what a run stopped before its first
    checkpoint left removed, a killed save's temporaries removed, scenario.toml, config.toml
    and the command line appended to command.txt (returned)."""
    if ckpt is None:  # a run stopped before its first checkpoint left nothing to continue
        for name in ("progress.csv", "train.json", "command.txt"):
            (out / name).unlink(missing_ok=True)
        for name in ("tb", "eval"):
            shutil.rmtree(out / name, ignore_errors=True)
    elif ckpt.exact:  # the run goes on from ckpt: what came after it is collected again
        _drop_after(out, ckpt.steps)
    for folder in (out, out / "checkpoints", out / "eval"):  # of a process killed while saving
        remove_stale_temporaries(folder)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write(out / "scenario.toml", scenario_toml(scenario.resolved()))
    atomic_write(out / "config.toml", scenario_toml(cfg.resolved("scenario.toml")))
    cmd = " ".join(command) if command is not None else "(python API) cavmerge.rl.train.train"
    with (out / "command.txt").open("a") as f:
        f.write(cmd + "\n")
    return cmd


def _drop_after(out: Path, steps: int) -> None:
    """Before an exact resume from ``steps``: the checkpoints after it (of the stop; the run
    writes its own again) and progress.csv's rows after it (so the file reads as one run's)."""
    for c in list_checkpoints(out / "checkpoints"):
        if c.steps > steps:
            log.info("removing the checkpoint at step %d (after the exact one resumed from)", c.steps)
            for part in (c.state, c.replay_buffer, c.model):
                if part is not None:
                    part.unlink(missing_ok=True)
    progress = out / "progress.csv"
    if progress.is_file():
        import pandas as pd

        try:
            table = pd.read_csv(progress)
        except (pd.errors.EmptyDataError, pd.errors.ParserError):
            return
        if "time/total_timesteps" in table and (table["time/total_timesteps"] > steps).any():
            kept = table[~(table["time/total_timesteps"] > steps)]
            atomic_write(progress, kept.to_csv(index=False))


def _eval_env(cfg: TrainConfig, scenario: Scenario, eval_cfg: Any) -> VecEnv:
    """The evaluation env, in a spawned process that ignores Ctrl-C."""
    for var in THREAD_ENV:  # the eval env's process inherits them
        os.environ.setdefault(var, str(cfg.torch_threads))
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
            return SubprocVecEnv([eval_factory], start_method="spawn")
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, mask)


def _callbacks(
    cfg: TrainConfig,
    out: Path,
    checkpoints: StepCheckpoints,
    eval_env: VecEnv | None,
    budget: BaseCallback | None,
    quiet: bool,
    runs_budget: BaseCallback | None = None,
) -> list[BaseCallback]:
    """Ctrl-C, the env statistics, the checkpoints, the evaluations (with the time budget
    after each) and the progress bar."""
    callbacks: list[BaseCallback] = [StopOnInterrupt(), EnvStatsCallback(), checkpoints]
    if eval_env is not None:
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
    if runs_budget is not None:
        callbacks.append(runs_budget)
    if cfg.train.progress_bar and not quiet:
        callbacks.append(ProgressBarCallback())
    return callbacks


def _learn(
    model: DualRateSAC,
    cfg: TrainConfig,
    callbacks: list[BaseCallback],
    start: int,
    resumed: bool,
    exact: dict[str, Any] | None = None,
) -> tuple[float, bool, int]:
    """SB3's learn loop to ``train.total_steps`` (after an exact state's RNGs are restored):
    (wall [s], interrupted, the signal's number)."""
    t0 = time.perf_counter()
    interrupted = False
    signum = int(signal.SIGINT)
    if exact is not None:
        type(model).restore_rngs(exact, model)  # type: ignore[attr-defined]
    try:
        with deferred_sigint(), warnings.catch_warnings():
            # in-process training env, eval env in a subprocess (libsumo: one SUMO per process)
            warnings.filterwarnings("ignore", message="Training and eval env are not of the same type")
            model.learn(
                total_timesteps=cfg.train.total_steps - start,
                callback=CallbackList(callbacks),
                log_interval=cfg.train.log_interval_episodes,
                reset_num_timesteps=not resumed,
                progress_bar=False,
            )
    except KeyboardInterrupt as exc:  # SIGINT or SIGTERM (`cavmerge.interrupts`)
        interrupted = True
        signum = exit_code(exc) - 128
    wall = time.perf_counter() - t0
    if interrupted and int(model.num_timesteps) >= cfg.train.total_steps:
        interrupted = False  # it came after the last step: nothing was left to stop
    return wall, interrupted, signum


def _finish(
    model: DualRateSAC,
    cfg: TrainConfig,
    out: Path,
    checkpoints: StepCheckpoints,
    cmd: str,
    ckpt: Checkpoint | None,
    dev: torch.device,
    start: int,
    wall: float,
    interrupted: bool,
    started: tuple[str, str],
) -> TrainResult:
    """The last checkpoint, policy.zip (unless interrupted) and train.json."""
    last = checkpoints.save(model)
    policy = out / "policy.zip"
    if not interrupted:
        atomic_save(model.save, policy)
    end = int(model.num_timesteps)
    status = "interrupted" if interrupted else "finished"
    _write_train_json(out, _invocation(model, cfg, cmd, ckpt, dev, start, wall, status, started))
    return TrainResult(out, start, end, wall, policy, last, interrupted)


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


def one_line(res: TrainResult) -> str:
    n = res.steps_end - res.steps_start
    rate = n / res.wall_s if res.wall_s > 0 else math.nan
    return (
        f"SAC: steps {res.steps_start} -> {res.steps_end} in {res.wall_s:.1f} s ({rate:.1f} steps/s), "
        f"policy {res.policy}, checkpoint {res.checkpoint}"
    )
