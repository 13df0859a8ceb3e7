"""``[fleet] budget = "runs"``: the time price held to full co-simulation runs in which EVERY
CAV follows the policy (`RunsBudgetCallback`), against the gain schedule on the same runs. A
real (tiny) fleet training: real SUMO, CasADi solves and SB3 updates; the budget's runs are
the study tools' own (`cavmerge.study.evaluation`), recomputed here independently."""

from __future__ import annotations

import csv
import math
import statistics
from pathlib import Path

import numpy as np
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
        {"fuel_price": "budget", "w_fuel": 3.0, "fuel_price_rate": 6.0, "fuel_budget_pct": -1.5,
         "time_budget_pct": 0.1}
    )  # fmt: skip
    out = tmp_path / "run"
    res = train(parse_train_config(cfg), out, quiet=True)
    st = DualRateSAC.load(res.policy, device="cpu").time_budget
    sched = evaluate(TINY, ["scheduled"], seeds, overrides=budget_point(*POINT), workers=1)
    # (each run's travel time held 0.1 % above the schedule's: time_budget_pct)
    want_t = [t * 1.001 for t in sched.travel_time_s_mean]
    assert st["budget_runs"] == pytest.approx(want_t, rel=0, abs=1e-12)
    assert st["budget"] == pytest.approx(statistics.fmean(want_t), rel=1e-12)
    assert st["evaluations"][0][1] == pytest.approx(statistics.fmean(sched.travel_time_s_mean), rel=1e-12)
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


@pytest.mark.parametrize(
    ("fleet", "env"),
    [({"budget": "eval"}, {}), ({}, {"time_price": "fixed"}), ({}, {"episodes": "study"})],
)
def test_a_time_budget_margin_needs_the_runs_budget(fleet, env) -> None:
    cfg = _config(**fleet)
    cfg["env"].update({"time_budget_pct": 0.1, **env})
    with pytest.raises(ConfigError) as exc:
        parse_train_config(cfg)
    assert "env.time_budget_pct = 0.1" in str(exc.value) and "fleet.budget = 'runs'" in str(exc.value)


def test_a_time_budget_margin_outside_its_range_is_refused_by_name() -> None:
    cfg = _config()
    cfg["env"]["time_budget_pct"] = -60.0
    with pytest.raises(ConfigError) as exc:
        parse_train_config(cfg)
    assert "env.time_budget_pct" in str(exc.value) and "-60" in str(exc.value)


def test_a_budget_stat_outside_its_choices_is_refused_by_name() -> None:
    with pytest.raises(ConfigError) as exc:
        parse_train_config(_config(budget_stat="trimmed"))
    assert "fleet.budget_stat" in str(exc.value) and "'trimmed'" in str(exc.value)


def test_a_price_per_level_is_charged_at_each_runs_demand() -> None:
    """A (rate, price) table per demand level (``[fleet] budget_per = "level"``): every
    transition of a run at rate r pays the table's linear interpolation at r (its end values
    outside), in the collector and in the worker processes alike; a snapshot keeps the table."""
    from types import SimpleNamespace

    from cavmerge.config import load_scenario
    from cavmerge.rl.fleet import FleetCollector, ParallelFleet, price_at

    cfg = parse_train_config(_config(rate_vps=[0.2, 0.5]))
    env = cfg.env_config().model_copy(update={"fuel_price": "budget", "w_fuel": 3.0})
    table, fuel_table = [[0.3, 10.0], [0.4, 30.0]], [[0.3, 2.0], [0.4, 6.0]]
    assert price_at(tuple(map(tuple, table)), 0.35) == pytest.approx(20.0) and price_at(5.0, 0.35) == 5.0
    assert price_at(tuple(map(tuple, table)), 0.1) == 10.0 and price_at(tuple(map(tuple, table)), 0.6) == 30.0

    def charged(transitions) -> set:
        rates = set()
        for tr in transitions:
            terms, raw, r = tr.info["reward_terms"], tr.info["reward_raw"], tr.info["rate_vps"]
            w, wf = float(np.interp(r, [0.3, 0.4], [10.0, 30.0])), float(np.interp(r, [0.3, 0.4], [2.0, 6.0]))
            assert terms["time"] == pytest.approx(-w * raw["time"], rel=1e-12, abs=1e-15)
            assert terms["fuel"] == pytest.approx(-wf * raw["fuel"], rel=1e-12, abs=1e-15)
            rates.add(r)
        return rates

    sc = load_scenario(TINY)
    one = FleetCollector(sc, env, envelope=cfg.fleet.envelope(), seed=5)
    try:
        one.set_time_price(table)
        one.set_fuel_price(fuel_table)
        assert len(charged([t for _ in range(400) for t in one.step()])) >= 2  # runs at different rates
        snap = one.snapshot()
        assert snap["time_prices"] == ((0.3, 10.0), (0.4, 30.0)) and snap["fuel_prices"] == (
            (0.3, 2.0),
            (0.4, 6.0),
        )
        with pytest.raises(ValueError, match="increasing rates"):
            one.set_time_price([[0.4, 1.0], [0.3, 2.0]])
    finally:
        one.close()
    fleet = ParallelFleet(sc, env, workers=1, envelope=cfg.fleet.envelope(), seed=5, sim_steps_per_batch=200)
    model = SimpleNamespace(num_timesteps=0, learning_starts=10**9, policy_kwargs={"net_arch": [8, 8]})
    try:
        fleet.set_time_price(table)
        fleet.set_fuel_price(fuel_table)
        assert len(charged([t for _ in range(3) for t in fleet.transitions(model)])) >= 2
    finally:
        fleet.close()


@pytest.mark.slow
def test_a_price_per_level_is_held_by_that_levels_runs(tmp_path: Path, monkeypatch) -> None:
    """``[fleet] budget_per = "level"``: each demand level of the budget points has its own
    time and fuel price, moved by the excess of that level's runs only (here ``stat =
    "mean"``: of their means), and the training's collector is given them as tables;
    recomputed from the runs each check records, the schedule's runs with the study tools."""
    from cavmerge.rl.fleet import FleetCollector

    given: list = []
    set_time = FleetCollector.set_time_price
    monkeypatch.setattr(FleetCollector, "set_time_price", lambda c, w: (given.append(w), set_time(c, w))[1])
    points, seeds = [[0.3, 1.0], [0.4, 1.0]], [1000, 1001]
    cfg = _config(budget_points=points, budget_seeds=seeds, budget_per="level")
    cfg["env"].update({"fuel_price": "budget", "w_fuel": 3.0, "fuel_price_rate": 6.0})
    res = train(parse_train_config(cfg), tmp_path / "run", quiet=True)
    st = DualRateSAC.load(res.policy, device="cpu").time_budget
    sched = [evaluate(TINY, ["scheduled"], seeds, overrides=budget_point(*pt), workers=1) for pt in points]
    assert st["levels"] == [0.3, 0.4]
    assert st["budget_runs"] == pytest.approx(
        [v for d in sched for v in d.travel_time_s_mean], rel=0, abs=1e-12
    )
    prices, fuel_prices = [20.0, 20.0], [3.0, 3.0]
    for (step, m, p, rels, runs, level_p), (_, _, fp, frels, fruns, level_fp) in zip(
        st["evaluations"][1:], st["fuel_evaluations"][1:], strict=True
    ):
        for lv, idx in enumerate(([0, 1], [2, 3])):  # the runs of each level (points, then seeds)
            want = (
                statistics.fmean(runs[i] for i in idx) / statistics.fmean(st["budget_runs"][i] for i in idx)
                - 1
            )
            fwant = statistics.fmean(fruns[i] for i in idx) / statistics.fmean(
                st["fuel_budget_runs"][i] for i in idx
            )
            assert rels[lv] == pytest.approx(want, abs=1e-12) and frels[lv] == pytest.approx(
                fwant - 1, abs=1e-12
            )
            prices[lv] *= math.exp(4.0 * rels[lv])
            fuel_prices[lv] *= math.exp(6.0 * frels[lv])
        assert level_p == pytest.approx(prices, rel=1e-12) and level_fp == pytest.approx(
            fuel_prices, rel=1e-12
        )
        assert p == pytest.approx(statistics.fmean(prices)) and fp == pytest.approx(
            statistics.fmean(fuel_prices)
        )
        assert m == pytest.approx(statistics.fmean(runs)) and step in (200, 400)
    assert st["level_prices"] == pytest.approx(prices) and st["level_fuel_prices"] == pytest.approx(
        fuel_prices
    )
    assert rels[0] != rels[1]  # the levels' runs differ, and so do their prices' moves
    # the collector got each check's levels and prices as a (rate, price) table
    assert given[-1] == [(0.3, pytest.approx(prices[0])), (0.4, pytest.approx(prices[1]))]
