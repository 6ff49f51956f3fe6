"""Estimator accuracy on synthetic sessions with the paper's protocol, end to end.

For each seed: ``rig.sim.session.simulate_session`` (100 s, default 640x360), a calibration
of that session's two virtual FSRs (settled loads measured in memory, ``fit_sensor``), an
episode (``dataset.build.build_episode``), then one split over all episodes (one contiguous
25 s test block per episode, 1 s guards: ``dataset.split``), ``rig train`` and
``rig evaluate`` through their library functions. Prints the paper-style table and writes
the report to ``<workdir>/report``.

    .venv/bin/python benchmarks/bench_estimators.py --workdir /tmp/gf_bench [--seeds 1 2]
        [--duration 100] [--size 640x360] [--flow dis]

Existing session/episode files in the workdir are reused (delete them to regenerate).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

LOADS = (0.0, 0.5, 1.0, 2.0, 5.0, 10.0, 15.0)


def calibrate_memory(seed: int, path: Path) -> Path:
    """A calibration file for ``make_sensor_pair(seed)`` (the session's sensors)."""
    from dataset.calibration import Calibration, LoadPoint, fit_sensor, utc_now
    from dataset.settling import SettleCriterion, find_settled_window
    from rig.sim.fsr import make_sensor_pair

    if path.exists():
        return path
    crit = SettleCriterion(window_s=2.0)
    curves = {}
    for name, sensor in zip(("left", "right"), make_sensor_pair(seed), strict=True):
        pts, t = [], 0.0
        steps = [(v, "up") for v in LOADS] + [(v, "down") for v in reversed(LOADS[:-1])]
        for load, direction in steps:
            ts = t + np.arange(0.0, 6.0, 0.01)
            cs = np.array([sensor.counts(load, x) for x in ts], dtype=float)
            i0, i1, ok = find_settled_window(ts, cs, crit)
            keep = cs[i0:i1]
            pts.append(LoadPoint(load_N=load, direction=direction,
                                 counts_mean=float(keep.mean()), counts_std=float(keep.std()),
                                 n_samples=i1 - i0, settled=ok))
            t = ts[-1] + 1.0
        curves[name] = fit_sensor(pts, sensor=name)
    Calibration(sensors=curves, created_utc=utc_now(), source={"method": "bench"}).save(path)
    return path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workdir", type=Path, required=True)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--duration", type=float, default=100.0)
    ap.add_argument("--size", default="640x360")
    ap.add_argument("--flow", default="dis")
    ap.add_argument("--split-seed", type=int, default=0)
    args = ap.parse_args()
    from dataset.build import build_episode
    from dataset.split import SplitConfig, make_split
    from estimators.evaluate import STREAM_TITLES, evaluate_episode, write_report
    from estimators.features import FeatureParams
    from estimators.temporal import TemporalParams
    from estimators.train import TrainConfig, fit_force_model, load_split_episodes
    from rig.sim.session import simulate_session

    w, h = (int(v) for v in args.size.split("x"))
    wd = args.workdir
    wd.mkdir(parents=True, exist_ok=True)
    episodes = []
    for seed in args.seeds:
        sdir = wd / f"session{seed}"
        t0 = time.perf_counter()
        if not (sdir / "truth.h5").exists():
            simulate_session(sdir, duration_s=args.duration, seed=seed, resolution=(w, h))
            print(f"session {seed}: simulated in {time.perf_counter() - t0:.0f} s",
                  file=sys.stderr)
        cal = calibrate_memory(seed, wd / f"cal{seed}.json")
        ep = wd / f"ep{seed}.h5"
        if not ep.exists():
            build_episode(sdir / "recording.h5", sdir / "video.mov", cal, ep)
        episodes.append(ep)
    split_path = wd / "split.json"
    if not split_path.exists():
        make_split(episodes, SplitConfig(seed=args.split_seed)).save(split_path)
    cfg = TrainConfig(features=FeatureParams(temporal=TemporalParams(method=args.flow)))
    t0 = time.perf_counter()
    eps = load_split_episodes(split_path, cfg.features)
    print(f"features: {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    t0 = time.perf_counter()
    model = fit_force_model(eps, cfg, on_progress=lambda m: print(m, file=sys.stderr))
    print(f"training: {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    from estimators.evaluate import training_label_range

    results = [evaluate_episode(model, ep, training_label_range(eps)) for ep in eps]
    write_report(results, model, wd / "report")
    print(f"{'stream':<36}" + "".join(f"{r.name + ' MSE':>14}{r.name + ' r2':>10}"
                                      for r in results))
    for k, title in STREAM_TITLES.items():
        print(f"{title:<36}" + "".join(
            f"{r.metrics[k]['mse_N2']:>14.4f}{r.metrics[k]['r2']:>10.3f}" for r in results))
    print("RMSE N / % range / MSE ADC:")
    for r in results:
        for k in STREAM_TITLES:
            m = r.metrics[k]
            print(f"  {r.name} {k:<16} {m['rmse_N']:.3f} N  {m['rmse_pct_range']:.1f} %  "
                  f"{m['mse_adc']:.1f}")
    ok = all(r.metrics["fused"]["r2"] >= 0.95 and r.metrics["fused"]["mse_N2"] <
             min(r.metrics["spatial"]["mse_N2"], r.metrics["temporal_cumsum"]["mse_N2"])
             for r in results)
    print(f"done-criterion (fused r2 >= 0.95 and beats both streams on every episode): {ok}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
