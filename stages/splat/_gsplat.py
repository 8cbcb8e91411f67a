"""gsplat's CUDA rasteriser behind the same outputs as stages/splat/raster/__init__.py (premultiplied maps).

gsplat puts pixel (u, v)'s centre at (u + 0.5, v + 0.5); this project (OpenCV) puts it at
(u, v), so the principal point is shifted by +0.5 px before the call. Normals are rendered as
3 feature channels in a second pass (gsplat has no normal output of its own).
"""

from __future__ import annotations

import numpy as np


def _normals_cam(quats_wxyz: np.ndarray, log_scales: np.ndarray, R: np.ndarray,
                 means_cam: np.ndarray) -> np.ndarray:
    """f32[N,3] smallest-scale axis of each Gaussian in the camera frame, facing the camera."""
    from scipy.spatial.transform import Rotation

    q = quats_wxyz.astype(np.float64)
    rot = Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix()  # [N,3,3] local -> object
    axis = rot[np.arange(len(q)), :, np.argmin(log_scales, axis=1)]
    n = axis @ R.T
    flip = np.sum(n * means_cam, axis=1) > 0
    n[flip] *= -1
    return n.astype(np.float32)


def draw_gsplat(g, P, K, W: int, H: int, scale: float, *, near: float = 0.01,
                device: str = "cuda"):
    """A _raster.Frame (premultiplied, cropped to the covered box) through gsplat."""
    import torch
    from gsplat import rasterization

    R, t = P[:3, :3], P[:3, 3]
    means = g.means.astype(np.float64) * scale
    normals = _normals_cam(g.quats, g.log_scales, R, means @ R.T + t)
    Kg = np.array(K, dtype=np.float64)
    Kg[0, 2] += 0.5
    Kg[1, 2] += 0.5

    def T(a):
        return torch.as_tensor(np.asarray(a, dtype=np.float32), device=device)

    common = dict(means=T(means), quats=T(g.quats), scales=T(np.exp(g.log_scales) * scale),
                  opacities=T(1.0 / (1.0 + np.exp(-g.opacity_logit))), viewmats=T(P)[None],
                  Ks=T(Kg)[None], width=W, height=H, near_plane=near, eps2d=0.3)
    with torch.no_grad():
        rgbd, alpha, _ = rasterization(colors=T(g.sh), sh_degree=g.degree, render_mode="RGB+D",
                                       **common)
        nrm, _, _ = rasterization(colors=T(normals), sh_degree=None, render_mode="RGB", **common)
    from stages.splat.raster import Frame

    rgbd, a, nrm = rgbd[0].cpu().numpy(), alpha[0, ..., 0].cpu().numpy(), nrm[0].cpu().numpy()
    ys, xs = np.nonzero(a > 0)
    if len(xs) == 0:
        z = np.zeros((0, 0), np.float32)
        return Frame(None, np.zeros((0, 0, 3), np.float32), z, z, np.zeros((0, 0, 3), np.float32))
    x0, y0, x1, y1 = int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1
    c = (slice(y0, y1), slice(x0, x1))
    return Frame((x0, y0, x1, y1), rgbd[c][..., :3], a[c], rgbd[c][..., 3], nrm[c])
