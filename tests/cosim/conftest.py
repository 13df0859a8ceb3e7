"""Shared fixtures of the SUMO-layer tests."""

from collections.abc import Iterator

import pytest

from cavmerge.cosim.bridge import SumoBridge


@pytest.fixture()
def bridge() -> Iterator[SumoBridge]:
    """A bridge that is closed after the test, so the next test can start SUMO again."""
    b = SumoBridge()
    try:
        yield b
    finally:
        b.close()
