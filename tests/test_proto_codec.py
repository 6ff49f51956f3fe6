"""rig.protocol: CRC, encoder and the incremental decoder (pure, no ports)."""

from __future__ import annotations

import struct

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rig import protocol as p

# Deterministic: the CRC can in principle accept a corrupted frame with probability 2^-16;
# a fixed example set makes a pass reproducible instead of a rare flake.
PROPS = settings(derandomize=True, max_examples=200, deadline=None,
                 suppress_health_check=[HealthCheck.too_slow])

texts = st.text(alphabet=st.characters(min_codepoint=32, max_codepoint=126), max_size=60)
samples = st.builds(p.Sample, seq=st.integers(0, 0xFFFF), t_mcu_us=st.integers(0, 2**32 - 1),
                    adc0=st.integers(0, 1023), adc1=st.integers(0, 1023),
                    flags=st.integers(0, 3))
frames = st.one_of(
    samples,
    st.builds(p.Reply, text=texts),
    st.builds(p.Hello, text=texts),
    st.builds(p.ErrorFrame, code=st.integers(1, 5), message=texts),
)


def test_crc_check_value() -> None:
    assert p.crc16_ccitt(b"123456789") == 0x29B1
    assert p.crc16_ccitt(b"") == 0xFFFF


@PROPS
@given(st.binary(max_size=300))
def test_crc_matches_bitwise_reference(data: bytes) -> None:
    assert p.crc16_ccitt(data) == p.crc16_ccitt_reference(data)


def test_sample_frame_layout() -> None:
    s = p.Sample(seq=0x0102, t_mcu_us=0x03040506, adc0=1023, adc1=7, flags=1)
    b = p.encode_sample(s)
    assert len(b) == p.SAMPLE_FRAME_LEN == 17
    assert b[:4] == b"\xa5\x5a\x01\x0b"
    assert b[4:6] == b"\x02\x01"  # little-endian seq
    assert b[6:10] == b"\x06\x05\x04\x03"
    assert struct.unpack("<H", b[-2:])[0] == p.crc16_ccitt(b[2:-2])
    assert s.led and not s.overflow
    assert p.Sample(0, 0, 0, 0, 2).overflow


def test_encode_validates() -> None:
    with pytest.raises(ValueError, match="adc0"):
        p.encode_sample(p.Sample(0, 0, 70000, 0, 0))
    with pytest.raises(ValueError, match="255"):
        p.encode_reply("x" * 256)
    with pytest.raises(ValueError, match="one line"):
        p.encode_command("info\nstart")
    assert p.encode_command("rate 100") == b"rate 100\n"


def test_parse_kv_ignores_words() -> None:
    kv = p.parse_kv("gripforce fw=1.0.0 proto=1 rate_hz=100 a=b=c")
    assert kv == {"fw": "1.0.0", "proto": "1", "rate_hz": "100", "a": "b=c"}


@PROPS
@given(st.lists(frames, max_size=30), st.data())
def test_roundtrip_any_chunking(fs: list[p.Frame], data: st.DataObject) -> None:
    wire = b"".join(p.encode_frame_obj(f) for f in fs)
    cuts = sorted(data.draw(st.lists(st.integers(0, len(wire)), max_size=10)))
    dec = p.Decoder()
    got: list[p.Frame] = []
    prev = 0
    for c in [*cuts, len(wire)]:
        got += dec.feed(wire[prev:c])
        prev = c
    assert got == fs
    assert dec.stats.frames == len(fs)
    assert dec.stats.crc_errors == 0 and dec.stats.junk_bytes == 0
    assert dec.pending_bytes == 0


@PROPS
@given(st.binary(max_size=2000), st.lists(st.integers(1, 64), max_size=20))
def test_never_raises_and_accounts_every_byte(data: bytes, chunks: list[int]) -> None:
    dec = p.Decoder()
    pos = 0
    accepted = 0
    for n in [*chunks, len(data)]:
        for f in dec.feed(data[pos:pos + n]):
            accepted += len(p.encode_frame_obj(f))
        pos += n
    st_ = dec.stats
    assert st_.bytes_in == len(data)
    assert st_.junk_bytes + accepted + dec.pending_bytes == len(data)
    # random bytes practically never form a valid frame
    assert st_.frames == 0 or b"\xa5\x5a" in data


@st.composite
def corrupted_streams(draw: st.DrawFn) -> tuple[bytes, list[p.Frame], int]:
    """Frames, some corrupted by byte substitution, with garbage in between.

    Returns (wire bytes, the frames that must be decoded, number of corrupted frames)."""
    fs = draw(st.lists(frames, min_size=1, max_size=25))
    wire = bytearray()
    good: list[p.Frame] = []
    n_bad = 0
    for f in fs:
        if draw(st.booleans()):
            wire += draw(st.binary(max_size=12))
        b = bytearray(p.encode_frame_obj(f))
        if draw(st.integers(0, 3)) == 0:
            k = draw(st.integers(0, len(b) - 1))
            b[k] = (b[k] + draw(st.integers(1, 255))) % 256
            n_bad += 1
        else:
            good.append(f)
        wire += b
    return bytes(wire), good, n_bad


@PROPS
@given(corrupted_streams(), st.integers(1, 50))
def test_corruption_never_accepted_and_resync(stream: tuple[bytes, list[p.Frame], int],
                                              chunk: int) -> None:
    wire, good, _ = stream
    dec = p.Decoder()
    got: list[p.Frame] = []
    for i in range(0, len(wire), chunk):
        got += dec.feed(wire[i:i + chunk])
    # every frame after the corruption is found again; no corrupted frame is ever accepted
    assert got == good


@PROPS
@given(st.integers(0, 0xFFFF), st.lists(st.booleans(), min_size=1, max_size=80),
       st.integers(0, 10_000))
def test_counters_under_corruption(seq0: int, corrupt: list[bool], salt: int) -> None:
    """Consecutive samples, some with a corrupted payload/CRC byte: gaps and missing exact."""
    wire = bytearray()
    n = len(corrupt)
    for i, bad in enumerate(corrupt):
        b = bytearray(p.encode_sample(p.Sample((seq0 + i) % 65536, 1000 * i, i % 1024,
                                                (salt + i) % 1024, 0)))
        if bad:
            k = 4 + (salt + 7 * i) % (len(b) - 4)  # a payload or CRC byte, never the header
            b[k] ^= 1 + (salt + i) % 255
        wire += b
    dec = p.Decoder()
    got = dec.feed(bytes(wire))
    # trailing corrupted samples cannot be detected as a gap (nothing follows them)
    last_good = max((i for i, b in enumerate(corrupt) if not b), default=-1)
    inner = corrupt[: last_good + 1]
    first_good = next((i for i, b in enumerate(corrupt) if not b), None)
    lead = first_good if first_good is not None else n
    runs = sum(1 for i, b in enumerate(inner) if b and i >= lead and (i == 0 or not inner[i - 1]))
    st_ = dec.stats
    assert [s.seq for s in got] == [(seq0 + i) % 65536 for i, b in enumerate(corrupt) if not b]
    assert st_.samples == n - sum(corrupt)
    assert st_.crc_errors >= sum(corrupt)
    assert st_.seq_gaps == runs
    assert st_.samples_missing == sum(inner[lead:])
    assert st_.junk_bytes + 17 * st_.samples + dec.pending_bytes == len(wire)
    gaps = [e for e in dec.take_events() if e.kind == "gap"]
    assert len(gaps) == runs
    assert sum(e.detail["missing"] for e in gaps) == st_.samples_missing


def test_seq_wrap() -> None:
    dec = p.Decoder()
    seqs = [65533, 65534, 65535, 0, 1, 2]
    dec.feed(b"".join(p.encode_sample(p.Sample(s, 0, 0, 0, 0)) for s in seqs))
    assert dec.stats.seq_gaps == 0 and dec.stats.samples == 6
    dec.feed(p.encode_sample(p.Sample(65534, 0, 0, 0, 0)))  # from 3 to 65534
    assert dec.stats.seq_gaps == 1 and dec.stats.samples_missing == 65531
    dec.feed(p.encode_sample(p.Sample(1, 0, 0, 0, 0)))  # 65535 and 0 lost across the wrap
    assert dec.stats.seq_gaps == 2 and dec.stats.samples_missing == 65531 + 2
    assert p.seq_diff(1, 65535) == 2


def test_start_reply_resets_sequence() -> None:
    dec = p.Decoder()
    s = [p.encode_sample(p.Sample(i, 0, 0, 0, 0)) for i in range(5)]
    wire = (s[0] + s[1] + s[2] + p.encode_reply("ok stop samples=3 overflows=0")
            + p.encode_reply("ok start rate_hz=100 led_ms=100000") + s[0] + s[1]
            + p.encode_reply("ok stop samples=2 overflows=0")
            + p.encode_reply("ok start rate_hz=100 led_ms=100000") + s[2])
    got = dec.feed(wire)
    assert len(got) == 10
    # only the last stream lost samples 0 and 1
    assert dec.stats.seq_gaps == 1 and dec.stats.samples_missing == 2
    dec.feed(p.encode_hello("gripforce fw=1.0.0 proto=1"))
    assert dec.expected_seq is None


def test_unknown_frame_skipped_and_counted() -> None:
    dec = p.Decoder()
    wire = p.encode_frame(0x7F, b"future") + p.encode_reply("ok")
    assert dec.feed(wire) == [p.Reply("ok")]
    assert dec.stats.unknown_frames == 1 and dec.stats.frames == 2
    ev = dec.take_events()
    assert [e.kind for e in ev] == ["unknown_frame"]
    assert dec.take_events() == []


def test_impossible_sample_length_resyncs() -> None:
    dec = p.Decoder()
    wire = b"\xa5\x5a\x01\xff" + p.encode_sample(p.Sample(3, 4, 5, 6, 0))
    assert dec.feed(wire) == [p.Sample(3, 4, 5, 6, 0)]
    assert dec.stats.junk_bytes == 4 and dec.stats.crc_errors == 0


def test_error_frame_name() -> None:
    dec = p.Decoder()
    (f,) = dec.feed(p.encode_error(p.ErrorCode.BUSY, "busy: streaming"))
    assert isinstance(f, p.ErrorFrame) and f.name == "BUSY" and f.message == "busy: streaming"
    assert p.ErrorFrame(99, "").name == "CODE_99"


@pytest.mark.parametrize("garbage", [b"\xa5\x5a\x02\xff", b"\xa5\x5a\x7f\xf0", b"\xa5\x5a\x03\x40",
                                     b"\xa5\x5a"])
def test_bogus_long_header_does_not_hold_back_a_reply(garbage: bytes) -> None:
    """A reply is the last thing a stopped device sends: it must come out at once."""
    dec = p.Decoder()
    assert dec.feed(garbage + p.encode_reply("ok stop samples=0 overflows=0")) == [
        p.Reply("ok stop samples=0 overflows=0")]
    assert dec.pending_bytes == 0
    assert dec.stats.junk_bytes == len(garbage)
