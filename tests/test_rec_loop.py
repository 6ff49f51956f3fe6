"""The recorder loop against an in-memory fake rig (no port, no threads): stop reasons, limits,
stalls, device loss, full disk, camera timestamps, the CLI's live view and inspect."""

from __future__ import annotations

import json
import shutil
import threading
import time
from collections import namedtuple
from dataclasses import dataclass, field

import cv2
import numpy as np
import pytest

from dataset import recording as recmod
from dataset.errors import FormatError, UsageError
from dataset.recording import Recording
from rig.errors import FirmwareMismatchError, RigConnectionError
from rig.recorder import RecordConfig, RecordStatus, check_firmware, record


@dataclass(frozen=True)
class _S:
    seq: int
    t_mcu_us: int
    adc0: int
    adc1: int
    flags: int
    t_host_ns: int


@dataclass(frozen=True)
class _Ev:
    kind: str
    t_host_ns: int
    detail: dict = field(default_factory=dict)


@dataclass(frozen=True)
class _Info:
    firmware_version: str = "1.0.0"
    protocol_version: int = 1
    rate_hz: int = 100
    led_ms: int = 100000
    led_pin: int = 7
    baud: int = 115200
    build: str = "test"
    text: str = "gripforce fw=1.0.0 proto=1"


class FakeRig:
    """Serves a scripted stream: ``per_read`` samples per read, optional drop/stall/loss."""

    def __init__(self, *, per_read=50, t0_us=2**32 - 2_000_000, lose_after=None, drop=(),
                 stall_at=None, stall_s=0.0, fw="1.0.0", led_ms=None, events_at=None):
        self.per_read = per_read
        self.t0_us = t0_us
        self.lose_after = lose_after
        self.drop = set(drop)
        self.stall_at = stall_at
        self.stall_s = stall_s
        self.fw = fw
        self.led_ms = led_ms
        self.events_at = events_at or {}
        self.k = 0
        self.rate = 100
        self.started = False
        self.stopped = False
        self.closed = False
        self.lost = False
        self.pending_events: list[_Ev] = []
        self.is_streaming = False

    def info(self):
        return _Info(firmware_version=self.fw, rate_hz=self.rate)

    def set_rate(self, hz):
        self.rate = hz

    def start(self, led_ms=None):
        self.started = True
        self.is_streaming = True
        self.led_ms = led_ms

    def stop(self):
        self.stopped = True
        self.is_streaming = False
        return {"samples": self.k, "overflows": 0}

    def close(self):
        self.closed = True

    def poll_events(self):
        out, self.pending_events = self.pending_events, []
        return out

    def read(self, timeout_s=0.1, max_samples=None):
        if self.lost:
            raise RigConnectionError("device disconnected (EOF on the port)")
        if not self.is_streaming:
            return []
        if self.stall_at is not None and self.stall_at <= self.k < self.stall_at + 1:
            time.sleep(self.stall_s)
            self.stall_at = None
        out = []
        period = 1_000_000 // self.rate
        for _ in range(self.per_read):
            k = self.k
            self.k += 1
            if k in self.events_at:
                self.pending_events.extend(self.events_at[k])
            if k in self.drop:
                continue
            led = int(self.led_ms is None or k * period < self.led_ms * 1000)
            out.append(_S(k % 65536, (self.t0_us + k * period) % 2**32, k % 1024,
                          (3 * k) % 1024, led, time.monotonic_ns()))
            if self.lose_after is not None and self.k >= self.lose_after:
                self.lost = True
                break
        return out


def _cfg(tmp_path, **kw):
    kw.setdefault("output", tmp_path / "r.h5")
    return RecordConfig(port="fake://", **kw)


def _run(tmp_path, rig, **kw):
    statuses: list[RecordStatus] = []
    stop = kw.pop("stop", None)
    res = record(_cfg(tmp_path, **kw), stop=stop, on_status=statuses.append,
                 rig_factory=lambda c: rig)
    return res, statuses


def test_duration_on_the_mcu_clock_exact_samples(tmp_path):
    rig = FakeRig(per_read=137)
    res, statuses = _run(tmp_path, rig, duration_s=30.0, led_ms=10_000)
    assert res.ok and res.end_reason == "duration"
    assert res.n_samples == 3000
    assert rig.started and rig.stopped and rig.closed and rig.led_ms == 10_000
    rec = Recording.open(res.path)
    assert rec.complete and rec.n_samples == 3000
    assert np.array_equal(np.diff(rec.t_mcu_us), np.full(2999, 10_000))  # across the u32 wrap
    on, off = rec.led_edges_mcu_us()
    assert off - on == 10_000_000
    kinds = [e.kind for e in rec.events]
    assert kinds[0] == "start" and kinds[-1] == "stop" and "gap" not in kinds
    assert rec.events[-1].detail["reason"] == "duration"
    assert rec.attrs["firmware_version"] == "1.0.0" and rec.attrs["rate_hz"] == 100
    assert rec.attrs["start_utc"] and rec.attrs["t_host_start_ns"] > 0
    assert statuses and statuses[-1].n_samples == 3000


def test_max_samples_and_rate_is_set(tmp_path):
    rig = FakeRig(per_read=64)
    res, _ = _run(tmp_path, rig, max_samples=1000, rate_hz=500)
    assert res.end_reason == "max_samples" and res.n_samples == 1000
    assert rig.rate == 500
    rec = Recording.open(res.path)
    assert rec.attrs["rate_hz"] == 500 and np.all(np.diff(rec.t_mcu_us) == 2000)


def test_stop_event_ends_cleanly(tmp_path):
    stop = threading.Event()
    rig = FakeRig(per_read=10)
    statuses: list[RecordStatus] = []

    def on_status(s):
        statuses.append(s)
        if s.n_samples >= 200:
            stop.set()

    res = record(_cfg(tmp_path, status_interval_s=0.0), stop=stop, on_status=on_status,
                 rig_factory=lambda c: rig)
    assert res.ok and res.end_reason == "stopped" and res.n_samples >= 200
    assert Recording.open(res.path).attrs["end_reason"] == "stopped"


def test_device_loss_keeps_everything_and_says_so(tmp_path):
    rig = FakeRig(per_read=33, lose_after=1234)
    res, _ = _run(tmp_path, rig)
    assert not res.ok and res.end_reason == "device_lost"
    assert "lost the rig" in res.message and "1234 samples" in res.message
    rec = Recording.open(res.path)
    assert rec.complete and rec.n_samples == 1234
    assert np.array_equal(rec.adc[:, 0], np.arange(1234) % 1024)
    assert [e.kind for e in rec.events][-2:] == ["device_lost", "stop"]


def test_gaps_and_device_events_are_written(tmp_path):
    evs = {300: [_Ev("crc_error", 1), _Ev("crc_error", 2), _Ev("junk", 3, {"bytes": 5})],
           600: [_Ev("overflow", 4, {"message": "overflow dropped=3 total=3"})],
           601: [_Ev("gap", 5, {"missing": 3})]}
    rig = FakeRig(per_read=50, drop=range(400, 403), events_at=evs)
    res, statuses = _run(tmp_path, rig, max_samples=997, status_interval_s=0.0)
    assert res.gaps == 1 and res.samples_missing == 3
    assert res.crc_errors == 2 and res.junk_bytes == 5 and res.overflows == 1
    rec = Recording.open(res.path)
    s = rec.summary()
    assert s["gaps"] == 1 and s["samples_missing"] == 3
    assert s["crc_errors"] == 2 and s["junk_bytes"] == 5 and s["overflows"] == 1
    gap = rec.events_of("gap")
    assert len(gap) == 1 and gap[0].detail["missing"] == 3 and gap[0].detail["got_seq"] == 403
    assert any("overflow" in m for st in statuses for m in st.messages)


def test_device_reset_mid_recording_ends_it(tmp_path):
    boot = _Ev("hello", 0, {"text": "gripforce fw=1.0.0"})  # from Rig.open: before the start
    rig = FakeRig(per_read=50)
    rig.pending_events.append(boot)
    rig.events_at = {500: [_Ev("hello", 2**62, {"text": "gripforce fw=1.0.0"})]}
    res, _ = _run(tmp_path, rig)
    assert not res.ok and res.end_reason == "device_reset" and "rebooted" in res.message
    rec = Recording.open(res.path)
    assert rec.complete and rec.n_samples == 550 and len(rec.events_of("hello")) == 1
    assert rec.attrs["end_reason"] == "device_reset"


def test_stall_is_reported_live_and_in_the_file(tmp_path):
    rig = _StallingRig(per_read=20)
    res, statuses = _run(tmp_path, rig, max_samples=200, stall_s=0.3, status_interval_s=0.0)
    assert res.stalls == 1
    assert any(s.stalled for s in statuses)
    assert any(m.startswith("stall: no sample") for s in statuses for m in s.messages)
    kinds = [e.kind for e in Recording.open(res.path).events]
    assert kinds.count("stall") == 1 and kinds.count("stall_end") == 1


class _StallingRig(FakeRig):
    """Returns nothing for 0.8 s after 100 samples (an empty read per call, like a real port)."""

    def read(self, timeout_s=0.1, max_samples=None):
        if self.k >= 100 and not hasattr(self, "_t_stall"):
            self._t_stall = time.monotonic()
        if hasattr(self, "_t_stall") and time.monotonic() - self._t_stall < 0.8:
            time.sleep(min(timeout_s, 0.02))
            return []
        return super().read(timeout_s, max_samples)


def test_existing_output_refused_before_touching_the_rig(tmp_path):
    p = tmp_path / "r.h5"
    p.write_bytes(b"old")
    rig = FakeRig()
    with pytest.raises(UsageError, match="refusing to overwrite"):
        _run(tmp_path, rig, max_samples=10)
    assert p.read_bytes() == b"old" and not rig.started
    res, _ = _run(tmp_path, FakeRig(), max_samples=10, force=True)
    assert Recording.open(p).n_samples == 10


def test_firmware_mismatch(tmp_path):
    rig = FakeRig(fw="2.1.0")
    with pytest.raises(FirmwareMismatchError, match="firmware 2.1.0"):
        _run(tmp_path, rig, max_samples=10)
    assert not (tmp_path / "r.h5").exists() and rig.closed and not rig.started
    check_firmware(_Info(firmware_version="1.4.2"))


def test_config_validation(tmp_path):
    with pytest.raises(UsageError, match="--rate"):
        _cfg(tmp_path, rate_hz=5000)
    with pytest.raises(UsageError, match="--led-ms"):
        _cfg(tmp_path, led_ms=0)
    with pytest.raises(UsageError, match="--duration"):
        _cfg(tmp_path, duration_s=-1)


def _usage(free):
    U = namedtuple("U", "total used free")
    return lambda p: U(10**12, 0, free)


def test_full_disk_at_start_refused(tmp_path, monkeypatch):
    monkeypatch.setattr(shutil, "disk_usage", _usage(2**20))
    rig = FakeRig()
    with pytest.raises(recmod.DiskSpaceError, match="not enough free disk space"):
        _run(tmp_path, rig, max_samples=10)
    assert not rig.started and not (tmp_path / "r.h5").exists()


def test_disk_filling_up_mid_recording(tmp_path, monkeypatch):
    rig = FakeRig(per_read=50)
    calls = {"n": 0}
    real = shutil.disk_usage

    def usage(p):
        calls["n"] += 1
        return real(p) if calls["n"] < 4 else _usage(2**20)(p)

    monkeypatch.setattr(shutil, "disk_usage", usage)
    res, _ = _run(tmp_path, rig, flush_interval_s=0.05)
    assert not res.ok and res.end_reason == "disk_full" and "disk almost full" in res.message
    assert rig.stopped
    monkeypatch.setattr(shutil, "disk_usage", real)
    rec = Recording.open(res.path)
    assert rec.complete and rec.n_samples == res.n_samples > 0
    assert rec.attrs["end_reason"] == "disk_low"


def test_camera_from_a_video_file(tmp_path):
    src = tmp_path / "src.mp4"
    w = cv2.VideoWriter(str(src), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, (32, 24))
    for i in range(25):
        w.write(np.full((24, 32, 3), i * 10, np.uint8))
    w.release()
    res, statuses = _run(tmp_path, _SlowRig(per_read=10), max_samples=3000, camera=str(src))
    assert 5 <= res.camera_frames <= 25  # the file's frames, as far as read before the stop
    rec = Recording.open(res.path)
    t = rec.camera_t_host_ns
    assert t.size == res.camera_frames and np.all(np.diff(t) >= 0)
    video = tmp_path / "r.camera.mp4"
    assert res.video_path == video and rec.attrs["video_file"] == video.name
    cap = cv2.VideoCapture(str(video))
    n = 0
    while cap.read()[0]:
        n += 1
    assert n == t.size  # one timestamp per encoded frame


class _SlowRig(FakeRig):
    def read(self, timeout_s=0.1, max_samples=None):
        time.sleep(0.005)
        return super().read(timeout_s, max_samples)


def test_no_camera_is_a_clear_error(tmp_path):
    from rig.camera import CameraNotFoundError

    rig = FakeRig()
    with pytest.raises(CameraNotFoundError, match="cannot open camera 7") as ei:
        _run(tmp_path, rig, max_samples=10, camera=7)
    assert ei.value.exit_code == 2
    assert not rig.started and not (tmp_path / "r.h5").exists()


def test_cli_inspect_and_record_errors(tmp_path, capsys):
    from rig.cli import run

    res, _ = _run(tmp_path, FakeRig(per_read=100), max_samples=500, led_ms=2000)
    assert run(["inspect", str(res.path), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["samples"] == 500 and s["schema_version"] == 2 and s["gaps"] == 0
    assert s["led_off_s"] == pytest.approx(2.0)
    assert run(["inspect", str(res.path)]) == 0
    out = capsys.readouterr().out
    assert "samples         500" in out and "gripforce.recording v2" in out
    bad = tmp_path / "bad.h5"
    bad.write_text("x")
    assert run(["inspect", str(bad)]) == 2
    assert "not a gripforce recording" in capsys.readouterr().err
    # existing output refused (exit 2) before the port is even opened
    assert run(["record", "--port", "/dev/nonexistent", "-o", str(res.path)]) == 2
    assert "refusing to overwrite" in capsys.readouterr().err
    assert run(["record", "--port", "x", "-o", str(tmp_path / "n.h5"), "--camera", "a"]) == 2
    assert "--camera" in capsys.readouterr().err
    # no such camera: a one-line error, exit 2, nothing created, the port never opened
    assert run(["record", "--port", "/dev/nonexistent", "-o", str(tmp_path / "n.h5"),
                "--camera", "99"]) == 2
    err = capsys.readouterr().err
    assert "error: cannot open camera 99" in err and "Traceback" not in err
    assert not (tmp_path / "n.h5").exists() and not (tmp_path / "n.camera.mp4").exists()
    with pytest.raises(FormatError):
        Recording.open(bad)


def test_live_view_renders():
    from rich.console import Console

    from rig.cli.record import bar, render_status, sparkline

    assert sparkline(np.array([0, 1023])) == "▁█"
    assert bar(0.5, width=4) == "██··"
    st = RecordStatus(
        elapsed_s=75.3, mcu_elapsed_s=75.2, n_samples=7520, rate_hz=100.0, led=True, gaps=1,
        samples_missing=2, crc_errors=3, junk_bytes=4, overflows=0, stalled=True, stall_s=1.5,
        stalls=1, last_adc=(512, 100), history_adc=np.array([[0, 0], [512, 100]]),
        force_N=(5.5, 1.25), camera_frames=0, duration_s=100.0,
    )
    con = Console(record=True, width=120)
    con.print(render_status(st, "s.h5"))
    text = con.export_text()
    for part in ("01:15.3", "LED ● on", "gaps 1 (2 missing)", "CRC errors 3", "5.50 N",
                 "STALLED: no sample for 1.5 s", "100.0 Hz"):
        assert part in text, (part, text)


def test_calibration_gives_newtons_in_the_status(tmp_path):
    from dataset.calibration import Calibration, LoadPoint, fit_sensor

    loads = [0, 0.5, 1, 2, 5, 10, 15]
    counts = [0, 200, 330, 480, 650, 770, 830]
    cal = Calibration(sensors={
        s: fit_sensor([LoadPoint(load_N=f, counts_mean=c, counts_std=1.0, n_samples=50)
                       for f, c in zip(loads, counts, strict=True)], sensor=s)
        for s in ("left", "right")
    })
    path = cal.save(tmp_path / "cal.json")
    res, statuses = _run(tmp_path, FakeRig(per_read=480), max_samples=481, calibration=path,
                         status_interval_s=0.0)
    st = statuses[-1]
    assert st.last_adc == (480, 416)  # sample 480: adc0 = 480, adc1 = 3*480 % 1024
    assert st.force_N[0] == pytest.approx(2.0, abs=1e-6)
    assert 0.5 < st.force_N[1] < 2.0
    assert Recording.open(res.path).attrs["calibration_file"] == str(path)
    with pytest.raises(UsageError, match="no such file"):
        _run(tmp_path, FakeRig(), max_samples=1, calibration=tmp_path / "missing.json",
             output=tmp_path / "x.h5")
