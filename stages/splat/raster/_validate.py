"""Input checks and shared box helpers of the renderer (no numba, no torch).

* ``_camera(viewmat, K, width, height, scale, near, far)`` -> ``_Camera``: ``K`` f64[3,3] px
  (OpenCV pinhole, zero skew), ``viewmat`` f64[4,4] rigid object -> camera (m), a uniform
  ``scale`` of the object first, ``0 < near < far`` camera z (m); one-line ``RenderError`` on bad
  input. ``_Camera.packed()`` is the f64[21] layout the numba projection kernel reads.
* ``_check_arrays``: the Gaussian arrays' shapes (means [N,3], log_scales [N,3], quats [N,4]
  wxyz, opacity_logit [N], sh [N,K,3] with K in 1/4/9/16) -> N.
* Boxes: pixel boxes of the frame are half-open (x0, y0, x1, y1) px; per-Gaussian boxes are
  inclusive i64[N,4] (x0, x1, y0, y1), empty if x0 > x1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from stages.common.camera import check_K, check_pose
from stages.splat.raster import FOV_SLACK, RenderError


@dataclass(frozen=True)
class _Camera:
    R: np.ndarray  # f64[3,3] object -> camera rotation
    t: np.ndarray  # f64[3] m
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    scale: float
    near: float
    far: float

    def packed(self) -> np.ndarray:
        """f64[21] for the numba kernel: R (row-major), t, fx fy cx cy, W H, scale, near far."""
        return np.concatenate([self.R.ravel(), self.t, [self.fx, self.fy, self.cx, self.cy,
                               self.width, self.height, self.scale, self.near, self.far]])

    def limits(self) -> tuple[float, float, float, float]:
        """Frustum clamp limits on x/z and y/z: (+x, -x, +y, -y), principal-point aware."""
        tx, ty = 0.5 * self.width / self.fx, 0.5 * self.height / self.fy
        return ((self.width - self.cx) / self.fx + FOV_SLACK * tx,
                self.cx / self.fx + FOV_SLACK * tx,
                (self.height - self.cy) / self.fy + FOV_SLACK * ty,
                self.cy / self.fy + FOV_SLACK * ty)


def _as_f64(x, name: str) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    try:
        return np.array(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise RenderError(f"{name} is not a numeric array ({exc})") from None


def _positive_int(v, name: str) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or int(v) < 1:
        raise RenderError(f"{name} must be an integer >= 1, got {v!r}")
    return int(v)


def _camera(viewmat, K, width, height, scale=1.0, near=0.01, far=100.0) -> _Camera:
    W, H = _positive_int(width, "width"), _positive_int(height, "height")
    k = check_K(K, "K", RenderError)
    fx, fy = k[0, 0], k[1, 1]
    if abs(k[0, 1]) > 1e-9 * fx:  # the projection kernels have no skew term
        raise RenderError(f"K must have zero skew ([[fx,0,cx],[0,fy,cy],[0,0,1]]), got "
                          f"{k.tolist()}")
    v = check_pose(viewmat, "viewmat", RenderError)
    R = v[:3, :3]
    scale, near, far = float(scale), float(near), float(far)
    if not (math.isfinite(scale) and scale > 0):
        raise RenderError(f"scale must be a finite positive number, got {scale}")
    if not (math.isfinite(near) and math.isfinite(far) and 0 < near < far):
        raise RenderError(f"need 0 < near < far (finite), got near={near}, far={far}")
    return _Camera(R.copy(), v[:3, 3].copy(), float(fx), float(fy), float(k[0, 2]),
                   float(k[1, 2]), W, H, scale, near, far)


def _explicit_box(box, cam: _Camera) -> tuple[int, int, int, int]:
    try:
        x0, y0, x1, y1 = (int(b) for b in box)
    except (TypeError, ValueError):
        raise RenderError(f"box must be 'auto', None or (x0, y0, x1, y1) ints, "
                          f"got {box!r}") from None
    if not (0 <= x0 < x1 <= cam.width and 0 <= y0 < y1 <= cam.height):
        raise RenderError(f"box {box} is empty or outside the {cam.width}x{cam.height} frame")
    return x0, y0, x1, y1


def _box_from_bbox(bbox: np.ndarray, cam: _Camera, pad: int) -> tuple | None:
    """Union of per-Gaussian inclusive pixel boxes i64[N,4] (x0, x1, y0, y1; empty if
    x0 > x1), padded and clipped to the frame, as a half-open (x0, y0, x1, y1)."""
    ok = (bbox[:, 0] <= bbox[:, 1]) & (bbox[:, 2] <= bbox[:, 3])
    if not ok.any():
        return None
    b = bbox[ok]
    pad = int(pad)
    return (max(int(b[:, 0].min()) - pad, 0), max(int(b[:, 2].min()) - pad, 0),
            min(int(b[:, 1].max()) + 1 + pad, cam.width),
            min(int(b[:, 3].max()) + 1 + pad, cam.height))


def _check_arrays(means, log_scales, quats, opacity_logit, sh=None) -> int:
    n = int(means.shape[0]) if len(means.shape) == 2 else -1
    shapes = {"means": (means, (n, 3)), "log_scales": (log_scales, (n, 3)),
              "quats": (quats, (n, 4)), "opacity_logit": (opacity_logit, (n,))}
    for name, (arr, shape) in shapes.items():
        if tuple(arr.shape) != shape or n < 0:
            raise RenderError(f"{name} has shape {tuple(arr.shape)}, expected {shape}")
    if sh is not None:
        k = int(sh.shape[1]) if len(sh.shape) == 3 else 0
        if len(sh.shape) != 3 or sh.shape[0] != n or sh.shape[2] != 3 or k not in (1, 4, 9, 16):
            raise RenderError(f"sh has shape {tuple(sh.shape)}, expected ({n}, K, 3) with "
                              f"K in 1/4/9/16")
    return n
