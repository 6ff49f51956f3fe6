"""Decoder fuzzing: 12 MB of mutated valid streams, never an exception, never an impossible sample.

The streams and mutations are benchmarks/fuzz_decoder.py's (seeded). Every accepted sample
must be one the stream really carried: an ADC code above 1023, a reserved flag bit, or a seq
and t_mcu_us off the stream's stride would be a corruption that passed the CRC by chance.
"""

from __future__ import annotations

import numpy as np
import pytest
from helpers.benchmarks import load_benchmark

from rig import protocol as p

_fuzz = load_benchmark("fuzz_decoder")
PERIOD_US = _fuzz.PERIOD_US
PREFIX = _fuzz.PREFIX
T0_US = _fuzz.T0_US
run = _fuzz.run
stream = _fuzz.stream


@pytest.mark.slow
def test_mutated_streams_never_yield_an_impossible_sample() -> None:
    r = run(12.0, seed=20261222)  # never raises
    assert r["bytes"] >= 10_000_000 and r["accepted"] > 500_000
    assert r["impossible_accepted"] == 0
    # the CRC lets about 1 in 65536 corrupted frames through: some were caught by the values
    assert r["dropped_as_impossible"] > 0
    # a corruption confined to the ADC or LED bits keeps every value possible; rare
    assert r["corrupted_accepted"] <= 5


def test_impossible_values_are_dropped_and_counted() -> None:
    wire, _ = stream(np.random.default_rng(1), 10)
    stop = p.encode_reply("ok stop samples=10 overflows=0")
    assert wire.endswith(stop)
    dec = p.Decoder()
    frames = dec.feed(PREFIX + wire[: -len(stop)])
    assert len([f for f in frames if isinstance(f, p.Sample)]) == 10
    cases = [
        p.Sample(10, T0_US + 10 * PERIOD_US, 38400, 3, 1),  # ADC above full scale
        p.Sample(10, T0_US + 10 * PERIOD_US, 3, 3, 0x41),  # a reserved flag bit
        p.Sample(10, T0_US + 57 * PERIOD_US, 3, 3, 1),  # time 47 samples ahead of seq
        p.Sample(4000, T0_US + 11 * PERIOD_US, 3, 3, 1),  # seq far ahead of the time
    ]
    for i, s in enumerate(cases):
        assert dec.feed(p.encode_sample(s)) == []
        assert dec.stats.bad_samples == i + 1 and dec.stats.crc_errors == i + 1
    # the next real sample is accepted, with the one sample it replaces counted as missing
    nxt = p.Sample(11, T0_US + 11 * PERIOD_US, 5, 6, 1)
    assert dec.feed(p.encode_sample(nxt)) == [nxt]
    assert dec.stats.samples_missing == 1 and dec.stats.seq_gaps == 1
    kinds = [e.kind for e in dec.take_events()]
    assert kinds.count("bad_sample") == 4 and "resync" not in kinds


def test_dropped_bytes_gap_is_not_a_bad_sample() -> None:
    """Samples lost to dropped bytes leave seq and time in step: a gap, not a corruption."""
    dec = p.Decoder()
    dec.feed(p.encode_reply(f"ok start rate_hz=100 led_ms=1000 period_us={PERIOD_US}"))
    seqs = [0, 1, 2, 40, 41, 7000, 7001]
    got = dec.feed(b"".join(p.encode_sample(p.Sample(k, T0_US + k * PERIOD_US, 1, 2, 1))
                            for k in seqs))
    assert [s.seq for s in got] == seqs
    assert dec.stats.bad_samples == 0 and dec.stats.samples_missing == 37 + 6958


def test_a_restarted_clock_is_followed_after_one_sample() -> None:
    """Two samples that fit each other but not the reference: the stream moved on (here the
    MCU time jumps); the second becomes the new reference, so later samples are kept."""
    dec = p.Decoder()
    dec.feed(p.encode_reply(f"ok start rate_hz=100 led_ms=1000 period_us={PERIOD_US}"))
    first = [p.Sample(k, T0_US + k * PERIOD_US, 1, 2, 1) for k in range(5)]
    later = [p.Sample(k, 9_000_000 + k * PERIOD_US, 1, 2, 1) for k in range(5, 50)]
    got = dec.feed(b"".join(p.encode_sample(s) for s in first + later))
    assert got == first + later[1:]
    assert dec.stats.bad_samples == 1
    assert [e.kind for e in dec.take_events()].count("resync") == 1


def test_without_a_period_only_values_are_checked() -> None:
    """A decoder that never saw ``period_us`` (e.g. fed a capture mid-stream) cannot check the
    timing; it still drops impossible values."""
    dec = p.Decoder()
    ok = [p.Sample(k, 17 * k * k, 1, 2, 0) for k in range(4)]
    got = dec.feed(b"".join(p.encode_sample(s) for s in ok)
                   + p.encode_sample(p.Sample(4, 0, 1024, 0, 0)))
    assert got == ok and dec.stats.bad_samples == 1
