"""The training-data augmentation formulas (stages/enhance/_augment.py) and their two pipelines."""

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from stages.enhance import _augment as A

H, W = 40, 56
_vals = st.floats(-10.0, 10.0, allow_nan=False, allow_infinity=False)
_maps = hnp.arrays(np.float64, st.tuples(st.integers(2, 12), st.integers(2, 12)), elements=_vals)


def _unit_normals(shape=(H, W), seed=0):
    """Random unit normals facing the camera (n_z < 0), with a few 'no normal' zeros."""
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(*shape, 3))
    v /= np.linalg.norm(v, axis=-1, keepdims=True)
    v[..., 2] = -np.abs(v[..., 2])
    v[0, :3] = 0.0
    return v


def _band_mask(shape=(H, W)):
    """A bracelet-like band of rows 16..23, columns 10..45."""
    m = np.zeros(shape, bool)
    m[16:24, 10:46] = True
    return m


def _rgb_shading(seed=1, shape=(H, W)):
    rng = np.random.default_rng(seed)
    ramp = np.linspace(0.2, 0.9, shape[1])[None, :, None]
    return np.clip(ramp * [1.0, 0.95, 0.85] + 0.05 * rng.normal(size=(*shape, 3)), 0.0, None)


def _brute_distance(mask):
    ys, xs = np.nonzero(mask)
    yy, xx = np.mgrid[: mask.shape[0], : mask.shape[1]]
    d2 = (yy[..., None] - ys) ** 2 + (xx[..., None] - xs) ** 2
    return np.sqrt(d2.min(-1))


# ----------------------------------------------------------------------------- lights, shading
@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 50), st.floats(-1.0, 1.0))
def test_random_lights_are_unit_and_on_the_camera_side(seed, M, min_z):
    L = A.random_lights(np.random.default_rng(seed), M, min_z=min_z)
    assert L.shape == (M, 3) and L.dtype == np.float64
    assert np.allclose(np.linalg.norm(L, axis=1), 1.0, atol=1e-12)
    assert (-L[:, 2] >= min_z - 1e-12).all()          # camera-facing component c = -L_z


def test_random_lights_default_hemisphere_faces_the_camera():
    L = A.random_lights(np.random.default_rng(0), 2000)
    assert (L[:, 2] <= 0).all()
    assert abs(L[:, 0].mean()) < 0.05 and abs(L[:, 1].mean()) < 0.05   # no side bias
    with pytest.raises(ValueError):
        A.random_lights(np.random.default_rng(0), 3, min_z=1.5)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**32 - 1), st.floats(1.0, 6.0))
def test_synthetic_shading_in_unit_range(seed, alpha):
    rng = np.random.default_rng(seed)
    N = _unit_normals(seed=seed % 1000)
    L = A.random_lights(rng, 1)[0]
    S = A.synthetic_shading(N, L, alpha)
    assert S.shape == (H, W)
    assert (S >= 0).all() and (S <= 1 + 1e-12).all()
    assert (S[0, :3] == 0).all()                      # no normal -> 0
    back = (N @ L) <= 0
    assert (S[back] == 0).all()                       # N . L clamped at 0


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**32 - 1), st.floats(1.0, 6.0), st.floats(0.0, 5.0))
def test_higher_alpha_sharpens(seed, a_lo, extra):
    rng = np.random.default_rng(seed)
    N = _unit_normals(seed=seed % 1000)
    L = A.random_lights(rng, 1)[0]
    a_hi = min(a_lo + extra, 6.0)
    assert (A.synthetic_shading(N, L, a_hi) <= A.synthetic_shading(N, L, a_lo) + 1e-15).all()


def test_synthetic_shading_matches_lambert_for_alpha_one():
    n = np.array([[0.0, 0.0, -1.0], [0.6, 0.0, -0.8], [0.0, 0.0, 1.0]])
    L = np.array([0.0, 0.0, -1.0])
    assert np.allclose(A.synthetic_shading(n, L, 1.0), [1.0, 0.8, 0.0])
    assert np.allclose(A.synthetic_shading(n, L, 2.0), [1.0, 0.64, 0.0])


# ----------------------------------------------------------------------------- weights, blends
@settings(max_examples=50, deadline=None)
@given(hnp.arrays(np.float64, st.integers(1, 8), elements=st.floats(0.0, 0.999999)),
       st.floats(1e-3, 100.0))
def test_weights_sum_to_one_and_positive(z, tau):
    w = A.sparse_weights(z, tau)
    assert w.shape == z.shape and np.isfinite(w).all()
    assert abs(w.sum() - 1.0) < 1e-12 and (w >= 0).all()
    assert w[np.argmax(z)] == w.max()                 # the largest z gets the largest weight
    assert (np.diff(w[np.argsort(z, kind="stable")]) >= 0).all()   # monotone in z
    if tau >= A.DEFAULTS.tau[0]:          # strictly positive in the sampled range (tiny tau
        assert (w > 0).all()              # underflows exp(-dz / tau) to 0)


def test_weights_one_hot_for_small_tau_uniform_for_large():
    z = np.array([0.1, 0.35, 0.8, 0.6])
    w = A.sparse_weights(z, 1e-3)
    assert w.max() > 0.99 and np.argmax(w) == 2
    assert np.allclose(A.sparse_weights(z, 1e4), 0.25, atol=1e-4)
    assert np.isfinite(A.sparse_weights(np.array([0.0, 1.0]), 1e-8)).all()   # stable
    with pytest.raises(ValueError):
        A.sparse_weights(z, 0.0)


def test_blend_synthetic_is_weighted_sum_and_stays_in_unit_range():
    rng = np.random.default_rng(3)
    N = _unit_normals()
    Ls = A.random_lights(rng, 3)
    al = [1.0, 2.5, 6.0]
    w = A.sparse_weights(rng.uniform(size=3), 0.3)
    S = A.blend_synthetic(N, Ls, al, w)
    ref = sum(wi * A.synthetic_shading(N, L, a) for L, a, wi in zip(Ls, al, w))
    assert np.allclose(S, ref, atol=1e-14)
    assert (S >= 0).all() and (S <= 1 + 1e-12).all()


def test_grayscale_rec709_and_2d_passthrough():
    S = _rgb_shading()
    g = A.grayscale(S)
    assert np.allclose(g, 0.2126 * S[..., 0] + 0.7152 * S[..., 1] + 0.0722 * S[..., 2])
    assert np.allclose(A.grayscale(np.ones((4, 5, 3))), 1.0)
    two = np.random.default_rng(0).uniform(size=(4, 5))
    assert np.array_equal(A.grayscale(two), two)
    assert np.array_equal(A.grayscale(two[..., None]), two)


@settings(max_examples=30, deadline=None)
@given(_maps, st.floats(0.0, 1.0))
def test_blend_gray_endpoints_and_between(S, beta):
    T = np.flip(S)
    assert np.array_equal(A.blend_gray(S, T, 1.0), S)
    assert np.array_equal(A.blend_gray(S, T, 0.0), T)
    b = A.blend_gray(S, T, beta)
    assert (b >= np.minimum(S, T) - 1e-12).all() and (b <= np.maximum(S, T) + 1e-12).all()


# ----------------------------------------------------------------------------- scale, flip
@settings(max_examples=50, deadline=None)
@given(_maps, st.floats(0.5, 1.5))
def test_scale_range_fixed_point_and_range(S, gamma):
    m = 0.5 * (S.max() + S.min())
    out = A.scale_range(S, gamma)
    assert out.shape == S.shape
    pad = np.concatenate([S.ravel(), [m]])                   # m is a fixed point
    assert A.scale_range(pad, gamma)[-1] == m
    assert math.isclose(np.ptp(out), gamma * np.ptp(S), rel_tol=1e-12, abs_tol=1e-12)
    assert math.isclose(0.5 * (out.max() + out.min()), m, rel_tol=1e-12, abs_tol=1e-12)
    assert np.allclose(A.scale_range(S, 1.0), S, rtol=0, atol=1e-12)


def test_scale_range_region_statistics():
    S = np.arange(20, dtype=np.float64).reshape(4, 5)
    reg = np.zeros((4, 5), bool)
    reg[1:3, 1:3] = True                        # values 6, 7, 11, 12 -> m = 9
    out = A.scale_range(S, 0.5, region=reg)
    assert np.allclose(out, (S - 9.0) * 0.5 + 9.0)
    assert math.isclose(np.ptp(out[reg]), 0.5 * np.ptp(S[reg]))
    assert np.allclose(A.scale_range(S, 0.5, region=np.zeros((4, 5), bool)),
                       A.scale_range(S, 0.5))    # empty region: all pixels


@settings(max_examples=50, deadline=None)
@given(_maps)
def test_flip_is_an_involution_and_swaps_extremes(S):
    f = A.flip_brightness(S)
    assert np.allclose(A.flip_brightness(f), S, rtol=0, atol=1e-12)
    assert np.isclose(f.flat[np.argmax(S)], S.min(), atol=1e-12)
    assert np.isclose(f.flat[np.argmin(S)], S.max(), atol=1e-12)
    assert np.isclose(f.max(), S.max(), atol=1e-12) and np.isclose(f.min(), S.min(), atol=1e-12)
    assert np.isclose(np.ptp(f), np.ptp(S), atol=1e-12)


def test_flip_with_region_uses_region_extremes():
    S = np.arange(20, dtype=np.float64).reshape(4, 5)
    reg = np.zeros((4, 5), bool)
    reg[1:3, 1:3] = True
    f = A.flip_brightness(S, reg)
    assert np.allclose(f, 12.0 - S + 6.0)
    assert np.allclose(A.flip_brightness(f, reg), S)


# ----------------------------------------------------------------------------- f_br pipeline
def test_relight_augment_deterministic_seeded_and_outside_mask_gray():
    S, N, mask = _rgb_shading(), _unit_normals(), _band_mask()
    a, pa = A.relight_augment(S, N, mask, np.random.default_rng(7))
    b, pb = A.relight_augment(S, N, mask, np.random.default_rng(7))
    c, pc = A.relight_augment(S, N, mask, np.random.default_rng(8))
    assert np.array_equal(a, b) and pa == pb
    assert not np.array_equal(a[mask], c[mask]) and pa != pc
    gray = A.grayscale(S)
    assert a.shape == (H, W) and a.dtype == np.float64
    assert np.array_equal(a[~mask], gray[~mask])               # bit for bit outside
    json.dumps(pa)                                             # metadata-ready


@pytest.mark.parametrize("seed", range(12))
def test_relight_augment_params_in_ranges_and_reproduce_output(seed):
    S, N, mask = _rgb_shading(), _unit_normals(), _band_mask()
    out, p = A.relight_augment(S, N, mask, np.random.default_rng(seed))
    d = A.DEFAULTS
    assert d.n_lights[0] <= p["n_lights"] <= d.n_lights[1]
    assert len(p["lights"]) == len(p["alphas"]) == len(p["z"]) == p["n_lights"]
    assert all(d.alpha[0] <= a <= d.alpha[1] for a in p["alphas"])
    assert all(0.0 <= z < 1.0 for z in p["z"])
    assert d.tau[0] <= p["tau"] <= d.tau[1]
    assert d.beta[0] <= p["beta"] <= d.beta[1] and d.gamma[0] <= p["gamma"] <= d.gamma[1]
    assert isinstance(p["flip"], bool)
    assert np.allclose(np.linalg.norm(p["lights"], axis=1), 1.0)
    assert all(L[2] <= 0 for L in p["lights"])
    # the params rebuild the input from the formulas, step by step
    gray = A.grayscale(S)
    w = A.sparse_weights(np.array(p["z"]), p["tau"])
    assert np.allclose(w, p["weights"])
    syn = A.blend_synthetic(N, np.array(p["lights"]), p["alphas"], w)
    v = A.scale_range(A.blend_gray(gray, syn, p["beta"]), p["gamma"], region=mask)
    if p["flip"]:
        v = A.flip_brightness(v, region=mask)
    v = np.maximum(v, 0.0)
    assert np.allclose(out[mask], v[mask], atol=1e-12)


def test_relight_augment_flip_probability_and_edge_settings():
    S, N, mask = _rgb_shading(), _unit_normals(), _band_mask()
    flips = [A.relight_augment(S, N, mask, np.random.default_rng(s))[1]["flip"]
             for s in range(200)]
    assert 70 < sum(flips) < 130
    # beta = 1, gamma = 1, no flip: the input is just the target's grayscale
    out, _ = A.relight_augment(S, N, mask, np.random.default_rng(0), beta=(1.0, 1.0),
                               gamma=(1.0, 1.0), p_flip=0.0)
    assert np.allclose(out, A.grayscale(S), atol=1e-12)
    # an empty mask: nothing to augment
    out, _ = A.relight_augment(S, N, np.zeros((H, W), bool), np.random.default_rng(0))
    assert np.array_equal(out, A.grayscale(S))


def test_relight_augment_soft_mask_blends():
    S, N = _rgb_shading(), _unit_normals()
    soft = _band_mask().astype(np.float64)
    soft[15, 10:46] = 0.5                                      # a half-covered edge row
    full, _ = A.relight_augment(S, N, soft > 0, np.random.default_rng(4))  # same draws, stats
    out, _ = A.relight_augment(S, N, soft, np.random.default_rng(4))
    gray = A.grayscale(S)
    assert np.array_equal(out[soft == 0], gray[soft == 0])
    assert np.array_equal(out[soft == 1], full[soft == 1])
    assert np.allclose(out[15, 10:46], 0.5 * full[15, 10:46] + 0.5 * gray[15, 10:46])
    assert not np.allclose(out[15, 10:46], gray[15, 10:46])


# ----------------------------------------------------------------------------- f_sh pieces
def test_distance_to_mask_is_exact_euclidean():
    mask = _band_mask()
    mask[5, 5] = True
    assert np.allclose(A.distance_to_mask(mask), _brute_distance(mask))
    assert np.isinf(A.distance_to_mask(np.zeros((4, 4), bool))).all()


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 2**32 - 1), st.floats(0.0, 15.0), st.floats(0.5, 6.0))
def test_blur_near_mask_far_pixels_bit_identical(seed, r, sigma_b):
    rng = np.random.default_rng(seed)
    S = rng.uniform(size=(H, W)).astype(np.float32)            # textured (and f32 input)
    mask = _band_mask()
    out = A.blur_near_mask(S, mask, r, sigma_b)
    d = _brute_distance(mask)
    far, near = d > r, d <= r
    assert np.array_equal(out[far], S[far].astype(np.float64))
    assert (out[near] != S[near]).mean() > 0.9                  # texture smoothed near it
    from scipy.ndimage import gaussian_filter
    ref = gaussian_filter(S.astype(np.float64), sigma_b, mode="reflect")
    assert np.allclose(out[near], ref[near])


def test_blur_near_mask_boundary_and_degenerate_cases():
    S = np.random.default_rng(0).uniform(size=(H, W))
    mask = np.zeros((H, W), bool)
    mask[20, 20] = True
    out = A.blur_near_mask(S, mask, 3.0, 2.0)
    assert out[20, 23] != S[20, 23] and out[20, 24] == S[20, 24]   # d = 3 in, d = 4 out
    assert out[22, 22] != S[22, 22] and out[23, 23] == S[23, 23]   # 2.83 in, 4.24 out
    assert np.array_equal(A.blur_near_mask(S, np.zeros((H, W), bool), 5, 2), S)
    assert np.array_equal(A.blur_near_mask(S, mask, 5, 0.0), S)


@settings(max_examples=30, deadline=None)
@given(st.floats(0.0, 55.0), st.floats(0.0, 39.0), st.floats(-1.0, 1.0), st.floats(1.0, 10.0))
def test_gaussian_patch_single_matches_formula(cx, cy, amp, sig):
    G = A.gaussian_patch((H, W), [[cx, cy]], [amp], [sig])
    yy, xx = np.mgrid[:H, :W].astype(np.float64)
    ref = amp * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * sig * sig))
    assert np.allclose(G, ref, rtol=1e-12, atol=1e-15)


def test_gaussian_patch_peak_symmetry_decay_and_sum():
    cx, cy = 30, 12                                              # x = column, y = row
    G = A.gaussian_patch((H, W), [[cx, cy]], [-0.3], [4.0])
    assert G[cy, cx] == -0.3 and np.argmin(G) == cy * W + cx
    for k in range(1, 9):                                        # symmetric about the centre
        assert G[cy, cx - k] == G[cy, cx + k] and G[cy - k, cx] == G[cy + k, cx]
        assert G[cy - k, cx] == G[cy, cx - k]
        assert abs(G[cy, cx + k]) < abs(G[cy, cx + k - 1])       # decays outward
    assert math.isclose(G[cy, cx + 4], -0.3 * math.exp(-0.5))    # one sigma out
    two = A.gaussian_patch((H, W), [[cx, cy], [5.0, 30.0]], [-0.3, 0.2], [4.0, 2.0])
    one = A.gaussian_patch((H, W), [[5.0, 30.0]], [0.2], [2.0])
    assert np.allclose(two, G + one)
    assert np.array_equal(A.gaussian_patch((H, W), np.zeros((0, 2)), [], []), np.zeros((H, W)))


# ----------------------------------------------------------------------------- f_sh pipeline
def test_shadow_augment_deterministic_and_seed_dependent():
    S = A.grayscale(_rgb_shading())
    mask = _band_mask()
    a, pa = A.shadow_augment(S, mask, np.random.default_rng(5))
    b, pb = A.shadow_augment(S, mask, np.random.default_rng(5))
    c, pc = A.shadow_augment(S, mask, np.random.default_rng(6))
    assert np.array_equal(a, b) and pa == pb
    assert not np.array_equal(a, c) and pa != pc
    json.dumps(pa)


@pytest.mark.parametrize("seed", range(15))
def test_shadow_augment_params_centres_and_outside_r(seed):
    S = A.grayscale(_rgb_shading(seed))
    mask = _band_mask()
    out, p = A.shadow_augment(S, mask, np.random.default_rng(seed))
    d = A.DEFAULTS
    assert d.r[0] <= p["r"] <= d.r[1] and d.sigma_b[0] <= p["sigma_b"] <= d.sigma_b[1]
    assert d.n_patches[0] <= p["n_patches"] <= d.n_patches[1]
    assert all(d.amplitude[0] <= a <= d.amplitude[1] for a in p["amplitudes"])
    assert all(d.patch_sigma[0] <= s <= d.patch_sigma[1] for s in p["sigmas"])
    assert len(p["centers"]) == len(p["amplitudes"]) == len(p["sigmas"]) == p["n_patches"]
    dist = _brute_distance(mask)
    for x, y in p["centers"]:                        # in the mask or within r of it
        assert x == int(x) and y == int(y) and dist[int(y), int(x)] <= p["r"]
    assert (out >= 0).all()
    patch = A.gaussian_patch((H, W), p["centers"], p["amplitudes"], p["sigmas"])
    far = dist > p["r"]                              # far: the shading plus the patches' tails
    assert np.array_equal(out[far], np.maximum(S[far] + patch[far], 0.0))
    blurred = A.blur_near_mask(S, mask, p["r"], p["sigma_b"])
    assert np.allclose(out, np.maximum(blurred + patch, 0.0))


def test_shadow_augment_clips_and_surround_and_empty_mask():
    S = np.full((H, W), 0.1)
    mask = _band_mask()
    out, p = A.shadow_augment(S, mask, np.random.default_rng(0), A=(-0.4, -0.4), K=(3, 3),
                              sigma=(5.0, 5.0))
    assert out.min() == 0.0 and (out >= 0).all()                  # -0.4 on 0.1: clipped
    assert p["amplitudes"] == [-0.4] * 3
    dist = _brute_distance(mask)
    for s in range(10):
        _, p = A.shadow_augment(S, mask, np.random.default_rng(s), surround_px=0.0, K=(4, 4))
        assert all(mask[int(y), int(x)] for x, y in p["centers"])  # inside the mask only
        _, p = A.shadow_augment(S, mask, np.random.default_rng(s), surround_px=40.0)
        assert all(dist[int(y), int(x)] <= 40.0 for x, y in p["centers"])
    out, p = A.shadow_augment(S, np.zeros((H, W), bool), np.random.default_rng(0))
    assert p["n_patches"] == 0 and np.array_equal(out, S)
    rgb = _rgb_shading()
    o1, _ = A.shadow_augment(rgb, mask, np.random.default_rng(1))
    o2, _ = A.shadow_augment(A.grayscale(rgb), mask, np.random.default_rng(1))
    assert np.array_equal(o1, o2)                                 # RGB reduced to grey first


def test_defaults_document_the_paper_ranges():
    d = A.DEFAULTS
    assert d.alpha == (1.0, 6.0) and d.beta == (0.0, 1.0) and d.gamma == (0.5, 1.5)
    assert d.p_flip == 0.5
    for lo, hi in (d.n_lights, d.tau, d.r, d.sigma_b, d.n_patches, d.amplitude, d.patch_sigma):
        assert lo <= hi
    assert d.tau[0] > 0
