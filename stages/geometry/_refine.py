"""Drift-free anchor measurement against the placement frame ("model-based KLT").

Frame-to-frame KLT accumulates a little error per frame, and on skin, whose texture is faint
next to its shading, that drift reaches pixels within a second. Here each frame is instead
matched against the placement frame I_ref warped to the frame's current pose estimate:

1. W_t(x) = I_ref(pi_ref(S_t(x))): every pixel x near the anchors is cast onto the forearm
   proxy (the cylinder coaxial with the bracelet) at the pose estimate P_t, and the hit point
   is looked up in the placement frame (pose P_ref). Both images are the shading-invariant
   texture (`_track.shading_invariant`), so the roll-dependent shading does not bias LK.
2. Anchor i's texture lies in W_t at pi_t(Y_i), Y_i being the proxy's surface point under the
   anchor at the placement frame. LK from W_t to I_t, started there, finds where that texture
   actually is in I_t: a measurement whose error does not grow with time.

A wrong proxy radius or pose estimate only deforms the template a little; the match is still
of the same skin texture. Anchors on the far side of the proxy or near its silhouette are
not measured.
"""

from __future__ import annotations

import numpy as np


def _cast(K, P, radius, z_range, xs, ys):
    """Object-frame hit points f64[M,3] (NaN where missed) of pixel rays (xs, ys) on the proxy."""
    from stages.common.camera import unproject
    from stages.common.proxy import cylinder_hits

    pts = np.stack([xs, ys], axis=1).astype(np.float64)
    z = cylinder_hits(K, P, radius, z_range, pts)
    Xc = unproject(K, pts, z)
    return (Xc - P[:3, 3]) @ P[:3, :3]


def _project(K, P, X):
    Xc = X @ P[:3, :3].T + P[:3, 3]
    with np.errstate(invalid="ignore", divide="ignore"):
        u = K[0, 0] * Xc[:, 0] / Xc[:, 2] + K[0, 2]
        v = K[1, 1] * Xc[:, 1] / Xc[:, 2] + K[1, 2]
    return np.stack([u, v], 1), Xc


def facing(P, Y, radius, min_cos: float = 0.35) -> np.ndarray:
    """bool[P]: proxy points Y (object frame, on the side surface) facing the camera at pose P
    at least `min_cos` (cosine between the outward normal and the direction to the camera)."""
    n = np.zeros_like(Y)
    n[:, :2] = Y[:, :2] / max(radius, 1e-12)
    nc = n @ P[:3, :3].T
    Xc = Y @ P[:3, :3].T + P[:3, 3]
    d = -Xc / np.linalg.norm(Xc, axis=1, keepdims=True)
    return np.sum(nc * d, axis=1) >= min_cos


def warp_reference(ref_tex, K, P_ref, P_t, radius, z_range, box):
    """u8[h,w] the placement frame's texture seen at pose P_t over `box` (x0, y0, x1, y1), and
    bool[h,w] where the proxy was hit (elsewhere the template is 128, no texture)."""
    import cv2

    x0, y0, x1, y1 = box
    ys, xs = np.mgrid[y0:y1, x0:x1]
    X = _cast(K, P_t, radius, z_range, xs.ravel(), ys.ravel())
    uv, _ = _project(K, P_ref, X)
    hit = np.isfinite(uv).all(1)
    mx = np.where(hit, uv[:, 0], -1e4).astype(np.float32).reshape(ys.shape)
    my = np.where(hit, uv[:, 1], -1e4).astype(np.float32).reshape(ys.shape)
    out = cv2.remap(ref_tex, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                    borderValue=128)
    return out, hit.reshape(ys.shape)


def measure(ref_tex, cur_tex, K, P_ref, P_t, Y, radius, z_range, *, win: int = 21,
            levels: int = 3, fb_thresh: float = 0.5, min_cos: float = 0.35, pad: int = 24):
    """Anchor positions f32[P,2] in the current frame (NaN where not measured), bool[P] ok.

    ref_tex/cur_tex: u8[H,W] shading-invariant textures of the placement and current frame;
    P_ref, P_t: placement pose and current estimate; Y: f64[P,3] proxy points under the
    anchors at the placement frame (NaN rows are skipped)."""
    import cv2

    H, W = cur_tex.shape
    Pn = len(Y)
    out = np.full((Pn, 2), np.nan, np.float32)
    ok = np.zeros(Pn, bool)
    good = np.isfinite(Y).all(1)
    if not good.any():
        return out, ok
    good &= facing(P_t, np.nan_to_num(Y), radius, min_cos)
    start, _ = _project(K, P_t, np.nan_to_num(Y))
    good &= np.isfinite(start).all(1)
    good &= (start[:, 0] >= 0) & (start[:, 0] <= W - 1) & (start[:, 1] >= 0) & (start[:, 1] <= H - 1)
    idx = np.flatnonzero(good)
    if len(idx) == 0:
        return out, ok
    s = start[idx]
    x0 = int(max(0, np.floor(s[:, 0].min()) - pad))
    y0 = int(max(0, np.floor(s[:, 1].min()) - pad))
    x1 = int(min(W, np.ceil(s[:, 0].max()) + pad + 1))
    y1 = int(min(H, np.ceil(s[:, 1].max()) + pad + 1))
    tmpl, hit = warp_reference(ref_tex, K, P_ref, P_t, radius, z_range, (x0, y0, x1, y1))
    cur = np.ascontiguousarray(cur_tex[y0:y1, x0:x1])
    pa = (s - [x0, y0]).astype(np.float32).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 0.005)
    lk = dict(winSize=(win, win), maxLevel=levels - 1, criteria=crit)
    pb, st1, _ = cv2.calcOpticalFlowPyrLK(tmpl, cur, pa, None, **lk)
    pr, st2, _ = cv2.calcOpticalFlowPyrLK(cur, tmpl, pb, None, **lk)
    pb, pr = pb.reshape(-1, 2), pr.reshape(-1, 2)
    fb = np.linalg.norm(pr - pa.reshape(-1, 2), axis=1)
    r = win // 2
    hx = np.clip(np.rint(pa[:, 0, 0]).astype(int), 0, hit.shape[1] - 1)
    hy = np.clip(np.rint(pa[:, 0, 1]).astype(int), 0, hit.shape[0] - 1)
    full = np.array([hit[max(0, y - r):y + r + 1, max(0, x - r):x + r + 1].mean()
                     for x, y in zip(hx, hy)])
    m = st1.ravel().astype(bool) & st2.ravel().astype(bool) & (fb <= fb_thresh) & (full > 0.95)
    m &= np.isfinite(pb).all(1)
    out[idx[m]] = pb[m] + [x0, y0]
    ok[idx[m]] = True
    return out, ok


class CropTexture:
    """`shading_invariant(gray, sigma)` computed only for the crops asked for (`tex[ys, xs]`,
    two slices), with enough margin that a crop equals the same crop of the full result."""

    def __init__(self, gray: np.ndarray, sigma: float):
        self.gray, self.sigma, self.shape = gray, sigma, gray.shape
        self.margin = int(np.ceil(12 * sigma)) + 2     # 4 sigma (high-pass) + 8 sigma (RMS)

    def __getitem__(self, sl):
        from stages.geometry._track import shading_invariant

        ys, xs = sl
        H, W = self.shape
        m = self.margin
        a0, a1 = max(0, ys.start - m), min(H, ys.stop + m)
        b0, b1 = max(0, xs.start - m), min(W, xs.stop + m)
        tex = shading_invariant(self.gray[a0:a1, b0:b1], self.sigma)
        return tex[ys.start - a0:ys.stop - a0, xs.start - b0:xs.stop - b0]


def refine_tracks(frames, start: int, K, P_ref, X, Y, radius: float, z_range, *,
                  fallback=None, highpass: float = 3.0, win: int = 21, iters: int = 2,
                  ransac_px: float = 2.0, min_inliers: int = 6, progress=None, memo=None,
                  frame_keys: list | None = None):
    """Drift-free anchor tracks: every frame measured against the placement frame.

    frames: len T, frames[t] -> u8[H,W,3]; X: f64[P,3] anchors in the bracelet frame (the
    lift PnP uses); Y: f64[P,3] the proxy's surface points under them; fallback: optional
    f64[T,4,4] pose guesses (from frame-to-frame KLT) tried when the motion model's guess fails.
    Frames are visited outward from `start`; each starts from a constant-velocity prediction of
    the two previous frames' poses and is re-measured `iters` times at the improved pose.
    Returns tracks f32[T,P,2] (NaN where not measured) and visible bool[T,P].
    memo, frame_keys: a stage's memo (store/memo.py) and the frames' content keys: a frame's
    measurement is taken from it where its frame, the placement frame and the pose guesses it
    starts from are those of the previous run (an edit elsewhere leaves the chain as it was).
    """
    import cv2

    from stages.geometry._pose import MIN_SPREAD, _solve_frame
    from stages.geometry._track import shading_invariant

    def gray(t):
        return cv2.cvtColor(np.ascontiguousarray(frames[t]), cv2.COLOR_RGB2GRAY)

    T, Pn = len(frames), len(X)
    P_ref = np.asarray(P_ref, np.float64)
    ref = shading_invariant(gray(start), highpass)
    usable = np.isfinite(X).all(1) & np.isfinite(Y).all(1)
    tracks = np.full((T, Pn, 2), np.nan, np.float32)
    visible = np.zeros((T, Pn), bool)
    tracks[start, usable] = _project(K, P_ref, X[usable])[0]
    visible[start] = usable
    if progress is not None:
        progress(1)

    def solve_at(cur, guess):
        best = None
        for _ in range(iters):
            m, ok = measure(ref, cur, K, P_ref, guess, Y, radius, z_range, win=win)
            ok &= usable
            sol = _solve_frame(X[ok], m[ok].astype(np.float64), K, ransac_px, min_inliers,
                               0.999, 200, MIN_SPREAD, guess)
            if sol is None:
                break
            moved = np.abs(sol[0][:3] - guess[:3]).max()
            guess, best = sol[0], (m, ok, sol[0])
            if moved < 1e-4:                       # the warp would not change: converged
                break
        return best

    def frame_at(t, guesses):
        cur = CropTexture(gray(t), highpass)
        for guess in guesses:
            best = solve_at(cur, guess)
            if best is not None:
                return best
        return None

    same = (np.asarray(K, np.float64), P_ref, np.asarray(X, np.float64),
            np.asarray(Y, np.float64), float(radius), [float(z) for z in z_range],
            float(highpass), int(win), int(iters), float(ransac_px), int(min_inliers))

    def measured(t, guesses):
        if memo is None or frame_keys is None:
            return frame_at(t, guesses)

        def compute():
            best = frame_at(t, guesses)
            if best is None:
                return np.zeros((0, 2)), np.zeros(0, bool), np.zeros((0, 4))
            return np.asarray(best[0]), np.asarray(best[1]), np.asarray(best[2])

        m, ok, P = memo(["refine-frame", frame_keys[t], frame_keys[start], np.stack(guesses),
                         *same], compute)
        return None if len(P) == 0 else (m, ok, P)

    for step in (1, -1):
        hist = [P_ref]
        t = start + step
        while 0 <= t < T:
            guesses = [hist[-1] if len(hist) < 2 else hist[-1] @ np.linalg.inv(hist[-2]) @ hist[-1]]
            if fallback is not None:
                guesses.append(np.asarray(fallback[t], np.float64))
            best = measured(t, guesses)
            if best is not None:
                m, ok, P = best
                tracks[t, ok] = m[ok]
                visible[t] = ok
                hist.append(P)
            t += step
            if progress is not None:
                progress(1)
    return tracks, visible
