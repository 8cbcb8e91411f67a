"""The `decompose` stage, first step of realism enhancement (paper Sec. 3.2.1): decompose ->
normals -> regions -> relight -> shadow -> srgb (`flow run --until enhance` is `--until srgb`).

linear I = A x S + R: `retinex` (the default, no weights) takes an edge-aware multi-scale
shading of log luminance times the illuminant colour (shades of grey); albedo is capped at 1
and the rest is the residual R. `intrinsic` is the plug-in point for a learned model (no
adapter yet). Colour conventions: stages/common/colour.py (the paper's gamma 2.2).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from pydantic import Field

from dag import StageConfig, stage

if TYPE_CHECKING:
    import numpy as np


def illuminant(img_lin: np.ndarray, p: float = 6.0, weight=None) -> np.ndarray:
    """f32[3] illuminant colour (luminance 1) by shades of grey (Minkowski p-norm per channel)."""
    import numpy as np

    from stages.common.colour import LUMA

    x = img_lin.reshape(-1, 3).astype(np.float64)
    w = None if weight is None else np.asarray(weight, np.float64).reshape(-1)
    e = (np.average(x ** p, axis=0, weights=w) + 1e-12) ** (1.0 / p)
    return (e / max(float(e @ LUMA), 1e-9)).astype(np.float32)


# ----------------------------------------------------------------------------- decomposition
def decompose(img_lin: np.ndarray, *, radii=(4, 16, 48), eps: float = 0.02,
              albedo_max: float = 1.0, floor: float = 1e-4, illum=None):
    """(albedo, shading, residual) f32[H,W,3] with img_lin = albedo * shading + residual exactly.

    Shading: the log-luminance smoothed by guided filters at several radii (radii >= 12 px at
    half resolution; edge-aware, so a
    shadow edge or the arm's silhouette stays in the shading while texture goes to the albedo),
    averaged in the log domain, times the frame's illuminant colour. Albedo: the
    chromaticity-preserving quotient img / shading, capped at `albedo_max` (a diffuse surface
    reflects at most what it receives). Residual: what the diffuse model can't explain (the
    part above the cap: highlights), >= 0. Exact recombination: residual is defined as
    img - albedo * shading, computed in float32. illum: f[3] the illuminant colour (default:
    shades of grey over img; give the whole frame's when img is a crop of it).
    """
    import cv2
    import numpy as np

    from stages.common.colour import LUMA

    img = img_lin.astype(np.float32)
    lum = np.maximum(img @ LUMA, floor).astype(np.float32)
    log_l = np.log(lum)
    acc = np.zeros_like(log_l)
    H, W = log_l.shape
    half = None
    for r in radii:
        if r >= 12 and min(H, W) >= 64:  # wide radii: at half resolution (smooth result anyway)
            if half is None:
                half = cv2.resize(log_l, (W // 2, H // 2), interpolation=cv2.INTER_AREA)
            sm = cv2.ximgproc.guidedFilter(half, half, max(1, int(r) // 2), float(eps))
            acc += cv2.resize(sm, (W, H), interpolation=cv2.INTER_LINEAR)
        else:
            acc += cv2.ximgproc.guidedFilter(log_l, log_l, int(r), float(eps))
    grey = np.exp(acc / len(radii)).astype(np.float32)
    e = illuminant(img) if illum is None else np.asarray(illum, np.float32)
    shading = grey[..., None] * e[None, None, :]
    albedo = np.clip(img / np.maximum(shading, floor), 0.0, albedo_max).astype(np.float32)
    residual = (img - albedo * shading).astype(np.float32)
    return albedo, shading.astype(np.float32), residual


# ----------------------------------------------------------------------------- decompose
class RetinexCfg(StageConfig):
    radii: list[int] = Field([4, 16, 48], min_length=1, description="guided-filter radii, px")
    eps: float = Field(0.02, gt=0, description="guided-filter edge threshold (log luminance^2)")
    albedo_max: float = Field(1.0, gt=0, description="albedo cap; the excess is residual")
    margin: int = Field(96, ge=0, description="px of context around the region enhancement "
                                              "changes (M and M_surr); outside it the maps are "
                                              "0 (at least relight's and the widest guided "
                                              "filter's 48 px)")


INTRINSICS = {"albedo": "f16[T,H,W,3] linear reflectance",
              "shading": "f16[T,H,W,3] linear RGB shading",
              "residual": "f16[T,H,W,3] linear non-Lambertian residual"}


@stage("decompose", impl="retinex", config=RetinexCfg, outputs=INTRINSICS, kind="per_frame",
       window=0,
       inputs={"preview": "preview", "regions": "regions"}, dims_from="preview", default=True,
       version=2)
def decompose_retinex(preview, regions, *, cfg: RetinexCfg, t: slice) -> dict:
    """I_lin = A * S + R: edge-aware multi-scale shading of log luminance (no weights), in the
    box around the bracelet's region (0 outside); the illuminant from the whole frame."""
    import cv2
    import numpy as np

    from stages.common.colour import to_linear
    from stages.common.frames import _f16, work_box

    F = np.asarray(preview["frames"][t])
    BG = np.asarray(regions["background"][t]).astype(bool)
    out = {k: np.zeros(F.shape, np.float16) for k in INTRINSICS}
    for i, f in enumerate(F):
        c = work_box(BG[i], cfg.margin)
        if c is None:
            continue
        H, W = f.shape[:2]
        small = cv2.resize(f, (max(1, W // 4), max(1, H // 4)), interpolation=cv2.INTER_AREA)
        a, s, r = decompose(to_linear(f[c]), radii=tuple(cfg.radii), eps=cfg.eps,
                            albedo_max=cfg.albedo_max, illum=illuminant(to_linear(small)))
        for k, v in (("albedo", a), ("shading", s), ("residual", r)):
            out[k][i][c] = _f16(v)
    return out


def _intrinsic_missing() -> str | None:
    import importlib.util

    if importlib.util.find_spec("intrinsic") is None:
        return ("Careaga & Aksoy's `intrinsic` package is not installed "
                "(pip install git+https://github.com/compphoto/Intrinsic, weights in a local folder)")
    return None


class IntrinsicCfg(StageConfig):
    weights: str = Field(..., description="local folder or file with the model weights")
    device: str = "cpu"


@stage("decompose", impl="intrinsic", config=IntrinsicCfg, outputs=INTRINSICS, kind="per_frame",
       window=0,
       inputs={"preview": "preview"}, dims_from="preview",
       external=lambda c: {"weights": c.weights}, nokey=("device",),
       available=_intrinsic_missing, version=1)
def decompose_intrinsic(preview, *, cfg: IntrinsicCfg, t: slice) -> dict:
    """Careaga & Aksoy's learned intrinsic decomposition (needs the package and local weights)."""
    raise ValueError("decompose.intrinsic: the adapter for the `intrinsic` package is not "
                     "written yet; use decompose.impl=retinex")
