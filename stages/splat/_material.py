"""The bracelet's material, kept with its splat: metallic, roughness and (optionally) one base
colour, the metallic-roughness parameters of glTF 2.0 / Disney's principled BRDF.

* metallic 0..1: 0 a dielectric (Fresnel F0 = 0.04, diffuse = base colour), 1 a metal
  (F0 = base colour, no diffuse);
* roughness 0..1: perceptual roughness, GGX alpha = roughness^2;
* base: linear RGB 0..1, or None: the Gaussians' own (display) colours, per pixel of the render.

Where it comes from, in order: the splat stage's ``material`` setting (a dict), the PLY's
header comment ``wristflow-material {json}`` (``write_ply`` keeps it), a glTF's PBR factors
(mesh impl), the built-in kind's entry of ``BUILTIN``. A bracelet without one (a scanned 3DGS
PLY) keeps its baked appearance and gets only the relighting ratio, as the paper does.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass

from stages.splat._bracelets import GOLD_F0, SILVER_F0
from stages.splat.gaussians import SplatError

PLY_COMMENT = "wristflow-material"


@dataclass(frozen=True)
class Material:
    metallic: float
    roughness: float
    base: tuple[float, float, float] | None = None   # linear RGB; None: the Gaussians' colours

    def __post_init__(self) -> None:
        for name in ("metallic", "roughness"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and 0.0 <= v <= 1.0):
                raise SplatError(f"material {name} must be a number in [0, 1], got {v!r}")
        if self.base is not None:
            b = tuple(float(x) for x in self.base)
            if len(b) != 3 or not all(math.isfinite(x) and 0.0 <= x <= 1.0 for x in b):
                raise SplatError(f"material base must be 3 linear values in [0, 1], "
                                 f"got {self.base!r}")
            object.__setattr__(self, "base", b)

    def as_dict(self) -> dict:
        return asdict(self)


def from_dict(d) -> Material:
    """Material from a mapping {metallic, roughness, base?}; SplatError names what is wrong."""
    if not isinstance(d, dict):
        raise SplatError(f"a material is a mapping {{metallic, roughness, base}}, got {d!r}")
    extra = set(d) - {"metallic", "roughness", "base"}
    if extra:
        raise SplatError(f"unknown material field(s) {sorted(extra)}; "
                         f"known: metallic, roughness, base")
    missing = {"metallic", "roughness"} - set(d)
    if missing:
        raise SplatError(f"material needs {sorted(missing)}")
    return Material(d["metallic"], d["roughness"], d.get("base"))


# built-in kinds (stages/splat/_bracelets.py): the metals' F0 is their base colour; bead and
# gem kinds take each Gaussian's own colour (the per-bead variation). stone_bangle mixes gold
# and gems in one splat, which one material cannot describe: it stays baked.
BUILTIN: dict[str, Material | None] = {
    "gold_bangle": Material(1.0, 0.4, GOLD_F0),        # polished gold (the oracle's roughness)
    "silver_bangle": Material(1.0, 0.4, SILVER_F0),
    "brushed_silver": Material(1.0, 0.65, SILVER_F0),
    "jade_beads": Material(0.0, 0.35),
    "beaded": Material(0.0, 0.45),                      # natural stone, satin polish
    "glass_beads": Material(0.0, 0.08),
    "stone_bangle": None,
}


def ply_comment(m: Material | None) -> list[str]:
    """The PLY header comment lines that keep m ([] for none)."""
    return [] if m is None else [f"{PLY_COMMENT} {json.dumps(m.as_dict())}"]


def from_ply_comments(comments, where: str = "PLY") -> Material | None:
    """The material of a PLY's header comments (None when it has none)."""
    for c in comments:
        if c.startswith(PLY_COMMENT + " "):
            try:
                d = json.loads(c[len(PLY_COMMENT) + 1:])
            except json.JSONDecodeError as exc:
                raise SplatError(f"{where}: unreadable {PLY_COMMENT} comment ({exc})") from exc
            return from_dict(d)
    return None


def from_mesh_parts(parts) -> Material | None:
    """A glTF PBR material's metallic and roughness factors (the first part that has one);
    the base colour stays the sampled texture/colours. None when no part has PBR factors."""
    for p in parts:
        mat = getattr(getattr(p, "visual", None), "material", None)
        mf, rf = getattr(mat, "metallicFactor", None), getattr(mat, "roughnessFactor", None)
        if mf is not None or rf is not None:
            return Material(float(1.0 if mf is None else mf), float(1.0 if rf is None else rf))
    return None


def resolve(setting, fallback: Material | None) -> Material | None:
    """The splat's material from its stage setting: "auto" -> fallback (file, glTF or built-in
    table), "baked" -> None, a mapping -> that material."""
    if setting == "auto":
        return fallback
    if setting == "baked":
        return None
    return from_dict(setting)
