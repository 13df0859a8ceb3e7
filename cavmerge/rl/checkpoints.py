"""A training folder's checkpoints and resuming from them: `Checkpoint`, `list_checkpoints`,
`latest_checkpoint`, the check that a config may resume a folder, loading a checkpoint's
model and replay buffer (`cavmerge.rl.train` module doc: ``--resume``)."""

from __future__ import annotations

import logging
import pickle
import re
from dataclasses import dataclass
from pathlib import Path

import torch
from stable_baselines3.common.vec_env import VecEnv

from cavmerge.config import Scenario, flatten_dotted
from cavmerge.errors import ConfigError
from cavmerge.rl.sac import DualRateSAC
from cavmerge.rl.train_config import TrainConfig, load_train_config

log = logging.getLogger(__name__)


CKPT_PREFIX = "sac"
_CKPT_RE = re.compile(rf"^{CKPT_PREFIX}_(\d+)_steps\.zip$")
RESUME_STREAM = 2  # SeedSequence stream of a resumed training env's seed
# keys that may differ between a run's config.toml and the config of its --resume
RESUME_MAY_CHANGE = ("train.total_steps", "train.progress_bar", "device", "torch_threads", "fleet.workers")


# ------------------------------------------------------------------ checkpoints
@dataclass(frozen=True)
class Checkpoint:
    steps: int  # env steps trained when it was written
    model: Path  # the model's zip
    replay_buffer: Path  # its replay buffer (pickle)


def list_checkpoints(folder: Path) -> list[Checkpoint]:
    """The complete checkpoints (model zip and replay buffer) in ``folder``, oldest first."""
    out = []
    for p in folder.glob(f"{CKPT_PREFIX}_*_steps.zip") if folder.is_dir() else ():
        m = _CKPT_RE.match(p.name)
        if m is None:
            continue
        n = int(m.group(1))
        buf = folder / f"{CKPT_PREFIX}_replay_buffer_{n}_steps.pkl"
        if buf.is_file():
            out.append(Checkpoint(n, p, buf))
    return sorted(out, key=lambda c: c.steps)


def latest_checkpoint(run_dir: Path) -> Checkpoint:
    """The newest complete checkpoint of a training folder (or of its ``checkpoints/``)."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ConfigError(f"--resume {run_dir}: no such folder")
    folder = run_dir / "checkpoints" if (run_dir / "checkpoints").is_dir() else run_dir
    found = list_checkpoints(folder)
    if not found:
        raise ConfigError(
            f"--resume {run_dir}: no complete checkpoint ({CKPT_PREFIX}_<N>_steps.zip with its "
            f"{CKPT_PREFIX}_replay_buffer_<N>_steps.pkl) in {folder}"
        )
    return found[-1]


def _check_resumable(cfg: TrainConfig, scenario: Scenario, run_dir: Path) -> None:
    """Refuse a ``--resume`` whose config differs from the run's (beyond `RESUME_MAY_CHANGE`)."""
    old_path = run_dir / "config.toml"
    if not old_path.is_file():
        raise ConfigError(f"--resume {run_dir}: no config.toml (not a training folder written by train)")
    old = load_train_config(old_path)
    if old.load_scenario() != scenario:
        raise ConfigError(
            f"--resume {run_dir}: the scenario differs from the run's scenario.toml; "
            f"resume with its own config: {old_path}"
        )
    new_flat, old_flat = flatten_dotted(cfg.resolved()), flatten_dotted(old.resolved())
    for key in sorted(set(new_flat) | set(old_flat)):
        if key in RESUME_MAY_CHANGE:
            continue
        if new_flat.get(key) != old_flat.get(key):
            raise ConfigError(
                f"--resume {run_dir}: {key} = {new_flat.get(key)!r} differs from the run's "
                f"{old_flat.get(key)!r} (config.toml); only {', '.join(RESUME_MAY_CHANGE)} may change"
            )


def _load_checkpoint(
    ckpt: Checkpoint, env: VecEnv, device: torch.device, cls: type[DualRateSAC] = DualRateSAC
) -> DualRateSAC:
    """A checkpoint's model with its replay buffer, on ``env``; `ConfigError` if unreadable."""
    try:
        model = cls.load(ckpt.model, env=env, device=device)
        model.load_replay_buffer(ckpt.replay_buffer)
    except (
        ValueError,
        KeyError,
        OSError,
        EOFError,
        RuntimeError,
        AssertionError,
        pickle.UnpicklingError,
    ) as exc:
        raise ConfigError(f"--resume: checkpoint {ckpt.model} cannot be loaded: {_short(exc)}") from None
    return model


def _short(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or "(no message)"
    return f"{type(exc).__name__}: {text}"[:300]
