"""The compositing weights of a render, for colour-only work (SH optimisation).

With the geometry fixed, a 3DGS render is linear in the Gaussians' colours:
C(p) = sum_i w_ip c_i, w_ip = alpha_i(p) T_i(p) from the front-to-back pass. `weights`
runs the numba path of `render` (same projection and binning, and the same per-tile walk,
``_kernels._tile_walk``, through its ``_k_count`` / ``_k_fill`` kernels) but records every
(pixel, Gaussian, w) instead of summing, so a frame can be re-rendered for any colours as one
sparse product, and SH coefficients optimised without re-rasterising.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stages.splat.raster._kernels import _project_numba, _run_parallel, compiled
from stages.splat.raster._validate import _box_from_bbox, _camera


@dataclass
class Weights:
    """Sparse weights of one render over its box."""

    box: tuple[int, int, int, int]   # (x0, y0, x1, y1) px, half-open
    pix: np.ndarray                  # i64[M] flat index into the box (row-major)
    gid: np.ndarray                  # i64[M] Gaussian index
    w: np.ndarray                    # f32[M] alpha * transmittance
    dirs: np.ndarray                 # f64[N,3] unit view directions, object frame

    @property
    def shape(self) -> tuple[int, int]:
        x0, y0, x1, y1 = self.box
        return y1 - y0, x1 - x0


def fit_box(g, *, viewmat, K, width, height, scale=1.0, near=0.01,
            far=100.0) -> tuple[int, int, int, int] | None:
    """The box `weights` (and `render`) work in, (x0, y0, x1, y1), from the projection
    alone (None if the bracelet is not on screen)."""
    cam = _camera(viewmat, K, width, height, scale, near, far)
    p = _project_numba(g.means, g.log_scales, g.quats, g.opacity_logit, g.sh, cam)
    return _box_from_bbox(p.bbox, cam, 1)


def weights(g, *, viewmat, K, width, height, scale=1.0, near=0.01, far=100.0,
            tile=16) -> Weights | None:
    """The compositing weights of `render(g, ...)` over its auto box (None if the
    bracelet is not on screen)."""
    cam = _camera(viewmat, K, width, height, scale, near, far)
    p = _project_numba(g.means, g.log_scales, g.quats, g.opacity_logit, g.sh, cam)
    box = _box_from_bbox(p.bbox, cam, 1)
    if box is None:
        return None
    x0, y0, x1, y1 = box
    ntx, nty = -(-(x1 - x0) // tile), -(-(y1 - y0) // tile)
    kern = compiled()
    start, lst = kern.bin(p.bbox, x0, y0, x1, y1, tile, ntx, nty)
    counts = np.zeros(ntx * nty, np.int64)
    _run_parallel(kern.count, start, lst, p.mean2d, p.conic, p.opacity, p.depth, p.bbox, x0, y0,
                  x1, y1, tile, ntx, counts)
    offs = np.concatenate([[0], np.cumsum(counts)])
    M = int(offs[-1])
    pix, gid, w = np.empty(M, np.int64), np.empty(M, np.int64), np.empty(M, np.float32)
    _run_parallel(kern.fill, start, lst, p.mean2d, p.conic, p.opacity, p.depth, p.bbox, x0, y0,
                  x1, y1, tile, ntx, offs[:-1].copy(), pix, gid, w)
    Rm, t = np.asarray(viewmat, np.float64)[:3, :3], np.asarray(viewmat, np.float64)[:3, 3]
    pc = g.means.astype(np.float64) * scale @ Rm.T + t
    dirs = (pc @ Rm) / np.maximum(np.linalg.norm(pc, axis=1, keepdims=True), 1e-30)
    return Weights(box, pix, gid, w, dirs)


def composite(wts: Weights, colors: np.ndarray) -> np.ndarray:
    """f32[h,w,3] premultiplied colour of the box for per-Gaussian colours f[N,3]."""
    h, w = wts.shape
    wc = wts.w[:, None].astype(np.float64) * colors[wts.gid]
    out = np.stack([np.bincount(wts.pix, weights=wc[:, c], minlength=h * w)
                    for c in range(wc.shape[1])], 1)
    return out.reshape(h, w, -1).astype(np.float32)
