"""The one schema rule (dataset.schema.check_schema) and every reader that applies it:
recordings, episodes, calibrations, splits and truth files refuse another schema, a missing
or non-integer schema_version and a version they do not read, each with a FormatError."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest
from test_ds_split import fake_episode

from dataset.calibration import Calibration, Circuit, LoadPoint, fit_sensor
from dataset.episode import Episode
from dataset.errors import FormatError
from dataset.recording import Recording, RecordingWriter
from dataset.schema import check_schema, is_schema_version
from dataset.split import Split, SplitConfig, make_split
from dataset.truth import open_truth

#: Versions no reader accepts as a version, and what the message says about each.
BAD_VERSIONS = [("2a", "is not an integer"), (2.5, "is not an integer"),
                (1.0, "is not an integer"), (True, "is not an integer"),
                (None, "no 'schema_version'")]


def _check(version, supported=(1, 2)) -> int:
    return check_schema("f.h5", "gripforce.x", version, expected_name="gripforce.x",
                        supported_versions=supported, what="x file", hint="give another")


def test_rule_accepts_integers_it_lists() -> None:
    assert _check(1) == 1 and _check(np.int64(2)) == 2
    assert is_schema_version(np.int32(3)) and not is_schema_version(np.bool_(True))
    assert not is_schema_version(2.0) and not is_schema_version("2")


@pytest.mark.parametrize(("version", "said"), BAD_VERSIONS)
def test_rule_refuses_missing_and_non_integer_versions(version, said) -> None:
    with pytest.raises(FormatError, match=said) as ei:
        _check(version)
    msg = str(ei.value)
    assert msg.startswith("f.h5") and msg.endswith("give another") and "\n" not in msg


def test_rule_refuses_other_names_newer_and_unlisted_versions() -> None:
    with pytest.raises(FormatError, match=r"not a gripforce x file \(schema 'gripforce.y'"):
        check_schema("f.h5", "gripforce.y", 1, expected_name="gripforce.x",
                     supported_versions=(1,), what="x file")
    with pytest.raises(FormatError, match="no 'schema' key"):
        check_schema("f.json", None, 1, expected_name="gripforce.x", supported_versions=(1,),
                     what="x file", key="key")
    with pytest.raises(FormatError, match=r"schema_version 3 is newer than this gripforce reads "
                                          r"\(it reads 1, 2\); update gripforce$"):
        _check(3)
    with pytest.raises(FormatError, match=r"schema_version 1 is not supported \(this gripforce "
                                          r"reads 2\); give another"):
        _check(1, supported=(2,))
    with pytest.raises(FormatError, match="schema_version -1 is not supported"):
        _check(-1)


# -- every reader --------------------------------------------------------------------------------


def _recording(path: Path) -> Path:
    n = 20
    k = np.arange(n)
    with RecordingWriter(path, attrs={"rate_hz": 100}) as w:
        w.append(k, k * 10_000, np.zeros((n, 2)), np.ones(n, np.int64), 10**9 + k * 10**7)
    return path


def _calibration(path: Path) -> Path:
    c = Circuit()
    pts = [LoadPoint(load_N=f, counts_mean=c.adc_max * (1 - 1 / (1 + 0.4 * f)))
           for f in (0.5, 1.0, 2.0, 5.0, 10.0)]
    Calibration(sensors={"left": fit_sensor(pts, sensor="left")}).save(path)
    return path


def _split(path: Path) -> Path:
    eps = [fake_episode(path.parent / f"e{i}.h5", seed=i) for i in range(2)]
    make_split(eps, SplitConfig(test_seconds=20)).save(path)
    return path


def _truth(path: Path) -> Path:
    with h5py.File(path, "w") as f:
        f.attrs["schema"] = "gripforce.truth"
        f.attrs["schema_version"] = 1
    return path


def _set_h5(path: Path, version) -> None:
    with h5py.File(path, "r+") as f:
        if version is None:
            del f.attrs["schema_version"]
        else:
            f.attrs["schema_version"] = version


def _set_json(path: Path, version) -> None:
    d = json.loads(path.read_text())
    if version is None:
        del d["schema_version"]
    else:
        d["schema_version"] = version
    path.write_text(json.dumps(d))


def _open_truth(p: Path) -> None:
    open_truth(p).close()


READERS = {
    "recording": (_recording, "r.h5", _set_h5, Recording.open, 2),
    "episode": (fake_episode, "e.h5", _set_h5, Episode.open, 1),
    "calibration": (_calibration, "c.json", _set_json, Calibration.load, 1),
    "split": (_split, "s.json", _set_json, Split.load, 2),
    "truth": (_truth, "t.h5", _set_h5, _open_truth, 1),
}


@pytest.mark.parametrize("kind", READERS)
def test_reader_reads_its_current_version(tmp_path: Path, kind: str) -> None:
    make, name, _, read, _ = READERS[kind]
    read(make(tmp_path / name))


@pytest.mark.parametrize("kind", READERS)
@pytest.mark.parametrize(("version", "said"), BAD_VERSIONS)
def test_reader_refuses_a_non_integer_version(tmp_path: Path, kind: str, version,
                                              said: str) -> None:
    make, name, set_version, read, _ = READERS[kind]
    p = make(tmp_path / name)
    set_version(p, version)
    with pytest.raises(FormatError, match=said) as ei:
        read(p)
    assert str(p) in str(ei.value) and "\n" not in str(ei.value)


@pytest.mark.parametrize("kind", READERS)
def test_reader_refuses_a_newer_version(tmp_path: Path, kind: str) -> None:
    make, name, set_version, read, current = READERS[kind]
    p = make(tmp_path / name)
    set_version(p, current + 1)
    with pytest.raises(FormatError, match=f"{kind} (file )?schema_version {current + 1} is "
                                          "newer than this gripforce reads.*update gripforce"):
        read(p)
