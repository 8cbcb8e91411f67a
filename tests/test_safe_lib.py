"""Safe failure of the pose stage (stages/geometry/_safe.py): confidences to opacity, fade and
hide, the one-line summary, the off-arm check, and the landmark-based start poses."""

from __future__ import annotations

import numpy as np
import pytest

from stages.geometry import _safe
from stages.geometry._place import pose_from_placement

K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])


def test_hidden_frames_fade_and_are_reported():
    conf = np.ones(20)
    conf[8:11] = 0.1
    why = [None] * 20
    for t in (8, 9, 10):
        why[t] = _safe.OUT
    logs = []
    shown, hidden = _safe.shown_weights(conf, why, "hide", 0.5, 3, logs.append)
    assert hidden == [{"frames": [8, 10], "why": _safe.OUT}]
    assert (shown[8:11] == 0).all()
    # fades in over 3 frames either side: 1/4, 2/4, 3/4, then fully shown
    np.testing.assert_allclose(shown[5:8], [0.75, 0.5, 0.25], atol=1e-6)
    np.testing.assert_allclose(shown[11:14], [0.25, 0.5, 0.75], atol=1e-6)
    assert (shown[:5] == 1).all() and (shown[14:] == 1).all()
    assert logs == ["bracelet hidden in 3 frame(s), 8-10: wrist out of view"]


def test_hold_keeps_every_frame_and_error_stops():
    conf = np.array([1, 1, 0.2, 1.0])
    why = [None, None, _safe.LOST, None]
    logs = []
    shown, hidden = _safe.shown_weights(conf, why, "hold", 0.5, 2, logs.append)
    assert (shown == 1).all() and hidden == []
    assert "held anyway" in logs[0] and "2: tracking lost" in logs[0]
    with pytest.raises(ValueError, match="too little support: 2: tracking lost"):
        _safe.shown_weights(conf, why, "error", 0.5, 2)
    shown, hidden = _safe.shown_weights(np.ones(4), [None] * 4, "error", 0.5, 2)
    assert (shown == 1).all() and hidden == []


def test_most_common_reason_names_a_range():
    conf = np.zeros(5)
    why = [_safe.LOST, _safe.OFF, _safe.OFF, _safe.OFF, None]
    _, hidden = _safe.shown_weights(conf, why, "hide", 0.5, 0)
    assert hidden == [{"frames": [0, 4], "why": _safe.OFF}]
    assert _safe.ranges([1, 2, 3, 7, 9, 10]) == [(1, 3), (7, 7), (9, 10)]
    assert _safe.summary([]) == ""


def test_pnp_confidence_trusts_short_gaps_only():
    flag = np.array([2, 0, 0, 1, 0, 1, 1, 1, 0, 2])
    conf, why = _safe.pnp_confidence(flag)
    np.testing.assert_allclose(conf, [0, 1, 1, 0.6, 1, 0, 0, 0, 1, 0])
    assert why[0] == _safe.LOST and why[3] is None


def test_off_arm_flags_a_centre_away_from_the_mask():
    mask = np.zeros((3, 100, 100), np.uint8)
    mask[:, 40:60, :] = 1                   # a horizontal arm, rows 40-59
    mask[2] = 0                             # no mask: not judged
    pc = np.array([[50.0, 50.0], [50.0, 80.0], [50.0, 90.0]])
    off = _safe.off_arm(mask, pc, np.ones(3, bool), tol_px=5.0)
    assert off.tolist() == [False, True, False]
    # within the tolerance of the edge: still on the arm
    assert not _safe.off_arm(mask[:1], np.array([[50.0, 63.0]]), np.ones(1, bool), 5.0)[0]


def _lm(T, wrist, axis, width, conf=0.9):
    return {"wrist": np.tile(np.asarray(wrist, float), (T, 1)),
            "axis": np.tile(np.asarray(axis, float), (T, 1)),
            "width_px": np.full(T, float(width)), "wrist_conf": np.full(T, conf),
            "axis_conf": np.full(T, conf), "width_conf": np.full(T, conf),
            "palm_normal": np.full((T, 3), np.nan), "hand_score": np.zeros(T),
            "conf": np.full(T, conf)}


def test_calibrate_and_landmark_start_pose_put_the_centre_up_the_forearm():
    # forearm from the left (elbow) to the right (hand), bracelet centre at (300, 240), 0.5 m
    P = pose_from_placement(K, [300, 240], [250, 240], [350, 240], 0.5)
    r = 0.03
    width = 2 * K[0, 0] * r / 0.5                              # 60 px
    crease = [330.0, 240.0]                                    # half a width toward the hand
    T = 3
    lm = _lm(T, crease, [-1.0, 0.0], width)
    cal = _safe.calibrate(K, np.tile(P, (T, 1, 1)), np.ones(T, bool), lm)
    assert cal is not None
    assert cal["wrist_z"] == pytest.approx(30 * 0.5 / 500, rel=1e-3)   # 3 cm toward the hand
    assert cal["radius"] == pytest.approx(r, rel=1e-3)
    # a frame PnP could not solve: the crease moved 40 px right, the arm is twice as far away
    lm2 = _lm(T, [370.0, 240.0], [-1.0, 0.0], width / 2)
    init = np.tile(P, (T, 1, 1))
    out = _safe.landmark_init(K, init, np.array([0, 1, 1]), lm2, cal)
    np.testing.assert_allclose(out[0], P)                      # solved frames are kept
    c = out[1, :3, 3]
    assert c[2] == pytest.approx(1.0, rel=1e-6)
    px = K @ c / c[2]
    assert px[0] == pytest.approx(370.0 - 15.0, abs=0.5)       # half a (smaller) width back
    assert px[1] == pytest.approx(240.0, abs=0.5)
    np.testing.assert_allclose(out[1, :3, :3] @ out[1, :3, :3].T, np.eye(3), atol=1e-9)


def test_calibrate_refuses_landmarks_of_another_arm():
    P = pose_from_placement(K, [300, 240], [250, 240], [350, 240], 0.5)
    lm = _lm(2, [100.0, 400.0], [-1.0, 0.0], 60)               # a wrist far off the axis
    assert _safe.calibrate(K, np.tile(P, (2, 1, 1)), np.ones(2, bool), lm) is None


def test_only_a_confident_observation_supports_a_frame():
    # no anchors anywhere; the landmarks agree with the pose on every frame, but on frames 1
    # and 3 their axis is unsure (an arm mask merged with a held object gives ~0.4)
    from types import SimpleNamespace

    P = pose_from_placement(K, [300, 240], [250, 240], [350, 240], 0.5)
    T = 4
    lm = _lm(T, [330.0, 240.0], [-1.0, 0.0], 60)
    lm["axis_conf"] = np.array([0.9, 0.4, 0.6, 0.2])
    out = {"poses": np.tile(P, (T, 1, 1)),
           "per_frame": {"anchor_inliers": np.zeros(T), "wrist_err_px": np.ones(T),
                         "axis_err_deg": np.ones(T)}}
    cfg = SimpleNamespace(min_inliers=6, max_center_widths=1.0, max_axis_deg=25.0,
                          min_confidence=0.5, min_skin=0.0)
    conf, why = _safe._score(cfg, out, lm, {"width_px": 60.0}, K, 640, 480, None)
    assert conf[0] == pytest.approx(0.95) and conf[2] == pytest.approx(0.8)
    assert conf[1] < 0.5 and conf[3] < 0.5
    assert why[0] is None and why[1] == _safe.LOST
    # disagreeing landmarks are reported as such when they are seen at all (conf > 0.3)
    out["per_frame"]["axis_err_deg"] = np.full(T, 40.0)
    conf, why = _safe._score(cfg, out, lm, {"width_px": 60.0}, K, 640, 480, None)
    assert (conf <= 0.25).all() and why == [_safe.DISAGREE] * 3 + [_safe.LOST]
    # neither landmarks (conf 0) nor anchors: "wrist not found"
    lm["conf"][:] = 0.0
    lm["wrist_conf"][:] = 0.0
    out["per_frame"]["axis_err_deg"] = np.ones(T)
    conf, why = _safe._score(cfg, out, lm, {"width_px": 60.0}, K, 640, 480, None)
    assert (conf == 0).all() and why == [_safe.NOT_SEEN] * T


def test_a_short_shown_run_between_hidden_ones_stays_hidden():
    # hidden 5-6 and 12-13: between them the bracelet would fade in for 5 frames and out again
    conf = np.ones(30)
    conf[[5, 6, 12, 13, 24]] = 0.0
    why = [None] * 30
    for t in (5, 6, 12, 13, 24):
        why[t] = _safe.COVERED
    shown, hidden = _safe.shown_weights(conf, why, "hide", 0.5, 3)
    assert hidden == [{"frames": [5, 13], "why": _safe.COVERED},
                      {"frames": [24, 24], "why": _safe.COVERED}]
    assert (shown[5:14] == 0).all()
    # 14..23 is 10 frames (>= 2 * 3 + 1): it fades in and out again
    np.testing.assert_allclose(shown[14:24], [.25, .5, .75, 1, 1, 1, 1, .75, .5, .25])
    # no fade: nothing is bridged
    _, hidden = _safe.shown_weights(conf, why, "hide", 0.5, 0)
    assert [h["frames"] for h in hidden] == [[5, 6], [12, 13], [24, 24]]


def test_running_median_ignores_unjudged_frames():
    x = np.array([1.0, np.nan, 0.0, 1.0, 1.0, np.nan, 0.2])
    m = _safe.running_median(x, 1)
    assert np.isnan(m[1]) and np.isnan(m[5])
    np.testing.assert_allclose(m[[0, 2, 3, 4, 6]], [1.0, 0.5, 1.0, 1.0, 0.2])
