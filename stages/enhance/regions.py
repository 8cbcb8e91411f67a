"""The `regions` stage (paper Sec. 3.2.1): the three masks enhancement works in, per frame.

M (`bracelet`, f16 0..1) is occlude's soft bracelet weight; M_bg (`background`, u8 0/1) is
everything outside M's box grown by `expand` (those pixels keep the input's bytes); M_surr
(`surround`, f16) = 1 - M_bg - M, the skin next to the bracelet that shadow may darken.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from pydantic import Field

from dag import StageConfig, stage

if TYPE_CHECKING:
    import numpy as np


def region_masks(M: np.ndarray, expand: float, margin: float) -> tuple[np.ndarray, np.ndarray]:
    """(M_bg u8[H,W], M_surr f[H,W]) of a bracelet mask M f[H,W] (paper Sec. 3.2.1): the
    background outside the box of M > 0.01 scaled by `expand` about its centre plus `margin`
    px, and the surround between it and M."""
    import numpy as np

    H, W = M.shape
    bg = np.ones((H, W), np.uint8)
    b = region_box(M, expand, margin)
    if b is not None:
        bg[b] = 0
    return bg, np.clip(1.0 - bg - M, 0.0, 1.0)


def region_box(M: np.ndarray, expand: float, margin: float):
    """(rows, cols) slices of the box outside M_bg for a bracelet mask M f[H,W] (that of
    M > 0.01 scaled by `expand` about its centre plus `margin` px, clipped); None when M is
    empty."""
    import numpy as np

    H, W = M.shape
    on = np.asarray(M) > np.float32(0.01)      # float32's 0.01 whatever M's float type
    ys, xs = np.flatnonzero(on.any(axis=1)), np.flatnonzero(on.any(axis=0))
    if not len(xs):
        return None
    cx, cy = (xs[0] + xs[-1]) / 2, (ys[0] + ys[-1]) / 2
    hw = (xs[-1] - xs[0] + 1) / 2 * expand + margin
    hh = (ys[-1] - ys[0] + 1) / 2 * expand + margin
    x0, x1 = int(max(0, np.floor(cx - hw))), int(min(W, np.ceil(cx + hw) + 1))
    y0, y1 = int(max(0, np.floor(cy - hh))), int(min(H, np.ceil(cy + hh) + 1))
    return slice(y0, y1), slice(x0, x1)


# ----------------------------------------------------------------------------- regions
class RegionsCfg(StageConfig):
    expand: float = Field(1.6, ge=1, description="bounding-box scale about its centre")
    margin: int = Field(12, ge=0, description="px added around the scaled box")


@stage("regions", impl="box", config=RegionsCfg, kind="per_frame", window=0,
       outputs={"bracelet": "f16[T,H,W] mask M", "surround": "f16[T,H,W] mask M_surr = 1 - M_bg - M",
                "background": "u8[T,H,W] mask M_bg, outside the expanded box"},
       inputs={"occlude": "occlude", "camera": "camera"}, reads={"camera": ()},
       dims_from="camera", default=True, version=1)
def regions(occlude, camera, *, cfg: RegionsCfg, t: slice) -> dict:
    """The paper's three regions: bracelet M, background M_bg, surrounding M_surr."""
    import numpy as np

    from stages.common.frames import _f16

    M = np.asarray(occlude["mask"][t])          # as stored; converted only in each box
    n, H, W = M.shape
    bg, surr = np.ones((n, H, W), np.uint8), np.zeros((n, H, W), np.float16)
    for i in range(n):
        if not (M[i] >= 0).all():               # outside the box M_surr = clip(-M) = 0 ...
            surr[i] = _f16(np.clip(-np.asarray(M[i], np.float32), 0.0, 1.0))  # ... unless M < 0
        b = region_box(M[i], cfg.expand, cfg.margin)
        if b is None:
            continue
        bg[i][b] = 0
        surr[i][b] = _f16(np.clip(1.0 - bg[i][b] - np.asarray(M[i][b], np.float32), 0.0, 1.0))
    return {"bracelet": _f16(M), "surround": surr,
            "background": bg}

