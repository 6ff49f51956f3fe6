"""The gripforce wire protocol, version 2 (docs/PROTOCOL.md): frames, CRC, encoder, decoder.

Pure code: no ports, no threads. The decoder is fed with whatever bytes arrived
(``Decoder.feed(b) -> list[Frame]``), resynchronises after garbage or a bad CRC, never raises,
and keeps counters (:class:`DecoderStats`) plus a bounded list of events for the host.

Frame on the wire (multi-byte integers little-endian)::

    A5 5A | type (1 B) | len (1 B) | payload (len B) | crc16 (2 B, over type, len, payload)
"""

from __future__ import annotations

import binascii
import struct
from collections import deque
from dataclasses import dataclass, field, fields
from enum import IntEnum
from typing import Any

PROTOCOL_VERSION = 2
#: Protocol versions this host speaks: 1 (pulse sync only) and 2 (adds the coded sync:
#: ``start <led_ms> <session_id>``).
SUPPORTED_PROTOCOL_VERSIONS = (1, 2)
#: First protocol version with the coded sync mode.
CODED_SYNC_VERSION = 2
SYNC = b"\xa5\x5a"
#: sync (2) + type (1) + len (1)
HEADER_LEN = 4
CRC_LEN = 2
SAMPLE_PAYLOAD_LEN = 11
#: A SAMPLE frame on the wire: 17 bytes.
SAMPLE_FRAME_LEN = HEADER_LEN + SAMPLE_PAYLOAD_LEN + CRC_LEN
MAX_PAYLOAD = 255
#: Longest command line including the terminating newline.
MAX_COMMAND_LEN = 40
SEQ_MODULO = 1 << 16
T_MCU_MODULO = 1 << 32

_SAMPLE = struct.Struct("<HIHHB")


class FrameType(IntEnum):
    """The ``type`` byte of a frame."""

    SAMPLE = 1
    REPLY = 2
    ERROR = 3
    HELLO = 4


class ErrorCode(IntEnum):
    """First payload byte of an ERROR frame."""

    UNKNOWN_COMMAND = 1
    BAD_ARGUMENT = 2
    OVERFLOW = 3
    LINE_TOO_LONG = 4
    BUSY = 5


FLAG_LED = 0x01
FLAG_OVERFLOW = 0x02
#: Flag bits the firmware never sets (reserved, 0): a sample with one set is impossible.
FLAG_RESERVED = 0xFF & ~(FLAG_LED | FLAG_OVERFLOW)
#: The largest ADC code (10-bit converter): a sample above it is impossible.
ADC_MAX = 1023


# --------------------------------------------------------------------------------------------
# CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, no final xor.


def crc16_ccitt(data: bytes | bytearray | memoryview, crc: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE of ``data`` (check value of ``b"123456789"`` is 0x29B1)."""
    # binascii.crc_hqx is exactly this CRC (poly 0x1021, MSB first, no final xor), in C
    return binascii.crc_hqx(data, crc)


def crc16_ccitt_reference(data: bytes, crc: int = 0xFFFF) -> int:
    """Bit-by-bit reference implementation of :func:`crc16_ccitt` (for tests and firmware)."""
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
            crc &= 0xFFFF
    return crc


# --------------------------------------------------------------------------------------------
# Frames


@dataclass(frozen=True)
class Sample:
    """One SAMPLE frame: ``seq`` u16 (wraps), ``t_mcu_us`` raw u32 as sent (wraps at 2^32),
    ``adc0``/``adc1`` 10-bit codes (A0 = left, A1 = right), ``flags`` (bit0 LED, bit1 overflow)."""

    seq: int
    t_mcu_us: int
    adc0: int
    adc1: int
    flags: int

    @property
    def led(self) -> bool:
        """The LED was on during this sample."""
        return bool(self.flags & FLAG_LED)

    @property
    def overflow(self) -> bool:
        """The firmware's ring buffer overflowed before this sample (see the seq gap)."""
        return bool(self.flags & FLAG_OVERFLOW)


@dataclass(frozen=True)
class Reply:
    """A REPLY frame: the text answer to a command."""

    text: str


@dataclass(frozen=True)
class Hello:
    """A HELLO frame: sent once after reset, same text format as the ``info`` reply."""

    text: str


@dataclass(frozen=True)
class ErrorFrame:
    """An ERROR frame: ``code`` (see :class:`ErrorCode`) and an ASCII message."""

    code: int
    message: str

    @property
    def name(self) -> str:
        """Symbolic name of the code (``"BUSY"``) or ``"CODE_<n>"`` for unknown codes."""
        try:
            return ErrorCode(self.code).name
        except ValueError:
            return f"CODE_{self.code}"


Frame = Sample | Reply | Hello | ErrorFrame


def encode_frame(frame_type: int, payload: bytes) -> bytes:
    """Wrap ``payload`` (0..255 bytes) into a frame of type ``frame_type`` (0..255)."""
    if not 0 <= frame_type <= 255:
        raise ValueError(f"frame type must be 0..255, got {frame_type}")
    if len(payload) > MAX_PAYLOAD:
        raise ValueError(f"payload must be at most {MAX_PAYLOAD} bytes, got {len(payload)}")
    body = bytes((frame_type, len(payload))) + bytes(payload)
    return SYNC + body + struct.pack("<H", crc16_ccitt(body))


def encode_sample(sample: Sample) -> bytes:
    """A SAMPLE frame (17 bytes). ``seq`` and ``t_mcu_us`` are taken modulo 2^16 / 2^32."""
    for name, value, hi in (("adc0", sample.adc0, 0xFFFF), ("adc1", sample.adc1, 0xFFFF),
                            ("flags", sample.flags, 0xFF)):
        if not 0 <= value <= hi:
            raise ValueError(f"sample {name} must be 0..{hi}, got {value}")
    payload = _SAMPLE.pack(sample.seq % SEQ_MODULO, sample.t_mcu_us % T_MCU_MODULO,
                           sample.adc0, sample.adc1, sample.flags)
    return encode_frame(FrameType.SAMPLE, payload)


def _text(text: str) -> bytes:
    return text.encode("ascii", errors="replace")


def encode_reply(text: str) -> bytes:
    """A REPLY frame carrying ``text`` (ASCII, at most 255 bytes)."""
    return encode_frame(FrameType.REPLY, _text(text))


def encode_hello(text: str) -> bytes:
    """A HELLO frame carrying ``text`` (ASCII, at most 255 bytes)."""
    return encode_frame(FrameType.HELLO, _text(text))


def encode_error(code: int, message: str) -> bytes:
    """An ERROR frame: one code byte then ``message`` (ASCII, at most 254 bytes)."""
    if not 0 <= int(code) <= 255:
        raise ValueError(f"error code must be 0..255, got {code}")
    return encode_frame(FrameType.ERROR, bytes((int(code),)) + _text(message))


def encode_frame_obj(frame: Frame) -> bytes:
    """Encode any :data:`Frame` object."""
    if isinstance(frame, Sample):
        return encode_sample(frame)
    if isinstance(frame, Reply):
        return encode_reply(frame.text)
    if isinstance(frame, Hello):
        return encode_hello(frame.text)
    if isinstance(frame, ErrorFrame):
        return encode_error(frame.code, frame.message)
    raise TypeError(f"not a frame: {frame!r}")


def encode_command(line: str) -> bytes:
    """A host -> MCU command line, newline-terminated (ASCII)."""
    line = line.rstrip("\r\n")
    if "\n" in line or "\r" in line:
        raise ValueError(f"a command is one line, got {line!r}")
    return _text(line) + b"\n"


def parse_kv(text: str) -> dict[str, str]:
    """``key=value`` words of a reply/hello text (other words are ignored)."""
    return dict(w.split("=", 1) for w in text.split() if "=" in w)


def seq_diff(got: int, expected: int) -> int:
    """Samples missing between ``expected`` and ``got`` (u16 wrap-aware): 0..65535."""
    return (got - expected) % SEQ_MODULO


# --------------------------------------------------------------------------------------------
# Decoder


@dataclass
class DecoderStats:
    """Counters of a :class:`Decoder` (all cumulative since creation)."""

    #: bytes fed in
    bytes_in: int = 0
    #: frames accepted (valid CRC), of any type, including unknown types
    frames: int = 0
    #: SAMPLE frames accepted
    samples: int = 0
    #: candidate frames (sync found, plausible length) whose CRC did not match
    crc_errors: int = 0
    #: bytes that were not part of an accepted frame
    junk_bytes: int = 0
    #: number of sequence gaps (a sample's seq was not the expected one)
    seq_gaps: int = 0
    #: samples lost in those gaps (u16 wrap-aware)
    samples_missing: int = 0
    #: frames with a valid CRC but an unknown type (skipped)
    unknown_frames: int = 0
    #: samples with the overflow flag set
    overflow_flags: int = 0
    #: SAMPLE frames with a valid CRC but impossible values (an ADC code above 1023, a
    #: reserved flag bit, or a seq and t_mcu_us that do not fit the stream), dropped; they are
    #: counted in ``crc_errors`` too (a corruption the CRC missed)
    bad_samples: int = 0

    def copy(self) -> DecoderStats:
        """A snapshot of the counters."""
        return DecoderStats(**self.as_dict())

    def as_dict(self) -> dict[str, int]:
        """The counters as a plain dict."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass(frozen=True)
class DecoderEvent:
    """Something the host may want to log: ``kind`` in ``"crc_error"``, ``"junk"``,
    ``"gap"`` (detail: expected_seq, got_seq, missing), ``"unknown_frame"``,
    ``"bad_sample"`` (detail: seq, t_mcu_us, reason; also counted as a ``"crc_error"``) and
    ``"resync"`` (detail: seq, t_mcu_us; the stream's timing restarted)."""

    kind: str
    detail: dict[str, Any] = field(default_factory=dict)


#: Minimum payload length per known type (an ERROR has at least its code byte).
_MIN_LEN = {FrameType.SAMPLE: SAMPLE_PAYLOAD_LEN, FrameType.ERROR: 1}
#: Maximum payload length per known type.
_MAX_LEN = {FrameType.SAMPLE: SAMPLE_PAYLOAD_LEN}
#: Offset of the ASCII text in frames that carry text (an ERROR starts with its code byte).
_TEXT_START = {FrameType.REPLY: HEADER_LEN, FrameType.HELLO: HEADER_LEN,
               FrameType.ERROR: HEADER_LEN + 1}


class Decoder:
    """Incremental frame decoder. ``feed(data)`` returns the frames completed by ``data``.

    On a bad CRC or an impossible header it drops one byte and searches for the next sync, so
    a valid frame after garbage is found. Impossible: a SAMPLE length other than 11, an empty
    ERROR, a non-ASCII byte in a REPLY/HELLO/ERROR text, or a complete valid frame starting
    inside the claimed length while the claimed frame is still incomplete (so a garbage header
    with a long length never holds back the frames behind it).
    Sequence tracking: a ``ok start`` reply sets the expected seq to 0; an ``ok stop`` reply or
    a HELLO clears it (the next sample is accepted as is); otherwise each sample must follow
    the previous one (mod 2^16), else a gap is counted.

    Sample validation (:meth:`_impossible`): a SAMPLE whose CRC matched by chance can still be
    told from a real one. It is dropped, and counted in ``bad_samples`` and ``crc_errors``, when
    an ADC code is above :data:`ADC_MAX`, a reserved flag bit is set, or (once a reply or
    HELLO has given ``period_us``) its seq and t_mcu_us do not fit the last accepted sample:
    ``k = round(dt / period_us)`` samples later by the clock must be ``dseq`` later by the
    counter (mod 2^16) and ``dt`` within a quarter period of ``k * period_us``. A gap of
    dropped bytes keeps both in step and passes. Two consecutive samples that fit each other
    but not the reference mean the stream itself moved on (the reference was the bad one, or
    the device restarted its timing): the second is accepted as the new reference
    (``"resync"`` event), so a single corrupted sample never rejects the samples after it.

    ``max_events`` bounds the event list (oldest dropped); read it with :meth:`take_events`.
    """

    def __init__(self, *, max_events: int = 10_000) -> None:
        self.stats = DecoderStats()
        self._buf = bytearray()
        self._expected_seq: int | None = None
        self._events: deque[DecoderEvent] = deque(maxlen=max_events)
        #: the sample period on the MCU clock, from a reply or HELLO (``period_us=``)
        self._period_us: int | None = None
        #: (seq, t_mcu_us) of the last accepted sample, and of the last one rejected for its
        #: timing (the start of a new reference if the next one fits it)
        self._last: tuple[int, int] | None = None
        self._suspect: tuple[int, int] | None = None

    @property
    def pending_bytes(self) -> int:
        """Bytes held back waiting for the rest of a frame."""
        return len(self._buf)

    @property
    def expected_seq(self) -> int | None:
        """The seq the next sample should carry, or None if unknown."""
        return self._expected_seq

    def take_events(self) -> list[DecoderEvent]:
        """Events since the last call (oldest first)."""
        out = list(self._events)
        self._events.clear()
        return out

    def reset_sequence(self, expected: int | None = None) -> None:
        """Forget (or set) the expected seq, e.g. after reopening a port."""
        self._expected_seq = expected
        self._last = self._suspect = None

    def feed(self, data: bytes | bytearray | memoryview) -> list[Frame]:
        """Add ``data`` and return the frames it completed, in order. Never raises."""
        st = self.stats
        buf = self._buf
        st.bytes_in += len(data)
        buf += data
        out: list[Frame] = []
        junk = 0
        crc_bad = 0
        while True:
            i = buf.find(SYNC)
            if i < 0:
                # keep a trailing 0xA5: it may be the first sync byte of the next frame
                keep = 1 if buf[-1:] == SYNC[:1] else 0
                junk += len(buf) - keep
                del buf[: len(buf) - keep]
                break
            if i:
                junk += i
                del buf[:i]
            if len(buf) < HEADER_LEN:
                break
            ftype, length = buf[2], buf[3]
            if length < _MIN_LEN.get(ftype, 0) or length > _MAX_LEN.get(ftype, MAX_PAYLOAD):
                junk += 1
                del buf[:1]
                continue
            end = HEADER_LEN + length + CRC_LEN
            if ftype in _TEXT_START and not buf[_TEXT_START[ftype] : end - 2].isascii():
                # text payloads are ASCII: a byte >= 0x80 (e.g. the next frame's sync) means
                # this header is garbage; rejecting it now avoids waiting for a bogus length
                junk += 1
                del buf[:1]
                continue
            if len(buf) < end:
                if self._complete_frame_after(2):
                    # a whole valid frame follows inside the claimed length: the header is junk
                    junk += 1
                    del buf[:1]
                    continue
                break
            crc = buf[end - 2] | (buf[end - 1] << 8)
            if crc16_ccitt(buf[2 : end - 2]) != crc:
                st.crc_errors += 1
                crc_bad += 1
                junk += 1
                del buf[:1]
                continue
            payload = bytes(buf[HEADER_LEN : end - 2])
            del buf[:end]
            st.frames += 1
            frame = self._parse(ftype, payload)
            if frame is not None:
                out.append(frame)
        if junk:
            st.junk_bytes += junk
            self._events.append(DecoderEvent("junk", {"bytes": junk}))
        if crc_bad:
            self._events.append(DecoderEvent("crc_error", {"count": crc_bad}))
        return out

    def _complete_frame_after(self, start: int) -> bool:
        """Is there a complete frame with a valid CRC at a sync at or after ``start``?"""
        buf = self._buf
        j = buf.find(SYNC, start)
        while 0 <= j <= len(buf) - HEADER_LEN - CRC_LEN:
            ftype, length = buf[j + 2], buf[j + 3]
            end = j + HEADER_LEN + length + CRC_LEN
            if (_MIN_LEN.get(ftype, 0) <= length <= _MAX_LEN.get(ftype, MAX_PAYLOAD)
                    and end <= len(buf)
                    and crc16_ccitt(buf[j + 2 : end - 2])
                    == buf[end - 2] | (buf[end - 1] << 8)):
                return True
            j = buf.find(SYNC, j + 1)
        return False

    def _parse(self, ftype: int, payload: bytes) -> Frame | None:
        st = self.stats
        if ftype == FrameType.SAMPLE:
            seq, t, a0, a1, flags = _SAMPLE.unpack(payload)
            reason = self._impossible(seq, t, a0, a1, flags)
            if reason is not None:
                st.bad_samples += 1
                st.crc_errors += 1
                self._events.append(DecoderEvent(
                    "bad_sample", {"seq": seq, "t_mcu_us": t, "reason": reason}))
                self._events.append(DecoderEvent("crc_error", {"count": 1}))
                return None
            st.samples += 1
            if flags & FLAG_OVERFLOW:
                st.overflow_flags += 1
            exp = self._expected_seq
            if exp is not None and seq != exp:
                missing = seq_diff(seq, exp)
                st.seq_gaps += 1
                st.samples_missing += missing
                self._events.append(DecoderEvent(
                    "gap", {"expected_seq": exp, "got_seq": seq, "missing": missing}))
            self._expected_seq = (seq + 1) % SEQ_MODULO
            return Sample(seq, t, a0, a1, flags)
        if ftype == FrameType.REPLY:
            text = payload.decode("ascii", errors="replace")
            words = text.split()
            self._take_period(text)
            if words[:2] == ["ok", "start"]:
                self._expected_seq = 0
                self._last = self._suspect = None
            elif words[:2] == ["ok", "stop"]:
                self._expected_seq = None
                self._last = self._suspect = None
            return Reply(text)
        if ftype == FrameType.HELLO:
            self._expected_seq = None
            self._last = self._suspect = None
            text = payload.decode("ascii", errors="replace")
            self._take_period(text)
            return Hello(text)
        if ftype == FrameType.ERROR:
            return ErrorFrame(payload[0], payload[1:].decode("ascii", errors="replace"))
        st.unknown_frames += 1
        self._events.append(DecoderEvent("unknown_frame", {"type": ftype, "len": len(payload)}))
        return None

    def _take_period(self, text: str) -> None:
        """Remember ``period_us=`` of a reply or HELLO (the stream's stride on the MCU clock)."""
        v = parse_kv(text).get("period_us", "")
        if v.isdigit() and int(v) > 0:
            self._period_us = int(v)

    def _fits(self, ref: tuple[int, int], seq: int, t: int) -> bool:
        """Does a sample (seq, t) follow ``ref`` as the stream's stride says?"""
        assert self._period_us is not None
        period = self._period_us
        dseq = (seq - ref[0]) % SEQ_MODULO
        dt = (t - ref[1]) % T_MCU_MODULO
        k = (dt + period // 2) // period
        return k > 0 and (k - dseq) % SEQ_MODULO == 0 and abs(dt - k * period) <= period // 4

    def _impossible(self, seq: int, t: int, a0: int, a1: int, flags: int) -> str | None:
        """Why a SAMPLE cannot be real (None: it can; then it becomes the reference)."""
        if a0 > ADC_MAX or a1 > ADC_MAX:
            return f"adc above {ADC_MAX} ({a0}, {a1})"
        if flags & FLAG_RESERVED:
            return f"reserved flag bits set (0x{flags:02x})"
        checked = self._period_us is not None and self._last is not None
        if checked and not self._fits(self._last, seq, t):
            assert self._last is not None
            if self._suspect is not None and self._fits(self._suspect, seq, t):
                self._events.append(DecoderEvent("resync", {"seq": seq, "t_mcu_us": t}))
            else:
                self._suspect = (seq, t)
                return (f"seq {seq} and t_mcu_us {t} do not fit the previous sample "
                        f"(seq {self._last[0]}, t_mcu_us {self._last[1]})")
        self._last = (seq, t)
        self._suspect = None
        return None
