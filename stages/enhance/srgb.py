"""The `srgb` stage (paper Sec. 3.2.1): I_refined = A x S_enhanced + R, back to sRGB u8, with
highlights following the new shading; M_bg keeps the input's bytes exactly. A scene-lit
material (relight's `specular`) replaces the baked highlights inside the bracelet: its
specular is added and the residual there is dropped. It is the last step
of enhancement, so `flow run --until enhance` stops here (the stage declares the alias)."""

from __future__ import annotations

from typing import TYPE_CHECKING

from pydantic import Field

from dag import StageConfig, stage

if TYPE_CHECKING:
    import numpy as np


def recombine(albedo, shading, residual, frame_u8, background, *, gain=None,
              specular=None) -> np.ndarray:
    """u8[H,W,3] sRGB frame: albedo * shading + gain * residual (+ specular), back through
    gamma 1/2.2; background pixels (bool[H,W]) are the input's bytes exactly."""

    from stages.common.colour import to_srgb, to_u8

    r = residual if gain is None else residual * gain[..., None]
    lin = albedo * shading + r
    if specular is not None:
        lin = lin + specular
    out = to_u8(to_srgb(lin))
    bg = background.astype(bool)
    out[bg] = frame_u8[bg]
    return out


SRGB_OUT = {"frames": "u8[T,H,W,3] sRGB, I_refined"}


# ----------------------------------------------------------------------------- srgb
class SrgbCfg(StageConfig):
    highlight_gain: tuple[float, float] = Field((0.5, 2.0), description="clip of the bracelet "
                                                                        "highlight scaling")


@stage("srgb", impl="physical", config=SrgbCfg, kind="per_frame", window=0, outputs=SRGB_OUT,
       inputs={"decompose": "decompose", "shadow": "shadow", "regions": "regions",
               "preview": "preview", "relight": "relight"},
       dims_from="preview", delta={"frames": "preview.frames"}, default=True,
       aliases=("enhance",), version=3)
def srgb_physical(decompose, shadow, regions, preview, relight, *, cfg: SrgbCfg,
                  t: slice) -> dict:
    """A * S_enhanced + R back to sRGB; the bracelet's highlights follow its new shading, or
    for a scene-lit material are its GGX specular; background pixels are the input's bytes."""
    import numpy as np

    from stages.common.colour import LUMA
    from stages.common.frames import work_box

    BG = np.asarray(regions["background"][t]).astype(bool)
    F = np.asarray(preview["frames"][t])
    out = F.copy()
    lo, hi = cfg.highlight_gain
    # whole chunks read once (as stored), each frame converted only in its box
    As, S0s, Rs = (np.asarray(decompose[k][t]) for k in ("albedo", "shading", "residual"))
    Ss, Ms = np.asarray(shadow["shading"][t]), np.asarray(regions["bracelet"][t])
    lit = relight.attrs.get("material") is not None
    Ps = np.asarray(relight["specular"][t]) if lit else None
    for i in range(len(F)):
        b = work_box(BG[i], 0)    # only what is not M_bg changes; the rest keeps F's bytes
        if b is None:
            continue
        A, S0, R, S, M = (np.asarray(x[i][b], np.float32) for x in (As, S0s, Rs, Ss, Ms))
        gain = np.clip((S @ LUMA) / np.maximum(S0 @ LUMA, 1e-6), lo, hi)
        gain = 1.0 + M * (gain - 1.0)
        spec = None
        if lit:                   # the material's specular replaces the baked highlights
            gain = gain * (1.0 - M)
            spec = np.asarray(Ps[i][b], np.float32)
        out[i][b] = recombine(A, S, R, F[i][b], BG[i][b], gain=gain, specular=spec)
    return {"frames": out}
