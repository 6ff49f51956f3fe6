"""Synthetic inputs for the estimator tests, shared by several test modules.

- :func:`synthetic_episode`: an ``EpisodeData`` whose fine features carry the force in a
  known way (the saturation histogram shifts with force, the flow histogram with its change,
  a few colour-map cells redden), with train and test ranges.
- :func:`two_episodes` and :data:`CFG`: two such episodes with a test block each, and a small,
  quick training configuration.
- :func:`assert_refused_as_old`: a model directory whose manifest was written before the
  current schema version is refused, with the hint to retrain.
- :func:`draw_scene`: a tiny hand-drawn scene (no dependency on rig.sim): a grey desk with
  noise and a skin-hued box far from the hand, a yellow anti-aliased marker at a sub-pixel
  position, a palm towards +X and two fingertips above and below the marker; with force the
  fingertips move towards the middle line and blanch (paler, less saturated).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest

from dataset.errors import FormatError
from estimators.colourmap import ColourMapParams
from estimators.features import RawFeatures
from estimators.spatial import N_FINE_TOTAL
from estimators.temporal import TemporalParams
from estimators.train import EpisodeData, ForceModel, TrainConfig


def synthetic_episode(seed: int, n: int = 1400) -> EpisodeData:
    """A synthetic episode of ``n`` frames (seeded), trained on [0, 700) and [1060, n), tested
    on [760, 1000)."""
    rng = np.random.default_rng(seed)
    tp = TemporalParams()
    t = np.arange(n) / 59.94
    force = 4 + 3 * np.sin(2 * np.pi * 0.4 * t) + 1.5 * np.sin(2 * np.pi * 1.1 * t + seed)
    d = np.diff(force, prepend=np.nan)
    sf = np.zeros((n, N_FINE_TOTAL))
    # saturation histogram shifts with force; hue and value are noise
    for k in range(n):
        s = np.clip(rng.normal(150 - 8 * force[k], 10, 400).astype(int), 0, 255)
        sf[k, 180:436] = np.bincount(s, minlength=256)
        sf[k, :180] = np.bincount(rng.integers(20, 60, 400), minlength=180)
        sf[k, 436:] = np.bincount(rng.integers(100, 200, 400), minlength=256)
    n_m = 2 * tp.fine_half_bins + 1
    tf = np.zeros((n, tp.dir_bins, n_m))
    centre = tp.fine_half_bins
    for k in range(n):
        shift = int(np.clip(d[k] * 400, -40, 40)) if np.isfinite(d[k]) else 0
        m = np.clip(rng.normal(centre + shift, 8, 300).astype(int), 0, n_m - 1)
        tf[k] = np.bincount(m, minlength=n_m)[None, :] / tp.dir_bins
    ok = np.ones(n, bool)
    ok_t = ok.copy()
    ok_t[0] = False
    # colour map: a few cells redden with force, the rest is noise (mean B, G, R, 8-bit)
    n_cells = ColourMapParams().n_raw // 3
    cm = rng.normal(120, 3, (n, n_cells, 3))
    cm[:, :40, 2] += 6 * force[:, None]
    raw = RawFeatures(sf, tf.reshape(n, -1), ok, ok_t, np.zeros((n, 6)), np.zeros(n, np.uint8),
                      cm.reshape(n, -1).astype(np.float32))
    return EpisodeData(
        name=f"ep{seed}", fps=59.94, raw=raw, force_mean_N=force, dforce_raw_N=d,
        usable=np.ones(n, bool), train=[(0, 700), (1060, n)], test=[(760, 1000)],
        content_sha256=f"sha{seed}",
    )


CFG = TrainConfig(candidates=("ridge",), n_folds=3, kalman_em_iter=2, colour_candidates=("pls8",))


def two_episodes() -> list[EpisodeData]:
    """Seeds 1 and 2, 900 frames, tested on [540, 660)."""
    out = []
    for seed in (1, 2):
        ep = synthetic_episode(seed, 900)
        ep.train, ep.test = [(0, 500), (700, 900)], [(540, 660)]
        out.append(ep)
    return out


def assert_refused_as_old(
    model_dir: Path, edit: Callable[[dict], object] | None = None, *, manifest: dict | None = None
) -> None:
    """Rewrite ``model_dir``'s manifest (or write ``manifest``) as one from before the current
    schema (schema_version 1, then ``edit``) and check ``ForceModel.load`` refuses it in one
    line naming the manifest, the version found and how to get a model it reads."""
    path = model_dir / "manifest.json"
    man = manifest if manifest is not None else json.loads(path.read_text())
    man["schema_version"] = 1
    if edit is not None:
        edit(man)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(man))
    with pytest.raises(FormatError) as exc:
        ForceModel.load(model_dir)
    msg = str(exc.value)
    assert "\n" not in msg and str(path) in msg and "schema_version 1 " in msg
    assert msg.endswith("retrain the model with rig train")


SHIFT = 8


S = 1 << SHIFT


def _pt(p: np.ndarray) -> tuple[int, int]:
    return int(round(p[0] * S)), int(round(p[1] * S))


def draw_scene(
    force_frac: float,
    *,
    size: tuple[int, int] = (320, 240),
    m1: tuple[float, float] = (120.3, 121.7),
    angle_rad: float = 0.1,
    scale_px: float = 40.0,
    seed: int = 0,
    marker: bool = True,
    hand: bool = True,
) -> np.ndarray:
    """BGR uint8 frame (H, W, 3). ``force_frac`` in [0, 1]."""
    w, h = size
    rng = np.random.default_rng(seed)
    img = np.full((h, w, 3), (95, 105, 100), np.uint8)
    yy, xx = np.mgrid[0:h, 0:w]
    img = cv2.add(img, ((xx // 8 + yy // 8) % 2 * 12).astype(np.uint8)[..., None].repeat(3, 2))
    img = cv2.add(img, rng.integers(0, 6, (h, w, 3), dtype=np.uint8))
    cv2.rectangle(img, (w - 40, 5), (w - 8, 30), (110, 140, 200), -1)  # skin-hued clutter
    m1v = np.asarray(m1, float)
    ex = np.array([np.cos(angle_rad), np.sin(angle_rad)])
    ey = np.array([-np.sin(angle_rad), np.cos(angle_rad)])
    deg = float(np.degrees(angle_rad))
    if hand:
        skin = (120, 150, 205)
        palm = m1v + 2.2 * scale_px * ex
        cv2.ellipse(
            img,
            _pt(palm),
            (int(1.1 * scale_px * S), int(0.9 * scale_px * S)),
            deg,
            0,
            360,
            skin,
            -1,
            cv2.LINE_AA,
            SHIFT,
        )
        tip_y = 0.42 - 0.12 * force_frac
        blanch = force_frac
        tip_col = tuple(int(c + blanch * d) for c, d in zip(skin, (55, 45, 20), strict=True))
        for side in (-1, 1):
            tip = m1v + side * tip_y * scale_px * ey + 0.05 * scale_px * ex
            base = m1v + side * 0.8 * scale_px * ey + 1.6 * scale_px * ex
            cv2.line(img, _pt(tip), _pt(base), skin, int(0.35 * scale_px), cv2.LINE_AA, SHIFT)
            cv2.ellipse(
                img,
                _pt(tip),
                (int(0.22 * scale_px * S), int(0.16 * scale_px * S)),
                deg,
                0,
                360,
                tip_col,
                -1,
                cv2.LINE_AA,
                SHIFT,
            )
            # a bit of texture on the finger so that flow has something to hold on to
            for k in range(6):
                p = tip + (0.1 * k) * scale_px * ex + side * 0.05 * k * scale_px * ey
                cv2.circle(
                    img, _pt(p), int(0.03 * scale_px * S), (100, 125, 185), -1, cv2.LINE_AA, SHIFT
                )
    if marker:
        cv2.circle(
            img, _pt(m1v), int(round(0.2 * scale_px * S)), (30, 215, 230), -1, cv2.LINE_AA, SHIFT
        )
    return img
