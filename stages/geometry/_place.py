"""The initial bracelet pose P1 from a user's placement, and the tracking anchors around it.

A placement is what a person sees and clicks on one frame:

* ``center`` (x, y) px: where the bracelet's centre (on the forearm axis) projects;
* ``elbow``, ``hand`` (x, y) px: two points along the forearm, elbow side then hand side; the
  bracelet's +z axis points from elbow to hand;
* ``depth`` m: camera z of the bracelet's centre;
* ``pitch_deg``: tilt of the axis out of the fronto-parallel plane, positive = the hand end
  toward the camera;
* ``roll_deg``: rotation about the axis. Roll 0 puts the bracelet's +y axis along the line of
  sight (pointing away from the camera) and +x = y × z.

`pose_from_placement` and `placement_from_pose` are exact inverses (tested), so a GUI or the
demo's ground truth can write the same config keys a person would type.

Conventions: OpenCV camera, integer pixel centres, poses f64[4,4] object-to-camera, metres.
"""

from __future__ import annotations

import math

import numpy as np

from stages.common.camera import pixel_rays, unproject


class PlaceError(ValueError):
    """A placement that can't give a pose (outside the frame, behind the camera, ...)."""


def _roll_frame(C: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Roll-0 axes (x0, y0) for a bracelet at C with axis d (both camera frame)."""
    v = C / np.linalg.norm(C)
    y0 = v - np.dot(v, d) * d
    n = np.linalg.norm(y0)
    if n < 1e-9:
        raise PlaceError("place: the forearm axis points straight at the camera; "
                         "roll is undefined (move the elbow/hand points apart)")
    y0 /= n
    return np.cross(y0, d), y0


def pose_from_placement(K, center, elbow, hand, depth: float, *, roll_deg: float = 0.0,
                        pitch_deg: float = 0.0) -> np.ndarray:
    """f64[4,4] bracelet-to-camera pose from a placement (see the module docstring)."""
    K = np.asarray(K, dtype=np.float64)
    if not (np.isfinite(depth) and depth > 0):
        raise PlaceError(f"place: depth must be a positive number of metres, got {depth}")
    C = depth * pixel_rays(K, center)
    E, H = depth * pixel_rays(K, elbow), depth * pixel_rays(K, hand)
    d_fp = H - E
    d_fp[2] = 0.0
    n = np.linalg.norm(d_fp)
    if n < 1e-12:
        raise PlaceError("place: elbow and hand points coincide; give two distinct points "
                         "along the forearm")
    d_fp /= n
    p = math.radians(pitch_deg)
    d = math.cos(p) * d_fp - math.sin(p) * np.array([0.0, 0.0, 1.0])
    x0, y0 = _roll_frame(C, d)
    r = math.radians(roll_deg)
    x = math.cos(r) * x0 + math.sin(r) * y0
    y = np.cross(d, x)
    out = np.eye(4)
    out[:3, :3] = np.stack([x, y, d], axis=1)
    out[:3, 3] = C
    return out


def placement_from_pose(K, pose, *, arm: float = 0.05) -> dict:
    """The placement whose `pose_from_placement` is `pose` (elbow/hand `arm` m off the centre)."""
    K = np.asarray(K, dtype=np.float64)
    pose = np.asarray(pose, dtype=np.float64)
    C, R = pose[:3, 3], pose[:3, :3]
    d = R[:, 2]
    d_fp = np.array([d[0], d[1], 0.0])
    d_fp /= np.linalg.norm(d_fp)
    pitch = math.degrees(math.asin(float(np.clip(-d[2], -1.0, 1.0))))

    def proj(X):
        x = K @ X
        return [float(x[0] / x[2]), float(x[1] / x[2])]

    x0, y0 = _roll_frame(C, d)
    roll = math.degrees(math.atan2(float(np.dot(R[:, 0], y0)), float(np.dot(R[:, 0], x0))))
    return {"center": proj(C), "elbow": proj(C - arm * d_fp), "hand": proj(C + arm * d_fp),
            "depth": float(C[2]), "roll_deg": roll, "pitch_deg": pitch}


def check_in_frame(pt, width: int, height: int, what: str) -> None:
    x, y = float(pt[0]), float(pt[1])
    if not (np.isfinite(x) and np.isfinite(y)):
        raise PlaceError(f"place: {what} is not a finite pixel: {pt}")
    if not (-0.5 <= x <= width - 0.5 and -0.5 <= y <= height - 0.5):
        raise PlaceError(f"place: {what} ({x:.1f}, {y:.1f}) is outside the "
                         f"{width}x{height} frame")


def inner_radius(means: np.ndarray, scale: float = 1.0) -> float:
    """The bracelet's inner radius (m): the 1st percentile of the Gaussians' distance from the
    object z axis, times `scale`."""
    r = np.hypot(means[:, 0].astype(np.float64), means[:, 1].astype(np.float64))
    return float(np.percentile(r, 1.0)) * scale


def half_width(means: np.ndarray, scale: float = 1.0) -> float:
    """Half the bracelet's extent along its axis (m), robust to stray Gaussians."""
    z = means[:, 2].astype(np.float64)
    return 0.5 * float(np.percentile(z, 99.5) - np.percentile(z, 0.5)) * scale


def forearm_proxy(cfg, r_in: float) -> tuple[float, tuple[float, float]]:
    """(radius m, z_range m) of the forearm proxy cylinder for a place config's proxy_radius,
    proxy_elbow, proxy_hand (in inner radii / proxy radii) and the bracelet's inner radius."""
    r = cfg.proxy_radius * r_in
    return r, (-cfg.proxy_elbow * r, cfg.proxy_hand * r)


def depth_from_width(K, r_in: float, width_px: float) -> float:
    """Camera z (m) at which the bracelet's inner diameter 2 r_in spans width_px pixels."""
    return float(np.asarray(K)[0, 0]) * 2.0 * r_in / width_px


def width_at_depth(K, r_in: float, depth: float) -> float:
    """Pixels the bracelet's inner diameter 2 r_in spans at camera z `depth` (m)."""
    return float(np.asarray(K)[0, 0]) * 2.0 * r_in / depth


def depth_at_center(depth: np.ndarray, center, radius: float, win: int = 2) -> float:
    """Camera z of the bracelet centre from a depth map: the median skin depth in a small
    window around the centre pixel plus the wrist radius (the axis lies behind the skin)."""
    H, W = depth.shape
    x, y = int(round(center[0])), int(round(center[1]))
    patch = depth[max(0, y - win):min(H, y + win + 1), max(0, x - win):min(W, x + win + 1)]
    ok = patch[np.isfinite(patch) & (patch > 0)]
    if ok.size == 0:
        raise PlaceError(f"place: no valid depth around the wrist centre ({x}, {y}); "
                         f"set place.depth (m) or place.width_px")
    return float(np.median(ok)) + radius


def band_mask(z_obj: np.ndarray, hz: float, *, gap: float, elbow: float, hand: float):
    """bool[...] where an object-frame axial coordinate lies in the anchor band: from `gap`
    beyond the bracelet's edge to `elbow` m toward the elbow and `hand` m toward the hand."""
    with np.errstate(invalid="ignore"):
        a = np.abs(z_obj)
        side = np.where(z_obj < 0, elbow, hand)
        return np.isfinite(z_obj) & (a >= hz + gap) & (a <= hz + gap + side)


def anchor_mask(K, P, H: int, W: int, radius: float, z_range, hz: float, band: dict,
                bracelet_alpha, *, depth=None, r_in: float | None = None) -> np.ndarray:
    """u8[H,W] where anchors may be detected at pose P: skin in the band (`band_mask`, keys gap,
    elbow, hand) facing the camera (proxy normal . view >= band["min_facing"]), away from the
    bracelet itself (its alpha dilated by 3 px). Surface points come from the forearm proxy
    (radius, z_range) or, when `depth` f[H,W] is given, from it; then only points within half
    the inner radius of the proxy's surface count (the arm, not the background behind it)."""
    import cv2

    from stages.common.proxy import cylinder_depth

    if depth is None:
        Dm = cylinder_depth(K, P, radius, z_range, H, W, far=np.inf)
    else:
        Dm = np.where(np.isfinite(depth) & (depth > 0), depth, np.inf).astype(np.float32)
    v, u = np.mgrid[0:H, 0:W]
    X = unproject(K, np.stack([u, v], -1), Dm)
    with np.errstate(invalid="ignore"):
        Xo = (X - P[:3, 3]) @ P[:3, :3]
        nrm = np.concatenate([Xo[..., :2], np.zeros_like(Xo[..., :1])], -1) @ P[:3, :3].T
        cosv = -np.sum(nrm * X, -1) / (np.linalg.norm(nrm, axis=-1) * np.linalg.norm(X, axis=-1))
        ok = band_mask(Xo[..., 2], hz, gap=band["gap"], elbow=band["elbow"],
                       hand=band["hand"]) & (cosv >= band["min_facing"])
        if depth is not None:
            r = r_in if r_in is not None else radius
            ok &= np.abs(np.hypot(Xo[..., 0], Xo[..., 1]) - r) < 0.5 * r
    foot = cv2.dilate((np.asarray(bracelet_alpha) > 0.02).astype(np.uint8),
                      np.ones((7, 7), np.uint8))
    return (ok & (foot == 0)).astype(np.uint8)
