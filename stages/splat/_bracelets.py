"""Mesh -> Gaussians conversion and built-in procedural bracelets.

A triangle mesh (obj/glb/gltf/ply/stl, or a trimesh object) becomes one flat Gaussian
("surfel") per area-weighted surface sample:

* in-plane std-dev = mean sample spacing sqrt(visible_area / n) (m), std-dev along the face
  normal = ``thickness_ratio`` times that; the quaternion maps local +z to the face normal;
* colour (display/sRGB values in [0,1]) from, in order of preference: the base-colour texture
  (UV interpolated with the barycentric coordinates, bilinear, REPEAT wrap) times the
  material's baseColorFactor; vertex colours; face colours; the material's main colour;
  neutral grey. Stored as SH degree 0: f_dc = (rgb - 0.5) / C0;
* glTF alphaMode MASK drops samples below alphaCutoff (they are re-drawn, so N == n),
  BLEND multiplies the opacity by alpha, OPAQUE ignores alpha.

Frames: the source mesh is in its file's units with node transforms applied
(``Scene.dump()``); the result is in metres of the bracelet object frame: axis along +z
(``align_axis``: PCA of the samples, the smallest-variance axis), bounding-box centre at the
origin (``center``). ``convert_mesh`` also returns that 4x4 source -> object transform.

Procedural bracelets are built with trimesh primitives and go through the same sampler;
their metal/stone parts get SH degree 3 with a view-dependent highlight (``specular_sh``).
Bead kinds draw each bead's colour around a natural stone (seeded) and mottle it with a cheap
3D noise of the point position (``Finish.texture``).

Only stdlib and numpy at module top: trimesh/PIL are imported inside functions.
"""

from __future__ import annotations

import colorsys
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stages.common.colour import linear_to_srgb, srgb_to_linear
from stages.splat.gaussians import (
    UNIT_TO_METRES,
    Gaussians,
    SplatError,
    logit,
    rgb_to_sh_dc,
    sh_basis,
)

MESH_EXTENSIONS = (".obj", ".glb", ".gltf", ".ply", ".stl")
NEUTRAL_GREY = (0.6, 0.6, 0.6)  # sRGB, for meshes without any colour information
_MAX_ROUNDS = 30                # rejection-sampling rounds for alpha-masked materials


# --------------------------------------------------------------------------- loading

def _load_any(path_or_mesh):
    """Path / Trimesh / Scene / list -> trimesh object (Scene or Trimesh or list)."""
    import trimesh

    if not isinstance(path_or_mesh, (str, Path)):
        return path_or_mesh, type(path_or_mesh).__name__
    p = Path(path_or_mesh)
    if not p.is_file():
        raise SplatError(f"mesh file not found: {p}")
    if p.suffix.lower() not in MESH_EXTENSIONS:
        raise SplatError(f"{p}: unsupported mesh type {p.suffix!r}; use one of "
                         f"{', '.join(MESH_EXTENSIONS)}")
    try:  # load_scene: trimesh >= 4.5; older 4.x: load(force="scene")
        if hasattr(trimesh, "load_scene"):
            return trimesh.load_scene(str(p)), str(p)
        return trimesh.load(str(p), force="scene"), str(p)
    except Exception as exc:  # trimesh raises many types for broken files
        raise SplatError(f"{p}: could not load mesh ({type(exc).__name__}: {exc})") from exc


def load_parts(path_or_mesh) -> list:
    """Triangle-mesh parts (trimesh.Trimesh, visuals kept) with scene node transforms baked in,
    in the file's own units. A glb/gltf is a Scene: ``Scene.dump()`` returns one transformed
    copy per node instance, which keeps each part's material (``Scene.to_geometry()`` would
    merge materials into one atlas)."""
    import trimesh

    obj, name = _load_any(path_or_mesh)
    if isinstance(obj, trimesh.Scene):
        geoms = obj.dump()
    elif isinstance(obj, (list, tuple)):
        geoms = list(obj)
    else:
        geoms = [obj]
    parts = [g for g in geoms if isinstance(g, trimesh.Trimesh) and len(g.faces) > 0]
    if not parts:
        raise SplatError(f"{name}: contains no triangle mesh (point clouds and paths are "
                         f"not supported)")
    return parts


def load_mesh(path_or_mesh):
    """All parts concatenated into one geometry-only trimesh.Trimesh (file units, node
    transforms applied, face order = parts in ``load_parts`` order)."""
    import trimesh

    verts, faces = _stack_geometry(load_parts(path_or_mesh))
    return trimesh.Trimesh(verts, faces, process=False)


def _stack_geometry(parts) -> tuple[np.ndarray, np.ndarray]:
    """f64[V,3] vertices and i64[F,3] faces of all parts, faces offset per part."""
    verts, faces, off = [], [], 0
    for m in parts:
        verts.append(np.asarray(m.vertices, dtype=np.float64))
        faces.append(np.asarray(m.faces, dtype=np.int64) + off)
        off += len(m.vertices)
    return np.concatenate(verts), np.concatenate(faces)


# --------------------------------------------------------------------------- colours

def _bilinear(image, uv: np.ndarray) -> np.ndarray:
    """PIL image, f[k,2] UV (OpenGL convention, v up, as trimesh stores it) -> f64[k,4]
    RGBA in [0,1]; bilinear filtering with REPEAT wrap."""
    img = np.asarray(image.convert("RGBA"), dtype=np.float64) / 255.0  # [H,W,4]
    h, w = img.shape[:2]
    x = uv[:, 0] * w - 0.5
    y = (1.0 - uv[:, 1]) * h - 0.5
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    x0, y0 = x0.astype(np.int64), y0.astype(np.int64)
    x1, y1 = (x0 + 1) % w, (y0 + 1) % h
    x0, y0 = x0 % w, y0 % h
    top = img[y0, x0] * (1 - fx) + img[y0, x1] * fx
    bot = img[y1, x0] * (1 - fx) + img[y1, x1] * fx
    return top * (1 - fy) + bot * fy


def _interp(per_vertex: np.ndarray, tri: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """f[V,C] per-vertex values, i[k,3] triangle vertex ids, f[k,3] barycentric -> f[k,C]."""
    return np.einsum("kj,kjc->kc", bary, np.asarray(per_vertex, dtype=np.float64)[tri])


def _material_colours(visual, tri, bary) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Texture/material colours. Returns (rgb f64[k,3] sRGB, alpha f64[k], keep bool[k]).

    PBR (glTF): texture is sRGB, baseColorFactor linear: rgb = srgb(lin(tex) * factor).
    Simple (OBJ/MTL): the image as is, else the diffuse colour (display values).
    """
    mat = getattr(visual, "material", None)
    k = len(tri)
    uv = getattr(visual, "uv", None)
    pbr = hasattr(mat, "baseColorFactor")
    image = getattr(mat, "baseColorTexture", None) if pbr else getattr(mat, "image", None)
    if image is not None and uv is not None and len(uv):
        rgba = _bilinear(image, _interp(uv, tri, bary))
    elif pbr or mat is None:
        rgba = np.ones((k, 4))
    else:
        rgba = np.tile(np.asarray(mat.main_color, dtype=np.float64) / 255.0, (k, 1))
    if pbr:
        factor = mat.baseColorFactor
        factor = np.ones(4) if factor is None else np.asarray(factor, dtype=np.float64) / 255.0
        rgb = linear_to_srgb(srgb_to_linear(rgba[:, :3]) * factor[:3])
        alpha = rgba[:, 3] * factor[3]
    else:
        rgb, alpha = rgba[:, :3], np.ones(k)
    mode = (getattr(mat, "alphaMode", None) or "OPAQUE").upper()
    if mode == "MASK":
        cutoff = getattr(mat, "alphaCutoff", None)
        return rgb, np.ones(k), alpha >= (0.5 if cutoff is None else cutoff)
    if mode == "BLEND":
        return rgb, alpha, alpha > 1.0 / 255.0
    return rgb, np.ones(k), np.ones(k, dtype=bool)


def _part_colours(mesh, faces_local: np.ndarray, bary: np.ndarray):
    """Colours of samples on one part. Returns (rgb f64[k,3] sRGB, alpha f64[k], keep bool[k])."""
    visual = mesh.visual
    tri = np.asarray(mesh.faces)[faces_local]
    k = len(faces_local)
    kind = getattr(visual, "kind", None)
    if hasattr(visual, "uv") and getattr(visual, "material", None) is not None:
        return _material_colours(visual, tri, bary)
    if kind == "vertex":
        rgb = _interp(np.asarray(visual.vertex_colors)[:, :3] / 255.0, tri, bary)
    elif kind == "face":
        rgb = np.asarray(visual.face_colors)[faces_local, :3] / 255.0
    else:
        rgb = np.tile(NEUTRAL_GREY, (k, 1))
    return rgb.astype(np.float64), np.ones(k), np.ones(k, dtype=bool)


# --------------------------------------------------------------------------- sampling

@dataclass
class _Surfels:
    points: np.ndarray   # f64[n,3] source frame / units
    normals: np.ndarray  # f64[n,3] unit face normals, source frame
    rgb: np.ndarray      # f64[n,3] sRGB in [0,1]
    alpha: np.ndarray    # f64[n] opacity multiplier in [0,1]
    part: np.ndarray     # i64[n] index into the parts list
    area: float          # visible (non-masked) surface area estimate, source units^2


def _sample_surface(mesh, m: int, rng):
    """trimesh.sample.sample_surface with barycentric coordinates on any trimesh >= 4.0:
    (f64[m,3] points, i64[m] face index, f64[m,3] barycentric)."""
    import trimesh

    try:
        return trimesh.sample.sample_surface(mesh, m, return_barycentric=True, seed=rng)
    except TypeError:  # older trimesh without return_barycentric
        pts, fidx = trimesh.sample.sample_surface(mesh, m, seed=rng)
        tri = np.asarray(mesh.triangles)[fidx]
        return pts, fidx, trimesh.triangles.points_to_barycentric(tri, pts)


def _draw(mesh, parts, part_of_face, local_face, m, rng):
    """One round of m area-weighted samples; returns the kept columns as a tuple."""
    pts, fidx, bary = _sample_surface(mesh, m, rng)
    rgb, alpha = np.empty((m, 3)), np.empty(m)
    keep = np.empty(m, dtype=bool)
    pid = part_of_face[fidx]
    for p in np.unique(pid):
        sel = pid == p
        rgb[sel], alpha[sel], keep[sel] = _part_colours(parts[p], local_face[fidx[sel]], bary[sel])
    return pts[keep], fidx[keep], rgb[keep], alpha[keep], pid[keep], int(keep.sum())


def _sample_parts(parts, n: int, seed: int) -> _Surfels:
    """n area-weighted surface samples over all parts (seeded; alpha-masked ones re-drawn)."""
    import trimesh

    verts, faces = _stack_geometry(parts)
    mesh = trimesh.Trimesh(verts, faces, process=False)
    total_area = float(mesh.area)
    if not (total_area > 0):
        raise SplatError("mesh has zero surface area")
    part_of_face = np.concatenate([np.full(len(m.faces), i) for i, m in enumerate(parts)])
    local_face = np.concatenate([np.arange(len(m.faces)) for m in parts])
    rng = np.random.default_rng(seed)
    rounds, drawn, kept = [], 0, 0
    for _ in range(_MAX_ROUNDS):
        rate = kept / drawn if drawn else 1.0
        m = n if not drawn else int(math.ceil((n - kept) / max(rate, 0.02) * 1.2)) + 64
        r = _draw(mesh, parts, part_of_face, local_face, m, rng)
        rounds.append(r[:5])
        drawn, kept = drawn + m, kept + r[5]
        if kept >= n:
            break
    if kept < n:
        raise SplatError(f"only {kept} of {n} samples are visible: the mesh is (almost) "
                         f"fully transparent (alpha mask)")
    pts, fidx, rgb, alpha, pid = (np.concatenate(c)[:n] for c in zip(*rounds))
    normals = np.asarray(mesh.face_normals)[fidx]
    return _Surfels(pts, normals, rgb, alpha, pid, total_area * kept / drawn)


# --------------------------------------------------------------------------- geometry

def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """f64[3,3] minimal rotation taking unit a to unit b (a != -b)."""
    v = np.cross(a, b)
    c = float(np.dot(a, b))
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + c)


def bracelet_axis(points: np.ndarray) -> np.ndarray:
    """f64[3] unit bracelet axis of f[n,3] surface samples: the PCA eigenvector of smallest
    variance (right for flat rings, bangles and cuffs; wrong for long tubes). Sign: its
    largest-magnitude component is positive, so a mesh already along +z is left alone."""
    p = np.asarray(points, dtype=np.float64)
    _, vecs = np.linalg.eigh(np.cov((p - p.mean(axis=0)).T))
    axis = vecs[:, 0]
    return axis * np.sign(axis[np.argmax(np.abs(axis))])


def _object_transform(points, vertices, *, center, align_axis, k) -> np.ndarray:
    """f64[4,4] source -> object frame: x_obj = k * (R x - c), R aligns the axis to +z,
    c the bounding-box centre of the rotated vertices."""
    rot = _rotation_between(bracelet_axis(points), np.array([0.0, 0.0, 1.0])) if align_axis \
        else np.eye(3)
    c = np.zeros(3)
    if center:
        v = vertices @ rot.T
        c = 0.5 * (v.min(axis=0) + v.max(axis=0))
    t = np.eye(4)
    t[:3, :3], t[:3, 3] = k * rot, -k * c
    return t


def quats_z_to(normals: np.ndarray) -> np.ndarray:
    """f[N,3] unit normals -> f64[N,4] wxyz unit quaternions of the minimal rotation that
    maps local +z to each normal (180 deg about x for n = -z)."""
    n = np.asarray(normals, dtype=np.float64)
    q = np.stack([1.0 + n[:, 2], -n[:, 1], n[:, 0], np.zeros(len(n))], axis=1)
    norm = np.linalg.norm(q, axis=1)
    flip = norm < 1e-6
    q[flip] = (0.0, 1.0, 0.0, 0.0)
    norm[flip] = 1.0
    return q / norm[:, None]


def _surfels_to_gaussians(points, normals, rgb, opacity, spacing, thickness_ratio) -> Gaussians:
    """Object-frame samples (m) -> degree-0 flat Gaussians. opacity: f[n] in (0,1)."""
    nn = len(points)
    log_s = np.empty((nn, 3))
    log_s[:, :2] = math.log(spacing)
    log_s[:, 2] = math.log(spacing * thickness_ratio)
    op = logit(np.clip(opacity, 1e-6, 1 - 1e-6))
    return Gaussians(points, log_s, quats_z_to(normals), op, rgb_to_sh_dc(rgb)[:, None, :],
                     normals)


def _check_args(n, opacity, thickness_ratio) -> None:
    if int(n) != n or n < 1:
        raise SplatError(f"n must be a positive integer, got {n}")
    if not 0 < opacity < 1:
        raise SplatError(f"opacity must be in (0, 1), got {opacity}")
    if not (math.isfinite(thickness_ratio) and thickness_ratio > 0):
        raise SplatError(f"thickness_ratio must be positive, got {thickness_ratio}")


# --------------------------------------------------------------------------- mesh -> Gaussians

@dataclass
class MeshConversion:
    gaussians: Gaussians
    transform: np.ndarray  # f64[4,4] source-file coordinates -> object frame (m)
    part: np.ndarray       # i64[N] index of each Gaussian's part in load_parts() order


def convert_mesh(path_or_mesh, *, n: int = 20000, units: str = "m", scale: float = 1.0,
                 center: bool = True, align_axis: bool = True, seed: int = 0,
                 opacity: float = 0.95, thickness_ratio: float = 0.1) -> MeshConversion:
    """``mesh_to_gaussians`` plus the source -> object transform and part ids."""
    _check_args(n, opacity, thickness_ratio)
    if units not in UNIT_TO_METRES:
        raise SplatError(f"unknown units {units!r}; use one of {', '.join(UNIT_TO_METRES)}")
    if not (math.isfinite(scale) and scale > 0):
        raise SplatError(f"scale must be a finite positive number, got {scale}")
    k = UNIT_TO_METRES[units] * float(scale)
    parts = load_parts(path_or_mesh)
    s = _sample_parts(parts, int(n), seed)
    verts, faces = _stack_geometry(parts)
    t = _object_transform(s.points, verts[np.unique(faces)], center=center,
                          align_axis=align_axis, k=k)
    points = s.points @ t[:3, :3].T + t[:3, 3]
    normals = s.normals @ (t[:3, :3] / k).T
    spacing = k * math.sqrt(s.area / n)
    g = _surfels_to_gaussians(points, normals, s.rgb, opacity * s.alpha, spacing,
                              thickness_ratio)
    return MeshConversion(g.validate(), t, s.part)


def mesh_to_gaussians(path_or_mesh, *, n: int = 20000, units: str = "m", scale: float = 1.0,
                      center: bool = True, align_axis: bool = True, seed: int = 0,
                      opacity: float = 0.95, thickness_ratio: float = 0.1) -> Gaussians:
    """Convert a mesh file (obj/glb/gltf/ply/stl) or trimesh object to n flat Gaussians in
    metres of the bracelet object frame (see the module docstring). Degree-0 SH."""
    return convert_mesh(path_or_mesh, n=n, units=units, scale=scale, center=center,
                        align_axis=align_axis, seed=seed, opacity=opacity,
                        thickness_ratio=thickness_ratio).gaussians


# --------------------------------------------------------------------------- specular SH

# Canonical light for the built-in bracelets: overhead = +y of the object frame (the
# bracelet axis is +z, along the forearm), i.e. a light above the back of the wrist when the
# placement maps object +y to "up". The highlight is baked in the object frame: a pose
# rotation must rotate the SH too (or the highlight moves with the bracelet).
LIGHT_DIR = np.array([0.0, 1.0, 0.0])
_SH_BAND = np.array([0, 1, 1, 1, 2, 2, 2, 2, 2, 3, 3, 3, 3, 3, 3, 3])


def lobe(t: np.ndarray) -> np.ndarray:
    """Highlight lobe h(t) = ((1+t)/2)^3 of t = cos(angle to the mirror direction): 1 at the
    mirror direction, 0 opposite, never negative; a cubic, so SH degree 3 holds it exactly
    (no ringing). Half maximum at ~54 deg: a broad, soft highlight."""
    return ((1.0 + np.asarray(t, dtype=np.float64)) / 2.0) ** 3


def _lobe_band_weights() -> np.ndarray:
    """Funk-Hecke weights lambda_l = 2 pi int_{-1}^{1} h(t) P_l(t) dt, l = 0..3 (f64[4])."""
    from numpy.polynomial import legendre

    t, w = legendre.leggauss(16)
    return np.array([2 * np.pi * np.sum(w * lobe(t) * legendre.legval(t, np.eye(4)[l]))
                     for l in range(4)])


def specular_sh(normals: np.ndarray, spec_rgb: np.ndarray,
                light_dir: np.ndarray = LIGHT_DIR) -> np.ndarray:
    """SH (INRIA basis, degree 3) of the view-dependent highlight

        delta_colour(d) = max(n.L, 0) * spec_rgb * h(-d . R),   R = 2 (n.L) n - L,

    d = camera -> Gaussian direction (so -d points at the camera: the highlight peaks when
    the camera sits in the mirror direction R of the light L about the normal n).
    normals f[N,3] unit, spec_rgb f[N,3] (peak colour added, display units), light_dir f[3].
    Returns f64[N,16,3]; its DC band is the highlight's average over all views (1/4 peak).
    """
    n = np.asarray(normals, dtype=np.float64)
    light = np.asarray(light_dir, dtype=np.float64)
    light = light / np.linalg.norm(light)
    ndl = n @ light
    mirror = 2.0 * ndl[:, None] * n - light
    coeff = sh_basis(-mirror, 3) * _lobe_band_weights()[_SH_BAND]  # [N,16]
    amp = np.maximum(ndl, 0.0)[:, None] * np.asarray(spec_rgb, dtype=np.float64)
    return coeff[:, :, None] * amp[:, None, :]


# --------------------------------------------------------------------------- procedural

@dataclass(frozen=True)
class Finish:
    """Appearance of one procedural part: base colour seen away from the highlight and the
    colour added at the highlight peak (display/sRGB-ish values).

    texture: optional per-point base colour, object-frame points f64[k,3] (m) -> f64[k,3] sRGB
    in [0,1]; it replaces ``base`` on that part (``base`` stays the part's mean colour, used
    for the mesh's face colours). The highlight ``spec`` stays one colour per part."""

    base: tuple[float, float, float]
    spec: tuple[float, float, float]
    texture: Callable[[np.ndarray], np.ndarray] | None = None


def _metal(f0_linear, env: float = 0.45, gloss: float = 1.0) -> Finish:
    """Stylised polished metal from its linear reflectance F0: the peak is a white light's
    mirror image, srgb(F0); away from it the metal mirrors a dim environment already tinted by
    the metal itself (one inter-reflection), srgb(F0^2 * env). Lobe interpolates in sRGB.
    gloss in (0, 1] scales the highlight (< 1: a satin / brushed finish, peak below srgb(F0))."""
    f0 = np.asarray(f0_linear, dtype=np.float64)
    base = linear_to_srgb(f0 * f0 * env)
    peak = linear_to_srgb(f0)
    return Finish(tuple(base), tuple(gloss * (peak - base)))


GOLD_F0 = (1.0, 0.766, 0.336)       # linear reflectance of gold
SILVER_F0 = (0.972, 0.960, 0.915)   # linear reflectance of silver
GOLD = _metal(GOLD_F0)              # base ~ (0.70, 0.55, 0.25) sRGB
SILVER = _metal(SILVER_F0)          # base ~ (0.69, 0.68, 0.62), peak ~ (0.99, 0.98, 0.96)
# satin silver: base ~ (0.60, 0.59, 0.55), peak ~ (0.74, 0.73, 0.69): half the contrast of SILVER
BRUSHED_SILVER = _metal(SILVER_F0, env=0.32, gloss=0.4)


def _dielectric(base, white: float) -> Finish:
    """Gem/bead: a white highlight blended 'screen'-like, peak = base + white * (1 - base),
    so the peak never exceeds 1."""
    b = np.asarray(base, dtype=np.float64)
    return Finish(tuple(b), tuple(white * (1.0 - b)))


GEMS = tuple(_dielectric(c, 0.35) for c in (
    (0.80, 0.05, 0.15),   # ruby
    (0.08, 0.20, 0.78),   # sapphire
    (0.05, 0.62, 0.28),   # emerald
    (0.58, 0.22, 0.78),   # amethyst
    (0.95, 0.70, 0.10),   # citrine
    (0.35, 0.80, 0.88),   # aquamarine
))
# natural stones of the ``beaded`` kind (sRGB mean colours; each bead varies around its stone)
STONES = (
    (0.50, 0.33, 0.16),   # tiger's eye
    (0.09, 0.09, 0.10),   # onyx
    (0.24, 0.31, 0.45),   # lapis, blue-grey
    (0.80, 0.66, 0.66),   # rose quartz
)
BEADS = tuple(_dielectric(c, 0.2) for c in STONES)
JADE = (0.30, 0.55, 0.38)          # sRGB, natural mid jade green
SMOKY_GLASS = (0.22, 0.20, 0.18)   # sRGB, smoky quartz-coloured glass
CORD = _dielectric((0.12, 0.10, 0.09), 0.05)

BAND_WIDTH = 0.007       # m along the axis
BAND_THICKNESS = 0.003   # m radially
_SECTIONS = 256          # angular segments of revolved bands (chord error ~3 um at 34 mm)


def _coloured(mesh, finish: Finish):
    """Give a trimesh part its base colour as face colours (read by the shared sampler)."""
    rgb = np.clip(np.round(np.asarray(finish.base) * 255), 0, 255)
    mesh.visual.face_colors = np.append(rgb, 255).astype(np.uint8)
    return mesh, finish


def _band(inner_radius: float, width=BAND_WIDTH, thickness=BAND_THICKNESS, corner=0.0012):
    """Bangle band: a rounded rectangle profile in (r, z) revolved about +z, outward normals.
    Inner face at r = inner_radius, z in [-width/2, width/2]."""
    import trimesh

    r0, r1, hz = inner_radius, inner_radius + thickness, width / 2
    corner = min(corner, thickness / 2, hz)
    centres = [(r1 - corner, -hz + corner, -0.5), (r1 - corner, hz - corner, 0.0),
               (r0 + corner, hz - corner, 0.5), (r0 + corner, -hz + corner, 1.0)]
    profile = []
    for cr, cz, start in centres:  # counter-clockwise in (r, z), 8 segments per corner
        a = np.pi * (start + np.linspace(0, 0.5, 9))
        profile += list(zip(cr + corner * np.cos(a), cz + corner * np.sin(a)))
    profile.append(profile[0])
    mesh = trimesh.creation.revolve(np.array(profile), sections=_SECTIONS)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def _radial_frame(angle: float, radius: float, z: float = 0.0) -> np.ndarray:
    """f64[4,4] placing local +z along the outward radial direction at (angle, radius, z)."""
    c, s = math.cos(angle), math.sin(angle)
    t = np.eye(4)
    t[:3, 0], t[:3, 1], t[:3, 2] = (0, 0, -1), (-s, c, 0), (c, s, 0)  # right-handed
    t[:3, 3] = (radius * c, radius * s, z)
    return t


def _gold_bangle(inner_radius, seed=0):
    return [_coloured(_band(inner_radius), GOLD)]


def _silver_bangle(inner_radius, seed=0):
    return [_coloured(_band(inner_radius), SILVER)]


def _brushed(finish: Finish, seed: int) -> Finish:
    """``finish`` with faint circumferential brush lines: the base colour varies by ~+-3 %
    with the axial coordinate z only (lines run around the band), 0.1-0.4 mm periods."""
    rng = np.random.default_rng([seed, 7])
    freq = 2 * np.pi / rng.uniform(1e-4, 4e-4, 12)   # rad/m
    phase = rng.uniform(0, 2 * np.pi, 12)
    base = np.asarray(finish.base)

    def texture(points):
        lines = np.sin(points[:, 2:3] * freq + phase).mean(1)   # f64[k], std ~0.2
        return np.clip(base * (1.0 + 0.12 * lines[:, None]), 0.0, 1.0)

    return Finish(finish.base, finish.spec, texture)


def _brushed_silver(inner_radius, seed=0):
    return [_coloured(_band(inner_radius), _brushed(BRUSHED_SILVER, seed))]


def _stone_bangle(inner_radius, seed=0, count: int = 16, stone_r: float = 0.0018):
    """Gold band + ``count`` faceted stones (flattened icospheres) in gold bezel cups."""
    import trimesh

    parts = [_coloured(_band(inner_radius), GOLD)]
    outer = inner_radius + BAND_THICKNESS
    for i in range(count):
        a = 2 * np.pi * i / count
        bezel = trimesh.creation.annulus(stone_r * 0.9, stone_r * 1.2, height=0.0012,
                                         transform=_radial_frame(a, outer + 0.0004))
        stone = trimesh.creation.icosphere(subdivisions=1, radius=stone_r)
        stone.apply_scale((1.0, 1.0, 0.7))  # cabochon-ish, flatter radially
        stone.apply_transform(_radial_frame(a, outer + 0.0008))
        parts += [_coloured(bezel, GOLD), _coloured(stone, GEMS[i % len(GEMS)])]
    return parts


def bead_count(inner_radius: float, bead_r: float) -> int:
    """Most beads of radius bead_r (m) that fit, touching or nearly (gap < one bead's share of
    the circumference), on a ring whose inner tangent circle has radius inner_radius (m):
    centres on radius R = inner_radius + bead_r, neighbours 2 R sin(pi / count) >= 2 bead_r."""
    return max(3, int(math.floor(math.pi / math.asin(bead_r / (inner_radius + bead_r)))))


def _vary(rgb, rng, hue: float, sat: float, val: float) -> np.ndarray:
    """f64[3] sRGB: rgb with its HSV hue shifted by U(-hue, hue) turns and saturation / value
    scaled by 1 + U(-sat, sat) / 1 + U(-val, val)."""
    h, s, v = colorsys.rgb_to_hsv(*rgb)
    dh, ds, dv = rng.uniform(-1, 1, 3) * (hue, sat, val)
    out = colorsys.hsv_to_rgb((h + dh) % 1.0, min(s * (1 + ds), 1.0), min(v * (1 + dv), 1.0))
    return np.array(out)


def _mottled(base, centre, scale: float, amount: float, rng) -> Callable:
    """Per-point texture (see ``Finish.texture``) of one bead: base f64[3] sRGB times
    1 + amount * m(p), m a cheap deterministic 3D noise of the point p relative to the bead
    centre f64[3] (m): the mean of 6 plane waves with random directions, phases and periods
    of 1-2.5 x scale (m), so low-frequency blotches; |m| <= 1, std ~0.3."""
    dirs = rng.normal(size=(6, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    k = dirs * (2 * np.pi / (scale * rng.uniform(1.0, 2.5, 6)))[:, None]   # rad/m
    phase = rng.uniform(0, 2 * np.pi, 6)
    base, centre = np.asarray(base, dtype=np.float64), np.asarray(centre, dtype=np.float64)

    def texture(points):
        m = np.sin((points - centre) @ k.T + phase).mean(1)
        return np.clip(base * (1.0 + amount * m[:, None]), 0.0, 1.0)

    return texture


def _cord(centre_r: float, count: int, bead_r: float, radius: float = 0.0005,
          depth: float = 0.0008) -> list:
    """Thin dark cord (tube of ``radius`` m on the circle of radius centre_r about +z) in
    ``count`` arcs, one between each pair of neighbouring beads, each reaching ``depth`` m
    into both beads: no cord inside a bead to show through its surfels."""
    import trimesh

    t = np.linspace(0.0, 2 * np.pi, 13)   # counter-clockwise in (r, z): outward normals
    profile = np.c_[centre_r + radius * np.cos(t), radius * np.sin(t)]
    half = 2 * math.asin(min(bead_r / (2 * centre_r), 1.0)) - depth / centre_r   # rad
    span = 2 * np.pi / count - 2 * half
    parts = []
    for i in range(count):
        a = 2 * np.pi * i / count + half
        rot = trimesh.transformations.rotation_matrix(a, (0.0, 0.0, 1.0))
        arc = trimesh.creation.revolve(profile, angle=span,
                                       sections=max(2, int(math.ceil(span / 0.05))),
                                       transform=rot)
        parts.append(_coloured(arc, CORD))
    return parts


def _bead_ring(inner_radius, seed, *, bead_r, colours, white, vary, mottle, salt,
               count=None):
    """Spherical beads on a thin dark cord (``_cord``); the beads' inner tangent circle has
    radius inner_radius (m). count: None = as many as touch (``bead_count``). Bead i's colour:
    ``colours[i % len(colours)]`` (sRGB) varied by ``_vary(*vary)`` and mottled by ``mottle``
    (fraction), drawn from a generator seeded by (seed, salt); highlight _dielectric(white)."""
    import trimesh

    count = bead_count(inner_radius, bead_r) if count is None else count
    rng = np.random.default_rng([seed, salt])
    centre_r = inner_radius + bead_r
    parts = _cord(centre_r, count, bead_r)
    for i in range(count):
        a = 2 * np.pi * i / count
        centre = (centre_r * math.cos(a), centre_r * math.sin(a), 0.0)
        bead = trimesh.creation.icosphere(subdivisions=3, radius=bead_r)
        bead.apply_translation(centre)
        f = _dielectric(_vary(colours[i % len(colours)], rng, *vary), white)
        tex = _mottled(f.base, centre, 2 * bead_r, mottle, rng)
        parts.append(_coloured(bead, Finish(f.base, f.spec, tex)))
    return parts


def _beaded(inner_radius, seed=0):
    """24 natural-stone beads (tiger's eye, onyx, lapis, rose quartz in turn, 7 mm) on a cord."""
    return _bead_ring(inner_radius, seed, bead_r=0.0035, colours=STONES, white=0.2,
                      vary=(0.015, 0.10, 0.10), mottle=0.10, salt=1, count=24)


def _jade_beads(inner_radius, seed=0):
    """9 mm jade beads, as many as touch around the wrist, each its own green, mottled."""
    return _bead_ring(inner_radius, seed, bead_r=0.0045, colours=(JADE,), white=0.25,
                      vary=(0.025, 0.12, 0.12), mottle=0.08, salt=2)


def _glass_beads(inner_radius, seed=0):
    """8 mm smoky glass beads: dark, slightly varied tint, strong white highlight."""
    return _bead_ring(inner_radius, seed, bead_r=0.004, colours=(SMOKY_GLASS,), white=0.6,
                      vary=(0.02, 0.15, 0.10), mottle=0.04, salt=3)


_PROC_OPACITY = 0.95
_PROC_THICKNESS_RATIO = 0.1
_BUILDERS = {"gold_bangle": _gold_bangle, "stone_bangle": _stone_bangle,
             "silver_bangle": _silver_bangle, "beaded": _beaded,
             "brushed_silver": _brushed_silver, "jade_beads": _jade_beads,
             "glass_beads": _glass_beads}
BRACELET_KINDS = tuple(_BUILDERS)


def procedural_bracelet(kind: str, *, inner_radius: float = 0.034, n: int = 20000,
                        seed: int = 0) -> Gaussians:
    """A built-in bracelet as n Gaussians, metres, axis +z, centred at the origin, SH degree 3
    (base colour, per point where a part's Finish has a texture, + the ``specular_sh``
    highlight of ``LIGHT_DIR``). Kinds: BRACELET_KINDS. seed: the surface sampling and the
    per-bead colours of the bead kinds (deterministic)."""
    if kind not in _BUILDERS:
        raise SplatError(f"unknown bracelet kind {kind!r}; valid kinds: "
                         f"{', '.join(BRACELET_KINDS)}")
    if not (math.isfinite(inner_radius) and 0.005 <= inner_radius <= 0.2):
        raise SplatError(f"inner_radius must be in [0.005, 0.2] m, got {inner_radius}")
    _check_args(n, _PROC_OPACITY, _PROC_THICKNESS_RATIO)
    meshes, finishes = zip(*_BUILDERS[kind](float(inner_radius), seed=seed))
    s = _sample_parts(list(meshes), int(n), seed)  # same sampler as mesh_to_gaussians
    g = _surfels_to_gaussians(s.points, s.normals, s.rgb, np.full(n, _PROC_OPACITY),
                              math.sqrt(s.area / n), _PROC_THICKNESS_RATIO)
    base = np.array([f.base for f in finishes])[s.part]  # f64[n,3] exact (face colours are uint8)
    spec = np.array([f.spec for f in finishes])[s.part]  # f64[n,3]
    for i, f in enumerate(finishes):
        if f.texture is not None and (sel := s.part == i).any():
            base[sel] = f.texture(s.points[sel])
    sh = specular_sh(s.normals, spec)
    sh[:, 0, :] += rgb_to_sh_dc(base)
    g.sh = sh.astype(np.float32)
    return g.validate()
