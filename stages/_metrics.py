"""Video metrics: the warping error of Lai et al. 2018 and PSNR/SSIM over a region."""

from __future__ import annotations

import numpy as np


def warping_error(frames, source, region=None, *, occ_px: float = 1.0) -> np.ndarray:
    """f64[T-1] per frame pair: mean squared difference (sRGB 0..1) between frame t+1 and frame
    t warped to it with the source video's optical flow (DIS), over the pixels of `region`
    (bool[T,H,W], e.g. the bracelet's region; default all) that are not occluded: the flow
    t+1 -> t and back must agree within `occ_px`."""
    import cv2

    from ._smooth import warp

    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    out = []
    for t in range(len(frames) - 1):
        g0 = cv2.cvtColor(np.asarray(source[t]), cv2.COLOR_RGB2GRAY)
        g1 = cv2.cvtColor(np.asarray(source[t + 1]), cv2.COLOR_RGB2GRAY)
        back = dis.calc(g1, g0, None)                    # pixel of t+1 -> where it is in t
        fwd = dis.calc(g0, g1, None)
        round_trip = back + warp(fwd, back)
        ok = np.linalg.norm(round_trip, axis=-1) < occ_px
        if region is not None:
            ok &= np.asarray(region[t + 1], bool)
        if not ok.any():
            out.append(np.nan)
            continue
        f0 = np.asarray(frames[t], np.float32) / 255.0
        f1 = np.asarray(frames[t + 1], np.float32) / 255.0
        d = f1 - warp(f0, back)
        out.append(float((d[ok] ** 2).sum(-1).mean()))
    return np.array(out)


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
