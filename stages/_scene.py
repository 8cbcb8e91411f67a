"""Built-in demo scene: an analytically ray-cast forearm + hand over a wooden table.

Every pixel centre is ray-cast exactly (ray-cone, ray-ellipsoid, ray-capsule, ray-plane), so
depth / normals / skin mask / poses are exact ground truth.  Colour is shaded in linear RGB and
encoded with the exact sRGB transfer function (IEC 61966-2-1), then mild sensor noise is added.

Frames and units (metres, radians inside, degrees only in parameter names ending ``_deg``)
------------------------------------------------------------------------------------------
* World / table frame ``W``: table plane ``z = 0``, ``+z`` up.
* Camera: OpenCV (x right, y down, z forward).  Pixel ``(row i, col j)`` has its centre at image
  coordinate ``(u, v) = (j, i)``; principal point ``((W-1)/2, (H-1)/2)``; ``fx = fy``.
* Arm-local ``A``: origin on the arm axis at the wrist centre, ``+z`` along the axis from the
  elbow toward the hand, ``-y`` = back of the hand (dorsal), ``+x`` = thumb side.  The forearm
  is the truncated cone ``x^2 + y^2 = arm_radius_at(z)^2``, ``z in [-0.40, 0]``.
* Bracelet-local: axis ``+z``, centred; ``bracelet_pose = arm_pose @ bracelet_offset()``.
* Poses are 4x4 object-to-camera matrices; depth is z-depth (not ray length).

Only stdlib / numpy / dataclasses at module top; cv2 is imported inside functions.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SceneParams:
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
_BRACELET_Z = -0.015    # bracelet centre on the arm axis (m, arm-local z)

_L_DIR_W = np.array([-0.35, 0.30, 0.88]) / np.linalg.norm([-0.35, 0.30, 0.88])
_L_COLOR = np.array([1.0, 0.95, 0.88])
_L_INT = 1.05
_L_ANG = math.radians(2.5)                    # angular radius of the light (soft shadows)
_AMB_SKY = np.array([0.19, 0.21, 0.25])       # ambient received by an up-facing normal
_AMB_GROUND = np.array([0.11, 0.085, 0.065])  # ambient received by a down-facing normal
_LUM = np.array([0.2126, 0.7152, 0.0722])
_NOISE_DN = 0.9                               # sensor noise std in 8-bit sRGB units

_TARGET = np.array([0.035, 0.0, 0.045])       # camera look-at point (world, m)
_CAM_DIST, _CAM_EL, _CAM_AZ = 0.48, math.radians(52.0), math.radians(8.0)
_WRIST_W = np.array([0.0, 0.0, 0.095])        # nominal wrist centre (world, m)
_PITCH0 = math.radians(7.0)                   # arm axis rises toward the hand

_SKIN_SRGB = ((236, 192, 165), (226, 174, 142), (204, 146, 110),
              (176, 118, 84), (132, 88, 62), (96, 64, 46))
_WOOD_SRGB = (((196, 150, 102), (146, 100, 60)),    # oak
              ((140, 96, 64), (84, 54, 34)),        # walnut
              ((182, 118, 76), (128, 74, 44)))      # cherry


# ----------------------------------------------------------------------------- small math
def _srgb_to_lin(c):
    c = np.asarray(c, float) / 255.0
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def _smooth(x, e0, e1):
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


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


# ----------------------------------------------------------------------------- geometry
def arm_radius_at(z):
    """f64[...] arm (cone) radius in m at arm-local z (m); the cone spans z in [-0.40, 0]."""
    return _R0 - _TAPER * np.asarray(z, dtype=np.float64)


def wrist_radius() -> float:
    """Arm radius (m) at the bracelet position (arm-local z = -0.015): ~0.0321."""
    return float(arm_radius_at(_BRACELET_Z))


def bracelet_offset() -> np.ndarray:
    """f64[4,4] bracelet-to-arm: pure translation 1.5 cm from the wrist centre toward the elbow."""
    T = np.eye(4)
    T[2, 3] = _BRACELET_Z
    return T


class _Prim:
    """One analytic primitive in arm-local metres.

    kind 'cone': the forearm; 'ell': ellipsoid (a = centre f64[3], b = semi-axes f64[3]);
    'cap': capsule from a to b (f64[3]) with radius r.  finger: 0..3 index..little, 4 thumb.
    """

    def __init__(self, kind, a, b, r=0.0, finger=-1, seg=-1):
        self.kind, self.a, self.b, self.r = kind, np.asarray(a, float), np.asarray(b, float), r
        self.finger, self.seg = finger, seg
        if kind == "cone":
            rm = float(arm_radius_at(_Z_END))
            self.lo, self.hi = np.array([-rm, -rm, _Z_END]), np.array([rm, rm, 0.0])
        elif kind == "ell":
            self.lo, self.hi = self.a - self.b, self.a + self.b
        else:
            self.lo, self.hi = np.minimum(self.a, self.b) - r, np.maximum(self.a, self.b) + r


def _dir(spread_deg, curl_deg):
    s, c = math.radians(spread_deg), math.radians(curl_deg)
    return np.array([math.sin(s) * math.cos(c), math.sin(c), math.cos(s) * math.cos(c)])


@functools.lru_cache(maxsize=1)
def _prims():
    """tuple[_Prim]: forearm cone, wrist cap, palm, thenar pad, 4 two-segment fingers, thumb."""
    P = [_Prim("cone", (0, 0, _Z_END), (0, 0, 0), _R0),
         _Prim("ell", (0, 0, 0), (_R0, _R0, 0.022)),                    # wrist cap
         _Prim("ell", (0.0, -0.009, 0.060), (0.041, 0.0165, 0.060)),     # palm
         _Prim("ell", (0.021, 0.002, 0.040), (0.017, 0.012, 0.030))]     # thenar pad
    #        x      r       l1     l2     spread curl1 curl2   (index .. little)
    fing = ((0.027, 0.0086, 0.042, 0.040, 5.0, 9.0, 34.0),
            (0.009, 0.0090, 0.046, 0.044, 0.0, 11.0, 36.0),
            (-0.009, 0.0085, 0.043, 0.041, -5.0, 12.0, 38.0),
            (-0.026, 0.0075, 0.034, 0.032, -11.0, 14.0, 40.0))
    for i, (x, r, l1, l2, sp, c1, c2) in enumerate(fing):
        zf = 0.060 + 0.060 * math.sqrt(1.0 - (x / 0.041) ** 2)
        a = np.array([x, -0.008, zf - 0.009])
        b = a + l1 * _dir(sp, c1)
        P.append(_Prim("cap", a, b, r, i, 0))
        P.append(_Prim("cap", b, b + l2 * _dir(sp * 1.2, c2), r * 0.93, i, 1))
    a = np.array([0.030, 0.000, 0.030])
    b = a + 0.040 * np.array([0.62, 0.30, 0.72]) / np.linalg.norm([0.62, 0.30, 0.72])
    c = b + 0.033 * np.array([0.30, 0.42, 0.86]) / np.linalg.norm([0.30, 0.42, 0.86])
    P += [_Prim("cap", a, b, 0.0112, 4, 0), _Prim("cap", b, c, 0.0098, 4, 1)]
    return tuple(P)


def _hit(pr, o, dx, dy, dz):
    """f64[...] first-hit ray parameter (inf if none) for rays o + t*d in arm-local frame.

    o: f64[3] ray origin; dx, dy, dz: f64[...] direction components (unnormalised).
    """
    with np.errstate(invalid="ignore", divide="ignore"):
        if pr.kind == "cone":
            q0 = _R0 - _TAPER * o[2]
            A = dx * dx + dy * dy - _TAPER * _TAPER * dz * dz
            B = 2.0 * (o[0] * dx + o[1] * dy + _TAPER * q0 * dz)
            C = o[0] ** 2 + o[1] ** 2 - q0 * q0
            disc = B * B - 4.0 * A * C
            t = (-B - np.sqrt(np.maximum(disc, 0.0))) / (2.0 * A)
            z = o[2] + t * dz
            ok = (disc > 0) & (A > 1e-12) & (t > 0) & (z >= _Z_END) & (z <= 0.0)
        elif pr.kind == "ell":
            s = pr.b
            ox, oy, oz = (o - pr.a) / s
            ex, ey, ez = dx / s[0], dy / s[1], dz / s[2]
            a = ex * ex + ey * ey + ez * ez
            b = ox * ex + oy * ey + oz * ez
            disc = b * b - a * (ox * ox + oy * oy + oz * oz - 1.0)
            t = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
            ok = (disc > 0) & (t > 0)
        else:
            return _hit_capsule(pr, o, dx, dy, dz)
        return np.where(ok, t, np.inf)


def _hit_sphere(c, r, o, dx, dy, dz):
    ox, oy, oz = o - c
    a = dx * dx + dy * dy + dz * dz
    b = ox * dx + oy * dy + oz * dz
    disc = b * b - a * (ox * ox + oy * oy + oz * oz - r * r)
    t = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
    return np.where((disc > 0) & (t > 0), t, np.inf)


def _hit_capsule(pr, o, dx, dy, dz):
    """Capsule = finite cylinder side + two end spheres; first hit of the union = min."""
    ba = pr.b - pr.a
    oa = o - pr.a
    baba, baoa, oaoa = ba @ ba, ba @ oa, oa @ oa
    bard = ba[0] * dx + ba[1] * dy + ba[2] * dz
    rdoa = oa[0] * dx + oa[1] * dy + oa[2] * dz
    rdrd = dx * dx + dy * dy + dz * dz
    A = baba * rdrd - bard * bard
    B = baba * rdoa - baoa * bard
    C = baba * oaoa - baoa * baoa - pr.r * pr.r * baba
    h = B * B - A * C
    t = (-B - np.sqrt(np.maximum(h, 0.0))) / np.maximum(A, 1e-30)
    y = baoa + t * bard
    t = np.where((h > 0) & (t > 0) & (y > 0) & (y < baba), t, np.inf)
    t = np.minimum(t, _hit_sphere(pr.a, pr.r, o, dx, dy, dz))
    return np.minimum(t, _hit_sphere(pr.b, pr.r, o, dx, dy, dz))


def _normal(pr, px, py, pz):
    """Unit outward normal (3 x f64[N], arm-local) of primitive pr at surface points p."""
    if pr.kind == "cone":
        return _norm3(px, py, _TAPER * (_R0 - _TAPER * pz))
    if pr.kind == "ell":
        s2 = pr.b ** 2
        return _norm3((px - pr.a[0]) / s2[0], (py - pr.a[1]) / s2[1], (pz - pr.a[2]) / s2[2])
    ba = pr.b - pr.a
    y = np.clip(((px - pr.a[0]) * ba[0] + (py - pr.a[1]) * ba[1] + (pz - pr.a[2]) * ba[2])
                / (ba @ ba), 0.0, 1.0)
    return _norm3(px - pr.a[0] - y * ba[0], py - pr.a[1] - y * ba[1], pz - pr.a[2] - y * ba[2])


def _sdist(pr, px, py, pz):
    """Approximate signed distance (m, f64[N]) of arm-local points to primitive pr."""
    if pr.kind == "cone":
        return np.maximum(np.hypot(px, py) - arm_radius_at(np.clip(pz, _Z_END, 0.0)), pz)
    if pr.kind == "ell":
        q = np.sqrt(((px - pr.a[0]) / pr.b[0]) ** 2 + ((py - pr.a[1]) / pr.b[1]) ** 2
                    + ((pz - pr.a[2]) / pr.b[2]) ** 2)
        return (q - 1.0) * pr.b.min()
    ba = pr.b - pr.a
    u = np.clip(((px - pr.a[0]) * ba[0] + (py - pr.a[1]) * ba[1] + (pz - pr.a[2]) * ba[2])
                / (ba @ ba), 0.0, 1.0)
    return np.sqrt((px - pr.a[0] - u * ba[0]) ** 2 + (py - pr.a[1] - u * ba[1]) ** 2
                   + (pz - pr.a[2] - u * ba[2]) ** 2) - pr.r


def _vis(pr, px, py, pz, l):
    """f64[N] soft visibility (0 = umbra .. 1 = lit) of light direction l (unit f64[3], arm-local)
    from points p, against primitive pr; penumbra from the light's angular radius."""
    tan_a = math.tan(_L_ANG)
    if pr.kind == "ell":
        s = pr.b
        qx, qy, qz = (px - pr.a[0]) / s[0], (py - pr.a[1]) / s[1], (pz - pr.a[2]) / s[2]
        m = l / s
        ml = float(np.linalg.norm(m))
        m = m / ml
        sp = np.maximum(-(qx * m[0] + qy * m[1] + qz * m[2]), 0.0)
        wx, wy, wz = qx + sp * m[0], qy + sp * m[1], qz + sp * m[2]
        D = np.sqrt(wx * wx + wy * wy + wz * wz) + 1e-12
        scale = np.sqrt((wx * s[0]) ** 2 + (wy * s[1]) ** 2 + (wz * s[2]) ** 2) / D
        h, dist = (D - 1.0) * scale, sp / ml
    else:   # cone (capsule with linearly varying radius) or capsule
        ra = float(arm_radius_at(_Z_END)) if pr.kind == "cone" else pr.r
        ba = pr.b - pr.a
        e, bb = ba @ ba, l @ ba
        rx, ry, rz = px - pr.a[0], py - pr.a[1], pz - pr.a[2]
        f = rx * ba[0] + ry * ba[1] + rz * ba[2]
        c = rx * l[0] + ry * l[1] + rz * l[2]
        s = np.maximum((bb * f - c * e) / max(e - bb * bb, 1e-12), 0.0)
        u = (bb * s + f) / e
        s = np.where(u < 0, np.maximum(-c, 0.0), np.where(u > 1, np.maximum(bb - c, 0.0), s))
        u = np.clip(u, 0.0, 1.0)
        D = np.sqrt((rx + s * l[0] - u * ba[0]) ** 2 + (ry + s * l[1] - u * ba[1]) ** 2
                    + (rz + s * l[2] - u * ba[2]) ** 2)
        h, dist = D - (ra + (pr.r - ra) * u), s
    return _smooth(h / (dist * tan_a + 2e-4), -1.0, 1.0)


def _table_ao(px, py, pz, n):
    """f64[N] ambient occlusion of table points (arm-local) with normal n (f64[3] arm-local) by
    the forearm (cylinder view factor) and the palm (sphere view factor)."""
    u = np.clip((pz - _Z_END) / -_Z_END, 0.0, 1.0)
    zc = _Z_END * (1.0 - u)
    d2 = px * px + py * py + (zc - pz) ** 2 + 1e-9
    F = arm_radius_at(zc) * np.maximum(-(px * n[0] + py * n[1]) + (zc - pz) * n[2], 0) / d2
    c, s = _prims()[2].a, _prims()[2].b
    dx, dy, dz = c[0] - px, c[1] - py, c[2] - pz
    d2 = dx * dx + dy * dy + dz * dz + 1e-9
    F = F + s[0] * s[2] * np.maximum(dx * n[0] + dy * n[1] + dz * n[2], 0) / d2 ** 1.5
    return np.clip(1.0 - 0.8 * F, 0.3, 1.0)


# ----------------------------------------------------------------------------- motion
def intrinsics(p: SceneParams) -> np.ndarray:
    """f64[3,3] pinhole K in pixels: fx = fy from the horizontal FOV, c = ((W-1)/2, (H-1)/2)."""
    f = 0.5 * p.width / math.tan(math.radians(p.fov_deg) / 2.0)
    return np.array([[f, 0, (p.width - 1) / 2.0], [0, f, (p.height - 1) / 2.0], [0, 0, 1.0]])


def _nominal_camera():
    """(R f64[3,3] world-to-camera rotation, C f64[3] camera centre in world, m)."""
    back = np.array([math.sin(_CAM_AZ) * math.cos(_CAM_EL), -math.cos(_CAM_AZ) * math.cos(_CAM_EL),
                     math.sin(_CAM_EL)])
    z = -back
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z]), _TARGET + _CAM_DIST * back


@functools.lru_cache(maxsize=8)
def _camera_poses(frames: int, seed: int) -> np.ndarray:
    """f64[T,4,4] world-to-camera with a seeded, smoothed random-walk shake (rot + trans)."""
    rng = np.random.default_rng([seed, 101])
    k = np.array([0.25, 0.5, 0.25])
    w = np.cumsum(rng.normal(0.0, math.radians(0.035), (frames + 2, 3)), axis=0)
    d = np.cumsum(rng.normal(0.0, 0.00025, (frames + 2, 3)), axis=0)
    w = np.stack([np.convolve(w[:, i], k, "valid") for i in range(3)], 1)
    d = np.stack([np.convolve(d[:, i], k, "valid") for i in range(3)], 1)
    R0, C0 = _nominal_camera()
    out = np.empty((frames, 4, 4))
    for t in range(frames):
        R = (R0.T @ _rotvec(w[t])).T
        out[t] = _rt(R, -R @ (C0 + d[t]))
    return out


def _roll(frames: int) -> np.ndarray:
    """f64[T] rotation of the arm about its own axis (rad): 35 deg * sin(2 pi t / (T-1))."""
    u = np.arange(frames) / max(frames - 1, 1)
    return math.radians(35.0) * np.sin(2.0 * math.pi * u)


@functools.lru_cache(maxsize=8)
def _arm_world(frames: int, seed: int) -> np.ndarray:
    """f64[T,4,4] arm-to-world: roll about the axis, rigid bend about the elbow, translation."""
    ph = np.random.default_rng([seed, 202]).uniform(0.0, 2.0 * math.pi, 5)
    u = np.arange(frames) / max(frames - 1, 1)
    zl = np.array([math.cos(_PITCH0), 0.0, math.sin(_PITCH0)])
    xl = np.array([0.0, -1.0, 0.0])
    R0 = np.stack([xl, np.cross(zl, xl), zl], axis=1)
    elbow = _WRIST_W - 0.25 * zl
    horiz = np.cross([0.0, 0.0, 1.0], zl)
    horiz /= np.linalg.norm(horiz)
    out = np.empty((frames, 4, 4))
    for t in range(frames):
        yaw = math.radians(6.0) * math.sin(2 * math.pi * 0.75 * u[t] + ph[0])
        pitch = math.radians(3.0) * math.sin(2 * math.pi * 1.2 * u[t] + ph[1])
        tr = np.array([0.012 * math.sin(2 * math.pi * 0.5 * u[t] + ph[2]),
                       0.010 * math.sin(2 * math.pi * 0.8 * u[t] + ph[3]),
                       0.006 * math.sin(2 * math.pi * 1.3 * u[t] + ph[4])])
        Rb = _rotvec([0.0, 0.0, yaw]) @ _rotvec(-pitch * horiz)
        R = Rb @ R0 @ _rotvec([0.0, 0.0, _roll(frames)[t]])
        out[t] = _rt(R, elbow + Rb @ (_WRIST_W - elbow) + tr)
    return out


def arm_poses(p: SceneParams) -> np.ndarray:
    """f64[T,4,4] arm-to-camera, m."""
    return np.einsum("tij,tjk->tik", _camera_poses(p.frames, p.seed), _arm_world(p.frames, p.seed))


def bracelet_poses(p: SceneParams) -> np.ndarray:
    """f64[T,4,4] bracelet-to-camera = arm_poses(p) @ bracelet_offset(), m."""
    return arm_poses(p) @ bracelet_offset()


def light(p: SceneParams) -> dict:
    """Directional light + hemispherical ambient (all linear RGB).

    direction: f64[3] unit, world frame, from surface toward the light; direction_cam: f64[T,3];
    color: f64[3]; intensity: float; ambient: f64[3] ambient for an up-facing normal (the table);
    extra: ambient_ground f64[3] (down-facing normals blend toward it), angular_radius_deg.
    """
    Rcw = _camera_poses(p.frames, p.seed)[:, :3, :3]
    return {"direction": _L_DIR_W.copy(), "direction_cam": Rcw @ _L_DIR_W,
            "color": _L_COLOR.copy(), "intensity": float(_L_INT), "ambient": _AMB_SKY.copy(),
            "ambient_ground": _AMB_GROUND.copy(), "angular_radius_deg": math.degrees(_L_ANG)}


# ----------------------------------------------------------------------------- textures
def _fnoise(rng, shape, texel, lam_lo, lam_hi, stretch=(1.0, 1.0)):
    """f32[shape] periodic zero-mean unit-std noise with wavelengths ~[lam_lo, lam_hi] m;
    stretch (row, col) = how many times longer features are along rows / cols."""
    F = np.fft.rfft2(rng.standard_normal(shape))
    fy = np.fft.fftfreq(shape[0], texel)[:, None] * stretch[0]
    fx = np.fft.rfftfreq(shape[1], texel)[None, :] * stretch[1]
    f2 = fy * fy + fx * fx
    n = np.fft.irfft2(F * np.exp(-f2 * lam_lo ** 2) * (1.0 - np.exp(-f2 * lam_hi ** 2)), s=shape)
    return ((n - n.mean()) / (n.std() + 1e-12)).astype(np.float32)


def _blur(img, sr, sc):
    """Periodic Gaussian blur (std sr rows, sc cols, texels) of f32[h,w] via FFT."""
    fy = np.fft.fftfreq(img.shape[0])[:, None]
    fx = np.fft.rfftfreq(img.shape[1])[None, :]
    g = np.exp(-2.0 * math.pi ** 2 * ((fy * sr) ** 2 + (fx * sc) ** 2))
    return np.fft.irfft2(np.fft.rfft2(img) * g, s=img.shape).astype(np.float32)


def _splat(shape, rows, cols, w, sr, sc):
    """f32[shape] sum of periodic Gaussian blobs (peak ~w) at (rows, cols) texels."""
    idx = (rows.astype(np.int64) % shape[0]) * shape[1] + cols.astype(np.int64) % shape[1]
    img = np.bincount(idx, weights=w, minlength=shape[0] * shape[1]).reshape(shape)
    return _blur(img.astype(np.float32), sr, sc) * (2.0 * math.pi * sr * sc)


def _strokes(shape, polys, widths, alphas, pad=24):
    """f32[shape] coverage (0..1) of anti-aliased polylines (list of f64[k,2] (col,row) texels),
    drawn at 2x and area-downsampled; periodic in columns."""
    import cv2
    H, W = shape
    canvas = np.zeros((2 * H, 2 * (W + 2 * pad)), np.float32)
    groups = {}
    for pl, wd, al in zip(polys, widths, alphas):
        groups.setdefault((int(wd), round(float(al), 1)), []).append(
            np.round((pl + [pad, 0]) * 2 * 16).astype(np.int32))
    for (wd, al), pls in groups.items():
        layer = np.zeros(canvas.shape, np.uint8)
        cv2.polylines(layer, pls, False, 255, wd, cv2.LINE_AA, shift=4)
        canvas = np.maximum(canvas, layer.astype(np.float32) * (al / 255.0))
    ext = cv2.resize(canvas, (W + 2 * pad, H), interpolation=cv2.INTER_AREA)
    out = ext[:, pad:W + pad].copy()
    out[:, :pad] = np.maximum(out[:, :pad], ext[:, W + pad:])
    out[:, -pad:] = np.maximum(out[:, -pad:], ext[:, :pad])
    return out


def _walks(rng, n, c0, r0, steps, step, ang0, ang_sd, curl_sd):
    """n random-walk polylines (f64[steps+1,2] (col,row)) starting at (c0, r0) texels."""
    out = []
    for i in range(n):
        a = ang0[i] + np.cumsum(rng.normal(0.0, curl_sd, steps))
        pts = np.cumsum(np.stack([np.cos(a), np.sin(a)], 1) * step[i], axis=0)
        out.append(np.vstack([[0.0, 0.0], pts]) + [c0[i], r0[i]])
    return out


def _pack(alb, oil, height, texel, pad=2, wrap_rows=True):
    """f32[h+2p, w+2p, 6] texture: linear albedo RGB, oiliness, height slopes d/dcol, d/drow."""
    gc = (np.roll(height, -1, 1) - np.roll(height, 1, 1)) / (2 * texel)
    gr = (np.roll(height, -1, 0) - np.roll(height, 1, 0)) / (2 * texel)
    t = np.concatenate([alb, oil[..., None], gc[..., None], gr[..., None]], -1).astype(np.float32)
    t = np.concatenate([t[:, -pad:], t, t[:, :pad]], 1)
    return np.pad(t, ((pad, pad), (0, 0), (0, 0)), mode="wrap" if wrap_rows else "edge")


def _skin_fields(rng, sh, tx, dors):
    """Common skin albedo ingredients on a texel grid: returns (melanin, redness, lum, height)."""
    mott, mott2 = _fnoise(rng, sh, tx, 0.012, 0.05), _fnoise(rng, sh, tx, 0.01, 0.04)
    blot = _fnoise(rng, sh, tx, 0.0018, 0.007)
    fine = _fnoise(rng, sh, tx, 0.0005, 0.0016)
    a = _fnoise(rng, sh, tx, 0.0007, 0.0022, (1.0, 2.0))
    b = _fnoise(rng, sh, tx, 0.0007, 0.0022, (2.0, 1.0))
    cells = np.exp(-(a / 0.22) ** 2) + np.exp(-(b / 0.22) ** 2)     # micro-relief network
    n_p = int(sh[0] * sh[1] * tx * tx * 2.5e5)                        # ~25 pores / cm^2
    pores = _splat(sh, rng.integers(0, sh[0], n_p), rng.integers(0, sh[1], n_p),
                   rng.uniform(0.4, 1.0, n_p), 0.8, 0.8)
    n_f = int(rng.uniform(0.5, 2.0) * sh[0] * sh[1] * tx * tx * 1e4 * (0.3 + dors.mean()))
    rr, cc = rng.integers(0, sh[0], n_f), rng.integers(0, sh[1], n_f)
    keep = rng.random(n_f) < 0.15 + 0.85 * dors[0, cc % sh[1]] if dors.shape[1] > 1 else slice(None)
    rr, cc = rr[keep], cc[keep]
    fr = sum(_splat(sh, rr[k::3], cc[k::3], rng.uniform(0.1, 0.45, rr[k::3].size), sg, sg)
             for k, sg in enumerate((1.3, 2.2, 3.4)))
    n_m = int(rng.integers(2, 6))
    moles = _splat(sh, rng.integers(0, sh[0], n_m), rng.integers(0, sh[1], n_m),
                   rng.uniform(0.8, 1.5, n_m), 4.0, 4.0)
    mel = 0.10 * mott + 0.05 * blot + fr + moles - 0.08 * cells
    red = 0.07 * mott2 + 0.04 * blot
    lum = 0.035 * fine - 0.10 * pores - 0.05 * cells
    height = 2.0e-5 * (0.5 * fine - 1.0 * pores - 0.9 * cells)
    return mel, red, lum, height


def _skin_albedo(tone, mel, red, lum):
    alb = tone * np.exp(-mel[..., None] * np.array([0.75, 1.15, 1.6]))
    alb = alb * (1.0 + red[..., None] * np.array([0.6, -0.25, -0.3])) * (1.0 + lum[..., None])
    return alb.astype(np.float32)


def _tone(seed):
    rng = np.random.default_rng([seed, 303])
    return _srgb_to_lin(_SKIN_SRGB[int(rng.integers(len(_SKIN_SRGB)))]), rng


_SK_TX, _SK_RREF, _SK_Z0, _SK_Z1 = 0.00035, 0.034, -0.41, 0.03


@functools.lru_cache(maxsize=4)
def _forearm_texture(seed: int) -> np.ndarray:
    """f32[nv+4, nu+4, 6] forearm texture in cylindrical coords: cols = angle atan2(y, x) from
    -pi (texel 0.35 mm of arc at r = 3.4 cm), rows = arm-local z from -0.41 m (0.35 mm)."""
    tone, rng = _tone(seed)
    tx = _SK_TX
    nu, nv = int(round(2 * math.pi * _SK_RREF / tx)), int(round((_SK_Z1 - _SK_Z0) / tx))
    sh = (nv, nu)
    th = (np.arange(nu) + 0.5) / nu * 2 * math.pi - math.pi
    dors = np.clip(-np.sin(th), 0, 1)[None, :] ** 0.7          # 1 on the back of the arm
    vol = np.clip(np.sin(th), 0, 1)[None, :]
    mel, red, lum, height = _skin_fields(rng, sh, tx, dors)
    mel = mel - 0.12 * vol
    # veins: long smooth bluish streaks along the axis (inner wrist and back of the forearm)
    nvn = int(rng.integers(4, 8))
    c0 = np.where(rng.random(nvn) < 0.6, 0.75, 0.25) * nu + rng.normal(0, 0.06 * nu, nvn)
    veins = _strokes(sh, _walks(rng, nvn, c0, np.full(nvn, nv - 1.0), 60, np.full(nvn, 9.0),
                                np.full(nvn, -math.pi / 2) + rng.normal(0, 0.15, nvn), 0.0, 0.06),
                     [5] * nvn, rng.uniform(0.5, 1.0, nvn))
    veins = _blur(veins, 4.0, 4.0) * _smooth(np.arange(nv)[:, None], nv * 0.35, nv * 0.85)
    # hair: short dark strokes on the back of the forearm, flowing toward the wrist
    n_h = int(rng.uniform(4000, 9000))
    hc = rng.integers(0, nu, n_h).astype(float)
    hc = hc[rng.random(n_h) < dors[0, hc.astype(int)] ** 1.5]
    hr = rng.uniform(0, nv * 0.93, hc.size)
    n_h = hc.size
    hairs = _walks(rng, n_h, hc, hr, 3, rng.uniform(2.5, 6.5, n_h),
                   math.pi / 2 + rng.normal(0.25, 0.35, n_h), 0.0, 0.15)
    hair = _strokes(sh, hairs, [1] * n_h, rng.choice([0.3, 0.5, 0.7], n_h))
    # wrist creases (volar side, near the hand)
    cr = []
    for zc in (0.004, 0.010):
        r = (zc - _SK_Z0) / tx + rng.normal(0, 1.0, 40).cumsum() * 0.3
        cr.append(np.stack([np.linspace(0.55 * nu, 0.95 * nu, 40), r], 1))
    crease = _strokes(sh, cr, [2, 2], [0.8, 0.6])
    alb = _skin_albedo(tone, mel, red, lum - 0.25 * crease)
    alb *= 1.0 - veins[..., None] * np.array([0.16, 0.08, -0.02], np.float32)
    hair_col = tone * np.array([0.10, 0.08, 0.07]) * rng.uniform(0.6, 1.4)
    alb = alb * (1 - hair[..., None]) + hair[..., None] * hair_col.astype(np.float32)
    oil = np.clip(0.8 + 0.3 * _fnoise(rng, sh, tx, 0.004, 0.02), 0.2, 1.3) * (1 - 0.6 * hair)
    height = height - 6e-5 * crease + 4e-5 * veins
    return _pack(alb, oil, height, tx, wrap_rows=False)


_HD_TX, _HD_N = 0.0003, 560


@functools.lru_cache(maxsize=4)
def _hand_texture(seed: int) -> np.ndarray:
    """f32[N+4, N+4, 6] periodic hand texture (texel 0.3 mm) for triplanar mapping."""
    tone, rng = _tone(seed)
    rng = np.random.default_rng([seed, 313])
    sh = (_HD_N, _HD_N)
    mel, red, lum, height = _skin_fields(rng, sh, _HD_TX, np.full((1, 1), 0.6))
    alb = _skin_albedo(tone * np.array([1.02, 0.97, 0.96]), 0.8 * mel, red + 0.04, lum)
    oil = np.clip(0.8 + 0.3 * _fnoise(rng, sh, _HD_TX, 0.004, 0.02), 0.2, 1.3)
    return _pack(alb, oil, height, _HD_TX)


_TB_TX, _TB_ANG = 0.0008, math.radians(-18.0)


def _table_uv(X, Y):
    """Table texture coordinates (m): world (X, Y) rotated so planks run at an angle."""
    c, s = math.cos(_TB_ANG), math.sin(_TB_ANG)
    return c * X - s * Y, s * X + c * Y


def _table_bounds(p):
    """(x0, y0, nx, ny): region of the rotated table coords seen by the nominal camera (+margin)."""
    R, C = _nominal_camera()
    K = intrinsics(p)
    corners = [(0, 0), (p.width - 1, 0), (0, p.height - 1), (p.width - 1, p.height - 1)]
    pts = []
    for u, v in corners:
        d = R.T @ np.linalg.solve(K, [u, v, 1.0])
        t = -C[2] / d[2] if d[2] < -1e-3 else 3.0
        pts.append(C[:2] + min(t, 3.0 / np.linalg.norm(d)) * d[:2])
    a, b = _table_uv(*np.array(pts).T)
    x0, x1, y0, y1 = a.min() - 0.08, a.max() + 0.08, b.min() - 0.08, b.max() + 0.08
    tx = max(_TB_TX, (x1 - x0) / 2600, (y1 - y0) / 2600)
    return round(x0, 3), round(y0, 3), int((x1 - x0) / tx), int((y1 - y0) / tx), tx


@functools.lru_cache(maxsize=4)
def _table_texture(seed, x0, y0, nx, ny, tx):
    """list of 3 mip levels, f32[h,w,6]: wood-plank albedo, gloss, height slopes (texel tx m)."""
    import cv2
    rng = np.random.default_rng([seed, 404])
    early, late = (_srgb_to_lin(c) for c in _WOOD_SRGB[int(rng.integers(len(_WOOD_SRGB)))])
    sh = (ny, nx)
    X = x0 + (np.arange(nx) + 0.5)[None, :] * tx
    Y = y0 + (np.arange(ny) + 0.5)[:, None] * tx
    wp, yoff = rng.uniform(0.11, 0.16), rng.uniform(0, 0.16)
    j = np.floor((Y - yoff) / wp).astype(int)
    j0 = j.min()
    nb = j.max() - j0 + 1
    joint = rng.uniform(X.min(), X.max() + 0.4, nb)          # butt joint x per plank
    board = 2 * (j - j0) + (X > joint[j - j0])
    nbd = 2 * nb
    sp = rng.uniform(0.0025, 0.006, nbd)[board]
    cv = (rng.uniform(0.3, 1.5, nbd) * (rng.random(nbd) < 0.7))[board]
    xc = rng.uniform(X.min(), X.max(), nbd)[board]
    off = rng.uniform(0, 1, nbd)[board]
    tilt = rng.normal(0, 0.02, nbd)[board]
    tint = rng.uniform(0.85, 1.12, (nbd, 1)) * rng.uniform(0.95, 1.05, (nbd, 3))
    yl = Y - (yoff + j * wp)
    g = (yl + tilt * X + cv * (X - xc) ** 2 + 0.012 * _fnoise(rng, sh, tx, 0.06, 0.3, (1, 4))
         + 0.0015 * _fnoise(rng, sh, tx, 0.006, 0.025, (1, 6)))
    r = np.mod(g / sp + off, 1.0)
    lw = np.exp(-((r - 0.78) / 0.08) ** 2) + 0.5 * _smooth(r, 0.55, 0.8) * (1 - _smooth(r, 0.8, 1))
    fib = _fnoise(rng, sh, tx, 0.0009, 0.004, (1, 14))
    n_p = int(nx * ny * tx * tx * 3e4)
    pores = _splat(sh, rng.integers(0, ny, n_p), rng.integers(0, nx, n_p),
                   rng.uniform(0.3, 1.0, n_p), 0.7, 2.5)
    seam = np.exp(-(np.minimum(yl, wp - yl) / 0.0007) ** 2)
    seam = np.maximum(seam, np.exp(-((X - joint[j - j0]) / 0.0007) ** 2))
    a = np.clip(0.7 * lw + 0.1 * _fnoise(rng, sh, tx, 0.01, 0.05, (1, 5)), 0, 1)[..., None]
    alb = (early * (1 - a) + late * a) * tint[board]
    alb *= ((1 + 0.07 * fib - 0.3 * pores) * (1 - 0.75 * seam))[..., None]
    gloss = np.clip(0.85 + 0.2 * _fnoise(rng, sh, tx, 0.01, 0.06) - 0.5 * pores - seam, 0, 1.2)
    height = -4e-4 * seam - 3e-5 * pores + 1e-5 * fib
    lev = [_pack(alb.astype(np.float32), gloss, height, tx, pad=0)]
    for _ in range(2):
        lev.append(cv2.resize(lev[-1], None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA))
    return lev


def _sample(tex, x, y):
    """Bilinear-sample f32[h,w,C] tex at texel coords x = col, y = row (f64[...]) -> f32[...,C]."""
    import cv2
    shp, n = x.shape, x.size
    if n == 0:
        return np.zeros(shp + (tex.shape[2],), np.float32)
    cols = 1024
    rows = -(-n // cols)
    mx = np.zeros(rows * cols, np.float32)
    my = np.zeros(rows * cols, np.float32)
    mx[:n], my[:n] = x.ravel(), y.ravel()
    out = cv2.remap(tex, mx.reshape(rows, cols), my.reshape(rows, cols), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(-1, tex.shape[2])[:n].reshape(shp + (tex.shape[2],))
