"""rig train / evaluate / predict end to end on a tiny synthetic session (real files)."""

from __future__ import annotations

import csv
import json
import re
from pathlib import Path

import numpy as np
import pytest
from helpers.benchmarks import load_benchmark

from rig.cli import run


@pytest.fixture(scope="module")
def split_file(tmp_path_factory) -> Path:
    calibrate_memory = load_benchmark("bench_estimators").calibrate_memory

    from dataset.build import build_episode
    from dataset.split import SplitConfig, make_split
    from rig.sim.session import simulate_session

    d = tmp_path_factory.mktemp("est_cli")
    eps = []
    for seed in (1, 2):
        s = d / f"s{seed}"
        simulate_session(s, duration_s=10.0, seed=seed, resolution=(320, 180), camera_lead_s=1.0)
        cal = calibrate_memory(seed, d / f"cal{seed}.json")
        ep = d / f"ep{seed}.h5"
        build_episode(s / "recording.h5", s / "video.mov", cal, ep)
        eps.append(ep)
    path = d / "split.json"
    make_split(eps, SplitConfig(test_seconds=3.0, guard_seconds=0.5, seed=0)).save(path)
    return path


@pytest.mark.slow
def test_train_evaluate_predict(split_file: Path, tmp_path: Path, capsys) -> None:
    model = tmp_path / "model"
    rc = run(
        [
            "train",
            str(split_file),
            "-o",
            str(model),
            "--models",
            "ridge",
            "--em-iter",
            "3",
        ]
    )
    assert rc == 0, capsys.readouterr().err
    man = json.loads((model / "manifest.json").read_text())
    assert man["schema"] == "gripforce.model"
    assert set(man["models"]) == {"spatial", "spatial_alone", "temporal", "colour"}
    assert man["train_config"]["colour_map"] is True
    assert len(man["limits"]["spatial"]) == 3 and len(man["limits"]["temporal"]) == 2
    assert np.array(man["kalman"]["Q"]).shape == (2, 2)
    assert len(man["training_data_sha256"]) == 64
    # the feature cache was written next to each episode, keyed by the parameters
    caches = sorted(split_file.parent.glob("ep*.features-*.h5"))
    assert len(caches) == 2 and man["feature_key"] in caches[0].name
    # a second run refuses to clobber the model
    assert run(["train", str(split_file), "-o", str(model)]) == 2
    capsys.readouterr()

    report = tmp_path / "report"
    rc = run(["evaluate", str(model), str(split_file), "-o", str(report), "--json"])
    out = capsys.readouterr()
    assert rc == 0, out.err
    summary = json.loads(out.out)
    assert set(summary["episodes"]) == {"ep1", "ep2"}
    assert set(summary["models"]) == set(man["models"])  # the same summaries as the manifest
    for m in summary["episodes"].values():
        assert set(m) == {"spatial", "temporal_cumsum", "stacked", "fused", "fused_smooth"}
        assert m["fused"]["n_frames"] > 100
    for name, m in summary["episodes"].items():
        bands = summary["force_bands"][name]
        assert set(bands) == {"spatial", "fused"}
        assert len(bands["fused"]) == 5
        assert sum(b["n_frames"] for b in bands["fused"]) == m["fused"]["n_frames"]
        assert sum(b["train_frames"] for b in bands["fused"]) > 100
        assert summary["spatial_colour_only_frames"][name] == 0
    text = (report / "report.md").read_text()
    assert "## Error by force band" in text and "| ep1 | 0.0-" in text
    assert "colour map (stacked into spatial): ensemble weights" in text
    assert "Spatial stream" in text and "Temporal stream (cumulative sum)" in text
    rows = list(csv.DictReader((report / "metrics.csv").read_text().splitlines()))
    assert len(rows) == 10 and {"mse_N2", "r2", "rmse_N", "mse_adc"} <= set(rows[0])
    assert "Spatial + temporal integrals (stacked" in text
    assert "spatial alone: ensemble weights" in text
    assert "The Kalman filter observes the spatial stream" in text
    assert "the RTS smoother is its fused estimate" in text
    assert (report / "time_ep1.png").stat().st_size > 1000
    assert (report / "scatter_ep2.png").stat().st_size > 1000

    video = split_file.parent / "s1" / "video.mov"
    forces = tmp_path / "forces.csv"
    assert run(["predict", str(model), "--video", str(video), "-o", str(forces)]) == 0
    rows = list(csv.DictReader(forces.read_text().splitlines()))
    assert len(rows) > 550 and "fused_N" in rows[0] and "stacked_N" in rows[0]
    assert sum(1 for r in rows if r["fused_N"]) > 0.9 * len(rows)
    assert run(["predict", str(model), "--video", str(video), "-o", str(forces)]) == 2
    capsys.readouterr()
    missing = tmp_path / "nope.mov"
    assert run(["predict", str(model), "--video", str(missing), "-o", str(tmp_path / "f.csv")]) == 2
    err = capsys.readouterr().err
    assert "does not exist" in err and "frames" not in err  # no progress bar before the error


def test_force_bands() -> None:
    from estimators.evaluate import force_bands

    y = np.array([0.0, 1.0, 2.0, 9.0, 10.0, np.nan])
    p = np.array([0.5, 1.0, 2.0, 7.0, 8.0, 3.0])
    b = force_bands(y, p, n_bands=2, train_y=np.array([0.0, 4.0, 6.0, 30.0, np.nan]))
    assert [x["n_frames"] for x in b] == [3, 2]
    assert [x["train_frames"] for x in b] == [2, 2]  # the top band counts 30 N too
    assert b[0]["lo_N"] == 0.0 and b[1]["hi_N"] == 10.0
    assert np.isclose(b[0]["mean_error_N"], 0.5 / 3) and np.isclose(b[1]["mean_error_N"], -2.0)
    assert np.isclose(b[1]["rmse_N"], 2.0)
    empty = force_bands(np.array([0.0, 10.0]), np.array([1.0, 10.0]), n_bands=3)
    assert empty[1]["n_frames"] == 0 and np.isnan(empty[1]["mean_error_N"])
    assert force_bands(np.array([np.nan]), np.array([1.0])) == []


def test_bad_model_dir_is_a_usage_error(tmp_path: Path, split_file: Path, capsys) -> None:
    assert run(["evaluate", str(tmp_path), str(split_file), "-o", str(tmp_path / "r")]) == 2
    assert "model directory" in capsys.readouterr().err


@pytest.mark.parametrize(
    "args, message",
    [
        (["--kalman-input", "colour"], "--kalman-input takes spatial, stacked, got 'colour'"),
        (["--kalman-fit", "ml"], "--kalman-fit takes auto, em, supervised, got 'ml'"),
        (["--filter", "online"], "--filter takes causal, zero_phase, got 'online'"),
        (["--flow", "lk"], "--flow takes dis, farneback, got 'lk'"),
        (["--models", "ridge,svm"], "--models takes pls8"),
        (["--models", "colour_estimate"], "got 'colour_estimate'"),
        (["--temporal-leads", "0,x"], "--temporal-leads wants whole frames"),
        (["--temporal-leads", "0,-2"], "--temporal-leads wants whole frames"),
    ],
)
def test_a_bad_train_option_is_refused_by_its_flag_before_any_work(
    tmp_path: Path, split_file: Path, capsys, args: list[str], message: str
) -> None:
    out = tmp_path / "m"
    assert run(["train", str(split_file), "-o", str(out), *args]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
    assert not out.exists()


@pytest.mark.slow
def test_parallel_extraction_matches_one_process(split_file: Path, tmp_path: Path,
                                                 monkeypatch) -> None:
    import h5py

    from dataset.episode import Episode
    from estimators import features as F
    from estimators import parts as P

    src = split_file.parent
    dirs = []
    for name in ("one", "two"):
        d = tmp_path / name
        d.mkdir()
        (d / "ep1.h5").write_bytes((src / "ep1.h5").read_bytes())
        (d / "s1").symlink_to(src / "s1")
        dirs.append(d)
    monkeypatch.setattr(P, "MIN_PART_FRAMES", 200)
    monkeypatch.setattr(P, "WARMUP_FRAMES", 150)
    params = F.FeatureParams()
    one = F.extract_episode(Episode.open(dirs[0] / "ep1.h5"), params, workers=1)
    seen: list[int] = []
    two = F.extract_episode(Episode.open(dirs[1] / "ep1.h5"), params, workers=2,
                            progress=lambda done, n: seen.append(done))
    n = len(one)
    (_, cut), _ = P.split_parts(n, 2)
    with h5py.File(F.cache_path(dirs[1] / "ep1.h5", params)) as fh:
        assert fh.attrs["workers"] == 2 and fh.attrs["complete"]
    assert not list(dirs[1].glob("*.part*")) and not list(dirs[1].glob("*.tmp-*"))
    assert not list(dirs[1].glob("*.table.npz"))  # the veto table handed to the workers
    assert seen[-1] == n and len(two) == n
    # the first part is the sequential pass itself
    for name in ("spatial_fine", "temporal_fine", "colour_map", "geometry", "reason"):
        a, b = getattr(one, name), getattr(two, name)
        assert a.shape == b.shape
        assert np.array_equal(a[:cut], b[:cut], equal_nan=True), name
    # after the cut: the same up to the skin model's decayed memory; the colour map's scale
    # is the one the first frames gave
    assert np.allclose(one.colour_map[cut:], two.colour_map[cut:], atol=0.5, equal_nan=True)
    assert np.array_equal(one.ok_spatial, two.ok_spatial)
    ga, gb = one.geometry[cut:], two.geometry[cut:]
    assert np.nanmax(np.abs(ga[:, :2] - gb[:, :2])) < 1e-9  # marker 1: no state involved
    sa, sb = one.spatial_fine[cut:].astype(float), two.spatial_fine[cut:].astype(float)
    assert np.abs(sa - sb).sum() <= 0.05 * sa.sum()  # (150 warm-up frames here, 300 by default)


@pytest.mark.slow
def test_a_failing_worker_is_reported_and_leaves_no_files(split_file: Path, tmp_path: Path,
                                                         monkeypatch) -> None:
    from dataset.episode import Episode
    from dataset.errors import GripforceError
    from estimators import features as F
    from estimators import parts as P

    src = split_file.parent
    (tmp_path / "ep1.h5").write_bytes((src / "ep1.h5").read_bytes())
    (tmp_path / "s1").mkdir()
    # the other session's video: the first frames decode, the second part cannot match
    (tmp_path / "s1" / "video.mov").symlink_to(src / "s2" / "video.mov")
    monkeypatch.setattr(P, "MIN_PART_FRAMES", 200)
    monkeypatch.setattr(P, "WARMUP_FRAMES", 50)
    with pytest.raises(GripforceError, match="feature extraction failed in frames"):
        F.extract_episode(Episode.open(tmp_path / "ep1.h5"), F.FeatureParams(), workers=2)
    left = sorted(p.name for p in tmp_path.iterdir())
    assert left == ["ep1.h5", "s1"]  # no cache, no temporary or part files


def test_ceiling_physics_inverse_recovers_the_force() -> None:
    """benchmarks/bench_ceiling.py: the scene's lag and saturation, undone, give the force."""
    physics_inverse = load_benchmark("bench_ceiling").physics_inverse
    from scipy.signal import lfilter

    from rig.sim.scene import blanch_response

    fps, tau, f0 = 60000 / 1001, 0.3, 8.0
    t = np.arange(0, 20, 1 / fps)
    f = 7 + 6 * np.sin(2 * np.pi * 0.3 * t) * np.sin(2 * np.pi * 0.07 * t)
    a = 1 - np.exp(-1 / (tau * fps))
    g = blanch_response(np.stack([f, 0.8 * f], axis=1), f0)
    s, _ = lfilter([a], [1, -(1 - a)], g, axis=0, zi=(1 - a) * g[:1])
    est = physics_inverse(s, fps, tau, f0)
    want = 0.9 * f
    assert np.sqrt(np.mean((est - want)[60:-60] ** 2)) < 0.15
    # without the lag inverted it reads late and far off: the inverse is what recovers it
    lagged = (-f0 * np.log1p(-s)).mean(axis=1)
    assert np.sqrt(np.mean((lagged - want)[60:-60] ** 2)) > 0.5


def test_ceiling_benchmark_runs_on_a_split(split_file: Path, capsys) -> None:
    main = load_benchmark("bench_ceiling").main

    assert main([str(split_file.parent)]) == 0
    out = capsys.readouterr().out
    assert "1. the label" in out and "2. the scene's physics" in out and "3. the same" in out
    # every block gets every figure, and each is a number (this tiny split's test blocks
    # hold steady grips, so their r2 says little: test_ceiling_physics_inverse_recovers_the_force
    # checks the inverse itself)
    lines = [ln for ln in out.splitlines() if ln.startswith("   ep")]
    assert len(lines) == 6, out
    for ln in lines:
        figures = [float(w) for w in re.findall(r"[-+]?(?:\d+\.\d+|nan|inf)", ln)]
        assert figures and all(np.isfinite(figures)), ln


def test_ceiling_benchmark_refuses_a_folder_without_a_split(tmp_path: Path, capsys) -> None:
    main = load_benchmark("bench_ceiling").main

    with pytest.raises(SystemExit) as e:
        main([str(tmp_path)])
    assert e.value.code == 2
    assert "split.json not found" in capsys.readouterr().err


def test_ceiling_benchmark_refuses_a_broken_split_in_one_line(tmp_path: Path, capsys) -> None:
    main = load_benchmark("bench_ceiling").main

    (tmp_path / "split.json").write_text("{}")
    with pytest.raises(SystemExit) as e:
        main([str(tmp_path)])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1, err


@pytest.mark.slow
def test_train_preset_paper(split_file: Path, tmp_path: Path, capsys) -> None:
    """`rig train --preset paper`: the paper's pipeline, none of the project's additions, and
    `rig evaluate` scores it, also on the covered test frames."""
    model = tmp_path / "paper"
    rc = run(["train", str(split_file), "-o", str(model), "--preset", "paper", "--models",
              "ridge", "--em-iter", "3"])
    assert rc == 0, capsys.readouterr().err
    man = json.loads((model / "manifest.json").read_text())
    tc = man["train_config"]
    assert set(man["models"]) == {"spatial", "temporal"}  # no colour map, no stacking
    assert tc["colour_map"] is False and tc["kalman_input"] == "spatial"
    assert tc["kalman_fit"] == "em" and man["kalman"]["method_used"] == "em"
    assert tc["spatial_delta_frames"] == 0 and tc["spatial_lead_frames"] == 0
    assert tc["spatial_integral_tau_s"] == [] and tc["temporal_lead_frames"] == 0
    pre = man["feature_params"]["preprocess"]
    assert pre["adaptive_skin"] is False and pre["hand_check"] is False
    assert man["feature_params"]["colour"]["enabled"] is False
    assert np.allclose(man["kalman"]["Q_init"], np.diag([1.0, 1000.0]) * man["kalman"]["scale"])
    report = tmp_path / "report"
    assert run(["evaluate", str(model), str(split_file), "-o", str(report), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    for m in summary["episodes"].values():
        f = m["fused"]
        assert 0 < f["n_covered"] <= f["n_frames"] and np.isfinite(f["mse_N2_covered"])
        # the stacked row is the spatial one: the paper has no stacking
        assert m["stacked"]["mse_N2"] == pytest.approx(m["spatial"]["mse_N2"])
    assert run(["train", str(split_file), "-o", str(tmp_path / "x"), "--preset", "best"]) == 2
    assert "--preset" in capsys.readouterr().err


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"kalman_input": "colour"}, "kalman_input"),
        ({"filter_mode": "online"}, "filter_mode"),
        ({"candidates": ("ridge", "svm")}, "candidates"),
    ],
)
def test_the_choice_rules_live_in_the_train_config(kwargs: dict, field: str) -> None:
    """`rig train` names its flag, but the rule is TrainConfig's (one place to change it)."""
    from dataset.errors import ChoiceError
    from estimators.train import TrainConfig

    with pytest.raises(ChoiceError) as exc:
        TrainConfig(**kwargs)
    assert exc.value.field == field and exc.value.got and exc.value.allowed
