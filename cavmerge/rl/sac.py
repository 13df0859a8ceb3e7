"""The SAC variant cavmerge trains and runs: `DualRateSAC` (own module, so that the RL
controller loads a policy without importing the training code).

SB3 drives every optimiser from one ``learning_rate`` schedule and rewrites the
optimisers' rates on every training call; `DualRateSAC` overrides that one hook to hold
the actor's and the critics' optimisers at their own constant rates (paper: 1e-5 actor,
1e-4 critic), saved in the model so a loaded checkpoint keeps them.
"""

from __future__ import annotations

from typing import Any

import torch
from stable_baselines3 import SAC
from stable_baselines3.common.utils import update_learning_rate


class DualRateSAC(SAC):
    """SB3 SAC whose actor and critic optimisers keep their own constant learning rates.

    ``actor_lr`` and ``critic_lr`` [1/update] are set on the two optimisers when the
    model is built or loaded, and `_update_learning_rate` (which SB3 calls before every
    batch of gradient steps, and which would otherwise overwrite both with the one
    ``learning_rate`` schedule) sets them again; the schedule drives only the entropy
    coefficient's optimiser. Both rates are attributes, saved in every checkpoint.
    ``safety_breaches`` and ``mpc_infeasible_steps`` are running totals of the training
    env (kept by `EnvStatsCallback`, saved with the model so a resumed run counts on).
    """

    def __init__(self, *args: Any, actor_lr: float = 1e-5, critic_lr: float = 1e-4, **kwargs: Any) -> None:
        self.actor_lr = float(actor_lr)
        self.critic_lr = float(critic_lr)
        self.safety_breaches = 0
        self.mpc_infeasible_steps = 0
        self.observation_settings: dict[str, float] = {}  # the env's observation-scaling settings
        self.action_settings: dict[str, object] = {}  # the env's action map (`controllers.ActionMap`)
        # the actor's rate is 0 for this many gradient updates: the critics first learn the
        # value of the starting policy (a residual policy starts at its base controller)
        self.actor_delay_updates = 0
        super().__init__(*args, **kwargs)

    def _setup_model(self) -> None:
        super()._setup_model()
        self._apply_learning_rates()

    def _actor_rate(self) -> float:
        return 0.0 if self._n_updates < self.actor_delay_updates else self.actor_lr

    def _apply_learning_rates(self) -> None:
        update_learning_rate(self.actor.optimizer, self._actor_rate())
        update_learning_rate(self.critic.optimizer, self.critic_lr)

    def _update_learning_rate(self, optimizers: list[torch.optim.Optimizer] | torch.optim.Optimizer) -> None:
        ent_lr = self.lr_schedule(self._current_progress_remaining)
        for opt in optimizers if isinstance(optimizers, list) else [optimizers]:
            if opt is self.actor.optimizer:
                update_learning_rate(opt, self._actor_rate())
            elif opt is self.critic.optimizer:
                update_learning_rate(opt, self.critic_lr)
            else:
                update_learning_rate(opt, ent_lr)
        self.logger.record("train/actor_learning_rate", self._actor_rate())
        self.logger.record("train/critic_learning_rate", self.critic_lr)
        self.logger.record("train/ent_coef_learning_rate", ent_lr)

    def learning_rates(self) -> dict[str, float]:
        """The rates the optimisers hold now (every param group must agree)."""
        out = {}
        for name, opt in (("actor", self.actor.optimizer), ("critic", self.critic.optimizer)):
            rates = {float(g["lr"]) for g in opt.param_groups}
            assert len(rates) == 1, f"{name} optimiser param groups disagree: {rates}"
            out[name] = rates.pop()
        if self.ent_coef_optimizer is not None:
            out["ent_coef"] = float(self.ent_coef_optimizer.param_groups[0]["lr"])
        return out
