"""Tests of stages/geometry/_track.py (anchors, KLT, CoTracker adapter) and stages/geometry/_pose.py (lift, PnP,
fill-in, bilateral filter) against seeded synthetic ground truth. CPU only, a few seconds."""

from __future__ import annotations

import textwrap

import cv2
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation, Slerp

from stages.geometry import _pose as PO
from stages.geometry import _track as TR

W, H = 640, 480
K = np.array([[554.26, 0, 319.5], [0, 554.26, 239.5], [0, 0, 1]])   # ~60 deg horizontal FOV


# ----------------------------------------------------------------------------- PnP helpers
def _pose(rot: Rotation, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = rot.as_matrix()
    T[:3, 3] = t
    return T


def _random_poses(rng, n):
    """n object-to-camera poses, object centre 0.3-0.8 m in front and well inside the image."""
    out = []
    for _ in range(n):
        z = rng.uniform(0.3, 0.8)
        t = [rng.uniform(-0.2, 0.2) * z, rng.uniform(-0.15, 0.15) * z, z]
        out.append(_pose(Rotation.random(random_state=rng), t))
    return np.stack(out)


def _observe(rng, X, poses, noise=0.3, outlier_frac=0.2):
    """tracks f32[T,P,2] with Gaussian pixel noise and a fixed outlier set replaced by uniform
    random image points each frame; returns (tracks, outlier bool[P])."""
    p = len(X)
    out = np.zeros(p, bool)
    out[rng.choice(p, int(round(outlier_frac * p)), replace=False)] = True
    tr = np.stack([PO.project(X, K, T) for T in poses]) + rng.normal(0, noise, (len(poses), p, 2))
    tr[:, out] = rng.uniform([0, 0], [W - 1, H - 1], (len(poses), out.sum(), 2))
    return tr.astype(np.float32), out


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(7)
    X = rng.uniform(-0.05, 0.05, (60, 3))              # 60 anchors within 5 cm of the centre
    poses = _random_poses(rng, 8)
    tracks, outl = _observe(rng, X, poses)
    return X, poses, tracks, outl


# ----------------------------------------------------------------------------- PnP
def test_solve_poses_recovers_random_poses(scene):
    X, gt, tracks, outl = scene
    vis = np.ones(tracks.shape[:2], bool)
    r = PO.solve_poses(X, tracks, vis, K, ref_frame=0, ref_pose=gt[0])
    assert r["poses"].shape == (8, 4, 4) and r["poses"].dtype == np.float64
    assert (r["flag"] == 0).all()
    # 0.3 px noise on 48 inliers at <= 0.8 m: over 40 seeds the worst frame is 0.42 deg / 2.5 mm,
    # the median 0.2 deg / 1 mm (a 5 cm cube instead doubles these: the noise floor, not the solver)
    assert PO.rotation_error_deg(r["poses"], gt).max() < 0.5
    assert PO.translation_error(r["poses"], gt).max() < 0.002
    # the solver reaches the least-squares optimum: LM from the truth on the true inliers agrees
    for t in range(1, 8):
        rv, tv = cv2.solvePnPRefineLM(X[~outl], tracks[t, ~outl].astype(np.float64), K, None,
                                      cv2.Rodrigues(gt[t, :3, :3])[0], gt[t, :3, 3].reshape(3, 1).copy())
        assert PO.translation_error(r["poses"][t, :3, 3], tv.ravel()) < 1e-5   # LM stop tolerance
    assert not r["inlier_mask"][:, outl].any()                  # outliers never inliers
    assert r["inlier_mask"][:, ~outl].mean() > 0.95             # and the true points are kept
    assert (r["inliers"] == r["inlier_mask"].sum(1)).all() and r["inliers"].dtype == np.int32
    assert r["reproj_px"].dtype == np.float32 and (r["reproj_px"] < 0.6).all()
    assert r["flag"].dtype == np.uint8 and r["inlier_mask"].shape == vis.shape
    np.testing.assert_array_equal(r["poses"][0], gt[0])        # ref pose used as given
    r2 = PO.solve_poses(X, tracks, vis, K, ref_frame=0, ref_pose=gt[0])
    np.testing.assert_array_equal(r["poses"], r2["poses"])     # deterministic


def test_solve_poses_planar_ambiguity_resolved_by_continuity():
    """A flat 6 cm anchor patch at 0.6-0.75 m has two poses that reproject almost equally well
    (the planar flip); solved independently some frames flip by 20-45 deg, solved outward from
    the reference with the previous pose as a prior none do. The remaining ~2 deg is the noise
    floor of so small a flat patch (the least-squares optimum itself is that far off)."""
    rng = np.random.default_rng(11)
    n = 16
    X = np.column_stack([rng.uniform(-0.03, 0.03, (40, 2)), np.zeros(40)])
    s = np.linspace(0, 1, n)
    e = s[:, None] * rng.uniform(-50, 50, 3) + rng.uniform(-20, 20, 3)
    gt = np.stack([_pose(Rotation.from_euler("xyz", a, degrees=True), [0.02 - 0.04 * f, 0.01, 0.6 + 0.15 * f])
                   for a, f in zip(e, s)])
    tracks, outl = _observe(rng, X, gt, outlier_frac=0.1)
    vis = np.ones((n, 40), bool)
    indep = PO.solve_poses(X, tracks, vis, K, ref_frame=0, ref_pose=gt[0], use_prior=False)
    assert PO.rotation_error_deg(indep["poses"], gt).max() > 20         # the ambiguity is real
    r = PO.solve_poses(X, tracks, vis, K, ref_frame=0, ref_pose=gt[0])
    assert (r["flag"] == 0).all() and not r["inlier_mask"][:, outl].any()
    assert PO.rotation_error_deg(r["poses"], gt).max() < 3.0
    assert PO.translation_error(r["poses"], gt).max() < 0.01


def test_failed_frames_interpolated_and_held(scene):
    X, _, _, _ = scene
    rng = np.random.default_rng(11)
    n = 8
    r0 = Rotation.from_euler("xyz", [20, -30, 10], degrees=True)
    r1 = Rotation.from_euler("xyz", [50, 10, -25], degrees=True)
    sl = Slerp([0, n - 1], Rotation.concatenate([r0, r1]))
    t0, t1 = np.array([0.02, -0.01, 0.45]), np.array([-0.03, 0.02, 0.6])
    gt = np.stack([_pose(sl([t])[0], t0 + (t1 - t0) * t / (n - 1)) for t in range(n)])
    tracks, _ = _observe(rng, X, gt, outlier_frac=0.0)
    vis = np.ones((n, len(X)), bool)
    vis[[0, 3, 4, 5, 7], 5:] = False                 # 5 visible < min_inliers = 6
    tracks[~vis] = np.nan
    r = PO.solve_poses(X, tracks, vis, K, ref_frame=1, ref_pose=gt[1])
    np.testing.assert_array_equal(r["flag"], [2, 0, 0, 1, 1, 1, 0, 2])
    P = r["poses"]
    failed = r["flag"] > 0
    assert (r["inliers"][failed] == 0).all() and np.isnan(r["reproj_px"][failed]).all()
    assert not r["inlier_mask"][failed].any()
    np.testing.assert_array_equal(r["usable"], np.where(vis.all(1), 60, 5))
    # frames 3..5 lie between solved frames 2 and 6: a = 1/4, 2/4, 3/4 of the way
    sl2 = Slerp([2, 6], Rotation.from_matrix(P[[2, 6], :3, :3]))
    for t in (3, 4, 5):
        a = (t - 2) / 4
        assert PO.rotation_error_deg(P[t, :3, :3], sl2([t])[0].as_matrix()) < 1e-6
        np.testing.assert_allclose(P[t, :3, 3], (1 - a) * P[2, :3, 3] + a * P[6, :3, 3], atol=1e-12)
    # the ground truth here is itself linear / slerp, so the fill-in is also close to the truth
    assert PO.rotation_error_deg(P[4], gt[4]) < 0.5 and PO.translation_error(P[4], gt[4]) < 0.002
    np.testing.assert_array_equal(P[0], P[1])
    np.testing.assert_array_equal(P[7], P[6])


def test_degenerate_inputs_are_flagged_or_raise(scene):
    X, gt, tracks, _ = scene
    n, p = tracks.shape[:2]
    # a frame whose visible anchors are all collinear in 3D: a 1-DOF family of poses fits them
    Xc = X.copy()
    line = np.linspace(-0.02, 0.02, 20)[:, None] * np.array([0.6, 0.0, 0.8])
    Xc[:20] = line
    tr = np.stack([PO.project(Xc, K, T) for T in gt]).astype(np.float32)
    vis = np.ones((n, p), bool)
    vis[3, 20:] = False
    r = PO.solve_poses(Xc, tr, vis, K, ref_frame=0, ref_pose=gt[0])
    assert r["flag"][3] == 1 and r["inliers"][3] == 0 and (np.delete(r["flag"], 3) == 0).all()
    # everything collinear: only the user's reference pose survives, the rest are held (flag 2)
    vis_line = np.zeros((n, p), bool)
    vis_line[:, :20] = True
    r = PO.solve_poses(Xc, tr, vis_line, K, ref_frame=0, ref_pose=gt[0])
    np.testing.assert_array_equal(r["flag"], [0] + [2] * (n - 1))
    assert (r["poses"] == gt[0]).all()
    # all anchors in one image point (coincident) -> flagged, not a made-up pose
    tr2 = tr.copy()
    tr2[5] = tr2[5, :1]
    r = PO.solve_poses(Xc, tr2, np.ones((n, p), bool), K, ref_frame=0, ref_pose=gt[0])
    assert r["flag"][5] == 1
    # nothing visible / too few usable points at the reference -> PoseError
    with pytest.raises(PO.PoseError, match="reference frame 0 has 0 usable"):
        PO.solve_poses(X, tracks, np.zeros((n, p), bool), K, ref_frame=0, ref_pose=gt[0])
    Xn = X.copy()
    Xn[4:] = np.nan                                    # unusable 3D anchors do not count
    with pytest.raises(PO.PoseError, match="need >= 6"):
        PO.solve_poses(Xn, tracks, np.ones((n, p), bool), K, ref_frame=0, ref_pose=gt[0])


def test_guard_rejects_points_behind_camera(scene):
    X = scene[0]
    uv = PO.project(X, K, scene[1][1])
    behind = np.diag([1.0, -1.0, -1.0, 1.0])           # 180 deg about x: the object is behind
    behind[2, 3] = -0.5
    err = np.zeros(len(X))
    assert not PO._valid((behind, np.ones(len(X), bool), err), X, uv, PO.MIN_SPREAD)
    assert PO._valid((scene[1][1], np.ones(len(X), bool), err), X, uv, PO.MIN_SPREAD)


def test_solve_poses_bad_inputs(scene):
    X, gt, tracks, _ = scene
    vis = np.ones(tracks.shape[:2], bool)
    with pytest.raises(PO.PoseError, match="tracks: expected shape"):
        PO.solve_poses(X, tracks[:, :10], vis, K, ref_frame=0, ref_pose=gt[0])
    with pytest.raises(PO.PoseError, match="ref_frame"):
        PO.solve_poses(X, tracks, vis, K, ref_frame=99, ref_pose=gt[0])
    bad = gt[0].copy()
    bad[:3, :3] *= 2
    with pytest.raises(PO.PoseError, match="rigid"):
        PO.solve_poses(X, tracks, vis, K, ref_frame=0, ref_pose=bad)


# ----------------------------------------------------------------------------- lift / depth
def test_lift_project_round_trip():
    rng = np.random.default_rng(1)
    pose = _random_poses(rng, 1)[0]
    pts = rng.uniform([0, 0], [W - 1, H - 1], (50, 2))
    z = rng.uniform(0.2, 2.0, 50)
    z[3], z[4] = np.nan, -1.0
    X = PO.lift(pts, z, K, pose)
    assert X.shape == (50, 3) and X.dtype == np.float64
    assert np.isnan(X[[3, 4]]).all()
    ok = np.isfinite(z) & (z > 0)
    np.testing.assert_allclose(PO.project(X, K, pose)[ok], pts[ok], atol=1e-9)
    xc = X[ok] @ pose[:3, :3].T + pose[:3, 3]
    np.testing.assert_allclose(xc[:, 2], z[ok], rtol=1e-12)     # z-depth, not ray length
    assert np.isnan(PO.project(X[3:5], K, pose)).all()
    behind = np.linalg.inv(pose) @ np.array([0.0, 0.0, -1.0, 1.0])
    assert np.isnan(PO.project(behind[None, :3], K, pose)).all()


def test_sample_depth_bilinear_and_nan():
    rng = np.random.default_rng(2)
    h, w = 30, 40
    v, u = np.mgrid[0:h, 0:w]
    depth = (0.5 + 0.01 * u + 0.003 * v).astype(np.float32)      # linear ramp: bilinear is exact
    pts = rng.uniform([0, 0], [w - 1, h - 1], (200, 2))
    pts[:4] = [[0, 0], [w - 1, h - 1], [w - 1, 0], [0.0, h - 1]]  # the corners are inside
    got = PO.sample_depth(depth, pts)
    assert got.dtype == np.float32 and got.shape == (200,)
    np.testing.assert_allclose(got, 0.5 + 0.01 * pts[:, 0] + 0.003 * pts[:, 1], rtol=1e-6)
    out = np.array([[-0.01, 5], [w - 1 + 1e-3, 5], [5, -0.5], [5, h], [np.nan, 3]])
    assert np.isnan(PO.sample_depth(depth, out)).all()
    d2 = depth.copy()
    d2[10, 10] = np.nan
    d2[20, 30] = 0.0
    q = np.array([[10.5, 10.5], [9.5, 9.5], [10.0, 10.2], [29.5, 19.5], [30.0, 20.0],
                  [12.5, 12.5], [11.0, 10.0], [30.0, 21.0]])
    got = PO.sample_depth(d2, q)
    assert np.isnan(got[:5]).all()                    # a weighted neighbour is NaN or <= 0
    np.testing.assert_allclose(got[5:], 0.5 + 0.01 * q[5:, 0] + 0.003 * q[5:, 1], rtol=1e-6)


# ----------------------------------------------------------------------------- bilateral
def _trajectory(n, rng=None, noise_t=0.0, noise_deg=0.0):
    t = np.arange(n)
    trans = np.column_stack([0.05 * np.sin(t / 25), 0.03 * np.cos(t / 35), 0.5 + 0.02 * np.sin(t / 20)])
    rv = np.column_stack([0.4 * np.sin(t / 25), 0.3 * np.cos(t / 37), 0.2 * t / n])
    gt = np.stack([_pose(Rotation.from_rotvec(r), x) for r, x in zip(rv, trans)])
    if rng is None:
        return gt
    noisy = gt.copy()
    noisy[:, :3, 3] += rng.normal(0, noise_t, (n, 3))
    dr = Rotation.from_rotvec(np.radians(noise_deg) * rng.normal(size=(n, 3)))
    noisy[:, :3, :3] = (dr * Rotation.from_matrix(gt[:, :3, :3])).as_matrix()
    return gt, noisy


def test_bilateral_reduces_noise():
    gt, noisy = _trajectory(80, np.random.default_rng(5), noise_t=0.002, noise_deg=1.0)
    assert np.abs(np.diff(gt[:, :3, 3], axis=0)).max() < 0.0025   # <= 2.5 mm per frame
    f = PO.bilateral_filter(noisy)
    assert f.shape == gt.shape and f.dtype == np.float64
    e0, e1 = PO.translation_error(noisy, gt).mean(), PO.translation_error(f, gt).mean()
    r0, r1 = PO.rotation_error_deg(noisy, gt).mean(), PO.rotation_error_deg(f, gt).mean()
    # ~5 effective samples would give ~0.45x; the range kernel and the curvature cost a little
    assert e1 < 0.6 * e0 and r1 < 0.6 * r0
    np.testing.assert_allclose(f[:, 3], np.tile([0, 0, 0, 1.0], (80, 1)))
    R = f[:, :3, :3]
    np.testing.assert_allclose(np.swapaxes(R, 1, 2) @ R, np.tile(np.eye(3), (80, 1, 1)), atol=1e-12)


def test_bilateral_constant_and_weights():
    P = np.tile(_trajectory(1)[0], (12, 1, 1))
    np.testing.assert_allclose(PO.bilateral_filter(P), P, atol=1e-12)
    np.testing.assert_allclose(PO.bilateral_filter(P[:1]), P[:1], atol=1e-12)
    bump = P.copy()
    bump[6, 0, 3] += 0.004                           # a glitch smaller than sigma_trans
    w = np.ones(12)
    f1 = PO.bilateral_filter(bump)
    w[6] = 0.1                                       # low confidence (e.g. interpolated frame)
    f2 = PO.bilateral_filter(bump, weights=w)
    assert abs(f2[6, 0, 3] - P[6, 0, 3]) < abs(f1[6, 0, 3] - P[6, 0, 3]) < 0.004
    with pytest.raises(PO.PoseError, match="weights"):
        PO.bilateral_filter(P, weights=-w)


def test_bilateral_quaternion_sign_flip():
    ax = np.array([0.16021416, -0.81812893, 0.55226487])
    ang = np.radians(np.arange(80, 122, 2.0))
    gt = np.stack([_pose(Rotation.from_rotvec(a * ax), [0, 0, 0.5]) for a in ang])
    q = Rotation.from_matrix(gt[:, :3, :3]).as_quat()
    flips = np.flatnonzero((q[1:] * q[:-1]).sum(1) < 0)
    assert len(flips) and (flips > 6).all() and (flips < len(q) - 7).all()   # flips mid-clip
    f = PO.bilateral_filter(gt)
    # constant angular speed: a symmetric window reproduces the interior exactly
    assert PO.rotation_error_deg(f, gt)[6:-6].max() < 0.01
    # the first / last frames see a one-sided window and lag toward the interior by < 1 step
    assert PO.rotation_error_deg(f, gt).max() < 2.0


def test_bilateral_preserves_edges():
    rng = np.random.default_rng(9)
    n, s = 40, 20
    P = np.tile(np.eye(4), (n, 1, 1))
    P[:, :3, 3] = [0.0, 0.0, 0.5]
    P[s:, 0, 3] += 0.05                              # a 5 cm jump (5 sigma_trans)
    P[s:, :3, :3] = Rotation.from_euler("z", 30, degrees=True).as_matrix()   # and 30 deg
    P[:, :3, 3] += rng.normal(0, 0.0005, (n, 3))
    f = PO.bilateral_filter(P)
    before, after = f[:s, 0, 3], f[s:, 0, 3]
    assert np.abs(before).max() < 0.002 and np.abs(after - 0.05).max() < 0.002
    ang = PO.rotation_error_deg(f[:, :3, :3], np.eye(3))
    assert ang[:s].max() < 0.1 and np.abs(ang[s:] - 30).max() < 0.1


def test_error_helpers():
    Ra = Rotation.random(5, random_state=0).as_matrix()
    d = Rotation.from_rotvec(np.array([[1e-7, 0, 0], [0, 0.5, 0], [0, 0, np.pi - 1e-6],
                                       [0.1, 0.2, 0.3], [0, 0, 0]]))
    Rb = Ra @ d.as_matrix()
    np.testing.assert_allclose(PO.rotation_error_deg(Ra, Rb), np.degrees(d.magnitude()),
                               rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(PO.translation_error(np.zeros((2, 3)), [[3, 4, 0], [0, 0, 1]]), [5, 1])


# ----------------------------------------------------------------------------- KLT
KH, KW, MARGIN, T_KLT, START = 200, 260, 24, 10, 5
SHIFT = np.array([0.37, -0.21])                       # px per frame, (x, y)
NOISE_FROM, NOISE_BOX = 8, (150, 60, 220, 130)        # frames >= 8: x0, y0, x1, y1 is fresh noise


def _texture(rng, h, w):
    img = cv2.GaussianBlur(rng.normal(0, 1, (h, w)).astype(np.float32), (0, 0), 2.0)
    return np.clip(128 + img / img.std() * 45, 0, 255).astype(np.float32)


@pytest.fixture(scope="module")
def clip():
    rng = np.random.default_rng(0)
    base = _texture(rng, KH + 2 * MARGIN, KW + 2 * MARGIN)    # content beyond the frame edges
    fresh = _texture(rng, KH, KW)
    x0, y0, x1, y1 = NOISE_BOX
    frames = []
    for t in range(T_KLT):
        A = np.float32([[1, 0, SHIFT[0] * t], [0, 1, SHIFT[1] * t]])
        img = cv2.warpAffine(base, A, base.shape[::-1], flags=cv2.INTER_LINEAR)
        img = img[MARGIN:MARGIN + KH, MARGIN:MARGIN + KW]
        if t >= NOISE_FROM:
            img[y0:y1, x0:x1] = fresh[y0:y1, x0:x1]
        frames.append(np.repeat(np.rint(img).astype(np.uint8)[..., None], 3, axis=2))
    return np.stack(frames)


class _CountingFrames:
    """Array-like clip (like a zarr array) that counts reads per frame."""

    def __init__(self, a):
        self.a, self.reads = a, np.zeros(len(a), int)

    def __len__(self):
        return len(self.a)

    def __getitem__(self, t):
        self.reads[t] += 1
        return self.a[t]


def test_detect_anchors_in_mask(clip):
    g = cv2.cvtColor(clip[START], cv2.COLOR_RGB2GRAY)
    mask = np.zeros(g.shape, bool)
    mask[20:180, 30:230] = True
    p = TR.detect_anchors(g, mask, max_points=80, min_distance=8)
    assert p.dtype == np.float32 and p.shape[1] == 2 and 40 <= len(p) <= 80
    r, c = np.rint(p[:, 1]).astype(int), np.rint(p[:, 0]).astype(int)
    assert mask[r, c].all()
    d = np.linalg.norm(p[:, None] - p[None], axis=2) + np.eye(len(p)) * 1e9
    assert d.min() >= 8 - 2 * TR.SUBPIX_MAX_MOVE
    assert TR.detect_anchors(g, np.zeros_like(mask)).shape == (0, 2)
    with pytest.raises(TR.TrackError, match="mask"):
        TR.detect_anchors(g, mask[:10])


def test_klt_tracks_subpixel_shifts(clip):
    g = cv2.cvtColor(clip[START], cv2.COLOR_RGB2GRAY)
    mask = np.zeros(g.shape, bool)
    mask[12:-12, 12:-12] = True
    anchors = TR.detect_anchors(g, mask, max_points=150)
    edge = np.float32([[KW - 1.6, 100], [100, 0.8], [1.0, 50], [-3, 40], [np.nan, 5]])
    pts = np.concatenate([anchors, edge])
    frames = _CountingFrames(clip)
    done = []
    tracks, vis = TR.klt_track(frames, START, pts, progress=done.append)
    assert (frames.reads == 1).all() and done == [1] * T_KLT     # tqdm.update increments
    assert tracks.shape == (T_KLT, len(pts), 2) and tracks.dtype == np.float32 and vis.dtype == bool
    np.testing.assert_array_equal(vis[START], [True] * (len(pts) - 2) + [False, False])
    assert np.isnan(tracks[~vis]).all() and np.isfinite(tracks[vis]).all()
    # lost stays lost: visibility only switches off moving away from the start frame
    assert not (vis[START + 1:] & ~vis[START:-1]).any() and not (vis[:START] & ~vis[1:START + 1]).any()
    truth = pts[None] + (np.arange(T_KLT) - START)[:, None, None] * SHIFT
    err = np.linalg.norm(tracks - truth, axis=2)
    for t in range(T_KLT):
        assert np.nanmedian(err[t, :len(anchors)]) < 0.05, t
    assert np.nanmax(err[:NOISE_FROM]) < 0.2             # before the fresh noise: all accurate
    # points off the image edge are invisible from the frame they leave onwards
    ka = len(anchors)
    assert not vis[START + 2:, ka].any()                     # x > W-1 from START+2
    assert not vis[START + 4:, ka + 1].any()                 # y < 0 from START+4
    assert not vis[:START - 2, ka + 2].any()                 # x < 0 backward from START-3
    # anchors that lie in the box of fresh noise at frame 8 are lost there and stay lost
    x0, y0, x1, y1 = NOISE_BOX
    p8 = truth[NOISE_FROM, :ka]
    half = 21 // 2 + 2
    inside = ((p8[:, 0] > x0 + half) & (p8[:, 0] < x1 - half)
              & (p8[:, 1] > y0 + half) & (p8[:, 1] < y1 - half))
    far = ((p8[:, 0] < x0 - half) | (p8[:, 0] > x1 + half)
           | (p8[:, 1] < y0 - half) | (p8[:, 1] > y1 + half))
    far &= (p8[:, 0] > 3) & (p8[:, 0] < KW - 4) & (p8[:, 1] > 3) & (p8[:, 1] < KH - 4)
    assert inside.sum() >= 3 and far.sum() >= 50
    assert vis[START:NOISE_FROM, :ka][:, inside].all()
    assert not vis[NOISE_FROM:, :ka][:, inside].any()
    assert vis[:, :ka][:, far].all()
    assert np.nanmax(err[:, :ka][:, far]) < 0.2
    # a point that survives at the box edge may be off by a little, never by a lot
    assert np.nanmax(err) < 1.5


def test_klt_errors(clip):
    pts = np.float32([[50, 50]])
    with pytest.raises(TR.TrackError, match="out of range"):
        TR.klt_track(clip, T_KLT, pts)
    with pytest.raises(TR.TrackError, match="no points"):
        TR.klt_track(clip, 0, np.zeros((0, 2), np.float32))
    with pytest.raises(TR.TrackError, match=r"\(P, 2\)"):
        TR.klt_track(clip, 0, np.zeros((3, 3), np.float32))
    with pytest.raises(TR.TrackError, match="none of the 1 points"):
        TR.klt_track(clip, 0, np.float32([[-5, 5]]))
    mixed = [clip[0], clip[1][:100]]
    with pytest.raises(TR.TrackError, match="differs"):
        TR.klt_track(mixed, 0, pts)


# ----------------------------------------------------------------------------- CoTracker
class FakeCoTracker(torch.nn.Module):
    """CoTracker's predictor call signature; tracks move by ``shift`` px per frame from the
    query frame; a point whose query x < 20 is occluded (probability 0.2) after frame 3."""

    def __init__(self, prob=True):
        super().__init__()
        self.shift = torch.nn.Parameter(torch.tensor([1.5, -0.5]))
        self.prob, self.calls = prob, []

    def forward(self, video, queries=None):
        b, t, c, h, w = video.shape
        self.calls.append((video.dtype, tuple(video.shape), float(video.max()), queries.clone()))
        steps = torch.arange(t, dtype=torch.float32)[None, :, None] - queries[:, None, :, 0]
        tracks = queries[:, None, :, 1:] + steps[..., None] * self.shift
        vis = torch.full((b, t, queries.shape[1]), 0.9)
        vis[:, 4:, queries[0, :, 1] < 20] = 0.2
        return tracks, (vis if self.prob else vis > 0.5)


def _fake_clip(n=7, h=32, w=48):
    return np.random.default_rng(4).integers(0, 256, (n, h, w, 3), dtype=np.uint8)


def _expected(pts, start, n, shift, h=32, w=48):
    tr = pts[None] + (np.arange(n) - start)[:, None, None] * np.asarray(shift)
    vis = np.ones(tr.shape[:2], bool)
    vis[4:, pts[:, 0] < 20] = False
    vis &= (tr[..., 0] >= 0) & (tr[..., 0] <= w - 1) & (tr[..., 1] >= 0) & (tr[..., 1] <= h - 1)
    return tr, vis


@pytest.mark.parametrize("prob", [True, False])
def test_cotracker_adapter(prob):
    frames = _fake_clip()
    pts = np.float32([[10.0, 12.0], [30.25, 20.5], [44.0, 3.0], [60.0, 5.0]])   # last: outside
    model = FakeCoTracker(prob)
    tracks, vis = TR.cotracker_track(model, frames, 2, pts)
    dtype, shape, vmax, q = model.calls[0]
    assert dtype == torch.float32 and shape == (1, 7, 3, 32, 48) and vmax > 200
    np.testing.assert_allclose(q[0].numpy(), [[2, 10, 12], [2, 30.25, 20.5], [2, 44, 3]])
    exp_tr, exp_vis = _expected(pts, 2, 7, [1.5, -0.5])
    exp_vis[:, 3] = False
    np.testing.assert_array_equal(vis, exp_vis)
    np.testing.assert_allclose(tracks[vis], exp_tr[vis], atol=1e-5)
    assert np.isnan(tracks[~vis]).all() and tracks.dtype == np.float32
    t2, v2 = TR.cotracker_track(FakeCoTracker(prob), frames, 2, pts, chunk=2)
    np.testing.assert_array_equal(v2, vis)
    np.testing.assert_allclose(t2[vis], tracks[vis], atol=1e-5)


def test_cotracker_adapter_resized_video():
    frames = _fake_clip(h=32, w=48)
    pts = np.float32([[44.0, 20.0]])                  # x >= 20 in the resized video too
    model = FakeCoTracker()
    with torch.no_grad():
        model.shift.zero_()
    tracks, vis = TR.cotracker_track(model, frames, 0, pts, size=(16, 24))
    assert model.calls[0][1] == (1, 7, 3, 16, 24)
    np.testing.assert_allclose(tracks[:, 0], np.tile(pts, (7, 1)), atol=1e-5)   # mapped back


HUBCONF = textwrap.dedent('''
    import torch

    dependencies = ["torch"]

    class Fake(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.shift = torch.nn.Parameter(torch.zeros(2))

        def forward(self, video, queries=None):
            t = video.shape[1]
            steps = torch.arange(t, dtype=torch.float32)[None, :, None] - queries[:, None, :, 0]
            tracks = queries[:, None, :, 1:] + steps[..., None] * self.shift
            return tracks, torch.ones(tracks.shape[:3], dtype=torch.bool)

    def cotracker3_offline(pretrained=False, **kw):
        assert not pretrained
        return Fake()
''')


def test_load_cotracker_local_hub(tmp_path):
    repo = tmp_path / "co-tracker"
    repo.mkdir()
    (repo / "hubconf.py").write_text(HUBCONF)
    sd = {"shift": torch.tensor([1.0, 0.5])}
    torch.save({"model": sd}, tmp_path / "wrapped.pth")
    torch.save(sd, tmp_path / "bare.pth")
    for ck in ("wrapped.pth", "bare.pth"):
        model = TR.load_cotracker(repo, tmp_path / ck)
        assert not model.training
        np.testing.assert_allclose(model.shift.detach().numpy(), [1.0, 0.5])
    frames = _fake_clip(n=5)
    pts = np.float32([[24.0, 16.0]])
    tracks, vis = TR.cotracker_track(model, frames, 1, pts)
    assert vis.all()
    np.testing.assert_allclose(tracks[:, 0], pts + (np.arange(5) - 1)[:, None] * [1.0, 0.5], atol=1e-5)
    assert TR.load_cotracker(repo).shift.abs().sum() == 0          # no checkpoint: as built
    torch.save({"other": torch.zeros(3)}, tmp_path / "wrong.pth")
    with pytest.raises(TR.TrackError, match="does not fit"):
        TR.load_cotracker(repo, tmp_path / "wrong.pth")
    with pytest.raises(TR.TrackError, match="checkpoint .* not found"):
        TR.load_cotracker(repo, tmp_path / "missing.pth")
    with pytest.raises(TR.TrackError, match="could not build 'nope'"):
        TR.load_cotracker(repo, entry="nope")


def test_load_cotracker_missing_repo(tmp_path):
    for where in (tmp_path / "absent", tmp_path):            # absent / no hubconf.py
        with pytest.raises(TR.TrackError) as e:
            TR.load_cotracker(where)
        msg = str(e.value)
        assert "no local CoTracker repository" in msg and "\n" not in msg
        assert "https://github.com/facebookresearch/co-tracker" in msg
        assert "track.repo" in msg and "track.checkpoint" in msg
