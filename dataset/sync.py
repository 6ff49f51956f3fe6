"""Clock alignment: map MCU time to video time from the LED edges.

Model: ``t_video_s = offset_s + scale * t_mcu_us * 1e-6``; ``drift_ppm = (scale - 1) * 1e6``
(video seconds per MCU second, minus one; an MCU clock running fast by +x ppm gives a drift of
about -x ppm). With both edges seen on both clocks the two-point fit is exact (the residuals
are zero by construction); the check that the two files belong together is the spacing test:
the video spacing of the edges must equal the MCU spacing within the clock tolerance plus two
frames, and the MCU spacing must match the recording's ``led_ms``.

When the off edge is missing from the video (the camera stopped first) or from the recording
(recording stopped first), only the offset is fitted from the on edge, ``scale`` stays 1
(drift 0) and a warning says so: at 500 ppm the mapping then drifts by 0.5 ms per second
after the on edge. If one side shows the off edge and the other side should have seen it
but did not, the files do not belong together: :class:`SyncError`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from dataset.errors import SyncError

MODE_FULL = "offset+drift"
MODE_OFFSET = "offset-only"


@dataclass(frozen=True, kw_only=True)
class SyncResult:
    """MCU-to-video clock mapping and the evidence for it."""

    #: Video time (s) of MCU time 0.
    offset_s: float
    #: Video seconds per MCU second.
    scale: float
    #: "offset+drift" or "offset-only".
    mode: str
    led_on_mcu_us: int
    led_off_mcu_us: int | None
    led_on_video_s: float
    led_off_video_s: float | None
    #: Model minus measured video time of each edge used (s): (on,) or (on, off).
    residuals_s: tuple[float, ...]
    #: Recording's nominal LED on time (ms, MCU clock).
    led_ms: float
    #: Edge spacing on each clock (s) when both are known.
    spacing_mcu_s: float | None = None
    spacing_video_s: float | None = None
    warnings: tuple[str, ...] = field(default_factory=tuple)

    @property
    def drift_ppm(self) -> float:
        return (self.scale - 1.0) * 1e6

    def mcu_to_video_s(self, t_mcu_us: np.ndarray | int) -> np.ndarray:
        """Video-clock time (s) of MCU timestamps (us). Shape preserved."""
        t = np.asarray(t_mcu_us, dtype=np.float64)
        return self.offset_s + self.scale * (t * 1e-6)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["drift_ppm"] = self.drift_ppm
        d["residuals_s"] = list(self.residuals_s)
        d["warnings"] = list(self.warnings)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SyncResult:
        keys = {f for f in cls.__dataclass_fields__}
        kw = {k: v for k, v in d.items() if k in keys}
        kw["residuals_s"] = tuple(kw.get("residuals_s", ()))
        kw["warnings"] = tuple(kw.get("warnings", ()))
        return cls(**kw)


def fit_clock(
    *,
    on_mcu_us: int,
    off_mcu_us: int | None,
    on_video_s: float,
    off_video_s: float | None,
    led_ms: float,
    frame_period_s: float,
    video_end_s: float,
    mcu_end_us: int,
    tolerance_ppm: float = 5000.0,
    sample_period_s: float = 0.01,
) -> SyncResult:
    """Fit offset and drift from the LED edges on both clocks (see the module docstring).

    ``video_end_s``: end of the last frame's exposure; ``mcu_end_us``: last sample's time;
    ``tolerance_ppm``: how far the two clocks may disagree (a ceramic resonator: 0.5%).
    """
    tol = tolerance_ppm * 1e-6
    slack_s = 2 * frame_period_s + 2 * sample_period_s
    led_s = led_ms * 1e-3
    warnings: list[str] = []
    if off_mcu_us is not None:
        spacing_mcu = (off_mcu_us - on_mcu_us) * 1e-6
        if abs(spacing_mcu - led_s) > tol * led_s + 2 * sample_period_s:
            raise SyncError(
                f"the recording's LED was on for {spacing_mcu:.3f} s but its led_ms says "
                f"{led_s:.3f} s: the recording is damaged or not from this firmware"
            )
    else:
        spacing_mcu = None

    def mismatch(what: str) -> SyncError:
        return SyncError(
            f"LED spacing inconsistent: {what}; are the video and the recording from the same "
            f"session? (led_ms={led_ms:g})"
        )

    if off_video_s is not None:
        spacing_video = off_video_s - on_video_s
        expected = spacing_mcu if spacing_mcu is not None else led_s
        if abs(spacing_video - expected) > tol * expected + slack_s:
            raise mismatch(
                f"the video's LED was on for {spacing_video:.3f} s, the recording's for "
                f"{expected:.3f} s (tolerance {tolerance_ppm:g} ppm)"
            )
    else:
        spacing_video = None

    if spacing_mcu is not None and spacing_video is not None:
        scale = spacing_video / spacing_mcu
        offset = on_video_s - scale * on_mcu_us * 1e-6
        res_on = offset + scale * on_mcu_us * 1e-6 - on_video_s
        res_off = offset + scale * off_mcu_us * 1e-6 - off_video_s  # type: ignore[operator]
        return SyncResult(
            offset_s=offset,
            scale=scale,
            mode=MODE_FULL,
            led_on_mcu_us=int(on_mcu_us),
            led_off_mcu_us=int(off_mcu_us),  # type: ignore[arg-type]
            led_on_video_s=float(on_video_s),
            led_off_video_s=float(off_video_s),  # type: ignore[arg-type]
            residuals_s=(float(res_on), float(res_off)),
            led_ms=float(led_ms),
            spacing_mcu_s=spacing_mcu,
            spacing_video_s=spacing_video,
        )

    # Offset only: check that the missing edge really could not have been seen.
    if spacing_mcu is not None and spacing_video is None:
        latest = on_video_s + spacing_mcu * (1 + tol) + slack_s
        if video_end_s > latest:
            raise mismatch(
                f"the recording's LED went off {spacing_mcu:.3f} s after it lit, but the video "
                f"runs {video_end_s - on_video_s:.3f} s past the on edge without an off edge"
            )
        warnings.append(
            "the video ends before the LED went off: offset only, drift assumed 0 "
            f"(error grows by up to {tolerance_ppm * 1e-3:g} ms per s after the on edge)"
        )
    elif spacing_video is not None and spacing_mcu is None:
        rec_len = (mcu_end_us - on_mcu_us) * 1e-6
        if rec_len > spacing_video * (1 + tol) + slack_s:
            raise mismatch(
                f"the video's LED went off {spacing_video:.3f} s after it lit, but the recording "
                f"runs {rec_len:.3f} s past its on edge with the LED still on"
            )
        warnings.append(
            "the recording ends before the LED went off: offset only, drift assumed 0"
        )
    else:
        rec_len = (mcu_end_us - on_mcu_us) * 1e-6
        if rec_len > led_s * (1 + tol) + slack_s and video_end_s - on_video_s > led_s * (
            1 + tol
        ) + slack_s:
            raise mismatch("neither file shows the LED going off although both run long enough")
        warnings.append("no off edge in either file: offset only, drift assumed 0")
    offset = on_video_s - on_mcu_us * 1e-6
    return SyncResult(
        offset_s=offset,
        scale=1.0,
        mode=MODE_OFFSET,
        led_on_mcu_us=int(on_mcu_us),
        led_off_mcu_us=None if off_mcu_us is None else int(off_mcu_us),
        led_on_video_s=float(on_video_s),
        led_off_video_s=None if off_video_s is None else float(off_video_s),
        residuals_s=(0.0,),
        led_ms=float(led_ms),
        spacing_mcu_s=spacing_mcu,
        spacing_video_s=spacing_video,
        warnings=tuple(warnings),
    )
