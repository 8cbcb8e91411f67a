"""The `srgb` stage (paper Sec. 3.2.1): I_refined = A x S_enhanced + R, back to sRGB u8, with
highlights following the new shading; M_bg keeps the input's bytes exactly. It is the last step
of enhancement, so `flow run --until enhance` stops here (the stage declares the alias)."""

from __future__ import annotations

import numpy as np
from pydantic import Field

from dag import StageConfig, stage
from stages.common.colour import to_srgb, to_u8


def recombine(albedo, shading, residual, frame_u8, background, *, gain=None) -> np.ndarray:
    """u8[H,W,3] sRGB frame: albedo * shading + gain * residual, back through gamma 1/2.2;
    background pixels (bool[H,W]) are the input's bytes exactly."""
    r = residual if gain is None else residual * gain[..., None]
    out = to_u8(to_srgb(albedo * shading + r))
    bg = background.astype(bool)
    out[bg] = frame_u8[bg]
    return out


SRGB_OUT = {"frames": "u8[T,H,W,3] sRGB, I_refined"}


# ----------------------------------------------------------------------------- srgb
class SrgbCfg(StageConfig):
    highlight_gain: tuple[float, float] = Field((0.5, 2.0), description="clip of the bracelet "
                                                                        "highlight scaling")


@stage("srgb", impl="physical", config=SrgbCfg, kind="per_frame", outputs=SRGB_OUT,
       inputs={"decompose": "decompose", "shadow": "shadow", "regions": "regions",
               "preview": "preview"},
       dims_from="preview", default=True,
       aliases=("enhance",), version=1)
def srgb_physical(decompose, shadow, regions, preview, *, cfg: SrgbCfg, t: slice) -> dict:
    """A * S_enhanced + R back to sRGB; the bracelet's highlights follow its new shading;
    background pixels are the input's bytes."""
    import numpy as np

    from stages.common.colour import LUMA

    A = np.asarray(decompose["albedo"][t], np.float32)
    S0 = np.asarray(decompose["shading"][t], np.float32)
    R = np.asarray(decompose["residual"][t], np.float32)
    S = np.asarray(shadow["shading"][t], np.float32)
    M = np.asarray(regions["bracelet"][t], np.float32)
    BG = np.asarray(regions["background"][t])
    F = np.asarray(preview["frames"][t])
    lo, hi = cfg.highlight_gain
    gain = np.clip((S @ LUMA) / np.maximum(S0 @ LUMA, 1e-6), lo, hi)
    gain = 1.0 + M * (gain - 1.0)
    return {"frames": np.stack([recombine(A[i], S[i], R[i], F[i], BG[i], gain=gain[i])
                                for i in range(len(F))])}
