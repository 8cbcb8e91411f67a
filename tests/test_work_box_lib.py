"""Enhancement works on the bracelet's region: the box results match the whole-frame ones
there (the simple reference), and nothing outside the box is computed."""

import cv2
import numpy as np

from stages.common.colour import to_linear
from stages.common.frames import work_box
from stages.enhance.decompose import decompose, illuminant
from stages.enhance.normals import normals_from_depth

rng = np.random.default_rng(5)
K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])


def _frame(h=240, w=320):
    t = cv2.GaussianBlur(rng.uniform(0, 255, (h, w, 3)).astype(np.float32), (0, 0), 3.0)
    ramp = np.linspace(0.5, 1.2, w)[None, :, None]           # a light falloff across
    return np.clip(128 + 3 * (t - 128) * ramp, 0, 255).astype(np.uint8)


def test_work_box_is_the_non_background_box_grown_and_clipped():
    bg = np.ones((100, 120), bool)
    bg[40:60, 50:70] = False
    rows, cols = work_box(bg, 10)
    assert (rows.start, rows.stop, cols.start, cols.stop) == (30, 70, 40, 80)
    rows, cols = work_box(bg, 1000)
    assert (rows.start, rows.stop, cols.start, cols.stop) == (0, 100, 0, 120)
    assert work_box(np.ones((5, 5), bool), 3) is None


def test_decompose_in_the_box_matches_the_whole_frame_inside_it():
    f = _frame()
    lin = to_linear(f)
    full = decompose(lin, illum=illuminant(lin))
    bg = np.ones(f.shape[:2], bool)
    bg[90:150, 120:200] = False                              # the region enhancement changes
    c = work_box(bg, 96)                                     # the stage default margin
    part = decompose(lin[c], illum=illuminant(lin))
    inner = (slice(90 - c[0].start, 150 - c[0].start), slice(120 - c[1].start, 200 - c[1].start))
    for a, b in zip(full, part):
        ref, got = a[c][inner], b[inner]
        rel = np.abs(got - ref) / np.maximum(np.abs(ref), 1e-3)
        assert np.median(rel) < 0.02 and np.percentile(rel, 99) < 0.15
    rec = part[0] * part[1] + part[2]                         # still exact
    assert np.allclose(rec, lin[c], atol=1e-5)


def test_normals_in_the_box_match_the_whole_frame_inside_it():
    H, W = 240, 320
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
    # a tilted plane and a bump: z = 0.5 + 0.0005 x + 0.05 exp(-r^2 / 40^2)
    D = (0.5 + 0.0005 * xs + 0.05 * np.exp(-((xs - 160) ** 2 + (ys - 120) ** 2) / 1600.0))
    D = D.astype(np.float32)[None]
    full = normals_from_depth(D, K)[0]
    bg = np.ones((H, W), bool)
    bg[90:150, 120:200] = False
    c = work_box(bg, 16)
    Kc = K.copy()
    Kc[0, 2] -= c[1].start
    Kc[1, 2] -= c[0].start
    part = normals_from_depth(D[:, c[0], c[1]], Kc)[0]
    inner = (slice(90 - c[0].start, 150 - c[0].start), slice(120 - c[1].start, 200 - c[1].start))
    cos = np.sum(full[c][inner] * part[inner], axis=-1)
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))).max() < 2.0
