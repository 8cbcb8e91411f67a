"""The palms' skin model and one arm's skin region (stages/geometry/_skin.py), and how the observer
adds that region to the arm mask (stages/geometry/_observe._add_skin). Synthetic pictures whose
colours are known; no MediaPipe needed."""

from __future__ import annotations

import numpy as np
import pytest

from stages.geometry import _observe, _skin

cv2 = pytest.importorskip("cv2")

SKIN = (205, 150, 125)        # RGB of the synthetic skin
OTHER = (60, 90, 200)         # a blue sleeve / background
FUR = (120, 200, 90)          # a green held object

# a right hand seen from above, fingers up: landmarks 0..20 (only 0, 1, 5, 9, 13, 17 matter)
HAND = np.full((21, 2), np.nan)
HAND[[0, 1, 5, 9, 13, 17]] = [[100, 120], [80, 110], [85, 80], [100, 76], [112, 78], [120, 84]]


def _ycc(rgb) -> np.ndarray:
    return cv2.cvtColor(np.uint8([[rgb]]), cv2.COLOR_RGB2YCrCb)[0, 0].astype(float)


def _scene(H=200, W=200, seed=0) -> np.ndarray:
    """Blue background; a skin palm polygon and a skin forearm strip below it (rows 118-199,
    columns 90-110); a separate skin blob far away; mild noise."""
    img = np.zeros((H, W, 3), np.uint8)
    img[:] = OTHER
    cv2.fillConvexPoly(img, np.round(HAND[[0, 1, 5, 9, 13, 17]]).astype(np.int32), SKIN)
    img[118:, 90:111] = SKIN
    img[10:30, 170:190] = SKIN                     # not connected to the hand
    rng = np.random.default_rng(seed)
    return np.clip(img + rng.normal(0, 2.0, img.shape), 0, 255).astype(np.uint8)


def test_model_learns_the_palm_chroma_and_refits_on_its_core():
    img = _scene()
    # a held object covering a third of the palm polygon: the refit keeps the skin's chroma
    cv2.rectangle(img, (80, 76), (92, 122), FUR, -1)
    m = _skin.model([img], [(0, HAND)])
    assert m is not None
    mu, icov = m
    want = _ycc(SKIN)[1:]
    assert np.allclose(mu, want, atol=3.0), (mu, want)
    assert np.all(np.linalg.eigvalsh(icov) > 0)
    # no usable hand: no model
    assert _skin.model([img], []) is None
    assert _skin.model([img], [(0, np.full((21, 2), np.nan))]) is None


def test_distance2_matches_a_per_pixel_reference():
    img = _scene()
    m = _skin.model([img], [(0, HAND)])
    d2 = _skin.distance2(img, m)
    mu, icov = m
    ycc = cv2.cvtColor(img, cv2.COLOR_RGB2YCrCb).astype(np.float64)
    for y, x in [(100, 100), (150, 100), (5, 5), (20, 180)]:
        d = ycc[y, x, 1:] - mu
        assert d2[y, x] == pytest.approx(float(d @ icov @ d), rel=1e-4, abs=1e-3)
    # a list of pixels f[N,3] gives the same values as the image
    px = img[[100, 150, 5], [100, 100, 5]]
    np.testing.assert_allclose(_skin.distance2(px, m), d2[[100, 150, 5], [100, 100, 5]],
                               rtol=1e-5, atol=1e-4)
    assert d2[150, 100] < _skin.SKIN_D2 < d2[5, 5]


def test_arm_region_is_the_skin_connected_to_the_hand():
    img = _scene()
    m = _skin.model([img], [(0, HAND)])
    reg = _skin.arm_region(img, m, HAND)
    assert reg[150, 100] and reg[100, 100]        # forearm strip and palm
    assert not reg[20, 180]                       # the separate blob
    assert not reg[5, 5]                          # the background
    # reach: only within 40 px of the wrist (landmark 0 at (100, 120))
    near = _skin.arm_region(img, m, HAND, reach=40.0)
    assert near[150, 100] and not near[190, 100]
    # seeded by a wrist point alone
    assert _skin.arm_region(img, m, None, wrist=(100, 150))[180, 100]
    # nothing to seed, or no model: empty
    assert not _skin.arm_region(img, m, None, None).any()
    assert not _skin.arm_region(img, None, HAND).any()


def _hands_out(score=0.9):
    return [[(HAND.copy(), np.full((21, 3), np.nan), "right", score)]]


def test_add_skin_fills_what_segmentation_missed_only():
    img = _scene()
    mask = np.zeros((1, 200, 200), np.uint8)      # the segmentation missed the arm
    n, regions = _observe._add_skin([img], _hands_out(), mask, 1.0)
    assert n == 1
    assert mask[0, 150, 100] and mask[0, 100, 100] and not mask[0, 20, 180]
    assert regions[0, 150, 100]
    # a segmentation that already covers the arm is kept as it is
    seg = np.zeros((1, 200, 200), np.uint8)
    seg[0, 60:, 70:130] = 1
    before = seg.copy()
    n, regions = _observe._add_skin([img], _hands_out(), seg, 1.0)
    assert n == 0 and np.array_equal(seg, before) and regions[0].any()
    # an unconfident hand seeds nothing
    mask = np.zeros((1, 200, 200), np.uint8)
    assert _observe._add_skin([img], _hands_out(0.2), mask, 1.0)[0] == 0 and not mask.any()


def test_add_skin_drops_a_region_larger_than_an_arm():
    # the whole picture is skin-coloured (a wooden table, fur): the region is not an arm
    img = _scene()
    img[:] = SKIN
    cv2.fillConvexPoly(img, np.round(HAND[[0, 1, 5, 9, 13, 17]]).astype(np.int32), SKIN)
    mask = np.zeros((1, 200, 200), np.uint8)
    n, regions = _observe._add_skin([img], _hands_out(), mask, 1.0)
    assert n == 0 and not mask.any() and not regions.any()


def test_add_skin_at_the_models_scale_maps_back():
    img = _scene()
    up = np.repeat(np.repeat(img, 2, axis=0), 2, axis=1)
    big_hand = (HAND + 0.5) * 2 - 0.5
    mask = np.zeros((1, 400, 400), np.uint8)
    hands = [[(big_hand, np.full((21, 3), np.nan), "right", 0.9)]]
    n, regions = _observe._add_skin([up], hands, mask, 0.5)
    assert n == 1
    assert mask[0, 300, 200] and mask[0, 200, 200] and not mask[0, 40, 360]


def test_the_model_through_a_memo_reads_again_only_a_changed_frame(tmp_path):
    """model_memo equals model(); after one frame's key changes, that frame's samples are
    read again, the others come from the memo (a frame that is read counts), and the model is
    the one of the changed frames."""
    from store.memo import Memo

    frames = [_scene(seed=s) for s in range(6)]
    hands = [(t, HAND) for t in range(6)]

    class Counted(list):
        reads: list = []

        def __getitem__(self, t):
            self.reads.append(t)
            return list.__getitem__(self, t)

    keys = [f"k{t}" for t in range(6)]
    a = Memo(tmp_path / "a")
    got = _skin.model_memo(Counted(frames), hands, memo=a, keys=keys)
    ref = _skin.model(frames, hands)
    for x, y in zip(got, ref):
        np.testing.assert_array_equal(x, y)
    frames[3] = frames[3].copy()
    cv2.rectangle(frames[3], (80, 76), (92, 122), FUR, -1)
    keys[3] = "k3-edited"
    seen = Counted(frames)
    seen.reads = []
    b = Memo(tmp_path / "b", tmp_path / "a")
    got = _skin.model_memo(seen, hands, memo=b, keys=keys)
    assert seen.reads == [3]
    for x, y in zip(got, _skin.model(frames, hands)):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(got[0], ref[0])
