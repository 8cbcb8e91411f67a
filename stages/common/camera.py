"""camera: see the functions below."""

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


def check_K(K, where: str = "K") -> np.ndarray:
    """Validate and return ``K`` as f64[3,3]: finite, fx, fy > 0, K[1,0] == 0, K[2] == [0,0,1]."""
    try:
        K = np.asarray(K, dtype=np.float64)
    except (TypeError, ValueError):
        raise CameraError(f"{where}: expected a 3x3 matrix of numbers") from None
    if K.shape != (3, 3):
        raise CameraError(f"{where}: expected a 3x3 matrix, got shape {K.shape}")
    if not np.all(np.isfinite(K)):
        raise CameraError(f"{where}: all entries must be finite numbers, got {K.tolist()}")
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise CameraError(f"{where}: fx and fy must be > 0, got fx={K[0, 0]}, fy={K[1, 1]}")
    if K[1, 0] != 0 or not np.array_equal(K[2], [0.0, 0.0, 1.0]):
        raise CameraError(f"{where}: expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]], "
                          f"got {K.tolist()}")
    return K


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
