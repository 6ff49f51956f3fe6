"""`rig demo` end to end, small: every stage runs through the real components and leaves its
artefacts (sessions, calibration, episodes, split, model, report) and the table on stdout."""

from __future__ import annotations

import csv
import json

import h5py
import pytest

from rig.cli._common import say
from rig.demo import DemoConfig, paper_table_rows, run_demo


@pytest.mark.slow
def test_demo_runs_every_stage(tmp_path, capsys) -> None:
    out = tmp_path / "demo"
    cfg = DemoConfig(out_dir=out, duration_s=40.0, resolution=(320, 180), test_seconds=10.0)
    report = run_demo(cfg, say)
    stdout, stderr = capsys.readouterr()

    for i in (1, 2):
        for name in ("video.mov", "recording.h5", "truth.h5"):
            assert (out / f"session{i}" / name).stat().st_size > 0
        with h5py.File(out / f"episode{i}.h5", "r") as f:
            assert f.attrs["schema"] == "gripforce.episode"
    assert (out / "session1" / "contact-sheet.png").stat().st_size > 0
    cal = json.loads((out / "cal.json").read_text())
    assert cal["schema"] == "gripforce.calibration"
    split = json.loads((out / "split.json").read_text())
    assert split["schema"] == "gripforce.split" and len(split["episodes"]) == 2
    assert (out / "model").is_dir() and any((out / "model").iterdir())

    with open(report / "metrics.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    streams = {(r["episode"], r["stream"]) for r in rows}
    for ep in ("episode1", "episode2"):
        for stream in ("spatial", "temporal_cumsum", "fused"):
            assert (ep, stream) in streams
    assert (report / "report.md").read_text().count("|") > 20

    # the table goes to stdout (data), the stage talk to stderr
    header, table = paper_table_rows(report / "metrics.csv")
    assert "held-out test blocks" in stdout
    assert all(row[0] in stdout for row in table)
    for stage in ("1/6", "2/6", "3/6", "4/6", "5/6", "6/6", "demo done"):
        assert stage in stderr
    # the paper's training runs beside the project's; its output follows the project's
    assert (out / "model-paper" / "manifest.json").is_file()
    assert "the paper's method as published" in stdout
    project_done = stderr.index(f"model written to {out / 'model'}")
    paper_cmd = stderr.index(f"-o {out / 'model-paper'} --preset paper")
    assert project_done < paper_cmd < stderr.index(f"model written to {out / 'model-paper'}")


def test_demo_refuses_a_used_folder(tmp_path) -> None:
    from dataset.errors import UsageError

    (tmp_path / "old.txt").write_text("keep me")
    with pytest.raises(UsageError, match="not empty"):
        run_demo(DemoConfig(out_dir=tmp_path, duration_s=40.0, test_seconds=10.0), say)
    assert (tmp_path / "old.txt").read_text() == "keep me"


def test_demo_config_refuses_too_short_sessions() -> None:
    from dataset.errors import UsageError

    with pytest.raises(UsageError, match="too short"):
        DemoConfig(out_dir=".", duration_s=20.0)


def test_the_table_says_n_a_for_a_stream_without_estimates(tmp_path) -> None:
    """A stream with no estimate on a block (the paper's fixed skin threshold can find no
    fingertip skin at all) reads n/a, is named under the table, and the covered count is
    that of the streams that were scored."""
    cols = "episode,stream,n_frames,coverage,mse_N2,r2,mse_adc,n_covered,r2_covered"
    rows = [cols]
    for stream in ("spatial", "temporal_cumsum", "stacked", "fused", "fused_smooth"):
        rows.append(f"ep1,{stream},1499,1.0,0.5,0.97,3000,1499,0.97")
        if stream in ("temporal_cumsum", "fused_smooth"):
            rows.append(f"ep2,{stream},1499,1.0,54.9,-1.29,256850,1490,-1.3")
        else:
            rows.append(f"ep2,{stream},0,0.0,nan,nan,nan,0,nan")
    csv_path = tmp_path / "metrics.csv"
    csv_path.write_text("\n".join(rows) + "\n")
    header, table = paper_table_rows(csv_path)
    spatial = table[0]
    assert spatial[0] == "Spatial"
    assert spatial[1:5] == ["0.500", "3000", "0.970", "0.970"]
    assert spatial[5:9] == ["n/a"] * 4
    assert table[4][5] == "54.900"  # the smoother carries the temporal stream through
    notes = [r[0] for r in table[5:]]
    assert notes == ["(covered test frames: ep1 1499 of 1499, ep2 1490 of 1499)",
                     "(n/a: no estimate on any test frame, ep2: Spatial, "
                     "Spatial + temporal integrals, Fused (Kalman, causal))"]
