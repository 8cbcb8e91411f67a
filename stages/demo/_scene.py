"""Built-in demo scene: an analytically ray-cast forearm + hand over a wooden table.

Every pixel centre is ray-cast exactly (ray-cone, ray-ellipsoid, ray-round-cone, ray-plane), so
depth / normals / skin mask / poses are exact ground truth.  Colour is shaded in linear RGB
(hemispherical ambient + one soft directional light with analytic soft shadows, wrap-lit skin
with a faint specular sheen, varnished wood), anti-aliased with s x s subsamples at depth
edges, encoded with the exact sRGB transfer function (IEC 61966-2-1), plus mild sensor noise.

Frames and units (metres; radians inside, degrees only in names ending ``_deg``)
* World / table frame: table plane ``z = 0``, ``+z`` up.
* Camera: OpenCV (x right, y down, z forward).  Pixel ``[i, j]`` (row, col) is centred on image
  coordinate ``(u, v) = (j, i)``; principal point ``((W-1)/2, (H-1)/2)``; ``fx = fy``.
* Arm-local: origin on the arm axis at the wrist centre, ``+z`` along the axis from the elbow
  toward the hand, ``-y`` = back of the hand (dorsal), ``+x`` = thumb side.  The forearm is the
  truncated cone ``x^2 + y^2 = arm_radius_at(z)^2``, ``z in [-0.40, 0]``.
* Bracelet-local: axis ``+z``, centred; ``bracelet_pose = arm_pose @ bracelet_offset()``.
* Poses are 4x4 object-to-camera matrices; depth is z-depth (not ray length).
Textures are generated once per seed (``numpy.random.default_rng``, seed >= 0) and attached
to the arm (cylindrical map on the forearm, triplanar on the hand) and to the table plane.
Motion (roll +-35 deg about the axis, small rigid bend, translation, camera shake) spans the
whole clip (phase t / (frames-1)); ``fps`` is metadata only.  Only the table receives cast
shadows (the arm has attached shading and crease occlusion but no self cast shadows).
Only stdlib / numpy / dataclasses at module top; cv2 is imported inside functions.

The scene is split in three modules: ``_scene_geometry`` (parameters, constants, primitives,
camera, motion, light), ``_scene_textures`` (procedural skin and wood textures) and this one
(per-clip and per-frame data, ray tracing, shading, anti-aliasing, encoding and ``render``),
which re-exports what the others use from the first two.
"""
from __future__ import annotations

import functools
import math
import os
import threading

import numpy as np

from stages.common.colour import linear_to_srgb
from stages.demo._scene_geometry import (  # noqa: F401
    _AMB_GROUND,
    _AMB_SKY,
    _BRACELET_Z,
    _L_ANG,
    _L_COLOR,
    _L_DIR_W,
    _L_INT,
    _LUM,
    _PALM,
    _WRAP,
    SceneParams,
    _arm_world,
    _camera_poses,
    _dot,
    _hit,
    _norm3,
    _normal,
    _prims,
    _pw,
    _sdist,
    _smooth,
    _srgb_to_lin,
    _table_ao,
    _vis,
    _xf,
    arm_poses,
    arm_radius_at,
    bracelet_offset,
    bracelet_poses,
    intrinsics,
    light,
    wrist_radius,
)
from stages.demo._scene_textures import (
    _HD_N,
    _HD_TX,
    _SK_TX,
    _SK_Z0,
    _TB_ANG,
    _forearm_texture,
    _hand_texture,
    _sample,
    _table_bounds,
    _table_texture,
    _table_uv,
)

_NOISE_DN = 0.9                                # sensor noise std in 8-bit sRGB units
_WALL_Y = 1.5                                  # far wall y = 1.5 m (if a ray misses the table)
_THREADS = min(2, os.cpu_count() or 1)         # frames rendered concurrently


# ----------------------------------------------------------------------------- rendering
class _Clip:
    """Per-params cached data: K, camera ray grids rx, ry (f64[H,W], = x/z, y/z), a 1/4-res
    grid for table AO, poses, textures, vignetting, sRGB LUT and a seeded sensor-noise bank."""

    def __init__(self, p: SceneParams):
        self.p, self.K = p, intrinsics(p)
        self.f, cx, cy = self.K[0, 0], self.K[0, 2], self.K[1, 2]
        jj, ii = np.meshgrid(np.arange(p.width, dtype=float), np.arange(p.height, dtype=float))
        self.rx, self.ry = (jj - cx) / self.f, (ii - cy) / self.f
        jl, il = np.meshgrid(np.arange(-(-p.width // 4)) * 4 + 1.5, np.arange(-(-p.height // 4)) * 4 + 1.5)
        self.rx_lo, self.ry_lo = (jl - cx) / self.f, (il - cy) / self.f
        self.cam, self.arm_w = _camera_poses(p.frames, p.seed), _arm_world(p.frames, p.seed)
        self.tex_fa, self.tex_hd = _forearm_texture(p.seed), _hand_texture(p.seed)
        self.tb = _table_bounds(p)
        self.tex_tb = _table_texture(p.seed, *self.tb)
        self.vig = (1.0 - 0.22 * ((jj - cx) ** 2 + (ii - cy) ** 2) / (cx * cx + cy * cy)).astype(np.float32)
        P = _prims()       # primitive pairs without crease occlusion (smoothly joined / same finger)
        self.excl = np.array([[i == j or {i, j} in ({0, 1}, {1, 2}, {2, 3})
                               or a.finger >= 0 and a.finger == b.finger for j, b in enumerate(P)]
                              for i, a in enumerate(P)])
        x = np.arange(65536) / 65535.0
        self.lut = (255.0 * linear_to_srgb(x) + 0.5).astype(np.float32)  # +0.5: rounds on the final truncation
        n = p.width * p.height * 3                # noise bank; frame t reads a seeded window
        rng = np.random.default_rng([p.seed, 505])
        self.noise = (_NOISE_DN * rng.standard_normal(2 * n)).astype(np.float32)
        self.noise_off = rng.integers(0, n, p.frames)


_CLIP_LOCK = threading.Lock()


@functools.lru_cache(maxsize=2)
def _clip(p: SceneParams) -> _Clip:
    return _Clip(p)


class _Frame:
    """Per-frame transforms: Rac/tac arm-to-camera, Rcw world-to-camera, Rwc/C camera-to-world,
    Raw/taw arm-to-world; o camera centre, l light direction, up world +z, all in arm-local."""

    def __init__(self, c: _Clip, t: int):
        Tcw, Taw = c.cam[t], c.arm_w[t]
        Tac = Tcw @ Taw
        self.Rac, self.tac, self.Rcw, self.Rwc = Tac[:3, :3], Tac[:3, 3], Tcw[:3, :3], Tcw[:3, :3].T
        self.C, self.Raw, self.taw = -self.Rwc @ Tcw[:3, 3], Taw[:3, :3], Taw[:3, 3]
        self.o = -self.Rac.T @ self.tac
        self.l, self.up = self.Raw.T @ _L_DIR_W, self.Raw[2].copy()


def _slices(rects):
    """Yield (i, prim, slice) per primitive; rects: per-primitive (r0, r1, c0, c1) or None."""
    for i, pr in enumerate(_prims()):
        if rects is None:
            yield i, pr, Ellipsis
        elif rects[i][1] > rects[i][0] and rects[i][3] > rects[i][2]:
            yield i, pr, np.s_[rects[i][0]:rects[i][1], rects[i][2]:rects[i][3]]


def _trace_bg(fr: _Frame, rx, ry):
    """Background (table z = 0, else wall y = 1.5) for camera rays (rx, ry, 1).
    Returns t (z-depth, m), wall (bool), world direction (3 x f64[...])."""
    wx, wy, wz = _xf(fr.Rwc, rx, ry, 1.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        tt = -fr.C[2] / wz
        ok = (wz < -1e-9) & (fr.C[1] + tt * wy < _WALL_Y)
        t = np.where(ok, tt, np.where(wy > 1e-9, (_WALL_Y - fr.C[1]) / wy, 20.0))
    return np.minimum(t, 20.0), ~ok, (wx, wy, wz)


def _trace_arm(fr: _Frame, rx, ry, zbuf, pid, rects=None):
    """Z-buffer all primitives into zbuf (f64[...], in: background t) / pid (i16, -1 = none);
    returns the arm-local ray directions (3 x f64[...])."""
    d = _xf(fr.Rac.T, rx, ry, 1.0)
    for i, pr, sl in _slices(rects):
        th = _hit(pr, fr.o, d[0][sl], d[1][sl], d[2][sl])
        zs, ps = zbuf[sl], pid[sl]
        upd = th < zs
        zs[upd], ps[upd] = th[upd], i
    return d


def _rects(c: _Clip, fr: _Frame):
    """Per-primitive pixel rectangles (r0, r1, c0, c1) of (a) the primitive, (b) its cast shadow
    on the table (bounding boxes projected along the light, grown by the penumbra)."""
    H, W = c.p.height, c.p.width

    def rect(Pc):
        if (Pc[:, 2] < 0.02).any():
            return 0, H, 0, W
        u, v = c.f * Pc[:, 0] / Pc[:, 2] + c.K[0, 2], c.f * Pc[:, 1] / Pc[:, 2] + c.K[1, 2]
        return (int(np.clip(v.min() - 2, 0, H)), int(np.clip(v.max() + 3, 0, H)),
                int(np.clip(u.min() - 2, 0, W)), int(np.clip(u.max() + 3, 0, W)))
    hit, shadow = [], []
    for pr in _prims():
        hit.append(rect(pr.corners @ fr.Rac.T + fr.tac))
        cw = pr.corners @ fr.Raw.T + fr.taw
        q = cw[:, :2] - (cw[:, 2:] / _L_DIR_W[2]) * _L_DIR_W[:2]
        m = max(cw[:, 2].max(), 0.0) * math.tan(_L_ANG) * 1.5 + 0.006
        lo, hi = q.min(0) - m, q.max(0) + m
        tw = np.array([[x, y, 0.0] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])])
        shadow.append(rect((tw - fr.C) @ fr.Rcw.T))
    return hit, shadow


def _table_vis(fr: _Frame, X, Y, rects=None):
    """f32[...] soft light visibility of table points (world X, Y, z = 0) against the arm."""
    X, Y = X.astype(np.float32) - fr.taw[0], Y.astype(np.float32) - fr.taw[1]
    vis = np.ones(X.shape, np.float32)
    for i, pr, sl in _slices(rects):
        vis[sl] = np.minimum(vis[sl], _vis(pr, *_xf(fr.Raw.T, X[sl], Y[sl], -fr.taw[2]), fr.l))
    return vis


def _ao_map(c: _Clip, fr: _Frame):
    """f32[H,W] table ambient occlusion, computed at 1/4 resolution and bilinearly upsampled."""
    import cv2
    t, _, w = _trace_bg(fr, c.rx_lo, c.ry_lo)
    p = _xf(fr.Raw.T, fr.C[0] + t * w[0] - fr.taw[0], fr.C[1] + t * w[1] - fr.taw[1], -fr.taw[2])
    return cv2.resize(_table_ao(*p, fr.up).astype(np.float32), (c.p.width, c.p.height),
                      interpolation=cv2.INTER_LINEAR)


def _shade_bg(c: _Clip, fr: _Frame, t, wall, w, vis, ao, rx, ry):
    """Linear RGB f32[...,3] and shading f32[...] of background points (table or wall);
    t z-depth, w world ray direction (3 x [...]), vis / ao light visibility / occlusion."""
    f4 = np.float32
    t, vis, ao, rx, ry = (x.astype(f4) for x in (t, vis, ao, rx, ry))
    wx, wy, wz = (x.astype(f4) for x in w)
    x0, y0, _, _, tx = c.tb
    ua, va = _table_uv(f4(fr.C[0]) + t * wx, f4(fr.C[1]) + t * wy)
    col, row = (ua - f4(x0)) * f4(1 / tx) - f4(0.5), (va - f4(y0)) * f4(1 / tx) - f4(0.5)
    lod = np.log2(t * (rx * rx + ry * ry + 1) / np.maximum(-wz, f4(1e-3)) * f4(1 / (c.f * tx)))
    lod = np.clip(lod - f4(0.8), 0, 2)        # footprint (texels, long axis) -> mip level
    s = np.zeros(col.shape + (6,), f4)
    for k, lv in enumerate(c.tex_tb):         # trilinear mip; sample only rows needing level k
        wk = np.clip(1 - np.abs(lod - k), 0, 1)
        rows = np.nonzero(wk.reshape(wk.shape[0], -1).max(1) > 0)[0]
        if rows.size:
            sl = slice(rows[0], rows[-1] + 1)
            s[sl] += _sample(lv, (col[sl] + 0.5) / 2 ** k - 0.5,
                             (row[sl] + 0.5) / 2 ** k - 0.5) * wk[sl, ..., None]
    ca, sa = f4(math.cos(_TB_ANG)), f4(math.sin(_TB_ANG))
    nx, ny, nz = _norm3(-(ca * s[..., 4] + sa * s[..., 5]), sa * s[..., 4] - ca * s[..., 5], f4(1))
    L, lc = _L_DIR_W.astype(f4), (_L_INT * _L_COLOR).astype(f4)
    ndl = np.maximum(_dot(L, nx, ny, nz), 0) * vis
    E = _AMB_SKY.astype(f4) * ao[..., None] + lc * ndl[..., None]
    v = _norm3(-wx, -wy, -wz)
    ndh = np.maximum(_dot(_norm3(v[0] + L[0], v[1] + L[1], v[2] + L[2]), nx, ny, nz), 0)
    fres = f4(0.04) + f4(0.96) * _pw(1 - np.clip(_dot(v, nx, ny, nz), 0, 1), 5)
    spec = ndl * fres * s[..., 3] * (f4(4.0) * _pw(ndh, 128) + f4(0.08) * _pw(ndh, 10))
    rgb = s[..., :3] * E + lc * spec[..., None]
    if wall.any():      # far wall: plain warm-grey plaster, ambient + Lambert
        Ew = 0.5 * (_AMB_SKY + _AMB_GROUND) + _L_INT * _L_COLOR * max(-_L_DIR_W[1], 0.0)
        E[wall], rgb[wall] = Ew, 0.42 * Ew
    return rgb, E @ _LUM.astype(f4)


def _skin_tex(c: _Clip, pid, px, py, pz, n):
    """Albedo f64[N,3], oiliness f64[N], bump slope vector (3 x f64[N], arm-local) of skin
    points: cylindrical forearm texture on cone + wrist cap, triplanar hand texture on the hand,
    cross-faded over the wrist cap (z = -5 .. 30 mm)."""
    N = px.size
    out, b = np.zeros((N, 6)), [np.zeros(N) for _ in range(3)]
    wz = np.where(pid >= 2, 1.0, np.where(pid == 1, _smooth(pz, -0.005, 0.03), 0.0))
    fa = np.nonzero(wz < 1)[0]
    th = np.arctan2(py[fa], px[fa])
    s = _sample(c.tex_fa, (th + math.pi) / (2 * math.pi) * (c.tex_fa.shape[1] - 4) + 1.5,
                (pz[fa] - _SK_Z0) / _SK_TX + 1.5) * (1 - wz[fa, None])
    out[fa] = s
    b[0][fa], b[1][fa], b[2][fa] = -np.sin(th) * s[:, 4], np.cos(th) * s[:, 4], s[:, 5]
    h = np.nonzero(wz > 0)[0]
    w = np.stack([np.abs(n[k][h]) ** 4 for k in range(3)], 1)
    w *= (wz[h] / w.sum(1))[:, None]
    for k, (ca, ra, off) in enumerate(((1, 2, 0.031), (0, 2, 0.071), (0, 1, 0.113))):
        off = off + 0.037 * pid[h]            # decorrelate side-by-side fingers
        sk = _sample(c.tex_hd, np.mod(((px, py, pz)[ca][h] + off) / _HD_TX, _HD_N) + 1.5,
                     np.mod(((px, py, pz)[ra][h] + 2 * off) / _HD_TX, _HD_N) + 1.5) * w[:, k:k + 1]
        out[h] += sk
        b[ca][h] += sk[:, 4]
        b[ra][h] += sk[:, 5]
    return out[:, :3], out[:, 3], b


def _fingers(pid, px, py, pz, alb, oil, bump):
    """Nails, pink fingertips and dorsal knuckle wrinkles on the finger primitives (in place)."""
    nail_col, edge_col = _srgb_to_lin((226, 160, 152)), _srgb_to_lin((238, 226, 212))
    for i, pr in enumerate(_prims()):
        m = pid == i
        if pr.finger < 0 or not m.any():
            continue
        L = float(np.linalg.norm(pr.b - pr.a))
        dh = (pr.b - pr.a) / L
        q = (px[m] - pr.a[0], py[m] - pr.a[1], pz[m] - pr.a[2])
        sa = _dot(dh, *q)
        up = np.array([0.6, -1.0, 0.0]) if pr.finger == 4 else np.array([0.0, -1.0, 0.0])
        up = up - (up @ dh) * dh
        cosang = _dot(up / np.linalg.norm(up), *_norm3(*(q[k] - sa * dh[k] for k in range(3))))
        joints = (1.0,) if pr.seg == 0 else (0.0, 0.42)          # PIP at the segment end, DIP
        wr = sum(np.exp(-((sa - j * L) / 0.0035) ** 2) for j in joints) * _smooth(cosang, -0.2, 0.5)
        alb[m] *= (1.0 - 0.13 * wr * (0.5 + 0.5 * np.cos(2 * math.pi * sa / 0.0012)))[:, None]
        for k in range(3):
            bump[k][m] += 0.12 * wr * np.sin(2 * math.pi * sa / 0.0012) * dh[k]
        if pr.seg == 1:
            s, end = sa / L, 1.0 + 0.45 * pr.rb / L
            nail = (_smooth(cosang, 0.42, 0.62) * _smooth(s, 0.55, 0.62)
                    * (1 - _smooth(s, end - 0.05, end)))
            col = nail_col + (edge_col - nail_col) * _smooth(s, end - 0.10, end - 0.05)[:, None]
            c0 = alb[m] * (1.0 + 0.10 * np.clip(s, 0, 1)[:, None] * np.array([0.4, -0.3, -0.25]))
            col = 0.55 * col * (c0.mean(1, keepdims=True) / 0.45) ** 0.3 + 0.45 * c0
            alb[m] = c0 + (col - c0) * nail[:, None]
            oil[m] += 2.5 * nail


def _hand_relief(pid, px, pz, n, alb, bump):
    """Extensor tendons (raised ridges) and two superficial veins on the back of the hand."""
    m = ((pid == _PALM) | (pid == _PALM + 1)) & (n[1] < -0.2)
    if not m.any():
        return
    x, z = px[m], pz[m]
    vein = np.zeros(x.size)
    for pr in _prims()[5:13:2]:                   # proximal finger segments: tendon ends
        w0 = np.array([0.3 * pr.a[0], 0.015])       # tendon start near the wrist
        d = np.array([pr.a[0] - w0[0], pr.a[2] - w0[1]])
        Ln = float(np.linalg.norm(d))
        d /= Ln
        s, e = (x - w0[0]) * d[0] + (z - w0[1]) * d[1], (z - w0[1]) * d[0] - (x - w0[0]) * d[1]
        g = -2e-3 * 0.35 * e / 0.0028 ** 2 * np.exp(-(e / 0.0028) ** 2) * _smooth(s, 0.0, 0.03) * (
            1 - _smooth(s, Ln - 0.01, Ln))          # slope of a 0.35 mm high ridge
        bump[0][m] -= g * d[1]
        bump[2][m] += g * d[0]
    for x0, amp, ph in ((0.012, 0.006, 0.0), (-0.014, 0.005, 1.9)):
        e = x - (x0 + amp * np.sin(z / 0.018 + ph))
        vein += np.exp(-(e / 0.0018) ** 2) * _smooth(z, 0.02, 0.05) * (1 - _smooth(z, 0.08, 0.1))
    alb[m] *= 1.0 - vein[:, None] * np.array([0.12, 0.07, -0.02])


def _crease(c: _Clip, pid, px, py, pz):
    """f64[N] contact occlusion in crevices between hand primitives (1 = open)."""
    occ = np.ones(px.size)
    sel = np.nonzero(pz > -0.03)[0]
    o = np.ones(sel.size)
    for j, pr in enumerate(_prims()):
        d = np.where(c.excl[pid[sel], j], np.inf, _sdist(pr, px[sel], py[sel], pz[sel]))
        o *= 1.0 - 0.45 * np.exp(-np.maximum(d, 0.0) / 0.004)
    occ[sel] = o
    return occ


def _shade_skin(c: _Clip, fr: _Frame, pid, px, py, pz):
    """Shade N skin points (arm-local f64[N]): hemispherical ambient x crease occlusion +
    per-channel wrap-lit direct light + Blinn-Phong/Fresnel sheen.  Returns linear rgb
    f32[N,3], shading f32[N] (luminance of the irradiance), geometric normal f64[N,3] local."""
    n = [np.empty(px.size) for _ in range(3)]
    for i, pr in enumerate(_prims()):
        m = pid == i
        if m.any():
            for k, g in enumerate(_normal(pr, px[m], py[m], pz[m])):
                n[k][m] = g
    alb, oil, b = _skin_tex(c, pid, px, py, pz, n)
    _fingers(pid, px, py, pz, alb, oil, b)
    _hand_relief(pid, px, pz, n, alb, b)
    nb = _norm3(n[0] - b[0], n[1] - b[1], n[2] - b[2])        # bump-mapped shading normal
    ndl, occ = _dot(fr.l, *nb), _crease(c, pid, px, py, pz)
    amb = _AMB_GROUND + (_AMB_SKY - _AMB_GROUND) * (0.5 + 0.5 * _dot(fr.up, *nb))[:, None]
    D = np.clip((ndl[:, None] + _WRAP) / (1.0 + _WRAP), 0.0, 1.0)
    E = amb * occ[:, None] + (_L_INT * _L_COLOR) * D * np.sqrt(occ)[:, None]
    v = _norm3(fr.o[0] - px, fr.o[1] - py, fr.o[2] - pz)
    ndh = np.maximum(_dot(_norm3(v[0] + fr.l[0], v[1] + fr.l[1], v[2] + fr.l[2]), *nb), 0.0)
    fres = 0.028 + 0.972 * _pw(1.0 - np.clip(_dot(v, *nb), 0, 1), 5)
    spec = np.maximum(ndl, 0) * fres * oil * occ * (0.6 * _pw(ndh, 14) + 2.2 * _pw(ndh, 64))
    rgb = alb * E + (_L_INT * _L_COLOR) * spec[:, None]
    return rgb.astype(np.float32), (E @ _LUM).astype(np.float32), np.stack(n, 1)


def _shade_rays(c: _Clip, fr: _Frame, rx, ry, ao):
    """Full trace + shade of arbitrary camera rays (flat f64[N]) -> linear rgb f32[N,3]."""
    t, wall, w = _trace_bg(fr, rx, ry)
    zb, pid = t.copy(), np.full(rx.shape, -1, np.int16)
    d = _trace_arm(fr, rx, ry, zb, pid)
    rgb = np.empty(rx.shape + (3,), np.float32)
    sk, bg = pid >= 0, pid < 0
    if sk.any():
        rgb[sk] = _shade_skin(c, fr, pid[sk], *(fr.o[k] + zb[sk] * d[k][sk] for k in range(3)))[0]
    wb = tuple(x[bg] for x in w)
    vis = _table_vis(fr, fr.C[0] + t[bg] * wb[0], fr.C[1] + t[bg] * wb[1])
    rgb[bg] = _shade_bg(c, fr, t[bg], wall[bg], wb, vis, ao[bg], rx[bg], ry[bg])[0]
    return rgb


def edge_pixels(pid, zb) -> np.ndarray:
    """bool[H,W] pixels at a depth discontinuity between primitives (pid i16[H,W] primitive id,
    zb f64[H,W] depth): both sides of every such edge."""
    e = np.zeros(pid.shape, bool)
    dv = (pid[1:] != pid[:-1]) & (np.abs(zb[1:] - zb[:-1]) > 0.003 * zb[1:])
    dh = (pid[:, 1:] != pid[:, :-1]) & (np.abs(zb[:, 1:] - zb[:, :-1]) > 0.003 * zb[:, 1:])
    e[1:] |= dv
    e[:-1] |= dv
    e[:, 1:] |= dh
    e[:, :-1] |= dh
    return e


def _antialias(c: _Clip, fr: _Frame, pid, zb, rgb, ao):
    """Replace the colour of pixels at depth discontinuities between primitives (pid i16[H,W],
    zb f64[H,W] depth) by the mean of s x s subsamples; depth/normals/mask stay exact."""
    s = c.p.supersample
    if s <= 1:
        return
    ii, jj = np.nonzero(edge_pixels(pid, zb))
    if ii.size == 0:
        return
    o = (np.arange(s) + 0.5) / s - 0.5
    oy, ox = (a.ravel() for a in np.meshgrid(o, o, indexing="ij"))
    rx = ((jj[:, None] + ox[None]) - c.K[0, 2]) / c.f
    ry = ((ii[:, None] + oy[None]) - c.K[1, 2]) / c.f
    sub = _shade_rays(c, fr, rx.ravel(), ry.ravel(), np.repeat(ao[ii, jj], s * s))
    rgb[ii, jj] = sub.reshape(-1, s * s, 3).mean(1)


def _encode(c: _Clip, rgb, t):
    """Linear f32[H,W,3] -> u8 sRGB with vignetting and seeded sensor noise (frame t)."""
    out = c.lut[np.clip(rgb * c.vig[..., None] * 65535.0 + 0.5, 0, 65535).astype(np.uint16)]
    out += c.noise[c.noise_off[t]:c.noise_off[t] + out.size].reshape(out.shape)
    return np.clip(out, 0, 255).astype(np.uint8)


def _render_frame(c: _Clip, t: int):
    """Frame t -> (u8[H,W,3] sRGB, f32[H,W] depth, f32[H,W,3] normals, u8[H,W] skin,
    f32[H,W] shading)."""
    fr = _Frame(c, t)
    H, W = c.p.height, c.p.width
    tb, wall, w = _trace_bg(fr, c.rx, c.ry)
    zb, pid = tb.copy(), np.full((H, W), -1, np.int16)
    hit_r, sh_r = _rects(c, fr)
    r0, r1 = min(r[0] for r in hit_r), max(r[1] for r in hit_r)
    c0, c1 = min(r[2] for r in hit_r), max(r[3] for r in hit_r)
    if r1 > r0 and c1 > c0:                  # trace the arm inside its bounding rectangle only
        _trace_arm(fr, c.rx[r0:r1, c0:c1], c.ry[r0:r1, c0:c1], zb[r0:r1, c0:c1], pid[r0:r1, c0:c1],
                   [(a - r0, b - r0, cc - c0, dd - c0) for a, b, cc, dd in hit_r])
    skin = pid >= 0
    ao = _ao_map(c, fr)
    rgb, shade = _shade_bg(c, fr, tb, wall, w, _table_vis(fr, fr.C[0] + tb * w[0],
                                                          fr.C[1] + tb * w[1], sh_r), ao, c.rx, c.ry)
    normals = np.empty((H, W, 3), np.float32)
    normals[:] = fr.Rcw[:, 2]                 # table normal (world +z) in the camera frame
    normals[wall] = -fr.Rcw[:, 1]
    if skin.any():
        d = _xf(fr.Rac.T, c.rx[skin], c.ry[skin], 1.0)
        rgb[skin], shade[skin], nl = _shade_skin(c, fr, pid[skin], *(fr.o[k] + zb[skin] * d[k]
                                                                      for k in range(3)))
        nc = nl @ fr.Rac.T
        nc[(nc[:, 0] * c.rx[skin] + nc[:, 1] * c.ry[skin] + nc[:, 2]) > 0] *= -1.0
        normals[skin] = nc
    _antialias(c, fr, pid, zb, rgb, ao)
    return _encode(c, rgb, t), zb.astype(np.float32), normals, skin.astype(np.uint8), shade


def render(p: SceneParams, t0: int, t1: int) -> dict:
    """Render frames [t0, t1) of the demo scene (frame by frame, _THREADS frames at a time).

    Returns frames u8[n,H,W,3] sRGB; depth f32[n,H,W] z-depth (m); normals f32[n,H,W,3] unit,
    camera frame, facing the camera; skin u8[n,H,W] (1 = pixel centre's first hit is arm/hand);
    arm_pose, bracelet_pose f64[n,4,4] object-to-camera (m); shading f32[n,H,W] linear diffuse
    shading = Rec.709 luminance of the irradiance (ambient x occlusion + direct x soft shadow,
    skin with wrap lighting) at the pixel centre.  Each frame depends only on (p, t): any
    sub-range is byte-identical to the same frames of a longer render, in any process.
    """
    from concurrent.futures import ThreadPoolExecutor
    if not 0 <= t0 <= t1 <= p.frames:
        raise ValueError(f"frame range [{t0}, {t1}) outside [0, {p.frames})")
    with _CLIP_LOCK:  # concurrent chunks of one clip build its textures once, not per thread
        c = _clip(p)
    n, H, W = t1 - t0, p.height, p.width
    out = {"frames": np.empty((n, H, W, 3), np.uint8), "depth": np.empty((n, H, W), np.float32),
           "normals": np.empty((n, H, W, 3), np.float32), "skin": np.empty((n, H, W), np.uint8),
           "shading": np.empty((n, H, W), np.float32)}
    keys = ("frames", "depth", "normals", "skin", "shading")
    with ThreadPoolExecutor(max_workers=max(1, min(_THREADS, n))) as ex:
        for k0 in range(0, n, 4 * _THREADS):      # bounded number of frames in flight
            ts = range(t0 + k0, min(t1, t0 + k0 + 4 * _THREADS))
            for k, res in zip(range(k0, n), ex.map(lambda t: _render_frame(c, t), ts)):
                for key, v in zip(keys, res):
                    out[key][k] = v
    out["arm_pose"] = arm_poses(p)[t0:t1]
    out["bracelet_pose"] = bracelet_poses(p)[t0:t1]
    return out
