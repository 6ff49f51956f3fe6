"""CAD models (cad/tweezers.scad, cad/stand.scad) rendered by OpenSCAD and measured with trimesh.

Every render happens once per module, in parallel, into a temporary directory. Each parameter a
test sets is proven to have taken effect: the renders with default and changed values are both
measured against the values they were given (OpenSCAD silently ignores a misspelled -D name, and
`render` also refuses names that are not assignments in the .scad source). STL facet order is
not stable between runs, so only geometry is compared.

Ray casting is done here in numpy (Moller-Trumbore), so no extra packages are needed.
"""

from __future__ import annotations

import json
import math
import re
import shutil
import subprocess
from collections.abc import Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import trimesh

pytestmark = pytest.mark.cad

CAD_DIR = Path(__file__).resolve().parents[1] / "cad"
OPENSCAD = shutil.which("openscad")


@pytest.fixture(autouse=True, scope="module")
def _openscad_installed() -> None:
    """Every test here renders with OpenSCAD: without it, each fails with what to install
    (the rest of the suite still runs)."""
    if OPENSCAD is None:
        pytest.fail("openscad not found: run `make install` (Debian package openscad)",
                    pytrace=False)

# Print orientation rules checked on every part
MAX_OVERHANG_DEG = 45.0  # from vertical; only the bed face may point further down

# Changed values for the variant renders: every one differs from the .scad default.
TWEEZERS_VARIANT: dict[str, float] = {
    "body_length": 82,
    "grip_width": 23,
    "body_height": 26,
    "corner_r": 2,
    "arm_t": 4.5,
    "window_start": 24,
    "window_end": 42,
    "window_r": 1,
    "fsr_pad_d": 18.0,
    "pad_clearance": 0.6,
    "pocket_depth": 0.3,
    "pocket_chamfer": 1.0,
    "pad_x": 60,
    "tail_w": 7,
    "marker_d": 12,
    "marker_depth": 1.5,
    "led_x": 74,
    "led_flange_d": 6.0,
    "led_clearance": 0.4,
    "led_seat_depth": 5,
    "led_lead_hole_d": 3.2,
    "mount_hole_d": 3.2,
    "mount_hole_x": 6,
    "mount_hole_spacing": 12,
    "nut_af": 6.2,
    "nut_depth": 3,
    "facets": 48,
}
STAND_VARIANT: dict[str, float] = {
    "tool_distance": 130,
    "lens_axis_height": 45,
    "deck_h": 18,
    "deck_len": 56,
    "tool_offset_y": 3,
    "base_w": 34,
    "base_t": 9,
    "post_t": 14,
    "rib_len": 15,
    "rib_h": 60,
    "rib_w": 7,
    "camera_screw_clearance": 0.4,
    "camera_screw_head_d": 15,
    "camera_plate_t": 6,
    # a tweezers parameter: the stand follows the tool
    "body_height": 26,
    "facets": 48,
}


# ---------------------------------------------------------------- rendering helpers


def scad_parameters(scad: Path) -> dict[str, float | str]:
    """Top-level `name = value;` assignments of a .scad file and the files it includes."""
    text = scad.read_text()
    params: dict[str, float | str] = {}
    for inc in re.findall(r"^include <([^>]+)>", text, flags=re.M):
        params.update(scad_parameters(scad.parent / inc))
    for name, value in re.findall(r"^([A-Za-z_]\w*)\s*=\s*([^;]+);", text, flags=re.M):
        try:
            params[name] = float(value)
        except ValueError:
            params[name] = value.strip()
    return params


def defines(values: Mapping[str, object]) -> list[str]:
    args: list[str] = []
    for name, value in values.items():
        text = ("true" if value else "false") if isinstance(value, bool) else str(value)
        args += ["-D", f"{name}={text}"]
    return args


def run_openscad(scad: str, out: Path, values: Mapping[str, object] = (), extra: tuple = ()):
    """Run OpenSCAD on cad/<scad> with -D overrides; refuse names the file does not define."""
    values = dict(values)
    known = scad_parameters(CAD_DIR / scad)
    unknown = sorted(set(values) - set(known))
    if unknown:
        raise ValueError(f"{scad} has no parameter(s) {unknown}: a typo would be silently ignored")
    cmd = [OPENSCAD, "--hardwarnings", "-o", str(out), *defines(values), *extra,
           str(CAD_DIR / scad)]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=CAD_DIR)


@dataclass
class Part:
    mesh: trimesh.Trimesh
    params: dict[str, float]
    log: str

    def __getitem__(self, name: str) -> float:
        return float(self.params[name])


def render_part(scad: str, out: Path, values: Mapping[str, object] = (),
                preset: str | None = None) -> Part:
    """Render to STL and load; `preset` names a parameter set of cad/<name>.json."""
    extra: tuple[str, ...] = ()
    params = {k: v for k, v in scad_parameters(CAD_DIR / scad).items() if isinstance(v, float)}
    if preset is not None:
        presets = CAD_DIR / scad.replace(".scad", ".json")
        extra = ("-p", str(presets), "-P", preset)
        chosen = json.loads(presets.read_text())["parameterSets"][preset]
        assert set(chosen) <= set(params), f"preset {preset} sets unknown names"
        params.update({k: float(v) for k, v in chosen.items()})
    proc = run_openscad(scad, out, values, extra)
    assert proc.returncode == 0, f"openscad failed on {scad} {dict(values)}:\n{proc.stderr}"
    params.update({k: float(v) for k, v in dict(values).items()})
    mesh = trimesh.load(out, force="mesh")
    return Part(mesh=mesh, params=params, log=proc.stderr)


JOBS = {
    "tweezers": ("tweezers.scad", {}, None),
    "tweezers_variant": ("tweezers.scad", TWEEZERS_VARIANT, None),
    "tweezers_wide": ("tweezers.scad", {}, "wide"),
    "stand": ("stand.scad", {}, None),
    "stand_variant": ("stand.scad", STAND_VARIANT, None),
    # the stand with the tool mounted at its pose (one body: the tool rests on the post)
    "assembly": ("stand.scad", {"show_tool": True, "tool_offset_y": -2.5, "facets": 32}, None),
}


@pytest.fixture(scope="module")
def parts(tmp_path_factory) -> dict[str, Part]:
    out = tmp_path_factory.mktemp("cad")
    with ThreadPoolExecutor(max_workers=4) as pool:
        futures = {
            key: pool.submit(render_part, scad, out / f"{key}.stl", values, preset)
            for key, (scad, values, preset) in JOBS.items()
        }
        return {key: f.result() for key, f in futures.items()}


# ---------------------------------------------------------------- ray casting (numpy)


def ray_distances(mesh: trimesh.Trimesh, origins: np.ndarray, directions: np.ndarray,
                  chunk: int = 256) -> list[np.ndarray]:
    """All hit distances (sorted) of rays with the mesh; origins, directions (R, 3) in mm.

    Rays are processed in chunks; for axes along which no ray of a chunk moves, only
    triangles spanning the chunk's origin range on that axis are tested (scans are cheap)."""
    tri_all = mesh.triangles  # (T, 3, 3)
    tmin, tmax = tri_all.min(axis=1), tri_all.max(axis=1)
    directions = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    out: list[np.ndarray] = []
    for start in range(0, len(origins), chunk):
        o2 = origins[start:start + chunk]
        d2 = directions[start:start + chunk]
        keep = np.ones(len(tri_all), dtype=bool)
        for axis in range(3):
            if np.all(np.abs(d2[:, axis]) < 1e-12):
                lo, hi = o2[:, axis].min() - 1e-6, o2[:, axis].max() + 1e-6
                keep &= (tmax[:, axis] >= lo) & (tmin[:, axis] <= hi)
        tri = tri_all[keep]
        v0 = tri[:, 0]
        e1 = tri[:, 1] - v0
        e2 = tri[:, 2] - v0
        o = o2[:, None, :]  # (r, 1, 3)
        d = d2[:, None, :]
        p = np.cross(d, e2[None])  # (r, T, 3)
        det = np.einsum("rtk,tk->rt", p, e1)
        ok = np.abs(det) > 1e-12
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        s = o - v0[None]
        u = np.einsum("rtk,rtk->rt", s, p) * inv
        q = np.cross(s, e1[None])
        v = np.einsum("rtk,rtk->rt", d, q) * inv
        t = np.einsum("rtk,tk->rt", q, e2) * inv
        hit = ok & (u >= -1e-7) & (v >= -1e-7) & (u + v <= 1 + 1e-7) & (t > 1e-6)
        for row in range(hit.shape[0]):
            out.append(np.sort(t[row, hit[row]]))
    return out


def first_hit(mesh, origins, direction) -> np.ndarray:
    """Distance to the first hit of each ray (nan where it misses)."""
    origins = np.asarray(origins, dtype=float)
    dirs = np.broadcast_to(np.asarray(direction, dtype=float), origins.shape).copy()
    return np.array([h[0] if len(h) else np.nan for h in ray_distances(mesh, origins, dirs)])


def scan(mesh, start, step_axis: int, lo: float, hi: float, direction, step: float = 0.02):
    """Rays from `start` (coordinate `step_axis` swept lo..hi) along `direction`.

    Returns (positions (N,), first-hit distance (N,), nan = miss)."""
    pos = np.arange(lo, hi + step / 2, step)
    origins = np.tile(np.asarray(start, dtype=float), (len(pos), 1))
    origins[:, step_axis] = pos
    return pos, first_hit(mesh, origins, direction)


def extent(pos: np.ndarray, mask: np.ndarray, around: float) -> tuple[float, float]:
    """Ends of the contiguous run of `mask` containing the position nearest `around`."""
    i = int(np.argmin(np.abs(pos - around)))
    assert mask[i], f"nothing found at {around}"
    lo = i
    while lo > 0 and mask[lo - 1]:
        lo -= 1
    hi = i
    while hi < len(mask) - 1 and mask[hi + 1]:
        hi += 1
    return float(pos[lo]), float(pos[hi])


def polygon_area(r: float, n: int) -> float:
    """Area of OpenSCAD's n-gon inscribed in a circle of radius r."""
    return 0.5 * n * r * r * math.sin(2 * math.pi / n)


def wall_thickness(mesh: trimesh.Trimesh) -> np.ndarray:
    """Per face: distance from its centroid into the material to the next surface (mm)."""
    keep = np.flatnonzero(mesh.area_faces > 1e-4)
    normals = mesh.face_normals[keep]
    # group rays of equal direction so that the chunks of axis-aligned rays are cheap
    order = np.lexsort(np.round(normals, 6).T)
    origins = mesh.triangles_center[keep][order] - normals[order] * 1e-5
    thickness = np.empty(len(keep))
    thickness[order] = first_hit(mesh, origins, -normals[order])
    return thickness


def overhang_area(mesh: trimesh.Trimesh, max_deg: float = MAX_OVERHANG_DEG) -> float:
    """Area (mm^2) of downward faces steeper than max_deg from vertical, bed face excluded."""
    nz = mesh.face_normals[:, 2]
    limit = -math.sin(math.radians(max_deg)) - 1e-3
    on_bed = np.all(np.abs(mesh.triangles[:, :, 2]) < 1e-6, axis=1)
    bad = (nz < limit) & ~on_bed
    return float(mesh.area_faces[bad].sum())


# ---------------------------------------------------------------- solid checks


@pytest.mark.parametrize("key", list(JOBS))
def test_part_is_one_watertight_body(parts, key):
    mesh = parts[key].mesh
    assert mesh.is_watertight
    assert mesh.is_winding_consistent
    assert mesh.is_volume
    assert mesh.body_count == 1
    assert mesh.volume > 0


@pytest.mark.parametrize("key", ["tweezers", "tweezers_variant", "tweezers_wide"])
def test_tweezers_bounding_box(parts, key):
    p = parts[key]
    lo, hi = p.mesh.bounds
    np.testing.assert_allclose(lo, [0, -p["grip_width"] / 2, 0], atol=1e-6)
    np.testing.assert_allclose(hi, [p["body_length"], p["grip_width"] / 2, p["body_height"]],
                               atol=1e-6)


def test_preset_took_effect(parts):
    lo, hi = parts["tweezers_wide"].mesh.bounds
    preset = {"body_length": 80, "grip_width": 26, "body_height": 26}  # from tweezers.json "wide"
    np.testing.assert_allclose(hi - lo, [preset["body_length"], preset["grip_width"],
                                         preset["body_height"]], atol=1e-6)


def tweezers_volume(p: Part) -> float:
    """Volume (mm^3) the parameters predict, from OpenSCAD's polygon areas."""
    n = int(p["facets"])
    L, W, H = p["body_length"], p["grip_width"], p["body_height"]
    rc, rw = p["corner_r"], p["window_r"]
    vol = (L * W - (4 - math.pi) * rc**2) * H
    if p["window_end"] > p["window_start"]:
        ww = W - 2 * p["arm_t"]
        vol -= ((p["window_end"] - p["window_start"]) * ww - (4 - math.pi) * rw**2) * H
    # pockets: frustum floor -> rim; tail channels: trapezoid, the part outside the pocket,
    # integrated over the depth
    d, k = p["pocket_depth"], p["pocket_chamfer"] / p["pocket_depth"]
    rf = (p["fsr_pad_d"] + p["pad_clearance"]) / 2
    a1, a2 = polygon_area(rf, n), polygon_area(rf + p["pocket_chamfer"], n)
    pocket = d / 3 * (a1 + a2 + math.sqrt(a1 * a2))
    hs = (np.arange(400) + 0.5) / 400 * d  # height above the pocket floor
    half = p["tail_w"] / 2 + k * hs
    rho = rf + k * hs
    zs = np.linspace(-1, 1, 801)[None, :] * half[:, None]
    inside = np.sqrt(np.clip(rho[:, None] ** 2 - zs**2, 0, None))
    layer = 2 * half * p["pad_x"] - np.trapezoid(inside, zs, axis=1)
    channel = float(np.mean(layer) * d)
    if rc > 0:
        # rounded rear corners: the face recedes by delta(x) for x < corner_r, so the channel
        # there only removes the layers deeper than delta
        xs = np.linspace(0, rc, 200)
        delta = rc - np.sqrt(np.clip(rc**2 - (rc - xs) ** 2, 0, None))
        per_x = np.array([np.sum(2 * half * (hs < d - dl)) * d / len(hs) for dl in delta])
        full = np.sum(2 * half) * d / len(hs)
        channel -= float(np.trapezoid(full - per_x, xs))
    vol -= 2 * (pocket + channel)
    vol -= polygon_area(p["marker_d"] / 2, n) * p["marker_depth"]
    bore = polygon_area((p["led_flange_d"] + p["led_clearance"]) / 2, n)
    vol -= bore * p["led_seat_depth"] + polygon_area(p["led_lead_hole_d"] / 2, n) * (
        H - p["led_seat_depth"])
    hole = polygon_area(p["mount_hole_d"] / 2, n)
    hexa = 3 * math.sqrt(3) / 2 * (p["nut_af"] / math.sqrt(3)) ** 2
    vol -= 2 * (hole * H + (hexa - hole) * p["nut_depth"])
    return vol


@pytest.mark.parametrize("key", ["tweezers", "tweezers_variant"])
def test_tweezers_volume_matches_parameters(parts, key):
    p = parts[key]
    expected = tweezers_volume(p)
    assert p.mesh.volume == pytest.approx(expected, rel=5e-4, abs=5.0)


def ring_vertices(mesh: trimesh.Trimesh, centre, r: float) -> int:
    """Number of mesh vertices on the horizontal circle of radius r about centre (x, y, z)."""
    v = mesh.vertices - np.asarray(centre, dtype=float)
    on = (np.abs(v[:, 2]) < 1e-4) & (np.abs(np.hypot(v[:, 0], v[:, 1]) - r) < 1e-3)
    return int(np.unique(np.round(np.arctan2(v[on, 1], v[on, 0]), 4)).size)


@pytest.mark.parametrize("key", ["tweezers", "tweezers_variant", "stand", "stand_variant",
                                 "assembly"])
def test_facets_took_effect(parts, key):
    p = parts[key]
    if key.startswith("tweezers"):  # rim of the marker recess on the camera side
        n = ring_vertices(p.mesh, (p["pad_x"], 0, p["body_height"]), p["marker_d"] / 2)
    else:  # top rim of the 1/4" hole in the camera deck
        hole_r = (p["camera_screw_d"] + p["camera_screw_clearance"]) / 2
        n = ring_vertices(p.mesh, (0, 0, p["deck_h"]), hole_r)
    assert n == int(p["facets"])


# ---------------------------------------------------------------- tweezers features


@pytest.mark.parametrize("key", ["tweezers", "tweezers_variant"])
@pytest.mark.parametrize("side", [1, -1])
def test_fsr_pocket_diameter_depth_position(parts, key, side):
    p = parts[key]
    W, H = p["grip_width"], p["body_height"]
    face = W / 2
    depth, zc, xc = p["pocket_depth"], H / 2, p["pad_x"]
    floor_d = p["fsr_pad_d"] + p["pad_clearance"]
    rim_d = floor_d + 2 * p["pocket_chamfer"]
    off = 1.3e-3  # keep scan lines off mesh edges through the exact centre
    start = (xc + off, side * (face + 5), zc + off)
    # vertical scan through the pocket centre (the tail channel runs along x, not z)
    zs, t = scan(p.mesh, start, 2, 0.5, H - 0.5, (0, -side, 0))
    y = side * (face + 5) - side * t  # hit coordinate
    floor = np.abs(np.abs(y) - (face - depth)) < 1e-3
    z0, z1 = extent(zs, floor, zc)
    assert z1 - z0 == pytest.approx(floor_d, abs=0.05)
    assert (z0 + z1) / 2 == pytest.approx(zc, abs=0.03)
    # depth: measured from the face outside the rim
    outside = np.abs(zs - zc) > rim_d / 2 + 0.05
    assert np.allclose(np.abs(y[outside]), face, atol=1e-4)
    assert face - np.abs(y[floor]).mean() == pytest.approx(depth, abs=1e-3)
    assert depth < p["fsr_thickness"]  # the sensor stands proud of the face
    # the sloped rim reaches the face at rim_d
    at_face = np.abs(np.abs(y) - face) < 1e-4
    rim_lo = zs[(zs < zc) & at_face].max()
    rim_hi = zs[(zs > zc) & at_face].min()
    assert rim_hi - rim_lo == pytest.approx(rim_d, abs=0.06)
    # along x: the tip side edge of the floor gives the centre (the rear side opens into the tail)
    xs, t = scan(p.mesh, start, 0, xc, p["body_length"] - 0.5, (0, -side, 0))
    y = side * (face + 5) - side * t
    floor = np.abs(np.abs(y) - (face - depth)) < 1e-3
    _, x1 = extent(xs, floor, xc)
    assert x1 - floor_d / 2 == pytest.approx(xc, abs=0.05)


@pytest.mark.parametrize("key", ["tweezers", "tweezers_variant"])
@pytest.mark.parametrize("side", [1, -1])
def test_tail_channel_runs_to_rear_end(parts, key, side):
    p = parts[key]
    face, H, depth = p["grip_width"] / 2, p["body_height"], p["pocket_depth"]
    for x in (p["pad_x"] / 2, p["corner_r"] + 0.3):
        zs, t = scan(p.mesh, (x, side * (face + 5), H / 2), 2, 0.5, H - 0.5, (0, -side, 0))
        y = np.abs(side * (face + 5) - side * t)
        floor = np.abs(y - (face - depth)) < 1e-3
        z0, z1 = extent(zs, floor, H / 2)
        assert z1 - z0 == pytest.approx(p["tail_w"], abs=0.05)
        assert (z0 + z1) / 2 == pytest.approx(H / 2, abs=0.03)


def down_scan(p: Part, x: float, y: float, axis: int, lo: float, hi: float):
    start = (x, y, p["body_height"] + 5)
    pos, t = scan(p.mesh, start, axis, lo, hi, (0, 0, -1))
    return pos, p["body_height"] + 5 - t  # z of the first surface below (nan: through hole)


@pytest.mark.parametrize("key", ["tweezers", "tweezers_variant"])
def test_marker_recess(parts, key):
    p = parts[key]
    H, xc, d = p["body_height"], p["pad_x"], p["marker_d"]
    span = d / 2 + p["min_wall"]  # the asserts keep this ring free of other features
    for axis, centre in ((1, 0.0), (0, xc)):
        pos, z = down_scan(p, xc + 1.3e-3, 1.3e-3, axis, centre - span, centre + span)
        floor = np.abs(z - (H - p["marker_depth"])) < 1e-4
        a, b = extent(pos, floor, centre)
        assert b - a == pytest.approx(d, abs=0.05)
        assert (a + b) / 2 == pytest.approx(centre, abs=0.03)  # centred between the sensors
        assert np.allclose(z[np.abs(pos - centre) > d / 2 + 0.05], H, atol=1e-4)


@pytest.mark.parametrize("key", ["tweezers", "tweezers_variant"])
def test_led_seat(parts, key):
    p = parts[key]
    H, x = p["body_height"], p["led_x"]
    bore = p["led_flange_d"] + p["led_clearance"]
    lead = p["led_lead_hole_d"]
    assert bore >= 5.0 + p["led_clearance"]  # takes a 5 mm LED
    pos, z = down_scan(p, x, 0.0, 1, -bore, bore)
    through = np.isnan(z)
    a, b = extent(pos, through, 0.0)  # the lead hole goes through to the bottom
    assert b - a == pytest.approx(lead, abs=0.05)
    ledge = np.abs(z - (H - p["led_seat_depth"])) < 1e-4
    a, b = extent(pos, ledge | through, 0.0)
    assert b - a == pytest.approx(bore, abs=0.05)
    assert ledge.sum() > 0
    # along x: centred on led_x
    pos, z = down_scan(p, x, 0.0, 0, x - bore, x + bore)
    a, b = extent(pos, np.isnan(z) | (np.abs(z - (H - p["led_seat_depth"])) < 1e-4), x)
    assert (a + b) / 2 == pytest.approx(x, abs=0.03)


@pytest.mark.parametrize("key", ["tweezers", "tweezers_variant"])
def test_mount_holes_and_nut_traps(parts, key):
    p = parts[key]
    H = p["body_height"]
    for mx in (p["mount_hole_x"], p["mount_hole_x"] + p["mount_hole_spacing"]):
        pos, z = down_scan(p, mx, 0.0, 0, mx - 5, mx + 5)
        a, b = extent(pos, np.isnan(z), mx)
        assert b - a == pytest.approx(p["mount_hole_d"], abs=0.05)
        assert (a + b) / 2 == pytest.approx(mx, abs=0.03)
        trap = np.isnan(z) | (np.abs(z - (H - p["nut_depth"])) < 1e-4)
        a, b = extent(pos, trap, mx)
        assert b - a == pytest.approx(p["nut_af"], abs=0.05)  # across flats along x


@pytest.mark.parametrize("key", ["tweezers", "tweezers_variant"])
def test_window_between_arms(parts, key):
    p = parts[key]
    mid = (p["window_start"] + p["window_end"]) / 2
    pos, z = down_scan(p, mid, 0.0, 0, p["window_start"] - 2, p["window_end"] + 2)
    a, b = extent(pos, np.isnan(z), mid)
    assert (a, b) == (pytest.approx(p["window_start"], abs=0.03),
                      pytest.approx(p["window_end"], abs=0.03))
    assert not np.isnan(z[[0, -1]]).any()  # solid before and after the window
    pos, z = down_scan(p, mid, 0.0, 1, -p["grip_width"] / 2 + 0.1, p["grip_width"] / 2 - 0.1)
    a, b = extent(pos, np.isnan(z), 0.0)
    assert b - a == pytest.approx(p["grip_width"] - 2 * p["arm_t"], abs=0.05)


@pytest.mark.parametrize("key", ["tweezers", "tweezers_variant", "stand", "stand_variant"])
def test_minimum_wall_thickness(parts, key):
    p = parts[key]
    t = wall_thickness(p.mesh)
    assert not np.isnan(t).any(), "a ray from inside the part escaped: mesh not closed"
    assert t.min() >= p["min_wall"] - 1e-3, f"thinnest wall {t.min():.3f} mm"


@pytest.mark.parametrize("key", [k for k in JOBS if k != "assembly"])
def test_no_overhang_in_print_orientation(parts, key):
    mesh = parts[key].mesh
    assert mesh.bounds[0][2] == pytest.approx(0.0, abs=1e-9)  # lies on the bed
    assert overhang_area(mesh) == 0.0
    # and the check does find overhangs: the same part upside down has its top face overhanging
    flipped = mesh.copy()
    flipped.apply_transform(trimesh.transformations.rotation_matrix(math.pi, [1, 0, 0]))
    flipped.apply_translation([0, 0, -flipped.bounds[0][2]])
    assert overhang_area(flipped) > 10.0


# ---------------------------------------------------------------- stand


def stand_pose(p: Part) -> dict[str, float]:
    axis_z = p["deck_h"] + p["lens_axis_height"]
    return {
        "axis_z": axis_z,
        "post_x": p["tool_distance"] + p["body_height"],
        "rear_z": axis_z + p["pad_x"],
    }


@pytest.mark.parametrize("key", ["stand", "stand_variant"])
def test_stand_bounding_box_and_pose(parts, key):
    p = parts[key]
    pose = stand_pose(p)
    lo, hi = p.mesh.bounds
    x1 = pose["post_x"] + p["post_t"] + p["rib_len"]
    np.testing.assert_allclose(lo, [-p["deck_len"] / 2, -p["base_w"] / 2, 0], atol=1e-6)
    np.testing.assert_allclose(hi, [x1, p["base_w"] / 2, pose["rear_z"]], atol=1e-6)
    # the post's front face is where the tool's bottom face rests: a ray along the optical
    # axis from the camera meets it at tool_distance + body_height
    t = first_hit(p.mesh, [[p["deck_len"] / 2 + 1, p["tool_offset_y"], pose["axis_z"]]], (1, 0, 0))
    assert p["deck_len"] / 2 + 1 + t[0] == pytest.approx(pose["post_x"], abs=1e-6)
    # the deck (camera base plane) is at deck_h
    t = first_hit(p.mesh, [[p["deck_len"] / 4, 0, 200]], (0, 0, -1))
    assert 200 - t[0] == pytest.approx(p["deck_h"], abs=1e-6)
    assert p["deck_h"] + p["lens_axis_height"] + p["pad_x"] - p["body_length"] >= (
        p["base_t"] + p["tip_clearance"])


@pytest.mark.parametrize("key", ["stand", "stand_variant"])
def test_camera_screw_hole(parts, key):
    p = parts[key]
    d = p["camera_screw_d"] + p["camera_screw_clearance"]
    assert d >= 6.35
    pos, t = scan(p.mesh, (0, 0, 200), 1, -10, 10, (0, 0, -1))
    a, b = extent(pos, np.isnan(t), 0.0)  # through hole
    assert b - a == pytest.approx(d, abs=0.05)
    assert (a + b) / 2 == pytest.approx(0.0, abs=0.03)
    # head recess from below: rays upwards meet its roof; the plate above is camera_plate_t
    pos, t = scan(p.mesh, (0, 0, -5), 1, -10, 10, (0, 0, 1))
    roof = t - 5
    inside = (np.abs(pos) > d / 2 + 0.1) & (np.abs(pos) < p["camera_screw_head_d"] / 2 - 0.1)
    assert np.all(roof[inside] > 3.0)  # room for the head
    assert roof[inside].max() <= p["deck_h"] - p["camera_plate_t"] + 1e-6
    assert np.nanmax(roof[inside]) == pytest.approx(p["deck_h"] - p["camera_plate_t"], abs=0.3)
    head = ~np.isclose(roof, 0.0, atol=1e-6)
    a, b = extent(pos, head, 0.0)
    assert b - a == pytest.approx(p["camera_screw_head_d"], abs=0.05)


@pytest.mark.parametrize("key", ["stand", "stand_variant"])
def test_post_holes_match_tool_mount(parts, key):
    p = parts[key]
    pose = stand_pose(p)
    x = pose["post_x"] - 5  # in front of the post, rays along +x through the post
    for mx in (p["mount_hole_x"], p["mount_hole_x"] + p["mount_hole_spacing"], p["led_x"]):
        zc = pose["rear_z"] - mx
        hits = ray_distances(p.mesh, np.array([[x, p["tool_offset_y"], zc]]),
                             np.array([[1.0, 0, 0]]))[0]
        assert len(hits) == 0 or hits[0] > 5 + p["post_t"] + 1e-6, f"post not open at z={zc}"
        pos, t = scan(p.mesh, (x, p["tool_offset_y"], zc), 1, p["tool_offset_y"] - 4,
                      p["tool_offset_y"] + 4, (1, 0, 0))
        a, b = extent(pos, np.isnan(t) | (t > 5 + p["post_t"]), p["tool_offset_y"])
        want = p["mount_hole_d"] if mx != p["led_x"] else p["led_lead_hole_d"] + 1
        assert b - a == pytest.approx(want, abs=0.06)
        assert (a + b) / 2 == pytest.approx(p["tool_offset_y"], abs=0.03)


def test_stand_volume_matches_parameters(parts):
    for key in ("stand", "stand_variant"):
        p = parts[key]
        n = int(p["facets"])
        pose = stand_pose(p)
        length = p["deck_len"] / 2 + pose["post_x"] + p["post_t"] + p["rib_len"]
        bw, bt = p["base_w"], p["base_t"]
        vol = length * bw * bt + p["deck_len"] * bw * (p["deck_h"] - bt)
        vol += p["post_t"] * bw * (pose["rear_z"] - bt)
        vol += 2 * p["rib_len"] * (p["rib_h"] - bt) / 2 * p["rib_w"]
        hole_r = (p["camera_screw_d"] + p["camera_screw_clearance"]) / 2
        head_r = p["camera_screw_head_d"] / 2
        cone_h = 1.1 * (head_r - hole_r)
        recess = p["deck_h"] - p["camera_plate_t"]
        a_head, a_hole = polygon_area(head_r, n), polygon_area(hole_r, n)
        vol -= a_head * (recess - cone_h)
        vol -= cone_h / 3 * (a_head + a_hole + math.sqrt(a_head * a_hole))
        vol -= a_hole * p["camera_plate_t"]
        for d in (p["mount_hole_d"], p["mount_hole_d"], p["led_lead_hole_d"] + 1):
            vol -= (0.75 * polygon_area(d / 2, n) + (d / 2) ** 2) * p["post_t"]
        assert p.mesh.volume == pytest.approx(vol, rel=5e-4, abs=5.0), key


def test_assembly_puts_marker_and_led_in_view(parts):
    p = parts["assembly"]
    pose = stand_pose(p)
    off, y0, x0 = 1.3e-3, p["tool_offset_y"], p["tool_distance"] - 50
    # the optical axis meets the marker recess floor at tool_distance + marker_depth
    t = first_hit(p.mesh, [[x0, y0 + off, pose["axis_z"] + off]], (1, 0, 0))[0]
    assert x0 + t == pytest.approx(p["tool_distance"] + p["marker_depth"], abs=1e-6)
    # beside the marker: the tool's camera-side face at tool_distance
    t = first_hit(p.mesh, [[x0, y0 + p["marker_d"] / 2 + 0.5, pose["axis_z"]]], (1, 0, 0))[0]
    assert x0 + t == pytest.approx(p["tool_distance"], abs=1e-6)
    # LED seat: its ledge faces the camera; the leads' way is open through tool and post
    z_led = pose["rear_z"] - p["led_x"]
    r_ledge = (p["led_lead_hole_d"] / 2 + (p["led_flange_d"] + p["led_clearance"]) / 2) / 2
    t = first_hit(p.mesh, [[x0, y0 + r_ledge, z_led + off]], (1, 0, 0))[0]
    assert x0 + t == pytest.approx(p["tool_distance"] + p["led_seat_depth"], abs=1e-6)
    hits = ray_distances(p.mesh, np.array([[x0, y0 + off, z_led + off]]), np.array([[1.0, 0, 0]]))
    assert len(hits[0]) == 0, "LED lead passage blocked"
    # line of sight from the lens (on the axis, 100 mm behind the tool) to the LED seat
    eye = np.array([p["tool_distance"] - 100, 0.0, pose["axis_z"]])
    target = np.array([p["tool_distance"] + 0.5, y0 + r_ledge, z_led])
    ray = (target - eye) / np.linalg.norm(target - eye)
    hit = eye + first_hit(p.mesh, [eye], ray)[0] * ray
    assert hit[0] > p["tool_distance"] + 0.4  # nothing in front of the tool's face: seen
    assert np.hypot(hit[1] - y0, hit[2] - z_led) < (p["led_flange_d"] + p["led_clearance"]) / 2
    # the M3 screws pass straight through post and tool
    for mx in (p["mount_hole_x"], p["mount_hole_x"] + p["mount_hole_spacing"]):
        hits = ray_distances(p.mesh, np.array([[x0, y0 + off, pose["rear_z"] - mx + off]]),
                             np.array([[1.0, 0, 0]]))
        assert len(hits[0]) == 0, f"mount hole at x={mx} not aligned with the post"
    # the tool's tip clears the base, the tool's bottom face rests on the post
    lo, hi = p.mesh.bounds
    assert hi[2] == pytest.approx(pose["rear_z"], abs=1e-6)
    tip_z = pose["rear_z"] - p["body_length"]
    t = first_hit(p.mesh, [[p["tool_distance"] + 1, y0, tip_z - 0.1]], (0, 0, -1))[0]
    assert tip_z - 0.1 - t == pytest.approx(p["base_t"], abs=1e-6)
    assert tip_z - p["base_t"] >= p["tip_clearance"]


# ---------------------------------------------------------------- invalid parameters

INVALID = [
    ("tweezers.scad", {"pocket_depth": 0.5}, "pocket_depth must be"),
    ("tweezers.scad", {"pocket_depth": 0.44, "fsr_thickness": 0.42}, "pocket_depth must be"),
    ("tweezers.scad", {"pocket_chamfer": 0.2}, "pocket_chamfer must be"),
    ("tweezers.scad", {"body_height": 19}, "body_height must be"),
    ("tweezers.scad", {"marker_d": 18}, "marker_d must be"),
    ("tweezers.scad", {"led_x": 74}, "led_x must keep"),
    ("tweezers.scad", {"led_x": 60}, "LED seat and marker recess overlap"),
    ("tweezers.scad", {"window_end": 50}, "window_end must"),
    ("tweezers.scad", {"mount_hole_x": 3}, "mount_hole_x must"),
    ("tweezers.scad", {"min_wall": 2.5}, "must"),
    ("tweezers.scad", {"facets": 36}, "facets must be"),
    ("tweezers.scad", {"tail_w": 18}, "tail_w must be"),
    ("stand.scad", {"tool_distance": 400}, "does not fit the bed"),
    ("stand.scad", {"lens_axis_height": 10}, "tool tip must clear the base"),
    ("stand.scad", {"camera_screw_clearance": -0.1}, "camera_screw_clearance must be"),
    ("stand.scad", {"tool_offset_y": 20}, "tool_offset_y must"),
    ("stand.scad", {"deck_h": 8}, "deck_h must"),
    ("stand.scad", {"tip_clearance": 30}, "tool tip must clear the base"),
    ("stand.scad", {"bed_size": "[200, 200]"}, "does not fit the bed"),
    ("stand.scad", {"pocket_depth": 0.5}, "pocket_depth must be"),  # tool rules apply too
]


@pytest.fixture(scope="module")
def invalid_runs(tmp_path_factory):
    out = tmp_path_factory.mktemp("cad-invalid")
    with ThreadPoolExecutor(max_workers=4) as pool:
        futures = [pool.submit(run_openscad, scad, out / f"bad{i}.stl", values)
                   for i, (scad, values, _) in enumerate(INVALID)]
        return [(f.result(), out / f"bad{i}.stl") for i, f in enumerate(futures)]


@pytest.mark.parametrize("case", range(len(INVALID)), ids=[
    f"{s.split('.')[0]}-{'-'.join(f'{k}={v}' for k, v in d.items())}" for s, d, _ in INVALID])
def test_invalid_parameters_rejected(invalid_runs, case):
    proc, out = invalid_runs[case]
    message = INVALID[case][2]
    assert proc.returncode != 0
    assert "Assertion" in proc.stderr and message in proc.stderr, proc.stderr
    assert not out.exists() or out.stat().st_size == 0


def test_misspelled_parameter_refused(tmp_path):
    with pytest.raises(ValueError, match="grip_widht"):
        run_openscad("tweezers.scad", tmp_path / "x.stl", {"grip_widht": 30})


def test_presets_name_real_parameters_and_default_matches_file():
    params = scad_parameters(CAD_DIR / "tweezers.scad")
    sets = json.loads((CAD_DIR / "tweezers.json").read_text())["parameterSets"]
    assert {"default", "wide", "tight_fit", "draft"} <= set(sets)
    for name, values in sets.items():
        unknown = sorted(set(values) - set(params))
        assert not unknown, f"preset {name} sets unknown parameters {unknown}"
    for key, value in sets["default"].items():
        assert float(value) == params[key], f"default preset {key}={value}, file {params[key]}"


def test_every_variant_value_differs_from_default():
    for scad, variant in (("tweezers.scad", TWEEZERS_VARIANT), ("stand.scad", STAND_VARIANT)):
        defaults = scad_parameters(CAD_DIR / scad)
        same = [k for k, v in variant.items() if defaults[k] == v]
        assert not same, f"{scad}: variant leaves {same} at the default"
