"""The protocol suite against a real rig: ``pytest --port /dev/ttyACM0 -m hardware``.

Skipped without ``--port`` (see tests/conftest.py)."""

from __future__ import annotations

from collections.abc import Callable

import pytest
from helpers.protocol_suite import *  # noqa: F403

pytestmark = pytest.mark.hardware


@pytest.fixture
def rig_url(port_option: str | None) -> Callable[[], str]:
    assert port_option, "run with --port URL"
    return lambda: port_option
