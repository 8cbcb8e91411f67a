"""Camera intrinsics: reading calibration files, resizing, undistortion.

Conventions (shared with :mod:`stages.geometry._depth`):

* OpenCV camera frame: x right, y down, z forward; units are metres.
* ``K`` is ``float64[3, 3]`` in pixels, ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` (``s`` is the
  skew, normally 0). Pixel centres are at integer coordinates: column ``u`` covers
  ``x in [u - 0.5, u + 0.5)``, so the image centre of a ``W x H`` frame is ``((W-1)/2, (H-1)/2)``.
* ``dist`` is ``float64[k]`` with k in {4, 5, 8, 12, 14}: OpenCV's
  ``(k1, k2, p1, p2[, k3[, k4, k5, k6[, s1, s2, s3, s4[, tx, ty]]]])``, or ``None``.
* Sizes are ``(width, height)`` in pixels.

Every problem a user can cause raises :class:`CameraError` (a ``ValueError``) with one line that
names the file/key and what was expected. ``cv2`` and ``yaml`` are imported inside functions.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Callable

import numpy as np

from stages.common.camera import (
    DIST_LENGTHS,
    CameraError,
    _check_size,
    check_dist,
    check_K,
)

CAMERA_KEYS = ("fx", "fy", "cx", "cy", "K", "dist", "distortion", "width", "height")


CAMERA_EXTENSIONS = (".yaml", ".yml", ".json", ".dat")




def read_camera_file(path) -> dict:
    """Read intrinsics from YAML (.yaml/.yml) or JSON (.json) (``.dat``: :func:`read_opencv_dat`).

    The file is one mapping with either ``fx, fy, cx, cy`` (pixels) or ``K`` (3x3 nested list),
    optionally ``dist`` or ``distortion`` (4, 5, 8, 12 or 14 OpenCV coefficients) and ``width``,
    ``height`` (the frame size the calibration was made at; both or neither).

    Returns ``{"K": f64[3,3], "dist": f64[k] or None, "size": (w, h) or None}``.
    """
    p = Path(path)
    ext = p.suffix.lower()
    if ext not in CAMERA_EXTENSIONS:
        raise CameraError(f"{p}: unknown camera file type {p.suffix!r}; use one of "
                          f"{', '.join(CAMERA_EXTENSIONS)}")
    if not p.is_file():
        raise CameraError(f"camera file not found: {p}")
    if ext == ".dat":
        return read_opencv_dat(p)
    text = p.read_text(encoding="utf-8", errors="replace")
    if ext == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as e:
            raise CameraError(f"{p}: invalid JSON ({e.msg} at line {e.lineno})") from None
    else:
        import yaml

        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as e:
            mark = getattr(e, "problem_mark", None)
            at = f" at line {mark.line + 1}" if mark is not None else ""
            raise CameraError(f"{p}: invalid YAML{at} (OpenCV FileStorage '%YAML:1.0' files are "
                              f"not supported; write plain fx/fy/cx/cy keys)") from None
    if not isinstance(data, dict):
        raise CameraError(f"{p}: expected a mapping with keys fx, fy, cx, cy (or K), got "
                          f"{type(data).__name__}")
    return _camera_from_mapping(data, str(p))


def _number(data: dict, key: str, where: str) -> float:
    v = data[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise CameraError(f"{where}: key {key!r} must be a number, got {v!r}")
    if not math.isfinite(v):
        raise CameraError(f"{where}: key {key!r} must be finite, got {v!r}")
    return float(v)


def _camera_from_mapping(data: dict, where: str) -> dict:
    unknown = [k for k in data if k not in CAMERA_KEYS]
    if unknown:
        raise CameraError(f"{where}: unknown key {unknown[0]!r}; valid keys are "
                          f"{', '.join(CAMERA_KEYS)}")
    scalar = [k for k in ("fx", "fy", "cx", "cy") if k in data]
    if "K" in data:
        if scalar:
            raise CameraError(f"{where}: give either 'K' or fx, fy, cx, cy, not both")
        K = check_K(data["K"], f"{where}: key 'K'")
    else:
        missing = [k for k in ("fx", "fy", "cx", "cy") if k not in data]
        if missing:
            raise CameraError(f"{where}: missing key {missing[0]!r}; expected fx, fy, cx, cy "
                              f"(pixels) or K (3x3)")
        fx, fy, cx, cy = (_number(data, k, where) for k in ("fx", "fy", "cx", "cy"))
        K = check_K([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], where)
    if "dist" in data and "distortion" in data:
        raise CameraError(f"{where}: give either 'dist' or 'distortion', not both")
    dkey = "dist" if "dist" in data else "distortion"
    dist = check_dist(data.get(dkey), f"{where}: key {dkey!r}")
    size = None
    if ("width" in data) != ("height" in data):
        raise CameraError(f"{where}: give both 'width' and 'height' (the calibration size) "
                          f"or neither")
    if "width" in data:
        size = _check_size((data["width"], data["height"]), f"{where}: keys 'width'/'height'")
    return {"K": K, "dist": dist, "size": size}


def read_opencv_dat(path) -> dict:
    """Read a calibration ``.dat`` file of this layout (whitespace-separated numbers)::

        intrinsic:
        fx 0 cx
        0 fy cy
        0 0 1
        distortion:
        k1 k2 p1 p2 k3

    Returns ``{"K": f64[3,3], "dist": f64[k], "size": None}`` (the file has no size).
    """
    p = Path(path)
    if not p.is_file():
        raise CameraError(f"camera file not found: {p}")
    lines = [ln.strip() for ln in p.read_text(encoding="utf-8", errors="replace").splitlines()]
    lines = [ln for ln in lines if ln and not ln.startswith("#")]

    def section(name: str, rows: int, cols: tuple[int, ...]) -> list[list[float]]:
        heads = [i for i, ln in enumerate(lines) if ln.lower() == name + ":"]
        if not heads:
            raise CameraError(f"{p}: no '{name}:' line found (expected 'intrinsic:' + 3 rows, "
                              f"'distortion:' + 1 row)")
        body = []
        for ln in lines[heads[0] + 1: heads[0] + 1 + rows]:
            if ln.endswith(":"):
                break
            try:
                body.append([float(t) for t in ln.split()])
            except ValueError:
                raise CameraError(f"{p}: '{name}:' row {ln!r} is not a row of numbers") from None
        if len(body) < rows:
            raise CameraError(f"{p}: truncated file: '{name}:' needs {rows} row(s), found "
                              f"{len(body)}")
        for row in body:
            if len(row) not in cols:
                want = " or ".join(str(c) for c in cols)
                raise CameraError(f"{p}: '{name}:' rows need {want} numbers, found {len(row)}")
        return body

    K = check_K(section("intrinsic", 3, (3,)), f"{p}: 'intrinsic:'")
    dist = check_dist(section("distortion", 1, DIST_LENGTHS)[0], f"{p}: 'distortion:'")
    return {"K": K, "dist": dist, "size": None}


def undistorter(K, dist, size) -> Callable[[np.ndarray], np.ndarray]:
    """A function ``frame -> undistorted frame`` for frames of ``size`` (w, h).

    ``frame`` is ``uint8[H, W, 3]`` (any dtype/channel count ``cv2.remap`` takes also works);
    the output has the same shape and dtype and is seen by the ideal pinhole camera with the
    SAME ``K`` (``newCameraMatrix=K``). Maps are computed once (float32, bilinear sampling,
    replicated border). With ``dist`` None or all zero the function returns a copy.
    """
    import cv2

    K = check_K(K)
    d = check_dist(dist)
    w, h = _check_size(size, "undistorter: size")
    if d is None or not np.any(d):
        def identity(frame: np.ndarray) -> np.ndarray:
            _check_frame(frame, w, h)
            return np.array(frame, copy=True)
        return identity
    map_x, map_y = cv2.initUndistortRectifyMap(K, d, None, K, (w, h), cv2.CV_32FC1)

    def undistort(frame: np.ndarray) -> np.ndarray:
        _check_frame(frame, w, h)
        return cv2.remap(np.ascontiguousarray(frame), map_x, map_y, cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE)
    return undistort


def _check_frame(frame, w: int, h: int) -> None:
    shape = getattr(frame, "shape", None)
    if shape is None or len(shape) not in (2, 3) or tuple(shape[:2]) != (h, w):
        raise CameraError(f"undistorter: expected a frame of {w}x{h} pixels (H, W[, C] = "
                          f"{h}, {w}), got shape {shape}")
