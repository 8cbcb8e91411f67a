"""The torch path of the renderer: differentiable, tile-based, vectorised over padded per-tile
lists (torch is imported inside the functions, on first use).

* ``render_torch(...)``: tensors (or arrays) in, a ``Frame`` of tensors out, on the tensors'
  device (or ``device``); autograd flows to means, log_scales, quats, opacity_logit and sh.
* ``_project_torch``: projection in float64 -> features f64[N,13] (u v px, conic a b c, opacity,
  colour r g b, camera z m, normal camera frame), plus the detached inclusive pixel boxes
  i64[N,4] (x0, x1, y0, y1) and depths f64[N] (numpy) used for binning.
* ``_composite_torch`` / ``_tiles_forward``: tile binning in numpy, then batches of tiles
  composited in the dtype of ``means`` with the rules of the numba kernel (skip power > 0 and
  alpha < ALPHA_MIN, clamp to ALPHA_MAX, stop below T_MIN) written as cumulative products;
  under autograd each batch is checkpointed. Output [h,w,8] box-local: premultiplied r g b,
  alpha, depth, normal.
"""

from __future__ import annotations

import math

import numpy as np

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
    T_MIN,
    Frame,
    RenderError,
)
from stages.splat.raster._validate import (
    _box_from_bbox,
    _Camera,
    _camera,
    _check_arrays,
    _explicit_box,
    _positive_int,
)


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
            ext = 2.0 * np.log(_INV_ALPHA_MIN * np.where(keep, op_, 1.0))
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


def _depth_order(bbox: np.ndarray, depth: np.ndarray, box) -> np.ndarray:
    """Indices of the Gaussians whose pixel box meets ``box``, in a stable sort by depth."""
    x0, y0, x1, y1 = box
    b = bbox
    vis = ((b[:, 0] <= b[:, 1]) & (b[:, 1] >= x0) & (b[:, 0] < x1) & (b[:, 3] >= y0)
           & (b[:, 2] < y1) & (b[:, 2] <= b[:, 3]))
    idx = np.flatnonzero(vis)
    return idx[np.argsort(depth[idx], kind="stable")]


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

