"""stages.evaluate._annotations: loading/validation, the centre/axis scores on synthetic
annotations with known answers, frame-to-frame changes, and the hand-made files of the real clips
(every `every`-th frame present, points inside the frame; frame count checked against the video
when ../shared/data/videos is there)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from stages.evaluate._annotations import (
    AnnotationError,
    frame_changes,
    load,
    score,
    to_source_px,
)

ROOT = Path(__file__).resolve().parents[1]
ANN_DIR = ROOT / "tests" / "data" / "annotations"
CLIPS = sorted(ANN_DIR.glob("*.json"))


def _write(tmp_path, frames, **top) -> Path:
    d = {"video": "../shared/data/videos/x.mp4", "size": [720, 720], "every": 5, "arm": "right",
         "annotator": "test", "frames": frames}
    d.update(top)
    p = tmp_path / "a.json"
    p.write_text(json.dumps(d))
    return p


# Forearm along +x from the crease at (100, 200) toward the elbow; width 40 px.
HORIZ = {"wrist": [100, 200], "axis": [[100, 200], [180, 200]], "width_px": 40.0}


@pytest.fixture
def ann(tmp_path):
    return load(_write(tmp_path, {"0": HORIZ, "5": {"visible": False, "why": "out of frame"},
                                  "10": HORIZ}))


def _one(ann, c, d, frame=0, **kw):
    return score(ann, [frame], [c], [d], [True], **kw)


# ----------------------------------------------------------------------------- score
def test_centre_on_axis_inside_interval_is_zero(ann):
    for along in (-0.25, 0.0, 1.0, 2.0):          # interval ends included
        r = _one(ann, [100 + 40 * along, 200], [1, 0])
        assert r["center_err_widths"] == [pytest.approx(0.0, abs=1e-12)]
        assert r["along_widths"] == [pytest.approx(along)]
        assert r["axis_err_deg"] == [pytest.approx(0.0, abs=1e-6)]
        assert r["ok_fraction"] == 1.0 and r["recall"] == 1.0


def test_perpendicular_half_width(ann):
    r = _one(ann, [140, 220], [-3, 0])            # 1 width up, 20 px = 0.5 width off the line
    assert r["center_err_widths"] == [pytest.approx(0.5)]
    assert r["along_widths"] == [pytest.approx(1.0)]
    assert r["axis_err_deg"] == [pytest.approx(0.0, abs=1e-6)]  # any sign and length
    assert r["ok"] == 0 and r["ok_fraction"] == 0.0


def test_outside_interval_adds_to_error(ann):
    r = _one(ann, [100 + 40 * 2.5, 200 + 40 * 0.1], [1, 0])
    assert r["center_err_widths"] == [pytest.approx(0.1 + 0.5)]
    r = _one(ann, [100 - 40 * 0.75, 200], [1, 0])  # 0.5 widths past the hand-side end
    assert r["center_err_widths"] == [pytest.approx(0.5)]
    assert r["along_widths"] == [pytest.approx(-0.75)]


def test_axis_rotated_30_degrees(ann):
    for sgn in (1, -1):
        d = [sgn * math.cos(math.radians(30)), sgn * math.sin(math.radians(30))]
        r = _one(ann, [140, 200], d)
        assert r["axis_err_deg"] == [pytest.approx(30.0)]
    assert _one(ann, [140, 200], [0, 5])["axis_err_deg"] == [pytest.approx(90.0)]
    r = _one(ann, [140, 200], [math.cos(math.radians(9)), math.sin(math.radians(9))])
    assert r["ok"] == 1                            # 9 deg <= 10 deg
    r = _one(ann, [140, 200], [np.nan, np.nan])
    assert r["axis_err_deg"] == [None] and r["ok"] == 0 and r["center_err_widths"] == [0.0]


def test_axis_line_not_through_wrist(tmp_path):
    # axis line y = 210 while the crease is marked at y = 200: perpendicular is to the line
    f = {"wrist": [100, 200], "axis": [[100, 210], [200, 210]], "width_px": 20.0}
    a = load(_write(tmp_path, {"0": f}))
    r = _one(a, [120, 210], [1, 0])
    assert r["center_err_widths"] == [pytest.approx(0.0)]
    assert r["along_widths"] == [pytest.approx(1.0)]


def test_scale_mapping_640_over_720(ann):
    s = 640 / 720
    work = np.array([140.0, 200.0])
    src = (work + 0.5) / s - 0.5
    assert np.allclose(to_source_px(work, s), src)
    w_work = (np.array([140.0, 200.0]) + 0.5) * s - 0.5   # the working pixel of source (140, 200)
    r = _one(ann, w_work, [1, 0], scale=s)
    assert r["center_err_widths"] == [pytest.approx(0.0, abs=1e-9)]
    assert r["along_widths"] == [pytest.approx(1.0)]
    r = _one(ann, [140, 200], [1, 0], scale=s)             # unmapped: lands elsewhere
    assert r["along_widths"][0] == pytest.approx(((140.5 / s - 0.5) - 100) / 40)
    assert r["center_err_widths"][0] == pytest.approx((200.5 / s - 0.5 - 200) / 40)


def test_counts_and_not_visible(ann):
    fi = [0, 5, 10, 7, 15]                          # 7 and 15 are not annotated
    c = [[140, 200]] * 5
    d = [[1, 0]] * 5
    r = score(ann, fi, c, d, [False, True, True, True, True], off_arm=[0, 1, 1, 1, 0])
    assert (r["annotated"], r["visible"], r["not_visible"]) == (3, 2, 1)
    assert r["shown_visible"] == 1 and r["recall"] == 0.5
    assert r["shown_not_visible"] == 1
    assert r["frames"] == [10] and r["ok_fraction"] == 0.5
    assert r["off_arm"] == 2 and r["off_arm_all"] == 3
    assert r["center_err_median"] == pytest.approx(0.0) and r["axis_err_p95"] == pytest.approx(0)
    r = score(ann, [5], [[0, 0]], [[1, 0]], [False])
    assert r["visible"] == 0 and r["recall"] is None and r["ok_fraction"] is None
    assert r["center_err_median"] is None and "off_arm" not in r


def test_undecoded_frames_are_not_scored(ann):
    r = score(ann, [10], [[140, 200]], [[1, 0]], [True])
    assert r["annotated"] == 1 and r["visible"] == 1 and r["recall"] == 1.0


def test_score_bad_inputs(ann):
    with pytest.raises(AnnotationError, match=r"center_px: expected shape \(2, 2\)"):
        score(ann, [0, 5], [[1, 2]], [[1, 0], [1, 0]], [True, True])
    with pytest.raises(AnnotationError, match="duplicate"):
        score(ann, [0, 0], [[1, 2]] * 2, [[1, 0]] * 2, [True, True])
    with pytest.raises(AnnotationError, match="scale"):
        score(ann, [0], [[1, 2]], [[1, 0]], [True], scale=0)
    with pytest.raises(AnnotationError, match="frame_index"):
        score(ann, [0.5], [[1, 2]], [[1, 0]], [True])


# ----------------------------------------------------------------------------- load
@pytest.mark.parametrize("frames, top, msg", [
    ({"0": {"axis": [[0, 0], [1, 1]], "width_px": 3}}, {}, "missing key 'wrist'"),
    ({"0": {"wrist": [1, 2, 3], "axis": [[0, 0], [1, 1]], "width_px": 3}}, {}, r"frame 0\.wrist"),
    ({"0": {"wrist": [1, 2], "axis": [[0, 0]], "width_px": 3}}, {}, r"frame 0\.axis"),
    ({"0": {"wrist": [1, 2], "axis": [[4, 4], [4, 4]], "width_px": 3}}, {}, "coincide"),
    ({"0": {"wrist": [1, 2], "axis": [[0, 0], [1, 1]], "width_px": 0}}, {}, "width_px"),
    ({"a": {"visible": False, "why": "x"}}, {}, "frame key 'a' is not a non-negative integer"),
    ({"-5": {"visible": False, "why": "x"}}, {}, "frame key '-5'"),
    ({"0": {"visible": False}}, {}, "'why'"),
    ({"0": {"wrist": [1, 2], "axis": [[0, 0], [1, 1]], "width_px": 3, "bracelet": "x"}}, {},
     r"frame 0\.bracelet"),
    ({}, {"size": [720]}, "'size'"),
    ({}, {"every": 0}, "'every'"),
])
def test_malformed_files(tmp_path, frames, top, msg):
    with pytest.raises(AnnotationError, match=msg) as e:
        load(_write(tmp_path, frames, **top))
    assert "\n" not in str(e.value) and isinstance(e.value, ValueError)


def test_missing_top_keys_and_bad_json(tmp_path):
    p = tmp_path / "b.json"
    p.write_text(json.dumps({"video": "v.mp4", "frames": {}}))
    with pytest.raises(AnnotationError, match="missing key.*size, every, arm"):
        load(p)
    p.write_text("{not json")
    with pytest.raises(AnnotationError, match="not JSON"):
        load(p)
    with pytest.raises(AnnotationError, match="cannot read"):
        load(tmp_path / "nope.json")


def test_load_roundtrip(ann):
    assert sorted(ann.frames) == [0, 5, 10]
    assert ann.visible(0) and not ann.visible(5) and not ann.visible(3)
    assert ann.size == (720, 720) and ann.every == 5 and ann.arm == "right"


# ----------------------------------------------------------------------------- frame changes
def _pose(tilt_deg, z):
    a = math.radians(tilt_deg)
    P = np.eye(4)
    P[:3, :3] = [[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]]
    P[2, 3] = z
    return P


def test_frame_changes():
    poses = np.stack([_pose(0, 1.0), _pose(10, 1.1), _pose(10, 1.1), _pose(40, 2.0),
                      _pose(45, 2.2)])
    r = frame_changes(poses, [True, True, True, False, True])
    assert r["pairs"] == 2
    assert r["tilt_deg"] == [pytest.approx(10.0), pytest.approx(0.0, abs=1e-6)]
    assert r["scale_change"] == [pytest.approx(0.1), pytest.approx(0.0)]
    assert r["tilt_p95"] == pytest.approx(np.percentile([10.0, 0.0], 95))
    e = frame_changes(poses, [True, False, True, False, True])
    assert e["pairs"] == 0 and e["tilt_p95"] is None and e["scale_p95"] is None
    with pytest.raises(AnnotationError, match="poses"):
        frame_changes(np.zeros((3, 3, 3)), [True] * 3)
    with pytest.raises(AnnotationError, match="shown"):
        frame_changes(poses, [True])


# ----------------------------------------------------------------------------- real clips
def test_annotation_files_exist():
    assert {p.stem for p in CLIPS} >= {"handpose3d_cam1_test", "handpose3d_cam0_test",
                                      "cotracker_pillow", "cotracker_backpack", "cotracker_teddy"}


@pytest.mark.parametrize("path", CLIPS, ids=[p.stem for p in CLIPS])
def test_clip_annotation(path):
    a = load(path)
    assert a.video == f"../shared/data/videos/{path.stem}.mp4" and a.every == 5
    W, H = a.size
    keys = sorted(a.frames)
    assert keys == list(range(0, keys[-1] + 1, a.every))      # every 5th frame, from 0
    for i, f in a.frames.items():
        if not a.visible(i):
            continue
        pts = [f["wrist"], *f["axis"]] + ([f["bracelet"]] if "bracelet" in f else [])
        for x, y in pts:
            assert 0 <= x <= W - 1 and 0 <= y <= H - 1, (i, x, y)
        assert 0 < f["width_px"] < max(W, H) / 2
        (x0, y0), (x1, y1) = f["axis"]
        assert math.hypot(x1 - x0, y1 - y0) >= 0.9 * f["width_px"], i   # ~1 width up the arm
    video = (ROOT / a.video).resolve()
    if not video.exists():
        pytest.skip(f"{video} not present: frame count not checked")
    cv2 = pytest.importorskip("cv2")
    cap = cv2.VideoCapture(str(video))
    n = 0
    try:
        assert (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)),
                int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))) == (W, H)
        while cap.grab():
            n += 1
    finally:
        cap.release()
    assert keys == list(range(0, n, a.every)), f"{n} decoded frames"
