"""The demo's oracle as a stage: the scene's frames with a built-in bracelet rendered
physically at its true pose (analytic ray casting, the scene's own light, the bracelet's cast
shadow on the arm and the arm's shadow on it). What perfect enhancement would produce; it
shares no code with the enhancement stages. Not part of a normal run (`--until oracle`).

The bracelet is ``oracle.kind`` (gold_bangle, silver_bangle, or the bead kinds beaded,
jade_beads, glass_beads); like ``inner_radius`` and ``seed`` it must be set to the same value
as the splat stage's (``splat.kind``) for a meaningful comparison."""

from __future__ import annotations

from pydantic import Field, field_validator

from dag import StageConfig, stage


class OracleCfg(StageConfig):
    inner_radius: float = Field(0.034, gt=0.005, lt=0.2, description="m, as splat.inner_radius")
    aa: int = Field(4, ge=1, le=8, description="sub-samples per pixel side on the band")
    shadow_rays: int = Field(32, ge=1, le=256, description="rays over the light's disk")
    kind: str = Field("gold_bangle", description="as splat.kind: gold_bangle, silver_bangle, "
                      "beaded, jade_beads, glass_beads")
    seed: int = Field(0, ge=0, description="as splat.seed (the bead kinds' colours)")

    @field_validator("kind")
    @classmethod
    def _supported(cls, v: str) -> str:
        from stages.demo._oracle import ORACLE_KINDS

        if v not in ORACLE_KINDS:
            raise ValueError(f"the oracle cannot render bracelet kind {v!r}; supported: "
                             f"{', '.join(ORACLE_KINDS)}")
        return v


def _prepare(cfg, scene, decode):
    T = decode["frames"].shape[0]
    _, H, W, _ = scene["frames"].shape
    return {"dims": {"T": T, "H": H, "W": W}}


@stage("oracle", impl="scene", config=OracleCfg, kind="per_frame", auto=False,
       outputs={"frames": "u8[T,H,W,3] sRGB",
                "mask": "f32[T,H,W] mask: visible band coverage",
                "shadow": "f32[T,H,W] mask: oracle / original shading (1 = unshadowed)",
                "depth": "f32[T,H,W] m z-depth with the band"},
       inputs={"scene": "scene", "decode": "decode"}, prepare=_prepare, version=3)
def oracle_scene(scene, decode, *, cfg: OracleCfg, t: slice) -> dict:
    """The demo frames with a physically rendered bracelet (ground truth for enhancement)."""
    import numpy as np

    from stages.demo import _scene
    from stages.demo._oracle import render_oracle
    from stages.demo.scene import SceneCfg

    p = _scene.SceneParams(**SceneCfg(**_scene_cfg(scene)).model_dump())
    idx = decode.attrs.get("indices") or list(range(scene["frames"].shape[0]))
    sel = [int(i) for i in idx[t]]
    parts = {k: [] for k in ("frames", "mask", "shadow", "depth")}
    for i in sel:           # decoded frame -> scene frame (decode may stride)
        o = render_oracle(p, i, i + 1, inner_radius=cfg.inner_radius, kind=cfg.kind, aa=cfg.aa,
                          shadow_rays=cfg.shadow_rays, seed=cfg.seed)
        for k in parts:
            parts[k].append(o[k][0])
    return {k: np.stack(v) for k, v in parts.items()}


def _scene_cfg(scene) -> dict:
    """The scene stage's own parameters, from its artifact's attrs."""
    return dict(scene.attrs["params"])
