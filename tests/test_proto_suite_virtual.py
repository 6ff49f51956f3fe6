"""The protocol suite (tests/helpers/protocol_suite.py) against the Python virtual firmware on a
pty."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import pytest
from helpers.protocol_suite import *  # noqa: F403


@pytest.fixture
def rig_url(virtual_firmware: Callable[..., Any]) -> Callable[[], str]:
    """A fresh virtual firmware per test, as fast as the host reads (speed 0)."""
    fw = virtual_firmware(speed=0.0, seed=11)
    return lambda: fw.port
