"""Drift-free anchor measurement (stages/geometry/_refine.py) and the anchor-depth bundle adjustment
(stages/geometry/_bundle.py) on synthetic ground truth: a textured cylinder turning about its axis."""

import math

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from stages.common.proxy import cylinder_hits
from stages.geometry._bundle import refine_depths
from stages.geometry._pose import lift, project, solve_poses
from stages.geometry._refine import CropTexture, measure, refine_tracks
from stages.geometry._track import shading_invariant

K = np.array([[900.0, 0, 319.5], [0, 900.0, 239.5], [0, 0, 1]])
R_CYL, ZR = 0.03, (-0.12, 0.04)


def _pose(roll_deg, shift=(0.0, 0.0, 0.0)):
    """Cylinder axis along camera x, 0.4 m away, rolled about its own axis."""
    P = np.eye(4)
    base = Rotation.from_euler("y", 90, degrees=True)
    P[:3, :3] = (base * Rotation.from_euler("z", roll_deg, degrees=True)).as_matrix()
    P[:3, 3] = np.array([0.0, 0.0, 0.4]) + shift
    return P


def _texture():
    rng = np.random.default_rng(1)
    tex = rng.uniform(0, 1, (512, 1024)).astype(np.float32)
    return cv2.GaussianBlur(tex, (0, 0), 1.2)


def _image(P, tex, shade=True):
    """Render the textured cylinder (texture in (angle, z)) with a shading gradient that does
    not move with the surface, the failure case of plain KLT."""
    H, W = 480, 640
    v, u = np.mgrid[0:H, 0:W]
    pts = np.stack([u.ravel(), v.ravel()], 1).astype(np.float64)
    z = cylinder_hits(K, P, R_CYL, ZR, pts)
    X = lift(pts, z, K, P)
    ang = np.arctan2(X[:, 1], X[:, 0])
    tu = ((ang + math.pi) / (2 * math.pi) * tex.shape[1]).astype(np.float32)
    tv = ((X[:, 2] - ZR[0]) / (ZR[1] - ZR[0]) * tex.shape[0]).astype(np.float32)
    tu, tv = np.nan_to_num(tu, nan=-10), np.nan_to_num(tv, nan=-10)
    a = cv2.remap(tex, tu.reshape(H, W), tv.reshape(H, W), cv2.INTER_LINEAR,
                  borderMode=cv2.BORDER_CONSTANT, borderValue=0.5)
    img = 0.35 + 0.15 * a
    if shade:
        img = img * (0.4 + 0.6 * np.clip(np.linspace(1.2, -0.2, H), 0, 1))[:, None]
    return np.repeat(np.clip(img * 255, 0, 255).astype(np.uint8)[..., None], 3, axis=2)


@pytest.fixture(scope="module")
def clip():
    tex = _texture()
    poses = [_pose(12 * math.sin(t / 4), (0.002 * t / 10, 0.0, 0.0)) for t in range(13)]
    frames = np.stack([_image(P, tex) for P in poses])
    gray = cv2.cvtColor(frames[0], cv2.COLOR_RGB2GRAY)
    pts = cv2.goodFeaturesToTrack(gray, 80, 0.01, 6).reshape(-1, 2).astype(np.float64)
    z = cylinder_hits(K, poses[0], R_CYL, ZR, pts)
    X = lift(pts, z, K, poses[0])
    ok = np.isfinite(X).all(1)
    ok &= np.abs(X[:, 2]) < 0.06
    return frames, np.stack(poses), pts[ok], X[ok]


def test_crop_texture_equals_the_crop_of_the_full_texture():
    rng = np.random.default_rng(0)
    g = cv2.GaussianBlur(rng.integers(0, 255, (120, 160)).astype(np.uint8), (0, 0), 1.5)
    full = shading_invariant(g, 2.0)
    lazy = CropTexture(g, 2.0)
    for ys, xs in [(slice(40, 80), slice(50, 110)), (slice(0, 30), slice(130, 160))]:
        assert np.array_equal(lazy[ys, xs], full[ys, xs])


def test_measure_finds_the_true_positions_from_a_wrong_pose_guess(clip):
    frames, poses, pts, X = clip
    t = 8
    guess = poses[t].copy()
    guess[:3, :3] = Rotation.from_rotvec(np.radians(1.5) * np.array([0.0, 0.6, 0.8])).as_matrix() \
        @ guess[:3, :3]
    guess[:3, 3] += [0.001, -0.001, 0.002]
    gray = lambda i: cv2.cvtColor(frames[i], cv2.COLOR_RGB2GRAY)  # noqa: E731
    m, ok = measure(shading_invariant(gray(0), 2.0), CropTexture(gray(t), 2.0), K, poses[0], guess,
                    X, R_CYL, ZR, win=15)
    assert ok.sum() >= 0.6 * len(X)
    err = np.linalg.norm(m[ok] - project(X[ok], K, poses[t]), axis=1)
    assert np.median(err) < 0.15                      # vs the guess's own error of pixels
    assert np.median(np.linalg.norm(project(X, K, guess) - project(X, K, poses[t]), axis=1)) > 1


def test_refined_tracks_do_not_drift(clip):
    frames, poses, pts, X = clip
    tr, vis = refine_tracks(frames, 0, K, poses[0], X, X, R_CYL, ZR, win=15, highpass=2.0)
    assert tr.shape == (len(frames), len(X), 2)
    res = solve_poses(X, tr, vis, K, ref_frame=0, ref_pose=poses[0])
    rot = [math.degrees(Rotation.from_matrix(a[:3, :3].T @ b[:3, :3]).magnitude())
           for a, b in zip(res["poses"], poses)]
    assert (res["flag"] == 0).all()
    assert max(rot) < 0.3
    assert np.abs(res["poses"][:, :3, 3] - poses[:, :3, 3]).max() < 1e-3


def test_bundle_adjustment_recovers_a_tapered_depth_error():
    rng = np.random.default_rng(0)
    P1 = _pose(0.0)
    th, z = rng.uniform(-1.0, 1.0, 60), rng.uniform(-0.07, -0.01, 60)
    Xo = np.stack([0.032 * np.cos(th), 0.032 * np.sin(th), z], 1)
    front = (Xo @ P1[:3, :3].T + P1[:3, 3])[:, 2] < 0.4
    Xo = Xo[front]
    poses = np.stack([P1 @ np.block([[Rotation.from_euler("z", 30 * math.sin(t / 8), degrees=True)
                                      .as_matrix(), np.zeros((3, 1))], [np.zeros((1, 3)), 1.0]])
                      for t in range(50)])
    tracks = np.stack([project(Xo, K, P) for P in poses]) + rng.normal(0, 0.05, (50, len(Xo), 2))
    d_true = (Xo @ P1[:3, :3].T + P1[:3, 3])[:, 2]
    d0 = d_true + 0.04 * (Xo[:, 2] + 0.04)             # a taper the cylinder proxy can't know
    use = np.ones(tracks.shape[:2], bool)
    res = solve_poses(lift(tracks[0], d0, K, P1), tracks.astype(np.float32), use, K, ref_frame=0,
                      ref_pose=P1)
    d, _ = refine_depths(K, P1, tracks[0], d0, tracks.astype(np.float32), use, res["poses"], 0)
    shape0 = (d0 - d_true) - (d0 - d_true).mean()
    shape1 = (d - d_true) - (d - d_true).mean()
    assert np.abs(shape1).max() < 0.4 * np.abs(shape0).max()

