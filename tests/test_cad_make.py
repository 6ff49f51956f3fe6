"""cad/Makefile: STL files and headless preview PNGs through Xvfb, in a copy of cad/.

A PNG export without an X display leaves a 0-byte file and may still exit 0: the Makefile must
fail loudly then (checked here with a stand-in openscad that does exactly that).
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

pytestmark = pytest.mark.cad

CAD_DIR = Path(__file__).resolve().parents[1] / "cad"
PNGS = ["tweezers.png", "tweezers-bottom.png", "stand.png", "assembly.png", "camera-view.png"]


def copy_cad(dst: Path) -> Path:
    dst.mkdir()
    for f in CAD_DIR.iterdir():
        if f.is_file():
            shutil.copy(f, dst / f.name)
    return dst


def make(cad: Path, *args: str, env: dict[str, str] | None = None):
    return subprocess.run(["make", "-C", str(cad), *args], capture_output=True, text=True,
                          timeout=300, env=env)


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> Path:
    cad = copy_cad(tmp_path_factory.mktemp("make") / "cad")
    proc = make(cad, "all", "PRESET=wide", "IMG_SIZE=640,480")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return cad / "build" / "wide"


def test_make_all_builds_watertight_stls(built):
    # the "wide" set of tweezers.json: body 80 x 26 x 26 mm, pad_x 58; the stand follows it
    for name, extents in (("tweezers.stl", (80, 26, 26)),
                          ("stand.stl", (25 + 150 + 26 + 12 + 20, 30, 16 + 38 + 58))):
        mesh = trimesh.load(built / name, force="mesh")
        assert mesh.is_watertight and mesh.body_count == 1
        np.testing.assert_allclose(mesh.extents, extents, atol=1e-6)


def test_unknown_preset_refused(tmp_path):
    cad = copy_cad(tmp_path / "cad")
    proc = make(cad, "stl", "PRESET=wdie")
    assert proc.returncode != 0
    assert "no parameter set 'wdie'" in proc.stderr
    assert not (cad / "build").exists()


def hsv_fraction(img: np.ndarray, lo, hi) -> float:
    hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
    return float(cv2.inRange(hsv, np.array(lo), np.array(hi)).mean() / 255)


@pytest.mark.parametrize("name", PNGS)
def test_previews_are_real_images(built, name):
    path = built / name
    assert path.stat().st_size > 2000
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = cv2.imread(str(path))
    assert img.shape == (480, 640, 3)  # IMG_SIZE took effect
    assert img.reshape(-1, 3).std(axis=0).max() > 10  # a part is drawn, not a blank frame
    yellow = hsv_fraction(img, (20, 120, 120), (35, 255, 255))
    green = hsv_fraction(img, (45, 120, 120), (75, 255, 255))
    if name == "camera-view.png":  # the camera sees the marker (on its axis) and the LED
        assert yellow > 0.01 and green > 0.002, (yellow, green)
        mask = cv2.inRange(cv2.cvtColor(img, cv2.COLOR_BGR2HSV), (20, 120, 120), (35, 255, 255))
        ys, xs = np.nonzero(mask)
        assert xs.mean() == pytest.approx(img.shape[1] / 2, abs=0.03 * img.shape[1])
        assert ys.mean() == pytest.approx(img.shape[0] / 2, abs=0.03 * img.shape[0])
    elif name in ("tweezers.png", "assembly.png"):  # show_hardware: marker and LED drawn
        assert yellow > 5e-6 and green > 5e-6, (yellow, green)
    else:
        assert yellow == 0 and green == 0


def test_empty_png_fails_the_build(tmp_path):
    cad = copy_cad(tmp_path / "cad")
    fake = tmp_path / "fake-openscad"
    # like openscad without a display: exit 0, leave a 0-byte output
    fake.write_text('#!/bin/sh\nwhile [ $# -gt 0 ]; do [ "$1" = -o ] && : > "$2"; shift; done\n')
    fake.chmod(0o755)
    proc = make(cad, "png", f"OPENSCAD={fake}", "XVFB_RUN=")
    assert proc.returncode != 0
    assert "is missing or empty" in proc.stderr
    assert not (cad / "build" / ".previews").exists()


def test_png_without_display_fails(tmp_path):
    cad = copy_cad(tmp_path / "cad")
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    proc = make(cad, "png", "XVFB_RUN=", env=env)
    assert proc.returncode != 0
    assert not (cad / "build" / ".previews").exists()
