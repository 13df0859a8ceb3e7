"""Reinforcement learning of θ (SPEC §8): SAC training and the RL controller.

The only package of cavmerge that imports torch / stable-baselines3; nothing here is
imported by the rest of the package at import time (the CLI and `experiment` import
`cavmerge.rl.train` / `cavmerge.rl.controller` only when they are asked to train or to
run the ``rl`` controller), so ``cavmerge run`` with a baseline never pays for torch.

* `cavmerge.rl.train`      -- the training config (TOML), `train`;
* `cavmerge.rl.sac`        -- `DualRateSAC` (SB3's SAC with an actor and a critic learning rate);
* `cavmerge.rl.controller` -- `RLController` (a `simulation.Controller`), `load_policy`;
* `cavmerge.rl.release`    -- policy release: reach copies, the validation rule, shipping;
* `cavmerge.rl.cli`        -- the ``train`` and ``policy`` subcommands (`add_train_parser`,
  `add_policy_parser`).
"""
