"""`cavmerge.study.evaluation.evaluate`: the runs of a scenario for controllers x seeds in the worker
pool give the very rows `run_scenario` gives in this process (timing columns aside), for a
registry name, a factory and a factory's `Setup`; bad controllers and a failed run are said.
Real SUMO and CasADi on the tiny scenario."""

from __future__ import annotations

import math
from functools import partial
from pathlib import Path

import pytest

from cavmerge.config import load_scenario
from cavmerge.controllers import ScheduledController
from cavmerge.errors import ConfigError
from cavmerge.run.experiment import run_scenario
from cavmerge.run.metrics import SUMMARY_COLUMNS
from cavmerge.study.evaluation import Case, EvaluationError, Setup, evaluate, evaluate_cases, pool_map
from cavmerge.study.sweep import TIMING_COLUMNS

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "scenarios" / "tiny.toml"
SMALL = {"demand.n_vehicles": 3}  # three CAVs: a few seconds a run


def _same(a: object, b: object) -> bool:
    return (isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b)) or a == b


class CountingSchedule:
    """A factory returning a `Setup`: the schedule, and a column counting its θ calls."""

    name = "counting"

    def __call__(self, sc):
        ctrl = ScheduledController(sc)
        calls = {"n": 0}
        inner = ctrl.thetas

        def thetas(views):
            calls["n"] += 1
            return inner(views)

        ctrl.thetas = thetas
        return Setup(ctrl, columns=lambda: {"theta_calls": calls["n"]})


def test_evaluate_in_the_pool_gives_run_scenarios_rows(tmp_path: Path) -> None:
    specs = {"mc": "moderately-conservative", "sched": partial(ScheduledController, factor=2.0)}
    df = evaluate(TINY, specs, [1, 4], overrides=SMALL, workers=2)
    assert list(df["controller"]) == ["mc", "mc", "sched", "sched"]
    assert list(df["seed"]) == [1, 4, 1, 4]
    assert set(SUMMARY_COLUMNS) <= set(df.columns)
    sc = load_scenario(TINY, SMALL)
    # two of the four against runs in this process: (mc, seed 1) and (sched, seed 4)
    for i, ctrl, seed in [(0, "moderately-conservative", 1), (3, ScheduledController(sc, factor=2.0), 4)]:
        row = df.iloc[i].to_dict()
        ref = run_scenario(sc, ctrl, seed, tmp_path / f"run{i}").summary
        for k in SUMMARY_COLUMNS:
            if k not in TIMING_COLUMNS and k != "controller":
                assert _same(row[k], ref[k]), (k, row[k], ref[k])
        assert row["n_vehicles"] == 3


def test_a_setup_adds_columns_and_runs_in_this_process_with_zero_workers() -> None:
    df = evaluate(TINY, [CountingSchedule()], [2], overrides=SMALL, workers=0)
    assert list(df["controller"]) == ["counting"]
    assert df["theta_calls"].iloc[0] > 10  # one call per step with a CAV in the zone
    assert df["breaches"].iloc[0] == 0


def test_bad_controllers_and_a_failed_run_are_said() -> None:
    with pytest.raises(ConfigError, match="no-such"):
        evaluate(TINY, ["no-such"], [1], workers=0)
    with pytest.raises(TypeError, match="has no name"):
        evaluate(TINY, [partial(ScheduledController, factor=2.0)], [1], workers=0)
    with pytest.raises(ValueError, match="given twice"):
        evaluate(TINY, ["aggressive", "aggressive"], [1], workers=0)
    with pytest.raises(
        EvaluationError, match=r"aggressive seed -1 \(run 0\) failed: ConfigError: --seed must be"
    ):
        evaluate(TINY, ["aggressive"], [-1], overrides=SMALL, workers=1)


def _square(x: int) -> int:
    return x * x


def test_pool_map_keeps_the_jobs_order() -> None:
    assert pool_map(_square, list(range(7)), workers=2) == [x * x for x in range(7)]


def test_evaluate_cases_runs_a_grid_of_scenarios_in_one_call() -> None:
    cases = [
        Case("aggressive", 1, TINY, SMALL, columns={"rate": 0.4}),
        Case(
            "aggressive",
            1,
            TINY,
            {**SMALL, "demand.rate_main_vps": 0.1},
            label="slow main",
            columns={"rate": 0.1},
        ),
    ]
    df = evaluate_cases(cases, workers=0)
    assert list(df["controller"]) == ["aggressive", "slow main"] and list(df["rate"]) == [0.4, 0.1]
    assert list(df["n_vehicles"]) == [3, 3]
    # the first case is `evaluate`'s run of the same scenario
    again = evaluate(TINY, ["aggressive"], [1], overrides=SMALL, workers=0).iloc[0]
    for k in SUMMARY_COLUMNS:
        if k not in TIMING_COLUMNS:
            assert _same(df.iloc[0][k], again[k]), k


def test_check_stops_the_runs_in_flight_and_leaves_no_worker() -> None:
    """``check`` raising (training's deferred Ctrl-C) stops the pool at once: its workers are
    killed, the exception raised, no run finished."""
    import multiprocessing

    calls = []

    def check() -> None:
        calls.append(1)
        if len(calls) >= 2:
            raise KeyboardInterrupt

    before = set(multiprocessing.active_children())
    rows = []
    with pytest.raises(KeyboardInterrupt):
        evaluate(TINY, ["aggressive"], [1, 2], workers=2, on_row=rows.append, check=check)
    assert rows == [] and set(multiprocessing.active_children()) <= before


def test_the_shipped_policy_is_a_controller_name_of_evaluate_in_a_fresh_process() -> None:
    """``evaluate(..., ["rl"])`` from the Python API alone (no CLI, no sweep imported first):
    importing the evaluation module registers controller ``rl`` (cavmerge.rl)."""
    import subprocess
    import sys

    code = "from cavmerge.study import evaluation\nfrom cavmerge import controllers\nprint('rl' in controllers.names())"
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0 and p.stdout.split() == ["True"], p.stderr[-1000:]
