"""Reinforcement learning of θ (SPEC §8): SAC training and the RL controller.

The only package of cavmerge that imports torch / stable-baselines3. Importing the package
registers controller ``rl`` in `cavmerge.controllers` (its factory imports
`cavmerge.rl.controller`, and torch, only when an ``rl`` controller is built); the run
(`cavmerge.run.experiment`), the sweep and the CLI import it for that, and import
`cavmerge.rl.train` only when asked to train, so ``cavmerge run`` with a baseline never
pays for torch.

* `cavmerge.rl.train`      -- `train` in its phases (the module doc: the config's keys, the folder);
* `cavmerge.rl.train_config` -- the training config (TOML): `TrainConfig`, `load_train_config`;
* `cavmerge.rl.checkpoints` -- checkpoints and ``--resume``;
* `cavmerge.rl.callbacks` -- the SB3 callbacks of a training;
* `cavmerge.rl.sac`        -- `DualRateSAC` (SB3's SAC with an actor and a critic learning rate);
* `cavmerge.rl.controller` -- `RLController` (a `simulation.Controller`), `load_policy`;
* `cavmerge.rl.release`    -- policy release: reach copies, the validation rule, shipping;
* `cavmerge.rl.cli`        -- the ``train`` and ``policy`` subcommands (`add_train_parser`,
  `add_policy_parser`).
"""

from cavmerge import controllers

controllers.register(
    "rl",
    "cavmerge.rl.controller:make_rl_controller",
    "θ per CAV per step from a trained SAC policy",
    takes_policy=True,
)
