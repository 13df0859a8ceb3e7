"""A training folder's checkpoints and resuming from them: `Checkpoint`, `list_checkpoints`,
`latest_checkpoint`, the check that a config may resume a folder, loading a checkpoint's
model and replay buffer (`cavmerge.rl.train` module doc: ``--resume``)."""

from __future__ import annotations

import logging
import pickle
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from stable_baselines3.common.vec_env import VecEnv

from cavmerge.config import Scenario, flatten_dotted
from cavmerge.errors import ConfigError
from cavmerge.io import atomic_save
from cavmerge.rl.sac import DualRateSAC
from cavmerge.rl.train_config import TrainConfig, load_train_config

log = logging.getLogger(__name__)


CKPT_PREFIX = "sac"
_CKPT_RE = re.compile(rf"^{CKPT_PREFIX}_(\d+)_steps\.zip$")
RESUME_STREAM = 2  # SeedSequence stream of a resumed training env's seed
EXACT_FORMAT = 1  # the layout of a fleet training's exact state (`FleetSAC.exact_state`)
# keys that may differ between a run's config.toml and the config of its --resume
RESUME_MAY_CHANGE = ("train.total_steps", "train.progress_bar", "device", "torch_threads", "fleet.workers")


# ------------------------------------------------------------------ checkpoints
@dataclass(frozen=True)
class Checkpoint:
    steps: int  # env steps trained when it was written
    model: Path  # the model's zip
    replay_buffer: Path  # its replay buffer (pickle)
    state: Path | None = None  # its exact state (fleet training: `FleetSAC.exact_state`), if any

    @property
    def exact(self) -> bool:
        """A resume from it continues the run bit for bit (`write_exact_state`)."""
        return self.state is not None


def state_path(folder: Path, steps: int) -> Path:
    return folder / f"{CKPT_PREFIX}_state_{steps}_steps.pkl"


def list_checkpoints(folder: Path) -> list[Checkpoint]:
    """The complete checkpoints (model zip and replay buffer) in ``folder``, oldest first."""
    out = []
    for p in folder.glob(f"{CKPT_PREFIX}_*_steps.zip") if folder.is_dir() else ():
        m = _CKPT_RE.match(p.name)
        if m is None:
            continue
        n = int(m.group(1))
        buf = folder / f"{CKPT_PREFIX}_replay_buffer_{n}_steps.pkl"
        state = state_path(folder, n)
        if buf.is_file():
            out.append(Checkpoint(n, p, buf, state if state.is_file() else None))
    return sorted(out, key=lambda c: c.steps)


def write_exact_state(path: Path, state: dict[str, Any]) -> None:
    """The exact state's pickle: a small header (its format, steps and fleet workers, read
    alone by `read_exact_header`) followed by the state."""
    header = {"format": state["format"], "workers": state["workers"]}

    def save(tmp: Path) -> None:
        with open(tmp, "wb") as f:
            pickle.dump(header, f, protocol=pickle.HIGHEST_PROTOCOL)
            pickle.dump(state, f, protocol=pickle.HIGHEST_PROTOCOL)

    atomic_save(save, path)


def read_exact_header(path: Path) -> dict[str, Any]:
    with open(path, "rb") as f:
        return pickle.load(f)


def read_exact_state(path: Path) -> dict[str, Any]:
    """The state `write_exact_state` wrote; `ConfigError` if unreadable."""
    try:
        with open(path, "rb") as f:
            pickle.load(f)
            return pickle.load(f)
    except (OSError, EOFError, pickle.UnpicklingError, AttributeError, ValueError) as exc:
        raise ConfigError(f"--resume: exact state {path} cannot be read: {_short(exc)}") from None


def resume_checkpoint(run_dir: Path, workers: int) -> tuple[Checkpoint, Checkpoint]:
    """(the checkpoint to resume from, the newest complete one): the newest EXACT checkpoint
    written with ``workers`` fleet workers if there is one -- the transitions after it are
    collected again, identically, so the run goes on as if never stopped -- else the newest
    complete one (a continuation: `cavmerge.rl.train`'s module doc)."""
    newest = latest_checkpoint(run_dir)
    folder = newest.model.parent
    for c in reversed(list_checkpoints(folder)):
        if c.state is None:
            continue
        try:
            header = read_exact_header(c.state)
        except (OSError, EOFError, pickle.UnpicklingError) as exc:
            log.warning("exact state %s unreadable (%s): not resumed from", c.state, _short(exc))
            continue
        if header.get("format") == EXACT_FORMAT and int(header.get("workers", -1)) == workers:
            return c, newest
        log.warning("exact state %s: format or fleet workers differ (%s): not resumed from", c.state, header)
    return newest, newest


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
