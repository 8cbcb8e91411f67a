"""Hand-made wrist ground truth for real clips, and scores of a pipeline's bracelet against it.

Files live in ``tests/data/annotations/<clip-stem>.json``, one per clip::

    {"video": "../shared/data/videos/NAME.mp4", "size": [W, H], "every": 5, "arm": "right",
     "annotator": "...", "note": "... (optional)",
     "frames": {"0": {"wrist": [x, y], "axis": [[x, y], [x, y]], "width_px": 55.0,
                      "bracelet": [x, y]},
                "5": {"visible": false, "why": "wrist out of frame"}, ...}}

* ``video`` is relative to the repository root; ``size`` is the source video's [width, height].
* ``frames`` keys are source frame indices (decimal strings, normally every ``every``-th frame).
* A visible frame has ``wrist``: the centre of the wrist crease (mid-way across the arm);
  ``axis``: two distinct points on the forearm's centre line, [near the wrist, toward the elbow]
  (the forearm's direction, not the hand's); ``width_px`` > 0: the wrist's apparent width across
  the arm; optionally ``bracelet``: the centre of a real bracelet the person wears.
* A frame that cannot be scored is ``{"visible": false, "why": "..."}`` (out of frame, covered).

Conventions
* Points are (x, y) = (column, row) in SOURCE pixels with integer pixel centres.
* A pipeline working at ``scale`` = working px / source px (e.g. 640/720) is mapped back with
  the half-pixel-centre rule ``src = (work + 0.5) / scale - 0.5``; directions are unchanged.

Centre error (:func:`score`). A bracelet is worn on the forearm proximal of the wrist crease; the
default asks for its centre about one wrist width up the forearm, but users may move it. So the
error is, in wrist widths, the perpendicular distance from the projected bracelet centre to the
annotated forearm axis line (through the two axis points) PLUS the distance by which its position
along the axis falls outside ``[crease - 0.25 width (toward the hand), crease + 2.0 widths
(toward the elbow)]`` (0 inside). ``along_widths`` is that signed position (crease -> elbow) in
widths. The axis error is the angle between the undirected lines, 0..90 degrees. A visible frame
is "ok" when the bracelet is shown, its centre error is <= 0.25 and its axis error <= 10 degrees.

Every problem in a file raises :class:`AnnotationError` (a ``ValueError``) with one line.
Only numpy is imported at module level.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ALONG_RANGE = (-0.25, 2.0)   # allowed centre position along the axis, wrist widths from crease
OK_CENTER_WIDTHS = 0.25      # "ok" frame: centre error at most this many widths ...
OK_AXIS_DEG = 10.0           # ... and axis error at most this many degrees
_TOP_KEYS = ("video", "size", "every", "arm", "frames")


class AnnotationError(ValueError):
    """A malformed annotation file or a score input the caller can fix."""


@dataclass
class Annotation:
    """One clip's ground truth; ``frames`` maps source frame index -> the frame's dict."""

    video: str
    size: tuple
    every: int
    arm: str
    frames: dict = field(default_factory=dict)
    annotator: str = ""
    note: str = ""

    def visible(self, i: int) -> bool:
        """True when frame ``i`` is annotated and visible."""
        f = self.frames.get(int(i))
        return f is not None and f.get("visible", True) is not False


# ----------------------------------------------------------------------------- loading
def _point(v, where: str) -> list:
    if (not isinstance(v, (list, tuple)) or len(v) != 2
            or not all(isinstance(c, (int, float)) and not isinstance(c, bool) for c in v)
            or not all(math.isfinite(c) for c in v)):
        raise AnnotationError(f"{where}: expected a point [x, y] of 2 finite numbers, got {v!r}")
    return [float(v[0]), float(v[1])]


def _frame(v, where: str) -> dict:
    if not isinstance(v, dict):
        raise AnnotationError(f"{where}: expected an object, got {type(v).__name__}")
    if v.get("visible", True) is False:
        why = v.get("why")
        if not isinstance(why, str) or not why.strip():
            raise AnnotationError(f"{where}: a not-visible frame needs a non-empty 'why' string")
        return {"visible": False, "why": why}
    if "visible" in v and v["visible"] is not True:
        raise AnnotationError(f"{where}: 'visible' must be true or false, got {v['visible']!r}")
    for k in ("wrist", "axis", "width_px"):
        if k not in v:
            raise AnnotationError(f"{where}: missing key {k!r} (or give visible: false + why)")
    out = {"wrist": _point(v["wrist"], f"{where}.wrist")}
    ax = v["axis"]
    if not isinstance(ax, (list, tuple)) or len(ax) != 2:
        raise AnnotationError(f"{where}.axis: expected [[x, y], [x, y]], got {ax!r}")
    a0, a1 = _point(ax[0], f"{where}.axis[0]"), _point(ax[1], f"{where}.axis[1]")
    if math.hypot(a1[0] - a0[0], a1[1] - a0[1]) < 1e-6:
        raise AnnotationError(f"{where}.axis: the two points coincide ({a0})")
    out["axis"] = [a0, a1]
    w = v["width_px"]
    if isinstance(w, bool) or not isinstance(w, (int, float)) or not math.isfinite(w) or w <= 0:
        raise AnnotationError(f"{where}.width_px: expected a number > 0, got {w!r}")
    out["width_px"] = float(w)
    if "bracelet" in v:
        out["bracelet"] = _point(v["bracelet"], f"{where}.bracelet")
    return out


def load(path) -> Annotation:
    """Read and check one annotation file (format in the module docstring)."""
    p = Path(path)
    try:
        d = json.loads(p.read_text())
    except OSError as e:
        raise AnnotationError(f"{p}: cannot read ({e.strerror or e})") from None
    except json.JSONDecodeError as e:
        raise AnnotationError(f"{p}: not JSON ({e.msg} at line {e.lineno})") from None
    if not isinstance(d, dict):
        raise AnnotationError(f"{p}: expected a JSON object at the top level")
    missing = [k for k in _TOP_KEYS if k not in d]
    if missing:
        raise AnnotationError(f"{p}: missing key(s) {', '.join(missing)}")
    if not isinstance(d["video"], str) or not d["video"]:
        raise AnnotationError(f"{p}: 'video' must be a non-empty string")
    size = d["size"]
    if (not isinstance(size, (list, tuple)) or len(size) != 2
            or not all(isinstance(s, int) and not isinstance(s, bool) and s > 0 for s in size)):
        raise AnnotationError(f"{p}: 'size' must be [width, height] positive ints, got {size!r}")
    every = d["every"]
    if not isinstance(every, int) or isinstance(every, bool) or every < 1:
        raise AnnotationError(f"{p}: 'every' must be an int >= 1, got {every!r}")
    if not isinstance(d["arm"], str):
        raise AnnotationError(f"{p}: 'arm' must be a string, got {d['arm']!r}")
    if not isinstance(d["frames"], dict):
        raise AnnotationError(f"{p}: 'frames' must be an object keyed by frame index")
    frames = {}
    for k, v in d["frames"].items():
        if not (isinstance(k, str) and k.isdigit() and k.isascii()):
            raise AnnotationError(f"{p}: frame key {k!r} is not a non-negative integer")
        frames[int(k)] = _frame(v, f"{p.name}: frame {k}")
    return Annotation(video=d["video"], size=(int(size[0]), int(size[1])), every=every,
                      arm=d["arm"], frames=dict(sorted(frames.items())),
                      annotator=str(d.get("annotator", "")), note=str(d.get("note", "")))


# ----------------------------------------------------------------------------- scoring
def _stats(xs: list) -> tuple:
    v = np.asarray([x for x in xs if x is not None], float)
    if v.size == 0:
        return None, None
    return float(np.median(v)), float(np.percentile(v, 95))


def to_source_px(work_px, scale: float) -> np.ndarray:
    """Working-pixel points f[...,2] -> source pixels: ``(work + 0.5) / scale - 0.5``."""
    return (np.asarray(work_px, np.float64) + 0.5) / float(scale) - 0.5


def frame_errors(frame: dict, center_src, axis_dir) -> dict:
    """Errors of one shown bracelet against one visible annotated frame (source px).

    Returns {"center_err_widths", "along_widths", "perp_widths", "axis_err_deg"}; a value is
    None where its input is not finite (e.g. a NaN axis direction).
    """
    w = frame["width_px"]
    a0, a1 = (np.asarray(a, float) for a in frame["axis"])
    u = (a1 - a0) / np.linalg.norm(a1 - a0)                     # toward the elbow
    c = np.asarray(center_src, float)
    out = {"center_err_widths": None, "along_widths": None, "perp_widths": None,
           "axis_err_deg": None}
    if np.all(np.isfinite(c)):
        perp = abs(float((c - a0)[0] * u[1] - (c - a0)[1] * u[0]))
        along = float(np.dot(c - np.asarray(frame["wrist"], float), u)) / w
        outside = max(0.0, ALONG_RANGE[0] - along, along - ALONG_RANGE[1])
        out.update(center_err_widths=perp / w + outside, along_widths=along,
                   perp_widths=perp / w)
    d = np.asarray(axis_dir, float)
    n = float(np.linalg.norm(d)) if np.all(np.isfinite(d)) else 0.0
    if n > 1e-12:
        cos = min(1.0, abs(float(np.dot(d / n, u))))
        out["axis_err_deg"] = math.degrees(math.acos(cos))
    return out


def score(ann: Annotation, frame_index, center_px, axis_dir, shown, *, scale: float = 1.0,
          off_arm=None) -> dict:
    """Score a pipeline's per-frame bracelet against ``ann`` (see the module docstring).

    frame_index i[N]: source frame index of each decoded frame (unique). center_px f[N,2]: the
    projected bracelet centre in working px. axis_dir f[N,2]: image direction of the bracelet's
    axis (any sign or length; NaN allowed). shown bool[N]: bracelet drawn. scale: working px per
    source px. off_arm bool[N] or None: frames drawn off the arm mask.
    Only annotated frames that were decoded are scored. Per-frame lists (``frames``,
    ``center_err_widths``, ``along_widths``, ``axis_err_deg``) cover the visible shown frames,
    in frame order; None marks a value that could not be computed. Rates are None when their
    denominator is 0.
    """
    fi = np.asarray(frame_index)
    if fi.ndim != 1 or (fi.size and not np.issubdtype(fi.dtype, np.integer)):
        raise AnnotationError(f"frame_index: expected int[N], got {fi.dtype}{list(fi.shape)}")
    n = fi.shape[0]
    c = np.asarray(center_px, np.float64)
    a = np.asarray(axis_dir, np.float64)
    s = np.asarray(shown)
    for name, arr, shape in (("center_px", c, (n, 2)), ("axis_dir", a, (n, 2)),
                             ("shown", s, (n,))):
        if arr.shape != shape:
            raise AnnotationError(f"{name}: expected shape {shape}, got {arr.shape}")
    s = s.astype(bool)
    oa = None
    if off_arm is not None:
        oa = np.asarray(off_arm)
        if oa.shape != (n,):
            raise AnnotationError(f"off_arm: expected shape ({n},), got {oa.shape}")
        oa = oa.astype(bool)
    if not (isinstance(scale, (int, float)) and math.isfinite(scale) and scale > 0):
        raise AnnotationError(f"scale: expected a number > 0, got {scale!r}")
    if len(np.unique(fi)) != n:
        raise AnnotationError("frame_index: duplicate source frame indices")
    src = to_source_px(c, scale)
    res = {"annotated": 0, "visible": 0, "not_visible": 0, "shown_visible": 0,
           "shown_not_visible": 0, "frames": [], "center_err_widths": [], "along_widths": [],
           "axis_err_deg": [], "ok": 0}
    n_off = 0
    for j in np.argsort(fi, kind="stable"):
        f = ann.frames.get(int(fi[j]))
        if f is None:
            continue
        res["annotated"] += 1
        if oa is not None and s[j] and oa[j]:
            n_off += 1
        if f.get("visible", True) is False:
            res["not_visible"] += 1
            res["shown_not_visible"] += int(s[j])
            continue
        res["visible"] += 1
        if not s[j]:
            continue
        res["shown_visible"] += 1
        e = frame_errors(f, src[j], a[j])
        res["frames"].append(int(fi[j]))
        res["center_err_widths"].append(e["center_err_widths"])
        res["along_widths"].append(e["along_widths"])
        res["axis_err_deg"].append(e["axis_err_deg"])
        res["ok"] += int(e["center_err_widths"] is not None and e["axis_err_deg"] is not None
                         and e["center_err_widths"] <= OK_CENTER_WIDTHS
                         and e["axis_err_deg"] <= OK_AXIS_DEG)
    v = res["visible"]
    res["recall"] = res["shown_visible"] / v if v else None
    res["ok_fraction"] = res["ok"] / v if v else None
    res["center_err_median"], res["center_err_p95"] = _stats(res["center_err_widths"])
    res["axis_err_median"], res["axis_err_p95"] = _stats(res["axis_err_deg"])
    res["along_median"], _ = _stats(res["along_widths"])
    if oa is not None:
        res["off_arm"] = n_off                        # annotated frames shown off the arm
        res["off_arm_all"] = int(np.sum(s & oa))      # all decoded frames shown off the arm
    return res


# ----------------------------------------------------------------------------- stability
def frame_changes(poses, shown) -> dict:
    """Frame-to-frame tilt and scale changes of the bracelet over consecutive shown frames.

    poses f[N,4,4] object-to-camera (OpenCV camera; the object origin is the bracelet centre,
    its z axis the bracelet's axis); shown bool[N]. For each pair (t, t+1) with both shown and
    finite: ``tilt_deg`` = angle between the two object z axes (R[:, 2]) in degrees, and
    ``scale_change`` = |z_{t+1} / z_t - 1| of the centre's camera depth (t[2]), a fraction.
    Returns {"pairs", "tilt_deg", "scale_change", "tilt_p95", "scale_p95"} (p95 None if empty).
    """
    P = np.asarray(poses, np.float64)
    s = np.asarray(shown)
    if P.ndim != 3 or P.shape[1:] != (4, 4):
        raise AnnotationError(f"poses: expected shape (N, 4, 4), got {P.shape}")
    if s.shape != (P.shape[0],):
        raise AnnotationError(f"shown: expected shape ({P.shape[0]},), got {s.shape}")
    s = s.astype(bool)
    tilt, scl = [], []
    for t in range(P.shape[0] - 1):
        if not (s[t] and s[t + 1]):
            continue
        z0, z1 = P[t, :3, 2], P[t + 1, :3, 2]
        d0, d1 = P[t, 2, 3], P[t + 1, 2, 3]
        if not (np.all(np.isfinite(z0)) and np.all(np.isfinite(z1))):
            continue
        n0, n1 = np.linalg.norm(z0), np.linalg.norm(z1)
        if n0 < 1e-12 or n1 < 1e-12:
            continue
        cos = float(np.clip(np.dot(z0, z1) / (n0 * n1), -1.0, 1.0))
        tilt.append(math.degrees(math.acos(cos)))
        if math.isfinite(d0) and math.isfinite(d1) and abs(d0) > 1e-12:
            scl.append(abs(d1 / d0 - 1.0))
    return {"pairs": len(tilt), "tilt_deg": tilt, "scale_change": scl,
            "tilt_p95": float(np.percentile(tilt, 95)) if tilt else None,
            "scale_p95": float(np.percentile(scl, 95)) if scl else None}
