"""The policy that ships inside the package (cavmerge/policies/sac/): present, loadable,
stored with the config that trained it and its curves, and used by `run --controller rl`
when no ``--policy`` is given."""

from __future__ import annotations

import csv
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("stable_baselines3")

from cavmerge.config import load_scenario
from cavmerge.control.theta import Theta
from cavmerge.rl.controller import DEFAULT_POLICY, load_policy
from cavmerge.rl.train_config import load_train_config, parse_train_config

ROOT = Path(__file__).resolve().parents[2]
SHIPPED = DEFAULT_POLICY.parent


def test_the_shipped_policy_loads_and_sits_with_its_config_curves_and_wall_time() -> None:
    trained = load_policy(DEFAULT_POLICY)
    assert trained.policy.action_space.shape == (Theta.size(),)
    for name in ("config.toml", "scenario.toml", "progress.csv", "training.png", "train.json", "command.txt"):
        assert (SHIPPED / name).is_file(), name
    # the stored config is the repository's training config that chosen.json names (paths
    # aside), with the seed of the run's command line
    chosen = json.loads((SHIPPED / "chosen.json").read_text())
    stored = load_train_config(SHIPPED / "config.toml")
    repo = load_train_config(ROOT / chosen["config"])
    assert stored.sac == repo.sac and stored.env_config() == repo.env_config()
    assert stored.seed == (repo.seed if chosen["seed"] is None else chosen["seed"])
    assert chosen["config"] in (SHIPPED / "command.txt").read_text()
    assert stored.train.total_steps == repo.train.total_steps
    # the training defaults are run r2's design (configs/train_sac_residual_r2.toml, the short
    # study-env run shipped until 2026-12-24); the shipped policy's run sets its own keys
    empty = parse_train_config({"scenario": str(ROOT / "scenarios" / "paper.toml")})
    r2 = load_train_config(ROOT / "configs" / "train_sac_residual_r2.toml")
    assert empty.sac == r2.sac and empty.env == r2.env
    assert empty.train.model_copy(update={"progress_bar": False}) == r2.train
    # trained over the envelope with every CAV an agent (the fleet collector), as a residual on
    # the gain schedule, and the policy file carries that map for `--controller rl`
    env = stored.env_config()
    assert env.episodes == "fleet" and stored.fleet is not None
    assert stored.fleet.rate_vps == (0.1, 0.6) and stored.fleet.cav_share == (0.3, 1.0)
    assert env.action_map == "residual" and trained.action_map == "residual"
    assert trained.residual_base == env.residual_base == "scheduled"
    # trained under the default scenario (the sqp MPC path), which the fleet draws points around
    assert stored.load_scenario().mpc == load_scenario(ROOT / "scenarios" / "paper.toml").mpc
    # the run went to its 10^6 transitions; its last invocation's wall time is recorded (the
    # earlier ones were stopped by kills, docs/results.md); the shipped model is the checkpoint
    # the envelope rule chose on validation seeds (its step count in chosen.json)
    info = json.loads((SHIPPED / "train.json").read_text())
    assert info["steps"] == repo.train.total_steps == 1_000_000
    # its wall time is every invocation's, the killed ones too (9960 s for this run, 6278 s of it
    # an invocation paused by SIGSTOP through benchmarks until a session's end killed it); the
    # invocation that ran to the end kept a pace that makes 10^6 transitions in <= 2 h
    invocations = info["invocations"]
    assert info["wall_s_total"] == pytest.approx(sum(i["wall_s"] for i in invocations), abs=0.01)
    finished = [i for i in invocations if i.get("status") == "finished"]
    assert finished and all(i["steps_per_s"] >= 1_000_000 / (2 * 3600) for i in finished)
    assert chosen["seeds"] and set(chosen["seeds"]) <= set(range(100, 110))  # validation seeds only
    assert 0 < chosen["steps"] <= info["steps"]
    steps = [re.search(r"sac_(\d+)_steps", c["policy"]) for c in chosen["candidates"]]
    assert chosen["steps"] in [int(m.group(1)) for m in steps if m]
    assert re.search(rf"sac_{chosen['steps']}_steps", chosen["chosen"]["policy"])
    # the reach it was chosen with is the one the shipped file runs (1: as trained)
    assert trained.residual_reach == chosen.get("reach", 1.0)
    if chosen.get("fields"):  # a copy that moves only some of its trained fields
        assert list(trained.residual_fields) == chosen["fields"]
    else:
        assert list(trained.residual_fields) == list(env.residual_fields)
    with (SHIPPED / "progress.csv").open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert int(rows[-1]["time/total_timesteps"]) >= 0.95 * repo.train.total_steps


def test_run_with_the_rl_controller_uses_the_shipped_policy(tmp_path: Path) -> None:
    out = tmp_path / "run"
    p = subprocess.run(
        [sys.executable, "-m", "cavmerge.cli", "run", str(ROOT / "scenarios" / "tiny.toml"),
         "--controller", "rl", "--out", str(out), "--steps", "--quiet"],
        capture_output=True, text=True, timeout=600, cwd=tmp_path,
    )  # fmt: skip
    assert p.returncode == 0, p.stderr
    meta = json.loads((out / "run.json").read_text())
    assert str(DEFAULT_POLICY) in json.dumps(meta)
    with (out / "steps.csv").open(newline="") as fh:
        cav = [r for r in csv.DictReader(fh) if r["is_cav"] == "1"]
    # θ changes from step to step (a state-dependent policy, not one preset)
    assert cav and len({tuple(v for k, v in r.items() if k.startswith("theta_")) for r in cav}) > 1
