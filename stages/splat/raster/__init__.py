"""3D Gaussian Splatting renderer (EWA splatting, INRIA / gsplat conventions), CPU first.

* ``render(g, ...)``: forward only, numpy in and out. ``backend="numba"``: compiled kernels
  (projection + SH colour, prange over Gaussians; tile binning; per-tile stable depth sort and
  front-to-back compositing, prange over tiles). ``backend="torch"``: ``render_torch`` under
  ``no_grad``. ``reference.py`` is an independent dense float64 reference for the tests.
* ``render_torch(...)``: pure torch, tensors in and out (the tensors' device), differentiable
  w.r.t. sh and the geometry; tile-based, vectorised over padded per-tile lists.

Package layout: this module holds the public API (``render``, ``render_torch``, ``screen_box``,
``Frame``, ``RenderError``, ``numba_status``) and the constants; ``_validate.py`` the input
checks and box helpers; ``_kernels.py`` the numba kernels (one compositing walk shared by the
colour kernel and ``weights.py``) and their drivers; ``_torch.py`` the torch path;
``weights.py`` the compositing weights for colour-only optimisation.

Conventions (both paths and the reference):

* Camera: OpenCV pinhole (x right, y down, z forward), ``K`` f64[3,3] px, zero skew. Pixel (u, v)
  has its centre at the continuous coordinate (u, v) (no half-pixel shift). ``viewmat`` f64[4,4]
  rigid object -> camera; a uniform ``scale`` of the object about its origin comes first.
* EWA: cov3D = R S S^T R^T (quats wxyz normalised, S = diag(exp(log_scales))); camera cov
  W cov3D W^T; perspective Jacobian at the mean with x/z, y/z clamped to principal-point-aware
  limits ((W - cx)/fx + 0.3 tan_fovx and cx/fx + 0.3 tan_fovx, tan_fovx = 0.5 W/fx; y alike);
  cov2D = J Wcov J^T + 0.3 I (no opacity compensation); conic = cov2D^-1. Culled: camera
  z < near or > far, det(cov2D) <= 0, opacity < 1/255.
* Colour: SH degree 0..3 (K = sh.shape[1]) along d = R^T normalize(mean_cam) (object frame),
  colour = max(0.5 + basis(d) @ sh, 0). Normal: rotation column of the smallest scale axis
  (first on ties), camera frame, flipped so that dot(n, mean_cam) <= 0.
* Compositing in a global stable depth order: power = -0.5 dx^T conic dx (dx = pixel - mean2d);
  skip if power > 0; alpha = min(0.99, opacity exp(power)); skip if alpha < 1/255;
  test_T = T (1 - alpha); test_T < 1e-4 stops the pixel (that Gaussian excluded), else
  w = alpha T, T = test_T. Outputs premultiplied against black: color = sum w c,
  alpha = sum w (= 1 - T_final), depth = sum w z (camera z, m), normal = sum w n.
* Extent: alpha >= 1/255 only inside dx^T conic dx <= e = 2 ln(255 opacity). That ellipse's exact
  axis-aligned half-widths sqrt(e cov2D_xx), sqrt(e cov2D_yy) (<= the isotropic bound
  sqrt(e lambda_max)) plus 1e-4 px give the tile lists and ``screen_box``, so culling never
  drops a contribution the reference keeps.

Only numpy/math/stdlib at module top; torch and numba are imported when first used.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from stages.splat.gaussians import _SH_C1, _SH_C2, _SH_C3, SH_C0

ALPHA_MIN = 1.0 / 255.0   # contributions below this are skipped
ALPHA_MAX = 0.99          # per-Gaussian alpha clamp
T_MIN = 1e-4              # transmittance at which a pixel stops
DILATION = 0.3            # px^2 added to cov2D (low-pass filter)
FOV_SLACK = 0.3           # frustum clamp slack, in units of tan(fov/2)
EXTENT_MARGIN = 1e-4      # px added to the exact ellipse half-widths
BACKENDS = ("numba", "torch")

_INV_ALPHA_MIN = 1.0 / ALPHA_MIN  # = 255.0 exactly; extent e = 2 ln(opacity / ALPHA_MIN)

# SH constants as plain floats (numba freezes module globals at compile time)
_C0 = SH_C0
_C1 = _SH_C1
_C20, _C21, _C22, _C23, _C24 = _SH_C2
_C30, _C31, _C32, _C33, _C34, _C35, _C36 = _SH_C3


class RenderError(ValueError):
    """User-facing error about render inputs (one clear line)."""


# --------------------------------------------------------------------------- result

@dataclass
class Frame:
    """One rendered view. Arrays cover ``box`` only: h = y1 - y0, w = x1 - x0 (premultiplied)."""

    box: tuple[int, int, int, int] | None  # (x0, y0, x1, y1) px, half-open; None: nothing visible
    color: Any   # f32[h,w,3] premultiplied colour (numpy from render, torch from render_torch)
    alpha: Any   # f32[h,w] coverage = 1 - final transmittance
    depth: Any   # f32[h,w] premultiplied camera z, m
    normal: Any  # f32[h,w,3] premultiplied normal, camera frame

    @staticmethod
    def _np(a) -> np.ndarray:
        if hasattr(a, "detach"):
            a = a.detach().cpu().numpy()
        return np.asarray(a, dtype=np.float32)

    def full(self, height: int, width: int) -> dict[str, np.ndarray]:
        """Paste into full (height, width) frames, zeros outside the box; numpy f32."""
        out = {"color": np.zeros((height, width, 3), np.float32),
               "alpha": np.zeros((height, width), np.float32),
               "depth": np.zeros((height, width), np.float32),
               "normal": np.zeros((height, width, 3), np.float32)}
        if self.box is not None:
            x0, y0, x1, y1 = self.box
            if x1 > width or y1 > height:
                raise RenderError(f"box {self.box} does not fit a {width}x{height} frame")
            for key in out:
                out[key][y0:y1, x0:x1] = self._np(getattr(self, key))
        return out

    def finished(self, height: int | None = None, width: int | None = None
                 ) -> dict[str, np.ndarray]:
        """Un-premultiplied colour/depth (divided by alpha where alpha > 1e-4, else 0), unit
        normals, and alpha; box-sized, or full frames when height and width are given."""
        d = (self.full(height, width) if height is not None and width is not None else
             {k: self._np(getattr(self, k)) for k in ("color", "alpha", "depth", "normal")})
        a = d["alpha"]
        cov = a > 1e-4
        inv = np.where(cov, 1.0 / np.where(cov, a, 1.0), 0.0).astype(np.float32)
        norm = np.linalg.norm(d["normal"], axis=-1, keepdims=True)
        unit = np.where(norm > 0, d["normal"] / np.where(norm > 0, norm, 1.0), 0.0)
        return {"color": d["color"] * inv[..., None], "alpha": a, "depth": d["depth"] * inv,
                "normal": (unit * cov[..., None]).astype(np.float32)}


# --------------------------------------------------------------------------- the parts
# The submodules import the constants, RenderError and Frame above from this package, so they
# are imported only after those definitions; the private names are re-exported for callers.
from stages.splat.raster._kernels import (  # noqa: E402,F401
    _empty_frame_np,
    _project_numba,
    _render_numba,
    _run_parallel,
    numba_status,
)
from stages.splat.raster._torch import (  # noqa: E402,F401
    _composite_torch,
    _depth_order,
    _project_torch,
    _render_torch,
    _sh_basis_torch,
    _tiles_forward,
    render_torch,
)
from stages.splat.raster._validate import (  # noqa: E402,F401
    _as_f64,
    _box_from_bbox,
    _Camera,
    _camera,
    _check_arrays,
    _explicit_box,
    _positive_int,
)

# --------------------------------------------------------------------------- public API

def _pick_backend(backend: str) -> str:
    ok, why = numba_status()
    if backend == "auto":
        return "numba" if ok else "torch"
    if backend not in BACKENDS:
        avail = "numba, torch" if ok else f"torch (unavailable: numba: {why})"
        raise RenderError(f"unknown render backend {backend!r}; available: {avail}")
    if backend == "numba" and not ok:
        raise RenderError(f"render backend 'numba' is unavailable: {why}; use backend='torch'")
    return backend


def screen_box(means, log_scales, quats, opacity_logit, *, viewmat, K, width, height,
               scale=1.0, near=0.01, far=100.0, pad=1) -> tuple[int, int, int, int] | None:
    """Half-open pixel box (x0, y0, x1, y1) of the union of the projected opacity-aware
    extents, padded by ``pad`` px and clipped to the frame; None if nothing is visible."""
    cam = _camera(viewmat, K, width, height, scale, near, far)
    arrs = [np.ascontiguousarray(np.asarray(a), dtype=np.float32)
            for a in (means, log_scales, quats, opacity_logit)]
    n = _check_arrays(*arrs)
    if n == 0:
        return None
    sh = np.zeros((n, 1, 3), np.float32)
    if numba_status()[0]:
        bbox = _project_numba(*arrs, sh, cam).bbox
    else:
        import torch

        with torch.no_grad():
            ts = [torch.from_numpy(a) for a in arrs + [sh]]
            bbox = _project_torch(*ts, cam)[1]
    return _box_from_bbox(bbox, cam, pad)


def render(g, *, viewmat, K, width, height, scale=1.0, box="auto", near=0.01, far=100.0,
           backend="auto", tile=16) -> Frame:
    """Forward render of a ``Gaussians`` (numpy); returns a Frame of numpy f32 arrays.

    box: "auto" renders only ``screen_box(...)`` (Frame.box None and empty arrays if nothing is
    visible), an explicit (x0, y0, x1, y1) renders that box, None the whole frame.
    backend: "numba" (compiled CPU kernels), "torch" (render_torch under no_grad), or "auto"
    (numba if importable, else torch).
    """
    cam = _camera(viewmat, K, width, height, scale, near, far)
    tile = _positive_int(tile, "tile")
    if isinstance(box, str):
        if box != "auto":
            raise RenderError(f"box must be 'auto', None or (x0, y0, x1, y1) ints, got {box!r}")
    else:
        box = (0, 0, cam.width, cam.height) if box is None else _explicit_box(box, cam)
    be = _pick_backend(backend)
    arrs = [np.ascontiguousarray(np.asarray(getattr(g, k)), dtype=np.float32)
            for k in ("means", "log_scales", "quats", "opacity_logit", "sh")]
    n = _check_arrays(*arrs)
    if be == "torch" or n == 0:
        import torch

        with torch.no_grad():
            fr = _render_torch(*(torch.from_numpy(a) for a in arrs), cam, box, tile, None,
                               1 << 22)
        return Frame(fr.box, *(Frame._np(getattr(fr, k)) for k in ("color", "alpha", "depth",
                                                                    "normal")))
    return _render_numba(*arrs, cam, box, tile)
