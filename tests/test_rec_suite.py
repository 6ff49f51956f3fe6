"""The recorder suite (tests/helpers/recorder_suite.py) against the Python virtual firmware
(rig/sim/firmware.py, ``speed=0``: as fast as the host reads)."""

from __future__ import annotations

import pytest
from helpers.recorder_suite import RecorderSuite, RecTarget


class TestRecorderVirtual(RecorderSuite):
    """The suite against the Python virtual firmware."""

    @pytest.fixture
    def rec_target(self):
        from rig.sim.firmware import FaultConfig, VirtualFirmware

        started: list[VirtualFirmware] = []

        def make(*, rate_hz=100, speed=0.0, corrupt_rate=0.0, disconnect_at_s=None,
                 stall_at_s=None, stall_s=0.0, led_ms=100_000, seed=0) -> RecTarget:
            fw = VirtualFirmware(
                seed=seed, rate_hz=rate_hz, led_ms=led_ms, speed=speed,
                faults=FaultConfig(corrupt_rate=corrupt_rate, disconnect_at_s=disconnect_at_s,
                                   stall_at_s=stall_at_s, stall_s=stall_s),
            )
            url = fw.start()
            started.append(fw)
            return RecTarget(
                url=url,
                disconnect=fw.disconnect,
                truth=lambda: fw.truth,
                sent=lambda: int(fw.stats.samples_sent),
                real_time=speed > 0,
            )

        yield make
        for fw in started:
            fw.stop()
            assert fw.error is None, fw.error

