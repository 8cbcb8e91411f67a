"""Temporal smoothing (paper Sec. 3.3): smooth-bracelet (SH colours optimised over a window of
frames), smooth-shadow (keyframe interpolation of the shadow with optical flow) and blend
(I_smooth = M * I_rerender + (1 - M) * I_interp). See stages/_smooth.py."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

from dag import stage

from ._frames import frame_dims as _dims

REBRACELET = {"rgb": "f16[T,H,W,3] sRGB 0..1, the re-rendered bracelet (not premultiplied)"}


class ShWindowCfg(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)
    window: int = Field(5, ge=1, le=31, description="W frames (odd) around each frame")
    sigma: float | None = Field(None, gt=0, description="Gaussian window std-dev, frames "
                                                        "(default W/4)")
    steps: int = Field(2, ge=1, le=1000, description="Adam steps per frame (warm-started; "
                                                     "fewer = smoother, more = closer to "
                                                     "each refined frame; see "
                                                     "tests/test_smooth_demo.py)")
    lr_dc: float = Field(1e-2, gt=0)
    lr_rest: float = Field(1e-4, gt=0)


@stage("smooth-bracelet", impl="sh-window", config=ShWindowCfg, outputs=REBRACELET,
       inputs={"splat": "splat", "pose": "pose", "place": "place", "camera": "camera",
               "srgb": "srgb", "regions": "regions"}, default=True, version=1)
def smooth_sh_window(splat, pose, place, camera, srgb, regions, *, cfg: ShWindowCfg) -> dict:
    """Per frame, the bracelet's SH colours fitted (Adam) to the refined frames of a window."""
    import numpy as np
    from tqdm import tqdm

    from ._gaussians import from_view, sh_basis
    from ._smooth import optimise_sh
    from ._splat_weights import composite, weights
    from ._track import FrameCache

    g = from_view(splat)
    SRGB, BR = FrameCache(srgb["frames"]), FrameCache(regions["bracelet"])
    K = np.asarray(camera["K"][:], np.float64)
    T, H, W, _ = camera["frames"].shape
    scale = float(place.attrs.get("scale", 1.0))
    poses = pose["poses"][:]
    frames = []
    for t in tqdm(range(T), desc="smooth-bracelet (raster)", unit="frame", leave=False,
                  disable=None):
        wt = weights(g, viewmat=poses[t], K=K, width=W, height=H, scale=scale)
        if wt is None:
            frames.append(None)
            continue
        x0, y0, x1, y1 = wt.box
        target = np.asarray(SRGB[t][y0:y1, x0:x1], np.float32) / 255.0
        mask = np.asarray(BR[t][y0:y1, x0:x1], np.float32)
        frames.append((wt, sh_basis(wt.dirs, g.degree), target, mask))
    with tqdm(total=T, desc="smooth-bracelet (SH)", unit="frame", leave=False,
              disable=None) as bar:
        shs = optimise_sh(g.sh, frames, cfg.window, steps=cfg.steps, lr_dc=cfg.lr_dc,
                          lr_rest=cfg.lr_rest, sigma=cfg.sigma, progress=bar.update)
    rgb = np.zeros((T, H, W, 3), np.float16)
    change = []
    for t, (fr, sh) in enumerate(zip(frames, shs)):
        if fr is None or sh is None:
            continue
        wt, basis = fr[0], fr[1]                # the weights and basis the fit used
        col = np.maximum(np.einsum("nk,nkc->nc", basis, sh.astype(np.float64)) + 0.5, 0.0)
        x0, y0, x1, y1 = wt.box
        prem = composite(wt, col)
        alpha = composite(wt, np.ones((len(col), 1)))
        rgb[t, y0:y1, x0:x1] = np.clip(prem / np.maximum(alpha, 1e-6), 0, 1) * (alpha > 1e-4)
        change.append(float(np.abs(sh[:, 0] - g.sh[:, 0]).mean()))
    return {"rgb": rgb, "attrs": {"mean_dc_change": change}}


class NoSmoothCfg(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)


@stage("smooth-bracelet", impl="none", config=NoSmoothCfg, outputs=REBRACELET, per_frame=True,
       inputs={"srgb": "srgb", "camera": "camera"},
       prepare=lambda c, srgb, camera: _dims(camera), version=1)
def smooth_none(srgb, camera, *, cfg: NoSmoothCfg, t: slice) -> dict:
    """No SH smoothing: the refined frames themselves."""
    import numpy as np

    return {"rgb": (np.asarray(srgb["frames"][t], np.float32) / 255.0).astype(np.float16)}


class FlowCfg(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)
    every: int = Field(8, ge=1, description="a keyframe every n frames")
    eps: float = Field(1e-3, gt=0, description="linear-RGB floor of the ratio's denominator")


def _ratio(enh, src, bg, eps):
    """f32[H,W,3] shadow ratio I_enh / I_src in linear RGB, 1 in the background."""
    import numpy as np

    from ._enhance import to_linear

    r = (to_linear(enh) + eps) / (to_linear(src) + eps)
    r[bg.astype(bool)] = 1.0
    return r.astype(np.float32)


@stage("smooth-shadow", impl="flow", config=FlowCfg, per_frame=True,
       outputs={"frames": "u8[T,H,W,3] sRGB, I_interp"},
       inputs={"srgb": "srgb", "preview": "preview", "regions": "regions"},
       prepare=lambda c, srgb, preview, regions: _dims(preview), default=True, version=1)
def smooth_flow(srgb, preview, regions, *, cfg: FlowCfg, t: slice) -> dict:
    """Shadows at keyframes, carried to the other frames by optical flow of the source video
    (as a ratio to the source frame) and blended by temporal distance."""
    import cv2
    import numpy as np

    from ._enhance import to_linear, to_srgb, to_u8
    from ._frames import mask_box
    from ._smooth import interpolate_ratio, keyframes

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


@stage("smooth-shadow", impl="none", config=NoSmoothCfg, per_frame=True,
       outputs={"frames": "u8[T,H,W,3] sRGB, I_interp"}, inputs={"srgb": "srgb"},
       prepare=lambda c, srgb: _dims(srgb), version=1)
def smooth_shadow_none(srgb, *, cfg: NoSmoothCfg, t: slice) -> dict:
    """No shadow interpolation: the refined frames."""
    return {"frames": srgb["frames"][t]}


class BlendCfg(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)


@stage("blend", impl="mask", config=BlendCfg, per_frame=True,
       outputs={"frames": "u8[T,H,W,3] sRGB, I_smooth (the final video)"},
       inputs={"bracelet": "smooth-bracelet", "shadow": "smooth-shadow", "regions": "regions"},
       prepare=lambda c, bracelet, shadow, regions: _dims(shadow), default=True, version=1)
def blend(bracelet, shadow, regions, *, cfg: BlendCfg, t: slice) -> dict:
    """I_smooth = M * I_rerender + (1 - M) * I_interp."""
    import numpy as np

    from ._frames import blend_u8

    base = np.array(shadow["frames"][t])
    return {"frames": blend_u8(base, np.asarray(regions["bracelet"][t], np.float32),
                               bracelet["rgb"][t])}
