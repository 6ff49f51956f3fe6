"""Feature extraction on a real Dask cluster (distributed.LocalCluster, 2 worker processes):
the same caches and the same model as the local worker processes, a lost worker retried;
`rig predict --videos` on the cluster gives the local run's features and predictions, also
with a worker killed mid-extraction; `rig predict --episode` reads the cache `rig train`
wrote."""

from __future__ import annotations

import json
import os
import shutil
import signal
import threading
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from rig.cli import run

pytestmark = pytest.mark.slow


FIELDS = ("spatial_fine", "temporal_fine", "ok_spatial", "ok_temporal", "geometry", "reason",
          "colour_map")


@pytest.fixture(scope="module")
def sessions(tmp_path_factory) -> Path:
    """Two short synthetic sessions built into episodes (no split yet)."""
    from dataset.build import build_episode
    from rig.sim.session import simulate_session

    d = tmp_path_factory.mktemp("cluster")
    for seed in (1, 2):
        s = d / f"s{seed}"
        simulate_session(s, duration_s=8.0, seed=seed, resolution=(320, 180),
                         camera_lead_s=1.0)
        cal = d / f"cal{seed}.json"
        _calibration(seed).save(cal)
        build_episode(s / "recording.h5", s / "video.mov", cal, d / f"ep{seed}.h5")
    return d


def _calibration(seed: int):
    """The curves of the session's two virtual sensors, from settled readings at known loads."""
    from dataset.calibration import Calibration, fit_sensor
    from rig.sim.fsr import make_sensor_pair, settled_load_points

    loads = (0.0, 0.5, 1.0, 2.0, 5.0, 10.0, 15.0)
    curves = {}
    for name, sensor in zip(("left", "right"), make_sensor_pair(seed), strict=True):
        pts, _ = settled_load_points(sensor, [(x, "up") for x in loads])
        curves[name] = fit_sensor(pts, sensor=name)
    return Calibration(sensors=curves)


def _copy(src: Path, dst: Path) -> Path:
    """The episodes into a folder of their own (their caches are written next to them), and
    a split over them."""
    from dataset.split import SplitConfig, make_split

    dst.mkdir()
    for seed in (1, 2):
        shutil.copy(src / f"ep{seed}.h5", dst / f"ep{seed}.h5")
        (dst / f"s{seed}").symlink_to(src / f"s{seed}")
    split = dst / "split.json"
    eps = [dst / "ep1.h5", dst / "ep2.h5"]
    make_split(eps, SplitConfig(test_seconds=3.0, guard_seconds=0.5, seed=0)).save(split)
    return split


def _caches(folder: Path) -> dict[str, dict[str, np.ndarray]]:
    out = {}
    for p in sorted(folder.glob("ep*.features-*.h5")):
        with h5py.File(p, "r") as fh:
            assert fh.attrs["complete"]
            out[p.name] = {k: fh[k][()] for k in FIELDS if k in fh}
            out[p.name]["workers"] = int(fh.attrs["workers"])
    return out


def _same(a: dict, b: dict) -> None:
    assert a.keys() == b.keys() and a
    for name in a:
        for k in a[name]:
            assert np.array_equal(a[name][k], b[name][k], equal_nan=True), (name, k)


@pytest.fixture(scope="module")
def cluster():
    from distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None, silence_logs=50) as lc:
        yield lc


@pytest.fixture(scope="module")
def small_parts():
    """Parts of 200 frames (the 8 s videos have 480), 60 warm-up frames."""
    from estimators import parts as P

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(P, "MIN_PART_FRAMES", 200)
        mp.setattr(P, "WARMUP_FRAMES", 60)
        yield


@pytest.fixture(scope="module")
def local(sessions, small_parts, tmp_path_factory) -> Path:
    """The split in a folder of its own, trained with 2 local worker processes per video."""
    split = _copy(sessions, tmp_path_factory.mktemp("local") / "eps")
    assert run(["train", str(split), "-o", str(split.parent / "model"), *TRAIN]) == 0
    return split


TRAIN = ["--models", "ridge", "--em-iter", "3", "--workers", "2"]


@pytest.fixture(scope="module")
def remote(local, cluster, small_parts, sessions, tmp_path_factory) -> Path:
    """The split in a folder of its own, trained on the cluster (2 parts per video)."""
    split = _copy(sessions, tmp_path_factory.mktemp("remote") / "eps")
    rc = run(["train", str(split), "-o", str(split.parent / "model"), *TRAIN,
              "--cluster", cluster.scheduler_address])
    assert rc == 0
    return split


def test_train_on_the_cluster_equals_the_local_run(local, remote) -> None:
    a, b = _caches(local.parent), _caches(remote.parent)
    _same(a, b)
    assert all(v["workers"] == 2 for v in b.values())  # two parts per video, as tasks
    ma = json.loads((local.parent / "model" / "manifest.json").read_text())
    mb = json.loads((remote.parent / "model" / "manifest.json").read_text())
    assert ma["models"] == mb["models"] and ma["kalman"] == mb["kalman"]
    assert ma["training_data_sha256"] == mb["training_data_sha256"]


def test_shipped_videos_give_the_same_caches(local, cluster, small_parts, sessions, tmp_path,
                                             capsys) -> None:
    shipped = _copy(sessions, tmp_path / "shipped")
    rc = run(["train", str(shipped), "-o", str(tmp_path / "m"), *TRAIN,
              "--cluster", cluster.scheduler_address, "--ship-videos"])
    assert rc == 0, capsys.readouterr().err
    _same(_caches(local.parent), _caches(shipped.parent))


def test_a_worker_killed_mid_extraction_is_retried(local, cluster, small_parts, sessions,
                                                   tmp_path) -> None:
    from dataset.episode import Episode
    from estimators.cluster import Cluster
    from estimators.features import FeatureParams, extract_episodes

    remote = _copy(sessions, tmp_path / "remote")
    got: list = []
    errors: list[BaseException] = []
    with Cluster(cluster.scheduler_address) as grid:
        pids = grid.client.run(os.getpid)

        def work() -> None:
            try:
                eps = [Episode.open(remote.parent / f"ep{s}.h5") for s in (1, 2)]
                got.extend(extract_episodes(eps, FeatureParams(), workers=2, cluster=grid))
            except BaseException as exc:
                errors.append(exc)

        t = threading.Thread(target=work)
        t.start()
        victim = None
        deadline = time.monotonic() + 600
        while victim is None and time.monotonic() < deadline and t.is_alive():
            busy = [w for w, tasks in grid.client.processing().items() if tasks]
            if busy:
                victim = busy[0]
                time.sleep(0.5)  # into the task's frames
                os.kill(pids[victim], signal.SIGKILL)
            time.sleep(0.05)
        t.join(900)
    assert victim is not None, "no task was seen running on a worker"
    assert not errors, errors
    assert len(got) == 2
    want = _caches(local.parent)
    for name, g in zip(sorted(want), got, strict=True):
        for k in FIELDS:
            assert np.array_equal(want[name][k], getattr(g, k), equal_nan=True), (name, k)
    assert not list(remote.parent.glob("*.tmp-*")) and not list(remote.parent.glob("*.part*"))


def test_a_cluster_that_cannot_be_reached_is_a_clean_error(sessions, tmp_path, capsys) -> None:
    split = _copy(sessions, tmp_path / "eps")
    rc = run(["train", str(split), "-o", str(tmp_path / "m"), "--cluster",
              "tcp://127.0.0.1:9"])
    err = capsys.readouterr().err
    assert rc == 2
    assert "cannot reach the Dask scheduler at 'tcp://127.0.0.1:9'" in err
    assert "Traceback" not in err
    assert not (tmp_path / "m").exists()
    rc = run(["train", str(split), "-o", str(tmp_path / "m"), "--ship-videos"])
    assert rc == 2 and "--ship-videos needs --cluster" in capsys.readouterr().err


# -- rig predict: parts, the training cache, the cluster ------------------------------------


@pytest.fixture(scope="module")
def videos(sessions, tmp_path_factory) -> Path:
    """A folder of the two sessions' videos, named after their episodes."""
    d = tmp_path_factory.mktemp("videos")
    for seed in (1, 2):
        (d / f"ep{seed}.mov").symlink_to(sessions / f"s{seed}" / "video.mov")
    return d


class _Spy:
    """Records what ``estimators.predict.predict_features`` is given and returns, per video."""

    def __init__(self, mp: pytest.MonkeyPatch) -> None:
        from estimators import predict as PR

        self.raw: dict[str, object] = {}
        self.res: dict[str, dict[str, np.ndarray]] = {}
        real = PR.predict_features

        def spy(model, raw, fps, name):
            res = real(model, raw, fps, name)
            self.raw[Path(name).stem], self.res[Path(name).stem] = raw, res
            return res

        mp.setattr(PR, "predict_features", spy)


def _no_local_extraction(mp: pytest.MonkeyPatch) -> None:
    """Any feature extraction in this process or its local workers fails the test."""
    from estimators import features as F
    from estimators import parts as P
    from estimators import predict as PR

    def boom(*_a, **_k):
        raise AssertionError("features were extracted locally")

    for mod, name in ((P, "run_local"), (F, "extract_frames"), (PR, "extract_frames")):
        mp.setattr(mod, name, boom)


def _same_predictions(a: _Spy, b: _Spy, out_a: Path, out_b: Path) -> None:
    assert sorted(a.res) == sorted(b.res) == ["ep1", "ep2"]
    for name in a.res:
        for k in FIELDS:
            assert np.array_equal(getattr(a.raw[name], k), getattr(b.raw[name], k),
                                  equal_nan=True), (name, k)
        assert a.res[name].keys() == b.res[name].keys()
        for k in a.res[name]:
            assert np.array_equal(a.res[name][k], b.res[name][k], equal_nan=True), (name, k)
        assert (out_a / f"{name}.csv").read_bytes() == (out_b / f"{name}.csv").read_bytes()


@pytest.fixture(scope="module")
def local_predictions(local, videos, small_parts, tmp_path_factory) -> tuple[_Spy, Path]:
    """`rig predict --videos` with the locally trained model, 2 local worker processes."""
    out = tmp_path_factory.mktemp("pred_local") / "forces"
    with pytest.MonkeyPatch.context() as mp:
        spy = _Spy(mp)
        rc = run(["predict", str(local.parent / "model"), "--videos", str(videos), "-o",
                  str(out), "--workers", "2"])
    assert rc == 0
    assert sorted(p.name for p in out.iterdir()) == ["ep1.csv", "ep2.csv"]
    return spy, out


def test_predict_videos_on_the_cluster_equals_the_local_run(
        remote, local_predictions, videos, cluster, small_parts, tmp_path, capsys,
        monkeypatch) -> None:
    """`rig train` and `rig predict --videos` on the cluster: the local run's features and
    predictions, to the bit (the model trained on the cluster; no frame extracted here)."""
    want, want_out = local_predictions
    _no_local_extraction(monkeypatch)
    got = _Spy(monkeypatch)
    out = tmp_path / "forces"
    rc = run(["predict", str(remote.parent / "model"), "--videos", str(videos), "-o", str(out),
              "--cluster", cluster.scheduler_address])
    err = capsys.readouterr().err
    assert rc == 0, err
    assert "2 CSVs written to" in err and "ep2.csv" in err
    _same_predictions(want, got, want_out, out)
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no temporary CSV left


def test_skip_existing_finishes_an_interrupted_batch(local, local_predictions, videos,
                                                    tmp_path, capsys, monkeypatch) -> None:
    """A batch stopped after its first CSV, run again with --skip-existing: the finished
    video is left out (its CSV untouched) and the other one gets the CSV of a whole run."""
    want, want_out = local_predictions
    out = tmp_path / "forces"
    out.mkdir()
    kept = b"frame,t_s\n"  # stands for the CSV the interrupted run put there
    (out / "ep1.csv").write_bytes(kept)
    got = _Spy(monkeypatch)
    rc = run(["predict", str(local.parent / "model"), "--videos", str(videos), "-o", str(out),
              "--skip-existing", "--workers", "2"])
    err = capsys.readouterr().err
    assert rc == 0, err
    assert "1 video left out" in err and "1 CSV written to" in err
    assert sorted(got.res) == ["ep2"]  # ep1 was not read
    assert (out / "ep1.csv").read_bytes() == kept
    assert (out / "ep2.csv").read_bytes() == (want_out / "ep2.csv").read_bytes()


def test_predict_episode_reads_the_training_cache(local, local_predictions, small_parts,
                                                  tmp_path, monkeypatch) -> None:
    """`--episode` gives `--video`'s numbers for the episode's video from the cache that
    `rig train` wrote: nothing is extracted again."""
    want, want_out = local_predictions
    before = _caches(local.parent)
    _no_local_extraction(monkeypatch)
    got = _Spy(monkeypatch)
    out = tmp_path / "forces"
    out.mkdir()
    for seed in (1, 2):
        name = f"ep{seed}"
        assert run(["predict", str(local.parent / "model"), "--episode",
                    str(local.parent / f"{name}.h5"), "-o", str(out / f"{name}.csv")]) == 0
        # the spy names the result after the episode's video, video.mov
        for k in FIELDS:
            assert np.array_equal(getattr(got.raw["video"], k), getattr(want.raw[name], k),
                                  equal_nan=True), (name, k)
        for k in want.res[name]:
            assert np.array_equal(got.res["video"][k], want.res[name][k], equal_nan=True), k
        assert (out / f"{name}.csv").read_bytes() == (want_out / f"{name}.csv").read_bytes()
    _same(before, _caches(local.parent))


def test_predict_videos_with_a_worker_killed_mid_extraction(
        local_predictions, local, videos, cluster, small_parts, tmp_path) -> None:
    """A worker killed while `rig predict --videos --ship-videos` runs on the cluster: its
    tasks run again, and the CSVs are the local run's."""
    from estimators.cluster import Cluster

    want, want_out = local_predictions
    out = tmp_path / "forces"
    rcs: list[int] = []
    errors: list[BaseException] = []
    with pytest.MonkeyPatch.context() as mp:
        _no_local_extraction(mp)
        got = _Spy(mp)

        def work() -> None:
            try:
                rcs.append(run(["predict", str(local.parent / "model"), "--videos",
                                str(videos), "-o", str(out), "--cluster",
                                cluster.scheduler_address, "--ship-videos"]))
            except BaseException as exc:
                errors.append(exc)

        with Cluster(cluster.scheduler_address) as grid:
            pids = grid.client.run(os.getpid)
            t = threading.Thread(target=work)
            t.start()
            victim = _kill_a_busy_worker(grid, pids, t)
            t.join(900)
    assert victim is not None, "no task was seen running on a worker"
    assert not errors and rcs == [0], (errors, rcs)
    _same_predictions(want, got, want_out, out)


def _kill_a_busy_worker(grid, pids: dict, thread: threading.Thread):
    """SIGKILL the first worker seen running a task (half a second into it)."""
    deadline = time.monotonic() + 600
    while time.monotonic() < deadline and thread.is_alive():
        busy = [w for w, tasks in grid.client.processing().items() if tasks]
        if busy:
            time.sleep(0.5)  # into the task's frames
            os.kill(pids[busy[0]], signal.SIGKILL)
            return busy[0]
        time.sleep(0.05)
    return None


def test_predict_videos_refuses_a_mismatched_or_unreadable_video_up_front(
        local, videos, tmp_path, capsys) -> None:
    """Every video is probed and compared with the training videos before any work."""
    import subprocess

    d = tmp_path / "d"
    d.mkdir()
    (d / "ep1.mov").symlink_to(videos / "ep1.mov")
    subprocess.run(["ffmpeg", "-loglevel", "error", "-i", str(videos / "ep1.mov"), "-vf",
                    "scale=160:90", "-frames:v", "30", str(d / "small.mp4")], check=True)
    model, out = str(local.parent / "model"), tmp_path / "out"
    rc = run(["predict", model, "--videos", str(d), "-o", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err
    assert "small.mp4: the video is 160x90" in err and "pass --force" in err
    (d / "small.mp4").unlink()
    (d / "b.mov").write_bytes(b"")
    rc = run(["predict", model, "--videos", str(d), "-o", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and "b.mov" in err and "empty file" in err
    assert not out.exists()
