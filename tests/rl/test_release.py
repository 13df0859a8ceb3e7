"""The validation rules of `cavmerge.rl.release` (`choose`, ``cavmerge policy select``), on
hand-made candidate rows: rule 1 (the 1 % window of the travel reference) and rule 2
(``--schedule-tol``: the schedule's own row is the reference); then ``cavmerge policy
select|ship|reach`` on a training folder made of the shipped policy's record, and (slow)
select's real runs on the tiny scenario."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from cavmerge import cli
from cavmerge.errors import ConfigError
from cavmerge.rl.release import RUN_FILES, SCHEDULE, choose, reach_path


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
    with pytest.raises(ConfigError, match="needs the 'scheduled' row"):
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
    with pytest.raises(ConfigError, match=r"different MPC solvers \(fatrop: 1, sqp: 2\)"):
        choose([*sqp, {**row("b", 12.0, 4.0, 12.0), "mpc_solver": "fatrop"}], 12.0, 0.001)


# ------------------------------------------------------------- the CLI: cavmerge policy
SHIPPED = Path(__file__).resolve().parents[2] / "cavmerge" / "policies" / "sac"


def _training_run(tmp_path: Path) -> Path:
    """A training folder made of the shipped policy's record: its run files and checkpoint."""
    run = tmp_path / "train-x"
    (run / "checkpoints").mkdir(parents=True)
    for name in RUN_FILES:
        shutil.copyfile(SHIPPED / name, run / name)
    shutil.copyfile(SHIPPED / "policy.zip", run / "checkpoints" / "sac_15000_steps.zip")
    return run


def test_policy_select_combine_and_ship_write_the_rules_choice(tmp_path: Path, capsys) -> None:
    run = _training_run(tmp_path)
    ckpt = run / "checkpoints" / "sac_15000_steps.zip"
    rows = [{**SCHED, "mpc_solver": "sqp"}, {**row(str(ckpt), 12.005, 4.9, 12.9), "mpc_solver": "sqp"},
            {**row("other.zip", 12.005, 4.95, 12.95), "mpc_solver": "sqp"}]  # fmt: skip
    lines = tmp_path / "rows.jsonl"
    lines.write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert cli.main(["policy", "select", "--combine", str(lines), "--travel-ref", "12.0",
                     "--schedule-tol", "0.001"]) == 0  # fmt: skip
    doc = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert doc["chosen"]["policy"] == str(ckpt) and len(doc["candidates"]) == 3
    out = tmp_path / "shipped"
    args = ["policy", "ship", "--combine", str(lines), "--travel-ref", "12.0", "--schedule-tol", "0.001"]
    assert cli.main([*args, "--into", str(out), "--dry-run"]) == 0
    assert not out.exists()
    assert cli.main([*args, "--into", str(out), "--note", "test"]) == 0
    chosen = json.loads((out / "chosen.json").read_text())
    assert chosen["steps"] == 15000 and chosen["reach"] == 1.0 and chosen["note"] == "test"
    assert chosen["chosen"]["policy"] == str(ckpt) and chosen["mpc_solver"] == "sqp"
    assert (out / "policy.zip").read_bytes() == ckpt.read_bytes()
    for name in (*RUN_FILES, "training.png"):
        assert (out / name).is_file()


def test_policy_reach_writes_a_copy_beside_the_checkpoints(tmp_path: Path, capsys) -> None:
    pytest.importorskip("stable_baselines3")
    run = _training_run(tmp_path)
    ckpt = run / "checkpoints" / "sac_15000_steps.zip"
    assert cli.main(["policy", "reach", str(ckpt), "--reach", "0.5", "--fields", "c_v"]) == 0
    copy = run / "reach" / "sac_15000_steps_reach0.50_c_v.zip"
    assert capsys.readouterr().out.split() == [str(copy)] and copy.is_file()
    assert reach_path(ckpt, 0.2) == run / "reach" / "sac_15000_steps_reach0.20.zip"


def test_policy_commands_refuse_bad_input_in_one_line(tmp_path: Path, capsys) -> None:
    bad = tmp_path / "policy.zip"
    bad.write_bytes(b"")
    assert cli.main(["policy", "reach", str(bad), "--reach", "0.5"]) == 2
    assert cli.main(["policy", "select", "--extra", "p.zip", "--seeds", "3"]) == 2
    assert cli.main(["policy", "ship", "--combine", str(tmp_path / "none.jsonl"), "--travel-ref", "12"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and "Traceback" not in "".join(err)
    assert "checkpoints/sac_<N>_steps.zip" in err[0]
    assert "test seeds 0-9" in err[1] and "cannot read" in err[2]


@pytest.mark.slow
def test_policy_select_runs_the_candidates_on_the_scenario(capsys) -> None:
    """Real runs: the shipped policy and the schedule on the tiny scenario, one seed."""
    pytest.importorskip("stable_baselines3")
    args = ["policy", "select", "--extra", str(SHIPPED / "policy.zip"), "--scenario", "tiny", "--seeds", "100",
            "--workers", "2", "--travel-ref", "30", "--schedule-tol", "0.5"]  # fmt: skip
    assert cli.main(args) == 0
    lines = [json.loads(x) for x in capsys.readouterr().out.strip().splitlines()]
    assert [c["policy"] for c in lines[:2]] == [str(SHIPPED / "policy.zip"), SCHEDULE]
    assert lines[-1]["seeds"] == [100] and len(lines[-1]["candidates"]) == 2
    for c in lines[:2]:
        assert c["breaches"] == 0 and c["collisions"] == 0 and c["travel_time_s_mean"] > 0


def test_policy_average_writes_the_mean_of_consecutive_checkpoints_beside_them(
    tmp_path: Path, capsys
) -> None:
    """``cavmerge policy average``: every network tensor the mean of the checkpoints'; it runs
    as the ``rl`` controller and ships as its run's (chosen.json says how many it averages)."""
    pytest.importorskip("stable_baselines3")
    import torch

    from cavmerge.config import load_scenario
    from cavmerge.controllers import VehicleView
    from cavmerge.rl.controller import RLController
    from cavmerge.rl.release import envelope_shipping_record
    from cavmerge.rl.sac import DualRateSAC

    run = _training_run(tmp_path)
    first = run / "checkpoints" / "sac_15000_steps.zip"
    model = DualRateSAC.load(first, device="cpu")
    moved = {k: v + 0.01 * (i + 1) if v.is_floating_point() else v
             for i, (k, v) in enumerate(model.policy.state_dict().items())}  # fmt: skip
    model.policy.load_state_dict(moved)
    model.save(run / "checkpoints" / "sac_20000_steps.zip")
    assert cli.main(["policy", "average", str(run / "checkpoints" / "sac_20000_steps.zip"), str(first)]) == 0
    avg = run / "average" / "sac_20000_steps_avg2.zip"
    assert capsys.readouterr().out.split() == [str(avg)]
    got = DualRateSAC.load(avg, device="cpu")
    base = DualRateSAC.load(first, device="cpu").policy.state_dict()
    for k, v in got.policy.state_dict().items():
        want = (base[k] + moved[k]) / 2 if v.is_floating_point() else moved[k]
        assert torch.allclose(v, want, rtol=0, atol=1e-7), k
    assert got.averaged_from == [str(first), str(run / "checkpoints" / "sac_20000_steps.zip")]
    sc = load_scenario(Path(__file__).resolve().parents[2] / "scenarios" / "tiny.toml")
    x0 = [104.0, 5.4, 3.24, 12.0]
    view = VehicleView("a", "main", torch.tensor(x0).numpy(), torch.zeros(2).numpy(), None, None, None, 0.0)
    assert len(RLController(avg, sc).thetas([view])) == 1
    verdict = {"ships": True, "chosen": "a", "candidates": [{"label": "a"}], "reason": "test"}
    _, folder, doc = envelope_shipping_record(verdict, {"a": avg}, tmp_path, [100], "rule")
    assert folder == run and doc["steps"] == 20000 and doc["averaged"] == 2 and doc["reach"] == 1.0
    # one checkpoint, two runs, or unequal spacing: refused in one line
    other = _training_run(tmp_path / "other")
    shutil.copyfile(first, run / "checkpoints" / "sac_30000_steps.zip")
    for bad in ([first], [first, other / "checkpoints" / "sac_15000_steps.zip"],
                [first, run / "checkpoints" / "sac_20000_steps.zip", run / "checkpoints" / "sac_30000_steps.zip"],
                [first, avg]):  # fmt: skip
        assert cli.main(["policy", "average", *map(str, bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 4 and all("average" in e or "checkpoints/sac_<N>_steps.zip" in e for e in err), err
