"""`rig predict --videos DIR -o OUTDIR`: bad inputs refused before any work (one line, exit 2,
nothing written), and how a plain video is read in parts (estimators.parts.VideoFrames).

The batch and cluster runs on real episodes are in tests/test_est_cluster.py.
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from rig.cli import run


def _refused(argv: list[str], capfd: pytest.CaptureFixture[str], *needles: str) -> str:
    capfd.readouterr()
    rc = run(argv)
    err = capfd.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2, err
    assert "Traceback" not in err
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    for n in needles:
        assert n in lines[0], (n, lines[0])
    return lines[0]


def _videos(folder: Path, *names: str) -> Path:
    """A folder of (empty) video files: the batch's names are checked before any is read."""
    folder.mkdir(parents=True, exist_ok=True)
    for n in names:
        (folder / n).write_bytes(b"")
    return folder


def test_video_videos_and_episode_are_exclusive_and_one_is_needed(tmp_path, capfd) -> None:
    m, out = str(tmp_path / "model"), str(tmp_path / "out")
    _refused(["predict", m, "-o", out], capfd, "--video FILE", "--videos DIR", "--episode")
    d = str(_videos(tmp_path / "d", "a.mov"))
    _refused(["predict", m, "--video", f"{d}/a.mov", "--videos", d, "-o", out], capfd,
             "--video and --videos are exclusive")
    _refused(["predict", m, "--videos", d, "--episode", "ep.h5", "-o", out], capfd,
             "--videos and --episode are exclusive")
    assert not (tmp_path / "out").exists()


def test_a_missing_or_wrong_folder_is_refused(tmp_path, capfd) -> None:
    m, out = str(tmp_path / "model"), str(tmp_path / "out")
    _refused(["predict", m, "--videos", str(tmp_path / "nope"), "-o", out], capfd,
             "nope", "does not exist", "check the path")
    f = _videos(tmp_path / "d", "a.mov") / "a.mov"
    _refused(["predict", m, "--videos", str(f), "-o", out], capfd,
             "a.mov", "is a file, not a folder", "--video")
    assert not (tmp_path / "out").exists()


def test_a_folder_without_videos_is_refused(tmp_path, capfd) -> None:
    m, out = str(tmp_path / "model"), str(tmp_path / "out")
    d = _videos(tmp_path / "d", "notes.txt", ".hidden.mov")
    (d / "sub.mov").mkdir()  # a folder, not a video
    _refused(["predict", m, "--videos", str(d), "-o", out], capfd,
             "no videos (.avi, .m2ts, .m4v, .mkv, .mov, .mp4, .mts)", str(d))
    assert not (tmp_path / "out").exists()


def test_existing_outputs_are_refused_before_any_work(tmp_path, capfd) -> None:
    m = str(tmp_path / "model")
    d = str(_videos(tmp_path / "d", "a.mov", "B.MP4", "c.mkv"))
    out = tmp_path / "out"
    out.mkdir()
    (out / "B.csv").write_text("kept\n")
    line = _refused(["predict", m, "--videos", d, "-o", str(out)], capfd,
                    "1 of the 3 CSVs exist already", "B.csv", "remove them, choose another -o",
                    "--skip-existing")
    assert str(out) in line
    assert sorted(p.name for p in out.iterdir()) == ["B.csv"]
    assert (out / "B.csv").read_text() == "kept\n"
    # -o naming a file, and two videos that would write the same CSV
    _refused(["predict", m, "--videos", d, "-o", str(out / "B.csv")], capfd,
             "B.csv", "is a file", "choose another -o")
    _videos(Path(d), "a.mp4")
    _refused(["predict", m, "--videos", d, "-o", str(tmp_path / "new")], capfd,
             "'a.mov' and 'a.mp4' would both write a.csv", "move one of them")
    assert not (tmp_path / "new").exists()


def test_skip_existing_leaves_the_finished_videos_alone(tmp_path, capfd) -> None:
    """--skip-existing: the videos whose CSV is there are left out (the run on the rest is in
    tests/test_est_cluster.py); with every CSV there nothing is read, not even the model."""
    d = str(_videos(tmp_path / "d", "a.mov", "b.mov"))
    out = tmp_path / "out"
    out.mkdir()
    for n in ("a.csv", "b.csv"):
        (out / n).write_text("kept\n")
    capfd.readouterr()
    rc = run(["predict", str(tmp_path / "no-model"), "--videos", d, "-o", str(out),
              "--skip-existing"])
    err = capfd.readouterr().err
    assert rc == 0, err
    assert "2 videos left out" in err and "nothing to do" in err
    assert sorted(p.name for p in out.iterdir()) == ["a.csv", "b.csv"]
    assert all((out / n).read_text() == "kept\n" for n in ("a.csv", "b.csv"))
    # one CSV missing: the other video is left out, and the missing one needs the model
    (out / "b.csv").unlink()
    rc = run(["predict", str(tmp_path / "no-model"), "--videos", d, "-o", str(out),
              "--skip-existing"])
    err = capfd.readouterr().err
    assert rc == 2 and "1 video left out: its CSV is in" in err
    assert "no-model' is not a model directory" in err and "Traceback" not in err
    assert sorted(p.name for p in out.iterdir()) == ["a.csv"]
    _refused(["predict", str(tmp_path / "no-model"), "--video", f"{d}/a.mov", "-o",
              str(out / "x.csv"), "--skip-existing"], capfd,
             "--skip-existing goes with --videos DIR")


# -- a plain video read in parts ------------------------------------------------------------


def _clip(path: Path, n: int, drop: int | None = None) -> Path:
    """A small H.264 clip of ``n`` frames at 59.94 fps (the frame ``drop`` left out, its time
    a gap: a variable frame rate)."""
    if shutil.which("ffmpeg") is None:
        pytest.skip("ffmpeg not found (make install installs it)")
    vf = "format=yuv420p"
    if drop is not None:
        vf = f"select='not(eq(n\\,{drop}))',{vf}"
    subprocess.run(
        ["ffmpeg", "-loglevel", "error", "-f", "lavfi", "-i",
         f"testsrc2=size=96x64:rate=60000/1001:duration={n * 1001 / 60000:.6f}", "-vf", vf,
         "-fps_mode", "passthrough", "-c:v", "libx264", "-g", "12", "-bf", "2", str(path)],
        check=True)
    return path


def test_a_seek_into_a_video_gives_the_frames_of_the_sequential_read(tmp_path) -> None:
    from estimators.parts import VideoFrames

    v = VideoFrames(_clip(tmp_path / "c.mp4", 60))
    assert len(v) == 60 and abs(v.grid.fps - 60000 / 1001) < 1e-9
    seq = list(v.iter_frames())
    assert [i for i, _ in seq] == list(range(60))
    for start, stop in ((1, 5), (25, 37), (50, None)):
        part = list(v.iter_frames(start, stop))
        want = seq[start:stop]
        assert [i for i, _ in part] == [i for i, _ in want]
        assert all(np.array_equal(a, b) for (_, a), (_, b) in zip(part, want, strict=True))


def test_a_video_with_a_gap_in_its_frame_times_is_refused_in_parts(tmp_path) -> None:
    from dataset.errors import FormatError
    from estimators.parts import VideoFrames

    v = VideoFrames(_clip(tmp_path / "gap.mp4", 60, drop=30))
    with pytest.raises(FormatError, match="--workers 1"):
        list(v.iter_frames(20, 40))


def test_parts_are_cut_for_equal_work() -> None:
    # every part after the first also runs the warm-up frames before its start: the parts
    # are cut so that every worker runs the same number of frames
    from estimators import parts as P

    for n, k, warm in ((2400, 2, 300), (6607, 2, 300), (6607, 4, 300), (5000, 3, 150)):
        cuts = P.split_parts(n, k, warm)
        assert len(cuts) == k and cuts[0][0] == 0 and cuts[-1][1] == n
        assert all(a[1] == b[0] for a, b in zip(cuts[:-1], cuts[1:], strict=True))
        work = [b - a + (warm if j else 0) for j, (a, b) in enumerate(cuts)]
        assert max(work) - min(work) <= 1, (n, k, work)
    assert P.split_parts(P.MIN_PART_FRAMES * 2 - 1, 2) == [(0, P.MIN_PART_FRAMES * 2 - 1)]
