"""The `smooth-shadow` stage (paper Sec. 3.3): the shadow at uniform keyframes, carried to the
other frames as a ratio to the source frame (linear RGB), warped by DIS optical flow of the
source video and blended by temporal distance; only the box around the bracelet's region is
computed. `none` passes the enhanced frames through.

Smoothing can only move a shadow, never add one: a ratio is at most 1 (a shadow only
darkens) and 1 on the bracelet and in M_bg; it is carried only where the flow passes a
forward-backward and a brightness check and elsewhere is the frame's own; it stays within the
frame's own shadow support and within `max_change` of the frame's own ratio, and next to the
bracelet (`bracelet_grow` px) it is the frame's own. I_interp holds no bracelet (the source
frame under M, every frame alike): blend lays smooth-bracelet's re-rendered bracelet over
it with M, so the bracelet's edges are the re-render's, not each refined frame's."""

from __future__ import annotations

from pydantic import Field

from dag import StageConfig, stage
from stages.temporal.smooth_bracelet import NoSmoothCfg


class FlowCfg(StageConfig):
    every: int = Field(8, ge=1, description="a keyframe every n frames")
    eps: float = Field(1e-3, gt=0, description="linear-RGB floor of the ratio's denominator")
    tol_px: float = Field(1.0, gt=0, description="forward-backward flow check: most px a pixel "
                                                 "may land from itself (plus 5 % of the flow)")
    max_change: float = Field(0.15, ge=0, le=1, description="most the carried ratio may differ "
                                                            "from the frame's own")
    bracelet_grow: int = Field(2, ge=0, description="px around M where the frame's own shadow "
                                                    "is kept (a keyframe's M is grown as much)")
    support_grow: int = Field(4, ge=0, description="px around the frame's own shadow a carried "
                                                   "shadow may reach")


def shadow_ratio(enh, src, bg, m, eps: float, grow: int):
    """f32[H,W,3] the shadow as a ratio I_enh / I_src in linear RGB, at most 1 (a shadow only
    darkens); 1 in the background (bool[H,W]) and on the bracelet (m f[H,W] > 0.01, grown by
    `grow` px: a keyframe's ratio is carried without the bracelet's edge colours)."""
    import numpy as np

    from stages.common.colour import to_linear
    from stages.common.frames import grow_mask

    r = np.minimum((to_linear(enh) + eps) / (to_linear(src) + eps), 1.0)
    r[bg.astype(bool) | grow_mask(m > 0.01, grow)] = 1.0
    return r.astype(np.float32)


def carried_frame(src, enh, bg, m, r_carried, r_own, cfg: FlowCfg):
    """u8[H,W,3] I_interp of frame t: the source frame under the shadow, without the bracelet
    (blend lays the re-rendered bracelet over it with M). The shadow is r_carried (the
    keyframes' ratio seen in frame t) limited to the frame's own shadow support and to
    max_change of r_own, and the frame's own r_own within `bracelet_grow` px of the bracelet
    (m > 0.01), where a carried ratio would bring the bracelet's edge colours along; on the
    bracelet the source frame; in the background (bool) the source's bytes."""
    import numpy as np

    from stages.common.colour import to_linear, to_srgb, to_u8
    from stages.common.frames import grow_mask

    support = grow_mask((r_own < 1.0 - 1e-3).any(axis=2), cfg.support_grow)
    r = np.clip(r_carried, r_own - cfg.max_change, r_own + cfg.max_change)
    r = np.where(support[..., None], np.minimum(r, 1.0), 1.0)
    on = m > 0.01
    near = grow_mask(on, cfg.bracelet_grow) & ~on
    r[near] = r_own[near]
    r[on] = 1.0
    frame = to_u8(to_srgb((to_linear(src) + cfg.eps) * r - cfg.eps))
    unchanged = (r >= 1.0).all(axis=2) & (r_own >= 1.0).all(axis=2) & ~on
    frame[unchanged] = enh[unchanged]       # no shadow either way: the refined bytes
    b = bg.astype(bool)
    frame[b] = src[b]
    return frame


def _footprint(cfg, t0: int, t1: int, T: int) -> tuple[int, int]:
    """The frames chunk [t0, t1) reads: its own and the keyframes on either side of them
    (the keyframe at or before t0 to the one at or after t1 - 1), not the whole window: a
    changed chunk of keyframe spacing leaves the chunk after it alone when a keyframe
    starts that one."""
    from stages.temporal._smooth import keyframes

    ks = keyframes(T, cfg.every)
    return (max(k for k in ks if k <= t0), min(k for k in ks if k >= t1 - 1) + 1)


@stage("smooth-shadow", impl="flow", config=FlowCfg, kind="per_frame",
       window=lambda c: c.every,          # a frame reads the keyframes on either side of it
       footprint=_footprint,
       outputs={"frames": "u8[T,H,W,3] sRGB, I_interp"},
       inputs={"srgb": "srgb", "preview": "preview", "regions": "regions"},
       dims_from="preview", delta={"frames": "srgb.frames"}, default=True, version=3)
def smooth_flow(srgb, preview, regions, *, cfg: FlowCfg, t: slice) -> dict:
    """Shadows at keyframes, carried to the other frames by optical flow of the source video
    (as a ratio to the source frame, where the flow is consistent) and blended by temporal
    distance."""
    import cv2
    import numpy as np

    from stages.common.frames import work_box
    from stages.temporal._smooth import interpolate_ratio, keyframes

    T = preview["frames"].shape[0]
    ks = keyframes(T, cfg.every)
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    # whole chunks are read at once (a single frame of a zarr chunk decodes all of it)
    SRC, ENH = np.asarray(preview["frames"][t]), np.asarray(srgb["frames"][t])
    BG = np.asarray(regions["background"][t]).astype(bool)
    MB = np.asarray(regions["bracelet"][t])     # as stored (f16); f32 in each box only
    key: dict = {}

    def keyframe(k):        # (enh, src, bg, m as stored) of keyframe k
        if t.start <= k < t.stop:               # in this chunk: no second read of it
            j = k - t.start
            return ENH[j], SRC[j], BG[j], MB[j]
        if k not in key:
            key[k] = (np.asarray(srgb["frames"][k]), np.asarray(preview["frames"][k]),
                      np.asarray(regions["background"][k]).astype(bool),
                      np.asarray(regions["bracelet"][k]))
        return key[k]

    def f32(m):
        return np.asarray(m, np.float32)

    out = []
    for i in range(t.start, t.stop):
        j = i - t.start
        src, enh, bg, m = SRC[j], ENH[j], BG[j], MB[j]
        if bg.all():
            out.append(enh)
            continue
        if i in ks:            # the frame's own shadow, the same I_interp as the others
            c = work_box(bg, 0)
            own = shadow_ratio(enh[c], src[c], bg[c], f32(m[c]), cfg.eps, 0)
            frame = enh.copy()
            frame[c] = carried_frame(src[c], enh[c], bg[c], f32(m[c]), own, own, cfg)
            out.append(frame)
            continue
        n = int(np.searchsorted(ks, i))
        near = (ks[n - 1], ks[n])
        # only the region around the bracelet changes: flows and ratios on its box (the
        # union over this frame and its two keyframes, plus a margin for the motion)
        c = work_box(np.logical_and.reduce([bg] + [keyframe(k)[2] for k in near]), 32)
        own = shadow_ratio(enh[c], src[c], bg[c], f32(m[c]), cfg.eps, 0)
        r = interpolate_ratio(
            i, ks, lambda k: shadow_ratio(*(a[c] for a in keyframe(k)[:3]),
                                          f32(keyframe(k)[3][c]), cfg.eps, cfg.bracelet_grow),
            lambda k: cv2.cvtColor(np.ascontiguousarray(
                src[c] if k == i else keyframe(k)[1][c]), cv2.COLOR_RGB2GRAY),
            dis, own=own, tol_px=cfg.tol_px)
        frame = enh.copy()
        frame[c] = carried_frame(src[c], enh[c], bg[c], f32(m[c]), r, own, cfg)
        out.append(frame)
    return {"frames": np.stack(out)}


@stage("smooth-shadow", impl="none", config=NoSmoothCfg, kind="per_frame", window=0,
       outputs={"frames": "u8[T,H,W,3] sRGB, I_interp"}, inputs={"srgb": "srgb"},
       dims_from="srgb", delta={"frames": "srgb.frames"}, version=1)
def smooth_shadow_none(srgb, *, cfg: NoSmoothCfg, t: slice) -> dict:
    """No shadow interpolation: the refined frames."""
    return {"frames": srgb["frames"][t]}
