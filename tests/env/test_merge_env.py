"""The three-vehicle Gymnasium env on real SUMO and the real MPC-CBF (SPEC §7).

libsumo runs one simulation per process: every test closes its env (fixture), and the
tests run one after the other in the same pytest process.
"""

from __future__ import annotations

import math
import re
import subprocess
import sys
import warnings

import gymnasium as gym
import libsumo
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from cavmerge.config import Scenario
from cavmerge.control.theta import PRESETS, Theta
from cavmerge.cosim import bridge as bridge_mod
from cavmerge.env import ENV_ID, OBS_NAMES, REWARD_TERMS, HandEnvConfig, RewardScales, ThreeVehicleMergeEnv
from cavmerge.errors import ConfigError
from cavmerge.run.metrics import fuel_rate_ml_s

ALONE = {"p_ip": 0.0, "p_ic": 0.0}  # the ego alone: both neighbours absent
ALL_MPC_QUIET = {
    "p_ip": 1.0,
    "p_ic": 1.0,
    "p_human": 0.0,
    "noise_accel_mps2": (0.0, 0.0),
    "noise_steer_rad": (0.0, 0.0),
}


@pytest.fixture
def make_env():
    made: list[ThreeVehicleMergeEnv] = []

    def make(**overrides: object) -> ThreeVehicleMergeEnv:
        env = ThreeVehicleMergeEnv(**overrides)
        made.append(env)
        return env

    yield make
    for env in made:
        env.close()
    assert bridge_mod._ACTIVE is None, "an env left SUMO running"


def action_of(env: ThreeVehicleMergeEnv, preset: str) -> np.ndarray:
    return PRESETS[preset].to_action(env.theta_bounds).astype(np.float32)


def run_episode(env, seed, actions=None, action=None):
    """(observations, rewards, infos, terminated, truncated) of one episode."""
    obs, info = env.reset(seed=seed)
    observations, rewards, infos = [obs], [], [info]
    k = 0
    while True:
        a = actions[k % len(actions)] if actions is not None else action
        obs, r, terminated, truncated, info = env.step(a)
        observations.append(obs)
        rewards.append(r)
        infos.append(info)
        k += 1
        if terminated or truncated:
            return np.array(observations), np.array(rewards), infos, terminated, truncated


def test_registered_spaces_and_config_errors(make_env) -> None:
    env = gym.make(ENV_ID)
    try:
        assert isinstance(env.unwrapped, ThreeVehicleMergeEnv)
        assert env.action_space == gym.spaces.Box(-1.0, 1.0, (Theta.size(),), np.float32)
        assert env.observation_space == gym.spaces.Box(-1.0, 1.0, (14,), np.float32)
        assert len(OBS_NAMES) == 14 and env.unwrapped.config == HandEnvConfig()
    finally:
        env.close()
    with pytest.raises(ConfigError, match=r"env\.p_ip: must be <= 1 \(got 1\.5\)"):
        make_env(p_ip=1.5)
    with pytest.raises(ConfigError, match=re.escape("env.no_such_key: unknown key")):
        make_env(no_such_key=1)
    with pytest.raises(ConfigError, match=re.escape("env.w_fuel: a key of episodes = 'study'")):
        make_env(w_fuel=1.0)


def test_gymnasium_check_env(make_env) -> None:
    env = gym.make(ENV_ID)
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            check_env(env.unwrapped)
        assert not caught, [str(w.message) for w in caught]
    finally:
        env.close()


def test_sb3_check_env(make_env) -> None:
    sb3_checker = pytest.importorskip("stable_baselines3.common.env_checker")
    env = make_env()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        sb3_checker.check_env(env, warn=True)
    assert not caught, [str(w.message) for w in caught]


def test_same_seed_same_actions_same_episode(make_env) -> None:
    rng = np.random.default_rng(5)
    actions = rng.uniform(-1, 1, (40, Theta.size())).astype(np.float32)
    runs = []
    for _ in range(2):  # two envs, one after the other (one SUMO per process)
        env = make_env(p_ip=1.0, p_ic=1.0, max_episode_steps=60)
        runs.append(run_episode(env, seed=3, actions=actions))
        kinds = [n.kind for n in env.episode_plan.neighbours]
        assert kinds == ["mpc", "human"] and env.episode_plan.neighbours[0].noise_accel_mps2 > 0  # both kinds
        env.close()
    (obs_a, rew_a, info_a, *end_a), (obs_b, rew_b, info_b, *end_b) = runs
    assert obs_a.shape == obs_b.shape and np.array_equal(obs_a, obs_b)
    assert np.array_equal(rew_a, rew_b) and end_a == end_b
    assert info_a[0]["scenario"] == info_b[0]["scenario"]
    assert [i["reward_terms"] for i in info_a[1:]] == [i["reward_terms"] for i in info_b[1:]]
    # another seed draws another episode
    other = make_env()
    obs_c, _ = other.reset(seed=12)
    assert not np.array_equal(obs_c, obs_a[0])


def test_every_reward_term_in_info(make_env) -> None:
    env = make_env(**ALL_MPC_QUIET)
    env.reset(seed=3)
    # a fixed action (not `action_space.sample()`, whose generator is seeded from entropy)
    a = np.random.default_rng(16).uniform(-1.0, 1.0, Theta.size()).astype(np.float32)
    _, reward, _, _, info = env.step(a)
    assert set(info["reward_terms"]) == set(REWARD_TERMS) == set(info["reward_raw"])
    assert reward == pytest.approx(sum(info["reward_terms"].values()), abs=1e-12)
    cfg, sc = env.config, env.reward_scales
    raw = info["reward_raw"]
    assert info["reward_terms"]["accel"] == pytest.approx(-cfg.beta_accel * raw["accel"])
    assert raw["accel"] == pytest.approx((info["u"][0] / sc.accel_mps2) ** 2)
    assert raw["steer"] == pytest.approx((info["u"][1] / sc.steer_rad) ** 2)
    # bounded by construction: the input is clipped to its box, the plant keeps v in
    # [0, v_max], the fuel rate is largest at (v_max, a_max) (test_reward_scales_...)
    for name in ("accel", "steer", "speed", "fuel"):
        assert 0.0 <= raw[name] <= 1.0 + 1e-9, name
    # the heading term is not: the MPC bounds the heading error of its *prediction*
    # (up to its solver tolerance; not at all under a fallback), so it is checked against
    # the lane tangent of the new state, pi + atan2(x, R - y) on the arcs
    ego = env.simulation.vehicles[env.episode_plan.vehicle_id(0)]
    radius = env.geom.road(ego.road).radius_m
    err = ego.x[2] - (math.pi + math.atan2(ego.x[0], radius - ego.x[1]))
    assert ego.x[0] > 0.0  # still on the arc after one step
    assert raw["heading"] == pytest.approx((err / sc.heading_rad) ** 2, rel=1e-9, abs=1e-12)
    if info["mpc_success"] and info["fallback"] is None:
        assert abs(err) <= env.scenario.mpc.heading_error_max_rad + 1e-3
    assert info["reward_terms"]["infeasibility"] in (0.0, -cfg.infeasible_penalty)
    for key in ("infeasible", "breach", "breached", "mpc_status", "fallback", "is_success", "safety"):
        assert key in info, key
    assert isinstance(info["infeasible"], bool) and isinstance(info["breach"], bool)
    assert info["mpc_status"].startswith(("sqp:", "fatrop:", "ipopt:"))
    assert info["theta"] == Theta.from_action(a, env.theta_bounds).as_dict()


def test_reward_scales_are_the_largest_values_over_the_admissible_box() -> None:
    # the paper's vehicle: a in [-5, 4] m/s^2, |phi| <= pi/4, v in [0, 20] m/s, v_des = 15 m/s;
    # heading bound 0.4 rad; Kamal at (20 m/s, 4 m/s^2) worked out by hand:
    # cruise 0.1569 + 0.0245*20 - 7.415e-4*400 + 5.975e-5*8000 = 0.8283,
    # acceleration (0.07224 + 0.09681*20 + 0.001075*400) * 4 = 9.75376
    sc = RewardScales.from_scenario(Scenario())
    assert (sc.accel_mps2, sc.steer_rad, sc.speed_mps, sc.heading_rad) == pytest.approx(
        (5.0, math.pi / 4, 15.0, 0.4)
    )
    assert sc.fuel_mlps == pytest.approx(0.8283 + 9.75376, rel=1e-12)
    # the fuel term is in (0, 1] on the whole (v, a) box, 1 at its corner (v_max, a_max):
    # the polynomial grows with v and with a > 0
    v = np.linspace(0.0, 20.0, 81)
    a = np.linspace(-5.0, 4.0, 91)
    fuel = np.array([[fuel_rate_ml_s(vi, ai) for ai in a] for vi in v]) / sc.fuel_mlps
    assert fuel.min() > 0.0 and fuel.max() == pytest.approx(1.0, rel=1e-12)


def test_reaching_the_exit_is_terminated_not_truncated(make_env) -> None:
    env = make_env(**ALONE)
    _obs, rewards, infos, terminated, truncated = run_episode(
        env, seed=2, action=action_of(env, "moderately-conservative")
    )
    assert terminated and not truncated and infos[-1]["is_success"]
    assert not any(i["breach"] for i in infos[1:])
    # 145 m at 5..20 m/s: between ~7 s and ~30 s of 0.2-s steps
    assert 35 <= len(rewards) <= 150
    assert np.all(rewards <= 0.0)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(env.action_space.sample())  # the episode is over


def test_time_limit_is_truncated_not_terminated(make_env) -> None:
    env = make_env(max_episode_steps=3)
    _obs, rewards, infos, terminated, truncated = run_episode(
        env, seed=4, action=action_of(env, "conservative")
    )
    assert truncated and not terminated and len(rewards) == 3
    assert [i["step"] for i in infos[1:]] == [1, 2, 3]


def test_a_real_breach_terminates_with_the_penalties(make_env) -> None:
    # an aggressive θ behind noisy / human neighbours breaches the rear-end barrier now and then
    # when the MPC predicts them at constant speed (hdv_predicted_decel_mps2 = 0) and no safety
    # filter trims its input
    from cavmerge.config import Scenario

    env = make_env(
        p_ip=1.0,
        p_ic=0.0,
        scenario=Scenario.model_validate(
            {"vehicle": {"hdv_predicted_decel_mps2": 0.0}, "mpc": {"safety_filter": False}}
        ),
    )
    a = action_of(env, "aggressive")
    for seed in range(20):
        _, _rewards, infos, terminated, truncated = run_episode(env, seed=seed, action=a)
        if infos[-1]["breach"]:
            break
    else:
        pytest.fail("no breach in 20 aggressive episodes behind an i_p")
    last = infos[-1]
    assert terminated and not truncated and not last["is_success"]
    assert last["breached"] and set(last["breached"]) <= {"rear", "merge", "left", "right", "collision"}
    if "rear" in last["breached"]:
        assert last["safety"]["b_rear"] < -1e-6
    cfg = env.config
    assert last["reward_terms"]["infeasibility"] == -cfg.infeasible_penalty
    assert last["reward_terms"]["termination"] == -cfg.termination_penalty
    assert not any(i["breach"] for i in infos[1:-1])  # the first breach ends the episode


def test_observations_inside_bounds_and_scaled_from_the_state(make_env) -> None:
    env = make_env()
    enc = env.encoder
    action = action_of(env, "moderately-aggressive")
    for seed in (0, 1):
        # the raw values, before the encoder's clipping (and its NaN -> 0), are finite and in the box
        obs, _ = env.reset(seed=seed)
        observations, raws, done = [obs], [enc.raw(env._view)], False
        while not done:
            obs, _, terminated, truncated, _ = env.step(action)
            observations.append(obs)
            raws.append(enc.raw(env._view))
            done = terminated or truncated
        raws = np.array(raws)
        assert np.isfinite(raws).all()
        assert np.all(raws >= enc.low) and np.all(raws <= enc.high), (raws.min(axis=0), raws.max(axis=0))
        assert all(o.dtype == np.float32 and env.observation_space.contains(o) for o in observations)
        np.testing.assert_allclose(observations, 2 * (raws - enc.low) / (enc.high - enc.low) - 1, atol=1e-6)
    # the first observation is the ego's entry state, affinely scaled
    obs0, _info = env.reset(seed=7)
    ego = env.simulation.vehicles[env.episode_plan.vehicle_id(0)]
    raw = (obs0[:4].astype(float) + 1.0) / 2.0 * (enc.high[:4] - enc.low[:4]) + enc.low[:4]
    np.testing.assert_allclose(raw, ego.x, atol=1e-4 * (enc.high[:4] - enc.low[:4]).max())
    assert np.all(obs0[4:6] == enc.scale(np.concatenate([ego.x, [0.0, 0.0], enc.virtual, enc.virtual]))[4:6])
    # the bounds come from the geometry: the CZ's box with margin, ψ around π, v in [0, v_max]
    geom = env.geom
    assert enc.low[0] < -geom.exit_length_m < geom.main.origin[0] < enc.high[0]
    assert enc.low[1] < 0.0 < geom.merge.origin[1] < enc.high[1]
    assert enc.low[2] < math.pi < math.pi + geom.merge.angle_rad < enc.high[2]
    assert (enc.low[3], enc.high[3]) == (0.0, env.limits.v_max_mps)
    assert (enc.low[4], enc.high[4]) == (env.limits.a_min_mps2, env.limits.a_max_mps2)


def test_absent_neighbours_are_a_virtual_vehicle_inside_the_bounds(make_env) -> None:
    env = make_env(**ALONE)
    obs, info = env.reset(seed=9)
    assert info["ip_id"] is None and info["ic_id"] is None and not info["scenario"]["neighbours"]
    virtual = env.encoder.scale(np.concatenate([np.zeros(6), env.encoder.virtual, env.encoder.virtual]))
    for o in (obs, env.step(action_of(env, "conservative"))[0]):
        np.testing.assert_array_equal(o[6:], virtual[6:])
        pose = np.r_[o[6:9], o[10:13]]
        assert np.all(np.abs(pose) < 1.0), "the virtual vehicle's pose must lie strictly inside the bounds"
    # end of the exit, ψ = π, v = v_max
    np.testing.assert_array_equal(
        env.encoder.virtual, [-env.geom.exit_length_m, 0.0, math.pi, env.limits.v_max_mps]
    )
    assert virtual[9] == 1.0 and virtual[13] == 1.0  # v_max is the top of the speed range


def test_episodes_are_randomised_and_neighbours_are_who_they_should_be(make_env) -> None:
    env = make_env(p_ip=0.5, p_ic=0.5)
    seen = set()
    for seed in range(40):
        _, info = env.reset(seed=seed)
        plan = env.episode_plan
        ids = {n.role: plan.vehicle_id(k + 1) for k, n in enumerate(plan.neighbours)}
        # the core's i_p / i_c of the ego at entry are the planned neighbours
        assert info["ip_id"] == ids.get("ip") and info["ic_id"] == ids.get("ic")
        assert info["safety"]["b_rear"] is None or info["safety"]["b_rear"] >= 0.0  # enters safe
        assert info["safety"]["b_merge"] is None or info["safety"]["b_merge"] >= 0.0
        seen.add(("road", plan.ego_road))
        seen.add(("set", tuple(sorted(ids))))
        for n in plan.neighbours:
            seen.add((n.role, n.kind))
            assert (n.road == plan.ego_road) == (n.role == "ip")
            assert n.arrival_s < plan.ego_arrival_s
    assert {("road", "main"), ("road", "merge")} <= seen
    assert {("set", ()), ("set", ("ip",)), ("set", ("ic",)), ("set", ("ic", "ip"))} <= seen
    assert {("ip", "human"), ("ip", "mpc"), ("ic", "human"), ("ic", "mpc")} <= seen


def test_behaviour_policies_take_effect_in_sumo(make_env) -> None:
    # a human-driven i_p gets the episode's human parameters in SUMO
    env = make_env(p_ip=1.0, p_ic=0.0, p_human=1.0)
    env.reset(seed=1)
    plan, ip = env.episode_plan, env.episode_plan.vehicle_id(1)
    sim = env.simulation
    assert not sim.vehicles[ip].is_cav
    assert libsumo.vehicle.getMaxSpeed(ip) == pytest.approx(plan.human_speed_mps)
    assert libsumo.vehicle.getImperfection(ip) == pytest.approx(plan.human_sigma)
    assert libsumo.vehicle.getTau(ip) == pytest.approx(plan.human_tau_s)
    env.close()
    # an MPC neighbour drives with its fixed θ and noisy inputs; the ego with the agent's θ, no noise
    env = make_env(p_ip=1.0, p_ic=0.0, p_human=0.0, noise_accel_mps2=(0.2, 0.3))
    env.reset(seed=1)
    ip, ego = env.episode_plan.vehicle_id(1), env.episode_plan.vehicle_id(0)
    env.step(action_of(env, "conservative"))
    sim = env.simulation
    assert sim.vehicles[ip].is_cav
    assert not np.array_equal(sim.last_step(ip).u, sim.last_step(ip).result.u)  # noise
    assert np.array_equal(sim.last_step(ego).u, sim.last_step(ego).result.u)
    rows = {r.vehicle_id: r for r in sim.last_rows}
    assert rows[ip].theta == env.episode_plan.neighbours[0].theta
    np.testing.assert_allclose(list(rows[ego].theta.values()), PRESETS["conservative"].to_array(), rtol=1e-6)


def test_close_releases_sumo_and_one_env_at_a_time(make_env) -> None:
    a, b = make_env(), make_env()
    a.reset(seed=0)
    with pytest.raises(RuntimeError, match="one per process"):
        b.reset(seed=0)
    a.close()
    a.close()  # twice is fine
    b.reset(seed=0)  # now it may
    b.close()
    assert bridge_mod._ACTIVE is None  # SUMO is free again


def test_env_imports_neither_torch_nor_sb3() -> None:
    code = "import sys, cavmerge.env; print(sorted(m for m in ('torch', 'stable_baselines3') if m in sys.modules))"
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True
    )
    assert out.stdout.strip() == "[]"
