"""Tests of the 3DGS renderer (stages/splat/raster/__init__.py) against the dense float64 reference
(stages/splat/raster/reference.py, which shares no code with it), plus convention checks with known
answers. CPU only.

Tolerances. The reference runs in float64 and applies the compositing rules literally, one
Gaussian at a time. The numba path also computes in float64 and only rounds its outputs to
float32, so it agrees to ~1e-7 (atol 1e-6). The torch path composites in float32: per-Gaussian
values rounded to f32 (rel 6e-8), f32 exp (rel ~1e-7), transmittance as a cumulative product of
up to a few hundred factors (rel ~1e-6), and outputs are sums of weights totalling <= 1, so
colour/alpha/normal agree to ~1e-6 (atol 2e-5, x z_max for depth). Beyond rounding the only
differences are threshold ties (an alpha within rounding of 1/255, a transmittance within
rounding of 1e-4, a colour within rounding of the clamp at 0): one such pixel can differ by up
to ~1/255 times the quantity, so ``assert_render_close`` allows a handful (<= 0.2 %) of pixels
above atol but none above 0.01 (x z_max for depth). With the fixed seeds below none occurs.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from stages.splat import raster as R  # noqa: E402
from stages.splat._bracelets import procedural_bracelet  # noqa: E402
from stages.splat.gaussians import Gaussians, logit, sh_basis  # noqa: E402
from stages.splat.raster.reference import _real_sh, render_reference  # noqa: E402

KEYS = ("color", "alpha", "depth", "normal")
HAVE_NUMBA = R.numba_status()[0]
BACKENDS = ["numba", "torch"] if HAVE_NUMBA else ["torch"]
ATOL = {"numba": 1e-6, "torch": 2e-5}


# --------------------------------------------------------------------------- helpers

def random_scene(seed: int, n: int = 300, degree: int = 3) -> Gaussians:
    """n random Gaussians in a box 0.5..1.5 m in front of an identity camera."""
    rng = np.random.default_rng(seed)
    means = np.c_[rng.uniform(-0.35, 0.35, n), rng.uniform(-0.25, 0.25, n),
                  rng.uniform(0.5, 1.5, n)]
    log_scales = np.log(rng.uniform(0.003, 0.04, (n, 3)))
    quats = rng.normal(size=(n, 4))
    opacity_logit = rng.uniform(-3.0, 5.0, n)  # opacity 0.05 .. 0.99
    sh = rng.normal(scale=0.35, size=(n, (degree + 1) ** 2, 3))
    return Gaussians(means, log_scales, quats, opacity_logit, sh)


def intrinsics(w: int, h: int, f: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[f, 0.0, cx], [0.0, f * 1.02, cy], [0.0, 0.0, 1.0]])


def rot_x(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])


def view(R3=np.eye(3), t=(0.0, 0.0, 0.0)) -> np.ndarray:
    v = np.eye(4)
    v[:3, :3], v[:3, 3] = R3, t
    return v


def reference(g: Gaussians, **cam) -> dict[str, np.ndarray]:
    out = render_reference(g.means, g.log_scales, g.quats, g.opacity_logit, g.sh, **cam)
    return {k: v.detach().numpy() for k, v in out.items()}


def assert_render_close(got: dict, ref: dict, atol: float, zmax: float, what: str) -> None:
    """Per output: |got - ref| <= atol (depth: atol * zmax) except threshold ties, which may
    affect at most 0.2 % of pixels (>= 1) and by at most 0.01 (depth: 0.01 * zmax)."""
    for k in KEYS:
        a, b = np.asarray(got[k], np.float64), np.asarray(ref[k], np.float64)
        assert a.shape == b.shape, (what, k, a.shape, b.shape)
        scale = zmax if k == "depth" else 1.0
        err = np.abs(a - b)
        if a.ndim == 3:
            err = err.max(-1)
        bad = int((err > atol * scale).sum())
        assert err.max() <= 0.01 * scale, f"{what} {k}: max err {err.max():.3g}"
        assert bad <= max(1, int(0.002 * err.size)), \
            f"{what} {k}: {bad} px above {atol * scale:.1e} (max {err.max():.3g})"


def frame_dict(fr) -> dict[str, np.ndarray]:
    return {k: R.Frame._np(getattr(fr, k)) for k in KEYS}


# --------------------------------------------------------------------------- vs the reference

SCENES = [  # (seed, degree, width, height, cx, cy): off-centre principal points
    (1, 0, 64, 48, 27.3, 26.1),
    (2, 3, 80, 60, 45.8, 24.4),
    (3, 3, 64, 48, 31.5, 23.5),
]


@pytest.fixture(scope="module", params=SCENES, ids=lambda s: f"seed{s[0]}-deg{s[1]}-{s[2]}x{s[3]}")
def scene(request):
    seed, degree, w, h, cx, cy = request.param
    g = random_scene(seed, degree=degree)
    cam = dict(viewmat=view(rot_x(3.0), (0.01, -0.02, 0.05)), K=intrinsics(w, h, 0.9 * w, cx, cy),
               width=w, height=h)
    return g, cam, reference(g, **cam)


@pytest.mark.parametrize("backend", BACKENDS)
def test_random_scene_matches_reference(scene, backend):
    g, cam, ref = scene
    fr = R.render(g, box=None, backend=backend, **cam)
    assert fr.box == (0, 0, cam["width"], cam["height"])
    assert ref["alpha"].max() > 0.9  # the scene really covers pixels
    assert_render_close(frame_dict(fr), ref, ATOL[backend], 1.6, f"{backend}")


@pytest.mark.parametrize("tile", [4, 7])
@pytest.mark.parametrize("backend", BACKENDS)
def test_other_tile_sizes_match_reference(bracelet_case, backend, tile):
    g, cam, ref = bracelet_case
    fr = R.render(g, box=None, backend=backend, tile=tile, **cam)
    assert_render_close(frame_dict(fr), ref, ATOL[backend], 0.2, f"{backend} tile {tile}")


@pytest.mark.parametrize("backend", BACKENDS)
def test_box_is_crop_of_full_frame(scene, backend):
    g, cam, ref = scene
    full = frame_dict(R.render(g, box=None, backend=backend, **cam))
    box = (5, 7, 43, 40)  # not tile aligned
    part = frame_dict(R.render(g, box=box, backend=backend, **cam))
    for k in KEYS:
        crop = full[k][box[1]:box[3], box[0]:box[2]]
        if backend == "numba":  # same Gaussians in the same order at every pixel: bit-identical
            np.testing.assert_array_equal(part[k], crop)
        else:  # float32 means are box-relative and the cumprod chunking depends on the batch
            np.testing.assert_allclose(part[k], crop, atol=1e-5)
    # the auto box drops nothing: outside it the full render is empty
    auto = R.render(g, backend=backend, **cam)
    pasted = auto.full(cam["height"], cam["width"])
    for k in KEYS:
        np.testing.assert_allclose(pasted[k], full[k], atol=1e-5)


@pytest.fixture(scope="module")
def bracelet_case():
    g = procedural_bracelet("gold_bangle", n=2000, seed=3)
    w, h = 96, 72
    cam = dict(viewmat=view(rot_x(55.0), (0.004, -0.003, 0.16)),
               K=intrinsics(w, h, 110.0, 46.2, 37.9), width=w, height=h, scale=1.1)
    return g, cam, reference(g, **cam)


@pytest.mark.parametrize("backend", BACKENDS)
def test_bracelet_matches_reference(bracelet_case, backend):
    g, cam, ref = bracelet_case
    fr = R.render(g, box=None, backend=backend, **cam)
    assert ref["alpha"].max() > 0.99 and (ref["alpha"] > 0.5).sum() > 300
    assert_render_close(frame_dict(fr), ref, ATOL[backend], 0.2, f"bracelet {backend}")
    auto = R.render(g, backend=backend, **cam)
    x0, y0, x1, y1 = auto.box
    assert 0 < x1 - x0 < cam["width"] and 0 < y1 - y0 < cam["height"]
    assert_render_close(auto.full(cam["height"], cam["width"]), ref, ATOL[backend], 0.2, "auto box")
    assert auto.box == R.screen_box(g.means, g.log_scales, g.quats, g.opacity_logit,
                                    viewmat=cam["viewmat"], K=cam["K"], width=cam["width"],
                                    height=cam["height"], scale=cam["scale"])


@pytest.mark.parametrize("backend", BACKENDS)
def test_equal_depths_keep_index_order(backend):
    """Exact depth ties (identity camera, z on three values) composite in index order, as the
    reference's stable sort does."""
    g = random_scene(7, n=200, degree=1)
    g.means[:, 2] = np.float32([0.8, 1.0, 1.2])[np.arange(200) % 3]
    cam = dict(viewmat=np.eye(4), K=intrinsics(48, 36, 40.0, 23.1, 18.4), width=48, height=36)
    fr = R.render(g, box=None, backend=backend, **cam)
    assert_render_close(frame_dict(fr), reference(g, **cam), ATOL[backend], 1.2, "ties")


def test_render_torch_float64_matches_reference(bracelet_case):
    g, cam, ref = bracelet_case
    t = [torch.from_numpy(getattr(g, k)).double() for k in ("means", "log_scales", "quats",
                                                             "opacity_logit", "sh")]
    fr = R.render_torch(*t, box=None, **cam)
    assert fr.color.dtype == torch.float64
    # float64 throughout: only summation order differs from the reference
    for k in KEYS:
        np.testing.assert_allclose(getattr(fr, k).numpy(), ref[k], atol=1e-9)


# --------------------------------------------------------------------------- gradients

def _grad_case():
    g = random_scene(11, n=120, degree=3)
    w, h = 40, 30
    cam = dict(viewmat=view(rot_x(-2.0), (0.0, 0.01, 0.0)), K=intrinsics(w, h, 36.0, 18.7, 16.2),
               width=w, height=h)
    wimg = torch.from_numpy(np.random.default_rng(5).uniform(-1, 1, (h, w, 3)))
    return g, cam, wimg


def _ref_grads(g, cam, wimg):
    t = [torch.tensor(getattr(g, k), dtype=torch.float64, requires_grad=True)
         for k in ("means", "log_scales", "quats", "opacity_logit", "sh")]
    out = render_reference(*t, **cam)
    (out["color"] * wimg).sum().backward()
    return [x.grad.numpy() for x in t]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_sh_gradient_matches_reference(dtype):
    g, cam, wimg = _grad_case()
    ref = _ref_grads(g, cam, wimg)
    sh = torch.tensor(g.sh, dtype=dtype, requires_grad=True)
    rest = [torch.tensor(getattr(g, k), dtype=dtype) for k in ("means", "log_scales", "quats",
                                                              "opacity_logit")]
    fr = R.render_torch(*rest, sh, box=None, **cam)
    (fr.color * wimg.to(dtype)).sum().backward()
    got, want = sh.grad.double().numpy(), ref[4]
    assert np.abs(want).max() > 1e-2
    # relative to the largest gradient: float32 compositing rounds weights at ~1e-6
    rtol = 1e-4 if dtype == torch.float32 else 1e-11
    assert np.abs(got - want).max() <= rtol * np.abs(want).max()


def test_geometry_gradients_match_reference_float64():
    g, cam, wimg = _grad_case()
    ref = _ref_grads(g, cam, wimg)
    t = [torch.tensor(getattr(g, k), dtype=torch.float64, requires_grad=True)
         for k in ("means", "log_scales", "quats", "opacity_logit", "sh")]
    fr = R.render_torch(*t, box=None, **cam)
    (fr.color * wimg).sum().backward()
    for name, x, want in zip(("means", "log_scales", "quats", "opacity_logit"), t, ref):
        got = x.grad.numpy()
        assert np.abs(got - want).max() <= 1e-11 * np.abs(want).max(), name


# --------------------------------------------------------------------------- conventions

def test_reference_sh_basis_matches_inria_order():
    d = np.random.default_rng(0).normal(size=(50, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    for deg in range(4):
        np.testing.assert_allclose(_real_sh(torch.from_numpy(d), deg).numpy(), sh_basis(d, deg),
                                   atol=1e-12)


def single(mean, scale=0.002, opacity=0.8, rgb_dc=(1.0, 0.5, 0.2), degree=0) -> Gaussians:
    n = len(mean)
    sh = np.zeros((n, (degree + 1) ** 2, 3))
    sh[:, 0] = rgb_dc
    return Gaussians(np.asarray(mean, float).reshape(n, 3), np.full((n, 3), math.log(scale)),
                     np.tile([1.0, 0, 0, 0], (n, 1)), np.full(n, logit(opacity)), sh)


def test_single_gaussian_analytic_value():
    """On the optical axis an isotropic Gaussian has cov2D = (f s / z)^2 + 0.3 px^2 exactly."""
    f, z, s, op = 50.0, 1.0, 0.01, 0.8
    K = np.array([[f, 0, 10.0], [0, f, 7.0], [0, 0, 1]])
    g = single([[0.0, 0.0, z]], scale=s, opacity=op)
    var = (f * s / z) ** 2 + 0.3
    for backend in BACKENDS:
        a = R.render(g, viewmat=np.eye(4), K=K, width=24, height=16, box=None,
                     backend=backend).alpha
        for du, dv in ((0, 0), (1, 0), (2, 1), (-1, 2)):
            want = op * math.exp(-0.5 * (du * du + dv * dv) / var)
            np.testing.assert_allclose(a[7 + dv, 10 + du], want, rtol=1e-5)


@pytest.mark.parametrize("cx,cy", [(10.0, 7.0), (4.3, 11.6), (20.0, 2.5)])
@pytest.mark.parametrize("backend", BACKENDS)
def test_pixel_centre_convention(backend, cx, cy):
    """A mean projecting to exactly (u, v) = (10, 7) lights pixel column 10, row 7 and the alpha
    image is symmetric about it (integer pixel centres, no half-pixel shift)."""
    f, z = 60.0, 0.8
    K = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1]])
    mean = [(10.0 - cx) * z / f, (7.0 - cy) * z / f, z]
    g = single([mean], scale=0.004)
    a = R.render(g, viewmat=np.eye(4), K=K, width=24, height=16, box=None, backend=backend).alpha
    assert np.unravel_index(np.argmax(a), a.shape) == (7, 10)
    assert a[7, 9] > 0.1
    assert abs(a[7, 9] - a[7, 11]) <= 1e-6 and abs(a[6, 10] - a[8, 10]) <= 1e-6
    assert abs(a[6, 9] - a[8, 11]) <= 1e-6 and abs(a[6, 11] - a[8, 9]) <= 1e-6


@pytest.mark.parametrize("backend", BACKENDS)
def test_near_plane_and_behind_camera_culled(backend):
    K = np.array([[50.0, 0, 16], [0, 50.0, 12], [0, 0, 1]])
    kw = dict(viewmat=np.eye(4), K=K, width=32, height=24, backend=backend)
    for z in (-1.0, -0.005, 0.0, 0.005, 0.0099):
        g = single([[0.0, 0.0, z]], scale=0.0005)
        fr = R.render(g, **kw)
        assert fr.box is None and fr.color.size == 0
        assert not R.render(g, box=None, **kw).alpha.any()
    assert R.render(single([[0.0, 0.0, 0.0101]], scale=0.0001), box=None, **kw).alpha.max() > 0.5
    # far plane too
    assert R.render(single([[0.0, 0.0, 2.0]]), box=None, far=1.5, **kw).box == (0, 0, 32, 24)
    assert not R.render(single([[0.0, 0.0, 2.0]]), box=None, far=1.5, **kw).alpha.any()


@pytest.mark.parametrize("backend", BACKENDS)
def test_alpha_clamp_and_transmittance_stop(backend):
    K = np.array([[50.0, 0, 8], [0, 50.0, 6], [0, 0, 1]])
    kw = dict(viewmat=np.eye(4), K=K, width=16, height=12, box=None, backend=backend)
    # one nearly opaque Gaussian: alpha is clamped at 0.99
    a = R.render(single([[0.0, 0.0, 1.0]], scale=0.05, opacity=0.99999), **kw).alpha
    np.testing.assert_allclose(a.max(), 0.99, rtol=1e-6)
    # five stacked Gaussians of opacity 0.95 at the centre pixel: T = 0.05, 2.5e-3, 1.25e-4 after
    # three; the fourth would give 6.25e-6 < 1e-4, so the pixel stops and neither the fourth
    # (green) nor the fifth (blue) contributes.
    dc = [(1.0, -2.0, -2.0)] * 3 + [(-2.0, 1.0, -2.0), (-2.0, -2.0, 1.0)]  # 0.5+C0*dc < 0 -> 0
    g = single([[0, 0, 1.0], [0, 0, 1.1], [0, 0, 1.2], [0, 0, 1.3], [0, 0, 1.4]], scale=0.0005,
               opacity=0.95)
    g.sh[:, 0] = np.asarray(dc, np.float32)
    fr = R.render(g, **kw)
    red = 0.5 + 0.28209479177387814 * 1.0
    np.testing.assert_allclose(fr.alpha[6, 8], 1 - 0.05 ** 3, rtol=1e-6)
    np.testing.assert_allclose(fr.color[6, 8, 0], (1 - 0.05 ** 3) * red, rtol=1e-6)
    assert fr.color[6, 8, 1] == 0.0 and fr.color[6, 8, 2] == 0.0
    np.testing.assert_allclose(fr.depth[6, 8], 0.95 * 1.0 + 0.0475 * 1.1 + 0.002375 * 1.2, rtol=1e-6)


@pytest.mark.parametrize("backend", BACKENDS)
def test_nothing_on_screen(backend):
    K = np.array([[50.0, 0, 16], [0, 50.0, 12], [0, 0, 1]])
    g = single([[5.0, 0.0, 1.0], [0.0, -3.0, 0.5]])
    fr = R.render(g, viewmat=np.eye(4), K=K, width=32, height=24, backend=backend)
    assert fr.box is None
    full = fr.full(24, 32)
    assert all(not v.any() for v in full.values()) and full["color"].shape == (24, 32, 3)
    assert R.screen_box(g.means, g.log_scales, g.quats, g.opacity_logit, viewmat=np.eye(4),
                        K=K, width=32, height=24) is None


def test_normals_and_finished():
    """A flat Gaussian facing +z seen from the front: normal (0, 0, -1) towards the camera."""
    K = np.array([[50.0, 0, 8], [0, 50.0, 6], [0, 0, 1]])
    g = single([[0.0, 0.0, 1.0]], scale=0.02)
    g.log_scales[:, 2] = math.log(0.001)
    for backend in BACKENDS:
        fr = R.render(g, viewmat=np.eye(4), K=K, width=16, height=12, backend=backend)
        fin = fr.finished(12, 16)
        cov = fin["alpha"] > 1e-3
        np.testing.assert_allclose(fin["normal"][cov], np.broadcast_to([0, 0, -1.0], (cov.sum(), 3)),
                                   atol=1e-6)
        np.testing.assert_allclose(fin["depth"][cov], 1.0, rtol=1e-6)
        rgb = 0.5 + 0.28209479177387814 * np.array([1, 0.5, 0.2])
        np.testing.assert_allclose(fin["color"][cov], np.broadcast_to(rgb, (cov.sum(), 3)), rtol=1e-5)


@pytest.mark.parametrize("bad", [
    dict(K=np.full((3, 3), np.nan)), dict(K=np.eye(2)), dict(K=np.diag([-50.0, 50, 1])),
    dict(viewmat=np.diag([2.0, 2, 2, 1])), dict(viewmat=np.full((4, 4), np.inf)),
    dict(width=0), dict(height=-3), dict(box=(0, 0, 100, 5)), dict(backend="gpu"), dict(scale=0.0)])
def test_bad_input_raises_render_error(bad):
    kw = dict(viewmat=np.eye(4), K=np.array([[50.0, 0, 16], [0, 50, 12], [0, 0, 1]]), width=32,
              height=24)
    kw.update(bad)
    with pytest.raises(R.RenderError) as exc:
        R.render(single([[0.0, 0.0, 1.0]]), **kw)
    assert "\n" not in str(exc.value)


def test_concurrent_renders_from_threads(bracelet_case):
    """The engine renders frames from worker threads: results must not depend on that."""
    from concurrent.futures import ThreadPoolExecutor

    g, cam, _ = bracelet_case
    poses = [view(rot_x(a), (0.0, 0.0, 0.16)) for a in (20.0, 40.0, 60.0, 80.0)]
    kw = {k: v for k, v in cam.items() if k != "viewmat"}
    serial = [R.render(g, viewmat=P, box=None, **kw).color for P in poses]
    with ThreadPoolExecutor(4) as ex:
        par = list(ex.map(lambda P: R.render(g, viewmat=P, box=None, **kw).color, poses))
    for a, b in zip(serial, par):
        np.testing.assert_array_equal(a, b)


def test_import_is_cheap():
    import subprocess

    code = ("import sys; import stages.splat.raster; "
            "print('torch' in sys.modules, 'numba' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         check=True).stdout.split()
    assert out == ["False", "False"]


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_render_torch_cuda_matches_cpu():
    g = random_scene(4, n=300, degree=3)
    cam = dict(viewmat=view(rot_x(3.0)), K=intrinsics(80, 60, 72.0, 41.0, 28.0), width=80,
               height=60)
    ts = [torch.from_numpy(getattr(g, k)) for k in ("means", "log_scales", "quats", "opacity_logit",
                                                   "sh")]
    cpu = R.render_torch(*ts, box=None, **cam)
    gpu = R.render_torch(*ts, box=None, device="cuda", **cam)
    assert gpu.color.is_cuda
    for k in KEYS:  # both float32; only reduction order differs
        np.testing.assert_allclose(getattr(gpu, k).cpu().numpy(), getattr(cpu, k).numpy(),
                                   atol=2e-5)
