"""Gymnasium environments of cavmerge (SPEC §7); importing this package registers them.

``gymnasium.make("cavmerge/ThreeVehicleMerge-v0", scenario=..., config=..., **overrides)``
builds `ThreeVehicleMergeEnv` and ``"cavmerge/StudyMerge-v0"`` `StudyMergeEnv` (each env
handles its time limit itself: ``max_episode_steps``, so no `TimeLimit` wrapper is
registered). Their settings are `HandEnvConfig` and `StudyEnvConfig` (`cavmerge.env.settings`,
a training config's ``[env]`` table; `env_config` builds either from a mapping).
"""

from __future__ import annotations

import gymnasium

from cavmerge.env.merge_env import (
    ENV_ID,
    OBS_NAMES,
    REWARD_TERMS,
    EpisodePlan,
    NeighbourPlan,
    ObservationEncoder,
    RewardScales,
    ThreeVehicleMergeEnv,
)

__all__ = [
    "ENV_ID",
    "OBS_NAMES",
    "REWARD_TERMS",
    "EpisodePlan",
    "NeighbourPlan",
    "ObservationEncoder",
    "RewardScales",
    "ThreeVehicleMergeEnv",
]

from cavmerge.env.settings import HandEnvConfig, StudyEnvConfig, env_config
from cavmerge.env.study_env import STUDY_ENV_ID, STUDY_REWARD_TERMS, StudyMergeEnv

__all__ += [
    "STUDY_ENV_ID",
    "STUDY_REWARD_TERMS",
    "HandEnvConfig",
    "StudyEnvConfig",
    "StudyMergeEnv",
    "env_config",
]

if ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ENV_ID, entry_point="cavmerge.env.merge_env:ThreeVehicleMergeEnv")
if STUDY_ENV_ID not in gymnasium.registry:
    gymnasium.register(id=STUDY_ENV_ID, entry_point="cavmerge.env.study_env:StudyMergeEnv")
