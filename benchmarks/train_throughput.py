"""SAC training throughput on this CPU: env steps/s, gradient updates/s, projected wall time.

Measures, in this process, with the training config's settings (default
``configs/train_sac.toml``) and ``torch.set_num_threads(torch_threads)`` (1 by default):

* env steps/s of ``cavmerge/ThreeVehicleMerge-v0`` with uniformly random actions,
  resets included (each step: θ -> MPC-CBF solve of the ego, neighbours, plant, SUMO);
* the policy's action per env step (``model.predict`` on one observation, stochastic,
  as SB3's rollout collection does) [ms];
* gradient updates/s of `DualRateSAC` (actor and critics of ``sac.net_arch``) at
  ``sac.batch_size``, sampled from a replay buffer filled with random transitions;
* one checkpoint (model zip + replay buffer of ``sac.buffer_size``) [s].

and projects the wall time of a ``--total`` step run (default 300 000, the paper's) at the
config's update-to-data ratio (``gradient_steps / train_freq_steps``), with its
evaluations (``eval_episodes`` every ``eval_freq_steps``, at the measured episode length)
and checkpoints; the run is serial (SB3: collect, then update), so the parts add up.
Prints the numbers, then ONE line of JSON.

    python benchmarks/train_throughput.py [--config configs/train_sac.toml] [--env-steps 600]
        [--updates 300] [--total 300000] [--threads N]

Fleet mode (a config with ``[env] episodes = "fleet"``, e.g. ``configs/train_sac_fleet.toml``;
issue 27): in this process, ``--rounds`` alternated rounds of (a) the study env of
``--study-config`` (default ``configs/train_sac_residual_r2.toml``, today's training env)
for ``--study-steps`` random-action steps from a fresh run, resets included, and (b) the
`FleetCollector` for ``--fleet-sim-steps`` co-simulation steps of a fresh run at a drawn
envelope point, random actions (libsumo holds one simulation per process, so each round
starts a run of each); medians of the rounds' rates: ``transitions_per_s`` (the fleet's),
``study_env_steps_per_s`` (one transition each) and their ratio. Then the fleet config's
SAC updates/s, a short real training (``--train-steps`` transitions through `FleetSAC`:
collection with the policy, updates at the config's update-to-data ratio from a tenth of
it on) and a checkpoint of the full-size buffer; the projection of ``train.total_steps``
(or ``--total``) is the short run's time per transition (its untrained tenth topped up
with updates) x the total, plus the evaluations (at the study env's measured rate, 65-step
episodes) and checkpoints, with the sum of the parts (collection + updates) beside it.

Rates are given per second of wall time and per second of process CPU time (the workers'
CPU included with ``--workers``): on a shared machine the wall time is mostly time-slicing.
``--against REV`` (e.g. ``3a47cb2``, main when issue 27 was filed) also times, each round,
the study env of git revision REV on a temporary worktree of it (its own code and its own
``configs/train_sac_residual_r2.toml``, in a fresh process: `benchmarks/study_env_child.py`)
and adds ``transitions_ratio_vs_against`` (the fleet's transitions/s over REV's study-env
steps/s) and its per-CPU-second twin: the throughput against the study env as it was.

    python benchmarks/train_throughput.py --config configs/train_sac_fleet.toml [--rounds 5]
        [--workers N] [--against REV]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
import trees  # benchmarks/trees.py, beside this script
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.vec_env import DummyVecEnv

from cavmerge.rl.train import EnvFactory, build_model, torch_cache_scratch
from cavmerge.rl.train_config import load_train_config

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(ROOT / "configs" / "train_sac.toml"))
    ap.add_argument(
        "--study-config",
        default=str(ROOT / "configs" / "train_sac_residual_r2.toml"),
        help="fleet mode: the study-env training config measured beside the fleet",
    )
    ap.add_argument("--rounds", type=int, default=5, help="fleet mode: alternated rounds")
    ap.add_argument("--study-steps", type=int, default=400, help="fleet mode: study env steps per round")
    ap.add_argument(
        "--fleet-sim-steps", type=int, default=300, help="fleet mode: co-simulation steps per round"
    )
    ap.add_argument(
        "--train-steps", type=int, default=6000, help="fleet mode: transitions of the short training"
    )
    ap.add_argument("--env-steps", type=int, default=600, help="random-action env steps to time")
    ap.add_argument("--updates", type=int, default=300, help="gradient updates to time")
    ap.add_argument(
        "--total", type=int, help="env steps of the projected run (300 000; fleet: train.total_steps)"
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, help="torch threads (default: the config's torch_threads)")
    ap.add_argument("--workers", type=int, help="fleet mode: collection workers (default: fleet.workers)")
    ap.add_argument(
        "--against",
        metavar="REV",
        help="fleet mode: also time the study env of git revision REV (its tree and study config) each round",
    )
    args = ap.parse_args()

    cfg = load_train_config(args.config)
    if args.threads is not None:
        cfg = cfg.model_copy(update={"torch_threads": args.threads})
    torch.set_num_threads(cfg.torch_threads)
    if cfg.env_config().episodes == "fleet":
        if args.workers is not None:
            cfg = cfg.model_copy(update={"fleet": cfg.fleet.model_copy(update={"workers": args.workers})})
        fleet_main(args, cfg)
        return
    args.total = 300_000 if args.total is None else args.total
    scenario, env_cfg = cfg.load_scenario(), cfg.env_config()
    vec = DummyVecEnv([EnvFactory(scenario, env_cfg)])
    env = vec.envs[0]
    try:
        # --- env steps with random actions (resets included)
        rng = np.random.default_rng(args.seed)
        env.reset(seed=args.seed)
        lengths, n_ep = [], 0
        t0 = time.perf_counter()
        for _ in range(args.env_steps):
            a = rng.uniform(-1.0, 1.0, env.action_space.shape).astype(np.float32)
            _, _, terminated, truncated, _ = env.step(a)
            n_ep += 1
            if terminated or truncated:
                lengths.append(n_ep)
                n_ep = 0
                env.reset()
        env_s = time.perf_counter() - t0
        env_sps = args.env_steps / env_s
        ep_len = float(np.mean(lengths)) if lengths else float(env_cfg.max_episode_steps)
        print(
            f"env: {env_sps:.1f} steps/s ({args.env_steps} steps, {len(lengths)} episodes "
            f"of {ep_len:.1f} steps)"
        )

        # --- SAC model of the config; random transitions in its replay buffer
        model = build_model(cfg, vec, "cpu")
        model.set_logger(Logger(folder=None, output_formats=[]))
        s = cfg.sac
        buf = model.replay_buffer
        n_fill = max(4 * s.batch_size, 1000)
        for _ in range(n_fill):
            obs = rng.uniform(-1, 1, (1, 14)).astype(np.float32)
            nxt = rng.uniform(-1, 1, (1, 14)).astype(np.float32)
            act = rng.uniform(-1, 1, (1, env.action_space.shape[0])).astype(np.float32)
            buf.add(obs, nxt, act, np.array([rng.normal()]), np.array([False]), [{}])
        obs1 = rng.uniform(-1, 1, (1, 14)).astype(np.float32)
        for _ in range(20):
            model.predict(obs1, deterministic=False)
        t0 = time.perf_counter()
        n_pred = 500
        for _ in range(n_pred):
            model.predict(obs1, deterministic=False)
        predict_ms = (time.perf_counter() - t0) / n_pred * 1e3
        print(f"policy action: {predict_ms:.3f} ms per env step")

        model.train(gradient_steps=10, batch_size=s.batch_size)  # warm-up
        t0 = time.perf_counter()
        model.train(gradient_steps=args.updates, batch_size=s.batch_size)
        upd_s = time.perf_counter() - t0
        ups = args.updates / upd_s
        arch = "x".join(map(str, s.net_arch))
        print(
            f"updates: {ups:.1f} gradient updates/s (SAC {arch}, batch {s.batch_size}, "
            f"{cfg.torch_threads} torch thread(s))"
        )

        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            model.save(Path(tmp) / "m.zip")
            model.save_replay_buffer(Path(tmp) / "b.pkl")
            ckpt_s = time.perf_counter() - t0
            ckpt_mb = sum(p.stat().st_size for p in Path(tmp).iterdir()) / 1e6
        print(f"checkpoint: {ckpt_s:.2f} s, {ckpt_mb:.0f} MB (buffer of {s.buffer_size} transitions)")
    finally:
        vec.close()

    # --- projection (serial: collect, then update)
    total, utd = args.total, s.updates_per_step
    n_updates = max(total - s.learning_starts, 0) * utd
    t_env = total / env_sps
    t_act = max(total - s.learning_starts, 0) * predict_ms / 1e3
    t_upd = n_updates / ups
    n_eval = total // cfg.train.eval_freq_steps if cfg.train.eval_freq_steps else 0
    t_eval = n_eval * cfg.train.eval_episodes * ep_len * (1.0 / env_sps + predict_ms / 1e3)
    t_ckpt = (total // cfg.train.checkpoint_freq_steps + 1) * ckpt_s
    t_total = t_env + t_act + t_upd + t_eval + t_ckpt
    print(
        f"projected {total} steps (update-to-data {utd:g}: {n_updates:.0f} updates): "
        f"{t_total / 3600:.2f} h = env {t_env / 3600:.2f} h + actions {t_act / 3600:.2f} h + "
        f"updates {t_upd / 3600:.2f} h + eval {t_eval / 3600:.2f} h + checkpoints {t_ckpt / 3600:.3f} h"
    )
    out = {
        "config": os.path.relpath(Path(args.config).resolve(), ROOT),
        "cpu": platform.processor() or platform.machine(),
        "torch": torch.__version__,
        "torch_threads": cfg.torch_threads,
        "env_steps_per_s": round(env_sps, 2),
        "episode_len_steps": round(ep_len, 1),
        "predict_ms": round(predict_ms, 3),
        "net_arch": list(s.net_arch),
        "batch_size": s.batch_size,
        "updates_per_s": round(ups, 2),
        "update_to_data": utd,
        "checkpoint_s": round(ckpt_s, 3),
        "projected_steps": total,
        "projected_wall_h": round(t_total / 3600, 3),
        "projected_env_h": round(t_env / 3600, 3),
        "projected_updates_h": round(t_upd / 3600, 3),
        "projected_eval_h": round(t_eval / 3600, 3),
    }
    print(json.dumps(out))


def _updates_per_s(cfg, vec, n_updates: int, rng: np.random.Generator) -> float:
    """Gradient updates/s of ``cfg``'s SAC on a buffer of random transitions."""
    model = build_model(cfg, vec, "cpu")
    model.set_logger(Logger(folder=None, output_formats=[]))
    s, buf = cfg.sac, model.replay_buffer
    for _ in range(max(4 * s.batch_size, 1000)):
        buf.add(
            rng.uniform(-1, 1, (1, 14)).astype(np.float32), rng.uniform(-1, 1, (1, 14)).astype(np.float32),
            rng.uniform(-1, 1, (1, vec.action_space.shape[0])).astype(np.float32), np.array([rng.normal()]),
            np.array([False]), [{}],
        )  # fmt: skip
    model.actor_delay_updates = 0
    model.train(gradient_steps=10, batch_size=s.batch_size)  # warm-up
    t0 = time.perf_counter()
    model.train(gradient_steps=n_updates, batch_size=s.batch_size)
    return n_updates / (time.perf_counter() - t0)


def _study_child(tree: Path, steps: int, seed: int) -> dict:
    """One study-env round on ``tree`` in a fresh process (`benchmarks/study_env_child.py`)."""
    cfg = tree / "configs" / "train_sac_residual_r2.toml"
    args = [str(ROOT / "benchmarks" / "study_env_child.py"), "--config", str(cfg)]
    return trees.child_json([*args, "--steps", str(steps), "--seed", str(seed)], tree, "study env")


def fleet_main(args: argparse.Namespace, cfg) -> None:
    """Fleet mode (``[env] episodes = "fleet"``): the collector beside the study env, alternated
    in this process (libsumo: one simulation at a time, so each round starts a fresh run of
    each), the SAC updates of the fleet config, a short real training run, the projection."""
    from types import SimpleNamespace

    from cavmerge.env import StudyMergeEnv
    from cavmerge.rl.fleet import FleetCollector, FleetVecEnv, ParallelFleet
    from cavmerge.rl.train import train_env_of

    study_cfg = load_train_config(args.study_config)
    rng = np.random.default_rng(args.seed)
    scenario, env_cfg = cfg.load_scenario(), cfg.env_config()
    collector = FleetCollector(scenario, env_cfg, envelope=cfg.fleet.envelope(), seed=args.seed)
    workers = cfg.fleet.workers
    probe = build_model(cfg, FleetVecEnv(collector), "cpu")
    fake = SimpleNamespace(
        num_timesteps=0, learning_starts=1, policy_kwargs=probe.policy_kwargs, actor=probe.actor
    )
    study = StudyMergeEnv(study_cfg.load_scenario(), config=study_cfg.env_config())
    study_sps, fleet_tps, fleet_per_step = [], [], []
    study_cpu, fleet_cpu, against_sps, against_cpu = [], [], [], []
    trees_open = contextlib.ExitStack()  # REV's worktree, removed at the end of the rounds
    base_tree, against_commit = None, None
    if args.against:
        base_tree, against_commit = trees_open.enter_context(trees.worktree(args.against))
    try:
        for r in range(args.rounds):
            # the study env with random actions, resets (and their waits) included
            study.reset(seed=args.seed + r)
            t0, c0 = time.perf_counter(), time.process_time()
            for _ in range(args.study_steps):
                a = rng.uniform(-1.0, 1.0, study.action_space.shape).astype(np.float32)
                _, _, terminated, truncated, _ = study.step(a)
                if terminated or truncated:
                    study.reset()
            study_sps.append(args.study_steps / (time.perf_counter() - t0))
            study_cpu.append(args.study_steps / (time.process_time() - c0))
            study.close()
            if base_tree is not None:  # REV's study env, in a process on its own tree
                rec = _study_child(base_tree, args.study_steps, args.seed + r)
                against_sps.append(rec["steps"] / rec["wall_s"])
                against_cpu.append(rec["steps"] / rec["cpu_s"])
            # the fleet with random actions: a fresh run of a drawn envelope point
            n = 0
            if workers == 0:
                t0, c0 = time.perf_counter(), time.process_time()
                for _ in range(args.fleet_sim_steps):
                    n += len(collector.step())
                fleet_tps.append(n / (time.perf_counter() - t0))
                fleet_cpu.append(n / (time.process_time() - c0))
                fleet_per_step.append(n / args.fleet_sim_steps)
                collector._close_run()
            else:  # timed from the first batch on (the workers' start and imports left out)
                pf = ParallelFleet(scenario, env_cfg, workers, cfg.fleet.envelope(), seed=args.seed + r)
                try:
                    for _ in range(workers):  # every worker started and reported once
                        pf.transitions(fake)
                    k0, c0 = pf.total("sim_steps"), pf.total_cpu_s() + time.process_time()
                    t0 = time.perf_counter()
                    while pf.total("sim_steps") - k0 < args.fleet_sim_steps * workers:
                        n += len(pf.transitions(fake))
                    fleet_tps.append(n / (time.perf_counter() - t0))
                    # the workers' CPU (as of their last batch) and the learner's
                    fleet_cpu.append(n / (pf.total_cpu_s() + time.process_time() - c0))
                    fleet_per_step.append(pf.total("transitions") / pf.total("sim_steps"))
                finally:
                    pf.close()
            print(
                f"round {r}: study env {study_sps[-1]:.1f} steps/s, fleet {fleet_tps[-1]:.1f} transitions/s "
                f"({fleet_per_step[-1]:.1f} per co-simulation step, {collector.run})"
            )
    finally:
        study.close()
        collector.close()
        trees_open.close()
    tps, sps = float(np.median(fleet_tps)), float(np.median(study_sps))
    tps_cpu, sps_cpu = float(np.median(fleet_cpu)), float(np.median(study_cpu))
    print(
        f"median: fleet ({workers} worker process(es)) {tps:.1f} transitions/s, study env {sps:.1f} "
        f"steps/s: {tps / sps:.1f}x; per CPU second {tps_cpu:.1f} vs {sps_cpu:.1f}: {tps_cpu / sps_cpu:.1f}x"
    )
    against: dict[str, object] = {}
    if against_sps:
        a_sps, a_cpu = float(np.median(against_sps)), float(np.median(against_cpu))
        against = {
            "against": args.against,
            "against_commit": against_commit,
            "study_env_against_steps_per_s": round(a_sps, 1),
            "study_env_against_steps_per_cpu_s": round(a_cpu, 1),
            "transitions_ratio_vs_against": round(tps / a_sps, 2),
            "transitions_cpu_ratio_vs_against": round(tps_cpu / a_cpu, 2),
        }
        print(f"study env at {args.against}: {a_sps:.1f} steps/s ({a_cpu:.1f} per CPU s): fleet "
              f"{tps / a_sps:.1f}x (per CPU s {tps_cpu / a_cpu:.1f}x)")  # fmt: skip

    vec = train_env_of(cfg, scenario, env_cfg)
    ups = _updates_per_s(cfg, vec, args.updates, rng)
    s = cfg.sac
    print(f"updates: {ups:.1f}/s (SAC {'x'.join(map(str, s.net_arch))}, batch {s.batch_size}, "
          f"{cfg.torch_threads} torch thread(s))")  # fmt: skip

    # a short real training: collection with the policy, updates at the config's ratio, checkpoint
    n_train = args.train_steps
    short = cfg.model_copy(
        update={
            "sac": s.model_copy(
                update={"learning_starts": n_train // 10, "buffer_size": n_train, "actor_delay_updates": 0}
            )
        }
    )
    model = build_model(short, vec, "cpu")
    model.set_logger(Logger(folder=None, output_formats=[]))
    t0 = time.perf_counter()
    model.learn(total_timesteps=n_train)
    train_s = time.perf_counter() - t0
    vec.close()
    train_tps = n_train / train_s
    # measured at the short run's update share: (n - learning_starts) / n of its steps trained
    utd = s.updates_per_step
    frac = (n_train - n_train // 10) / n_train
    per_t = train_s / n_train  # s per transition, updates at utd over `frac` of them
    t_upd_short = (n_train - n_train // 10) * utd / ups
    per_t_full = per_t + (1 - frac) * utd / ups  # as if every transition were trained on
    print(f"short training: {n_train} transitions in {train_s:.1f} s ({train_tps:.1f}/s; "
          f"of it ~{t_upd_short:.1f} s of updates at update-to-data {utd:g})")  # fmt: skip

    with tempfile.TemporaryDirectory() as tmp:
        big = build_model(cfg, FleetVecEnv(FleetCollector(scenario, env_cfg, seed=args.seed)), "cpu")
        t0 = time.perf_counter()
        big.save(Path(tmp) / "m.zip")
        big.save_replay_buffer(Path(tmp) / "b.pkl")
        ckpt_s = time.perf_counter() - t0
        del big

    total = args.total if args.total is not None else cfg.train.total_steps
    t_train = total * per_t_full
    n_eval = total // cfg.train.eval_freq_steps if cfg.train.eval_freq_steps else 0
    ep_len = 65.0  # [steps] a study episode of the paper scenario (the evaluation's)
    t_eval = n_eval * cfg.train.eval_episodes * ep_len / sps
    t_ckpt = (total // cfg.train.checkpoint_freq_steps + 1) * ckpt_s
    t_total = t_train + t_eval + t_ckpt
    t_parts = total / tps + total * utd / ups
    print(
        f"projected {total} transitions: {t_total / 3600:.2f} h = training {t_train / 3600:.2f} h "
        f"(from the short run) + eval {t_eval / 3600:.2f} h + checkpoints {t_ckpt / 3600:.3f} h; "
        f"from the parts (collection + updates): {t_parts / 3600:.2f} h"
    )
    out = {
        "config": os.path.relpath(Path(args.config).resolve(), ROOT),
        "study_config": os.path.relpath(Path(args.study_config).resolve(), ROOT),
        "cpu": platform.processor() or platform.machine(),
        "torch": torch.__version__,
        "torch_threads": cfg.torch_threads,
        "load_avg_1min": round(os.getloadavg()[0], 2),
        "rounds": args.rounds,
        "fleet_workers": workers,
        "transitions_per_s": round(tps, 1),
        "study_env_steps_per_s": round(sps, 1),
        "transitions_ratio": round(tps / sps, 2),
        "transitions_per_cpu_s": round(tps_cpu, 1),
        "study_env_steps_per_cpu_s": round(sps_cpu, 1),
        "transitions_cpu_ratio": round(tps_cpu / sps_cpu, 2),
        **against,
        "transitions_per_sim_step": round(float(np.median(fleet_per_step)), 2),
        "updates_per_s": round(ups, 2),
        "net_arch": list(s.net_arch),
        "batch_size": s.batch_size,
        "update_to_data": utd,
        "training_transitions_per_s": round(train_tps, 1),
        "training_short_steps": n_train,
        "checkpoint_s": round(ckpt_s, 3),
        "projected_steps": total,
        "projected_wall_h": round(t_total / 3600, 3),
        "projected_parts_h": round(t_parts / 3600, 3),
        "projected_eval_h": round(t_eval / 3600, 3),
    }
    print(json.dumps(out))


if __name__ == "__main__":
    with torch_cache_scratch():  # torch's compile cache in a scratch folder, not left in the temp dir
        main()
