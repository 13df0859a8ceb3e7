"""The training's SB3 callbacks: env statistics to the logger (`EnvStatsCallback`), the
time budget (`TimeBudgetCallback`; held to full co-simulation runs: `RunsBudgetCallback`),
Ctrl-C between steps (`StopOnInterrupt`), the checkpoints (`StepCheckpoints`), seeded
evaluations (`SeededEvalCallback`), the progress bar; the appending CSV logger format."""

from __future__ import annotations

import logging
import os
import re
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback, EvalCallback
from stable_baselines3.common.logger import CSVOutputFormat
from stable_baselines3.common.vec_env import VecEnv

from cavmerge.env import StudyEnvConfig
from cavmerge.errors import ConfigError
from cavmerge.interrupts import raise_if_interrupted
from cavmerge.io import (
    atomic_save,
)
from cavmerge.rl.checkpoints import (
    CKPT_PREFIX,
    EXACT_FORMAT,
    list_checkpoints,
    state_path,
    write_exact_state,
)
from cavmerge.rl.sac import DualRateSAC

log = logging.getLogger(__name__)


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
            "termination_penalty": 0.0, "time_price": "fixed", "w_action": 0.0,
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
        parent = self.parent
        assert isinstance(parent, EvalCallback)
        self.record(-float(parent.last_mean_reward))
        return True

    def record(self, lost: float) -> None:
        """One evaluation's time lost: the budget if there is none yet, else the price moved
        (and given to the training env); kept in the state and logged."""
        st, cfg = self.state(), self.cfg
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


class PolicyFile:
    """A controller factory for `cavmerge.study.evaluation`: the ``rl`` controller with the policy
    file ``path`` (picklable: it travels to the evaluation's worker processes)."""

    def __init__(self, path: str) -> None:
        self.path = path

    def __call__(self, sc: Any) -> Any:
        from cavmerge.controllers import make

        return make("rl", sc, policy=self.path)


def budget_point(rate: float, share: float) -> dict[str, Any]:
    """The scenario keys of a budget run's point (the envelope's ``sdf`` order)."""
    return {"sequencing": "sdf", "demand.rate_main_vps": rate, "demand.rate_merge_vps": rate,
            "demand.cav_share": share}  # fmt: skip


class RunsBudgetCallback(BaseCallback):
    """The time price as a Lagrange multiplier held to full co-simulation runs (``[fleet] budget
    = "runs"``): every ``every`` env steps (transitions) the current actor drives EVERY CAV of
    the runs of the ``scenario`` file at ``points`` x ``seeds`` (`cavmerge.study.evaluation`,
    ``workers`` processes), and their mean travel time ``m`` is held to the gain schedule's
    ``B`` on the same runs (measured once, at the start; times ``1 + time_budget_pct / 100``,
    the schedule's exactly by default): ``w <- clip(w * exp(rate * (m - B) / B), 0,
    time_price_max)``.

    Unlike `TimeBudgetCallback` (an eval env whose other CAVs follow their study behaviour) it
    sees what a policy costs when all CAVs follow it: the queues and admission waits one CAV's
    slowing causes for the ones behind. State, logging and resume as `TimeBudgetCallback`
    (``model.time_budget``; ``train/time_price``, ``train/time_budget``,
    ``train/time_lost_eval``: here the runs' mean travel time [s]).

    With ``[env] fuel_price = "budget"`` the same runs' mean fuel ``f`` holds the fuel price
    (the reward's weight per mL, starting at ``w_fuel``) to the schedule's ``F`` the same way:
    ``w_f <- clip(w_f * exp(fuel_price_rate * (f - F) / F), 0, time_price_max)`` (``F``: the
    schedule's plus ``fuel_budget_pct`` %, 0 by default); both
    constraints (travel and fuel not above the schedule's) are then held by their prices and
    ½u² is what is left to minimise (``fuel_price``, ``fuel_budget``, ``fuel_evaluations`` in
    the state).

    With ``stat = "paired_median"`` (``[fleet] budget_stat``) the relative excess of each
    check is not that of the means but the median over the runs of the policy's value over
    the schedule's on the same run, less 1 (``rel = median_i(m_i / B_i) - 1``, fuel
    ``median_i(f_i / F_i) - 1`` with ``F_i`` the schedule's run i plus ``fuel_budget_pct``
    %): a run where the schedule (or the policy) jams moves it no more than any other. The
    schedule's runs are kept in the state (``budget_runs``, ``fuel_budget_runs``) and each
    evaluation records, after the price, its ``rel`` and the policy's runs.

    With ``per = "level"`` (``[fleet] budget_per``) each demand level of the points (their
    distinct rates) has its own time and fuel price, each moved by the same formula with the
    excess (of ``stat``) of that level's runs only, and the training env gets them as a table
    of (rate, price) pairs (`cavmerge.rl.fleet.price_at`: a run at a rate between two levels
    pays the linear interpolation): each level's travel time and fuel are held to the
    schedule's on that level's runs, not only their mean over the envelope (``levels``,
    ``level_prices``, ``level_fuel_prices`` in the state; ``price`` and ``fuel_price`` their
    means, for the logs; each evaluation records, after the mean price, each level's excess,
    the policy's runs and the level prices)."""

    def __init__(
        self,
        cfg: StudyEnvConfig,
        scenario: Path,
        points: tuple[tuple[float, float], ...],
        seeds: tuple[int, ...],
        every: int,
        workers: int,
        scratch: Path,
        stat: str = "mean",
        per: str = "envelope",
    ) -> None:
        super().__init__()
        self.cfg, self.scenario, self.points, self.seeds = cfg, scenario, points, seeds
        self.every, self.workers, self.scratch = max(1, every), workers, scratch
        self.stat, self.per = stat, per
        self.levels = sorted({float(r) for r, _ in points})
        # the budget runs of each level, as indices into the runs (points, then seeds)
        n = len(seeds)
        self.level_runs = [
            [i * n + j for i, (r, _) in enumerate(points) if float(r) == lv for j in range(n)]
            for lv in self.levels
        ]

    state = TimeBudgetCallback.state
    record = TimeBudgetCallback.record  # (the budget is set at the start: each call moves the price)

    @property
    def fuel_held(self) -> bool:
        return self.cfg.fuel_price == "budget"

    def apply(self) -> None:
        """Give the training env the current prices (at the start, and after a resume): one
        each, or with ``per = "level"`` a (rate, price) table each."""
        st = self.state()
        if self.per == "level":
            self.training_env.env_method(
                "set_time_price", [*zip(st["levels"], st["level_prices"], strict=True)]
            )
            if self.fuel_held:
                table = [*zip(st["levels"], st["level_fuel_prices"], strict=True)]
                self.training_env.env_method("set_fuel_price", table)
            return
        TimeBudgetCallback.apply(self)
        if self.fuel_held:
            self.training_env.env_method("set_fuel_price", st["fuel_price"])

    def runs(self, controller: Any) -> tuple[list[float], list[float]]:
        """Each budget run's mean travel time [s] and mean fuel [mL] with ``controller``, in
        the order of the points, then the seeds."""
        from cavmerge.study.evaluation import Case, evaluate_cases

        cases = [
            Case(controller, seed, self.scenario, budget_point(rate, share), label="budget")
            for rate, share in self.points
            for seed in self.seeds
        ]
        rows = evaluate_cases(cases, workers=self.workers, check=raise_if_interrupted)
        return [float(v) for v in rows.travel_time_s_mean], [float(v) for v in rows.fuel_ml_mean]

    def _init_callback(self) -> None:
        st = self.state()
        if st["budget"] is not None and self._keeps_runs() and "budget_runs" not in st:
            raise ConfigError(
                "fleet.budget_stat / budget_per: this run's budget was set as one mean over the runs; "
                "resume it as it started"
            )
        if st["budget"] is None:
            travel, fuel_runs = self.runs("scheduled")
            schedule, margin = float(np.mean(travel)), 1 + self.cfg.time_budget_pct / 100
            st["budget"], fuel = schedule * margin, float(np.mean(fuel_runs))
            st["evaluations"].append([int(self.num_timesteps), schedule, st["price"]])
            if self._keeps_runs():
                st["budget_runs"] = [t * margin for t in travel]
            if self.per == "level":
                st["levels"] = list(self.levels)
                st["level_prices"] = [float(self.cfg.w_time)] * len(self.levels)
            if self.fuel_held:
                st["fuel_price"] = float(self.cfg.w_fuel)
                st["fuel_budget"] = fuel * (1 + self.cfg.fuel_budget_pct / 100)
                st["fuel_evaluations"] = [[int(self.num_timesteps), fuel, st["fuel_price"]]]
                if self._keeps_runs():
                    st["fuel_budget_runs"] = [f * (1 + self.cfg.fuel_budget_pct / 100) for f in fuel_runs]
                if self.per == "level":
                    st["level_fuel_prices"] = [float(self.cfg.w_fuel)] * len(self.levels)
        self.apply()

    def _keeps_runs(self) -> bool:
        """Whether the state keeps the schedule's runs (a paired statistic, or prices per level)."""
        return self.stat == "paired_median" or self.per == "level"

    def excess(self, values: list[float], budget: list[float]) -> float:
        """The relative excess of ``values`` over the schedule's ``budget`` runs (the same
        runs): `paired_excess`, or with ``stat = "mean"`` that of the means."""
        if self.stat == "paired_median":
            return self.paired_excess(values, budget)
        b = float(np.mean(budget))
        return (float(np.mean(values)) - b) / max(abs(b), 1e-6)

    def _move_levels(self, key: str, runs: list[float], budget: list[float], rate: float) -> list[float]:
        """Each level's price ``st[key][l]`` moved by its runs' excess; returns the excesses."""
        st, cap = self.state(), self.cfg.time_price_max
        rels = [self.excess([runs[i] for i in idx], [budget[i] for i in idx]) for idx in self.level_runs]
        st[key] = [float(np.clip(w * np.exp(rate * r), 0.0, cap)) for w, r in zip(st[key], rels, strict=True)]
        return rels

    @staticmethod
    def paired_excess(values: list[float], budget: list[float]) -> float:
        """``median_i(values_i / budget_i) - 1``: the relative excess of ``stat =
        "paired_median"``."""
        if len(values) != len(budget):
            raise RuntimeError(f"budget runs: {len(values)} runs against the schedule's {len(budget)}")
        return float(np.median(np.asarray(values) / np.maximum(np.abs(budget), 1e-6))) - 1.0

    def record_time(self, travel: list[float]) -> None:
        """One check's runs: the time price moved by the mean's excess (`TimeBudgetCallback.record`)
        or, paired, by `paired_excess` (the same formula and clip), given to the training env,
        kept in the state and logged."""
        st, cfg = self.state(), self.cfg
        m = float(np.mean(travel))
        if not self._keeps_runs():
            self.record(m)
            return
        if self.per == "level":
            rel: Any = self._move_levels("level_prices", travel, st["budget_runs"], cfg.time_price_rate)
            st["price"] = float(np.mean(st["level_prices"]))
            extra = [list(st["level_prices"])]
        else:
            rel = self.paired_excess(travel, st["budget_runs"])
            st["price"] = float(
                np.clip(st["price"] * np.exp(cfg.time_price_rate * rel), 0.0, cfg.time_price_max)
            )
            extra = []
        self.apply()
        st["evaluations"].append([int(self.num_timesteps), m, st["price"], rel, list(travel), *extra])
        self.logger.record("train/time_price", st["price"])
        self.logger.record("train/time_budget", st["budget"])
        self.logger.record("train/time_lost_eval", m)
        self.logger.record("train/time_excess_eval", float(np.mean(rel)))  # (per level: their mean)

    def record_fuel(self, fuel_runs: list[float]) -> None:
        """One check's fuel: the fuel price moved as the time price is (same clip, the mean's
        excess or, paired, `paired_excess`), given to the training env, kept in the state
        and logged (``train/fuel_price``, ``train/fuel_budget``, ``train/fuel_eval``)."""
        st, cfg = self.state(), self.cfg
        fuel = float(np.mean(fuel_runs))
        extra: list[Any] = []
        if self.per == "level":
            rels = self._move_levels(
                "level_fuel_prices", fuel_runs, st["fuel_budget_runs"], cfg.fuel_price_rate
            )
            st["fuel_price"] = float(np.mean(st["level_fuel_prices"]))
            extra = [rels, list(fuel_runs), list(st["level_fuel_prices"])]
        else:
            if self.stat == "paired_median":
                rel = self.paired_excess(fuel_runs, st["fuel_budget_runs"])
                extra = [rel, list(fuel_runs)]
            else:
                rel = (fuel - st["fuel_budget"]) / max(abs(st["fuel_budget"]), 1e-6)
            st["fuel_price"] = float(
                np.clip(st["fuel_price"] * np.exp(cfg.fuel_price_rate * rel), 0.0, cfg.time_price_max)
            )
        st["fuel_evaluations"].append([int(self.num_timesteps), fuel, st["fuel_price"], *extra])
        if self.per == "level":
            self.apply()
        else:
            self.training_env.env_method("set_fuel_price", st["fuel_price"])
        self.logger.record("train/fuel_price", st["fuel_price"])
        self.logger.record("train/fuel_budget", st["fuel_budget"])
        self.logger.record("train/fuel_eval", fuel)

    def _on_step(self) -> bool:
        if self.num_timesteps % self.every:
            return True
        # a temporary's name (`remove_stale_temporaries` removes it after a kill)
        path = self.scratch / ".budget_policy.tmp.zip"
        self.model.save(path)
        try:
            travel, fuel = self.runs(PolicyFile(str(path)))
        finally:
            path.unlink(missing_ok=True)
        self.record_time(travel)
        if self.fuel_held:
            self.record_fuel(fuel)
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

    A fleet training's (`FleetSAC`) scheduled checkpoints are EXACT: written once the
    step's transition is done with (every callback run, its episode counted), with the
    state that continues the run bit for bit (``sac_state_<N>_steps.pkl``, written first,
    `FleetSAC.exact_state`); ``--resume`` starts from the newest exact one.

    A checkpoint off that schedule (of a Ctrl-C, or at a total not a multiple of it) is
    kept only while it is the newest: once a run resumed from it writes the next one, the
    folder holds what an uninterrupted run's does. A replay buffer or exact state whose
    model zip never came (killed between the renames) goes too."""

    def __init__(
        self,
        save_freq: int,
        save_path: Path,
        keep: int,
        keep_policies_every: int = 0,
        on_saved: Callable[[int], None] | None = None,
    ) -> None:
        super().__init__(save_freq, str(save_path), name_prefix=CKPT_PREFIX, save_replay_buffer=True)
        self.keep = keep
        self.keep_policies_every = keep_policies_every
        self.on_saved = on_saved  # called with the step after each checkpoint (train.json's record)
        self.last_saved_step = -1

    def _on_step(self) -> bool:
        if self.num_timesteps % self.save_freq == 0:
            if hasattr(self.model, "exact_state"):  # `FleetSAC`: with its exact state, once
                self.model._fleet_checkpoint_due = self.save_exact  # the step is done with
            else:
                self.save(self.model)
        return True

    def save_exact(self, model: Any, rollout_done: int) -> Path:
        """The checkpoint with the model's exact state (`FleetSAC.exact_state`), written
        first: a resume from it continues the run bit for bit."""
        return self.save(model, {"format": EXACT_FORMAT, **model.exact_state(rollout_done)})

    def save(self, model: Any, exact: dict[str, Any] | None = None) -> Path:
        """Save ``model``'s checkpoint at its current step (once per step), with ``exact``
        (its exact state) if given; the model's path."""
        self.num_timesteps = int(model.num_timesteps)
        model_path = Path(self._checkpoint_path(extension="zip"))
        if self.last_saved_step == self.num_timesteps:
            return model_path
        folder = Path(self.save_path)
        folder.mkdir(parents=True, exist_ok=True)
        if exact is not None:
            write_exact_state(state_path(folder, self.num_timesteps), exact)
        else:  # (one left at this step by an earlier invocation would call it exact)
            state_path(folder, self.num_timesteps).unlink(missing_ok=True)
        buffer_path = Path(self._checkpoint_path("replay_buffer_", extension="pkl"))
        atomic_save(model.save_replay_buffer, buffer_path)
        atomic_save(model.save, model_path)  # the model's zip marks a complete checkpoint
        self.last_saved_step = self.num_timesteps
        log.info("checkpoint at step %d: %s", self.num_timesteps, model_path)
        found = list_checkpoints(folder)
        off_schedule = [c for c in found[:-1] if c.steps % self.save_freq != 0]
        every = self.keep_policies_every
        for old in off_schedule + [c for c in found if c not in off_schedule][: -self.keep]:
            if not (every and old.steps % every == 0):  # a selection candidate keeps its policy
                old.model.unlink(missing_ok=True)
            old.replay_buffer.unlink(missing_ok=True)
            if old.state is not None:
                old.state.unlink(missing_ok=True)
        for kind in ("replay_buffer_", "state_"):  # of a checkpoint whose model zip never came
            for part in folder.glob(f"{CKPT_PREFIX}_{kind}*_steps.pkl"):
                m = re.fullmatch(rf"{CKPT_PREFIX}_{kind}(\d+)_steps\.pkl", part.name)
                if m and not (folder / f"{CKPT_PREFIX}_{m.group(1)}_steps.zip").exists():
                    part.unlink(missing_ok=True)
        if self.on_saved is not None:
            self.on_saved(self.num_timesteps)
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
