"""Pinhole camera helpers shared by every phase: K and pose checks, pixel rays, resizing.

Conventions: OpenCV camera (x right, y down, z forward), metres; ``K`` f64[3,3]
``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` in pixels with integer pixel centres (column ``u`` is
centred at x = u); poses f64[4,4] rigid object-to-camera, ``X_cam = R X_obj + t``.
"""

from __future__ import annotations

import math

import numpy as np

DIST_LENGTHS = (4, 5, 8, 12, 14)        # coefficient counts OpenCV accepts


class CameraError(ValueError):
    """A user-facing problem with camera intrinsics (one line of text)."""


def k_from_fov(width: int, height: int, fov_deg: float = 60.0) -> np.ndarray:
    """f64[3,3] pinhole K with a horizontal field of view ``fov_deg`` (degrees), square pixels.

    ``fx = fy = 0.5 * W / tan(fov / 2)``, principal point at the image centre
    ``((W - 1) / 2, (H - 1) / 2)`` (integer pixel centres).
    """
    if not (isinstance(width, (int, np.integer)) and isinstance(height, (int, np.integer))
            and width > 0 and height > 0):
        raise CameraError(f"k_from_fov: width and height must be positive integers, "
                          f"got {width!r} x {height!r}")
    fov = float(fov_deg)
    if not (0.0 < fov < 180.0):
        raise CameraError(f"k_from_fov: fov_deg must be in (0, 180) degrees, got {fov_deg!r}")
    f = 0.5 * width / math.tan(math.radians(fov) / 2.0)
    return np.array([[f, 0.0, (width - 1) / 2.0],
                     [0.0, f, (height - 1) / 2.0],
                     [0.0, 0.0, 1.0]], dtype=np.float64)


def _finite_matrix(x, n: int, where: str, error: type[ValueError]) -> np.ndarray:
    """``x`` as a finite f64[n, n], or ``error`` with one line starting with ``where``."""
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise error(f"{where}: expected a {n}x{n} matrix of numbers") from None
    if a.shape != (n, n):
        raise error(f"{where}: expected a {n}x{n} matrix, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise error(f"{where}: all entries must be finite numbers, got {a.tolist()}")
    return a


def check_K(K, where: str = "K", error: type[ValueError] = CameraError) -> np.ndarray:
    """Validate and return ``K`` as f64[3,3]: finite, fx, fy > 0, K[1,0] == 0, K[2] == [0,0,1].

    ``where`` starts the one-line message; ``error`` is the exception class raised (a
    ``ValueError`` subclass: a library passes its own, e.g. ``PoseError``).
    """
    K = _finite_matrix(K, 3, where, error)
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise error(f"{where}: fx and fy must be > 0, got fx={K[0, 0]}, fy={K[1, 1]}")
    if K[1, 0] != 0 or not np.array_equal(K[2], [0.0, 0.0, 1.0]):
        raise error(f"{where}: expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]], "
                    f"got {K.tolist()}")
    return K


RIGID_TOL = 1e-4    # max |R^T R - I| and max |last row - [0, 0, 0, 1]| check_pose accepts


def check_pose(pose, where: str = "pose", error: type[ValueError] = CameraError) -> np.ndarray:
    """Validate and return ``pose`` as f64[4,4]: a finite rigid transform (orthonormal rotation
    with det +1, last row [0, 0, 0, 1]), each within :data:`RIGID_TOL` (1e-4, elementwise).

    Why 1e-4: no check this one replaced was looser (the pose library allowed 1e-4 on the
    rotation and 1e-9 on the last row, the depth library ~1e-6 and ~1e-5), so no pose a stage
    accepted before is refused now; the poses the stages compute (PnP, the bilateral filter,
    the placement, poses read back from float32) are orthonormal to ~1e-7, far inside it. At
    the limit a length changes by at most ~1.5e-4: < 50 um for a point 0.3 m from the
    bracelet's origin, well under a pixel (the last row matters only to code that multiplies
    by the whole matrix; the stages read R and t). The rasteriser keeps its own, tighter
    viewmat check. ``where`` and ``error`` as in :func:`check_K`.
    """
    T = _finite_matrix(pose, 4, where, error)
    R = T[:3, :3]
    if (np.abs(R.T @ R - np.eye(3)).max() > RIGID_TOL or np.linalg.det(R) <= 0
            or np.abs(T[3] - [0.0, 0.0, 0.0, 1.0]).max() > RIGID_TOL):
        raise error(f"{where}: not a rigid transform (rotation must be orthonormal with det +1, "
                    "last row [0, 0, 0, 1])")
    return T


def pixel_rays(K, px, *, reciprocal: bool = False) -> np.ndarray:
    """f64[..., 3] camera-frame rays ``K^-1 [x, y, 1]`` (camera z = 1) of pixels ``px``
    f[..., 2] (x, y); the one unprojection every stage uses.

    ``y' = (y - cy) / fy``, ``x' = ((x - cx) - s y') / fx`` (the skew term only when s != 0),
    which is bit for bit what ``np.linalg.solve(K, [x, y, 1])`` gives for one pixel.
    ``reciprocal=True`` multiplies by ``1 / fx`` and ``1 / fy`` instead of dividing: what
    LAPACK's solve gives for several pixels at once (up to 1 ulp from dividing); the anchor
    lift (stages/geometry/_pose.py) has always computed that, so it keeps its bytes.
    """
    K = np.asarray(K, dtype=np.float64)
    px = np.asarray(px)
    fx, s, cx, fy, cy = K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]
    dy, dx = px[..., 1] - cy, px[..., 0] - cx
    y = dy * (1 / fy) if reciprocal else dy / fy
    if s != 0:
        dx = dx - s * y
    x = dx * (1 / fx) if reciprocal else dx / fx
    return np.stack([x, y, np.ones(np.shape(x))], axis=-1)


def unproject(K, px, z, *, reciprocal: bool = False) -> np.ndarray:
    """f64[..., 3] camera-frame points at z-depth ``z`` f[...] (m, camera z, not ray length)
    of pixels ``px`` f[..., 2]: ``z * K^-1 [x, y, 1]`` (see :func:`pixel_rays`)."""
    return pixel_rays(K, px, reciprocal=reciprocal) * np.asarray(z)[..., None]


def check_dist(dist, where: str = "dist") -> np.ndarray | None:
    """Validate OpenCV distortion coefficients: None, or finite f64[k] with k in DIST_LENGTHS."""
    if dist is None:
        return None
    try:
        d = np.asarray(dist, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise CameraError(f"{where}: expected a list of numbers") from None
    if d.size not in DIST_LENGTHS:
        raise CameraError(f"{where}: expected 4, 5, 8, 12 or 14 OpenCV distortion coefficients, "
                          f"got {d.size}")
    if not np.all(np.isfinite(d)):
        raise CameraError(f"{where}: distortion coefficients must be finite, got {d.tolist()}")
    return d


def scale_intrinsics(K, from_size, to_size) -> np.ndarray:
    """f64[3,3] K for the same camera after resizing the frame from ``from_size`` to ``to_size``.

    Sizes are (w, h). With integer pixel centres a pixel coordinate maps as
    ``x' = (x + 0.5) * sx - 0.5`` (``sx = w'/w``, same for y), so ``fx' = fx*sx``,
    ``s' = s*sx``, ``cx' = (cx + 0.5)*sx - 0.5``, ``fy' = fy*sy``, ``cy' = (cy + 0.5)*sy - 0.5``.
    """
    K = check_K(K)
    fw, fh = _check_size(from_size, "scale_intrinsics: from_size")
    tw, th = _check_size(to_size, "scale_intrinsics: to_size")
    sx, sy = tw / fw, th / fh
    out = K.copy()
    out[0, 0] *= sx
    out[0, 1] *= sx
    out[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    out[1, 1] *= sy
    out[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return out

def _check_size(size, where: str) -> tuple[int, int]:
    try:
        w, h = size
    except (TypeError, ValueError):
        raise CameraError(f"{where}: expected a size (width, height), got {size!r}") from None
    if not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v > 0
               for v in (w, h)):
        raise CameraError(f"{where}: width and height must be positive integers, got {size!r}")
    return int(w), int(h)
