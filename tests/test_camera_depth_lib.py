"""Tests for stages/io/_calibration.py and stages/geometry/_depth.py (fast, CPU only).

Benchmark (2-core dev machine, numpy f64): ``cylinder_depth`` at 640x480 with the cylinder
covering the whole frame (no culling possible) takes about 4-5 ms; a typical forearm view is
faster because only its projected bounding box is cast.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from stages.common.camera import CameraError, k_from_fov, scale_intrinsics
from stages.common.proxy import DepthError, cylinder_depth, cylinder_grazes, cylinder_hits
from stages.geometry._depth import DepthFile, TransformersDepth
from stages.io._calibration import read_camera_file, read_opencv_dat, undistorter

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
R_ = 0.04
ZR = (-0.25, 0.06)


# --------------------------------------------------------------------------- camera

def test_k_from_fov():
    K = k_from_fov(640, 480, 90.0)
    np.testing.assert_allclose(K, [[320, 0, 319.5], [0, 320, 239.5], [0, 0, 1]], atol=1e-9)
    K = k_from_fov(100, 50)
    assert K[0, 0] == pytest.approx(50 / math.tan(math.radians(30)))
    assert K.dtype == np.float64
    with pytest.raises(CameraError, match="fov_deg"):
        k_from_fov(100, 50, 180)


@pytest.mark.parametrize("ext", [".yaml", ".json"])
@pytest.mark.parametrize("form", ["scalars", "K"])
def test_read_camera_file_roundtrip(tmp_path, ext, form):
    K = np.array([[901.5, 0.0, 355.25], [0.0, 899.0, 350.75], [0.0, 0.0, 1.0]])
    dist = [-0.02, 1.4, -0.001, -0.004, -6.0]
    data = ({"fx": 901.5, "fy": 899.0, "cx": 355.25, "cy": 350.75} if form == "scalars"
            else {"K": K.tolist()})
    data.update({"dist" if form == "K" else "distortion": dist, "width": 720, "height": 720})
    p = tmp_path / f"cam{ext}"
    p.write_text(json.dumps(data) if ext == ".json" else yaml.safe_dump(data))
    cam = read_camera_file(p)
    np.testing.assert_array_equal(cam["K"], K)
    np.testing.assert_array_equal(cam["dist"], dist)
    assert cam["size"] == (720, 720) and cam["K"].dtype == np.float64
    p.write_text(json.dumps({"K": K.tolist()}))
    p = p.rename(tmp_path / "plain.json")
    assert read_camera_file(p)["dist"] is None and read_camera_file(p)["size"] is None


@pytest.mark.parametrize("data,match", [
    ({"fx": 1, "fy": 1, "cx": 0, "cy": 0, "focal": 3}, "unknown key 'focal'.*valid keys"),
    ({"fx": -5, "fy": 1, "cx": 0, "cy": 0}, "fx and fy must be > 0"),
    ({"fx": 1, "fy": 1, "cx": 0}, "missing key 'cy'"),
    ({"fx": "a", "fy": 1, "cx": 0, "cy": 0}, "'fx' must be a number"),
    ({"K": [[1, 0, 0], [0, 1, 0], [0, 1, 1]]}, r"\[0, 0, 1\]"),
    ({"K": [[1, 0, 0], [0, 1, 0]]}, "3x3"),
    ({"K": [[1, 0, 0], [0, float("nan"), 0], [0, 0, 1]]}, "finite"),
    ({"fx": 1, "fy": 1, "cx": 0, "cy": 0, "dist": [0.1, 0.2, 0.3]}, "4, 5, 8, 12 or 14"),
    ({"fx": 1, "fy": 1, "cx": 0, "cy": 0, "width": 10}, "both 'width' and 'height'"),
])
def test_read_camera_file_errors(tmp_path, data, match):
    p = tmp_path / "cam.yaml"
    p.write_text(yaml.safe_dump(data))
    with pytest.raises(CameraError, match=match) as e:
        read_camera_file(p)
    assert "\n" not in str(e.value) and "cam.yaml" in str(e.value)


def test_read_camera_file_bad_files(tmp_path):
    with pytest.raises(CameraError, match="not found"):
        read_camera_file(tmp_path / "nope.yaml")
    (tmp_path / "c.txt").write_text("fx: 1")
    with pytest.raises(CameraError, match="unknown camera file type"):
        read_camera_file(tmp_path / "c.txt")
    (tmp_path / "c.json").write_text("{fx: 1")
    with pytest.raises(CameraError, match="invalid JSON"):
        read_camera_file(tmp_path / "c.json")
    (tmp_path / "c.yaml").write_text("- 1\n- 2\n")
    with pytest.raises(CameraError, match="expected a mapping"):
        read_camera_file(tmp_path / "c.yaml")


def test_read_opencv_dat_shared():
    p = DATA / "calibration" / "c1.dat"
    if not p.is_file():
        pytest.skip(f"shared calibration data not present at {p}")
    cam = read_opencv_dat(p)
    assert cam["K"][0, 0] == pytest.approx(924.2268, abs=1e-3)
    assert cam["K"][1, 2] == pytest.approx(359.2082, abs=1e-3)
    assert cam["dist"].shape == (5,) and cam["size"] is None
    np.testing.assert_array_equal(read_camera_file(p)["K"], cam["K"])


def test_read_opencv_dat_truncated(tmp_path):
    good = ("intrinsic:\n900 0 350\n0 900 351\n0 0 1\n"
            "distortion:\n-0.02 1.4 -0.001 -0.004 -6.0\n")
    p = tmp_path / "c.dat"
    p.write_text(good)
    assert read_opencv_dat(p)["K"][0, 0] == 900
    for text, match in [("intrinsic:\n900 0 350\n0 900 351\n", "truncated.*'intrinsic:'"),
                        ("intrinsic:\n900 0 350\n0 900 351\n0 0 1\n", "no 'distortion:'"),
                        (good.rsplit("\n", 2)[0] + "\n", "truncated.*'distortion:'"),
                        ("intrinsic:\n900 0 350\n0 900\n0 0 1\ndistortion:\n0 0 0 0 0\n",
                         "need 3 numbers"),
                        ("", "no 'intrinsic:'")]:
        p.write_text(text)
        with pytest.raises(CameraError, match=match):
            read_opencv_dat(p)


def test_scale_intrinsics():
    K = np.array([[924.2, 0.0, 351.05], [0.0, 923.4, 359.2], [0.0, 0.0, 1.0]])
    K2 = scale_intrinsics(K, (720, 720), (640, 480))
    X = np.array([[0.05, -0.03, 0.6], [-0.1, 0.08, 0.9], [0.0, 0.0, 1.0]])
    p = (X / X[:, 2:]) @ K.T
    p2 = (X / X[:, 2:]) @ K2.T
    s = np.array([640 / 720, 480 / 720])
    np.testing.assert_allclose(p2[:, :2], (p[:, :2] + 0.5) * s - 0.5, atol=1e-9)
    # the image centre stays the image centre
    Kc = scale_intrinsics(k_from_fov(720, 720), (720, 720), (640, 640))
    np.testing.assert_allclose(Kc[:2, 2], [319.5, 319.5])


def test_undistorter_moves_points_to_pinhole_positions():
    W, H = 320, 240
    K = k_from_fov(W, H, 70.0)
    dist = np.array([-0.25, 0.08, 0.001, -0.0015, -0.01])
    ideal = np.array([[x, y] for x in (30.0, 95.3, 160.0, 230.7, 290.0)
                      for y in (25.0, 80.5, 120.0, 170.2, 215.0)])
    rays = np.c_[(ideal - K[:2, 2]) / np.diag(K)[:2], np.ones(len(ideal))]
    distorted, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), K, dist)
    distorted = distorted.reshape(-1, 2)
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    img = np.zeros((H, W))
    for x, y in distorted:
        img += np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * 1.5 ** 2))
    frame = np.repeat(np.clip(img * 250, 0, 255).astype(np.uint8)[..., None], 3, axis=2)
    out = undistorter(K, dist, (W, H))(frame)
    assert out.shape == frame.shape and out.dtype == np.uint8
    g = out[..., 1].astype(np.float64)
    for x, y in ideal:
        x0, y0 = int(round(x)), int(round(y))
        win = g[y0 - 6: y0 + 7, x0 - 6: x0 + 7]
        wy, wx = np.mgrid[y0 - 6: y0 + 7, x0 - 6: x0 + 7]
        m = win.sum()
        assert m > 0
        assert abs((win * wx).sum() / m - x) < 0.5 and abs((win * wy).sum() / m - y) < 0.5
    same = undistorter(K, None, (W, H))(frame)
    np.testing.assert_array_equal(same, frame)
    with pytest.raises(CameraError, match="320x240"):
        undistorter(K, dist, (W, H))(frame[:100])


# --------------------------------------------------------------------------- cylinder

def _pose(rvec, tvec):
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64))[0]
    T[:3, 3] = tvec
    return T


def _pose_with_camera_at(rvec, o_obj):
    """Pose whose camera centre sits at object-frame point o_obj."""
    T = _pose(rvec, [0, 0, 0])
    T[:3, 3] = -T[:3, :3] @ np.asarray(o_obj, dtype=np.float64)
    return T


def _ref_depth(K, pose, r, zr, u, v):
    """Brute force: all quadratic roots and both caps, nearest positive; None if no hit."""
    R, t = pose[:3, :3], pose[:3, 3]
    dc = np.linalg.solve(K, [u, v, 1.0])
    o, d = R.T @ (-t), R.T @ dc
    cands = []
    a = d[0] ** 2 + d[1] ** 2
    b = 2 * (o[0] * d[0] + o[1] * d[1])
    c = o[0] ** 2 + o[1] ** 2 - r * r
    if a > 0 and b * b - 4 * a * c >= 0:
        for sgn in (-1, 1):
            tt = (-b + sgn * math.sqrt(b * b - 4 * a * c)) / (2 * a)
            if zr[0] <= o[2] + tt * d[2] <= zr[1]:
                cands.append(tt)
    for zc in zr:
        if d[2] != 0:
            tt = (zc - o[2]) / d[2]
            p = o + tt * d
            if p[0] ** 2 + p[1] ** 2 <= r * r:
                cands.append(tt)
    cands = [tt for tt in cands if tt > 0]
    return (R @ (o + min(cands) * d) + t)[2] if cands else None


SCENES = {
    "outside": _pose([0.3, -1.2, 0.5], [0.03, -0.02, 0.45]),
    "near_cap": _pose([0.5, 0.4, 0.2], [0.0, 0.01, 0.3]),
    "inside": _pose_with_camera_at([0.3, 1.0, -0.2], [0.01, -0.005, -0.1]),
    "beside_in_slab": _pose_with_camera_at([1.4, 0.2, 0.1], [0.0, -0.15, -0.05]),
    "inside_tube_beyond_cap": _pose_with_camera_at([0.1, 0.15, 0.0], [0.005, 0.0, -0.45]),
    "behind": _pose([0.3, -1.2, 0.5], [0.0, 0.0, -0.5]),
}


@pytest.mark.parametrize("scene", sorted(SCENES))
def test_cylinder_depth_matches_brute_force(scene):
    W, H = 160, 120
    K = k_from_fov(W, H, 70.0)
    pose = SCENES[scene]
    D = cylinder_depth(K, pose, R_, ZR, H, W, far=5.0)
    assert D.shape == (H, W) and D.dtype == np.float32
    hits = 0
    for v in range(0, H, 4):
        for u in range(1, W, 4):
            ref = _ref_depth(K, pose, R_, ZR, u, v)
            if ref is None or ref >= 5.0:
                assert D[v, u] == 5.0, (u, v)
            else:
                hits += 1
                assert abs(D[v, u] - ref) < 1e-6, (u, v, D[v, u], ref)
    if scene == "behind":
        assert hits == 0 and np.all(D == 5.0)
    else:
        assert hits > 20
    pts = np.array([[u, v] for v in range(0, H, 3) for u in range(0, W, 5)], dtype=np.float64)
    z = cylinder_hits(K, pose, R_, ZR, pts)
    ref = D[pts[:, 1].astype(int), pts[:, 0].astype(int)]
    miss = ref == 5.0
    assert np.all(np.isnan(z[miss]) | (z[miss] >= 5.0))
    np.testing.assert_allclose(z[~miss], ref[~miss], rtol=1e-6)


def test_cylinder_grazes_give_the_silhouette_of_a_wider_arm():
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    pose = np.eye(4)
    pose[:3, :3] = [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]      # object z -> camera x: axis across
    pose[:3, 3] = [0.0, 0.0, 0.5]
    ys = np.arange(150.0, 331.0)
    pts = np.stack([np.full_like(ys, 320.0), ys], 1)        # a column across the arm
    hit = cylinder_hits(K, pose, R_, ZR, pts)
    graze = cylinder_grazes(K, pose, R_, ZR, pts, grow=0.3)
    # each ray's closest approach to the axis (the camera's x axis at z = 0.5)
    Y = (ys - 240.0) / 500.0                                 # ray direction (0, Y, 1)
    t = 0.5 / (1.0 + Y * Y)
    dist = np.hypot(t * Y, t - 0.5)
    wider = np.isnan(hit) & (dist <= 1.3 * R_)
    assert wider.sum() > 10 and np.isfinite(hit).sum() > 10
    np.testing.assert_allclose(graze[wider], t[wider], rtol=1e-9)
    assert np.all(np.isnan(graze[dist > 1.3 * R_ + 1e-9]))
    assert np.all(graze[np.isfinite(hit)] >= hit[np.isfinite(hit)] - 1e-12)   # behind the front
    assert np.isnan(cylinder_grazes(K, pose, R_, ZR, [[320.0, 0.0]], grow=0.3)[0])
    assert np.isnan(cylinder_grazes(K, pose, R_, ZR, pts[:1], grow=0.0)[0])    # far off: none
    with pytest.raises(DepthError, match="grow"):
        cylinder_grazes(K, pose, R_, ZR, pts, grow=-1.0)


def test_cylinder_caps_when_looking_down_the_axis():
    K = k_from_fov(640, 480, 60.0)
    D = cylinder_depth(K, _pose([0, 0, 0], [0.0, 0.0, 1.0]), R_, ZR, 480, 640)
    assert D[240, 320] == pytest.approx(0.75, abs=1e-6)
    disc = np.abs(D - 0.75) < 1e-6
    expect = math.pi * (K[0, 0] * R_ / 0.75) ** 2
    assert abs(disc.sum() - expect) < 0.02 * expect
    assert np.all(D[~disc] == 10.0)


def test_cylinder_front_point_and_background():
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    pose = np.eye(4)
    pose[:3, :3] = [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]      # object z -> camera x
    pose[:3, 3] = [0.0, 0.0, 0.5]
    D = cylinder_depth(K, pose, R_, ZR, 480, 640, far=7.0)
    assert D[240, 320] == pytest.approx(0.5 - R_, abs=1e-6)
    assert cylinder_hits(K, pose, R_, ZR, [[320.0, 240.0]])[0] == pytest.approx(0.5 - R_,
                                                                               abs=1e-12)
    assert D[0, 0] == 7.0 and D[479, 320] == 7.0
    assert np.isnan(cylinder_hits(K, pose, R_, ZR, [[320.0, 0.0]])[0])
    assert np.nanmin(D) == pytest.approx(0.5 - R_, abs=1e-6)
    Dinf = cylinder_depth(K, pose, R_, ZR, 480, 640, far=np.inf)
    np.testing.assert_array_equal(np.where(np.isinf(Dinf), 7.0, Dinf), D)
    with pytest.raises(DepthError, match="far"):
        cylinder_depth(K, pose, R_, ZR, 480, 640, far=-1.0)


def test_cylinder_box_equals_crop():
    K = k_from_fov(320, 240, 60.0)
    pose = _pose([0.3, -1.2, 0.5], [0.03, -0.02, 0.45])
    full = cylinder_depth(K, pose, R_, ZR, 240, 320)
    box = (100, 50, 210, 190)
    part = cylinder_depth(K, pose, R_, ZR, 240, 320, box=box)
    np.testing.assert_array_equal(part[50:190, 100:210], full[50:190, 100:210])
    mask = np.ones_like(part, bool)
    mask[50:190, 100:210] = False
    assert np.all(part[mask] == 10.0) and np.any(full[mask] < 10.0)
    assert np.all(cylinder_depth(K, pose, R_, ZR, 240, 320, box=(5, 5, 5, 9)) == 10.0)


def test_cylinder_bad_inputs():
    K = k_from_fov(32, 24)
    with pytest.raises(DepthError, match="radius"):
        cylinder_depth(K, np.eye(4), -1, ZR, 24, 32)
    with pytest.raises(DepthError, match="z_range"):
        cylinder_depth(K, np.eye(4), R_, (0.1, 0.0), 24, 32)
    with pytest.raises(DepthError, match="pose"):
        cylinder_depth(K, np.eye(4) * 2, R_, ZR, 24, 32)
    with pytest.raises(DepthError, match=r"\(P, 2\)"):
        cylinder_hits(K, np.eye(4), R_, ZR, np.zeros((3, 3)))


# --------------------------------------------------------------------------- depth files

def _stack(T=4, H=6, W=8, seed=0):
    d = np.random.default_rng(seed).uniform(0.3, 2.0, (T, H, W)).astype(np.float32)
    d[0, 0, 0], d[1, 1, 1], d[2, 2, 2] = 0.0, np.nan, np.inf
    return d


def _check_invalid(x):
    assert np.isnan(x[0, 0, 0]) and np.isnan(x[1, 1, 1]) and np.isnan(x[2, 2, 2])


def test_depthfile_npy_npz(tmp_path):
    d = _stack()
    np.save(tmp_path / "d.npy", d)
    f = DepthFile(tmp_path / "d.npy")
    assert f.frames == 4 and f.size == (8, 6) and not f.static
    x = f.read([0, 1, 2, 3])
    assert x.dtype == np.float32 and x.shape == (4, 6, 8)
    _check_invalid(x)
    ok = np.isfinite(d) & (d > 0)
    np.testing.assert_array_equal(x[ok], d[ok])
    np.testing.assert_array_equal(f.read([3, 1]), x[[3, 1]])
    with pytest.raises(DepthError, match="has 4 frames, frame 57 requested"):
        f.read([1, 57])
    mm = np.round(d[3] * 1000).astype(np.uint16)
    np.save(tmp_path / "mm.npy", mm)
    g = DepthFile(tmp_path / "mm.npy", units="mm")
    assert g.static and g.frames == 1
    y = g.read([0, 7, 99])
    assert y.shape == (3, 6, 8)
    np.testing.assert_allclose(y[2], mm / 1000.0, rtol=1e-6)
    np.savez(tmp_path / "a.npz", depth=d, other=np.zeros(3))
    np.savez(tmp_path / "b.npz", something=d)
    np.savez(tmp_path / "c.npz", x=d, y=d)
    np.testing.assert_array_equal(DepthFile(tmp_path / "a.npz").read([2]), x[[2]])
    np.testing.assert_array_equal(DepthFile(tmp_path / "b.npz").read([1]), x[[1]])
    with pytest.raises(DepthError, match="'depth'"):
        DepthFile(tmp_path / "c.npz")


def test_depthfile_zarr(tmp_path):
    zarr = pytest.importorskip("zarr")
    d = _stack()
    g = zarr.open_group(str(tmp_path / "g.zarr"), mode="w")
    g.create_array("depth", data=d, chunks=(1, 6, 8))
    f = DepthFile(tmp_path / "g.zarr")
    assert f.frames == 4 and f.size == (8, 6)
    x = f.read([2, 0])
    _check_invalid(f.read([0, 1, 2]))
    np.testing.assert_array_equal(x[0][np.isfinite(x[0])], d[2][np.isfinite(x[0])])
    zarr.create_array(store=str(tmp_path / "a.zarr"), data=d * 1000)
    y = DepthFile(tmp_path / "a.zarr", units="mm").read([3])
    np.testing.assert_allclose(y[0], d[3], rtol=1e-6)
    h = zarr.open_group(str(tmp_path / "h.zarr"), mode="w")
    h.create_array("rgb", data=d)
    with pytest.raises(DepthError, match="needs an array 'depth'"):
        DepthFile(tmp_path / "h.zarr")


def test_depthfile_png(tmp_path):
    mm = np.random.default_rng(1).integers(300, 3000, (3, 6, 8)).astype(np.uint16)
    mm[1, 2, 3] = 0
    folder = tmp_path / "seq"
    folder.mkdir()
    for i, m in enumerate(mm):
        assert cv2.imwrite(str(folder / f"{i:04d}.png"), m)
    f = DepthFile(folder)
    assert f.frames == 3 and f.size == (8, 6)
    x = f.read([0, 1, 2])
    assert np.isnan(x[1, 2, 3])
    ok = mm > 0
    np.testing.assert_allclose(x[ok], mm[ok] / 1000.0, rtol=1e-6)
    with pytest.raises(DepthError, match="has 3 frames, frame 3 requested"):
        f.read([3])
    one = DepthFile(folder / "0002.png", units="mm")
    assert one.frames == 1 and one.static
    y = one.read([0, 40])
    np.testing.assert_array_equal(y[1], x[2])
    big = one.read([5], size=(16, 12))
    assert big.shape == (1, 12, 16)
    np.testing.assert_array_equal(big[0], np.repeat(np.repeat(x[2], 2, 0), 2, 1))
    small = one.read([0], size=(5, 3))
    assert set(np.unique(small)) <= set(np.unique(x[2]))
    cv2.imwrite(str(tmp_path / "u8.png"), (mm[0] // 20).astype(np.uint8))
    with pytest.raises(DepthError, match="16-bit"):
        DepthFile(tmp_path / "u8.png")


def test_depthfile_errors(tmp_path):
    with pytest.raises(DepthError, match="not found"):
        DepthFile(tmp_path / "missing.npy")
    (tmp_path / "d.exr").write_bytes(b"x")
    with pytest.raises(DepthError, match="unknown depth file type"):
        DepthFile(tmp_path / "d.exr")
    np.save(tmp_path / "four.npy", np.zeros((1, 2, 3, 4)))
    with pytest.raises(DepthError, match=r"\(T, H, W\) or \(H, W\)"):
        DepthFile(tmp_path / "four.npy")
    np.save(tmp_path / "ok.npy", np.ones((2, 3, 4)))
    with pytest.raises(DepthError, match="units"):
        DepthFile(tmp_path / "ok.npy", units="cm")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DepthError, match="no .png"):
        DepthFile(tmp_path / "empty")


# --------------------------------------------------------------------------- transformers

def _tiny_depth_anything(folder: Path, metric: bool) -> Path:
    tr = pytest.importorskip("transformers")
    backbone = tr.Dinov2Config(hidden_size=32, num_hidden_layers=2, num_attention_heads=2,
                               intermediate_size=64, patch_size=14, image_size=56,
                               out_features=["stage1", "stage2"], reshape_hidden_states=False)
    kw = {"depth_estimation_type": "metric", "max_depth": 20} if metric else {}
    cfg = tr.DepthAnythingConfig(backbone_config=backbone, reassemble_hidden_size=32,
                                 patch_size=14, neck_hidden_sizes=[8, 16],
                                 reassemble_factors=[2, 1], fusion_hidden_size=16,
                                 head_hidden_size=8, **kw)
    import torch

    torch.manual_seed(0)
    tr.DepthAnythingForDepthEstimation(cfg).save_pretrained(folder)
    proc_cls = getattr(tr, "DPTImageProcessorPil", None) or tr.DPTImageProcessor
    proc_cls(size={"height": 56, "width": 56}, keep_aspect_ratio=False,
             ensure_multiple_of=14).save_pretrained(folder)
    return folder


@pytest.fixture(scope="module")
def tiny_models(tmp_path_factory):
    base = tmp_path_factory.mktemp("hf")
    return (_tiny_depth_anything(base / "relative", metric=False),
            _tiny_depth_anything(base / "metric", metric=True))


def test_transformers_depth_predict(tiny_models):
    rel, met = tiny_models
    frames = np.random.default_rng(0).integers(0, 256, (3, 40, 60, 3)).astype(np.uint8)
    m = TransformersDepth(rel, batch_size=2)
    assert m.output == "disparity"
    d = m.predict(frames)
    assert d.shape == (3, 40, 60) and d.dtype == np.float32 and np.all(np.isfinite(d))
    assert d.min() >= 1.0 - 1e-5
    mm = TransformersDepth(met)
    assert mm.output == "depth"
    d2 = mm.predict(frames[:1])
    assert d2.shape == (1, 40, 60) and np.all(np.isfinite(d2))
    assert 0.0 <= d2.min() and d2.max() <= 20.0
    assert TransformersDepth(met, output="disparity").output == "disparity"
    with pytest.raises(DepthError, match=r"\(n, H, W, 3\)"):
        m.predict(frames[0])


def test_transformers_depth_errors(tmp_path, monkeypatch):
    with pytest.raises(DepthError, match="not found"):
        TransformersDepth(tmp_path / "nothing")
    with pytest.raises(DepthError, match="no config.json"):
        TransformersDepth(tmp_path)
    (tmp_path / "config.json").write_text(json.dumps({"model_type": "depth_anything"}))
    with pytest.raises(DepthError, match="output must be"):
        TransformersDepth(tmp_path, output="inverse")
    (tmp_path / "config.json").write_text(json.dumps({"model_type": "mystery"}))
    with pytest.raises(DepthError, match="output='depth'"):
        TransformersDepth(tmp_path)
    monkeypatch.setitem(sys.modules, "transformers", None)
    with pytest.raises(DepthError, match=r"pip install 'wristflow\[depth\]'"):
        TransformersDepth(tmp_path, output="depth")
