"""The `occlude` stage: occlusion (supplement Sec. B).

`occlude`: per frame, the closed-form depth scale s_t = sum(D x z) / sum(D^2) over the tracked
inlier anchors (D = scene depth at the track, z = anchor depth under the frame's pose; anchors
whose own ratio z / D is far from the median are left out: they sample another surface), then
where the bracelet's rendered depth is in front of s_t * D. As printed, the paper's O_t is 1
where the scene is in front and the preview then weights the bracelet by blur(O_t); that is
inverted. Here the bracelet's weight is M = alpha x (G_sigma * F), with F = 1 where the bracelet
is in front of the scene; the blur is normalised over the bracelet's own pixels, so neither a
hidden part's faint edge nor the silhouette of a visible part takes the outside's value.
The preview composite is the next stage (stages/geometry/preview.py).
"""

from __future__ import annotations

from pydantic import Field

from dag import StageConfig, stage


class OccludeCfg(StageConfig):
    sigma: float = Field(1.0, ge=0, le=20, description="Gaussian blur of the occlusion map, px")
    margin: float = Field(0.0, ge=0, description="m the bracelet may be behind the scene and "
                                                 "still show (depth noise)")
    min_points: int = Field(3, ge=1, description="anchors needed to estimate s_t")


RATIO_TOL = 0.15   # anchors whose z / D is this far (relative) from the median are not used


def depth_scale(D, pts, X_obj, P, min_points: int) -> float:
    """Closed-form s_t (supplement Sec. B) over the anchors that agree with the median ratio
    z / D (within RATIO_TOL); NaN if fewer than min_points of them."""
    import numpy as np

    from stages.geometry._pose import sample_depth

    if len(pts) == 0:
        return float("nan")
    d = sample_depth(D, pts)
    z = X_obj @ P[:3, :3].T[:, 2] + P[2, 3]
    ok = np.isfinite(d) & np.isfinite(z) & (z > 0)
    if ok.sum() < min_points:
        return float("nan")
    d, z = d[ok].astype(np.float64), z[ok]
    # an anchor tracked just off the arm samples the background's depth (pillow clip, frame 0:
    # s_t = 0.18 hid the band's front): the closed form over the anchors whose own ratio is
    # within RATIO_TOL of the median ratio
    r = z / np.maximum(d, 1e-12)
    med = float(np.median(r))
    keep = np.abs(r - med) <= RATIO_TOL * med
    if keep.sum() < min_points:
        return float("nan")
    d, z = d[keep], z[keep]
    return float(np.dot(d, z) / np.dot(d, d))


def soft_mask(alpha, br_depth, scene_depth, sigma: float, margin: float = 0.0):
    """(M f32[H,W] bracelet weight, visible bool[H,W] hard visibility at alpha >= 0.5)."""
    import cv2
    import numpy as np

    has = br_depth > 0
    known = np.isfinite(scene_depth)
    front = ~has | ~known | (br_depth <= np.where(known, scene_depth, 0.0) + margin)
    f = front.astype(np.float32)
    if sigma > 0:  # normalised over the bracelet's own pixels: no leak across its silhouette
        blur = dict(ksize=(0, 0), sigmaX=sigma, sigmaY=sigma, borderType=cv2.BORDER_REPLICATE)
        h = has.astype(np.float32)
        num = cv2.GaussianBlur(f * h, **blur)
        den = cv2.GaussianBlur(h, **blur)
        f = np.where(den > 1e-6, num / np.maximum(den, 1e-6), 1.0)
    return alpha.astype(np.float32) * f, front & has & (alpha >= 0.5)


@stage("occlude", impl="depth", config=OccludeCfg, kind="per_frame", window=0,
       outputs={"mask": "f16[T,H,W] bracelet weight M 0..1",
                "visible": "u8[T,H,W] 1 = bracelet seen (alpha >= 0.5, in front)",
                "scale": "f32[T] depth scale s_t (NaN = too few anchors, then 1 or the chunk's)"},
       inputs={"render": "render", "depth": "depth", "pose": "pose", "camera": "camera"},
       reads={"camera": ()}, dims_from="camera",
       default=True, version=1)
def occlude(render, depth, pose, camera, *, cfg: OccludeCfg, t: slice) -> dict:
    """Depth-scale alignment and the soft occlusion mask of the bracelet."""
    import numpy as np

    X = pose["anchors_obj"][:]
    poses = pose["poses"][t]
    use = pose["visible"][t].astype(bool) & pose["inlier_mask"][t].astype(bool)
    tracks = pose["tracks"][t]
    D = depth["depth"][t]
    s = np.array([depth_scale(D[i], tracks[i][use[i]], X[use[i]], poses[i], cfg.min_points)
                  for i in range(len(poses))])
    fill = float(np.median(s[np.isfinite(s)])) if np.isfinite(s).any() else 1.0
    s_used = np.where(np.isfinite(s), s, fill)
    alpha, br, boxes = render["alpha"][t], render["depth"][t], render["box"][t]
    n, H, W = alpha.shape
    masks, vis = np.zeros((n, H, W), np.float32), np.zeros((n, H, W), np.uint8)
    pad = int(np.ceil(4 * cfg.sigma)) + 1
    for i in range(n):
        if boxes[i][0] < 0:
            continue                       # nothing rendered in this frame
        x0, y0, x1, y1 = (int(v) for v in boxes[i])
        c = (slice(max(0, y0 - pad), min(H, y1 + pad)), slice(max(0, x0 - pad), min(W, x1 + pad)))
        m, v = soft_mask(alpha[i][c], br[i][c], s_used[i] * D[i][c], cfg.sigma, cfg.margin)
        masks[i][c], vis[i][c] = m, v
    return {"mask": masks, "visible": vis, "scale": s.astype(np.float32)}
