"""One timed round of the study env in this process, for `benchmarks/train_throughput.py --against`.

Runs under whatever ``cavmerge`` ``PYTHONPATH`` gives (a worktree of the revision compared
against): the study env of ``--config`` (a training config of that tree) with uniformly random
actions for ``--steps`` steps from ``reset(seed)``, resets included, and prints ONE line of
JSON: steps, wall and process CPU seconds, and the ``cavmerge`` package it imported. Only
APIs every revision since the study env has (``load_train_config``, ``StudyMergeEnv``).

    PYTHONPATH=TREE python benchmarks/study_env_child.py --config TREE/configs/X.toml --steps 400 --seed 0
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", type=Path, required=True)
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    import numpy as np
    import torch

    torch.set_num_threads(1)
    import cavmerge
    from cavmerge.env import StudyMergeEnv

    try:  # since the split of rl/train.py (8e15bd4); a revision before it has it in rl.train
        from cavmerge.rl.train_config import load_train_config
    except ImportError:
        from cavmerge.rl.train import load_train_config

    cfg = load_train_config(args.config)
    env = StudyMergeEnv(cfg.load_scenario(), config=cfg.env_config())
    rng = np.random.default_rng(args.seed)
    try:
        env.reset(seed=args.seed)
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(args.steps):
            a = rng.uniform(-1.0, 1.0, env.action_space.shape).astype(np.float32)
            _, _, terminated, truncated, _ = env.step(a)
            if terminated or truncated:
                env.reset()
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    finally:
        env.close()
    print(json.dumps({"steps": args.steps, "wall_s": wall, "cpu_s": cpu,
                      "cavmerge": str(Path(cavmerge.__file__).resolve().parent)}))  # fmt: skip


if __name__ == "__main__":
    main()
