"""Scene-lit materials for relight: GGX microfacet specular with Schlick Fresnel under the light
the frame itself shows (issue 14, item 3).

Units: shading units, as decompose's shading S: the linear value a white Lambertian surface
shows (S = E / pi for irradiance E). relight's order-2 SH fit `coef` f64[9,3] is in those
units. From it:

* the dominant light as a directional light (direction d, intensity I: a white surface facing
  it shows I), its SH part removed, leaving an ambient irradiance that is >= 0 everywhere;
* the ambient's radiance SH, L_lm = pi / A_l * S_lm (A_l = pi, 2 pi / 3, pi / 4: the clamped
  cosine's bands, Ramamoorthi & Hanrahan 2001);
* the environment in the directions the camera sees (reflections toward the scene): the
  blurred frame mapped onto a sphere of radius `env_distance` around the bracelet.

The bracelet then shows, per pixel, with F0 = mix(0.04, base, metallic):

    diffuse  (1 - metallic) x relight's diffuse shading (the SH irradiance at n)
    direct   I * pi * D(h) G(l, v) F(v.h) / (4 n.v)               (GGX, Smith-Schlick, Schlick)
    ambient  L_env(r, roughness) * (F0 * A + B)                   (split sum, Karis 2013)

r the mirror direction of the view about n; L_env the environment pre-filtered by the GGX lobe
(SH bands attenuated, the frame blurred by the lobe's footprint); A, B the pre-integrated
environment BRDF, tabulated once by importance sampling. The
highlights follow the pose: r and h follow the rendered normals.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from stages.enhance.relight import _fibonacci, dominant_direction, sh9

A_BAND = np.array([1.0, 2.0 / 3.0, 2.0 / 3.0, 2.0 / 3.0] + [0.25] * 5)  # A_l / pi per coefficient
L_BAND = np.array([0, 1, 1, 1, 2, 2, 2, 2, 2])
DIELECTRIC_F0 = 0.04


def split_directional(coef: np.ndarray):
    """(d f64[3], I f64[3], ambient f64[9,3]): the dominant light of SH irradiance coef as a
    directional light (direction d toward the light, intensity I >= 0 per channel) fitted to
    the order-1 and order-2 bands, and the rest, scaled back until the ambient irradiance is
    >= 0 in every direction."""
    coef = np.asarray(coef, np.float64).reshape(9, -1)
    d = dominant_direction(coef)
    c = math.pi * A_BAND * sh9(d[None])[0]              # f64[9] SH of I=1 along d
    w = c[1:]
    intensity = np.maximum((coef[1:] * w[:, None]).sum(0) / max(float(w @ w), 1e-12), 0.0)
    basis = sh9(_fibonacci(600))
    for k in np.linspace(1.0, 0.0, 21):                 # the largest share that leaves E >= 0
        amb = coef - k * intensity[None, :] * c[:, None]
        if (basis @ amb).min() >= -1e-6 * max(float(np.abs(coef[0]).max()), 1e-9):
            return d, k * intensity, amb
    return d, np.zeros(coef.shape[1]), coef


def radiance_sh(irradiance: np.ndarray, roughness: float = 0.0) -> np.ndarray:
    """f64[9,C] radiance SH of an irradiance SH (shading units), pre-filtered by a GGX lobe of
    the given roughness (bands attenuated as a Phong lobe of exponent 2 / alpha^2 - 2)."""
    alpha = max(roughness, 1e-3) ** 2
    s = max(2.0 / (alpha * alpha) - 2.0, 1.0)
    att = np.exp(-(L_BAND ** 2) / (2.0 * s))
    return np.asarray(irradiance, np.float64) / A_BAND[:, None] * att[:, None]


@lru_cache(maxsize=1)
def _env_brdf_table(n_rough: int = 32, n_ndv: int = 32, samples: int = 512):
    """f64[2, n_rough, n_ndv]: the split-sum scale A and bias B of GGX (Smith-Schlick G with
    k = alpha / 2, Schlick Fresnel) for roughness and n.v on uniform grids over [0, 1]:
    the integral over the lobe, importance-sampled at Hammersley points (deterministic)."""
    i = np.arange(samples)
    u1 = (i + 0.5) / samples
    u2 = np.array([int(f"{k:032b}"[::-1], 2) for k in i]) / 2.0 ** 32   # radical inverse
    out = np.zeros((2, n_rough, n_ndv))
    for a, rough in enumerate(np.linspace(0.0, 1.0, n_rough)):
        alpha = max(rough, 0.02) ** 2
        cos_t = np.sqrt((1 - u1) / (1 + (alpha * alpha - 1) * u1))
        sin_t = np.sqrt(1 - cos_t ** 2)
        hx, hz = sin_t * np.cos(2 * math.pi * u2), cos_t
        for b, ndv in enumerate(np.linspace(0.0, 1.0, n_ndv)):
            ndv = max(ndv, 1e-3)
            vx = math.sqrt(1 - ndv * ndv)
            vdh = np.clip(vx * hx + ndv * hz, 0.0, 1.0)
            ndl = 2 * vdh * hz - ndv
            k = alpha / 2
            G = np.where(ndl > 0, (ndl / (ndl * (1 - k) + k)) * (ndv / (ndv * (1 - k) + k)), 0.0)
            gv = G * vdh / np.maximum(hz * ndv, 1e-9)
            fc = (1 - vdh) ** 5
            out[0, a, b], out[1, a, b] = ((1 - fc) * gv).mean(), (fc * gv).mean()
    return out


def env_brdf(roughness: float, ndv: np.ndarray):
    """(A, B) f64[...]: the pre-integrated GGX environment BRDF, spec = L * (F0 * A + B),
    bilinear in a table of the integral (_env_brdf_table; roughness perceptual, ndv = n.v)."""
    tab = _env_brdf_table()
    nr, nv = tab.shape[1:]
    x = float(np.clip(roughness, 0.0, 1.0)) * (nr - 1)
    a0 = min(int(x), nr - 2)
    ta = x - a0
    y = np.clip(np.asarray(ndv, np.float64), 0.0, 1.0) * (nv - 1)
    b0 = np.minimum(y.astype(int), nv - 2)
    tb = y - b0
    row = (1 - ta) * tab[:, a0] + ta * tab[:, a0 + 1]             # f64[2, n_ndv]
    ab = (1 - tb) * row[:, b0] + tb * row[:, b0 + 1]
    return ab[0], ab[1]


def ggx_direct(n, v, light, intensity, f0, roughness: float):
    """f64[M,3] radiance of a directional light (shading units) reflected by GGX microfacets:
    I * pi * D G F / (4 n.v) (the oracle's convention: radiance = albedo x irradiance).
    n, v f64[M,3] unit (v toward the camera), light f64[3] unit, f0 f64[M,3] or [3]."""
    alpha = max(roughness, 1e-3) ** 2
    a2 = alpha * alpha
    h = v + light[None, :]
    h /= np.maximum(np.linalg.norm(h, axis=1, keepdims=True), 1e-12)
    ndl = np.maximum(n @ light, 0.0)
    ndv = np.clip((n * v).sum(1), 1e-4, 1.0)
    ndh = np.clip((n * h).sum(1), 0.0, 1.0)
    vdh = np.clip((v * h).sum(1), 0.0, 1.0)
    D = a2 / (math.pi * (ndh * ndh * (a2 - 1.0) + 1.0) ** 2)
    k = alpha / 2.0
    G = (ndl / (ndl * (1 - k) + k)) * (ndv / (ndv * (1 - k) + k))
    F = f0 + (1.0 - f0) * ((1.0 - vdh) ** 5)[:, None]
    return (math.pi * D * G / (4.0 * ndv))[:, None] * F * np.asarray(intensity)[None, :]


class FrameEnv:
    """The frame as the environment in the directions the camera sees: a point's mirror ray r
    meets a sphere of radius `distance` around it at q = p + distance * r, which the camera
    sees at K q; the frame is looked up there, blurred by the GGX lobe's footprint there."""

    SIGMAS = (1.0, 3.0, 9.0, 27.0)      # px of the quarter-size frame, one blur per level

    def __init__(self, frame_lin: np.ndarray, K: np.ndarray, distance: float = 0.5):
        import cv2

        H, W = frame_lin.shape[:2]
        self.f = 4
        small = cv2.resize(np.asarray(frame_lin, np.float32), (max(W // 4, 1), max(H // 4, 1)),
                           interpolation=cv2.INTER_AREA)
        self.levels = np.stack([cv2.GaussianBlur(small, (0, 0), s) for s in self.SIGMAS])
        self.K = np.asarray(K, np.float64)
        self.distance = float(distance)

    def lookup(self, p: np.ndarray, r: np.ndarray, roughness: float):
        """(radiance f64[M,3], weight f64[M] 0..1): the frame's radiance along mirror rays r
        f64[M,3] from camera-frame points p f64[M,3] (m); weight 0 where the camera does not
        see there (toward the camera, off the frame), rising over r_z in [0, 0.3]."""
        q = p + self.distance * r
        z = np.maximum(q[:, 2], 1e-6)
        u = (self.K[0, 0] * q[:, 0] / z + self.K[0, 2]) / self.f
        v = (self.K[1, 1] * q[:, 1] / z + self.K[1, 2]) / self.f
        L, h, w = self.levels.shape[:3]
        inside = (q[:, 2] > 1e-3) & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
        weight = np.clip(r[:, 2] / 0.3, 0.0, 1.0) * inside
        # footprint: the lobe's angular width alpha at `distance`, in quarter-size px
        sigma = self.K[0, 0] * self.distance * max(roughness, 1e-3) ** 2 / z / self.f
        lev = np.clip(np.log(np.maximum(sigma, 1e-6) / self.SIGMAS[0]) / math.log(3.0), 0, L - 1)
        uc, vc = np.clip(u, 0, w - 1), np.clip(v, 0, h - 1)
        u0 = np.minimum(np.floor(uc).astype(int), max(w - 2, 0))
        v0 = np.minimum(np.floor(vc).astype(int), max(h - 2, 0))
        fu, fv = (uc - u0)[:, None], (vc - v0)[:, None]
        u1, v1 = np.minimum(u0 + 1, w - 1), np.minimum(v0 + 1, h - 1)
        l0 = np.floor(lev).astype(int)
        l1 = np.minimum(l0 + 1, L - 1)
        t = (lev - l0)[:, None]
        rad = 0.0
        im = self.levels
        for lv, wl in ((l0, 1 - t), (l1, t)):          # trilinear: two levels, bilinear each
            rad = rad + wl * ((1 - fv) * ((1 - fu) * im[lv, v0, u0] + fu * im[lv, v0, u1])
                              + fv * ((1 - fu) * im[lv, v1, u0] + fu * im[lv, v1, u1]))
        return np.asarray(rad, np.float64), weight


def scene_specular(coef, *, points, normals, base_lin, metallic: float, roughness: float,
                   env: FrameEnv | None = None) -> np.ndarray:
    """f64[M,3] linear specular radiance of bracelet points under the SH irradiance coef
    f64[9,3]: the directional GGX term of the dominant light + the split-sum term of the rest
    of the light (the ambient SH, and the frame where env is given and the camera sees the
    mirror direction). points f64[M,3] camera frame (m), normals f64[M,3] unit, base_lin
    f64[M,3] or f64[3]. (The diffuse part, (1 - metallic) x the relit shading, is relight's.)"""
    n = np.asarray(normals, np.float64)
    p = np.asarray(points, np.float64)
    base = np.broadcast_to(np.asarray(base_lin, np.float64), n.shape)
    v = -p / np.maximum(np.linalg.norm(p, axis=1, keepdims=True), 1e-12)
    ndv = (n * v).sum(1, keepdims=True)
    n = np.where(ndv < 0, n - 2 * ndv * v, n)            # splat normals that face away: mirror
    ndv = np.clip((n * v).sum(1), 1e-4, 1.0)
    f0 = DIELECTRIC_F0 + metallic * (base - DIELECTRIC_F0)
    d, intensity, amb = split_directional(coef)
    spec = ggx_direct(n, v, d, intensity, f0, roughness)
    r = 2.0 * ndv[:, None] * n - v
    L_env = np.maximum(sh9(r) @ radiance_sh(amb, roughness), 0.0)
    if env is not None:
        rad, w = env.lookup(p, r, roughness)
        L_env = (1 - w[:, None]) * L_env + w[:, None] * rad
    A, B = env_brdf(roughness, ndv)
    return spec + L_env * (f0 * A[:, None] + B[:, None])
