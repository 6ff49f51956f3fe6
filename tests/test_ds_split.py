"""Episode file round trip and splits (contiguous blocks, guards, seeds, hashes)."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from dataset.episode import Episode, EpisodeData, write_episode
from dataset.errors import FormatError, UsageError
from dataset.split import Split, SplitConfig, block_ranges, make_split

FPS = 60000 / 1001


def fake_episode(path: Path, n: int = 6000, seed: int = 0, valid_from: int = 300) -> Path:
    rng = np.random.default_rng(seed)
    video = path.parent / f"{path.stem}.mov"
    video.write_bytes(b"not really a video " + bytes([seed]))
    f = rng.normal(5, 1, (n, 2))
    valid = np.zeros(n, bool)
    valid[valid_from : n - 100] = True
    frames = {
        "t_video_s": np.arange(n) / FPS, "force_N": f, "force_mean_N": f.mean(1),
        "dforce_N": np.gradient(f.mean(1)), "dforce_raw_N": np.gradient(f.mean(1)),
        "valid": valid, "invalid_reason": (~valid).astype(np.uint8),
    }
    write_episode(path, EpisodeData(
        frames=frames, fps=FPS, exposure_s=1 / 120, width=64, height=48, label_units="N",
        video_path=video, video_sha256="ab" * 32, sync={"mode": "offset+drift", "offset_s": 1.0},
        led={"roi": [1, 2, 3, 4]}, calibration={"schema": "gripforce.calibration"},
        raw={"t_mcu_us": np.arange(10)}, raw_attrs={"led_ms": 100000},
        recording_path=video, recording_sha256="cd" * 32,
    ))
    return path


def test_episode_round_trip(tmp_path) -> None:
    p = fake_episode(tmp_path / "a.h5")
    ep = Episode.open(p)
    assert len(ep) == 6000 and ep.fps == pytest.approx(FPS)
    assert ep.video_path == (tmp_path / "a.mov").resolve()
    assert ep.sync["mode"] == "offset+drift" and ep.led["roi"] == [1, 2, 3, 4]
    assert ep.calibration == {"schema": "gripforce.calibration"}
    assert ep.raw()["t_mcu_us"].tolist() == list(range(10))
    ep.verify_content()
    with pytest.raises(FormatError, match="changed since the build"):
        ep.verify_video()
    with pytest.raises(UsageError, match="already exists"):
        fake_episode(p)


def test_episode_refuses_other_files(tmp_path) -> None:
    p = tmp_path / "x.h5"
    with h5py.File(p, "w") as f:
        f.attrs["schema"] = "gripforce.recording"
        f.attrs["schema_version"] = 1
    with pytest.raises(FormatError, match="not a gripforce episode"):
        Episode.open(p)
    q = fake_episode(tmp_path / "v.h5")
    with h5py.File(q, "r+") as f:
        f.attrs["schema_version"] = 7
    with pytest.raises(FormatError, match="newer"):
        Episode.open(q)


def test_block_ranges_properties() -> None:
    for seed in range(50):
        rng = np.random.default_rng(seed)
        train, test, guard, n_pos = block_ranges(6000, (300, 5900), 1499, 60, rng)
        (a, b), = test
        assert b - a == 1499 and a >= 300 and b <= 5900
        m = np.zeros(6000, int)
        for r in train + test + guard:
            m[r[0] : r[1]] += 1
        assert (m == 1).all()  # a partition of all frames
        for lo, hi in train:
            assert hi <= a - 60 or lo >= b + 60  # guard on both sides
    with pytest.raises(UsageError, match="shorter --test-seconds"):
        block_ranges(1000, (0, 1000), 1499, 60, np.random.default_rng(0))


def test_split_json_records_choice_and_refuses_changed_episodes(tmp_path) -> None:
    eps = [fake_episode(tmp_path / f"e{i}.h5", seed=i) for i in range(3)]
    sp = make_split(eps, SplitConfig(seed=7))
    out = sp.save(tmp_path / "split.json")
    d = json.loads(out.read_text())
    assert d["schema"] == "gripforce.split" and d["parameters"]["seed"] == 7
    for e in d["episodes"]:
        assert e["path"].endswith(".h5") and not Path(e["path"]).is_absolute()
        assert len(e["test"]) == 1 and e["test"][0][1] - e["test"][0][0] == 1499
        assert "drawn uniformly" in e["reason"] and len(e["content_sha256"]) == 64
    again = make_split(eps, SplitConfig(seed=7))
    assert [e.test for e in again.episodes] == [e.test for e in sp.episodes]
    other = make_split(eps, SplitConfig(seed=8))
    assert [e.test for e in other.episodes] != [e.test for e in sp.episodes]
    loaded = Split.load(out)
    assert loaded.episodes[1].mask("test").sum() == 1499
    # Rebuild one episode with different labels: the split must be refused.
    eps[1].unlink()
    fake_episode(eps[1], seed=99)
    with pytest.raises(FormatError, match="changed since the split"):
        Split.load(out)
    Split.load(out, verify=False)


def test_split_by_episode(tmp_path) -> None:
    eps = [fake_episode(tmp_path / f"e{i}.h5", seed=i) for i in range(4)]
    sp = make_split(eps, SplitConfig(by="episode", seed=1))
    held = [e for e in sp.episodes if e.test]
    assert len(held) == 1 and held[0].train == [] and held[0].test == [(0, 6000)]
    assert all(e.train == [(0, 6000)] for e in sp.episodes if not e.test)
    with pytest.raises(UsageError, match="at least two"):
        make_split(eps[:1], SplitConfig(by="episode"))
    with pytest.raises(UsageError, match="--by"):
        SplitConfig(by="random")
