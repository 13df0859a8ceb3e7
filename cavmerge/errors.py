"""Errors a user can act on.

`CavmergeError` is the root. `ConfigError` is bad input (a scenario key, a
rate, a path): the CLI prints its message on one line and exits with code 2.
"""


class CavmergeError(Exception):
    """Base class of every error cavmerge raises on purpose."""


class ConfigError(CavmergeError, ValueError):
    """Bad user input: the message names the key, the value and what is allowed."""
