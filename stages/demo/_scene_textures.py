"""Demo scene textures, generated once per seed (``numpy.random.default_rng``, seed >= 0).

* ``_forearm_texture(seed)``: f32[nv+4, nu+4, 6] cylindrical map of the forearm (cols = angle
  atan2(y, x) from -pi, 0.35 mm of arc at r = 3.4 cm; rows = arm-local z from -0.41 m, 0.35 mm).
* ``_hand_texture(seed)``: f32[N+4, N+4, 6] periodic hand skin (texel 0.3 mm), mapped triplanar.
* ``_table_texture(seed, *_table_bounds(p))``: 3 mip levels f32[h,w,6] of wooden planks in
  table texture coordinates (``_table_uv``: world (X, Y) m on the table plane, rotated).
Channels: linear albedo RGB, oiliness (skin) / gloss (wood), height slopes d/dcol, d/drow
(m per m).  ``_sample(tex, x, y)``: bilinear sampling at texel coordinates (col, row).
cv2 is imported inside functions.
"""
from __future__ import annotations

import functools
import math

import numpy as np

from stages.demo._scene_geometry import (
    _nominal_camera,
    _smooth,
    _srgb_to_lin,
    intrinsics,
)

_SKIN_SRGB = ((236, 192, 165), (226, 174, 142), (204, 146, 110),
              (176, 118, 84), (132, 88, 62), (96, 64, 46))
_WOOD_SRGB = (((196, 150, 102), (146, 100, 60)),    # oak (early, late wood)
              ((140, 96, 64), (84, 54, 34)),        # walnut
              ((182, 118, 76), (128, 74, 44)))      # cherry


def _fnoise(rng, shape, texel, lam_lo, lam_hi, stretch=(1.0, 1.0)):
    """f32[shape] periodic zero-mean unit-std noise with wavelengths ~[lam_lo, lam_hi] m;
    stretch (row, col) = how many times longer features are along rows / cols."""
    fy = np.fft.fftfreq(shape[0], texel)[:, None] * stretch[0]
    fx = np.fft.rfftfreq(shape[1], texel)[None, :] * stretch[1]
    f2 = fy * fy + fx * fx
    n = np.fft.irfft2(np.fft.rfft2(rng.standard_normal(shape)) * np.exp(-f2 * lam_lo ** 2)
                      * (1.0 - np.exp(-f2 * lam_hi ** 2)), s=shape)
    return ((n - n.mean()) / (n.std() + 1e-12)).astype(np.float32)


def _blur(img, sr, sc):
    """Periodic Gaussian blur (std sr rows, sc cols, texels) of f32[h,w] via FFT."""
    fy, fx = np.fft.fftfreq(img.shape[0])[:, None], np.fft.rfftfreq(img.shape[1])[None, :]
    g = np.exp(-2.0 * math.pi ** 2 * ((fy * sr) ** 2 + (fx * sc) ** 2))
    return np.fft.irfft2(np.fft.rfft2(img) * g, s=img.shape).astype(np.float32)


def _splat(rng, shape, n, w, sr, sc=None, rows=None, cols=None):
    """f32[shape] n periodic Gaussian blobs (peak ~w, std sr x sc texels) at random or given
    (rows, cols)."""
    rows = rng.integers(0, shape[0], n) if rows is None else rows
    cols = rng.integers(0, shape[1], n) if cols is None else cols
    idx = (rows.astype(np.int64) % shape[0]) * shape[1] + cols.astype(np.int64) % shape[1]
    img = np.bincount(idx, weights=w, minlength=shape[0] * shape[1]).reshape(shape)
    sc = sr if sc is None else sc
    return _blur(img.astype(np.float32), sr, sc) * (2.0 * math.pi * sr * sc)


def _strokes(shape, polys, width, alphas, pad=24):
    """f32[shape] coverage (0..1) of anti-aliased polylines (list of f64[k,2] (col,row) texels),
    drawn at 2x and area-downsampled; periodic in columns."""
    import cv2
    H, W = shape
    canvas = np.zeros((2 * H, 2 * (W + 2 * pad)), np.float32)
    alphas = [round(float(a), 1) for a in alphas]
    for al in sorted(set(alphas)):
        layer = np.zeros(canvas.shape, np.uint8)
        pls = [np.round((pl + [pad, 0]) * 32).astype(np.int32)
               for pl, a in zip(polys, alphas) if a == al]
        cv2.polylines(layer, pls, False, 255, width, cv2.LINE_AA, shift=4)
        canvas = np.maximum(canvas, layer.astype(np.float32) * (al / 255.0))
    ext = cv2.resize(canvas, (W + 2 * pad, H), interpolation=cv2.INTER_AREA)
    out = ext[:, pad:W + pad].copy()
    out[:, :pad] = np.maximum(out[:, :pad], ext[:, W + pad:])
    out[:, -pad:] = np.maximum(out[:, -pad:], ext[:, :pad])
    return out


def _walks(rng, c0, r0, steps, step, ang0, curl_sd):
    """Random-walk polylines (list of f64[steps+1,2] (col,row) texels) from (c0, r0)."""
    a = ang0[:, None] + np.cumsum(rng.normal(0.0, curl_sd, (len(c0), steps)), 1)
    pts = np.cumsum(np.stack([np.cos(a), np.sin(a)], -1) * np.asarray(step)[:, None, None], 1)
    return list(np.concatenate([np.zeros((len(c0), 1, 2)), pts], 1) + np.stack([c0, r0], 1)[:, None])


def _pack(alb, oil, height, texel, pad=2, wrap_rows=True):
    """f32[h+2p, w+2p, 6] texture: linear albedo RGB, oiliness, height slopes d/dcol, d/drow."""
    gc = (np.roll(height, -1, 1) - np.roll(height, 1, 1)) / (2 * texel)
    gr = (np.roll(height, -1, 0) - np.roll(height, 1, 0)) / (2 * texel)
    t = np.concatenate([alb, oil[..., None], gc[..., None], gr[..., None]], -1).astype(np.float32)
    t = np.concatenate([t[:, -pad:], t, t[:, :pad]], 1)
    return np.pad(t, ((pad, pad), (0, 0), (0, 0)), mode="wrap" if wrap_rows else "edge")


def _skin(seed, key, sh, tx, dors, tint=(1.0, 1.0, 1.0), extra_mel=0.0, extra_lum=0.0,
          moles=(2, 6)):
    """Skin texture ingredients on a texel grid (tx m): returns (rng, tone f64[3], albedo
    f32[h,w,3], oiliness, height m).  Mottling, blotches, pores, micro-relief network,
    freckles (denser where dors ~ 1) and moles; the tone is drawn from the seed only."""
    tone = _srgb_to_lin(_SKIN_SRGB[int(np.random.default_rng([seed, 303]).integers(6))])
    rng = np.random.default_rng([seed, key])
    mott, mott2 = _fnoise(rng, sh, tx, 0.012, 0.05), _fnoise(rng, sh, tx, 0.01, 0.04)
    blot, fine = _fnoise(rng, sh, tx, 0.0018, 0.007), _fnoise(rng, sh, tx, 0.0005, 0.0016)
    a = _fnoise(rng, sh, tx, 0.0007, 0.0022, (1.0, 2.0))
    b = _fnoise(rng, sh, tx, 0.0007, 0.0022, (2.0, 1.0))
    cells = np.exp(-(a / 0.22) ** 2) + np.exp(-(b / 0.22) ** 2)
    n_p = int(sh[0] * sh[1] * tx * tx * 2.5e5)                        # ~25 pores / cm^2
    pores = _splat(rng, sh, n_p, rng.uniform(0.4, 1.0, n_p), 0.8)
    n_f = int(rng.uniform(0.3, 1.5) * sh[0] * sh[1] * tx * tx * 1e4 * (0.3 + dors.mean()))
    rr, cc = rng.integers(0, sh[0], n_f), rng.integers(0, sh[1], n_f)
    keep = rng.random(n_f) < 0.15 + 0.85 * np.broadcast_to(dors, (1, sh[1]))[0, cc]
    rr, cc = rr[keep], cc[keep]
    fr = sum(_splat(rng, sh, 0, rng.uniform(0.05, 0.3, rr[k::3].size), sg, rows=rr[k::3],
                    cols=cc[k::3]) for k, sg in enumerate((1.3, 2.2, 3.4)))
    n_m = int(rng.integers(*moles))
    mel = (0.06 * mott + 0.035 * blot + fr + _splat(rng, sh, n_m, rng.uniform(0.8, 1.5, n_m), 4.0)
           - 0.03 * cells + extra_mel)
    red = 0.05 * mott2 + 0.03 * blot
    lum = 0.035 * fine - 0.07 * pores - 0.03 * cells + extra_lum
    alb = tone * np.asarray(tint) * np.exp(-mel[..., None] * np.array([0.75, 1.15, 1.6]))
    alb = alb * (1.0 + red[..., None] * np.array([0.6, -0.25, -0.3])) * (1.0 + lum[..., None])
    oil = np.clip(0.8 + 0.3 * _fnoise(rng, sh, tx, 0.004, 0.02), 0.2, 1.3)
    return rng, tone, alb.astype(np.float32), oil, 2e-5 * (0.5 * fine - pores - 0.4 * cells)


_SK_TX, _SK_RREF, _SK_Z0, _SK_Z1 = 0.00035, 0.034, -0.41, 0.03
_HD_TX, _HD_N = 0.0003, 560


@functools.lru_cache(maxsize=2)
def _forearm_texture(seed: int) -> np.ndarray:
    """f32[nv+4, nu+4, 6] forearm texture in cylindrical coords: cols = angle atan2(y, x) from
    -pi (0.35 mm of arc at r = 3.4 cm), rows = arm-local z from -0.41 m (0.35 mm).  Adds veins,
    dark forearm hair on the back of the arm (fading out at the wrist) and wrist creases."""
    tx = _SK_TX
    nu, nv = int(round(2 * math.pi * _SK_RREF / tx)), int(round((_SK_Z1 - _SK_Z0) / tx))
    th = (np.arange(nu) + 0.5) / nu * 2 * math.pi - math.pi
    dors = np.clip(-np.sin(th), 0, 1)[None, :] ** 0.7              # 1 on the back of the arm
    z = _SK_Z0 + (np.arange(nv)[:, None] + 0.5) * tx
    rng = np.random.default_rng([seed, 304])
    n = int(rng.integers(4, 8))                                     # veins along the axis
    c0 = np.where(rng.random(n) < 0.6, 0.75, 0.25) * nu + rng.normal(0, 0.06 * nu, n)
    veins = _strokes((nv, nu), _walks(rng, c0, np.full(n, nv - 1.0), 60, np.full(n, 9.0),
                                      -math.pi / 2 + rng.normal(0, 0.15, n), 0.06),
                     5, rng.uniform(0.5, 1.0, n))
    veins = _blur(veins, 4.0, 4.0) * _smooth(z, -0.27, -0.05)
    n = int(rng.uniform(4000, 9000))                                # hair, flowing to the wrist
    hc = rng.integers(0, nu, n)
    hc = hc[rng.random(n) < dors[0, hc] ** 1.5].astype(float)
    hairs = _walks(rng, hc, rng.uniform(0, nv * 0.93, hc.size), 3,
                   rng.uniform(2.5, 6.5, hc.size), math.pi / 2 + rng.normal(0.25, 0.35, hc.size), 0.15)
    hair = _strokes((nv, nu), hairs, 1, rng.choice([0.25, 0.4, 0.55], hc.size))
    hair *= 1.0 - _smooth(z, -0.03, 0.01)
    cr = [np.stack([np.linspace(0.55 * nu, 0.95 * nu, 40),
                    (zc - _SK_Z0) / tx + rng.normal(0, 0.3, 40).cumsum()], 1) for zc in (0.004, 0.01)]
    crease = _strokes((nv, nu), cr, 2, np.array([0.8, 0.6]))
    rng, tone, alb, oil, height = _skin(seed, 305, (nv, nu), tx, dors, extra_lum=-0.25 * crease,
                                        extra_mel=-0.12 * np.clip(np.sin(th), 0, 1)[None, :])
    alb *= 1.0 - veins[..., None] * np.array([0.16, 0.08, -0.02], np.float32)
    hair_col = (tone * np.array([0.10, 0.08, 0.07]) * rng.uniform(0.6, 1.4)).astype(np.float32)
    alb = alb * (1 - hair[..., None]) + hair[..., None] * hair_col
    height += -6e-5 * crease + 4e-5 * veins + 2e-4 * _fnoise(rng, (nv, nu), tx, 0.05, 0.15)
    return _pack(alb, oil * (1 - 0.6 * hair), height, tx, wrap_rows=False)


@functools.lru_cache(maxsize=2)
def _hand_texture(seed: int) -> np.ndarray:
    """f32[N+4, N+4, 6] periodic hand skin texture (texel 0.3 mm) for triplanar mapping."""
    _, _, alb, oil, height = _skin(seed, 313, (_HD_N, _HD_N), _HD_TX, np.full((1, 1), 0.6),
                                   tint=(1.01, 0.985, 0.98), extra_mel=-0.01, moles=(0, 1))
    return _pack(alb, oil, height, _HD_TX)


_TB_TX, _TB_ANG = 0.0008, math.radians(-18.0)


def _table_uv(X, Y):
    """Table texture coordinates (m): world (X, Y) rotated so the planks run at an angle."""
    c, s = math.cos(_TB_ANG), math.sin(_TB_ANG)
    return c * X - s * Y, s * X + c * Y


def _table_bounds(p):
    """(x0, y0, nx, ny, texel): region of table texture coords seen by the nominal camera."""
    R, C = _nominal_camera()
    K = intrinsics(p)
    pts = []
    for u, v in ((0, 0), (p.width - 1, 0), (0, p.height - 1), (p.width - 1, p.height - 1)):
        d = R.T @ np.linalg.solve(K, [u, v, 1.0])
        t = -C[2] / d[2] if d[2] < -1e-3 else 3.0
        pts.append(C[:2] + min(t, 3.0 / np.linalg.norm(d)) * d[:2])
    a, b = _table_uv(*np.array(pts).T)
    x0, x1, y0, y1 = a.min() - 0.08, a.max() + 0.08, b.min() - 0.08, b.max() + 0.08
    tx = max(_TB_TX, (x1 - x0) / 2600, (y1 - y0) / 2600)
    return round(x0, 3), round(y0, 3), int((x1 - x0) / tx), int((y1 - y0) / tx), tx


@functools.lru_cache(maxsize=2)
def _table_texture(seed, x0, y0, nx, ny, tx):
    """list of 3 mip levels f32[h,w,6] (albedo, gloss, height slopes): wooden planks with
    growth rings (flat- and quarter-sawn), fibres, pores, plank seams and butt joints."""
    import cv2
    rng = np.random.default_rng([seed, 404])
    early, late = (_srgb_to_lin(c) for c in _WOOD_SRGB[int(rng.integers(len(_WOOD_SRGB)))])
    sh = (ny, nx)
    X = x0 + (np.arange(nx) + 0.5)[None, :] * tx
    Y = y0 + (np.arange(ny) + 0.5)[:, None] * tx
    wp, yoff = rng.uniform(0.11, 0.16), rng.uniform(0, 0.16)
    j = np.floor((Y - yoff) / wp).astype(int)
    nb = j.max() - j.min() + 1
    joint = rng.uniform(X.min(), X.max() + 0.4, nb)[j - j.min()]     # butt joint x per plank
    board = 2 * (j - j.min()) + (X > joint)
    sp, cv, xc, off, tilt = (rng.uniform(0.002, 0.005, 2 * nb)[board],
                             (rng.uniform(0.03, 0.3, 2 * nb) * (rng.random(2 * nb) < 0.7))[board],
                             rng.uniform(X.min(), X.max(), 2 * nb)[board],
                             rng.uniform(0, 1, 2 * nb)[board], rng.normal(0, 0.01, 2 * nb)[board])
    tint = rng.uniform(0.85, 1.12, (2 * nb, 1)) * rng.uniform(0.95, 1.05, (2 * nb, 3))
    yl = Y - (yoff + j * wp)
    g = (yl + tilt * X + cv * (X - xc) ** 2 + 0.005 * _fnoise(rng, sh, tx, 0.06, 0.3, (1, 4))
         + 0.0005 * _fnoise(rng, sh, tx, 0.006, 0.025, (1, 6)))
    r = np.mod(g / sp + off, 1.0)
    lw = np.exp(-((r - 0.78) / 0.08) ** 2) + 0.5 * _smooth(r, 0.55, 0.8) * (1 - _smooth(r, 0.8, 1))
    fib = _fnoise(rng, sh, tx, 0.0009, 0.004, (1, 14))
    n_p = int(nx * ny * tx * tx * 3e4)
    pores = _splat(rng, sh, n_p, rng.uniform(0.3, 1.0, n_p), 0.7, 2.5)
    seam = np.maximum(np.exp(-(np.minimum(yl, wp - yl) / 0.0007) ** 2),
                      np.exp(-((X - joint) / 0.0007) ** 2))
    a = np.clip(0.7 * lw + 0.1 * _fnoise(rng, sh, tx, 0.01, 0.05, (1, 5)), 0, 1)[..., None]
    alb = (early * (1 - a) + late * a) * tint[board]
    alb *= ((1 + 0.07 * fib - 0.3 * pores) * (1 - 0.75 * seam))[..., None]
    gloss = np.clip(0.85 + 0.2 * _fnoise(rng, sh, tx, 0.01, 0.06) - 0.5 * pores - seam, 0, 1.2)
    lev = [_pack(alb.astype(np.float32), gloss, -4e-4 * seam - 3e-5 * pores + 1e-5 * fib, tx, 0)]
    for _ in range(2):
        lev.append(cv2.resize(lev[-1], None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA))
    return lev


def _sample(tex, x, y):
    """Bilinear-sample f32[h,w,C] tex at texel coords x = col, y = row (f64[...]) -> f32[...,C]."""
    import cv2
    shp, n, C = x.shape, x.size, tex.shape[2]
    if n == 0:
        return np.zeros(shp + (C,), np.float32)
    rows = -(-n // 1024)
    mx, my = np.zeros(rows * 1024, np.float32), np.zeros(rows * 1024, np.float32)
    mx[:n], my[:n] = x.ravel(), y.ravel()
    out = cv2.remap(tex, mx.reshape(rows, 1024), my.reshape(rows, 1024), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(-1, C)[:n].reshape(shp + (C,))
