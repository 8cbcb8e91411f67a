"""3D Gaussian Splatting renderer (EWA splatting, INRIA / gsplat conventions), CPU first.

* ``render(g, ...)``: forward only, numpy in and out. ``backend="numba"``: compiled kernels
  (projection + SH colour, prange over Gaussians; tile binning; per-tile stable depth sort and
  front-to-back compositing, prange over tiles). ``backend="torch"``: ``render_torch`` under
  ``no_grad``. ``_raster_ref.py`` is an independent dense float64 reference for the tests.
* ``render_torch(...)``: pure torch, tensors in and out (the tensors' device), differentiable
  w.r.t. sh and the geometry; tile-based, vectorised over padded per-tile lists.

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

import math
import threading
from dataclasses import dataclass
from types import SimpleNamespace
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

# SH constants as plain floats (numba freezes module globals at compile time)
_C0 = SH_C0
_C1 = _SH_C1
_C20, _C21, _C22, _C23, _C24 = _SH_C2
_C30, _C31, _C32, _C33, _C34, _C35, _C36 = _SH_C3

prange = range  # replaced by numba.prange just before the kernels are compiled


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


# --------------------------------------------------------------------------- validation

@dataclass(frozen=True)
class _Camera:
    R: np.ndarray  # f64[3,3] object -> camera rotation
    t: np.ndarray  # f64[3] m
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    scale: float
    near: float
    far: float

    def packed(self) -> np.ndarray:
        """f64[21] for the numba kernel: R (row-major), t, fx fy cx cy, W H, scale, near far."""
        return np.concatenate([self.R.ravel(), self.t, [self.fx, self.fy, self.cx, self.cy,
                               self.width, self.height, self.scale, self.near, self.far]])

    def limits(self) -> tuple[float, float, float, float]:
        """Frustum clamp limits on x/z and y/z: (+x, -x, +y, -y), principal-point aware."""
        tx, ty = 0.5 * self.width / self.fx, 0.5 * self.height / self.fy
        return ((self.width - self.cx) / self.fx + FOV_SLACK * tx,
                self.cx / self.fx + FOV_SLACK * tx,
                (self.height - self.cy) / self.fy + FOV_SLACK * ty,
                self.cy / self.fy + FOV_SLACK * ty)


def _as_f64(x, name: str) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    try:
        return np.array(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise RenderError(f"{name} is not a numeric array ({exc})") from None


def _positive_int(v, name: str) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or int(v) < 1:
        raise RenderError(f"{name} must be an integer >= 1, got {v!r}")
    return int(v)


def _camera(viewmat, K, width, height, scale=1.0, near=0.01, far=100.0) -> _Camera:
    W, H = _positive_int(width, "width"), _positive_int(height, "height")
    k = _as_f64(K, "K")
    if k.shape != (3, 3):
        raise RenderError(f"K must be a 3x3 matrix, got shape {k.shape}")
    if not np.isfinite(k).all():
        raise RenderError("K has non-finite entries (NaN/inf)")
    fx, fy = k[0, 0], k[1, 1]
    if not (fx > 0 and fy > 0):
        raise RenderError(f"K must have positive focal lengths, got fx={fx}, fy={fy}")
    bottom_ok = np.allclose(k[2], [0, 0, 1], atol=1e-9)
    if abs(k[0, 1]) > 1e-9 * fx or abs(k[1, 0]) > 1e-9 * fy or not bottom_ok:
        raise RenderError(f"K must be [[fx,0,cx],[0,fy,cy],[0,0,1]] (zero skew), got "
                          f"{k.tolist()}")
    v = _as_f64(viewmat, "viewmat")
    if v.shape != (4, 4):
        raise RenderError(f"viewmat must be a 4x4 matrix, got shape {v.shape}")
    if not np.isfinite(v).all():
        raise RenderError("viewmat has non-finite entries (NaN/inf)")
    R = v[:3, :3]
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > 1e-5 or np.linalg.det(R) <= 0 or not np.allclose(v[3], [0, 0, 0, 1], atol=1e-9):
        raise RenderError(f"viewmat is not a rigid object-to-camera transform "
                          f"(|R^T R - I| = {err:.2e}, det R = {np.linalg.det(R):.4f}, "
                          f"last row {v[3].tolist()})")
    scale, near, far = float(scale), float(near), float(far)
    if not (math.isfinite(scale) and scale > 0):
        raise RenderError(f"scale must be a finite positive number, got {scale}")
    if not (math.isfinite(near) and math.isfinite(far) and 0 < near < far):
        raise RenderError(f"need 0 < near < far (finite), got near={near}, far={far}")
    return _Camera(R.copy(), v[:3, 3].copy(), float(fx), float(fy), float(k[0, 2]),
                   float(k[1, 2]), W, H, scale, near, far)


def _explicit_box(box, cam: _Camera) -> tuple[int, int, int, int]:
    try:
        x0, y0, x1, y1 = (int(b) for b in box)
    except (TypeError, ValueError):
        raise RenderError(f"box must be 'auto', None or (x0, y0, x1, y1) ints, "
                          f"got {box!r}") from None
    if not (0 <= x0 < x1 <= cam.width and 0 <= y0 < y1 <= cam.height):
        raise RenderError(f"box {box} is empty or outside the {cam.width}x{cam.height} frame")
    return x0, y0, x1, y1


def _box_from_bbox(bbox: np.ndarray, cam: _Camera, pad: int) -> tuple | None:
    """Union of per-Gaussian inclusive pixel boxes i64[N,4] (x0, x1, y0, y1; empty if
    x0 > x1), padded and clipped to the frame, as a half-open (x0, y0, x1, y1)."""
    ok = (bbox[:, 0] <= bbox[:, 1]) & (bbox[:, 2] <= bbox[:, 3])
    if not ok.any():
        return None
    b = bbox[ok]
    pad = int(pad)
    return (max(int(b[:, 0].min()) - pad, 0), max(int(b[:, 2].min()) - pad, 0),
            min(int(b[:, 1].max()) + 1 + pad, cam.width),
            min(int(b[:, 3].max()) + 1 + pad, cam.height))


def _check_arrays(means, log_scales, quats, opacity_logit, sh=None) -> int:
    n = int(means.shape[0]) if len(means.shape) == 2 else -1
    shapes = {"means": (means, (n, 3)), "log_scales": (log_scales, (n, 3)),
              "quats": (quats, (n, 4)), "opacity_logit": (opacity_logit, (n,))}
    for name, (arr, shape) in shapes.items():
        if tuple(arr.shape) != shape or n < 0:
            raise RenderError(f"{name} has shape {tuple(arr.shape)}, expected {shape}")
    if sh is not None:
        k = int(sh.shape[1]) if len(sh.shape) == 3 else 0
        if len(sh.shape) != 3 or sh.shape[0] != n or sh.shape[2] != 3 or k not in (1, 4, 9, 16):
            raise RenderError(f"sh has shape {tuple(sh.shape)}, expected ({n}, K, 3) with "
                              f"K in 1/4/9/16")
    return n


def _depth_order(bbox: np.ndarray, depth: np.ndarray, box) -> np.ndarray:
    """Indices of the Gaussians whose pixel box meets ``box``, in a stable sort by depth."""
    x0, y0, x1, y1 = box
    b = bbox
    vis = ((b[:, 0] <= b[:, 1]) & (b[:, 1] >= x0) & (b[:, 0] < x1) & (b[:, 3] >= y0)
           & (b[:, 2] < y1) & (b[:, 2] <= b[:, 3]))
    idx = np.flatnonzero(vis)
    return idx[np.argsort(depth[idx], kind="stable")]


def _empty_frame_np() -> Frame:
    return Frame(None, np.zeros((0, 0, 3), np.float32), np.zeros((0, 0), np.float32),
                 np.zeros((0, 0), np.float32), np.zeros((0, 0, 3), np.float32))


# --------------------------------------------------------------------------- numba kernels
# Plain Python at module level, compiled by _kernels() on first use (cache=True: once per
# source version). All float maths in float64; inputs are float32 arrays.

def _k_project(means, log_scales, quats, opac_logit, sh, cam, mean2d, conic, depth, color,
               normal, opacity, bbox):
    n = means.shape[0]
    nk = sh.shape[1]
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = (cam[0], cam[1], cam[2], cam[3], cam[4],
                                                   cam[5], cam[6], cam[7], cam[8])
    t0, t1, t2 = cam[9], cam[10], cam[11]
    fx, fy, cx, cy = cam[12], cam[13], cam[14], cam[15]
    wd, ht, sc, near, far = cam[16], cam[17], cam[18], cam[19], cam[20]
    limxp = (wd - cx) / fx + 0.3 * (0.5 * wd / fx)
    limxn = cx / fx + 0.3 * (0.5 * wd / fx)
    limyp = (ht - cy) / fy + 0.3 * (0.5 * ht / fy)
    limyn = cy / fy + 0.3 * (0.5 * ht / fy)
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
        if not (op >= 1.0 / 255.0):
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
        # T = J Rc S (2x3); cov2D = T T^T + 0.3 I
        a0, a1, a2 = ((j00 * c00 + j02 * c20) * s0, (j00 * c01 + j02 * c21) * s1,
                      (j00 * c02 + j02 * c22) * s2)
        b0, b1, b2 = ((j11 * c10 + j12 * c20) * s0, (j11 * c11 + j12 * c21) * s1,
                      (j11 * c12 + j12 * c22) * s2)
        ca = a0 * a0 + a1 * a1 + a2 * a2 + 0.3
        cb = a0 * b0 + a1 * b1 + a2 * b2
        cc = b0 * b0 + b1 * b1 + b2 * b2 + 0.3
        det = ca * cc - cb * cb
        if not (det > 0):
            continue
        u = fx * x / z + cx
        v = fy * y / z + cy
        ext = 2.0 * math.log(255.0 * op)
        rx = math.sqrt(ext * ca) + 1e-4
        ry = math.sqrt(ext * cc) + 1e-4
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
    tile; _k_composite sorts each list by depth). Sequential in the Gaussians (cache friendly)."""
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


def _k_composite(start, lst, mean2d, conic, opacity, color, depth, normal, bbox, x0, y0, x1,
                 y1, tile, ntx, out_c, out_a, out_d, out_n):
    ntiles = start.shape[0] - 1
    for ti in prange(ntiles):
        if start[ti] == start[ti + 1]:
            continue
        tx0 = x0 + (ti % ntx) * tile
        ty0 = y0 + (ti // ntx) * tile
        tx1 = min(tx0 + tile, x1)
        ty1 = min(ty0 + tile, y1)
        tw = tx1 - tx0
        npix = tw * (ty1 - ty0)
        T = np.ones(npix)
        done = np.zeros(npix, np.bool_)
        acc = np.zeros((npix, 8))
        ndone = 0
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
                    al = min(0.99, op * math.exp(power))
                    if al < 1.0 / 255.0:
                        continue
                    test_t = T[j] * (1.0 - al)
                    if test_t < 1e-4:
                        done[j] = True
                        ndone += 1
                        continue
                    w = al * T[j]
                    acc[j, 3] += w
                    acc[j, 4] += w * depth[g]
                    for ch in range(3):
                        acc[j, ch] += w * color[g, ch]
                        acc[j, 5 + ch] += w * normal[g, ch]
                    T[j] = test_t
            if ndone == npix:
                break
        for py in range(ty0, ty1):
            for px in range(tx0, tx1):
                j = (py - ty0) * tw + (px - tx0)
                oy, ox = py - y0, px - x0
                out_a[oy, ox] = acc[j, 3]
                out_d[oy, ox] = acc[j, 4]
                for ch in range(3):
                    out_c[oy, ox, ch] = acc[j, ch]
                    out_n[oy, ox, ch] = acc[j, 5 + ch]


_KERNELS: SimpleNamespace | None = None
_LAYER: str | None = None        # numba threading layer, known after the first parallel call
_PAR_LOCK = threading.Lock()     # the workqueue layer must not run two parallel kernels at once


def numba_status() -> tuple[bool, str]:
    """(available, reason): whether the numba backend can be used here."""
    try:
        import numba
    except Exception as exc:  # ImportError, or a broken install
        return False, f"numba not importable ({type(exc).__name__}: {exc})"
    return True, f"numba {numba.__version__}"


def _kernels() -> SimpleNamespace:
    """Compile (or load from the on-disk cache) the numba kernels, once per process."""
    global _KERNELS, prange
    if _KERNELS is None:
        import numba

        prange = numba.prange
        par = dict(cache=True, parallel=True, fastmath=False, nogil=True)
        _KERNELS = SimpleNamespace(project=numba.njit(**par)(_k_project),
                                   bin=numba.njit(cache=True, nogil=True)(_k_bin),
                                   composite=numba.njit(**par)(_k_composite))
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
    kern = _kernels()
    n = means.shape[0]
    f32 = lambda a: np.ascontiguousarray(a, dtype=np.float32)  # noqa: E731
    p = SimpleNamespace(mean2d=np.zeros((n, 2)), conic=np.zeros((n, 3)), depth=np.zeros(n),
                        color=np.zeros((n, 3)), normal=np.zeros((n, 3)), opacity=np.zeros(n),
                        bbox=np.empty((n, 4), np.int64))
    _run_parallel(kern.project, f32(means), f32(log_scales), f32(quats), f32(opacity_logit),
                  f32(sh), cam.packed(), p.mean2d, p.conic, p.depth, p.color, p.normal,
                  p.opacity, p.bbox)
    return p


def _render_numba(means, log_scales, quats, opacity_logit, sh, cam, box, tile) -> Frame:
    p = _project_numba(means, log_scales, quats, opacity_logit, sh, cam)
    box = _box_from_bbox(p.bbox, cam, 1) if box == "auto" else box
    if box is None:
        return _empty_frame_np()
    x0, y0, x1, y1 = box
    b = p.bbox
    ntx, nty = -(-(x1 - x0) // tile), -(-(y1 - y0) // tile)
    kern = _kernels()
    start, lst = kern.bin(b, x0, y0, x1, y1, tile, ntx, nty)
    h, w = y1 - y0, x1 - x0
    out = (np.zeros((h, w, 3), np.float32), np.zeros((h, w), np.float32),
           np.zeros((h, w), np.float32), np.zeros((h, w, 3), np.float32))
    _run_parallel(kern.composite, start, lst, p.mean2d, p.conic, p.opacity, p.color, p.depth,
                  p.normal, b, x0, y0, x1, y1, tile, ntx, *out)
    return Frame(box, *out)


# --------------------------------------------------------------------------- torch path

def _sh_basis_torch(d, degree: int):
    """f[N,3] unit directions -> f[N,(degree+1)^2], INRIA order and signs (as sh_basis)."""
    import torch

    x, y, z = d.unbind(-1)
    cols = [torch.full_like(x, _C0)]
    if degree > 0:
        cols += [-_C1 * y, _C1 * z, -_C1 * x]
    if degree > 1:
        xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
        cols += [_C20 * xy, _C21 * yz, _C22 * (2 * zz - xx - yy), _C23 * xz, _C24 * (xx - yy)]
    if degree > 2:
        cols += [_C30 * y * (3 * xx - yy), _C31 * xy * z, _C32 * y * (4 * zz - xx - yy),
                 _C33 * z * (2 * zz - 3 * xx - 3 * yy), _C34 * x * (4 * zz - xx - yy),
                 _C35 * z * (xx - yy), _C36 * x * (xx - 3 * yy)]
    return torch.stack(cols, dim=-1)


def _project_torch(means, log_scales, quats, opacity_logit, sh, cam: _Camera):
    """Differentiable projection in float64. Returns (features f64[N,13]: u v conic(3) opacity
    colour(3) z normal(3), bbox i64[N,4] numpy, depth f64[N] numpy), bbox/depth detached."""
    import torch

    f64, dev = torch.float64, means.device
    R = torch.as_tensor(cam.R, dtype=f64, device=dev)
    pc = (means.to(f64) * cam.scale) @ R.T + torch.as_tensor(cam.t, dtype=f64, device=dev)
    x, y, z = pc.unbind(-1)
    ok = (z >= cam.near) & (z <= cam.far)
    zs = torch.where(ok, z, torch.ones_like(z))
    q = quats.to(f64)
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-30)
    w, qx, qy, qz = q.unbind(-1)
    Rq = torch.stack([1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - w * qz), 2 * (qx * qz + w * qy),
                      2 * (qx * qy + w * qz), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - w * qx),
                      2 * (qx * qz - w * qy), 2 * (qy * qz + w * qx), 1 - 2 * (qx * qx + qy * qy)],
                     dim=-1).reshape(-1, 3, 3)
    Rc = R @ Rq                                                       # [N,3,3] local -> camera
    M = Rc * (torch.exp(log_scales.to(f64)) * cam.scale)[:, None, :]  # columns scaled
    lxp, lxn, lyp, lyn = cam.limits()
    tx = zs * torch.clamp(x / zs, -lxn, lxp)
    ty = zs * torch.clamp(y / zs, -lyn, lyp)
    T0 = (cam.fx / zs)[:, None] * M[:, 0] - (cam.fx * tx / zs ** 2)[:, None] * M[:, 2]
    T1 = (cam.fy / zs)[:, None] * M[:, 1] - (cam.fy * ty / zs ** 2)[:, None] * M[:, 2]
    a = (T0 * T0).sum(-1) + DILATION
    b = (T0 * T1).sum(-1)
    c = (T1 * T1).sum(-1) + DILATION
    det = a * c - b * b
    dets = torch.where(det > 0, det, torch.ones_like(det))
    u = cam.fx * x / zs + cam.cx
    v = cam.fy * y / zs + cam.cy
    op = torch.sigmoid(opacity_logit.to(f64))
    dirs = (pc @ R) / pc.norm(dim=-1, keepdim=True).clamp_min(1e-30)  # R^T mean_cam / |.|
    basis = _sh_basis_torch(dirs, math.isqrt(int(sh.shape[1])) - 1)
    col = (torch.einsum("nk,nkc->nc", basis, sh.to(f64)) + 0.5).clamp_min(0.0)
    kmin = torch.argmin(log_scales.detach(), dim=1)
    nrm = torch.gather(Rc, 2, kmin[:, None, None].expand(-1, 3, 1)).squeeze(-1)
    nrm = torch.where(((nrm * pc).sum(-1) > 0)[:, None], -nrm, nrm)
    feat = torch.cat([torch.stack([u, v, c / dets, -b / dets, a / dets, op], -1), col,
                      z[:, None], nrm], dim=-1)
    with torch.no_grad():
        a_, c_, u_, v_, op_ = (t.detach().cpu().numpy() for t in (a, c, u, v, op))
        keep = (ok & (det > 0) & (op >= ALPHA_MIN)).cpu().numpy()
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            ext = 2.0 * np.log(255.0 * np.where(keep, op_, 1.0))
            rx = np.sqrt(ext * np.where(keep, a_, 0.0)) + EXTENT_MARGIN
            ry = np.sqrt(ext * np.where(keep, c_, 0.0)) + EXTENT_MARGIN
            bx0 = np.maximum(np.ceil(u_ - rx), 0.0)
            bx1 = np.minimum(np.floor(u_ + rx), cam.width - 1)
            by0 = np.maximum(np.ceil(v_ - ry), 0.0)
            by1 = np.minimum(np.floor(v_ + ry), cam.height - 1)
        keep &= np.isfinite(u_) & np.isfinite(v_) & (bx0 <= bx1) & (by0 <= by1)
        bbox = np.zeros((len(keep), 4), np.int64)
        bbox[:, 1] = bbox[:, 3] = -1
        bbox[keep] = np.stack([bx0, bx1, by0, by1], 1)[keep].astype(np.int64)
    return feat, bbox, z.detach().cpu().numpy()


def _tiles_forward(feat, idx, pix, lc: int):
    """Composite a batch of tiles. feat [G+1,14] (u v ca cb cc op | r g b 1 z nx ny nz, box-local
    px; last row a dummy with opacity 0), idx i64[B,L] (depth order, dummy-padded), pix [B,P,2]
    box-local pixel centres. Processes L in chunks of lc, carrying the running product of
    (1 - alpha); returns [B,P,8] = sum w * (r g b 1 z nx ny nz)."""
    import torch

    B, L = idx.shape
    P = pix.shape[1]
    px, py = pix[..., 0:1], pix[..., 1:2]                            # [B,P,1]
    carry = torch.ones(B, P, 1, dtype=feat.dtype, device=feat.device)
    out = torch.zeros(B, P, 8, dtype=feat.dtype, device=feat.device)
    for s in range(0, L, lc):
        f = feat[idx[:, s:s + lc]]                                   # [B,l,14]
        g = f[:, None, :, :6]
        dx = px - g[..., 0]                                          # [B,P,l]
        dy = py - g[..., 1]
        # power = -0.5 (ca dx^2 + cc dy^2) - cb dx dy, as dx (-0.5 ca dx - cb dy) - 0.5 cc dy^2
        power = torch.addcmul(dx * torch.addcmul(-0.5 * g[..., 2] * dx, g[..., 3], dy, value=-1.0),
                              -0.5 * g[..., 4] * dy, dy)
        alpha = torch.clamp(g[..., 5] * torch.exp(power), max=ALPHA_MAX)
        alpha = torch.where((power <= 0) & (alpha >= ALPHA_MIN), alpha, torch.zeros_like(alpha))
        # running transmittance including each Gaussian; monotone, so "< T_MIN" marks the
        # stopping Gaussian and everything after it in this pixel
        prod = carry * torch.cumprod(1.0 - alpha, dim=-1)
        excl = torch.cat([carry, prod[..., :-1]], dim=-1)
        w = torch.where(prod >= T_MIN, alpha * excl, torch.zeros_like(alpha))
        out = out + torch.bmm(w, f[..., 6:14])
        carry = prod[..., -1:]
        if bool((carry < T_MIN).all()):
            break
    return out


def _composite_torch(feat, bbox, depth, box, tile: int, budget: int, dt):
    """Tile binning + batched compositing in dtype dt -> [h, w, 8] (box-local). feat f64[N,13]
    from _project_torch (absolute pixel means; shifted to the box origin here, in float64)."""
    import torch
    from torch.utils.checkpoint import checkpoint

    dev = feat.device
    x0, y0, x1, y1 = box
    h, w = y1 - y0, x1 - x0
    ntx, nty = -(-w // tile), -(-h // tile)
    ntiles, P = ntx * nty, tile * tile
    b = bbox
    gidx = _depth_order(b, depth, box)
    out = torch.zeros(ntiles, P, 8, dtype=dt, device=dev)
    if len(gidx):
        gb = b[gidx]
        tx0 = (np.maximum(gb[:, 0], x0) - x0) // tile
        tx1 = (np.minimum(gb[:, 1], x1 - 1) - x0) // tile
        ty0 = (np.maximum(gb[:, 2], y0) - y0) // tile
        ty1 = (np.minimum(gb[:, 3], y1 - 1) - y0) // tile
        nx = tx1 - tx0 + 1
        cnt = nx * (ty1 - ty0 + 1)
        rank = np.repeat(np.arange(len(gidx)), cnt)                  # pair -> depth rank
        off = np.arange(len(rank)) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        tid = (ty0[rank] + off // nx[rank]) * ntx + tx0[rank] + off % nx[rank]
        perm = np.argsort(tid * len(gidx) + rank, kind="stable")     # by tile, then depth
        pair_g = gidx[rank[perm]]
        counts = np.bincount(tid, minlength=ntiles)
        starts = np.cumsum(counts) - counts
        # features with box-local means and a dummy last row (opacity 0)
        shift = torch.tensor([x0, y0], dtype=feat.dtype, device=dev)
        dummy = torch.zeros(1, 14, dtype=feat.dtype, device=dev)
        dummy[0, 2] = dummy[0, 4] = 1.0
        ft = torch.cat([torch.cat([feat[:, :2] - shift, feat[:, 2:9], torch.ones_like(feat[:, :1]),
                                   feat[:, 9:13]], 1), dummy], 0).to(dt)
        pair_t = torch.as_tensor(pair_g, device=dev)
        dummy_id = ft.shape[0] - 1
        ar = torch.arange(P, device=dev)
        tile_ids = np.flatnonzero(counts)
        tile_ids = tile_ids[np.argsort(-counts[tile_ids], kind="stable")]
        results, done_ids = [], []
        i = 0
        grad = torch.is_grad_enabled() and ft.requires_grad
        while i < len(tile_ids):
            lb = int(counts[tile_ids[i]])
            lc = max(1, min(lb, budget // P))
            bmax = max(1, budget // (P * lc))
            j = i + 1
            while j < len(tile_ids) and j - i < bmax and 2 * counts[tile_ids[j]] >= lb:
                j += 1
            tb = tile_ids[i:j]
            tb_t = torch.as_tensor(tb, device=dev)
            pos = torch.as_tensor(starts[tb], device=dev)[:, None] + torch.arange(lb, device=dev)
            cnt_t = torch.as_tensor(counts[tb], device=dev)
            inside = torch.arange(lb, device=dev)[None, :] < cnt_t[:, None]
            idx = torch.where(inside, pair_t[pos.clamp(max=len(pair_g) - 1)],
                              torch.full_like(pos, dummy_id))
            pix = torch.stack([(tb_t % ntx)[:, None] * tile + ar % tile,
                               (tb_t // ntx)[:, None] * tile + ar // tile], -1).to(dt)
            if grad:
                res = checkpoint(_tiles_forward, ft, idx, pix, lc, use_reentrant=False)
            else:
                res = _tiles_forward(ft, idx, pix, lc)
            results.append(res)
            done_ids.append(tb_t)
            i = j
        out = out.index_copy(0, torch.cat(done_ids), torch.cat(results))
    img = out.reshape(nty, ntx, tile, tile, 8).permute(0, 2, 1, 3, 4)
    img = img.reshape(nty * tile, ntx * tile, 8)
    return img[:h, :w]


def render_torch(means, log_scales, quats, opacity_logit, sh, *, viewmat, K, width, height,
                 scale=1.0, box="auto", near=0.01, far=100.0, tile=16, device=None,
                 budget=1 << 22) -> Frame:
    """Differentiable tile-based render; tensors (or arrays) in, a Frame of tensors out.

    means f[N,3] m object frame, log_scales f[N,3], quats f[N,4] wxyz, opacity_logit f[N],
    sh f[N,K,3]. Compositing runs in the floating dtype of ``means`` (float32 unless given
    float64), projection in float64; autograd flows to all five inputs. ``device``: where to run
    (default: the device of ``means``). box: as ``render``. ``budget``: elements per
    [tiles, pixels, Gaussians] chunk (bounds memory; under autograd each tile batch is
    checkpointed and recomputed in the backward pass, so memory stays bounded for N ~ 200k).
    Every pixel of a tile is tested against the tile's whole list, so on CPU with small splats
    ``tile=4`` is ~3-4x faster than the default 16 (same result up to float32 rounding).
    """
    cam = _camera(viewmat, K, width, height, scale, near, far)
    return _render_torch(means, log_scales, quats, opacity_logit, sh, cam, box,
                         _positive_int(tile, "tile"), device, int(budget))


def _render_torch(means, log_scales, quats, opacity_logit, sh, cam, box, tile, device, budget):
    import torch

    ts = []
    for a in (means, log_scales, quats, opacity_logit, sh):
        a = a if isinstance(a, torch.Tensor) else torch.as_tensor(np.asarray(a))
        ts.append(a.to(device) if device is not None else a)
    means, log_scales, quats, opacity_logit, sh = ts
    n = _check_arrays(means, log_scales, quats, opacity_logit, sh)
    dt = means.dtype if means.dtype in (torch.float32, torch.float64) else torch.float32
    dev = means.device
    auto = isinstance(box, str)
    if auto and box != "auto":
        raise RenderError(f"box must be 'auto', None or (x0, y0, x1, y1) ints, got {box!r}")
    if not auto:
        box = (0, 0, cam.width, cam.height) if box is None else _explicit_box(box, cam)
    if n:
        feat, bbox, depth = _project_torch(means, log_scales, quats, opacity_logit, sh, cam)
    else:
        feat = torch.zeros(0, 13, dtype=torch.float64, device=dev)
        bbox, depth = np.zeros((0, 4), np.int64), np.zeros(0)
    if auto:
        box = _box_from_bbox(bbox, cam, 1)
        if box is None:
            z = lambda *s: torch.zeros(*s, dtype=dt, device=dev)  # noqa: E731
            return Frame(None, z(0, 0, 3), z(0, 0), z(0, 0), z(0, 0, 3))
    img = _composite_torch(feat, bbox, depth, box, tile, budget, dt)
    return Frame(box, img[..., 0:3], img[..., 3], img[..., 4], img[..., 5:8])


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
