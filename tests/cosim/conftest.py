"""Shared fixtures of the SUMO-layer tests."""

from collections.abc import Iterator

import pytest


@pytest.fixture()
def bridge() -> Iterator:
    """A bridge that is closed after the test, so the next test can start SUMO again.
    (libsumo is imported here, not at collection: `test_traffic` needs no SUMO.)"""
    from cavmerge.cosim.bridge import SumoBridge

    b = SumoBridge()
    try:
        yield b
    finally:
        b.close()
