"""blend: see the functions below."""

from __future__ import annotations


from dag import StageConfig, stage


class BlendCfg(StageConfig):
    pass


@stage("blend", impl="mask", config=BlendCfg, kind="per_frame",
       outputs={"frames": "u8[T,H,W,3] sRGB, I_smooth (the final video)"},
       inputs={"bracelet": "smooth-bracelet", "shadow": "smooth-shadow", "regions": "regions"},
       dims_from="shadow", default=True, version=1)
def blend(bracelet, shadow, regions, *, cfg: BlendCfg, t: slice) -> dict:
    """I_smooth = M * I_rerender + (1 - M) * I_interp."""
    import numpy as np

    from stages.common.frames import blend_u8

    base = np.array(shadow["frames"][t])
    return {"frames": blend_u8(base, np.asarray(regions["bracelet"][t], np.float32),
                               bracelet["rgb"][t])}
