"""The study env (episodes from full co-simulation runs of the default scenario) on real SUMO."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from cavmerge.config import load_scenario
from cavmerge.control.theta import PRESETS
from cavmerge.cosim import bridge as bridge_mod
from cavmerge.env import STUDY_REWARD_TERMS, StudyEnvConfig, StudyMergeEnv, env_config
from cavmerge.errors import ConfigError
from cavmerge.run.metrics import fuel_rate_ml_s

PAPER = Path(__file__).resolve().parents[2] / "scenarios" / "paper.toml"


@pytest.fixture
def make_env():
    made: list[StudyMergeEnv] = []

    def make(**overrides: object) -> StudyMergeEnv:
        # the affine map and the time per step: these tests drive the ego with a preset's θ
        # (the defaults are the shipped design's residual map and progress time)
        cfg = StudyEnvConfig(**{"action_map": "absolute", "time_cost": "per_step", **overrides})
        env = StudyMergeEnv(load_scenario(PAPER), cfg)
        made.append(env)
        return env

    yield make
    for env in made:
        env.close()
    assert bridge_mod._ACTIVE is None, "an env left SUMO running"


def episode(env: StudyMergeEnv, seed: int | None, action: np.ndarray, ego_rows: list | None = None):
    """(obs, reward, info) of the reset and every step, and whether it terminated; ``ego_rows``
    gets the ego's step row of every step (the simulation keeps the last step's)."""
    obs, info = env.reset(seed=seed)
    out = [(obs, 0.0, info)]
    while True:
        obs, r, term, trunc, info = env.step(action)
        out.append((obs, r, info))
        if ego_rows is not None:
            ego = out[0][2]["episode_plan"]["ego_id"]
            ego_rows.append(next(row for row in env.simulation.last_rows if row.vehicle_id == ego))
        if term or trunc:
            return out, term


def test_check_env(make_env) -> None:
    env = make_env(study_behaviours=("moderately-aggressive",), p_self=0.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(env)


def test_episodes_are_fresh_entries_of_one_run_and_the_reward_is_in_study_units(make_env) -> None:
    env = make_env(study_behaviours=("scheduled",), p_self=0.0, w_action=0.25)
    a = PRESETS["conservative"].to_action(env.theta_bounds).astype(np.float32)
    assert float(np.sum(a.astype(np.float64) ** 2)) > 0.1  # an action off the zero one: a cost
    egos, runs = [], set()
    for k in range(3):
        rows: list = []
        steps, terminated = episode(env, 7 if k == 0 else None, a, rows)
        assert terminated and steps[-1][2]["is_success"]
        plan = steps[0][2]["episode_plan"]
        egos.append(plan["ego_id"])
        runs.add((plan["sumo_seed"], plan["behaviour"]))
        # the ego entered at its origin: its first step row is at s = 0 (a fresh entry)
        assert rows[0].s_m == pytest.approx(0.0, abs=0.5)
        for (_, r, info), row in zip(steps[1:], rows, strict=False):
            terms = info["reward_terms"]
            assert set(terms) == set(STUDY_REWARD_TERMS)
            assert r == pytest.approx(sum(terms.values()))
            w = env.config
            assert terms["half_u2"] == pytest.approx(-w.w_half_u2 * 0.5 * row.a_mps2**2 * 0.2)
            assert terms["fuel"] == pytest.approx(-w.w_fuel * fuel_rate_ml_s(row.v_mps, row.a_mps2) * 0.2)
            assert terms["time"] == pytest.approx(-w.w_time * 0.2)
            # w_action: the action's Σ a_i² per s (raw), priced at w_action
            assert info["reward_raw"]["action"] == pytest.approx(
                float(np.sum(a.astype(np.float64) ** 2)) * 0.2
            )
            assert terms["action"] == pytest.approx(-0.25 * info["reward_raw"]["action"])
        # the episode's ½u² is the ego's metric in the run (the same rows)
        assert sum(-s[2]["reward_terms"]["half_u2"] for s in steps[1:]) == pytest.approx(
            env.config.w_half_u2 * sum(0.5 * r.a_mps2**2 * 0.2 for r in rows)
        )
    assert len(set(egos)) == 3 and len(runs) == 1  # three egos of the same continuous run


def test_a_seed_gives_the_same_episodes(make_env) -> None:
    a = PRESETS["moderately-conservative"].to_action().astype(np.float32)
    env1 = make_env(p_self=0.0)
    first = [(o.tobytes(), r) for o, r, _ in episode(env1, 3, a)[0]]
    env1.close()  # libsumo: one simulation per process
    env = make_env(p_self=0.0)
    env2_first = [(o.tobytes(), r) for o, r, _ in episode(env, 3, a)[0]]
    assert first == env2_first
    other = [(o.tobytes(), r) for o, r, _ in episode(env, 4, a)[0]]
    assert other != first


def test_the_policy_being_trained_can_drive_the_other_cavs(make_env) -> None:
    env = make_env(p_self=1.0)
    calls = []

    def policy(obs: np.ndarray) -> np.ndarray:
        calls.append(obs.shape)
        return np.tile(PRESETS["aggressive"].to_action(env.theta_bounds), (len(obs), 1))

    env.set_behaviour_policy(policy)
    steps, _ = episode(env, 1, PRESETS["aggressive"].to_action(env.theta_bounds).astype(np.float32))
    assert steps[0][2]["episode_plan"]["behaviour"] == "self"
    assert calls and all(s[1] == 14 for s in calls)


def test_bad_study_settings_are_refused() -> None:
    for values, match in (
        ({"study_behaviours": ["nope"]}, "env.study_behaviours: unknown controller 'nope'"),
        ({"study_behaviours": ["rl"]}, "env.study_behaviours: 'rl' (a shipped policy) is not a behaviour"),
        ({"study_seeds": [5, 1]}, "env.study_seeds: must be [low, high] with 0 <= low <= high (got [5, 1])"),
        ({"p_self": 1.5}, "env.p_self: must be <= 1 (got 1.5)"),
        ({"beta_accel": 0.5}, "env.beta_accel: a key of episodes = 'hand', not of episodes = 'study'"),
        ({"others_waits": "all"}, "env.others_waits = 'all' counts the waits that env.w_others_time charges"),
        ({"others_waits": "every", "w_others_time": 1.0}, "env.others_waits"),
    ):
        with pytest.raises(ConfigError) as e:
            env_config(values)
        assert match in str(e.value) and "\n" not in str(e.value)
    with pytest.raises(ConfigError, match="episodes = 'study'"):
        StudyMergeEnv(None, env_config(episodes="hand"))  # type: ignore[arg-type]


@pytest.mark.parametrize("others_waits", ["first", "all"])
def test_others_time_is_what_the_ego_costs_the_cavs_behind_it_and_the_next_entrants(
    make_env, others_waits
) -> None:
    """``w_others_time``: per step, dt - Δs / v_des of every CAV whose i_p or i_c is the ego,
    plus dt per road whose next entrant waits while the ego is the latest to have entered
    (on that road or on either; ``others_waits = "all"``: dt per vehicle in that road's
    queue); priced at w_time * w_others_time. Recomputed here from the simulation's own
    state before and after each step, over episodes that do have followers and queues."""
    env = make_env(
        study_behaviours=("conservative",),
        p_self=0.0,
        w_others_time=0.5,
        w_time=2.0,
        others_waits=others_waits,
    )
    a = PRESETS["conservative"].to_action(env.theta_bounds).astype(np.float32)
    dt, v_des, seen_followers, seen_waits = 0.2, env.v_des, 0, 0
    seen_queues = 0  # steps where a charged queue held more than one vehicle
    env.reset(seed=11)
    for _ in range(6):  # episodes
        sim, ego = env.simulation, env.episode["ego_id"]
        while True:
            behind = {
                vid: sim.vehicles[vid].s_m
                for vid, (ip, ic) in sim._neighbours().items()
                if vid != ego
                and sim.vehicles[vid].is_cav
                and ego in {getattr(x, "vid", None) for x in (ip, ic)}
            }
            order = list(sim.vehicles)
            charged = [
                len(q)
                for road, q in sim.waiting.items()
                if q
                and (order[-1] == ego or [v for v in order if sim.vehicles[v].road == road][-1:] == [ego])
            ]
            waits = sum(charged) if others_waits == "all" else len(charged)
            seen_queues += any(n > 1 for n in charged)
            _, r, term, trunc, info = env.step(a)
            want = waits * dt + sum(
                dt - (sim.vehicles[v].s_m - s0) / v_des
                for v, s0 in behind.items()
                if v in sim.vehicles and sim.vehicles[v].exit_s is None
            )
            seen_followers += bool(behind)
            seen_waits += waits
            assert info["reward_raw"]["others_time"] == pytest.approx(want, abs=1e-12)
            assert info["reward_terms"]["others_time"] == pytest.approx(-2.0 * 0.5 * want, abs=1e-12)
            assert r == pytest.approx(sum(info["reward_terms"].values()))
            if term or trunc:
                break
        env.reset()
    # both parts were exercised, and a queue of several vehicles (where "all" and "first" differ)
    assert seen_followers > 0 and seen_waits > 0 and seen_queues > 0, (
        seen_followers,
        seen_waits,
        seen_queues,
    )
    env.close()  # libsumo: one simulation per process
    off = make_env(study_behaviours=("conservative",), p_self=0.0)
    off.reset(seed=11)
    _, _, _, _, info = off.step(a)
    assert info["reward_raw"]["others_time"] == 0.0 and info["reward_terms"]["others_time"] == 0.0
