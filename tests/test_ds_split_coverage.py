"""Split coverage: the share of test labels outside the training range, its warning, and
``--place coverage`` (a session whose only strong grips fall in one block)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from dataset.episode import Episode, EpisodeData, write_episode
from dataset.errors import UsageError
from dataset.split import Labels, Split, SplitConfig, block_coverage, make_split
from rig.cli import run

FPS = 60000 / 1001


def episode_with(path: Path, mean_N: np.ndarray, seed: int) -> Path:
    """A small episode file whose labels are ``mean_N`` (both sensors nearly equal)."""
    rng = np.random.default_rng(seed)
    n = mean_N.size
    video = path.with_suffix(".mov")
    video.write_bytes(b"not a video " + bytes([seed]))
    f = np.stack([mean_N * 1.02, mean_N * 0.98], axis=1) + rng.normal(0, 0.01, (n, 2))
    valid = np.ones(n, bool)
    frames = {"t_video_s": np.arange(n) / FPS, "force_N": f, "force_mean_N": f.mean(1),
              "dforce_N": np.gradient(f.mean(1)), "dforce_raw_N": np.gradient(f.mean(1)),
              "valid": valid, "invalid_reason": np.zeros(n, np.uint8)}
    write_episode(path, EpisodeData(
        frames=frames, fps=FPS, exposure_s=1 / 120, width=64, height=48, label_units="N",
        video_path=video, video_sha256=f"{seed:02x}" * 32, sync={"mode": "offset"},
        led={"roi": [1, 2, 3, 4]}, calibration={}, raw={"t_mcu_us": np.arange(4)},
        raw_attrs={}, recording_path=video, recording_sha256="cd" * 32))
    return path


def clench_cycles(n: int, depth_N: float) -> np.ndarray:
    """0.5 Hz clenches to ``depth_N``."""
    t = np.arange(n) / FPS
    return depth_N * (0.5 - 0.5 * np.cos(2 * np.pi * 0.5 * t))


@pytest.fixture()
def one_hard_block(tmp_path: Path) -> list[Path]:
    """Two 60 s episodes of clenches to 6 N; the first also holds 14 N for 8 s once, at its
    start, the session's only strong grips (where the seeded placement of seed 0 puts it)."""
    n = int(60 * FPS)
    a = clench_cycles(n, 6.0)
    b = clench_cycles(n, 6.0)
    seed0 = make_split([episode_with(tmp_path / "probe.h5", a, 9)],
                       SplitConfig(test_seconds=20)).episodes[0].test[0][0]
    (tmp_path / "probe.h5").unlink()
    hold = slice(seed0 + 300, seed0 + 300 + int(8 * FPS))
    a[hold] = 14.0
    return [episode_with(tmp_path / "e1.h5", a, 1), episode_with(tmp_path / "e2.h5", b, 2)]


def test_block_coverage_counts_frames_outside_the_training_range() -> None:
    m = np.array([0.0, 1.0, 2.0, 3.0, 9.0, 9.0, np.nan, 1.5])
    lab = Labels(mean=m, sensors=np.stack([m, m * 1.2], axis=1))
    c = block_coverage(lab, (3, 8), lo=0.5, hi=5.0, sensor_max=np.array([8.0, 12.0]))
    assert c["n_valid"] == 4  # the NaN is not a valid frame
    assert c["outside_share"] == pytest.approx(0.5)  # the two 9 N frames
    assert c["above_max_share"] == pytest.approx([0.5, 0.0])  # right: 10.8 < 12
    assert c["test_range"] == [1.5, 9.0]


def test_split_warns_about_an_uncovered_block_and_place_coverage_fixes_it(
        one_hard_block: list[Path], tmp_path: Path, capsys) -> None:
    seeded = tmp_path / "seeded.json"
    assert run(["dataset", "split", *map(str, one_hard_block), "-o", str(seeded),
                "--test-seconds", "20"]) == 0
    out = capsys.readouterr()
    text = out.out + out.err
    assert "warning" in text and "e1.h5: test block" in text and "--place coverage" in text
    d = json.loads(seeded.read_text())
    assert d["schema_version"] == 2 and d["parameters"]["place"] == "seeded"
    c1 = d["episodes"][0]["coverage"][0]
    assert c1["outside_share"] > 0.2  # the 8 s hold of a 20 s block
    assert c1["above_max_share"][0] > 0.2 and c1["train_range"][1] < 7.0
    assert d["episodes"][1]["coverage"][0]["outside_share"] == 0.0

    placed = tmp_path / "placed.json"
    assert run(["dataset", "split", *map(str, one_hard_block), "-o", str(placed),
                "--test-seconds", "20", "--place", "coverage"]) == 0
    out = capsys.readouterr()
    assert "warning" not in out.out + out.err
    sp = Split.load(placed)
    assert sp.parameters["place"] == "coverage"
    for e in sp.episodes:
        (a, b), = e.test
        assert b - a == int(round(20 * FPS))
        assert e.coverage[0]["outside_share"] <= 0.02
        assert "--place coverage" in e.reason
        m = np.zeros(e.n_frames, int)
        for r in e.train + e.test + e.guard:
            m[r[0]:r[1]] += 1
        assert (m == 1).all()
    # the 14 N hold now trains: it lies in e1's training ranges
    e1 = sp.episodes[0]
    hold_frames = np.flatnonzero(Labels.of(Episode.open(e1.path)).mean > 10)
    assert e1.mask("train")[hold_frames].any()


def test_place_coverage_needs_blocks(one_hard_block: list[Path]) -> None:
    with pytest.raises(UsageError, match="--by block"):
        SplitConfig(by="episode", place="coverage")
    with pytest.raises(UsageError, match="--place"):
        SplitConfig(place="best")


def test_version_1_splits_still_load(one_hard_block: list[Path], tmp_path: Path) -> None:
    sp = make_split(one_hard_block, SplitConfig(test_seconds=20))
    p = sp.save(tmp_path / "s.json")
    d = json.loads(p.read_text())
    d["schema_version"] = 1
    for e in d["episodes"]:
        del e["coverage"]
    p.write_text(json.dumps(d))
    old = Split.load(p)
    assert old.episodes[0].coverage == [] and old.episodes[0].test == sp.episodes[0].test
