"""SAC training (SPEC §8) and the RL controller, on real SUMO and real SB3 updates.

One 500-step training run in a subprocess (module fixture) feeds most tests; a copy of
its folder is resumed in a second subprocess. The in-process tests (learning rates,
truncation, the controller in a co-simulation) close every env / simulation they start
(libsumo runs one simulation per process).
"""

from __future__ import annotations

import csv
import json
import re
import shutil
import subprocess
import sys
import tempfile
import tomllib
import zipfile
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
pytest.importorskip("torch")

import torch
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.save_util import load_from_pkl
from stable_baselines3.common.vec_env import DummyVecEnv

from cavmerge.config import Scenario, load_scenario
from cavmerge.control.theta import Theta
from cavmerge.cosim import bridge as bridge_mod
from cavmerge.cosim.simulation import MergeSimulation, VehicleView
from cavmerge.env import HandEnvConfig, StudyEnvConfig
from cavmerge.errors import ConfigError
from cavmerge.rl import controller as controller_mod
from cavmerge.rl.checkpoints import latest_checkpoint
from cavmerge.rl.controller import DEFAULT_POLICY, RLController, load_policy
from cavmerge.rl.train import DualRateSAC, EnvFactory, build_model, resolve_device
from cavmerge.rl.train_config import load_train_config, parse_train_config, with_overrides

ROOT = Path(__file__).resolve().parents[2]
TINY_SCENARIO = ROOT / "scenarios" / "tiny.toml"
STEPS = 500
TINY_CONFIG = """\
name = "tiny"
scenario = "{scenario}"
seed = 3
[train]
total_steps = {steps}
eval_freq_steps = 250
eval_episodes = 2
checkpoint_freq_steps = 200
keep_checkpoints = 2
log_interval_episodes = 1
progress_bar = false
[sac]                    # the paper's rates, every update of the actor from the first
actor_lr = 1e-5
critic_lr = 1e-4
ent_coef_lr = 1e-4
train_freq_steps = 1
actor_delay_updates = 0
batch_size = 64
buffer_size = 2000
learning_starts = 100
[env]
episodes = "hand"        # the three-vehicle env (the default is the study env)
max_episode_steps = 55   # with random actions episodes last ~45-60 steps: exits and time limits
"""


def train_cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "cavmerge.cli", "train", *args],
        capture_output=True, text=True, timeout=timeout, cwd=tempfile.gettempdir(),
    )  # fmt: skip


def read_csv(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    base = tmp_path_factory.mktemp("train")
    cfg = base / "tiny.toml"
    cfg.write_text(TINY_CONFIG.format(scenario=TINY_SCENARIO.as_posix(), steps=STEPS))
    out = base / "run"
    p = train_cli(str(cfg), "--out", str(out), "--steps", str(STEPS), "--quiet")
    assert p.returncode == 0, p.stderr
    assert f"steps 0 -> {STEPS}" in p.stdout
    return out


@pytest.mark.slow
def test_train_writes_policy_logs_and_checkpoint(trained: Path) -> None:
    out = trained
    for name in ("policy.zip", "config.toml", "scenario.toml", "command.txt", "train.json", "progress.csv"):
        assert (out / name).is_file(), name
    assert any((out / "tb").glob("events.out.tfevents.*"))
    rows = read_csv(out / "progress.csv")
    keys = set(rows[0])
    for key in (
        "rollout/ep_rew_mean", "rollout/ep_len_mean", "rollout/success_rate", "train/actor_loss",
        "train/critic_loss", "train/ent_coef", "train/n_updates", "eval/mean_reward", "eval/success_rate",
        "mpc/infeasible_rate", "safety/breaches", "reward/accel", "time/total_timesteps",
    ):  # fmt: skip
        assert key in keys, key
    trained_rows = [r for r in rows if r["train/n_updates"]]
    assert trained_rows, "no row after learning_starts"
    # SB3 trains once num_timesteps > learning_starts: at most STEPS - 100 updates of 1 gradient step
    assert 0 < int(trained_rows[-1]["train/n_updates"]) <= STEPS - 100
    assert {float(r["train/actor_learning_rate"]) for r in trained_rows} == {1e-5}
    assert {float(r["train/critic_learning_rate"]) for r in trained_rows} == {1e-4}
    steps = [int(r["time/total_timesteps"]) for r in rows]
    assert steps == sorted(steps) and steps[-1] <= STEPS
    rates = [float(r["mpc/infeasible_rate"]) for r in rows if r["mpc/infeasible_rate"]]
    assert rates and all(0.0 <= x <= 1.0 for x in rates)

    # checkpoints: every 200 steps and at the end, the newest 2 kept, each with its replay buffer
    ck = latest_checkpoint(out)
    assert ck.steps == STEPS and ck.replay_buffer.is_file()
    assert sorted(p.name for p in (out / "checkpoints").glob("*.zip")) == [
        "sac_400_steps.zip",
        "sac_500_steps.zip",
    ]
    buf = load_from_pkl(ck.replay_buffer)
    assert buf.pos == STEPS and not buf.full  # every env step is one transition
    dones, timeouts = buf.dones[:STEPS, 0], buf.timeouts[:STEPS, 0]
    assert dones.sum() >= 5  # ~9 episodes of ~55 steps
    assert np.all(timeouts <= dones)  # a time-limit flag only on an episode end

    # evaluation on its own env at 250 and 500 steps, the same seeded episodes each time
    with np.load(out / "eval" / "evaluations.npz") as ev:
        assert list(ev["timesteps"]) == [250, 500]
        assert ev["results"].shape == (2, 2)

    # the resolved config reloads to the same config; train.json records the run
    again = load_train_config(out / "config.toml")
    assert again.train.total_steps == STEPS and again.sac.batch_size == 64 and again.seed == 3
    assert again.env_config().max_episode_steps == 55
    assert again.load_scenario() == load_scenario(TINY_SCENARIO)
    info = json.loads((out / "train.json").read_text())
    assert info["steps"] == STEPS and info["invocations"][0]["steps_start"] == 0
    assert info["invocations"][0]["learning_rates"] == {"actor": 1e-5, "critic": 1e-4, "ent_coef": 1e-4}
    assert "train" in (out / "command.txt").read_text()


@pytest.mark.slow
def test_resume_continues_from_the_latest_checkpoint(trained: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    shutil.copytree(trained, run)
    rows_before = len(read_csv(run / "progress.csv"))
    p = train_cli(str(run / "config.toml"), "--resume", str(run), "--steps", "650", "--quiet")
    assert p.returncode == 0, p.stderr
    assert f"steps {STEPS} -> 650" in p.stdout
    assert latest_checkpoint(run).steps == 650
    info = json.loads((run / "train.json").read_text())
    assert [(r["steps_start"], r["steps_end"]) for r in info["invocations"]] == [(0, STEPS), (STEPS, 650)]
    rows = read_csv(run / "progress.csv")  # appended to, not restarted
    assert len(rows) > rows_before
    steps = [int(r["time/total_timesteps"]) for r in rows]
    assert steps == sorted(steps) and steps[-1] > STEPS
    updates_before = max(int(r["train/n_updates"]) for r in rows[:rows_before] if r["train/n_updates"])
    assert int(rows[-1]["train/n_updates"]) > updates_before  # the update counter (and model) carried on
    buf = load_from_pkl(latest_checkpoint(run).replay_buffer)
    assert buf.pos == 650  # the old transitions were kept
    assert len((run / "command.txt").read_text().splitlines()) == 2

    # a resume that changes the algorithm's settings is refused (one line, exit 2)
    text = (run / "config.toml").read_text().replace("batch_size = 64", "batch_size = 32")
    (tmp_path / "changed.toml").write_text(
        text.replace('scenario = "scenario.toml"', f'scenario = "{run / "scenario.toml"}"')
    )
    p = train_cli(str(tmp_path / "changed.toml"), "--resume", str(run), "--steps", "900")
    assert p.returncode == 2 and "sac.batch_size" in p.stderr and len(p.stderr.strip().splitlines()) == 1


@pytest.mark.slow
def test_a_killed_invocation_keeps_its_record_up_to_its_last_checkpoint(
    trained: Path, tmp_path: Path
) -> None:
    """train.json: each invocation writes a "running" entry at every checkpoint, replaced by its
    end's; one whose process is killed (no end) keeps the entry of its last checkpoint, marked
    "killed" by the next invocation, and its wall time counts in the total."""
    import os
    import signal
    import time

    run = tmp_path / "run"
    shutil.copytree(trained, run)
    first = json.loads((run / "train.json").read_text())["invocations"]
    assert [(r["status"], r["steps_end"]) for r in first] == [("finished", STEPS)] and first[0]["started_at"]
    cmd = [sys.executable, "-m", "cavmerge.cli", "train", str(run / "config.toml"), "--resume", str(run),
           "--steps", "1400", "--quiet"]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=tempfile.gettempdir(), start_new_session=True)  # fmt: skip
    try:
        deadline = time.monotonic() + 240
        while "sac_800_steps" not in str(sorted((run / "checkpoints").iterdir())):
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()[1]
            time.sleep(0.1)
        time.sleep(0.5)  # its train.json entry follows the checkpoint's files
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    info = json.loads((run / "train.json").read_text())
    last = info["invocations"][-1]
    assert last["status"] == "running" and last["steps_start"] == STEPS
    assert last["steps_end"] in (800, 1000, 1200) and last["wall_s"] > 0
    killed_at = last["steps_end"]
    p = train_cli(str(run / "config.toml"), "--resume", str(run), "--steps", "1400", "--quiet")
    assert p.returncode == 0, p.stderr
    runs = json.loads((run / "train.json").read_text())
    assert [(r["status"], r["steps_start"], r["steps_end"], r["interrupted"]) for r in runs["invocations"]] == [
        ("finished", 0, STEPS, False), ("killed", STEPS, killed_at, True), ("finished", killed_at, 1400, False),
    ]  # fmt: skip
    assert runs["wall_s_total"] == pytest.approx(sum(r["wall_s"] for r in runs["invocations"]), abs=2e-3)


# the paper's rates, an update every step, the actor never held (the defaults are the shipped design's)
PAPER_RATES = {
    "actor_lr": 1e-5, "critic_lr": 1e-4, "ent_coef_lr": 1e-4, "train_freq_steps": 1, "actor_delay_updates": 0,
}  # fmt: skip


def _small_config(**sac: object) -> tuple:
    cfg = parse_train_config(
        {
            "seed": 7,
            "sac": {"batch_size": 4, "learning_starts": 2, "buffer_size": 100, **PAPER_RATES, **sac},
            "env": {"episodes": "hand", "max_episode_steps": 3},
        }
    )
    return cfg, DummyVecEnv([EnvFactory(Scenario(), cfg.env_config())])


@pytest.mark.slow
def test_actor_and_critic_rates_survive_updates_and_a_checkpoint_load(trained: Path) -> None:
    cfg, env = _small_config()
    try:
        model = build_model(cfg, env)
        model.set_logger(Logger(folder=None, output_formats=[]))
        # SB3's one schedule is the entropy coefficient's rate here; without DualRateSAC's hook
        # both optimisers would be reset to it on every training call
        assert model.lr_schedule(1.0) == pytest.approx(1e-4) and model.actor_lr != model.lr_schedule(1.0)
        model.learn(total_timesteps=6)
        assert model._n_updates == 6 - 2
        assert model.learning_rates() == {"actor": 1e-5, "critic": 1e-4, "ent_coef": 1e-4}

        # time limits (every 3 steps here) are stored as done + timeout: bootstrapped, not terminal
        buf = model.replay_buffer
        assert buf.pos == 6
        assert list(buf.dones[:6, 0]) == [0, 0, 1, 0, 0, 1]
        assert list(buf.timeouts[:6, 0]) == [0, 0, 1, 0, 0, 1]
        # the stored next observation of the last step is the terminal one, not the next reset's
        assert not np.array_equal(buf.next_observations[2], buf.observations[3])
        assert np.array_equal(buf.next_observations[0], buf.observations[1])

        # a checkpoint of the subprocess run: loaded rates, then more updates
        ck = latest_checkpoint(trained)
        loaded = DualRateSAC.load(ck.model, env=env, device="cpu")
        loaded.load_replay_buffer(ck.replay_buffer)
        assert loaded.learning_rates() == {"actor": 1e-5, "critic": 1e-4, "ent_coef": 1e-4}
        n0 = loaded._n_updates
        loaded.set_logger(Logger(folder=None, output_formats=[]))
        loaded.learn(total_timesteps=3, reset_num_timesteps=False)
        assert loaded.num_timesteps == STEPS + 3 and loaded._n_updates == n0 + 3
        assert loaded.learning_rates() == {"actor": 1e-5, "critic": 1e-4, "ent_coef": 1e-4}
        assert (
            len(loaded.actor.optimizer.param_groups) == 1 and len(loaded.critic.optimizer.param_groups) == 1
        )
    finally:
        env.close()
    assert bridge_mod._ACTIVE is None


@pytest.mark.slow
def test_rl_controller_gives_the_policys_theta(trained: Path) -> None:
    sc = load_scenario(TINY_SCENARIO)
    ctrl = RLController(trained / "policy.zip", sc)
    assert ctrl.name == "rl"
    lo, hi = sc.theta_bounds_params().lower, sc.theta_bounds_params().upper

    # by hand: a view without neighbours, one with both, one far outside the observation box
    x0 = np.array([104.0, 5.4, np.pi + 0.1, 12.0])
    views = [
        VehicleView("a", "main", x0, np.array([0.5, 0.0]), None, None, None, 0.0),
        VehicleView("b", "merge", np.array([86.0, 49.0, 4.2, 9.0]), np.zeros(2), x0 - [20, 1, 0, 2], x0 - [30, 2, 0, 0], "main", 1.0),
        VehicleView("c", "main", np.array([1e4, -1e4, 0.0, 99.0]), np.array([9.0, 2.0]), None, None, None, 2.0),
    ]  # fmt: skip
    thetas = ctrl.thetas(views)
    assert len(thetas) == 3 and all(isinstance(t, Theta) for t in thetas)
    raw_actions = ctrl.actions(views)  # before Theta.from_action's clipping
    assert np.isfinite(raw_actions).all() and np.all(np.abs(raw_actions) <= 1.0)
    # one batched prediction equals the per-CAV ones (to float32 rounding), is deterministic, and
    # goes through Theta.from_action
    batch = np.array([t.to_array() for t in thetas])
    single = np.array([ctrl.thetas([v])[0].to_array() for v in views])
    np.testing.assert_allclose(single, batch, rtol=1e-5)
    assert ctrl.thetas(views) == thetas
    # expected by another path: the policy file loaded afresh, the observation scaled by hand,
    # the actor's mean action squashed by tanh, the affine map written out
    from stable_baselines3 import SAC

    fresh = SAC.load(trained / "policy.zip", device="cpu")
    enc = ctrl.encoder
    for view, theta in zip(views, thetas, strict=True):
        ip = enc.virtual if view.ip is None else view.ip
        ic = enc.virtual if view.ic is None else view.ic
        raw = np.concatenate([view.x, view.u_prev, ip, ic])
        obs = np.clip(2 * (raw - enc.low) / (enc.high - enc.low) - 1, -1, 1).astype(np.float32)
        with torch.no_grad():
            mean = fresh.actor.get_action_dist_params(torch.as_tensor(obs[None]))[0]
        a = torch.tanh(mean).numpy()[0]
        np.testing.assert_allclose(theta.to_array(), lo + (a + 1) / 2 * (hi - lo), rtol=1e-5, atol=1e-7)
    assert ctrl.thetas([]) == []

    # in the co-simulation: every CAV of every step gets the θ the policy gave for its view
    given: dict[tuple[str, float], Theta] = {}
    policy_thetas = ctrl.thetas

    def recording(vs):
        out = policy_thetas(vs)
        given.update({(v.vid, round(v.time_s, 6)): t for v, t in zip(vs, out, strict=True)})
        return out

    ctrl.thetas = recording
    rows: list = []
    with MergeSimulation(sc, ctrl, seed=2, recorders=[rows.extend]) as sim:
        for _ in range(40):
            sim.step()
    cav_rows = [r for r in rows if r.is_cav and r.theta]
    assert len({r.vehicle_id for r in cav_rows}) >= 2
    for r in cav_rows:
        assert Theta(**r.theta) == given[r.vehicle_id, round(r.time_s, 6)], (r.vehicle_id, r.time_s)
    assert len({tuple(r.theta.values()) for r in cav_rows}) > 1  # it reacts to the observation
    assert bridge_mod._ACTIVE is None


def test_missing_or_corrupt_policy_is_a_one_line_config_error(tmp_path: Path, monkeypatch) -> None:
    sc = Scenario()
    with pytest.raises(ConfigError, match="policy file not found") as e:
        load_policy(tmp_path / "nope.zip")
    assert "\n" not in str(e.value)
    garbage = tmp_path / "garbage.zip"
    garbage.write_bytes(b"\x00not a zip file\xff" * 10)
    with pytest.raises(ConfigError, match="cannot be loaded") as e:
        RLController(garbage, sc)
    assert "\n" not in str(e.value)
    other = tmp_path / "other.zip"
    with zipfile.ZipFile(other, "w") as z:
        z.writestr("readme.txt", "a zip, but no SB3 model")
    with pytest.raises(ConfigError, match="cannot be loaded") as e:
        load_policy(other)
    assert "\n" not in str(e.value)
    assert DEFAULT_POLICY.is_file()  # a policy ships; without one, the controller says so
    monkeypatch.setattr(controller_mod, "DEFAULT_POLICY", tmp_path / "not_shipped.zip")
    with pytest.raises(ConfigError, match="no trained policy ships") as e:
        RLController(None, sc)
    assert "\n" not in str(e.value)


@pytest.mark.slow
def test_config_errors_name_the_key(tmp_path: Path) -> None:
    cfg = load_train_config(ROOT / "configs" / "train_sac.toml")  # the repository's config is valid
    assert cfg.sac.net_arch == (512, 512) and (cfg.sac.actor_lr, cfg.sac.critic_lr) == (1e-5, 1e-4)
    assert cfg.train.total_steps == 300_000 and cfg.device == "cpu" and cfg.torch_threads == 1
    for data, match in (
        ({"sac": {"batch_sise": 64}}, "sac.batch_sise: unknown key"),
        ({"sac": {"actor_lr": -1}}, "sac.actor_lr"),
        ({"sac": {"ent_coef": "sometimes"}}, "sac.ent_coef"),
        ({"train": {"total_steps": 0}}, "train.total_steps"),
        ({"env": {"episodes": "hand", "p_ipp": 0.5}}, "env.p_ipp: unknown key"),
        ({"env": {"episodes": "hand", "p_ip": 1.5}}, "env.p_ip: must be <= 1 (got 1.5)"),
        ({"env": {"p_ip": 0.5}}, "env.p_ip: a key of episodes = 'hand', not of episodes = 'study'"),
        (
            {"env": {"episodes": "three"}},
            "env.episodes must be one of 'hand', 'study', 'fleet' (got 'three')",
        ),
        ({"env": {"w_fuel": -1.0}}, "env.w_fuel: must be >= 0 (got -1.0)"),
        ({"scenario": "missing.toml"}, "scenario: file not found"),
    ):
        with pytest.raises(ConfigError, match=re.escape(match)) as e:
            parse_train_config(data, source="t.toml", base_dir=tmp_path)
        assert "\n" not in str(e.value)
    with pytest.raises(ConfigError, match="--steps must be >= 1"):
        with_overrides(cfg, steps=0)
    with pytest.raises(ConfigError, match="--seed"):
        with_overrides(cfg, seed=-1)
    assert with_overrides(cfg, steps=10, seed=4).train.total_steps == 10
    with pytest.raises(ConfigError, match="device"):
        resolve_device("tpu")
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="no CUDA GPU"):
            resolve_device("cuda")
    bad = tmp_path / "bad.toml"
    bad.write_text("[sac]\nbatch_size = 0\n")
    p = train_cli(str(bad), "--out", str(tmp_path / "out"))
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1 and "sac.batch_size" in p.stderr
    assert not (tmp_path / "out").exists()
    p = train_cli(str(tmp_path / "nothere.toml"))
    assert p.returncode == 2 and "training config not found" in p.stderr
    p = train_cli(str(ROOT / "configs" / "train_sac.toml"), "--resume", str(tmp_path))
    assert (
        p.returncode == 2 and "no complete checkpoint" in p.stderr and len(p.stderr.strip().splitlines()) == 1
    )
    assert HandEnvConfig().max_episode_steps == 150  # the env's defaults are the config's defaults
    assert load_train_config(ROOT / "configs" / "train_sac.toml").env_config() == HandEnvConfig()
    for f in sorted((ROOT / "configs").glob("*.toml")):  # every shipped training config is valid
        c = load_train_config(f)
        assert isinstance(c.env_config(), (HandEnvConfig, StudyEnvConfig)), f.name
        assert isinstance(c.load_scenario(), Scenario), f.name


@pytest.mark.slow
def test_run_with_the_trained_policy_through_the_cli(trained: Path, tmp_path: Path) -> None:
    """`cavmerge run --controller rl --policy` loads the smoke run's policy and drives CAVs."""
    out = tmp_path / "run"
    p = subprocess.run(
        [sys.executable, "-m", "cavmerge.cli", "run", str(TINY_SCENARIO), "--controller", "rl",
         "--policy", str(trained / "policy.zip"), "--out", str(out), "--steps", "--quiet"],
        capture_output=True, text=True, timeout=600, cwd=tmp_path,
    )  # fmt: skip
    assert p.returncode == 0, p.stderr
    assert "rl seed" in p.stdout
    steps = read_csv(out / "steps.csv")
    cav = [r for r in steps if r["is_cav"] == "1"]
    assert cav and len({r["theta_alpha_rear"] for r in cav}) > 1  # θ changes with the state
    meta = (out / "run.json").read_text()
    assert "policy.zip" in meta


@pytest.mark.slow
def test_plot_draws_the_training_curves_of_a_training_folder(trained: Path, tmp_path: Path) -> None:
    from cavmerge.study.plot import plot_folder

    (png,) = plot_folder(trained, out_dir=tmp_path)
    assert png.name == "training.png" and png.stat().st_size > 10_000
    with png.open("rb") as fh:
        assert fh.read(8) == b"\x89PNG\r\n\x1a\n"


def test_check_prints_the_resolved_config_and_trains_nothing(tmp_path: Path) -> None:
    """``cavmerge train CONFIG --check``: every config of configs/ parses, and the output is
    the resolved config (as the training folder's config.toml holds it, with --seed applied);
    a bad one is one line, exit 2; nothing is written."""
    from cavmerge.io import toml_text

    for f in sorted((ROOT / "configs").glob("*.toml")):
        p = subprocess.run(
            [sys.executable, "-m", "cavmerge.cli", "train", str(f), "--check", "--seed", "4"],
            capture_output=True, text=True, timeout=300, cwd=tmp_path,
        )  # fmt: skip
        assert p.returncode == 0, (f.name, p.stderr)
        cfg = with_overrides(load_train_config(f), seed=4)
        assert p.stdout == toml_text(cfg.resolved(str(cfg.scenario))), f.name
    bad = tmp_path / "bad.toml"
    bad.write_text('[env]\nepisodes = "hand"\nw_fuel = 1.0\n')
    p = subprocess.run(
        [sys.executable, "-m", "cavmerge.cli", "train", str(bad), "--check"],
        capture_output=True, text=True, timeout=300, cwd=tmp_path,
    )  # fmt: skip
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1
    assert "env.w_fuel: a key of episodes = 'study', not of episodes = 'hand'" in p.stderr
    assert sorted(x.name for x in tmp_path.iterdir()) == ["bad.toml"]


def test_checkpoints_off_the_schedule_go_once_a_newer_one_exists(tmp_path: Path) -> None:
    """Fast, with a stand-in model: a Ctrl-C's checkpoint (step 137, off the 50-step
    schedule) stays while it is the newest and goes at the next one, so a resumed run's
    folder holds what an uninterrupted run's does; an orphan replay buffer (killed between
    the two renames) goes too."""
    from cavmerge.rl.callbacks import StepCheckpoints
    from cavmerge.rl.checkpoints import list_checkpoints

    class Model:
        num_timesteps = 0

        def save(self, path) -> None:
            Path(path).write_bytes(b"zip")

        def save_replay_buffer(self, path) -> None:
            Path(path).write_bytes(b"pkl")

    folder = tmp_path / "checkpoints"
    folder.mkdir()
    (folder / "sac_replay_buffer_120_steps.pkl").write_bytes(b"orphan")
    cb, model = StepCheckpoints(50, folder, keep=3), Model()
    for n in (50, 100, 137):
        model.num_timesteps = n
        cb.save(model)
    assert [c.steps for c in list_checkpoints(folder)] == [50, 100, 137]
    assert not (folder / "sac_replay_buffer_120_steps.pkl").exists()
    for n in (150, 200, 250, 300):
        model.num_timesteps = n
        cb.save(model)
    assert sorted(p.name for p in folder.iterdir()) == sorted(
        f"sac_{kind}{n}_steps.{ext}"
        for n in (200, 250, 300)
        for kind, ext in (("", "zip"), ("replay_buffer_", "pkl"))
    )


def test_checkpoints_keep_the_policies_at_the_selection_interval(tmp_path: Path) -> None:
    """``keep_policies_every_steps``: beyond the newest ``keep``, the model zips at multiples
    of it stay (their replay buffers go: not resumable, but selectable); others go whole.
    A value off the checkpoint schedule is refused with the key named."""
    from cavmerge.rl.callbacks import StepCheckpoints
    from cavmerge.rl.checkpoints import list_checkpoints
    from cavmerge.rl.train_config import TrainSettings

    class Model:
        num_timesteps = 0

        def save(self, path) -> None:
            Path(path).write_bytes(b"zip")

        def save_replay_buffer(self, path) -> None:
            Path(path).write_bytes(b"pkl")

    folder = tmp_path / "checkpoints"
    folder.mkdir()
    cb, model = StepCheckpoints(50, folder, keep=2, keep_policies_every=100), Model()
    for n in range(50, 351, 50):
        model.num_timesteps = n
        cb.save(model)
    assert [c.steps for c in list_checkpoints(folder)] == [300, 350]
    zips = sorted(int(p.name.split("_")[1]) for p in folder.glob("sac_*_steps.zip"))
    assert zips == [100, 200, 300, 350]
    with pytest.raises(ValueError, match="keep_policies_every_steps = 75 is not a multiple"):
        TrainSettings(checkpoint_freq_steps=50, keep_policies_every_steps=75)


def test_train_json_names_the_commit_its_invocation_started_from(tmp_path: Path, monkeypatch) -> None:
    """A commit made while a training runs is not the code it ran: every train.json entry of
    an invocation (its "running" ones at the checkpoints and its end's) names the commit
    read when it started (a real, short training of the three-vehicle env)."""
    from cavmerge.rl import train as train_mod

    commits = iter(["commit-at-start"])
    monkeypatch.setattr(train_mod, "git_commit", lambda: next(commits, "commit-made-while-it-ran"))
    seen: list[str] = []
    write = train_mod._write_train_json
    monkeypatch.setattr(
        train_mod,
        "_write_train_json",
        lambda out, entry: (seen.append(entry["git_commit"]), write(out, entry)),
    )
    text = TINY_CONFIG.format(scenario=TINY_SCENARIO.as_posix(), steps=300).replace(
        "checkpoint_freq_steps = 200", "checkpoint_freq_steps = 100"
    )
    res = train_mod.train(parse_train_config(tomllib.loads(text)), tmp_path / "run", quiet=True)
    assert res.steps_end == 300 and len(seen) >= 3  # the checkpoints' entries and the end's
    assert set(seen) == {"commit-at-start"}
    (entry,) = json.loads((tmp_path / "run" / "train.json").read_text())["invocations"]
    assert entry["git_commit"] == "commit-at-start" and entry["status"] == "finished"
