"""The recorder against a firmware on a port: clean runs, corruption, kill -9, unplug, SIGINT.

The tests live in :class:`RecorderSuite`, which gets its firmware from the ``rec_target``
fixture; :class:`TestRecorderVirtual` (tests/test_rec_suite.py) runs them against the Python
virtual firmware (rig/sim/firmware.py, ``speed=0``: as fast as the host reads). To run the same
suite against another firmware (the real ELF in simavr, a UNO on a bench), subclass it in your
own test module and override the fixture::

    from helpers.recorder_suite import RecTarget, RecorderSuite

    class TestRecorderSimavr(RecorderSuite):
        pytestmark = pytest.mark.firmware

        @pytest.fixture
        def rec_target(self, tmp_path):
            def make(*, rate_hz=100, speed=0.0, corrupt_rate=0.0, disconnect_at_s=None,
                     stall_at_s=None, stall_s=0.0, led_ms=100_000, seed=0):
                ...  # start simavr + pty bridge; return RecTarget(url=..., disconnect=..., ...)
            yield make
            ...  # stop everything started

``RecTarget.truth`` may be None (then the checks use only the recording's own consistency);
``real_time`` says whether ``speed`` is honoured (the kill/SIGINT tests need about real time).
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dataset.recording import Recording
from rig.recorder import RecordConfig, record

ROOT = Path(__file__).resolve().parents[2]
#: the recorder CLI in a subprocess (same interpreter, the installed ``rig`` entry point code)
RIG_CMD = [
    sys.executable, "-c", "import sys; from rig.cli import main; sys.argv[0] = 'rig'; main()"
]


@dataclass
class RecTarget:
    """A firmware serving on ``url``. ``truth()`` -> rig.sim.firmware.Truth or None;
    ``sent()`` -> samples put on the wire so far (or None); ``disconnect()`` pulls the cable."""

    url: str
    disconnect: Callable[[], None]
    truth: Callable[[], object] | None = None
    sent: Callable[[], int | None] = lambda: None
    real_time: bool = True


def _period_us(rate_hz: int) -> float:
    return 1e6 / rate_hz


def check_consistent(rec: Recording, rate_hz: int) -> np.ndarray:
    """Internal consistency of a recording made from one stream; returns unwrapped seq."""
    s = rec.seq_unwrapped()
    assert rec.n_samples > 0
    assert np.all(np.diff(s) >= 1), "sample numbers must increase"
    dt = np.diff(rec.t_mcu_us)
    ds = np.diff(s)
    # the tick time advances by (samples since the previous one) periods (micros() granularity)
    assert np.all(np.abs(dt - ds * _period_us(rate_hz)) <= 8), "t_mcu_us does not follow seq"
    assert np.all(rec.adc <= 1023)
    assert np.all(rec.flags < 4), "reserved flag bits set: a corrupted frame was accepted"
    assert np.all(np.diff(rec.t_host_ns) >= 0)
    return s


class RecorderSuite:
    """Recorder tests for any firmware behind ``rec_target`` (see the module doc)."""

    def test_100_s_at_100_hz_no_gaps(self, rec_target, tmp_path):
        t = rec_target(rate_hz=100, speed=0.0)
        out = tmp_path / "clean.h5"
        res = record(RecordConfig(port=t.url, output=out, duration_s=100.0, led_ms=60_000))
        assert res.ok and res.end_reason == "duration", res.message
        rec = Recording.open(out)
        assert rec.complete and rec.n_samples == 10_000
        s = check_consistent(rec, 100)
        assert s[0] == 0 and s[-1] == 9_999 and rec.gaps().shape == (0, 2)
        assert res.gaps == 0 and res.crc_errors == 0 and rec.summary()["gaps"] == 0
        on, off = rec.led_edges_mcu_us()
        assert on == rec.t_mcu_us[0]
        assert off == rec.t_mcu_us[6000]  # led_ms=60000 at 100 Hz: sample 6000 is the first off
        assert not rec.led[6000:].any()
        # the coded sync (the default): the LED is dark exactly during the stored marks
        assert rec.sync_mode == "coded" and len(rec.mark_ticks) >= 25
        assert rec.led_schedule_mismatches().size == 0
        assert (~rec.led[:6000]).sum() == (rec.mark_ticks[:, 1] - rec.mark_ticks[:, 0]).sum()
        truth = t.truth() if t.truth else None
        if truth is not None:
            st = truth.stream == truth.stream.max()
            assert np.array_equal(rec.t_mcu_us, truth.t_mcu_us[st][:10_000])
            assert np.array_equal(rec.adc, truth.counts[st][:10_000])

    def test_corrupted_bytes_dropped_and_counted(self, rec_target, tmp_path):
        t = rec_target(rate_hz=100, speed=0.0, corrupt_rate=1e-3)
        out = tmp_path / "corrupt.h5"
        res = record(RecordConfig(port=t.url, output=out, duration_s=100.0))
        assert res.ok, res.message
        rec = Recording.open(out)
        s = check_consistent(rec, 100)
        n_kept = rec.n_samples
        assert res.crc_errors > 0 and res.gaps > 0
        # every sample either arrived or is counted missing, and the file agrees with itself
        assert n_kept + res.samples_missing == int(s[-1]) + 1
        summ = rec.summary()
        assert summ["crc_errors"] == res.crc_errors
        assert summ["samples_missing"] == res.samples_missing
        assert [e.detail["missing"] for e in rec.events_of("gap")] == rec.gaps()[:, 1].tolist()
        assert sum(e.detail["count"] for e in rec.events_of("crc_error")) == res.crc_errors
        # ~17 bytes a frame at 1e-3: ~1.7 % of the frames hit
        assert 0.003 < res.samples_missing / (int(s[-1]) + 1) < 0.05
        truth = t.truth() if t.truth else None
        if truth is not None:
            st = truth.stream == truth.stream.max()
            seq_true = np.arange(st.sum())
            lim = seq_true <= s[-1]
            valid = ~truth.corrupted[st][lim]
            # every frame sent intact is in the file, and nothing else
            assert np.array_equal(s, seq_true[lim][valid])
            assert np.array_equal(rec.adc, truth.counts[st][lim][valid])
            assert res.samples_missing == int((~valid).sum())

    def test_stall_reported_live_and_in_the_file(self, rec_target, tmp_path):
        # speed 0: the stall lasts 1.5 s of wall time, then the stream goes on with no loss
        t = rec_target(rate_hz=100, speed=0.0, stall_at_s=20.0, stall_s=1.5)
        out = tmp_path / "stall.h5"
        statuses = []
        res = record(RecordConfig(port=t.url, output=out, duration_s=40.0),
                     on_status=statuses.append)
        assert res.ok and res.stalls == 1, res
        msgs = [m for st in statuses for m in st.messages]
        assert any(m.startswith("stall: no sample for 1 s") for m in msgs), msgs
        assert any(m.startswith("samples again after") for m in msgs), msgs
        assert any(st.stalled for st in statuses)
        rec = Recording.open(out)
        assert [e.kind for e in rec.events if e.kind.startswith("stall")] == ["stall",
                                                                               "stall_end"]
        stall = rec.events_of("stall")[0]
        # stamped with the last sample before it, about 20 s in
        assert stall.t_mcu_us == rec.t_mcu_us[stall.detail["after_samples"] - 1]
        assert 15e6 < stall.t_mcu_us - rec.t_mcu_us[0] < 21e6
        assert rec.events_of("stall_end")[0].detail["duration_s"] >= 1.2
        assert rec.n_samples == 4000 and rec.gaps().shape == (0, 2)

    def test_kill_9_leaves_a_readable_file(self, rec_target, tmp_path):
        t = rec_target(rate_hz=100, speed=1.0)
        out = tmp_path / "killed.h5"
        log = tmp_path / "stderr.txt"
        with open(log, "w") as stderr:
            proc = subprocess.Popen(
                [*RIG_CMD, "record", "--port", t.url, "-o", str(out)],
                cwd=ROOT, stdout=subprocess.DEVNULL, stderr=stderr,
            )
            try:
                _wait_for(lambda: out.exists(), 20.0, proc, log)
                time.sleep(3.0)
            finally:
                proc.kill()
                proc.wait(10)
        sent = t.sent()
        rec = Recording.open(out)
        assert not rec.complete and "did not close" in rec.recovered_note
        s = check_consistent(rec, 100)
        assert s[0] == 0 and rec.gaps().shape == (0, 2)
        assert rec.n_samples >= 150  # about 3 s were recorded, flushed twice a second
        if sent is not None:
            # at most the last second (100 samples) plus what sat in the port's buffers
            print(f"kill -9: {sent} samples sent, {rec.n_samples} in the file")
            assert sent - rec.n_samples <= 100 + 50, (sent, rec.n_samples)
        truth = t.truth() if t.truth else None
        if truth is not None:
            st = truth.stream == truth.stream.max()
            assert np.array_equal(rec.adc, truth.counts[st][: rec.n_samples])

    def test_sigint_ends_cleanly(self, rec_target, tmp_path):
        t = rec_target(rate_hz=100, speed=1.0)
        out = tmp_path / "sigint.h5"
        log = tmp_path / "stderr.txt"
        with open(log, "w") as f:
            proc = subprocess.Popen(
                [*RIG_CMD, "record", "--port", t.url, "-o", str(out)],
                cwd=ROOT, stdout=subprocess.DEVNULL, stderr=f,
            )
            try:
                _wait_for(lambda: out.exists(), 20.0, proc, log)
                time.sleep(1.5)
                proc.send_signal(signal.SIGINT)
                proc.wait(20)
            finally:
                if proc.poll() is None:
                    proc.kill()
                    proc.wait(10)
        stderr = log.read_text()
        assert proc.returncode == 0, stderr
        assert "ended by stopped" in stderr
        rec = Recording.open(out)
        assert rec.complete and rec.attrs["end_reason"] == "stopped"
        check_consistent(rec, 100)
        assert rec.n_samples >= 100 and rec.events[-1].kind == "stop"
        assert rec.events[-1].detail.get("mcu_samples", rec.n_samples) >= rec.n_samples

    def test_sigterm_ends_cleanly_in_process(self, rec_target, tmp_path, capsys):
        import os
        import threading

        from rig.cli import run

        t = rec_target(rate_hz=100, speed=1.0)
        out = tmp_path / "sigterm.h5"
        timer = threading.Timer(1.5, os.kill, (os.getpid(), signal.SIGTERM))
        timer.start()
        try:
            code = run(["record", "--port", t.url, "-o", str(out)])
        finally:
            timer.cancel()
        err = capsys.readouterr().err
        assert code == 0, err
        assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # handler restored
        rec = Recording.open(out)
        assert rec.complete and rec.attrs["end_reason"] == "stopped"
        check_consistent(rec, 100)
        assert 20 <= rec.n_samples <= 200

    def test_unplug_ends_cleanly_with_exit_1(self, rec_target, tmp_path, capsys):
        from rig.cli import run

        t = rec_target(rate_hz=100, speed=0.0, disconnect_at_s=30.0)
        out = tmp_path / "unplug.h5"
        code = run(["record", "--port", t.url, "-o", str(out)])
        err = capsys.readouterr().err
        assert code == 1, err
        assert "error: lost the rig" in err
        rec = Recording.open(out)
        assert rec.complete and rec.attrs["end_reason"] == "device_lost"
        s = check_consistent(rec, 100)
        assert rec.gaps().shape == (0, 2) and s[0] == 0
        lost = rec.events[-2]
        assert lost.kind == "device_lost" and rec.events[-1].kind == "stop"
        # every sample the host received before the cable was pulled is in the file
        assert lost.detail["received"] == rec.n_samples
        assert 2000 <= rec.n_samples <= 3001  # ~30 s at 100 Hz, less what sat in the pty
        sent = t.sent()
        if sent is not None:
            # the kernel drops what was still in the pty's buffers when the master closes
            print(f"unplug: {sent} samples sent, {rec.n_samples} received and kept")
            assert sent - rec.n_samples <= 1000, (sent, rec.n_samples)

    def test_existing_output_refused(self, rec_target, tmp_path, capsys):
        from rig.cli import run

        t = rec_target(rate_hz=100, speed=0.0)
        out = tmp_path / "exists.h5"
        out.write_bytes(b"keep me")
        assert run(["record", "--port", t.url, "-o", str(out), "--duration", "1"]) == 2
        err = capsys.readouterr().err
        assert "refusing to overwrite" in err and "--force" in err and "Traceback" not in err
        assert out.read_bytes() == b"keep me"
        # the port was not touched: the same firmware still records normally
        code = run(["record", "--port", t.url, "-o", str(out), "--duration", "2", "--force",
                    "--subject", "s07", "--notes", "second try"])
        assert code == 0, capsys.readouterr().err
        rec = Recording.open(out)
        assert rec.n_samples == 200 and rec.attrs["subject"] == "s07"
        assert rec.attrs["notes"] == "second try" and rec.attrs["end_reason"] == "duration"


def _wait_for(cond: Callable[[], bool], timeout_s: float, proc: subprocess.Popen,
              log: Path) -> None:
    t_end = time.monotonic() + timeout_s
    while not cond():
        if proc.poll() is not None:
            raise AssertionError(f"recorder exited early ({proc.returncode}): {log.read_text()}")
        if time.monotonic() > t_end:
            raise AssertionError("timed out waiting for the recorder")
        time.sleep(0.05)
