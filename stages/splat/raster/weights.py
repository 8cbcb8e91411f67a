"""The compositing weights of a render, for colour-only work (SH optimisation).

With the geometry fixed, a 3DGS render is linear in the Gaussians' colours:
C(p) = sum_i w_ip c_i, w_ip = alpha_i(p) T_i(p) from the front-to-back pass. `weights`
runs the same rules as stages/splat/raster/__init__.py's numba kernel (same projection and binning) but
records every (pixel, Gaussian, w) instead of summing, so a frame can be re-rendered for any
colours as one sparse product, and SH coefficients optimised without re-rasterising.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

prange = range  # replaced by numba.prange when compiled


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


def _k_count(start, lst, mean2d, conic, opacity, depth, bbox, x0, y0, x1, y1, tile, ntx, counts):
    ntiles = start.shape[0] - 1
    for ti in prange(ntiles):
        counts[ti] = _walk(ti, start, lst, mean2d, conic, opacity, depth, bbox, x0, y0, x1, y1,
                           tile, ntx, None, None, None, 0)


def _k_fill(start, lst, mean2d, conic, opacity, depth, bbox, x0, y0, x1, y1, tile, ntx, offs,
            pix, gid, w):
    ntiles = start.shape[0] - 1
    for ti in prange(ntiles):
        _walk(ti, start, lst, mean2d, conic, opacity, depth, bbox, x0, y0, x1, y1, tile, ntx,
              pix, gid, w, offs[ti])


def _walk(ti, start, lst, mean2d, conic, opacity, depth, bbox, x0, y0, x1, y1, tile, ntx,
          pix, gid, w, o):
    """One tile front to back; counts the contributions, or writes them from offset o."""
    if start[ti] == start[ti + 1]:
        return 0
    tx0 = x0 + (ti % ntx) * tile
    ty0 = y0 + (ti // ntx) * tile
    tx1 = min(tx0 + tile, x1)
    ty1 = min(ty0 + tile, y1)
    tw = tx1 - tx0
    npix = tw * (ty1 - ty0)
    T = np.ones(npix)
    done = np.zeros(npix, np.bool_)
    ndone = 0
    n = 0
    s0 = start[ti]
    keys = np.empty(start[ti + 1] - s0)
    for k in range(keys.shape[0]):
        keys[k] = depth[lst[s0 + k]]
    perm = np.argsort(keys, kind="mergesort")
    bw = x1 - x0
    for k in range(keys.shape[0]):
        g = lst[s0 + perm[k]]
        mx, my = mean2d[g, 0], mean2d[g, 1]
        ca, cb, cc = conic[g, 0], conic[g, 1], conic[g, 2]
        op = opacity[g]
        for py in range(max(bbox[g, 2], ty0), min(bbox[g, 3], ty1 - 1) + 1):
            dy = py - my
            for px in range(max(bbox[g, 0], tx0), min(bbox[g, 1], tx1 - 1) + 1):
                j = (py - ty0) * tw + (px - tx0)
                if done[j]:
                    continue
                dx = px - mx
                power = -0.5 * (ca * dx * dx + cc * dy * dy) - cb * dx * dy
                if power > 0:
                    continue
                al = min(0.99, op * math.exp(power))
                if al < 1.0 / 255.0:
                    continue
                test_t = T[j] * (1.0 - al)
                if test_t < 1e-4:
                    done[j] = True
                    ndone += 1
                    continue
                if pix is not None:
                    pix[o + n] = (py - y0) * bw + (px - x0)
                    gid[o + n] = g
                    w[o + n] = al * T[j]
                n += 1
                T[j] = test_t
        if ndone == npix:
            break
    return n


_K = None


def _kernels():
    global _K, prange
    if _K is None:
        import numba

        prange = numba.prange
        walk = numba.njit(cache=True, nogil=True)(_walk)
        globals()["_walk"] = walk
        par = dict(cache=True, parallel=True, nogil=True)
        _K = (numba.njit(**par)(_k_count), numba.njit(**par)(_k_fill))
    return _K


def weights(g, *, viewmat, K, width, height, scale=1.0, near=0.01, far=100.0,
            tile=16) -> Weights | None:
    """The compositing weights of `_raster.render(g, ...)` over its auto box (None if the
    bracelet is not on screen)."""
    from stages.splat import raster as R

    cam = R._camera(viewmat, K, width, height, scale, near, far)
    p = R._project_numba(g.means, g.log_scales, g.quats, g.opacity_logit, g.sh, cam)
    box = R._box_from_bbox(p.bbox, cam, 1)
    if box is None:
        return None
    x0, y0, x1, y1 = box
    ntx, nty = -(-(x1 - x0) // tile), -(-(y1 - y0) // tile)
    start, lst = R._kernels().bin(p.bbox, x0, y0, x1, y1, tile, ntx, nty)
    count, fill = _kernels()
    counts = np.zeros(ntx * nty, np.int64)
    R._run_parallel(count, start, lst, p.mean2d, p.conic, p.opacity, p.depth, p.bbox, x0, y0,
                    x1, y1, tile, ntx, counts)
    offs = np.concatenate([[0], np.cumsum(counts)])
    M = int(offs[-1])
    pix, gid, w = np.empty(M, np.int64), np.empty(M, np.int64), np.empty(M, np.float32)
    R._run_parallel(fill, start, lst, p.mean2d, p.conic, p.opacity, p.depth, p.bbox, x0, y0,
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
