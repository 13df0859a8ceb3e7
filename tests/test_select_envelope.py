"""studies/select_envelope.py: the envelope policy rule fixed in docs/results.md (issue 27),
on small made-up study tables (a fast unit test of the rule's logic; the study's own tables
come from real runs in tests/test_headroom.py)."""

import json
import re
import subprocess
import sys
from pathlib import Path

import pandas as pd

from tests.scripts import load_script

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "studies" / "select_envelope.py"


SEL = load_script(SCRIPT, "select_envelope_study")
SCHED = "schedule g=0.5 cv=1"


def _runs(spec: str, infeasible=(0, 0), breaches=(0, 0)) -> list[dict]:
    return [
        {"spec": spec, "rate_vps": r, "cav_share": 1.0, "seed": 100, "infeasible_total": i,
         "breaches": b, "collisions": 0}
        for r, i, b in zip((0.1, 0.2), infeasible, breaches, strict=True)
    ]  # fmt: skip


def _front(spec: str, gaps) -> list[dict]:
    rows = [
        {"rate_vps": f"{r:g}", "spec": spec, "front_gap_pct": g}
        for r, g in zip((0.1, 0.2), gaps, strict=True)
    ]
    rows.append({"rate_vps": "envelope", "spec": spec, "front_gap_pct": float("nan"),
                 "travel_time_s_mean": 12.0, "half_u2_mean": 5.0, "fuel_ml_mean": 12.5})  # fmt: skip
    return rows


def _study(**cands):
    runs = _runs(SCHED, infeasible=(1, 1))
    front = []
    for label, (gaps, infeasible, breaches) in cands.items():
        runs += _runs(label, infeasible, breaches)
        front += _front(label, gaps)
    return pd.DataFrame(runs), pd.DataFrame(front)


def test_the_lowest_eligible_mean_gap_is_chosen_and_ships_only_below_zero_and_the_shipped():
    nan = float("nan")
    runs, front = _study(
        a=((-9.0, -9.0), (0, 0), (1, 0)),  # the lowest gap, but a breach: not eligible
        b=((-6.0, -2.0), (2, 1), (0, 0)),  # more infeasible steps (3) than the schedule (2)
        c=((-20.0, nan), (0, 0), (0, 0)),  # no gap at 0.2: outside that level's front
        d=((-3.0, -1.0), (1, 1), (0, 0)),  # eligible: mean -2.0
        e=((-1.0, 0.0), (0, 0), (0, 0)),  # eligible: mean -0.5
        rl=((1.0, 2.0), (0, 0), (0, 0)),
    )
    v = SEL.select(runs, front, ["a", "b", "c", "d", "e"])
    rows = {r["label"]: r for r in v["candidates"]}
    assert [lbl for lbl, r in rows.items() if r["eligible"]] == ["d", "e"]
    assert (
        "1 breaches" in rows["a"]["why_not"]
        and "3 infeasible steps > the schedule's 2" in rows["b"]["why_not"]
    )
    assert "no gap at 0.2" in rows["c"]["why_not"] and rows["c"]["gap_pct_mean_over_levels"] is None
    assert v["chosen"] == "d" and rows["d"]["gap_pct_mean_over_levels"] == -2.0 and v["ships"]
    # not below the shipped policy's gap: stays
    runs, front = _study(d=((-3.0, -1.0), (0, 0), (0, 0)), rl=((-5.0, -5.0), (0, 0), (0, 0)))
    v = SEL.select(runs, front, ["d"])
    assert v["chosen"] == "d" and not v["ships"] and "not below the shipped policy's -5.00" in v["reason"]
    # below the shipped one but not below 0: stays
    runs, front = _study(d=((1.0, 1.0), (0, 0), (0, 0)), rl=((3.0, 3.0), (0, 0), (0, 0)))
    v = SEL.select(runs, front, ["d"])
    assert not v["ships"] and "is not below 0" in v["reason"]


def test_the_command_prints_the_table_and_refuses_a_folder_without_the_labels(tmp_path: Path):
    runs, front = _study(d=((-3.0, -1.0), (0, 0), (0, 0)), rl=((1.0, 1.0), (0, 0), (0, 0)))
    runs.to_csv(tmp_path / "runs.csv", index=False)
    front.to_csv(tmp_path / "front.csv", index=False)
    cmd = [sys.executable, str(SCRIPT), str(tmp_path), "--candidates", "d"]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    assert "| d | 2 | 0 / 0 | 0 (2) | -3.0, -1.0 | -2.00 | yes |" in p.stdout
    assert json.loads(p.stdout.splitlines()[-1])["ships"] is True
    bad = subprocess.run([*cmd[:-1], "nope"], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "no runs of nope" in bad.stderr and "Traceback" not in bad.stderr
    gone = subprocess.run(
        [*cmd[:2], str(tmp_path / "x"), "--candidates", "d"], capture_output=True, text=True
    )
    assert gone.returncode == 2 and "runs.csv: no such file" in gone.stderr


def _training_run(root: Path) -> Path:
    """A training folder with the shipped run's record and one checkpoint (the shipped model)."""
    import shutil

    shipped = ROOT / "cavmerge" / "policies" / "sac"
    run = root / "train-x"
    (run / "checkpoints").mkdir(parents=True)
    for name in ("config.toml", "scenario.toml", "progress.csv", "train.json", "command.txt"):
        shutil.copyfile(shipped / name, run / name)
    from cavmerge.rl.controller import write_fallback

    # a training run's checkpoint: the shipped network without the shipped θ fallback
    write_fallback(shipped / "policy.zip", run / "checkpoints" / "sac_950000_steps.zip", on=False)
    return run


def test_ship_copies_the_rules_choice_with_its_run_and_refuses_what_does_not_ship(tmp_path: Path):
    run = _training_run(tmp_path)
    ckpt = run / "checkpoints" / "sac_950000_steps.zip"
    study = tmp_path / "study"
    study.mkdir()
    runs, front = _study(d=((-3.0, -1.0), (0, 0), (0, 0)), rl=((1.0, 1.0), (0, 0), (0, 0)))
    runs.to_csv(study / "runs.csv", index=False)
    front.to_csv(study / "front.csv", index=False)
    into = tmp_path / "shipped"
    cmd = [sys.executable, str(SCRIPT), str(study), "--candidates", "d", "--ship",
           "--policies", f"d={ckpt}", "--into", str(into)]  # fmt: skip
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert (into / "policy.zip").read_bytes() == ckpt.read_bytes()
    for name in ("config.toml", "scenario.toml", "progress.csv", "train.json", "command.txt", "training.png"):
        assert (into / name).is_file(), name
    doc = json.loads((into / "chosen.json").read_text())
    assert doc["seeds"] == [100] and doc["study"] == str(study) and doc["steps"] == 950_000
    assert doc["chosen"]["label"] == "d" and doc["chosen"]["policy"] == str(ckpt)
    assert doc["reach"] == 1.0 and doc["shipped_before"]["label"] == "rl"
    # the config is the one the run's commands name (the shipped run's, copied in _training_run)
    config = re.search(r"\btrain (configs/\S+\.toml)", (run / "command.txt").read_text()).group(1)
    assert config.startswith("configs/train_sac_fleet")
    assert doc["config"] == config and "fixed before" in doc["rule"] and "theta_fallback" not in doc
    # --theta-fallback (rule 13): the same choice, its copy run with the θ fallback, and said so
    with_fb = tmp_path / "shipped-fb"
    p = subprocess.run(
        [*cmd[:-1], str(with_fb), "--theta-fallback"], capture_output=True, text=True, timeout=300
    )
    assert p.returncode == 0 and "with the θ fallback" in p.stdout, p.stderr
    from cavmerge.rl.controller import load_policy

    assert load_policy(with_fb / "policy.zip").theta_fallback and not load_policy(ckpt).theta_fallback
    doc_fb = json.loads((with_fb / "chosen.json").read_text())
    assert doc_fb["theta_fallback"] is True and "rule 13" in doc_fb["rule"]
    # a verdict that does not ship (the shipped policy's gap is lower) writes nothing, exit 1
    runs, front = _study(d=((-3.0, -1.0), (0, 0), (0, 0)), rl=((-5.0, -5.0), (0, 0), (0, 0)))
    runs.to_csv(study / "runs.csv", index=False)
    front.to_csv(study / "front.csv", index=False)
    other = tmp_path / "other"
    p = subprocess.run([*cmd[:-1], str(other)], capture_output=True, text=True, timeout=300)
    assert p.returncode == 1 and "nothing shipped" in p.stderr and not other.exists()
    # test seeds are refused (exit 2, one line), and so is a chosen label without a checkpoint
    runs, front = _study(d=((-3.0, -1.0), (0, 0), (0, 0)), rl=((1.0, 1.0), (0, 0), (0, 0)))
    runs.assign(seed=3).to_csv(study / "runs.csv", index=False)
    front.to_csv(study / "front.csv", index=False)
    p = subprocess.run([*cmd[:-1], str(other)], capture_output=True, text=True, timeout=300)
    assert p.returncode == 2 and "are not validation seeds" in p.stderr and "Traceback" not in p.stderr
    runs.to_csv(study / "runs.csv", index=False)
    p = subprocess.run([*cmd[:7], f"x={ckpt}", "--into", str(other)], capture_output=True, text=True)
    assert p.returncode == 2 and "'d' has no checkpoint" in p.stderr and not other.exists()


def _study_with_schedule(travel: float, fuel: float):
    """Candidates d (mean gap -2) and e (-1) and the shipped rl, with the shipped schedule's
    row over the envelope (its travel time and fuel, what rules 3 and 5 compare with)."""
    runs, front = _study(d=((-3.0, -1.0), (0, 0), (0, 0)), e=((-1.0, -1.0), (0, 0), (0, 0)),
                         rl=((1.0, 1.0), (0, 0), (0, 0)))  # fmt: skip
    sched = {"rate_vps": "envelope", "spec": SCHED, "front_gap_pct": float("nan"),
             "travel_time_s_mean": travel, "half_u2_mean": 5.5, "fuel_ml_mean": fuel}  # fmt: skip
    return runs, pd.concat([front, pd.DataFrame([sched])], ignore_index=True)


def test_rule_3_also_needs_the_travel_time_within_its_share_of_the_schedules():
    runs, front = _study_with_schedule(travel=11.9, fuel=12.9)
    front.loc[(front.spec == "d") & (front.rate_vps == "envelope"), "travel_time_s_mean"] = 12.5
    # without rule 3: d (the lowest gap); with it: d is 5.04 % slower than the schedule's 11.9 s
    assert SEL.select(runs, front, ["d", "e"])["chosen"] == "d"
    v = SEL.select(runs, front, ["d", "e"], max_travel_pct=1.0)
    rows = {r["label"]: r for r in v["candidates"]}
    assert not rows["d"]["eligible"] and "+5.04 % over the schedule's" in rows["d"]["why_not"]
    assert rows["e"]["travel_pct_vs_schedule"] == 0.84 and v["chosen"] == "e" and v["ships"]


def test_rule_4_reports_the_shipped_policy_but_holds_no_bar_with_it():
    runs, front = _study(d=((-3.0, -1.0), (0, 0), (0, 0)), rl=((-5.0, -5.0), (0, 0), (0, 0)))
    assert not SEL.select(runs, front, ["d"])["ships"]  # rules 1-3: above the shipped policy's gap
    v = SEL.select(runs, front, ["d"], shipped_bar=False)
    assert v["chosen"] == "d" and v["ships"] and "rule 4" in v["reason"]
    assert v["shipped_policy"]["gap_pct_mean_over_levels"] == -5.0  # reported beside it
    runs, front = _study(d=((1.0, 1.0), (0, 0), (0, 0)), rl=((3.0, 3.0), (0, 0), (0, 0)))
    assert not SEL.select(runs, front, ["d"], shipped_bar=False)["ships"]  # still below 0 only


def test_rule_5_also_needs_the_fuel_within_its_share_of_the_schedules():
    runs, front = _study_with_schedule(travel=12.0, fuel=12.5)
    front.loc[(front.spec == "d") & (front.rate_vps == "envelope"), "fuel_ml_mean"] = 12.75
    # without rule 5: d (the lowest gap); with it: d uses 2 % more fuel than the schedule's 12.5 mL
    assert SEL.select(runs, front, ["d", "e"], max_travel_pct=1.0)["chosen"] == "d"
    v = SEL.select(runs, front, ["d", "e"], max_travel_pct=1.0, shipped_bar=False, max_fuel_pct=0.0)
    rows = {r["label"]: r for r in v["candidates"]}
    assert (
        not rows["d"]["eligible"]
        and rows["d"]["why_not"] == "fuel +2.00 % over the schedule's (more than 0 %)"
    )
    assert rows["e"]["fuel_pct_vs_schedule"] == 0.0 and rows["e"]["travel_pct_vs_schedule"] == 0.0
    assert v["chosen"] == "e" and v["ships"]


def test_rule_9_also_needs_the_median_paired_travel_time_within_its_share_at_every_level():
    runs, front = _study_with_schedule(travel=12.0, fuel=12.5)
    runs["travel_time_s_mean"] = 12.0
    more = []  # a second and third seed per level: d 2 % slower on two of three runs at 0.2
    for seed, d_travel in ((101, 12.24), (102, 12.24)):
        for spec in (SCHED, "d", "e", "rl"):
            for rate in (0.1, 0.2):
                slow = spec == "d" and rate == 0.2
                more.append({"spec": spec, "rate_vps": rate, "cav_share": 1.0, "seed": seed, "infeasible_total": 0,
                             "breaches": 0, "collisions": 0, "travel_time_s_mean": d_travel if slow else 12.0})  # fmt: skip
    runs = pd.concat([runs, pd.DataFrame(more)], ignore_index=True)
    # one run where the schedule jams: d 30 % faster there, so its MEAN at 0.2 is below the schedule's
    runs.loc[(runs.spec == SCHED) & (runs.rate_vps == 0.2) & (runs.seed == 100), "travel_time_s_mean"] = 17.0
    assert SEL.select(runs, front, ["d", "e"], max_travel_pct=1.0)["chosen"] == "d"  # rules 3-5 see no fault
    v = SEL.select(runs, front, ["d", "e"], max_travel_pct=1.0, max_level_travel_pct=0.5)
    rows = {r["label"]: r for r in v["candidates"]}
    assert rows["d"]["travel_pct_by_level"] == {"0.1": 0.0, "0.2": 2.0}
    assert not rows["d"]["eligible"] and "above +0.5 % at 0.2 (+2.00 %) veh/s" in rows["d"]["why_not"]
    assert rows["e"]["eligible"] and v["chosen"] == "e"
    # a level without any run of the candidate fails the line too
    runs = runs[~((runs.spec == "e") & (runs.rate_vps == 0.1))]
    row = SEL.candidate_row(runs, front, "e", max_level_travel_pct=0.5)
    assert row["travel_pct_by_level"] == {"0.1": None, "0.2": 0.0} and "0.1 (no run)" in row["why_not"]


def test_rule_14_also_needs_the_schedules_travel_time_with_less_half_u2_and_fuel_at_every_level():
    runs, front = _study_with_schedule(travel=12.0, fuel=12.5)
    # the schedule at every level: 12 s, ½u² 5, fuel 12.5 mL; d: the lowest gap but 1 % faster at
    # 0.1 with 10 % more ½u² there; e: 0.1 % slower, 1 % less ½u², 0.5 % less fuel at each level
    runs["travel_time_s_mean"], runs["half_u2_mean"], runs["fuel_ml_mean"] = 12.0, 5.0, 12.5
    d01 = (runs.spec == "d") & (runs.rate_vps == 0.1)
    runs.loc[runs.spec == "d", ["half_u2_mean", "fuel_ml_mean"]] = (4.9, 12.4)
    runs.loc[d01, ["travel_time_s_mean", "half_u2_mean"]] = (11.88, 5.5)
    runs.loc[runs.spec == "e", ["travel_time_s_mean", "half_u2_mean", "fuel_ml_mean"]] = (
        12.012,
        4.95,
        12.4375,
    )
    assert SEL.select(runs, front, ["d", "e"], max_travel_pct=1.0)["chosen"] == "d"  # rules 1-9 see no fault
    v = SEL.select(runs, front, ["d", "e"], max_travel_pct=1.0, level_line_on=True)
    rows = {r["label"]: r for r in v["candidates"]}
    assert rows["d"]["level_line"]["0.1"] == {"travel_pct": -1.0, "half_u2_pct": 10.0, "fuel_pct": -0.8,
                                              "ok": False}  # fmt: skip
    assert rows["d"]["level_line"]["0.2"]["ok"] and not rows["d"]["eligible"]
    assert "0.1 (travel -1.00 %, ½u² +10.00 %, fuel -0.80 %) veh/s" in rows["d"]["why_not"]
    assert rows["e"]["eligible"] and v["chosen"] == "e" and v["ships"]
    assert rows["e"]["level_line"]["0.2"] == {
        "travel_pct": 0.1,
        "half_u2_pct": -1.0,
        "fuel_pct": -0.5,
        "ok": True,
    }
    # slower by more than 0.2 %, or equal in ½u², fails as well; a level without a run too
    runs.loc[runs.spec == "e", "travel_time_s_mean"] = 12.03
    assert not SEL.candidate_row(runs, front, "e", level_line_on=True)["eligible"]
    runs.loc[runs.spec == "e", ["travel_time_s_mean", "half_u2_mean"]] = (12.0, 5.0)
    assert not SEL.candidate_row(runs, front, "e", level_line_on=True)["eligible"]
    runs = runs[~((runs.spec == "e") & (runs.rate_vps == 0.1))]
    row = SEL.candidate_row(runs, front, "e", level_line_on=True)
    assert row["level_line"]["0.1"] is None and "0.1 (no run)" in row["why_not"]


def test_rule_5_without_no_shipped_bar_is_refused(tmp_path: Path):
    p = subprocess.run([sys.executable, str(SCRIPT), str(tmp_path), "--candidates", "d", "--max-fuel-pct", "0"],
                       capture_output=True, text=True, timeout=60)  # fmt: skip
    assert p.returncode == 2 and "--no-shipped-bar" in p.stderr and len(p.stderr.strip().splitlines()) == 1


def test_rule_14_with_standard_errors_widens_the_travel_band_by_the_levels_own_spread():
    # two seeds per level; f at 0.2 veh/s +0.2 % on seed 100 and +0.8 % on seed 101: mean +0.5 %,
    # per-seed means 0.2 and 0.8, SE = 0.424 / sqrt(2) = 0.3, so 2 SE = 0.6 holds it and 1 SE not
    rows = []
    for spec in (SCHED, "f"):
        for rate in (0.1, 0.2):
            for seed, up in ((100, 1.002), (101, 1.008)):
                slower = spec == "f" and rate == 0.2
                rows.append({"spec": spec, "rate_vps": rate, "cav_share": 1.0, "seed": seed,
                             "travel_time_s_mean": 12.0 * (up if slower else 1.0),
                             "half_u2_mean": 4.9 if spec == "f" else 5.0, "fuel_ml_mean": 12.4 if spec == "f" else 12.5,
                             "infeasible_total": 0, "breaches": 0, "collisions": 0})  # fmt: skip
    runs = pd.DataFrame(rows)
    assert not SEL.level_line(runs, "f")["0.2"]["ok"]  # +0.5 % is outside +-0.2 %
    line = SEL.level_line(runs, "f", se_k=2.0)
    assert line["0.2"]["travel_pct"] == 0.5 and line["0.2"]["band_pct"] == 0.6 and line["0.2"]["ok"]
    assert line["0.1"] == {
        "travel_pct": 0.0,
        "half_u2_pct": -2.0,
        "fuel_pct": -0.8,
        "band_pct": 0.2,
        "ok": True,
    }
    assert not SEL.level_line(runs, "f", se_k=1.0)["0.2"]["ok"]  # band 0.3
    _, front = _study(f=((-1.0, -1.0), (0, 0), (0, 0)))
    row = SEL.candidate_row(runs, front, "f", level_line_on=True, level_line_se=1.0)
    assert not row["eligible"] and "(+-0.2 % or 1 SE)" in row["why_not"]
    assert SEL.candidate_row(runs, front, "f", level_line_on=True, level_line_se=2.0)["eligible"]


def test_level_line_se_needs_level_line_and_a_positive_number(tmp_path: Path):
    for extra, msg in ((["--level-line-se", "2"], "give --level-line too"),
                       (["--level-line", "--level-line-se", "-1"], "-1 is not a positive number")):  # fmt: skip
        p = subprocess.run([sys.executable, str(SCRIPT), str(tmp_path), "--candidates", "d", *extra],
                           capture_output=True, text=True, timeout=60)  # fmt: skip
        assert p.returncode == 2 and msg in p.stderr and len(p.stderr.strip().splitlines()) == 1
