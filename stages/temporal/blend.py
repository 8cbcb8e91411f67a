"""The `blend` stage (paper Sec. 3.3): the final video, I_smooth = M x I_rerender + (1 - M) x
I_interp, with M the bracelet mask, I_rerender smooth-bracelet's re-rendered bracelet and
I_interp smooth-shadow's frames; pixels where M = 0 keep smooth-shadow's bytes."""

from __future__ import annotations

from dag import StageConfig, stage


class BlendCfg(StageConfig):
    pass


@stage("blend", impl="mask", config=BlendCfg, kind="per_frame", window=0,
       outputs={"frames": "u8[T,H,W,3] sRGB, I_smooth (the final video)"},
       inputs={"bracelet": "smooth-bracelet", "shadow": "smooth-shadow", "regions": "regions"},
       dims_from="shadow", delta={"frames": "shadow.frames"}, default=True, version=1)
def blend(bracelet, shadow, regions, *, cfg: BlendCfg, t: slice) -> dict:
    """I_smooth = M * I_rerender + (1 - M) * I_interp."""
    import numpy as np

    from stages.common.frames import blend_u8

    base = np.array(shadow["frames"][t])
    # M as stored (f16): blend_u8 converts each frame's box only
    return {"frames": blend_u8(base, np.asarray(regions["bracelet"][t]), bracelet["rgb"][t])}
