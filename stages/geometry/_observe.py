"""Per-frame observation of one arm: wrist, elbow, forearm axis and width, hand, arm mask.

`observe` runs three MediaPipe legacy solutions over a clip, all bundled inside the wheel (no
download): Pose (model_complexity=1 = pose_landmark_full, tracking mode, with its person
segmentation), Hands (tracking mode, model_complexity=1, two hands; see _hand.py) and, on frames
where Pose finds no person, SelfieSegmentation (model_selection=0) for the mask. Close-ups of a
forearm alone usually have no detectable body, so everything except the elbow also works from
Hands + mask. The mask also takes each confident hand's skin region (stages/geometry/_skin.py,
the person's skin colour learnt from their palms): segmentation misses bare forearms on close-ups.

One arm is followed through the clip by continuity: each frame's hands are matched to the
previous wrist position (MediaPipe's handedness label flips from frame to frame, so it only
names the arm where nothing else can). The forearm axis comes from the pose elbow when it is
confidently seen, else from the mask: the mask's occupancy on rays in an annulus proximal of the
wrist, away from the hand (the hand bends at the wrist, so its own direction is never used).

Conventions
* Frames ``u8[H,W,3]`` sRGB RGB. Pixels ``(x, y) = (column, row)`` with integer pixel centres
  (OpenCV). Models run on a copy downscaled by ``s`` when the long side exceeds ``max_side``;
  points map back by the half-pixel-centre rule ``x_in = (x_small + 0.5) / s - 0.5``.
* "left" / "right" name the person's own arm (Pose's landmark names; _hand.py un-mirrors the
  Hands labels to the same meaning for an unmirrored camera).
* ``axis`` is a unit image direction from the wrist toward the elbow.
* ``palm_normal`` is in MediaPipe's hand world frame (camera axes: x right, y down, z away from
  the camera), ``(w5 - w0) x (w17 - w0)`` normalised, which leaves the palm side of a right
  hand and the back of a left one; it is negated for a right arm, so it always points out of the
  BACK of the hand (dorsal side). Checked on handpose3d: a right hand palm-down on the desk gives
  a normal pointing up (cam1, side view) and toward the camera (cam0, top view).
* Unknown values are NaN with confidence 0. Fixed letters: T frames.

Every problem a caller can cause raises ``ValueError`` with one line. ``mediapipe`` and ``cv2``
are imported inside functions, so importing this module is cheap.
"""

from __future__ import annotations

import math
import time

import numpy as np

from stages.geometry._hand import (
    INDEX_MCP,
    INSTALL,
    LENGTH_FACTOR,
    MIDDLE_MCP,
    MP_THRESHOLD,
    PINKY_MCP,
    WIDTH_FACTOR,
    WRIST,
)
from stages.geometry._hand import missing as _hand_missing
from stages.geometry._hand import native_logs_filtered, solutions

ARMS = ("left", "right")
# Pose landmark indices (person's own side): shoulder, elbow, wrist, pinky, index, thumb
POSE_IDX = {"left": (11, 13, 15, 17, 19, 21), "right": (12, 14, 16, 18, 20, 22)}
VIS_MIN = 0.5          # a pose landmark counts as seen at this visibility
ELBOW_MIN = 0.6        # pose elbow visibility needed to take the axis from it
POSE_WRIST_CONF = 0.6  # a pose-only wrist (not the crease itself) gets visibility * this
GATE_HAND = 2.0        # match gate: this many palm lengths |0-9| from the reference ...
GATE_DIAG = 0.08       # ... or this fraction of the image diagonal, whichever is larger,
GATE_GROW = 0.25       # ... growing by this factor per frame since the arm was last matched
GATE_MAX_GROW = 2.0
OTHER_AGE = 10         # frames the other hand's last position keeps vetoing matches near it
# Mask axis: annulus RING = (inner, outer) radii in palm lengths |0-9| (~9 cm on an adult), so
# 5-14 cm up the forearm; rays within HAND_CONE degrees of the hand's direction are ignored.
RING = (0.6, 1.6)
HAND_CONE = 60.0
WIDTH_GUESS = 0.6      # forearm width ~ this * |0-9| (5.5 cm / 9 cm), before one is measured
SEG_THRESHOLD = 0.5
MAX_WIDTH = 2.0        # a width walk longer than this * |0-9| has run into the body
ELBOW_PALMS = 1.0      # a pose elbow nearer the wrist than this * |0-9| is not trusted ...
ELBOW_SUPPORT = 0.5    # ... nor one whose first RING of forearm is off the mask this often
SKIN_HAND = 0.5        # hands this confident seed the skin region added to the mask ...
SKIN_REACH = 3.0       # ... which reaches this many palm lengths |0-9| from the wrist ...
SKIN_MISSED = 0.7      # ... and is added where the segmentation covers less of it than this
SKIN_MAX_AREA = 6.0    # a region over this many squared palm lengths is not an arm: dropped
SKIN_AXIS_MIN = 0.3    # least confidence of a forearm axis read from the skin region; ...
SKIN_AXIS_PREFER = 0.5  # ... from this one it is taken over the mask's (a bare forearm's
                        # outline is sharper than a segmentation's, which merges the body) ...
ELBOW_SKIN_DEG = 15.0   # ... and a pose elbow further than this off its line is not used


def missing() -> str | None:
    """Why the observer can't run here, or None. Cheap: finds modules and model files."""
    why = _hand_missing()
    if why is not None:
        return why
    import importlib.util
    import os

    spec = importlib.util.find_spec("mediapipe")
    root = os.path.dirname(spec.origin) if spec and spec.origin else ""
    for rel in ("pose_landmark/pose_landmark_full.tflite", "pose_detection/pose_detection.tflite",
                "hand_landmark/hand_landmark_full.tflite",
                "selfie_segmentation/selfie_segmentation.tflite"):
        if not os.path.exists(os.path.join(root, "modules", rel)):
            return f"mediapipe lacks its bundled model modules/{rel} ({INSTALL})"
    return None


def _solutions():
    return solutions("pose", "hands", "selfie_segmentation", who="observe")


# ----------------------------------------------------------------------------- mask geometry
def _lookup(mask: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(value bool[...], inside bool[...]) of a binary mask at the nearest pixel of f[...,2]."""
    H, W = mask.shape
    xi, yi = np.rint(pts[..., 0]), np.rint(pts[..., 1])
    with np.errstate(invalid="ignore"):
        inside = (xi >= 0) & (xi <= W - 1) & (yi >= 0) & (yi <= H - 1)
    xi = np.where(inside, xi, 0).astype(np.intp)
    yi = np.where(inside, yi, 0).astype(np.intp)
    return (mask[yi, xi] > 0) & inside, inside


def _runs(on: np.ndarray) -> list[np.ndarray]:
    """Index arrays of the circular runs of True in bool[N]."""
    n = len(on)
    if on.all():
        return [np.arange(n)]
    if not on.any():
        return []
    start = int(np.argmin(on))  # a False: unroll the circle from there
    idx = (np.arange(n) + start) % n
    out, cur = [], []
    for i in idx:
        if on[i]:
            cur.append(i)
        elif cur:
            out.append(np.array(cur))
            cur = []
    if cur:
        out.append(np.array(cur))
    return out


def forearm_axis_from_mask(mask, wrist, radius: float, *, hand_dir=None,
                           prior=None) -> tuple[np.ndarray, float]:
    """The forearm's image direction at the wrist from a binary arm mask.

    mask: u8/bool[H,W] (nonzero = arm). wrist: (x, y) px. radius: px scale, the palm length
    |0-9|; rays from the wrist are sampled over RING * radius. hand_dir: (dx, dy) from the wrist
    toward the hand (rays within HAND_CONE of it are ignored), or None. prior: an expected axis
    (e.g. the previous frame's), or None (then -hand_dir). Of the runs of mask-covered ray
    angles, the one with the most cover weighted toward the prior is the forearm; its axis is the
    principal direction of its covered samples (area-weighted), signed away from the wrist.

    Returns (unit f64[2] from the wrist toward the elbow, conf 0..1); (NaN[2], 0.0) if no
    covered run exists.
    """
    m = np.asarray(mask)
    if m.ndim != 2:
        raise ValueError(f"forearm_axis_from_mask: expected a 2-D mask, got {list(m.shape)}")
    w = np.asarray(wrist, dtype=np.float64).reshape(2)
    nan = np.full(2, np.nan)
    if not (np.all(np.isfinite(w)) and np.isfinite(radius) and radius > 1.0):
        return nan, 0.0
    ang = np.deg2rad(np.arange(360.0))
    dirs = np.stack([np.cos(ang), np.sin(ang)], axis=1)                 # [A,2]
    r = np.linspace(RING[0] * radius, RING[1] * radius, 12)             # [R]
    pts = w + r[None, :, None] * dirs[:, None, :]                       # [A,R,2]
    val, inside = _lookup(m, pts)
    n_in = inside.sum(axis=1)
    occ = np.where(n_in >= 0.3 * len(r), val.sum(axis=1) / np.maximum(n_in, 1), 0.0)
    on = occ >= 0.5
    hd = None if hand_dir is None else np.asarray(hand_dir, dtype=np.float64).reshape(2)
    if hd is not None and np.all(np.isfinite(hd)) and np.linalg.norm(hd) > 0:
        hd = hd / np.linalg.norm(hd)
        on &= dirs @ hd < math.cos(math.radians(HAND_CONE))
    else:
        hd = None
    pr = None if prior is None else np.asarray(prior, dtype=np.float64).reshape(2)
    if pr is None or not np.all(np.isfinite(pr)) or np.linalg.norm(pr) == 0:
        pr = None
    given = pr is not None
    if pr is None and hd is not None:
        pr = -hd  # only to pick among runs: the hand's own direction never becomes the axis
    runs = _runs(on)
    if not runs:
        return nan, 0.0
    # a forearm crosses the ring as a run ~`expect` degrees wide: score each run by its shape
    # (wider runs are the body or a held object merged in) and by its nearness to the prior
    expect = 2 * math.degrees(math.atan(0.5 * WIDTH_GUESS / (0.5 * sum(RING))))

    def shape(n: int) -> float:
        return min(1.0, 1.5 * expect / n) * min(1.0, n / (0.3 * expect))

    def score(ix: np.ndarray) -> float:
        c = (dirs[ix] * occ[ix, None]).sum(axis=0)
        c = c / max(np.linalg.norm(c), 1e-9)
        near = 1.0 if pr is None else 0.1 + 0.9 * max(0.0, float(c @ pr) / np.linalg.norm(pr))
        return shape(len(ix)) * near * float(occ[ix].mean())

    best = max(runs, key=score)
    sel = val[best]                                                     # [a,R]
    off = (pts[best] - w)[sel]                                          # covered samples
    rw = np.broadcast_to(r[None, :], sel.shape)[sel]                    # area weight ~ r
    if len(off) < 3:
        return nan, 0.0
    cen = (off * rw[:, None]).sum(axis=0) / rw.sum()
    c = off - cen
    cov = (c * rw[:, None]).T @ c / rw.sum()
    evals, evecs = np.linalg.eigh(cov)
    u = evecs[:, 1]
    cdir = cen / max(np.linalg.norm(cen), 1e-9)
    if u @ cdir < 0:
        u = -u
    # a short, wide patch (forearm seen end-on, or merged with the body) has no long axis
    if evals[1] < 1.5 * evals[0] or u @ cdir < math.cos(math.radians(30)):
        u = cdir
    width = float(len(best))
    if width > 4.0 * expect and given:
        # the mask covers most of the ring (arm over the body, or a noisy mask): no shape to
        # read, so keep the expected direction at a low confidence
        return pr / np.linalg.norm(pr), 0.1
    conf = shape(len(best)) * float(occ[best].mean())
    if width > 4.0 * expect:
        conf = min(conf, 0.1)
    return u / np.linalg.norm(u), float(np.clip(conf, 0.0, 1.0))


def _sections(mask, wrist, axis, back: float, max_width: float | None):
    """The forearm's cross-sections near the wrist: at back * (0.8, 1.0, 1.2) along `axis`
    (unit toward the elbow after normalising) the perpendicular n = (-axis_y, axis_x) is walked
    both ways in 0.5 px steps to the first pixel off the mask (the edge put half a step before
    it). Returns [(reach along +n, reach along -n) px] of the stations where both walks ended
    on the mask's edge inside the image ([] for bad input); walks longer than max_width
    (default 4 * back) fail."""
    m = np.asarray(mask)
    w = np.asarray(wrist, dtype=np.float64).reshape(2)
    u = np.asarray(axis, dtype=np.float64).reshape(2)
    if not (np.all(np.isfinite(w)) and np.all(np.isfinite(u)) and np.isfinite(back)
            and back > 0.5):
        return []
    u = u / np.linalg.norm(u)
    n = np.array([-u[1], u[0]])
    lim = 4.0 * back if max_width is None else float(max_width)
    t = np.arange(0.0, lim + 0.5, 0.5)
    out = []
    for f in (0.8, 1.0, 1.2):
        c = w + f * back * u
        sides = []
        for sgn in (1.0, -1.0):
            val, inside = _lookup(m, c + sgn * t[:, None] * n)
            off = np.flatnonzero(~val)
            if len(off) == 0 or off[0] == 0 or not inside[off[0]]:
                break
            sides.append(t[off[0]] - 0.25)
        if len(sides) == 2:
            out.append((sides[0], sides[1]))
    return out


def _width_of(sections) -> tuple[float, float]:
    """(median width px, conf) of `_sections`' stations; (NaN, 0.0) if none measured."""
    if not sections:
        return float("nan"), 0.0
    widths = np.array([a + b for a, b in sections])
    med = float(np.median(widths))
    spread = float(np.max(np.abs(widths - med))) / max(med, 1.0)
    return med, float(len(widths) / 3.0 * max(0.0, 1.0 - 2.0 * spread))


def _offset_of(sections) -> float:
    """Median midpoint offset px along +n of `_sections`' stations; NaN if none measured."""
    return float(np.median([0.5 * (a - b) for a, b in sections])) if sections else float("nan")


def forearm_width(mask, wrist, axis, back: float, *,
                  max_width: float | None = None) -> tuple[float, float]:
    """The forearm's apparent width across `axis`, `back` px proximal of the wrist.

    mask: u8/bool[H,W]; wrist: (x, y) px; axis: unit (dx, dy) toward the elbow; back: px (about
    one wrist width). At back * (0.8, 1.0, 1.2) along the axis the perpendicular is walked both
    ways in 0.5 px steps to the first pixel off the mask (the edge is put half a step before it).
    max_width: walks longer than this (merged with the body) count as failed (default 4 * back).

    Returns (median width px, conf 0..1: the share of stations that measured, shrunk by their
    spread); (NaN, 0.0) if none did. A walk that leaves the image fails.
    """
    if np.asarray(mask).ndim != 2:
        raise ValueError(f"forearm_width: expected a 2-D mask, got {list(np.shape(mask))}")
    return _width_of(_sections(mask, wrist, axis, back, max_width))


def _elbow_plausible(elbow, wrist, palm, hand_dir, mask) -> bool:
    """Whether a (confident) pose elbow can give the axis: far enough up the arm, on the far
    side of the wrist from the hand (a wrist bends < 90 degrees), the forearm on the mask."""
    fore = np.asarray(elbow, np.float64) - wrist
    d = float(np.linalg.norm(fore))
    if not np.isfinite(d) or d < (ELBOW_PALMS * palm if palm else 2.0):
        return False
    u = fore / d
    hd = None if hand_dir is None else np.asarray(hand_dir, np.float64)
    if (hd is not None and np.all(np.isfinite(hd)) and np.linalg.norm(hd) > 0
            and u @ (hd / np.linalg.norm(hd)) > 0):
        return False
    if mask is not None and palm and mask.any():
        r = np.linspace(RING[0] * palm, min(RING[1] * palm, d), 10)
        val, inside = _lookup(mask, wrist + r[:, None] * u)
        if inside.sum() >= 3 and val.sum() < ELBOW_SUPPORT * inside.sum():
            return False
    return True


# ----------------------------------------------------------------------------- detection pass
def _check_frame(img, i: int, shape) -> np.ndarray:
    a = np.asarray(img)
    if a.dtype != np.uint8 or a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"observe: frame {i} must be u8[H,W,3] RGB, got {a.dtype}"
                         f"{list(a.shape)}; convert with np.asarray(img, np.uint8)")
    if shape is not None and a.shape != shape:
        raise ValueError(f"observe: frame {i} is {list(a.shape)} but frame 0 is {list(shape)}; "
                         f"all frames must share one size")
    return a


def _detect(frames, T, *, max_side, use_hands, use_pose, use_segment, progress):
    """Raw per-frame detections (pass 1): every frame read once, models in tracking mode.
    Pose (with its segmentation, or the selfie segmenter where it finds no one) and Hands are
    separate graphs with their own state: each frame goes to Pose on a second thread while
    Hands runs here (the graphs leave Python while they run), so the pass takes the longer
    of the two instead of their sum; the values are those of one thread."""
    from concurrent.futures import ThreadPoolExecutor

    import cv2

    mp_pose, mp_hands, mp_selfie = _solutions()
    first = _check_frame(frames[0], 0, None)
    H, W = first.shape[:2]
    s = min(1.0, max_side / max(H, W))
    size = (max(1, round(W * s)), max(1, round(H * s)))  # (w, h) the models see
    with native_logs_filtered():
        pose_m = mp_pose.Pose(static_image_mode=False, model_complexity=1,
                              smooth_landmarks=True, enable_segmentation=use_segment,
                              smooth_segmentation=True, min_detection_confidence=MP_THRESHOLD,
                              min_tracking_confidence=MP_THRESHOLD) if use_pose else None
        hands_m = mp_hands.Hands(static_image_mode=False, max_num_hands=2, model_complexity=1,
                                 min_detection_confidence=MP_THRESHOLD,
                                 min_tracking_confidence=MP_THRESHOLD) if use_hands else None
    selfie_m = None
    ms = {"pose": 0.0, "hands": 0.0, "segment": 0.0, "total": 0.0}
    pose_xy = np.full((T, 33, 2), np.nan)
    pose_vis = np.zeros((T, 33))
    hands_out: list[list[tuple]] = []
    mask = np.zeros((T, H, W), np.uint8)

    def body(i, small):
        """Pose and the segmentation of frame i (the second thread)."""
        nonlocal selfie_m
        seg = None
        if pose_m is not None:
            t0 = time.perf_counter()
            res = pose_m.process(small)
            ms["pose"] += time.perf_counter() - t0
            if res.pose_landmarks is not None:
                # normalised [0, 1] over the image's extent -> the input's pixel centres,
                # which is the half-pixel rule applied to the small image's pixels
                lm = res.pose_landmarks.landmark
                pose_xy[i] = [[p.x * W - 0.5, p.y * H - 0.5] for p in lm]
                pose_vis[i] = [p.visibility for p in lm]
                seg = res.segmentation_mask
        if seg is None and use_segment:
            t0 = time.perf_counter()
            if selfie_m is None:
                selfie_m = mp_selfie.SelfieSegmentation(model_selection=0)
            seg = selfie_m.process(small).segmentation_mask
            ms["segment"] += time.perf_counter() - t0
        if seg is not None:
            seg = np.asarray(seg, np.float32)
            if seg.shape != (H, W):
                seg = cv2.resize(seg, (W, H), interpolation=cv2.INTER_LINEAR)
            mask[i] = seg > SEG_THRESHOLD

    def hands_of(small) -> list[tuple]:
        found = []
        if hands_m is None:
            return found
        t0 = time.perf_counter()
        res = hands_m.process(small)
        ms["hands"] += time.perf_counter() - t0
        lms = res.multi_hand_landmarks or []
        worlds = res.multi_hand_world_landmarks or [None] * len(lms)
        labels = res.multi_handedness or [None] * len(lms)
        for lm, wl, cl in zip(lms, worlds, labels):
            xy = np.array([[p.x * W - 0.5, p.y * H - 0.5] for p in lm.landmark])
            world = (np.full((21, 3), np.nan) if wl is None else
                     np.array([[p.x, p.y, p.z] for p in wl.landmark]))
            side, score = None, 0.0
            if cl is not None and cl.classification:
                c = cl.classification[0]
                score = float(c.score)
                # MediaPipe assumes a mirrored selfie: its "Left" is the person's right
                side = {"Left": "right", "Right": "left"}.get(c.label)
            found.append((xy, world, side, score))
        return found

    pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="observe-pose")
    try:
        for i in range(T):
            t_all = time.perf_counter()
            img = first if i == 0 else _check_frame(frames[i], i, first.shape)
            small = img if s == 1.0 else cv2.resize(img, size, interpolation=cv2.INTER_AREA)
            small = np.ascontiguousarray(small)
            with native_logs_filtered():   # MediaPipe's start-up lines
                job = pool.submit(body, i, small)
                try:
                    hands_out.append(hands_of(small))
                finally:
                    job.result()
            ms["total"] += time.perf_counter() - t_all
            if progress is not None:
                progress(1)
    finally:
        pool.shutdown(wait=True)
        for m in (pose_m, hands_m, selfie_m):
            if m is not None:
                m.close()
    ms = {k: 1000.0 * v / T for k, v in ms.items()}
    return pose_xy, pose_vis, hands_out, mask, s, ms


# ----------------------------------------------------------------------------- following
def _palm_len(L: np.ndarray) -> float:
    return float(np.linalg.norm(L[MIDDLE_MCP] - L[WRIST]))


def _side_scores(pose_vis, hands_out) -> dict:
    """{side: f64[T]}: how well each arm is seen per frame. Hands' (un-mirrored) labels decide
    where any hand was found in the clip; Pose's sides only otherwise: without a face in view
    Pose often swaps or merges the two arms (seen on the pillow clip)."""
    if any(hands_out):
        return {sd: np.array([max([h[3] for h in f if h[2] == sd], default=0.0)
                              for f in hands_out]) for sd in ARMS}
    return {sd: np.where(pose_vis[:, POSE_IDX[sd][2]] >= VIS_MIN,
                         pose_vis[:, POSE_IDX[sd][2]], 0.0) for sd in ARMS}


def _anchor(pose_xy, pose_vis, hands_out, arm, seed, seed_frame):
    """(side, anchor frame, anchor position f64[2] or None) where following starts."""
    sc = _side_scores(pose_vis, hands_out)
    if seed is not None:
        cands = [(np.linalg.norm(h[0][WRIST] - seed), h[2]) for h in hands_out[seed_frame]
                 if h[2] is not None]
        if not cands:
            cands = [(np.linalg.norm(pose_xy[seed_frame, POSE_IDX[sd][2]] - seed), sd)
                     for sd in ARMS if pose_vis[seed_frame, POSE_IDX[sd][2]] >= VIS_MIN]
        pick = arm if arm != "auto" else (min(cands)[1] if cands else None)
        if pick is None:  # nothing seen at the seed frame: the name is a guess
            pick = max(ARMS, key=lambda sd: sc[sd].sum())
        return pick, seed_frame, seed
    side = arm if arm != "auto" else max(ARMS, key=lambda sd: sc[sd].sum())
    f = int(np.argmax(sc[side]))
    if sc[side][f] <= 0:
        return side, 0, None
    lab = [h for h in hands_out[f] if h[2] == side]
    if lab:
        return side, f, max(lab, key=lambda h: h[3])[0][WRIST].copy()
    return side, f, pose_xy[f, POSE_IDX[side][2]].copy()


def _pose_arms(pose_xy, pose_vis, i, sep) -> list[tuple]:
    """Frame i's seen pose arms as (wrist, elbow, elbow vis, wrist vis, hand point or None);
    none when the two wrists lie within `sep` px (Pose has merged the arms)."""
    out = []
    for sd in ARMS:
        _, el, wr, pk, ix, _ = POSE_IDX[sd]
        if pose_vis[i, wr] < VIS_MIN:
            continue
        hp = (pose_xy[i, [pk, ix]].mean(axis=0)
              if min(pose_vis[i, pk], pose_vis[i, ix]) >= 0.3 else None)
        out.append((pose_xy[i, wr], pose_xy[i, el], pose_vis[i, el], pose_vis[i, wr], hp))
    if len(out) == 2 and np.linalg.norm(out[0][0] - out[1][0]) < sep:
        return []
    return out


def observe(frames, *, arm: str = "auto", seed=None, seed_frame: int = 0, progress=None,
            max_side: int = 640, hands: bool = True, pose: bool = True,
            segment: bool = True, memo=None, frame_keys: list | None = None) -> dict:
    """Follow one arm through a clip and observe its wrist, forearm and hand on every frame.

    frames: a sequence with len() of u8[H,W,3] RGB (e.g. a zarr array); each is read once by the
    models, and frames with a confident hand once more for the skin region.
    arm: "left" | "right" (the person's own arm) | "auto": the arm whose wrist is nearest `seed`
    ((x, y) px at frame `seed_frame`) if given, else the arm best seen over the clip. Following
    starts at the seed (or at the frame where the named arm is best seen) and runs forward, then
    backward, by nearest wrist. Names come from the Hands labels (the majority along the followed
    track for a seed), from Pose's sides only when no hand is ever found.
    progress: called with 1 per frame done (tqdm.update). max_side: the models see frames
    downscaled to this long side. hands / pose / segment: which models run (segment off: the
    mask is all 0 and the axis comes from the pose elbow only). memo, frame_keys: a stage's
    memo (store/memo.py) and the frames' content keys: the skin model and each frame's skin
    region are taken from it where their frames and hands are the previous run's (the models
    themselves run in tracking mode over the clip: their state is not exposed).

    Returns a dict (T = len(frames); NaN where unknown, its conf 0):
      "wrist" f32[T,2] px (hand landmark 0, else the pose wrist), "wrist_conf" f32[T];
      "elbow" f32[T,2] px (pose), "elbow_conf" f32[T];
      "axis" f32[T,2] unit, wrist toward elbow (pose elbow, else the mask), "axis_conf" f32[T];
      "width_px" f32[T] forearm width on the mask ~one width proximal of the wrist,
      "width_conf" f32[T];
      "hand" f32[T,21,2] px, "hand_world" f32[T,21,3] m, "hand_score" f32[T];
      "palm_normal" f32[T,3] unit, out of the back of the hand (see the module docstring);
      "mask" u8[T,H,W] 1 = person / arm (segmentation and skin); "conf" f32[T] overall 0..1;
      "attrs": {"arm", "sources" (per frame: "pose" | "mask" | "skin" | "none", where the
      axis came from), "source_counts", "wrist_sources" (per frame: "hand" | "pose" | "none"),
      "hands_frames" (frames with a hand matched to the arm), "pose_frames" (frames where Pose
      found a person), "mask_frames", "scale" (model image / input), "size" [W, H],
      "_ms_per_frame" (pose, hands, segment: model time averaged over all T frames; total:
      pass 1; follow: pass 2; "_": timings, not part of what stages downstream depend on)}.
    """
    if not hasattr(frames, "__len__") or not hasattr(frames, "__getitem__"):
        raise ValueError(f"observe: frames must be a sequence with len() (a list or array of "
                         f"u8[H,W,3]), got {type(frames).__name__}")
    T = len(frames)
    if T == 0:
        raise ValueError("observe: frames is empty; pass at least one u8[H,W,3] frame")
    if arm not in ("auto",) + ARMS:
        raise ValueError(f"observe: arm must be 'auto', 'left' or 'right', got {arm!r}")
    if not (hands or pose):
        raise ValueError("observe: hands and pose are both off, so no wrist can be found; "
                         "enable at least one")
    if not isinstance(max_side, (int, np.integer)) or max_side < 32:
        raise ValueError(f"observe: max_side must be an integer >= 32, got {max_side!r}")
    if not isinstance(seed_frame, (int, np.integer)) or not 0 <= seed_frame < T:
        raise ValueError(f"observe: seed_frame must be an integer in [0, {T - 1}], "
                         f"got {seed_frame!r}")
    if seed is not None:
        try:
            seed = np.asarray(seed, dtype=np.float64).reshape(2)
        except (TypeError, ValueError):
            seed = np.array([np.nan])
        if seed.shape != (2,) or not np.all(np.isfinite(seed)):
            raise ValueError("observe: seed must be a finite (x, y) pixel position near the "
                             "wrist, or None")
    pose_xy, pose_vis, hands_out, mask, s, ms = _detect(
        frames, T, max_side=max_side, use_hands=hands, use_pose=pose, use_segment=segment,
        progress=progress)
    H, W = mask.shape[1:]
    skin_frames, skin = 0, None
    if segment and hands:
        t0 = time.perf_counter()
        skin_frames, skin = _add_skin(frames, hands_out, mask, s, memo, frame_keys)
        ms["skin"] = 1000.0 * (time.perf_counter() - t0) / T
    side, f0, p0 = _anchor(pose_xy, pose_vis, hands_out, arm, seed, int(seed_frame))
    t0 = time.perf_counter()
    args = (pose_xy, pose_vis, hands_out, mask if segment else None, (W, H), skin)
    out = _follow(*args, side, f0, p0)
    if arm == "auto" and seed is not None:
        # name the followed arm by the hands' labels along its whole track, not one frame's
        vote = {sd: sum(lb[1] for lb in out["labels"] if lb and lb[0] == sd) for sd in ARMS}
        named = max(ARMS, key=lambda sd: vote[sd])
        if vote[named] > vote[side]:
            side = named
            out = _follow(*args, side, f0, p0)
    out.pop("labels")
    ms["follow"] = 1000.0 * (time.perf_counter() - t0) / T
    sources = out.pop("sources")
    pose_found = int(np.sum(np.isfinite(pose_xy[:, 0, 0])))
    out["mask"] = mask
    out["attrs"] = {
        "arm": side, "sources": sources,
        "source_counts": {k: sources.count(k) for k in ("pose", "mask", "skin", "none")},
        "wrist_sources": out.pop("wrist_sources"),
        "hands_frames": int(np.sum(np.isfinite(out["hand_score"]) & (out["hand_score"] > 0))),
        "pose_frames": pose_found, "mask_frames": int(np.sum(mask.reshape(T, -1).any(axis=1))),
        "skin_frames": skin_frames,
        "scale": float(s), "size": [int(W), int(H)],
        "_ms_per_frame": {k: round(v, 2) for k, v in ms.items()},
    }
    return out


def _add_skin(frames, hands_out, mask, s: float, memo=None, keys=None):
    """Add each confident hand's skin region (stages/geometry/_skin.py: the skin connected to
    the hand within SKIN_REACH palm lengths) to the segmentation mask u8[T,H,W] in place, on
    frames where the segmentation missed it (covers less than SKIN_MISSED of it); the skin
    model comes from every confident palm of the clip. Returns (frames it added to, the skin
    regions u8[T,H,W] of every frame with a confident hand, or None without a skin model)."""
    from stages.geometry import _skin

    found = [(t, h[0]) for t, f in enumerate(hands_out) for h in f if h[3] >= SKIN_HAND]
    skin = _skin.model_memo(frames, found, memo=memo, keys=keys)
    if skin is None:
        return 0, None
    T, H, W = mask.shape
    size = (max(1, round(W * s)), max(1, round(H * s)))
    n = 0
    regions = np.zeros_like(mask)
    for i, f in enumerate(hands_out):
        hs = [h for h in f if h[3] >= SKIN_HAND]
        if not hs:
            continue
        if memo is not None and keys is not None:
            add = memo(["skin-region", keys[i], skin[0], skin[1],
                        [np.asarray(h[0], np.float64) for h in hs], float(s), [W, H]],
                       lambda i=i, hs=hs: _skin_region(frames[i], skin, hs, s, size, (W, H)))
        else:
            add = _skin_region(frames[i], skin, hs, s, size, (W, H))
        regions[i] = add
        # only where segmentation missed the arm: where it found it, its outline is the
        # better one (skin-coloured surroundings bleed into the skin region)
        if add.any() and np.count_nonzero(add & mask[i]) < SKIN_MISSED * np.count_nonzero(add):
            mask[i] |= add
            n += 1
    return n, regions


def _skin_region(frame, skin, hs, s: float, size, full) -> np.ndarray:
    """u8[H,W] the skin regions of frame's confident hands `hs` (at the input's size `full`
    (W, H); the test runs at the models' size `size`)."""
    import cv2

    from stages.geometry import _skin

    img = np.asarray(frame)
    if s != 1.0:  # at the models' size: the skin test is per pixel, the size only costs
        img = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
    add = np.zeros(img.shape[:2], np.uint8)
    for h in hs:
        L = (np.asarray(h[0], np.float64) + 0.5) * s - 0.5
        reg = _skin.arm_region(img, skin, L, reach=SKIN_REACH * _palm_len(L))
        # larger than a hand and forearm: skin-coloured surroundings (fur, wood) joined in
        if np.count_nonzero(reg) <= SKIN_MAX_AREA * _palm_len(L) ** 2:
            add |= reg
    if s != 1.0:
        add = cv2.resize(add, full, interpolation=cv2.INTER_NEAREST)
    return add


def _follow(pose_xy, pose_vis, hands_out, mask, size, skin, side, f0, p0) -> dict:
    """Pass 2: match the followed arm frame by frame, forward from f0 then backward. skin:
    the hands' skin regions u8[T,H,W] or None: a bare forearm's axis is read from them when
    they show it confidently, or at least as clearly as the mask (which merges an arm held
    against the body)."""
    T = len(hands_out)
    diag = math.hypot(*size)
    nanf = np.float32(np.nan)
    o = {"wrist": np.full((T, 2), nanf), "wrist_conf": np.zeros(T, np.float32),
         "elbow": np.full((T, 2), nanf), "elbow_conf": np.zeros(T, np.float32),
         "axis": np.full((T, 2), nanf), "axis_conf": np.zeros(T, np.float32),
         "width_px": np.full(T, nanf), "width_conf": np.zeros(T, np.float32),
         "hand": np.full((T, 21, 2), nanf), "hand_world": np.full((T, 21, 3), nanf),
         "hand_score": np.zeros(T, np.float32), "palm_normal": np.full((T, 3), nanf),
         "conf": np.zeros(T, np.float32)}
    sources, wsrc, labels = ["none"] * T, ["none"] * T, [None] * T
    lens = [_palm_len(h[0]) for f in hands_out for h in f if h[3] > 0]
    palm0 = float(np.median(lens)) if lens else None

    def run(order, prev, state):
        # prev: the last wrist of any source; prev_h: the last hand-given wrist (a pose-only
        # wrist is rougher, so hands are matched against either)
        gap, oth, oth_age, prev_h, gap_h = 0, None, 0, prev, 0
        for i in order:
            palm = state["palm"] or palm0
            base = max(GATE_HAND * palm if palm else 0.0, GATE_DIAG * diag)
            refs = [(q, base * min(1.0 + GATE_GROW * g, GATE_MAX_GROW))
                    for q, g in ((prev, gap), (prev_h, gap_h)) if q is not None]
            parms = _pose_arms(pose_xy, pose_vis, i, 0.5 * base)
            hand = None
            if refs and hands_out[i]:
                best = np.inf
                for h in hands_out[i]:
                    for q, gate in refs:
                        d = float(np.linalg.norm(h[0][WRIST] - q))
                        # after a loss the gate grows, but only for a hand its label agrees
                        # with (the label flips, so within the base gate it is ignored) ...
                        if d > (gate if h[2] == side else base) or d >= best:
                            continue
                        # ... and never for one nearer where the other hand was last seen
                        if (oth is not None and d > base / GATE_HAND
                                and np.linalg.norm(h[0][WRIST] - oth) < d):
                            continue
                        best, hand = d, h
            elif prev is None and hands_out[i]:  # nothing to follow yet: trust the label
                lab = [h for h in hands_out[i] if h[2] == side]
                hand = max(lab, key=lambda h: h[3]) if lab else None
            rest = [h[0][WRIST] for h in hands_out[i] if h is not hand and (
                hand is None or np.linalg.norm(h[0][WRIST] - hand[0][WRIST]) > base / GATE_HAND)]
            if rest:
                r0 = prev if prev is not None else rest[0]
                oth, oth_age = min(rest, key=lambda q: np.linalg.norm(q - r0)), 0
            else:
                oth_age += 1
                if oth_age > OTHER_AGE:
                    oth = None
            # the pose arm: the one whose wrist is nearest the matched hand, else the last wrist
            pa = None
            at = hand[0][WRIST] if hand is not None else prev
            lim = (max(GATE_HAND * _palm_len(hand[0]), 0.05 * diag) if hand is not None
                   else base)
            if at is not None and parms:
                d = [np.linalg.norm(a[0] - at) for a in parms]
                if min(d) <= lim:
                    pa = parms[int(np.argmin(d))]
            if hand is None and pa is None:
                gap, gap_h = gap + 1, gap_h + 1
                continue
            gap, gap_h = 0, (0 if hand is not None else gap_h + 1)
            if hand is not None:
                prev_h = np.asarray(hand[0][WRIST], np.float64)
            if hand is not None:
                L, world, _, score = hand
                wrist, wconf = L[WRIST], score
                state["palm"] = _palm_len(L)
                o["hand"][i], o["hand_world"][i], o["hand_score"][i] = L, world, score
                n = np.cross(world[INDEX_MCP] - world[WRIST], world[PINKY_MCP] - world[WRIST])
                if np.all(np.isfinite(n)) and np.linalg.norm(n) > 0:
                    # (5-0) x (17-0) leaves a right palm's front; flip to the back of either
                    o["palm_normal"][i] = (-n if side == "right" else n) / np.linalg.norm(n)
                hand_dir = L[[INDEX_MCP, MIDDLE_MCP, PINKY_MCP]].mean(axis=0) - wrist
                wsrc[i], labels[i] = "hand", (hand[2], hand[3])
            else:
                wrist, wconf = pa[0], POSE_WRIST_CONF * pa[3]
                hand_dir = None if pa[4] is None else pa[4] - wrist
                wsrc[i] = "pose"
            prev = np.asarray(wrist, np.float64)
            o["wrist"][i], o["wrist_conf"][i] = wrist, wconf
            elbow_ok = False
            if pa is not None and np.all(np.isfinite(pa[1])):
                o["elbow"][i], o["elbow_conf"][i] = pa[1], pa[2]
            palm = state["palm"] or palm0
            if np.isfinite(o["elbow"][i, 0]) and o["elbow_conf"][i] >= ELBOW_MIN:
                elbow_ok = _elbow_plausible(o["elbow"][i], wrist, palm, hand_dir,
                                            None if mask is None else mask[i])
            if palm is None:  # pose only: a palm ~0.35 forearm, else a guess from the image
                palm = (0.35 * float(np.linalg.norm(o["elbow"][i] - wrist))
                        if np.isfinite(o["elbow"][i, 0]) else 0.06 * diag)
            axis, aconf = np.full(2, np.nan), 0.0
            ax_s, c_s = np.full(2, np.nan), 0.0
            if skin is not None and hand is not None and skin[i].any():
                ax_s, c_s = forearm_axis_from_mask(skin[i], wrist, palm, hand_dir=hand_dir,
                                                   prior=state["axis"])
                if not np.all(np.isfinite(ax_s)):
                    c_s = 0.0
            fore = o["elbow"][i] - wrist
            if elbow_ok and c_s >= SKIN_AXIS_PREFER:
                # a bare forearm seen as skin vetoes a pose elbow off its line (Pose guesses
                # elbows out of view: seen on handpose3d cam0)
                elbow_ok = float(fore @ ax_s) >= math.cos(math.radians(ELBOW_SKIN_DEG)) * float(
                    np.linalg.norm(fore))
            if elbow_ok:
                axis, aconf = fore / np.linalg.norm(fore), min(1.0, float(o["elbow_conf"][i]))
                sources[i] = "pose"
            elif mask is not None:
                axis, aconf = forearm_axis_from_mask(mask[i], wrist, palm, hand_dir=hand_dir,
                                                     prior=state["axis"])
                if np.all(np.isfinite(axis)):
                    sources[i] = "mask"
                if c_s >= SKIN_AXIS_PREFER or c_s >= max(aconf, SKIN_AXIS_MIN):
                    axis, aconf, sources[i] = ax_s, c_s, "skin"
            if np.all(np.isfinite(axis)):
                state["axis"] = axis
                o["axis"][i], o["axis_conf"][i] = axis, aconf * min(1.0, wconf / 0.5)
                if mask is not None:
                    back = state["width"] if state["width"] else WIDTH_GUESS * palm
                    # one walk across the forearm gives its width and its centre line
                    sec = _sections(mask[i], wrist, axis, back, MAX_WIDTH * palm)
                    wpx, wc = _width_of(sec)
                    if np.isfinite(wpx) and hand is not None:
                        # against _hand's palm-based guess: a walk into the body runs long
                        exp = max(WIDTH_FACTOR * float(np.linalg.norm(L[INDEX_MCP] - L[PINKY_MCP])),
                                  LENGTH_FACTOR * _palm_len(L))
                        ratio = wpx / max(exp, 1.0)
                        wc *= float(np.clip(min(ratio / 0.6, 1.6 / ratio), 0.0, 1.0))
                    if np.isfinite(wpx):
                        o["width_px"][i], o["width_conf"][i] = wpx, wc
                        # the crease's centre: the wrist moved across onto the forearm's
                        # centre line (landmark 0 lies on the palm side)
                        off = _offset_of(sec)
                        if wc >= 0.5 and np.isfinite(off) and abs(off) < 0.5 * wpx:
                            nrm = np.array([-axis[1], axis[0]])
                            o["wrist"][i] = np.asarray(wrist, np.float64) + off * nrm
                        if wc >= 0.5:
                            state["width"] = (wpx if not state["width"]
                                              else 0.7 * state["width"] + 0.3 * wpx)
            wq = float(o["width_conf"][i]) if mask is not None else 1.0
            o["conf"][i] = min(float(o["wrist_conf"][i]), float(o["axis_conf"][i])) * (
                0.75 + 0.25 * wq)
        return prev, state

    state = {"palm": None, "axis": None, "width": None}
    _, st_f = run(range(f0, T), p0, state)
    if f0 > 0:
        # backward from the anchor, starting again from what the anchor frame gave
        p1 = o["wrist"][f0].astype(np.float64) if np.isfinite(o["wrist"][f0, 0]) else p0
        a1 = o["axis"][f0].astype(np.float64) if np.isfinite(o["axis"][f0, 0]) else None
        run(range(f0 - 1, -1, -1), p1, {"palm": st_f["palm"], "axis": a1, "width": None})
    o["sources"], o["wrist_sources"], o["labels"] = sources, wsrc, labels
    for k in ("wrist_conf", "elbow_conf", "axis_conf", "width_conf", "hand_score", "conf"):
        o[k] = np.clip(o[k], 0.0, 1.0).astype(np.float32)
    return o
