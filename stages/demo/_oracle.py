"""Ground-truth "oracle" frames: the demo scene (stages/demo/_scene.py) with a built-in bracelet
(``ORACLE_KINDS``: the metal bangles gold_bangle, silver_bangle; the bead kinds beaded,
jade_beads, glass_beads) physically present at ``bracelet_poses(p)[t]``.

Each frame is rendered exactly like ``_scene._render_frame`` (same helpers, same order of
operations, same seeded sensor noise), then, before the sRGB encoding:

* the band's cast shadow is applied to the scene: for table / skin pixels in the shadow's
  screen box, ``shadow_rays`` shadow rays (a Vogel disk over the light's angular radius) are
  tested exactly against the band (hollow cylinder slab, closed form) and the *direct* term of
  the scene's own shading is multiplied by the unblocked fraction (ambient kept).  Table pixels
  are re-shaded with ``_scene._shade_bg`` (visibility argument scaled), skin pixels with a copy
  of ``_scene._shade_skin`` that takes a visibility factor (identical for visibility 1), and
  the scene's anti-aliased edge pixels re-shaded from their s x s subsamples;
* the band is ray-cast analytically (outer cylinder, inner cylinder, two flat annular faces;
  sharp edges) on ``aa x aa`` subsamples per pixel of its screen box, depth-tested against the
  scene's primitives per subsample; covered pixels get the mean of band subsamples (gold,
  Lambert + GGX, the scene's hemispherical ambient x a crease occlusion, the arm's shadow via
  ``_scene._vis``, the band's self shadow) and scene subsamples (with the band's shadow).

The metal (F0, albedo) comes from the ``_METALS`` table, one entry per metal kind. The bead
kinds are ray-cast spheres (``_Beads``) at their builder's bead centres, each a dielectric
(F0 0.04) whose albedo is the builder's own per-point texture of that bead (same seed), the
roughness the kind's built-in material's; their thin cord is left out. stone_bangle would
need gem geometry and is not supported (render_oracle raises).

Pixels outside the band and its shadow keep the scene's linear colour bit for bit, so the
encoded frames there equal ``_scene.render``'s frames byte for byte (noise included).

Only ``_scene`` helpers, ``_bracelets`` constants and ``_color`` are used (no pipeline stage).
"""
from __future__ import annotations

import math

import numpy as np

from stages.common.colour import LUMA64, srgb_to_linear
from stages.demo import _scene as S
from stages.splat._bracelets import (
    BAND_THICKNESS,
    BAND_WIDTH,
    GOLD,
    GOLD_F0,
    SILVER,
    SILVER_F0,
)

# bracelet kind -> (linear F0 f64[3], linear diffuse albedo f64[3] = lin(Finish.base)), the
# same metal as the Gaussian bracelet of that kind (stages/splat/_bracelets.py)
_METALS = {"gold_bangle": (np.array(GOLD_F0), srgb_to_linear(np.array(GOLD.base))),
           "silver_bangle": (np.array(SILVER_F0), srgb_to_linear(np.array(SILVER.base)))}
BEAD_KINDS = ("beaded", "jade_beads", "glass_beads")
ORACLE_KINDS = tuple(_METALS) + BEAD_KINDS
_EPS = 2e-5                                        # shadow-ray offset from band surfaces (m)


class _Band:
    """Hollow-cylinder band in bracelet-local metres: r in [r0, r1], |z| <= hw, axis +z."""

    def __init__(self, inner_radius: float):
        self.r0 = float(inner_radius)
        self.r1 = self.r0 + BAND_THICKNESS
        self.hw = BAND_WIDTH / 2.0
        r, h = self.r1, self.hw
        self.corners = np.array([[x, y, z] for x in (-r, r) for y in (-r, r) for z in (-h, h)])

    def hit(self, o, dx, dy, dz):
        """First entry of rays o + t d (o f64[3], d components f64[...]) into the band solid:
        (t f64[...] inf if none, face i8[...]: 0 outer, 1 inner, 2 +z side, 3 -z side)."""
        ox, oy, oz = (float(v) for v in o)
        r0, r1, hw = self.r0, self.r1, self.hw
        with np.errstate(invalid="ignore", divide="ignore"):
            a = dx * dx + dy * dy
            b = ox * dx + oy * dy
            cq = ox * ox + oy * oy
            ok_a = a > 1e-14
            d1 = b * b - a * (cq - r1 * r1)
            t1 = (-b - np.sqrt(np.maximum(d1, 0.0))) / a       # entering the outer cylinder
            z1 = oz + t1 * dz
            t1 = np.where(ok_a & (d1 > 0) & (t1 > 0) & (np.abs(z1) <= hw), t1, np.inf)
            d0 = b * b - a * (cq - r0 * r0)
            t0 = (-b + np.sqrt(np.maximum(d0, 0.0))) / a       # leaving the inner cylinder
            z0 = oz + t0 * dz
            t0 = np.where(ok_a & (d0 > 0) & (t0 > 0) & (np.abs(z0) <= hw), t0, np.inf)
            zp = np.where(dz < 0, hw, -hw)                     # side face the ray enters
            tp = (zp - oz) / dz
            xp, yp = ox + tp * dx, oy + tp * dy
            rp = xp * xp + yp * yp
            tp = np.where((np.abs(dz) > 1e-14) & (tp > 0) & (rp >= r0 * r0) & (rp <= r1 * r1),
                          tp, np.inf)
        t = np.minimum(np.minimum(t1, t0), tp)
        face = np.where(t == t1, 0, np.where(t == t0, 1, np.where(dz < 0, 2, 3))).astype(np.int8)
        return t, face

    def normal(self, face, px, py, pz=None):
        """Outward unit normals (3 x f64[N]) of band points (bracelet-local) on faces face."""
        r = np.sqrt(px * px + py * py) + 1e-30
        s = np.where(face == 0, 1.0, np.where(face == 1, -1.0, 0.0))
        nz = np.where(face == 2, 1.0, np.where(face == 3, -1.0, 0.0))
        return s * px / r, s * py / r, nz

    def blocks(self, px, py, pz, lx, ly, lz, grow=0.0):
        """bool[...]: does the ray p + s l (s >= 0, bracelet-local) meet the band solid (grown
        by ``grow`` m, scalar or array, in r and z)?  Exact: inside the slab |z| <= hw the
        radius along the ray is convex in s, so the band is met iff the radius range over the
        slab interval overlaps [r0, r1]."""
        hw, r0, r1 = self.hw + grow, np.maximum(self.r0 - grow, 0.0), self.r1 + grow
        with np.errstate(invalid="ignore", divide="ignore"):
            small = np.abs(lz) < 1e-12
            lzs = np.where(small, 1.0, lz)
            sa, sb = (-hw - pz) / lzs, (hw - pz) / lzs
            s0 = np.where(small, 0.0, np.maximum(np.minimum(sa, sb), 0.0))
            s1 = np.where(small, np.where(np.abs(pz) <= hw, 10.0, -1.0), np.maximum(sa, sb))
            ok = s1 > s0
            mm = lx * lx + ly * ly
            qm = px * lx + py * ly
            qq = px * px + py * py
            sv = np.clip(-qm / np.maximum(mm, 1e-30), s0, s1)
            rmin = qq + sv * (2.0 * qm + sv * mm)
            rmax = np.maximum(qq + s0 * (2.0 * qm + s0 * mm), qq + s1 * (2.0 * qm + s1 * mm))
        return ok & (rmin <= r1 * r1) & (rmax >= r0 * r0)


class _Beads:
    """Spherical beads of one radius in bracelet-local metres (the built-in bead kinds' beads,
    centres and per-point colours from the same builder; their thin cord is left out), with
    _Band's interface: hit, normal, blocks, corners, r1, hw. Faces are bead indices."""

    def __init__(self, centres, radius: float, textures):
        self.c = np.asarray(centres, np.float64)
        self.rb = float(radius)
        self.tex = list(textures)
        self.r1 = float(np.hypot(self.c[:, 0], self.c[:, 1]).max()) + self.rb
        self.hw = float(np.abs(self.c[:, 2]).max()) + self.rb
        r, h = self.r1, self.hw
        self.corners = np.array([[x, y, z] for x in (-r, r) for y in (-r, r) for z in (-h, h)])

    def hit(self, o, dx, dy, dz):
        """First entry of rays o + t d into any bead: (t f64[...] inf if none, bead i16[...])."""
        t = np.full(np.shape(dx), np.inf)
        face = np.zeros(np.shape(dx), np.int16)
        a = dx * dx + dy * dy + dz * dz
        for k, (cx, cy, cz) in enumerate(self.c):
            ox, oy, oz = o[0] - cx, o[1] - cy, o[2] - cz
            b = ox * dx + oy * dy + oz * dz
            disc = b * b - a * (ox * ox + oy * oy + oz * oz - self.rb * self.rb)
            with np.errstate(invalid="ignore", divide="ignore"):
                tk = np.where(disc > 0, (-b - np.sqrt(np.maximum(disc, 0.0))) / a, np.inf)
            tk = np.where(tk > 0, tk, np.inf)
            closer = tk < t
            t = np.where(closer, tk, t)
            face = np.where(closer, k, face).astype(np.int16)
        return t, face

    def normal(self, face, px, py, pz):
        c = self.c[np.asarray(face, int)]
        return ((px - c[:, 0]) / self.rb, (py - c[:, 1]) / self.rb, (pz - c[:, 2]) / self.rb)

    def blocks(self, px, py, pz, lx, ly, lz, grow=0.0):
        """bool[...]: does the ray p + s l (s >= 0) pass within radius + grow of a centre?"""
        rr = (self.rb + grow) ** 2
        ll = np.maximum(lx * lx + ly * ly + lz * lz, 1e-30)
        out = np.zeros(np.broadcast(px, lx).shape, bool)
        for cx, cy, cz in self.c:
            qx, qy, qz = cx - px, cy - py, cz - pz
            s = np.maximum((qx * lx + qy * ly + qz * lz) / ll, 0.0)
            ex, ey, ez = qx - s * lx, qy - s * ly, qz - s * lz
            out |= ex * ex + ey * ey + ez * ez <= rr
        return out

    def colour(self, face, px, py, pz):
        """(F0 f64[3], linear albedo f64[N,3]): a dielectric, each bead its own texture."""
        face = np.asarray(face, int)
        p = np.stack([px, py, pz], 1)
        alb = np.zeros((len(face), 3))
        for k in np.unique(face):
            sel = face == k
            alb[sel] = srgb_to_linear(self.tex[k](p[sel]))
        return np.full(3, 0.04), alb


def _beads(kind: str, inner_radius: float, seed: int) -> _Beads:
    """The beads of built-in kind (its builder's bead parts: centre, radius, texture)."""
    from stages.splat._bracelets import _BUILDERS

    cs, rs, tex = [], [], []
    for mesh, finish in _BUILDERS[kind](float(inner_radius), seed=seed):
        if finish.texture is None:                 # the cord
            continue
        v = np.asarray(mesh.vertices, np.float64)
        c = v.mean(0)                               # an icosphere: its vertices' mean
        cs.append(c)
        rs.append(float(np.linalg.norm(v - c, axis=1).max()))
        tex.append(finish.texture)
    return _Beads(np.array(cs), float(np.median(rs)), tex)


def _disk_dirs(l, n):
    """f64[n,3] unit directions filling the light's disk (angular radius _L_ANG) around unit l
    (Vogel spiral: equal-area, deterministic)."""
    e1 = np.cross(l, [1.0, 0.0, 0.0] if abs(l[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(l, e1)
    k = np.arange(n) + 0.5
    r, th = np.sqrt(k / n) * math.tan(S._L_ANG), k * math.pi * (3.0 - math.sqrt(5.0))
    d = l[None] + r[:, None] * (np.cos(th)[:, None] * e1 + np.sin(th)[:, None] * e2)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _band_vis(band: _Band, dirs, px, py, pz):
    """f64[N] fraction of the light's disk visible past the band from points p (arm-local
    f64[N]); dirs f64[n,3] light directions (arm-local = bracelet-local rotation)."""
    bz = px * 0.0 + S._BRACELET_Z
    qx, qy, qz = px, py, pz - bz
    vis = np.ones(px.shape)
    l = dirs.mean(0)
    l /= np.linalg.norm(l)
    # conservative pre-test: the central ray against the band grown by the disk's spread
    grow = (np.sqrt(qx * qx + qy * qy + qz * qz) + band.r1 + band.hw) * math.tan(S._L_ANG) * 1.2 + 1e-4
    cand = np.nonzero(band.blocks(qx, qy, qz, l[0], l[1], l[2], grow))[0]
    if cand.size:
        a, b, c = qx[cand, None], qy[cand, None], qz[cand, None]
        blk = band.blocks(a, b, c, dirs[None, :, 0], dirs[None, :, 1], dirs[None, :, 2])
        vis[cand] = 1.0 - blk.mean(1)
    return vis


def _shade_skin_vis(c, fr, pid, px, py, pz, vis):
    """``_scene._shade_skin`` with the direct light (diffuse and sheen) scaled by vis f64[N];
    the same operations in the same order (bit-identical for vis == 1)."""
    n = [np.empty(px.size) for _ in range(3)]
    for i, pr in enumerate(S._prims()):
        m = pid == i
        if m.any():
            for k, g in enumerate(S._normal(pr, px[m], py[m], pz[m])):
                n[k][m] = g
    alb, oil, b = S._skin_tex(c, pid, px, py, pz, n)
    S._fingers(pid, px, py, pz, alb, oil, b)
    S._hand_relief(pid, px, pz, n, alb, b)
    nb = S._norm3(n[0] - b[0], n[1] - b[1], n[2] - b[2])
    ndl, occ = S._dot(fr.l, *nb), S._crease(c, pid, px, py, pz)
    amb = S._AMB_GROUND + (S._AMB_SKY - S._AMB_GROUND) * (0.5 + 0.5 * S._dot(fr.up, *nb))[:, None]
    D = np.clip((ndl[:, None] + S._WRAP) / (1.0 + S._WRAP), 0.0, 1.0)
    E = amb * occ[:, None] + (S._L_INT * S._L_COLOR) * D * (np.sqrt(occ) * vis)[:, None]
    v = S._norm3(fr.o[0] - px, fr.o[1] - py, fr.o[2] - pz)
    ndh = np.maximum(S._dot(S._norm3(v[0] + fr.l[0], v[1] + fr.l[1], v[2] + fr.l[2]), *nb), 0.0)
    fres = 0.028 + 0.972 * S._pw(1.0 - np.clip(S._dot(v, *nb), 0, 1), 5)
    spec = np.maximum(ndl, 0) * fres * oil * occ * (0.6 * S._pw(ndh, 14) + 2.2 * S._pw(ndh, 64))
    rgb = alb * E + (S._L_INT * S._L_COLOR) * (spec * vis)[:, None]
    return rgb.astype(np.float32), (E @ LUMA64).astype(np.float32)


def _trace_scene(fr, rx, ry):
    """Scene first hits of camera rays (flat f64[N]): (t_bg, wall, w, zb, pid, d arm-local)."""
    t, wall, w = S._trace_bg(fr, rx, ry)
    zb, pid = t.copy(), np.full(rx.shape, -1, np.int16)
    d = S._trace_arm(fr, rx, ry, zb, pid)
    return t, wall, w, zb, pid, d


def _scene_points(fr, tr):
    """Arm-local first-hit points (3 x f64[N]) of a _trace_scene result."""
    t, wall, w, zb, pid, d = tr
    sk = pid >= 0
    pw = [fr.C[k] + t * w[k] - fr.taw[k] for k in range(3)]
    pt = S._xf(fr.Raw.T, *pw)
    return tuple(np.where(sk, fr.o[k] + zb * d[k], pt[k]) for k in range(3))


def _shade_scene(c, fr, tr, rx, ry, ao, vb):
    """Linear rgb f32[N,3] and shading f32[N] of traced scene rays with the band visibility vb
    f64[N] on the direct light (like ``_scene._shade_rays``)."""
    t, wall, w, zb, pid, d = tr
    rgb = np.empty(rx.shape + (3,), np.float32)
    shade = np.empty(rx.shape, np.float32)
    sk, bg = pid >= 0, pid < 0
    if sk.any():
        rgb[sk], shade[sk] = _shade_skin_vis(c, fr, pid[sk], *(fr.o[k] + zb[sk] * d[k][sk]
                                                               for k in range(3)), vb[sk])
    if bg.any():
        wb = tuple(x[bg] for x in w)
        vis = S._table_vis(fr, fr.C[0] + t[bg] * wb[0], fr.C[1] + t[bg] * wb[1])
        rgb[bg], shade[bg] = S._shade_bg(c, fr, t[bg], wall[bg], wb, vis * vb[bg], ao[bg],
                                         rx[bg], ry[bg])
    return rgb, shade


def _shade_band(fr, band, face, px, py, pz, roughness, metal):
    """Linear rgb f64[N,3] of band points (bracelet-local f64[N], face ids): metal (an
    ``_METALS`` entry: linear F0 f64[3], linear albedo f64[3]) Lambert +
    GGX specular under the scene light, hemispherical ambient x crease occlusion, the arm's
    soft shadow (``_scene._vis``) and the band's own shadow."""
    nx, ny, nz = band.normal(face, px, py, pz)
    ax, ay, az = px, py, pz + S._BRACELET_Z                    # arm-local points
    l = fr.l
    vis = np.ones(px.shape)
    for pr in S._prims():
        vis = np.minimum(vis, S._vis(pr, ax, ay, az, l))
    vis *= ~band.blocks(px + _EPS * nx, py + _EPS * ny, pz + _EPS * nz, l[0], l[1], l[2])
    occ = np.ones(px.shape)
    for pr in S._prims():
        occ *= 1.0 - 0.45 * np.exp(-np.maximum(S._sdist(pr, ax, ay, az), 0.0) / 0.004)
    v = S._norm3(fr.o[0] - ax, fr.o[1] - ay, fr.o[2] - az)
    ndl = S._dot(l, nx, ny, nz)
    ndv = np.clip(S._dot(v, nx, ny, nz), 1e-4, 1.0)
    h = S._norm3(v[0] + l[0], v[1] + l[1], v[2] + l[2])
    ndh = np.clip(S._dot(h, nx, ny, nz), 0.0, 1.0)
    vdh = np.clip(S._dot(h, *v), 0.0, 1.0)
    a2 = roughness ** 4                                        # alpha = roughness^2
    Dg = a2 / (math.pi * (ndh * ndh * (a2 - 1.0) + 1.0) ** 2)
    k = roughness ** 2 / 2.0
    nl = np.maximum(ndl, 0.0)
    G = (nl / (nl * (1 - k) + k)) * (ndv / (ndv * (1 - k) + k))
    f0, albedo = metal(face, px, py, pz) if callable(metal) else metal
    F = f0 + (1.0 - f0) * ((1.0 - vdh) ** 5)[:, None]
    # the scene's convention: radiance = albedo x irradiance (no 1/pi), hence pi x BRDF
    spec = (math.pi * Dg * G / (4.0 * ndv) * vis)[:, None] * F
    amb = S._AMB_GROUND + (S._AMB_SKY - S._AMB_GROUND) * (0.5 + 0.5 * S._dot(fr.up, nx, ny, nz))[:, None]
    lc = S._L_INT * S._L_COLOR
    E = amb * occ[:, None] + lc * (nl * vis)[:, None]
    return albedo * E + lc * spec


def _box(c, P):
    """Half-open pixel rectangle (r0, r1, c0, c1) of camera-frame points P f64[k,3]."""
    H, W = c.p.height, c.p.width
    if (P[:, 2] < 0.02).any():
        return 0, H, 0, W
    u, v = c.f * P[:, 0] / P[:, 2] + c.K[0, 2], c.f * P[:, 1] / P[:, 2] + c.K[1, 2]
    return (int(np.clip(math.floor(v.min()) - 2, 0, H)), int(np.clip(math.ceil(v.max()) + 3, 0, H)),
            int(np.clip(math.floor(u.min()) - 2, 0, W)), int(np.clip(math.ceil(u.max()) + 3, 0, W)))


def _shadow_box(c, fr, band, dirs):
    """Pixel rectangle holding the band's cast shadow: band box corners swept along the light
    directions (slightly widened disk) down to the table, projected."""
    off = np.array([0.0, 0.0, S._BRACELET_Z])
    cw = (band.corners + off) @ fr.Raw.T + fr.taw             # world
    Lw = (dirs @ fr.Raw.T)                                     # world light directions
    Lw = fr.Raw @ fr.l + 1.5 * (Lw - fr.Raw @ fr.l)            # widen the disk by 1.5
    pts = [cw]
    for L in Lw[np.linspace(0, len(Lw) - 1, min(len(Lw), 16)).astype(int)].tolist() + [fr.Raw @ fr.l]:
        L = np.asarray(L)
        pts.append(cw - (cw[:, 2:] / max(L[2], 1e-3)) * L)
    q = np.concatenate(pts)
    m = 0.004
    lo, hi = q[:, :2].min(0) - m, q[:, :2].max(0) + m
    rect = np.array([[x, y, 0.0] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])])
    P = np.concatenate([q, rect, cw + m, cw - m])
    return _box(c, (P - fr.C) @ fr.Rcw.T)


def _sub_rays(c, ii, jj, s):
    """Camera ray slopes f64[N, s*s] of s x s subsamples of pixels (ii, jj)."""
    o = (np.arange(s) + 0.5) / s - 0.5
    oy, ox = (a.ravel() for a in np.meshgrid(o, o, indexing="ij"))
    return (((jj[:, None] + ox[None]) - c.K[0, 2]) / c.f,
            ((ii[:, None] + oy[None]) - c.K[1, 2]) / c.f)


def _oracle_frame(c, t, band, aa, n_rays, roughness, metal):
    fr = S._Frame(c, t)
    H, W = c.p.height, c.p.width
    # ---- the scene, exactly as _scene._render_frame (linear colour before encoding)
    tb, wall, w = S._trace_bg(fr, c.rx, c.ry)
    zb, pid = tb.copy(), np.full((H, W), -1, np.int16)
    hit_r, sh_r = S._rects(c, fr)
    r0, r1 = min(r[0] for r in hit_r), max(r[1] for r in hit_r)
    c0, c1 = min(r[2] for r in hit_r), max(r[3] for r in hit_r)
    if r1 > r0 and c1 > c0:
        S._trace_arm(fr, c.rx[r0:r1, c0:c1], c.ry[r0:r1, c0:c1], zb[r0:r1, c0:c1], pid[r0:r1, c0:c1],
                     [(a - r0, b - r0, cc - c0, dd - c0) for a, b, cc, dd in hit_r])
    skin = pid >= 0
    ao = S._ao_map(c, fr)
    vis_t = S._table_vis(fr, fr.C[0] + tb * w[0], fr.C[1] + tb * w[1], sh_r)
    rgb, shade = S._shade_bg(c, fr, tb, wall, w, vis_t, ao, c.rx, c.ry)
    if skin.any():
        d = S._xf(fr.Rac.T, c.rx[skin], c.ry[skin], 1.0)
        rgb[skin], shade[skin], _ = S._shade_skin(c, fr, pid[skin], *(fr.o[k] + zb[skin] * d[k]
                                                                        for k in range(3)))
    S._antialias(c, fr, pid, zb, rgb, ao)
    shade0 = shade.copy()
    dirs = _disk_dirs(fr.l, n_rays)
    dA = S._xf(fr.Rac.T, c.rx, c.ry, 1.0)                       # arm-local ray directions

    # ---- the band's cast shadow on the scene (pixel centres + the scene's AA edge pixels)
    sr0, sr1, sc0, sc1 = _shadow_box(c, fr, band, dirs)
    if sr1 > sr0 and sc1 > sc0:
        sl = np.s_[sr0:sr1, sc0:sc1]
        tr = (tb[sl].ravel(), wall[sl].ravel(), tuple(x[sl].ravel() for x in w),
              zb[sl].ravel(), pid[sl].ravel(), tuple(x[sl].ravel() for x in dA))
        pts = _scene_points(fr, tr)
        vb = np.ones(tr[0].shape)
        ok = ~tr[1] | (tr[4] >= 0)                              # the wall ignores light visibility
        vb[ok] = _band_vis(band, dirs, *(x[ok] for x in pts))
        vbm = vb.reshape(sr1 - sr0, sc1 - sc0)
        sel = np.nonzero(vb < 1.0)[0]
        if sel.size:
            rx, ry = c.rx[sl].ravel()[sel], c.ry[sl].ravel()[sel]
            trs = (tr[0][sel], tr[1][sel], tuple(x[sel] for x in tr[2]), tr[3][sel], tr[4][sel],
                   tuple(x[sel] for x in tr[5]))
            cr, cs = _shade_scene(c, fr, trs, rx, ry, ao[sl].ravel()[sel], vb[sel])
            rs, ss = rgb[sl].reshape(-1, 3), shade[sl].ravel()
            e = S.edge_pixels(pid, zb)[sl].ravel()
            ne = ~e[sel]
            rs[sel[ne]], ss[sel] = cr[ne], cs
            rgb[sl], shade[sl] = rs.reshape(rgb[sl].shape), ss.reshape(shade[sl].shape)
        # anti-aliased edge pixels near the shadow: re-shade their subsamples
        import cv2
        near = cv2.dilate((vbm < 1).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        ii, jj = np.nonzero(near & S.edge_pixels(pid, zb)[sl])
        s = c.p.supersample
        if ii.size and s > 1:
            ii, jj = ii + sr0, jj + sc0
            rx, ry = (a.ravel() for a in _sub_rays(c, ii, jj, s))
            trs = _trace_scene(fr, rx, ry)
            vbs = _band_vis(band, dirs, *_scene_points(fr, trs))
            vbs[trs[1] & (trs[4] < 0)] = 1.0
            cr, _ = _shade_scene(c, fr, trs, rx, ry, np.repeat(ao[ii, jj], s * s), vbs)
            upd = (vbs.reshape(-1, s * s) < 1).any(1)
            rgb[ii[upd], jj[upd]] = cr.reshape(-1, s * s, 3).mean(1)[upd]

    # ---- the band itself: aa x aa subsamples in its screen box, depth-tested per subsample
    mask = np.zeros((H, W), np.float32)
    depth = zb.copy()
    ob = fr.o - np.array([0.0, 0.0, S._BRACELET_Z])            # camera centre, bracelet-local
    br0, br1, bc0, bc1 = _box(c, band.corners @ fr.Rac.T + (fr.Rac @ [0, 0, S._BRACELET_Z] + fr.tac))
    if br1 > br0 and bc1 > bc0:
        sl = np.s_[br0:br1, bc0:bc1]
        tc, fc = band.hit(ob, *(x[sl] for x in dA))
        front = tc < zb[sl]                                     # pixel-centre band hit visible
        depth[sl] = np.where(front, tc, zb[sl])
        ii, jj = np.mgrid[br0:br1, bc0:bc1]
        ii, jj = ii.ravel(), jj.ravel()
        rx, ry = _sub_rays(c, ii, jj, aa)
        ts, fs = band.hit(ob, *S._xf(fr.Rac.T, rx, ry, 1.0))
        anyh = np.isfinite(ts).any(1)
        ii, jj, rx, ry, ts, fs = ii[anyh], jj[anyh], rx[anyh], ry[anyh], ts[anyh], fs[anyh]
        if ii.size:
            n, S2 = ii.size, aa * aa
            trs = _trace_scene(fr, rx.ravel(), ry.ravel())
            vis_b = ts.ravel() < trs[3]
            cov = vis_b.reshape(n, S2).mean(1)
            keep = cov > 0
            px = np.repeat(keep, S2)
            col = np.zeros((n * S2, 3))
            bsel = np.nonzero(px & vis_b)[0]                    # band subsamples
            if bsel.size:
                d = S._xf(fr.Rac.T, rx.ravel()[bsel], ry.ravel()[bsel], 1.0)
                tt = ts.ravel()[bsel]
                col[bsel] = _shade_band(fr, band, fs.ravel()[bsel],
                                        *(ob[k] + tt * d[k] for k in range(3)), roughness,
                                        metal)
            ssel = np.nonzero(px & ~vis_b)[0]                   # scene subsamples of covered px
            if ssel.size:
                trq = (trs[0][ssel], trs[1][ssel], tuple(x[ssel] for x in trs[2]), trs[3][ssel],
                       trs[4][ssel], tuple(x[ssel] for x in trs[5]))
                vbs = _band_vis(band, dirs, *_scene_points(fr, trq))
                vbs[trq[1] & (trq[4] < 0)] = 1.0
                aos = np.repeat(ao[ii, jj], S2)[ssel]
                col[ssel] = _shade_scene(c, fr, trq, rx.ravel()[ssel], ry.ravel()[ssel], aos, vbs)[0]
            k = np.nonzero(keep)[0]
            rgb[ii[k], jj[k]] = col.reshape(n, S2, 3)[k].mean(1).astype(np.float32)
            mask[ii, jj] = cov
        fm = np.zeros((H, W), bool)
        fm[sl] = front
        shade[fm] = shade0[fm]                                  # ratio 1 on band pixels
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.where(shade0 > 0, shade / np.where(shade0 > 0, shade0, 1.0), 1.0)
    return S._encode(c, rgb, t), mask, ratio.astype(np.float32), depth.astype(np.float32)


def render_oracle(p: S.SceneParams, t0: int, t1: int, *, inner_radius: float = 0.034,
                  kind: str = "gold_bangle", aa: int = 4, shadow_rays: int = 32,
                  roughness: float | None = None, seed: int = 0) -> dict:
    """Frames [t0, t1) of the demo scene with the built-in bangle ``kind`` (one of
    ORACLE_KINDS: the metal bangles and the bead kinds) physically present at
    ``bracelet_poses(p)[t]``
    (see the module docstring).

    Returns frames u8[n,H,W,3] sRGB (byte-identical to ``_scene.render`` away from the band and
    its shadow); mask f32[n,H,W] visible band coverage (fraction of aa x aa subsamples);
    shadow f32[n,H,W] oracle / original scene shading at pixel centres (1 = unshadowed, 1 where
    the pixel centre sees the band); depth f32[n,H,W] z-depth (m) with the band.
    aa: band subsamples per pixel side; shadow_rays: rays over the light's disk; roughness:
    GGX perceptual roughness (alpha = roughness^2), None: the kind's built-in material's
    (stages/splat/_material.py: 0.4 for the metals); seed: the bead kinds' colours, as
    splat.seed. The bead kinds are dielectrics (F0 0.04) with each bead's own texture.
    """
    from concurrent.futures import ThreadPoolExecutor

    from stages.splat._material import BUILTIN
    if kind not in ORACLE_KINDS:
        raise ValueError(f"render_oracle supports {', '.join(ORACLE_KINDS)}, got {kind!r}")
    if roughness is None:
        roughness = BUILTIN[kind].roughness
    if not 0 <= t0 <= t1 <= p.frames:
        raise ValueError(f"frame range [{t0}, {t1}) outside [0, {p.frames})")
    if not (math.isfinite(inner_radius) and inner_radius > S.wrist_radius()):
        raise ValueError(f"inner_radius must exceed the wrist radius {S.wrist_radius():.4f} m")
    with S._CLIP_LOCK:
        c = S._clip(p)
    if kind in BEAD_KINDS:
        band = _beads(kind, inner_radius, int(seed))
        metal = band.colour
    else:
        band, metal = _Band(inner_radius), _METALS[kind]
    n, H, W = t1 - t0, p.height, p.width
    out = {"frames": np.empty((n, H, W, 3), np.uint8), "mask": np.empty((n, H, W), np.float32),
           "shadow": np.empty((n, H, W), np.float32), "depth": np.empty((n, H, W), np.float32)}
    keys = ("frames", "mask", "shadow", "depth")
    with ThreadPoolExecutor(max_workers=max(1, min(S._THREADS, n))) as ex:
        for k0 in range(0, n, 4 * S._THREADS):
            ts = range(t0 + k0, min(t1, t0 + k0 + 4 * S._THREADS))
            res = ex.map(lambda t: _oracle_frame(c, t, band, int(aa), int(shadow_rays),
                                                 float(roughness), metal), ts)
            for k, r in zip(range(k0, n), res):
                for key, v in zip(keys, r):
                    out[key][k] = v
    out["bracelet_pose"] = S.bracelet_poses(p)[t0:t1]
    return out
