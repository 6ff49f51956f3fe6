"""The hand check: a hand mask that leaks into a skin-coloured desk, or shrinks to a fingertip,
is caught, and a skin model that passes is searched for (rendered scenes of the virtual rig)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from helpers.estimators import assert_refused_as_old

from dataset.errors import UsageError
from estimators.features import REASONS, FeatureParams
from estimators.preprocess import (
    HAND_IMPLAUSIBLE,
    Preprocessor,
    PreprocessParams,
    disc_rim,
)
from rig.sim.camera import frame_times_s
from rig.sim.scene import Scene, build_timeline

SIZE = (640, 360)
N_FRAMES = 12
# the preprocessing before the hand check and its table
OLD = PreprocessParams(hand_check=False, hand_table=False)


def _force(tv: np.ndarray) -> np.ndarray:
    return np.stack([4 + 3 * np.sin(3 * tv), 3 + 2 * np.sin(3 * tv)], 1)


def _scene(seed: int) -> tuple[Scene, object]:
    sc = Scene(seed=seed, size=SIZE)
    tl = build_timeline(
        sc.params, sc.camera, seed=seed, t_video_s=frame_times_s(N_FRAMES),
        force_of_video_time=_force, led_on_s=None, led_off_s=None,
    )
    return sc, tl


def _true_hand(sc: Scene, tl: object, i: int, shape: tuple[int, int]) -> np.ndarray:
    """Where the rendered hand covers the frame (at the work resolution), found by rendering
    the same frame over a magenta background."""
    bg, bank = sc.background, sc._shift_bank
    try:
        sc.background = np.zeros_like(bg)
        sc.background[:] = (255, 0, 255)
        sc._shift_bank = None
        f = sc.render(tl, i, noise=False).astype(int)
    finally:
        sc.background, sc._shift_bank = bg, bank
    hand = ((f[..., 1] > 40) | (np.abs(f[..., 0] - f[..., 2]) > 60)).astype(np.float32)
    return cv2.resize(hand, (shape[1], shape[0]), interpolation=cv2.INTER_AREA)


def _run(seed: int, params: PreprocessParams) -> tuple[list, Preprocessor, Scene, object]:
    sc, tl = _scene(seed)
    pre = Preprocessor(params)
    return [pre.process(sc.render(tl, i)) for i in range(N_FRAMES)], pre, sc, tl


def _precision_recall(g, sc: Scene, tl: object, i: int) -> tuple[float, float]:
    truth = _true_hand(sc, tl, i, g.skin.shape)
    return float(truth[g.skin > 0].mean()), float(g.skin[truth > 0.5].mean())


@pytest.mark.parametrize("seed", [3, 11])
@pytest.mark.slow
def test_an_oak_desk_that_passes_the_skin_model_is_kept_out(seed: int) -> None:
    # the oak desk's chroma is a few units from the skin's: the default model takes it in
    old, _, sc, tl = _run(seed, OLD)
    assert old[-1].ok
    assert _precision_recall(old[-1], sc, tl, N_FRAMES - 1)[0] < 0.6
    new, pre, sc, tl = _run(seed, PreprocessParams())
    assert all(g.ok for g in new)
    assert pre.replaced >= 1
    precision, recall = _precision_recall(new[-1], sc, tl, N_FRAMES - 1)
    assert precision > 0.97 and recall > 0.7
    # marker 2 (the skin centroid) is on the hand, far from marker 1 as on a plain desk
    d_old = np.hypot(*(old[-1].m2_px - old[-1].m1_px))
    d_new = np.hypot(*(new[-1].m2_px - new[-1].m1_px))
    assert d_new > 1.5 * d_old


@pytest.mark.slow
def test_a_model_of_the_fingertip_alone_is_widened_to_the_hand() -> None:
    # seed 12: the seed ring's two clusters are the redder fingertip and the finger; keeping
    # one left a hand mask of the fingertip, and marker 2 on top of marker 1
    old, _, _, _ = _run(12, OLD)
    assert not any(g.ok for g in old)
    new, pre, sc, tl = _run(12, PreprocessParams())
    assert all(g.ok for g in new) and pre.replaced == 1
    assert pre.skin_model.split_sigma == 0.0  # the unsplit seed passed
    precision, recall = _precision_recall(new[-1], sc, tl, N_FRAMES - 1)
    assert precision > 0.95 and recall > 0.8


@pytest.mark.slow
def test_where_the_default_model_works_the_table_costs_little() -> None:
    old, _, sc, tl = _run(1, OLD)
    p_old, r_old = _precision_recall(old[-1], sc, tl, N_FRAMES - 1)
    new, pre, sc, tl = _run(1, PreprocessParams())
    assert pre.searches == 0 and pre._table is not None
    p_new, r_new = _precision_recall(new[-1], sc, tl, N_FRAMES - 1)
    assert p_new >= p_old - 0.005 and r_new >= r_old - 0.03
    for a, b in zip(old, new, strict=True):
        assert a.ok and b.ok and np.hypot(*(a.m2_px - b.m2_px)) < 3.0


@pytest.mark.slow
def test_a_desk_that_turns_skin_coloured_in_warmer_light_is_kept_out() -> None:
    # seed 1's birch desk: the light warms by 6 % (red up, blue down) over one second; the
    # running skin model follows the hand, and without the table the desk above the index
    # finger joins the hand mask (seen in a 100 s demo session under the default light drift)
    n = 120
    sc = Scene(seed=1, size=SIZE)
    tl = build_timeline(
        sc.params, sc.camera, seed=1, t_video_s=frame_times_s(n),
        force_of_video_time=_force, led_on_s=None, led_off_s=None,
    )
    ramp = np.clip(np.arange(n) / 60, 0, 1) * 0.06
    tl.gain_bgr[:, 2] *= 1 + ramp
    tl.gain_bgr[:, 0] *= 1 - ramp
    out = {}
    for name, params in (("old", OLD), ("new", PreprocessParams())):
        sc.reset_noise()
        pre = Preprocessor(params)
        for i in range(n):
            g = pre.process(sc.render(tl, i))
        assert g.ok
        out[name] = (*_precision_recall(g, sc, tl, n - 1), np.hypot(*(g.m2_px - g.m1_px)))
    assert out["old"][0] < 0.7 and out["new"][0] > 0.97
    assert out["new"][1] > 0.6
    assert out["old"][2] < 0.7 * out["new"][2]  # marker 2 was pulled into the desk


def test_a_frame_without_a_plausible_hand_is_marked_not_used() -> None:
    # no fallback to search: the leaking hand is reported on every frame, never used
    p = PreprocessParams(skin_split_fallbacks=(), skin_maha_fallbacks=(), hand_recheck_frames=4)
    sc, tl = _scene(3)
    pre = Preprocessor(p)
    out = [pre.process(sc.render(tl, i)) for i in range(N_FRAMES)]
    assert all(not g.ok and g.reason == HAND_IMPLAUSIBLE for g in out)
    assert np.isnan(out[0].m2_px).all() and np.isfinite(out[0].m1_px).all()  # marker 1 kept
    assert pre.searches == 3  # frames 0, 5 and 10: at most one search per 5 frames
    assert HAND_IMPLAUSIBLE in REASONS.values()


def test_leak_and_area_of_a_mask() -> None:
    pre = Preprocessor()
    disc = np.zeros((101, 101), np.uint8)
    cv2.circle(disc, (50, 50), 50, 1, -1)
    rim = disc_rim(disc)
    assert rim[50, 0] and rim[50, 100] and not rim[50, 50] and not rim[0, 0]
    full = (disc.copy(), np.array([50.0, 50.0]))
    assert not pre._plausible(full, rim, 4.0)  # fills the disc to its edge
    arm = np.zeros_like(disc)
    cv2.rectangle(arm, (40, 30), (100, 70), 1, -1)  # a forearm leaving through one side
    assert pre._plausible((arm & disc, np.array([70.0, 50.0])), rim, 4.0)
    tip = np.zeros_like(disc)
    cv2.circle(tip, (50, 50), 6, 1, -1)  # 113 px < 50 marker radii^2 (800 px)
    assert not pre._plausible((tip, np.array([50.0, 50.0])), rim, 4.0)


def test_params_are_checked_and_old_models_are_refused(tmp_path) -> None:
    with pytest.raises(UsageError, match="hand_max_leak"):
        PreprocessParams(hand_max_leak=0.0)
    with pytest.raises(UsageError, match="skin_maha_fallbacks"):
        PreprocessParams(skin_maha_fallbacks=(2.0, -1.0))
    d = FeatureParams().to_dict()
    assert d["preprocess"]["hand_check"] is True
    assert FeatureParams.from_dict(d) == FeatureParams()  # round trip
    del d["preprocess"]["hand_check"], d["preprocess"]["hand_table"]  # a manifest from before
    assert_refused_as_old(
        tmp_path / "m", manifest={"schema": "gripforce.model", "feature_params": d}
    )


def test_the_table_state_starts_another_preprocessor_where_this_one_is() -> None:
    # the parallel extraction hands the video's first table to the workers of later parts
    sc, tl = _scene(1)
    frames = [sc.render(tl, i) for i in range(N_FRAMES)]
    first = Preprocessor()
    assert first.table_state() is None
    first.process(frames[0])
    state = first.table_state()
    assert state is not None and state["ratio"] == PreprocessParams().hand_table_ratio
    later = Preprocessor()
    later.set_table_state(state)
    assert np.array_equal(later._table, first._table)
    cold = Preprocessor()
    for f in frames[1:]:
        a, b, c = first.process(f), later.process(f), cold.process(f)
        assert a.ok and b.ok and c.ok
    # the seeded one stays closer to the sequential state than a cold start does
    def gap(pre: Preprocessor) -> float:
        return float(sum(np.abs(h - g).sum() for h, g in zip(pre._hist, first._hist, strict=True)))

    assert gap(later) < gap(cold)
