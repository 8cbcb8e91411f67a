"""Tests of the one-copy helpers: stages/common/ (camera checks, pixel rays, colour constants),
the store's float16 cast, and the GUI placement that takes its rules from `place: manual`."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from stages.common.camera import (
    RIGID_TOL,
    CameraError,
    check_K,
    check_pose,
    k_from_fov,
    pixel_rays,
    unproject,
)

ROOT = Path(__file__).resolve().parents[1]


# ----------------------------------------------------------------------------- float16 cast
def _f32_cases(n: int = 1_000_000, seed: int = 0) -> np.ndarray:
    """float32 values covering every float16 regime, plus all bit patterns at random."""
    rng = np.random.default_rng(seed)
    parts = [rng.standard_normal(n),                       # normal float16 range
             rng.standard_normal(n) * 3e-5,                # float16 subnormals (< 6.1e-5)
             rng.standard_normal(n) * 3e-8,                # around half the smallest subnormal
             rng.standard_normal(n) * 7e4,                 # around the 65504 overflow
             rng.integers(0, 2**32, n, dtype=np.uint64).astype(np.uint32).view(np.float32)]
    edges = np.array([0.0, -0.0, 65504, 65519.996, 65520, -65520, 6.1035156e-05, 6.0975552e-05,
                      5.9604645e-08, 2.9802322e-08, 2.9802326e-08, -2.9802326e-08,
                      np.inf, -np.inf, np.nan, -np.nan], np.float32)
    return np.concatenate([p.astype(np.float32) for p in parts] + [edges])


def test_float16_cast_is_numpys_exact_cast():
    """store.artifact._cast (torch) rounds like numpy's astype(float16) bit for bit: normals,
    subnormals, values that round to 0 or overflow to inf, -0, inf and quiet NaNs. Only
    signalling NaNs (never the result of arithmetic) come back quieted by torch."""
    from store.artifact import _cast

    a = _f32_cases()
    with np.errstate(over="ignore"):
        want = a.astype(np.float16)
    got = _cast(a, np.float16)
    assert got.dtype == np.float16 and got.shape == a.shape
    bits = a.view(np.uint32)
    signalling = np.isnan(a) & ((bits & 0x00400000) == 0)
    assert np.array_equal(got.view(np.uint16)[~signalling], want.view(np.uint16)[~signalling])
    assert np.isnan(got[signalling]).all() and signalling.sum() > 0
    # not contiguous, read-only: same values
    ro = a[::-1]
    ro.flags.writeable = False
    np.testing.assert_array_equal(_cast(ro, np.float16).view(np.uint16)[~signalling[::-1]],
                                  want[::-1].view(np.uint16)[~signalling[::-1]])


def test_float16_cast_does_not_depend_on_what_was_imported(tmp_path):
    """The bytes are the same in a process that never imported torch before the cast (the
    resumed-run case) as in one that had; and importing the store does not import torch."""
    from stages.common.frames import _f16
    from store.artifact import _cast

    code = ("import sys, numpy as np\n"
            "import store.artifact as A\n"
            "from stages.common.frames import _f16\n"
            "assert 'torch' not in sys.modules\n"
            "a = np.load(sys.argv[1])\n"
            "np.save(sys.argv[2], A._cast(a, np.float16)); np.save(sys.argv[3], _f16(a))\n")
    rng = np.random.default_rng(1)
    a = (rng.standard_normal((64, 64, 3)) * 1e-4).astype(np.float32)   # mostly subnormal
    a[0, 0] = [np.nan, np.inf, -np.inf]
    tmp = tmp_path
    np.save(tmp / "a.npy", a)
    subprocess.run([sys.executable, "-c", code, str(tmp / "a.npy"), str(tmp / "c.npy"),
                    str(tmp / "f.npy")], cwd=ROOT, check=True)
    c = np.load(tmp / "c.npy")
    assert np.array_equal(c.view(np.uint16), _cast(a, np.float16).view(np.uint16))
    f = np.load(tmp / "f.npy")
    assert np.array_equal(f.view(np.uint16), _f16(a).view(np.uint16))
    assert np.all(f[0, 0] == 0) and np.isfinite(f).all()          # NaN, +-inf -> 0
    sub = (np.abs(a) < 6.1e-5) & (np.abs(a) > 1e-7)
    assert np.all(f[sub] != 0)                                    # subnormals are kept


# ----------------------------------------------------------------------------- K and poses
class _MyError(ValueError):
    pass


@pytest.mark.parametrize("K,match", [
    (np.eye(2), "3x3"),
    ([[1, 0, 0], [0, float("nan"), 0], [0, 0, 1]], "finite"),
    (np.diag([-5.0, 5.0, 1.0]), "fx and fy must be > 0"),
    ([[5, 0, 1], [0, 5, 1], [0, 1, 1]], r"\[0, 0, 1\]"),
    ("K", "matrix of numbers"),
])
def test_check_K_raises_the_callers_error(K, match):
    with pytest.raises(CameraError, match=match):
        check_K(K)
    with pytest.raises(_MyError, match=f"where: .*{match}"):
        check_K(K, "where", error=_MyError)


def test_pose_and_depth_libraries_use_the_shared_checks():
    from stages.common import proxy
    from stages.geometry import _depth, _pose

    K = k_from_fov(32, 24)
    with pytest.raises(_pose.PoseError, match="fx and fy"):
        _pose.project(np.zeros((1, 3)), np.diag([-1.0, 1, 1]), np.eye(4))
    with pytest.raises(_depth.DepthError, match="pose: not a rigid"):
        proxy.cylinder_depth(K, np.eye(4) * 2, 0.03, (0.0, 0.1), 24, 32)
    with pytest.raises(_pose.PoseError, match="ref_pose: expected a 4x4"):
        _pose.solve_poses(np.zeros((8, 3)), np.zeros((2, 8, 2)), np.ones((2, 8), bool), K,
                          ref_frame=0, ref_pose=np.eye(3))


def _rot(axis, deg):
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.radians(deg) * np.asarray(axis, float)).as_matrix()


def test_check_pose_tolerance():
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = _rot([0.3, -0.5, 0.8], 40), [0.01, -0.02, 0.5]
    np.testing.assert_array_equal(check_pose(T), T)
    near = T.copy()
    near[:3, :3] *= 1 + 0.4 * RIGID_TOL          # |R^T R - I| = 0.8 tol: accepted
    near[3, 3] = 1 + 0.5 * RIGID_TOL
    check_pose(near)
    for bad in (T[:3, :3] * (1 + RIGID_TOL), np.diag([1.0, 1.0, -1.0])):
        P = T.copy()
        P[:3, :3] = bad
        with pytest.raises(CameraError, match="rigid"):
            check_pose(P)
    P = T.copy()
    P[3, 0] = 2 * RIGID_TOL
    with pytest.raises(CameraError, match="rigid"):
        check_pose(P)
    P[3, 0] = np.nan
    with pytest.raises(CameraError, match="finite numbers"):
        check_pose(P)


# ----------------------------------------------------------------------------- pixel rays
def _K(skew=0.0):
    return np.array([[610.3, skew, 318.7], [0.0, 605.9, 241.2], [0.0, 0.0, 1.0]])


def test_pixel_rays_are_the_stages_formulas_bit_for_bit():
    rng = np.random.default_rng(2)
    K = _K()
    px = rng.uniform(-5, 650, (5000, 2))
    r = pixel_rays(K, px)
    np.testing.assert_array_equal(r[:, 0], (px[:, 0] - K[0, 2]) / K[0, 0])
    np.testing.assert_array_equal(r[:, 1], (px[:, 1] - K[1, 2]) / K[1, 1])
    assert np.all(r[:, 2] == 1.0)
    q = pixel_rays(K, px, reciprocal=True)
    np.testing.assert_array_equal(q[:, 0], (px[:, 0] - K[0, 2]) * (1 / K[0, 0]))
    np.testing.assert_array_equal(q[:, 1], (px[:, 1] - K[1, 2]) * (1 / K[1, 1]))
    # both are K^-1 [x, y, 1] (what np.linalg.solve gives, to an ulp or two)
    want = np.linalg.solve(K, np.column_stack([px, np.ones(len(px))]).T).T
    np.testing.assert_array_max_ulp(r, want, maxulp=2)
    np.testing.assert_array_max_ulp(q, want, maxulp=2)
    # integer pixel grids and float32 pixels, any leading shape
    v, u = np.mgrid[0:4, 0:5]
    g = pixel_rays(K, np.stack([u, v], -1))
    assert g.shape == (4, 5, 3) and g.dtype == np.float64
    np.testing.assert_array_equal(g[..., 0], (u - K[0, 2]) / K[0, 0])
    p32 = px.astype(np.float32)
    np.testing.assert_array_equal(pixel_rays(K, p32)[:, 1], (p32[:, 1] - K[1, 2]) / K[1, 1])


def test_pixel_rays_with_skew_and_unproject():
    K = _K(skew=2.5)
    px = np.array([[10.0, 20.0], [300.5, 400.25], [640.0, 0.0]])
    for rec in (False, True):
        r = pixel_rays(K, px, reciprocal=rec)
        np.testing.assert_allclose(r @ K.T, np.column_stack([px, np.ones(3)]), rtol=0, atol=1e-9)
    z = np.array([0.5, 1.0, np.nan])
    X = unproject(K, px, z)
    np.testing.assert_array_equal(X[:2], pixel_rays(K, px)[:2] * z[:2, None])
    assert np.isnan(X[2]).all()
    np.testing.assert_array_equal(unproject(K, px[0], 2.0), 2.0 * pixel_rays(K, px[0]))


# ----------------------------------------------------------------------------- colour
def test_one_luma_constant():
    from stages.common.colour import LUMA, LUMA64, REC709_LUMA

    assert LUMA.dtype == np.float32 and LUMA64.dtype == np.float64
    np.testing.assert_array_equal(LUMA, np.array([0.2126, 0.7152, 0.0722], np.float32))
    np.testing.assert_array_equal(LUMA64, np.array([0.2126, 0.7152, 0.0722]))
    assert sum(REC709_LUMA) == pytest.approx(1.0)


def test_the_two_transfer_curves_are_different_curves():
    from stages.common.colour import linear_to_srgb, srgb_to_linear, to_linear, to_srgb

    x = np.linspace(0, 1, 1001)
    np.testing.assert_allclose(linear_to_srgb(srgb_to_linear(x)), x, atol=1e-12)
    np.testing.assert_allclose(to_srgb(to_linear(x)), x, atol=1e-6)
    assert np.abs(srgb_to_linear(x) - to_linear(x)).max() > 5e-3


# ----------------------------------------------------------------------------- placement
def test_gui_placement_takes_the_manual_configs_rules():
    from cli.gui import PLACEMENT_KEYS, GuiError, Placement
    from stages.geometry.place import ManualCfg

    assert set(PLACEMENT_KEYS) <= set(ManualCfg.model_fields)
    d = {"frame": 1, "center": [50, 40], "elbow": [20, 40], "hand": [80, 40], "width_px": 30}
    p = Placement.from_dict(d, 5, 100, 80)
    for k in ("roll_deg", "pitch_deg", "scale"):
        assert getattr(p, k) == ManualCfg.model_fields[k].default
    assert p.as_dict() == {**d, "roll_deg": 0.0, "pitch_deg": 0.0, "scale": 1.0}
    assert Placement.from_dict({**d, "pitch_deg": "12.5"}, 5, 100, 80).pitch_deg == 12.5
    for bad, match in [({"pitch_deg": 95}, "pitch_deg"), ({"scale": 0}, "scale"),
                       ({"scale": 101}, "scale"), ({"width_px": -3}, "width_px"),
                       ({"frame": 5}, "outside the clip"), ({"center": [150, 40]}, "outside"),
                       ({"elbow": [1, np.nan]}, r"elbow must be \[x, y\]"),
                       ({"hand": "x"}, "expected keys")]:
        with pytest.raises(GuiError, match=match):
            Placement.from_dict({**d, **bad}, 5, 100, 80)
