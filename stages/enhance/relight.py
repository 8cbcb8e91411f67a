"""The `relight` stage (paper Sec. 3.2.1, physical default): order-2 SH irradiance fitted
(robustly) to the forearm's shading around the bracelet, evaluated at the bracelet's normals and
blended with its own shading by beta; the SH maths (sh9, fit_sh, eval_sh, dominant_direction)
lives here and shadow uses it.

Colour spaces are named in every variable: `*_srgb` display values 0..1, `*_lin` linear RGB
(the paper's gamma 2.2, not the piecewise sRGB curve). Shading is RGB: a grey shading times the
frame's illuminant colour, so the light's colour lives in S and not in the albedo.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from pydantic import Field

from dag import StageConfig, stage

if TYPE_CHECKING:
    import numpy as np

SH_K = 9  # order-2 SH: 9 coefficients


# ----------------------------------------------------------------------------- SH lighting
def sh9(n: np.ndarray) -> np.ndarray:
    """f64[M,9] real SH basis (orders 0-2, the standard constants) of unit normals n f[M,3]."""
    import numpy as np

    x, y, z = (np.asarray(n, np.float64)[:, i] for i in range(3))
    return np.stack([np.full_like(x, 0.282095), 0.488603 * y, 0.488603 * z, 0.488603 * x,
                     1.092548 * x * y, 1.092548 * y * z, 0.315392 * (3 * z * z - 1),
                     1.092548 * x * z, 0.546274 * (x * x - y * y)], axis=1)


def fit_sh(normals: np.ndarray, shading: np.ndarray, weights=None, *, ridge: float = 1e-3,
           iters: int = 5, huber: float = 1.345) -> np.ndarray:
    """f64[9,C] SH irradiance coefficients with shading ~ sh9(normals) @ coef (robust LS).

    normals f[M,3] unit; shading f[M,C]; weights f[M] >= 0. IRLS with Huber weights on the
    residual scaled by its MAD; a ridge term (stronger on order 2) keeps directions the scene
    never shows (normals facing away from the camera) from blowing up.
    """
    import numpy as np

    B = sh9(normals)
    y = np.asarray(shading, np.float64).reshape(len(B), -1)
    w0 = np.ones(len(B)) if weights is None else np.asarray(weights, np.float64)
    reg = ridge * np.diag([0.0, 1.0, 1.0, 1.0, 4.0, 4.0, 4.0, 4.0, 4.0]) * max(w0.sum(), 1.0)
    w = w0.copy()
    coef = np.zeros((SH_K, y.shape[1]))
    for _ in range(iters):
        Bw = B * w[:, None]
        coef = np.linalg.solve(B.T @ Bw + reg, Bw.T @ y)
        r = np.linalg.norm(y - B @ coef, axis=1)
        s = 1.4826 * np.median(r[w0 > 0]) + 1e-9
        u = r / (huber * s)
        w = w0 * np.where(u <= 1.0, 1.0, 1.0 / np.maximum(u, 1e-9))
    return coef


def eval_sh(coef: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """f64[M,C] irradiance of unit normals under SH coefficients coef f[9,C]."""

    return sh9(normals) @ coef


def _fibonacci(n: int = 4000) -> np.ndarray:
    import numpy as np

    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(1.0 - z * z)
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], 1)


def dominant_direction(coef: np.ndarray) -> np.ndarray:
    """f64[3] unit direction toward the light: where the fitted irradiance (luminance) peaks
    on the sphere, refined as the irradiance-weighted mean of the directions near the peak.
    (The order-1 band alone is biased when the normals cover only the visible hemisphere.)"""
    import numpy as np

    from stages.common.colour import LUMA

    c = coef @ LUMA.astype(np.float64) if coef.ndim == 2 and coef.shape[1] == 3 else coef.ravel()
    dirs = _fibonacci()
    e = sh9(dirs) @ c
    if not np.isfinite(e).all() or np.ptp(e) < 1e-12:
        return np.array([0.0, 0.0, -1.0])
    top = dirs[np.argmax(e)]
    near = dirs @ top > math.cos(math.radians(15.0))
    w = e[near] - e[near].min() + 1e-12
    d = (dirs[near] * w[:, None]).sum(0)
    return d / np.linalg.norm(d)


def relight(shading: np.ndarray, scene_normals: np.ndarray, bracelet_normals: np.ndarray,
            mask: np.ndarray, context: np.ndarray, *, beta: float = 0.3,
            near_px: float = 60.0, step: int = 3):
    """(shading with the bracelet relit f32[H,W,3], coef f64[9,3], light direction f64[3]).

    The SH fit uses the `context` pixels (bool[H,W]: outside the bracelet, on the same surface
    as the wrist) with valid scene normals, subsampled every `step` px and weighted toward the
    bracelet (exp(-distance / near_px): the skin around the wrist sees the same light; surfaces
    of another albedo would read as light from their normal's direction). Inside the bracelet
    mask M the shading becomes
    M * ((1 - beta) * E(n_bracelet) + beta * S) + (1 - M) * S: E is the fitted irradiance at the
    bracelet's normals, beta keeps the original (rendered) shading's material detail.
    """
    import cv2
    import numpy as np

    H, W = mask.shape
    bg = context.astype(bool)
    nn = np.linalg.norm(scene_normals, axis=-1)
    sel = bg & (nn > 0.5)
    grid = np.zeros((H, W), bool)
    grid[::step, ::step] = True
    sel &= grid
    inside = (mask > 0.01).astype(np.uint8)
    if inside.any():
        dist = cv2.distanceTransform(1 - inside, cv2.DIST_L2, 5)
        wmap = np.exp(-dist / near_px)
    else:
        wmap = np.ones((H, W), np.float32)
    if sel.sum() < 20:
        return shading.astype(np.float32), np.zeros((SH_K, 3)), np.array([0.0, 0.0, -1.0])
    n = scene_normals[sel] / nn[sel][:, None]
    coef = fit_sh(n, shading[sel], wmap[sel])
    out = shading.astype(np.float32).copy()
    m = mask > 0
    bn = bracelet_normals[m].astype(np.float64)
    bnn = np.linalg.norm(bn, axis=1, keepdims=True)
    ok = bnn[:, 0] > 0.5
    E = np.zeros((len(bn), 3))
    E[ok] = np.maximum(eval_sh(coef, bn[ok] / bnn[ok]), 0.0)
    E[~ok] = shading[m][~ok]
    Mv = mask[m][:, None].astype(np.float64)
    S0 = shading[m].astype(np.float64)
    out[m] = (Mv * ((1.0 - beta) * E + beta * S0) + (1.0 - Mv) * S0).astype(np.float32)
    return out, coef, dominant_direction(coef)


RELIGHT_OUT = {"shading": "f16[T,H,W,3] linear, bracelet relit (its diffuse part)",
               "specular": "f16[T,H,W,3] linear GGX specular of a scene-lit material, times "
                           "the bracelet's alpha (0: baked appearance)",
               "sh": "f32[T,9,3] order-2 SH irradiance (camera frame)",
               "light_dir": "f32[T,3] unit camera-frame, toward the dominant light"}


# ----------------------------------------------------------------------------- relight
class RelightCfg(StageConfig):
    beta: float = Field(0.3, ge=0, le=1, description="share of the rendered shading kept "
                                                     "(material detail)")
    near_px: float = Field(60.0, gt=0, description="fit weight falls off with distance, px")
    step: int = Field(3, ge=1, description="fit on every n-th pixel")
    margin: int = Field(96, ge=0, description="px of context around the region enhancement "
                                              "changes (M and M_surr) the fit reads")
    normal_sigma: float = Field(1.5, ge=0, description="px: the bracelet's rendered normals "
                                                        "are smoothed this much before the "
                                                        "specular (0: off)")
    env_distance: float = Field(0.5, gt=0, description="m: the frame is the environment on a "
                                                       "sphere this far around the bracelet "
                                                       "(scene-lit materials' reflections)")


def _prepare(cfg, camera, splat, **_):
    """T, H, W of the camera frames; attrs["material"]: the splat's material (dict or None),
    which srgb reads to know the bracelet is scene-lit."""
    from dag import frames_dims

    return {"dims": frames_dims(camera), "attrs": {"material": splat.attrs.get("material")}}


@stage("relight", impl="physical", config=RelightCfg, kind="per_frame", window=0,
       outputs=RELIGHT_OUT,
       inputs={"decompose": "decompose", "normals": "normals", "render": "render",
               "regions": "regions", "pose": "pose", "place": "place", "camera": "camera",
               "splat": "splat"},
       reads={"pose": ("poses",)}, prepare=_prepare, delta={"shading": "decompose.shading"},
       default=True, version=3)
def relight_physical(decompose, normals, render, regions, pose, place, camera, splat, *,
                     cfg: RelightCfg, t: slice) -> dict:
    """SH irradiance fitted to the shading of the forearm around the bracelet (outside M, where
    the forearm proxy projects: one surface, one albedo; weighted toward the bracelet),
    evaluated at the bracelet's normals. A bracelet with a material (the splat's) also gets
    GGX specular light from that irradiance and the frame (stages/enhance/_pbr.py); its
    diffuse shading is scaled by 1 - metallic."""
    import numpy as np

    from stages.common.frames import _f16
    from stages.splat._material import from_dict

    m = splat.attrs.get("material")
    mat = None if m is None else from_dict(m)
    lit = None if mat is None else {     # the render's colours only where they are the base
        "material": mat, "rgb": None if mat.base is not None else np.asarray(render["rgb"][t]),
        "depth": np.asarray(render["depth"][t]), "frames": np.asarray(camera["frames"][t])}
    # whole chunks read once as stored (f16); each frame converted only in its box
    shading, spec, sh, ld = relight_frames(
        np.asarray(decompose["shading"][t]), np.asarray(normals["normals"][t]),
        np.asarray(render["normals"][t]), np.asarray(regions["bracelet"][t]),
        np.asarray(camera["K"][:], np.float64), pose["poses"][t], place.attrs["proxy"], cfg,
        background=np.asarray(regions["background"][t]).astype(bool), scene_lit=lit)
    return {"shading": _f16(shading), "specular": _f16(spec), "sh": sh, "light_dir": ld}


def _specular(i, b, M, Nb, coef, K, lit: dict, cfg: RelightCfg):
    """f32[h,w,3] the scene-lit specular radiance times the bracelet alpha in box b of frame i
    (zero where the bracelet has no depth)."""
    import cv2
    import numpy as np

    from stages.common.colour import to_linear
    from stages.enhance._pbr import FrameEnv, scene_specular

    mat = lit["material"]
    m = np.asarray(M[i][b], np.float32)
    z = np.asarray(lit["depth"][i][b], np.float64)
    sel = (m > 0.01) & (z > 0)
    out = np.zeros(m.shape + (3,), np.float32)
    if not sel.any():
        return out
    ys, xs = np.nonzero(sel)
    u, v = xs + b[1].start, ys + b[0].start
    p = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(len(u))], 1)
    p *= z[sel][:, None]
    # the splatted normals are noisy pixel to pixel (and differently in every frame); a mirror
    # lobe turns that into sparkle: smoothed within the bracelet (alpha-weighted) first
    nb, sm = np.asarray(Nb[i][b], np.float32) * m[..., None], m
    if cfg.normal_sigma > 0:
        nb, sm = (cv2.GaussianBlur(x, (0, 0), cfg.normal_sigma) for x in (nb, m))
    n = (nb / np.maximum(sm, 1e-6)[..., None])[sel].astype(np.float64)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    base = (np.asarray(mat.base) if mat.base is not None
            else to_linear(np.asarray(lit["rgb"][i][b][sel], np.float32)).astype(np.float64))
    env = FrameEnv(to_linear(lit["frames"][i]), K, cfg.env_distance)
    spec = scene_specular(coef, points=p, normals=n, base_lin=base, metallic=mat.metallic,
                          roughness=mat.roughness, env=env)
    out[sel] = (spec * m[sel][:, None]).astype(np.float32)
    return out


def relight_frames(S, Ns, Nb, M, K, poses, proxy: dict, cfg: RelightCfg, background=None,
                   scene_lit: dict | None = None):
    """(shading [n,H,W,3] in S's dtype, specular f16[n,H,W,3], sh f32[n,9,3], light_dir
    f32[n,3]): the physical relight of n frames of shading S, scene normals Ns, bracelet
    normals Nb and bracelet mask M at poses [n,4,4] with the place stage's forearm proxy (also
    the light the `diffusion` relight hands to the shadow stage).

    background: bool[n,H,W] M_bg or None: each frame is worked on in the box around the rest
    (frames.work_box, cfg.margin px of context); outside it the shading is S. scene_lit: None
    (baked appearance: specular 0) or {material, rgb u8/f[n,H,W,3] the render's sRGB colour
    (None when the material gives the base colour), depth f[n,H,W] its z-depth, frames
    u8[n,H,W,3] the camera frames}: the diffuse shading in M is scaled by 1 - metallic and the
    specular is the material's GGX light (_specular). The arrays may be float16 as stored:
    each frame is converted to float32 only in its box."""
    import numpy as np

    from stages.common.frames import _f16, work_box
    from stages.common.proxy import cylinder_depth

    H, W = M.shape[1:]
    sh, ld = [], []
    out = np.array(S)                 # a copy in S's dtype; each box is overwritten
    spec = np.zeros(np.shape(S), np.float16)
    for i in range(len(S)):
        b = (slice(0, H), slice(0, W)) if background is None else work_box(
            background[i], cfg.margin)
        if b is None:                 # nothing drawn: as relight() does with nothing to fit
            sh.append(np.zeros((SH_K, 3)))
            ld.append(np.array([0.0, 0.0, -1.0]))
            continue
        box = (b[1].start, b[0].start, b[1].stop, b[0].stop)
        arm = np.isfinite(cylinder_depth(K, poses[i], proxy["radius"], tuple(proxy["z_range"]),
                                         H, W, far=np.inf, box=box))[b]
        S0, Mi = (np.asarray(x[i][b], np.float32) for x in (S, M))
        ctx = arm & (Mi <= 0.01) & (S0.max(-1) > 0)       # decomposed there
        s, c, d = relight(S0, np.asarray(Ns[i][b], np.float32), np.asarray(Nb[i][b], np.float32),
                          Mi, ctx, beta=cfg.beta, near_px=cfg.near_px, step=cfg.step)
        if scene_lit is not None and np.abs(c).sum() > 0:
            metal = scene_lit["material"].metallic
            s = s - metal * (s - (1.0 - Mi[..., None]) * S0)         # diffuse x (1 - metallic)
            spec[i][b] = _f16(_specular(i, b, M, Nb, c, K, scene_lit, cfg))
        out[i][b] = _f16(s) if out.dtype == np.float16 else s
        sh.append(c)
        ld.append(d)
    return out, spec, np.stack(sh).astype(np.float32), np.stack(ld).astype(np.float32)
