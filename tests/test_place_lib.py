"""The placement maths (stages/geometry/_place.py): pixels + depth + roll/pitch <-> the pose P1."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from stages.geometry import _place

K = np.array([[554.3, 0.0, 319.5], [0.0, 554.3, 239.5], [0.0, 0.0, 1.0]])


def _rot_err_deg(Ra, Rb):
    return math.degrees(Rotation.from_matrix(Ra.T @ Rb).magnitude())


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 10_000))
def test_placement_round_trip(seed):
    rng = np.random.default_rng(seed)
    R = Rotation.random(random_state=seed).as_matrix()
    if abs(R[2, 2]) > 0.95:          # axis almost along the line of sight: roll is undefined
        R = R @ Rotation.from_euler("x", 60, degrees=True).as_matrix()
    P = np.eye(4)
    P[:3, :3] = R
    P[:3, 3] = [rng.uniform(-0.1, 0.1), rng.uniform(-0.08, 0.08), rng.uniform(0.3, 1.5)]
    pl = _place.placement_from_pose(K, P)
    back = _place.pose_from_placement(K, pl["center"], pl["elbow"], pl["hand"], pl["depth"],
                                      roll_deg=pl["roll_deg"], pitch_deg=pl["pitch_deg"])
    assert _rot_err_deg(back[:3, :3], R) < 1e-6
    assert np.allclose(back[:3, 3], P[:3, 3], atol=1e-9)


def test_roll_zero_convention():
    P = _place.pose_from_placement(K, (319.5, 239.5), (200.0, 239.5), (400.0, 239.5), 0.5)
    R = P[:3, :3]
    assert np.allclose(R[:, 2], [1, 0, 0])            # axis elbow -> hand = +x in the image
    assert np.allclose(R[:, 1], [0, 0, 1])            # +y along the line of sight, away
    assert np.allclose(P[:3, 3], [0, 0, 0.5])
    P2 = _place.pose_from_placement(K, (319.5, 239.5), (200.0, 239.5), (400.0, 239.5), 0.5,
                                    roll_deg=90.0)
    assert np.allclose(P2[:3, 0], R[:, 1])            # roll is about the axis
    P3 = _place.pose_from_placement(K, (319.5, 239.5), (200.0, 239.5), (400.0, 239.5), 0.5,
                                    pitch_deg=30.0)
    assert P3[2, 2] < 0                               # the hand end tilts toward the camera


def test_bad_placements_are_one_line_errors():
    with pytest.raises(_place.PlaceError, match="coincide"):
        _place.pose_from_placement(K, (300, 200), (250, 200), (250, 200), 0.5)
    with pytest.raises(_place.PlaceError, match="depth"):
        _place.pose_from_placement(K, (300, 200), (250, 200), (350, 200), -1.0)
    with pytest.raises(_place.PlaceError, match="outside"):
        _place.check_in_frame((700, 10), 640, 480, "center")
    with pytest.raises(_place.PlaceError, match="finite"):
        _place.check_in_frame((float("nan"), 10), 640, 480, "center")


def test_radius_width_and_band():
    th = np.linspace(0, 2 * np.pi, 400, endpoint=False)
    ring = np.stack([0.03 * np.cos(th), 0.03 * np.sin(th), np.linspace(-0.005, 0.005, 400)], 1)
    ring = np.concatenate([ring, ring * [1.2, 1.2, 1]])
    assert _place.inner_radius(ring) == pytest.approx(0.03, rel=1e-6)
    assert _place.inner_radius(ring, 2.0) == pytest.approx(0.06, rel=1e-6)
    assert _place.half_width(ring) == pytest.approx(0.005, rel=0.02)
    z = np.array([-0.1, -0.03, -0.008, 0.0, 0.008, 0.02, 0.05, np.nan])
    m = _place.band_mask(z, 0.005, gap=0.002, elbow=0.05, hand=0.02)
    assert m.tolist() == [False, True, True, False, True, True, False, False]


def test_depth_at_center_adds_the_radius_and_rejects_holes():
    D = np.full((20, 20), 0.5, np.float32)
    assert _place.depth_at_center(D, (10, 10), 0.03) == pytest.approx(0.53)
    D[:] = np.nan
    with pytest.raises(_place.PlaceError, match="no valid depth"):
        _place.depth_at_center(D, (10, 10), 0.03)



def test_hand_pitch_reads_the_hands_3d_tilt():
    from stages.geometry.place import hand_pitch

    T = 30
    world = np.full((T, 21, 3), np.nan)
    world[:, 0] = 0.0
    # wrist -> middle knuckle 8 cm, its far end 4 cm nearer the camera: 30 deg toward it
    world[:, 9] = [0.08 * math.cos(math.radians(30)), 0.0, -0.04]
    score = np.full(T, 0.9)
    hand = np.full((T, 21, 2), np.nan)                           # in line with the forearm
    hand[:, 0], hand[:, 9] = [100.0, 100.0], [150.0, 100.0]
    axis = np.tile([-1.0, 0.0], (T, 1))
    lm = {"hand_score": score, "hand_world": world, "hand": hand, "axis": axis}
    assert hand_pitch(lm, 15) == pytest.approx(30.0, abs=1e-6)
    # a few wild frames do not move the median
    world[10:13, 9] = [0.0, 0.0, 0.08]
    assert hand_pitch(lm, 15) == pytest.approx(30.0, abs=1e-6)
    # only confident hands near the frame count; fewer than three: unknown
    score[:] = 0.0
    score[[0, 1, 2]] = 0.9
    assert hand_pitch(lm, 2) == pytest.approx(30.0, abs=1e-6)
    assert hand_pitch(lm, 25) is None
    # a hand bent 60 deg off the forearm in the image does not count
    score[:] = 0.9
    hand[:, 9] = [125.0, 100.0 + 25.0 * math.sqrt(3)]
    assert hand_pitch(lm, 15) is None
    # the drawn placement takes it as pitch_deg (hand end toward the camera: -z)
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    P = _place.pose_from_placement(K, [320, 240], [270, 240], [370, 240], 0.5, pitch_deg=30.0)
    assert P[2, 2] == pytest.approx(-math.sin(math.radians(30)), abs=1e-9)
