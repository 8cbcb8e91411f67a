"""Occlusion (supplement Sec. B) with the intended meaning: the bracelet's weight is its alpha
where it is in front of the scene; the printed O_t (1 where the scene is in front) would show
the bracelet exactly where it is hidden."""

import numpy as np
import pytest

from stages.geometry.occlude import depth_scale, soft_mask


def test_weight_is_alpha_in_front_and_zero_behind():
    alpha = np.zeros((20, 30), np.float32)
    alpha[5:15, 5:25] = 0.8
    br = np.where(alpha > 0, 0.5, 0.0).astype(np.float32)      # bracelet at 0.5 m
    scene = np.full((20, 30), 0.6, np.float32)                 # scene behind it ...
    scene[:, 15:] = 0.4                                        # ... except the right half
    m, vis = soft_mask(alpha, br, scene, sigma=0.0)
    assert np.allclose(m[5:15, 5:15], 0.8) and np.all(m[5:15, 15:25] == 0)
    assert vis[5:15, 5:15].all() and not vis[:, 15:].any()
    assert np.all(m[alpha == 0] == 0)                          # no bracelet, no weight
    # the paper's literal O_t = [s D < D_bracelet] is 1 exactly where we give weight 0
    literal = (scene < br) & (alpha > 0)
    assert np.all(m[literal] == 0) and np.all(m[(alpha > 0) & ~literal] > 0)


def test_blur_softens_the_occlusion_edge_but_not_the_bracelet_silhouette():
    alpha = np.zeros((40, 40), np.float32)
    alpha[10:30, 10:30] = 1.0
    br = np.where(alpha > 0, 0.5, 0.0).astype(np.float32)
    scene = np.full((40, 40), 0.6, np.float32)
    scene[:, 20:] = 0.4
    m, _ = soft_mask(alpha, br, scene, sigma=2.0)
    row = m[20]
    assert row[10] == pytest.approx(1.0, abs=1e-3)             # silhouette edge kept sharp
    assert 0.2 < row[19] < 0.9 and 0.0 < row[20] < 0.6          # occlusion edge is soft
    assert np.all(np.diff(row[14:26]) <= 1e-6)                  # monotone across it
    assert m.max() <= 1.0 and m.min() >= 0.0


def test_unknown_scene_depth_does_not_hide_the_bracelet():
    alpha = np.ones((4, 4), np.float32)
    br = np.full((4, 4), 0.5, np.float32)
    scene = np.full((4, 4), np.nan, np.float32)
    m, vis = soft_mask(alpha, br, scene, sigma=0.0)
    assert np.all(m == 1) and vis.all()


def test_depth_scale_is_the_closed_form_least_squares():
    rng = np.random.default_rng(0)
    D = rng.uniform(1.0, 2.0, (50, 60)).astype(np.float32)
    pts = np.stack([rng.uniform(5, 55, 30), rng.uniform(5, 45, 30)], 1)
    from stages.geometry._pose import sample_depth

    d = sample_depth(D, pts)
    P = np.eye(4)
    X = np.stack([np.zeros(30), np.zeros(30), 0.7 * d], 1)     # true scale 0.7
    assert depth_scale(D, pts, X, P, 3) == pytest.approx(0.7, rel=1e-6)
    X[:, 2] += rng.normal(0, 0.01, 30)
    z = X[:, 2]
    assert depth_scale(D, pts, X, P, 3) == pytest.approx(np.dot(d, z) / np.dot(d, d), rel=1e-6)
    assert np.isnan(depth_scale(D, pts[:2], X[:2], P, 3))      # too few anchors


def test_depth_scale_ignores_anchors_on_another_surface():
    # 6 of 30 anchors were tracked just off the arm: D there is the background, 5x farther
    rng = np.random.default_rng(1)
    D = rng.uniform(1.0, 2.0, (50, 60)).astype(np.float32)
    pts = np.stack([rng.uniform(5, 55, 30), rng.uniform(5, 45, 30)], 1)
    from stages.geometry._pose import sample_depth

    d = sample_depth(D, pts)
    X = np.stack([np.zeros(30), np.zeros(30), 0.7 * d * (1 + rng.normal(0, 0.01, 30))], 1)
    far = np.round(pts[:6]).astype(int)
    D[far[:, 1], far[:, 0]] *= 5.0
    s = depth_scale(D, pts, X, np.eye(4), 3)
    assert s == pytest.approx(0.7, rel=0.02)
    # the plain closed form over all anchors would be far off
    d_all = sample_depth(D, pts)
    assert np.dot(d_all, X[:, 2]) / np.dot(d_all, d_all) < 0.4
