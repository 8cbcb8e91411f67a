"""Tests for stages/geometry/_observe.py, the per-frame arm observer (CPU, ~30 s on 2 cores).

The mask geometry (forearm axis and width) runs on synthetic masks and needs nothing extra. The
observer needs MediaPipe (see _hand.INSTALL); those tests skip without it, and skip when the
shared photos / clips in ../shared/data are absent. Clips are read with OpenCV, a few frames each.
"""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from stages.geometry import _observe

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
PHOTOS = DATA / "photos"
VIDEOS = DATA / "videos"
CAM1 = VIDEOS / "handpose3d_cam1_test.mp4"
PILLOW = VIDEOS / "cotracker_pillow.mp4"
CAM0 = VIDEOS / "handpose3d_cam0_test.mp4"
ANN = ROOT / "tests" / "data" / "annotations"

MP_MISSING = _observe.missing()
needs_mp = pytest.mark.skipif(MP_MISSING is not None, reason=str(MP_MISSING))
BLACK = np.zeros((1, 64, 64, 3), np.uint8)


def _need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"{path} is absent (shared data)")
    return path


def _photo(name: str) -> np.ndarray:
    cv2 = pytest.importorskip("cv2")
    img = cv2.imread(str(_need(PHOTOS / name)))
    assert img is not None, name
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _clip(path: Path, start: int, n: int, stride: int = 1) -> np.ndarray:
    """u8[n,H,W,3] RGB: frames start, start + stride, ... of a video."""
    cv2 = pytest.importorskip("cv2")
    cap = cv2.VideoCapture(str(_need(path)))
    cap.set(cv2.CAP_PROP_POS_FRAMES, start)
    out, i = [], 0
    while len(out) < n:
        ok, f = cap.read()
        if not ok:
            break
        if i % stride == 0:
            out.append(cv2.cvtColor(f, cv2.COLOR_BGR2RGB))
        i += 1
    cap.release()
    assert len(out) == n, f"{path.name}: read {len(out)} of {n} frames"
    return np.stack(out)


# --------------------------------------------------------------------------- synthetic masks
def _arm_mask(angle_deg: float, *, width: float = 40.0, size=(320, 400), wrist=(200.0, 160.0)):
    """u8[H,W] mask: a `width` px rectangle "forearm" from `wrist` toward `angle_deg` (image
    angle, x right, y down) and an elliptic "hand" blob on the other side; (mask, wrist, u)."""
    cv2 = pytest.importorskip("cv2")
    H, W = size
    a = math.radians(angle_deg)
    u = np.array([math.cos(a), math.sin(a)])
    n = np.array([-u[1], u[0]])
    w = np.array(wrist)
    corners = np.array([w + 0.5 * width * n, w + 300 * u + 0.5 * width * n,
                        w + 300 * u - 0.5 * width * n, w - 0.5 * width * n])
    m = np.zeros((H, W), np.uint8)
    cv2.fillPoly(m, [np.rint(corners * 16).astype(np.int32)], 1, lineType=cv2.LINE_8, shift=4)
    c = w - 45 * u
    cv2.ellipse(m, (round(c[0]), round(c[1])), (50, 32), angle_deg, 0, 360, 1, -1)
    return m, w, u


@pytest.mark.parametrize("angle", [0.0, 37.0, 135.0, 200.0, 290.0])
def test_mask_axis_follows_the_rectangle_not_the_hand(angle):
    m, w, u = _arm_mask(angle)
    axis, conf = _observe.forearm_axis_from_mask(m, w, 70.0, hand_dir=-u)
    assert conf > 0.3
    err = math.degrees(math.acos(np.clip(axis @ u, -1, 1)))
    assert err < 3.0, (angle, axis, err)
    # the previous frame's axis as prior gives the same answer
    axis2, _ = _observe.forearm_axis_from_mask(m, w, 70.0, hand_dir=-u, prior=u)
    assert math.degrees(math.acos(np.clip(axis2 @ u, -1, 1))) < 3.0


def test_mask_axis_nothing_there():
    axis, conf = _observe.forearm_axis_from_mask(np.zeros((50, 50), np.uint8), (25, 25), 10.0)
    assert conf == 0.0 and np.all(np.isnan(axis))


@pytest.mark.parametrize("angle,width", [(0.0, 40.0), (37.0, 40.0), (135.0, 28.0),
                                         (290.0, 55.0)])
def test_mask_width_matches_the_rectangle(angle, width):
    m, w, u = _arm_mask(angle, width=width)
    got, conf = _observe.forearm_width(m, w, u, width)
    assert abs(got - width) <= 2.0, (angle, width, got)
    assert conf > 0.5


def test_mask_width_off_the_mask_is_nan():
    m, w, u = _arm_mask(0.0)
    got, conf = _observe.forearm_width(m, w, -u, 200.0)  # 200 px into the empty side
    assert math.isnan(got) and conf == 0.0


def test_import_is_cheap():
    code = ("import sys; import stages.geometry._observe; "
            "print('mediapipe' in sys.modules, 'cv2' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                         text=True, check=True).stdout.split()
    assert out == ["False", "False"]


# --------------------------------------------------------------------------- observer
@needs_mp
@pytest.mark.parametrize("frames,kw,match", [
    ([], {}, "empty"),
    (np.zeros((1, 8, 8, 3), np.float32), {}, "u8"),
    (np.zeros((1, 8, 8), np.uint8), {}, "u8"),
    (BLACK, {"arm": "up"}, "arm"),
    (BLACK, {"seed": (np.nan, 3)}, "seed"),
    (BLACK, {"seed_frame": 1}, "seed_frame"),
    (BLACK, {"max_side": 0}, "max_side"),
    (BLACK, {"hands": False, "pose": False}, "enable"),
    (5, {}, "sequence"),
])
def test_bad_input_raises_one_line(frames, kw, match):
    with pytest.raises(ValueError, match=match) as e:
        _observe.observe(frames, **kw)
    assert "\n" not in str(e.value)


def test_ragged_frames_raise():
    if MP_MISSING is not None:
        pytest.skip(MP_MISSING)
    frames = [np.zeros((64, 64, 3), np.uint8), np.zeros((64, 48, 3), np.uint8)]
    with pytest.raises(ValueError, match="share one size"):
        _observe.observe(frames)


@needs_mp
@pytest.mark.parametrize("name", ["hamer_test1.jpg", "hamer_test3.jpg"])
def test_photo_wrist_and_axis(name):
    img = _photo(name)
    H, W = img.shape[:2]
    calls = []
    o = _observe.observe([img], progress=calls.append)
    assert calls == [1]
    assert o["wrist"].shape == (1, 2) and o["wrist"].dtype == np.float32
    assert o["hand"].shape == (1, 21, 2) and o["hand_world"].shape == (1, 21, 3)
    assert o["mask"].shape == (1, H, W) and o["mask"].dtype == np.uint8
    x, y = o["wrist"][0]
    assert 0 <= x <= W - 1 and 0 <= y <= H - 1
    assert o["wrist_conf"][0] > 0.3
    assert abs(np.linalg.norm(o["axis"][0]) - 1) < 1e-4 and o["axis_conf"][0] > 0.3
    assert o["attrs"]["sources"][0] in ("pose", "mask", "skin")
    assert o["attrs"]["arm"] in ("left", "right")
    assert 0 < o["conf"][0] <= 1
    if np.isfinite(o["palm_normal"][0, 0]):
        assert abs(np.linalg.norm(o["palm_normal"][0]) - 1) < 1e-4


@needs_mp
def test_cam1_forearm_enters_from_the_left():
    frames = _clip(CAM1, 0, 20, stride=2)
    o = _observe.observe(frames)
    found = np.isfinite(o["wrist"][:, 0])
    assert found.mean() >= 0.8, found
    ax = o["axis"][found]
    ok = np.isfinite(ax[:, 0])
    assert ok.mean() >= 0.8
    # the arm comes in from the image's left edge (the person sits at the left): wrist -> elbow
    # points left on most frames, whatever the hand does
    assert np.mean(ax[ok, 0] < 0) >= 0.8, ax
    assert o["attrs"]["hands_frames"] >= 14
    w = o["width_px"][np.isfinite(o["width_px"])]
    assert len(w) >= 10 and 35 <= np.median(w) <= 110  # ~52-70 px wrist here
    # the right hand lies palm-down on the desk: its back faces up (image -y) on most frames
    pn = o["palm_normal"][np.isfinite(o["palm_normal"][:, 0])]
    assert len(pn) >= 10 and np.mean(pn[:, 1] < 0) >= 0.7, pn
    assert np.allclose(np.linalg.norm(pn, axis=1), 1, atol=1e-4)


@needs_mp
def test_max_side_maps_back_to_input_pixels():
    cv2 = pytest.importorskip("cv2")
    big = _clip(CAM1, 30, 1)[0]
    small = cv2.resize(big, (360, 360), interpolation=cv2.INTER_AREA)
    up = np.repeat(np.repeat(small, 2, axis=0), 2, axis=1)  # 720 px; area-downscales to `small`
    a = _observe.observe([small], max_side=640)
    b = _observe.observe([up], max_side=360)
    assert b["attrs"]["scale"] == 0.5 and b["mask"].shape == (1, 720, 720)
    wa, wb = a["wrist"][0], b["wrist"][0]
    assert np.all(np.isfinite(wa))
    # half-pixel centres: x_720 = (x_360 + 0.5) * 2 - 0.5
    assert np.allclose(wb, (wa + 0.5) * 2 - 0.5, atol=2.0), (wa, wb)
    assert np.allclose(a["axis"][0], b["axis"][0], atol=0.05)


@needs_mp
def test_seed_picks_the_nearest_arm_on_pillow():
    # frames 10-20: the bracelet wrist (image right, x ~315) is seen first; from frame 15 only
    # the other hand (image left, x ~30) is found. Following must stay on the seeded arm and not
    # jump 280 px to the other hand when its own is lost. (MediaPipe's handedness for the
    # bracelet hand flips from frame to frame here, so the arm's name is not asserted.)
    frames = _clip(PILLOW, 10, 11)
    a = _observe.observe(frames, seed=(315, 182), seed_frame=0, pose=False)
    x = a["wrist"][:, 0]
    assert np.isfinite(x[0]) and abs(x[0] - 315) < 30
    assert np.isfinite(x).sum() >= 4 and np.all(x[np.isfinite(x)] > 200), x
    b = _observe.observe(frames, seed=(30, 186), seed_frame=5, pose=False)
    x = b["wrist"][:, 0]
    assert np.isfinite(x[5]) and abs(x[5] - 30) < 30
    assert np.isfinite(x).sum() >= 4 and np.all(x[np.isfinite(x)] < 200), x
    assert {a["attrs"]["arm"], b["attrs"]["arm"]} <= {"left", "right"}


@needs_mp
def test_cam0_skin_region_gives_the_arm_segmentation_missed():
    # handpose3d cam0 frames 72-83 (top view of a bare forearm over a desk): the segmenter
    # takes the mouse pad and leaves most of the arm out, so without the hand's skin region
    # the forearm axis is lost on frames 75-84. With it the axis is found, near the annotation.
    from stages.evaluate import _annotations

    ann = _annotations.load(_need(ANN / "handpose3d_cam0_test.json"))
    frames = _clip(CAM0, 72, 12)
    o = _observe.observe(frames)
    assert o["attrs"]["skin_frames"] >= 4
    assert np.isfinite(o["axis"][:, 0]).sum() >= 10
    for t in (75, 80):
        e = _annotations.frame_errors(ann.frames[t], o["wrist"][t - 72], o["axis"][t - 72])
        assert e["axis_err_deg"] <= 20.0, (t, e)      # measured 11 and 16 deg at 720 px
        assert e["perp_widths"] <= 0.3, (t, e)


@needs_mp
def test_the_skin_part_through_a_memo_gives_the_same_observation(tmp_path):
    """observe with the landmarks stage's memo: the same outputs as without; a rerun takes
    the skin model and every frame's skin region from the previous entries, and computes a
    frame's region again where its frame key changed (an edited frame)."""
    from store.memo import Memo

    frames = _clip(CAM0, 72, 6)
    ref = _observe.observe(frames)
    assert ref["attrs"]["skin_frames"] >= 2
    keys = [f"k{t}" for t in range(len(frames))]
    first = Memo(tmp_path / "a")
    got = _observe.observe(frames, memo=first, frame_keys=keys)
    for k in ("wrist", "axis", "width_px", "mask", "conf"):
        np.testing.assert_array_equal(got[k], ref[k])
    n = first.misses
    assert n >= 3 and first.hits == 0     # the model, the frames' samples and regions
    again = Memo(tmp_path / "b", tmp_path / "a")
    keys[3] = "k3-edited"
    got = _observe.observe(frames, memo=again, frame_keys=keys)
    # the model reads frame 3 too (it samples every confident palm): the model, frame 3's
    # samples and frame 3's region are computed again, the other frames' samples are taken
    assert again.misses == 3 and again.hits == n - 3
    for k in ("wrist", "axis", "width_px", "mask", "conf"):
        np.testing.assert_array_equal(got[k], ref[k])


@needs_mp
def test_observe_leaves_stderr_clean(capfd):
    # MediaPipe's graphs print INFO/WARNING lines to fd 2 when they start; `flow run --quiet`
    # and log files must not show them
    _observe.observe(np.zeros((2, 96, 96, 3), np.uint8))
    err = capfd.readouterr().err
    assert "W0000" not in err and "XNNPACK" not in err, err


@needs_mp
def test_the_two_thread_pass_gives_what_the_models_give_one_after_another():
    """_detect runs Pose on a second thread beside Hands; a plain loop over the same models
    (tracking mode, same options), one call after another, is the reference."""
    frames = _clip(CAM0, 40, 12, stride=2)   # Pose finds the person on half of them
    pose_xy, pose_vis, hands_out, mask, s, _ms = _observe._detect(
        frames, len(frames), max_side=max(frames.shape[1:3]), use_hands=True, use_pose=True,
        use_segment=True, progress=None)
    assert s == 1.0
    mp_pose, mp_hands, mp_selfie = _observe._solutions()
    pose = mp_pose.Pose(static_image_mode=False, model_complexity=1, smooth_landmarks=True,
                        enable_segmentation=True, smooth_segmentation=True,
                        min_detection_confidence=_observe.MP_THRESHOLD,
                        min_tracking_confidence=_observe.MP_THRESHOLD)
    hands = mp_hands.Hands(static_image_mode=False, max_num_hands=2, model_complexity=1,
                           min_detection_confidence=_observe.MP_THRESHOLD,
                           min_tracking_confidence=_observe.MP_THRESHOLD)
    selfie = mp_selfie.SelfieSegmentation(model_selection=0)
    H, W = frames.shape[1:3]
    seen = 0
    try:
        for i, f in enumerate(frames):
            f = np.ascontiguousarray(f)
            r = pose.process(f)
            seg = r.segmentation_mask
            if r.pose_landmarks is None:
                assert np.isnan(pose_xy[i]).all()
                seg = selfie.process(f).segmentation_mask
            else:
                seen += 1
                ref = np.array([[p.x * W - 0.5, p.y * H - 0.5] for p in r.pose_landmarks.landmark])
                np.testing.assert_allclose(pose_xy[i], ref, atol=1e-6)
                np.testing.assert_allclose(pose_vis[i],
                                           [p.visibility for p in r.pose_landmarks.landmark],
                                           atol=1e-6)
            assert np.array_equal(mask[i], np.asarray(seg) > _observe.SEG_THRESHOLD)
            rh = hands.process(f).multi_hand_landmarks or []
            assert len(rh) == len(hands_out[i])
            for lm, got in zip(rh, hands_out[i]):
                ref = np.array([[p.x * W - 0.5, p.y * H - 0.5] for p in lm.landmark])
                np.testing.assert_allclose(got[0], ref, atol=1e-6)
    finally:
        for m in (pose, hands, selfie):
            m.close()
    assert 3 <= seen <= len(frames) - 3 and sum(len(h) for h in hands_out) >= 6
