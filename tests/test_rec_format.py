"""The gripforce.recording v1 format: writer, reader, validation, wrap-around helpers."""

from __future__ import annotations

import json
import shutil
from collections import namedtuple

import h5py
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dataset.errors import FormatError, UsageError
from dataset.recording import (
    NO_MCU_TIME,
    SCHEMA,
    DiskSpaceError,
    Recording,
    RecordingWriter,
    find_gaps,
    unwrap,
    unwrap_seq,
    unwrap_t_mcu_us,
)


def _stream(n: int, *, rate_hz: int = 100, t0_us: int = 0, led_n: int | None = None, seed=0):
    """Raw wire fields of a clean stream of n samples (seq from 0, u32 time from t0_us)."""
    rng = np.random.default_rng(seed)
    k = np.arange(n, dtype=np.int64)
    t_true = t0_us + k * (1_000_000 // rate_hz)
    led = k < (n if led_n is None else led_n)
    return {
        "seq": k % 65536,
        "t_mcu_us_raw": t_true % 2**32,
        "adc": rng.integers(0, 1024, size=(n, 2)),
        "flags": led.astype(np.int64),
        "t_host_ns": 10**9 + k * (10**9 // rate_hz),
        "t_true": t_true,
    }


def _write(path, s, *, block: int = 777, **kw):
    with RecordingWriter(path, attrs={"rate_hz": 100, "subject": "s01"}, **kw) as w:
        for i in range(0, s["seq"].size, block):
            sl = slice(i, i + block)
            w.append(s["seq"][sl], s["t_mcu_us_raw"][sl], s["adc"][sl], s["flags"][sl],
                     s["t_host_ns"][sl])
    return Recording.open(path)


# -- wrap-around helpers ------------------------------------------------------------------------


def test_unwrap_u32_across_the_wrap():
    t = np.array([2**32 - 20_000, 2**32 - 10_000, 0, 10_000, 20_000])
    assert unwrap_t_mcu_us(t).tolist() == [2**32 - 20_000 + 10_000 * i for i in range(5)]


def test_unwrap_streaming_matches_whole():
    t = (np.arange(1000, dtype=np.int64) * 9_999_991 + 2**32 - 5) % 2**32
    whole = unwrap_t_mcu_us(t)
    parts = []
    prev = None
    for i in range(0, 1000, 77):
        p = unwrap_t_mcu_us(t[i : i + 77], previous=prev)
        prev = int(p[-1])
        parts.append(p)
    assert np.array_equal(np.concatenate(parts), whole)


@settings(max_examples=60, deadline=None)
@given(
    start=st.integers(0, 2**32 - 1),
    steps=st.lists(st.integers(0, 2**31 - 1), min_size=1, max_size=50),
)
def test_unwrap_u32_property(start, steps):
    true = start + np.concatenate([[0], np.cumsum(steps)])
    assert np.array_equal(unwrap(true % 2**32, 32), true)


def test_unwrap_rejects_out_of_range():
    with pytest.raises(ValueError):
        unwrap([0, 70000], 16)


def test_unwrap_seq_long_gap_needs_the_clock():
    # 100 Hz, a 500 s stall: 50_000 samples lost, more than half the u16 range
    seq_true = np.array([0, 1, 2, 50_003, 50_004])
    t = seq_true * 10_000
    seq = seq_true % 65536
    assert unwrap_seq(seq, t, 100).tolist() == seq_true.tolist()
    # without the clock the gap is mistaken for a backward step
    assert unwrap_seq(seq).tolist() != seq_true.tolist()
    # a gap longer than the whole u16 range
    seq_true = np.array([0, 1, 70_000, 70_001, 140_000])
    assert unwrap_seq(seq_true % 65536, seq_true * 10_000, 100).tolist() == seq_true.tolist()


def test_unwrap_seq_streaming_and_wrap():
    seq_true = np.arange(0, 200_000, 3)
    t = seq_true * 1000 + 123
    whole = unwrap_seq(seq_true % 65536, t, 1000)
    assert np.array_equal(whole, seq_true)
    a = unwrap_seq(seq_true[:100] % 65536, t[:100], 1000)
    b = unwrap_seq(seq_true[100:] % 65536, t[100:], 1000, previous=int(a[-1]),
                   previous_t_mcu_us=int(t[99]))
    assert np.array_equal(np.concatenate([a, b]), seq_true)


def test_find_gaps():
    g = find_gaps(np.array([0, 1, 2, 5, 6, 10]))
    assert g.tolist() == [[3, 2], [5, 3]]
    assert find_gaps(np.array([7])).shape == (0, 2)
    assert find_gaps(np.array([7]), first_seq=0).tolist() == [[0, 7]]
    assert find_gaps(np.array([2, 3, 5]), first_seq=0).tolist() == [[0, 2], [2, 1]]
    assert find_gaps(np.array([0, 1]), first_seq=0).shape == (0, 2)


# -- writer and reader round trip --------------------------------------------------------------


def test_round_trip_wrap_led_and_no_gaps(tmp_path):
    # 80_000 samples at 100 Hz: seq wraps once; the u32 clock wraps 300 s in
    n = 80_000
    s = _stream(n, t0_us=2**32 - 300_000_000, led_n=10_000)
    rec = _write(tmp_path / "r.h5", s)
    assert rec.complete and rec.recovered_note == ""
    assert rec.n_samples == n
    assert np.array_equal(rec.t_mcu_us, s["t_true"])
    assert np.array_equal(rec.seq, s["seq"].astype(np.uint16))
    assert np.array_equal(rec.adc, s["adc"])
    assert np.array_equal(rec.t_host_ns, s["t_host_ns"])
    assert rec.led.sum() == 10_000
    assert np.array_equal(rec.seq_unwrapped(), np.arange(n))
    assert rec.gaps().shape == (0, 2)
    on, off = rec.led_edges_mcu_us()
    assert on == s["t_true"][0]
    assert off == s["t_true"][10_000]
    kinds = [e.kind for e in rec.events]
    assert kinds.count("led_on") == 1 and kinds.count("led_off") == 1
    assert "gap" not in kinds
    summ = rec.summary()
    assert summ["samples"] == n and summ["gaps"] == 0 and summ["schema_version"] == 2
    assert summ["duration_s"] == pytest.approx(800.0)
    assert summ["rate_hz_measured"] == pytest.approx(100.0)
    assert rec.attrs["subject"] == "s01" and rec.attrs["n_samples"] == n
    json.dumps(summ)  # JSON-able


def test_gaps_become_events_with_their_size(tmp_path):
    s = _stream(1000)
    keep = np.ones(1000, bool)
    keep[[0, 1]] = False  # lost at the very start
    keep[100:103] = False
    keep[500] = False
    # simulate a long loss that is larger than the u16 range is covered by unwrap_seq tests
    s2 = {k: v[keep] for k, v in s.items()}
    rec = _write(tmp_path / "g.h5", s2, block=50)
    gaps = [e for e in rec.events if e.kind == "gap"]
    assert [e.detail["missing"] for e in gaps] == [2, 3, 1]
    assert [e.detail["got_seq"] for e in gaps] == [2, 103, 501]
    assert [e.t_mcu_us for e in gaps] == [s["t_true"][i] for i in (2, 103, 501)]
    assert rec.attrs["gaps"] == 3 and rec.attrs["samples_missing"] == 6
    # the reader's own gap finder agrees, including the samples lost before the first one
    assert rec.gaps().tolist() == [[0, 2], [98, 3], [495, 1]]
    assert [e.detail["index"] for e in gaps] == [0, 98, 495]
    assert rec.summary()["samples_missing"] == 6 and rec.summary()["gaps"] == 3


def test_led_edge_uncertainty(tmp_path):
    s = _stream(1000, led_n=500)
    keep = np.ones(1000, bool)
    keep[[0, 1, 2]] = False  # the LED-on tick itself was lost
    keep[497:500] = False  # and the three samples before the LED-off tick
    rec = _write(tmp_path / "u.h5", {k: v[keep] for k, v in s.items()}, block=100)
    on, off = rec.events_of("led_on")[0], rec.events_of("led_off")[0]
    assert on.t_mcu_us == s["t_true"][3] and on.detail["uncertainty_us"] == 30_000
    assert off.t_mcu_us == s["t_true"][500] and off.detail["uncertainty_us"] == 30_000
    clean = _write(tmp_path / "c.h5", _stream(1000, led_n=500), block=100)
    assert [e.detail["uncertainty_us"] for e in clean.events if e.kind.startswith("led")] == [0, 0]


def test_led_still_on_at_stop(tmp_path):
    rec = _write(tmp_path / "l.h5", _stream(300))
    on, off = rec.led_edges_mcu_us()
    assert on == 0 and off is None


def test_no_led_is_a_clear_error(tmp_path):
    rec = _write(tmp_path / "n.h5", _stream(300, led_n=0))
    with pytest.raises(FormatError, match="LED"):
        rec.led_edges_mcu_us()


def test_events_and_camera(tmp_path):
    p = tmp_path / "e.h5"
    with RecordingWriter(p, attrs={"rate_hz": 100}, camera=True) as w:
        w.add_event("start", t_host_ns=5, rate_hz=100, reply="ok start")
        w.add_event("crc_error", t_host_ns=6, count=3)
        w.add_camera_frames([10, 20, 30])
        w.add_camera_frames(np.array([40]))
        w.set_attrs(video_file="e.mp4", extra={"a": 1})
    rec = Recording.open(p)
    assert [(e.kind, e.t_host_ns, e.t_mcu_us) for e in rec.events] == [
        ("start", 5, NO_MCU_TIME),
        ("crc_error", 6, NO_MCU_TIME),
    ]
    assert rec.events[0].detail == {"rate_hz": 100, "reply": "ok start"}
    assert rec.summary()["crc_errors"] == 3
    assert rec.camera_t_host_ns.tolist() == [10, 20, 30, 40]
    assert rec.attrs["video_file"] == "e.mp4"
    assert json.loads(rec.attrs["extra"]) == {"a": 1}


def test_flush_interval_writes_to_disk_while_open(tmp_path):
    p = tmp_path / "f.h5"
    s = _stream(100)
    w = RecordingWriter(p, attrs={"rate_hz": 100}, flush_interval_s=1.0, flush_rows=50)
    w.append(s["seq"][:40], s["t_mcu_us_raw"][:40], s["adc"][:40], s["flags"][:40],
             s["t_host_ns"][:40])
    assert w.n_written == 0  # buffered
    w.append(s["seq"][40:], s["t_mcu_us_raw"][40:], s["adc"][40:], s["flags"][40:],
             s["t_host_ns"][40:])
    assert w.n_written == 100  # flush_rows reached
    # what is on disk now is what a crash would leave: copy it and read the copy
    snap = tmp_path / "snapshot.h5"
    shutil.copyfile(p, snap)
    crashed = Recording.open(snap)
    assert not crashed.complete and "did not close" in crashed.recovered_note
    assert np.array_equal(crashed.adc, s["adc"])
    w.close()
    assert Recording.open(p).complete


def test_flush_interval_must_be_at_most_one_second(tmp_path):
    with pytest.raises(UsageError, match="flush_interval_s"):
        RecordingWriter(tmp_path / "x.h5", flush_interval_s=2.0)
    assert not (tmp_path / "x.h5").exists()


def test_never_overwrites_without_force(tmp_path):
    p = tmp_path / "o.h5"
    p.write_bytes(b"precious")
    with pytest.raises(UsageError, match="--force"):
        RecordingWriter(p)
    assert p.read_bytes() == b"precious"
    RecordingWriter(p, force=True).close()
    assert Recording.open(p).n_samples == 0


def test_missing_directory(tmp_path):
    with pytest.raises(UsageError, match="does not exist"):
        RecordingWriter(tmp_path / "nope" / "x.h5")


def _fake_usage(free):
    Usage = namedtuple("Usage", "total used free")
    return lambda path: Usage(10**12, 0, free)


def test_full_disk_refused_before_creating(tmp_path, monkeypatch):
    monkeypatch.setattr(shutil, "disk_usage", _fake_usage(10 * 2**20))
    with pytest.raises(DiskSpaceError, match="not enough free disk space"):
        RecordingWriter(tmp_path / "d.h5", min_free_bytes=64 * 2**20)
    assert not (tmp_path / "d.h5").exists()


def test_disk_filling_up_stops_and_keeps_what_was_written(tmp_path, monkeypatch):
    p = tmp_path / "d.h5"
    s = _stream(300)
    w = RecordingWriter(p, attrs={"rate_hz": 100}, flush_rows=100)
    w.append(s["seq"][:100], s["t_mcu_us_raw"][:100], s["adc"][:100], s["flags"][:100],
             s["t_host_ns"][:100])
    assert w.n_written == 100
    monkeypatch.setattr(shutil, "disk_usage", _fake_usage(1 * 2**20))
    with pytest.raises(DiskSpaceError, match="disk almost full"):
        w.append(s["seq"][100:200], s["t_mcu_us_raw"][100:200], s["adc"][100:200],
                 s["flags"][100:200], s["t_host_ns"][100:200])
    assert w.closed
    monkeypatch.setattr(shutil, "disk_usage", shutil.disk_usage)
    rec = Recording.open(p)
    # the margin is spent on writing the buffered samples: nothing received is lost
    assert rec.complete and rec.n_samples == 200
    assert rec.attrs["end_reason"] == "disk_low"
    assert [e.kind for e in rec.events][-1] == "disk_low"


# -- validation ---------------------------------------------------------------------------------


def test_not_hdf5(tmp_path):
    p = tmp_path / "x.h5"
    p.write_text("hello")
    with pytest.raises(FormatError, match="not an HDF5 file"):
        Recording.open(p)
    with pytest.raises(UsageError, match="does not exist"):
        Recording.open(tmp_path / "missing.h5")
    with pytest.raises(UsageError, match="is a folder"):
        Recording.open(tmp_path)


def test_other_schema(tmp_path):
    p = tmp_path / "x.h5"
    with h5py.File(p, "w") as f:
        f.attrs["schema"] = "gripforce.episode"
    with pytest.raises(FormatError, match="not a gripforce recording.*gripforce.episode"):
        Recording.open(p)
    with h5py.File(p, "w") as f:
        f["x"] = 1
    with pytest.raises(FormatError, match="no 'schema' attribute"):
        Recording.open(p)


def test_all_problems_reported_at_once(tmp_path):
    p = tmp_path / "bad.h5"
    rec = _write(p, _stream(50))
    assert rec.n_samples == 50
    with h5py.File(p, "a") as f:
        del f["fsr/led"]
        del f["fsr/adc"]
        f["fsr/adc"] = np.zeros((50, 3), np.uint16)
        del f["fsr/t_host_ns"]
        f["fsr/t_host_ns"] = np.zeros(49, np.float64)
        del f["events"]
    with pytest.raises(FormatError) as ei:
        Recording.open(p)
    msg = str(ei.value)
    for part in ("missing dataset fsr/led", "fsr/adc has shape (50, 3)",
                 "fsr/t_host_ns has dtype float64", "missing dataset events", "differ in length"):
        assert part in msg, (part, msg)


def test_incomplete_file_is_trimmed_not_rejected(tmp_path):
    p = tmp_path / "c.h5"
    _write(p, _stream(120))
    with h5py.File(p, "a") as f:
        f.attrs["complete"] = False
        f["fsr/seq"].resize(100, axis=0)
    rec = Recording.open(p)
    assert not rec.complete
    assert rec.n_samples == 100 and rec.adc.shape == (100, 2)
    assert "trimmed to 100" in rec.recovered_note
    # rows a failed write allocated but never filled hold t_host_ns == 0: dropped
    with h5py.File(p, "a") as f:
        f["fsr/seq"].resize(120, axis=0)
        f["fsr/t_host_ns"][90:] = 0
    rec = Recording.open(p)
    assert rec.n_samples == 90 and "30 unwritten rows" in rec.recovered_note
    assert rec.summary()["host_duration_s"] > 0


def test_schema_constant():
    assert SCHEMA == "gripforce.recording"


def test_write_failure_is_a_clear_error_and_keeps_what_was_flushed(tmp_path, monkeypatch):
    import errno

    p = tmp_path / "w.h5"
    s = _stream(300)
    w = RecordingWriter(p, attrs={"rate_hz": 100}, flush_rows=100)
    w.append(s["seq"][:100], s["t_mcu_us_raw"][:100], s["adc"][:100], s["flags"][:100],
             s["t_host_ns"][:100])

    def enospc():
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(w._f, "flush", enospc)
    with pytest.raises(DiskSpaceError, match="disk full while writing.*100 samples"):
        w.append(s["seq"][100:], s["t_mcu_us_raw"][100:], s["adc"][100:], s["flags"][100:],
                 s["t_host_ns"][100:])
    assert w.closed
    w.close()  # idempotent
    rec = Recording.open(p)
    assert rec.n_samples >= 100 and np.array_equal(rec.adc[:100], s["adc"][:100])
