"""Realism enhancement with embedded defaults (paper Sec. 3.2.1): decompose -> normals ->
regions -> relight -> shadow -> srgb (`flow run --until enhance` is `--until srgb`).

Every step is physically based and needs no weights; relight, shadow and srgb are plug-in
points where the learned networks of Sec. 3.2.2 will go. See stages/_enhance.py for the maths.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

from dag import stage

from ._frames import frame_dims as _dims


def _f16(a):
    """float16 copy, NaN -> 0. numpy's float16 cast is ~30x slower on values that become
    float16 subnormals (tiny normal components, float noise in the residual): cast by torch
    when a stage already imported it, else flush those values to 0 (an error < 6.1e-5)."""
    import sys

    import numpy as np

    a = np.nan_to_num(np.asarray(a, np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    if "torch" in sys.modules:
        import torch

        return torch.from_numpy(np.ascontiguousarray(a)).to(torch.float16).numpy()
    # without torch: flush what would be a float16 subnormal (|x| < 6.1e-5) to 0 first
    return np.where(np.abs(a) < 6.104e-05, np.float32(0), a).astype(np.float16)


# ----------------------------------------------------------------------------- decompose
class RetinexCfg(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)
    radii: list[int] = Field([4, 16, 48], min_length=1, description="guided-filter radii, px")
    eps: float = Field(0.02, gt=0, description="guided-filter edge threshold (log luminance^2)")
    albedo_max: float = Field(1.0, gt=0, description="albedo cap; the excess is residual")


RELIGHT_OUT = {"shading": "f16[T,H,W,3] linear, bracelet relit",
               "sh": "f32[T,9,3] order-2 SH irradiance (camera frame)",
               "light_dir": "f32[T,3] unit camera-frame, toward the dominant light"}
SHADOW_OUT = {"shading": "f16[T,H,W,3] linear S_enhanced",
              "visibility": "f16[T,H,W] mask: light reaching the scene past the bracelet"}
SRGB_OUT = {"frames": "u8[T,H,W,3] sRGB, I_refined"}
INTRINSICS = {"albedo": "f16[T,H,W,3] linear reflectance",
              "shading": "f16[T,H,W,3] linear RGB shading",
              "residual": "f16[T,H,W,3] linear non-Lambertian residual"}


@stage("decompose", impl="retinex", config=RetinexCfg, outputs=INTRINSICS, per_frame=True,
       inputs={"preview": "preview"}, prepare=lambda c, preview: _dims(preview), default=True,
       version=1)
def decompose_retinex(preview, *, cfg: RetinexCfg, t: slice) -> dict:
    """I_lin = A * S + R: edge-aware multi-scale shading of log luminance (no weights)."""
    import numpy as np

    from ._enhance import decompose, to_linear

    out = {k: [] for k in INTRINSICS}
    for f in preview["frames"][t]:
        a, s, r = decompose(to_linear(f), radii=tuple(cfg.radii), eps=cfg.eps,
                            albedo_max=cfg.albedo_max)
        out["albedo"].append(a)
        out["shading"].append(s)
        out["residual"].append(r)
    return {k: _f16(np.stack(v)) for k, v in out.items()}


def _intrinsic_missing() -> str | None:
    import importlib.util

    if importlib.util.find_spec("intrinsic") is None:
        return ("Careaga & Aksoy's `intrinsic` package is not installed "
                "(pip install git+https://github.com/compphoto/Intrinsic, weights in a local folder)")
    return None


class IntrinsicCfg(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)
    weights: str = Field(..., description="local folder or file with the model weights")
    device: str = "cpu"


@stage("decompose", impl="intrinsic", config=IntrinsicCfg, outputs=INTRINSICS, per_frame=True,
       inputs={"preview": "preview"}, prepare=lambda c, preview: _dims(preview),
       external=lambda c: {"weights": c.weights}, nokey=("device",),
       available=_intrinsic_missing, version=1)
def decompose_intrinsic(preview, *, cfg: IntrinsicCfg, t: slice) -> dict:
    """Careaga & Aksoy's learned intrinsic decomposition (needs the package and local weights)."""
    raise ValueError("decompose.intrinsic: the adapter for the `intrinsic` package is not "
                     "written yet; use decompose.impl=retinex")


# ----------------------------------------------------------------------------- normals
class DepthNormalsCfg(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)
    smooth: float = Field(1.0, ge=0, description="Gaussian blur of the depth before, px")
    edge_ratio: float = Field(1.05, gt=1, description="a depth jump of this ratio is an edge")
    resolution: float = Field(0.5, gt=0.1, le=1, description="normals computed at this scale "
                                                            "and upsampled (they are smooth)")


@stage("normals", impl="depth", config=DepthNormalsCfg, per_frame=True,
       outputs={"normals": "f16[T,H,W,3] unit camera-frame, facing the camera (0 = unknown)"},
       inputs={"depth": "depth", "camera": "camera"}, prepare=lambda c, depth, camera: _dims(camera),
       default=True, version=1)
def normals_depth(depth, camera, *, cfg: DepthNormalsCfg, t: slice) -> dict:
    """Scene normals from the depth stage (kornia.geometry.depth.depth_to_normals)."""
    import numpy as np

    from ._enhance import normals_from_depth

    n = normals_from_depth(np.asarray(depth["depth"][t], np.float32),
                           np.asarray(camera["K"][:], np.float64), smooth=cfg.smooth,
                           edge_ratio=cfg.edge_ratio, resolution=cfg.resolution)
    return {"normals": _f16(n)}


# ----------------------------------------------------------------------------- regions
class RegionsCfg(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)
    expand: float = Field(1.6, ge=1, description="bounding-box scale about its centre")
    margin: int = Field(12, ge=0, description="px added around the scaled box")


@stage("regions", impl="box", config=RegionsCfg, per_frame=True,
       outputs={"bracelet": "f16[T,H,W] mask M", "surround": "f16[T,H,W] mask M_surr = 1 - M_bg - M",
                "background": "u8[T,H,W] mask M_bg, outside the expanded box"},
       inputs={"occlude": "occlude", "camera": "camera"},
       prepare=lambda c, occlude, camera: _dims(camera), default=True, version=1)
def regions(occlude, camera, *, cfg: RegionsCfg, t: slice) -> dict:
    """The paper's three regions: bracelet M, background M_bg, surrounding M_surr."""
    import numpy as np

    from ._enhance import region_masks

    M = np.asarray(occlude["mask"][t], np.float32)
    bg, surr = (np.stack(a) for a in zip(*(region_masks(m, cfg.expand, cfg.margin)
                                            for m in M)))
    return {"bracelet": _f16(M), "surround": _f16(surr), "background": bg}


# ----------------------------------------------------------------------------- relight
class RelightCfg(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)
    beta: float = Field(0.3, ge=0, le=1, description="share of the rendered shading kept "
                                                     "(material detail)")
    near_px: float = Field(60.0, gt=0, description="fit weight falls off with distance, px")
    step: int = Field(3, ge=1, description="fit on every n-th pixel")


@stage("relight", impl="physical", config=RelightCfg, per_frame=True,
       outputs=RELIGHT_OUT,
       inputs={"decompose": "decompose", "normals": "normals", "render": "render",
               "regions": "regions", "pose": "pose", "place": "place", "camera": "camera"},
       prepare=lambda c, decompose, normals, render, regions, pose, place, camera: _dims(camera),
       default=True, version=1)
def relight_physical(decompose, normals, render, regions, pose, place, camera, *,
                     cfg: RelightCfg, t: slice) -> dict:
    """SH irradiance fitted to the shading of the forearm around the bracelet (outside M, where
    the forearm proxy projects: one surface, one albedo; weighted toward the bracelet),
    evaluated at the bracelet's normals."""
    import numpy as np

    shading, sh, ld = relight_frames(
        np.asarray(decompose["shading"][t], np.float32),
        np.asarray(normals["normals"][t], np.float32),
        np.asarray(render["normals"][t], np.float32),
        np.asarray(regions["bracelet"][t], np.float32),
        np.asarray(camera["K"][:], np.float64), pose["poses"][t], place.attrs["proxy"], cfg)
    return {"shading": _f16(shading), "sh": sh, "light_dir": ld}


def relight_frames(S, Ns, Nb, M, K, poses, proxy: dict, cfg: RelightCfg):
    """(shading f32[n,H,W,3], sh f32[n,9,3], light_dir f32[n,3]): the physical relight of n
    frames of shading S, scene normals Ns, bracelet normals Nb and bracelet mask M at poses
    [n,4,4] with the place stage's forearm proxy (also the light the `diffusion` relight hands
    to the shadow stage)."""
    import numpy as np

    from ._depth import cylinder_depth
    from ._enhance import relight

    H, W = M.shape[1:]
    out, sh, ld = [], [], []
    for i in range(len(S)):
        arm = np.isfinite(cylinder_depth(K, poses[i], proxy["radius"], tuple(proxy["z_range"]),
                                         H, W, far=np.inf))
        ctx = arm & (M[i] <= 0.01)
        s, c, d = relight(S[i], Ns[i], Nb[i], M[i], ctx, beta=cfg.beta, near_px=cfg.near_px,
                          step=cfg.step)
        out.append(s)
        sh.append(c)
        ld.append(d)
    return np.stack(out), np.stack(sh).astype(np.float32), np.stack(ld).astype(np.float32)


# ----------------------------------------------------------------------------- shadow
class ShadowCfg(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)
    cell: float = Field(5e-4, gt=0, description="shadow-map cell, m")
    bias: float = Field(1e-3, ge=0, description="shadow-map depth bias, m")
    soft: int = Field(2, ge=0, le=8, description="PCF radius, cells")
    contact_sigma: float = Field(0.003, gt=0, description="contact-shadow falloff, m")
    contact_strength: float = Field(0.4, ge=0, le=1)
    max_direct: float = Field(0.9, ge=0, le=1, description="most of the light a shadow removes")


@stage("shadow", impl="physical", config=ShadowCfg, per_frame=True,
       outputs=SHADOW_OUT,
       inputs={"relight": "relight", "regions": "regions", "depth": "depth",
               "normals": "normals", "occlude": "occlude", "pose": "pose", "splat": "splat",
               "place": "place", "camera": "camera"},
       prepare=lambda c, relight, regions, depth, normals, occlude, pose, splat, place, camera:
           _dims(camera), default=True, version=1)
def shadow_physical(relight, regions, depth, normals, occlude, pose, splat, place, camera, *,
                    cfg: ShadowCfg, t: slice) -> dict:
    """A shadow map of the bracelet toward the fitted light, plus contact occlusion; only the
    surrounding region is darkened."""
    import numpy as np

    from ._enhance import apply_shadow, contact_occlusion, eval_sh, shadow_visibility
    from ._gaussians import from_view

    K = np.asarray(camera["K"][:], np.float64)
    g = from_view(splat)
    sc = float(place.attrs.get("scale", 1.0))
    keep = 1.0 / (1.0 + np.exp(-g.opacity_logit)) > 0.3
    means = g.means[keep].astype(np.float64) * sc
    radii = 2.0 * np.exp(g.log_scales[keep].astype(np.float64)).max(1) * sc
    S = np.asarray(relight["shading"][t], np.float32)
    SH = np.asarray(relight["sh"][t], np.float64)
    L = np.asarray(relight["light_dir"][t], np.float64)
    SURR = np.asarray(regions["surround"][t], np.float32)
    D = np.asarray(depth["depth"][t], np.float32)
    N = np.asarray(normals["normals"][t], np.float32)
    scale = np.asarray(occlude["scale"][t], np.float64)
    poses = pose["poses"][t]
    n, H, W = SURR.shape
    out, vis = np.empty_like(S), np.ones((n, H, W), np.float32)
    for i in range(n):
        region = (SURR[i] > 0) & np.isfinite(D[i]) & (D[i] > 0)
        if not region.any() or not np.isfinite(L[i]).all():
            out[i] = S[i]
            continue
        ys, xs = np.nonzero(region)
        s_t = scale[i] if np.isfinite(scale[i]) else 1.0
        z = s_t * D[i][ys, xs].astype(np.float64)
        pts = np.stack([(xs - K[0, 2]) / K[0, 0] * z, (ys - K[1, 2]) / K[1, 1] * z, z], 1)
        P = poses[i]
        caster = means @ P[:3, :3].T + P[:3, 3]
        v = shadow_visibility(pts, caster, radii, L[i], cell=cfg.cell, bias=cfg.bias,
                              soft=cfg.soft)
        ao = contact_occlusion(pts, caster, sigma=cfg.contact_sigma,
                               strength=cfg.contact_strength)
        nrm = N[i][ys, xs].astype(np.float64)
        nn = np.linalg.norm(nrm, axis=1, keepdims=True)
        nrm = np.where(nn > 0.5, nrm / np.maximum(nn, 1e-9), -L[i][None])
        lum = np.array([0.2126, 0.7152, 0.0722])
        e = np.maximum(eval_sh(SH[i], nrm) @ lum, 1e-6)
        e_amb = max(float((eval_sh(SH[i], -L[i][None]) @ lum)[0]), 0.0)
        direct = np.clip(1.0 - e_amb / e, 0.0, cfg.max_direct)
        vmap, amap, dmap = (np.ones((H, W), np.float32), np.ones((H, W), np.float32),
                            np.zeros((H, W), np.float32))
        vmap[ys, xs], amap[ys, xs], dmap[ys, xs] = v, ao, direct
        out[i] = apply_shadow(S[i], SURR[i], vmap, amap, dmap)
        vis[i] = vmap
    return {"shading": _f16(out), "visibility": _f16(vis)}


# ----------------------------------------------------------------------------- srgb
class SrgbCfg(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)
    highlight_gain: tuple[float, float] = Field((0.5, 2.0), description="clip of the bracelet "
                                                                        "highlight scaling")


@stage("srgb", impl="physical", config=SrgbCfg, per_frame=True, outputs=SRGB_OUT,
       inputs={"decompose": "decompose", "shadow": "shadow", "regions": "regions",
               "preview": "preview"},
       prepare=lambda c, decompose, shadow, regions, preview: _dims(preview), default=True,
       version=1)
def srgb_physical(decompose, shadow, regions, preview, *, cfg: SrgbCfg, t: slice) -> dict:
    """A * S_enhanced + R back to sRGB; the bracelet's highlights follow its new shading;
    background pixels are the input's bytes."""
    import numpy as np

    from ._enhance import LUMA, recombine

    A = np.asarray(decompose["albedo"][t], np.float32)
    S0 = np.asarray(decompose["shading"][t], np.float32)
    R = np.asarray(decompose["residual"][t], np.float32)
    S = np.asarray(shadow["shading"][t], np.float32)
    M = np.asarray(regions["bracelet"][t], np.float32)
    BG = np.asarray(regions["background"][t])
    F = np.asarray(preview["frames"][t])
    lo, hi = cfg.highlight_gain
    gain = np.clip((S @ LUMA) / np.maximum(S0 @ LUMA, 1e-6), lo, hi)
    gain = 1.0 + M * (gain - 1.0)
    return {"frames": np.stack([recombine(A[i], S[i], R[i], F[i], BG[i], gain=gain[i])
                                for i in range(len(F))])}
