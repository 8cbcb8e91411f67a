"""The learned enhancers (paper Sec. 3.2.2): `diffusion` implementations of relight, shadow and
srgb, each a single-step Stable Diffusion network with the enhanced decoder
(stages/enhance/_diffusion_net.py) loaded from a checkpoint `flow train` wrote. Same inputs and outputs
as the `physical` defaults, so one config line swaps them:

    relight: {impl: diffusion, checkpoint: out/train/f_br/checkpoint}
    shadow:  {impl: diffusion, checkpoint: out/train/f_sh/checkpoint}
    srgb:    {impl: diffusion, checkpoint: out/train/f_srgb/checkpoint}

Each frame's networks see the square crop around the bracelet's region (as in training, see
stages/enhance/datagen.py), resized to the checkpoint's training size; results are resized back and
pasted into the crop. The checkpoint's bytes enter the stage key.
"""

from __future__ import annotations

import threading

from pydantic import Field

from dag import StageConfig, stage
from stages.enhance.relight import RELIGHT_OUT
from stages.enhance.shadow import SHADOW_OUT
from stages.enhance.srgb import SRGB_OUT

_NETS: dict = {}
_LOCK = threading.Lock()        # frame chunks run on threads: load each checkpoint once


class DiffusionCfg(StageConfig):
    checkpoint: str = Field(..., description="checkpoint folder written by `flow train`")
    size: int | None = Field(None, ge=16, le=2048, description="network input side, px "
                                                               "(default: the training size)")
    expand: float = Field(3.0, ge=1.2, le=10, description="crop side / the bracelet's extent")
    device: str = Field("cpu", description="torch device")


def _missing() -> str | None:
    import importlib.util

    if importlib.util.find_spec("diffusers") is None:
        return "needs diffusers: pip install -e '.[diffusion]'"
    return None


def _net(cfg: DiffusionCfg, kind: str):
    """(net, size) from the checkpoint, loaded once per (path, device); checks its network."""
    from pathlib import Path

    from stages.enhance._diffusion_net import load_checkpoint

    key = (str(Path(cfg.checkpoint).resolve()), cfg.device)
    with _LOCK:       # (two threads importing diffusers' lazy modules at once also fails)
        if key not in _NETS:
            net, extra = load_checkpoint(cfg.checkpoint, device=cfg.device)
            net.eval()
            _NETS[key] = (net, extra)
        net, extra = _NETS[key]
    if extra.get("net") not in (None, kind):
        raise ValueError(f"{cfg.checkpoint} is a checkpoint of {extra.get('net')}, not {kind}")
    return net, int(cfg.size or extra.get("size") or 64)


def _crop(M, expand, H, W):
    from stages.enhance.datagen import _crop_box

    y0, x0, s = _crop_box(M, expand, H, W)
    return slice(y0, y0 + s), slice(x0, x0 + s)


def run_net(net, conds, size: int, device: str = "cpu"):
    """f32[h,w,3] 0..1 output of `net` for three f[h,w,3] 0..1 conditions (resized to size)."""
    import cv2
    import numpy as np
    import torch

    h, w = conds[0].shape[:2]
    x = [torch.from_numpy(cv2.resize(np.ascontiguousarray(c, np.float32), (size, size),
                                     interpolation=cv2.INTER_AREA)).permute(2, 0, 1)[None]
         .clamp(0, 1) * 2 - 1 for c in conds]
    with torch.inference_mode():
        y = net(*(v.to(device) for v in x))
    y = ((y[0].permute(1, 2, 0).float().cpu().numpy() + 1) / 2).clip(0, 1)
    return cv2.resize(y, (w, h), interpolation=cv2.INTER_LINEAR)


def _rep(g):
    import numpy as np

    return np.repeat(np.asarray(g, np.float32)[..., None], 3, axis=-1)


@stage("relight", impl="diffusion", config=DiffusionCfg, kind="per_frame",
       outputs=RELIGHT_OUT,
       inputs={"decompose": "decompose", "normals": "normals", "render": "render",
               "regions": "regions", "pose": "pose", "place": "place", "camera": "camera"},
       dims_from="camera",
       external=lambda c: {"checkpoint": c.checkpoint}, nokey=("device",),
       available=_missing, version=2)
def relight_diffusion(decompose, normals, render, regions, pose, place, camera, *,
                      cfg: DiffusionCfg, t: slice) -> dict:
    """S_relit = f_br(M·S, M_bg·S, N) in the bracelet; the SH irradiance and light direction
    (which the shadow stage uses) are fitted as `physical` does."""
    import numpy as np

    from stages.common.frames import _f16
    from stages.enhance._augment import grayscale
    from stages.enhance.relight import RelightCfg, relight_frames

    net, size = _net(cfg, "f_br")
    S = np.asarray(decompose["shading"][t], np.float32)
    Ns = np.asarray(normals["normals"][t], np.float32)
    Nb = np.asarray(render["normals"][t], np.float32)
    M = np.asarray(regions["bracelet"][t], np.float32)
    BG = np.asarray(regions["background"][t], np.float32)
    # the physical fit's light, for the shadow stage (its shading is replaced in M below)
    _, _, sh, ld = relight_frames(S, Ns, Nb, M, np.asarray(camera["K"][:], np.float64),
                               pose["poses"][t], place.attrs["proxy"], RelightCfg())
    n, H, W = M.shape
    out = S.copy()
    for i in range(n):
        if M[i].max() <= 0.01:
            continue
        c = _crop(M[i], cfg.expand, H, W)
        m = M[i][c][..., None]
        N = np.where(m > 0.5, Nb[i][c], Ns[i][c])
        nn = np.linalg.norm(N, axis=-1, keepdims=True)
        N01 = np.where(nn > 0.5, (N / np.maximum(nn, 1e-9) + 1) / 2, 0.5)
        y = run_net(net, [m * _rep(grayscale(S[i][c])), BG[i][c][..., None] * S[i][c], N01],
                    size, cfg.device)
        out[i][c] = m * y + (1 - m) * S[i][c]
    # the network relights the bracelet's appearance as a whole: no separate specular term
    return {"shading": _f16(out), "specular": np.zeros(S.shape, np.float16), "sh": sh,
            "light_dir": ld}


@stage("shadow", impl="diffusion", config=DiffusionCfg, kind="per_frame",
       outputs=SHADOW_OUT,
       inputs={"relight": "relight", "decompose": "decompose", "regions": "regions",
               "camera": "camera"},
       dims_from="camera",
       external=lambda c: {"checkpoint": c.checkpoint}, nokey=("device",),
       available=_missing, version=1)
def shadow_diffusion(relight, decompose, regions, camera, *, cfg: DiffusionCfg,
                     t: slice) -> dict:
    """S_enhanced = f_sh(S_relit in M, M_bg·S, M_surr·S); only M_surr (and M) change."""
    import numpy as np

    from stages.common.colour import LUMA
    from stages.common.frames import _f16

    net, size = _net(cfg, "f_sh")
    Sr = np.asarray(relight["shading"][t], np.float32)
    S = np.asarray(decompose["shading"][t], np.float32)
    M = np.asarray(regions["bracelet"][t], np.float32)
    SURR = np.asarray(regions["surround"][t], np.float32)
    BG = np.asarray(regions["background"][t], np.float32)
    n, H, W = M.shape
    out, vis = Sr.copy(), np.ones((n, H, W), np.float32)
    for i in range(n):
        if M[i].max() <= 0.01:
            continue
        c = _crop(M[i], cfg.expand, H, W)
        m, su, bg = (a[i][c][..., None] for a in (M, SURR, BG))
        y = run_net(net, [m * Sr[i][c], bg * S[i][c], su * S[i][c]], size, cfg.device)
        out[i][c] = su * y + (1 - su) * Sr[i][c]
        ratio = (y @ LUMA) / np.maximum(S[i][c] @ LUMA, 1e-6)
        vis[i][c] = np.where(su[..., 0] > 0, np.clip(ratio, 0, 1), 1.0)
    return {"shading": _f16(out), "visibility": _f16(vis)}


@stage("srgb", impl="diffusion", config=DiffusionCfg, kind="per_frame", outputs=SRGB_OUT,
       inputs={"decompose": "decompose", "shadow": "shadow", "regions": "regions",
               "preview": "preview"},
       dims_from="preview",
       external=lambda c: {"checkpoint": c.checkpoint}, nokey=("device",),
       available=_missing, version=1)
def srgb_diffusion(decompose, shadow, regions, preview, *, cfg: DiffusionCfg, t: slice) -> dict:
    """I_refined = f_sRGB(sRGB(A·S_enhanced), A, S_enhanced) around the bracelet; background
    pixels keep the input's bytes."""
    import numpy as np

    from stages.common.colour import to_srgb, to_u8

    net, size = _net(cfg, "f_srgb")
    A = np.asarray(decompose["albedo"][t], np.float32)
    S = np.asarray(shadow["shading"][t], np.float32)
    M = np.asarray(regions["bracelet"][t], np.float32)
    BG = np.asarray(regions["background"][t]).astype(bool)
    F = np.array(preview["frames"][t])
    n, H, W = M.shape
    for i in range(n):
        if M[i].max() <= 0.01:
            continue
        c = _crop(M[i], cfg.expand, H, W)
        y = run_net(net, [np.clip(to_srgb(A[i][c] * S[i][c]), 0, 1), A[i][c], S[i][c]], size,
                    cfg.device)
        keep = BG[i][c]
        crop = F[i][c]
        crop[~keep] = to_u8(y)[~keep]
        F[i][c] = crop
    return {"frames": F}
