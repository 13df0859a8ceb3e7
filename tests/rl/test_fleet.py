"""Every CAV an agent (`cavmerge.rl.fleet`, issue 27), on real SUMO, CasADi and SB3 updates.

One in-process `FleetSAC` training (module fixture: ~1000 transitions over several tiny
co-simulation runs drawn from the envelope, SAC updates after 300) records every step row
the runs log, every finished vehicle and every transition the collector gave; the tests
hold them against each other. Two trainings with worker processes give the same buffer
(slow); a CLI run with workers interrupted by SIGINT is resumed (slow).
"""

from __future__ import annotations

import io
import itertools
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
import zipfile
from collections import defaultdict
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

pytest.importorskip("stable_baselines3")

from stable_baselines3.common.logger import Logger
from stable_baselines3.common.save_util import load_from_pkl

from cavmerge.config import Scenario, load_scenario, read_toml
from cavmerge.control.theta import Theta
from cavmerge.env import env_config
from cavmerge.errors import ConfigError
from cavmerge.rl.checkpoints import latest_checkpoint, list_checkpoints
from cavmerge.rl.fleet import (
    RESERVED_SEEDS,
    Envelope,
    FleetCollector,
    FleetSAC,
    FleetVecEnv,
    ParallelFleet,
    check_training_seeds,
)
from cavmerge.rl.train import build_model
from cavmerge.rl.train_config import load_train_config, parse_train_config
from cavmerge.run.metrics import StepTally

ROOT = Path(__file__).resolve().parents[2]
TINY = ROOT / "scenarios" / "tiny.toml"
PAPER = ROOT / "scenarios" / "paper.toml"
N = 1000  # transitions of the fixture's training
CONFIG = {
    "name": "fleet-test",
    "seed": 4,
    "train": {"total_steps": N, "eval_freq_steps": 0, "checkpoint_freq_steps": 10_000, "progress_bar": False},
    "sac": {"net_arch": [32, 32], "batch_size": 32, "buffer_size": 5000, "learning_starts": 300,
            "train_freq_steps": 4, "gradient_steps": 1},
    "fleet": {"rate_vps": [0.3, 0.5], "cav_share": [0.5, 1.0]},
    "env": {"episodes": "fleet", "time_cost": "progress", "w_time": 2.0, "w_fuel": 3.0,
            "w_others_time": 0.5, "infeasible_penalty": 50.0, "w_action": 0.3,
            # the affine map and a fixed time price (the defaults are the shipped design's
            # residual map and a budget, which needs evaluations)
            "action_map": "absolute", "time_price": "fixed"},
}  # fmt: skip


@pytest.fixture(scope="module")
def fleet_run():
    cfg = parse_train_config(CONFIG)
    sc = load_scenario(TINY)
    rows: list = []  # (run, step row)
    finished: list = []
    holder: list = []
    collector = FleetCollector(
        sc, cfg.env_config(), envelope=cfg.fleet.envelope(), seed=11,
        recorders=[lambda rs: rows.extend((holder[0].runs, r) for r in rs)],
    )  # fmt: skip
    holder.append(collector)
    seen: list = []
    step, close_run = collector.step, collector._close_run

    def recording_step():
        out = step()
        seen.extend(out)
        return out

    def recording_close():
        if collector.sim is not None:
            finished.extend((collector.run["run"], collector.scenario, v) for v in collector.sim.finished)
        return close_run()

    collector.step, collector._close_run = recording_step, recording_close
    env = FleetVecEnv(collector)
    model = build_model(cfg, env)
    assert isinstance(model, FleetSAC)
    model.set_logger(Logger(folder=None, output_formats=[]))
    acted: list = []
    act = model._fleet_act

    def recording_act(obs):
        a = act(obs)
        acted.append((obs.copy(), a.copy()))
        return a

    model._fleet_act = recording_act
    model.learn(total_timesteps=N)
    recording_close()  # the vehicles of the run in progress
    runs = collector.runs
    env.close()
    return {"cfg": cfg, "model": model, "rows": rows, "finished": finished, "seen": seen, "acted": acted,
            "runs": runs, "collector": collector}  # fmt: skip


def _by_vehicle(seen):
    out = defaultdict(list)
    for tr in seen:
        out[(tr.info["run"], tr.vid)].append(tr)
    return out


def _key(run_row) -> tuple:
    run, r = run_row
    return (run, r.vehicle_id, round(r.time_s, 6))


def _tkey(tr) -> tuple:
    return (tr.info["run"], tr.vid, tr.info["time_s"])


def test_every_cavs_transition_reaches_the_replay_buffer(fleet_run) -> None:
    rows, seen, model = fleet_run["rows"], fleet_run["seen"], fleet_run["model"]
    assert fleet_run["runs"] >= 2  # a run ended and the next one started
    cav_rows = [rr for rr in rows if rr[1].is_cav]
    # every CAV-step the runs logged is a transition (none breached: no steps after a breach)
    assert not any(tr.info["breach"] for tr in seen)
    assert len(seen) == len(cav_rows) == fleet_run["collector"].vehicle_steps
    assert sorted(map(_key, cav_rows)) == sorted(map(_tkey, seen))  # each CAV-step once
    assert len(cav_rows) > 1.5 * len({(run, r.time_s) for run, r in rows})  # > 1.5 CAVs per step
    buf = model.replay_buffer
    assert buf.pos == N == model.num_timesteps
    assert len(model._fleet_pending) == len(seen) - N  # the rest of the last step waits
    for i, tr in enumerate(seen[:N]):  # in order, exactly as collected
        assert np.array_equal(buf.observations[i, 0], tr.obs)
        assert np.array_equal(buf.next_observations[i, 0], tr.next_obs)
        assert np.array_equal(buf.actions[i, 0], tr.action)
        assert buf.rewards[i, 0] == np.float32(tr.reward)
        assert bool(buf.dones[i, 0]) == tr.terminated and not buf.timeouts[i, 0]
    assert model._n_updates > 0  # SAC trained on them


def test_the_policys_actions_are_the_theta_each_cavs_mpc_used(fleet_run) -> None:
    rows, seen, acted = fleet_run["rows"], fleet_run["seen"], fleet_run["acted"]
    sc = load_scenario(TINY)
    bounds = sc.theta_bounds_params()
    theta_of = {_key(rr): rr[1].theta for rr in rows if rr[1].is_cav}
    for tr in seen:
        row_theta = theta_of[_tkey(tr)]
        assert row_theta == tr.info["theta"]
        want = Theta.from_action(tr.action, bounds).as_dict()  # the absolute map of the config
        assert row_theta == pytest.approx(want, rel=1e-12, abs=1e-12)
    # the actions are the ones the policy gave for those observations, one call per step
    given = [(o.tobytes(), a.tobytes()) for obs, act in acted for o, a in zip(obs, act, strict=True)]
    assert [(t.obs.tobytes(), t.action.tobytes()) for t in seen] == given
    assert any(len(obs) > 1 for obs, _ in acted)  # batched over the CAVs of a step
    # random before learning_starts, the policy's (stochastic, in [-1, 1]) after
    assert all(np.all(np.abs(a) <= 1) for _, a in acted)


def test_per_vehicle_rewards_are_the_study_metrics(fleet_run) -> None:
    cfg, rows, seen, finished = fleet_run["cfg"], fleet_run["rows"], fleet_run["seen"], fleet_run["finished"]
    env = cfg.env_config()
    tallies: dict = defaultdict(lambda: StepTally(0.2))
    first = {}
    for run, r in rows:
        tallies[run].add([r])
        first.setdefault((run, r.vehicle_id), r)
    by_vid = _by_vehicle(seen)
    checked = 0
    for run, sc, veh in finished:
        if not veh.is_cav or veh.exit_s is None:
            continue
        trs = by_vid[(run, veh.vid)]
        m = tallies[run].vehicle_metrics([veh])[0]
        raw = {k: sum(t.info["reward_raw"][k] for t in trs) for k in trs[0].info["reward_raw"]}
        assert raw["half_u2"] == pytest.approx(m["half_u2"], rel=1e-12)
        assert raw["fuel"] == pytest.approx(m["fuel_ml"], rel=1e-12)
        assert raw["infeasibility"] == m["infeasible_steps"]
        # the action's cost: its Σ a_i² per s, each transition's own action (what the buffer keeps)
        acts = sum(float(np.sum(np.square(t.action, dtype=np.float64))) for t in trs) * 0.2
        assert raw["action"] == pytest.approx(acts, rel=1e-12) and acts > 0
        # the time term's sum: the time in the CZ (the travel time less the wait and insertion
        # delay before the origin, which are charged to the vehicles that cause them) less path / v_des
        row0 = first[(run, veh.vid)]
        assert row0.time_s == pytest.approx(veh.depart_s, abs=1e-9)
        path = sc.geometry_params().total_length(veh.road) - row0.s_m
        in_zone = m["exit_time_s"] - m["depart_time_s"]
        assert in_zone <= m["travel_time_s"] - m["admission_wait_s"] + 1e-9
        assert raw["time"] == pytest.approx(in_zone - path / sc.limits().v_des_mps, abs=1e-9)
        # the reward is minus the weighted metrics (and the time this vehicle cost the others)
        want = -(
            env.w_half_u2 * m["half_u2"] + env.w_fuel * m["fuel_ml"] + env.w_time * raw["time"]
            + env.infeasible_penalty * m["infeasible_steps"] + env.w_time * env.w_others_time * raw["others_time"]
            + env.w_action * acts
        )  # fmt: skip
        assert sum(t.reward for t in trs) == pytest.approx(want, rel=1e-9)
        checked += 1
    assert checked >= 10
    # waits and slowdowns are charged: some vehicle was charged for others in this traffic
    assert any(t.info["reward_raw"]["others_time"] > 0 for t in seen)


def _charged_waits(sim, every_wait: bool) -> dict[str, int]:
    """Per CAV in the CZ: the waits it is charged for before a step, recomputed from the
    simulation's state (a road's queue counts while the CAV is the latest vehicle to have
    entered on that road or on either; once, or once per waiting vehicle)."""
    order = list(sim.vehicles)
    out = {vid: 0 for vid, v in sim.vehicles.items() if v.is_cav}
    for road, queue in sim.waiting.items():
        on_road = [v for v in order if sim.vehicles[v].road == road]
        for vid in {order[-1], *on_road[-1:]} if queue and order else ():
            if vid in out:
                out[vid] += len(queue) if every_wait else 1
    return out


@pytest.mark.parametrize("others_waits", ["first", "all"])
def test_the_waits_a_cav_causes_are_charged_to_it_once_or_per_waiting_vehicle(others_waits) -> None:
    """``[env] others_waits``: before each step the collector charges a CAV dt for a road's
    next entrant (first) or for every vehicle in that road's queue (all) while it is the
    latest to have entered; each transition's others_time is those waits plus the slowdowns
    of the vehicles whose i_p or i_c it is. Recomputed here from the live simulation, at
    saturation (0.6 veh/s per road, CAVs only), where queues of several vehicles form."""
    cfg = parse_train_config({**CONFIG, "fleet": {"rate_vps": [0.6, 0.6], "cav_share": [1.0, 1.0]},
                              "env": {**CONFIG["env"], "others_waits": others_waits}})  # fmt: skip
    collector = FleetCollector(load_scenario(PAPER), cfg.env_config(), envelope=cfg.fleet.envelope(), seed=3)
    behind_of = collector._behind
    seen: list = []

    def spy(sim, every_wait=False):
        out = behind_of(sim, every_wait)
        every, once = _charged_waits(sim, True), _charged_waits(sim, False)
        seen.append((every_wait, out, every if others_waits == "all" else once, every != once))
        return out

    collector._behind = spy
    dt, long_queues = 0.2, 0
    try:
        for _ in range(400):
            transitions = collector.step()
            every_wait, out, want, differ = seen[-1]
            assert every_wait == (others_waits == "all")
            assert {vid: w for vid, (_, w) in out.items()} == want
            sim = collector.sim
            long_queues += differ
            for t in transitions:  # the waits charged plus the slowdowns behind
                behind = out[t.vid][0]
                slow = sum(dt - (sim.vehicles[v].s_m - s0) / collector.v_des
                           for v, s0 in behind.items() if v in sim.vehicles and sim.vehicles[v].exit_s is None)  # fmt: skip
                assert t.info["reward_raw"]["others_time"] == pytest.approx(
                    want[t.vid] * dt + slow, abs=1e-12
                )
    finally:
        collector.close()
    assert long_queues > 0  # steps where a queue held several vehicles (the two settings differ)


def test_episodes_end_at_the_exit_and_follow_each_vehicle(fleet_run) -> None:
    seen, finished = fleet_run["seen"], fleet_run["finished"]
    exited = {(run, v.vid) for run, _, v in finished if v.is_cav and v.exit_s is not None}
    for vid, trs in _by_vehicle(seen).items():
        times = [t.info["time_s"] for t in trs]
        assert np.allclose(np.diff(times), 0.2)  # one transition per step, none missing
        for a, b in itertools.pairwise(trs):  # each next observation is the next step's
            assert np.array_equal(a.next_obs, b.obs) and not a.terminated
        assert trs[-1].terminated == (vid in exited) == trs[-1].info["is_success"]
        if trs[-1].terminated:
            assert trs[-1].info["episode"]["l"] == len(trs)
            assert trs[-1].info["episode"]["r"] == pytest.approx(sum(t.reward for t in trs))
    assert {r for r, _, _ in finished} >= {1, 2}  # vehicles of more than one run left the CZ


def test_a_fifo_order_is_drawn_only_for_runs_of_cavs_alone() -> None:
    base = load_scenario(TINY)
    pts = [Envelope(cav_share=(1.0, 1.0), sequencing=("fifo_entry", "sdf")).draw(base, np.random.default_rng(s))
           for s in range(20)]  # fmt: skip
    assert {p["sequencing"] for _, p in pts} == {"fifo_entry", "sdf"}


def test_runs_are_drawn_over_the_envelope_on_training_seeds() -> None:
    base = load_scenario(TINY)
    env = Envelope()
    rng = np.random.default_rng(0)
    pts = [env.draw(base, rng) for _ in range(300)]
    for sc, p in pts:
        assert sc.demand.rate_main_vps == sc.demand.rate_merge_vps == p["rate_vps"]
        assert 0.1 <= p["rate_vps"] <= 0.6 and 0.3 <= p["cav_share"] <= 1.0
        assert sc.geometry.lane_width_m == p["lane_width_m"] and 4.0 <= p["lane_width_m"] <= 5.0
        assert sc.geometry.merge.radius_m == p["merge_radius_m"] and 70 <= p["merge_radius_m"] <= 100
        assert sc.sequencing == p["sequencing"]
        assert sc.demand.n_vehicles == base.demand.n_vehicles and sc.mpc == base.mpc
    for key, lo, hi in (("rate_vps", 0.1, 0.6), ("cav_share", 0.3, 1.0), ("merge_radius_m", 70, 100)):
        vals = [p[key] for _, p in pts]
        assert min(vals) < lo + 0.05 * (hi - lo) and max(vals) > hi - 0.05 * (hi - lo)  # the whole range
    assert {p["sequencing"] for _, p in pts} == {"sdf"}  # the order human drivers keep


def test_training_seeds_never_meet_validation_or_test_seeds(tmp_path: Path) -> None:
    # the seeds of every packaged validation / test / held-out sweep are reserved
    for name in ("paper_validation", "paper_table", "paper_heldout"):
        grid = read_toml(ROOT / "cavmerge" / "scenarios" / f"{name}.toml", "sweep")["grid"]["seed"]
        assert set(grid) <= RESERVED_SEEDS, name
    check_training_seeds((1000, 100_999))
    for bad in ((0, 3), (95, 100), (109, 150), (150, 250), (5, 5)):
        with pytest.raises(ConfigError, match=r"env\.study_seeds"):
            check_training_seeds(bad)
    with pytest.raises(ConfigError, match=r"env\.study_seeds"):
        env = env_config(episodes="fleet", study_seeds=[50, 150])
        FleetCollector(Scenario(), env)
    # a config file with them: one line naming the file and the key, exit 2
    bad = tmp_path / "bad.toml"
    bad.write_text('[env]\nepisodes = "fleet"\nstudy_seeds = [205, 300]\n')
    p = subprocess.run([sys.executable, "-m", "cavmerge.cli", "train", str(bad), "--out", str(tmp_path / "o")],
                       capture_output=True, text=True, timeout=120)  # fmt: skip
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1
    assert str(bad) in p.stderr and "env.study_seeds" in p.stderr and "205" in p.stderr
    assert not (tmp_path / "o").exists()
    for fleet in (
        {"rate_vps": [0.6, 0.1]},
        {"cav_share": [-0.1, 1.0]},
        {"sequencing": ["zip"]},
        {"sequencing": ["fifo_entry", "sdf"]},  # a FIFO order with human drivers: refused
    ):
        bad.write_text(
            '[env]\nepisodes = "fleet"\n[fleet]\n'
            + "".join(f"{k} = {json.dumps(v)}\n" for k, v in fleet.items())
        )
        with pytest.raises(ConfigError, match=rf"fleet\.{next(iter(fleet))}"):
            load_train_config(bad)


def _parallel_training(seed: int, n: int, probe=None):
    """``probe(collector)``: called after each batch fetched, while the workers run."""
    cfg = parse_train_config({**CONFIG, "seed": seed, "fleet": {**CONFIG["fleet"], "workers": 2}})
    env = FleetVecEnv(
        ParallelFleet(load_scenario(TINY), cfg.env_config(), 2, cfg.fleet.envelope(), seed=seed)
    )
    got: list = []
    fetch = env.collector.transitions

    def recording(model):
        out = fetch(model)
        got.extend(out)
        if probe is not None:
            probe(env.collector)
        return out

    env.collector.transitions = recording
    model = build_model(
        cfg.model_copy(update={"train": cfg.train.model_copy(update={"total_steps": n})}), env
    )
    model.set_logger(Logger(folder=None, output_formats=[]))
    try:
        model.learn(total_timesteps=n)
        counters = [dict(c) for c in env.collector.counters]
    finally:
        env.close()
    assert not env.collector._procs  # the workers are gone
    return model, got, counters


@pytest.mark.slow
def test_worker_processes_feed_the_buffer_in_a_fixed_order() -> None:
    n = 500
    model, got, counters = _parallel_training(7, n)
    assert {t.info["worker"] for t in got} == {0, 1}
    assert len(got) == sum(c["transitions"] for c in counters)  # every transition given was received
    assert sum(c["vehicle_steps"] for c in counters) == len(got)  # one per CAV-step (no breach)
    buf = model.replay_buffer
    assert buf.pos == n and len(model._fleet_pending) == len(got) - n
    for i, tr in enumerate(got[:n]):
        assert np.array_equal(buf.observations[i, 0], tr.obs) and np.array_equal(buf.actions[i, 0], tr.action)
        assert buf.rewards[i, 0] == np.float32(tr.reward) and bool(buf.dones[i, 0]) == tr.terminated
    assert model._n_updates > 0
    # the same seed: the same transitions in the same order (round-robin over the workers)
    model2, _, _ = _parallel_training(7, n)
    assert np.array_equal(model2.replay_buffer.observations[:n], buf.observations[:n])
    assert np.array_equal(model2.replay_buffer.actions[:n], buf.actions[:n])


@pytest.mark.slow
def test_the_workers_pipes_leave_nothing_in_the_temp_dir(tmp_path: Path, monkeypatch) -> None:
    """The actor's state and the RNG states cross the pipes as numpy arrays: a torch tensor
    would be shared through a file descriptor that multiprocessing hands over with a socket
    in a ``pymp-*`` folder of the temp dir, left there when the process is killed."""
    monkeypatch.setenv("TMPDIR", str(tmp_path))  # the spawned workers' temp dir
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # this process's
    seen: list[str] = []
    snapped: list[bool] = []

    def probe(collector) -> None:
        if len(snapped) < 2 and collector._procs:  # (the state's snapshots: worker -> learner)
            collector.exact_state()
            snapped.append(True)
        seen.extend(e.name for e in tmp_path.iterdir() if e.name.startswith("pymp-"))

    model, got, _ = _parallel_training(7, 500, probe)
    assert len(got) >= 500 and model._n_updates > 0 and snapped  # the actor's state was sent
    assert seen == []


RESUME_CONFIG = """\
name = "fleet-resume"
scenario = "{scenario}"
seed = 2
[train]
total_steps = 1600
eval_freq_steps = 400      # the prices move at each check: the stop and resume carry them
eval_episodes = 1
checkpoint_freq_steps = 400
keep_checkpoints = 2
log_interval_episodes = 5
progress_bar = false
[sac]
net_arch = [32, 32]
batch_size = 32
buffer_size = 5000
learning_starts = 200
train_freq_steps = 2
gradient_steps = 1
actor_delay_updates = 0
[fleet]
workers = 2
budget = "runs"            # time and fuel prices held to runs, as the shipped design's
budget_points = [[0.3, 1.0], [0.5, 1.0]]
budget_seeds = [1000, 1001]
budget_stat = "paired_median"
budget_per = "level"       # a price per demand level: tables in the journal, the workers, the state
[env]
episodes = "fleet"
time_cost = "progress"
time_price = "budget"
fuel_price = "budget"
fuel_budget_pct = -1.5
w_others_time = 1.0
others_waits = "all"
"""


@pytest.mark.slow
def test_an_interrupted_fleet_training_resumes(tmp_path: Path) -> None:
    cfg = tmp_path / "fleet.toml"
    cfg.write_text(RESUME_CONFIG.format(scenario=TINY.as_posix()))
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "cavmerge.cli", "train", str(cfg), "--out", str(out), "--quiet"]
    # SIGINT at its default, as from a terminal: an ignored one (a background shell's) is
    # inherited through exec and rightly kept, and the training would then finish (rc 0)
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=tempfile.gettempdir(), start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # fmt: skip
    try:
        deadline = time.monotonic() + 240
        while not (out / "checkpoints" / "sac_800_steps.zip").exists():
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()[1]
            time.sleep(0.2)
        os.kill(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, err
    stopped = latest_checkpoint(out).steps
    assert 800 <= stopped < 1600
    assert load_from_pkl(latest_checkpoint(out).replay_buffer).pos == stopped  # every transition kept
    assert not (out / "policy.zip").exists()
    # the scheduled checkpoints are exact (with their state), the interrupt's is not
    exact = [c.steps for c in list_checkpoints(out / "checkpoints") if c.exact]
    assert exact and exact[-1] % 400 == 0 and 0 <= stopped - exact[-1] <= 400, (exact, stopped)
    p = subprocess.run([*cmd[:-1], "--resume", str(out), "--quiet"], capture_output=True, text=True,
                       cwd=tempfile.gettempdir(), timeout=300)  # fmt: skip
    assert p.returncode == 0, p.stderr
    assert f"steps {exact[-1]} -> 1600" in p.stdout  # from the newest exact checkpoint
    buf = load_from_pkl(latest_checkpoint(out).replay_buffer)
    assert buf.pos == 1600 and latest_checkpoint(out).steps == 1600
    runs = json.loads((out / "train.json").read_text())["invocations"]
    assert [(r["steps_start"], r["steps_end"], r["interrupted"]) for r in runs] == [
        (0, stopped, True), (exact[-1], 1600, False),
    ]  # fmt: skip
    assert (out / "policy.zip").is_file() and math.isfinite(runs[-1]["wall_s"])
    assert [c.steps for c in list_checkpoints(out / "checkpoints")] == [1200, 1600]  # the stop's went
    # the stopped and resumed run IS the uninterrupted run: every tensor, every transition
    whole = tmp_path / "whole"
    p = subprocess.run([*cmd[:6], str(whole), "--quiet"], capture_output=True, text=True,
                       cwd=tempfile.gettempdir(), timeout=300)  # fmt: skip
    assert p.returncode == 0, p.stderr
    mine, theirs = _tensors(out / "policy.zip"), _tensors(whole / "policy.zip")
    assert mine.keys() == theirs.keys() and all(torch.equal(mine[k], theirs[k]) for k in mine)
    ref = load_from_pkl(latest_checkpoint(whole).replay_buffer)
    for name in ("observations", "next_observations", "actions", "rewards", "dones", "timeouts"):
        assert np.array_equal(getattr(buf, name), getattr(ref, name)), name
    progress = pd.read_csv(out / "progress.csv")["time/total_timesteps"]
    assert progress.is_monotonic_increasing  # the stop's rows after the exact checkpoint went
    # the prices moved at the checks, and the resumed run's are the uninterrupted run's
    from cavmerge.rl.sac import DualRateSAC

    st, ref_st = (DualRateSAC.load(f / "policy.zip", device="cpu").time_budget for f in (out, whole))
    assert st == ref_st and [e[0] for e in st["evaluations"]] == [0, 400, 800, 1200, 1600]
    assert len({e[2] for e in st["evaluations"]}) > 1 and len({e[2] for e in st["fuel_evaluations"]}) > 1
    assert st["levels"] == [0.3, 0.5] and st["level_prices"][0] != st["level_prices"][1]


def _tensors(path: Path) -> dict:
    """The networks of an SB3 model zip (its ``policy.pth``)."""
    with zipfile.ZipFile(path) as z:
        return torch.load(io.BytesIO(z.read("policy.pth")), map_location="cpu", weights_only=True)


@pytest.fixture(autouse=True, scope="module")
def _torch_cache_in_scratch():
    """torch's compile cache (made with the first optimiser) in a scratch folder, as training's."""
    from cavmerge.rl.train import torch_cache_scratch

    with torch_cache_scratch():
        yield
