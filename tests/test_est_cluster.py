"""Feature extraction on a real Dask cluster (distributed.LocalCluster, 2 worker processes):
the same caches and the same model as the local worker processes, a lost worker retried."""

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


def test_train_on_the_cluster_equals_the_local_run(local, cluster, small_parts, sessions,
                                                   tmp_path, capsys) -> None:
    remote = _copy(sessions, tmp_path / "remote")
    rc = run(["train", str(remote), "-o", str(tmp_path / "m_remote"), *TRAIN,
              "--cluster", cluster.scheduler_address])
    assert rc == 0, capsys.readouterr().err
    a, b = _caches(local.parent), _caches(remote.parent)
    _same(a, b)
    assert all(v["workers"] == 2 for v in b.values())  # two parts per video, as tasks
    ma = json.loads((local.parent / "model" / "manifest.json").read_text())
    mb = json.loads((tmp_path / "m_remote" / "manifest.json").read_text())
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
