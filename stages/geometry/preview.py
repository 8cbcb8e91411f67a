"""The `preview` stage: I_preview = M x I_bracelet + (1 - M) x I_scene in sRGB (as the paper
writes it), with M occlude's soft bracelet weight; the composite before any enhancement."""

from __future__ import annotations

from dag import StageConfig, stage


class PreviewCfg(StageConfig):
    pass


@stage("preview", impl="composite", config=PreviewCfg, kind="per_frame", window=0,
       outputs={"frames": "u8[T,H,W,3] sRGB"},
       inputs={"camera": "camera", "render": "render", "occlude": "occlude"},
       dims_from="camera", delta={"frames": "camera.frames"}, default=True, version=1)
def preview(camera, render, occlude, *, cfg: PreviewCfg, t: slice) -> dict:
    """The preview composite: M x bracelet + (1 - M) x frame."""
    import numpy as np

    from stages.common.frames import blend_u8

    frames = np.array(camera["frames"][t])
    return {"frames": blend_u8(frames, occlude["mask"][t], render["rgb"][t])}
