"""2D point tracking for wristflow: anchors on the skin, pyramidal KLT, and a CoTracker3 adapter.

Supplement Sec. A of the paper: 2D points on the skin near the bracelet are initialised in one
frame and tracked through the clip; the pose stage lifts them to 3D and solves PnP per frame.

Conventions
* Frames are ``u8[H,W,3]`` sRGB **RGB** (``frames[t]`` of any sequence or array-like, e.g. a zarr
  array); each frame is read once and converted to grey once.
* Points are pixels ``(x, y) = (column, row)`` with integer pixel centres (pixel ``[i, j]`` is
  centred on ``(j, i)``), the OpenCV convention. "Inside the image" means
  ``0 <= x <= W-1`` and ``0 <= y <= H-1``.
* Tracks are ``f32[T,P,2]`` (NaN where invisible) with ``visible: bool[T,P]``; fixed letters T
  frames, P tracks.

Every problem a caller can cause raises :class:`TrackError` (a ``ValueError``) with one line.
``cv2`` and ``torch`` are imported inside functions so importing this module is cheap.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

import numpy as np

COTRACKER_URL = "https://github.com/facebookresearch/co-tracker"
SUBPIX_WIN = 5          # cornerSubPix half window (px): the refinement looks at an 11x11 patch
SUBPIX_MAX_MOVE = 2.0   # a refinement that moves a corner further than this (px) is discarded
LK_ITERS, LK_EPS = 50, 1e-3   # LK stop criteria per pyramid level: iterations, update norm (px)
VIS_PROB = 0.5          # CoTracker float visibility -> bool threshold


class TrackError(ValueError):
    """A tracking input or setup problem the caller can fix (bad shape, range, missing model)."""


# ----------------------------------------------------------------------------- helpers
def _inside(pts: np.ndarray, h: int, w: int) -> np.ndarray:
    """bool[P]: finite and inside the image (0 <= x <= W-1, 0 <= y <= H-1). pts: f[P,2] px."""
    with np.errstate(invalid="ignore"):
        return (np.isfinite(pts).all(axis=1) & (pts[:, 0] >= 0) & (pts[:, 0] <= w - 1)
                & (pts[:, 1] >= 0) & (pts[:, 1] <= h - 1))


def _check_points(points, name: str = "points") -> np.ndarray:
    """f32[P,2] copy of ``points`` or TrackError; P may be 0 (callers decide)."""
    pts = np.asarray(points, dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise TrackError(f"{name}: expected shape (P, 2) as (x, y) px, got {tuple(pts.shape)}")
    return pts.copy()


def shading_invariant(gray: np.ndarray, sigma: float) -> np.ndarray:
    """u8[H,W] texture of a grey image with its smooth shading removed: the high-pass
    g - G_sigma * g, divided by its local RMS contrast (Gaussian window 2 sigma), re-centred at
    128. On skin the shading gradient dominates raw brightness and does not move with the skin,
    which pulls LK toward zero motion across the arm; the texture does move with it."""
    import cv2

    g = gray.astype(np.float32)
    hp = g - cv2.GaussianBlur(g, (0, 0), sigma)
    hp /= np.sqrt(cv2.GaussianBlur(hp * hp, (0, 0), 2.0 * sigma) + 1.0)
    return np.clip(hp * 32.0 + 128.0, 0, 255).astype(np.uint8)


def _frame_gray(frames, t: int, shape: tuple[int, int] | None,
                highpass: float | None = None) -> np.ndarray:
    """Read ``frames[t]`` once (u8[H,W,3] RGB or u8[H,W]) and return it as grey u8[H,W]."""
    import cv2

    f = np.asarray(frames[t])
    if f.dtype != np.uint8:
        raise TrackError(f"frames[{t}]: expected uint8, got {f.dtype}")
    if f.ndim == 3 and f.shape[2] == 1:
        f = f[:, :, 0]
    if f.ndim == 3 and f.shape[2] == 3:
        g = cv2.cvtColor(np.ascontiguousarray(f), cv2.COLOR_RGB2GRAY)
    elif f.ndim == 2:
        g = np.ascontiguousarray(f)
    else:
        raise TrackError(f"frames[{t}]: expected shape (H, W, 3) RGB, got {tuple(f.shape)}")
    if shape is not None and g.shape != shape:
        raise TrackError(f"frames[{t}]: size {g.shape[1]}x{g.shape[0]} differs from "
                         f"{shape[1]}x{shape[0]} of the start frame")
    return shading_invariant(g, highpass) if highpass else g


def _check_clip(frames, start) -> int:
    """Number of frames T, after checking ``frames`` has a length and ``start`` is in range."""
    try:
        n = len(frames)
    except TypeError:
        raise TrackError(f"frames: expected a sequence with len(), got {type(frames).__name__}")
    if n < 1:
        raise TrackError("frames: the clip is empty")
    if isinstance(start, bool) or not isinstance(start, (int, np.integer)):
        raise TrackError(f"start: expected an int frame index, got {start!r}")
    if not 0 <= int(start) < n:
        raise TrackError(f"start: frame {start} is out of range 0..{n - 1}")
    return n


def _patches(img: np.ndarray, pts: np.ndarray, win: int) -> np.ndarray:
    """f32[P,win,win] bilinear patches of ``img`` u8[H,W] centred on pts f[P,2] (x, y) px
    (border pixels replicated), sampled in one ``cv2.remap`` call."""
    import cv2

    o = np.arange(win, dtype=np.float32) - (win - 1) / 2
    mx = (pts[:, 0, None, None] + o[None, None, :]) * np.ones((1, win, 1), np.float32)
    my = (pts[:, 1, None, None] + o[None, :, None]) * np.ones((1, 1, win), np.float32)
    mx = mx.reshape(-1, win).astype(np.float32)
    my = my.reshape(-1, win).astype(np.float32)
    out = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(len(pts), win, win).astype(np.float32)


def _ncc(a: np.ndarray, pa: np.ndarray, b: np.ndarray, pb: np.ndarray, win: int) -> np.ndarray:
    """f64[P] normalised cross-correlation of the patches of a at pa and of b at pb (0 if flat)."""
    u = _patches(a, pa, win).reshape(len(pa), -1).astype(np.float64)
    v = _patches(b, pb, win).reshape(len(pb), -1).astype(np.float64)
    u -= u.mean(axis=1, keepdims=True)
    v -= v.mean(axis=1, keepdims=True)
    den = np.sqrt((u * u).sum(axis=1) * (v * v).sum(axis=1))
    return np.where(den > 0, (u * v).sum(axis=1) / np.maximum(den, 1e-300), 0.0)


# ----------------------------------------------------------------------------- anchors
def detect_anchors(gray, mask=None, *, max_points: int = 150, quality: float = 0.01,
                   min_distance: float = 8, block_size: int = 7) -> np.ndarray:
    """Well-textured anchor points inside ``mask``, spread out, refined to sub-pixel.

    gray: u8[H,W] grey image. mask: bool/u8[H,W], non-zero where anchors may lie (None: anywhere).
    max_points: at most this many (strongest first); quality: Shi-Tomasi quality level relative to
    the best corner; min_distance: px between anchors (keeps them spread); block_size: px window of
    the corner measure. Corners come from ``cv2.goodFeaturesToTrack`` and are refined with
    ``cv2.cornerSubPix``; a refinement that moves a corner by more than ``SUBPIX_MAX_MOVE`` px, out
    of the image or off the mask is discarded (the integer corner is kept).

    Returns f32[P,2] (x, y) px; P may be 0 (the caller decides whether that is an error).
    """
    import cv2

    g = np.asarray(gray)
    if g.dtype != np.uint8 or g.ndim != 2:
        raise TrackError(f"gray: expected uint8 (H, W), got {g.dtype} {tuple(g.shape)}")
    h, w = g.shape
    if mask is None:
        m = np.full((h, w), 255, np.uint8)
    else:
        m = np.asarray(mask)
        if m.shape != (h, w):
            raise TrackError(f"mask: expected shape {(h, w)} like gray, got {tuple(m.shape)}")
        m = np.where(m != 0, 255, 0).astype(np.uint8)
    if max_points < 1 or not 0 < quality < 1 or min_distance < 0 or block_size < 1:
        raise TrackError(f"detect_anchors: need max_points >= 1, 0 < quality < 1, "
                         f"min_distance >= 0, block_size >= 1; got {max_points}, {quality}, "
                         f"{min_distance}, {block_size}")
    if not m.any():
        return np.zeros((0, 2), np.float32)
    c = cv2.goodFeaturesToTrack(g, maxCorners=int(max_points), qualityLevel=float(quality),
                                minDistance=float(min_distance), mask=m,
                                blockSize=int(block_size))
    if c is None or len(c) == 0:
        return np.zeros((0, 2), np.float32)
    c0 = c.reshape(-1, 2).astype(np.float32)
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 40, 1e-3)
    c1 = cv2.cornerSubPix(g, c0.reshape(-1, 1, 2).copy(), (SUBPIX_WIN, SUBPIX_WIN), (-1, -1),
                          crit).reshape(-1, 2)
    ok = _inside(c1, h, w) & (np.linalg.norm(c1 - c0, axis=1) <= SUBPIX_MAX_MOVE)
    ri = np.clip(np.rint(c1[:, 1]), 0, h - 1).astype(int)
    ci = np.clip(np.rint(c1[:, 0]), 0, w - 1).astype(int)
    ok &= m[ri, ci] != 0
    return np.where(ok[:, None], c1, c0).astype(np.float32)


# ----------------------------------------------------------------------------- KLT
def klt_track(frames, start: int, points, *, win: int = 21, levels: int = 3,
              fb_thresh: float = 1.0, min_eig: float = 1e-4, min_ncc: float | None = 0.8,
              highpass: float | None = None, guide: str | None = None,
              progress: Callable[[int], Any] | None = None, memo=None,
              frame_keys: list | None = None, memo_key=()) -> tuple[np.ndarray, np.ndarray]:
    """Pyramidal Lucas-Kanade tracking frame to frame, forward and backward from ``start``.

    frames: sequence / array-like, ``len(frames) = T`` and ``frames[t]`` -> u8[H,W,3] RGB (each
    frame is read once). start: frame index where ``points`` f[P,2] (x, y) px are given.
    win: LK window side (px); levels: pyramid levels including full resolution (OpenCV
    ``maxLevel = levels - 1``); fb_thresh: forward-backward round-trip tolerance (px);
    min_eig: OpenCV ``minEigThreshold`` (rejects textureless windows); min_ncc: appearance check,
    the smallest normalised cross-correlation between the ``win`` x ``win`` patch at the old and
    at the new position (None: off). The forward-backward check alone passes some points that
    jump into unrelated texture (LK converges to the same wrong minimum both ways); NCC of
    unrelated texture is ~0, of a correct match ~1. highpass: track on
    ``shading_invariant(gray, highpass)`` (sigma in px; None/0: raw grey). guide: "dis" starts
    LK (both ways) from OpenCV's DIS dense optical flow sampled at each point (its fast preset,
    on the raw grey frames), which follows motions larger than the pyramid reaches; None: LK
    starts at the old position.

    Each step t -> t+1 (and t -> t-1) tracks the alive points, tracks the result back, and drops a
    point whose round trip misses by more than ``fb_thresh`` px, whose LK status is 0 in either
    direction, whose patch NCC is below ``min_ncc``, or which lands outside the image. A dropped
    point stays lost for the rest of that direction (it is never reset or re-detected).
    progress(n) is called with the number of frames newly done (1 per frame, T calls in all;
    the ``tqdm.update`` convention, so ``progress=bar.update`` works).

    Returns tracks f32[T,P,2] px (NaN where invisible) and visible bool[T,P]; ``visible[start]``
    is True exactly for the given points that are finite and inside the image.

    memo, frame_keys, memo_key: a stage's memo (store/memo.py), the frames' content keys and
    what else identifies them (e.g. a resize): each step is taken from the memo where its two
    frames and its points are those of the previous run, without reading the frames.
    """
    import cv2

    n = _check_clip(frames, start)
    start = int(start)
    pts0 = _check_points(points)
    if len(pts0) == 0:
        raise TrackError("points: no points to track (P = 0)")
    if win < 3 or levels < 1 or not fb_thresh > 0 or min_eig < 0 or (
            min_ncc is not None and not -1 <= min_ncc <= 1):
        raise TrackError(f"klt_track: need win >= 3, levels >= 1, fb_thresh > 0, min_eig >= 0, "
                         f"-1 <= min_ncc <= 1; got {win}, {levels}, {fb_thresh}, {min_eig}, "
                         f"{min_ncc}")
    g0 = _frame_gray(frames, start, None, highpass)
    h, w = g0.shape
    p = len(pts0)
    tracks = np.full((n, p, 2), np.nan, np.float32)
    visible = np.zeros((n, p), bool)
    ok0 = _inside(pts0, h, w)
    if not ok0.any():
        raise TrackError(f"points: none of the {p} points lies inside the {w}x{h} image "
                         f"at frame {start}")
    tracks[start, ok0] = pts0[ok0]
    visible[start] = ok0

    winsz = (int(win), int(win))
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, LK_ITERS, LK_EPS)

    if guide not in (None, "dis"):
        raise TrackError(f"klt_track: guide must be None or 'dis', got {guide!r}")
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_FAST) if guide else None

    def lk(a, b, pa, pb0=None):
        pa = np.ascontiguousarray(pa, np.float32).reshape(-1, 1, 2)
        if pb0 is None:
            pb, st, _ = cv2.calcOpticalFlowPyrLK(
                a, b, pa, None, winSize=winsz, maxLevel=int(levels) - 1, criteria=crit,
                minEigThreshold=float(min_eig))
        else:
            pb, st, _ = cv2.calcOpticalFlowPyrLK(
                a, b, pa, np.ascontiguousarray(pb0, np.float32).reshape(-1, 1, 2).copy(),
                winSize=winsz, maxLevel=int(levels) - 1, criteria=crit,
                minEigThreshold=float(min_eig), flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
        return pb.reshape(-1, 2), st.reshape(-1).astype(bool)

    def guess(raw_a, raw_b, pa):
        """pa moved by the DIS flow raw_a -> raw_b (bilinear at the points)."""
        flow = dis.calc(raw_a, raw_b, None)
        fx = cv2.remap(flow[..., 0], pa[:, 0:1].astype(np.float32),
                       pa[:, 1:2].astype(np.float32), cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_REPLICATE).reshape(-1)
        fy = cv2.remap(flow[..., 1], pa[:, 0:1].astype(np.float32),
                       pa[:, 1:2].astype(np.float32), cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_REPLICATE).reshape(-1)
        return pa + np.stack([fx, fy], 1)

    if progress is not None:
        progress(1)                                         # the start frame
    raw0 = _frame_gray(frames, start, None) if guide else None
    grays: dict[int, tuple] = {start: (g0, raw0)}

    def pair(t):
        """(the frame LK works on, its raw grey for the guide) of frame t, read once."""
        if t not in grays:
            for k in [k for k in grays if k != start and len(grays) > 3]:
                del grays[k]
            raw = _frame_gray(frames, t, (h, w)) if guide else None
            grays[t] = ((shading_invariant(raw, highpass) if highpass else raw) if guide
                        else _frame_gray(frames, t, (h, w), highpass), raw)
        return grays[t]

    def one_step(t_prev, t, pa):
        """(pb f32[n,2], good bool[n]): points pa of frame t_prev found in frame t."""
        (prev, prev_raw), (cur_g, cur_raw) = pair(t_prev), pair(t)
        if guide:
            g = guess(prev_raw, cur_raw, pa)
            pb, st1 = lk(prev, cur_g, pa, g)
            # back, started by the same flow reversed (not at pa: that would pass the
            # round-trip check by construction)
            pr, st2 = lk(cur_g, prev, pb, pb - (g - pa))
        else:
            pb, st1 = lk(prev, cur_g, pa)
            pr, st2 = lk(cur_g, prev, pb)   # back from pb, unbiased
        with np.errstate(invalid="ignore"):
            good = (st1 & st2 & _inside(pb, h, w)
                    & (np.linalg.norm(pr - pa, axis=1) <= fb_thresh))
        if min_ncc is not None and good.any():
            g_idx = np.flatnonzero(good)
            ncc = _ncc(prev, pa[g_idx], cur_g, pb[g_idx], int(win))
            good[g_idx[ncc < min_ncc]] = False
        return pb, good

    same = [int(win), int(levels), float(fb_thresh), float(min_eig), min_ncc, highpass, guide,
            (h, w), list(memo_key)]
    for step in (1, -1):
        alive = ok0.copy()
        cur = pts0.copy()
        t = start + step
        while 0 <= t < n:
            idx = np.flatnonzero(alive)
            if len(idx):
                pa = np.ascontiguousarray(cur[idx], np.float32)
                if memo is not None and frame_keys is not None:
                    pb, good = memo(["klt-step", frame_keys[t - step], frame_keys[t], pa, same],
                                    lambda t=t, pa=pa: one_step(t - step, t, pa))
                else:
                    pb, good = one_step(t - step, t, pa)
                alive[idx[~good]] = False
                keep = idx[good]
                cur[keep] = pb[good]
                tracks[t, keep] = pb[good]
                visible[t, keep] = True
            t += step
            if progress is not None:
                progress(1)
    return tracks, visible


# ----------------------------------------------------------------------------- CoTracker
def cotracker_track(model, frames, start: int, points, *, device: str = "cpu",
                    chunk: int | None = None,
                    size: tuple[int, int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Track ``points`` with a CoTracker3-style model; same outputs as :func:`klt_track`.

    model: callable with CoTracker's predictor signature
    ``pred_tracks, pred_visibility = model(video, queries=queries)`` where video is f32
    ``[1,T,3,H,W]`` in 0..255, queries f32 ``[1,P,3]`` rows (t, x, y) px, pred_tracks
    ``[1,T,P,2]`` (x, y) px and pred_visibility ``[1,T,P]`` (bool, or float probability
    thresholded at 0.5). frames: as in :func:`klt_track`; start: query frame of ``points`` f[P,2].
    device: torch device for the video and the model call. chunk: at most this many query points
    per model call (None: all at once; bounds memory, points are then tracked independently per
    chunk). size: optional (H', W') to resize frames before the model sees them (saves memory on
    long, large clips; queries and tracks are mapped with half-pixel-centre scaling).

    Points that are not finite / not inside the image at ``start`` are not queried and come back
    invisible; predicted positions outside the image are marked invisible. Runs under
    ``torch.no_grad``. Returns tracks f32[T,P,2] px (NaN where invisible) and visible bool[T,P].
    """
    import cv2
    import torch

    n = _check_clip(frames, start)
    start = int(start)
    pts0 = _check_points(points)
    if len(pts0) == 0:
        raise TrackError("points: no points to track (P = 0)")
    if chunk is not None and int(chunk) < 1:
        raise TrackError(f"chunk: expected None or >= 1 points per call, got {chunk}")
    f0 = np.asarray(frames[0])
    if f0.ndim != 3 or f0.shape[2] != 3 or f0.dtype != np.uint8:
        raise TrackError(f"frames[0]: expected uint8 (H, W, 3) RGB, got {f0.dtype} "
                         f"{tuple(f0.shape)}")
    h, w = f0.shape[:2]
    hs, ws = (h, w) if size is None else (int(size[0]), int(size[1]))
    if hs < 2 or ws < 2:
        raise TrackError(f"size: expected (H', W') >= (2, 2), got {size}")
    sx, sy = ws / w, hs / h
    p = len(pts0)
    ok0 = _inside(pts0, h, w)
    if not ok0.any():
        raise TrackError(f"points: none of the {p} points lies inside the {w}x{h} image "
                         f"at frame {start}")
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as e:
        raise TrackError(f"device: {device!r} is not a torch device ({e})")

    with torch.no_grad():
        video = torch.empty((1, n, 3, hs, ws), dtype=torch.float32, device=dev)
        for t in range(n):
            f = f0 if t == 0 else np.asarray(frames[t])
            if f.shape != f0.shape or f.dtype != np.uint8:
                raise TrackError(f"frames[{t}]: expected uint8 {tuple(f0.shape)}, "
                                 f"got {f.dtype} {tuple(f.shape)}")
            if (hs, ws) != (h, w):
                f = cv2.resize(f, (ws, hs),
                               interpolation=cv2.INTER_AREA if sx < 1 else cv2.INTER_LINEAR)
            video[0, t] = torch.from_numpy(np.ascontiguousarray(f)).to(dev).permute(2, 0, 1)
        qi = np.flatnonzero(ok0)
        q = np.empty((len(qi), 3), np.float32)
        q[:, 0] = start
        q[:, 1] = (pts0[qi, 0] + 0.5) * sx - 0.5
        q[:, 2] = (pts0[qi, 1] + 0.5) * sy - 0.5
        step = len(qi) if chunk is None else int(chunk)
        tr_all, vis_all = [], []
        for a in range(0, len(qi), step):
            qt = torch.from_numpy(q[a:a + step]).to(dev)[None]
            out = model(video, queries=qt)
            if not isinstance(out, (tuple, list)) or len(out) < 2:
                raise TrackError("cotracker: the model must return (pred_tracks, pred_visibility)")
            tr = out[0].detach().float().cpu().numpy()
            vi = out[1].detach().cpu()
            vi = (vi > VIS_PROB) if vi.dtype.is_floating_point else vi.bool()
            vi = vi.numpy()
            m = len(qt[0])
            if tr.shape != (1, n, m, 2) or vi.shape != (1, n, m):
                raise TrackError(f"cotracker: expected pred_tracks (1, {n}, {m}, 2) and "
                                 f"pred_visibility (1, {n}, {m}); got {tr.shape} and {vi.shape}")
            tr_all.append(tr[0])
            vis_all.append(vi[0])
    tr = np.concatenate(tr_all, axis=1)                     # [T,Pq,2] in resized px
    vi = np.concatenate(vis_all, axis=1)                    # [T,Pq]
    tr = np.stack([(tr[..., 0] + 0.5) / sx - 0.5, (tr[..., 1] + 0.5) / sy - 0.5], axis=-1)
    inside = _inside(tr.reshape(-1, 2), h, w).reshape(n, len(qi))
    vi = vi & inside
    tracks = np.full((n, p, 2), np.nan, np.float32)
    visible = np.zeros((n, p), bool)
    visible[:, qi] = vi
    tracks[:, qi] = np.where(vi[..., None], tr, np.nan).astype(np.float32)
    return tracks, visible


def load_cotracker(repo, checkpoint=None, *, entry: str = "cotracker3_offline",
                   device: str = "cpu"):
    """Build a CoTracker model from a local clone, never touching the network.

    repo: directory of a local clone of facebookresearch/co-tracker (must hold hubconf.py).
    checkpoint: optional ``.pth`` file: a bare state dict or ``{"model": state_dict}``; it is
    loaded into the predictor's inner ``.model`` (as the repository's hubconf does), or into the
    returned module itself when the keys are the wrapper's own (or it has no ``.model``).
    entry: hubconf entry point (``cotracker3_offline``, ``cotracker3_online``, ...).
    device: torch device the model is moved to. Returns the module in eval mode.
    """
    import torch

    root = Path(repo).expanduser() if repo else None
    if root is None or not root.is_dir() or not (root / "hubconf.py").is_file():
        raise TrackError(f"cotracker: no local CoTracker repository at {repo}; clone "
                         f"{COTRACKER_URL} there and download a CoTracker3 checkpoint, "
                         f"then set track.repo and track.checkpoint")
    ck = None
    if checkpoint is not None:
        ck = Path(checkpoint).expanduser()
        if not ck.is_file():
            raise TrackError(f"cotracker: checkpoint {checkpoint} not found; download a CoTracker3 "
                             f"checkpoint (e.g. scaled_offline.pth) and set track.checkpoint")
    try:
        model = torch.hub.load(str(root), entry, source="local", pretrained=False)
    except Exception as e:  # hubconf import errors, missing entry: the user's setup
        msg = str(e).splitlines()[0] if str(e) else ""
        raise TrackError(f"cotracker: could not build {entry!r} from {root}: "
                         f"{type(e).__name__}: {msg}")
    if not isinstance(model, torch.nn.Module):
        raise TrackError(f"cotracker: {entry!r} in {root}/hubconf.py returned "
                         f"{type(model).__name__}, not a torch module")
    if ck is not None:
        try:
            sd = torch.load(str(ck), map_location=device, weights_only=True)
        except Exception as e:
            raise TrackError(f"cotracker: could not read checkpoint {ck}: {type(e).__name__}: "
                             f"{str(e).splitlines()[0] if str(e) else ''}")
        if isinstance(sd, dict) and isinstance(sd.get("model"), dict):
            sd = sd["model"]
        if not isinstance(sd, dict):
            raise TrackError(f"cotracker: checkpoint {ck} holds {type(sd).__name__}, "
                             f"not a state dict")
        inner = getattr(model, "model", None)
        own = all(str(k).startswith("model.") for k in sd)
        target = inner if isinstance(inner, torch.nn.Module) and not own else model
        try:
            target.load_state_dict(sd)
        except RuntimeError as e:
            raise TrackError(f"cotracker: checkpoint {ck} does not fit {entry!r}: "
                             f"{str(e).splitlines()[0]}")
    try:
        model = model.to(device)
    except (RuntimeError, TypeError) as e:
        raise TrackError(f"cotracker: cannot move the model to {device!r}: {e}")
    return model.eval()
