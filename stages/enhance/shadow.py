"""The `shadow` stage (paper Sec. 3.2.1, physical default): the bracelet's shadow on the skin.

A shadow map of the bracelet's Gaussians toward the light fitted by relight (the dominant
direction of the SH irradiance) plus contact occlusion near the band, applied as a darkening
of the shading S in M_surr only (never in M_bg). Output: the enhanced shading S (linear RGB)
and the shadow's visibility factor (1 = unshadowed).

The skin the band rests on is taken from the forearm proxy (the cylinder `place` fitted, at
the frame's pose) wherever a pixel's ray meets it, at the silhouette of a slightly wider arm
where the ray only grazes it and the landmark stage's arm mask says arm (`graze`), and from
the aligned depth elsewhere: on real footage the estimated depth lies centimetres off the
band, so a contact shadow read from it alone never shows. The contact occlusion falls off as
the view factor of a wall of the band's height (`contact_height`): like (h / d)^2, as
occlusion does, so skin one or two band heights away still loses some sky (a Gaussian falloff
left the skin a low-resolution clip shows next to the band untouched). Its strength follows
the scene: the darkening of the arm's own shading from its lit to its shaded side (1 - p10 /
p90 of the shading's luminance on the proxy's pixels), clipped to [contact_min, contact_max];
an evenly lit arm gets a soft contact shadow, a contrasty one a deeper one. The contact
occlusion takes away only ambient light, the shadow map only direct light (the shares from the
fitted SH irradiance).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from pydantic import Field

from dag import StageConfig, stage

if TYPE_CHECKING:
    import numpy as np


# ----------------------------------------------------------------------------- shadows
def _light_basis(l: np.ndarray):
    import numpy as np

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
    import numpy as np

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


def contact_occlusion(points: np.ndarray, caster: np.ndarray, *, height: float = 0.008,
                      strength: float = 0.5) -> np.ndarray:
    """f32[M] ambient-occlusion factor (1 = open) of scene points near the caster:
    1 - strength * w(d), d the distance (m) to the nearest caster centre.

    w is the view factor of a wall of `height` h at distance d, the share of a point's sky a
    band standing h above the skin hides, 1 - d / sqrt(d^2 + h^2) (1 at contact, 0.29 at d = h,
    0.11 at 2 h), with its value at the search reach REACH * h subtracted and renormalised so
    that it ends at 0 there without a step. It falls off like (h / d)^2 / 2, as occlusion
    does, not like a Gaussian: skin a band-height or two away still loses some sky. Points
    outside the caster's box grown by the reach are not searched at all."""
    import numpy as np
    from scipy.spatial import cKDTree

    out = np.ones(len(points), np.float32)
    if len(points) == 0 or len(caster) == 0:
        return out
    reach = REACH * height
    p = np.asarray(points, np.float64)
    lo, hi = caster.min(axis=0) - reach, caster.max(axis=0) + reach
    near = np.flatnonzero(np.all((p >= lo) & (p <= hi), axis=1))
    if len(near):
        # a sliding-midpoint tree (not the median-balanced default): the same nearest
        # distances, ~3x faster to query for skin points a centimetre off a dense band
        tree = cKDTree(caster, balanced_tree=False, compact_nodes=False)
        d, _ = tree.query(p[near], k=1, distance_upper_bound=reach)
        out[near] = 1.0 - strength * wall_falloff(np.where(np.isfinite(d), d, reach), height)
    return out


def wall_falloff(d: np.ndarray, height: float) -> np.ndarray:
    """contact_occlusion's w(d) in [0, 1] (see there)."""
    import numpy as np

    def g(x):
        return 1.0 - x / np.sqrt(x * x + height * height)
    end = g(REACH * height)
    return np.clip((g(np.asarray(d, np.float64)) - end) / (1.0 - end), 0.0, 1.0)


REACH = 5.0   # contact_occlusion searches this many heights (w(2 h) 0.09, w(4 h) 0.01)


def apply_shadow(shading: np.ndarray, surround: np.ndarray, visibility: np.ndarray,
                 ao: np.ndarray, direct: np.ndarray) -> np.ndarray:
    """S_enhanced f32[H,W,3]: inside the surrounding region (weight `surround` 0..1) the direct
    share `direct` f[H,W] (0..1) of the light is kept where the bracelet does not block it
    (visibility) and the ambient rest where the band does not occlude it (the contact
    occlusion `ao`); elsewhere unchanged."""
    import numpy as np

    return (shading * shadow_factor(surround, visibility, ao, direct)[..., None]).astype(
        np.float32)


def shadow_factor(surround, visibility, ao, direct):
    """The factor apply_shadow multiplies the shading by (any matching shapes, e.g. a frame's
    pixels): 1 - surround * (1 - (direct * visibility + (1 - direct) * ao))."""
    f = direct * visibility + (1.0 - direct) * ao
    return 1.0 - surround * (1.0 - f)


def box_fade(ys, xs, box, shape, px: int) -> np.ndarray:
    """f32[P] weight 0..1 of box pixels (ys, xs relative to the box (rows, cols) slices): a
    smoothstep from 0 on the box's sides to 1 `px` pixels in; sides on the frame's border do
    not fade (the shadow goes on past the frame). px 0: all 1."""
    import numpy as np

    if px <= 0:
        return np.ones(len(ys), np.float32)
    (r, c), (H, W) = box, shape
    d = np.full(len(ys), np.inf)
    for on, dist in ((r.start > 0, ys), (r.stop < H, r.stop - r.start - 1 - ys),
                     (c.start > 0, xs), (c.stop < W, c.stop - c.start - 1 - xs)):
        if on:
            d = np.minimum(d, dist)
    x = np.clip((d + 0.5) / px, 0.0, 1.0)
    return (x * x * (3.0 - 2.0 * x)).astype(np.float32)


SHADOW_OUT = {"shading": "f16[T,H,W,3] linear S_enhanced",
              "visibility": "f16[T,H,W] mask: light reaching the scene past the bracelet"}


# ----------------------------------------------------------------------------- shadow
class ShadowCfg(StageConfig):
    cell: float = Field(5e-4, gt=0, description="shadow-map cell, m")
    bias: float = Field(1e-3, ge=0, description="shadow-map depth bias, m")
    soft: int = Field(2, ge=0, le=8, description="PCF radius, cells")
    contact_height: float = Field(0.008, gt=0, description="the band's height over the skin "
                                  "that sets how far the contact shadow reaches, m")
    contact_min: float = Field(0.15, ge=0, le=1, description="least contact-shadow strength "
                               "(share of the light lost where skin touches the band)")
    contact_max: float = Field(0.3, ge=0, le=1, description="most contact-shadow strength")
    max_direct: float = Field(0.9, ge=0, le=1, description="most of the light a shadow removes")
    proxy: bool = Field(True, description="the skin under the band from the forearm proxy where "
                                          "rays meet it (else the aligned depth only)")
    edge_fade: int = Field(8, ge=0, description="px over which the shadow fades out toward the "
                           "edge of M_surr's box (inside the frame), so it never ends in a step")
    graze: float = Field(0.3, ge=0, le=1, description="rays that miss the proxy but pass within "
                         "(1 + graze) radii of its axis take the skin at its silhouette")


def contact_strength(shading_luma: np.ndarray, lo: float, hi: float) -> float:
    """The contact shadow's strength from the scene's own shading contrast: 1 - p10 / p90 of
    the shading luminance f[M] over the arm, clipped to [lo, hi] (lo with too few pixels)."""
    import numpy as np

    v = np.asarray(shading_luma, np.float64)
    v = v[np.isfinite(v)]
    if v.size < 16:
        return float(lo)
    p10, p90 = np.percentile(v, [10, 90])
    c = 1.0 - p10 / p90 if p90 > 1e-9 else 0.0
    return float(np.clip(c, lo, hi))


@stage("shadow", impl="physical", config=ShadowCfg, kind="per_frame", window=0,
       outputs=SHADOW_OUT,
       inputs={"relight": "relight", "regions": "regions", "depth": "depth",
               "normals": "normals", "occlude": "occlude", "pose": "pose", "splat": "splat",
               "place": "place", "camera": "camera", "landmarks": "landmarks"},
       reads={"pose": ("poses",)}, dims_from="camera", delta={"shading": "relight.shading"},
       default=True, version=3)
def shadow_physical(relight, regions, depth, normals, occlude, pose, splat, place, camera,
                    landmarks, *,
                    cfg: ShadowCfg, t: slice) -> dict:
    """A shadow map of the bracelet toward the fitted light, plus contact occlusion; only the
    surrounding region is darkened."""
    import numpy as np

    from stages.common.camera import unproject
    from stages.common.colour import LUMA64
    from stages.common.frames import _f16, work_box
    from stages.common.proxy import cylinder_grazes, cylinder_hits
    from stages.enhance.relight import eval_sh
    from stages.splat.gaussians import from_view

    K = np.asarray(camera["K"][:], np.float64)
    g = from_view(splat)
    sc = float(place.attrs.get("scale", 1.0))
    keep = 1.0 / (1.0 + np.exp(-g.opacity_logit)) > 0.3
    means = g.means[keep].astype(np.float64) * sc
    radii = 2.0 * np.exp(g.log_scales[keep].astype(np.float64)).max(1) * sc
    # whole chunks read once as stored (f16); each frame converted only in the box outside
    # M_bg (M_surr is 0 beyond it), and only the surround's pixels are written
    S = np.asarray(relight["shading"][t])
    SH = np.asarray(relight["sh"][t], np.float64)
    L = np.asarray(relight["light_dir"][t], np.float64)
    SURR = np.asarray(regions["surround"][t])
    BG = np.asarray(regions["background"][t]).astype(bool)
    D = np.asarray(depth["depth"][t])
    N = np.asarray(normals["normals"][t])
    scale = np.asarray(occlude["scale"][t], np.float64)
    poses = pose["poses"][t]
    n, H, W = SURR.shape
    px = place.attrs.get("proxy") if cfg.proxy else None
    ARM = np.asarray(landmarks["mask"][t]) if px is not None and cfg.graze > 0 else None
    if ARM is not None and (ARM.shape != SURR.shape or not ARM.any()):
        ARM = None                               # no arm seen (e.g. landmarks: none)
    out, vis = _f16(S), np.ones((n, H, W), np.float16)
    for i in range(n):
        b = work_box(BG[i], 0)
        if b is None or not np.isfinite(L[i]).all():
            continue
        surr, d_i = np.asarray(SURR[i][b], np.float32), np.asarray(D[i][b], np.float32)
        region = (surr > 0) & np.isfinite(d_i) & (d_i > 0)
        if not region.any():
            continue
        P = poses[i]
        if px is not None:      # the band's own skin: the proxy, where the ray meets it
            ys, xs = np.nonzero((surr > 0) & np.isfinite(d_i))
            pix = np.stack([xs + b[1].start, ys + b[0].start], 1).astype(np.float64)
            cyl = (K, P, float(px["radius"]), tuple(px["z_range"]))
            zp = cylinder_hits(*cyl, pix)
            hit = np.isfinite(zp) & (zp > 0)
            if ARM is not None and not hit.all():    # and at its silhouette, where rays graze it
                # ... only where the landmark stage saw the arm: past the proxy's outline a
                # pixel is either a wider arm or the scene behind it, and only the arm mask
                # tells them apart (no mask, e.g. the synthetic demo: no silhouette skin)
                miss = np.flatnonzero(~np.isfinite(zp) & (ARM[i][b][ys, xs] > 0))
                zp[miss] = cylinder_grazes(*cyl, pix[miss], grow=cfg.graze)
            on = np.isfinite(zp) & (zp > 0)
            keep_px = on | (d_i[ys, xs] > 0)
            ys, xs, pix, zp, on, hit = (a[keep_px] for a in (ys, xs, pix, zp, on, hit))
        else:
            ys, xs = np.nonzero(region)
            pix = np.stack([xs + b[1].start, ys + b[0].start], 1).astype(np.float64)
            zp, on = np.full(len(xs), np.nan), np.zeros(len(xs), bool)
            hit = on
        if not len(xs):
            continue
        s_t = scale[i] if np.isfinite(scale[i]) else 1.0
        z = np.where(on, zp, s_t * d_i[ys, xs].astype(np.float64))
        pts = unproject(K, pix, z)
        caster = means @ P[:3, :3].T + P[:3, 3]
        v = shadow_visibility(pts, caster, radii, L[i], cell=cfg.cell, bias=cfg.bias,
                              soft=cfg.soft)
        s_px = np.asarray(S[i][b][ys, xs], np.float32)
        arm = hit if hit.sum() >= 16 else np.ones(len(xs), bool)
        k = contact_strength(s_px[arm].astype(np.float64) @ LUMA64,
                             cfg.contact_min, cfg.contact_max)
        ao = contact_occlusion(pts, caster, height=cfg.contact_height, strength=k)
        nrm = np.asarray(N[i][b][ys, xs], np.float32).astype(np.float64)
        nn = np.linalg.norm(nrm, axis=1, keepdims=True)
        nrm = np.where(nn > 0.5, nrm / np.maximum(nn, 1e-9), -L[i][None])
        e = np.maximum(eval_sh(SH[i], nrm) @ LUMA64, 1e-6)
        e_amb = max(float((eval_sh(SH[i], -L[i][None]) @ LUMA64)[0]), 0.0)
        direct = np.clip(1.0 - e_amb / e, 0.0, cfg.max_direct)
        # only the surround's pixels change (apply_shadow's factor is 1 elsewhere)
        fade = box_fade(ys, xs, b, (H, W), cfg.edge_fade)
        s_px *= shadow_factor(surr[ys, xs] * fade, v, ao, direct)[:, None]
        out[i][b][ys, xs] = _f16(s_px)
        vis[i][b][ys, xs] = _f16(v)
    return {"shading": out, "visibility": vis}

