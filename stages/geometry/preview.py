"""preview: see the functions below."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict

from dag import stage
from stages.common.frames import frame_dims as _dims


class PreviewCfg(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)


@stage("preview", impl="composite", config=PreviewCfg, per_frame=True,
       outputs={"frames": "u8[T,H,W,3] sRGB"},
       inputs={"camera": "camera", "render": "render", "occlude": "occlude"},
       prepare=lambda c, camera, render, occlude: _dims(camera), default=True, version=1)
def preview(camera, render, occlude, *, cfg: PreviewCfg, t: slice) -> dict:
    """The preview composite: M x bracelet + (1 - M) x frame."""
    import numpy as np

    from stages.common.frames import blend_u8

    frames = np.array(camera["frames"][t])
    return {"frames": blend_u8(frames, occlude["mask"][t], render["rgb"][t])}
