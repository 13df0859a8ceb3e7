"""cavmerge: RL-tuned MPC-CBF control of connected and automated vehicles at a merge."""

__version__ = "0.1.0"
