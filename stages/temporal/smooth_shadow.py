"""The `smooth-shadow` stage (paper Sec. 3.3): the shadow at uniform keyframes, carried to the
other frames as a ratio to the source frame (linear RGB), warped by DIS optical flow of the
source video and blended by temporal distance; only the box around the bracelet's region is
computed. `none` passes the enhanced frames through."""

from __future__ import annotations

from pydantic import Field

from dag import StageConfig, stage
from stages.temporal.smooth_bracelet import NoSmoothCfg


class FlowCfg(StageConfig):
    every: int = Field(8, ge=1, description="a keyframe every n frames")
    eps: float = Field(1e-3, gt=0, description="linear-RGB floor of the ratio's denominator")


def _ratio(enh, src, bg, eps):
    """f32[H,W,3] shadow ratio I_enh / I_src in linear RGB, 1 in the background."""
    import numpy as np

    from stages.common.colour import to_linear

    r = (to_linear(enh) + eps) / (to_linear(src) + eps)
    r[bg.astype(bool)] = 1.0
    return r.astype(np.float32)


@stage("smooth-shadow", impl="flow", config=FlowCfg, kind="per_frame",
       outputs={"frames": "u8[T,H,W,3] sRGB, I_interp"},
       inputs={"srgb": "srgb", "preview": "preview", "regions": "regions"},
       dims_from="preview", default=True, version=1)
def smooth_flow(srgb, preview, regions, *, cfg: FlowCfg, t: slice) -> dict:
    """Shadows at keyframes, carried to the other frames by optical flow of the source video
    (as a ratio to the source frame) and blended by temporal distance."""
    import cv2
    import numpy as np

    from stages.common.colour import to_linear, to_srgb, to_u8
    from stages.common.frames import mask_box
    from stages.temporal._smooth import interpolate_ratio, keyframes

    T = preview["frames"].shape[0]
    ks = keyframes(T, cfg.every)
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    # whole chunks are read at once (a single frame of a zarr chunk decodes all of it)
    SRC, ENH = np.asarray(preview["frames"][t]), np.asarray(srgb["frames"][t])
    BG = np.asarray(regions["background"][t]).astype(bool)
    key: dict = {}

    def keyframe(k):
        if k not in key:
            key[k] = (np.asarray(srgb["frames"][k]), np.asarray(preview["frames"][k]),
                      np.asarray(regions["background"][k]).astype(bool))
        return key[k]

    out = []
    for i in range(t.start, t.stop):
        src, enh, bg = SRC[i - t.start], ENH[i - t.start], BG[i - t.start]
        if i in ks or bg.all():
            out.append(enh)
            continue
        j = int(np.searchsorted(ks, i))
        near = (ks[j - 1], ks[j])
        # only the region around the bracelet changes: flows and ratios on its box (the
        # union over this frame and its two keyframes, plus a margin for the motion)
        c = mask_box(~np.logical_and.reduce([bg] + [keyframe(k)[2] for k in near]), 32)
        r = interpolate_ratio(i, ks, lambda k: _ratio(*(a[c] for a in keyframe(k)), cfg.eps),
                              lambda k: cv2.cvtColor(np.ascontiguousarray(
                                  src[c] if k == i else keyframe(k)[1][c]), cv2.COLOR_RGB2GRAY),
                              dis)
        frame = enh.copy()
        frame[c] = to_u8(to_srgb((to_linear(src[c]) + cfg.eps) * r - cfg.eps))
        frame[bg] = src[bg]
        out.append(frame)
    return {"frames": np.stack(out)}


@stage("smooth-shadow", impl="none", config=NoSmoothCfg, kind="per_frame",
       outputs={"frames": "u8[T,H,W,3] sRGB, I_interp"}, inputs={"srgb": "srgb"},
       dims_from="srgb", version=1)
def smooth_shadow_none(srgb, *, cfg: NoSmoothCfg, t: slice) -> dict:
    """No shadow interpolation: the refined frames."""
    return {"frames": srgb["frames"][t]}
