"""The person's own skin colour, learnt from their palms, and the skin region of one arm.

A clip's skin model is the mean and covariance of (Cr, Cb) (OpenCV's YCrCb of sRGB) inside the
palm polygons (hand landmarks 0, 1, 5, 9, 13, 17) of frames where a hand was found, estimated
robustly (from the median, refit on the core) as the polygons also catch what the hand holds.
A pixel is skin when its Mahalanobis distance to the model is below 3 (`SKIN_D2` = 9 on the
squared distance). Chroma only: shading and shadows change luma far more than chroma.

`arm_region` is the skin of one arm in one frame: the skin pixels, cleaned by a morphological
opening and closing, in the connected components that touch the hand (its palm polygon or the
wrist), within `reach` px of the wrist. It adds what person segmentation misses on close-ups of a
bare forearm (seen on handpose3d cam0: the selfie segmenter takes the mouse pad and leaves the
arm out); a sleeve is not skin, so a covered forearm still comes from the segmentation.

Conventions: frames u8[H,W,3] sRGB RGB; points (x, y) = (column, row), integer pixel centres.
"""

from __future__ import annotations

import numpy as np

PALM = [0, 1, 5, 9, 13, 17]   # the hand landmarks around the palm
SKIN_D2 = 9.0                 # squared Mahalanobis distance below which a colour is skin
MIN_SPREAD = 4.0              # variance added to the chroma covariance (2 code values)
TRIM_D2, TRIM_ITERS = 6.0, 3  # refits on the samples nearer than this (squared distance)


def _palm_poly(hand) -> np.ndarray | None:
    L = np.asarray(hand, np.float64)
    if L.shape != (21, 2):
        return None
    poly = L[PALM]
    return poly if np.isfinite(poly).all() else None


def _picked(hands, max_frames: int) -> tuple[dict, list]:
    """({t: palm polygons}, the frames read: up to max_frames of them, evenly spread)."""
    by_t: dict[int, list] = {}
    for t, L in hands:
        poly = _palm_poly(L)
        if poly is not None:
            by_t.setdefault(int(t), []).append(poly)
    ts = sorted(by_t)
    if ts:
        ts = [ts[i] for i in np.linspace(0, len(ts) - 1, min(max_frames, len(ts))).astype(int)]
    return by_t, list(dict.fromkeys(ts))


def _samples(img, polys, max_samples: int) -> np.ndarray:
    """u8[n,2]: the (Cr, Cb) of up to max_samples pixels inside one frame's palm polygons."""
    import cv2

    img = np.ascontiguousarray(img)
    m = np.zeros(img.shape[:2], np.uint8)
    for poly in polys:
        cv2.fillConvexPoly(m, np.round(poly).astype(np.int32), 1)
    ycc = cv2.cvtColor(img, cv2.COLOR_RGB2YCrCb)
    px = ycc[m > 0][:, 1:]
    if len(px) > max_samples:
        px = px[:: len(px) // max_samples]
    return np.ascontiguousarray(px)


def model(frames, hands, max_frames: int = 40, max_samples: int = 2000, *, sample=None):
    """(mean f64[2], inverse covariance f64[2,2]) of the skin's (Cr, Cb), or None.

    frames: a sequence of u8[H,W,3] RGB. hands: [(t, landmarks f[21,2] px), ...] confident hands
    (any number per frame); up to max_frames frames, evenly spread, are read. sample: (t,
    frame t's palm polygons) -> its samples (model_memo's way to them; default: read the
    frame)."""
    by_t, ts = _picked(hands, max_frames)
    if not ts:
        return None
    if sample is None:
        def sample(t, polys):
            return _samples(frames[t], polys, max_samples)
    samples = [px.astype(np.float64) for px in (sample(t, by_t[t]) for t in ts) if len(px)]
    if not samples:
        return None
    x = np.concatenate(samples)
    if len(x) < 3:
        return None
    # palm polygons also catch what the hand holds or lies on: start from the median and the
    # median absolute deviation, then refit on the samples near the current estimate
    mu = np.median(x, axis=0)
    cov = np.diag((1.4826 * np.median(np.abs(x - mu), axis=0)) ** 2)
    for _ in range(TRIM_ITERS):
        d = x - mu
        keep = np.einsum("ni,ij,nj->n", d, np.linalg.inv(cov + np.eye(2) * MIN_SPREAD),
                         d) < TRIM_D2
        if keep.sum() < 3:
            break
        mu, cov = x[keep].mean(0), np.cov(x[keep].T)
    return mu, np.linalg.inv(cov + np.eye(2) * MIN_SPREAD)


def model_memo(frames, hands, max_frames: int = 40, *, memo=None, keys=None,
               max_samples: int = 2000):
    """model(frames, hands, max_frames) through a stage's memo (store/memo.py) and the frames'
    content keys `keys`: the model is taken from it where the hands and their frames are the
    previous run's, else each frame's samples are (a changed frame is read again, the others
    not). Without a memo or keys, model() itself."""
    if memo is None or keys is None:
        return model(frames, hands, max_frames=max_frames, max_samples=max_samples)
    hands = [(int(t), np.asarray(L)) for t, L in hands]

    def sample(t, polys):
        return memo(["skin-samples", keys[t], polys, int(max_samples)],
                    lambda: _samples(frames[t], polys, max_samples))

    def fit():
        m = model(frames, hands, max_frames=max_frames, max_samples=max_samples,
                  sample=sample)
        return (np.zeros(0), np.zeros(0)) if m is None else tuple(np.asarray(x) for x in m)

    mu, ic = memo(["skin-model", [keys[t] for t, _ in hands], [L for _, L in hands],
                   int(max_frames), int(max_samples)], fit)
    return None if mu.size == 0 else (mu, ic)


def distance2(ycc_or_rgb, skin, *, is_ycc: bool = False) -> np.ndarray:
    """f32[...]: squared Mahalanobis distance of each pixel's (Cr, Cb) to the skin model."""
    import cv2

    a = np.asarray(ycc_or_rgb)
    if not is_ycc:
        a = cv2.cvtColor(np.ascontiguousarray(a.reshape(-1, 1, 3) if a.ndim == 2 else a),
                         cv2.COLOR_RGB2YCrCb).reshape(a.shape)
    mu, icov = skin
    d = a[..., 1:].astype(np.float32) - mu.astype(np.float32)
    ic = icov.astype(np.float32)
    return (d[..., 0] * d[..., 0] * ic[0, 0] + 2 * d[..., 0] * d[..., 1] * ic[0, 1]
            + d[..., 1] * d[..., 1] * ic[1, 1])


def arm_region(img, skin, hand=None, wrist=None, reach: float = 0.0) -> np.ndarray:
    """u8[H,W] 1 = skin connected to this hand, within `reach` px of the wrist (0: anywhere).

    img u8[H,W,3] RGB; hand f[21,2] landmarks or None; wrist f[2] or None (one of them is
    needed: the seeds are the palm polygon and a 3 px disk at the wrist)."""
    import cv2

    H, W = img.shape[:2]
    out = np.zeros((H, W), np.uint8)
    if skin is None:
        return out
    seed = np.zeros((H, W), np.uint8)
    poly = None if hand is None else _palm_poly(hand)
    if poly is not None:
        cv2.fillConvexPoly(seed, np.round(poly).astype(np.int32), 1)
    w = None if wrist is None else np.asarray(wrist, np.float64)
    if w is not None and np.isfinite(w).all():
        cv2.circle(seed, (int(round(w[0])), int(round(w[1]))), 3, 1, -1)
    elif poly is not None:
        w = poly[0]
    if not seed.any():
        return out
    sk = (distance2(img, skin) < SKIN_D2).astype(np.uint8)
    if reach > 0 and w is not None:
        lim = np.zeros((H, W), np.uint8)
        cv2.circle(lim, (int(round(w[0])), int(round(w[1]))), int(round(reach)), 1, -1)
        sk &= lim
    k = np.ones((3, 3), np.uint8)
    sk = cv2.morphologyEx(sk, cv2.MORPH_OPEN, k)
    sk = cv2.morphologyEx(sk, cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8))
    n, lab = cv2.connectedComponents(sk, connectivity=8)
    if n <= 1:
        return out
    hit = np.unique(lab[(seed > 0) & (sk > 0)])
    hit = hit[hit > 0]
    if len(hit):
        out[np.isin(lab, hit)] = 1
    return out
