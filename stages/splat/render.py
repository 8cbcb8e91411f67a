"""3DGS render of the bracelet at each frame's pose: colour, alpha, depth and normals.

`torch` (default): EWA splatting with INRIA/gsplat conventions; the forward pass runs on a
compiled numba kernel when numba is importable (`backend: auto`), else on the pure-torch tile
path, which is also the differentiable one (used to optimise SH colours). Only the bracelet's
screen-space box is rasterised. `gsplat`: gsplat's CUDA rasteriser, where CUDA and gsplat are
available. Colour is the Gaussians' own display (sRGB-valued) colour, not premultiplied. Frames the pose
stage hides (`pose.shown` 0) render nothing; its fade values scale the alpha.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from dag import StageConfig, stage

RENDER = {"rgb": "f16[T,H,W,3] sRGB 0..1, not premultiplied",
          "alpha": "f16[T,H,W] 0..1",
          "depth": "f32[T,H,W] m z-depth of the bracelet (0 = none)",
          "normals": "f16[T,H,W,3] unit camera-frame (0 = none)",
          "box": "i32[T,4] x0 y0 x1 y1 px rendered box (-1 = none)"}
INPUTS = {"splat": "splat", "pose": "pose", "place": "place", "camera": "camera"}
# the camera's intrinsics and size, not its pixels; the per-frame poses and opacity, not the
# pose stage's whole-clip outputs (anchors_obj), so a rerun renders only the frames whose pose moved
READS = {"camera": ("K",), "pose": ("poses", "shown")}


def _frames(splat, pose, place, camera, t: slice, draw) -> dict:
    """Per-frame outputs from draw(g, P, K, W, H, scale) -> a _raster.Frame (premultiplied,
    box-sized): un-premultiplied inside the box, zeros outside."""
    import numpy as np

    from stages.splat.gaussians import from_view

    _, H, W, _ = camera["frames"].shape
    K = np.asarray(camera["K"][:], dtype=np.float64)
    g = from_view(splat)
    scale = float(place.attrs.get("scale", 1.0))
    poses = pose["poses"][t]
    n = len(poses)
    # the pose stage's opacity: 0 hides the bracelet (too little support), between fades it
    shown = np.asarray(pose["shown"][t], np.float32) if "shown" in pose else np.ones(n)
    out = {"rgb": np.zeros((n, H, W, 3), np.float16), "alpha": np.zeros((n, H, W), np.float16),
           "depth": np.zeros((n, H, W), np.float32), "normals": np.zeros((n, H, W, 3), np.float16),
           "box": np.full((n, 4), -1, np.int32)}
    for i, P in enumerate(poses):
        if not shown[i] > 0:
            continue
        fr = draw(g, P, K, W, H, scale)
        if fr.box is None:
            continue
        x0, y0, x1, y1 = fr.box
        d = fr.finished()
        out["rgb"][i, y0:y1, x0:x1] = np.clip(d["color"], 0.0, 1.0)
        out["alpha"][i, y0:y1, x0:x1] = np.clip(d["alpha"] * min(float(shown[i]), 1.0), 0.0, 1.0)
        out["depth"][i, y0:y1, x0:x1] = d["depth"]
        out["normals"][i, y0:y1, x0:x1] = d["normal"]
        out["box"][i] = fr.box
    return out


class TorchCfg(StageConfig):
    backend: Literal["auto", "numba", "torch"] = Field(
        "auto", description="forward kernel: numba (compiled CPU) or the pure-torch tile path")
    near: float = Field(0.01, gt=0, description="near plane, m")
    tile: int = Field(16, ge=4, le=64)


@stage("render", impl="torch", config=TorchCfg, outputs=RENDER, kind="per_frame", inputs=INPUTS,
       window=0, reads=READS,
       dims_from="camera", nokey=("backend",),
       default=True, version=2)
def render_torch(splat, pose, place, camera, *, cfg: TorchCfg, t: slice) -> dict:
    """EWA 3DGS rasteriser (numba forward kernel or pure torch), bracelet box only."""
    from stages.splat.raster import render

    def draw(g, P, K, W, H, scale):
        return render(g, viewmat=P, K=K, width=W, height=H, scale=scale, near=cfg.near,
                      backend=cfg.backend, tile=cfg.tile)

    return _frames(splat, pose, place, camera, t, draw)


def _gsplat_missing() -> str | None:
    import importlib.util

    if importlib.util.find_spec("gsplat") is None:
        return "gsplat is not installed (pip install gsplat; it needs CUDA)"
    import torch

    if not torch.cuda.is_available():
        return "no CUDA device (gsplat's rasteriser needs CUDA)"
    return None


class GsplatCfg(StageConfig):
    near: float = Field(0.01, gt=0)
    device: str = "cuda"


@stage("render", impl="gsplat", config=GsplatCfg, outputs=RENDER, kind="per_frame", inputs=INPUTS,
       window=0, reads=READS,
       dims_from="camera", nokey=("device",),
       available=_gsplat_missing, version=1)
def render_gsplat(splat, pose, place, camera, *, cfg: GsplatCfg, t: slice) -> dict:
    """gsplat's CUDA rasteriser (full frame)."""
    from stages.splat._gsplat import draw_gsplat

    def draw(g, P, K, W, H, scale):
        return draw_gsplat(g, P, K, W, H, scale, near=cfg.near, device=cfg.device)

    return _frames(splat, pose, place, camera, t, draw)
