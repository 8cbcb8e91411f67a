"""Gaussian container and 3DGS PLY I/O (INRIA layout).

Conventions (shared by every stage that touches splats):

* Units are metres; a bracelet's object frame has its axis along +z, centred at the origin.
* ``means``       f32[N,3]   m, object frame
* ``log_scales``  f32[N,3]   natural log of the per-axis standard deviation in m
* ``quats``       f32[N,4]   wxyz, unit (rotation local -> object frame)
* ``opacity_logit`` f32[N]   logit of opacity in (0, 1)
* ``sh``          f32[N,K,3] real SH coefficients, K = (deg+1)^2, ``sh[:, 0]`` is the DC band;
                             colour(d) = 0.5 + sum_k sh[:, k] * Y_k(d) (INRIA ``eval_sh``),
                             d = unit direction from the camera centre to the Gaussian,
                             expressed in the object frame.
* ``normals``     f32[N,3] or None (only if present in the file / known).

PLY layout (binary little-endian, one ``vertex`` element, all float32), in this order:
``x y z [nx ny nz] f_dc_0..2 [f_rest_0..M-1] opacity scale_0..2 rot_0..3`` where
M = 3*(K-1) and f_rest is channel-major: ``f_rest[c*(K-1) + (k-1)] = sh[:, k, c]``
(INRIA ``save_ply``: ``features_rest.transpose(1, 2).flatten(1)``).

Only stdlib and numpy at module top: plyfile is imported inside the I/O functions.
"""

from __future__ import annotations

import hashlib
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

SH_C0 = 0.28209479177387814  # Y_0^0 = 1 / (2 sqrt(pi))
_SH_C1 = 0.4886025119029199
_SH_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005,
          -1.0925484305920792, 0.5462742152960396)
_SH_C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154,
          -0.4570457994644658, 1.445305721320277, -0.5900435899266435)

UNIT_TO_METRES = {"m": 1.0, "cm": 0.01, "mm": 0.001}
REQUIRED_FIELDS = ("x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
                   "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3")
NORMAL_FIELDS = ("nx", "ny", "nz")
_REST_COUNT_TO_DEGREE = {0: 0, 9: 1, 24: 2, 45: 3}
_QUAT_UNIT_TOL = 1e-6  # |‖q‖-1| below this is left untouched (keeps float32 round-trips bitwise)
_ARRAY_KEYS = ("means", "log_scales", "quats", "opacity_logit", "sh")


class SplatError(ValueError):
    """User-facing error about Gaussian data or a splat file (one clear line)."""


# --------------------------------------------------------------------------- small helpers

def rgb_to_sh_dc(rgb: np.ndarray) -> np.ndarray:
    """f[...,3] display colour in [0,1] -> f[...,3] SH DC coefficient (f_dc)."""
    return (np.asarray(rgb, dtype=np.float64) - 0.5) / SH_C0


def sh_dc_to_rgb(dc: np.ndarray) -> np.ndarray:
    """f[...,3] SH DC coefficient -> f[...,3] view-averaged colour (not clamped)."""
    return 0.5 + SH_C0 * np.asarray(dc, dtype=np.float64)


def logit(p: np.ndarray | float) -> np.ndarray:
    """Inverse sigmoid; p in (0, 1)."""
    p = np.asarray(p, dtype=np.float64)
    return np.log(p) - np.log1p(-p)


def sigmoid(x: np.ndarray | float) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-np.asarray(x, dtype=np.float64)))


def degree_from_k(k: int) -> int:
    """Number of SH coefficients per channel K=(deg+1)^2 -> degree 0..3."""
    deg = math.isqrt(int(k)) - 1
    if k < 1 or (deg + 1) ** 2 != k or deg > 3:
        raise SplatError(f"SH band count K={k} is not (deg+1)^2 for a degree 0..3")
    return deg


def sh_basis(dirs: np.ndarray, degree: int) -> np.ndarray:
    """Real SH basis exactly as INRIA's ``eval_sh`` uses it (same signs and order).

    dirs: f[M,3] unit directions (object frame). Returns f64[M,(degree+1)^2] so that
    colour = 0.5 + basis @ sh[i] for one Gaussian. The basis is orthonormal on the sphere.
    """
    d = np.asarray(dirs, dtype=np.float64).reshape(-1, 3)
    x, y, z = d[:, 0], d[:, 1], d[:, 2]
    cols = [np.full_like(x, SH_C0)]
    if degree > 0:
        cols += [-_SH_C1 * y, _SH_C1 * z, -_SH_C1 * x]
    if degree > 1:
        xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
        c2 = _SH_C2
        cols += [c2[0] * xy, c2[1] * yz, c2[2] * (2 * zz - xx - yy), c2[3] * xz, c2[4] * (xx - yy)]
    if degree > 2:
        c3 = _SH_C3
        cols += [c3[0] * y * (3 * xx - yy), c3[1] * xy * z, c3[2] * y * (4 * zz - xx - yy),
                 c3[3] * z * (2 * zz - 3 * xx - 3 * yy), c3[4] * x * (4 * zz - xx - yy),
                 c3[5] * z * (xx - yy), c3[6] * x * (xx - 3 * yy)]
    return np.stack(cols, axis=1)


def _f32(a) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(a, dtype=np.float32))


def _normalise_quats(q: np.ndarray, where: str) -> np.ndarray:
    """f32[N,4] wxyz -> unit f32[N,4]; rows already unit within 1e-6 are kept bit-for-bit."""
    norm = np.linalg.norm(q.astype(np.float64), axis=1)
    bad = ~(norm > 1e-12)
    if bad.any():
        raise SplatError(f"{where}: {int(bad.sum())} zero-norm quaternion(s) (rot_0..3 all zero)")
    fix = np.abs(norm - 1.0) > _QUAT_UNIT_TOL
    if not fix.any():
        return q
    out = q.copy()
    out[fix] = (q[fix].astype(np.float64) / norm[fix, None]).astype(np.float32)
    return out


# --------------------------------------------------------------------------- container

@dataclass
class Gaussians:
    """A set of 3D Gaussians in one object frame (see the module docstring for units)."""

    means: np.ndarray          # f32[N,3] m, object frame
    log_scales: np.ndarray     # f32[N,3] natural log of std-dev in m (local axes)
    quats: np.ndarray          # f32[N,4] wxyz, unit, local -> object frame
    opacity_logit: np.ndarray  # f32[N] logit(opacity)
    sh: np.ndarray             # f32[N,K,3], K=(deg+1)^2, sh[:,0] is the DC band
    normals: np.ndarray | None = None  # f32[N,3] object frame, if known

    def __post_init__(self) -> None:
        for key in _ARRAY_KEYS:
            setattr(self, key, _f32(getattr(self, key)))
        if self.normals is not None:
            self.normals = _f32(self.normals)

    @property
    def n(self) -> int:
        return int(self.means.shape[0]) if self.means.ndim >= 1 else 0

    @property
    def degree(self) -> int:
        if self.sh.ndim != 3:
            raise SplatError(f"sh must be f32[N,K,3], got shape {self.sh.shape}")
        return degree_from_k(self.sh.shape[1])

    def validate(self) -> "Gaussians":
        """Check shapes, finiteness and quaternions; returns self, raises SplatError."""
        n = self.n
        if n == 0:
            raise SplatError("zero Gaussians")
        expected = {"means": (n, 3), "log_scales": (n, 3), "quats": (n, 4), "opacity_logit": (n,)}
        for key, shape in expected.items():
            if getattr(self, key).shape != shape:
                raise SplatError(f"{key} has shape {getattr(self, key).shape}, expected {shape}")
        if self.sh.ndim != 3 or self.sh.shape[0] != n or self.sh.shape[2] != 3:
            raise SplatError(f"sh has shape {self.sh.shape}, expected ({n}, K, 3)")
        self.degree  # noqa: B018 - raises on a bad K
        if self.normals is not None and self.normals.shape != (n, 3):
            raise SplatError(f"normals has shape {self.normals.shape}, expected {(n, 3)}")
        for key, arr in self.as_arrays().items():
            bad = int(np.count_nonzero(~np.isfinite(arr)))
            if bad:
                raise SplatError(f"{key} has {bad} non-finite value(s) (NaN/inf)")
        qn = np.linalg.norm(self.quats.astype(np.float64), axis=1)
        if (qn <= 1e-12).any():
            raise SplatError(f"{int((qn <= 1e-12).sum())} zero-norm quaternion(s)")
        return self

    def scaled(self, s: float) -> "Gaussians":
        """Uniform scale about the origin: means*s, log_scales+log(s)."""
        s = float(s)
        if not (math.isfinite(s) and s > 0):
            raise SplatError(f"scale must be a finite positive number, got {s}")
        return Gaussians(self.means * np.float32(s), self.log_scales + np.float32(math.log(s)),
                         self.quats.copy(), self.opacity_logit.copy(), self.sh.copy(),
                         None if self.normals is None else self.normals.copy())

    def take(self, idx) -> "Gaussians":
        """Subset by an index array or boolean mask."""
        return Gaussians(self.means[idx], self.log_scales[idx], self.quats[idx],
                         self.opacity_logit[idx], self.sh[idx],
                         None if self.normals is None else self.normals[idx])

    def as_arrays(self) -> dict[str, np.ndarray]:
        d = {key: getattr(self, key) for key in _ARRAY_KEYS}
        if self.normals is not None:
            d["normals"] = self.normals
        return d

    @classmethod
    def from_arrays(cls, d: dict) -> "Gaussians":
        """Inverse of as_arrays (copies, so the result never aliases the inputs)."""
        missing = [key for key in _ARRAY_KEYS if key not in d]
        if missing:
            raise SplatError(f"Gaussian arrays missing keys: {', '.join(missing)}")
        normals = d.get("normals")
        return cls(*(np.array(d[key], dtype=np.float32) for key in _ARRAY_KEYS),
                   normals=None if normals is None else np.array(normals, dtype=np.float32))


def concat(parts: list[Gaussians]) -> Gaussians:
    """Concatenate Gaussian sets; SH is zero-padded to the highest degree; normals kept
    only if every part has them."""
    if not parts:
        raise SplatError("concat() needs at least one Gaussian set")
    k = max(p.sh.shape[1] for p in parts)
    sh = [np.pad(p.sh, ((0, 0), (0, k - p.sh.shape[1]), (0, 0))) for p in parts]
    normals = None
    if all(p.normals is not None for p in parts):
        normals = np.concatenate([p.normals for p in parts])
    return Gaussians(np.concatenate([p.means for p in parts]),
                     np.concatenate([p.log_scales for p in parts]),
                     np.concatenate([p.quats for p in parts]),
                     np.concatenate([p.opacity_logit for p in parts]),
                     np.concatenate(sh), normals)


def eval_sh_rgb(g: Gaussians, dirs: np.ndarray) -> np.ndarray:
    """Colour of each Gaussian seen along its own view direction, like INRIA's renderer.

    dirs: f[N,3] unit, camera -> Gaussian, object frame. Returns f64[N,3], clamped at 0.
    """
    basis = sh_basis(dirs, g.degree)  # f64[N,K]
    return np.maximum(np.einsum("nk,nkc->nc", basis, g.sh.astype(np.float64)) + 0.5, 0.0)


def content_fingerprint(g: Gaussians) -> str:
    """sha256 hex of the arrays (names, dtypes, shapes and bytes), for tests and caching."""
    h = hashlib.sha256()
    for key, arr in g.as_arrays().items():
        a = np.ascontiguousarray(arr, dtype="<f4")
        h.update(f"{key}:{a.dtype.str}:{a.shape};".encode())
        h.update(a.tobytes())
    return h.hexdigest()


# --------------------------------------------------------------------------- PLY I/O

def ply_property_names(degree: int, normals: bool) -> list[str]:
    """Vertex property names in INRIA order for a given SH degree and normals presence."""
    names = ["x", "y", "z"] + (list(NORMAL_FIELDS) if normals else [])
    names += [f"f_dc_{i}" for i in range(3)]
    names += [f"f_rest_{i}" for i in range(3 * ((degree + 1) ** 2 - 1))]
    names += ["opacity"] + [f"scale_{i}" for i in range(3)] + [f"rot_{i}" for i in range(4)]
    return names


def _unit_factor(units: str, scale: float) -> float:
    if units not in UNIT_TO_METRES:
        raise SplatError(f"unknown units {units!r}; use one of {', '.join(UNIT_TO_METRES)}")
    scale = float(scale)
    if not (math.isfinite(scale) and scale > 0):
        raise SplatError(f"scale must be a finite positive number, got {scale}")
    return UNIT_TO_METRES[units] * scale


def ply_comments(path) -> list[str]:
    """The header comment lines of a PLY file (``comment`` removed); its data is not read."""
    path = Path(path)
    out = []
    with open(path, "rb") as f:
        for _ in range(10000):            # a header is a few dozen lines
            line = f.readline()
            if not line or line.strip() == b"end_header":
                break
            if line.startswith(b"comment "):
                out.append(line[8:].decode("utf-8", "replace").rstrip("\r\n"))
    return out


def _read_vertex_element(path: Path):
    """plyfile 'vertex' element of a PLY file, SplatError on any read problem."""
    import plyfile

    if not path.is_file():
        raise SplatError(f"splat file not found: {path}")
    try:
        ply = plyfile.PlyData.read(str(path))
    except Exception as exc:  # plyfile raises several types for malformed files
        raise SplatError(f"{path}: not a readable PLY file ({type(exc).__name__}: {exc})") from exc
    names = [e.name for e in ply.elements]
    if "vertex" not in names:
        raise SplatError(f"{path}: PLY has no 'vertex' element (elements: {names})")
    return ply["vertex"]


def _rest_field_names(path: Path, names: list[str]) -> list[str]:
    """f_rest_* names sorted by index; checks contiguity and a valid count (0/9/24/45)."""
    rest = [nm for nm in names if nm.startswith("f_rest_")]
    try:
        idx = sorted(int(nm[len("f_rest_"):]) for nm in rest)
    except ValueError as exc:
        raise SplatError(f"{path}: malformed f_rest property name ({exc})") from exc
    if len(rest) not in _REST_COUNT_TO_DEGREE or idx != list(range(len(rest))):
        raise SplatError(f"{path}: {len(rest)} f_rest fields (indices {idx[:3]}...) do not "
                         f"form SH degree 1..3 (need f_rest_0..M-1 with M in 9/24/45)")
    return [f"f_rest_{i}" for i in idx]


def _check_finite(path: Path, cols: dict[str, np.ndarray]) -> None:
    bad = {nm: int(np.count_nonzero(~np.isfinite(c))) for nm, c in cols.items()}
    bad = {nm: c for nm, c in bad.items() if c}
    if bad:
        fields = ", ".join(sorted(bad))
        raise SplatError(f"{path}: {sum(bad.values())} non-finite value(s) (NaN/inf) in {fields}")


def read_ply(path, *, units: str = "m", scale: float = 1.0) -> Gaussians:
    """Read an INRIA-layout 3DGS PLY (full or reduced) into metres of the object frame.

    units in {"m","cm","mm"}: coordinates are converted to metres and then multiplied by
    ``scale`` (means *= k, log_scales += log k). Quaternions are normalised (rows already
    unit within 1e-6 are kept as stored). Raises SplatError for missing fields, NaN/inf,
    zero vertices or a bad f_rest count.
    """
    k = _unit_factor(units, scale)
    path = Path(path)
    vertex = _read_vertex_element(path)
    names = [p.name for p in vertex.properties]
    missing = [f for f in REQUIRED_FIELDS if f not in names]
    if missing:
        raise SplatError(f"{path}: not a 3DGS PLY, missing vertex properties: "
                         f"{', '.join(missing)}")
    rest_names = _rest_field_names(path, names)
    n = int(vertex.count)
    if n == 0:
        raise SplatError(f"{path}: zero Gaussians (the 'vertex' element is empty)")
    has_normals = all(f in names for f in NORMAL_FIELDS)
    wanted = list(REQUIRED_FIELDS) + rest_names + (list(NORMAL_FIELDS) if has_normals else [])
    cols = {nm: np.asarray(vertex.data[nm], dtype=np.float32) for nm in wanted}
    _check_finite(path, cols)

    def stack(fields):  # -> f32[N,len(fields)]
        return np.stack([cols[f] for f in fields], axis=1)

    means = stack(("x", "y", "z"))
    log_scales = stack(("scale_0", "scale_1", "scale_2"))
    quats = _normalise_quats(stack(("rot_0", "rot_1", "rot_2", "rot_3")), str(path))
    deg = _REST_COUNT_TO_DEGREE[len(rest_names)]
    kk = (deg + 1) ** 2
    sh = np.empty((n, kk, 3), dtype=np.float32)
    sh[:, 0, :] = stack(("f_dc_0", "f_dc_1", "f_dc_2"))
    if deg:
        # channel-major in the file: [N, 3, K-1] -> [N, K-1, 3]
        sh[:, 1:, :] = stack(rest_names).reshape(n, 3, kk - 1).transpose(0, 2, 1)
    if k != 1.0:
        means = means * np.float32(k)
        log_scales = log_scales + np.float32(math.log(k))
    normals = stack(NORMAL_FIELDS) if has_normals else None
    return Gaussians(means, log_scales, quats, cols["opacity"].copy(), sh, normals)


def _ply_columns(g: Gaussians) -> dict[str, np.ndarray]:
    """Property name -> f32[N] column, INRIA layout."""
    cols = {}
    for i, c in enumerate("xyz"):
        cols[c] = g.means[:, i]
    if g.normals is not None:
        for i, nm in enumerate(NORMAL_FIELDS):
            cols[nm] = g.normals[:, i]
    for i in range(3):
        cols[f"f_dc_{i}"] = g.sh[:, 0, i]
    rest = g.sh[:, 1:, :].transpose(0, 2, 1).reshape(g.n, -1)  # [N, 3*(K-1)] channel-major
    for j in range(rest.shape[1]):
        cols[f"f_rest_{j}"] = rest[:, j]
    cols["opacity"] = g.opacity_logit
    for i in range(3):
        cols[f"scale_{i}"] = g.log_scales[:, i]
    for i in range(4):
        cols[f"rot_{i}"] = g.quats[:, i]
    return cols


def write_ply(g: Gaussians, path, comments=()) -> None:
    """Write binary little-endian PLY in INRIA layout (normals only if present, f_rest only
    if degree > 0), with header comment lines ``comments``. Atomic: written to ``<path>.tmp``
    then renamed."""
    import plyfile

    g.validate()
    path = Path(path)
    names = ply_property_names(g.degree, g.normals is not None)
    cols = _ply_columns(g)
    arr = np.empty(g.n, dtype=[(nm, "<f4") for nm in names])
    for nm in names:
        arr[nm] = cols[nm]
    element = plyfile.PlyElement.describe(arr, "vertex")
    tmp = path.with_name(path.name + ".tmp")
    plyfile.PlyData([element], text=False, byte_order="<",
                    comments=list(comments)).write(str(tmp))
    os.replace(tmp, path)


def from_view(view) -> Gaussians:
    """The Gaussians of a `splat` artifact (an Inputs view or any mapping of zarr arrays)."""
    return Gaussians.from_arrays({key: view[key][:] for key in _ARRAY_KEYS})
