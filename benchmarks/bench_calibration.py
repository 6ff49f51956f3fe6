"""Calibration accuracy on the virtual FSR, side by side with the hobbyist conversion.

For several simulated parts (seeds) and two conditions (ideal: hysteresis and creep off;
full: the default FSR model with 10% hysteresis, creep, noise, part spread), run the
calibration (up and down through 0, 0.5, 1, 2, 5, 10, 15 N, settled windows), then measure
loads that were not used in the fit going up from rest, and print the force error of the
fitted curve and of the widely copied hobbyist formula (dataset.calibration.
hobbyist_counts_to_newtons), in N and in % of full scale (15 N).

    .venv/bin/python benchmarks/bench_calibration.py            # in-memory sampling (fast)
    .venv/bin/python benchmarks/bench_calibration.py --rig      # through VirtualFirmware + Rig

``--rig`` drives the real command path (rig.calibrate.run_session on a speed-0 virtual rig).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from dataset.calibration import counts_to_newtons, fit_sensor, hobbyist_counts_to_newtons
from dataset.settling import SettleCriterion
from rig.sim.fsr import FSRParams, FSRSensor, settled_load_points

LOADS = (0.0, 0.5, 1.0, 2.0, 5.0, 10.0, 15.0)
TEST_LOADS = (0.7, 1.5, 3.0, 4.0, 7.0, 8.5, 12.0, 13.5)
CONDITIONS = {
    "ideal": dict(hysteresis=0.0, creep=0.0),
    "full": {},
}


def run_memory(params: FSRParams, seed: int):
    sensor = FSRSensor(params, seed=seed)
    crit = SettleCriterion(window_s=2.0)
    steps = [(v, "up") for v in LOADS] + [(v, "down") for v in reversed(LOADS[:-1])]
    pts, t = settled_load_points(sensor, steps, dur_s=6.0, gap_s=1.0, criterion=crit)
    curve = fit_sensor(pts, sensor="left")
    test, _ = settled_load_points(sensor, [(0.0, "up")] + [(v, "up") for v in TEST_LOADS],
                                  t0_s=t, dur_s=6.0, gap_s=1.0, criterion=crit)
    return curve, np.array([p.counts_mean for p in test[1:]])


def run_rig(params: FSRParams, seed: int):
    from rig.calibrate import PromptRequest, SessionConfig, measure, run_session
    from rig.device import Rig
    from rig.sim.firmware import VirtualFirmware

    left = FSRSensor(params, seed=seed)
    right = FSRSensor(params, seed=seed + 1000)
    crit = SettleCriterion(window_s=2.0)
    with VirtualFirmware(speed=0, fsr_left=left, fsr_right=right, seed=seed) as fw, \
            Rig.open(fw.port) as rig:
        def prompt(req: PromptRequest) -> None:
            fw.set_force(req.load_N if req.sensor == "left" else 0.0, 0.0)

        res = run_session(rig, SessionConfig(settle=crit), prompt=prompt)
        counts = []
        for load in (0.0, *TEST_LOADS):
            fw.set_force(load, 0.0)
            m = measure(rig, sensor="left", load_N=load, direction="up", settle=crit)
            counts.append(m.point.counts_mean)
    return res.calibration.curve("left"), np.array(counts[1:])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=4, help="simulated parts per condition")
    ap.add_argument("--rig", action="store_true", help="through VirtualFirmware + Rig")
    args = ap.parse_args(argv)
    loads = np.array(TEST_LOADS)
    fs = LOADS[-1]
    print(f"calibration loads {LOADS} N; test loads (not in the fit) {TEST_LOADS} N; "
          f"full scale {fs:g} N; path: {'virtual rig' if args.rig else 'in-memory sampling'}")
    print(f"{'condition':9s} {'seed':>4s} {'model':13s} {'fit max|e| N':>12s} {'%FS':>6s} "
          f"{'hobby max|e| N':>14s} {'%FS':>6s} {'hobby<=5N %FS':>14s} "
          f"{'hyst meas.':>10s} {'band N':>7s} {'in band':>7s} {'s':>5s}")
    for cond, overrides in CONDITIONS.items():
        params = FSRParams(**overrides)
        worst, worst_h = 0.0, 0.0
        for seed in range(args.seeds):
            t0 = time.perf_counter()
            curve, c = (run_rig if args.rig else run_memory)(params, seed)
            f, _ = counts_to_newtons(c, curve)
            e = np.abs(f - loads)
            eh = np.abs(hobbyist_counts_to_newtons(c) - loads)
            low = loads <= 5.0
            h = curve.info["hysteresis"]
            band_ok = bool(np.all(e <= params.hysteresis * loads + 0.005 * fs)) \
                if params.hysteresis else bool(e.max() <= 0.01 * fs)
            worst, worst_h = max(worst, e.max()), max(worst_h, eh.max())
            print(f"{cond:9s} {seed:4d} {curve.model:13s} {e.max():12.3f} "
                  f"{100 * e.max() / fs:6.2f} {eh.max():14.2f} {100 * eh.max() / fs:6.1f} "
                  f"{100 * eh[low].max() / fs:14.1f} {100 * h['max_fraction']:9.1f}% "
                  f"{h['band_N']:7.3f} {str(band_ok):>7s} {time.perf_counter() - t0:5.1f}")
        print(f"{cond:9s} worst: calibrated {worst:.3f} N ({100 * worst / fs:.2f}% FS), "
              f"hobbyist {worst_h:.2f} N ({100 * worst_h / fs:.1f}% FS)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
