"""A sample that passes the CRC with a false LED flag must not move the clock fit.

The virtual firmware sends one sample (seq 150, LED on) with its LED flag cleared and a valid
CRC, through the real recorder: the recording keeps the sample (nothing in its values is
impossible) and marks the lone flip as an ``led_glitch`` event; the episode's clock fit is the
one of the same session without the flip, with a warning.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from helpers.benchmarks import load_benchmark

from rig.cli import run

FLIP_SEQ = 150


@pytest.fixture(scope="module")
def sessions(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    calibrate_memory = load_benchmark("bench_estimators").calibrate_memory

    from rig.sim.firmware import FaultConfig
    from rig.sim.session import simulate_session

    d = tmp_path_factory.mktemp("led_glitch")
    calibrate_memory(5, d / "cal.json")
    for name, faults in (("clean", None), ("flip", FaultConfig(led_flip_at_seq=FLIP_SEQ))):
        # the paper's single pulse: its two edges are all the clock fit has, so one false
        # edge would move it (a coded session's marks are checked in test_sync_coded)
        simulate_session(d / name, duration_s=4.0, seed=5, resolution=(160, 90),
                         camera_lead_s=0.5, faults=faults, sync="pulse")
    return {"root": d, "clean": d / "clean", "flip": d / "flip"}


def test_false_led_flag_is_ignored_by_the_clock_fit(sessions: dict[str, Path],
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    from dataset.build import build_episode
    from dataset.recording import Recording

    clean = Recording.open(sessions["clean"] / "recording.h5")
    flip = Recording.open(sessions["flip"] / "recording.h5")
    # the false flag is in the file, with its two edges, and marked
    assert bool(clean.led[FLIP_SEQ]) and not bool(flip.led[FLIP_SEQ])
    assert len(flip.events_of("led_off")) == 2 and len(flip.events_of("led_on")) == 2
    (g,) = flip.events_of("led_glitch")
    assert g.t_mcu_us == int(flip.t_mcu_us[FLIP_SEQ]) and g.detail["seq"] == FLIP_SEQ
    # the first led_off event is the false one: read as it comes, it would end the LED pulse
    assert flip.events_of("led_off")[0].t_mcu_us == g.t_mcu_us
    assert flip.led_edges_mcu_us() == clean.led_edges_mcu_us()
    assert flip.summary()["led_glitches"] == 1 and clean.summary()["led_glitches"] == 0

    res = {}
    for name in ("clean", "flip"):
        s = sessions[name]
        res[name] = build_episode(s / "recording.h5", sessions["clean"] / "video.mov",
                                  sessions["root"] / "cal.json", sessions["root"] / f"{name}.h5")
    a, b = res["clean"].sync, res["flip"].sync
    assert (b.offset_s, b.drift_ppm, b.mode) == (a.offset_s, a.drift_ppm, a.mode)
    assert (b.led_on_mcu_us, b.led_off_mcu_us) == (a.led_on_mcu_us, a.led_off_mcu_us)
    assert any("one-sample LED flip" in w for w in res["flip"].warnings)
    assert not any("one-sample LED flip" in w for w in res["clean"].warnings)

    assert run(["inspect", str(sessions["flip"] / "recording.h5"), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["led_glitches"] == 1
    assert summary["led_off_mcu_us"] == clean.summary()["led_off_mcu_us"]


@pytest.mark.parametrize(("dark", "block"), [(1, 1000), (1, 7), (3, 1000), (3, 7), (2, 13)])
def test_only_a_one_sample_flip_is_a_glitch(tmp_path: Path, dark: int, block: int) -> None:
    """A dark mark of 2 or more samples is the firmware's (coded sync marks last >= 3): its
    edges stay; a flip of exactly one sample is a glitch, also across write blocks."""
    import numpy as np

    from dataset.recording import Recording, RecordingWriter

    n = 600
    k = np.arange(n)
    led = k < 500
    led[200:200 + dark] = False
    path = tmp_path / f"r{dark}-{block}.h5"
    with RecordingWriter(path, attrs={"rate_hz": 100}) as w:
        for i in range(0, n, block):
            sl = slice(i, i + block)
            w.append(k[sl], 1000 + 10_000 * k[sl], np.zeros((k[sl].size, 2), int),
                     led[sl].astype(int), 10**9 + 10**7 * k[sl])
    rec = Recording.open(path)
    glitches = rec.events_of("led_glitch")
    on, off = rec.led_edges_mcu_us()
    assert on == 1000
    if dark == 1:
        assert len(glitches) == 1 and glitches[0].t_mcu_us == 1000 + 10_000 * 200
        assert off == 1000 + 10_000 * 500
    else:
        assert glitches == [] and off == 1000 + 10_000 * 200


def test_a_flip_next_to_a_gap_is_kept(tmp_path: Path) -> None:
    """With a sample lost next to it, a one-sample flip cannot be told from a real edge."""
    import numpy as np

    from dataset.recording import Recording, RecordingWriter

    k = np.array([*range(0, 200), *range(201, 400)])
    led = (k < 300) & (k != 202)
    with RecordingWriter(tmp_path / "g.h5", attrs={"rate_hz": 100}) as w:
        w.append(k, 1000 + 10_000 * k, np.zeros((k.size, 2), int), led.astype(int),
                 10**9 + 10**7 * k)
    rec = Recording.open(tmp_path / "g.h5")
    assert len(rec.events_of("led_glitch")) == 1  # 202 (201 and 203 are there) is a glitch
    k2 = np.array([*range(0, 200), *range(202, 400)])  # 200 and 201 lost: 202 has a gap before
    led2 = (k2 < 300) & (k2 != 202)
    with RecordingWriter(tmp_path / "g2.h5", attrs={"rate_hz": 100}) as w:
        w.append(k2, 1000 + 10_000 * k2, np.zeros((k2.size, 2), int), led2.astype(int),
                 10**9 + 10**7 * k2)
    assert Recording.open(tmp_path / "g2.h5").events_of("led_glitch") == []
