"""Policy release: reach copies of a checkpoint, the validation rule that chooses among
candidates, and shipping the choice into ``cavmerge/policies/sac/`` (``cavmerge policy
reach|select|ship``, `cavmerge.rl.cli`).

* **reach** (`reach_copies`): copies of a residual policy run with a share κ of its trained
  reach (its actions a become κ·a) and, with ``fields``, moving only some of its fields
  (`cavmerge.rl.controller.write_reach`), as candidates. Each copy is
  ``<run>/reach/sac_<N>_steps_reach<κ>[_<field>+<field>].zip`` beside the run's checkpoints
  (so that ship finds the training run it came from).
* **average** (`average_copy`): the policy whose every network weight is the mean of
  consecutive checkpoints of one training run (a window of them: the networks of one
  trajectory, 50 000 transitions apart, averaged as in stochastic weight averaging), so
  that a candidate is not one point of the swing between neighbouring checkpoints. Written
  as ``<run>/average/sac_<N>_steps_avg<k>.zip`` (N the last checkpoint, k of them).
* **select** (`measure`, `choose`): every candidate (``sac_<N>_steps.zip`` of training
  folders, extra policy files, ``scheduled``) runs `scenarios/paper.toml` (the default
  protocol) as controller ``rl`` on the validation seeds `SEEDS` (`cavmerge.study.evaluation.evaluate`);
  one row per candidate (means over the seeds of the runs' means; infeasible steps per run;
  breaches and collisions summed; the MPC solver they ran with, ``mpc_solver``: rows of
  different solvers are never chosen among together). Rule 1, fixed before looking at any
  number: among the candidates with 0 breaches and 0 collisions, those within 1 infeasible
  step per run of the fewest; among them the lowest ½u² + polynomial fuel whose travel
  time is within 1 % of ``travel_ref`` (the best safe preset's validation travel time;
  without it, the lowest travel time among them). The test seeds 0-9 are never run here.

  Rule 2 (``schedule_tol``, fixed on 2026-12-17 before any candidate it was applied to
  had run): the candidate ``scheduled`` (the gain schedule, run here like a policy) is the
  reference; a candidate must have 0 breaches and 0 collisions, no more infeasible steps per
  run than the schedule, a travel time at most (1 + TOL) times the schedule's (and inside the
  1 % window of ``travel_ref``), and ½u² and fuel each below the schedule's; among them the
  lowest ½u² + fuel (none: no candidate). Why: a residual policy's travel time relative to the
  schedule carried over between seed sets to within 0.05 % (the s run at 15k: +0.41 % on the
  training seeds, +0.40 % on validation, +0.42 % on test), while the room that the 1 %
  window leaves above the schedule did not (validation 0.6 %, test 0.2 %: a fact of the fixed
  baselines' test runs, the only test-seed numbers this rule uses).
* **ship** (`ship`): the checkpoint that the rule chooses over candidate rows that select
  printed (nothing here picks by hand, nothing runs the test seeds) is copied with its
  training run's record into the shipped folder, with ``chosen.json`` (every candidate, the
  rule, the choice). The chosen checkpoint must be ``<run>/checkpoints/sac_<N>_steps.zip``
  (or a reach copy of one) of a training folder that still holds its `RUN_FILES`;
  ``training.png`` is drawn from that folder (`cavmerge.study.plot`). Files are written atomically.
"""

from __future__ import annotations

import itertools
import json
import re
import shutil
import tempfile
from collections.abc import Sequence
from functools import partial
from pathlib import Path
from typing import Any

from cavmerge.errors import ConfigError

SHIPPED = Path(__file__).resolve().parents[1] / "policies" / "sac"  # the shipped policy's folder
SEEDS = tuple(range(100, 110))  # the validation seeds
SCHEDULE = "scheduled"  # the candidate name of the gain schedule (rule 2's reference)
KEYS = ("infeasible_total", "breaches", "collisions", "travel_time_s_mean", "half_u2_mean", "fuel_ml_mean")
RUN_FILES = ("config.toml", "scenario.toml", "progress.csv", "train.json", "command.txt")
RULE = (
    "validation seeds 100-109 only; among candidates with 0 breaches and 0 collisions, those within 1 "
    "infeasible step per run of the fewest; among them the lowest half_u2 + fuel with a travel time within "
    "1 % of the travel reference (the fastest safe preset's {ref} s); fixed before the runs"
)
RULE_2 = (
    "validation seeds 100-109 only (rule 2, fixed 2026-12-17 before its candidates ran): the gain schedule's "
    "row is the reference; among candidates with 0 breaches, 0 collisions, no more infeasible steps per run "
    "than the schedule, a travel time at most {tol} (a share) above the schedule's and within 1 % of the "
    "travel reference ({ref} s), and half_u2 and fuel each below the schedule's, the lowest half_u2 + fuel"
)
_CHECKPOINT = re.compile(r"sac_(\d+)_steps\.zip")
_CANDIDATE = re.compile(r"sac_(\d+)_steps(?:_reach([0-9.]+)(?:_([a-z_+]+))?)?(?:_avg(\d+))?\.zip")


# ----------------------------------------------------------------------- reach
def reach_path(ckpt: Path, reach: float, fields: Sequence[str] | None = None) -> Path:
    """Where the reach copy of a training run's checkpoint goes (``<run>/reach/...``)."""
    m = _CHECKPOINT.fullmatch(ckpt.name)
    if m is None or ckpt.parent.name != "checkpoints":
        raise ConfigError(f"{ckpt}: not a training run's checkpoints/sac_<N>_steps.zip")
    tail = "_" + "+".join(fields) if fields else ""
    return ckpt.parent.parent / "reach" / f"sac_{m.group(1)}_steps_reach{reach:.2f}{tail}.zip"


def reach_copies(
    checkpoints: Sequence[Path], reaches: Sequence[float], fields: Sequence[str] | None = None
) -> list[Path]:
    """Write a reach copy of every checkpoint for every κ; returns their paths."""
    from cavmerge.rl.controller import write_reach

    out = []
    for ckpt in checkpoints:
        for k in reaches:
            dst = reach_path(ckpt, k, fields)
            dst.parent.mkdir(exist_ok=True)
            out.append(write_reach(ckpt, dst, k, fields))
    return out


# --------------------------------------------------------------------- average
def average_copy(checkpoints: Sequence[Path]) -> Path:
    """Write the weight average of ``checkpoints`` (two or more consecutive scheduled
    checkpoints ``checkpoints/sac_<N>_steps.zip`` of ONE training run, equally spaced) to
    ``<run>/average/sac_<last>_steps_avg<k>.zip``; returns its path. `ConfigError` for
    anything else (`cavmerge.rl.controller.write_average` checks that the networks match)."""
    from cavmerge.rl.controller import write_average

    found = []
    for ckpt in checkpoints:
        m = _CHECKPOINT.fullmatch(Path(ckpt).name)
        if m is None or Path(ckpt).parent.name != "checkpoints":
            raise ConfigError(f"{ckpt}: not a training run's checkpoints/sac_<N>_steps.zip")
        found.append((int(m.group(1)), Path(ckpt)))
    found.sort()
    runs = {p.parent.parent.resolve() for _, p in found}
    steps = [n for n, _ in found]
    gaps = {b - a for a, b in itertools.pairwise(steps)}
    if len(found) < 2 or len(runs) != 1 or len(gaps) != 1 or 0 in gaps:
        raise ConfigError(
            "average: two or more equally spaced checkpoints of one training run, got "
            f"{[str(p) for _, p in found]}"
        )
    run = found[-1][1].parent.parent
    dst = run / "average" / f"sac_{steps[-1]}_steps_avg{len(found)}.zip"
    dst.parent.mkdir(exist_ok=True)
    return write_average([p for _, p in found], dst)


# ---------------------------------------------------------------------- select
def candidates(folders: Sequence[Path], every: int) -> list[str]:
    """Every ``every``-th checkpoint of each training folder, counted from the last."""
    out = []
    for d in folders:
        ckpts = sorted(
            (int(m.group(1)), p)
            for p in (d / "checkpoints").glob("sac_*_steps.zip")
            if (m := _CHECKPOINT.fullmatch(p.name))
        )
        out += [str(p) for i, (_, p) in enumerate(ckpts) if (len(ckpts) - 1 - i) % every == 0]
    return out


def measure(
    policies: Sequence[str], scenario: str | Path = "paper", seeds: Sequence[int] = SEEDS, workers: int = 2
) -> list[dict[str, Any]]:
    """One candidate row per policy file (or ``scheduled``): runs of ``scenario`` on ``seeds``."""
    from cavmerge import controllers
    from cavmerge.config import load_scenario
    from cavmerge.study.evaluation import evaluate

    if any(0 <= s <= 9 for s in seeds):
        raise ConfigError(f"--seeds {list(seeds)}: the test seeds 0-9 are not for choosing")
    specs = {p: SCHEDULE if p == SCHEDULE else partial(controllers.make, "rl", policy=p) for p in policies}
    df = evaluate(scenario, specs, seeds, workers=workers)
    solver = load_scenario(_scenario_path(scenario)).mpc.solver
    n = len(seeds)
    cands = []
    for p in policies:
        rs = df[df["controller"] == p].to_dict("records")
        c: dict[str, Any] = {"policy": p, "mpc_solver": solver}
        for k in KEYS:
            tot = sum(r[k] for r in rs)
            c[k] = round(tot / n, 4) if k.endswith("_mean") or k == "infeasible_total" else tot
        cands.append(c)
    return cands


def _scenario_path(scenario: str | Path) -> Path:
    from cavmerge import scenarios

    return scenarios.resolve(scenario)


def read_rows(files: Sequence[Path]) -> list[dict[str, Any]]:
    """The candidate rows (one per policy, the last wins) of earlier select runs' JSON lines."""
    rows = []
    for f in files:
        try:
            text = f.read_text()
        except OSError as exc:
            raise ConfigError(f"--combine {f}: cannot read it ({exc.strerror or exc})") from None
        for i, line in enumerate(text.splitlines(), 1):
            if line.strip():
                try:
                    rows.append(json.loads(line))
                except json.JSONDecodeError:
                    raise ConfigError(f"--combine {f}: line {i} is not JSON") from None
    return list({r["policy"]: r for r in rows if isinstance(r, dict) and "policy" in r}.values())


def choose(cands: list[dict], travel_ref: float | None, schedule_tol: float | None = None) -> dict | None:
    """The rule of the module doc over candidate rows (rule 2 with ``schedule_tol``).

    Rows measured with different MPC solvers (``mpc_solver``; rows of before 2026-12-18 do
    not say) are not compared: the solvers' systematic differences are as large as the
    near-ties the rule decides."""
    solvers = sorted({c["mpc_solver"] for c in cands if c.get("mpc_solver")})
    if len(solvers) > 1:
        count = {n: sum(c.get("mpc_solver") == n for c in cands) for n in solvers}
        raise ConfigError(
            "candidate rows of different MPC solvers ("
            + ", ".join(f"{n}: {k}" for n, k in count.items())
            + "); choose among rows of one solver"
        )
    if schedule_tol is not None:
        return choose_by_schedule(cands, travel_ref, schedule_tol)
    safe = [c for c in cands if c["breaches"] == 0 and c["collisions"] == 0]
    if not safe:
        return None
    best = min(c["infeasible_total"] for c in safe)
    close = [c for c in safe if c["infeasible_total"] <= best + 1.0]
    ok = [c for c in close if c["travel_time_s_mean"] <= 1.01 * travel_ref] if travel_ref is not None else []
    if ok:
        return min(ok, key=lambda c: c["half_u2_mean"] + c["fuel_ml_mean"])
    return min(close, key=lambda c: c["travel_time_s_mean"])


def choose_by_schedule(cands: list[dict], travel_ref: float | None, tol: float) -> dict | None:
    """Rule 2 of the module doc: the schedule's row is the reference."""
    ref = next((c for c in cands if c["policy"] == SCHEDULE), None)
    if ref is None:
        raise ConfigError("rule 2 (--schedule-tol) needs the 'scheduled' row among the candidates")
    window = min((1 + tol) * ref["travel_time_s_mean"], 1.01 * travel_ref if travel_ref else float("inf"))
    ok = [
        c
        for c in cands
        if c["policy"] != SCHEDULE
        and c["breaches"] == 0
        and c["collisions"] == 0
        and c["infeasible_total"] <= ref["infeasible_total"]
        and c["travel_time_s_mean"] <= window
        and c["half_u2_mean"] < ref["half_u2_mean"]
        and c["fuel_ml_mean"] < ref["fuel_ml_mean"]
    ]
    return min(ok, key=lambda c: c["half_u2_mean"] + c["fuel_ml_mean"]) if ok else None


def report(
    cands: list[dict],
    travel_ref: float | None,
    schedule_tol: float | None = None,
    seeds: Sequence[int] = SEEDS,
) -> dict[str, Any]:
    """The one JSON document select prints: the seeds, every candidate and the chosen one."""
    doc = {"seeds": list(seeds), "travel_ref": travel_ref, "candidates": cands,
           "chosen": choose(cands, travel_ref, schedule_tol)}  # fmt: skip
    if schedule_tol is not None:
        doc["schedule_tol"] = schedule_tol
    return doc


# ------------------------------------------------------------------------ ship
def shipping_record(
    cands: list[dict], travel_ref: float, schedule_tol: float | None, note: str = ""
) -> tuple[Path, Path, dict[str, Any]]:
    """(the chosen checkpoint, its training run, ``chosen.json``'s document); checks the run's files."""
    chosen = choose(cands, travel_ref, schedule_tol)
    if chosen is None:
        raise ConfigError("no candidate meets the rule")
    ckpt = Path(chosen["policy"])
    run, info = _training_run(ckpt)
    rule = (
        RULE.format(ref=travel_ref)
        if schedule_tol is None
        else RULE_2.format(ref=travel_ref, tol=schedule_tol)
    )
    doc = {
        "seeds": list(SEEDS),
        "travel_ref": travel_ref,
        "candidates": cands,
        "chosen": chosen,
        "rule": rule,
        **info,
        "note": note,
        # the MPC solver the rows were measured with (rows of before 2026-12-18 do not say)
        "mpc_solver": next((c["mpc_solver"] for c in cands if c.get("mpc_solver")), None),
    }
    return ckpt, run, doc


def _training_run(ckpt: Path) -> tuple[Path, dict[str, Any]]:
    """(its training folder, chosen.json's fields of the checkpoint and its run: steps, reach,
    fields, run, config and seed from the run's command); checks the run's files."""
    m = _CANDIDATE.fullmatch(ckpt.name)
    want = None if m is None else ("average" if m.group(4) else "reach" if m.group(2) else "checkpoints")
    if m is None or ckpt.parent.name != want or (m.group(2) and m.group(4)):
        raise ConfigError(
            f"the chosen {ckpt} is not a training run's checkpoint (or its reach or average copy)"
        )
    run = ckpt.parent.parent
    missing = [n for n in RUN_FILES if not (run / n).is_file()] + ([] if ckpt.is_file() else [ckpt.name])
    if missing:
        raise ConfigError(f"{run}: missing {', '.join(missing)}")
    command = (run / "command.txt").read_text().splitlines()[0]
    config, seed = re.search(r"train (\S+\.toml)", command), re.search(r"--seed (\d+)", command)
    return run, {
        "steps": int(m.group(1)),
        "reach": float(m.group(2)) if m.group(2) else 1.0,
        "fields": m.group(3).split("+") if m.group(3) else None,  # None: every field it was trained on
        "averaged": int(m.group(4)) if m.group(4) else 1,  # checkpoints averaged, ending at steps
        "run": f"{run} ({config.group(1) if config else '?'}{f', --seed {seed.group(1)}' if seed else ''})",
        "config": config.group(1) if config else None,
        "seed": int(seed.group(1)) if seed else None,
    }


def envelope_shipping_record(
    verdict: dict[str, Any],
    policies: dict[str, Path],
    study: Path,
    seeds: Sequence[int],
    rule: str,
    mpc_solver: str | None = None,
) -> tuple[Path, Path, dict[str, Any]]:
    """Like `shipping_record`, for the envelope rule's verdict (``studies/select_envelope.py``).

    ``verdict``: what that rule printed (every candidate's row, the chosen label, whether it
    ships); ``policies``: each candidate label's checkpoint. Refuses a verdict that does not
    ship, seeds outside the validation seeds, and a chosen label without a checkpoint.
    """
    if not verdict.get("ships"):
        raise ConfigError(f"the rule does not ship a candidate: {verdict.get('reason', '?')}")
    if not seeds or not set(seeds) <= set(SEEDS):
        raise ConfigError(f"{study}: seeds {sorted(seeds)} are not validation seeds ({SEEDS[0]}-{SEEDS[-1]})")
    label = verdict["chosen"]
    if label not in policies:
        raise ConfigError(f"the chosen {label!r} has no checkpoint (--policies {label}=PATH)")
    ckpt = Path(policies[label])
    run, info = _training_run(ckpt)
    cands = [
        {**r, "policy": str(policies[r["label"]])} for r in verdict["candidates"] if r["label"] in policies
    ]
    chosen = next(c for c in cands if c["label"] == label)
    doc = {
        "seeds": sorted(int(s) for s in seeds),
        "study": str(study),
        "candidates": cands,
        "shipped_before": verdict.get("shipped_policy"),
        "chosen": chosen,
        "reason": verdict.get("reason", ""),
        "rule": rule,
        **info,
        "mpc_solver": mpc_solver,
    }
    return ckpt, run, doc


def ship(
    ckpt: Path, run: Path, doc: dict[str, Any], into: Path = SHIPPED, theta_fallback: bool = False
) -> None:
    """Copy the checkpoint, its run's `RUN_FILES` and training curves into ``into``, then
    ``chosen.json``; with ``theta_fallback`` the copy is run with the θ fallback on
    (`cavmerge.rl.controller.write_fallback`) and ``chosen.json`` says so."""
    from cavmerge.io import atomic_write
    from cavmerge.study.plot import plot_training

    into.mkdir(parents=True, exist_ok=True)
    for name in RUN_FILES:
        atomic_write(into / name, (run / name).read_text())
    with tempfile.TemporaryDirectory() as tmp:
        if theta_fallback:
            from cavmerge.rl.controller import write_fallback

            write_fallback(ckpt, Path(tmp) / "policy.zip")
            doc = {**doc, "theta_fallback": True}
        else:
            shutil.copyfile(ckpt, Path(tmp) / "policy.zip")
        Path(tmp, "policy.zip").replace(into / "policy.zip.new")
    (into / "policy.zip.new").replace(into / "policy.zip")
    with tempfile.TemporaryDirectory() as tmp:
        png = plot_training(run, Path(tmp))
        shutil.copyfile(png, into / "training.png.new")
    (into / "training.png.new").replace(into / "training.png")
    atomic_write(into / "chosen.json", json.dumps(doc, indent=1) + "\n")
