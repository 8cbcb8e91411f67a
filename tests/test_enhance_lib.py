"""The enhancement maths (stages/enhance/relight.py) on synthetic ground truth."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stages.common.colour import to_linear, to_srgb, to_u8
from stages.enhance.decompose import decompose
from stages.enhance.relight import dominant_direction, fit_sh
from stages.enhance.shadow import apply_shadow, contact_occlusion, shadow_visibility
from stages.enhance.srgb import recombine


def _sphere_normals(n=4000, seed=0, hemisphere=True):
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    if hemisphere:                      # what a camera sees: normals facing it (z < 0)
        v[:, 2] = -np.abs(v[:, 2])
    return v


@settings(max_examples=25, deadline=None)
@given(st.floats(-0.9, 0.9), st.floats(-0.9, 0.9), st.floats(0.1, 0.4))
def test_sh_fit_recovers_a_known_light_direction(lx, ly, amb):
    l = np.array([lx, ly, -math.sqrt(max(1e-3, 1 - lx * lx - ly * ly))])
    l /= np.linalg.norm(l)
    n = _sphere_normals()
    shading = amb + np.maximum(n @ l, 0.0)           # Lambert + ambient
    coef = fit_sh(n, shading[:, None] * [1.0, 0.9, 0.8])
    d = dominant_direction(coef)
    assert math.degrees(math.acos(np.clip(d @ l, -1, 1))) < 5.0


def test_sh_fit_is_robust_to_outliers():
    l = np.array([0.3, -0.5, -0.81])
    l /= np.linalg.norm(l)
    n = _sphere_normals(seed=1)
    s = 0.2 + np.maximum(n @ l, 0.0)
    s[::10] = 3.0                                     # 10% highlights / wrong pixels
    d = dominant_direction(fit_sh(n, s[:, None]))
    assert math.degrees(math.acos(np.clip(d @ l, -1, 1))) < 5.0


def test_decomposition_recombines_exactly_and_is_stable():
    rng = np.random.default_rng(0)
    H, W = 64, 80
    flat = np.full((H, W, 3), 0.3, np.float32)
    tex = np.clip(0.3 + 0.1 * rng.normal(size=(H, W, 3)), 0.01, 1).astype(np.float32)
    for img in (flat, tex):
        a, s, r = decompose(img)
        assert np.abs(a * s + r - img).max() < 1e-6              # float32 rounding
        assert (r >= -1e-7).all() and (a <= 1.0).all()
    a, s, r = decompose(flat)
    assert np.ptp(s) < 1e-4 and np.ptp(a) < 1e-4                 # flat stays flat
    # a smooth shading ramp over a texture: shading follows the ramp, albedo the texture
    ramp = np.linspace(0.2, 1.0, W, dtype=np.float32)[None, :, None]
    alb = np.clip(0.5 + 0.15 * rng.normal(size=(H, W, 1)), 0.1, 0.9).astype(np.float32)
    img = np.repeat(alb * ramp, 3, axis=2)
    a, s, r = decompose(img)
    assert np.corrcoef(s[..., 1].mean(0), ramp.ravel())[0, 1] > 0.99
    assert np.corrcoef(a[..., 1].ravel(), alb.ravel())[0, 1] > 0.7   # measured 0.78


def test_illuminant_colour_goes_to_the_shading():
    img = np.ones((32, 32, 3), np.float32) * np.array([1.0, 0.9, 0.7], np.float32) * 0.5
    a, s, _ = decompose(img)
    assert np.ptp(a[16, 16]) < 1e-4                               # albedo is grey
    assert s[16, 16, 0] > s[16, 16, 1] > s[16, 16, 2]


def test_shadow_falls_opposite_the_light_and_only_near_the_caster():
    # a ring of caster points 1 cm above a floor z = 0.5 m (camera looking along +z)
    th = np.linspace(0, 2 * np.pi, 300)
    caster = np.stack([0.02 * np.cos(th), 0.02 * np.sin(th), np.full_like(th, 0.49)], 1)
    xs, ys = np.meshgrid(np.linspace(-0.08, 0.08, 161), np.linspace(-0.08, 0.08, 161))
    floor = np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, 0.5)], 1)
    light = np.array([0.5, 0.0, -1.0])                              # toward the light: -z, +x
    v = shadow_visibility(floor, caster, np.full(len(caster), 0.001), light)
    shadowed = floor[v < 0.5]
    assert len(shadowed) > 50
    assert shadowed[:, 0].mean() < -0.002                           # pushed away from the light
    assert np.abs(shadowed[:, :2]).max() < 0.05                     # near the caster only
    ao = contact_occlusion(floor, caster, height=0.004)   # the floor is 2.5 heights below it
    assert ao.min() < 1.0 and ao[np.linalg.norm(floor[:, :2], axis=1) > 0.04].min() == 1.0


def test_apply_shadow_only_darkens_the_surround_and_recombine_keeps_background_bytes():
    rng = np.random.default_rng(0)
    S = rng.uniform(0.2, 1.0, (20, 30, 3)).astype(np.float32)
    surround = np.zeros((20, 30), np.float32)
    surround[5:15, 5:25] = 1.0
    vis = np.zeros((20, 30), np.float32)                            # all blocked ...
    out = apply_shadow(S, surround, vis, np.ones_like(vis), np.full_like(vis, 0.8))
    assert np.array_equal(out[surround == 0], S[surround == 0])     # ... but only M_surr changes
    assert (out[surround == 1] <= S[surround == 1] + 1e-7).all()
    frame = rng.integers(0, 256, (20, 30, 3), dtype=np.uint8)
    bg = np.ones((20, 30), bool)
    bg[4:16, 4:26] = False
    a, s, r = decompose(to_linear(frame))
    got = recombine(a, out, r, frame, bg)
    assert np.array_equal(got[bg], frame[bg])


@pytest.mark.parametrize("v", [0, 1, 17, 128, 254, 255])
def test_gamma_round_trip(v):
    x = np.full((1, 1, 3), v, np.uint8)
    assert np.array_equal(to_u8(to_srgb(to_linear(x))), x)
