"""Training-data augmentation for the shading enhancement networks (paper Sec. "Training Data
Generation"): the f_br (bracelet relighting) and f_sh (shadow generation) input pipelines.

Each paper formula is its own function; every random draw goes through a passed
``np.random.Generator`` (the pipelines return all they drew, so an input can be rebuilt).

Conventions. Camera frame, OpenCV (x right, y down, z forward), as stages/enhance/relight.py: a
surface facing the camera has n_z < 0, and a light direction L points from the surface toward
the light, so a light on the camera's side has L_z < 0 ("camera-facing component" c = -L_z).
Normal maps are f[H,W,3] unit vectors, the zero vector marking "no normal". Shading maps are
linear, grey f[H,W] (~0..1; RGB f[H,W,3] is reduced by `grayscale`). A mask is bool or f[H,W];
"in the mask" means mask > 0. Image coordinates: pixel centres at integers, x = column,
y = row. Outputs are float64.

f_br (relight_augment), inside the bracelet mask M:
    S_i^syn   = max(N . L_i, 0)^alpha_i                      alpha_i ~ U[1, 6]
    w_i       = exp(z_i / tau) / sum_j exp(z_j / tau)        z_i ~ U[0, 1)
    S^syn     = sum_i w_i S_i^syn                            i = 1..M lights
    S^blend   = beta * gray(S^target) + (1 - beta) * S^syn   beta ~ U[0, 1]
    S^scaled  = (S^blend - m) * gamma + m,  m = (max + min) / 2 over M,   gamma ~ U[0.5, 1.5]
    S^flipped = max - S^scaled + min  (over M)               with probability 0.5
outside M the input is gray(S^target).

f_sh (shadow_augment), on the grey shading S:
    S^blurred(x)  = (G_sigma_b * S)(x)  if ||x - M|| <= r,  S(x) otherwise
    G_k(x)        = A_k exp(-||x - c_k||^2 / (2 sigma_k^2)),  c_k in M or within r of it
    S^surround    = S^blurred + sum_k G_k,  clipped at >= 0 (shading is non-negative).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from stages.common.colour import LUMA64


@dataclass(frozen=True)
class AugmentRanges:
    """Default sampling ranges; (lo, hi) closed unless noted, pixels at the training resolution.

    Paper: alpha [1, 6], beta [0, 1], gamma [0.5, 1.5], p_flip 0.5, z ~ U[0, 1).
    Ours (the paper names the quantities, not their ranges):
    - n_lights (1, 4) integers: one dominant light up to a few; with the softmax sparsifying
      the weights, more lights add little.
    - tau (0.05, 1.0), drawn log-uniformly: with z in [0, 1) a weight ratio is at most
      exp(1 / tau), so tau = 1 gives a near-even blend (ratio <= e) and tau = 0.05 a single
      dominant light (ratio up to e^20); log-uniform spends equal draws per decade of sparsity.
    - light_min_z 0.0: lights anywhere on the camera-side hemisphere (grazing ones included).
    - r (5, 25) px and sigma_b (1, 6) px: a contact-shadow band around a bracelet at ~512 px
      crops (the resolution of the Stable Diffusion backbone), a few to a few tens of px wide;
      sigma_b below r so the blur stays a local perturbation.
    - n_patches (1, 4) integers, amplitude (-0.4, 0.2), patch_sigma (3, 15) px: soft blobs the
      size of the band; mostly darkening (fake or misplaced shadows), sometimes brightening
      (shadows removed), in shading units of a ~0..1 grey shading.
    """

    n_lights: tuple[int, int] = (1, 4)
    alpha: tuple[float, float] = (1.0, 6.0)
    tau: tuple[float, float] = (0.05, 1.0)
    beta: tuple[float, float] = (0.0, 1.0)
    gamma: tuple[float, float] = (0.5, 1.5)
    p_flip: float = 0.5
    light_min_z: float = 0.0
    r: tuple[float, float] = (5.0, 25.0)
    sigma_b: tuple[float, float] = (1.0, 6.0)
    n_patches: tuple[int, int] = (1, 4)
    amplitude: tuple[float, float] = (-0.4, 0.2)
    patch_sigma: tuple[float, float] = (3.0, 15.0)


DEFAULTS = AugmentRanges()


# ----------------------------------------------------------------------------- helpers
def _inside(mask: np.ndarray) -> np.ndarray:
    """bool[H,W]: the pixels in the mask (mask > 0)."""
    return np.asarray(mask) > 0


def _uniform(rng: np.random.Generator, lo_hi) -> float:
    lo, hi = lo_hi
    return float(rng.uniform(lo, hi)) if hi > lo else float(lo)


def _log_uniform(rng: np.random.Generator, lo_hi) -> float:
    lo, hi = lo_hi
    return float(math.exp(rng.uniform(math.log(lo), math.log(hi)))) if hi > lo else float(lo)


def _randint(rng: np.random.Generator, lo_hi) -> int:
    lo, hi = lo_hi
    return int(rng.integers(lo, hi + 1))  # inclusive


def _extent(S: np.ndarray, region) -> tuple[float, float]:
    """(min, max) of S over `region` (bool[H,W]; all pixels if None or empty); (0, 0) for
    an empty S."""
    if region is not None:
        sel = np.asarray(region, bool)
        if sel.any():
            v = S[sel]
            return float(v.min()), float(v.max())
    if S.size == 0:
        return 0.0, 0.0
    return float(S.min()), float(S.max())


def distance_to_mask(mask: np.ndarray) -> np.ndarray:
    """f64[H,W] exact Euclidean distance (px) from each pixel centre to the nearest mask pixel
    centre; 0 in the mask, +inf everywhere if the mask is empty."""
    from scipy.ndimage import distance_transform_edt

    inside = _inside(mask)
    if not inside.any():
        return np.full(inside.shape, np.inf)
    return distance_transform_edt(~inside)


# ----------------------------------------------------------------------------- f_br
def random_lights(rng: np.random.Generator, M: int, *, min_z: float = 0.0) -> np.ndarray:
    """f64[M,3] unit light directions, uniform on the spherical cap -L_z >= min_z (min_z in
    [-1, 1]; 0: the camera-side hemisphere, L_z <= 0, see the module's convention)."""
    if not -1.0 <= min_z <= 1.0:
        raise ValueError(f"min_z must be in [-1, 1], got {min_z}")
    c = rng.uniform(min_z, 1.0, size=M)        # camera-facing component: uniform on a cap
    phi = rng.uniform(0.0, 2.0 * math.pi, size=M)
    s = np.sqrt(np.clip(1.0 - c * c, 0.0, None))
    L = np.stack([s * np.cos(phi), s * np.sin(phi), -c], axis=1)
    return L / np.linalg.norm(L, axis=1, keepdims=True)


def synthetic_shading(N: np.ndarray, L: np.ndarray, alpha: float) -> np.ndarray:
    """f64[...] S = max(N . L, 0)^alpha: N f[...,3] unit normals (zero vector: no normal -> 0),
    L f[3] unit. N . L is clamped at 0 (back-facing: unlit), so S is in [0, 1]."""
    d = np.asarray(N, np.float64) @ np.asarray(L, np.float64)
    return np.power(np.maximum(d, 0.0), float(alpha))


def sparse_weights(z: np.ndarray, tau: float) -> np.ndarray:
    """f64[M] softmax(z / tau), computed stably (shifted by max z); tau > 0."""
    if not tau > 0:
        raise ValueError(f"tau must be > 0, got {tau}")
    z = np.asarray(z, np.float64)
    e = np.exp((z - z.max()) / tau)
    return e / e.sum()


def blend_synthetic(N: np.ndarray, lights: np.ndarray, alphas, weights) -> np.ndarray:
    """f64[...] sum_i w_i max(N . L_i, 0)^alpha_i over the lights f[M,3]."""
    out = np.zeros(np.shape(N)[:-1])
    for L, a, w in zip(np.asarray(lights), np.ravel(alphas), np.ravel(weights)):
        out += float(w) * synthetic_shading(N, L, a)
    return out


def grayscale(S: np.ndarray) -> np.ndarray:
    """f64[H,W] luminance (Rec. 709 weights) of an RGB shading f[H,W,3]; f[H,W] (or [H,W,1])
    is returned as is (as float64)."""
    S = np.asarray(S, np.float64)
    if S.ndim == 3 and S.shape[-1] == 1:
        return S[..., 0]
    if S.ndim == 3 and S.shape[-1] == 3:
        return S @ LUMA64
    if S.ndim == 2:
        return S
    raise ValueError(f"shading must be [H,W], [H,W,1] or [H,W,3], got {S.shape}")


def blend_gray(S_gray: np.ndarray, S_syn: np.ndarray, beta: float) -> np.ndarray:
    """f64 beta * S_gray + (1 - beta) * S_syn (beta in [0, 1]: 1 keeps the material detail)."""
    return beta * np.asarray(S_gray, np.float64) + (1.0 - beta) * np.asarray(S_syn, np.float64)


def scale_range(S: np.ndarray, gamma: float, region=None) -> np.ndarray:
    """f64 (S - m) * gamma + m, m = (max + min) / 2 over `region` (bool mask; all pixels if
    None). Applied to every pixel; the range over the region becomes gamma times as wide."""
    S = np.asarray(S, np.float64)
    lo, hi = _extent(S, region)
    m = 0.5 * (hi + lo)
    return (S - m) * gamma + m


def flip_brightness(S: np.ndarray, region=None) -> np.ndarray:
    """f64 max - S + min, max / min over `region` (all pixels if None): brightness order
    reversed, range kept; an involution (flip(flip(S)) == S up to rounding)."""
    S = np.asarray(S, np.float64)
    lo, hi = _extent(S, region)
    return hi - S + lo


def relight_augment(S_target: np.ndarray, N: np.ndarray, mask: np.ndarray,
                    rng: np.random.Generator, *, M=DEFAULTS.n_lights, alpha=DEFAULTS.alpha,
                    tau=DEFAULTS.tau, beta=DEFAULTS.beta, gamma=DEFAULTS.gamma,
                    p_flip: float = DEFAULTS.p_flip, min_z: float = DEFAULTS.light_min_z,
                    clip_min: float | None = 0.0):
    """(S_input f64[H,W], params): the f_br training input from a target shading.

    S_target f[H,W,3] (or grey [H,W]); N f[H,W,3] the bracelet's unit normals; mask bool or
    f[H,W] (soft: blended, out = m * aug + (1 - m) * gray). Everything but the grayscale acts in
    the mask only: the synthetic shading and blend are evaluated on mask pixels, m / max / min
    of the scaling and flip are taken over them, and outside the mask (mask == 0) S_input is
    grayscale(S_target) bit for bit. Ranges: M integers (inclusive), alpha per light uniform,
    tau log-uniform, beta and gamma uniform. `clip_min` (not in the paper): the augmented
    values are clipped at >= clip_min (gamma > 1 can push the minimum below 0); None: unclipped.
    params: every draw (JSON-ready Python types).
    """
    gray = grayscale(S_target)
    m = np.clip(np.asarray(mask, np.float64), 0.0, 1.0)
    inside = _inside(m)
    n_l = _randint(rng, M)
    lights = random_lights(rng, n_l, min_z=min_z)
    alphas = rng.uniform(alpha[0], alpha[1], size=n_l)
    z = rng.uniform(0.0, 1.0, size=n_l)
    t = _log_uniform(rng, tau)
    w = sparse_weights(z, t)
    b = _uniform(rng, beta)
    g = _uniform(rng, gamma)
    flip = bool(rng.random() < p_flip)

    syn = blend_synthetic(np.asarray(N)[inside], lights, alphas, w)     # mask pixels only
    v = blend_gray(gray[inside], syn, b)
    v = scale_range(v, g)                   # v holds the mask's pixels: stats over the mask
    if flip:
        v = flip_brightness(v)
    if clip_min is not None:
        v = np.maximum(v, clip_min)
    out = gray.copy()
    mv = m[inside]
    out[inside] = np.where(mv >= 1.0, v, mv * v + (1.0 - mv) * gray[inside])
    params = {"n_lights": n_l, "lights": lights.tolist(), "alphas": alphas.tolist(),
              "z": z.tolist(), "tau": t, "weights": w.tolist(), "beta": b, "gamma": g,
              "flip": flip, "min_z": float(min_z), "clip_min": clip_min}
    return out, params


# ----------------------------------------------------------------------------- f_sh
def blur_near_mask(S: np.ndarray, mask: np.ndarray, r: float, sigma_b: float) -> np.ndarray:
    """f64[H,W]: (G_sigma_b * S)(x) where the distance from x to the mask is <= r (mask pixels:
    distance 0), S(x) exactly elsewhere. The blur sees the whole image (reflected border);
    sigma_b <= 0 or an empty mask: S unchanged."""
    from scipy.ndimage import gaussian_filter

    S = np.asarray(S, np.float64)
    if sigma_b <= 0 or not _inside(mask).any():
        return S.copy()
    near = distance_to_mask(mask) <= r
    blurred = gaussian_filter(S, float(sigma_b), mode="reflect", truncate=4.0)
    return np.where(near, blurred, S)


def gaussian_patch(shape, centers, amplitudes, sigmas) -> np.ndarray:
    """f64[H,W] sum_k A_k exp(-||x - c_k||^2 / (2 sigma_k^2)); centers f[K,2] as (x = column,
    y = row), pixel centres at integer coordinates. Each term is the (exact) outer product of
    its row and column factors."""
    H, W = shape
    ys, xs = np.arange(H, dtype=np.float64), np.arange(W, dtype=np.float64)
    out = np.zeros((H, W))
    for (cx, cy), a, s in zip(np.reshape(centers, (-1, 2)), np.ravel(amplitudes),
                              np.ravel(sigmas)):
        k = -0.5 / (float(s) ** 2)
        gy = np.exp(k * (ys - cy) ** 2)
        gx = np.exp(k * (xs - cx) ** 2)
        out += float(a) * np.outer(gy, gx)
    return out


def shadow_augment(S_gray: np.ndarray, mask: np.ndarray, rng: np.random.Generator, *,
                   r=DEFAULTS.r, sigma_b=DEFAULTS.sigma_b, K=DEFAULTS.n_patches,
                   A=DEFAULTS.amplitude, sigma=DEFAULTS.patch_sigma,
                   surround_px: float | None = None):
    """(S_input f64[H,W], params): the f_sh training input from a grey shading (RGB is reduced
    by `grayscale`).

    r, sigma_b drawn uniformly; the shading is blurred within r of the mask (blur_near_mask);
    then K (integers, inclusive) Gaussian patches are added, centred at pixels drawn uniformly
    (with replacement) among those within `surround_px` of the mask (default: the drawn r;
    mask pixels included), amplitudes and sigmas uniform in A and sigma. The result is clipped
    at >= 0. Pixels farther than r from the mask change only by the patches' tails (and the
    clip). An empty mask: no blur, no patches (K = 0). params: every draw (JSON-ready).
    """
    S = grayscale(S_gray)
    H, W = S.shape
    rr = _uniform(rng, r)
    sb = _uniform(rng, sigma_b)
    reach = rr if surround_px is None else float(surround_px)
    dist = distance_to_mask(mask)
    cand = np.flatnonzero(dist.ravel() <= reach)
    k = _randint(rng, K) if len(cand) else 0
    pick = cand[rng.integers(0, len(cand), size=k)] if k else np.zeros(0, int)
    centers = np.stack([pick % W, pick // W], axis=1).astype(np.float64)   # (x, y)
    amps = rng.uniform(A[0], A[1], size=k)
    sigs = rng.uniform(sigma[0], sigma[1], size=k)
    out = blur_near_mask(S, mask, rr, sb)
    if k:
        out = np.maximum(out + gaussian_patch((H, W), centers, amps, sigs), 0.0)
    else:
        out = np.maximum(out, 0.0)
    params = {"r": rr, "sigma_b": sb, "surround_px": reach, "n_patches": k,
              "centers": centers.tolist(), "amplitudes": amps.tolist(), "sigmas": sigs.tolist()}
    return out, params
