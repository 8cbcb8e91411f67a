"""Tests of the oracle renderer (stages/demo/_oracle.py): the demo scene with the gold bangle
physically present, checked against _scene.render, the Gaussian bracelet and the light."""
import cv2
import numpy as np
import pytest

from stages.demo import _oracle as O
from stages.demo import _scene as S
from stages.splat import raster as _raster
from stages.splat._bracelets import BAND_THICKNESS, BAND_WIDTH, procedural_bracelet

MID = S.SceneParams(frames=8, width=320, height=240, seed=1)
BIG = S.SceneParams(frames=8, width=960, height=720, seed=1)
R_IN = 0.034
R_OUT = R_IN + BAND_THICKNESS
_LUMA = np.array([0.2126, 0.7152, 0.0722])


@pytest.fixture(scope="module")
def mid():
    return S.render(MID, 0, 4), O.render_oracle(MID, 0, 4)


@pytest.fixture(scope="module")
def big():
    return S.render(BIG, 1, 3), O.render_oracle(BIG, 1, 3)


def _points(depth, K):
    H, W = depth.shape
    v, u = np.mgrid[0:H, 0:W].astype(float)
    z = depth.astype(float)
    return np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1)


def _project(K, P):
    return np.array([K[0, 0] * P[0] / P[2] + K[0, 2], K[1, 1] * P[1] / P[2] + K[1, 2]])


def test_shapes(mid):
    _, o = mid
    n, H, W = 4, MID.height, MID.width
    assert o["frames"].shape == (n, H, W, 3) and o["frames"].dtype == np.uint8
    for k in ("mask", "shadow", "depth"):
        assert o[k].shape == (n, H, W) and o[k].dtype == np.float32, k
    assert 0 <= o["mask"].min() and o["mask"].max() <= 1
    assert 0 <= o["shadow"].min() and o["shadow"].max() <= 1 + 1e-6
    assert np.isfinite(o["depth"]).all()
    with pytest.raises(ValueError, match=r"glass_beads, got 'stone_bangle'"):
        O.render_oracle(MID, 0, 1, kind="stone_bangle")


def test_identical_outside_band_and_shadow(mid):
    """Byte-identical frames (noise included) outside the band, its cast shadow and a 1 px ring
    around both (the scene's anti-aliased edge pixels, whose subsamples may be shadowed)."""
    r, o = mid
    for k in range(4):
        touched = (o["mask"][k] > 0) | (o["shadow"][k] < 1)
        region = cv2.dilate(touched.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        assert 0 < region.mean() < 0.03
        diff = np.abs(o["frames"][k].astype(int) - r["frames"][k].astype(int)).max(-1)
        assert diff[~region].max() == 0, k                       # exact: tolerance 0
        assert diff[region].max() > 30                           # the band is really there
        assert np.array_equal(o["depth"][k][o["mask"][k] == 0], r["depth"][k][o["mask"][k] == 0])
        assert (o["depth"][k] <= r["depth"][k]).all()


def test_skin_shading_copy_is_exact():
    """The oracle's visibility-aware copy of _scene._shade_skin equals it for visibility 1."""
    c = S._clip(MID)
    fr = S._Frame(c, 2)
    tr = O._trace_scene(fr, c.rx.ravel(), c.ry.ravel())
    sk = tr[4] >= 0
    pts = tuple(fr.o[k] + tr[3][sk] * tr[5][k][sk] for k in range(3))
    a, ea, _ = S._shade_skin(c, fr, tr[4][sk], *pts)
    b, eb = O._shade_skin_vis(c, fr, tr[4][sk], *pts, np.ones(sk.sum()))
    assert np.array_equal(a, b) and np.array_equal(ea, eb)


def test_mask_occluded_by_arm(mid):
    r, o = mid
    K = S.intrinsics(MID)
    band = O._Band(R_IN)
    for k in range(4):
        T = r["bracelet_pose"][k]
        d = O.S._xf(T[:3, :3].T, *(_points(np.ones((MID.height, MID.width)), K).transpose(2, 0, 1)))
        full = np.isfinite(band.hit(-T[:3, :3].T @ T[:3, 3], *d)[0])   # whole ring, no arm
        vis = o["mask"][k] >= 0.5
        assert vis.sum() > 100
        assert vis.sum() < 0.8 * full.sum()                      # the arm hides the back
        assert (vis & ~cv2.dilate(full.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)).sum() == 0


def test_mask_matches_gaussian_bracelet(big):
    """IoU >= 0.85 with the Gaussian bracelet (alpha >= 0.5, in front of the scene).  At
    960x720: the Gaussian silhouette is ~1 px wider than the true band on every edge (surfel
    std ~0.6 px + 0.3 px^2 dilation), which at 320x240 alone costs IoU ~0.3."""
    r, o = big
    g = procedural_bracelet("gold_bangle", n=20000)
    K = S.intrinsics(BIG)
    for k in range(2):
        fr = _raster.render(g, viewmat=r["bracelet_pose"][k], K=K, width=BIG.width,
                            height=BIG.height).finished(BIG.height, BIG.width)
        gm = (fr["alpha"] >= 0.5) & (fr["depth"] <= r["depth"][k])
        om = o["mask"][k] >= 0.5
        iou = (gm & om).sum() / (gm | om).sum()
        assert iou >= 0.85, (k, iou)


def test_cast_shadow_direction_and_extent(mid):
    r, o = mid
    K = S.intrinsics(MID)
    lt = S.light(MID)
    H, W = MID.height, MID.width
    v, u = np.mgrid[0:H, 0:W].astype(float)
    for k in range(4):
        T, l = r["bracelet_pose"][k], lt["direction_cam"][k]
        m, s = o["mask"][k], 1.0 - o["shadow"][k]
        assert s.max() > 0.3 and (s > 0).sum() > 20
        bc = np.array([(u * m).sum(), (v * m).sum()]) / m.sum()
        sc = np.array([(u * s).sum(), (v * s).sum()]) / s.sum()
        c = T[:3, 3]
        ldir = _project(K, c + 0.05 * l) - _project(K, c)
        assert np.dot(sc - bc, ldir) < 0, k                      # away from the light
        # every shadowed point lies behind the band as seen from the light, within its disk
        P = _points(o["depth"][k], K)[s > 0] - c
        along = P @ l
        perp = np.linalg.norm(P - along[:, None] * l, axis=1)
        dist = np.linalg.norm(P, axis=1)
        rad = np.hypot(R_OUT, BAND_WIDTH / 2)
        closest = np.where(along < 0, perp, dist)                # light ray p + s l, s >= 0
        assert (closest <= rad + dist * np.tan(np.radians(lt["angular_radius_deg"])) * 1.5
                + 0.002).all()                                   # ... meets the band's sphere
        assert dist.max() < 0.25 and np.median(dist) < 0.12


def test_band_brighter_facing_light(big):
    """Outer-surface band pixels whose normal faces the light are brighter than those facing
    away (normals from the oracle depth and the true pose, independent of the shading)."""
    r, o = big
    K = S.intrinsics(BIG)
    lt = S.light(BIG)
    for k in range(2):
        T = r["bracelet_pose"][k]
        full = o["mask"][k] == 1
        Pc = _points(o["depth"][k], K)[full]
        Pb = (Pc - T[:3, 3]) @ T[:3, :3]                         # bracelet-local
        rad = np.hypot(Pb[:, 0], Pb[:, 1])
        outer = (np.abs(rad - R_OUT) < 2e-4) & (np.abs(Pb[:, 2]) < BAND_WIDTH / 2 - 5e-4)
        nb = np.stack([Pb[:, 0] / rad, Pb[:, 1] / rad, np.zeros(len(rad))], 1)
        ndl = nb @ (T[:3, :3].T @ lt["direction_cam"][k])
        lum = (o["frames"][k][full].astype(float) @ _LUMA)
        lit, dark = outer & (ndl > 0.3), outer & (ndl < -0.1)
        assert lit.sum() > 20 and dark.sum() > 20, (lit.sum(), dark.sum())
        assert lum[lit].mean() > 1.3 * lum[dark].mean(), (lum[lit].mean(), lum[dark].mean())


def test_jade_beads_match_the_gaussian_bracelet_and_leave_the_rest_alone():
    """The bead kinds: spheres at the builder's centres. Their silhouette matches the Gaussian
    bracelet of the same kind and seed (IoU >= 0.8 at 960x720, the cord left out), frames
    equal the scene away from the beads and their shadow, each bead shows its own green
    (the per-bead colours) and is lit from the light's side."""
    r, o = S.render(BIG, 1, 2), O.render_oracle(BIG, 1, 2, kind="jade_beads")
    g = procedural_bracelet("jade_beads", n=20000)
    K = S.intrinsics(BIG)
    fr = _raster.render(g, viewmat=r["bracelet_pose"][0], K=K, width=BIG.width,
                        height=BIG.height).finished(BIG.height, BIG.width)
    gm = (fr["alpha"] >= 0.5) & (fr["depth"] <= r["depth"][0])
    om = o["mask"][0] >= 0.5
    assert (gm & om).sum() / (gm | om).sum() >= 0.8
    changed = np.any(o["frames"][0] != r["frames"][0], axis=-1)
    near = cv2.dilate(((o["mask"][0] > 0) | (o["shadow"][0] < 1)).astype(np.uint8),
                      np.ones((3, 3), np.uint8)) > 0
    assert not (changed & ~near).any()
    px = o["frames"][0][om].astype(float)
    assert np.median(px[:, 1]) > np.median(px[:, 0]) + 20          # green beads
    assert px[:, 1].std() > 10                                     # shading and bead variety
