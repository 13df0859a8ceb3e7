"""The residual action map (``[env] action_map = "residual"``): θ = the base controller's θ
for the same view, each field times ``scale ** a_i``, clipped to the bounds; a residual
policy starts at its base, its actor can be held while the critics learn, the policy file
records the map and the ``rl`` controller applies it. Real SB3 updates on the study env."""

from __future__ import annotations

import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
pytest.importorskip("torch")

import torch
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.vec_env import DummyVecEnv

from cavmerge.config import Scenario, load_scenario
from cavmerge.control.theta import Theta, preset
from cavmerge.controllers import ActionMap, ActionSettings, ScheduledController, VehicleView
from cavmerge.env import StudyEnvConfig, env_config
from cavmerge.errors import ConfigError
from cavmerge.rl.controller import RLController
from cavmerge.rl.train import EnvFactory, build_model
from cavmerge.rl.train_config import parse_train_config

ROOT = Path(__file__).resolve().parents[2]
TINY_SCENARIO = ROOT / "scenarios" / "tiny.toml"


def _closing_view() -> VehicleView:
    """An ego closing on i_p at 4 m/s, 9 m behind its rear point: the schedule raises the
    rear-end gain above the base preset's 0.5."""
    return VehicleView(
        vid="e", road="main", x=np.array([0.0, 0.0, 0.0, 12.0]), u_prev=np.zeros(2),
        ip=np.array([12.0, 0.0, 0.0, 8.0]), ic=None, ic_road=None, time_s=0.0,
        ip_rear=np.array([9.0, 0.0, 0.0, 8.0]),
    )  # fmt: skip


def residual(
    base: str = "scheduled", scale: float = 4.0, fields: tuple = (), on: str = "theta"
) -> ActionSettings:
    return ActionSettings("residual", base, scale, fields, on)  # type: ignore[arg-type]


def test_the_map_defaults_are_the_shipped_policys() -> None:
    """One place for the residual map's defaults: `ActionSettings`, which the study env's keys
    and an RL policy file take; they are the shipped policy's map."""
    from cavmerge.rl.controller import DEFAULT_POLICY, load_policy

    assert StudyEnvConfig().action_settings() == ActionSettings()
    shipped = load_policy(DEFAULT_POLICY)
    # the policy shipped on 2026-12-24 by the thirteenth rule: the default map around the
    # schedule of base gain 0.35 (`residual_base_gain`), run as trained (reach 1)
    assert shipped.actions == replace(ActionSettings(), residual_base_gain=0.35)
    assert shipped.residual_reach == pytest.approx(1.0)


def test_residual_map_is_the_schedule_at_zero_and_moves_it_otherwise() -> None:
    sc = Scenario()
    view = _closing_view()
    sched = ScheduledController(sc).thetas([view])[0]
    assert sched.alpha_rear > preset("conservative").alpha_rear  # the view exercises the schedule
    amap = ActionMap(sc, residual())
    assert amap.thetas([view], np.zeros((1, 13)))[0] == sched
    a = np.zeros((1, 13))
    a[0, 0], a[0, 9] = -1.0, 1.0  # alpha_rear / 4, w_accel * 4
    moved = amap.thetas([view], a)[0]
    assert moved.alpha_rear == pytest.approx(max(sched.alpha_rear / 4, 0.1))
    assert moved.w_accel == pytest.approx(sched.w_accel * 4)
    absolute = ActionMap(sc)
    assert absolute.thetas([view], np.zeros((1, 13)))[0] == Theta.from_action(
        np.zeros(13), sc.theta_bounds_params()
    )
    with pytest.raises(ConfigError, match=re.escape("env.residual_base: unknown controller 'nonesuch'")):
        residual("nonesuch")


def test_a_residual_on_the_base_moves_the_schedules_floor_not_its_raise() -> None:
    sc = Scenario()
    sched = ScheduledController(sc)
    closing = _closing_view()
    free = replace(closing, ip=None, ip_rear=None)  # no neighbour: the schedule is its base
    raised = sched.thetas([closing])[0].alpha_rear
    assert sched.thetas([free])[0] == sched.base and raised > 2 * sched.base.alpha_rear
    amap = ActionMap(sc, residual(scale=2.0, fields=("alpha_rear", "c_v"), on="base"))
    assert amap.settings.residual_on == "base"
    assert amap.thetas([closing, free], np.zeros((2, 13))) == sched.thetas([closing, free])
    a = np.zeros((2, 13))
    a[:, 0], a[:, 7], a[:, 1] = -1.0, 1.0, -1.0  # alpha_rear / 2, c_v * 2; alpha_merge not moved
    th_closing, th_free = amap.thetas([closing, free], a)
    assert th_free.alpha_rear == pytest.approx(sched.base.alpha_rear / 2)  # the floor, lowered
    assert th_free.c_v == pytest.approx(sched.base.c_v * 2)
    assert th_free.alpha_merge == sched.base.alpha_merge
    assert th_closing.alpha_rear == pytest.approx(raised)  # what the state needs still wins
    assert th_closing.c_v == pytest.approx(sched.base.c_v * 2)
    # on the schedule's output the same action would halve the raised gain as well
    on_theta = ActionMap(sc, residual(scale=2.0, fields=("alpha_rear", "c_v")))
    assert on_theta.thetas([closing], a[:1])[0].alpha_rear == pytest.approx(raised / 2)
    with pytest.raises(ConfigError, match="residual_on = 'base' needs residual_base = 'scheduled'"):
        residual("conservative", 2.0, on="base")
    with pytest.raises(ConfigError, match="residual_on must be 'theta' or 'base', got 'output'"):
        residual(on="output")
    with pytest.raises(ConfigError, match=r"env\.residual_on: must be one of 'theta', 'base' \(got 'both'\)"):
        env_config(residual_on="both")


def test_residual_needs_study_episodes_and_a_scale_above_one() -> None:
    with pytest.raises(
        ConfigError, match=re.escape("env.action_map: a key of episodes = 'study', not of episodes = 'hand'")
    ):
        env_config(episodes="hand", action_map="residual")
    with pytest.raises(
        ConfigError, match=re.escape("env.residual_scale must be a finite number > 1, got 1.0")
    ):
        env_config(residual_scale=1.0)
    with pytest.raises(ConfigError, match=re.escape("env.action_map: must be one of 'absolute', 'residual'")):
        env_config(action_map="relative")


def test_a_residual_policy_starts_at_its_base_holds_its_actor_and_ships_its_map(tmp_path: Path) -> None:
    cfg = parse_train_config(
        {
            "scenario": TINY_SCENARIO.as_posix(),
            "sac": {"buffer_size": 500, "batch_size": 8, "learning_starts": 0, "net_arch": [32, 32],
                    "init_log_std": -2.0, "actor_delay_updates": 12, "train_freq_steps": 1},
            "env": {"episodes": "study", "action_map": "residual", "residual_scale": 3.0,
                    "residual_fields": [], "residual_on": "theta",
                    "study_behaviours": ["conservative"], "p_self": 0.0},
        },
        source="t.toml", base_dir=tmp_path,
    )  # fmt: skip
    env = DummyVecEnv([EnvFactory(cfg.load_scenario(), cfg.env_config())])
    try:
        model = build_model(cfg, env)
        obs = np.random.default_rng(0).uniform(-1.0, 1.0, (16, 14)).astype(np.float32)
        actions = model.predict(obs, deterministic=True)[0]
        assert np.abs(actions).max() < 0.05  # mean action ~ 0: the base controller
        with torch.no_grad():
            log_std = model.actor.log_std(model.actor.latent_pi(torch.as_tensor(obs)))
        assert torch.allclose(log_std, torch.full_like(log_std, -2.0), atol=0.05)
        assert model.action_settings == {
            "action_map": "residual",
            "residual_base": "scheduled",
            "residual_scale": 3.0,
            "residual_fields": [],
            "residual_on": "theta",
        }
        model.set_logger(Logger(folder=None, output_formats=[]))  # not SB3's default folder in the temp dir
        actor0 = [p.detach().clone() for p in model.actor.parameters()]
        critic0 = [p.detach().clone() for p in model.critic.parameters()]
        model.learn(total_timesteps=10)  # 10 updates < 12: the actor is held, the critics learn
        assert model._n_updates == 10
        assert all(torch.equal(b, p) for b, p in zip(actor0, model.actor.parameters(), strict=True))
        assert any(not torch.equal(b, p) for b, p in zip(critic0, model.critic.parameters(), strict=True))
        model.learn(total_timesteps=10, reset_num_timesteps=False)  # now past the delay
        assert any(not torch.equal(b, p) for b, p in zip(actor0, model.actor.parameters(), strict=True))
        path = tmp_path / "policy.zip"
        model.save(path)
    finally:
        env.close()
    sc = load_scenario(TINY_SCENARIO)
    ctrl = RLController(path, sc)
    assert ctrl.action_map.settings.as_dict() == {
        "action_map": "residual",
        "residual_base": "scheduled",
        "residual_scale": 3.0,
        "residual_fields": [],
        "residual_on": "theta",
    }
    view = _closing_view()
    a = ctrl.actions([view])
    want = Theta.from_residual(a[0], ScheduledController(sc).thetas([view])[0], 3.0, sc.theta_bounds_params())
    assert ctrl.thetas([view])[0] == want


def test_progress_time_cost_sums_to_the_time_in_the_cz_minus_path_over_v_des() -> None:
    """``time_cost = "progress"``: per step dt - Δs / v_des; over an episode that ends at the
    exit, the sum is (exit time - entry time) - path length / v_des."""
    from cavmerge.env.study_env import StudyMergeEnv

    sc = load_scenario(TINY_SCENARIO)
    cfg = StudyEnvConfig(action_map="residual", time_cost="progress", p_self=0.0)
    env = StudyMergeEnv(sc, cfg)
    try:
        _, info = env.reset(seed=4)
        t_entry, ego = info["time_s"], info["episode_plan"]["ego_id"]
        road = env.simulation.vehicles[ego].road
        lost, done, n = 0.0, False, 0
        while not done:
            _, _, terminated, truncated, step = env.step(np.zeros(13))
            lost += step["reward_raw"]["time"]
            assert step["reward_terms"]["time"] == pytest.approx(-cfg.w_time * step["reward_raw"]["time"])
            done, n = terminated or truncated, n + 1
        assert terminated and step["is_success"]
        exit_s = next(v.exit_s for v in env.simulation.finished if v.vid == ego)
        want = (exit_s - t_entry) - sc.geometry_params().total_length(road) / sc.limits().v_des_mps
        assert lost == pytest.approx(want, abs=1e-6)  # info["time_s"] is rounded to 1 µs
        assert 0 < want < n * sc.mpc.dt_s  # slower than v_des on average, within the episode
    finally:
        env.close()


def test_residual_fields_are_checked_by_the_action_map() -> None:
    with pytest.raises(ConfigError, match=r"env\.residual_fields: .*w_nope"):
        residual(fields=("w_nope",))
    with pytest.raises(ConfigError, match=r"env\.residual_fields: .*w_nope"):
        env_config(residual_fields=["w_nope"])


def _tiny_budget_config(env_over: dict, total_steps: int, tmp_path: Path):
    """A few SAC steps on the tiny scenario, evaluated every 30 steps, one checkpoint at the end."""
    return parse_train_config(
        {"scenario": TINY_SCENARIO.as_posix(), "torch_threads": 1,
         "train": {"total_steps": total_steps, "eval_freq_steps": 30, "eval_episodes": 1,
                   "checkpoint_freq_steps": total_steps, "progress_bar": False},
         "sac": {"buffer_size": 500, "batch_size": 8, "learning_starts": 10, "net_arch": [16, 16],
                 "init_log_std": 0.0},
         "env": env_over},
        source="t.toml", base_dir=tmp_path,
    )  # fmt: skip


@pytest.mark.slow
def test_time_budget_price_follows_the_evaluations(tmp_path: Path) -> None:
    """``time_price = "budget"`` through `cavmerge train` (real SB3, study env, eval env in a
    subprocess): the eval env's reward is minus the time lost, the first evaluation sets
    the budget, each later one moves the price by exp(rate * relative excess), the training
    env pays it, and the state is in the saved model. Replayed here from evaluations.npz
    (SB3's own record of the evaluations), not from the callback's state."""
    from cavmerge.rl.callbacks import time_budget_eval_config
    from cavmerge.rl.sac import DualRateSAC
    from cavmerge.rl.train import train

    env_over = {
        "episodes": "study",
        "action_map": "residual",
        "study_behaviours": ["conservative"],
        "p_self": 0.0,
        "time_cost": "progress",
        "w_time": 10.0,
        "time_price": "budget",
        "time_price_rate": 3.0,
        "residual_fields": ["c_v"],
        "w_action": 0.5,  # the training env's action cost: not in the eval env's time-only reward
    }
    cfg = _tiny_budget_config(env_over, 90, tmp_path)
    ev = time_budget_eval_config(cfg.env_config())
    got = (ev.w_time, ev.w_half_u2, ev.w_fuel, ev.infeasible_penalty, ev.termination_penalty, ev.w_action)
    assert got == (1, 0, 0, 0, 0, 0) and cfg.env_config().w_action == 0.5
    res = train(cfg, tmp_path / "run", quiet=True)
    with np.load(tmp_path / "run" / "eval" / "evaluations.npz") as npz:
        lost = -npz["results"].mean(axis=1)
    assert len(lost) == 3
    budget, price, prices = lost[0], 10.0, []
    for m in lost[1:]:
        price = float(np.clip(price * np.exp(3.0 * (m - budget) / abs(budget)), 0.0, 500.0))
        prices.append(price)
    model = DualRateSAC.load(res.policy, device="cpu")
    st = model.time_budget
    assert st["budget"] == pytest.approx(budget)
    assert st["price"] == pytest.approx(prices[-1])
    assert [e[2] for e in st["evaluations"]] == pytest.approx([10.0, *prices])
    log = np.genfromtxt(tmp_path / "run" / "progress.csv", delimiter=",", names=True, deletechars="")
    logged = log["train/time_price"][~np.isnan(log["train/time_price"])]
    assert len(logged) > 0 and all(min(abs(v - p) for p in [10.0, *prices]) < 1e-9 for v in logged)


def test_time_budget_needs_evaluations(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="eval_freq_steps"):
        parse_train_config(
            {"train": {"eval_freq_steps": 0}, "env": {"episodes": "study", "time_price": "budget", "w_time": 5.0}},
            source="t.toml", base_dir=tmp_path,
        )  # fmt: skip


@pytest.mark.parametrize(
    ("over", "match"),
    [
        ({"time_price": "lagrange"}, "time_price"),
        ({"time_price": "budget", "w_time": 0.0}, "w_time"),
        ({"time_price": "budget", "episodes": "hand"}, "episodes"),
        ({"time_price_rate": -1.0}, "time_price_rate"),
    ],
)
def test_time_budget_settings_are_checked(over: dict, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        env_config(over)


def test_a_schedule_around_a_given_theta_is_the_schedule_of_that_base() -> None:
    """`ScheduledController(sc, theta)` (the schedule family of studies/headroom.py): the
    preset's name and its θ give the same schedule; another base moves the free view's θ
    and the schedule still raises the closing view's rear-end gain above it."""
    sc = Scenario()
    closing = _closing_view()
    free = replace(closing, ip=None, ip_rear=None)
    assert ScheduledController(sc, preset("conservative")).thetas([closing, free]) == ScheduledController(
        sc
    ).thetas([closing, free])
    low = replace(preset("conservative"), alpha_rear=0.25, alpha_merge=0.25, c_v=2.0)
    th_closing, th_free = ScheduledController(sc, low).thetas([closing, free])
    assert th_free == low
    assert th_closing.alpha_rear > low.alpha_rear and th_closing.c_v == 2.0


def test_a_base_gain_makes_the_zero_action_that_gains_schedule(tmp_path: Path) -> None:
    """``residual_base_gain`` (design 20): the schedule's base rear-end and merge gains
    replaced by one value, so the zero action is the schedule of that gain (the schedule
    front's g = 0.35, `studies/headroom.py`'s family), and the residual moves it; checked
    where it cannot apply; recorded in the policy file and applied by the ``rl`` controller."""
    sc = Scenario()
    closing = _closing_view()
    free = replace(closing, ip=None, ip_rear=None)
    g035 = ScheduledController(sc, replace(preset("conservative"), alpha_rear=0.35, alpha_merge=0.35))
    settings = ActionSettings(
        "residual", "scheduled", 2.0, ("alpha_rear", "alpha_merge", "c_v"), "base", 0.35
    )
    amap = ActionMap(sc, settings)
    assert amap.thetas([closing, free], np.zeros((2, 13))) == g035.thetas([closing, free])
    assert amap.thetas([free], np.zeros((1, 13)))[0].alpha_rear == pytest.approx(0.35)  # not 0.5
    assert amap.thetas([closing], np.zeros((1, 13)))[0].alpha_rear > 0.7  # the state's raise stays
    a = np.zeros((1, 13))
    a[0, 1] = 1.0  # alpha_merge * 2 around 0.35
    assert amap.thetas([free], a)[0].alpha_merge == pytest.approx(0.7)
    assert ScheduledController(sc).base.alpha_rear == pytest.approx(0.5)  # the registry's untouched
    assert settings.as_dict()["residual_base_gain"] == pytest.approx(0.35)
    assert "residual_base_gain" not in ActionSettings().as_dict()  # earlier files record what they did
    with pytest.raises(
        ConfigError, match=r"env\.residual_base_gain moves the gain schedule's base: .*'theta'"
    ):
        ActionSettings("residual", "scheduled", 2.0, (), "theta", 0.35)
    with pytest.raises(ConfigError, match=r"env\.residual_base_gain must be a finite number > 0, got 0\.0"):
        ActionSettings("residual", "scheduled", 2.0, (), "base", 0.0)
    lo, hi = sc.theta_bounds.gains
    with pytest.raises(ConfigError, match=rf"gain bounds \[{lo:g}, {hi:g}\], got {hi * 2:g}"):
        ActionMap(sc, replace(settings, residual_base_gain=hi * 2))
    with pytest.raises(ConfigError, match=r"env\.residual_base_gain"):
        env_config(residual_base_gain=-1.0)
    cfg = parse_train_config(
        {
            "scenario": TINY_SCENARIO.as_posix(),
            "sac": {"buffer_size": 100, "batch_size": 8, "learning_starts": 0, "net_arch": [16, 16]},
            "env": {"episodes": "study", "residual_base_gain": 0.35, "study_behaviours": ["conservative"],
                    "p_self": 0.0},
        },
        source="t.toml", base_dir=tmp_path,
    )  # fmt: skip
    env = DummyVecEnv([EnvFactory(cfg.load_scenario(), cfg.env_config())])
    try:
        model = build_model(cfg, env)
        assert model.action_settings["residual_base_gain"] == pytest.approx(0.35)
        path = tmp_path / "policy.zip"
        model.save(path)
    finally:
        env.close()
    tiny = load_scenario(TINY_SCENARIO)
    ctrl = RLController(path, tiny)
    assert ctrl.action_map.settings == replace(ActionSettings(), residual_base_gain=0.35)
    acts = ctrl.actions([free])
    assert ctrl.thetas([free]) == ActionMap(tiny, ctrl.action_map.settings).thetas([free], acts)
    assert ctrl.thetas([free]) != ActionMap(tiny, ActionSettings()).thetas([free], acts)
