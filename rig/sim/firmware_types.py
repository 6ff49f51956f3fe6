"""What the virtual firmware (:class:`rig.sim.firmware.VirtualFirmware`) is set up with and
reports: its version and limits, the faults to inject, the truth log and its counters."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FW_VERSION = "1.1.0"
LED_MS_MAX = 86_400_000
RATE_MIN_HZ, RATE_MAX_HZ = 10, 1000


def period_us_for(rate_hz: int) -> int:
    """The firmware's sample period for ``rate_hz``: whole Timer1 counts of 4 us."""
    return 4 * ((250_000 + rate_hz // 2) // rate_hz)


@dataclass(frozen=True, kw_only=True)
class FaultConfig:
    """Faults to inject. Times are true (simulated) seconds since the firmware started."""

    # probability that a byte of a SAMPLE frame is replaced by another value; 0 = off
    corrupt_rate: float = 0.0
    # also corrupt REPLY/ERROR/HELLO frames (commands may then time out on the host)
    corrupt_replies: bool = False
    # at this true time the output stops for `stall_s` (like a USB hiccup); None = never
    stall_at_s: float | None = None
    # length of the stall: true seconds when speed > 0, wall seconds when speed == 0
    stall_s: float = 0.0
    # at this true time the pty master closes (like pulling the cable); None = never
    disconnect_at_s: float | None = None
    # probability that a byte of a SAMPLE frame is lost on the link (never sent); 0 = off
    drop_rate: float = 0.0
    # the sample with this seq (first stream only) goes out with its LED flag inverted and a
    # valid CRC: a corruption the CRC cannot see (tests of the one-sample LED flip rule)
    led_flip_at_seq: int | None = None

    def __post_init__(self) -> None:
        if not 0.0 <= self.corrupt_rate <= 1.0:
            raise ValueError(f"corrupt_rate must be 0..1, got {self.corrupt_rate!r}")
        if not 0.0 <= self.drop_rate <= 1.0:
            raise ValueError(f"drop_rate must be 0..1, got {self.drop_rate!r}")
        if self.stall_s < 0:
            raise ValueError(f"stall_s must be >= 0, got {self.stall_s!r}")
        for name in ("stall_at_s", "disconnect_at_s"):
            v = getattr(self, name)
            if v is not None and v < 0:
                raise ValueError(f"{name} must be >= 0 or None, got {v!r}")


@dataclass(frozen=True)
class Truth:
    """What the virtual firmware sent, one row per SAMPLE frame put on the wire.

    Arrays: ``t_true_s`` (N,) true time of the tick; ``t_mcu_us`` (N,) int64 unwrapped MCU time
    of the tick (the wire value is this mod 2^32); ``force_N`` (N, 2) true force at the A0 and
    the A1 conversion; ``counts`` (N, 2) int; ``seq`` (N,) int; ``led`` (N,) bool; ``corrupted``
    (N,) bool (bytes of that frame were corrupted on purpose); ``stream`` (N,) int (0 for the
    first ``start`` since boot, 1 for the next, ...)."""

    t_true_s: np.ndarray
    t_mcu_us: np.ndarray
    force_N: np.ndarray
    counts: np.ndarray
    seq: np.ndarray
    led: np.ndarray
    corrupted: np.ndarray
    stream: np.ndarray

    def __len__(self) -> int:
        return int(self.t_true_s.size)


@dataclass
class FirmwareStats:
    """Counters of the virtual firmware."""

    commands: int = 0
    samples_sent: int = 0
    samples_dropped: int = 0
    frames_corrupted: int = 0
    bytes_corrupted: int = 0
    #: SAMPLE frames that lost bytes on the link (drop_rate), and the bytes lost
    frames_dropped_bytes: int = 0
    bytes_dropped: int = 0
    #: sample frames damaged by either fault (each is lost to the host)
    frames_damaged: int = 0
    stalls: int = 0
    disconnects: int = 0
    led_flips: int = 0
    bytes_out: int = 0
