"""Anchors found again where the tracked set thins: tracking that recovers.

The placement frame's anchors are the drift-free reference while they are visible; as the arm
turns or blurs they are lost for good (KLT never re-seeds). Where a first whole-clip estimate
is confident (the landmarks still see the arm) but few anchors support it, new anchors are
detected in the skin band around the bracelet at that frame's pose, lifted onto the forearm
proxy at that pose, tracked a span of frames both ways, and kept only when they agree with the
first estimate over at least `min_len` frames (verified before they count). The pose stage then
solves again with them.

Conventions: frames u8[H,W,3] RGB (a sequence with len()), K f64[3,3], poses f64[T,4,4]
bracelet-to-camera (m), pixels (x, y) with integer pixel centres; T frames, P anchors.
"""

from __future__ import annotations

import numpy as np


class _Sub:
    """frames[a:b] of a sequence without reading it."""

    def __init__(self, frames, a: int, b: int):
        self.frames, self.a, self.b = frames, a, b

    def __len__(self):
        return self.b - self.a

    def __getitem__(self, t):
        return self.frames[self.a + t]


def keyframes(conf, support, *, min_conf: float, thin: int, every: int) -> list[int]:
    """Frames where new anchors are sought: confident (conf >= min_conf) but thinly supported
    (fewer than `thin` anchors), at least `every` frames apart."""
    out: list[int] = []
    for t in np.flatnonzero((np.asarray(conf) >= min_conf) & (np.asarray(support) < thin)):
        if not out or t - out[-1] >= every:
            out.append(int(t))
    return out


def redetect(frames, K, poses, keys, *, proxy: tuple, hz: float, band: dict, arm_mask=None,
             span: int = 20, max_new: int = 60, quality: float = 0.003, min_distance: float = 5,
             verify_px: float = 4.0, min_len: int = 4, work_side: int | None = 640,
             klt: dict | None = None, memo=None, frame_keys: list | None = None,
             mask_keys: list | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """New anchors at the keyframes `keys`: (tracks f32[T,P',2] NaN where not, visible
    bool[T,P'], X f64[P',3] object-frame points). proxy: (radius m, z_range) of the forearm
    cylinder; hz: the bracelet's half width; band: place's band dict (gap, elbow, hand,
    min_facing); arm_mask: optional u8[T,H,W] (anchors only on the arm); klt: klt_track options.
    A track point counts only where it reprojects within verify_px of the first estimate; an
    anchor with fewer than min_len such frames is dropped. memo, frame_keys, mask_keys: a
    stage's memo (store/memo.py) and the content keys of the frames and of arm_mask's frames:
    each keyframe's new anchors and each tracking step are taken from it where what they read
    is the previous run's."""
    import cv2

    from stages.common.frames import Resized
    from stages.common.proxy import cylinder_hits
    from stages.geometry._place import anchor_mask
    from stages.geometry._pose import lift, project
    from stages.geometry._track import detect_anchors, klt_track

    T = len(frames)
    K = np.asarray(K, np.float64)
    r_px, z_range = proxy
    tr_all, vis_all, X_all = [], [], []
    for f in keys:
        P = poses[f]

        def anchors(f=f, P=P):
            """(points [n,2] px, their object-frame points [n,3], [H, W]) at keyframe f."""
            img = np.asarray(frames[f])
            H, W = img.shape[:2]
            none = (np.zeros((0, 2), np.float32), np.zeros((0, 3)), np.array([H, W]))
            m = anchor_mask(K, P, H, W, r_px, z_range, hz, band, np.zeros((H, W), np.float32))
            if arm_mask is not None:
                am = np.asarray(arm_mask[f])
                if am.any():
                    m = m & (am > 0)
            if not m.any():
                return none
            gray = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY)
            pts = detect_anchors(gray, m, max_points=max_new, quality=quality,
                                 min_distance=min_distance)
            if len(pts) == 0:
                return none
            X = lift(pts, cylinder_hits(K, P, r_px, z_range, pts), K, P)
            ok = np.isfinite(X).all(1)
            return np.asarray(pts)[ok], np.asarray(X)[ok], np.array([H, W])

        if memo is not None and frame_keys is not None and (arm_mask is None or mask_keys):
            pts, X, hw = memo(["redetect-anchors", frame_keys[f],
                               None if arm_mask is None else mask_keys[f], K,
                               np.asarray(P, np.float64), r_px, list(z_range), hz, dict(band),
                               max_new, quality, min_distance], anchors)
        else:
            pts, X, hw = anchors()
        if len(pts) == 0:
            continue
        H, W = (int(v) for v in hw)
        a, b = max(0, f - span), min(T, f + span + 1)
        seq = _Sub(frames, a, b)
        q = pts
        small = None
        side = max(H, W)
        if work_side is not None and side > work_side:
            small = Resized(seq, work_side / side)
            seq, q = small, small.to_small(pts)
        def track(seq=seq, f=f, a=a, b=b, q=q, small=small):
            # each step through the memo too: a span over an edited frame recomputes the
            # steps next to it (and on while the points differ), not the whole span
            steps = {} if memo is None or frame_keys is None else {
                "memo": memo, "frame_keys": frame_keys[a:b],
                "memo_key": ["redetect", None if small is None else small.s]}
            tr, vis = klt_track(seq, f - a, q, **(klt or {}), **steps)
            return np.asarray(tr), np.asarray(vis)

        if memo is not None and frame_keys is not None:
            tr, vis = memo(["redetect-klt", frame_keys[a:b], f - a, np.asarray(q, np.float64),
                            dict(klt or {}), None if small is None else small.s], track)
        else:
            tr, vis = track()
        if small is not None:
            tr = small.to_full(tr)
        full_tr = np.full((T, len(pts), 2), np.nan, np.float32)
        full_vis = np.zeros((T, len(pts)), bool)
        for i, t in enumerate(range(a, b)):
            pr = project(X, K, poses[t])
            e = np.linalg.norm(pr - tr[i], axis=1)
            good = vis[i] & np.isfinite(e) & (e <= verify_px)
            full_vis[t] = good
            full_tr[t, good] = tr[i, good]
        keep = full_vis.sum(0) >= min_len
        if keep.any():
            tr_all.append(full_tr[:, keep])
            vis_all.append(full_vis[:, keep])
            X_all.append(X[keep])
    if not X_all:
        return (np.zeros((T, 0, 2), np.float32), np.zeros((T, 0), bool), np.zeros((0, 3)))
    return (np.concatenate(tr_all, 1), np.concatenate(vis_all, 1), np.concatenate(X_all, 0))
