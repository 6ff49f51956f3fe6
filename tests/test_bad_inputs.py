"""The bad-input corpus: every reading command refuses every kind of bad input cleanly.

For each case ``rig ...`` must exit 2 with exactly one line on stderr that names the bad path
and says what to do, print no traceback, and leave every file of the fixture tree as it was
(sha256 of each file before and after; no file appears or disappears).

The fixtures are built once per module: a 6 s virtual session (recording, video, truth), a
calibration, an episode, a split and a tiny trained model; the bad files are made from them.
"""

from __future__ import annotations

import hashlib
import json
import re
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from helpers.benchmarks import load_benchmark

from rig.cli import run

#: What a refusal must suggest: one of these words (a command, or an action).
ACTION = re.compile(
    r"\b(rig \w+|give|choose|check|copy|retrain|rebuild|make|pass|remove|delete|update|use|"
    r"record|evaluate with)\b"
)


@dataclass(frozen=True)
class Fx:
    """Paths of the good and bad fixture files (all under ``root``)."""

    root: Path

    def __getattr__(self, name: str) -> Path:  # fx.ep -> root/ep.h5 etc. (see NAMES)
        try:
            return self.root / NAMES[name]
        except KeyError:
            raise AttributeError(name) from None


NAMES = {
    # good files
    "rec": "s/recording.h5", "video": "s/video.mov", "truth": "s/truth.h5", "cal": "cal.json",
    "ep": "ep.h5", "split": "split.json", "model": "model", "manifest": "model/manifest.json",
    # generic bad files
    "missing_json": "nope.json", "missing_h5": "nope.h5", "missing_mov": "nope.mov",
    "missing_dir": "nope_model", "folder": "folder", "empty_json": "empty.json",
    "empty_h5": "empty.h5", "empty_mov": "empty.mov", "random_json": "random.json",
    "random_h5": "random.h5", "random_mov": "random.mov", "png": "image.png",
    "png_json": "image.json", "text_h5": "text.h5",
    "trunc_rec": "trunc_recording.h5", "trunc_ep": "trunc_episode.h5",
    "trunc_mov": "trunc_video.mov", "no_led_mov": "testsrc.mov",
    # JSON with a field missing or wrong
    "split_no_episodes": "split_no_episodes.json", "split_no_train": "split_no_train.json",
    "split_past_end": "split_past_end.json", "split_overlap": "split_overlap.json",
    "split_no_guard_gap": "split_no_guard_gap.json", "split_newer": "split_newer.json",
    "split_list": "split_list.json", "split_other_ranges": "split_other_ranges.json",
    "cal_no_sensors": "cal_no_sensors.json", "cal_newer": "cal_newer.json",
    "split_missing_ep": "split_missing_ep.json",
    # damaged model folders
    "model_no_joblib": "model_no_joblib", "model_trunc_joblib": "model_trunc_joblib",
    "model_random_joblib": "model_random_joblib", "model_trunc_manifest": "model_trunc_manifest",
    "model_random_manifest": "model_random_manifest", "model_no_manifest": "model_no_manifest",
    "model_no_kalman": "model_no_kalman", "model_empty_joblib": "model_empty_joblib",
    "model_wrong_schema": "model_wrong_schema",
    # existing outputs
    "report": "report", "nonempty": "nonempty", "existing_file": "existing.txt",
    "existing_csv": "existing.csv", "existing_h5": "existing.h5", "existing_png": "existing.png",
}


#: Cases whose message names another path than the bad argument's own.
NAMED = {"split_missing_ep": "gone.h5"}


def _copy_model(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def _write_json(path: Path, d: object) -> None:
    path.write_text(json.dumps(d, indent=2) + "\n")


@pytest.fixture(scope="module")
def fx(tmp_path_factory: pytest.TempPathFactory) -> Fx:
    import cv2
    calibrate_memory = load_benchmark("bench_estimators").calibrate_memory

    from dataset.build import build_episode
    from dataset.split import SplitConfig, make_split
    from rig.sim.session import simulate_session

    root = tmp_path_factory.mktemp("bad_inputs")
    f = Fx(root)
    simulate_session(root / "s", duration_s=6.0, seed=3, resolution=(320, 180),
                     camera_lead_s=1.0)
    calibrate_memory(3, f.cal)
    build_episode(f.rec, f.video, f.cal, f.ep)
    make_split([f.ep], SplitConfig(test_seconds=1.5, guard_seconds=0.5, seed=0)).save(f.split)
    assert run(["train", str(f.split), "-o", str(f.model), "--models", "ridge", "--em-iter",
                "2", "--no-colour-map", "--workers", "1"]) == 0

    rng = np.random.default_rng(0)
    f.folder.mkdir()
    for p in (f.empty_json, f.empty_h5, f.empty_mov, f.existing_file, f.existing_csv,
              f.existing_h5, f.existing_png):
        p.write_bytes(b"")
    for p in (f.random_json, f.random_h5, f.random_mov):
        p.write_bytes(rng.integers(0, 256, 4096, dtype=np.uint8).tobytes())
    cv2.imwrite(str(f.png), np.full((32, 32, 3), 200, np.uint8))
    shutil.copy(f.png, f.png_json)
    f.text_h5.write_text("this is not HDF5\n")
    for src, dst in ((f.rec, f.trunc_rec), (f.ep, f.trunc_ep), (f.video, f.trunc_mov)):
        data = src.read_bytes()
        dst.write_bytes(data[: len(data) * 2 // 5])
    subprocess.run(
        ["ffmpeg", "-v", "error", "-f", "lavfi", "-i", "testsrc=size=160x120:rate=30:duration=2",
         "-pix_fmt", "yuv420p", str(f.no_led_mov)], check=True)

    good = json.loads(f.split.read_text())
    n = good["episodes"][0]["n_frames"]

    def split_variant(path: Path, change) -> None:  # noqa: ANN001
        d = json.loads(json.dumps(good))
        d["episodes"][0]["path"] = str(f.ep)
        change(d)
        _write_json(path, d)

    _write_json(f.split_no_episodes, {k: v for k, v in good.items() if k != "episodes"})
    split_variant(f.split_no_train, lambda d: d["episodes"][0].pop("train"))
    split_variant(f.split_past_end, lambda d: d["episodes"][0].update(test=[[n - 50, n + 60]]))
    split_variant(f.split_overlap, lambda d: d["episodes"][0].update(
        test=[[d["episodes"][0]["train"][0][1] - 40, d["episodes"][0]["train"][0][1] + 40]]))
    split_variant(f.split_no_guard_gap, lambda d: d["episodes"][0].update(
        guard=[], test=[[d["episodes"][0]["train"][0][1], d["episodes"][0]["train"][0][1] + 60]]))
    split_variant(f.split_newer, lambda d: d.update(schema_version=99))
    _write_json(f.split_list, [good])
    split_variant(f.split_missing_ep, lambda d: d["episodes"][0].update(path="gone.h5"))
    # a valid split with other training ranges than the model's
    split_variant(f.split_other_ranges, lambda d: d["episodes"][0].update(
        train=[[0, 100]], test=[[200, 290]], guard=[[100, 200], [290, 320]]))
    cal = json.loads(f.cal.read_text())
    _write_json(f.cal_no_sensors, {k: v for k, v in cal.items() if k != "sensors"})
    _write_json(f.cal_newer, {**cal, "schema_version": 99})

    joblib_bytes = (f.model / "estimators.joblib").read_bytes()
    (_copy_model(f.model, f.model_no_joblib) / "estimators.joblib").unlink()
    (_copy_model(f.model, f.model_trunc_joblib) / "estimators.joblib").write_bytes(
        joblib_bytes[: len(joblib_bytes) // 2])
    (_copy_model(f.model, f.model_random_joblib) / "estimators.joblib").write_bytes(
        rng.integers(0, 256, len(joblib_bytes), dtype=np.uint8).tobytes())
    (_copy_model(f.model, f.model_empty_joblib) / "estimators.joblib").write_bytes(b"")
    text = f.manifest.read_text()
    (_copy_model(f.model, f.model_trunc_manifest) / "manifest.json").write_text(
        text[: len(text) // 2])
    (_copy_model(f.model, f.model_random_manifest) / "manifest.json").write_bytes(
        rng.integers(0, 256, 2000, dtype=np.uint8).tobytes())
    (_copy_model(f.model, f.model_no_manifest) / "manifest.json").unlink()
    man = json.loads(text)
    _write_json(_copy_model(f.model, f.model_no_kalman) / "manifest.json",
                {k: v for k, v in man.items() if k != "kalman"})
    _write_json(_copy_model(f.model, f.model_wrong_schema) / "manifest.json",
                {**man, "schema": "gripforce.split"})

    f.report.mkdir()
    (f.report / "metrics.json").write_text("{}\n")
    f.nonempty.mkdir()
    (f.nonempty / "notes.txt").write_text("mine\n")
    return f


def _snapshot(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def _ph(key: str) -> str:
    """The placeholder of a fixture path in a case's arguments."""
    return "{" + key + "}"


# (command words, the bad path's key, the rest of the arguments with {key} placeholders).
# Each case: the arguments, and the key of the path the message must name.
def _cases() -> list[tuple[str, list[str], str]]:
    cases: list[tuple[str, list[str], str]] = []

    def add(cmd: str, bad: str, args: list[str]) -> None:
        cases.append((cmd, args, bad))

    # rig inspect RECORDING
    for bad in ("missing_h5", "folder", "empty_h5", "random_h5", "text_h5", "png", "trunc_rec",
                "ep", "truth", "split", "cal"):
        add("inspect", bad, ["inspect", _ph(bad)])
    # rig dataset inspect EPISODE
    for bad in ("missing_h5", "folder", "empty_h5", "random_h5", "text_h5", "png", "trunc_ep",
                "rec", "truth", "split"):
        add("dataset inspect", bad, ["dataset", "inspect", _ph(bad)])
    add("dataset inspect", "existing_png",
        ["dataset", "inspect", "{ep}", "--plot", "{existing_png}"])
    # rig dataset split EPISODES -o SPLIT
    for bad in ("missing_h5", "folder", "empty_h5", "random_h5", "trunc_ep", "rec", "split"):
        add("dataset split", bad, ["dataset", "split", _ph(bad), "-o", "{out}/new.json"])
    add("dataset split", "existing_file", ["dataset", "split", "{ep}", "-o", "{existing_file}"])
    # rig dataset build -r REC -v VIDEO -c CAL -o EP
    build = ["dataset", "build", "-r", "{rec}", "-v", "{video}", "-c", "{cal}", "-o",
             "{out}/new.h5"]

    def build_with(flag: str, value: str) -> list[str]:
        args = list(build)
        args[args.index(flag) + 1] = value
        return args

    for bad in ("missing_h5", "folder", "empty_h5", "random_h5", "trunc_rec", "ep", "truth"):
        add("dataset build", bad, build_with("-r", _ph(bad)))
    for bad in ("missing_mov", "folder", "empty_mov", "random_mov", "trunc_mov", "png",
                "no_led_mov"):
        add("dataset build", bad, build_with("-v", _ph(bad)))
    for bad in ("missing_json", "folder", "empty_json", "random_json", "png_json", "ep",
                "split", "cal_no_sensors", "cal_newer"):
        add("dataset build", bad, build_with("-c", _ph(bad)))
    add("dataset build", "existing_h5", build_with("-o", "{existing_h5}"))
    add("dataset build", "rec", build_with("-o", "{rec}"))
    # rig calibrate show CAL
    for bad in ("missing_json", "folder", "empty_json", "random_json", "png_json", "ep", "rec",
                "split", "cal_no_sensors", "cal_newer", "manifest"):
        add("calibrate show", bad, ["calibrate", "show", _ph(bad)])
    # rig train SPLIT -o MODEL
    split_bad = ("missing_json", "folder", "empty_json", "random_json", "png_json", "rec", "ep",
                 "cal", "manifest", "split_no_episodes", "split_no_train", "split_past_end",
                 "split_overlap", "split_no_guard_gap", "split_newer", "split_list",
                 "split_missing_ep")
    for bad in split_bad:
        add("train", bad, ["train", _ph(bad), "-o", "{out}/new_model"])
    for bad in ("existing_file", "nonempty", "model"):
        add("train", bad, ["train", "{split}", "-o", _ph(bad)])
    # rig evaluate MODEL SPLIT -o REPORT
    model_bad = ("missing_dir", "folder", "cal", "ep", "model_no_joblib", "model_trunc_joblib",
                 "model_random_joblib", "model_empty_joblib", "model_trunc_manifest",
                 "model_random_manifest", "model_no_manifest", "model_no_kalman",
                 "model_wrong_schema")
    for bad in model_bad:
        add("evaluate", bad, ["evaluate", _ph(bad), "{split}", "-o", "{out}/new_report"])
    for bad in (*split_bad, "split_other_ranges"):
        add("evaluate", bad, ["evaluate", "{model}", _ph(bad), "-o", "{out}/new_report"])
    for bad in ("existing_file", "report"):
        add("evaluate", bad, ["evaluate", "{model}", "{split}", "-o", _ph(bad)])
    # rig predict MODEL --video VIDEO -o CSV
    for bad in model_bad:
        add("predict", bad, ["predict", _ph(bad), "--video", "{video}", "-o",
                             "{out}/new.csv"])
    # no_led_mov: another size and frame rate than the training videos (refused without --force)
    for bad in ("missing_mov", "folder", "empty_mov", "random_mov", "trunc_mov", "png", "rec",
                "no_led_mov"):
        add("predict", bad, ["predict", "{model}", "--video", _ph(bad), "-o",
                             "{out}/new.csv"])
    add("predict", "existing_csv", ["predict", "{model}", "--video", "{video}", "-o",
                                    "{existing_csv}"])
    return cases


CASES = _cases()


def test_corpus_covers_every_command() -> None:
    per = {}
    for cmd, _, _ in CASES:
        per[cmd] = per.get(cmd, 0) + 1
    assert set(per) == {"inspect", "dataset inspect", "dataset split", "dataset build",
                        "calibrate show", "train", "evaluate", "predict"}
    assert len(CASES) >= 117


@pytest.mark.parametrize(("cmd", "args", "bad"), CASES,
                         ids=[f"{c.replace(' ', '-')}:{b}:{i}" for i, (c, _, b) in
                              enumerate(CASES)])
def test_bad_input_is_refused(fx: Fx, tmp_path: Path, capfd: pytest.CaptureFixture[str],
                              cmd: str, args: list[str], bad: str) -> None:
    paths = {k: str(getattr(fx, k)) for k in NAMES} | {"out": str(tmp_path)}
    argv = [a.format(**paths) for a in args]
    before = _snapshot(fx.root)
    capfd.readouterr()
    rc = run(argv)
    out, err = capfd.readouterr()
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2, f"rig {' '.join(argv)} exited {rc}: {err}"
    assert "Traceback" not in err
    assert len(lines) == 1, f"expected one line on stderr, got: {err!r}"
    line = lines[0]
    assert line.startswith("error: ")
    name = NAMED.get(bad, getattr(fx, bad).name)
    assert name in line, f"{line!r} does not name {name}"
    assert ACTION.search(line), f"{line!r} does not say what to do"
    assert _snapshot(fx.root) == before, "an input file changed or a file was written"
    assert not any(tmp_path.iterdir()), "an output was written"


# -- rig predict on videos without a hand -------------------------------------------------------


def _predict(fx: Fx, video: Path, out: Path, capfd: pytest.CaptureFixture[str],
             *extra: str) -> tuple[list[dict[str, str]], str]:
    import csv

    capfd.readouterr()
    assert run(["predict", str(fx.model), "--video", str(video), "-o", str(out), *extra]) == 0
    err = capfd.readouterr().err
    return list(csv.DictReader(out.read_text().splitlines())), err


def _summary_matches_csv(rows: list[dict[str, str]], err: str) -> None:
    """The summary line's counts are the CSV's."""
    m = re.search(r"(\d+) frames written to .*: (\d+) \(\S+\) with a spatial estimate.*?"
                  r"(\d+) \(\S+\) with a fused estimate, (\d+) with empty force cells", err)
    assert m, err
    force_cols = ("spatial_N", "stacked_N", "temporal_dN", "fused_N", "fused_smooth_N")
    assert int(m.group(1)) == len(rows)
    assert int(m.group(2)) == sum(1 for r in rows if r["spatial_N"])
    assert int(m.group(3)) == sum(1 for r in rows if r["fused_N"])
    assert int(m.group(4)) == sum(1 for r in rows if not any(r[c] for c in force_cols))


def test_predict_on_a_video_without_a_hand_writes_empty_cells(
        fx: Fx, tmp_path: Path, capfd: pytest.CaptureFixture[str]) -> None:
    import cv2

    # black frames at the training videos' size and rate: nothing to see
    black = tmp_path / "black.mov"
    subprocess.run(["ffmpeg", "-v", "error", "-f", "lavfi", "-i",
                    "color=c=black:size=320x180:rate=60000/1001:duration=2", "-pix_fmt",
                    "yuv420p", str(black)], check=True)
    cap = cv2.VideoCapture(str(black))
    assert (cap.get(cv2.CAP_PROP_FRAME_WIDTH), cap.get(cv2.CAP_PROP_FRAME_HEIGHT)) == (320, 180)
    cap.release()
    rows, err = _predict(fx, black, tmp_path / "black.csv", capfd)
    assert len(rows) > 100
    for col in ("spatial_N", "stacked_N", "temporal_dN", "fused_N", "fused_smooth_N"):
        assert all(r[col] == "" for r in rows), col
    assert "no hand found in any frame" in err
    _summary_matches_csv(rows, err)


@pytest.mark.slow
def test_predict_summary_counts_what_the_csv_holds(
        fx: Fx, tmp_path: Path, capfd: pytest.CaptureFixture[str]) -> None:
    rows, err = _predict(fx, fx.video, tmp_path / "f.csv", capfd)
    assert sum(1 for r in rows if r["fused_N"]) > 0.5 * len(rows)
    assert "no hand found in any frame" not in err
    _summary_matches_csv(rows, err)
    # a frame with no evidence from either stream has no number
    for r in rows:
        if r["ok_spatial"] == "0" and r["ok_temporal"] == "0" and r["spatial_colour_only"] == "0":
            assert r["fused_N"] == "" and r["fused_smooth_N"] == ""


def test_predict_on_another_video_format_needs_force(
        fx: Fx, tmp_path: Path, capfd: pytest.CaptureFixture[str]) -> None:
    rows, err = _predict(fx, fx.no_led_mov, tmp_path / "t.csv", capfd, "--force")
    assert "warning" in err and "160x120 at 30.000 fps" in err and "320x180" in err
    _summary_matches_csv(rows, err)
