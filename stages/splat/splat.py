"""The bracelet asset as a stage: 3D Gaussians from a PLY, a mesh, or a built-in procedural
bracelet, in metres, bracelet axis along +z, centred. Also written back as an INRIA PLY."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from dag import StageConfig, stage

GAUSSIANS = {"means": "f32[N,3] m object-frame",
             "log_scales": "f32[N,3] log m",
             "quats": "f32[N,4] wxyz unit",
             "opacity_logit": "f32[N] logit",
             "sh": "f32[N,K,3] SH coefficients, K=(deg+1)^2"}
Units = Literal["m", "cm", "mm"]


def _result(g, out_dir) -> dict:
    from stages.splat.gaussians import write_ply

    g = g.validate()
    write_ply(g, out_dir / "bracelet.ply")
    arrays = g.as_arrays()
    arrays.pop("normals", None)
    arrays["attrs"] = {"n": int(g.n), "sh_degree": int(g.degree)}
    return arrays


class BuiltinCfg(StageConfig):
    kind: str = Field("gold_bangle", description="a built-in bracelet: gold_bangle, stone_bangle, ...")
    inner_radius: float = Field(0.034, gt=0.005, lt=0.2, description="m")
    n: int = Field(20000, ge=100, le=2_000_000, description="number of Gaussians")
    seed: int = Field(0, ge=0)
    export: str | None = Field(None, description="also copy the PLY here")


def _export(c):
    return {"bracelet.ply": c.export}


@stage("splat", impl="builtin", config=BuiltinCfg, outputs=GAUSSIANS, files=("bracelet.ply",),
       exports=_export, nokey=("export",), default=True, version=1)
def splat_builtin(*, cfg: BuiltinCfg, out_dir) -> dict:
    """A built-in procedural bracelet (made with trimesh, converted to Gaussians)."""
    from stages.splat._bracelets import procedural_bracelet

    return _result(procedural_bracelet(cfg.kind, inner_radius=cfg.inner_radius, n=cfg.n,
                                       seed=cfg.seed), out_dir)


class PlyCfg(StageConfig):
    path: str = Field(..., description="3DGS PLY (INRIA layout, SH 0-3, or reduced)")
    units: Units = "m"
    scale: float = Field(1.0, gt=0)
    export: str | None = None


@stage("splat", impl="ply", config=PlyCfg, outputs=GAUSSIANS, files=("bracelet.ply",),
       external=lambda c: {"path": c.path}, exports=_export, nokey=("export",), version=1)
def splat_ply(*, cfg: PlyCfg, out_dir) -> dict:
    """Gaussians from a 3DGS PLY file."""
    from stages.splat.gaussians import read_ply

    return _result(read_ply(cfg.path, units=cfg.units, scale=cfg.scale), out_dir)


class MeshCfg(StageConfig):
    path: str = Field(..., description="mesh: obj, glb, gltf, ply, stl")
    n: int = Field(20000, ge=100, le=2_000_000)
    units: Units = "m"
    scale: float = Field(1.0, gt=0)
    center: bool = True
    align_axis: bool = True
    seed: int = Field(0, ge=0)
    export: str | None = None


@stage("splat", impl="mesh", config=MeshCfg, outputs=GAUSSIANS, files=("bracelet.ply",),
       external=lambda c: {"path": c.path}, exports=_export, nokey=("export",), version=1)
def splat_mesh(*, cfg: MeshCfg, out_dir) -> dict:
    """Gaussians sampled on a mesh's surface (flat discs, colour from texture or vertices)."""
    from stages.splat._bracelets import mesh_to_gaussians

    return _result(mesh_to_gaussians(cfg.path, n=cfg.n, units=cfg.units, scale=cfg.scale,
                                     center=cfg.center, align_axis=cfg.align_axis,
                                     seed=cfg.seed), out_dir)
