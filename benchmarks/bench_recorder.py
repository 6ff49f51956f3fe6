"""Recorder throughput: 10 minutes of simulated 1000 Hz data, as fast as the simulator sends it.

The virtual firmware runs in its own process (speed=0: as fast as the host reads, with
back-pressure, so nothing is dropped on the firmware side); this process runs the real recorder
(rig.recorder.record -> rig.device.Rig -> HDF5) and measures its own CPU time.

Prints: samples expected/recorded, samples lost (must be 0), gaps, CRC errors, wall time, the
recorder's CPU time in total and per simulated second, and the file size.

    .venv/bin/python benchmarks/bench_recorder.py [--minutes 10] [--rate 1000]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

SIM = r"""
import json, sys
from rig.sim.firmware import VirtualFirmware
fw = VirtualFirmware(seed=1, rate_hz=int(sys.argv[1]), speed=0.0, keep_truth=False)
print(fw.start(), flush=True)
sys.stdin.readline()
st = fw.stats
print(json.dumps({"samples_sent": st.samples_sent, "samples_dropped": st.samples_dropped}),
      flush=True)
fw.stop()
"""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--rate", type=int, default=1000)
    args = ap.parse_args()

    from dataset.recording import Recording
    from rig.recorder import RecordConfig, record

    duration_s = args.minutes * 60.0
    sim = subprocess.Popen([sys.executable, "-c", SIM, str(args.rate)], cwd=ROOT,
                           stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        port = sim.stdout.readline().strip()
        with tempfile.TemporaryDirectory() as d:
            out = Path(d) / "bench.h5"
            cpu0, wall0 = time.process_time(), time.perf_counter()
            res = record(RecordConfig(port=port, output=out, duration_s=duration_s,
                                      rate_hz=args.rate))
            cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
            rec = Recording.open(out)
            size = os.path.getsize(out)
            summary = rec.summary()
        sim.stdin.write("\n")
        sim.stdin.flush()
        fw_stats = json.loads(sim.stdout.readline())
    finally:
        if sim.poll() is None:
            sim.stdin.close()
            sim.wait(10)
    expected = round(duration_s * args.rate)
    lost = expected - rec.n_samples
    print(f"simulated          {duration_s:.0f} s at {args.rate} Hz = {expected} samples")
    print(f"recorded           {rec.n_samples} samples, end: {res.end_reason}")
    print(f"samples lost       {lost}  (gaps {summary['gaps']}, missing "
          f"{summary['samples_missing']}, CRC errors {summary['crc_errors']}, "
          f"firmware dropped {fw_stats['samples_dropped']})")
    print(f"wall time          {wall:.1f} s ({duration_s / wall:.1f}x real time)")
    print(f"recorder CPU       {cpu:.2f} s total, {1e3 * cpu / duration_s:.2f} ms per simulated "
          f"second ({100 * cpu / duration_s:.2f} % of one core in real time)")
    print(f"file               {size / 2**20:.1f} MiB ({size / rec.n_samples:.1f} B/sample)")
    return 0 if lost == 0 and summary["samples_missing"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
