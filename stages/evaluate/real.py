"""Scores of a real clip against its hand-made annotations (stages/evaluate/_annotations.py):
the bracelet's centre error in wrist widths, axis error in degrees, recall of the frames where
the wrist is visible, frames drawn where it is not, frames drawn off the arm, and the
frame-to-frame tilt and scale change of the shown frames. Used by `metrics` (its
`annotations` key) and benchmarks/bench_real.py."""

from __future__ import annotations

import numpy as np


def bracelet_image(K, poses):
    """(centre f64[T,2] px, axis f64[T,2] unit image direction toward the elbow)."""
    from stages.geometry._safe import image_axis

    c, a, _ = image_axis(np.asarray(K, np.float64), np.asarray(poses, np.float64))
    return c, a


def score_run(ann_path: str, pose, decode, camera, landmarks=None) -> dict:
    """The annotation scores of a run from its pose, decode and camera artifacts (and the
    landmark stage's arm mask for the off-arm count)."""
    from stages.evaluate import _annotations
    from stages.geometry._safe import off_arm

    ann = _annotations.load(ann_path)
    poses = np.asarray(pose["poses"][:], np.float64)
    shown = np.asarray(pose["shown"][:]) > 0 if "shown" in pose else np.ones(len(poses), bool)
    K = np.asarray(camera["K"][:], np.float64)
    c, a = bracelet_image(K, poses)
    T, H, W = camera["frames"].shape[:3]
    idx = np.asarray(decode.attrs.get("indices") or range(T), int)
    src_w = (decode.attrs.get("src_size") or [W, H])[0]
    scale = W / float(src_w)
    off = None
    if landmarks is not None and np.asarray(landmarks["conf"][:]).max() > 0:
        inside = np.isfinite(c).all(1)
        with np.errstate(invalid="ignore"):
            inside &= (c[:, 0] >= 0) & (c[:, 0] <= W - 1) & (c[:, 1] >= 0) & (c[:, 1] <= H - 1)
        wpx = np.asarray(landmarks["width_px"][:], np.float64)
        tol = 0.5 * (float(np.nanmedian(wpx)) if np.isfinite(wpx).any() else 0.05 * W)
        off = off_arm(landmarks["mask"], c, inside & shown, tol)
    out = _annotations.score(ann, idx, c, a, shown, scale=scale, off_arm=off)
    out["changes"] = _annotations.frame_changes(poses, shown)
    out["annotations"] = str(ann_path)
    return out
