"""``[fleet] budget = "runs"``: the time price held to full co-simulation runs in which EVERY
CAV follows the policy (`RunsBudgetCallback`), against the gain schedule on the same runs. A
real (tiny) fleet training: real SUMO, CasADi solves and SB3 updates; the budget's runs are
the study tools' own (`cavmerge.study.evaluation`), recomputed here independently."""

from __future__ import annotations

import csv
import math
import statistics
from pathlib import Path

import pytest

pytest.importorskip("stable_baselines3")

from cavmerge.errors import ConfigError
from cavmerge.rl.callbacks import budget_point
from cavmerge.rl.sac import DualRateSAC
from cavmerge.rl.train import train
from cavmerge.rl.train_config import parse_train_config
from cavmerge.study.evaluation import evaluate

ROOT = Path(__file__).resolve().parents[2]
TINY = ROOT / "scenarios" / "tiny.toml"
POINT = (0.3, 1.0)
SEED = 1000


def _config(**fleet) -> dict:
    return {
        "name": "runs-budget", "scenario": str(TINY), "seed": 3,
        "train": {"total_steps": 400, "eval_freq_steps": 200, "eval_episodes": 1,
                  "checkpoint_freq_steps": 200, "progress_bar": False},
        "sac": {"net_arch": [16, 16], "batch_size": 16, "buffer_size": 2000, "learning_starts": 100,
                "train_freq_steps": 4, "actor_delay_updates": 0},
        "fleet": {"rate_vps": [0.3, 0.4], "cav_share": [1.0, 1.0], "budget": "runs",
                  "budget_points": [list(POINT)], "budget_seeds": [SEED], **fleet},
        "env": {"episodes": "fleet", "time_price": "budget", "w_time": 20.0, "time_price_rate": 4.0},
    }  # fmt: skip


@pytest.mark.parametrize(
    ("key", "value", "words"),
    [("budget_seeds", [1000, 101], "[101] are validation"), ("budget_seeds", [3], "[3] are validation"),
     ("budget_points", [[0.3, 1.5]], "each point must be"), ("budget", "eval_env", "budget")],
)  # fmt: skip
def test_bad_budget_settings_name_the_key_and_value(key, value, words) -> None:
    with pytest.raises(ConfigError) as exc:
        parse_train_config(_config(**{key: value}))
    assert f"fleet.{key}" in str(exc.value) and words in str(exc.value)


@pytest.mark.parametrize(
    ("fleet", "env", "words"),
    [({"budget": "eval"}, {}, "fleet.budget = 'runs'"),
     ({}, {"time_price": "fixed"}, "env.time_price = 'budget'"),
     ({}, {"w_fuel": 0.0}, "env.w_fuel")],
)  # fmt: skip
def test_a_fuel_price_needs_the_runs_budget(fleet, env, words) -> None:
    cfg = _config(**fleet)
    cfg["env"].update({"fuel_price": "budget", **env})
    with pytest.raises(ConfigError) as exc:
        parse_train_config(cfg)
    assert "env.fuel_price" in str(exc.value) and words in str(exc.value)


def _fuel_weight_seen(transitions, price: float) -> None:
    """Every transition's fuel term is minus ``price`` times its fuel [mL] (the reward's own
    weights), and the terms still sum to the reward."""
    assert transitions
    for tr in transitions:
        terms, raw = tr.info["reward_terms"], tr.info["reward_raw"]
        assert terms["fuel"] == pytest.approx(-price * raw["fuel"], rel=1e-12)
        assert sum(terms.values()) == pytest.approx(tr.reward, rel=1e-12, abs=1e-12)


def test_the_fuel_price_set_is_the_one_every_collector_charges() -> None:
    from types import SimpleNamespace

    from cavmerge.config import load_scenario
    from cavmerge.rl.fleet import FleetCollector, ParallelFleet

    cfg = parse_train_config(_config())
    env = cfg.env_config().model_copy(update={"fuel_price": "budget", "w_fuel": 3.0})
    sc = load_scenario(TINY)
    one = FleetCollector(sc, env, envelope=cfg.fleet.envelope(), seed=5)
    try:
        _fuel_weight_seen([t for _ in range(40) for t in one.step()], 3.0)
        one.set_fuel_price(7.5)
        _fuel_weight_seen([t for _ in range(40) for t in one.step()], 7.5)
        assert one.snapshot()["fuel_price"] == 7.5
        with pytest.raises(ValueError, match="fuel price"):
            one.set_fuel_price(float("nan"))
    finally:
        one.close()
    # the worker processes get the price with each command
    fleet = ParallelFleet(sc, env, workers=1, envelope=cfg.fleet.envelope(), seed=5, sim_steps_per_batch=40)
    model = SimpleNamespace(num_timesteps=0, learning_starts=10**9, policy_kwargs={"net_arch": [8, 8]})
    try:
        fleet.set_fuel_price(7.5)
        _fuel_weight_seen(fleet.transitions(model), 7.5)
        state = fleet.exact_state()  # (what a resume continues from: the price, and the worker's)
        assert state["fuel_price"] == 7.5 and state["snapshots"][0][0]["fuel_price"] == 7.5
    finally:
        fleet.close()


@pytest.mark.slow
def test_the_fuel_price_is_held_to_the_same_runs(tmp_path: Path) -> None:
    cfg = _config()
    cfg["env"].update(
        {"fuel_price": "budget", "w_fuel": 3.0, "fuel_price_rate": 6.0, "fuel_budget_pct": -1.5}
    )
    res = train(parse_train_config(cfg), tmp_path / "run", quiet=True)
    st = DualRateSAC.load(res.policy, device="cpu").time_budget
    # the fuel budget: the gain schedule's mean fuel over the budget's runs, recomputed here
    want = evaluate(TINY, ["scheduled"], [SEED], overrides=budget_point(*POINT), workers=1)
    # (held 1.5 % below it: fuel_budget_pct)
    schedule = float(want.fuel_ml_mean.mean())
    assert st["fuel_budget"] == pytest.approx(schedule * 0.985, rel=0, abs=1e-12)
    evals = st["fuel_evaluations"]
    assert [e[0] for e in evals] == [0, 200, 400] and evals[0][1:] == [
        pytest.approx(schedule, abs=1e-12),
        3.0,
    ]
    price = 3.0
    for _, f, p in evals[1:]:
        price *= math.exp(6.0 * (f - st["fuel_budget"]) / st["fuel_budget"])
        assert p == pytest.approx(price, rel=1e-12) and f > 0
    assert st["fuel_price"] == pytest.approx(price, rel=1e-12)
    # the time price is held beside it as before (one evaluation per check)
    assert [e[0] for e in st["evaluations"]] == [0, 200, 400]
    with (tmp_path / "run" / "progress.csv").open(newline="") as fh:
        logged = [float(r["train/fuel_eval"]) for r in csv.DictReader(fh) if r.get("train/fuel_eval")]
    assert logged and logged == pytest.approx([e[1] for e in evals[1 : 1 + len(logged)]])


@pytest.mark.slow
def test_the_price_is_held_to_runs_with_every_cav_on_the_policy(tmp_path: Path) -> None:
    out = tmp_path / "run"
    res = train(parse_train_config(_config()), out, quiet=True)
    assert res.steps_end == 400 and not res.interrupted
    model = DualRateSAC.load(res.policy, device="cpu")
    st = model.time_budget
    # the budget: the gain schedule's mean travel time over the budget's runs, recomputed here
    want = evaluate(TINY, ["scheduled"], [SEED], overrides=budget_point(*POINT), workers=1)
    assert st["budget"] == pytest.approx(float(want.travel_time_s_mean.mean()), rel=0, abs=1e-12)
    # one evaluation at the start (the schedule) and one every 200 transitions, each moving the
    # price by exp(rate * relative excess) from the one before
    evals = st["evaluations"]
    assert [e[0] for e in evals] == [0, 200, 400]
    price = 20.0
    for _, m, p in evals[1:]:
        price *= math.exp(4.0 * (m - st["budget"]) / st["budget"])
        assert p == pytest.approx(price, rel=1e-12)
        assert m > 0
    assert st["price"] == pytest.approx(price, rel=1e-12)
    with (out / "progress.csv").open(newline="") as fh:
        logged = [r for r in csv.DictReader(fh) if r.get("train/time_lost_eval")]
    # (logged at SB3's next dump: the last evaluation's comes after the last one)
    got = [float(r["train/time_lost_eval"]) for r in logged]
    assert got and got == pytest.approx([e[1] for e in evals[1 : 1 + len(got)]])
    # the policy file of each evaluation is a temporary: nothing of it is left
    assert not list(out.glob(".budget*")) and not list(out.glob("*.tmp*"))


@pytest.fixture(autouse=True, scope="module")
def _torch_cache_in_scratch():
    """torch's compile cache (made with the first optimiser: the model loaded above) in a scratch
    folder, as training's, so that nothing is left in the temp dir."""
    from cavmerge.rl.train import torch_cache_scratch

    with torch_cache_scratch():
        yield


@pytest.mark.slow
def test_a_paired_median_budget_holds_the_median_run_to_the_schedules_same_run(tmp_path: Path) -> None:
    """``[fleet] budget_stat = "paired_median"``: each check moves the prices by the median
    over the budget's runs of the policy's over the schedule's on the same run, less 1; the
    schedule's runs and the policy's at a check are recomputed here (the policy's from the
    checkpoint written at that step)."""
    from cavmerge.rl.callbacks import PolicyFile

    seeds = [1000, 1001, 1002]
    cfg = _config(budget_seeds=seeds, budget_stat="paired_median")
    cfg["env"].update(
        {"fuel_price": "budget", "w_fuel": 3.0, "fuel_price_rate": 6.0, "fuel_budget_pct": -1.5}
    )
    out = tmp_path / "run"
    res = train(parse_train_config(cfg), out, quiet=True)
    st = DualRateSAC.load(res.policy, device="cpu").time_budget
    sched = evaluate(TINY, ["scheduled"], seeds, overrides=budget_point(*POINT), workers=1)
    assert st["budget_runs"] == pytest.approx(list(sched.travel_time_s_mean), rel=0, abs=1e-12)
    assert st["fuel_budget_runs"] == pytest.approx([f * 0.985 for f in sched.fuel_ml_mean], rel=0, abs=1e-12)
    (ckpt,) = [c for c in (out / "checkpoints").glob("sac_200_steps.zip")]
    policy = evaluate(
        TINY, {"budget": PolicyFile(str(ckpt))}, seeds, overrides=budget_point(*POINT), workers=1
    )
    price, fuel_price = 20.0, 3.0
    for i, (step, m, p, rel, runs) in enumerate(st["evaluations"][1:]):
        want = statistics.median(r / b for r, b in zip(runs, st["budget_runs"], strict=True)) - 1
        assert rel == pytest.approx(want, rel=0, abs=1e-12) and m == pytest.approx(statistics.fmean(runs))
        price *= math.exp(4.0 * rel)
        assert p == pytest.approx(price, rel=1e-12)
        step_f, _, fp, frel, fruns = st["fuel_evaluations"][1 + i]
        want_f = statistics.median(f / b for f, b in zip(fruns, st["fuel_budget_runs"], strict=True)) - 1
        assert step_f == step and frel == pytest.approx(want_f, rel=0, abs=1e-12)
        fuel_price *= math.exp(6.0 * frel)
        assert fp == pytest.approx(fuel_price, rel=1e-12)
        if step == 200:  # the policy's runs at this check, as the study tools give them
            assert runs == pytest.approx(list(policy.travel_time_s_mean), rel=0, abs=1e-12)
            assert fruns == pytest.approx(list(policy.fuel_ml_mean), rel=0, abs=1e-12)
    assert [e[0] for e in st["evaluations"]] == [0, 200, 400]
    assert st["price"] == pytest.approx(price, rel=1e-12) and st["fuel_price"] == pytest.approx(fuel_price)


def test_a_budget_stat_outside_its_choices_is_refused_by_name() -> None:
    with pytest.raises(ConfigError) as exc:
        parse_train_config(_config(budget_stat="trimmed"))
    assert "fleet.budget_stat" in str(exc.value) and "'trimmed'" in str(exc.value)
