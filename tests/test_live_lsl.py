"""Lab Streaming Layer: the loopback config, the clock map, and `rig record --lsl` against the
virtual rig with a real pylsl inlet (a real outlet, a real `rig` process)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
from helpers.benchmarks import load_benchmark
from helpers.processes import kill_running

from rig.lsl import LOOPBACK_CONFIG, ClockMap

RIG = Path(sys.executable).parent / "rig"


def _resolve(pylsl, name: str, timeout_s: float = 60.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        found = pylsl.resolve_byprop("name", name, 1, 0.5)
        if found:
            return found[0]
    raise AssertionError(f"no LSL stream named {name!r} within {timeout_s} s")


def test_loopback_config_is_in_force() -> None:
    """The config every test runs with: IPv6 off, machine scope, 127.0.0.1 only; a stream is
    found through it and carries its session id (so liblsl read this very file)."""
    import pylsl

    assert os.environ["LSLAPICFG"] == str(LOOPBACK_CONFIG)
    text = LOOPBACK_CONFIG.read_text()
    for line in ("IPv6 = disable", "ResolveScope = machine", "MachineAddresses = {127.0.0.1}",
                 "KnownPeers = {127.0.0.1}"):
        assert line in text
    info = pylsl.StreamInfo("gripforce-cfg-check", "Test", 1, 10.0, pylsl.cf_float32, "cfgchk")
    outlet = pylsl.StreamOutlet(info)
    try:
        found = _resolve(pylsl, "gripforce-cfg-check")
        assert found.session_id() == "gripforce-loopback"
        assert found.hostname()
    finally:
        del outlet


def test_clock_map_follows_mcu_not_arrival() -> None:
    """Arrival = MCU time * (1 + 300 ppm) + 5 s + a jittery delay in batches of 5 samples:
    the map's stamps follow the true line within 1 ms after 1 s, arrivals do not."""
    rng = np.random.default_rng(0)
    t_mcu_us = np.arange(0, 20_000_000, 10_000, dtype=np.int64) + 123_456
    true_host = 5.0 + t_mcu_us * 1e-6 * (1 + 300e-6)
    delay = 0.0002 + rng.exponential(0.002, t_mcu_us.size)
    arrival = true_host + delay
    arrival = np.maximum.accumulate(arrival.reshape(-1, 5), axis=1)[:, -1:].repeat(5, 1).ravel()
    cm = ClockMap()
    stamps = []
    for i in range(0, t_mcu_us.size, 5):
        cm.update(t_mcu_us[i:i + 5], arrival[i:i + 5])
        stamps.append(cm.to_host_s(t_mcu_us[i:i + 5]))
    stamps = np.concatenate(stamps)
    after = t_mcu_us - t_mcu_us[0] >= 1_000_000
    err = np.abs(stamps - true_host)[after] - 0.0002  # the smallest delay is not knowable
    print(f"clock map: max |error| after 1 s {np.max(np.abs(err)) * 1e3:.3f} ms, "
          f"arrival jitter {np.std(arrival - true_host) * 1e3:.2f} ms, "
          f"drift {cm.drift_ppm:.1f} ppm")
    assert np.max(np.abs(err)) < 1e-3
    assert abs(cm.drift_ppm - 300) < 30
    assert np.std(arrival - true_host) > 1e-3  # the arrivals really were worse


def _starved_arrivals(seed: int, seconds: float = 20.0, ppm: float = 300.0):
    """100 Hz samples; arrival = MCU time * (1 + ppm) + 5 s + 0.2 ms + an exponential delay
    (2 ms mean, in order), read in batches of 5; and the reading thread starved for 100 ms
    at random (0.3 per second), once in the first second and once just after it: every batch
    due in a starved tenth of a second arrives at its end."""
    rng = np.random.default_rng(seed)
    t_mcu_us = np.arange(0, int(seconds * 1e6), 10_000, dtype=np.int64) + 123_456
    true_host = 5.0 + t_mcu_us * 1e-6 * (1 + ppm * 1e-6)
    arrival = np.maximum.accumulate(true_host + 0.0002 + rng.exponential(0.002, t_mcu_us.size))
    arrival = arrival.reshape(-1, 5)[:, -1:].repeat(5, 1).ravel()
    starts = true_host[0] + np.concatenate([[0.3, 1.05], np.cumsum(rng.exponential(3.3, 20))])
    for s0 in np.sort(starts):
        arrival = np.where((arrival >= s0) & (arrival < s0 + 0.1), s0 + 0.1, arrival)
    return t_mcu_us, true_host, arrival


def _batches(arrival: np.ndarray) -> list[tuple[int, int]]:
    edges = np.flatnonzero(np.diff(arrival) > 0) + 1
    return list(zip(np.r_[0, edges].tolist(), np.r_[edges, arrival.size].tolist(), strict=True))


@pytest.mark.parametrize("seed", range(5))
def test_clock_map_stamps_under_starvation(seed: int) -> None:
    """Heavy load: exponential delays plus 100 ms starvation bursts (host arrivals up to
    ~150 ms late). ``ClockMap.stamp`` follows the MCU line within 1 ms after 1 s (the
    smallest delay, 0.2 ms, is not knowable), stays monotonic, is never after a sample's
    arrival, and finds the drift; one late batch moves neither the line nor the stamps.
    (The least-squares line through block minima that came before missed 1 ms on seed 3.)"""
    t_mcu_us, true_host, arrival = _starved_arrivals(seed)
    late = arrival - true_host
    assert late.max() > 0.1 and np.mean(late > 0.02) > 0.3  # the arrivals really were bad
    cm = ClockMap()
    stamps = np.concatenate([cm.stamp(t_mcu_us[a:b], arrival[a:b])
                             for a, b in _batches(arrival)])
    after = t_mcu_us - t_mcu_us[0] >= 1_000_000
    err = (stamps - true_host - 0.0002)[after]
    print(f"clock map under starvation, seed {seed}: max |error| after 1 s "
          f"{np.max(np.abs(err)) * 1e3:.3f} ms, arrivals late by up to "
          f"{late.max() * 1e3:.0f} ms, drift {cm.drift_ppm:.1f} ppm")
    assert np.max(np.abs(err)) < 1e-3
    assert np.all(np.diff(stamps) >= 0) and np.all(stamps <= arrival)
    assert abs(cm.drift_ppm - 300) < 30
    # one batch 100 ms late, after 20 s of these: the line does not move, its samples are
    # stamped on the line
    line = (cm.slope, cm.offset_s)
    nxt = t_mcu_us[-1] + 10_000 * np.arange(1, 6)
    true_nxt = 5.0 + nxt * 1e-6 * (1 + 300e-6)
    s = cm.stamp(nxt, np.full(5, true_nxt[-1] + 0.1))
    assert (cm.slope, cm.offset_s) == line
    assert np.max(np.abs(s - true_nxt)) < 1e-3


def test_clock_map_bounds_the_drift() -> None:
    """Two seconds of arrivals all 30..60 ms late but the first: the points allow any drift
    from about zero up; the map's stays within its bound, so its stamps stay within that
    bound times the elapsed time of the true line (the least-squares line through the
    minima that came before had no bound)."""
    rng = np.random.default_rng(1)
    t_mcu_us = np.arange(0, 2_000_000, 10_000, dtype=np.int64)
    true_host = 1.0 + t_mcu_us * 1e-6
    arrival = true_host + 0.03 + rng.uniform(0, 0.03, t_mcu_us.size)
    arrival[0] = true_host[0] + 0.0002  # the first sample came quickly
    arrival = np.maximum.accumulate(arrival)
    for bound in (1000.0, 5000.0):
        cm = ClockMap(max_drift_ppm=bound)
        stamps = np.concatenate([cm.stamp(t_mcu_us[i:i + 5], arrival[i:i + 5])
                                 for i in range(0, t_mcu_us.size, 5)])
        assert abs(cm.drift_ppm) <= bound + 1e-6
        assert np.all(np.diff(stamps) >= 0) and np.all(stamps <= arrival)
        elapsed = (t_mcu_us - t_mcu_us[0]) * 1e-6
        assert np.all(np.abs(stamps - true_host) <= 0.0002 + bound * 1e-6 * elapsed + 1e-9)


def _inlet_script(name: str, out: Path, seconds: float) -> str:
    return textwrap.dedent(f"""
        import sys, time, numpy as np, pylsl
        found = []
        t0 = time.monotonic()
        while not found and time.monotonic() - t0 < 120:
            found = pylsl.resolve_byprop("name", {name!r}, 1, 0.5)
        inlet = pylsl.StreamInlet(found[0], max_buflen=30)
        inlet.open_stream(timeout=10)
        print("open", flush=True)
        end = time.monotonic() + {seconds}
        while time.monotonic() < end:
            inlet.pull_chunk(timeout=0.2)
        print("done", flush=True)
    """)


@pytest.mark.slow
def test_record_lsl_against_virtual_rig(tmp_path: Path, virtual_firmware) -> None:
    """`rig record --lsl` at 100 Hz for 15 s: an inlet sees 2 channels at 100 Hz with the
    recording's name in the metadata; its stamps are the MCU clock (a line, within 1 ms
    after the first second) and its values the recorded counts. A second consumer killed
    mid-stream changes nothing in the file."""
    import pylsl

    fw = virtual_firmware(speed=1.0, seed=3, clock_ppm=400.0)
    out = tmp_path / "rec.h5"
    name = f"gripforce-fsr-{os.getpid()}"
    rec = subprocess.Popen(
        [str(RIG), "record", "--port", fw.port, "-o", str(out), "--duration", "15", "--lsl",
         "--lsl-name", name],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    victim = None
    try:
        found = _resolve(pylsl, name)
        inlet = pylsl.StreamInlet(found, max_buflen=60, processing_flags=0)
        inlet.open_stream(timeout=10.0)
        info = inlet.info(timeout=5.0)
        assert info.channel_count() == 2
        assert info.nominal_srate() == pytest.approx(100.0)
        assert info.type() == "Force"
        desc = ET.fromstring(info.as_xml()).find("desc")
        labels = [c.findtext("label") for c in desc.find("channels")]
        units = {c.findtext("unit") for c in desc.find("channels")}
        assert labels == ["left", "right"] and units == {"counts"}
        assert desc.findtext("recording_file") == "rec.h5"
        # a second consumer, killed hard after a second
        victim = subprocess.Popen([sys.executable, "-c", _inlet_script(name, tmp_path, 30)],
                                  stdout=subprocess.PIPE, text=True)
        assert victim.stdout.readline().strip() == "open"
        time.sleep(1.0)
        victim.send_signal(signal.SIGKILL)
        victim.wait(timeout=5)
        victim.stdout.close()
        samples: list[list[float]] = []
        stamps: list[float] = []
        while True:
            chunk, ts = inlet.pull_chunk(timeout=1.0)
            samples += chunk
            stamps += ts
            if not chunk and rec.poll() is not None:
                break
        _, stderr = rec.communicate(timeout=30)
    finally:
        kill_running(rec, victim)
    assert rec.returncode == 0, stderr
    assert "0 chunks dropped" in stderr
    from dataset.recording import Recording

    r = Recording.open(out)
    s = r.summary()
    assert s["gaps"] == 0 and s["end_reason"] == "duration" and s["complete"]
    with __import__("h5py").File(out) as f:
        adc = f["fsr/adc"][()]
        t_mcu = f["fsr/t_mcu_us"][()]
        t_host = f["fsr/t_host_ns"][()] * 1e-9
    vals = np.asarray(samples)
    ts = np.asarray(stamps)
    k = vals.shape[0]
    assert k > 300, f"only {k} of {len(adc)} samples reached the inlet"
    # the inlet got the last k samples of the file, in order, unchanged
    assert np.array_equal(vals, adc[-k:].astype(float))
    t_mcu, t_host = t_mcu[-k:] * 1e-6, t_host[-k:]
    rate = (k - 1) / (ts[-1] - ts[0])
    assert rate == pytest.approx(100.0 * (1 + 400e-6), rel=2e-3)
    # stamps are a line of the MCU clock after the first second (of the recording)
    after = t_mcu - (t_mcu[0] - (len(adc) - k) * 0.01) >= 1.0
    fit = np.polyfit(t_mcu[after], ts[after], 1)
    resid = ts[after] - np.polyval(fit, t_mcu[after])
    arrival_resid = t_host[after] - np.polyval(np.polyfit(t_mcu[after], t_host[after], 1),
                                               t_mcu[after])
    lead = t_host - ts  # a stamp is never after its sample arrived, and not long before
    worst_ms = np.max(np.abs(resid)) * 1e3
    arrival_ms = np.max(np.abs(arrival_resid)) * 1e3
    print(f"record --lsl: {k} samples, rate {rate:.3f} Hz, stamp residual from the MCU line "
          f"max {worst_ms:.3f} ms (arrival times {arrival_ms:.3f} ms), slope-1 "
          f"{(fit[0] - 1) * 1e6:.0f} ppm, arrival - stamp "
          f"{np.min(lead) * 1e3:.2f}..{np.max(lead) * 1e3:.2f} ms")
    assert np.max(np.abs(resid)) < 1e-3
    assert np.min(lead) > -1e-3 and np.median(lead) < 0.05


def test_fsr_outlet_converts_to_newtons_and_names_the_session(tmp_path: Path) -> None:
    """With a calibration the FSR stream carries newtons (the calibration's own curve);
    a recording's session id (the coded sync's, when present) goes into the metadata."""
    calibrate_memory = load_benchmark("bench_estimators").calibrate_memory

    from dataset.calibration import Calibration
    from rig.lsl import FsrOutlet, newtons_function, session_id_of

    cal_path = calibrate_memory(2, tmp_path / "cal.json")
    out = FsrOutlet(to_newtons=newtons_function(cal_path))
    counts = np.array([[100, 200], [400, 800], [0, 1023]])
    rows = np.column_stack([np.array([10_000, 20_000, 30_000]), counts,
                            np.array([1_000_000_000, 1_010_000_000, 1_020_000_000])])
    values, stamps = out._convert(rows.astype(np.int64))
    expected, _ = Calibration.load(cal_path).apply(counts)
    np.testing.assert_allclose(values, expected)
    assert np.all(np.diff(stamps) > 0)
    assert session_id_of({"session_id": 0xDEADBEEF}) == "deadbeef"
    assert session_id_of({"subject": "s01"}) is None
    from dataset.errors import UsageError

    with pytest.raises(UsageError, match="no such file"):
        newtons_function(tmp_path / "missing.json")
