"""Every CAV an agent (issue 27): a collector of one transition per CAV and step.

`FleetCollector` runs full co-simulation runs (`MergeSimulation`, as `cavmerge run`: SUMO
through libsumo, the entry protocol, every CAV's MPC-CBF and the safety filter) in which
EVERY CAV takes its θ from the one shared policy (parameter sharing), and turns each CAV's
step into a transition ``(obs, action, reward, next_obs, terminated)`` of its own:

* observation: the 14 values of `ObservationEncoder` of the CAV's own view (ego, i_p, i_c
  as the core gives them), encoded for the run's geometry; all CAVs of a step are encoded
  and acted for in one batched policy call;
* action: the policy's action for that observation; `controllers.ActionMap` turns it
  into the θ the CAV's MPC solves with (the one the step rows record);
* reward: `StudyMergeEnv`'s per-step reward in the study's units, for that CAV -- ½ a² dt
  [m²/s³], the polynomial fuel [mL], the time term (dt or dt - Δs / v_des [s]), infeasible
  steps and breaches -- and the time the CAV costs the others this
  step (``w_others_time``): dt - Δs / v_des of every vehicle in the CZ (CAV or human) whose
  i_p or i_c it is, plus dt for each road whose next entrant waits at its origin while it
  is the latest vehicle to have entered on that road or on either road (``[env]
  others_waits = "all"``: dt for every vehicle waiting in that road's queue), so that waits
  and slowdowns are charged to the vehicle that causes them (the study env counts only CAVs
  behind the ego; here human drivers behind count too);
* terminated: the CAV left the CZ (next_obs: its state at the exit) or breached (the
  termination penalty; its later steps give no transitions, it drives on with the
  policy). There is no time limit per CAV (the CZ bounds it); a CAV still in the CZ
  when a run ends gives its last transition as a non-terminal one (bootstrapped).

Runs: each run draws a point of the operating envelope (`Envelope`: demand rate per road,
CAV share, lane width, merging-road radius, sequencing) around the base scenario and a
SUMO seed from the training seeds (`check_training_seeds`: disjoint from the validation
seeds 100-109 and the test seeds 0-9, 200-229), runs until ``demand.n_vehicles`` have
left (or the time cap), and the next run starts at once.

`FleetCollector.step` advances the current run by one co-simulation step and returns that
step's transitions; `FleetSAC` writes them into SB3's replay buffer, one env step per
transition, under SB3's own ``learn`` loop (`FleetVecEnv` is the env SB3 sees).
`ParallelFleet` runs ``[fleet] workers`` collectors in worker processes (each its own
SUMO, a copy of the actor sent with each command), served round-robin, so that
collection goes on while the learner updates and a seed still gives one buffer.
"""

from __future__ import annotations

import hashlib
import math
import random
import signal
import tempfile
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.type_aliases import RolloutReturn, TrainFreq, TrainFrequencyUnit
from stable_baselines3.common.vec_env import VecEnv

from cavmerge.config import Scenario
from cavmerge.control.mpc import MPC
from cavmerge.control.theta import Theta
from cavmerge.controllers import ActionMap, VehicleView
from cavmerge.cosim.simulation import MergeSimulation, StepRow
from cavmerge.env.merge_env import (
    OBS_NAMES,
    ObservationEncoder,
    _check_free,
    _claim,
    _release,
)
from cavmerge.env.settings import StudyEnvConfig
from cavmerge.env.study_env import STUDY_REWARD_TERMS, action_term, reward_weights
from cavmerge.errors import ConfigError
from cavmerge.io import temporary_dir
from cavmerge.rl.sac import DualRateSAC
from cavmerge.run.metrics import Breaches, fuel_rate_ml_s

# seeds that a choice (validation) or a result (test, held-out) is measured on: never trained on
VALIDATION_SEEDS = tuple(range(100, 110))
TEST_SEEDS = (*range(0, 10), *range(200, 230))
RESERVED_SEEDS = frozenset(VALIDATION_SEEDS + TEST_SEEDS)

ActFn = Callable[[np.ndarray], np.ndarray]  # observations (n, 14) -> actions (n, |θ|) in [-1, 1]


# a reward term's price as the trainer sets it: one number, or one per demand level -- pairs
# (demand rate per road [veh/s], price), the rates increasing (``[fleet] budget_per = "level"``)
Price = float | tuple[tuple[float, float], ...]


def _price(term: str, w: Any) -> Price:
    """A reward term's price as set by the trainer, checked (a table as a tuple of pairs)."""
    if isinstance(w, (list, tuple)):
        table = tuple((float(r), float(_price(term, p))) for r, p in w)  # type: ignore[arg-type]
        rates = [r for r, _ in table]
        if not table or rates != sorted(set(rates)) or not all(np.isfinite(rates)):
            raise ValueError(f"{term} price table must be (rate, price) pairs with increasing rates, got {w}")
        return table
    if not (np.isfinite(w) and w >= 0):
        raise ValueError(f"{term} price must be a finite number >= 0, got {w}")
    return float(w)


def price_at(price: Price, rate: float) -> float:
    """The price in effect in a run at demand ``rate`` per road: the one price, or the table's
    linear interpolation in the rate (its end values outside its rates)."""
    if isinstance(price, tuple):
        return float(np.interp(rate, [r for r, _ in price], [p for _, p in price]))
    return float(price)


def check_training_seeds(seeds: tuple[int, int], key: str = "env.study_seeds") -> None:
    """Refuse a training seed range (inclusive) that meets a validation or test seed."""
    lo, hi = int(seeds[0]), int(seeds[1])
    if lo > hi:
        raise ConfigError(f"{key}: [{lo}, {hi}] is empty (low > high)")
    hit = sorted(s for s in RESERVED_SEEDS if lo <= s <= hi)
    if hit:
        raise ConfigError(
            f"{key}: [{lo}, {hi}] holds validation/test seeds ({', '.join(map(str, hit[:5]))}"
            f"{', ...' if len(hit) > 5 else ''}); training seeds must avoid 0-9, 100-109 and 200-229"
        )


@dataclass(frozen=True)
class Envelope:
    """The operating envelope a training run's episodes are drawn over (uniform in each
    range; the two roads get the same rate, as on the envelope grid)."""

    rate_vps: tuple[float, float] = (0.1, 0.6)  # Poisson rate per road [veh/s]
    cav_share: tuple[float, float] = (0.3, 1.0)
    lane_width_m: tuple[float, float] = (4.0, 5.0)  # scenarios/generalisation/lane4 .. paper
    merge_radius_m: tuple[float, float] = (70.0, 100.0)  # scenarios/generalisation/radius70 .. paper
    sequencing: tuple[str, ...] = ("sdf",)  # with human drivers only sdf (config.Scenario's check)

    def draw(self, base: Scenario, rng: np.random.Generator) -> tuple[Scenario, dict[str, Any]]:
        """A scenario at a random point of the envelope and the point drawn."""

        def u(lo_hi: tuple[float, float]) -> float:
            lo, hi = lo_hi
            return float(lo if lo == hi else rng.uniform(lo, hi))

        point: dict[str, Any] = {
            "rate_vps": round(u(self.rate_vps), 4),
            "cav_share": round(u(self.cav_share), 4),
            "lane_width_m": round(u(self.lane_width_m), 3),
            "merge_radius_m": round(u(self.merge_radius_m), 2),
            "sequencing": self.sequencing[int(rng.integers(len(self.sequencing)))],
        }
        geom = base.geometry.model_copy(
            update={
                "lane_width_m": point["lane_width_m"],
                "merge": base.geometry.merge.model_copy(update={"radius_m": point["merge_radius_m"]}),
            }
        )
        demand = base.demand.model_copy(
            update={
                "rate_main_vps": point["rate_vps"],
                "rate_merge_vps": point["rate_vps"],
                "cav_share": point["cav_share"],
            }
        )
        data = base.model_copy(update={"geometry": geom, "demand": demand, "sequencing": point["sequencing"]})
        # validated as a file would be (the geometry's own consistency checks run)
        return Scenario.model_validate(data.model_dump()), point


@dataclass
class Transition:
    """One CAV's step."""

    vid: str
    obs: np.ndarray
    action: np.ndarray
    reward: float
    next_obs: np.ndarray
    terminated: bool
    info: dict[str, Any] = field(default_factory=dict)


@dataclass
class _Agent:
    """A CAV's book-keeping between steps."""

    obs: np.ndarray | None = None
    action: np.ndarray | None = None
    theta: Theta | None = None
    breaches: Breaches | None = None  # its breach detector, from its first step's row on
    ret: float = 0.0
    steps: int = 0
    done: bool = False  # breached: no more transitions


class _FleetController:
    """θ for every CAV from the shared policy (one batched call), noting each CAV's obs,
    action and θ for its transition."""

    name = "rl-fleet"

    def __init__(self, collector: FleetCollector) -> None:
        self.c = collector

    def thetas(self, views: Sequence[VehicleView]) -> list[Theta]:
        c = self.c
        if not views:
            return []
        # one scaling of the stacked raw values: the same float32s as encoding each view
        obs = c.encoder.scale(np.stack([c.encoder.raw(v) for v in views]))
        actions = np.asarray(c.act(obs), dtype=np.float32).reshape(len(views), -1)
        if actions.shape[1] != Theta.size() or not np.all(np.isfinite(actions)):
            raise ValueError(f"policy actions of shape {actions.shape}: need (n, {Theta.size()}), finite")
        c._journal_actions.append(actions)  # the run's journal (`FleetCollector.snapshot`)
        thetas = c.action_map.thetas(views, actions)
        for v, o, a, th in zip(views, obs, actions, thetas, strict=True):
            ag = c.agents.setdefault(v.vid, _Agent())
            ag.obs, ag.action, ag.theta = o, a, th
        return thetas


class FleetCollector:
    """Co-simulation runs over ``envelope`` in which every CAV acts with ``act`` (see the
    module doc). One per process (libsumo)."""

    def __init__(
        self,
        base: Scenario,
        config: StudyEnvConfig,
        act: ActFn | None = None,
        envelope: Envelope | None = None,
        seed: int = 0,
        recorders: Sequence[Callable[[list[StepRow]], None]] = (),
    ) -> None:
        check_training_seeds(config.study_seeds)
        self.base, self.config = base, config
        self.envelope = envelope if envelope is not None else Envelope()
        self.rng = np.random.default_rng(seed)
        self.act: ActFn = act if act is not None else self._random
        self.recorders = list(recorders)  # given every run's step rows (e.g. a `StepTally`'s add)
        # the prices as set (one, or one per demand level) and the ones in effect in this run
        self.time_prices: Price = float(config.w_time)
        self.fuel_prices: Price = float(config.w_fuel)
        self.time_price = float(config.w_time)
        self.fuel_price = float(config.w_fuel)
        self._replaying = False  # `restore`: the journal's prices, not the tables', in effect
        self.sim: MergeSimulation | None = None
        self.agents: dict[str, _Agent] = {}
        self.run: dict[str, Any] = {}
        self.runs = 0
        self.sim_steps = 0  # co-simulation steps, all runs
        self.vehicle_steps = 0  # CAV-steps solved, all runs (each one a transition unless breached)
        self.transitions = 0  # transitions given, all runs
        self._tmp: tempfile.TemporaryDirectory | None = None
        self.n_episodes = 0  # CAVs that left the CZ or breached, all runs
        self._t0 = time.perf_counter()
        # the current run's journal: what `snapshot` needs to rebuild it (`restore`)
        self._run_start: dict[str, Any] | None = None  # the draws' RNG state and counters at its start
        self._journal_prices: list[tuple[float, float]] = []  # each step's (time, fuel) prices
        self._journal_actions: list[np.ndarray] = []  # every policy call's actions, in order

    def _random(self, obs: np.ndarray) -> np.ndarray:
        return self.rng.uniform(-1.0, 1.0, (len(obs), Theta.size())).astype(np.float32)

    def set_policy(self, act: ActFn | None) -> None:
        self.act = act if act is not None else self._random

    def set_time_price(self, w_time: Any) -> None:
        """The time price from now on: one number, or (rate, price) per demand level (`price_at`
        the run's rate; in effect at once, also in the run in progress)."""
        self.time_prices = _price("time", w_time)
        self.time_price = price_at(self.time_prices, self.run.get("rate_vps", 0.0))

    def set_fuel_price(self, w_fuel: Any) -> None:
        """The fuel price from now on, as `set_time_price`."""
        self.fuel_prices = _price("fuel", w_fuel)
        self.fuel_price = price_at(self.fuel_prices, self.run.get("rate_vps", 0.0))

    # ----------------------------------------------------------------- runs
    def _new_run(self) -> list[Transition]:
        out = self._close_run()
        _check_free(self)  # type: ignore[arg-type]
        cfg = self.config
        self._run_start = {"rng": self.rng.bit_generator.state, "counters": self._counters()}
        self._journal_prices, self._journal_actions = [], []
        sc, point = self.envelope.draw(self.base, self.rng)
        seed = int(self.rng.integers(cfg.study_seeds[0], cfg.study_seeds[1] + 1))
        self.scenario = sc
        self.v_des = sc.limits().v_des_mps
        self.encoder = ObservationEncoder.from_scenario(sc, cfg.obs_margin_m, cfg.obs_heading_margin_rad)
        self.action_map = ActionMap(sc, cfg.action_settings())
        if self._tmp is None:
            self._tmp = temporary_dir("cavmerge_fleet_")
        mpc = MPC(sc.geometry_params(), sc.limits(), sc.barrier_params(), sc.mpc_settings())
        self.dt = mpc.settings.dt_s  # the step: the MPC's
        self.sim = MergeSimulation(
            sc,
            _FleetController(self),
            seed=seed,
            work_dir=Path(self._tmp.name),
            mpc=mpc,
            recorders=self.recorders,
        )
        self.sim.start()
        _claim(self, self.sim)  # type: ignore[arg-type]
        self.agents = {}
        self.runs += 1
        self.run = {"sumo_seed": seed, **point, "run": self.runs}
        if not self._replaying:  # (a replay sets each step's prices from the journal)
            self.time_price = price_at(self.time_prices, point["rate_vps"])
            self.fuel_price = price_at(self.fuel_prices, point["rate_vps"])
        return out

    def _close_run(self) -> list[Transition]:
        """End the current run: nothing pending (every transition was given at its step)."""
        if self.sim is not None:
            self.sim.close()
            self.sim = None
            _release(self)  # type: ignore[arg-type]
        return []

    # ----------------------------------------------------------------- steps
    def step(self) -> list[Transition]:
        """One co-simulation step of the current run (a new run first if there is none or
        it has ended); the transitions of every CAV the step controlled (`_transition`)."""
        if self.sim is None or self.sim.done:
            self._new_run()
        sim = self.sim
        assert sim is not None
        self._journal_prices.append((self.time_price, self.fuel_price))
        sim.admit()
        before = self._behind(sim, self.config.others_waits == "all") if self.config.w_others_time > 0 else {}
        pos = {vid: (sim.time_s, v.s_m, v.collisions) for vid, v in sim.vehicles.items() if v.is_cav}
        for ag in self.agents.values():
            ag.action = None
        sim.step()
        sim.admit()
        self.sim_steps += 1
        nb = sim.neighbours()
        out: list[Transition] = []
        for vid, (t_before, s_before, coll_before) in pos.items():
            tr = self._transition(sim, nb, vid, t_before, s_before, coll_before, before.get(vid))
            if tr is not None:
                out.append(tr)
        for vid in [v for v in self.agents if v not in sim.vehicles]:
            del self.agents[vid]
        return out

    def _transition(
        self,
        sim: MergeSimulation,
        nb: dict[str, Any],
        vid: str,
        t_before: float,
        s_before: float,
        coll_before: int,
        behind: tuple[dict[str, float], int] | None,
    ) -> Transition | None:
        """CAV ``vid``'s transition of the step just done (None once it has breached)."""
        last = sim.last_step(vid)
        ag = self.agents.get(vid)
        if last is None or ag is None or ag.action is None:
            raise RuntimeError(f"FleetCollector: CAV {vid} was not controlled in its step")
        self.vehicle_steps += 1
        if ag.done:
            return None
        veh = sim.vehicles.get(vid)
        exited = veh is None
        if veh is None:
            veh = next(v for v in reversed(sim.finished) if v.vid == vid)
        row, res = last.row, last.result
        breached = ["collision"] if veh.collisions > coll_before else []
        if ag.breaches is None:  # its first step: the row holds its first state in the CZ
            ag.breaches = Breaches()
            ag.breaches.add(row.d_mp_m, row.b_rear, row.b_merge, row.b_left, row.b_right)
        if not exited:  # `metrics.Breaches` at its new state, as the study env's ego
            d_mp = sim.geom.road(veh.road).arc_length_m - veh.s_m
            breached += ag.breaches.add(d_mp, **sim.safety(vid, nb))
        breach = bool(breached)
        dt, a = self.dt, ag.action
        if self.config.time_cost == "per_step":
            time_term = dt
        elif exited:
            total = sim.geom.total_length(veh.road)
            time_term = (veh.exit_s - t_before) - (total - s_before) / self.v_des
        else:
            time_term = dt - (veh.s_m - s_before) / self.v_des
        raw = {
            "half_u2": 0.5 * row.a_mps2**2 * dt,
            "fuel": fuel_rate_ml_s(row.v_mps, row.a_mps2) * dt,
            "time": time_term,
            "others_time": self._others_lost(sim, behind),
            "infeasibility": float(res.infeasible),
            "termination": float(breach),
            "action": action_term(a, dt),
        }
        weights = self._weights()
        terms = {k: -weights[k] * raw[k] for k in STUDY_REWARD_TERMS}
        reward = float(sum(terms.values()))
        if exited:
            view = VehicleView(
                vid=vid, road=veh.road, x=last.x_next.copy(), u_prev=last.u.copy(),
                ip=None, ic=None, ic_road=None, time_s=round(float(sim.time_s), 6),
            )  # fmt: skip
        else:
            view = sim.view(vid, nb)
        terminated = bool(exited or breach)
        ag.ret += reward
        ag.steps += 1
        info = {
            "reward_terms": terms,
            "reward_raw": raw,
            "infeasible": bool(res.infeasible),
            "breach": breach,
            "breached": tuple(breached),
            "is_success": bool(exited),
            "theta": ag.theta.as_dict() if ag.theta is not None else {},
            "time_s": round(float(row.time_s), 6),
            "run": self.runs,
            "rate_vps": self.run["rate_vps"],  # the demand of its run (a price per level is at this rate)
        }
        self.transitions += 1
        next_obs = self.encoder.encode(view).astype(np.float32)
        if terminated:  # as SB3's Monitor gives an episode's end
            ag.done = True
            self.n_episodes += 1
            info["episode"] = {"r": ag.ret, "l": ag.steps, "t": round(time.perf_counter() - self._t0, 6)}
        return Transition(vid, ag.obs, a, reward, next_obs, terminated, info)

    def _weights(self) -> dict[str, float]:
        """The reward terms' weights (the study env's: `StudyMergeEnv._reward`)."""
        return reward_weights(self.config, self.time_price, self.fuel_price)

    # -------------------------------------------------------------- others' time
    @staticmethod
    def _behind(sim: MergeSimulation, every_wait: bool = False) -> dict[str, tuple[dict[str, float], int]]:
        """Before a step, per CAV: the arc positions of the vehicles in the CZ whose i_p or
        i_c it is, and the number of roads whose next entrant waits while it is the latest
        vehicle to have entered the CZ on that road or on either road (``every_wait``,
        ``[env] others_waits = "all"``: the number of vehicles waiting in those roads' queues)."""
        out: dict[str, tuple[dict[str, float], int]] = {
            vid: ({}, 0) for vid, v in sim.vehicles.items() if v.is_cav
        }
        for vid, (ip, ic) in sim.neighbours().items():
            for n in {getattr(ip, "vid", None), getattr(ic, "vid", None)} - {None, vid}:
                if n in out:
                    out[n][0][vid] = sim.vehicles[vid].s_m
        order = list(sim.vehicles)  # insertion order = order of entry into the CZ
        if order:
            latest = order[-1]
            for road, queue in sim.waiting.items():
                if not queue:
                    continue
                on_road = [v for v in order if sim.vehicles[v].road == road]
                for vid in {latest, *(on_road[-1:])}:
                    if vid in out:
                        behind, waits = out[vid]
                        out[vid] = (behind, waits + (len(queue) if every_wait else 1))
        return out

    def _others_lost(self, sim: MergeSimulation, before: tuple[dict[str, float], int] | None) -> float:
        if before is None:
            return 0.0
        behind, waits = before
        lost = waits * self.dt
        for vid, s0 in behind.items():
            v = sim.vehicles.get(vid)
            if v is not None and v.exit_s is None:
                lost += self.dt - (v.s_m - s0) / self.v_des
        return float(lost)

    # ------------------------------------------------------- exact resume
    COUNTERS = ("runs", "sim_steps", "vehicle_steps", "transitions", "n_episodes")

    def _counters(self) -> dict[str, int]:
        return {k: int(getattr(self, k)) for k in self.COUNTERS}

    def _set_counters(self, counters: dict[str, int]) -> None:
        for k, v in counters.items():
            setattr(self, k, int(v))

    def _digest(self) -> str:
        """A fingerprint of the run in progress (time, every vehicle's state and arc length,
        the finished count): what a replay must reproduce bit for bit."""
        sim = self.sim
        assert sim is not None
        state = [(vid, v.s_m, v.x.tobytes(), v.collisions) for vid, v in sim.vehicles.items()]
        return hashlib.sha256(repr((sim.time_s, state, len(sim.finished))).encode()).hexdigest()

    def snapshot(self) -> dict[str, Any]:
        """What rebuilds this collector exactly (`restore`): the draws' RNG state, the
        counters, the time price and, for a run in progress, its journal -- the RNG state
        and counters at its start, the time and fuel prices of each of its steps and every policy
        call's actions -- with a fingerprint of its state now. Picklable; SUMO's own state
        is not in it: `restore` replays the run."""
        run = None
        if self.sim is not None and not self.sim.done:
            assert self._run_start is not None
            actions = [a.copy() for a in self._journal_actions]
            run = {**self._run_start, "prices": list(self._journal_prices), "actions": actions,
                   "digest": self._digest()}  # fmt: skip
        return {"rng": self.rng.bit_generator.state, "counters": self._counters(),
                "time_price": self.time_price, "fuel_price": self.fuel_price, "time_prices": self.time_prices,
                "fuel_prices": self.fuel_prices, "run": run}  # fmt: skip

    def restore(self, snap: dict[str, Any]) -> None:
        """Be the collector `snapshot` saw: the run in progress replayed from its start
        with the journal's actions in place of the policy's (the same scenario, SUMO seed
        and θ give the same run), its transitions dropped, the recorders not called;
        `RuntimeError` if the replay does not end in the saved state."""
        self._close_run()
        run = snap["run"]
        if run is not None:
            self.rng.bit_generator.state = run["rng"]
            self._set_counters(run["counters"])
            actions = iter(run["actions"])
            act, recorders = self.act, self.recorders
            self.act, self.recorders = (lambda _obs: next(actions)), []
            self._replaying = True
            try:
                for price in run["prices"]:  # (a state written before the fuel price: one float)
                    pair = price if isinstance(price, (list, tuple)) else (price, self.config.w_fuel)
                    self.time_price, self.fuel_price = (float(p) for p in pair)
                    self.step()
            finally:
                self.act, self.recorders = act, recorders
                self._replaying = False
            if self.sim is not None:
                self.sim.recorders = list(recorders)
            if next(actions, None) is not None or self.sim is None or self._digest() != run["digest"]:
                raise RuntimeError("FleetCollector.restore: the replayed run does not reach the saved state")
        self.rng.bit_generator.state = snap["rng"]
        self._set_counters(snap["counters"])
        self.time_price = float(snap["time_price"])
        self.fuel_price = float(snap.get("fuel_price", self.config.w_fuel))
        self.time_prices = _price("time", snap.get("time_prices", self.time_price))
        self.fuel_prices = _price("fuel", snap.get("fuel_prices", self.fuel_price))

    # ----------------------------------------------------------------- close
    def close(self) -> None:
        self._close_run()
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass


def mean_cavs_per_step(collector: FleetCollector) -> float:
    """Transitions per co-simulation step so far (CAVs in the CZ per step)."""
    return collector.vehicle_steps / collector.sim_steps if collector.sim_steps else math.nan


# ------------------------------------------------------------------ SB3's side
class FleetVecEnv(VecEnv):
    """The training env SB3 sees for a `FleetCollector`: one slot, whose spaces are the
    study env's; `FleetSAC` takes the transitions from ``collector`` itself (SB3's own
    ``step`` is not used). ``env_method("set_time_price", w)`` and ``seed`` reach the
    collector."""

    def __init__(self, collector: FleetCollector | ParallelFleet) -> None:
        self.collector = collector
        obs_space = spaces.Box(-1.0, 1.0, shape=(len(OBS_NAMES),), dtype=np.float32)
        act_space = spaces.Box(-1.0, 1.0, shape=(Theta.size(),), dtype=np.float32)
        super().__init__(1, obs_space, act_space)

    def reset(self) -> np.ndarray:
        return np.zeros((1, *self.observation_space.shape), dtype=np.float32)

    def step_async(self, actions: np.ndarray) -> None:
        raise RuntimeError("FleetVecEnv is stepped by FleetSAC's collector, not by SB3's env.step")

    def step_wait(self):  # type: ignore[override]
        raise RuntimeError("FleetVecEnv is stepped by FleetSAC's collector, not by SB3's env.step")

    def seed(self, seed: int | None = None) -> list[int | None]:
        """Re-seed the collector's draws (envelope points, SUMO seeds); the run in progress
        is dropped, the next step starts a new one."""
        if seed is not None:
            c = self.collector
            if isinstance(c, ParallelFleet):
                c.reseed(seed)
            else:
                c.rng = np.random.default_rng(seed)
                c._close_run()
        return [seed]

    def close(self) -> None:
        self.collector.close()

    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        if attr_name == "render_mode":
            return [None]
        return [getattr(self.collector, attr_name)]

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        setattr(self.collector, attr_name, value)

    def env_method(self, method_name: str, *args: Any, indices: Any = None, **kwargs: Any) -> list[Any]:
        return [getattr(self.collector, method_name)(*args, **kwargs)]

    def env_is_wrapped(self, wrapper_class: type, indices: Any = None) -> list[bool]:
        return [False]


class FleetSAC(DualRateSAC):
    """`DualRateSAC` whose rollouts come from a `FleetCollector` (the env: `FleetVecEnv`):
    every CAV's transition is one env step -- written to SB3's replay buffer, counted in
    ``num_timesteps``, seen by every callback (``locals["infos"]``: its info) -- so SB3's
    ``learn`` loop (``train_freq_steps`` transitions, then ``gradient_steps`` updates),
    checkpoints, evaluations and ``--resume`` work as for one env. Before
    ``learning_starts`` the CAVs act uniformly at random (as SB3 does), then with the
    stochastic policy, all CAVs of a step in one batched call. A co-simulation step's
    transitions beyond the ``train_freq_steps`` asked for wait for the next rollout. Its
    scheduled checkpoints are written once a transition is done with, with `exact_state`
    (`StepCheckpoints`), so that ``--resume`` continues the run bit for bit."""

    def _excluded_save_params(self) -> list[str]:
        # the pending transitions and the collector are in the exact state (`exact_state`)
        return [*super()._excluded_save_params(), "_fleet_pending", "_fleet_checkpoint_due",
                "_fleet_resume_done"]  # fmt: skip

    # ------------------------------------------------------- exact resume
    def exact_state(self, rollout_done: int) -> dict[str, Any]:
        """What, beside the model's zip and its replay buffer, continues this training
        exactly from the transition just processed (its callbacks run, its episode
        counted): every RNG the learner draws from (numpy's, torch's, Python's, the action
        space's), the transitions fetched but not yet stored, how many transitions of the
        current rollout are stored, and the collector's state (`FleetCollector.snapshot`;
        `ParallelFleet.exact_state`: each worker's batch in flight received first)."""
        env = self.env
        assert isinstance(env, FleetVecEnv)
        c = env.collector
        fleet = c.exact_state() if isinstance(c, ParallelFleet) else {"collector": c.snapshot()}
        return {
            "rng": {
                "numpy": np.random.get_state(),
                "torch": torch.get_rng_state(),
                "python": random.getstate(),
                "action_space": self.action_space.np_random.bit_generator.state,
            },
            "pending": list(getattr(self, "_fleet_pending", None) or ()),
            "rollout_done": int(rollout_done),
            "workers": c.n if isinstance(c, ParallelFleet) else 0,
            "fleet": fleet,
        }

    def restore_exact(self, state: dict[str, Any]) -> None:
        """Take an `exact_state`: the collector rebuilt (its runs replayed), the pending
        transitions and the rollout's place. The RNGs come last (`restore_rngs`, just
        before ``learn``: loading and starting the envs draw from them)."""
        env = self.env
        assert isinstance(env, FleetVecEnv)
        c = env.collector
        if isinstance(c, ParallelFleet):
            c.restore_exact(state["fleet"], self)
        else:
            c.set_policy(self._fleet_act)
            c.restore(state["fleet"]["collector"])
        self._fleet_pending = deque(state["pending"])
        self._fleet_resume_done = int(state["rollout_done"])

    @staticmethod
    def restore_rngs(state: dict[str, Any], model: Any) -> None:
        rng = state["rng"]
        np.random.set_state(rng["numpy"])
        torch.set_rng_state(rng["torch"])
        random.setstate(rng["python"])
        model.action_space.np_random.bit_generator.state = rng["action_space"]

    def _fleet_act(self, obs: np.ndarray) -> np.ndarray:
        if self.num_timesteps < self.learning_starts:
            return np.stack([self.action_space.sample() for _ in range(len(obs))]).astype(np.float32)
        actions, _ = self.policy.predict(obs, deterministic=False)
        return np.asarray(actions, dtype=np.float32)

    def collect_rollouts(  # type: ignore[override]
        self,
        env: VecEnv,
        callback: BaseCallback,
        train_freq: TrainFreq,
        replay_buffer: ReplayBuffer,
        action_noise: Any = None,
        learning_starts: int = 0,
        log_interval: int | None = None,
    ) -> RolloutReturn:
        if not isinstance(env, FleetVecEnv):
            raise TypeError("FleetSAC needs a FleetVecEnv")
        if train_freq.unit != TrainFrequencyUnit.STEP:
            raise ValueError("FleetSAC collects by steps (transitions), not episodes")
        self.policy.set_training_mode(False)
        collector = env.collector
        if isinstance(collector, ParallelFleet):

            def fetch() -> list[Transition]:
                return collector.transitions(self)
        else:
            collector.set_policy(self._fleet_act)
            fetch = collector.step
        pending: deque[Transition] = getattr(self, "_fleet_pending", None) or deque()
        self._fleet_pending = pending
        n_steps = n_episodes = 0
        # never past the total (SB3's loop would overshoot it after a resume at an odd step)
        want = max(1, min(train_freq.frequency, self._total_timesteps - self.num_timesteps))
        done = getattr(self, "_fleet_resume_done", 0)
        if done:  # an exact resume inside a rollout (or at its end): collect only its rest
            self._fleet_resume_done = 0
            want = min(train_freq.frequency - done, self._total_timesteps - self.num_timesteps)
        callback.on_rollout_start()
        while n_steps < want:
            while not pending:
                pending.extend(fetch())
            tr = pending.popleft()
            info = dict(tr.info)
            dones = np.array([tr.terminated])
            self.num_timesteps += 1
            n_steps += 1
            # stored before the callbacks see it: a checkpoint (or a Ctrl-C) at step N holds N transitions
            replay_buffer.add(
                tr.obs[None], tr.next_obs[None], tr.action[None], np.array([tr.reward]), dones, [info]
            )
            self._update_info_buffer([info], dones)
            callback.update_locals({"infos": [info], "dones": dones, "new_obs": tr.next_obs[None]})
            if not callback.on_step():
                return RolloutReturn(n_steps, n_episodes, continue_training=False)
            self._update_current_progress_remaining(self.num_timesteps, self._total_timesteps)
            self._on_step()
            if tr.terminated:
                n_episodes += 1
                self._episode_num += 1
                if log_interval is not None and self._episode_num % log_interval == 0:
                    self.dump_logs()
            due = getattr(self, "_fleet_checkpoint_due", None)
            if due is not None:  # `StepCheckpoints`: saved once the transition is done with
                self._fleet_checkpoint_due = None
                due(self, done + n_steps)
        callback.on_rollout_end()
        return RolloutReturn(n_steps, n_episodes, continue_training=True)


# ------------------------------------------------------------- worker processes
def _worker_main(conn: Any, base: Scenario, config: StudyEnvConfig, envelope: Envelope, seed: int,
                 policy_kwargs: dict[str, Any], worker: int) -> None:  # fmt: skip
    """A collection worker: its own `FleetCollector` (its own SUMO) and a copy of the actor.

    Commands: ``("collect", n_sim_steps, actor_state | None, random, time_price, fuel_price)`` ->
    ``(transitions, counters)``; ``("snapshot",)`` -> ``(collector snapshot, torch RNG
    state)``; ``("restore", snapshot, torch RNG state)`` -> ``counters`` (the run replayed,
    `FleetCollector.restore`); ``("close",)`` or a closed pipe: close and exit. Ctrl-C and
    SIGTERM are ignored (the learner closes its workers). The actor's state and the RNG
    state travel as numpy arrays: a torch tensor sent through a pipe is shared through a
    file descriptor that multiprocessing hands over with a listening socket in a
    ``pymp-*`` folder of the temp dir, which stays there when the process is killed."""
    from stable_baselines3.sac.policies import SACPolicy

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    torch.set_num_threads(1)
    torch.manual_seed(seed)  # the policy's exploration noise
    collector = FleetCollector(base, config, envelope=envelope, seed=seed)
    obs_space = spaces.Box(-1.0, 1.0, shape=(len(OBS_NAMES),), dtype=np.float32)
    act_space = spaces.Box(-1.0, 1.0, shape=(Theta.size(),), dtype=np.float32)
    policy = SACPolicy(obs_space, act_space, lambda _: 0.0, **policy_kwargs)
    policy.set_training_mode(False)
    use_random = [True]

    def act(obs: np.ndarray) -> np.ndarray:
        if use_random[0]:
            return collector.rng.uniform(-1.0, 1.0, (len(obs), Theta.size())).astype(np.float32)
        with torch.no_grad():
            return policy.actor(torch.as_tensor(obs), deterministic=False).numpy().astype(np.float32)

    collector.set_policy(act)
    try:
        while True:
            try:
                msg = conn.recv()
            except (EOFError, OSError):
                return
            if msg[0] in ("snapshot", "restore"):
                if msg[0] == "snapshot":
                    reply: Any = (collector.snapshot(), torch.get_rng_state().numpy().copy())
                else:
                    collector.restore(msg[1])
                    torch.set_rng_state(torch.from_numpy(np.asarray(msg[2], dtype=np.uint8)))
                    reply = _worker_counters(collector)
                try:
                    conn.send(reply)
                except (BrokenPipeError, OSError):
                    return
                continue
            if msg[0] != "collect":
                return
            _, n, state, at_random, price, fuel_price = msg
            if state is not None:
                policy.actor.load_state_dict({k: torch.from_numpy(v) for k, v in state.items()})
            use_random[0] = bool(at_random)
            collector.set_time_price(price)
            collector.set_fuel_price(fuel_price)
            out: list[Transition] = []
            for _ in range(n):
                out.extend(collector.step())
            for tr in out:
                tr.info["worker"] = worker
            try:
                conn.send((out, _worker_counters(collector)))
            except (BrokenPipeError, OSError):
                return
    finally:
        collector.close()


def _worker_counters(collector: FleetCollector) -> dict[str, Any]:
    return {"sim_steps": collector.sim_steps, "vehicle_steps": collector.vehicle_steps,
            "transitions": collector.transitions, "runs": collector.runs,
            "cpu_s": time.process_time()}  # fmt: skip


class ParallelFleet:
    """``workers`` `FleetCollector` processes (spawned; each with its own SUMO and a seed from
    (seed, worker)), served round-robin so that a seed gives the same transitions in the same
    order: each worker always has one command in flight, so collection runs while the
    learner updates. A worker acts with the actor weights it was sent with its command (at
    most one batch behind the learner), or at random before ``learning_starts``."""

    def __init__(
        self,
        base: Scenario,
        config: StudyEnvConfig,
        workers: int,
        envelope: Envelope | None = None,
        seed: int = 0,
        sim_steps_per_batch: int = 10,
    ) -> None:
        check_training_seeds(config.study_seeds)
        if workers < 1:
            raise ConfigError(f"fleet.workers: need >= 1 worker process, got {workers}")
        self.base, self.config, self.n = base, config, int(workers)
        self.envelope = envelope if envelope is not None else Envelope()
        self.seed_value = int(seed)
        self.batch = int(sim_steps_per_batch)
        self.time_price = float(config.w_time)
        self.fuel_price = float(config.w_fuel)
        self._procs: list[Any] = []
        self._conns: list[Any] = []
        self._next = 0
        self.counters: list[dict[str, int]] = []
        # a worker's batch received before its turn (`exact_state`): (transitions, counters)
        self._ready: list[tuple[list[Transition], dict[str, Any]] | None] = []

    # the FleetCollector attributes SB3's side reads (a price as set: one, or a table per level)
    def set_time_price(self, w_time: Any) -> None:
        self.time_price = _price("time", w_time)

    def set_fuel_price(self, w_fuel: Any) -> None:
        self.fuel_price = _price("fuel", w_fuel)

    def reseed(self, seed: int) -> None:
        """Workers seeded from (seed, worker) from now on (running ones are restarted)."""
        self.close()
        self.seed_value = int(seed)

    def _start(self, model: Any) -> None:
        self._spawn(model)
        for i in range(self.n):
            self._send(i, model)

    def _spawn(self, model: Any) -> None:
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        kwargs = dict(model.policy_kwargs)
        for i in range(self.n):
            seed = int(np.random.SeedSequence([self.seed_value, i]).generate_state(1)[0])
            parent, child = ctx.Pipe()
            p = ctx.Process(
                target=_worker_main,
                args=(child, self.base, self.config, self.envelope, seed, kwargs, i),
                daemon=True,
                name=f"cavmerge-fleet-{i}",
            )
            mask = signal.pthread_sigmask(
                signal.SIG_BLOCK, {signal.SIGINT}
            )  # the child starts with it blocked
            try:
                p.start()
            finally:
                signal.pthread_sigmask(signal.SIG_SETMASK, mask)
            child.close()
            self._procs.append(p)
            self._conns.append(parent)
        self.counters = [{} for _ in range(self.n)]
        self._ready = [None] * self.n

    def _send(self, i: int, model: Any) -> None:
        at_random = model.num_timesteps < model.learning_starts
        state = None
        if not at_random:  # numpy arrays, not tensors (`_worker_main`'s note)
            state = {k: v.detach().cpu().numpy().copy() for k, v in model.actor.state_dict().items()}
        self._conns[i].send(("collect", self.batch, state, at_random, self.time_price, self.fuel_price))

    def transitions(self, model: Any) -> list[Transition]:
        """The next worker's batch (round-robin); that worker gets its next command at once."""
        if not self._procs:
            self._start(model)
        i = self._next
        self._next = (i + 1) % self.n
        ready, self._ready[i] = self._ready[i], None
        out, counters = ready if ready is not None else self._recv(i)
        self.counters[i] = counters
        self._send(i, model)
        return out

    def _recv(self, i: int) -> Any:
        try:
            return self._conns[i].recv()
        except (EOFError, OSError):
            code = self._procs[i].exitcode
            raise RuntimeError(f"fleet worker {i} stopped (exit code {code})") from None

    def exact_state(self) -> dict[str, Any]:
        """The state `restore_exact` continues from: each worker's batch in flight received
        (kept for its turn: a batch depends on its command, not on when it is read), then
        each worker's snapshot (`FleetCollector.snapshot` and its torch RNG state) after it;
        the turn and the counters. The workers wait, idle, until their turn comes."""
        state: dict[str, Any] = {"seed": self.seed_value, "n": self.n, "started": bool(self._procs)}
        if not self._procs:
            return state
        for i in range(self.n):
            if self._ready[i] is None:
                self._ready[i] = self._recv(i)
        snaps = []
        for i in range(self.n):
            self._conns[i].send(("snapshot",))
            snaps.append(self._recv(i))
        return {**state, "next": self._next, "ready": list(self._ready), "snapshots": snaps,
                "counters": [dict(c) for c in self.counters], "time_price": self.time_price,
                "fuel_price": self.fuel_price}  # fmt: skip

    def restore_exact(self, state: dict[str, Any], model: Any) -> None:
        """Continue from an `exact_state`: the workers started and each given its snapshot
        (its run replayed, in parallel), the received batches kept for their turns."""
        if int(state["n"]) != self.n:
            raise ValueError(f"the exact state has {state['n']} fleet workers, this fleet {self.n}")
        self.close()
        self.seed_value = int(state["seed"])
        if not state["started"]:
            return
        self._spawn(model)
        for i, (snap, torch_rng) in enumerate(state["snapshots"]):
            self._conns[i].send(("restore", snap, np.asarray(torch_rng, dtype=np.uint8)))
        for i in range(self.n):
            self._recv(i)
        self._next = int(state["next"])
        self._ready = list(state["ready"])
        self.counters = [dict(c) for c in state["counters"]]
        self.time_price = _price("time", state["time_price"])
        self.fuel_price = _price("fuel", state.get("fuel_price", self.config.w_fuel))

    def total(self, key: str) -> int:
        return int(sum(c.get(key, 0) for c in self.counters))

    def total_cpu_s(self) -> float:
        """The workers' process CPU seconds, as of their last batches."""
        return float(sum(c.get("cpu_s", 0.0) for c in self.counters))

    def close(self) -> None:
        """Stop the workers: each finishes the batch in flight (read and dropped here), reads
        the close command and closes its SUMO; one that does not within 60 s is killed."""
        for conn in self._conns:
            try:
                conn.send(("close",))
            except (BrokenPipeError, OSError):
                pass
        deadline = time.monotonic() + 60.0
        for p, conn in zip(self._procs, self._conns, strict=True):
            while p.is_alive() and time.monotonic() < deadline:
                try:
                    if conn.poll(0.1):
                        conn.recv()
                except (EOFError, OSError):
                    p.join(timeout=max(deadline - time.monotonic(), 0.1))
                    break
            p.join(timeout=max(deadline - time.monotonic(), 0.1))
            if p.is_alive():
                p.kill()
                p.join(timeout=10)
        for conn in self._conns:
            conn.close()
        self._procs, self._conns, self._next, self._ready = [], [], 0, []

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass
