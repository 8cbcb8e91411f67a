"""Per-frame bracelet pose from 2D skin tracks: lift, PnP, fill-in, bilateral smoothing.

Supplement Sec. A of the paper: anchors x_1^i in the reference frame are lifted with the depth
map D_1, intrinsics K and the user's placement P_1 to object-frame points
``X^i = P_1^-1 (D_1(x^i) K^-1 [x^i, 1])``; each frame's pose P_t minimises the reprojection
error ``sum_i |pi(K P_t X^i) - x_t^i|^2`` (RANSAC + SQPnP, then Levenberg-Marquardt on the
inliers); finally translation and quaternion are smoothed by a bilateral filter.

Conventions
* Camera: OpenCV (x right, y down, z forward); K f64[3,3] px with integer pixel centres; points
  are (x, y) = (column, row) px; depth is z-depth in metres (never ray length).
* Poses are f64[4,4] rigid object-to-camera matrices, metres: ``X_cam = R X_obj + t``.
* Fixed letters: T frames, P tracks. Quaternions (scipy order x, y, z, w) are internal only.

Every problem a caller can cause raises :class:`PoseError` (a ``ValueError``) with one line.
``cv2`` and ``scipy`` are imported inside functions so importing this module is cheap.
"""

from __future__ import annotations

import math

import numpy as np

from stages.common.camera import check_K, check_pose, unproject

FLAG_SOLVED, FLAG_INTERP, FLAG_HELD = 0, 1, 2
MIN_SPREAD = 0.02   # degenerate-PnP guard: 2nd/1st singular value of centred inlier points
AMBIGUITY_CHI2 = 4.0  # the pose continuing the trajectory wins unless its squared error is this
                      # many noise variances above the global fit (see _prefer_near)


class PoseError(ValueError):
    """A pose input problem the caller can fix (bad shape, too few points, nothing solvable)."""


# ----------------------------------------------------------------------------- checks
def _arr(x, shape: tuple, name: str, dtype=np.float64) -> np.ndarray:
    """``x`` as ``dtype`` with ``shape`` (None = any size) or PoseError naming both shapes."""
    a = np.asarray(x, dtype=dtype)
    if a.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, a.shape)):
        want = "(" + ", ".join("?" if s is None else str(s) for s in shape) + ")"
        raise PoseError(f"{name}: expected shape {want}, got {tuple(a.shape)}")
    return a


# ----------------------------------------------------------------------------- geometry
def sample_depth(depth, pts) -> np.ndarray:
    """Bilinear z-depth at sub-pixel points.

    depth: f32[H,W] z-depth (m), pixel [i, j] centred on (x, y) = (j, i). pts: f[P,2] (x, y) px.
    Returns f32[P] m; NaN where a point is non-finite or outside [0, W-1] x [0, H-1], or where a
    neighbour that carries bilinear weight is non-finite or <= 0 (a neighbour with weight exactly 0,
    e.g. at an integer coordinate, is not read).
    """
    d = np.asarray(depth, dtype=np.float64)
    if d.ndim != 2 or d.shape[0] < 1 or d.shape[1] < 1:
        raise PoseError(f"depth: expected shape (H, W), got {tuple(d.shape)}")
    p = _arr(pts, (None, 2), "pts")
    h, w = d.shape
    x, y = p[:, 0], p[:, 1]
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(x) & np.isfinite(y) & (x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1)
    xs, ys = np.where(ok, x, 0.0), np.where(ok, y, 0.0)
    x0 = np.minimum(np.floor(xs).astype(int), max(w - 2, 0))
    y0 = np.minimum(np.floor(ys).astype(int), max(h - 2, 0))
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    fx, fy = xs - x0, ys - y0
    out = np.zeros(len(p))
    for yi, xi, wt in ((y0, x0, (1 - fx) * (1 - fy)), (y0, x1, fx * (1 - fy)),
                       (y1, x0, (1 - fx) * fy), (y1, x1, fx * fy)):
        v = d[yi, xi]
        used = wt > 0
        with np.errstate(invalid="ignore"):
            ok &= ~used | (np.isfinite(v) & (v > 0))
        out += np.where(used, wt * np.nan_to_num(v), 0.0)
    return np.where(ok, out, np.nan).astype(np.float32)


def lift(pts, z, K, pose) -> np.ndarray:
    """Back-project pixels with z-depth to the object frame: ``X = pose^-1 (z K^-1 [x, y, 1])``.

    pts: f[P,2] (x, y) px; z: f[P] z-depth (m); K: f64[3,3] px; pose: f64[4,4] object-to-camera.
    Returns f64[P,3] m in the object frame; rows with non-finite input or z <= 0 are NaN.
    """
    p = _arr(pts, (None, 2), "pts")
    zz = _arr(z, (len(p),), "z")
    k, T = check_K(K, error=PoseError), check_pose(pose, error=PoseError)
    with np.errstate(invalid="ignore"):
        zz = np.where(np.isfinite(zz) & (zz > 0), zz, np.nan)
    xc = unproject(k, p, zz, reciprocal=True)               # [P,3]; reciprocal: its old bytes
    return (xc - T[:3, 3]) @ T[:3, :3]                      # R^T (X_cam - t), row-wise


def project(X_obj, K, pose) -> np.ndarray:
    """Pinhole projection of object-frame points. X_obj: f[P,3] m; K f64[3,3]; pose f64[4,4].

    Returns f64[P,2] (x, y) px; NaN for non-finite points or points with camera z <= 0.
    """
    X = _arr(X_obj, (None, 3), "X_obj")
    k, T = check_K(K, error=PoseError), check_pose(pose, error=PoseError)
    xc = X @ T[:3, :3].T + T[:3, 3]
    uvw = xc @ k.T
    with np.errstate(invalid="ignore", divide="ignore"):
        uv = uvw[:, :2] / uvw[:, 2:3]
        return np.where((xc[:, 2] > 0)[:, None], uv, np.nan)


def _to_pose(rvec, tvec) -> np.ndarray:
    import cv2

    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, np.float64).reshape(3, 1))[0]
    T[:3, 3] = np.asarray(tvec, np.float64).reshape(3)
    return T


def _reproj(X, uv, K, T) -> np.ndarray:
    """f64[P] reprojection error (px), inf where the point is behind the camera."""
    e = np.linalg.norm(project(X, K, T) - uv, axis=1)
    return np.where(np.isfinite(e), e, np.inf)


def _spread_ok(a: np.ndarray, min_spread: float) -> bool:
    """True unless the points a f[N,D] are (nearly) collinear or coincident."""
    c = a - a.mean(axis=0)
    s = np.linalg.svd(c, compute_uv=False)
    return bool(s[0] > 0 and s[1] / s[0] >= min_spread)


def _refine(X, uv, K, rvec, tvec, idx, ransac_px, min_inliers):
    """LM on the points ``idx``, re-select inliers (error <= ransac_px), LM once more if they
    changed. Returns (pose f64[4,4], inlier bool[N], errors f64[N] px) or None."""
    import cv2

    for _ in range(2):
        try:
            rvec, tvec = cv2.solvePnPRefineLM(X[idx].reshape(-1, 1, 3), uv[idx].reshape(-1, 1, 2),
                                              K, None, rvec.copy(), tvec.copy())
        except cv2.error:
            return None
        if not (np.isfinite(rvec).all() and np.isfinite(tvec).all()):
            return None
        T = _to_pose(rvec, tvec)
        err = _reproj(X, uv, K, T)
        mask = err <= ransac_px
        new = np.flatnonzero(mask)
        if len(new) < min_inliers:
            return None
        if np.array_equal(new, idx):
            break
        idx = new
    return T, mask, err


def _valid(res, X, uv, min_spread) -> bool:
    """Degenerate-PnP guard: finite pose, every inlier in front of the camera (z > 0), and
    inliers that are neither collinear nor coincident in 3D or in the image."""
    if res is None:
        return False
    T, mask, _ = res
    zc = X[mask] @ T[:3, :3].T + T[:3, 3]
    return bool(np.isfinite(T).all() and (zc[:, 2] > 0).all()
                and _spread_ok(X[mask], min_spread) and _spread_ok(uv[mask], min_spread))


def _prefer_near(near, best) -> bool:
    """True if the prior-started fit ``near`` is statistically as good as the global ``best``:
    about as many inliers, and a sum of squared errors over the union of both inlier sets
    (errors capped at the inlier threshold) at most ``AMBIGUITY_CHI2`` noise variances above
    best's, the variance estimated from best's inliers."""
    union = near[1] | best[1]
    cap = max(float(best[2][best[1]].max()), 1e-9)
    sse = [float(np.sum(np.minimum(r[2][union], cap) ** 2)) for r in (near, best)]
    dof = max(int(best[1].sum()) - 6, 1)
    var = max(float(np.sum(best[2][best[1]] ** 2)) / dof, 1e-12)
    return bool(near[1].sum() >= 0.9 * best[1].sum() and sse[0] - sse[1] <= AMBIGUITY_CHI2 * var)


def _solve_frame(X, uv, K, ransac_px, min_inliers, confidence, iters, min_spread, prior):
    """PnP for one frame. X f64[N,3] m, uv f64[N,2] px (usable points only); prior: f64[4,4]
    pose of the nearest solved frame (toward the reference) or None.

    Candidates: RANSAC-SQPnP + LM (the global least-squares fit), and LM started from ``prior``
    on the RANSAC inliers (the local fit that continues the trajectory). The prior's candidate
    wins unless it fits significantly worse (:func:`_prefer_near`): near-planar anchor sets have
    two poses that reproject almost equally well (the planar flip ambiguity), and continuity
    picks the right one.
    Returns (pose f64[4,4], inlier bool[N], errors f64[N] px) or None when the frame fails
    (too few inliers, non-finite, inliers behind the camera, degenerate point geometry).
    """
    import cv2

    n = len(X)
    if n < max(min_inliers, 4) or not _spread_ok(X, min_spread) or not _spread_ok(uv, min_spread):
        return None
    try:
        ok, rvec, tvec, inl = cv2.solvePnPRansac(
            X.reshape(-1, 1, 3), uv.reshape(-1, 1, 2), K, None, iterationsCount=int(iters),
            reprojectionError=float(ransac_px), confidence=float(confidence),
            flags=cv2.SOLVEPNP_SQPNP)
    except cv2.error:
        return None
    if not ok or inl is None or len(inl) < min_inliers:
        return None
    idx = inl.reshape(-1)
    best = _refine(X, uv, K, rvec, tvec, idx, ransac_px, min_inliers)
    best = best if _valid(best, X, uv, min_spread) else None
    if prior is not None:
        rv0 = cv2.Rodrigues(prior[:3, :3])[0]
        near = _refine(X, uv, K, rv0, prior[:3, 3].reshape(3, 1).copy(), idx, ransac_px,
                       min_inliers)
        if _valid(near, X, uv, min_spread) and (best is None or _prefer_near(near, best)):
            best = near
    return best


def solve_poses(obj, tracks, visible, K, *, ref_frame: int, ref_pose, ransac_px: float = 2.0,
                min_inliers: int = 6, confidence: float = 0.999, iters: int = 200,
                min_spread: float = MIN_SPREAD, use_prior: bool = True) -> dict:
    """Object-to-camera pose per frame from tracked anchors (PnP), with fill-in of failed frames.

    obj: f64[P,3] object-frame anchors (m; rows with NaN are unusable). tracks: f32[T,P,2] (x, y)
    px; visible: bool[T,P]; K: f64[3,3] px. ref_frame: the placement frame, whose pose is
    ``ref_pose`` f64[4,4] (the user's P_1, used as is; its inliers / reprojection are still
    reported). ransac_px: RANSAC and final inlier threshold (px); min_inliers: fewest inliers of
    a solved frame; confidence, iters: RANSAC settings; min_spread: degenerate-geometry guard,
    the smallest allowed ratio of the 2nd to the 1st singular value of the centred inlier points
    (3D and 2D; rejects collinear / coincident sets, 0 disables). use_prior: also refine from
    the last solved neighbour (frames are solved outward from ref_frame, forward then backward)
    and keep that solution unless it fits clearly worse; this resolves the two-fold planar
    ambiguity by continuity (False: every frame independent).

    Per frame: ``cv2.solvePnPRansac`` (SQPnP) on the usable visible points, then
    ``cv2.solvePnPRefineLM`` on the inliers (repeated once on the refreshed inlier set). A frame
    fails with fewer than ``min_inliers`` inliers, a non-finite pose, an inlier at camera z <= 0,
    or degenerate geometry. Failed frames between solved ones are interpolated (translation
    linear, rotation slerp; flag 1); before the first / after the last solved frame the nearest
    solved pose is held (flag 2).

    Returns {"poses": f64[T,4,4], "inliers": i32[T] inlier count (0 where failed),
    "inlier_mask": bool[T,P], "reproj_px": f32[T] median inlier reprojection error (NaN where
    failed), "flag": u8[T] (0 solved, 1 interpolated, 2 held), "usable": i32[T] usable visible
    points per frame}. PoseError if ref_frame has fewer than ``min_inliers`` usable points.
    """
    from scipy.spatial.transform import Rotation, Slerp

    X = _arr(obj, (None, 3), "obj")
    p = len(X)
    tr = _arr(tracks, (None, p, 2), "tracks")
    t_n = tr.shape[0]
    vis = _arr(visible, (t_n, p), "visible", dtype=bool)
    k = check_K(K, error=PoseError)
    ref_T = check_pose(ref_pose, "ref_pose", error=PoseError)
    if t_n < 1:
        raise PoseError("tracks: no frames (T = 0)")
    if isinstance(ref_frame, bool) or not isinstance(ref_frame, (int, np.integer)) \
            or not 0 <= ref_frame < t_n:
        raise PoseError(f"ref_frame: expected an int in 0..{t_n - 1}, got {ref_frame!r}")
    if not ransac_px > 0 or int(min_inliers) < 3 or not 0 < confidence < 1 or int(iters) < 1:
        raise PoseError(f"solve_poses: need ransac_px > 0, min_inliers >= 3, 0 < confidence < 1,"
                        f" iters >= 1; got {ransac_px}, {min_inliers}, {confidence}, {iters}")
    min_inliers = int(min_inliers)
    usable = vis & np.isfinite(tr).all(axis=2) & np.isfinite(X).all(axis=1)[None]

    poses = np.tile(np.eye(4), (t_n, 1, 1))
    inl_mask = np.zeros((t_n, p), bool)
    reproj = np.full(t_n, np.nan, np.float32)
    solved = np.zeros(t_n, bool)
    order = [ref_frame, *range(ref_frame + 1, t_n), *range(ref_frame - 1, -1, -1)]
    prior = ref_T
    for t in order:
        if t == ref_frame - 1:
            prior = ref_T                                   # backward pass starts at the ref
        idx = np.flatnonzero(usable[t])
        if t == ref_frame:
            if len(idx) < min_inliers:
                raise PoseError(f"solve_poses: reference frame {t} has {len(idx)} usable anchors "
                                f"(visible, with finite 3D point); need >= {min_inliers}")
            err = _reproj(X[idx], tr[t, idx], k, ref_T)
            m = err <= ransac_px
            poses[t], solved[t] = ref_T, True
        else:
            res = _solve_frame(X[idx], tr[t, idx], k, ransac_px, min_inliers, confidence,
                               iters, min_spread, prior if use_prior else None)
            if res is None:
                continue
            poses[t], m, err = res
            solved[t] = True
            prior = poses[t]
        inl_mask[t, idx[m]] = True
        if m.any():
            reproj[t] = np.median(err[m])

    flag = np.where(solved, FLAG_SOLVED, FLAG_INTERP).astype(np.uint8)
    s = np.flatnonzero(solved)                              # never empty: ref_frame is solved
    flag[: s[0]] = FLAG_HELD
    flag[s[-1] + 1:] = FLAG_HELD
    poses[: s[0]] = poses[s[0]]
    poses[s[-1] + 1:] = poses[s[-1]]
    gap = np.flatnonzero(flag == FLAG_INTERP)
    if len(gap):
        slerp = Slerp(s.astype(float), Rotation.from_matrix(poses[s, :3, :3]))
        poses[gap, :3, :3] = slerp(gap.astype(float)).as_matrix()
        for c in range(3):
            poses[gap, c, 3] = np.interp(gap, s, poses[s, c, 3])
    return {"poses": poses, "inliers": inl_mask.sum(axis=1).astype(np.int32),
            "inlier_mask": inl_mask, "reproj_px": reproj, "flag": flag,
            "usable": usable.sum(axis=1).astype(np.int32)}


# ----------------------------------------------------------------------------- smoothing
def bilateral_filter(poses, *, sigma_t: float = 2.0, sigma_trans: float = 0.01,
                     sigma_rot_deg: float = 5.0, radius: int | None = None,
                     weights=None, edges: str = "reflect") -> np.ndarray:
    """Edge-preserving temporal smoothing of poses (the paper's bilateral filter on T and q).

    poses: f64[T,4,4] object-to-camera. For frame t and k in [t-r, t+r] (r = radius or
    ceil(3 sigma_t); edge frames use the part of the window inside the clip) the weight is
    ``exp(-(k-t)^2 / (2 sigma_t^2)) * exp(-d^2 / (2 sigma^2)) * weights[k]``; translation uses
    d = |t_k - t_t| (m) with sigma_trans, rotation d = angle(R_k, R_t) (deg) with sigma_rot_deg
    and averages quaternions sign-aligned to q_t, then normalises. weights: optional f[T] >= 0
    per-frame confidence (e.g. 0.1 for interpolated frames). A frame whose window weights sum to
    0 keeps its pose. Returns f64[T,4,4].

    edges: "reflect" pads the clip at both ends with poses point-reflected through the end
    pose (t' = 2 t_0 - t_k, R' = R_0 R_k^T R_0), so a motion that is steady at a clip's end is
    not dragged toward the interior (a one-sided window lags by ~sigma_t frames of motion);
    "shrink" uses only the part of the window inside the clip.
    """
    from scipy.spatial.transform import Rotation

    if edges not in ("reflect", "shrink"):
        raise PoseError(f"edges: expected 'reflect' or 'shrink', got {edges!r}")
    P = _arr(poses, (None, 4, 4), "poses")
    if edges == "reflect" and len(P) > 1 and np.isfinite(P).all():
        r = int(math.ceil(3 * sigma_t)) if radius is None else int(radius)
        if r > 0:
            n = len(P)
            wk = np.ones(n) if weights is None else _arr(weights, (n,), "weights")
            j = np.minimum(np.arange(1, r + 1), n - 1)
            left = [_reflect(P[0], P[i]) for i in j[::-1]]
            right = [_reflect(P[-1], P[n - 1 - i]) for i in j]
            padded = np.concatenate([np.stack(left), P, np.stack(right)])
            wpad = np.concatenate([wk[j[::-1]], wk, wk[n - 1 - j]])
            out = bilateral_filter(padded, sigma_t=sigma_t, sigma_trans=sigma_trans,
                                   sigma_rot_deg=sigma_rot_deg, radius=r, weights=wpad,
                                   edges="shrink")
            return out[r:r + n]
    t_n = len(P)
    if not np.isfinite(P).all():
        raise PoseError("poses: contains non-finite values")
    if not (sigma_t > 0 and sigma_trans > 0 and sigma_rot_deg > 0):
        raise PoseError(f"bilateral_filter: sigmas must be > 0, got sigma_t={sigma_t}, "
                        f"sigma_trans={sigma_trans}, sigma_rot_deg={sigma_rot_deg}")
    r = int(math.ceil(3 * sigma_t)) if radius is None else int(radius)
    if r < 0:
        raise PoseError(f"radius: expected >= 0, got {radius}")
    wk = np.ones(t_n) if weights is None else _arr(weights, (t_n,), "weights")
    if not (np.isfinite(wk).all() and (wk >= 0).all()):
        raise PoseError("weights: expected finite values >= 0")
    if t_n == 0:
        return P.copy()
    rot = Rotation.from_matrix(P[:, :3, :3])
    q = rot.as_quat()                                       # [T,4] x y z w
    tt = P[:, :3, 3]
    R = rot.as_matrix()
    acc_t, sw_t = np.zeros((t_n, 3)), np.zeros(t_n)
    acc_q, sw_q = np.zeros((t_n, 4)), np.zeros(t_n)
    centre = np.arange(t_n)
    for o in range(-r, r + 1):
        k = centre + o
        ok = (k >= 0) & (k < t_n)
        c, k = centre[ok], k[ok]
        g = math.exp(-o * o / (2 * sigma_t ** 2)) * wk[k]
        dt = np.linalg.norm(tt[k] - tt[c], axis=1)
        w_t = g * np.exp(-dt ** 2 / (2 * sigma_trans ** 2))
        acc_t[c] += w_t[:, None] * tt[k]
        sw_t[c] += w_t
        da = rotation_error_deg(R[k], R[c])
        w_q = g * np.exp(-da ** 2 / (2 * sigma_rot_deg ** 2))
        qk = q[k] * np.where((q[k] * q[c]).sum(axis=1) < 0, -1.0, 1.0)[:, None]
        acc_q[c] += w_q[:, None] * qk
        sw_q[c] += w_q
    out = P.copy()
    has_t = sw_t > 0
    out[has_t, :3, 3] = acc_t[has_t] / sw_t[has_t, None]
    nq = np.linalg.norm(acc_q, axis=1)
    has_q = (sw_q > 0) & (nq > 1e-12)
    out[has_q, :3, :3] = Rotation.from_quat(acc_q[has_q] / nq[has_q, None]).as_matrix()
    out[:, 3] = [0, 0, 0, 1]
    return out


def _reflect(P0: np.ndarray, Pk: np.ndarray) -> np.ndarray:
    """The pose point-reflected through P0: translation 2 t0 - tk, rotation R0 Rk^T R0."""
    out = np.eye(4)
    out[:3, :3] = P0[:3, :3] @ Pk[:3, :3].T @ P0[:3, :3]
    out[:3, 3] = 2.0 * P0[:3, 3] - Pk[:3, 3]
    return out


# ----------------------------------------------------------------------------- errors
def rotation_error_deg(Ra, Rb) -> np.ndarray:
    """Geodesic angle (deg) between rotations Ra, Rb f[...,3,3] (or [...,4,4] poses); f64[...].

    Uses atan2(|axis|, cos) of Ra^T Rb, accurate for tiny and near-180-degree angles alike.
    """
    a, b = np.asarray(Ra, np.float64), np.asarray(Rb, np.float64)
    a = a[..., :3, :3] if a.shape[-2:] == (4, 4) else a
    b = b[..., :3, :3] if b.shape[-2:] == (4, 4) else b
    if a.shape[-2:] != (3, 3) or b.shape[-2:] != (3, 3):
        raise PoseError(f"rotation_error_deg: expected [...,3,3], got {a.shape} and {b.shape}")
    m = np.swapaxes(a, -1, -2) @ b
    cos = (np.trace(m, axis1=-2, axis2=-1) - 1) / 2
    v = np.stack([m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0],
                  m[..., 1, 0] - m[..., 0, 1]], axis=-1)
    return np.degrees(np.arctan2(np.linalg.norm(v, axis=-1) / 2, cos))


def translation_error(ta, tb) -> np.ndarray:
    """Euclidean distance (m) between translations f[...,3] (or the translations of [...,4,4])."""
    a, b = np.asarray(ta, np.float64), np.asarray(tb, np.float64)
    a = a[..., :3, 3] if a.shape[-2:] == (4, 4) else a
    b = b[..., :3, 3] if b.shape[-2:] == (4, 4) else b
    if a.shape[-1] != 3 or b.shape[-1] != 3:
        raise PoseError(f"translation_error: expected [...,3], got {a.shape} and {b.shape}")
    return np.linalg.norm(a - b, axis=-1)
