"""The issue's acceptance figures on 100 s synthetic sessions with known truth.

Own renderer (tests/test_ds_synth.py), several seeds, MCU clock error -500..+500 ppm, camera
started 1..10 s early, full-frame exposure (1/59.94 s). Asserted: LED edge time error <= 2 ms,
drift error <= 20 ppm, per-frame label error <= 1% of the force range apart from calibration
error (and <= 2% including this synthetic sensor's ADC quantisation). A half-frame exposure
(1/120 s) is checked against its own physical bound: an edge in the unexposed gap between
frames can only be placed in the gap (error up to a quarter frame).
"""

from __future__ import annotations

import pytest

from dataset.build import build_episode
from rig.sim.minisession import make_session, score

T = 1001 / 60000
CASES = [(21, -500.0, 1.0), (22, 500.0, 10.0)]


@pytest.mark.slow
@pytest.mark.parametrize(("seed", "ppm", "early"), CASES)
def test_sync_and_labels_meet_targets(tmp_path, seed: int, ppm: float, early: float) -> None:
    s = make_session(tmp_path / "s", seed=seed, ppm=ppm, camera_early_s=early,
                     led_ms=100_000, size=(192, 108), exposure_s=T)
    r = build_episode(s.recording, s.video, s.calibration, tmp_path / "ep.h5", exposure_s=T)
    m = score(s, r)
    assert r.sync.mode == "offset+drift"
    assert abs(m["on_err_ms"]) <= 2.0 and abs(m["off_err_ms"]) <= 2.0, m
    assert abs(m["drift_err_ppm"]) <= 20.0, m
    assert m["label_pipeline_pct"] <= 1.0, m
    assert m["label_full_pct"] <= 2.0, m
    assert m["valid_frames"] > 4000


@pytest.mark.slow
def test_half_frame_exposure_within_its_bound(tmp_path) -> None:
    e = 1 / 120
    s = make_session(tmp_path / "s", seed=24, ppm=-250.0, camera_early_s=3.0,
                     led_ms=100_000, size=(192, 108), exposure_s=e)
    r = build_episode(s.recording, s.video, s.calibration, tmp_path / "ep.h5", exposure_s=e)
    m = score(s, r)
    bound_ms = (T - e) / 2 * 1e3 + 1.0
    assert abs(m["on_err_ms"]) <= bound_ms and abs(m["off_err_ms"]) <= bound_ms, m
    assert abs(m["drift_err_ppm"]) <= 2 * bound_ms * 10, m  # over 100 s
    assert m["label_pipeline_pct"] <= 1.5, m
