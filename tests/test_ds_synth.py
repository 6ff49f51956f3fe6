"""The small synthetic session generator (``rig.sim.minisession``) is self-consistent."""

from __future__ import annotations

from pathlib import Path

from rig.sim.minisession import make_session


def test_synth_session_is_consistent(tmp_path: Path) -> None:
    s = make_session(tmp_path / "s", led_ms=1000, camera_early_s=0.5, size=(96, 64))
    from dataset.recording import Recording

    rec = Recording.open(s.recording)
    on_us, off_us = rec.led_edges_mcu_us()
    assert off_us is not None
    assert abs(s.offset_s + s.scale * on_us * 1e-6 - s.led_on_video_s) < 1e-6
    assert abs(s.offset_s + s.scale * off_us * 1e-6 - s.led_off_video_s) < 1e-6
    import cv2

    cap = cv2.VideoCapture(str(s.video))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == s.t_frames_s.size
    cap.release()
