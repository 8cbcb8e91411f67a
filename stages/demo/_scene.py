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
"""
from __future__ import annotations

import functools
import threading
import math
import os
from dataclasses import dataclass

import numpy as np

from stages.common.colour import srgb_to_linear


@dataclass(frozen=True)
class SceneParams:
    """Clip parameters (hashable; per-params data is cached)."""
    frames: int = 96
    width: int = 640
    height: int = 480
    fps: float = 30.0
    seed: int = 0
    fov_deg: float = 60.0     # horizontal field of view
    supersample: int = 2      # colour anti-aliasing factor at geometric edges (1 = off)


# ----------------------------------------------------------------------------- constants
_R0 = 0.0315            # cone radius at z = 0 (m)
_TAPER = 0.042          # dr / d(-z): 3.15 cm at the wrist -> 4.2 cm at z = -0.25 (elbow)
_Z_END = -0.40          # cone end past the elbow (always off-screen)
_BRACELET_Z = -0.015    # bracelet centre on the arm axis (arm-local z, m)

_L_DIR_W = np.array([-0.30, 0.50, 0.81]) / np.linalg.norm([-0.30, 0.50, 0.81])
_L_COLOR, _L_INT = np.array([1.0, 0.95, 0.88]), 1.05
_L_ANG = math.radians(2.5)                     # angular radius of the light (soft shadows)
_AMB_SKY = np.array([0.19, 0.19, 0.205])       # ambient received by an up-facing normal
_AMB_GROUND = np.array([0.12, 0.09, 0.065])    # ... by a down-facing normal (table bounce)
_WRAP = np.array([0.45, 0.28, 0.22])           # per-channel wrap lighting (subsurface-like)
_LUM = np.array([0.2126, 0.7152, 0.0722])      # Rec.709 luminance weights
_NOISE_DN = 0.9                                # sensor noise std in 8-bit sRGB units
_WALL_Y = 1.5                                  # far wall y = 1.5 m (if a ray misses the table)
_THREADS = min(2, os.cpu_count() or 1)         # frames rendered concurrently

_TARGET = np.array([0.035, 0.0, 0.045])        # camera look-at point (world, m)
_CAM_DIST, _CAM_EL, _CAM_AZ = 0.48, math.radians(52.0), math.radians(8.0)
_WRIST_W = np.array([0.0, 0.0, 0.095])         # nominal wrist centre (world, m)
_PITCH0 = math.radians(7.0)                    # arm axis rises toward the hand

_SKIN_SRGB = ((236, 192, 165), (226, 174, 142), (204, 146, 110),
              (176, 118, 84), (132, 88, 62), (96, 64, 46))
_WOOD_SRGB = (((196, 150, 102), (146, 100, 60)),    # oak (early, late wood)
              ((140, 96, 64), (84, 54, 34)),        # walnut
              ((182, 118, 76), (128, 74, 44)))      # cherry


# ----------------------------------------------------------------------------- small math
def _srgb_to_lin(c):
    """8-bit sRGB triple -> f64 linear RGB."""
    return srgb_to_linear(np.asarray(c, float) / 255.0)


def _smooth(x, e0, e1):
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _pw(x, n: int):
    """x ** n for a positive int n by repeated squaring (much faster than np.power)."""
    out, sq = None, x
    while n:
        if n & 1:
            out = sq if out is None else out * sq
        n >>= 1
        sq = sq * sq if n else sq
    return out


def _rotvec(v):
    """f64[3,3] rotation for rotation vector v (rad), Rodrigues."""
    v = np.asarray(v, float)
    th = float(np.linalg.norm(v))
    if th < 1e-15:
        return np.eye(3)
    k = v / th
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(th) * kx + (1.0 - math.cos(th)) * kx @ kx


def _rt(R, t):
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = R, t
    return M


def _norm3(x, y, z):
    n = np.sqrt(x * x + y * y + z * z) + 1e-30
    return x / n, y / n, z / n


def _xf(M, x, y, z):
    """M @ (x, y, z) for a 3x3 matrix M and component arrays / scalars (dtype of x kept)."""
    m = np.asarray(M).tolist()
    return tuple(m[i][0] * x + m[i][1] * y + m[i][2] * z for i in range(3))


def _dot(a, x, y, z):
    return a[0] * x + a[1] * y + a[2] * z


# ----------------------------------------------------------------------------- geometry
def arm_radius_at(z):
    """f64[...] arm (cone) radius in m at arm-local z (m); the cone spans z in [-0.40, 0]."""
    return _R0 - _TAPER * np.asarray(z, dtype=np.float64)


def wrist_radius() -> float:
    """Arm radius (m) at the bracelet position (arm-local z = -0.015): ~0.0321."""
    return float(arm_radius_at(_BRACELET_Z))


def bracelet_offset() -> np.ndarray:
    """f64[4,4] bracelet-to-arm: pure translation 1.5 cm from the wrist centre toward the elbow."""
    return _rt(np.eye(3), [0.0, 0.0, _BRACELET_Z])


class _Prim:
    """One analytic primitive in arm-local metres.

    kind 'cone': the forearm (axis a -> b, radii ra -> rb); 'ell': ellipsoid (a = centre f64[3],
    b = semi-axes f64[3]); 'rc': round cone = convex hull of spheres (a, ra), (b, rb) (tapered
    capsule).  finger: 0..3 index..little, 4 thumb, -1 none; seg: 0 proximal, 1 distal.
    """

    def __init__(self, kind, a, b, ra=0.0, rb=0.0, finger=-1, seg=-1):
        self.kind, self.a, self.b = kind, np.asarray(a, float), np.asarray(b, float)
        self.ra, self.rb, self.finger, self.seg = ra, rb, finger, seg
        r = 0.0 if kind == "ell" else max(ra, rb)
        lo, hi = (self.a - self.b, self.a + self.b) if kind == "ell" else (
            np.minimum(self.a, self.b), np.maximum(self.a, self.b))
        self.corners = np.array([[x, y, z] for x in (lo[0] - r, hi[0] + r)
                                 for y in (lo[1] - r, hi[1] + r) for z in (lo[2] - r, hi[2] + r)])


def _dir(spread_deg, curl_deg):
    s, c = math.radians(spread_deg), math.radians(curl_deg)
    return np.array([math.sin(s) * math.cos(c), math.sin(c), math.cos(s) * math.cos(c)])


_PALM = 2           # index of the palm ellipsoid in _prims(); the knuckle ridge is _PALM + 1


@functools.lru_cache(maxsize=1)
def _prims():
    """tuple[_Prim]: forearm cone, wrist cap, palm, knuckle ridge, thenar pad, 4 two-segment
    fingers, two-segment thumb (all arm-local m)."""
    P = [_Prim("cone", (0, 0, _Z_END), (0, 0, 0), float(arm_radius_at(_Z_END)), _R0),
         _Prim("ell", (0, 0, 0), (_R0, _R0, 0.055)),                    # wrist cap
         _Prim("ell", (0.0, -0.010, 0.064), (0.041, 0.0145, 0.060)),     # palm
         _Prim("ell", (0.0, -0.0088, 0.106), (0.040, 0.0104, 0.022)),    # knuckle ridge
         _Prim("ell", (0.022, 0.002, 0.046), (0.017, 0.012, 0.030))]     # thenar pad
    #        x      r       l1     l2     spread curl1 curl2   (index .. little)
    fing = ((0.027, 0.0093, 0.043, 0.040, 2.0, 9.0, 28.0),
            (0.0090, 0.0097, 0.047, 0.044, 0.0, 11.0, 31.0),
            (-0.0090, 0.0092, 0.044, 0.041, -2.0, 12.0, 34.0),
            (-0.0260, 0.0082, 0.036, 0.032, -5.0, 14.0, 37.0))
    for i, (x, r, l1, l2, sp, c1, c2) in enumerate(fing):
        a = np.array([x, -0.0098, 0.096 + 0.022 * math.sqrt(1.0 - (x / 0.043) ** 2)])
        b = a + l1 * _dir(sp, c1)
        P.append(_Prim("rc", a, b, r, 0.88 * r, i, 0))
        P.append(_Prim("rc", b, b + l2 * _dir(sp * 1.2, c2), 0.88 * r, 0.74 * r, i, 1))
    a = np.array([0.029, 0.002, 0.036])
    b = a + 0.042 * np.array([0.45, 0.33, 0.83]) / np.linalg.norm([0.45, 0.33, 0.83])
    c = b + 0.034 * np.array([0.12, 0.30, 0.95]) / np.linalg.norm([0.12, 0.30, 0.95])
    return tuple(P + [_Prim("rc", a, b, 0.0120, 0.0102, 4, 0),
                      _Prim("rc", b, c, 0.0102, 0.0086, 4, 1)])


def _hit_sphere(c, r, o, dx, dy, dz):
    """f64[...] first-hit parameter of rays o + t d with sphere (c, r), inf if none."""
    ox, oy, oz = o - c
    a = dx * dx + dy * dy + dz * dz
    b = ox * dx + oy * dy + oz * dz
    disc = b * b - a * (ox * ox + oy * oy + oz * oz - r * r)
    t = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
    return np.where((disc > 0) & (t > 0), t, np.inf)


def _hit(pr, o, dx, dy, dz):
    """f64[...] first-hit ray parameter (inf if none) of rays o + t d (arm-local; o f64[3],
    d unnormalised components f64[...]); with camera rays (x/z, y/z, 1) t is the z-depth."""
    if pr.kind == "ell":
        return _hit_sphere(np.zeros(3), 1.0, (o - pr.a) / pr.b, dx / pr.b[0], dy / pr.b[1],
                           dz / pr.b[2])
    with np.errstate(invalid="ignore", divide="ignore"):
        if pr.kind == "cone":
            q0 = _R0 - _TAPER * o[2]
            A = dx * dx + dy * dy - _TAPER * _TAPER * dz * dz
            B = 2.0 * (o[0] * dx + o[1] * dy + _TAPER * q0 * dz)
            disc = B * B - 4.0 * A * (o[0] ** 2 + o[1] ** 2 - q0 * q0)
            t = (-B - np.sqrt(np.maximum(disc, 0.0))) / (2.0 * A)
            z = o[2] + t * dz
            return np.where((disc > 0) & (A > 1e-12) & (t > 0) & (z >= _Z_END) & (z <= 0.0),
                            t, np.inf)
        # round cone (after I. Quilez): tangent-cone body + two end spheres; first hit = min
        dn = np.sqrt(dx * dx + dy * dy + dz * dz)
        u = (dx / dn, dy / dn, dz / dn)
        ba, oa, ra, rr = pr.b - pr.a, o - pr.a, pr.ra, pr.ra - pr.rb
        m0, m1, m5 = ba @ ba, ba @ oa, oa @ oa
        m2, m3 = _dot(ba, *u), _dot(oa, *u)
        d2 = m0 - rr * rr
        k2 = d2 - m2 * m2
        k1 = d2 * m3 - m1 * m2 + m2 * rr * ra
        h = k1 * k1 - (d2 * m5 - m1 * m1 + 2.0 * m1 * rr * ra - m0 * ra * ra) * k2
        t = (-np.sqrt(np.maximum(h, 0.0)) - k1) / np.maximum(k2, 1e-30)
        y = m1 - ra * rr + t * m2
        t = np.where((h > 0) & (t > 0) & (y > 0) & (y < d2), t / dn, np.inf)
        t = np.minimum(t, _hit_sphere(pr.a, pr.ra, o, dx, dy, dz))
        return np.minimum(t, _hit_sphere(pr.b, pr.rb, o, dx, dy, dz))


def _normal(pr, px, py, pz):
    """Unit outward normal (3 x f64[N], arm-local) of primitive pr at surface points p."""
    if pr.kind == "cone":
        return _norm3(px, py, _TAPER * (_R0 - _TAPER * pz))
    qx, qy, qz = px - pr.a[0], py - pr.a[1], pz - pr.a[2]
    if pr.kind == "ell":
        return _norm3(qx / pr.b[0] ** 2, qy / pr.b[1] ** 2, qz / pr.b[2] ** 2)
    ba, rr = pr.b - pr.a, pr.ra - pr.rb
    d2 = ba @ ba - rr * rr
    y = _dot(ba, qx, qy, qz) - pr.ra * rr
    q = np.where(y <= 0, [qx, qy, qz], np.where((y >= d2)[None], [qx - ba[0], qy - ba[1], qz - ba[2]],
                                                 [d2 * qx - ba[0] * y, d2 * qy - ba[1] * y,
                                                  d2 * qz - ba[2] * y]))
    return _norm3(*q)


def _sdist(pr, px, py, pz):
    """Approximate signed distance (m, f64[N]) of arm-local points to primitive pr."""
    if pr.kind == "ell":
        q = np.sqrt(((px - pr.a[0]) / pr.b[0]) ** 2 + ((py - pr.a[1]) / pr.b[1]) ** 2
                    + ((pz - pr.a[2]) / pr.b[2]) ** 2)
        return (q - 1.0) * pr.b.min()
    ba = pr.b - pr.a
    u = np.clip(_dot(ba, px - pr.a[0], py - pr.a[1], pz - pr.a[2]) / (ba @ ba), 0.0, 1.0)
    d = np.sqrt((px - pr.a[0] - u * ba[0]) ** 2 + (py - pr.a[1] - u * ba[1]) ** 2
                + (pz - pr.a[2] - u * ba[2]) ** 2) - (pr.ra + (pr.rb - pr.ra) * u)
    return np.maximum(d, pz) if pr.kind == "cone" else d


def _vis(pr, px, py, pz, l):
    """[N] soft visibility (0 = umbra .. 1 = lit) of light direction l (unit f64[3], arm-local)
    from points p (arrays, dtype kept) against primitive pr: closest approach of the shadow ray
    to the primitive, penumbra width from the light's angular radius."""
    a = pr.a.tolist()
    if pr.kind == "ell":
        s = pr.b.tolist()
        m = l / pr.b
        ml = float(np.linalg.norm(m))
        m = (m / ml).tolist()
        qx, qy, qz = (px - a[0]) / s[0], (py - a[1]) / s[1], (pz - a[2]) / s[2]
        sp = np.maximum(-_dot(m, qx, qy, qz), 0.0)
        wx, wy, wz = qx + sp * m[0], qy + sp * m[1], qz + sp * m[2]
        D = np.sqrt(wx * wx + wy * wy + wz * wz) + 1e-12
        scale = np.sqrt((wx * s[0]) ** 2 + (wy * s[1]) ** 2 + (wz * s[2]) ** 2) / D
        h, dist = (D - 1.0) * scale, sp / ml
    else:   # cone or round cone: segment a -> b with linearly varying radius (Ericson's closest
        ba = pr.b - pr.a          # points between the ray s >= 0 and the segment u in [0, 1])
        e, bb, ba, l = float(ba @ ba), float(l @ ba), ba.tolist(), l.tolist()
        rx, ry, rz = px - a[0], py - a[1], pz - a[2]
        f, c = _dot(ba, rx, ry, rz), _dot(l, rx, ry, rz)
        s = np.maximum((bb * f - c * e) / max(e - bb * bb, 1e-12), 0.0)
        u = (bb * s + f) / e
        s = np.where(u < 0, np.maximum(-c, 0.0), np.where(u > 1, np.maximum(bb - c, 0.0), s))
        u = np.clip(u, 0.0, 1.0)
        D = np.sqrt((rx + s * l[0] - u * ba[0]) ** 2 + (ry + s * l[1] - u * ba[1]) ** 2
                    + (rz + s * l[2] - u * ba[2]) ** 2)
        h, dist = D - (pr.ra + (pr.rb - pr.ra) * u), s
    return _smooth(h / (dist * math.tan(_L_ANG) + 2e-4), -1.0, 1.0)


def _table_ao(px, py, pz, n):
    """f64[N] ambient occlusion of table points (arm-local) with normal n (f64[3] arm-local) by
    the forearm (cylinder view factor) and the palm (sphere view factor)."""
    zc = np.clip(pz, _Z_END, 0.0)
    F = arm_radius_at(zc) * np.maximum(-(px * n[0] + py * n[1]) + (zc - pz) * n[2], 0) / (
        px * px + py * py + (zc - pz) ** 2 + 1e-9)
    c, s = _prims()[_PALM].a, _prims()[_PALM].b
    d = (c[0] - px, c[1] - py, c[2] - pz)
    F = F + s[0] * s[2] * np.maximum(_dot(n, *d), 0) / (d[0] ** 2 + d[1] ** 2 + d[2] ** 2 + 1e-9) ** 1.5
    return np.clip(1.0 - 0.8 * F, 0.3, 1.0)


# ----------------------------------------------------------------------------- camera, motion
def intrinsics(p: SceneParams) -> np.ndarray:
    """f64[3,3] pinhole K in pixels: fx = fy from the horizontal FOV, c = ((W-1)/2, (H-1)/2)."""
    f = 0.5 * p.width / math.tan(math.radians(p.fov_deg) / 2.0)
    return np.array([[f, 0, (p.width - 1) / 2.0], [0, f, (p.height - 1) / 2.0], [0, 0, 1.0]])


def _nominal_camera():
    """(R f64[3,3] world-to-camera rotation, C f64[3] camera centre in world, m)."""
    back = np.array([math.sin(_CAM_AZ) * math.cos(_CAM_EL), -math.cos(_CAM_AZ) * math.cos(_CAM_EL),
                     math.sin(_CAM_EL)])
    x = np.cross(-back, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(-back, x), -back]), _TARGET + _CAM_DIST * back


@functools.lru_cache(maxsize=8)
def _camera_poses(frames: int, seed: int) -> np.ndarray:
    """f64[T,4,4] world-to-camera with a seeded, smoothed random-walk shake (rot + trans),
    drawn for the whole clip at once so each frame is a fixed function of (seed, T, t)."""
    rng = np.random.default_rng([seed, 101])
    k = np.array([0.25, 0.5, 0.25])
    walk = np.cumsum(rng.normal(0.0, 1.0, (frames + 2, 6)) * ([math.radians(0.035)] * 3
                                                              + [0.00025] * 3), axis=0)
    walk = np.stack([np.convolve(walk[:, i], k, "valid") for i in range(6)], 1)
    R0, C0 = _nominal_camera()
    out = np.empty((frames, 4, 4))
    for t in range(frames):
        R = (R0.T @ _rotvec(walk[t, :3])).T
        out[t] = _rt(R, -R @ (C0 + walk[t, 3:]))
    return out


def _roll(frames: int) -> np.ndarray:
    """f64[T] rotation of the arm about its own axis (rad): 35 deg * sin(2 pi t / (T-1))."""
    return math.radians(35.0) * np.sin(2.0 * math.pi * np.arange(frames) / max(frames - 1, 1))


@functools.lru_cache(maxsize=8)
def _arm_world(frames: int, seed: int) -> np.ndarray:
    """f64[T,4,4] arm-to-world: roll about the axis, rigid bend (yaw +-6 deg, pitch +-3 deg)
    about the elbow, smooth translation (+-1.2 cm); phases seeded."""
    ph = np.random.default_rng([seed, 202]).uniform(0.0, 2.0 * math.pi, 5)
    zl = np.array([math.cos(_PITCH0), 0.0, math.sin(_PITCH0)])
    R0 = np.stack([[0.0, -1.0, 0.0], np.cross(zl, [0.0, -1.0, 0.0]), zl], axis=1)
    elbow = _WRIST_W - 0.25 * zl
    horiz = np.cross([0.0, 0.0, 1.0], zl) / math.cos(_PITCH0)
    out = np.empty((frames, 4, 4))
    for t, u in enumerate(np.arange(frames) / max(frames - 1, 1)):
        sn = [math.sin(2 * math.pi * f * u + ph[i]) for i, f in enumerate((0.75, 1.2, 0.5, 0.8, 1.3))]
        Rb = _rotvec([0.0, 0.0, math.radians(6.0) * sn[0]]) @ _rotvec(-math.radians(3.0) * sn[1] * horiz)
        R = Rb @ R0 @ _rotvec([0.0, 0.0, _roll(frames)[t]])
        out[t] = _rt(R, elbow + Rb @ (_WRIST_W - elbow) + [0.012 * sn[2], 0.010 * sn[3], 0.006 * sn[4]])
    return out


def arm_poses(p: SceneParams) -> np.ndarray:
    """f64[T,4,4] arm-to-camera, m."""
    return np.einsum("tij,tjk->tik", _camera_poses(p.frames, p.seed), _arm_world(p.frames, p.seed))


def bracelet_poses(p: SceneParams) -> np.ndarray:
    """f64[T,4,4] bracelet-to-camera = arm_poses(p) @ bracelet_offset(), m."""
    return arm_poses(p) @ bracelet_offset()


def light(p: SceneParams) -> dict:
    """Directional light + hemispherical ambient (linear RGB).

    direction: f64[3] unit, world frame, from surface toward the light; direction_cam: f64[T,3];
    color: f64[3]; intensity: float; ambient: f64[3] ambient for an up-facing normal (the table);
    extra keys: ambient_ground f64[3] (down-facing normals blend toward it, skin only),
    angular_radius_deg (light size used for the soft shadows).
    """
    Rcw = _camera_poses(p.frames, p.seed)[:, :3, :3]
    return {"direction": _L_DIR_W.copy(), "direction_cam": Rcw @ _L_DIR_W,
            "color": _L_COLOR.copy(), "intensity": float(_L_INT), "ambient": _AMB_SKY.copy(),
            "ambient_ground": _AMB_GROUND.copy(), "angular_radius_deg": math.degrees(_L_ANG)}


# ----------------------------------------------------------------------------- textures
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
        self.lut = (255.0 * np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)
                    + 0.5).astype(np.float32)              # +0.5: rounds on the final truncation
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
