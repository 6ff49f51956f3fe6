"""Fuzz the wire decoder with mutated valid streams; count what gets through.

A valid stream is what a session sends: a HELLO and the ``ok start`` reply (with
``period_us``; a command's reply is checked and repeated by the host, so these are left
intact), samples 10 000 us apart with the LED on for the first part, an OVERFLOW error now and
then and the ``ok stop`` reply. Its bytes are mutated (bit flips, replaced, inserted and
deleted bytes, each at a quarter of the rate) at rates 1e-4, 1e-3, 1e-2 and 5e-2 per byte, and
fed to the decoder in random chunks. Printed: megabytes decoded, samples accepted, samples
with an impossible value accepted (ADC above 1023, reserved flag bits, a seq or t_mcu_us the
stream never sent), corrupted samples accepted with possible values (ADC or LED bits changed
within their ranges), and samples the decoder dropped as impossible; with ``--no-check`` the
decoder's sample validation is switched off (what it was before).

    .venv/bin/python benchmarks/fuzz_decoder.py --mb 20 --seed 1
"""

from __future__ import annotations

import argparse

import numpy as np

from rig import protocol as p

PERIOD_US = 10_000
T0_US = 123_456


#: What the host reads before the stream (a command's reply is checked, and repeated, by the
#: host: the fuzzer leaves it intact and mutates what follows).
PREFIX = (p.encode_hello(f"gripforce fw=1.0.0 proto=1 rate_hz=100 period_us={PERIOD_US}")
          + p.encode_reply(f"ok start rate_hz=100 led_ms=30000 period_us={PERIOD_US}"))


def stream(rng: np.random.Generator, n: int, seq0: int = 0) -> tuple[bytes, dict[int, p.Sample]]:
    """A valid session stream of ``n`` samples after :data:`PREFIX` (without it) and the
    samples it carries by seq."""
    out = bytearray()
    led_off = int(rng.integers(n // 4, 3 * n // 4))
    truth: dict[int, p.Sample] = {}
    adc = rng.integers(0, 1024, size=(n, 2))
    for k in range(n):
        s = p.Sample((seq0 + k) % p.SEQ_MODULO, (T0_US + (seq0 + k) * PERIOD_US) % p.T_MCU_MODULO,
                     int(adc[k, 0]), int(adc[k, 1]), p.FLAG_LED if k < led_off else 0)
        truth[s.seq] = s
        out += p.encode_sample(s)
        if k % 997 == 500:
            out += p.encode_error(p.ErrorCode.OVERFLOW, "overflow dropped=3 total=3")
    out += p.encode_reply(f"ok stop samples={n} overflows=0")
    return bytes(out), truth


def mutate(rng: np.random.Generator, data: bytes, rate: float) -> bytes:
    """Bit flips, replaced, inserted and deleted bytes, each at about ``rate / 4`` per byte."""
    b = np.frombuffer(data, np.uint8).copy()
    n = b.size
    kind = rng.integers(0, 4, size=n)
    hit = rng.random(n) < rate
    flip = hit & (kind == 0)
    b[flip] ^= (1 << rng.integers(0, 8, size=int(flip.sum()))).astype(np.uint8)
    repl = hit & (kind == 1)
    b[repl] = rng.integers(0, 256, size=int(repl.sum()), dtype=np.uint8)
    keep = ~(hit & (kind == 2))
    ins = hit & (kind == 3)
    pieces = []
    start = 0
    for i in np.flatnonzero(ins):
        pieces.append(b[start:i][keep[start:i]])
        pieces.append(rng.integers(0, 256, size=int(rng.integers(1, 20)), dtype=np.uint8))
        start = i
    pieces.append(b[start:][keep[start:]])
    return np.concatenate(pieces).tobytes()


def decode(data: bytes, rng: np.random.Generator,
            decoder: p.Decoder | None = None) -> tuple[p.Decoder, list[p.Frame]]:
    dec = decoder if decoder is not None else p.Decoder()
    got: list[p.Frame] = []
    pos = 0
    while pos < len(data):
        n = int(rng.integers(1, 4096))
        got += dec.feed(data[pos:pos + n])
        pos += n
    return dec, got


def impossible(s: p.Sample, truth: dict[int, p.Sample]) -> bool:
    """Not a value the firmware can send at this seq (the stream's own samples define it)."""
    return (s.adc0 > p.ADC_MAX or s.adc1 > p.ADC_MAX or bool(s.flags & p.FLAG_RESERVED)
            or s.seq not in truth or s.t_mcu_us != truth[s.seq].t_mcu_us)


def run(mb: float, seed: int, check: bool = True) -> dict[str, int]:
    """Decode ``mb`` megabytes of mutated streams; the counts described in the module doc."""
    rng = np.random.default_rng(seed)
    rates = (1e-4, 1e-3, 1e-2, 5e-2)
    out = {"bytes": 0, "accepted": 0, "impossible_accepted": 0, "corrupted_accepted": 0,
           "dropped_as_impossible": 0, "streams": 0}
    while out["bytes"] < mb * 1e6:
        seq0 = int(rng.integers(0, p.SEQ_MODULO))
        wire, truth = stream(rng, 6000, seq0)
        mutated = mutate(rng, wire, rates[out["streams"] % len(rates)])
        out["streams"] += 1
        out["bytes"] += len(mutated)
        dec = p.Decoder()
        if not check:
            dec._impossible = lambda *a: None  # type: ignore[method-assign]
        dec, got = decode(PREFIX + mutated, rng, dec)
        for s in got:
            if not isinstance(s, p.Sample):
                continue
            out["accepted"] += 1
            if impossible(s, truth):
                out["impossible_accepted"] += 1
            elif s != truth[s.seq]:
                out["corrupted_accepted"] += 1
        out["dropped_as_impossible"] += dec.stats.bad_samples
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mb", type=float, default=20.0, help="megabytes of mutated streams")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--no-check", action="store_true", help="switch the sample validation off")
    a = ap.parse_args()
    r = run(a.mb, a.seed, check=not a.no_check)
    print(f"{r['bytes'] / 1e6:.1f} MB in {r['streams']} streams: {r['accepted']} samples "
          f"accepted, {r['impossible_accepted']} of them impossible, "
          f"{r['corrupted_accepted']} corrupted within range; "
          f"{r['dropped_as_impossible']} dropped as impossible")


if __name__ == "__main__":
    main()
