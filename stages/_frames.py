"""Small helpers shared by the per-frame stages."""

from __future__ import annotations

import numpy as np


def frame_dims(view) -> dict:
    """prepare() result sizing T, H, W like a view's `frames` u8[T,H,W,3]."""
    T, H, W, _ = view["frames"].shape
    return {"dims": {"T": T, "H": H, "W": W}}


def blend_u8(base: np.ndarray, weight: np.ndarray, rgb: np.ndarray) -> np.ndarray:
    """u8[n,H,W,3] base frames with weight * rgb + (1 - weight) * base, in place of base.

    base u8[n,H,W,3] sRGB; weight f[n,H,W] 0..1; rgb f[n,H,W,3] sRGB 0..1. Only the box where
    weight > 0 is computed, so the other pixels keep their bytes exactly."""
    for i in range(len(base)):
        ys, xs = np.nonzero(weight[i] > 0)
        if len(xs) == 0:
            continue
        c = (slice(ys.min(), ys.max() + 1), slice(xs.min(), xs.max() + 1))
        m = np.asarray(weight[i][c], np.float32)[..., None]
        mix = m * np.asarray(rgb[i][c], np.float32) + (1.0 - m) * (base[i][c] / np.float32(255.0))
        base[i][c] = np.clip(np.rint(mix * 255.0), 0, 255).astype(np.uint8)
    return base
