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
from cavmerge.env import STUDY_REWARD_TERMS, MergeEnvConfig, StudyMergeEnv
from cavmerge.errors import ConfigError
from cavmerge.metrics import fuel_rate_ml_s

PAPER = Path(__file__).resolve().parents[2] / "scenarios" / "paper.toml"


@pytest.fixture
def make_env():
    made: list[StudyMergeEnv] = []

    def make(**overrides: object) -> StudyMergeEnv:
        cfg = MergeEnvConfig(episodes="study", **overrides)  # type: ignore[arg-type]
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
    env = make_env(study_behaviours=("scheduled",), p_self=0.0)
    a = PRESETS["conservative"].to_action(env.theta_bounds).astype(np.float32)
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
    with pytest.raises(ConfigError, match="study_behaviours"):
        StudyMergeEnv(None, MergeEnvConfig(episodes="study", study_behaviours=("nope",)))
    with pytest.raises(ConfigError, match="study_seeds"):
        MergeEnvConfig(episodes="study", study_seeds=(5, 1))
    with pytest.raises(ConfigError, match="p_self"):
        MergeEnvConfig(episodes="study", p_self=1.5)
