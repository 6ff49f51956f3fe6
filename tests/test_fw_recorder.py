"""The recorder suite (tests/helpers/recorder_suite.py) against the real firmware ELF in simavr.

Faults come from the harness: --corrupt-rate flips bits in host-bound bytes, --disconnect-at
(simulated seconds) closes the pty like a pulled cable, --stall-at/--stall-s freeze the board.
The harness knows no ground truth beyond its logs, so ``truth`` and ``sent`` are None and the
suite checks self-consistency.
"""

from __future__ import annotations

import pytest
from helpers.firmware_sim import SimHarness
from helpers.recorder_suite import RecorderSuite, RecTarget

pytestmark = pytest.mark.firmware


class TestRecorderSimavr(RecorderSuite):
    """The suite against firmware/build/gripforce.elf in gf_sim."""

    @pytest.fixture
    def rec_target(self, tmp_path):
        started: list[SimHarness] = []

        def make(*, rate_hz=100, speed=0.0, corrupt_rate=0.0, disconnect_at_s=None,
                 stall_at_s=None, stall_s=0.0, led_ms=100_000, seed=0) -> RecTarget:
            # rate_hz and led_ms are the recorder's to set (RecordConfig); the firmware boots
            # with its defaults at every open
            extra: list[str] = ["--seed", str(seed)]
            if stall_at_s is not None and stall_s > 0:
                extra += ["--stall-at", repr(float(stall_at_s)), "--stall-s", repr(float(stall_s))]
            if corrupt_rate:
                extra += ["--corrupt-rate", repr(float(corrupt_rate))]
            if disconnect_at_s is not None:
                extra += ["--disconnect-at", repr(float(disconnect_at_s))]
            h = SimHarness(tmp_path / f"sim{len(started)}", speed=speed, mv=(2600, 1400),
                           extra=tuple(extra))
            h.start()
            started.append(h)
            return RecTarget(url=h.port, disconnect=h.unplug, real_time=speed > 0)

        yield make
        for h in started:
            h.stop()
            assert "firmware crashed" not in h.stderr()
