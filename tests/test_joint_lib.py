"""Tests of stages/geometry/_joint.py (whole-clip robust pose estimate) against seeded synthetic
trajectories with known poses. CPU only, small clips (a few seconds in all)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation as Rot

from stages.geometry import _joint as JO
from stages.geometry._pose import rotation_error_deg

W, H = 640, 480
K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
BASE = Rot.from_euler("y", 90, degrees=True)        # object z (toward the hand) -> camera +x
WRIST = np.array([0.0, 0.0, 0.02])
PALM_OBJ = np.array([0.0, 1.0, 0.0])                  # hand-plane normal in the object frame


# ----------------------------------------------------------------------------- synthetic data
def _traj(n, roll_deg=0.0, pan=0.0):
    """Smooth bracelet trajectory at 0.5-0.55 m: the forearm lies across the image (hand to the
    right) tilted ~20 deg, wobbles, rolls by roll_deg over the clip; pan > 0 adds a fast camera
    pan (the whole pose swings 40 pan deg and translates 0.25 pan m over the clip)."""
    P = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        u = i / max(n - 1, 1)
        cam = Rot.from_euler("zx", [10 * np.sin(2 * np.pi * u) + 40 * pan * u,
                                     -20 + 8 * np.cos(2 * np.pi * u)], degrees=True)
        P[i, :3, :3] = (cam * BASE * Rot.from_euler("z", 20 + roll_deg * u,
                                                    degrees=True)).as_matrix()
        P[i, :3, 3] = [0.03 * np.sin(2 * np.pi * u) + pan * (0.25 * u - 0.12),
                       0.02 * np.cos(2 * np.pi * u), 0.5 + 0.05 * np.sin(np.pi * u)]
    return P


def _anchors(rng, n, th=(0.0, 2 * np.pi)):
    """n anchors on the arm cylinder (r 0.03 m, z -0.07..-0.01 m); returns (X, angle)."""
    a = rng.uniform(*th, n)
    return np.stack([0.03 * np.cos(a), 0.03 * np.sin(a), rng.uniform(-0.07, -0.01, n)], 1), a


def _proj(poses, X):
    Xc = np.einsum("tij,pj->tpi", poses[:, :3, :3], X) + poses[:, None, :3, 3]
    return np.stack([K[0, 0] * Xc[..., 0] / Xc[..., 2] + K[0, 2],
                     K[1, 1] * Xc[..., 1] / Xc[..., 2] + K[1, 2]], -1), Xc


def _observe(rng, X, ang, poses, noise=0.5, outl=0.2, facing=True):
    """tracks f32[T,P,2] with Gaussian noise and a fraction outl of gross outliers (10-60 px
    off, independent per frame); visible: in the image and (facing) on the camera side."""
    uv, Xc = _proj(poses, X)
    vis = (uv[..., 0] >= 0) & (uv[..., 0] < W) & (uv[..., 1] >= 0) & (uv[..., 1] < H)
    if facing:
        nrm = np.einsum("tij,pj->tpi", poses[:, :3, :3],
                        np.stack([np.cos(ang), np.sin(ang), 0 * ang], 1))
        vis &= np.sum(nrm * Xc, -1) < 0
    tr = uv + rng.normal(0, noise, uv.shape)
    bad = rng.random(vis.shape) < outl
    phi, mag = rng.uniform(0, 2 * np.pi, vis.shape), rng.uniform(10, 60, vis.shape)
    tr[bad] += np.stack([mag * np.cos(phi), mag * np.sin(phi)], -1)[bad]
    return tr.astype(np.float32), vis


def _landmarks(rng, poses, px=1.5, deg=1.0, width=0.01):
    """Noisy wrist px, axis direction (toward the elbow), arm width, camera-frame palm normal."""
    wrist = _proj(poses, WRIST[None])[0][:, 0] + rng.normal(0, px, (len(poses), 2))
    c = _proj(poses, np.zeros((1, 3)))[0][:, 0]
    e = _proj(poses, np.array([[0, 0, -0.05]]))[0][:, 0]
    a = np.arctan2(*(e - c).T[::-1]) + np.radians(rng.normal(0, deg, len(poses)))
    axis = 30.0 * np.stack([np.cos(a), np.sin(a)], 1)
    wpx = 2 * K[0, 0] * 0.03 / poses[:, 2, 3] * np.exp(rng.normal(0, width, len(poses)))
    palm = poses[:, :3, :3] @ PALM_OBJ
    return {"wrist_px": wrist, "axis_px": axis, "width_px": wpx}, palm


def _perturb(rng, poses, deg=3.0, m=0.01):
    out = poses.copy()
    for i in range(len(out)):
        w = rng.normal(0, np.radians(deg) / np.sqrt(3), 3)
        out[i, :3, :3] = Rot.from_rotvec(w).as_matrix() @ out[i, :3, :3]
        out[i, :3, 3] += rng.normal(0, m / np.sqrt(3), 3)
    return out


def _lagged(rng, gt, lag=3):
    """A stale initial guess: every frame starts at the truth `lag` frames earlier, + noise."""
    return _perturb(rng, gt[np.maximum(np.arange(len(gt)) - lag, 0)], 1.0, 0.003)


def _terr_mm(a, b):
    return 1000 * np.linalg.norm(a[:, :3, 3] - b[:, :3, 3], axis=1)


def _zaxis_deg(a, b):
    return np.degrees(np.arccos(np.clip(np.sum(a[:, :3, 2] * b[:, :3, 2], 1), -1, 1)))


def _roll_deg(a, b):
    """Signed rotation about the object z axis of a relative to b (deg)."""
    rel = np.swapaxes(b[:, :3, :3], 1, 2) @ a[:, :3, :3]
    return np.degrees(np.arctan2(rel[:, 1, 0] - rel[:, 0, 1], rel[:, 0, 0] + rel[:, 1, 1]))


def _pnp(X, tr, vis, init, flags=cv2.SOLVEPNP_ITERATIVE):
    """Independent per-frame cv2.solvePnP (from init when iterative)."""
    out = init.copy()
    for i in range(len(init)):
        m = vis[i]
        rv, tv = cv2.Rodrigues(init[i, :3, :3])[0], init[i, :3, 3].reshape(3, 1).copy()
        guess = flags == cv2.SOLVEPNP_ITERATIVE
        _, rv, tv = cv2.solvePnP(X[m], tr[i, m].astype(np.float64), K, None, rv, tv, guess,
                                 flags)
        out[i, :3, :3], out[i, :3, 3] = cv2.Rodrigues(rv)[0], tv.ravel()
    return out


# ----------------------------------------------------------------------------- anchors
@pytest.fixture(scope="module")
def outlier_clip():
    rng = np.random.default_rng(11)
    gt = _traj(40, roll_deg=30)
    X, ang = _anchors(rng, 60)
    tr, vis = _observe(rng, X, ang, gt)
    return gt, X, tr, vis, _perturb(rng, gt)


def test_anchors_with_outliers_beat_per_frame_pnp(outlier_clip):
    gt, X, tr, vis, init = outlier_clip
    r = JO.estimate_poses(K, init, ref_frame=0, ref_pose=gt[0], anchors_obj=X, tracks=tr,
                          visible=vis)
    P = r["poses"]
    re, te = rotation_error_deg(P, gt), _terr_mm(P, gt)
    # within 1 deg on 90 % of the frames (worst ~1.1 deg: the roll about the forearm, the
    # least constrained direction for a 3 cm cylinder, drifts far from the reference frame)
    assert np.percentile(re, 90) < 1.0 and re.max() < 1.5, (np.percentile(re, 90), re.max())
    assert np.median(te) < 3.0, np.median(te)
    pnp = _pnp(X, tr, vis, init)
    assert np.median(re) < 0.2 * np.median(rotation_error_deg(pnp, gt))
    assert np.median(te) < 0.2 * np.median(_terr_mm(pnp, gt))
    # even per-frame PnP given only the true inliers is worse than the joint estimate
    pnp_in = _pnp(X, tr, vis & (np.linalg.norm(tr - _proj(gt, X)[0], axis=2) < 3), init)
    assert np.median(re) < np.median(rotation_error_deg(pnp_in, gt))
    pf = r["per_frame"]
    assert set(pf) == {"anchor_rms_px", "anchor_inliers", "wrist_err_px", "axis_err_deg",
                       "width_err", "roll_err_deg"}
    assert all(v.shape == (40,) for v in pf.values())
    assert np.nanmax(pf["anchor_rms_px"]) < 1.2
    true_inl = (vis & (np.linalg.norm(tr - _proj(gt, X)[0], axis=2) < 3)).sum(1)
    assert np.abs(pf["anchor_inliers"] - true_inl).max() <= 1
    assert np.isnan(pf["wrist_err_px"]).all()
    assert np.allclose(P[0], gt[0]) and np.isfinite(r["cost"]) and r["nfev"] > 0
    assert (JO.support(r) > 0.9).all()


def test_scipy_solver_agrees(outlier_clip):
    gt, X, tr, vis, init = outlier_clip
    n = 6                                      # the scipy path is slow (LSMR steps): keep it tiny
    kw = {"ref_frame": 0, "ref_pose": gt[0], "anchors_obj": X, "tracks": tr[:n], "visible": vis[:n]}
    a = JO.estimate_poses(K, init[:n], **kw)["poses"]
    b = JO.estimate_poses(K, init[:n], solver="scipy", max_nfev=30, **kw)["poses"]
    assert rotation_error_deg(a, b).max() < 0.05 and _terr_mm(a, b).max() < 0.1


def test_windows_match_full_solve(outlier_clip):
    gt, X, tr, vis, init = outlier_clip
    kw = {"ref_frame": 0, "ref_pose": gt[0], "anchors_obj": X, "tracks": tr, "visible": vis}
    calls = []
    full = JO.estimate_poses(K, init, **kw)["poses"]
    win = JO.estimate_poses(K, init, window=16, overlap=6, progress=lambda *a: calls.append(a),
                            **kw)["poses"]
    assert calls and calls[-1][0] == calls[-1][1] == len(calls)
    assert rotation_error_deg(full, win).max() < 0.3 and _terr_mm(full, win).max() < 1.0


def test_forearm_rolling_90_deg_is_followed():
    rng = np.random.default_rng(12)
    gt = _traj(40, roll_deg=90)
    X, ang = _anchors(rng, 60)
    tr, vis = _observe(rng, X, ang, gt, outl=0.1)
    r = JO.estimate_poses(K, _lagged(rng, gt), ref_frame=0, ref_pose=gt[0], anchors_obj=X,
                          tracks=tr, visible=vis)
    re = rotation_error_deg(r["poses"], gt)
    # the last frames (one-sided prior, ~25 anchors) are the worst: up to ~2 deg on some seeds
    assert re.max() < 2.5 and np.median(re) < 0.6, (re.max(), np.median(re))
    assert abs(_roll_deg(r["poses"][-1:], r["poses"][:1])[0] - 90) < 2.5


def test_fast_camera_pan_is_followed():
    rng = np.random.default_rng(13)
    gt = _traj(40, pan=1.0)                      # ~6 mm and ~1 deg per frame
    X, ang = _anchors(rng, 60)
    tr, vis = _observe(rng, X, ang, gt, outl=0.1)
    init = _lagged(rng, gt, lag=4)
    assert np.median(_terr_mm(init, gt)) > 15
    r = JO.estimate_poses(K, init, ref_frame=20, ref_pose=gt[20], anchors_obj=X, tracks=tr,
                          visible=vis)
    re, te = rotation_error_deg(r["poses"], gt), _terr_mm(r["poses"], gt)
    assert re.max() < 1.5 and np.median(te) < 3.0, (re.max(), np.median(te))


# ----------------------------------------------------------------------------- landmarks
def test_landmarks_only_recover_centre_and_axis():
    """Wrist + axis + width fix 4 of 6 dof per frame (image position, image direction of the
    forearm, depth). Roll is not checked (unobservable); the out-of-image-plane tilt is only
    weakly observed and is carried from the reference frame by the motion prior."""
    rng = np.random.default_rng(14)
    gt = _traj(40)
    lm, _ = _landmarks(rng, gt)
    init = _perturb(rng, gt, 4.0, 0.015)
    r = JO.estimate_poses(K, init, ref_frame=0, ref_pose=gt[0], **lm)
    P = r["poses"]
    assert np.median(_terr_mm(P, gt)) < 5.0 and _terr_mm(P, gt).max() < 10.0
    assert np.median(_zaxis_deg(P, gt)) < 3.0
    pf = r["per_frame"]
    assert np.nanmax(pf["axis_err_deg"]) < 4 and np.nanmax(pf["wrist_err_px"]) < 6
    assert np.isnan(pf["anchor_rms_px"]).all() and (pf["anchor_inliers"] == 0).all()
    s = JO.support(r)
    assert ((s > 0.4) & (s < 0.8)).all()          # landmark-only support is capped


def test_roll_term_fixes_roll():
    rng = np.random.default_rng(15)
    gt = _traj(30, roll_deg=40)
    lm, palm = _landmarks(rng, gt)
    palm = palm + rng.normal(0, 0.03, palm.shape)
    init = gt @ np.diag([1.0, 1, 1, 1])
    init[:, :3, :3] = gt[:, :3, :3] @ Rot.from_euler("z", 25, degrees=True).as_matrix()
    without = JO.estimate_poses(K, init, **lm)["poses"]
    assert np.median(np.abs(_roll_deg(without, gt))) > 15      # unobservable without palm
    r = JO.estimate_poses(K, init, palm_normal=palm, palm_normal_obj=PALM_OBJ, **lm)
    assert np.abs(_roll_deg(r["poses"], gt)).max() < 4.0
    assert np.nanmax(r["per_frame"]["roll_err_deg"]) < 8


def test_width_term_fixes_depth():
    rng = np.random.default_rng(16)
    gt = _traj(30)
    lm, _ = _landmarks(rng, gt)
    init = gt.copy()
    init[:, :3, 3] *= 1.2                                      # 20 % too far, same image ray
    r = JO.estimate_poses(K, init, **lm)
    z_err = np.abs(r["poses"][:, 2, 3] / gt[:, 2, 3] - 1)
    assert z_err.max() < 0.03, z_err.max()
    assert np.nanmax(np.abs(r["per_frame"]["width_err"])) < 0.05


def test_tilt_term_fixes_the_tilt_out_of_the_image_plane():
    # landmarks only (no reference pose): every start pose drawn in the image plane. The
    # observed tilt (noisy, 5 deg) pulls the estimate to the true one; without it the tilt
    # stays where it started.
    rng = np.random.default_rng(17)
    gt = _traj(30)
    tilt = Rot.from_euler("y", 30, degrees=True).as_matrix()    # hand end 30 deg away
    gt[:, :3, :3] = tilt @ gt[:, :3, :3]
    lm, _ = _landmarks(rng, gt)
    true_tilt = JO.pitch_deg(gt[:, :3, 2], gt[:, :3, 3])
    assert np.abs(true_tilt).min() > 20                          # the clip is tilted
    init = gt.copy()
    for i in range(len(init)):                                   # untilt every start pose
        z, ray = init[i, :3, 2], init[i, :3, 3] / np.linalg.norm(init[i, :3, 3])
        zf = z - (z @ ray) * ray
        ax = np.cross(z, zf / np.linalg.norm(zf))
        ang = np.arcsin(np.linalg.norm(ax))
        R = Rot.from_rotvec(ax / np.linalg.norm(ax) * ang).as_matrix()
        init[i, :3, :3] = R @ init[i, :3, :3]
    assert np.abs(JO.pitch_deg(init[:, :3, 2], init[:, :3, 3])).max() < 1e-6
    obs = true_tilt + rng.normal(0, 5.0, len(gt))
    without = JO.estimate_poses(K, init, **lm)["poses"]
    r = JO.estimate_poses(K, init, pitch_deg=obs, sigma_pitch_deg=10.0, **lm)
    e0 = np.abs(JO.pitch_deg(without[:, :3, 2], without[:, :3, 3]) - true_tilt)
    e1 = np.abs(JO.pitch_deg(r["poses"][:, :3, 2], r["poses"][:, :3, 3]) - true_tilt)
    assert np.median(e0) > 8 and np.median(e1) < 4, (np.median(e0), np.median(e1))
    # NaN observations are skipped; a bad one is one line
    obs[::2] = np.nan
    JO.estimate_poses(K, init, pitch_deg=obs, **lm)
    with pytest.raises(JO.JointError, match="pitch_deg"):
        JO.estimate_poses(K, init, pitch_deg=np.full(len(gt), 95.0), **lm)


# ----------------------------------------------------------------------------- gaps, flips
def test_lost_anchors_are_bridged_by_the_motion_prior():
    rng = np.random.default_rng(17)
    gt = _traj(40)
    X, ang = _anchors(rng, 60)
    tr, vis = _observe(rng, X, ang, gt, outl=0.1)
    vis[15:25] = False
    tr[15:25] = np.nan
    init = _perturb(rng, gt, 2.0, 0.005)
    init[15:25] = init[14]                                      # held through the gap
    r = JO.estimate_poses(K, init, ref_frame=0, ref_pose=gt[0], anchors_obj=X, tracks=tr,
                          visible=vis)
    P = r["poses"]
    assert _terr_mm(P[15:25], gt[15:25]).max() < 6 and rotation_error_deg(P, gt).max() < 2.5
    s = JO.support(r)
    assert (s[15:25] == 0).all() and (np.delete(s, np.arange(15, 25)) > 0.9).all()
    assert (r["per_frame"]["anchor_inliers"][15:25] == 0).all()
    assert np.isnan(r["per_frame"]["anchor_rms_px"][15:25]).all()


def test_near_planar_anchors_no_tilt_flips():
    """A small, nearly planar skin patch facing the camera: per-frame PnP flips the tilt
    between the two planar solutions; the joint estimate stays smooth."""
    rng = np.random.default_rng(3)
    n = 40
    gt = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        u = i / (n - 1)
        cam = Rot.from_euler("zx", [5 * np.sin(2 * np.pi * u), -90 + 4 * np.cos(2 * np.pi * u)],
                             degrees=True)
        gt[i, :3, :3] = (cam * BASE).as_matrix()
        gt[i, :3, 3] = [0.01 * np.sin(2 * np.pi * u), 0.0, 0.55]
    X, ang = _anchors(rng, 40, (-np.pi / 2 - 0.5, -np.pi / 2 + 0.5))
    tr, vis = _observe(rng, X, ang, gt, outl=0.0, facing=False)

    def max_tilt_step(P):
        return _zaxis_deg(P[1:], P[:-1]).max()

    pnp = _pnp(X, tr, vis, gt, cv2.SOLVEPNP_SQPNP)
    assert max_tilt_step(pnp) > 10                              # per-frame PnP flips
    r = JO.estimate_poses(K, pnp, ref_frame=0, ref_pose=gt[0], anchors_obj=X, tracks=tr,
                          visible=vis)
    assert max_tilt_step(r["poses"]) < 2.5 * max_tilt_step(gt) + 0.5
    # smooth, but the patch observes its rotation weakly: slow drift of a few degrees remains
    assert rotation_error_deg(r["poses"], gt).max() < 8


def test_missing_observations_short_clips_and_soft_reference():
    rng = np.random.default_rng(18)
    gt = _traj(40)
    lm, _ = _landmarks(rng, gt)
    lm["wrist_px"][3] = np.nan
    lm["width_px"][4] = np.nan
    lm["axis_px"][5] = 0.0                                      # zero length: no direction
    conf = np.ones(40)
    conf[6] = 0.0
    r = JO.estimate_poses(K, _perturb(rng, gt, 1.0, 0.003), width_conf=conf, **lm)
    pf = r["per_frame"]
    assert np.isnan(pf["wrist_err_px"][3]) and np.isnan(pf["width_err"][4])
    assert np.isnan(pf["axis_err_deg"][5]) and np.isnan(pf["width_err"][6])  # conf 0: dropped
    assert np.isnan(pf["roll_err_deg"]).all()
    X, ang = _anchors(rng, 60)
    tr, vis = _observe(rng, X, ang, gt, outl=0.0)
    for n in (1, 2):                                            # no motion-prior triples
        r = JO.estimate_poses(K, _perturb(rng, gt[:n]), anchors_obj=X, tracks=tr[:n],
                              visible=vis[:n])
        assert rotation_error_deg(r["poses"], gt[:n]).max() < 2.5
    r = JO.estimate_poses(K, _perturb(rng, gt), ref_frame=5, ref_pose=gt[5],
                          ref_sigma=(0.001, 0.1), anchors_obj=X, tracks=tr, visible=vis)
    assert rotation_error_deg(r["poses"][5], gt[5]) < 0.2
    assert _terr_mm(r["poses"][5:6], gt[5:6])[0] < 0.5


# ----------------------------------------------------------------------------- errors
def test_support_formula():
    nan = np.full(2, np.nan)
    res = {"per_frame": {"anchor_inliers": np.array([12.0, 0.0]), "wrist_err_px": nan,
                         "axis_err_deg": nan, "width_err": nan, "roll_err_deg": nan,
                         "anchor_rms_px": nan}}
    assert np.allclose(JO.support(res), [1.0, 0.0])
    res["per_frame"]["wrist_err_px"] = np.array([np.nan, 0.0])
    assert np.allclose(JO.support(res), [1.0, 0.2])


@pytest.mark.parametrize("kw, match", [
    ({"K": np.eye(2)}, "K"),
    ({"init": np.zeros((3, 4, 4))}, r"init\[0\]"),
    ({"init": np.eye(4)}, "init"),
    ({"tracks": np.zeros((3, 5, 2))}, "tracks"),
    ({"anchors_obj": None}, "anchors_obj and tracks"),
    ({"visible": np.ones((3, 5), bool)}, "visible"),
    ({"ref_frame": 0}, "ref_frame and ref_pose"),
    ({"ref_frame": 7, "ref_pose": np.eye(4)}, "ref_frame"),
    ({"ref_frame": 0, "ref_pose": np.ones((4, 4))}, "ref_pose"),
    ({"sigma_px": 0.0}, "sigma_px"),
    ({"loss": "l2"}, "loss"),
    ({"solver": "dense"}, "solver"),
    ({"window": 2}, "window"),
    ({"window": 3, "overlap": 3}, "overlap"),
    ({"wrist_px": np.zeros((2, 2))}, "wrist_px"),
    ({"wrist_px": np.zeros((3, 2)), "wrist_conf": [0, 2, 0]}, "wrist_conf"),
    ({"palm_normal": np.ones((3, 3))}, "palm_normal_obj"),
    ({"anchors_obj": None, "tracks": None, "visible": None}, "no observations"),
    ({"max_nfev": 0}, "max_nfev"),
])
def test_bad_inputs_raise_joint_error(kw, match):
    base = {"K": K, "init": np.repeat(_traj(1), 3, 0), "anchors_obj": np.zeros((4, 3)),
                "tracks": np.zeros((3, 4, 2)), "visible": None}
    base.update(kw)
    with pytest.raises(JO.JointError, match=match) as ei:
        JO.estimate_poses(base.pop("K"), base.pop("init"), **base)
    assert "\n" not in str(ei.value) and isinstance(ei.value, ValueError)


def test_support_bad_input():
    with pytest.raises(JO.JointError, match="support"):
        JO.support({"poses": None})


def test_an_observation_of_confidence_zero_is_ignored_whatever_its_value():
    """joint_pose hands observations of confidence 0 to the solver as NaN (so their values are
    not in its memo key): the solve is the same either way, and with any other value."""
    rng = np.random.default_rng(21)
    gt = _traj(24)
    lm, palm = _landmarks(rng, gt)
    init = _perturb(rng, gt, 3.0, 0.01)
    T = len(gt)
    conf = {k: np.where(np.arange(T) % 5 == 2, 0.0, 0.9) for k in ("wrist", "axis", "width")}
    kw = dict(wrist_px=lm["wrist_px"], wrist_conf=conf["wrist"], axis_px=lm["axis_px"],
              axis_conf=conf["axis"], width_px=lm["width_px"], width_conf=conf["width"],
              palm_normal=palm, palm_conf=conf["wrist"], palm_normal_obj=PALM_OBJ)
    ref = JO.estimate_poses(K, init, ref_frame=0, ref_pose=gt[0], **kw)
    off = np.arange(T) % 5 == 2
    for other in ("nan", "moved"):
        kw2 = dict(kw)
        for v, c in (("wrist_px", "wrist_conf"), ("axis_px", "axis_conf"),
                     ("width_px", "width_conf"), ("palm_normal", "palm_conf")):
            x = np.array(kw[v], np.float64)
            x[off] = np.nan if other == "nan" else x[off] * 1.3 + 7.0
            kw2[v] = x
        got = JO.estimate_poses(K, init, ref_frame=0, ref_pose=gt[0], **kw2)
        np.testing.assert_array_equal(got["poses"], ref["poses"])
        for k in ref["per_frame"]:
            np.testing.assert_array_equal(got["per_frame"][k], ref["per_frame"][k])
        assert got["cost"] == ref["cost"] and got["nfev"] == ref["nfev"]
