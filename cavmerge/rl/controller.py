"""The RL controller: θ for every CAV from a trained SAC policy (paper: the RL-tuned MPC-CBF).

`RLController` implements `simulation.Controller`. Each step it encodes every CAV's
`VehicleView` with the training env's `ObservationEncoder` (the run's scenario gives the
geometry and vehicle limits, the policy file the observation margins it was trained
with), asks the policy for all CAVs' actions in ONE batched ``policy.predict`` call
(deterministic: the mean action squashed to [-1, 1]) and maps every action to θ with
the map its training env used (`controllers.ActionMap`, recorded in the policy file):
the affine `Theta.from_action` onto the scenario's θ bounds, or a multiplicative
residual on a base controller's θ (the gain schedule). θ is always inside the bounds.

A policy file is the SB3 model zip that ``cavmerge train`` writes (``policy.zip``, or
a checkpoint). `load_policy` checks that it is one and that its spaces are the env's
(14 observations, |θ| actions); anything else is a `ConfigError` with one line.
"""

from __future__ import annotations

import logging
import pickle
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from stable_baselines3.common.policies import BasePolicy

from cavmerge.config import Scenario
from cavmerge.control.theta import FALLBACK_RANDOM, Theta, fallback_candidates, preset
from cavmerge.controllers import ActionMap, ActionSettings, VehicleView
from cavmerge.env import OBS_NAMES, ObservationEncoder, StudyEnvConfig
from cavmerge.errors import ConfigError
from cavmerge.io import scratch_env_dir
from cavmerge.rl.sac import DualRateSAC

log = logging.getLogger(__name__)

# where the package's shipped policy lives (with its training config and curves beside it)
DEFAULT_POLICY = Path(__file__).resolve().parents[1] / "policies" / "sac" / "policy.zip"
# what a policy file that records no setting of its map meant when it was written: the
# affine map (a file from before residual maps), every field moved, the residual on θ (from
# before ``residual_on``); a file records every setting since
_UNRECORDED = {"action_map": "absolute", "residual_fields": (), "residual_on": "theta"}
_OBS = StudyEnvConfig.model_fields  # the observation margins' defaults (both envs share them)
_LOAD_ERRORS = (
    ValueError,
    KeyError,
    OSError,
    EOFError,
    RuntimeError,
    TypeError,
    AttributeError,
    ImportError,
    AssertionError,  # SB3 asserts on a zip without its "data" entry
    zipfile.BadZipFile,
    pickle.UnpicklingError,
)


@dataclass(frozen=True)
class TrainedPolicy:
    """A loaded policy and the observation settings it was trained with."""

    path: Path
    policy: BasePolicy  # SB3 SAC policy (actor + critics), on the CPU, eval mode
    obs_margin_m: float  # ``[env] obs_margin_m`` of its training env [m]
    obs_heading_margin_rad: float  # ``[env] obs_heading_margin_rad`` [rad]
    actions: ActionSettings  # its training env's action map (`controllers.ActionSettings`)
    # κ in (0, 1]: the share of its trained reach a residual policy is run with -- its
    # actions a become κ·a, i.e. ``residual_scale ** κ`` per unit action (1 = as trained;
    # `write_reach` sets it, chosen on validation seeds like a checkpoint)
    residual_reach: float = 1.0
    # the θ fallback (`write_fallback` sets it): a CAV whose solve with the policy's θ is
    # infeasible is solved again with the θ of the policy's zero action, then with each of
    # `cavmerge.control.theta.fallback_candidates` (`RLController.fallback_thetas`)
    theta_fallback: bool = False

    @property
    def action_map(self) -> str:
        return self.actions.action_map

    @property
    def residual_base(self) -> str:
        return self.actions.residual_base

    @property
    def residual_scale(self) -> float:
        return self.actions.residual_scale

    @property
    def residual_fields(self) -> tuple[str, ...]:
        return self.actions.residual_fields

    @property
    def residual_on(self) -> str:
        return self.actions.residual_on

    @property
    def effective_scale(self) -> float:
        """The residual map's factor per unit action as run: ``residual_scale ** residual_reach``."""
        return float(self.residual_scale**self.residual_reach)

    def run_settings(self) -> ActionSettings:
        """The map as run: `actions` with the reach applied to its scale."""
        return replace(self.actions, residual_scale=self.effective_scale)


def _is_reach(value: object) -> bool:
    """Whether ``value`` is a reach: a number (not a bool) in (0, 1]."""
    return isinstance(value, (int, float)) and not isinstance(value, bool) and 0 < value <= 1


def load_policy(path: str | Path) -> TrainedPolicy:
    """Load a policy file written by ``cavmerge train``; `ConfigError` (one line) if it is
    missing, unreadable, not an SB3 model or made for other observation/action spaces."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"policy file not found: {p}")
    try:
        # loading builds SAC's optimisers, which import torch._dynamo: that makes torch's
        # compile cache folder, $TMPDIR/torchinductor_<user>, and leaves it in the temp dir
        # unless TORCHINDUCTOR_CACHE_DIR points elsewhere: here at a scratch folder, removed
        with scratch_env_dir("TORCHINDUCTOR_CACHE_DIR", "cavmerge_torch_"):
            model = DualRateSAC.load(p, device="cpu")
    except _LOAD_ERRORS as exc:
        text = " ".join(str(exc).split())[:200] or "(no message)"
        raise ConfigError(
            f"policy file {p} cannot be loaded (not a policy.zip written by cavmerge train?): "
            f"{type(exc).__name__}: {text}"
        ) from None
    obs_shape = getattr(model.observation_space, "shape", None)
    act_shape = getattr(model.action_space, "shape", None)
    if obs_shape != (len(OBS_NAMES),) or act_shape != (Theta.size(),):
        raise ConfigError(
            f"policy file {p} was trained for observations {obs_shape} and actions {act_shape}; "
            f"this cavmerge needs ({len(OBS_NAMES)},) and ({Theta.size()},)"
        )
    obs = getattr(model, "observation_settings", None) or {}
    acts = dict(getattr(model, "action_settings", None) or {})
    reach = acts.pop("residual_reach", 1.0)
    if not _is_reach(reach):
        raise ConfigError(f"policy file {p}: residual_reach must be a number in (0, 1], got {reach!r}")
    fallback = acts.pop("theta_fallback", False)
    if not isinstance(fallback, bool):
        raise ConfigError(f"policy file {p}: theta_fallback must be true or false, got {fallback!r}")
    if acts.pop("residual_floor", None):  # a knob of earlier designs, no longer applied
        raise ConfigError(
            f"policy file {p}: trained with residual_floor, which this cavmerge no longer applies"
        )
    known = {**_UNRECORDED, **{k: v for k, v in acts.items() if v is not None}}
    try:
        actions = ActionSettings(**{k: tuple(v) if isinstance(v, list) else v for k, v in known.items()})
    except (ConfigError, TypeError) as exc:
        raise ConfigError(f"policy file {p}: its action settings are not valid: {exc}") from None
    policy = model.policy
    policy.set_training_mode(False)
    return TrainedPolicy(
        path=p,
        policy=policy,
        obs_margin_m=float(obs.get("obs_margin_m", _OBS["obs_margin_m"].default)),
        obs_heading_margin_rad=float(
            obs.get("obs_heading_margin_rad", _OBS["obs_heading_margin_rad"].default)
        ),
        actions=actions,
        residual_reach=float(reach),
        theta_fallback=fallback,
    )


def _load_model(src: str | Path) -> DualRateSAC:
    """The model of a checked policy file, torch's compile cache in a scratch folder
    (`load_policy`'s note): a library caller's temp dir is left as it was."""
    with scratch_env_dir("TORCHINDUCTOR_CACHE_DIR", "cavmerge_torch_"):
        return DualRateSAC.load(Path(src), device="cpu")


def write_reach(
    src: str | Path, dst: str | Path, reach: float = 1.0, fields: Sequence[str] | None = None
) -> Path:
    """Write ``dst``: the policy file ``src`` run with ``residual_reach = reach`` and, if
    ``fields`` is given, moving only those of its residual fields (the others stay at the
    base controller's value), atomically; its network, training state and every other
    setting unchanged. Only for a residual policy; ``reach`` in (0, 1]; ``fields`` a
    non-empty subset of the fields it moves. `ConfigError` otherwise."""
    from cavmerge.io import atomic_save

    if not _is_reach(reach):
        raise ConfigError(f"--reach must be a number in (0, 1], got {reach!r}")
    trained = load_policy(src)  # checks the file first
    if trained.action_map != "residual":
        raise ConfigError(
            f"policy file {src}: residual_reach is for a residual policy, not {trained.action_map!r}"
        )
    settings: dict[str, object] = {"residual_reach": float(reach)}
    if fields is not None:
        moved = trained.residual_fields or Theta.names()
        if not fields or any(f not in moved for f in fields):
            raise ConfigError(
                f"--fields must be a non-empty subset of the policy's {list(moved)}, got {list(fields)}"
            )
        settings["residual_fields"] = [f for f in moved if f in fields]
    model = _load_model(src)
    model.action_settings = {**model.action_settings, **settings}
    return atomic_save(model.save, dst)


def write_fallback(src: str | Path, dst: str | Path, on: bool = True) -> Path:
    """Write ``dst``: the policy file ``src`` run with the θ fallback on (or off), every other
    setting and the networks unchanged (`TrainedPolicy.theta_fallback`); atomically."""
    from cavmerge.io import atomic_save

    load_policy(src)  # checks the file first
    model = _load_model(src)
    model.action_settings = {**model.action_settings, "theta_fallback": bool(on)}
    return atomic_save(model.save, dst)


def write_average(srcs: Sequence[str | Path], dst: str | Path) -> Path:
    """Write ``dst``: the policy file whose every network tensor (actor, critics, target
    critics) is the mean of those of the policy files ``srcs``, atomically; every other
    setting and the training state are the last file's, and ``averaged_from`` names the
    files. `ConfigError` unless they are policies of the same design (action settings and
    network shapes)."""
    from cavmerge.io import atomic_save

    if len(srcs) < 2:
        raise ConfigError(f"average: two or more policy files, got {len(srcs)}")
    first = load_policy(srcs[0])  # checks each file first
    for src in srcs[1:]:
        if load_policy(src).action_map != first.action_map:
            raise ConfigError(f"average: {src} maps actions otherwise than {srcs[0]}")
    models = [_load_model(src) for src in srcs]
    states = [m.policy.state_dict() for m in models]
    for src, m, st in zip(srcs[1:], models[1:], states[1:], strict=True):
        same = st.keys() == states[0].keys() and all(st[k].shape == states[0][k].shape for k in st)
        if not same or m.action_settings != models[0].action_settings:
            raise ConfigError(f"average: {src} is not a policy of the design of {srcs[0]}")
    mean = {
        k: (
            torch.stack([st[k] for st in states]).mean(0)
            if states[0][k].is_floating_point()
            else states[-1][k]
        )
        for k in states[0]
    }
    model = models[-1]
    model.policy.load_state_dict(mean)
    model.averaged_from = [str(src) for src in srcs]
    return atomic_save(model.save, dst)


class RLController:
    """θ per CAV per step from a trained policy (see the module doc).

    ``policy_path``: a policy file, or None for the shipped one (`DEFAULT_POLICY`).
    ``scenario``: the run's scenario (observation scaling and θ bounds).
    """

    name = "rl"

    def __init__(self, policy_path: str | Path | None, scenario: Scenario) -> None:
        path = DEFAULT_POLICY if policy_path is None else Path(policy_path)
        if policy_path is None and not path.is_file():
            raise ConfigError(
                f"no trained policy ships with this cavmerge yet ({path}); train one with "
                "`cavmerge train configs/train_sac_residual_r2.toml` and pass its policy.zip"
            )
        # one small forward pass per step: extra threads only contend (one SUMO/MPC per process,
        # several processes per machine in a sweep; 2 threads on a busy 2-core machine were
        # measured 8-14x slower for SAC updates)
        torch.set_num_threads(1)
        self.trained = load_policy(path)
        self.policy_path = path
        self.encoder = ObservationEncoder.from_scenario(
            scenario, self.trained.obs_margin_m, self.trained.obs_heading_margin_rad
        )
        self.bounds = scenario.theta_bounds_params()
        self.action_map = ActionMap(scenario, self.trained.run_settings())
        # the simulation tries `fallback_thetas` on an infeasible solve where it is not None
        self.fallback_thetas = self._fallback_thetas if self.trained.theta_fallback else None
        self._candidates = (
            fallback_candidates(preset("conservative"), FALLBACK_RANDOM, self.bounds)
            if self.trained.theta_fallback
            else []
        )

    def actions(self, views: Sequence[VehicleView]) -> np.ndarray:
        """The policy's deterministic actions, shape (len(views), |θ|), in [-1, 1]."""
        if not views:
            return np.zeros((0, Theta.size()))
        obs = np.stack([self.encoder.encode(v) for v in views])  # (n, 14) float32
        actions, _ = self.trained.policy.predict(obs, deterministic=True)
        return np.asarray(actions, dtype=float).reshape(len(views), Theta.size())

    def thetas(self, views: Sequence[VehicleView]) -> list[Theta]:
        return self.action_map.thetas(views, self.actions(views))

    def _fallback_thetas(self, view: VehicleView) -> list[Theta]:
        """The θ fallback of a CAV whose solve with the policy's θ was infeasible, in the
        order they are tried: the θ of the policy's zero action (the schedule its residual
        moves; the affine map's middle of the bounds), then `fallback_candidates` around the
        conservative preset (the θ oracle's list, `studies/theta_oracle.py`)."""
        return [self.action_map.thetas([view], np.zeros((1, Theta.size())))[0], *self._candidates]


def make_rl_controller(scenario: Scenario, policy: Path | None) -> RLController:
    """The registry's factory of controller ``rl`` (`cavmerge.controllers`)."""
    return RLController(policy, scenario)
