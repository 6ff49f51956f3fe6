"""The builder on rig.sim.session sessions (the rendered hand scene, the real recorder and the
virtual firmware), scored against truth.h5.

Short sessions (6 s of LED) at the scene's default 640x360 keep this under half a minute;
drift over 100 s is asserted on tests/test_ds_accuracy.py's sessions and measured on scene
sessions by benchmarks/bench_dataset.py --scene. Full-frame exposure (1/59.94 s): with the
scene's default 1/120 s shutter, edges falling into the unexposed half of a frame period can
only be placed to +/- 4.2 ms (docs/sync.md).
"""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from dataset.build import build_episode
from dataset.episode import Episode
from dataset.labels import frame_labels
from rig.sim import camera, session


@pytest.mark.slow
@pytest.mark.parametrize(("seed", "lead_s"), [(5, 1.2), (6, 2.5)])
def test_scene_session_edges_and_labels(tmp_path, seed: int, lead_s: float) -> None:
    e = camera.FRAME_PERIOD_S
    d = tmp_path / "s"
    session.simulate_session(d, duration_s=6.0, seed=seed, camera_lead_s=lead_s,
                             camera_params=camera.CameraParams(exposure_s=e))
    with h5py.File(d / "truth.h5", "r") as f:
        a = dict(f.attrs)
        frames_force = f["frames/force_N"][()]
        mcu_t = f["mcu/t_mcu_us"][()]
        mcu_force = f["mcu/force_N"][()]
        mcu_counts = f["mcu/counts"][()]
    r = build_episode(d / "recording.h5", d / "video.mov", None, tmp_path / "ep.h5", raw=True,
                      exposure_s=e)
    s = r.sync
    assert s.mode == "offset+drift"
    assert abs(s.led_on_video_s - a["led_on_video_s"]) <= 2e-3
    assert abs(s.led_off_video_s - a["led_off_video_s"]) <= 2e-3
    x, y, w, h = r.roi.as_tuple()
    lx, ly = a["led_px"]
    assert x <= lx <= x + w and y <= ly <= y + h
    # Labels apart from calibration: the true per-sample force through the fitted sync.
    ep = Episode.open(r.out)
    lab = frame_labels(
        frame_t_video_s=ep.t_video_s, exposure_s=e, sample_t_video_s=s.mcu_to_video_s(mcu_t),
        force=mcu_force, sample_flags=np.zeros(mcu_force.shape, np.uint8),
        led_on_video_s=s.led_on_video_s, led_off_video_s=s.led_off_video_s, fps=ep.fps,
        max_gap_s=0.015,
    )
    v = lab.valid & ep.valid
    assert v.sum() > 100
    err = np.abs(lab.force_N[v] - frames_force[v]).max()
    assert err <= 0.01 * np.ptp(frames_force), err
    # The raw labels are the recorder's counts: the copy in the episode matches the firmware.
    assert np.array_equal(ep.raw()["adc"].astype(np.int64), mcu_counts)
    assert ep.label_units == "adc_counts"
