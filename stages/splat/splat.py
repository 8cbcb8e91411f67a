"""The bracelet asset as a stage: 3D Gaussians from a PLY, a mesh, or a built-in procedural
bracelet, in metres, bracelet axis along +z, centred. Also written back as an INRIA PLY."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, field_validator

from dag import StageConfig, stage

GAUSSIANS = {"means": "f32[N,3] m object-frame",
             "log_scales": "f32[N,3] log m",
             "quats": "f32[N,4] wxyz unit",
             "opacity_logit": "f32[N] logit",
             "sh": "f32[N,K,3] SH coefficients, K=(deg+1)^2"}
Units = Literal["m", "cm", "mm"]
# the bracelet's material (stages/splat/_material.py): "auto" (the file's, the glTF's or the
# built-in kind's; none: baked), "baked" (appearance as stored, relighting ratio only) or a
# mapping {metallic: 0..1, roughness: 0..1, base: [r, g, b] linear (optional)}. Built-in and
# mesh bracelets default to baked: scene-lit highlights are sharper and follow the pose, and
# smooth-bracelet's defaults do not yet keep them without flicker (README, "Materials"); a PLY
# that declares a material gets it.
MaterialSetting = Literal["auto", "baked"] | dict


class _WithMaterial(StageConfig):
    """Base of the splat configs: a `material` mapping is checked when the config is read (the
    config error names the field and what is wrong)."""

    @field_validator("material", check_fields=False)
    @classmethod
    def _valid_material(cls, v):
        if isinstance(v, dict):
            from stages.splat._material import from_dict
            from stages.splat.gaussians import SplatError

            try:
                from_dict(v)
            except SplatError as e:
                raise ValueError(str(e)) from None
        return v


MATERIAL_HELP = ("'auto' (from the PLY/glTF or built-in kind), 'baked' (keep the stored look) "
                 "or {metallic, roughness, base: linear rgb}: the scene lights it (GGX)")


def _result(g, out_dir, material=None) -> dict:
    """The artifact: the Gaussians' arrays, the PLY (with the material's header comment) and
    attrs {n, sh_degree, material: dict or None}."""
    from stages.splat._material import ply_comment
    from stages.splat.gaussians import write_ply

    g = g.validate()
    write_ply(g, out_dir / "bracelet.ply", comments=ply_comment(material))
    arrays = g.as_arrays()
    arrays.pop("normals", None)
    arrays["attrs"] = {"n": int(g.n), "sh_degree": int(g.degree),
                       "material": None if material is None else material.as_dict()}
    return arrays


class BuiltinCfg(_WithMaterial):
    kind: str = Field("gold_bangle", description="a built-in bracelet: gold_bangle, "
                                                  "silver_bangle, jade_beads, ...")
    inner_radius: float = Field(0.034, gt=0.005, lt=0.2, description="m")
    n: int = Field(20000, ge=100, le=2_000_000, description="number of Gaussians")
    seed: int = Field(0, ge=0)
    material: MaterialSetting = Field("baked", description=MATERIAL_HELP)
    export: str | None = Field(None, description="also copy the PLY here")


def _export(c):
    return {"bracelet.ply": c.export}


@stage("splat", impl="builtin", config=BuiltinCfg, outputs=GAUSSIANS, files=("bracelet.ply",),
       exports=_export, nokey=("export",), default=True, version=2)
def splat_builtin(*, cfg: BuiltinCfg, out_dir) -> dict:
    """A built-in procedural bracelet (made with trimesh, converted to Gaussians)."""
    from stages.splat import _material
    from stages.splat._bracelets import procedural_bracelet

    g = procedural_bracelet(cfg.kind, inner_radius=cfg.inner_radius, n=cfg.n, seed=cfg.seed)
    return _result(g, out_dir, _material.resolve(cfg.material, _material.BUILTIN.get(cfg.kind)))


class PlyCfg(_WithMaterial):
    path: str = Field(..., description="3DGS PLY (INRIA layout, SH 0-3, or reduced)")
    units: Units = "m"
    scale: float = Field(1.0, gt=0)
    material: MaterialSetting = Field("auto", description=MATERIAL_HELP)
    export: str | None = None


@stage("splat", impl="ply", config=PlyCfg, outputs=GAUSSIANS, files=("bracelet.ply",),
       external=lambda c: {"path": c.path}, exports=_export, nokey=("export",), version=2)
def splat_ply(*, cfg: PlyCfg, out_dir) -> dict:
    """Gaussians from a 3DGS PLY file (its material from a wristflow-material comment)."""
    from stages.splat import _material
    from stages.splat.gaussians import ply_comments, read_ply

    g = read_ply(cfg.path, units=cfg.units, scale=cfg.scale)
    found = _material.from_ply_comments(ply_comments(cfg.path), cfg.path)
    return _result(g, out_dir, _material.resolve(cfg.material, found))


class MeshCfg(_WithMaterial):
    path: str = Field(..., description="mesh: obj, glb, gltf, ply, stl")
    n: int = Field(20000, ge=100, le=2_000_000)
    units: Units = "m"
    scale: float = Field(1.0, gt=0)
    center: bool = True
    align_axis: bool = True
    seed: int = Field(0, ge=0)
    material: MaterialSetting = Field("baked", description=MATERIAL_HELP)
    export: str | None = None


@stage("splat", impl="mesh", config=MeshCfg, outputs=GAUSSIANS, files=("bracelet.ply",),
       external=lambda c: {"path": c.path}, exports=_export, nokey=("export",), version=2)
def splat_mesh(*, cfg: MeshCfg, out_dir) -> dict:
    """Gaussians sampled on a mesh's surface (flat discs, colour from texture or vertices;
    metallic and roughness from a glTF's PBR material)."""
    from stages.splat import _material
    from stages.splat._bracelets import load_parts, mesh_to_gaussians

    g = mesh_to_gaussians(cfg.path, n=cfg.n, units=cfg.units, scale=cfg.scale,
                          center=cfg.center, align_axis=cfg.align_axis, seed=cfg.seed)
    found = _material.from_mesh_parts(load_parts(cfg.path)) if cfg.material == "auto" else None
    return _result(g, out_dir, _material.resolve(cfg.material, found))
