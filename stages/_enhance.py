"""Shading-driven realism enhancement without weights (paper Sec. 3.2.1): intrinsic
decomposition, SH lighting fit and relighting, shadows, and the sRGB recombination.

Colour spaces are named in every variable: `*_srgb` display values 0..1, `*_lin` linear RGB
(the paper's gamma 2.2, not the piecewise sRGB curve). Shading is RGB: a grey shading times the
frame's illuminant colour, so the light's colour lives in S and not in the albedo.
"""

from __future__ import annotations

import math

import numpy as np

GAMMA = 2.2
LUMA = np.array([0.2126, 0.7152, 0.0722], np.float32)
SH_K = 9  # order-2 SH: 9 coefficients


# ----------------------------------------------------------------------------- colour
def to_linear(img_srgb: np.ndarray) -> np.ndarray:
    """f32 linear RGB from sRGB values 0..1 (or u8), gamma 2.2 as the paper."""
    a = np.asarray(img_srgb)
    a = a.astype(np.float32) / 255.0 if a.dtype == np.uint8 else a.astype(np.float32)
    return np.power(np.clip(a, 0.0, None), GAMMA)


def to_srgb(img_lin: np.ndarray) -> np.ndarray:
    """f32 sRGB values 0..1 from linear RGB (gamma 1/2.2, clipped)."""
    return np.power(np.clip(img_lin, 0.0, 1.0), 1.0 / GAMMA).astype(np.float32)


def to_u8(img_srgb: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(img_srgb * 255.0), 0, 255).astype(np.uint8)


def illuminant(img_lin: np.ndarray, p: float = 6.0, weight=None) -> np.ndarray:
    """f32[3] illuminant colour (luminance 1) by shades of grey (Minkowski p-norm per channel)."""
    x = img_lin.reshape(-1, 3).astype(np.float64)
    w = None if weight is None else np.asarray(weight, np.float64).reshape(-1)
    e = (np.average(x ** p, axis=0, weights=w) + 1e-12) ** (1.0 / p)
    return (e / max(float(e @ LUMA), 1e-9)).astype(np.float32)


# ----------------------------------------------------------------------------- decomposition
def decompose(img_lin: np.ndarray, *, radii=(4, 16, 48), eps: float = 0.02,
              albedo_max: float = 1.0, floor: float = 1e-4):
    """(albedo, shading, residual) f32[H,W,3] with img_lin = albedo * shading + residual exactly.

    Shading: the log-luminance smoothed by guided filters at several radii (radii >= 12 px at
    half resolution; edge-aware, so a
    shadow edge or the arm's silhouette stays in the shading while texture goes to the albedo),
    averaged in the log domain, times the frame's illuminant colour. Albedo: the
    chromaticity-preserving quotient img / shading, capped at `albedo_max` (a diffuse surface
    reflects at most what it receives). Residual: what the diffuse model can't explain (the
    part above the cap: highlights), >= 0. Exact recombination: residual is defined as
    img - albedo * shading, computed in float32.
    """
    import cv2

    img = img_lin.astype(np.float32)
    lum = np.maximum(img @ LUMA, floor).astype(np.float32)
    log_l = np.log(lum)
    acc = np.zeros_like(log_l)
    H, W = log_l.shape
    half = None
    for r in radii:
        if r >= 12 and min(H, W) >= 64:  # wide radii: at half resolution (smooth result anyway)
            if half is None:
                half = cv2.resize(log_l, (W // 2, H // 2), interpolation=cv2.INTER_AREA)
            sm = cv2.ximgproc.guidedFilter(half, half, max(1, int(r) // 2), float(eps))
            acc += cv2.resize(sm, (W, H), interpolation=cv2.INTER_LINEAR)
        else:
            acc += cv2.ximgproc.guidedFilter(log_l, log_l, int(r), float(eps))
    grey = np.exp(acc / len(radii)).astype(np.float32)
    shading = grey[..., None] * illuminant(img)[None, None, :]
    albedo = np.clip(img / np.maximum(shading, floor), 0.0, albedo_max).astype(np.float32)
    residual = (img - albedo * shading).astype(np.float32)
    return albedo, shading.astype(np.float32), residual


# ----------------------------------------------------------------------------- SH lighting
def sh9(n: np.ndarray) -> np.ndarray:
    """f64[M,9] real SH basis (orders 0-2, the standard constants) of unit normals n f[M,3]."""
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
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(1.0 - z * z)
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], 1)


def dominant_direction(coef: np.ndarray) -> np.ndarray:
    """f64[3] unit direction toward the light: where the fitted irradiance (luminance) peaks
    on the sphere, refined as the irradiance-weighted mean of the directions near the peak.
    (The order-1 band alone is biased when the normals cover only the visible hemisphere.)"""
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
    of another albedo would read as light from their normal's direction). Inside the bracelet mask M the shading becomes
    M * ((1 - beta) * E(n_bracelet) + beta * S) + (1 - M) * S: E is the fitted irradiance at the
    bracelet's normals, beta keeps the original (rendered) shading's material detail.
    """
    import cv2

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


# ----------------------------------------------------------------------------- shadows
def _light_basis(l: np.ndarray):
    l = np.asarray(l, np.float64) / max(np.linalg.norm(l), 1e-12)
    a = np.array([1.0, 0.0, 0.0]) if abs(l[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(l, a)
    e1 /= np.linalg.norm(e1)
    return l, e1, np.cross(l, e1)


def shadow_visibility(points: np.ndarray, caster: np.ndarray, caster_r: np.ndarray,
                      light_dir: np.ndarray, *, cell: float = 5e-4, bias: float = 1e-3,
                      soft: int = 2) -> np.ndarray:
    """f32[M] fraction of light reaching scene points f[M,3] (camera frame, m) past the
    caster (the bracelet's Gaussian centres f[N,3] with footprint radii f[N], m).

    A shadow map: the caster is splatted into a grid perpendicular to the light (cell m),
    keeping per cell the largest coordinate along the light (the caster point closest to it);
    a point is in shadow where that is more than `bias` above its own. Percentage-closer
    filtering over (2 soft + 1)^2 cells softens the edge.
    """
    l, e1, e2 = _light_basis(light_dir)
    M = len(points)
    if M == 0 or len(caster) == 0:
        return np.ones(M, np.float32)
    cu, cv, cd = caster @ e1, caster @ e2, caster @ l
    pad = float(np.max(caster_r)) + (soft + 2) * cell
    u0, v0 = cu.min() - pad, cv.min() - pad
    nu = int(math.ceil((cu.max() + pad - u0) / cell)) + 1
    nv = int(math.ceil((cv.max() + pad - v0) / cell)) + 1
    depth = np.full((nv, nu), -np.inf)
    iu, iv = np.floor((cu - u0) / cell).astype(int), np.floor((cv - v0) / cell).astype(int)
    rc = np.ceil(caster_r / cell).astype(int)
    for r in np.unique(rc):
        sel = rc == r
        for dy in range(-r, r + 1):
            for dx in range(-r, r + 1):
                if dx * dx + dy * dy > r * r:
                    continue
                np.maximum.at(depth, (np.clip(iv[sel] + dy, 0, nv - 1),
                                      np.clip(iu[sel] + dx, 0, nu - 1)), cd[sel])
    pu = np.floor((points @ e1 - u0) / cell).astype(int)
    pv = np.floor((points @ e2 - v0) / cell).astype(int)
    pd = points @ l
    inside = (pu >= -soft) & (pu < nu + soft) & (pv >= -soft) & (pv < nv + soft)
    vis = np.ones(M, np.float64)
    if inside.any():
        acc = np.zeros(int(inside.sum()))
        pi, pj, pdd = pv[inside], pu[inside], pd[inside]
        for dy in range(-soft, soft + 1):
            for dx in range(-soft, soft + 1):
                yy, xx = pi + dy, pj + dx
                ok = (yy >= 0) & (yy < nv) & (xx >= 0) & (xx < nu)
                hit = np.zeros(len(pi), bool)
                hit[ok] = depth[yy[ok], xx[ok]] > pdd[ok] + bias
                acc += hit
        vis[inside] = 1.0 - acc / (2 * soft + 1) ** 2
    return vis.astype(np.float32)


def contact_occlusion(points: np.ndarray, caster: np.ndarray, *, sigma: float = 0.003,
                      strength: float = 0.5) -> np.ndarray:
    """f32[M] ambient-occlusion factor (1 = open) darkening scene points within a few sigma (m)
    of the caster: 1 - strength * exp(-(d / sigma)^2), d the distance to the nearest centre."""
    from scipy.spatial import cKDTree

    if len(points) == 0 or len(caster) == 0:
        return np.ones(len(points), np.float32)
    d, _ = cKDTree(caster).query(points, k=1, distance_upper_bound=6 * sigma)
    d = np.where(np.isfinite(d), d, np.inf)
    return (1.0 - strength * np.exp(-(d / sigma) ** 2)).astype(np.float32)


def apply_shadow(shading: np.ndarray, surround: np.ndarray, visibility: np.ndarray,
                 ao: np.ndarray, direct: np.ndarray) -> np.ndarray:
    """S_enhanced f32[H,W,3]: inside the surrounding region (weight `surround` 0..1) the shading
    loses the direct share `direct` f[H,W] (0..1) of its light where the bracelet blocks it
    (1 - visibility) and is multiplied by the contact occlusion `ao`; elsewhere unchanged."""
    f = (1.0 - direct * (1.0 - visibility)) * ao
    f = 1.0 - surround * (1.0 - f)
    return (shading * f[..., None]).astype(np.float32)


def recombine(albedo, shading, residual, frame_u8, background, *, gain=None) -> np.ndarray:
    """u8[H,W,3] sRGB frame: albedo * shading + gain * residual, back through gamma 1/2.2;
    background pixels (bool[H,W]) are the input's bytes exactly."""
    r = residual if gain is None else residual * gain[..., None]
    out = to_u8(to_srgb(albedo * shading + r))
    bg = background.astype(bool)
    out[bg] = frame_u8[bg]
    return out


def normals_from_depth(D: np.ndarray, K: np.ndarray, *, smooth: float = 1.0,
                       edge_ratio: float = 1.05, resolution: float = 0.5) -> np.ndarray:
    """f32[n,H,W,3] unit camera-frame normals facing the camera (0 = unknown) of z-depth maps
    f[n,H,W] (kornia.geometry.depth.depth_to_normals at `resolution`, after a Gaussian blur of
    `smooth` px; none across depth edges, where neighbouring depths differ by `edge_ratio`)."""
    import cv2
    import torch
    from kornia.geometry.depth import depth_to_normals

    D = np.asarray(D, np.float32)
    bad = ~np.isfinite(D) | (D <= 0)
    D = np.where(bad, 0.0, D)
    k = np.ones((2 * int(np.ceil(2 * smooth)) + 3,) * 2, np.uint8)
    for i in range(len(D)):  # depth edges (e.g. the arm against the far plane): no normal
        hi, lo = cv2.dilate(D[i], k), cv2.erode(D[i], k)
        bad[i] |= hi > edge_ratio * np.maximum(lo, 1e-6)
    if smooth > 0:
        D = np.stack([cv2.GaussianBlur(d, (0, 0), smooth) for d in D])
    K = np.asarray(K, np.float64)
    n_, H, W = D.shape
    f = resolution
    h, w = max(2, int(round(H * f))), max(2, int(round(W * f)))
    Ds = np.stack([cv2.resize(d, (w, h), interpolation=cv2.INTER_NEAREST) for d in D])
    sx, sy = w / W, h / H                       # K at the lower resolution (pixel centres)
    Ks = K.copy()
    Ks[0] *= sx
    Ks[1] *= sy
    Ks[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    Ks[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    Kt = torch.as_tensor(Ks, dtype=torch.float32)[None].expand(n_, 3, 3)
    with torch.no_grad():
        ns = depth_to_normals(torch.from_numpy(Ds)[:, None], Kt).permute(0, 2, 3, 1).numpy()
    n = np.stack([cv2.resize(x, (W, H), interpolation=cv2.INTER_LINEAR) for x in ns])
    n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-9)
    flip = n[..., 2] > 0                      # face the camera (z toward it is negative)
    n[flip] *= -1
    n[bad] = 0
    return n.astype(np.float32)


def region_masks(M: np.ndarray, expand: float, margin: float) -> tuple[np.ndarray, np.ndarray]:
    """(M_bg u8[H,W], M_surr f[H,W]) of a bracelet mask M f[H,W] (paper Sec. 3.2.1): the
    background outside the box of M > 0.01 scaled by `expand` about its centre plus `margin`
    px, and the surround between it and M."""
    H, W = M.shape
    bg = np.ones((H, W), np.uint8)
    ys, xs = np.nonzero(M > 0.01)
    if len(xs):
        cx, cy = (xs.min() + xs.max()) / 2, (ys.min() + ys.max()) / 2
        hw = (xs.max() - xs.min() + 1) / 2 * expand + margin
        hh = (ys.max() - ys.min() + 1) / 2 * expand + margin
        x0, x1 = int(max(0, np.floor(cx - hw))), int(min(W, np.ceil(cx + hw) + 1))
        y0, y1 = int(max(0, np.floor(cy - hh))), int(min(H, np.ceil(cy + hh) + 1))
        bg[y0:y1, x0:x1] = 0
    return bg, np.clip(1.0 - bg - M, 0.0, 1.0)
