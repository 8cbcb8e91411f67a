"""Per-frame scene depth (camera z, metres) for lifting anchors and for occlusion.

`proxy` (default, no weights): the forearm as a capped cylinder coaxial with the bracelet at each
frame's pose, in front of a far background plane; it is what hides the back of the bracelet
behind the wrist. `file`: depth maps from .npy/.npz/.zarr/16-bit PNG (mm). `transformers`: a
depth-estimation model from a local Hugging Face folder (relative depth is fine: occlude
rescales it per frame by s_t). `scene`: the demo's true depth.
"""

from __future__ import annotations

import threading
from typing import Literal

from pydantic import Field

from dag import StageConfig, stage

DEPTH = {"depth": "f32[T,H,W] m z-depth (NaN = unknown)"}


class ProxyCfg(StageConfig):
    far: float = Field(10.0, gt=0, description="background plane, m")


@stage("depth", impl="proxy", config=ProxyCfg, outputs=DEPTH, kind="per_frame", window=0,
       inputs={"camera": "camera", "pose": "pose", "place": "place"},
       reads={"camera": ("K",), "pose": ("poses",)}, dims_from="camera", default=True,
       version=1)
def depth_proxy(camera, pose, place, *, cfg: ProxyCfg, t: slice) -> dict:
    """Forearm proxy: a cylinder of the bracelet's inner radius along its axis, per frame."""
    import numpy as np

    from stages.common.proxy import cylinder_depth

    _, H, W, _ = camera["frames"].shape
    K = np.asarray(camera["K"][:], dtype=np.float64)
    px = place.attrs["proxy"]
    poses = pose["poses"][t]
    out = np.stack([cylinder_depth(K, P, px["radius"], tuple(px["z_range"]), H, W, far=cfg.far)
                    for P in poses])
    return {"depth": out.astype(np.float32)}


class FileCfg(StageConfig):
    path: str = Field(..., description=".npy/.npz/.zarr, a 16-bit PNG (mm) or a folder of them")
    units: Literal["m", "mm"] = Field("m", description="units of npy/npz/zarr values")
    index: Literal["source", "output"] = Field(
        "source", description="file frame i is source frame i (so decode.start/stride apply), "
                              "or decoded frame i")


def _indices(cfg: FileCfg, decode, t: slice) -> list[int]:
    idx = list(range(t.start, t.stop))
    src = decode.attrs.get("indices")
    if cfg.index == "source" and src:
        idx = [int(src[i]) for i in idx]
    return idx


@stage("depth", impl="file", config=FileCfg, outputs=DEPTH, kind="per_frame", window=0,
       inputs={"camera": "camera", "decode": "decode"},
       dims_from="camera", external=lambda c: {"path": c.path},
       version=1)
def depth_file(camera, decode, *, cfg: FileCfg, t: slice) -> dict:
    """Depth maps from a file or a folder (resized nearest-neighbour to the frames)."""
    from stages.geometry._depth import DepthFile

    _, H, W, _ = camera["frames"].shape
    src = DepthFile(cfg.path, units=cfg.units)
    idx = _indices(cfg, decode, t)
    if src.frames == 1:
        idx = [0] * len(idx)
    return {"depth": src.read(idx, size=(W, H))}


class TransformersCfg(StageConfig):
    path: str = Field(..., description="local Hugging Face folder (config.json + weights)")
    device: str = Field("cpu", description="torch device")
    output: Literal["auto", "depth", "disparity"] = "auto"


_MODELS: dict = {}
_LOCK = threading.Lock()   # frame chunks run on threads: load once (lazy imports race)


def _model(cfg: TransformersCfg):
    from stages.geometry._depth import TransformersDepth

    key = (cfg.path, cfg.device, cfg.output)
    with _LOCK:
        if key not in _MODELS:
            _MODELS[key] = TransformersDepth(cfg.path, device=cfg.device, output=cfg.output)
        return _MODELS[key]


@stage("depth", impl="transformers", config=TransformersCfg, outputs=DEPTH, kind="per_frame",
       window=0,
       inputs={"camera": "camera"}, dims_from="camera",
       external=lambda c: {"path": c.path}, nokey=("device",), version=1)
def depth_transformers(camera, *, cfg: TransformersCfg, t: slice) -> dict:
    """A depth-estimation network from a local Hugging Face folder (e.g. Depth Anything V2)."""
    return {"depth": _model(cfg).predict(camera["frames"][t])}


class SceneDepthCfg(StageConfig):
    pass


@stage("depth", impl="scene", config=SceneDepthCfg, outputs=DEPTH, kind="per_frame", window=0,
       inputs={"camera": "camera", "scene": "scene", "decode": "decode"},
       dims_from="camera", version=1)
def depth_scene(camera, scene, decode, *, cfg: SceneDepthCfg, t: slice) -> dict:
    """The demo scene's true depth."""
    src = decode.attrs.get("indices") or list(range(scene["depth"].shape[0]))
    idx = [int(i) for i in src[t]]
    return {"depth": scene["depth"].oindex[idx]}
