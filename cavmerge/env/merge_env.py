"""The three-vehicle training environment (SPEC §7): one ego CAV, its i_p and its i_c.

`ThreeVehicleMergeEnv` (registered as ``cavmerge/ThreeVehicleMerge-v0``) runs on the
co-simulation core of `cavmerge run` (`cosim.simulation.MergeSimulation`: SUMO through libsumo,
the same network, plant and MPC-CBF). Each `step` (``mpc.dt_s`` = 0.2 s): the action
``a ∈ [-1, 1]^13`` becomes θ through the one affine map `Theta.from_action` (bounds
``[theta_bounds]`` of the scenario), the ego's MPC-CBF solves with that θ, i_p and i_c
move under their behaviour policies, the plant integrates the CAVs and SUMO steps.

Episodes (all randomness from ``self.np_random``, seeded by ``reset(seed=...)``; SUMO's
``--seed`` is drawn from it). Every episode is a fresh SUMO simulation fed with an
explicit arrival table (`cosim.demand.Arrival`); every vehicle enters at its road's
origin (the CZ entry):

* the ego's road is ``main`` or ``merge`` (1/2 each); it arrives last, with v0 ~
  U[``v0_mps``], a lateral offset ~ U[±``ego_lateral_offset_m``] and a heading offset ~
  U[±``ego_heading_offset_rad``]; its v0 is capped at the safe arrival speed behind
  i_p (``cap_table_v0`` of the core), so it never starts outside the rear-end safe set;
* i_p exists with probability ``p_ip``: on the ego's road, arriving a headway ~
  U[``headway_s``] (on the 0.2-s step grid, like every arrival time) before the ego;
* i_c exists with probability ``p_ic``: on the other road, arriving before the ego (so
  it is ahead in the FIFO order) and after i_p (so it is the vehicle *immediately* ahead
  in the order, which makes it the ego's i_c), uniformly on the grid and at least
  ``merge_headway_min_s`` before the ego (1 s: at v0 >= 5 m/s it is then past δ = 3.74 m
  into its road, and the ego enters inside the merge safe set); without i_p the ego
  arrives U[``headway_s``] after i_c; the ego alone arrives at t = 0;
* `reset` runs the simulation (neighbours only) until the ego has entered; the first
  observation is the ego's entry state. i_p / i_c are the core's: the slots follow the
  core's rules (e.g. after MP the former i_c may become i_p).

Behaviour policies of i_p and i_c, drawn per neighbour and episode (``p_human``):

* ``"human"``: a human-driven vehicle (``cav=False``): SUMO's Krauss car-following, not
  yielding by SUMO's junction priority (the CAVs yield through their merge barrier).
  Randomised per episode through the human vType (the core writes one per simulation):
  desired (maximum) speed ~ U[``human_speed_mps``], imperfection sigma ~
  U[``human_sigma``], time headway tau ~ U[``human_tau_s``] (two human neighbours of one
  episode share them; SUMO's per-vehicle speed factor, seeded by ``--seed``, varies on
  top). Its v0 is capped at its desired speed.
* ``"mpc"``: a CAV driven by the MPC-CBF (connected: the ego predicts it by its plan)
  with a fixed random θ: one of the four baseline presets, its action
  ``Theta.to_action`` moved by U[±``neighbour_theta_spread``] per field (clipped to
  [-1, 1]); plus Gaussian input noise of standard deviations ~ U[``noise_accel_mps2``]
  and U[``noise_steer_rad``], drawn per step, clipped to the control box.

Observation (14 values, ``float32``, each scaled affinely to [-1, 1] and clipped;
`OBS_NAMES`, `ObservationEncoder`): ego (x, y, ψ, v, a_prev, φ_prev), i_p (x, y, ψ, v),
i_c (x, y, ψ, v). Bounds from the geometry and the vehicle limits: x, y -- the bounding
box of both lanes (centreline ± half lane width, origins to the end of the exit)
widened by ``obs_margin_m``; ψ -- [π - ``obs_heading_margin_rad``, π + (largest arc
angle) + ``obs_heading_margin_rad``] (travel is towards -x, ψ = π on the exit); v --
[0, v_max]; a -- [a_min, a_max]; φ -- [-φ_max, φ_max]. **An absent neighbour** (none,
or it has left the CZ) is encoded, inside the bounds, as a virtual vehicle at the end of
the exit on its centreline, ψ = π, v = v_max: far ahead and leaving, a vehicle that
cannot constrain the ego (the MPC itself switches an absent neighbour's barrier off).
The same encoder serves an RL controller in `cavmerge run`
(`ObservationEncoder.encode` takes the core's `VehicleView`).

Reward (paper eq. SAC_reward), each term normalised to [0, 1] over the admissible range
by a stated scale (`RewardScales`; the heading term exceeds 1 only where the real heading
error exceeds the MPC's bound) and weighted by a β of `HandEnvConfig`
(`cavmerge.env.settings`, the ``[env]`` keys of ``episodes = "hand"``)::

    R = -( β1 (a/a_s)^2 + β2 (φ/φ_s)^2 + β3 ((v - v_des)/v_s)^2 + β4 ((ψ - ψ_des)/ψ_s)^2
           + β5 f_v(v_0, a)/f_s )  -  I_inf [infeasible or breach]  -  P_term [ends by failure]

with (a, φ) the input applied this step, (v, ψ) the ego's state at the end of the step,
ψ_des the lane tangent at its position, f_v the polynomial (Kamal) fuel rate [mL/s] of
`metrics.fuel_rate_ml_s` at the speed at the start of the step, and scales a_s =
max(|a_min|, a_max), φ_s = φ_max, v_s = max(v_des - v_min, v_max - v_des), ψ_s =
``mpc.heading_error_max_rad`` (the MPC's bound on the heading error), f_s = f_v(v_max,
a_max). ``infeasible`` is the ego's `MPCResult.infeasible` this step. A **breach** is one
on the REAL trajectory as the metrics count it (`metrics.Breaches`, also the study env's):
b_rear to the real i_p or the boundary margin at the new state below -1e-6 once the ego has
been inside that safe set, b_merge to the real i_c interpolated to the ego's MP crossing
(when it crosses in this step, after a state inside before MP), or a SUMO collision of the
ego; ``info["breached"]`` names them (``rear``, ``merge``, ``boundary``, ``collision``).
``P_term`` (``termination_penalty``, default 100) is added when the episode terminates by
a failure: every other reward is <= 0, so without it ending an episode early by a breach
could pay; 100 is well above the cost of a whole successful episode (returns of the
successful ones of 40 default episodes with the ``moderately-conservative`` preset:
median -13.5, worst -60).
Defaults: β1..β5 = 1 (the terms are already normalised), I_inf = 10 (twice the largest
possible sum of the other terms, Σβ = 5).
Every term is in ``info["reward_terms"]`` (weighted, signed: they sum to the reward) and,
unweighted and normalised, in ``info["reward_raw"]``.

terminated: the ego has left the CZ (reached the end of the exit; ``info["is_success"]``),
or a breach (an infeasible step does not end it: the least-violation fallback keeps the
ego driving, and the paper counts the infeasible steps of whole runs). truncated:
``max_episode_steps`` steps (default 150 = 30 s) without termination; never both.

libsumo runs one simulation per process: `reset` starts a new one (closing this env's
previous one), the step that ends an episode closes it, and `close` closes SUMO. A
second env of the same process may only reset while the first has no simulation running
(closed, or its episode over; else `RuntimeError`: use a subprocess, e.g. SB3's
``SubprocVecEnv``, for parallel or evaluation envs). The MPC-CBF's NLP is built once per
process (`control.mpc`); an episode's set-up is a new SUMO start and a few warm-up steps.
"""

from __future__ import annotations

import logging
import math
import tempfile
import weakref
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Literal

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from cavmerge.config import EntryConfig, Scenario, load_scenario
from cavmerge.control.geometry import ROADS, RoadName, lane_points
from cavmerge.control.mpc import MPC
from cavmerge.control.theta import PRESETS, Theta, ThetaBounds
from cavmerge.cosim.demand import Arrival
from cavmerge.cosim.simulation import CavStep, MergeSimulation, Vehicle, VehicleView, scenario_vehicle_types
from cavmerge.env.settings import HandEnvConfig, env_config
from cavmerge.errors import ConfigError
from cavmerge.io import temporary_dir
from cavmerge.run.metrics import Breaches, fuel_rate_ml_s

log = logging.getLogger(__name__)

ENV_ID = "cavmerge/ThreeVehicleMerge-v0"

OBS_NAMES = (
    "ego_x", "ego_y", "ego_psi", "ego_v", "ego_a_prev", "ego_steer_prev",
    "ip_x", "ip_y", "ip_psi", "ip_v",
    "ic_x", "ic_y", "ic_psi", "ic_v",
)  # fmt: skip
REWARD_TERMS = ("accel", "steer", "speed", "heading", "fuel", "infeasibility", "termination")
NeighbourKind = Literal["human", "mpc"]
Role = Literal["ip", "ic"]
WARMUP_LIMIT_S = 60.0  # [s] the ego must have entered this long after its scheduled arrival


@dataclass(frozen=True)
class RewardScales:
    """The scales that normalise the reward terms to [0, 1] (units in the names)."""

    accel_mps2: float  # max(|a_min|, a_max)
    steer_rad: float  # φ_max
    speed_mps: float  # max(v_des - v_min, v_max - v_des)
    heading_rad: float  # mpc.heading_error_max_rad
    fuel_mlps: float  # f_v(v_max, a_max), the largest polynomial fuel rate

    @classmethod
    def from_scenario(cls, sc: Scenario) -> RewardScales:
        v = sc.vehicle
        return cls(
            accel_mps2=max(-v.a_min_mps2, v.a_max_mps2),
            steer_rad=v.steer_max_rad,
            speed_mps=max(v.v_des_mps - v.v_min_mps, v.v_max_mps - v.v_des_mps),
            heading_rad=sc.mpc.heading_error_max_rad,
            fuel_mlps=fuel_rate_ml_s(v.v_max_mps, v.a_max_mps2),
        )


@dataclass(frozen=True)
class ObservationEncoder:
    """The 14-value observation of a `VehicleView`, scaled to [-1, 1] (see module doc)."""

    low: np.ndarray  # (14,) raw lower bounds (x, y [m], ψ [rad], v [m/s], a [m/s^2], φ [rad])
    high: np.ndarray  # (14,) raw upper bounds
    virtual: np.ndarray  # (4,) state of the virtual vehicle that stands in for an absent one

    @classmethod
    def from_scenario(cls, sc: Scenario, margin_m: float, heading_margin_rad: float) -> ObservationEncoder:
        """The encoder of ``sc`` with the env's ``obs_margin_m`` and ``obs_heading_margin_rad``."""
        geom = sc.geometry_params()
        half = geom.lane_width_m / 2.0
        pts = np.concatenate([lane_points(geom, road) for road in ROADS])
        x_lo, y_lo = pts.min(axis=0) - half - margin_m
        x_hi, y_hi = pts.max(axis=0) + half + margin_m
        turn = max(geom.road(road).angle_rad for road in ROADS)
        psi_lo, psi_hi = math.pi - heading_margin_rad, math.pi + turn + heading_margin_rad
        v = sc.vehicle
        vehicle_lo = [x_lo, y_lo, psi_lo, 0.0]
        vehicle_hi = [x_hi, y_hi, psi_hi, v.v_max_mps]
        low = np.array([*vehicle_lo, v.a_min_mps2, -v.steer_max_rad, *vehicle_lo, *vehicle_lo])
        high = np.array([*vehicle_hi, v.a_max_mps2, v.steer_max_rad, *vehicle_hi, *vehicle_hi])
        virtual = np.array([-geom.exit_length_m, 0.0, math.pi, v.v_max_mps])
        return cls(low=low, high=high, virtual=virtual)

    def raw(self, view: VehicleView) -> np.ndarray:
        """The 14 unscaled values (absent neighbours replaced by the virtual vehicle)."""
        ip = self.virtual if view.ip is None else np.asarray(view.ip, dtype=float)
        ic = self.virtual if view.ic is None else np.asarray(view.ic, dtype=float)
        return np.concatenate([np.asarray(view.x, float), np.asarray(view.u_prev, float), ip, ic])

    def scale(self, raw: np.ndarray) -> np.ndarray:
        """Raw values -> [-1, 1] (clipped), float32."""
        z = 2.0 * (np.asarray(raw, dtype=float) - self.low) / (self.high - self.low) - 1.0
        return np.clip(np.nan_to_num(z, nan=0.0), -1.0, 1.0).astype(np.float32)

    def encode(self, view: VehicleView) -> np.ndarray:
        return self.scale(self.raw(view))


@dataclass(frozen=True)
class NeighbourPlan:
    """One neighbour of an episode: where and when it enters, and how it drives."""

    role: Role
    road: RoadName
    arrival_s: float  # [s]
    v0_mps: float  # [m/s] (a CAV's may still be capped at the safe arrival speed)
    kind: NeighbourKind
    theta: dict[str, float] | None = None  # "mpc": its fixed θ
    preset: str | None = None  # "mpc": the preset its θ was drawn around
    noise_accel_mps2: float = 0.0  # "mpc": std of the acceleration noise
    noise_steer_rad: float = 0.0  # "mpc": std of the steering noise


@dataclass(frozen=True)
class EpisodePlan:
    """Everything an episode was drawn with (``info["scenario"]`` of `reset`, as a dict)."""

    sumo_seed: int
    ego_road: RoadName
    ego_arrival_s: float  # [s]
    ego_v0_mps: float  # [m/s] before the safe-speed cap
    ego_lateral_offset_m: float
    ego_heading_offset_rad: float
    neighbours: tuple[NeighbourPlan, ...]
    human_speed_mps: float
    human_sigma: float
    human_tau_s: float

    def arrivals(self) -> list[Arrival]:
        """The arrival table: the ego first (SUMO id ``arr00000``), then the neighbours."""
        rows = [
            Arrival(
                time_s=self.ego_arrival_s,
                road=self.ego_road,
                v0_mps=self.ego_v0_mps,
                lateral_offset_m=self.ego_lateral_offset_m,
                heading_offset_rad=self.ego_heading_offset_rad,
            )
        ]
        rows += [Arrival(n.arrival_s, n.road, n.v0_mps, cav=n.kind == "mpc") for n in self.neighbours]
        return rows

    def vehicle_id(self, index: int) -> str:
        return f"arr{index:05d}"  # `cosim.demand.write_arrival_routes` naming


def _checked_action(action: np.ndarray) -> np.ndarray:
    """``action`` as |θ| finite floats; ValueError otherwise."""
    a = np.asarray(action, dtype=float).reshape(-1)
    if a.shape != (Theta.size(),) or not np.all(np.isfinite(a)):
        raise ValueError(f"action must be {Theta.size()} finite values in [-1, 1], got {action!r}")
    return a


class _EnvController:
    """θ for the simulation's other CAVs: a fixed one per MPC neighbour (the ego's comes with
    each step: `MergeSimulation.step`'s ``agents``)."""

    name = "rl-env"

    def __init__(self, fixed: dict[str, Theta]) -> None:
        self.fixed = fixed

    def thetas(self, views: Sequence[VehicleView]) -> list[Theta]:
        out = []
        for v in views:
            theta = self.fixed.get(v.vid)
            if theta is None:
                raise RuntimeError(f"no θ for CAV {v.vid!r} in the training env")
            out.append(theta)
        return out


# the env that holds this process's SUMO simulation (libsumo runs one per process)
_ACTIVE: tuple[weakref.ref, MergeSimulation] | None = None


def _claim(env: ThreeVehicleMergeEnv, sim: MergeSimulation) -> None:
    global _ACTIVE
    _ACTIVE = (weakref.ref(env), sim)


def _release(env: ThreeVehicleMergeEnv) -> None:
    global _ACTIVE
    if _ACTIVE is not None and _ACTIVE[0]() in (env, None):
        _ACTIVE = None


def _check_free(env: ThreeVehicleMergeEnv) -> None:
    """Refuse to start while another live env of this process holds SUMO; close an
    abandoned (garbage-collected, never closed) env's simulation."""
    global _ACTIVE
    if _ACTIVE is None:
        return
    owner, sim = _ACTIVE
    holder = owner()
    if holder is None:
        sim.close()
        _ACTIVE = None
    elif holder is not env:
        raise RuntimeError(
            "another ThreeVehicleMergeEnv of this process has a SUMO simulation running (libsumo runs "
            "one per process): close() it first, or run the second env in its own process "
            "(e.g. stable_baselines3 SubprocVecEnv)"
        )


def _none_if_nan(value: float) -> float | None:
    return None if value is None or not math.isfinite(value) else float(value)


def scenario_of(scenario: Scenario | str | Path | None) -> Scenario:
    """An env's scenario: a `Scenario` as it is, a scenario file loaded, None the defaults."""
    if scenario is None:
        return Scenario()
    return scenario if isinstance(scenario, Scenario) else load_scenario(scenario)


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


class ThreeVehicleMergeEnv(gym.Env[np.ndarray, np.ndarray]):
    """One ego CAV (θ from the agent) with its i_p and i_c, in SUMO. See the module doc.

    ``scenario``: a `Scenario`, a scenario file (TOML) or None for the paper's defaults
    (geometry, vehicle, barriers, MPC and θ bounds are used; its demand is not).
    ``config``: `HandEnvConfig`, or keyword overrides of its keys in ``**overrides``.
    """

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012

    def __init__(
        self,
        scenario: Scenario | str | Path | None = None,
        config: HandEnvConfig | None = None,
        render_mode: str | None = None,
        **overrides: Any,
    ) -> None:
        super().__init__()
        if render_mode is not None:
            raise ConfigError(f"ThreeVehicleMergeEnv has no render modes, got render_mode={render_mode!r}")
        self.render_mode = render_mode
        scenario = scenario_of(scenario)
        self.scenario: Scenario = scenario
        cfg = config or HandEnvConfig()
        if overrides:  # validated as a file's [env] table is
            cfg = env_config({**cfg.model_dump(), **overrides})
        if not isinstance(cfg, HandEnvConfig):
            raise ConfigError(f"ThreeVehicleMergeEnv takes env.episodes = 'hand', got {cfg.episodes!r}")
        self.config: HandEnvConfig = cfg
        if cfg.v0_mps[1] > scenario.vehicle.v_max_mps:
            raise ConfigError(
                f"env.v0_mps ({cfg.v0_mps}) must not exceed vehicle.v_max_mps "
                f"({scenario.vehicle.v_max_mps} m/s)"
            )
        if cfg.human_speed_mps[1] > scenario.vehicle.v_des_mps:
            raise ConfigError(
                f"env.human_speed_mps ({cfg.human_speed_mps}) must not exceed vehicle.v_des_mps "
                f"({scenario.vehicle.v_des_mps} m/s)"
            )
        self.geom = scenario.geometry_params()
        self.limits = scenario.limits()
        self.theta_bounds: ThetaBounds = scenario.theta_bounds_params()
        self.reward_scales = RewardScales.from_scenario(scenario)
        self.encoder = ObservationEncoder.from_scenario(
            scenario, cfg.obs_margin_m, cfg.obs_heading_margin_rad
        )
        self.action_space = spaces.Box(-1.0, 1.0, shape=(Theta.size(),), dtype=np.float32)
        self.observation_space = spaces.Box(-1.0, 1.0, shape=(len(OBS_NAMES),), dtype=np.float32)
        # one MPC per env; its NLP and compiled solvers are built once per process
        self.mpc = MPC(self.geom, self.limits, scenario.barrier_params(), scenario.mpc_settings())
        self.dt = self.mpc.settings.dt_s  # the step: the MPC's
        self._tmp: tempfile.TemporaryDirectory | None = None
        self._sim: MergeSimulation | None = None
        self._plan: EpisodePlan | None = None
        self._ego: Vehicle | None = None
        self._ego_id = ""
        self._ctrl: _EnvController | None = None
        self._noise: dict[str, tuple[float, float]] = {}
        self._noise_rng: np.random.Generator | None = None
        self._steps = 0
        self._over = True
        self._safety: dict[str, float] = {}
        self._breaches = Breaches()
        self._view: VehicleView | None = None

    # ------------------------------------------------------------ episodes
    def _draw_plan(self) -> EpisodePlan:
        """Draw one episode from ``self.np_random`` (fixed order of draws)."""
        rng, cfg = self.np_random, self.config
        dt = self.dt
        sumo_seed = int(rng.integers(0, 2**31 - 1))
        ego_road: RoadName = ROADS[int(rng.integers(2))]
        other: RoadName = ROADS[1 - ROADS.index(ego_road)]
        has_ip = bool(rng.random() < cfg.p_ip)
        has_ic = bool(rng.random() < cfg.p_ic)
        kinds: list[NeighbourKind] = ["human" if rng.random() < cfg.p_human else "mpc" for _ in range(2)]
        v0 = rng.uniform(*cfg.v0_mps, size=3)
        human_speed = float(rng.uniform(*cfg.human_speed_mps))
        human_sigma = float(rng.uniform(*cfg.human_sigma))
        human_tau = float(rng.uniform(*cfg.human_tau_s))
        lateral = float(rng.uniform(-cfg.ego_lateral_offset_m, cfg.ego_lateral_offset_m))
        heading = float(rng.uniform(-cfg.ego_heading_offset_rad, cfg.ego_heading_offset_rad))
        # arrival times on the step grid: i_p at 0, the ego a headway later, i_c in between
        n_min = math.ceil(cfg.headway_s[0] / dt - 1e-9)
        n_max = max(n_min, math.floor(cfg.headway_s[1] / dt + 1e-9))
        n_merge = max(1, math.ceil(cfg.merge_headway_min_s / dt - 1e-9))
        n_ego = int(rng.integers(n_min, n_max + 1)) if (has_ip or has_ic) else 0
        n_ic = int(rng.integers(1 if has_ip else 0, max(n_ego - n_merge, 1 if has_ip else 0) + 1))
        neighbours = []
        for role, present, road, n_arr, kind, speed in (
            ("ip", has_ip, ego_road, 0, kinds[0], v0[1]),
            ("ic", has_ic, other, n_ic, kinds[1], v0[2]),
        ):
            # drawn for both roles and kinds, so that one choice does not shift the others' draws
            preset_name = str(list(PRESETS)[int(rng.integers(len(PRESETS)))])
            jitter = rng.uniform(-cfg.neighbour_theta_spread, cfg.neighbour_theta_spread, Theta.size())
            noise_a = float(rng.uniform(*cfg.noise_accel_mps2))
            noise_s = float(rng.uniform(*cfg.noise_steer_rad))
            if not present:
                continue
            if kind == "mpc":
                action = np.clip(PRESETS[preset_name].to_action(self.theta_bounds) + jitter, -1.0, 1.0)
                theta = Theta.from_action(action, self.theta_bounds)
                nb = NeighbourPlan(
                    role, road, round(n_arr * dt, 6), float(speed), "mpc", theta.as_dict(), preset_name,
                    noise_a, noise_s,
                )  # fmt: skip
            else:
                v_human = float(min(speed, human_speed))
                nb = NeighbourPlan(role, road, round(n_arr * dt, 6), v_human, "human")
            neighbours.append(nb)
        return EpisodePlan(
            sumo_seed=sumo_seed,
            ego_road=ego_road,
            ego_arrival_s=round(n_ego * dt, 6),
            ego_v0_mps=float(v0[0]),
            ego_lateral_offset_m=lateral,
            ego_heading_offset_rad=heading,
            neighbours=tuple(neighbours),
            human_speed_mps=human_speed,
            human_sigma=human_sigma,
            human_tau_s=human_tau,
        )

    def _perturb(self, vid: str, u: np.ndarray) -> np.ndarray:
        sd = self._noise.get(vid)
        if sd is None or self._noise_rng is None:
            return u
        return u + self._noise_rng.normal(0.0, 1.0, 2) * np.asarray(sd)

    def _close_sim(self) -> None:
        if self._sim is not None:
            try:
                self._sim.close()
            finally:
                self._sim = None
                _release(self)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self._close_sim()
        _check_free(self)
        plan = self._draw_plan()
        self._noise_rng = np.random.default_rng(int(self.np_random.integers(0, 2**63 - 1)))
        ids = {n.role: plan.vehicle_id(k + 1) for k, n in enumerate(plan.neighbours)}
        self._ego_id = plan.vehicle_id(0)
        fixed = {ids[n.role]: Theta(**n.theta) for n in plan.neighbours if n.theta is not None}
        self._noise = {
            ids[n.role]: (n.noise_accel_mps2, n.noise_steer_rad) for n in plan.neighbours if n.kind == "mpc"
        }
        self._ctrl = _EnvController(fixed)
        vtypes = replace(
            scenario_vehicle_types(self.scenario),
            human_max_speed_mps=plan.human_speed_mps,
            human_sigma=plan.human_sigma,
            human_tau_s=plan.human_tau_s,
        )
        if self._tmp is None:
            self._tmp = temporary_dir("cavmerge_env_")  # a killed process's is removed by the next
        self.mpc.reset()  # no warm start carries over from the previous episode
        # the episode's arrival table places the ego's entry itself (e.g. outside the merge safe
        # set): the core's entry admission would hold such an ego back
        sim = MergeSimulation(
            self.scenario.model_copy(update={"entry": EntryConfig(mode="open")}),
            self._ctrl,
            seed=plan.sumo_seed,
            work_dir=Path(self._tmp.name),
            mpc=self.mpc,
            arrivals=plan.arrivals(),
            vehicle_types=vtypes,
            perturb_input=self._perturb,
            cap_table_v0=True,
        )
        sim.start()
        self._sim = sim
        _claim(self, sim)
        sim.admit()
        while self._ego_id not in sim.vehicles:  # neighbours only, until the ego enters
            if sim.time_s > plan.ego_arrival_s + WARMUP_LIMIT_S:
                raise RuntimeError(f"the ego did not enter SUMO within {WARMUP_LIMIT_S} s of its arrival")
            sim.step()
            sim.admit()
        self._plan = plan
        self._ego = sim.vehicles[self._ego_id]
        self._steps = 0
        self._over = False
        self._view = sim.view(self._ego_id)
        self._safety = sim.safety(self._ego_id)
        self._breaches = Breaches()  # the ego's, from its first state in the CZ on
        self._breaches.add(self._d_mp_m(), **self._safety)
        info = {
            "scenario": asdict(plan),
            "time_s": round(float(sim.time_s), 6),
            "ip_id": self._view.ip_id,
            "ic_id": self._view.ic_id,
            "safety": {k: _none_if_nan(v) for k, v in self._safety.items()},
        }
        return self.encoder.encode(self._view), info

    # ------------------------------------------------------------------ step
    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """One co-simulation step with the ego's θ from ``action``, in named parts: the
        simulation's step (the action passed to it for the ego), the breaches (`_breached`),
        the reward (`_reward`), the episode's end and the info (`_info`)."""
        if self._sim is None or self._over or self._ego is None or self._view is None:
            raise RuntimeError(
                "ThreeVehicleMergeEnv.step() needs reset() first (and after every episode end)"
            )
        theta = Theta.from_action(_checked_action(action), self.theta_bounds)
        sim, ego, cfg = self._sim, self._ego, self.config
        x_old = ego.x.copy()
        collisions_before = ego.collisions
        sim.step(agents={self._ego_id: lambda _view: theta})
        sim.admit()
        self._steps += 1
        last = sim.last_step(self._ego_id)
        assert last is not None  # the ego is a CAV in the CZ until this step
        reached_exit = ego.exit_s is not None
        breached = self._breached(ego.collisions > collisions_before, reached_exit)
        if reached_exit:
            self._view = VehicleView(
                vid=self._ego_id, road=ego.road, x=last.x_next.copy(), u_prev=last.u.copy(), ip=None,
                ic=None, ic_road=None, time_s=round(float(sim.time_s), 6),
            )  # fmt: skip
        else:
            self._view = sim.view(self._ego_id)
        breach, infeasible = bool(breached), bool(last.result.infeasible)
        failed = breach
        terms, raw = self._reward(x_old, last.u, last.x_next, infeasible or breach, failed)
        terminated = bool(reached_exit or failed)
        truncated = bool(not terminated and self._steps >= cfg.max_episode_steps)
        self._over = terminated or truncated
        info = self._info(last, terms, raw, breached, reached_exit)
        obs = self.encoder.encode(self._view)
        if self._over:
            self._close_sim()
        return obs, float(sum(terms[k] for k in REWARD_TERMS)), terminated, truncated, info

    def _breached(self, collided: bool, reached_exit: bool) -> list[str]:
        """This step's breaches on the real trajectory: a SUMO collision, and those of
        `metrics.Breaches` at the ego's new state (none once it has left the CZ)."""
        breached = ["collision"] if collided else []
        if not reached_exit:
            assert self._sim is not None and self._ego is not None
            self._safety = self._sim.safety(self._ego_id)
            breached += self._breaches.add(self._d_mp_m(), **self._safety)
        return breached

    def _d_mp_m(self) -> float:
        """The ego's distance to MP now [m] (negative past it)."""
        assert self._ego is not None
        return self.geom.road(self._ego.road).arc_length_m - self._ego.s_m

    def _reward(
        self, x_old: np.ndarray, u: np.ndarray, x_new: np.ndarray, penalised: bool, failed: bool
    ) -> tuple[dict[str, float], dict[str, float]]:
        """(weighted terms, raw terms) of the reward (module doc) for the step from ``x_old``
        with input ``u`` to ``x_new``; ``penalised``: infeasible or breached, ``failed``: the
        episode ends by failure."""
        assert self._ego is not None
        cfg, sc, road = self.config, self.reward_scales, self._ego.road
        psi_des = self.geom.heading(road, self.geom.arc_length(road, x_new[0], x_new[1]))
        raw = {
            "accel": (u[0] / sc.accel_mps2) ** 2,
            "steer": (u[1] / sc.steer_rad) ** 2,
            "speed": ((x_new[3] - self.limits.v_des_mps) / sc.speed_mps) ** 2,
            "heading": (_wrap(x_new[2] - psi_des) / sc.heading_rad) ** 2,
            "fuel": fuel_rate_ml_s(float(x_old[3]), float(u[0])) / sc.fuel_mlps,
        }
        betas = {
            "accel": cfg.beta_accel,
            "steer": cfg.beta_steer,
            "speed": cfg.beta_speed,
            "heading": cfg.beta_heading,
            "fuel": cfg.beta_fuel,
        }
        terms = {k: -betas[k] * float(raw[k]) for k in betas}
        terms["infeasibility"] = -cfg.infeasible_penalty if penalised else 0.0
        terms["termination"] = -cfg.termination_penalty if failed else 0.0
        raw_out = {k: float(v) for k, v in raw.items()}
        raw_out["infeasibility"] = float(penalised)
        raw_out["termination"] = float(failed)
        return terms, raw_out

    def _info(
        self,
        last: CavStep,
        terms: dict[str, float],
        raw: dict[str, float],
        breached: list[str],
        reached_exit: bool,
    ) -> dict[str, Any]:
        res, u = last.result, last.u
        assert self._sim is not None and self._view is not None
        return {
            "reward_terms": terms,
            "reward_raw": raw,
            "infeasible": bool(res.infeasible),
            "breach": bool(breached),
            "breached": tuple(breached),
            "is_success": bool(reached_exit),
            "mpc_status": res.status,
            "mpc_success": bool(res.success),
            "mpc_reason": res.reason,
            "mpc_violated": tuple(res.violated),
            "fallback": res.fallback,
            "theta": last.theta.as_dict(),
            "u": (float(u[0]), float(u[1])),
            "time_s": round(float(self._sim.time_s), 6),
            "step": self._steps,
            "ip_id": self._view.ip_id,
            "ic_id": self._view.ic_id,
            "safety": {k: _none_if_nan(v) for k, v in self._safety.items()},
        }

    # --------------------------------------------------------------- helpers
    @property
    def simulation(self) -> MergeSimulation | None:
        """The running co-simulation (None between episodes)."""
        return self._sim

    @property
    def episode_plan(self) -> EpisodePlan | None:
        """What the current (or last) episode was drawn with."""
        return self._plan

    def close(self) -> None:
        self._close_sim()
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None
        super().close()
