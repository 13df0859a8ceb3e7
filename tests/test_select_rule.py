"""The validation rules of benchmarks/select_policy.py (`choose`), on hand-made candidate
rows: rule 1 (the 1 % window of the travel reference) and rule 2 (``--schedule-tol``: the
schedule's own row is the reference). Pure; runs nothing."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

from select_policy import SCHEDULE, choose


def row(policy: str, travel: float, half_u2: float, fuel: float, inf: float = 0.0, breaches: int = 0) -> dict:
    return {
        "policy": policy,
        "infeasible_total": inf,
        "breaches": breaches,
        "collisions": 0,
        "travel_time_s_mean": travel,
        "half_u2_mean": half_u2,
        "fuel_ml_mean": fuel,
    }


SCHED = row(SCHEDULE, 12.00, 5.00, 13.00)


def test_rule_2_takes_the_smoothest_candidate_inside_the_schedules_window() -> None:
    cands = [
        SCHED,
        row("ok", 12.011, 4.95, 12.98),  # +0.09 %: inside 0.1 %
        row("better", 12.0115, 4.90, 12.97),  # the lowest ½u² + fuel inside
        row("slow", 12.013, 4.00, 12.00),  # +0.108 %: outside
        row("breach", 12.00, 4.00, 12.00, breaches=1),
        row("infeasible", 12.00, 4.00, 12.00, inf=0.1),  # more than the schedule's 0
        row("rough", 12.00, 5.00, 12.50),  # ½u² not below the schedule's
        row("thirsty", 12.00, 4.50, 13.00),  # fuel not below the schedule's
    ]
    assert choose(cands, 11.95, 0.001)["policy"] == "better"
    assert choose([c for c in cands if c["policy"] != "better"], 11.95, 0.001)["policy"] == "ok"
    # the 1 % window of the travel reference still binds: 1.01 * 11.88 = 11.9988 s
    assert choose(cands, 11.88, 0.001) is None
    assert choose([SCHED, row("slow", 12.013, 4.0, 12.0)], 11.95, 0.001) is None
    assert choose([SCHED, row("slow", 12.013, 4.0, 12.0)], 11.95, 0.002)["policy"] == "slow"


def test_rule_2_needs_the_schedules_row_and_rule_1_is_unchanged() -> None:
    with pytest.raises(SystemExit, match="needs the 'scheduled' row"):
        choose([row("a", 12.0, 5.0, 13.0)], 11.95, 0.001)
    cands = [row("fast", 12.0, 6.0, 14.0), row("smooth", 12.1, 4.0, 12.0), row("slower", 12.2, 3.0, 11.0)]
    assert choose(cands, 12.0)["policy"] == "smooth"  # lowest ½u² + fuel within 1 % of 12.0
    assert choose(cands, None)["policy"] == "fast"  # no reference: the fastest


def test_rows_of_different_mpc_solvers_are_not_chosen_among_together() -> None:
    """The solvers differ systematically by about as much as the near-ties the rule decides
    (docs/results.md): a --combine of rows from both is refused; rows that do not say
    (measured before the field existed) go with either."""
    sqp = [{**SCHED, "mpc_solver": "sqp"}, {**row("a", 12.001, 4.9, 12.9), "mpc_solver": "sqp"}]
    assert choose(sqp, 12.0, 0.001)["policy"] == "a"
    assert choose([*sqp, row("old", 12.0, 4.0, 12.0)], 12.0, 0.001)["policy"] == "old"
    with pytest.raises(SystemExit, match=r"different MPC solvers \(fatrop: 1, sqp: 2\)"):
        choose([*sqp, {**row("b", 12.0, 4.0, 12.0), "mpc_solver": "fatrop"}], 12.0, 0.001)
