"""The built-in demo scene as a stage: a procedurally ray-cast forearm video with exact ground
truth (K, per-frame arm and bracelet poses, depth, normals, skin mask, shading, light)."""

from __future__ import annotations

from pydantic import Field

from dag import StageConfig, stage


class SceneCfg(StageConfig):
    frames: int = Field(96, ge=1, le=100000, description="number of frames")
    width: int = Field(640, ge=32, le=8192)
    height: int = Field(480, ge=32, le=8192)
    fps: float = Field(30.0, gt=0)
    seed: int = Field(0, ge=0)
    fov_deg: float = Field(60.0, gt=1, lt=170, description="horizontal field of view")
    supersample: int = Field(2, ge=1, le=4, description="colour anti-aliasing factor")


def _params(cfg: SceneCfg):
    from stages.demo._scene import SceneParams

    return SceneParams(**cfg.model_dump())


def _prepare(cfg: SceneCfg) -> dict:
    from stages.demo import _scene

    p = _params(cfg)
    lt = _scene.light(p)
    attrs = {"fps": cfg.fps, "wrist_radius_m": float(_scene.wrist_radius()),
             "light": {"direction_world": [float(x) for x in lt["direction"]],
                       "color_lin": [float(x) for x in lt["color"]],
                       "intensity": float(lt["intensity"]),
                       "ambient_lin": [float(x) for x in lt["ambient"]]},
             "bracelet_offset": _scene.bracelet_offset().tolist()}
    return {"dims": {"T": cfg.frames, "H": cfg.height, "W": cfg.width}, "attrs": attrs}


@stage("scene", impl="procedural", config=SceneCfg, kind="per_frame", auto=False, prepare=_prepare,
       window=0,
       version=1,
       outputs={"frames": "u8[T,H,W,3] sRGB",
                "depth": "f32[T,H,W] m z-depth",
                "normals": "f16[T,H,W,3] unit camera-frame",
                "skin": "u8[T,H,W] mask",
                "shading": "f16[T,H,W] linear",
                "arm_pose": "f64[T,4,4] arm-to-camera m",
                "bracelet_pose": "f64[T,4,4] bracelet-to-camera m",
                "light_dir": "f64[T,3] unit camera-frame toward light",
                "K": "f64[3,3] px"})
def scene(*, cfg: SceneCfg, t: slice) -> dict:
    """Procedural demo video of a turning forearm on a table, with exact ground truth."""
    from stages.demo import _scene

    p = _params(cfg)
    out = _scene.render(p, t.start, t.stop)
    return {"frames": out["frames"], "depth": out["depth"], "normals": out["normals"],
            "skin": out["skin"], "shading": out["shading"], "arm_pose": out["arm_pose"],
            "bracelet_pose": out["bracelet_pose"],
            "light_dir": _scene.light(p)["direction_cam"][t.start:t.stop],
            "K": _scene.intrinsics(p)}
