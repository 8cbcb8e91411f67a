"""The numba path of the renderer: compiled CPU kernels and their drivers.

Kernels are plain Python at import (numba is imported only by ``compiled()``, on first use,
which compiles them lazily with ``cache=True``: once per source version, then loaded from disk).
All maths in float64; the Gaussian arrays come in as contiguous float32 (means [N,3] m object
frame, log_scales [N,3], quats [N,4] wxyz, opacity_logit [N], sh [N,K,3]), the camera as
``_Camera.packed()`` f64[21].

* ``_k_project`` (prange over Gaussians): per-Gaussian screen quantities, f64: mean2d [N,2] px,
  conic [N,3] (a b c of cov2D^-1 = [[a, b], [b, c]]), depth [N] camera z m, color [N,3], normal
  [N,3] camera frame, opacity [N]; bbox i64[N,4] inclusive (x0, x1, y0, y1), frame-clipped,
  empty (0, -1, 0, -1) for culled Gaussians.
* ``_k_bin``: tile lists of a half-open box (x0, y0, x1, y1) in tiles of ``tile`` px, row-major
  (``ntx`` tiles per row): start i64[ntiles+1], list i64[M] of Gaussian indices.
* ``_tile_walk``: the one front-to-back compositing walk of a tile (stable depth sort of its
  list, then per pixel: skip power > 0 and alpha < ALPHA_MIN, alpha clamped to ALPHA_MAX, stop
  the pixel when T would drop below T_MIN, else w = alpha T). It feeds the colour kernel
  ``_k_composite`` (prange over tiles: premultiplied box-sized f32 maps color [h,w,3], alpha
  [h,w], depth [h,w], normal [h,w,3]) and the compositing-weights kernels ``_k_count`` /
  ``_k_fill`` of weights.py (per-tile contribution counts, then (pixel, Gaussian, w) triples).
"""

from __future__ import annotations

import math
import threading
from types import SimpleNamespace

import numpy as np

# numba freezes these module globals as compile-time constants
from stages.splat.raster import (
    _C0,
    _C1,
    _C20,
    _C21,
    _C22,
    _C23,
    _C24,
    _C30,
    _C31,
    _C32,
    _C33,
    _C34,
    _C35,
    _C36,
    _INV_ALPHA_MIN,
    ALPHA_MAX,
    ALPHA_MIN,
    DILATION,
    EXTENT_MARGIN,
    FOV_SLACK,
    T_MIN,
    Frame,
)
from stages.splat.raster._validate import _box_from_bbox, _Camera

prange = range  # replaced by numba.prange just before the kernels are compiled


# --------------------------------------------------------------------------- kernels

def _k_project(means, log_scales, quats, opac_logit, sh, cam, mean2d, conic, depth, color,
               normal, opacity, bbox):
    n = means.shape[0]
    nk = sh.shape[1]
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = (cam[0], cam[1], cam[2], cam[3], cam[4],
                                                   cam[5], cam[6], cam[7], cam[8])
    t0, t1, t2 = cam[9], cam[10], cam[11]
    fx, fy, cx, cy = cam[12], cam[13], cam[14], cam[15]
    wd, ht, sc, near, far = cam[16], cam[17], cam[18], cam[19], cam[20]
    limxp = (wd - cx) / fx + FOV_SLACK * (0.5 * wd / fx)
    limxn = cx / fx + FOV_SLACK * (0.5 * wd / fx)
    limyp = (ht - cy) / fy + FOV_SLACK * (0.5 * ht / fy)
    limyn = cy / fy + FOV_SLACK * (0.5 * ht / fy)
    for i in prange(n):
        bbox[i, 0], bbox[i, 1], bbox[i, 2], bbox[i, 3] = 0, -1, 0, -1  # empty
        px, py, pz = sc * means[i, 0], sc * means[i, 1], sc * means[i, 2]
        x = r00 * px + r01 * py + r02 * pz + t0
        y = r10 * px + r11 * py + r12 * pz + t1
        z = r20 * px + r21 * py + r22 * pz + t2
        depth[i] = z
        if not (z >= near and z <= far):
            continue
        op = 1.0 / (1.0 + math.exp(-np.float64(opac_logit[i])))
        opacity[i] = op
        if not (op >= ALPHA_MIN):
            continue
        qw, qx, qy, qz = (np.float64(quats[i, 0]), np.float64(quats[i, 1]),
                          np.float64(quats[i, 2]), np.float64(quats[i, 3]))
        qn = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        if not (qn > 0):
            continue
        qw, qx, qy, qz = qw / qn, qx / qn, qy / qn, qz / qn
        q00, q01, q02 = 1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qw * qz), 2 * (qx * qz + qw * qy)
        q10, q11, q12 = 2 * (qx * qy + qw * qz), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qw * qx)
        q20, q21, q22 = 2 * (qx * qz - qw * qy), 2 * (qy * qz + qw * qx), 1 - 2 * (qx * qx + qy * qy)
        # Rc = Rview @ Rq (local -> camera)
        c00 = r00 * q00 + r01 * q10 + r02 * q20
        c01 = r00 * q01 + r01 * q11 + r02 * q21
        c02 = r00 * q02 + r01 * q12 + r02 * q22
        c10 = r10 * q00 + r11 * q10 + r12 * q20
        c11 = r10 * q01 + r11 * q11 + r12 * q21
        c12 = r10 * q02 + r11 * q12 + r12 * q22
        c20 = r20 * q00 + r21 * q10 + r22 * q20
        c21 = r20 * q01 + r21 * q11 + r22 * q21
        c22 = r20 * q02 + r21 * q12 + r22 * q22
        ls0, ls1, ls2 = log_scales[i, 0], log_scales[i, 1], log_scales[i, 2]
        s0, s1, s2 = sc * math.exp(ls0), sc * math.exp(ls1), sc * math.exp(ls2)
        # perspective Jacobian, x/z and y/z clamped to the frustum
        tx = z * min(limxp, max(-limxn, x / z))
        ty = z * min(limyp, max(-limyn, y / z))
        j00 = fx / z
        j02 = -fx * tx / (z * z)
        j11 = fy / z
        j12 = -fy * ty / (z * z)
        # T = J Rc S (2x3); cov2D = T T^T + DILATION I
        a0, a1, a2 = ((j00 * c00 + j02 * c20) * s0, (j00 * c01 + j02 * c21) * s1,
                      (j00 * c02 + j02 * c22) * s2)
        b0, b1, b2 = ((j11 * c10 + j12 * c20) * s0, (j11 * c11 + j12 * c21) * s1,
                      (j11 * c12 + j12 * c22) * s2)
        ca = a0 * a0 + a1 * a1 + a2 * a2 + DILATION
        cb = a0 * b0 + a1 * b1 + a2 * b2
        cc = b0 * b0 + b1 * b1 + b2 * b2 + DILATION
        det = ca * cc - cb * cb
        if not (det > 0):
            continue
        u = fx * x / z + cx
        v = fy * y / z + cy
        ext = 2.0 * math.log(_INV_ALPHA_MIN * op)
        rx = math.sqrt(ext * ca) + EXTENT_MARGIN
        ry = math.sqrt(ext * cc) + EXTENT_MARGIN
        if not (math.isfinite(u) and math.isfinite(v) and math.isfinite(rx)
                and math.isfinite(ry)):
            continue
        bx0 = max(np.ceil(u - rx), 0.0)
        bx1 = min(np.floor(u + rx), wd - 1)
        by0 = max(np.ceil(v - ry), 0.0)
        by1 = min(np.floor(v + ry), ht - 1)
        if not (bx0 <= bx1 and by0 <= by1):
            continue
        bbox[i, 0], bbox[i, 1] = np.int64(bx0), np.int64(bx1)
        bbox[i, 2], bbox[i, 3] = np.int64(by0), np.int64(by1)
        mean2d[i, 0], mean2d[i, 1] = u, v
        conic[i, 0], conic[i, 1], conic[i, 2] = cc / det, -cb / det, ca / det
        # normal: column of the smallest scale axis, facing the camera
        if ls0 <= ls1 and ls0 <= ls2:
            nx, ny, nz = c00, c10, c20
        elif ls1 <= ls2:
            nx, ny, nz = c01, c11, c21
        else:
            nx, ny, nz = c02, c12, c22
        if nx * x + ny * y + nz * z > 0:
            nx, ny, nz = -nx, -ny, -nz
        normal[i, 0], normal[i, 1], normal[i, 2] = nx, ny, nz
        # view direction in the object frame: R^T normalize(mean_cam)
        dn = math.sqrt(x * x + y * y + z * z)
        dx = (r00 * x + r10 * y + r20 * z) / dn
        dy = (r01 * x + r11 * y + r21 * z) / dn
        dz = (r02 * x + r12 * y + r22 * z) / dn
        xx, yy, zz, xy, yz, xz = dx * dx, dy * dy, dz * dz, dx * dy, dy * dz, dx * dz
        for ch in range(3):
            val = _C0 * sh[i, 0, ch]
            if nk > 1:
                val += _C1 * (-dy * sh[i, 1, ch] + dz * sh[i, 2, ch] - dx * sh[i, 3, ch])
            if nk > 4:
                val += (_C20 * xy * sh[i, 4, ch] + _C21 * yz * sh[i, 5, ch]
                        + _C22 * (2 * zz - xx - yy) * sh[i, 6, ch] + _C23 * xz * sh[i, 7, ch]
                        + _C24 * (xx - yy) * sh[i, 8, ch])
            if nk > 9:
                val += (_C30 * dy * (3 * xx - yy) * sh[i, 9, ch] + _C31 * xy * dz * sh[i, 10, ch]
                        + _C32 * dy * (4 * zz - xx - yy) * sh[i, 11, ch]
                        + _C33 * dz * (2 * zz - 3 * xx - 3 * yy) * sh[i, 12, ch]
                        + _C34 * dx * (4 * zz - xx - yy) * sh[i, 13, ch]
                        + _C35 * dz * (xx - yy) * sh[i, 14, ch]
                        + _C36 * dx * (xx - 3 * yy) * sh[i, 15, ch])
            color[i, ch] = max(val + 0.5, 0.0)


def _k_bin(bbox, x0, y0, x1, y1, tile, ntx, nty):
    """Tile lists for the box: start i64[ntiles+1], list i64[M] (Gaussian index order within a
    tile; _tile_walk sorts each list by depth). Sequential in the Gaussians (cache friendly)."""
    ntiles = ntx * nty
    n = bbox.shape[0]
    start = np.zeros(ntiles + 1, np.int64)
    for g in range(n):
        gx0, gx1 = max(bbox[g, 0], x0), min(bbox[g, 1], x1 - 1)
        gy0, gy1 = max(bbox[g, 2], y0), min(bbox[g, 3], y1 - 1)
        if gx0 > gx1 or gy0 > gy1:
            continue
        for ty in range((gy0 - y0) // tile, (gy1 - y0) // tile + 1):
            for tx in range((gx0 - x0) // tile, (gx1 - x0) // tile + 1):
                start[ty * ntx + tx + 1] += 1
    for t in range(ntiles):
        start[t + 1] += start[t]
    lst = np.empty(start[ntiles], np.int64)
    pos = start[:ntiles].copy()
    for g in range(n):
        gx0, gx1 = max(bbox[g, 0], x0), min(bbox[g, 1], x1 - 1)
        gy0, gy1 = max(bbox[g, 2], y0), min(bbox[g, 3], y1 - 1)
        if gx0 > gx1 or gy0 > gy1:
            continue
        for ty in range((gy0 - y0) // tile, (gy1 - y0) // tile + 1):
            for tx in range((gx0 - x0) // tile, (gx1 - x0) // tile + 1):
                t = ty * ntx + tx
                lst[pos[t]] = g
                pos[t] += 1
    return start, lst


def _tile_walk(ti, start, lst, mean2d, conic, opacity, depth, bbox, x0, y0, x1, y1, tile, ntx,
               color, normal, out_c, out_a, out_d, out_n, pix, gid, w, o):
    """Composite tile ``ti`` of the box front to back; returns its number of contributions.

    Every contribution w = alpha T (Gaussian g at box pixel p) goes to the sinks that are given;
    pass None for the others (numba compiles one version per combination, the unused branches
    pruned). Colour: color, normal f64[N,3] and the box-sized maps out_c f32[h,w,3], out_a,
    out_d f32[h,w], out_n f32[h,w,3], which get sum w (r g b), sum w, sum w z, sum w n over the
    whole tile. Weights: pix, gid i64[M], w f32[M] get (flat box pixel, g, w) from offset o on.
    With no sink it only counts."""
    if start[ti] == start[ti + 1]:
        return 0
    tx0 = x0 + (ti % ntx) * tile
    ty0 = y0 + (ti // ntx) * tile
    tx1 = min(tx0 + tile, x1)
    ty1 = min(ty0 + tile, y1)
    tw = tx1 - tx0
    npix = tw * (ty1 - ty0)
    bw = x1 - x0
    T = np.ones(npix)
    done = np.zeros(npix, np.bool_)
    acc = np.zeros((npix if out_c is not None else 0, 8))  # r g b, 1, z, nx ny nz
    ndone = 0
    n = 0
    # stable sort by depth of a list in index order == the global stable depth order
    s0 = start[ti]
    keys = np.empty(start[ti + 1] - s0)
    for k in range(keys.shape[0]):
        keys[k] = depth[lst[s0 + k]]
    perm = np.argsort(keys, kind="mergesort")
    for k in range(keys.shape[0]):
        g = lst[s0 + perm[k]]
        mx, my = mean2d[g, 0], mean2d[g, 1]
        ca, cb, cc = conic[g, 0], conic[g, 1], conic[g, 2]
        op = opacity[g]
        for py in range(max(bbox[g, 2], ty0), min(bbox[g, 3], ty1 - 1) + 1):
            dy = py - my
            row = (py - ty0) * tw - tx0
            for px in range(max(bbox[g, 0], tx0), min(bbox[g, 1], tx1 - 1) + 1):
                j = row + px
                if done[j]:
                    continue
                dx = px - mx
                power = -0.5 * (ca * dx * dx + cc * dy * dy) - cb * dx * dy
                if power > 0:
                    continue
                al = min(ALPHA_MAX, op * math.exp(power))
                if al < ALPHA_MIN:
                    continue
                test_t = T[j] * (1.0 - al)
                if test_t < T_MIN:
                    done[j] = True
                    ndone += 1
                    continue
                wj = al * T[j]
                if out_c is not None:
                    acc[j, 3] += wj
                    acc[j, 4] += wj * depth[g]
                    for ch in range(3):
                        acc[j, ch] += wj * color[g, ch]
                        acc[j, 5 + ch] += wj * normal[g, ch]
                if pix is not None:
                    pix[o + n] = (py - y0) * bw + (px - x0)
                    gid[o + n] = g
                    w[o + n] = wj
                n += 1
                T[j] = test_t
        if ndone == npix:
            break
    if out_c is not None:
        for py in range(ty0, ty1):
            for px in range(tx0, tx1):
                j = (py - ty0) * tw + (px - tx0)
                oy, ox = py - y0, px - x0
                out_a[oy, ox] = acc[j, 3]
                out_d[oy, ox] = acc[j, 4]
                for ch in range(3):
                    out_c[oy, ox, ch] = acc[j, ch]
                    out_n[oy, ox, ch] = acc[j, 5 + ch]
    return n


def _k_composite(start, lst, mean2d, conic, opacity, color, depth, normal, bbox, x0, y0, x1,
                 y1, tile, ntx, out_c, out_a, out_d, out_n):
    """Premultiplied colour, alpha, depth and normal maps of the box (out_*, zero-filled)."""
    for ti in prange(start.shape[0] - 1):
        _tile_walk(ti, start, lst, mean2d, conic, opacity, depth, bbox, x0, y0, x1, y1, tile,
                   ntx, color, normal, out_c, out_a, out_d, out_n, None, None, None, 0)


def _k_count(start, lst, mean2d, conic, opacity, depth, bbox, x0, y0, x1, y1, tile, ntx, counts):
    """counts i64[ntiles]: number of contributions (pixel, Gaussian) per tile."""
    for ti in prange(start.shape[0] - 1):
        counts[ti] = _tile_walk(ti, start, lst, mean2d, conic, opacity, depth, bbox, x0, y0, x1,
                                y1, tile, ntx, None, None, None, None, None, None, None, None,
                                None, 0)


def _k_fill(start, lst, mean2d, conic, opacity, depth, bbox, x0, y0, x1, y1, tile, ntx, offs,
            pix, gid, w):
    """The contributions of tile ti into pix/gid/w from offs[ti] (cumulated _k_count)."""
    for ti in prange(start.shape[0] - 1):
        _tile_walk(ti, start, lst, mean2d, conic, opacity, depth, bbox, x0, y0, x1, y1, tile,
                   ntx, None, None, None, None, None, None, pix, gid, w, offs[ti])


# --------------------------------------------------------------------------- compile and run

_KERNELS: SimpleNamespace | None = None
_COMPILE_LOCK = threading.Lock()
_LAYER: str | None = None        # numba threading layer, known after the first parallel call
_PAR_LOCK = threading.Lock()     # the workqueue layer must not run two parallel kernels at once


def numba_status() -> tuple[bool, str]:
    """(available, reason): whether the numba backend can be used here."""
    try:
        import numba
    except Exception as exc:  # ImportError, or a broken install
        return False, f"numba not importable ({type(exc).__name__}: {exc})"
    return True, f"numba {numba.__version__}"


def compiled() -> SimpleNamespace:
    """The numba dispatchers (project, bin, composite, count, fill), made once per process;
    each compiles on its first call (or loads from the on-disk cache)."""
    global _KERNELS, prange, _tile_walk
    with _COMPILE_LOCK:
        if _KERNELS is None:
            import numba

            prange = numba.prange
            # the kernels call _tile_walk through this module global, resolved at compile time
            _tile_walk = numba.njit(cache=True, nogil=True)(_tile_walk)
            par = dict(cache=True, parallel=True, fastmath=False, nogil=True)
            _KERNELS = SimpleNamespace(project=numba.njit(**par)(_k_project),
                                       bin=numba.njit(cache=True, nogil=True)(_k_bin),
                                       composite=numba.njit(**par)(_k_composite),
                                       count=numba.njit(**par)(_k_count),
                                       fill=numba.njit(**par)(_k_fill))
    return _KERNELS


def _run_parallel(kernel, *args) -> None:
    """Call a parallel kernel; serialised across Python threads only where the threading layer
    is not thread safe (numba's workqueue; omp and tbb are)."""
    global _LAYER
    if _LAYER is not None and _LAYER != "workqueue":
        kernel(*args)
        return
    with _PAR_LOCK:
        kernel(*args)
        if _LAYER is None:
            import numba

            _LAYER = numba.threading_layer()


def _project_numba(means, log_scales, quats, opacity_logit, sh, cam: _Camera):
    """Per-Gaussian screen quantities (f64) and inclusive pixel boxes i64[N,4] (frame-clipped)."""
    kern = compiled()
    n = means.shape[0]
    f32 = lambda a: np.ascontiguousarray(a, dtype=np.float32)  # noqa: E731
    p = SimpleNamespace(mean2d=np.zeros((n, 2)), conic=np.zeros((n, 3)), depth=np.zeros(n),
                        color=np.zeros((n, 3)), normal=np.zeros((n, 3)), opacity=np.zeros(n),
                        bbox=np.empty((n, 4), np.int64))
    _run_parallel(kern.project, f32(means), f32(log_scales), f32(quats), f32(opacity_logit),
                  f32(sh), cam.packed(), p.mean2d, p.conic, p.depth, p.color, p.normal,
                  p.opacity, p.bbox)
    return p


def _empty_frame_np() -> Frame:
    return Frame(None, np.zeros((0, 0, 3), np.float32), np.zeros((0, 0), np.float32),
                 np.zeros((0, 0), np.float32), np.zeros((0, 0, 3), np.float32))


def _render_numba(means, log_scales, quats, opacity_logit, sh, cam, box, tile) -> Frame:
    p = _project_numba(means, log_scales, quats, opacity_logit, sh, cam)
    box = _box_from_bbox(p.bbox, cam, 1) if box == "auto" else box
    if box is None:
        return _empty_frame_np()
    x0, y0, x1, y1 = box
    b = p.bbox
    ntx, nty = -(-(x1 - x0) // tile), -(-(y1 - y0) // tile)
    kern = compiled()
    start, lst = kern.bin(b, x0, y0, x1, y1, tile, ntx, nty)
    h, w = y1 - y0, x1 - x0
    out = (np.zeros((h, w, 3), np.float32), np.zeros((h, w), np.float32),
           np.zeros((h, w), np.float32), np.zeros((h, w, 3), np.float32))
    _run_parallel(kern.composite, start, lst, p.mean2d, p.conic, p.opacity, p.color, p.depth,
                  p.normal, b, x0, y0, x1, y1, tile, ntx, *out)
    return Frame(box, *out)
