"""The protocol suite (tests/helpers/protocol_suite.py) against the real firmware ELF in simavr.

One harness (firmware/sim/build/gf_sim) serves the whole module, as fast as the host reads;
every open of its pty resets the simulated MCU, like the UNO's DTR auto-reset, so each test
starts from a freshly booted firmware.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

import pytest
from helpers.firmware_sim import SimHarness
from helpers.protocol_suite import *  # noqa: F403

pytestmark = pytest.mark.firmware


@pytest.fixture(scope="module")
def fw_harness(tmp_path_factory: pytest.TempPathFactory) -> Iterator[SimHarness]:
    harness = SimHarness(tmp_path_factory.mktemp("fw_suite"), speed=0, mv=(2000, 3000))
    with harness:
        yield harness
    assert "firmware crashed" not in harness.stderr()


@pytest.fixture
def rig_url(fw_harness: SimHarness) -> Callable[[], str]:
    assert fw_harness.proc is not None and fw_harness.proc.poll() is None, fw_harness.stderr()
    return lambda: fw_harness.port
