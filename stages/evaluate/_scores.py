"""Video metrics: the warping error of Lai et al. 2018 and PSNR/SSIM over a region."""

from __future__ import annotations

import math

import numpy as np

from stages.common.frames import grow_mask


def warping_error(frames, source, region=None, *, occ_px: float = 1.0) -> np.ndarray:
    """f64[T-1] per frame pair: mean squared difference (sRGB 0..1) between frame t+1 and frame
    t warped to it with the source video's optical flow (DIS), over the pixels of `region`
    (bool[T,H,W], e.g. the bracelet's region; default all) that are not occluded: the flow
    t+1 -> t and back must agree within `occ_px`."""
    return warping_errors({"v": frames}, source, region, occ_px=occ_px)["v"]


def warping_errors(videos: dict, source, region=None, *, occ_px: float = 1.0,
                   margin: int = 32) -> dict:
    """`warping_error` of several videos against one source: {name: f64[T-1]}. The flow is
    computed once per frame pair, on the box around the region of both frames plus `margin`
    px (the flow outside it never enters the score)."""
    import cv2

    from stages.common.flow import warp
    from stages.common.frames import mask_box

    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    H, W = np.asarray(source[0]).shape[:2]
    out = {k: [] for k in videos}
    for t in range(len(source) - 1):
        if region is not None:
            r = np.asarray(region[t + 1], bool)
            if not r.any():
                for k in videos:
                    out[k].append(np.nan)
                continue
            c = mask_box(r | np.asarray(region[t], bool), margin)
        else:
            c = (slice(0, H), slice(0, W))
        g0 = cv2.cvtColor(np.ascontiguousarray(np.asarray(source[t])[c]), cv2.COLOR_RGB2GRAY)
        g1 = cv2.cvtColor(np.ascontiguousarray(np.asarray(source[t + 1])[c]),
                          cv2.COLOR_RGB2GRAY)
        back = dis.calc(g1, g0, None)                    # pixel of t+1 -> where it is in t
        fwd = dis.calc(g0, g1, None)
        round_trip = back + warp(fwd, back)
        ok = np.linalg.norm(round_trip, axis=-1) < occ_px
        if region is not None:
            ok &= r[c]
        for k, v in videos.items():
            if not ok.any():
                out[k].append(np.nan)
                continue
            f0 = np.asarray(v[t], np.float32)[c] / 255.0
            f1 = np.asarray(v[t + 1], np.float32)[c] / 255.0
            d = f1 - warp(np.ascontiguousarray(f0), back)
            out[k].append(float((d[ok] ** 2).sum(-1).mean()))
    return {k: np.array(v) for k, v in out.items()}


def region_scores(a, b, region) -> tuple[float, float]:
    """(PSNR dB, SSIM) of two u8 frames over a region's pixels (SSIM map cropped to its box)."""
    from skimage.metrics import structural_similarity

    ys, xs = np.nonzero(region)
    if len(xs) == 0:
        return float("nan"), float("nan")
    c = (slice(ys.min(), ys.max() + 1), slice(xs.min(), xs.max() + 1))
    m = region[c]
    d = a[c].astype(np.float64) - b[c].astype(np.float64)
    psnr = 10 * np.log10(255.0 ** 2 / max(float(np.mean(d[m] ** 2)), 1e-12))
    if min(m.shape) < 7:
        return psnr, float("nan")
    _, smap = structural_similarity(a[c], b[c], channel_axis=2, full=True, data_range=255)
    return psnr, float(smap[m].mean())


GHOST_LEVEL = 40   # u8 levels: a smoothed pixel this far from the refined frame is a ghost
GHOST_GROW = 3     # px around the bracelet mask where the re-rendered bracelet may differ


def ghost_pixels(final, refined, bracelet, *, level: int = GHOST_LEVEL,
                 grow: int = GHOST_GROW) -> np.ndarray:
    """i64[T] per frame: pixels outside the bracelet mask (bracelet f[T,H,W] > 0.01, grown by
    `grow` px) where the final video differs from the refined (enhanced) frames by more than
    `level` u8 levels in any channel: what temporal smoothing added that enhancement did not
    (blobs and rings of a shadow carried by a wrong flow)."""
    out = np.zeros(len(final), np.int64)
    for t in range(len(final)):
        d = np.abs(np.asarray(final[t], np.int16) - np.asarray(refined[t], np.int16)).max(2)
        out[t] = int(((d > level) & ~grow_mask(np.asarray(bracelet[t]) > 0.01, grow)).sum())
    return out


def skin_rings(bracelet, background=None, *, arm=None, ring_px=None) -> list:
    """Per frame the ring next to the bracelet (bool[H,W]), None where the bracelet is not drawn
    or the ring is empty: pixels within `ring_px` (an int, or f[T] per frame, e.g. a share of
    the wrist's width so that it is the same stretch of skin at every size; NaN or None: 0.5 %
    of the image diagonal; at least 2) of the bracelet mask (> 0.5), outside the mask (> 0.01)
    grown by 1 px, outside the background mask and, given `arm` (bool[T,H,W], e.g. the
    landmark stage's arm mask), on it: the skin, not the floor behind a bangle wider than the
    wrist."""
    T = len(bracelet)
    H, W = np.asarray(bracelet[0]).shape[:2] if T else (0, 0)
    r0 = max(2, int(round(0.005 * math.hypot(H, W))))
    rs = np.broadcast_to(np.asarray(np.nan if ring_px is None else ring_px, np.float64), (T,))
    out = []
    for t in range(T):
        r = max(2, int(round(rs[t]))) if np.isfinite(rs[t]) else r0
        m = np.asarray(bracelet[t], np.float32)
        if not (m > 0.5).any():
            out.append(None)
            continue
        ring = grow_mask(m > 0.5, r) & ~grow_mask(m > 0.01, 1)
        if background is not None:
            ring &= ~np.asarray(background[t]).astype(bool)
        if arm is not None:
            ring &= np.asarray(arm[t]).astype(bool)
        out.append(ring if ring.any() else None)
    return out


def ring_darkening(enhanced, preview, bracelet, background=None, *, arm=None,
                   ring_px=None, dark: float = 0.9, rings=None) -> tuple[np.ndarray, np.ndarray]:
    """(f64[T] median luminance ratio enhanced / preview on the ring next to the bracelet (NaN
    where the bracelet is not drawn), i64[T] ring pixels darkened to `dark` or less).

    The ring: skin_rings(bracelet, background, arm=, ring_px=), or `rings` as it returned them
    (to score several videos on the same rings). Ratios of linear luminance. A contact shadow
    shows as a median below 1."""
    from stages.common.colour import LUMA, to_linear

    if rings is None:
        rings = skin_rings(bracelet, background, arm=arm, ring_px=ring_px)
    T = len(rings)
    med, n_dark = np.full(T, np.nan), np.zeros(T, np.int64)
    for t, ring in enumerate(rings):
        if ring is None:
            continue
        a = to_linear(np.asarray(enhanced[t])[ring]) @ LUMA
        b = to_linear(np.asarray(preview[t])[ring]) @ LUMA
        q = (a + 1e-4) / (b + 1e-4)
        med[t] = float(np.median(q))
        n_dark[t] = int((q <= dark).sum())
    return med, n_dark
