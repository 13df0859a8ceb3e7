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
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.vec_env import DummyVecEnv

from cavmerge.rl.train import EnvFactory, build_model, load_train_config, torch_cache_scratch

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(ROOT / "configs" / "train_sac.toml"))
    ap.add_argument("--env-steps", type=int, default=600, help="random-action env steps to time")
    ap.add_argument("--updates", type=int, default=300, help="gradient updates to time")
    ap.add_argument("--total", type=int, default=300_000, help="env steps of the projected run")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, help="torch threads (default: the config's torch_threads)")
    args = ap.parse_args()

    cfg = load_train_config(args.config)
    if args.threads is not None:
        cfg = cfg.model_copy(update={"torch_threads": args.threads})
    torch.set_num_threads(cfg.torch_threads)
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


if __name__ == "__main__":
    with torch_cache_scratch():  # torch's compile cache in a scratch folder, not left in the temp dir
        main()
