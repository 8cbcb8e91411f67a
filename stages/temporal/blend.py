"""blend: see the functions below."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict

from dag import stage
from stages.common.frames import frame_dims as _dims


class BlendCfg(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)


@stage("blend", impl="mask", config=BlendCfg, per_frame=True,
       outputs={"frames": "u8[T,H,W,3] sRGB, I_smooth (the final video)"},
       inputs={"bracelet": "smooth-bracelet", "shadow": "smooth-shadow", "regions": "regions"},
       prepare=lambda c, bracelet, shadow, regions: _dims(shadow), default=True, version=1)
def blend(bracelet, shadow, regions, *, cfg: BlendCfg, t: slice) -> dict:
    """I_smooth = M * I_rerender + (1 - M) * I_interp."""
    import numpy as np

    from stages.common.frames import blend_u8

    base = np.array(shadow["frames"][t])
    return {"frames": blend_u8(base, np.asarray(regions["bracelet"][t], np.float32),
                               bracelet["rgb"][t])}
