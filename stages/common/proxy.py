"""The forearm proxy: a capped cylinder of the bracelet's inner radius along its axis, ray-cast
per pixel (z-depth) or per point, used wherever a phase needs the arm's shape without a depth
model (the depth stage's `proxy`, placement and tracking in geometry, relighting in enhance).

Conventions: OpenCV camera frame (x right, y down, z forward), metres; ``K`` f64[3,3] px;
``pose`` f64[4,4] rigid object-to-camera (the bracelet's frame: its axis is +z). Depth is
z-depth, never the ray length; misses are ``far`` (maps) or NaN (points). Problems a user can
cause raise :class:`DepthError` (a ``ValueError``) with one line.
"""

from __future__ import annotations

import math
import operator

import numpy as np

from stages.common.camera import check_K, check_pose

FAR_DEFAULT = 10.0                  # m, background plane of cylinder_depth


_CHUNK = 16384                      # rays per block in the ray caster (keeps temporaries in cache)


class DepthError(ValueError):
    """A user-facing problem with depth input or a depth model (one line of text)."""


def _check_cylinder(radius, z_range) -> tuple[float, float, float]:
    r = float(radius)
    try:
        z0, z1 = (float(z) for z in z_range)
    except (TypeError, ValueError):
        raise DepthError(f"z_range: expected (z0, z1) in metres, got {z_range!r}") from None
    if not (math.isfinite(r) and r > 0):
        raise DepthError(f"radius: expected a finite radius > 0 m, got {radius!r}")
    if not (math.isfinite(z0) and math.isfinite(z1) and z0 < z1):
        raise DepthError(f"z_range: expected finite z0 < z1 in metres, got {z_range!r}")
    return r, z0, z1


def _cast(o: np.ndarray, dx, dy, dz, r: float, z0: float, z1: float) -> np.ndarray:
    """Nearest positive ray parameter t of rays ``o + t*d`` with the capped cylinder.

    All in the object frame: the solid ``x^2 + y^2 <= r^2, z0 <= z <= z1``. ``o`` f64[3] is the
    common ray origin, ``dx, dy, dz`` f64 arrays (same shape) the directions. Returns f64 of
    that shape, ``inf`` where the ray misses. With directions of camera-z 1, t is the z-depth.

    Side: |o_xy + t d_xy|^2 = r^2, i.e. a t^2 + 2 b t + c = 0 with a = |d_xy|^2,
    b = o_xy . d_xy, c = |o_xy|^2 - r^2 (a scalar). From outside the infinite cylinder (c > 0)
    the entry root c / (sqrt(b^2 - a c) - b) is the only one that can be first; from inside
    (c <= 0) the exit root. Caps: only the cap facing the origin can be the first hit from
    outside the slab z0..z1; from inside the solid, the cap the ray leaves through.
    """
    ox, oy, oz = (float(v) for v in o)
    c = ox * ox + oy * oy - r * r
    with np.errstate(all="ignore"):
        a, b = dx * dx + dy * dy, ox * dx + oy * dy
        s = np.sqrt(b * b - c * a)             # NaN where the infinite cylinder is missed
        if c > 0:                              # entry root, cancellation-free form
            t = c / (s - b)
        else:                                  # exit root, cancellation-free per sign of b
            t = np.where(b > 0, -c / (b + s), (s - b) / a)
        zh = t * dz + oz
        t[~((zh >= z0) & (zh <= z1) & (t > 0))] = np.inf
        if oz > z1:
            zc = z1
        elif oz < z0:
            zc = z0
        elif c <= 0:                           # origin inside the solid: the exit cap
            zc = np.where(dz > 0, z1, z0)
        else:                                  # beside the cylinder, inside the slab: no cap
            return t
        tc = np.subtract(zc, oz) / dz
        q = c + tc * (2.0 * b + tc * a)        # |o_xy + tc d_xy|^2 - r^2 at the cap plane
        np.fmin(t, np.where((q <= 0) & (tc > 0), tc, np.inf), out=t)
    return t


def _object_rays(K: np.ndarray, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(M f64[3,3], o f64[3]): object-frame direction of pixel (x, y) is M @ [x, y, 1], origin o.

    ``M = R^T K^-1``: :func:`stages.common.camera.pixel_rays` as one matrix, rotated into the
    object frame, so the chunked caster builds each block of rays from per-row and per-column
    terms (its rounding differs from pixel_rays' by an ulp, and the proxy depth's bytes on it)."""
    R, tr = pose[:3, :3], pose[:3, 3]
    return R.T @ np.linalg.inv(K), -R.T @ tr


def _cull_box(K, pose, r, z0, z1, width, height) -> tuple[int, int, int, int]:
    """Half-open pixel box that contains every pixel centre whose ray can hit the cylinder.

    The projection of the cylinder lies in the convex hull of its bounding-box corners'
    projections when all corners are in front of the camera; otherwise the whole image.
    """
    corners = np.array([[x, y, z] for x in (-r, r) for y in (-r, r) for z in (z0, z1)])
    cam = corners @ pose[:3, :3].T + pose[:3, 3]
    if np.any(cam[:, 2] <= 1e-9):
        return 0, 0, width, height
    pix = (cam / cam[:, 2:3]) @ K.T
    x0 = max(0, int(math.floor(pix[:, 0].min())) - 1)
    y0 = max(0, int(math.floor(pix[:, 1].min())) - 1)
    x1 = min(width, int(math.floor(pix[:, 0].max())) + 2)
    y1 = min(height, int(math.floor(pix[:, 1].max())) + 2)
    return x0, y0, max(x0, x1), max(y0, y1)


def cylinder_depth(K, pose, radius, z_range, height, width, *, far=None, box=None) -> np.ndarray:
    """f32[H, W] z-depth (m) of a capped cylinder (the forearm proxy) in front of a far plane.

    The cylinder's axis is the object +z axis (object frame = ``pose``, object-to-camera), of
    ``radius`` m, spanning object z in ``z_range = (z0, z1)``, closed by discs at z0 and z1. Each
    pixel centre's ray ``K^-1 [u, v, 1]`` gives the camera z of its nearest hit with t > 0
    (also correct with the camera inside the cylinder or the cylinder behind the camera).
    Misses get ``far`` (a fronto-parallel plane at camera z = far, default 10 m; ``np.inf``
    allowed); hits beyond it are hidden by it (depth = far). ``box = (x0, y0, x1, y1)``: half-open pixel box, only
    that region is cast and the rest is ``far``. Regions the cylinder cannot cover are skipped
    automatically (conservative projected bounding box).
    """
    K, T = check_K(K, error=DepthError), check_pose(pose, error=DepthError)
    r, z0, z1 = _check_cylinder(radius, z_range)
    try:
        H, W = operator.index(height), operator.index(width)
    except TypeError:
        H = W = 0
    if H <= 0 or W <= 0:
        raise DepthError(f"cylinder_depth: height and width must be integers > 0, got "
                         f"{height!r} x {width!r}")
    far = FAR_DEFAULT if far is None else far
    if not (isinstance(far, (int, float, np.number)) and far > 0):   # +inf allowed
        raise DepthError(f"cylinder_depth: far must be a depth > 0 m (or inf), got {far!r}")
    far = float(far)
    out = np.full((H, W), far, dtype=np.float32)
    bx0, by0, bx1, by1 = 0, 0, W, H
    if box is not None:
        try:
            bx0, by0, bx1, by1 = (operator.index(v) for v in box)
        except (TypeError, ValueError):
            raise DepthError(f"cylinder_depth: box must be 4 integers (x0, y0, x1, y1), "
                             f"got {box!r}") from None
        bx0, bx1 = max(0, bx0), min(W, bx1)
        by0, by1 = max(0, by0), min(H, by1)
    cx0, cy0, cx1, cy1 = _cull_box(K, T, r, z0, z1, W, H)
    x0, y0, x1, y1 = max(bx0, cx0), max(by0, cy0), min(bx1, cx1), min(by1, cy1)
    if x1 <= x0 or y1 <= y0:
        return out
    M, o = _object_rays(K, T)
    u = np.arange(x0, x1, dtype=np.float64)
    mu = [M[i, 0] * u for i in range(3)]                     # per-column terms
    rows = max(1, _CHUNK // (x1 - x0))
    for ya in range(y0, y1, rows):
        v = np.arange(ya, min(ya + rows, y1), dtype=np.float64)[:, None]
        d = [mu[i][None, :] + (M[i, 1] * v + M[i, 2]) for i in range(3)]
        t = _cast(o, d[0], d[1], d[2], r, z0, z1)
        np.minimum(t, far, out=t)
        out[ya: ya + len(v), x0:x1] = t
    return out


def cylinder_hits(K, pose, radius, z_range, pts) -> np.ndarray:
    """f64[P] z-depth (m) of the same cylinder along the rays of sub-pixel points ``pts`` f[P,2]
    (x, y in pixels); NaN where the ray misses (no far plane)."""
    K, T = check_K(K, error=DepthError), check_pose(pose, error=DepthError)
    r, z0, z1 = _check_cylinder(radius, z_range)
    p = np.asarray(pts, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2:
        raise DepthError(f"cylinder_hits: pts must be an array of shape (P, 2), got {p.shape}")
    M, o = _object_rays(K, T)
    out = np.empty(len(p), dtype=np.float64)
    for a in range(0, len(p), _CHUNK):
        q = p[a: a + _CHUNK]
        d = [M[i, 0] * q[:, 0] + M[i, 1] * q[:, 1] + M[i, 2] for i in range(3)]
        out[a: a + len(q)] = _cast(o, d[0], d[1], d[2], r, z0, z1)
    out[~np.isfinite(out)] = np.nan
    return out


def cylinder_grazes(K, pose, radius, z_range, pts, *, grow: float) -> np.ndarray:
    """f64[P] z-depth (m) where the rays of ``pts`` f[P,2] (x, y in pixels) pass closest to the
    cylinder's axis, for rays that come within ``(1 + grow) * radius`` of it there, in front of
    the camera and between the caps; NaN for the others. For rays that miss the cylinder, this
    is the skin at the silhouette of an arm a little wider than the proxy (a real arm's outline
    is rarely the fitted circle); cylinder_hits gives the rays that meet it."""
    K, T = check_K(K, error=DepthError), check_pose(pose, error=DepthError)
    r, z0, z1 = _check_cylinder(radius, z_range)
    if not (math.isfinite(grow) and grow >= 0):
        raise DepthError(f"cylinder_grazes: grow must be a share >= 0 of the radius, got {grow!r}")
    p = np.asarray(pts, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2:
        raise DepthError(f"cylinder_grazes: pts must be an array of shape (P, 2), got {p.shape}")
    M, o = _object_rays(K, T)
    dx, dy, dz = (M[i, 0] * p[:, 0] + M[i, 1] * p[:, 1] + M[i, 2] for i in range(3))
    a = dx * dx + dy * dy
    with np.errstate(all="ignore"):
        t = -(o[0] * dx + o[1] * dy) / a                 # the closest approach to the axis
        ex, ey, ez = o[0] + t * dx, o[1] + t * dy, o[2] + t * dz
    r_out = (1.0 + grow) * r
    ok = (a > 1e-18) & (t > 0) & (ex * ex + ey * ey <= r_out * r_out) & (ez >= z0) & (ez <= z1)
    return np.where(ok, t, np.nan)
