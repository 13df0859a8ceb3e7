"""Gymnasium environments of cavmerge (SPEC §7); importing this package registers them.

``gymnasium.make("cavmerge/ThreeVehicleMerge-v0", scenario=..., config=..., **overrides)``
builds `ThreeVehicleMergeEnv` (the env handles its time limit itself:
``MergeEnvConfig.max_episode_steps``, so no `TimeLimit` wrapper is registered).
"""

from __future__ import annotations

import gymnasium

from cavmerge.env.merge_env import (
    ENV_ID,
    OBS_NAMES,
    REWARD_TERMS,
    EpisodePlan,
    MergeEnvConfig,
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
    "MergeEnvConfig",
    "NeighbourPlan",
    "ObservationEncoder",
    "RewardScales",
    "ThreeVehicleMergeEnv",
]

if ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ENV_ID, entry_point="cavmerge.env.merge_env:ThreeVehicleMergeEnv")
