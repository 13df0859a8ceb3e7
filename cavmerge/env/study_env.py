"""Episodes from the study itself (SPEC §7): the ego is one CAV of a full co-simulation run.

`StudyMergeEnv` (``cavmerge/StudyMerge-v0``; ``[env] episodes = "study"`` in a training
config) runs the scenario it is given -- by default the paper's, under the default entry
protocol -- in the co-simulation core of `cavmerge run` (SUMO through libsumo, Poisson
arrivals, admission at the CZ entry, FIFO by entry, the same MPC-CBF and plant). Each
episode:

* the episodes follow each other in one continuous study run: the ego is the next CAV to
  enter the CZ once the previous ego has left, so every situation of the run (light
  traffic at its start, the steady state later) is met as often as the study meets it;
* a run starts with a training seed from ``study_seeds`` (disjoint from the validation
  seeds 100-109 and the test seeds 0-9) and the behaviour of every CAV that is not the
  ego: with probability ``p_self`` the policy being trained (deterministic; set by the
  trainer with `set_behaviour_policy`, so that what the ego meets is shaped by upstream
  vehicles that use the same policy, as in deployment), else one controller of
  ``study_behaviours`` (registry names: the presets, ``scheduled``); it ends when its
  ``demand.n_vehicles`` have left (or after a breach or a truncation), and the next
  reset starts the next run;
* the agent's action gives the ego's θ each step (`controllers.ActionMap`: by default a
  multiplicative residual on the gain schedule's base θ, the shipped design; or the affine
  `Theta.from_action` onto the scenario's bounds with ``action_map = "absolute"``),
  passed to the run's step for the ego (`MergeSimulation.step`'s ``agents``), until it
  leaves the CZ (terminated), breaches (terminated, with ``termination_penalty``; a breach
  as the metrics count it, `metrics.Breaches`, as in `ThreeVehicleMergeEnv`) or has been in
  for ``max_episode_steps`` (truncated).

Observation: the 14 values of `ObservationEncoder` (as `ThreeVehicleMergeEnv`; the ego's
i_p and i_c are the core's). Reward in the study's units (`metrics`), per step of dt::

    r = -(w_half_u2 * ½ a² dt + w_fuel * f_v(v, a) dt + w_time * τ)
        - infeasible_penalty * [step infeasible] - termination_penalty * [breach]
        - w_action * Σ_i act_i² dt

(``act``: the agent's action, each entry in [-1, 1]; ``w_action`` is 0 by default: with the
residual map it prices moving θ off the schedule the residual moves),

with τ = dt (``time_cost = "per_step"``) or τ = dt - Δs / v_des (``"progress"``, the
default: the time lost this step against driving at v_des; its episode sum is the time in
the CZ minus the constant path length / v_des),

and ``- w_time * w_others_time * τ_others`` (0 by default): the time that the ego's
behaviour costs the others this step -- τ_others sums dt - Δs / v_des over the CAVs in the
CZ that have the ego as their i_p or i_c, plus dt for each road whose next entrant waits
at its origin while the ego is the latest vehicle to have entered the CZ on that road or
on either road (the entrant's i_p or i_c would be the ego; ``others_waits = "all"``: dt
for every vehicle waiting in that road's queue, each of them held by it); under the entry protocol a
vehicle's admission wait is part of its travel time, and without this term no ego pays
for the waits and the slowing down it causes behind it;

with ½u² in m²/s³, the polynomial fuel in mL and time in s, so that the episode return
is minus a weighted sum of the ego's table metrics (½u², fuel, travel time in the CZ),
its infeasible steps and its breaches. Every term is in ``info["reward_terms"]``.
The settings are `StudyEnvConfig` (`cavmerge.env.settings`: the ``[env]`` keys of
``episodes = "study"``); its defaults are run r2's (``configs/train_sac_residual_r2.toml``).
"""

from __future__ import annotations

import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from cavmerge import controllers
from cavmerge.config import Scenario
from cavmerge.control.mpc import MPC
from cavmerge.control.theta import Theta
from cavmerge.controllers import ActionMap, Controller, VehicleView
from cavmerge.cosim.simulation import MergeSimulation
from cavmerge.env.merge_env import (
    OBS_NAMES,
    ObservationEncoder,
    _check_free,
    _checked_action,
    _claim,
    _none_if_nan,
    _release,
    scenario_of,
)
from cavmerge.env.settings import StudyEnvConfig
from cavmerge.errors import ConfigError
from cavmerge.io import temporary_dir
from cavmerge.run.metrics import Breaches, fuel_rate_ml_s

STUDY_ENV_ID = "cavmerge/StudyMerge-v0"
STUDY_REWARD_TERMS = ("half_u2", "fuel", "time", "others_time", "infeasibility", "termination", "action")
WAIT_LIMIT_S = 600.0  # [s] simulated time a reset may wait for the next CAV to enter

PolicyFn = Callable[[np.ndarray], np.ndarray]  # observations (n, 14) -> actions (n, |θ|)


class PolicyBehaviour:
    """θ for CAVs from a policy function (the policy being trained), as `RLController` does."""

    name = "self"

    def __init__(self, predict: PolicyFn, encoder: ObservationEncoder, action_map: ActionMap) -> None:
        self.predict, self.encoder, self.action_map = predict, encoder, action_map

    def thetas(self, views: Sequence[VehicleView]) -> list[Theta]:
        if not views:
            return []
        obs = np.stack([self.encoder.encode(v) for v in views])
        return self.action_map.thetas(views, np.asarray(self.predict(obs)))


class _StudyController:
    """The episode's behaviour controller for every CAV but the ego (whose θ comes with each
    step from its action: `MergeSimulation.step`'s ``agents``)."""

    name = "rl-study-env"

    def __init__(self, behaviour: Controller) -> None:
        self.behaviour = behaviour

    def thetas(self, views: Sequence[VehicleView]) -> list[Theta]:
        return self.behaviour.thetas(views)


class StudyMergeEnv(gym.Env[np.ndarray, np.ndarray]):
    """One CAV of a full co-simulation run of ``scenario`` is the ego (see the module doc)."""

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012

    def __init__(
        self,
        scenario: Scenario | str | Path | None = None,
        config: StudyEnvConfig | None = None,
        render_mode: str | None = None,
    ) -> None:
        super().__init__()
        if render_mode is not None:
            raise ConfigError(f"StudyMergeEnv has no render modes, got render_mode={render_mode!r}")
        scenario = scenario_of(scenario)
        self.scenario: Scenario = scenario
        cfg = config or StudyEnvConfig()
        if not isinstance(cfg, StudyEnvConfig):
            raise ConfigError(f"StudyMergeEnv takes env.episodes = 'study', got {cfg.episodes!r}")
        self.config: StudyEnvConfig = cfg
        self.theta_bounds = scenario.theta_bounds_params()
        self.time_price = float(cfg.w_time)  # the time term's weight (`set_time_price`)
        self.encoder = ObservationEncoder.from_scenario(
            scenario, cfg.obs_margin_m, cfg.obs_heading_margin_rad
        )
        self.action_space = spaces.Box(-1.0, 1.0, shape=(Theta.size(),), dtype=np.float32)
        self.observation_space = spaces.Box(-1.0, 1.0, shape=(len(OBS_NAMES),), dtype=np.float32)
        self.mpc = MPC(
            scenario.geometry_params(), scenario.limits(), scenario.barrier_params(), scenario.mpc_settings()
        )
        self.dt = self.mpc.settings.dt_s  # the step: the MPC's
        self._behaviours = {n: controllers.make(n, scenario) for n in cfg.study_behaviours}
        self.action_map = ActionMap(scenario, cfg.action_settings())
        self.v_des = scenario.limits().v_des_mps
        self._self: PolicyBehaviour | None = None
        self._tmp: tempfile.TemporaryDirectory | None = None
        self._sim: MergeSimulation | None = None
        self._ctrl: _StudyController | None = None
        self._ego_id = ""
        self._steps = 0
        self._over = True
        self._safety: dict[str, float] = {}
        self.episode: dict[str, Any] = {}

    def set_behaviour_policy(self, predict: PolicyFn | None) -> None:
        """The policy that drives the other CAVs in a share ``p_self`` of the episodes."""
        self._self = None if predict is None else PolicyBehaviour(predict, self.encoder, self.action_map)

    def set_time_price(self, w_time: float) -> None:
        """The time term's weight from now on (``time_price = "budget"``: set by the trainer)."""
        if not (np.isfinite(w_time) and w_time >= 0):
            raise ValueError(f"time price must be a finite number >= 0, got {w_time}")
        self.time_price = float(w_time)

    # ------------------------------------------------------------ episodes
    def _new_run(self) -> None:
        """Start the next study run: a training seed and the other CAVs' behaviour."""
        self._close_sim()
        _check_free(self)
        cfg, rng = self.config, self.np_random
        sumo_seed = int(rng.integers(cfg.study_seeds[0], cfg.study_seeds[1] + 1))
        use_self = bool(rng.random() < cfg.p_self) and self._self is not None
        name = "self" if use_self else cfg.study_behaviours[int(rng.integers(len(cfg.study_behaviours)))]
        behaviour: Controller = self._self if use_self else self._behaviours[name]  # type: ignore[assignment]
        self._ctrl = _StudyController(behaviour)
        if self._tmp is None:
            self._tmp = temporary_dir("cavmerge_env_")  # a killed process's is removed by the next
        self.mpc.reset()
        sim = MergeSimulation(
            self.scenario, self._ctrl, seed=sumo_seed, work_dir=Path(self._tmp.name), mpc=self.mpc
        )
        sim.start()
        self._sim = sim
        _claim(self, sim)  # type: ignore[arg-type]
        self._seen: set[str] = set()
        self.run = {"sumo_seed": sumo_seed, "behaviour": name, "episodes": 0}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """The next episode: the next CAV to enter the CZ of the current run is the ego (a new
        run when ``seed`` is given, at the first reset, or when the run has ended)."""
        super().reset(seed=seed)
        if seed is not None or self._sim is None:
            self._new_run()
        assert self._ctrl is not None
        t_start = self._sim.time_s if self._sim is not None else 0.0
        while True:
            sim = self._sim
            assert sim is not None
            if sim.done:
                self._new_run()
                continue
            sim.admit()
            new = [v for v, veh in sim.vehicles.items() if veh.is_cav and v not in self._seen]
            self._seen.update(sim.vehicles)
            if new:
                break
            if sim.time_s > t_start + WAIT_LIMIT_S:
                raise RuntimeError(f"StudyMergeEnv: no CAV entered within {WAIT_LIMIT_S} s")
            sim.step()
        self._ego_id = new[0]
        self.run["episodes"] += 1
        self._steps = 0
        self._over = False
        self._safety = sim.safety(self._ego_id)
        self._breaches = Breaches()  # the ego's, from its first state in the CZ on
        self._breaches.add(self._d_mp_m(), **self._safety)
        view = sim.view(self._ego_id)
        self.episode = {
            **self.run,
            "ego_id": self._ego_id,
            "admission_wait_s": sim.vehicles[self._ego_id].admission_wait_s,
        }
        info = {
            "episode_plan": dict(self.episode),
            "time_s": round(float(sim.time_s), 6),
            "ip_id": view.ip_id,
            "ic_id": view.ic_id,
            "safety": {k: _none_if_nan(v) for k, v in self._safety.items()},
        }
        return self.encoder.encode(view), info

    # ------------------------------------------------------------------ step
    def step(self, action: np.ndarray):
        """One step of the run with the ego's θ from ``action``, in named parts: the run's step
        (the action passed to it for the ego), the breaches (`_breached`), the reward
        (`_reward`), the episode's end and the info."""
        if self._sim is None or self._over or self._ctrl is None:
            raise RuntimeError("StudyMergeEnv.step() needs reset() first (and after every episode end)")
        a = _checked_action(action)
        sim, cfg = self._sim, self.config
        ego = sim.vehicles[self._ego_id]
        collisions_before = ego.collisions
        t_before, s_before = sim.time_s, ego.s_m
        behind, waits = self._behind() if cfg.w_others_time > 0 else ({}, 0)
        sim.step(agents={self._ego_id: lambda view: self.action_map.thetas([view], a[None, :])[0]})
        sim.admit()
        self._seen.update(sim.vehicles)  # an ego is a fresh entrant, not one that entered meanwhile
        self._steps += 1
        last = sim.last_step(self._ego_id)
        assert last is not None  # the ego is a CAV in the CZ until this step
        reached_exit = ego.exit_s is not None
        breached = self._breached(ego.collisions > collisions_before, reached_exit)
        breach, infeasible = bool(breached), bool(last.result.infeasible)
        raw = {
            "half_u2": 0.5 * last.row.a_mps2**2 * self.dt,
            "fuel": fuel_rate_ml_s(last.row.v_mps, last.row.a_mps2) * self.dt,
            "time": self.dt if cfg.time_cost == "per_step" else self._time_lost(ego, t_before, s_before),
            "others_time": self._others_lost(behind, waits),
            "infeasibility": float(infeasible),
            "termination": float(breach),
            "action": action_term(a, self.dt),
        }
        terms = self._reward(raw)
        terminated = bool(reached_exit or breach)
        truncated = bool(not terminated and self._steps >= cfg.max_episode_steps)
        self._over = terminated or truncated
        if reached_exit:
            view = VehicleView(
                vid=self._ego_id, road=ego.road, x=last.x_next.copy(), u_prev=ego.u_prev.copy(),
                ip=None, ic=None, ic_road=None, time_s=round(float(sim.time_s), 6),
            )  # fmt: skip
        else:
            view = sim.view(self._ego_id)
        info = {
            "reward_terms": terms,
            "reward_raw": raw,
            "infeasible": infeasible,
            "breach": breach,
            "breached": tuple(breached),
            "is_success": bool(reached_exit),
            "mpc_status": last.result.status,
            "theta": last.theta.as_dict(),
            "time_s": round(float(sim.time_s), 6),
            "step": self._steps,
            "ip_id": view.ip_id,
            "ic_id": view.ic_id,
            "safety": {k: _none_if_nan(v) for k, v in self._safety.items()},
        }
        obs = self.encoder.encode(view)
        if self._over and not reached_exit:  # a breached or truncated ego stays in this run: start
            self._close_sim()  # afresh (an ego that left: the next reset picks the next entrant)
        return obs, float(sum(terms.values())), terminated, truncated, info

    def _breached(self, collided: bool, reached_exit: bool) -> list[str]:
        """This step's breaches on the real trajectory: a SUMO collision, and those of
        `metrics.Breaches` at the ego's new state (none once it has left the CZ)."""
        breached = ["collision"] if collided else []
        if not reached_exit:
            assert self._sim is not None
            self._safety = self._sim.safety(self._ego_id)
            breached += self._breaches.add(self._d_mp_m(), **self._safety)
        return breached

    def _d_mp_m(self) -> float:
        """The ego's distance to MP now [m] (negative past it)."""
        assert self._sim is not None
        ego = self._sim.vehicles[self._ego_id]
        return self._sim.geom.road(ego.road).arc_length_m - ego.s_m

    def _reward(self, raw: dict[str, float]) -> dict[str, float]:
        """The weighted, signed terms of the raw ones (module doc): they sum to the reward."""
        weights = reward_weights(self.config, self.time_price)
        return {k: -weights[k] * raw[k] for k in STUDY_REWARD_TERMS}

    def _behind(self) -> tuple[dict[str, float], int]:
        """Before a step: the arc positions of the CAVs in the CZ whose i_p or i_c is the
        ego, and the number of roads whose next entrant waits while the ego is the latest
        vehicle to have entered the CZ on that road or on either road (``others_waits =
        "all"``: the number of vehicles waiting in those roads' queues)."""
        sim, ego = self._sim, self._ego_id
        assert sim is not None
        behind = {}
        for vid, (ip, ic) in sim.neighbours().items():
            ids = (getattr(ip, "vid", None), getattr(ic, "vid", None))
            if vid != ego and sim.vehicles[vid].is_cav and ego in ids:
                behind[vid] = sim.vehicles[vid].s_m
        order = list(sim.vehicles)  # insertion order = order of entry into the CZ
        latest = order[-1] if order else None
        waits = 0
        for road, queue in sim.waiting.items():
            if not queue:
                continue
            on_road = [v for v in order if sim.vehicles[v].road == road]
            if ego == latest or (on_road and on_road[-1] == ego):
                waits += len(queue) if self.config.others_waits == "all" else 1
        return behind, waits

    def _others_lost(self, behind: dict[str, float], waits: int) -> float:
        """After the step: τ_others of the module doc [s] (a CAV that left meanwhile: 0)."""
        sim = self._sim
        assert sim is not None
        lost = waits * self.dt
        for vid, s0 in behind.items():
            v = sim.vehicles.get(vid)
            if v is not None and v.exit_s is None:
                lost += self.dt - (v.s_m - s0) / self.v_des
        return float(lost)

    def _time_lost(self, ego: Any, t_before: float, s_before: float) -> float:
        """Time lost this step against driving at v_des [s]: dt - Δs / v_des, and at the exit
        the interpolated time to the exit minus the rest of the path / v_des."""
        assert self._sim is not None
        if ego.exit_s is not None:
            total = self._sim.geom.total_length(ego.road)
            return (ego.exit_s - t_before) - (total - s_before) / self.v_des
        return self.dt - (ego.s_m - s_before) / self.v_des

    @property
    def simulation(self) -> MergeSimulation | None:
        """The running study run (None before the first reset)."""
        return self._sim

    def _close_sim(self) -> None:
        if self._sim is not None:
            self._sim.close()
            self._sim = None
            _release(self)  # type: ignore[arg-type]

    def close(self) -> None:
        self._close_sim()
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None

    def __del__(self) -> None:  # an env dropped without close() gives SUMO back
        try:
            self.close()
        except Exception:
            pass


def action_term(action: np.ndarray, dt: float) -> float:
    """The raw ``action`` reward term of one step: Σ a_i² dt over every entry of the action (the
    study env's and the fleet collector's one definition; priced at ``w_action``)."""
    return float(np.sum(np.square(action, dtype=np.float64))) * dt


def reward_weights(
    cfg: StudyEnvConfig, time_price: float, fuel_price: float | None = None
) -> dict[str, float]:
    """The weight of each reward term (`STUDY_REWARD_TERMS`) at the current time price (and
    fuel price, ``fuel_price = "budget"``; None: ``w_fuel``): the study env's and the fleet
    collector's one definition."""
    return {
        "half_u2": cfg.w_half_u2,
        "fuel": cfg.w_fuel if fuel_price is None else fuel_price,
        "time": time_price,
        "others_time": time_price * cfg.w_others_time,
        "infeasibility": cfg.infeasible_penalty,
        "termination": cfg.termination_penalty,
        "action": cfg.w_action,
    }
