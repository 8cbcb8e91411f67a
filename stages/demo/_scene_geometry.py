"""Demo scene model: clip parameters, constants, the analytic arm + hand primitives, camera,
motion and light (no rendering, no textures).

Units: metres; radians inside, degrees only in names ending ``_deg``.
* World / table frame: table plane ``z = 0``, ``+z`` up.
* Camera: OpenCV (x right, y down, z forward); ``intrinsics(p)`` f64[3,3] px, ``fx = fy``,
  principal point ``((W-1)/2, (H-1)/2)``.
* Arm-local: origin on the arm axis at the wrist centre, ``+z`` along the axis from the elbow
  toward the hand, ``-y`` = back of the hand (dorsal), ``+x`` = thumb side.  The forearm is the
  truncated cone ``x^2 + y^2 = arm_radius_at(z)^2``, ``z in [-0.40, 0]``; ``_prims()`` adds the
  wrist cap, palm, knuckle ridge, thenar pad, fingers and thumb (ellipsoids and round cones).
  ``_hit`` / ``_normal`` / ``_sdist`` / ``_vis``: exact ray hits (ray parameter = z-depth for
  camera rays (x/z, y/z, 1)), unit normals, signed distances and soft light visibility.
* Bracelet-local: axis ``+z``, centred; ``bracelet_pose = arm_pose @ bracelet_offset()``.
* Poses are f64[T,4,4] object-to-camera matrices (``arm_poses``, ``bracelet_poses``), each frame a
  fixed function of (seed, frames, t); ``light(p)`` the directional light + ambient, linear RGB.
Small vectorised helpers work on component arrays (3 x f64[...]) and keep their dtype.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from stages.common.colour import LUMA64, srgb_to_linear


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
_LUM = LUMA64                                  # Rec.709 luminance weights (f64)

_TARGET = np.array([0.035, 0.0, 0.045])        # camera look-at point (world, m)
_CAM_DIST, _CAM_EL, _CAM_AZ = 0.48, math.radians(52.0), math.radians(8.0)
_WRIST_W = np.array([0.0, 0.0, 0.095])         # nominal wrist centre (world, m)
_PITCH0 = math.radians(7.0)                    # arm axis rises toward the hand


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
