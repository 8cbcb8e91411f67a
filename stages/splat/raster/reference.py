"""Dense reference 3DGS renderer, for tests only: every Gaussian against every pixel, float64
torch, autograd-differentiable, the compositing rules applied literally one Gaussian at a time.

It shares no code with the renderer (this package's ``__init__``, ``_validate``, ``_kernels``,
``_torch``) nor with ``gaussians.sh_basis``: its own camera maths, quaternion formula, SH basis
(constants derived from their closed forms) and compositing loop.
Conventions are the ones written in ``__init__.py``'s docstring (OpenCV camera, integer pixel
centres, INRIA EWA with the principal-point-aware frustum clamp and 0.3 px dilation,
front-to-back in a stable depth order, alpha clamp 0.99, skip below 1/255, stop below T=1e-4,
outputs premultiplied). There is no extent culling at all: the 1/255 test alone decides.

Cost is O(N * pixels) with a Python loop over the N Gaussians: keep problems small (a few
thousand Gaussians, a few thousand pixels).
"""

from __future__ import annotations

import math

import numpy as np
import torch

F64 = torch.float64


def _t(x) -> torch.Tensor:
    """Anything array-like -> float64 tensor (keeps autograd for tensors)."""
    if isinstance(x, torch.Tensor):
        return x.to(F64)
    return torch.as_tensor(np.asarray(x, dtype=np.float64))


def _rotation_from_quat(q: torch.Tensor) -> torch.Tensor:
    """wxyz [N,4] (any norm) -> [N,3,3] via R = (w^2 - |v|^2) I + 2 v v^T + 2 w [v]_x."""
    q = q / torch.linalg.vector_norm(q, dim=1, keepdim=True)
    w, v = q[:, 0], q[:, 1:]
    eye = torch.eye(3, dtype=F64).expand(len(q), 3, 3)
    cross = torch.zeros(len(q), 3, 3, dtype=F64)
    cross = cross + torch.stack([
        torch.stack([0 * w, -v[:, 2], v[:, 1]], -1),
        torch.stack([v[:, 2], 0 * w, -v[:, 0]], -1),
        torch.stack([-v[:, 1], v[:, 0], 0 * w], -1)], 1)
    return ((w * w - (v * v).sum(1))[:, None, None] * eye + 2 * v[:, :, None] * v[:, None, :]
            + 2 * w[:, None, None] * cross)


def _real_sh(d: torch.Tensor, degree: int) -> torch.Tensor:
    """[N,3] unit -> [N,(degree+1)^2]: real spherical harmonics with the sign convention of
    INRIA's eval_sh (Condon-Shortley phase on odd m), constants from their closed forms."""
    x, y, z = d[:, 0], d[:, 1], d[:, 2]
    rp = math.sqrt(math.pi)
    out = [torch.full_like(x, 1 / (2 * rp))]
    if degree >= 1:
        k = math.sqrt(3) / (2 * rp)
        out += [-k * y, k * z, -k * x]
    if degree >= 2:
        k, k0, k2 = math.sqrt(15) / (2 * rp), math.sqrt(5) / (4 * rp), math.sqrt(15) / (4 * rp)
        out += [k * x * y, -k * y * z, k0 * (3 * z * z - 1), -k * x * z, k2 * (x * x - y * y)]
    if degree >= 3:
        k3 = math.sqrt(35 / (32 * math.pi))
        k2 = math.sqrt(105 / (4 * math.pi))
        k1 = math.sqrt(21 / (32 * math.pi))
        k0 = math.sqrt(7 / (16 * math.pi))
        k2b = math.sqrt(105 / (16 * math.pi))
        out += [-k3 * y * (3 * x * x - y * y), k2 * x * y * z, -k1 * y * (5 * z * z - 1),
                k0 * z * (5 * z * z - 3), -k1 * x * (5 * z * z - 1), k2b * z * (x * x - y * y),
                -k3 * x * (x * x - 3 * y * y)]
    return torch.stack(out, 1)


def project_reference(means, log_scales, quats, opacity_logit, sh, *, viewmat, K, width,
                      height, scale=1.0, near=0.01, far=100.0) -> dict[str, torch.Tensor]:
    """Per-Gaussian screen quantities, float64: mean2d [N,2] px, cov2d [N,2,2] px^2,
    z [N] m, opacity [N], color [N,3], normal [N,3] camera frame, alive [N] bool."""
    V, Km = _t(viewmat), _t(K)
    Rv, tv = V[:3, :3], V[:3, 3]
    fx, fy, cx, cy = Km[0, 0], Km[1, 1], Km[0, 2], Km[1, 2]
    m = _t(means) * scale
    p = torch.einsum("ij,nj->ni", Rv, m) + tv                         # camera frame
    z = p[:, 2]
    alive = (z >= near) & (z <= far)
    zz = torch.where(alive, z, torch.ones_like(z))
    rot = _rotation_from_quat(_t(quats))
    s2 = torch.diag_embed(torch.exp(2 * _t(log_scales)) * scale ** 2)
    cov3 = rot @ s2 @ rot.transpose(1, 2)                              # object frame
    covc = Rv @ cov3 @ Rv.T                                            # camera frame
    tanx, tany = 0.5 * width / fx, 0.5 * height / fy
    xz = torch.minimum(torch.maximum(p[:, 0] / zz, -(cx / fx + 0.3 * tanx)),
                       (width - cx) / fx + 0.3 * tanx)
    yz = torch.minimum(torch.maximum(p[:, 1] / zz, -(cy / fy + 0.3 * tany)),
                       (height - cy) / fy + 0.3 * tany)
    zero = torch.zeros_like(zz)
    J = torch.stack([torch.stack([fx / zz, zero, -fx * xz / zz], -1),
                     torch.stack([zero, fy / zz, -fy * yz / zz], -1)], 1)    # [N,2,3]
    cov2 = J @ covc @ J.transpose(1, 2) + 0.3 * torch.eye(2, dtype=F64)
    alive = alive & (torch.linalg.det(cov2) > 0)
    mean2d = torch.stack([fx * p[:, 0] / zz + cx, fy * p[:, 1] / zz + cy], -1)
    # colour from SH along the object-frame view direction (camera centre -> Gaussian)
    cam_centre = -Rv.T @ tv                                            # scaled object frame
    d = m - cam_centre
    d = d / torch.linalg.vector_norm(d, dim=1, keepdim=True)
    shc = _t(sh)
    deg = int(round(math.sqrt(shc.shape[1]))) - 1
    color = torch.relu(0.5 + (_real_sh(d, deg)[:, :, None] * shc).sum(1))
    # normal: local axis of the smallest scale, in the camera frame, facing the camera
    k = torch.argmin(_t(log_scales).detach(), dim=1)
    n_obj = rot[torch.arange(len(k)), :, k]
    n = n_obj @ Rv.T
    n = torch.where(((n * p).sum(1, keepdim=True) > 0), -n, n)
    return {"mean2d": mean2d, "cov2d": cov2, "z": z, "opacity": torch.sigmoid(_t(opacity_logit)),
            "color": color, "normal": n, "alive": alive}


def render_reference(means, log_scales, quats, opacity_logit, sh, *, viewmat, K, width, height,
                     scale=1.0, box=None, near=0.01, far=100.0) -> dict[str, torch.Tensor]:
    """Dense render of the half-open pixel box (x0, y0, x1, y1) (None: whole frame).
    Returns float64 tensors color [h,w,3], alpha [h,w], depth [h,w], normal [h,w,3],
    premultiplied, differentiable w.r.t. every floating input tensor."""
    pr = project_reference(means, log_scales, quats, opacity_logit, sh, viewmat=viewmat, K=K,
                           width=width, height=height, scale=scale, near=near, far=far)
    x0, y0, x1, y1 = (0, 0, width, height) if box is None else box
    vs, us = torch.meshgrid(torch.arange(y0, y1, dtype=F64), torch.arange(x0, x1, dtype=F64),
                            indexing="ij")
    pix = torch.stack([us.reshape(-1), vs.reshape(-1)], 1)          # pixel centres = integers
    npix = len(pix)
    conic = torch.linalg.inv(pr["cov2d"])
    T = torch.ones(npix, dtype=F64)
    stopped = torch.zeros(npix, dtype=torch.bool)
    acc_c = torch.zeros(npix, 3, dtype=F64)
    acc_a = torch.zeros(npix, dtype=F64)
    acc_d = torch.zeros(npix, dtype=F64)
    acc_n = torch.zeros(npix, 3, dtype=F64)
    zs = pr["z"].detach().cpu().numpy()
    order = np.argsort(zs, kind="stable")
    alive = pr["alive"].cpu().numpy()
    for i in order:
        if not alive[i]:
            continue
        d = pix - pr["mean2d"][i]
        power = -0.5 * torch.einsum("pi,ij,pj->p", d, conic[i], d)
        a = torch.clamp(pr["opacity"][i] * torch.exp(torch.clamp(power, max=0.0)), max=0.99)
        use = (~stopped) & (power <= 0) & (a >= 1 / 255)
        test_T = T * (1 - a)
        stop = use & (test_T < 1e-4)
        stopped = stopped | stop
        use = use & ~stop
        w = torch.where(use, a * T, torch.zeros_like(a))
        T = torch.where(use, test_T, T)
        acc_c = acc_c + w[:, None] * pr["color"][i]
        acc_a = acc_a + w
        acc_d = acc_d + w * pr["z"][i]
        acc_n = acc_n + w[:, None] * pr["normal"][i]
        if bool(stopped.all()):
            break
    h, w_ = y1 - y0, x1 - x0
    return {"color": acc_c.reshape(h, w_, 3), "alpha": acc_a.reshape(h, w_),
            "depth": acc_d.reshape(h, w_), "normal": acc_n.reshape(h, w_, 3)}
