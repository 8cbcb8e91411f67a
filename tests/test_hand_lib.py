"""Tests for stages/geometry/_hand.py and `place.impl: hand` (CPU, a few seconds).

The placement maths runs on synthetic landmarks and needs nothing extra. Detection needs
MediaPipe (see _hand.INSTALL); those tests skip without it. They run on the real photos in
../shared/data/photos against wrist positions marked by hand, and through the engine on the
cotracker pillow clip; they skip when the shared data is absent.
"""

from __future__ import annotations

import importlib
import math
from pathlib import Path

import numpy as np
import pytest

import dag
import executor
from stages.geometry import _hand, _place

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
PHOTOS = DATA / "photos"
PILLOW = DATA / "videos" / "cotracker_pillow.mp4"

try:
    importlib.import_module("mediapipe.python.solutions.hands")
    MP_MISSING = None
except Exception as e:  # ImportError, or the bindings' "initialization failed"
    MP_MISSING = f"mediapipe is not importable ({type(e).__name__}: {e}); {_hand.INSTALL}"
needs_mp = pytest.mark.skipif(MP_MISSING is not None, reason=str(MP_MISSING))


# --------------------------------------------------------------------------- synthetic hands
def _hand_at(wrist, toward_fingers_deg: float, length: float = 100.0, palm: float = 80.0):
    """A flat synthetic hand: landmark 0 at `wrist`, the middle MCP (9) `length` px away in the
    direction `toward_fingers_deg` (image angle, x right, y down), MCPs 5..17 across it spread
    over `palm` px; the fingers continue beyond the MCPs."""
    a = math.radians(toward_fingers_deg)
    f = np.array([math.cos(a), math.sin(a)])            # wrist -> fingers
    s = np.array([-f[1], f[0]])                          # across the palm
    L = np.zeros((21, 2))
    L[0] = wrist
    for finger, off in zip(range(5), (-0.75, -0.5, 0.0, 0.2, 0.5)):
        base = 1 + 4 * finger                           # 1 thumb CMC, 5, 9, 13, 17 MCPs
        for j in range(4):
            d = (0.45 + 0.2 * j) * length if finger == 0 else length * (1.0 + 0.3 * j)
            L[base + j] = np.asarray(wrist) + d * f + off * palm * s
    L[5] = wrist + length * f - 0.5 * palm * s         # index MCP
    L[17] = wrist + length * f + 0.5 * palm * s        # pinky MCP: |5-17| = palm
    return _hand.Hand(landmarks=L, world=None, handedness="Right", score=0.9)


@pytest.mark.parametrize("deg", [-90.0, -30.0, 0.0, 45.0, 120.0, 180.0])
def test_axis_runs_from_the_middle_knuckle_through_the_wrist(deg):
    h = _hand_at((320.0, 240.0), deg)
    p = _hand.placement_from_hand(h, 640, 480)
    L = h.landmarks
    u = (L[0] - L[9]) / np.linalg.norm(L[0] - L[9])   # toward the elbow
    c, e, hd = (np.array(p[k]) for k in ("center", "elbow", "hand"))
    # the three points lie on the 9 -> 0 line, elbow side then centre then hand side
    for q in (c, e, hd):
        r = q - L[0]
        assert abs(r[0] * u[1] - r[1] * u[0]) < 1e-9
    assert np.dot(e - c, u) > 0 and np.dot(hd - c, u) < 0
    # centre proximal of the wrist by CENTER_BACK |0-9|
    assert np.allclose(c, L[0] + _hand.CENTER_BACK * 100.0 * u, atol=1e-9)
    assert np.allclose([np.linalg.norm(e - c), np.linalg.norm(hd - c)], _hand.ARM * 100.0)
    assert set(p) == {"center", "elbow", "hand", "width_px"}


def test_placement_feeds_manual_and_points_the_bracelet_at_the_fingers():
    h = _hand_at((300.0, 200.0), 30.0)
    p = _hand.placement_from_hand(h, 640, 480)
    from stages.geometry.place import ManualCfg

    cfg = ManualCfg(**p)                       # exactly manual's keys and types
    assert cfg.width_px == p["width_px"]
    K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
    P = _place.pose_from_placement(K, cfg.center, cfg.elbow, cfg.hand, 0.5)
    z_img = P[:2, 2] / np.linalg.norm(P[:2, 2])   # the bracelet's +z: elbow -> hand
    fingers = (h.landmarks[9] - h.landmarks[0]) / np.linalg.norm(h.landmarks[9] - h.landmarks[0])
    assert np.dot(z_img, fingers) > 0.99


def test_width_from_the_palm_width_with_an_edge_on_floor():
    face_on = _hand.placement_from_hand(_hand_at((320.0, 240.0), -90.0, 100.0, 80.0), 640, 480)
    assert face_on["width_px"] == pytest.approx(_hand.WIDTH_FACTOR * 80.0)
    # the palm seen edge-on: |5-17| = 10 px; the wrist still shows its thickness
    edge_on = _hand.placement_from_hand(_hand_at((320.0, 240.0), -90.0, 100.0, 10.0), 640, 480)
    assert edge_on["width_px"] == pytest.approx(_hand.LENGTH_FACTOR * 100.0)


@pytest.mark.parametrize("wrist, deg", [
    ((320.0, 470.0), -90.0),    # fingers up, wrist at the bottom: the forearm leaves the image
    ((635.0, 240.0), 180.0),    # fingers left, wrist at the right edge
    ((2.0, 2.0), 45.0),         # a corner, the forearm off toward the top-left
    ((320.0, 520.0), -90.0),    # the wrist itself below the image
    ((700.0, 500.0), -135.0),   # ... and off the bottom-right
])
def test_points_are_clamped_into_the_image_on_the_axis_and_distinct(wrist, deg):
    W, H = 640, 480
    h = _hand_at(wrist, deg)
    p = _hand.placement_from_hand(h, W, H)
    pts = np.array([p["center"], p["elbow"], p["hand"]])
    assert np.all(pts >= 0) and np.all(pts[:, 0] <= W - 1) and np.all(pts[:, 1] <= H - 1)
    for i in range(3):
        _place.check_in_frame(pts[i], W, H, "point")
    d = [np.linalg.norm(pts[i] - pts[j]) for i, j in ((0, 1), (0, 2), (1, 2))]
    assert min(d) >= 1.0 - 1e-9
    u = (h.landmarks[0] - h.landmarks[9]) / np.linalg.norm(h.landmarks[0] - h.landmarks[9])
    e, hd = pts[1] - pts[0], pts[2] - pts[0]
    assert np.dot(e, u) > 0 and np.dot(hd, u) < 0           # the direction survives clamping
    assert abs(e[0] * u[1] - e[1] * u[0]) < 1e-6 and abs(hd[0] * u[1] - hd[1] * u[0]) < 1e-6


def test_degenerate_hands_are_one_line_errors():
    h = _hand_at((320.0, 240.0), 0.0)
    L = h.landmarks.copy()
    L[[5, 9, 13, 17]] = L[0]
    with pytest.raises(ValueError, match="points at the camera") as e:
        _hand.placement_from_hand(_hand.Hand(L, None, "Left", 0.9), 640, 480)
    assert "\n" not in str(e.value)
    with pytest.raises(ValueError, match="21,2"):
        _hand.placement_from_hand(_hand.Hand(L[:5], None, "Left", 0.9), 640, 480)
    with pytest.raises(ValueError, match="which"):
        _hand.placement_from_hand(h, 640, 480, which="thumb")


def test_missing_mediapipe_is_one_line_with_the_install_command(monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "mediapipe.python.solutions", None)
    with pytest.raises(ValueError) as e:
        _hand.detect_hands(np.zeros((32, 32, 3), np.uint8))
    msg = str(e.value)
    assert "\n" not in msg and _hand.INSTALL in msg


def test_hand_is_registered_beside_manual():
    dag.load_modules()
    impls = dag.REGISTRY["place"].impls
    assert {"auto", "manual", "hand", "scene"} <= set(impls)
    assert dag.REGISTRY["place"].default == "auto"      # a real video needs only decode.path
    assert impls["hand"].available() == _hand.missing()


# --------------------------------------------------------------------------- real photos
# Wrist positions marked by hand by viewing each image (converted to PNG, zoomed 4-8x with a
# pixel grid drawn by cv2): the pixel in the middle of the wrist crease of the most visible
# hand, and that wrist's apparent width across the forearm just proximal of the crease.
#   frame_cotracker_pillow_f000: the only hand (the wrist with the black cord bracelet), held
#     edge-on; crease just below the cord. The cord bracelet itself, the true placement, is
#     centred at (306, 181).
#   hamer_test1: the woman's raised "OK" hand (her right), palm to the camera; MediaPipe also
#     finds the girl's thumbs-up fist (it scores higher; its wrist I marked at (503, 402)).
#   hamer_test3: the man's right hand (left in the image), back of the hand to the camera; the
#     crease is under his sleeve, so the mark is the middle of the wrist where it leaves the
#     cuff. His other hand (interlaced, palm side) is not found at MediaPipe's thresholds.
MARKS = {  # photo: (wrist crease (x, y) px, wrist width px)
    "frame_cotracker_pillow_f000.jpg": ((311.0, 192.0), 35.0),
    "hamer_test1.jpg": ((318.0, 341.0), 43.0),
    "hamer_test3.jpg": ((361.0, 389.0), 105.0),
}
# The derived centre must be within CENTER_TOL |0-9| of the marked crease: it is CENTER_BACK
# (0.2) |0-9| proximal of landmark 0 by design, and MediaPipe's wrist landmark is itself off
# the crease on these hard views (edge-on, partly occluded; up to 0.23 |0-9| measured). |0-9|
# is the scale because the palm width collapses on edge-on hands (11.9 px on the cotracker frame).
CENTER_TOL = 0.5
# width_px against the measured wrist width: within 0.55x-1.5x (a factor 2 would put the bracelet
# twice too far or near; the edge-on cotracker hand is the worst, ~0.6x).
WIDTH_RANGE = (0.55, 1.5)


def _photo(name: str) -> np.ndarray:
    import cv2

    path = PHOTOS / name
    if not path.is_file():
        pytest.skip(f"sample photo not available: {path}")
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    return np.ascontiguousarray(bgr[..., ::-1])


@needs_mp
@pytest.mark.parametrize("name", sorted(MARKS))
def test_detected_wrist_matches_the_hand_marked_one(name):
    rgb = _photo(name)
    H, W = rgb.shape[:2]
    hands = _hand.detect_hands(rgb)
    assert hands, f"{name}: no hand found"
    assert [h.score for h in hands] == sorted((h.score for h in hands), reverse=True)
    mark, wrist_w = np.array(MARKS[name][0]), MARKS[name][1]
    pls = [_hand.placement_from_hand(h, W, H) for h in hands]
    i = int(np.argmin([np.linalg.norm(np.array(p["center"]) - mark) for p in pls]))
    h, p = hands[i], pls[i]
    L = h.landmarks
    assert L.shape == (21, 2) and h.world is not None and h.world.shape == (21, 3)
    assert h.handedness in ("Left", "Right") and 0 < h.score <= 1
    seg, palm = np.linalg.norm(L[0] - L[9]), np.linalg.norm(L[5] - L[17])
    d_c = float(np.linalg.norm(np.array(p["center"]) - mark))
    d_0 = float(np.linalg.norm(L[0] - mark))
    print(f"{name}: hand {i} of {len(hands)} ({h.handedness}, score {h.score:.3f}); centre "
          f"{np.round(p['center'], 1)} is {d_c:.1f} px from the mark = {d_c / palm:.2f} palm "
          f"width ({palm:.1f} px) = {d_c / seg:.2f} |0-9| ({seg:.1f} px); landmark 0 is "
          f"{d_0:.1f} px = {d_0 / palm:.2f} palm; width_px {p['width_px']:.1f} vs "
          f"{wrist_w:.0f} marked")
    assert d_c < CENTER_TOL * seg
    assert WIDTH_RANGE[0] < p["width_px"] / wrist_w < WIDTH_RANGE[1]


@needs_mp
def test_no_hand_in_a_blank_frame():
    assert _hand.detect_hands(np.full((240, 320, 3), 128, np.uint8)) == []
    with pytest.raises(ValueError, match="u8"):
        _hand.detect_hands(np.zeros((24, 32), np.uint8))


@needs_mp
def test_place_hand_without_a_hand_is_one_line():
    from stages.geometry.place import HandCfg, place_hand

    K = np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]])
    camera = {"frames": np.zeros((1, 240, 320, 3), np.uint8), "K": K}
    with pytest.raises(ValueError) as e:
        place_hand(camera, None, cfg=HandCfg())
    msg = str(e.value)
    assert "\n" not in msg and "no hand found" in msg
    assert "place.impl: manual" in msg and "flow gui" in msg


@needs_mp
@pytest.mark.skipif(not PILLOW.is_file(), reason=f"sample video not available: {PILLOW}")
def test_place_hand_through_the_engine_on_the_pillow_clip(tmp_path):
    sets = ["decode.impl=file", f"decode.path={PILLOW}", "decode.end=4",
            "camera.impl=fov", "splat.impl=builtin", "splat.n=2000",
            "place.impl=hand", "place.band_elbow=0.1", "place.min_distance=3",
            "place.quality=0.003", "place.min_anchors=4"]
    p = dag.plan(dag.load_config(None, sets), until="place", store=tmp_path / "st")
    assert p.nodes["place"].impl.impl == "hand"
    r = executor.run(p, quiet=True)  # workers: $FLOW_WORKERS or the CPU count
    assert "place" in r.ran
    g = p.store.artifact("place", p.nodes["place"].key).group()
    P = np.asarray(g["pose"][...])
    assert P.shape == (4, 4) and np.all(np.isfinite(P)) and P[2, 3] > 0
    assert np.allclose(P[:3, :3].T @ P[:3, :3], np.eye(3), atol=1e-9)
    assert g["anchors"].shape[0] >= 4
    pl = dict(g.attrs["placement"])
    assert set(pl) == {"center", "elbow", "hand", "width_px", "score", "handedness"}
    assert pl["handedness"] in ("Left", "Right") and 0.5 <= pl["score"] <= 1
    # frame 0 is photos/frame_cotracker_pillow_f000.jpg: the centre lands on the cord bracelet
    # the person wears (hand-marked at (306, 181)); tolerance: a quarter of its ~35 px width
    d = math.dist(pl["center"], (306.0, 181.0))
    print(f"pillow clip: centre {np.round(pl['center'], 1)}, {d:.1f} px from the cord bracelet; "
          f"width_px {pl['width_px']:.1f}; depth {P[2, 3]:.3f} m")
    assert d < 9.0
    # the placement reproduces the pose through manual's maths
    K = np.asarray(p.store.artifact("camera", p.nodes["camera"].key).group()["K"][...])
    K = K[0] if K.ndim == 3 else K
    man = _place.pose_from_placement(K, pl["center"], pl["elbow"], pl["hand"], float(P[2, 3]))
    assert np.allclose(man, P, atol=1e-9)


@needs_mp
@pytest.mark.skipif(not PILLOW.is_file(), reason=f"sample video not available: {PILLOW}")
def test_the_gui_starts_from_the_detected_hand(tmp_path):
    """`flow gui` on a `place: hand` config opens with the detected placement."""
    from cli import gui as _gui

    cfg = tmp_path / "hand.yaml"
    cfg.write_text(f"decode: {{impl: file, path: {PILLOW}, end: 4}}\ncamera: {{impl: fov}}\n"
                   "splat: {impl: builtin, n: 2000}\n"
                   "place: {impl: hand, band_elbow: 0.1, min_distance: 3, quality: 0.003, "
                   "min_anchors: 4}\n")
    s = _gui.Session(cfg, [], str(tmp_path / "st"))
    p = dag.plan(dag.load_config(cfg), until="place", store=tmp_path / "st")
    pl = dict(p.store.artifact("place", p.nodes["place"].key).group().attrs["placement"])
    st = s.state()["placement"]
    # the GUI keeps what `save` writes: points to 0.01 px, the other numbers to 4 decimals
    assert np.allclose(st["center"], pl["center"], atol=0.005)
    assert abs(st["width_px"] - pl["width_px"]) <= 5e-5
    s.save(_gui.Placement.from_dict(st, s.T, s.W, s.H))          # becomes place: manual
    import yaml

    sec = yaml.safe_load(cfg.read_text())["place"]
    assert sec["impl"] == "manual" and sec["band_elbow"] == 0.1
    assert "hand_index" not in sec and "min_score" not in sec


def test_native_start_up_lines_are_dropped_and_errors_kept(capfd):
    import os
    import sys

    from stages.geometry._hand import native_logs_filtered

    with native_logs_filtered():
        os.write(2, b"W0000 00:00:1797765763.402038   10055 inference_feedback_manager.cc:114] "
                    b"Feedback manager requires a model with a single signature inference.\n"
                    b"INFO: Created TensorFlow Lite XNNPACK delegate for CPU.\n"
                    b"WARNING: All log messages before absl::InitializeLog() is called are "
                    b"written to STDERR\n"
                    b"E0000 00:00:1797765763.5   10055 calculator.cc:1] a real error\n")
        print("a Python warning", file=sys.stderr)
    err = capfd.readouterr().err
    assert "inference_feedback_manager" not in err and "XNNPACK" not in err
    assert "InitializeLog" not in err
    assert "a real error" in err and "a Python warning" in err


def test_hand_tilt_deg_from_the_3d_landmarks():
    import math

    from stages.geometry._hand import hand_tilt_deg

    w = np.full((3, 21, 3), np.nan)
    w[:, 0] = 0.0
    w[0, 9] = [0.0, -0.08, 0.0]                                        # in the image plane
    w[1, 9] = [0.0, -0.08 * math.cos(math.radians(40)), -0.08 * math.sin(math.radians(40))]
    w[2, 9] = [0.0, -0.08, 0.0]
    t = hand_tilt_deg(w, [0.9, 0.9, 0.2])                              # frame 2: unsure
    assert t[0] == pytest.approx(0.0, abs=1e-9)
    assert t[1] == pytest.approx(40.0, abs=1e-9)                       # toward the camera
    assert np.isnan(t[2])


def test_straightness_of_the_hand_against_the_forearm():
    from stages.geometry._hand import straightness

    hand = np.full((4, 21, 2), np.nan)
    hand[:, 0] = [100.0, 100.0]
    # forearm axis toward the elbow: -x, so the hand continues it along +x
    axis = np.tile([-1.0, 0.0], (4, 1))
    for i, deg in enumerate((0.0, 30.0, 60.0)):
        r = np.radians(deg)
        hand[i, 9] = hand[i, 0] + 50.0 * np.array([np.cos(r), np.sin(r)])
    s = straightness(hand, axis)                  # frame 3: no knuckle -> unknown
    np.testing.assert_allclose(s, [1.0, 0.5, 0.0, 0.0], atol=1e-9)
