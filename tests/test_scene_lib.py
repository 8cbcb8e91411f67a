"""Tests of the procedural demo scene (stages/demo/_scene.py) against its exact ground truth."""
import hashlib
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from stages.demo import _scene as S

ROOT = Path(__file__).resolve().parents[1]
SMALL = S.SceneParams(frames=8, width=160, height=120, seed=0)
MID = S.SceneParams(frames=8, width=320, height=240, seed=1)
FULL = S.SceneParams(seed=0)


@pytest.fixture(scope="module")
def small():
    return S.render(SMALL, 0, 6)


@pytest.fixture(scope="module")
def mid():
    return S.render(MID, 0, 3)


def _points(depth, K):
    """f64[H,W,3] camera-frame points from z-depth."""
    H, W = depth.shape
    v, u = np.mgrid[0:H, 0:W].astype(float)
    z = depth.astype(float)
    return np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1)


def _angle_deg(a, b):
    c = np.sum(a * b, -1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1))
    return np.degrees(np.arccos(np.clip(c, -1, 1)))


def test_shapes_and_dtypes(small):
    n, H, W = 6, SMALL.height, SMALL.width
    expect = {"frames": ((n, H, W, 3), np.uint8), "depth": ((n, H, W), np.float32),
              "normals": ((n, H, W, 3), np.float32), "skin": ((n, H, W), np.uint8),
              "arm_pose": ((n, 4, 4), np.float64), "bracelet_pose": ((n, 4, 4), np.float64),
              "shading": ((n, H, W), np.float32)}
    for k, (shape, dt) in expect.items():
        assert small[k].shape == shape and small[k].dtype == dt, k
    assert np.isfinite(small["depth"]).all() and (small["depth"] > 0.1).all()
    assert np.allclose(np.linalg.norm(small["normals"], axis=-1), 1.0, atol=1e-4)
    K = S.intrinsics(SMALL)
    rays = _points(np.ones((H, W)), K)
    assert (np.sum(small["normals"] * rays, -1) < 0).all()          # facing the camera
    assert set(np.unique(small["skin"])) == {0, 1} and 0.05 < small["skin"].mean() < 0.5
    assert small["frames"].std() > 10 and np.isfinite(small["shading"]).all()
    assert K.shape == (3, 3) and K[0, 0] == K[1, 1]
    assert np.isclose(2 * np.degrees(np.arctan(W / 2 / K[0, 0])), SMALL.fov_deg)
    lt = S.light(SMALL)
    assert np.isclose(np.linalg.norm(lt["direction"]), 1) and lt["direction"][2] > 0.3
    assert lt["direction_cam"].shape == (SMALL.frames, 3)
    R = S.arm_poses(SMALL)[:, :3, :3]
    assert np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-9)


def test_chunk_independence_and_determinism(small):
    part = S.render(SMALL, 2, 4)
    for k, v in part.items():
        assert np.array_equal(v, small[k][2:4]), k


def test_deterministic_across_processes(small):
    code = ("import hashlib; from stages.demo import _scene as S; "
            "r = S.render(S.SceneParams(frames=8, width=160, height=120, seed=0), 3, 4); "
            "print(hashlib.sha256(r['frames'].tobytes() + r['depth'].tobytes()).hexdigest())")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         check=True, env={"PYTHONHASHSEED": "123", "PATH": ""}).stdout.strip()
    mine = hashlib.sha256(small["frames"][3].tobytes() + small["depth"][3].tobytes()).hexdigest()
    assert out == mine


def test_seed_changes_texture_and_motion(small):
    b = S.render(S.SceneParams(frames=8, width=160, height=120, seed=1), 0, 1)
    assert np.abs(small["frames"][0].astype(int) - b["frames"][0]).mean() > 5
    assert not np.allclose(small["arm_pose"][0], b["arm_pose"][0])


def test_wrist_surface_points_project_onto_skin(mid):
    K = S.intrinsics(MID)
    zb, rad = S.bracelet_offset()[2, 3], S.wrist_radius()
    th = np.linspace(0, 2 * np.pi, 720, endpoint=False)
    drdz = (S.arm_radius_at(zb + 1e-4) - S.arm_radius_at(zb - 1e-4)) / 2e-4
    Pl = np.stack([rad * np.cos(th), rad * np.sin(th), np.full_like(th, zb)], 1)
    Nl = np.stack([np.cos(th), np.sin(th), np.full_like(th, -drdz)], 1)
    Nl /= np.linalg.norm(Nl, axis=1, keepdims=True)
    for k in range(3):
        A = mid["arm_pose"][k]
        Pc, Nc = Pl @ A[:3, :3].T + A[:3, 3], Nl @ A[:3, :3].T
        facing = np.sum(Nc * -Pc, 1) / np.linalg.norm(Pc, axis=1) > 0.5
        assert facing.sum() > 100
        uv = Pc[facing] @ K.T
        u, v = uv[:, 0] / uv[:, 2], uv[:, 1] / uv[:, 2]
        iu, iv = np.round(u).astype(int), np.round(v).astype(int)
        assert (mid["skin"][k][iv, iu] == 1).all()
        d = cv2.remap(mid["depth"][k], u.astype(np.float32)[None], v.astype(np.float32)[None],
                      cv2.INTER_LINEAR)[0]
        assert np.abs(d - Pc[facing, 2]).max() < 1e-3
        assert np.median(_angle_deg(mid["normals"][k][iv, iu], Nc[facing])) < 2.0


def test_normals_agree_with_depth_gradients(mid):
    K = S.intrinsics(MID)
    for k in range(3):
        P = _points(mid["depth"][k], K)
        du, dv = P[1:-1, 2:] - P[1:-1, :-2], P[2:, 1:-1] - P[:-2, 1:-1]
        n = -np.cross(du, dv)
        n /= np.linalg.norm(n, axis=-1, keepdims=True)
        z = mid["depth"][k].astype(float)
        jump = np.max([np.abs(z[1:-1, 2:] - z[1:-1, :-2]), np.abs(z[2:, 1:-1] - z[:-2, 1:-1])], 0)
        smooth = jump < 0.01 * z[1:-1, 1:-1]
        skin = cv2.erode(mid["skin"][k], np.ones((5, 5), np.uint8))[1:-1, 1:-1] == 1
        table = cv2.dilate(mid["skin"][k], np.ones((5, 5), np.uint8))[1:-1, 1:-1] == 0
        ang = _angle_deg(n, mid["normals"][k][1:-1, 1:-1])
        assert np.median(ang[smooth & skin]) < 5.0
        assert np.median(ang[smooth & table]) < 1.0


def test_bracelet_pose_and_radius(small):
    p = S.SceneParams()
    off = S.bracelet_offset()
    assert np.allclose(S.bracelet_poses(p), S.arm_poses(p) @ off)
    assert np.allclose(off[:3, :3], np.eye(3)) and -0.03 < off[2, 3] < 0
    assert S.wrist_radius() == pytest.approx(0.032, abs=0.001)
    z = np.linspace(-0.25, 0, 6)
    assert np.all(np.diff(S.arm_radius_at(z)) < 0) and S.arm_radius_at(-0.25) == pytest.approx(0.042)
    assert S.wrist_radius() == pytest.approx(float(S.arm_radius_at(off[2, 3])))
    assert np.allclose(small["bracelet_pose"], S.bracelet_poses(SMALL)[:6])
    assert np.allclose(small["arm_pose"], S.arm_poses(SMALL)[:6])


def test_roll_about_axis_spans_pm35_deg():
    A = S.arm_poses(FULL)[:, :3, :3]
    rel = np.einsum("ji,tjk->tik", A[0], A)            # R0^T Rt: rotation in arm-local axes
    roll = np.degrees(np.arctan2(rel[:, 1, 0], rel[:, 0, 0]))
    assert 30 < roll.max() < 40 and -40 < roll.min() < -30
    axis = A[:, :, 2]                                   # arm axis moves only a little (bend)
    assert _angle_deg(axis, axis[:1]).max() < 15


def test_wrist_stays_inside_image():
    K = S.intrinsics(FULL)
    w = S.bracelet_poses(FULL)[:, :3, 3] @ K.T
    u, v = w[:, 0] / w[:, 2], w[:, 1] / w[:, 2]
    assert (u > 0.2 * FULL.width).all() and (u < 0.8 * FULL.width).all()
    assert (v > 0.2 * FULL.height).all() and (v < 0.8 * FULL.height).all()
    assert (0.35 < w[:, 2]).all() and (w[:, 2] < 0.6).all()


def test_skin_texture_is_trackable_with_klt():
    r = S.render(FULL, 0, 2)
    K = S.intrinsics(FULL)
    g0, g1 = (cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in r["frames"])
    mask = cv2.erode(r["skin"][0], np.ones((9, 9), np.uint8))
    pts = cv2.goodFeaturesToTrack(g0, 500, 0.01, 5, mask=mask)
    assert pts is not None and len(pts) >= 50
    p1, st, _ = cv2.calcOpticalFlowPyrLK(g0, g1, pts, None, winSize=(21, 21), maxLevel=3)
    u, v = pts[:, 0, 0], pts[:, 0, 1]
    z = cv2.remap(r["depth"][0], u[None], v[None], cv2.INTER_LINEAR)[0].astype(float)
    Pc = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1)
    A0, A1 = r["arm_pose"]
    Pa = (Pc - A0[:3, 3]) @ A0[:3, :3]                  # arm-local
    q = (Pa @ A1[:3, :3].T + A1[:3, 3]) @ K.T
    true1 = q[:, :2] / q[:, 2:]
    ok = st[:, 0] == 1
    assert ok.mean() > 0.9
    err = np.linalg.norm(p1[ok, 0] - true1[ok], axis=1)
    assert np.median(err) < 1.0
    assert np.median(np.linalg.norm(true1 - pts[:, 0], axis=1)) > 0.3   # there is real motion


def test_cast_shadow_darkens_table(mid):
    K = S.intrinsics(MID)
    for k in range(2):
        A = mid["arm_pose"][k]
        P = _points(mid["depth"][k], K).reshape(-1, 3)
        Pl = (P - A[:3, 3]) @ A[:3, :3]
        l = A[:3, :3].T @ S.light(MID)["direction_cam"][k]
        s = np.maximum(-(Pl[:, 0] * l[0] + Pl[:, 1] * l[1]) / (l[0] ** 2 + l[1] ** 2), 0)
        q = Pl + s[:, None] * l                       # closest approach of shadow ray to the axis
        rho = np.hypot(q[:, 0], q[:, 1])
        table = mid["skin"][k].ravel() == 0
        umbra = table & (s > 0.02) & (q[:, 2] > -0.25) & (q[:, 2] < -0.03) & (
            rho < S.arm_radius_at(np.clip(q[:, 2], -0.4, 0)) - 0.006)
        lit = table & (rho > 0.12)
        assert umbra.sum() > 200 and lit.sum() > 2000
        gray = mid["frames"][k].astype(float).mean(-1).ravel()
        shade = mid["shading"][k].ravel()
        assert gray[umbra].mean() < 0.6 * gray[lit].mean()
        assert shade[umbra].mean() < 0.4 * shade[lit].mean()
        assert shade[umbra].max() < shade[lit].min() + 0.05


def test_bad_range_raises():
    with pytest.raises(ValueError, match=r"frame range \[5, 9\) outside \[0, 8\)"):
        S.render(SMALL, 5, 9)
