"""The `smooth-bracelet` stage (paper Sec. 3.3): per frame, the bracelet's SH colour
coefficients optimised with Adam against the refined frames of a Gaussian window of W frames
(warm-started from the previous frame), then the bracelet re-rendered from the compositing
weights. The maths is in stages/temporal/_smooth.py; `none` passes srgb's frames through."""

from __future__ import annotations

from pydantic import Field, field_validator

from dag import StageConfig, stage

REBRACELET = {"rgb": "f16[T,H,W,3] sRGB 0..1, the re-rendered bracelet (not premultiplied)"}


class ShWindowCfg(StageConfig):
    window: int = Field(5, ge=1, le=31, description="W frames (odd) around each frame")
    sigma: float | None = Field(None, gt=0, description="Gaussian window std-dev, frames "
                                                        "(default W/4)")
    steps: int = Field(2, ge=1, le=1000, description="Adam steps per frame (warm-started; "
                                                     "fewer = smoother, more = closer to "
                                                     "each refined frame; see "
                                                     "tests/test_smooth_demo.py)")
    lr_dc: float = Field(8.5e-3, gt=0, description="Adam step of the DC colours (see "
                                                  "tests/test_smooth_demo.py)")
    lr_rest: float = Field(1e-4, gt=0)
    warmup: int = Field(0, ge=0, le=1000, description="extra Adam steps on the first frame's "
                                                      "window (the start from the refined look)")

    @field_validator("window")
    @classmethod
    def _odd(cls, v: int) -> int:
        if v % 2 == 0:
            raise ValueError(f"window must be odd (the frame and as many on each side), got {v}")
        return v


@stage("smooth-bracelet", impl="sh-window", config=ShWindowCfg, outputs=REBRACELET,
       inputs={"splat": "splat", "pose": "pose", "place": "place", "camera": "camera",
               "srgb": "srgb", "regions": "regions"}, default=True, version=1)
def smooth_sh_window(splat, pose, place, camera, srgb, regions, *, cfg: ShWindowCfg,
                     progress) -> dict:
    """Per frame, the bracelet's SH colours fitted (Adam) to the refined frames of a window."""
    import numpy as np

    from stages.common.frames import FrameCache
    from stages.splat.gaussians import from_view, sh_basis
    from stages.splat.raster.weights import composite, weights
    from stages.temporal._smooth import optimise_sh

    g = from_view(splat)
    SRGB, BR = FrameCache(srgb["frames"]), FrameCache(regions["bracelet"])
    K = np.asarray(camera["K"][:], np.float64)
    T, H, W, _ = camera["frames"].shape
    scale = float(place.attrs.get("scale", 1.0))
    poses = pose["poses"][:]
    shown = np.asarray(pose["shown"][:]) if "shown" in pose else np.ones(T)
    frames = []
    tick = progress(T, "raster")
    for t in range(T):
        tick()
        if not shown[t] > 0:                    # hidden by the pose stage: nothing to fit
            frames.append(None)
            continue
        wt = weights(g, viewmat=poses[t], K=K, width=W, height=H, scale=scale)
        if wt is None:
            frames.append(None)
            continue
        x0, y0, x1, y1 = wt.box
        target = np.asarray(SRGB[t][y0:y1, x0:x1], np.float32) / 255.0
        mask = np.asarray(BR[t][y0:y1, x0:x1], np.float32)
        frames.append((wt, sh_basis(wt.dirs, g.degree), target, mask))
    shs = optimise_sh(g.sh, frames, cfg.window, steps=cfg.steps, lr_dc=cfg.lr_dc,
                      lr_rest=cfg.lr_rest, sigma=cfg.sigma, warmup=cfg.warmup,
                      progress=progress(T, "SH"))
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


class NoSmoothCfg(StageConfig):
    pass


@stage("smooth-bracelet", impl="none", config=NoSmoothCfg, outputs=REBRACELET, kind="per_frame",
       inputs={"srgb": "srgb", "camera": "camera"},
       dims_from="camera", version=1)
def smooth_none(srgb, camera, *, cfg: NoSmoothCfg, t: slice) -> dict:
    """No SH smoothing: the refined frames themselves."""
    import numpy as np

    return {"rgb": (np.asarray(srgb["frames"][t], np.float32) / 255.0).astype(np.float16)}
