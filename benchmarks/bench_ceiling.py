"""What the synthetic scene lets an estimator reach on a split's test blocks: ceilings
measured from the scene's truth (``truth.h5``), which no user has.

Reads a ``rig demo`` output folder (``split.json``, its episodes, each session's
``truth.h5`` one folder down, and the episodes' feature caches, which ``rig train`` leaves
there) and prints, per test block,
r2 against the episode's force label (the usable frames):

1. **The paper's low-pass alone**: the label itself through the Butterworth filter (order 1,
   3 Hz), zero phase and causal. What filtering costs an estimate that is otherwise perfect.
2. **The scene's physics on its true states**: each fingertip's halo blanching state (the
   only cue that still grows above 8 N; ``truth.h5`` ``frames/blanch``), with white or slow
   (0.5 Hz) noise of the given RMS added, low-passed (order 2, 3 Hz, zero phase), its
   first-order perfusion lag inverted (``g = s + tau ds/dt``) and its saturation inverted
   (``F = -F0 ln(1 - g)``), F0 and tau read from the truth file's scene parameters.
3. **The same physics on the states as the pixels give them**: a linear model (PLS, 16
   components, standardised inputs) of the hand-stabilised colour map, trained on the
   *true* states of the training rows (an oracle: users have force labels, not states),
   read on the test rows. Printed: the read's RMS error, its mean error on the test frames
   whose true state lies above every training frame's, and r2 of the physics inverse.

    .venv/bin/python benchmarks/bench_ceiling.py demo-output/<stamp>

Features missing from the cache are extracted first, as `rig train` would.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import NoReturn

import h5py
import numpy as np
from scipy.signal import butter, filtfilt, lfilter

NOISE_RMS = (0.0, 0.02, 0.04)


def r2(y: np.ndarray, p: np.ndarray) -> float:
    return float(1.0 - np.mean((y - p) ** 2) / np.var(y))


def physics_inverse(states: np.ndarray, fps: float, tau_s: float, f0_N: float) -> np.ndarray:
    """(n, fingers) halo states of one contiguous run -> (n,) mean force, N."""
    b, a = butter(2, 3.0 / (fps / 2))
    s = filtfilt(b, a, states, axis=0) if len(states) > 9 else states  # filtfilt pads 9 rows
    g = np.clip(s + tau_s * np.gradient(s, 1.0 / fps, axis=0), 0.0, 0.999)
    return (-f0_N * np.log1p(-g)).mean(axis=1)


@dataclass
class Block:
    """One episode's test block and what the ceilings need of it (F frames)."""

    name: str
    test: np.ndarray  # (F,) bool: scored frames of the test block (the usable ones)
    train: np.ndarray  # (F,) bool: usable training frames
    y: np.ndarray  # (F,) force label, N
    halo: np.ndarray  # (F, 2) true halo state of index finger and thumb
    tau_s: float  # perfusion lag
    f0_N: float  # halo saturation force
    fps: float
    ranges: list[tuple[int, int]]  # the split's test ranges


def fail(message: str) -> NoReturn:
    print(f"error: {message}", file=sys.stderr)
    raise SystemExit(2)


def truth_for(episode, demo: Path) -> Path:
    t = np.asarray(episode.t_video_s, float)
    for p in sorted(demo.glob("*/truth.h5")):
        with h5py.File(p, "r") as f:
            tt = f["frames/t_video_s"][:]
        if tt.shape == t.shape and np.allclose(tt, t, atol=1e-6):
            return p
    fail(f"no */truth.h5 under {demo} has the frame times of {episode.path}; give a "
         "`rig demo` output folder")


def main(argv: list[str] | None = None) -> int:
    from dataset.errors import GripforceError

    try:
        return _main(argv)
    except GripforceError as e:  # a split, episode or cache that is not what it should be
        fail(str(e))


def _main(argv: list[str] | None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("demo", type=Path, help="a `rig demo` output folder")
    ap.add_argument("--seed", type=int, default=0, help="seed of the added noise")
    args = ap.parse_args(argv)
    from dataset.episode import Episode
    from dataset.split import Split
    from estimators.train import usable_mask

    split_path = args.demo / "split.json"
    if not split_path.is_file():
        fail(f"{split_path} not found; give a `rig demo` output folder")
    split = Split.load(split_path, verify=True)
    rng = np.random.default_rng(args.seed)
    blocks: list[Block] = []
    for es in split.episodes:
        ep = Episode.open(es.path)
        tp = truth_for(ep, args.demo)
        with h5py.File(tp, "r") as f:
            halo = f["frames/blanch"][:, :, 1]
            scene = json.loads(f.attrs["scene_params"])
        y = np.asarray(ep.force_mean_N, float)
        test = np.zeros(y.size, bool)
        for a, b in es.test:
            test[a:b] = True
        train = np.zeros(y.size, bool)
        for a, b in es.train:
            train[a:b] = True
        use = usable_mask(ep.valid, ep.invalid_reason, y)  # the frames `rig evaluate` scores
        blocks.append(Block(Path(es.path).stem, test & use, train & use, y, halo,
                            float(scene["blanch_tau_s"]), float(scene["blanch_halo_force_N"]),
                            float(ep.fps), [tuple(r) for r in es.test]))

    print("1. the label through the paper's low-pass (order 1, 3 Hz), r2")
    for k in blocks:
        b, a = butter(1, 3.0 / (k.fps / 2))
        yz, t = np.nan_to_num(k.y), k.test
        print(f"   {k.name}: zero phase {r2(k.y[t], filtfilt(b, a, yz)[t]):.4f}, "
              f"causal {r2(k.y[t], lfilter(b, a, yz)[t]):.4f}")

    print("2. the scene's physics on its true halo states plus noise, r2")
    for k in blocks:
        parts = []
        for rms in NOISE_RMS:
            for kind in ("white", "slow") if rms else ("none",):
                n = rng.normal(0.0, 1.0, k.halo.shape)
                if kind == "slow":
                    bb, aa = butter(2, 0.5 / (k.fps / 2))
                    n = filtfilt(bb, aa, n, axis=0)
                    n /= n.std()
                f = np.full(k.y.size, np.nan)
                for a, e in k.ranges:
                    f[a:e] = physics_inverse(k.halo[a:e] + rms * n[a:e], k.fps, k.tau_s, k.f0_N)
                parts.append(f"{kind} {rms:.2f}: {r2(k.y[k.test], f[k.test]):.4f}")
        print(f"   {k.name}: " + ", ".join(parts))

    print("3. the same physics on the states a linear model reads from the colour map "
          "(trained on the true states of the training rows)")
    from sklearn.cross_decomposition import PLSRegression
    from sklearn.preprocessing import StandardScaler

    from estimators.train import TrainConfig, learn_limits, load_split_episodes, runs, stream_rows

    cfg = TrainConfig()
    eps = load_split_episodes(split_path, cfg.features)
    limits = learn_limits(eps, cfg)
    fit_X, fit_S, reads = [], [], []
    for ep, k in zip(eps, blocks, strict=True):
        Xtr = stream_rows(ep, ep.train, limits, cfg, labels=False).X_c
        Xte = stream_rows(ep, ep.test, limits, cfg, labels=False).X_c
        tr = k.train & np.isfinite(Xtr).all(axis=1)
        te = np.isfinite(Xte).all(axis=1)  # read on every test row, scored on k.test
        fit_X.append(Xtr[tr])
        fit_S.append(k.halo[tr])
        reads.append((k, te, Xte))
    # the largest state of each finger over the training rows of every episode (the model
    # learns from them all)
    top = np.concatenate(fit_S).max(axis=0)
    sc = StandardScaler().fit(np.concatenate(fit_X))
    pls = PLSRegression(n_components=16, scale=False).fit(
        sc.transform(np.concatenate(fit_X)), np.concatenate(fit_S))
    for k, te, Xte in reads:
        scored = k.test & te
        s_hat = np.full(k.halo.shape, np.nan)
        s_hat[te] = pls.predict(sc.transform(Xte[te]))
        f = np.full(k.y.size, np.nan)
        for a, e in runs(te, 0, te.size):
            f[a:e] = physics_inverse(s_hat[a:e], k.fps, k.tau_s, k.f0_N)
        err = s_hat[scored] - k.halo[scored]
        above = k.halo[scored] > top
        bias = f"{err[above].mean():+.3f}" if above.any() else "n/a"
        n_above = int(above.any(axis=1).sum())
        print(f"   {k.name}: read RMS {np.sqrt(np.mean(err ** 2)):.3f}; {n_above}"
              f" test frames with a state above the training rows' largest "
              f"({', '.join(f'{v:.3f}' for v in top)}), read {bias} there; "
              f"r2 {r2(k.y[scored], f[scored]):.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
