"""The `normals` stage: unit camera-frame scene normals f16[T,H,W,3] from the depth stage's
z-depth (kornia), facing the camera, 0 where unknown (no depth, or across a depth edge)."""

from __future__ import annotations

from typing import TYPE_CHECKING

from pydantic import Field

from dag import StageConfig, stage

if TYPE_CHECKING:
    import numpy as np


def normals_from_depth(D: np.ndarray, K: np.ndarray, *, smooth: float = 1.0,
                       edge_ratio: float = 1.05, resolution: float = 0.5) -> np.ndarray:
    """f32[n,H,W,3] unit camera-frame normals facing the camera (0 = unknown) of z-depth maps
    f[n,H,W] (kornia.geometry.depth.depth_to_normals at `resolution`, after a Gaussian blur of
    `smooth` px; none across depth edges, where neighbouring depths differ by `edge_ratio`)."""
    import cv2
    import numpy as np
    import torch
    from kornia.geometry.depth import depth_to_normals

    from stages.common.camera import scale_intrinsics

    D = np.asarray(D, np.float32)
    bad = ~np.isfinite(D) | (D <= 0)
    D = np.where(bad, 0.0, D)
    k = np.ones((2 * int(np.ceil(2 * smooth)) + 3,) * 2, np.uint8)
    for i in range(len(D)):  # depth edges (e.g. the arm against the far plane): no normal
        hi, lo = cv2.dilate(D[i], k), cv2.erode(D[i], k)
        bad[i] |= hi > edge_ratio * np.maximum(lo, 1e-6)
    if smooth > 0:
        D = np.stack([cv2.GaussianBlur(d, (0, 0), smooth) for d in D])
    K = np.asarray(K, np.float64)
    n_, H, W = D.shape
    f = resolution
    h, w = max(2, int(round(H * f))), max(2, int(round(W * f)))
    Ds = np.stack([cv2.resize(d, (w, h), interpolation=cv2.INTER_NEAREST) for d in D])
    Ks = scale_intrinsics(K, (W, H), (w, h))    # K at the lower resolution (pixel centres)
    Kt = torch.as_tensor(Ks, dtype=torch.float32)[None].expand(n_, 3, 3)
    from stages.common.frames import one_torch_thread

    with torch.no_grad(), one_torch_thread():   # a work box: one thread is faster
        ns = depth_to_normals(torch.from_numpy(Ds)[:, None], Kt).permute(0, 2, 3, 1).numpy()
    n = np.stack([cv2.resize(x, (W, H), interpolation=cv2.INTER_LINEAR) for x in ns])
    n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-9)
    flip = n[..., 2] > 0                      # face the camera (z toward it is negative)
    n[flip] *= -1
    n[bad] = 0
    return n.astype(np.float32)


# ----------------------------------------------------------------------------- normals
class DepthNormalsCfg(StageConfig):
    smooth: float = Field(1.0, ge=0, description="Gaussian blur of the depth before, px")
    edge_ratio: float = Field(1.05, gt=1, description="a depth jump of this ratio is an edge")
    resolution: float = Field(0.5, gt=0.1, le=1, description="normals computed at this scale "
                                                            "and upsampled (they are smooth)")
    margin: int = Field(96, ge=0, description="px of context around the region enhancement "
                                              "changes (M and M_surr); 0 (unknown) outside")


@stage("normals", impl="depth", config=DepthNormalsCfg, kind="per_frame", window=0,
       outputs={"normals": "f16[T,H,W,3] unit camera-frame, facing the camera (0 = unknown)"},
       inputs={"depth": "depth", "camera": "camera", "regions": "regions"}, dims_from="camera",
       reads={"camera": ("K",)}, default=True, version=2)
def normals_depth(depth, camera, regions, *, cfg: DepthNormalsCfg, t: slice) -> dict:
    """Scene normals from the depth stage (kornia.geometry.depth.depth_to_normals), in the box
    around the bracelet's region (0 = unknown outside)."""
    import numpy as np

    from stages.common.frames import _f16, work_box

    D = np.asarray(depth["depth"][t], np.float32)
    BG = np.asarray(regions["background"][t]).astype(bool)
    K = np.asarray(camera["K"][:], np.float64)
    out = np.zeros(D.shape + (3,), np.float16)
    for i in range(len(D)):
        c = work_box(BG[i], cfg.margin)
        if c is None:
            continue
        Kc = K.copy()               # the crop's intrinsics: the principal point moves
        Kc[0, 2] -= c[1].start
        Kc[1, 2] -= c[0].start
        out[i][c] = _f16(normals_from_depth(D[i][c][None], Kc, smooth=cfg.smooth,
                                            edge_ratio=cfg.edge_ratio,
                                            resolution=cfg.resolution)[0])
    return {"normals": out}
