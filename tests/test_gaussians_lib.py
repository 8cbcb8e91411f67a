"""Tests of stages/splat/gaussians.py (container, PLY I/O) and stages/splat/_bracelets.py (mesh ->
Gaussians, procedural bracelets). CPU only, fast. Real sample data is read (never copied)
from ../shared/data/ next to the repository; those tests skip when it is absent."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from stages.splat._bracelets import (
    BAND_THICKNESS,
    BRACELET_KINDS,
    GOLD,
    LIGHT_DIR,
    bracelet_axis,
    convert_mesh,
    linear_to_srgb,
    load_mesh,
    load_parts,
    lobe,
    mesh_to_gaussians,
    procedural_bracelet,
    specular_sh,
    srgb_to_linear,
)
from stages.splat.gaussians import (
    SH_C0,
    Gaussians,
    SplatError,
    content_fingerprint,
    eval_sh_rgb,
    ply_property_names,
    read_ply,
    sh_basis,
    sh_dc_to_rgb,
    write_ply,
)

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
DONUT = DATA / "splats" / "gshairlod_donut_fused_sh0.ply"
INRIA = DATA / "splats" / "kacytran_try_iter7000_point_cloud.ply"
CUFF = DATA / "meshes" / "sketchfab_rowley_bracelet_cuff.glb"
WATCH = DATA / "meshes" / "webarrocks_watchCasio.glb"
PLACEHOLDER = DATA / "meshes" / "webarrocks_wristPlaceHolder.glb"


def need(path: Path) -> Path:
    if not path.is_file():
        pytest.skip(f"sample data not available: {path}")
    return path


def raw_vertex(path):
    import plyfile

    return plyfile.PlyData.read(str(path))["vertex"]


def raw_names(path) -> list[str]:
    return [p.name for p in raw_vertex(path).properties]


def bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float32).view(np.uint32)


def assert_bitwise(g: Gaussians, h: Gaussians) -> None:
    ga, ha = g.as_arrays(), h.as_arrays()
    assert ga.keys() == ha.keys()
    for key in ga:
        assert ga[key].shape == ha[key].shape, key
        assert np.array_equal(bits(ga[key]), bits(ha[key])), key


def random_gaussians(n=7, degree=3, normals=True, seed=1) -> Gaussians:
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    return Gaussians(rng.normal(size=(n, 3)), rng.normal(size=(n, 3)) - 5,
                     q / np.linalg.norm(q, axis=1, keepdims=True), rng.normal(size=n),
                     rng.normal(size=(n, (degree + 1) ** 2, 3)),
                     rng.normal(size=(n, 3)) if normals else None).validate()


def smallest_axis(points: np.ndarray) -> np.ndarray:
    """Independent PCA: eigenvector of the smallest covariance eigenvalue."""
    p = points.astype(np.float64)
    _, v = np.linalg.eigh(np.cov((p - p.mean(0)).T))
    return v[:, 0]


def angle_to_z_deg(axis: np.ndarray) -> float:
    return math.degrees(math.acos(min(1.0, abs(axis[2]) / np.linalg.norm(axis))))


def quat_rotate_z(q: np.ndarray) -> np.ndarray:
    """Image of local +z under wxyz quaternions (third column of the rotation matrix)."""
    w, x, y, z = q.astype(np.float64).T
    return np.stack([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)], 1)


def dist_to_mesh(mesh, pts: np.ndarray, k: int = 24) -> np.ndarray:
    """Upper bound of the point-to-surface distance (exact over k candidate triangles nearest
    by centroid); rtree-free."""
    import trimesh
    from scipy.spatial import cKDTree

    tri = np.asarray(mesh.triangles)
    _, idx = cKDTree(tri.mean(axis=1)).query(pts, k=k)
    rep = np.repeat(pts, k, axis=0)
    cp = trimesh.triangles.closest_point(tri[idx.reshape(-1)], rep)
    return np.linalg.norm(cp - rep, axis=1).reshape(-1, k).min(axis=1)


def hue_bins(rgb: np.ndarray, min_share=0.005, bins=12) -> int:
    """Number of 30-degree hue bins holding >= min_share of the saturated samples."""
    mx, mn = rgb.max(1), rgb.min(1)
    sat = (mx - mn) > 0.15
    r, g, b = rgb[sat].T
    c = (mx - mn)[sat]
    h = np.where(mx[sat] == r, ((g - b) / c) % 6,
                 np.where(mx[sat] == g, (b - r) / c + 2, (r - g) / c + 4)) * 60
    counts = np.bincount((h // (360 / bins)).astype(int) % bins, minlength=bins)
    return int((counts >= min_share * len(rgb)).sum())


# =========================================================================== reading real PLYs

def test_read_donut_reduced_layout():
    g = read_ply(need(DONUT))
    assert g.n == 45624 and g.degree == 0 and g.sh.shape == (45624, 1, 3)
    assert g.normals is None
    for a in g.as_arrays().values():
        assert a.dtype == np.float32 and np.isfinite(a).all()
    assert np.allclose(np.linalg.norm(g.quats, axis=1), 1, atol=1e-6)
    extent = g.means.max(0) - g.means.min(0)
    assert 0.19 < extent[:2].max() < 0.23
    g.validate()


def test_read_inria_full_layout():
    g = read_ply(need(INRIA))
    assert g.n == 9080 and g.degree == 3 and g.sh.shape == (9080, 16, 3)
    assert g.normals is not None and g.normals.shape == (9080, 3)
    assert all(np.isfinite(a).all() for a in g.as_arrays().values())
    assert np.allclose(np.linalg.norm(g.quats, axis=1), 1, atol=1e-6)
    # INRIA channel-major f_rest against the raw file
    v = raw_vertex(INRIA)
    assert len(v.properties) == 62
    assert np.array_equal(g.sh[:, 1, 0], v["f_rest_0"])
    assert np.array_equal(g.sh[:, 2, 0], v["f_rest_1"])
    assert np.array_equal(g.sh[:, 1, 1], v["f_rest_15"])
    assert np.array_equal(g.sh[:, 15, 2], v["f_rest_44"])
    assert np.array_equal(g.sh[:, 0, 2], v["f_dc_2"])


# =========================================================================== round trips

def test_roundtrip_full_layout_bitwise(tmp_path):
    g = read_ply(need(INRIA))
    out = tmp_path / "full.ply"
    write_ply(g, out)
    h = read_ply(out)
    assert_bitwise(g, h)
    assert content_fingerprint(g) == content_fingerprint(h)
    assert raw_names(out) == raw_names(INRIA)


def test_roundtrip_synthetic_sh3_bitwise(tmp_path):
    g = random_gaussians(n=50, degree=3, normals=True)
    write_ply(g, tmp_path / "g.ply")
    assert_bitwise(g, read_ply(tmp_path / "g.ply"))


def test_roundtrip_reduced_layout_stays_reduced(tmp_path):
    g = read_ply(need(DONUT))
    out = tmp_path / "donut.ply"
    write_ply(g, out)
    assert raw_names(out) == raw_names(DONUT)  # same names, same order
    assert ply_property_names(0, False) == raw_names(DONUT)
    h = read_ply(out)
    assert h.normals is None and h.degree == 0
    assert_bitwise(g, h)
    src, new = raw_vertex(DONUT), raw_vertex(out)
    for name in raw_names(DONUT):
        if not name.startswith("rot_"):  # rot_* were normalised on read
            assert np.array_equal(src[name], new[name]), name
    assert new.count == 45624
    with open(out, "rb") as f:
        assert b"format binary_little_endian 1.0" in f.read(200)


@pytest.mark.parametrize("degree", [1, 2, 3])
def test_f_rest_order_is_inria_channel_major(tmp_path, degree):
    n, k = 4, (degree + 1) ** 2
    i, kk, c = np.meshgrid(np.arange(n), np.arange(k), np.arange(3), indexing="ij")
    sh = (1000 * i + 10 * kk + c).astype(np.float32)  # every coefficient distinct
    g = Gaussians(np.zeros((n, 3)), np.zeros((n, 3)), np.tile([1, 0, 0, 0], (n, 1)),
                  np.zeros(n), sh)
    write_ply(g, tmp_path / "o.ply")
    v = raw_vertex(tmp_path / "o.ply")
    rest = [nm for nm in raw_names(tmp_path / "o.ply") if nm.startswith("f_rest_")]
    assert len(rest) == 3 * (k - 1)
    assert np.array_equal(v["f_rest_0"], sh[:, 1, 0])       # R of the first AC coefficient
    assert np.array_equal(v["f_rest_1"], sh[:, 2, 0])       # R of the second
    assert np.array_equal(v[f"f_rest_{k - 1}"], sh[:, 1, 1])  # G starts after all R
    for ch in range(3):
        for band in range(1, k):
            assert np.array_equal(v[f"f_rest_{ch * (k - 1) + band - 1}"], sh[:, band, ch])
    assert np.array_equal(read_ply(tmp_path / "o.ply").sh, sh)


# =========================================================================== bad files

def write_raw(path, fields: dict[str, np.ndarray]) -> Path:
    import plyfile

    n = len(next(iter(fields.values())))
    arr = np.empty(n, dtype=[(nm, "<f4") for nm in fields])
    for nm, col in fields.items():
        arr[nm] = col
    plyfile.PlyData([plyfile.PlyElement.describe(arr, "vertex")]).write(str(path))
    return path


def reduced_fields(n=5) -> dict[str, np.ndarray]:
    f = {nm: np.zeros(n, np.float32) for nm in ply_property_names(0, False)}
    f["rot_0"][:] = 1.0
    return f


def test_missing_required_fields_named(tmp_path):
    f = reduced_fields()
    for i in range(3):
        del f[f"scale_{i}"]
    path = write_raw(tmp_path / "noscale.ply", f)
    with pytest.raises(SplatError) as e:
        read_ply(path)
    msg = str(e.value)
    assert "noscale.ply" in msg and "missing" in msg
    assert all(f"scale_{i}" in msg for i in range(3)) and "opacity" not in msg


def test_nan_values_counted(tmp_path):
    f = reduced_fields(10)
    f["opacity"][[1, 4, 7]] = np.nan
    f["x"][2] = np.inf
    with pytest.raises(SplatError, match=r"4 non-finite.*opacity.*x|4 non-finite.*x.*opacity"):
        read_ply(write_raw(tmp_path / "nan.ply", f))


def test_zero_vertices(tmp_path):
    with pytest.raises(SplatError, match="zero Gaussians"):
        read_ply(write_raw(tmp_path / "empty.ply", reduced_fields(0)))


def test_bad_f_rest_count_and_zero_quat(tmp_path):
    f = reduced_fields()
    f.update({f"f_rest_{i}": np.zeros(5, np.float32) for i in range(10)})
    with pytest.raises(SplatError, match="10 f_rest"):
        read_ply(write_raw(tmp_path / "rest10.ply", f))
    f = reduced_fields()
    f["rot_0"][3] = 0.0
    with pytest.raises(SplatError, match="1 zero-norm quaternion"):
        read_ply(write_raw(tmp_path / "q0.ply", f))


def test_not_found_and_not_a_ply(tmp_path):
    with pytest.raises(SplatError, match="not found"):
        read_ply(tmp_path / "nope.ply")
    (tmp_path / "junk.ply").write_bytes(b"this is not a ply file\n")
    with pytest.raises(SplatError, match="junk.ply"):
        read_ply(tmp_path / "junk.ply")


def test_validate_rejects_bad_data():
    g = random_gaussians(n=5)
    bad_q = g.as_arrays()
    bad_q["quats"] = bad_q["quats"].copy()
    bad_q["quats"][2] = 0
    with pytest.raises(SplatError, match="zero-norm"):
        Gaussians.from_arrays(bad_q).validate()
    nan = g.as_arrays()
    nan["means"] = nan["means"].copy()
    nan["means"][0, 1] = np.nan
    with pytest.raises(SplatError, match="means has 1 non-finite"):
        Gaussians.from_arrays(nan).validate()
    with pytest.raises(SplatError, match="shape"):
        Gaussians(g.means, g.log_scales[:3], g.quats, g.opacity_logit, g.sh).validate()
    with pytest.raises(SplatError, match="K=5"):
        Gaussians(g.means, g.log_scales, g.quats, g.opacity_logit, g.sh[:, :5]).validate()
    with pytest.raises(SplatError, match="zero Gaussians"):
        g.take(np.zeros(5, bool)).validate()
    with pytest.raises(SplatError, match="missing keys: sh"):
        Gaussians.from_arrays({k: v for k, v in g.as_arrays().items() if k != "sh"})


# =========================================================================== units, helpers

def test_units_and_scale():
    m = read_ply(need(DONUT))
    mm = read_ply(DONUT, units="mm")
    assert np.allclose(mm.means, m.means / 1000, rtol=1e-6, atol=0)
    assert np.allclose(mm.log_scales, m.log_scales - math.log(1000), atol=1e-5)
    assert np.array_equal(mm.quats, m.quats) and np.array_equal(mm.sh, m.sh)
    cm2 = read_ply(DONUT, units="cm", scale=2.0)
    assert np.allclose(cm2.means, m.means * 0.02, rtol=1e-6)
    s = m.scaled(0.5)
    assert np.allclose(s.means, m.means * 0.5) and np.allclose(s.log_scales,
                                                               m.log_scales + math.log(0.5))
    with pytest.raises(SplatError, match="unknown units"):
        read_ply(DONUT, units="inch")
    with pytest.raises(SplatError, match="positive"):
        m.scaled(-1)


def test_arrays_fingerprint():
    g = random_gaussians()
    h = Gaussians.from_arrays(g.as_arrays())
    assert content_fingerprint(g) == content_fingerprint(h)
    h.opacity_logit[0] += 1
    assert content_fingerprint(g) != content_fingerprint(h)
    assert "normals" not in random_gaussians(normals=False).as_arrays()


def test_sh_basis_is_orthonormal_and_dc():
    from numpy.polynomial.legendre import leggauss

    x, w = leggauss(24)
    phi = np.linspace(0, 2 * np.pi, 48, endpoint=False)
    th, ph = np.meshgrid(np.arccos(x), phi, indexing="ij")
    wt = (np.repeat(w[:, None], len(phi), 1) * 2 * np.pi / len(phi)).reshape(-1, 1)
    d = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1)
    b = sh_basis(d.reshape(-1, 3), 3)
    assert np.abs(b.T @ (b * wt) - np.eye(16)).max() < 1e-10
    assert np.allclose(b[:, 0], SH_C0)


# =========================================================================== mesh conversion

@pytest.fixture(scope="module")
def cuff():
    return convert_mesh(need(CUFF), n=20000, scale=0.035, seed=0)


def test_cuff_count_axis_centre(cuff):
    g = cuff.gaussians.validate()
    assert g.n == 20000 and g.degree == 0
    assert angle_to_z_deg(smallest_axis(g.means)) < 3.0
    centre = 0.5 * (g.means.min(0) + g.means.max(0))
    assert np.abs(centre).max() < 5e-4  # m
    diameter = (g.means.max(0) - g.means.min(0))[:2].max()
    assert 0.06 < diameter < 0.08  # ~2 file units * 0.035


def test_cuff_on_transformed_mesh_surface(cuff):
    mesh = load_mesh(CUFF).copy()
    mesh.apply_transform(cuff.transform)
    v = mesh.vertices
    assert np.abs(0.5 * (v.min(0) + v.max(0))).max() < 1e-9  # bbox centre moved to origin
    pts = cuff.gaussians.means[::10].astype(np.float64)
    assert dist_to_mesh(mesh, pts).max() < 1e-4


def test_cuff_colours_and_alpha_mask(cuff):
    g = cuff.gaussians
    rgb = sh_dc_to_rgb(g.sh[:, 0])
    assert rgb.min() >= -1e-6 and rgb.max() <= 1 + 1e-6
    assert rgb.std(0).max() > 0.05                      # not a single colour
    r, gg, b = rgb.mean(0)
    assert r > gg > b                                   # warm brass/gold metal
    # part 0 is the knot overlay (alphaMode MASK, cutoff 0.55): about half its area is cut out,
    # so it gets clearly fewer samples than its share of the area (~0.50)
    parts = load_parts(CUFF)
    area_share = parts[0].area / (parts[0].area + parts[1].area)
    sample_share = np.mean(cuff.part == 0)
    assert area_share > 0.45 and 0.15 < sample_share < 0.42
    # the overlay is the orange factor colour, the base the darker one
    assert rgb[cuff.part == 0, 0].mean() > rgb[cuff.part == 1, 0].mean() + 0.1


def test_cuff_disc_shape_and_orientation(cuff):
    g = cuff.gaussians
    s = np.exp(g.log_scales.astype(np.float64))
    assert np.allclose(s[:, 0], s[:, 1]) and np.allclose(s[:, 2], 0.1 * s[:, 0])
    assert 2e-4 < s[0, 0] < 1e-3  # ~ sqrt(area / n) in m
    assert np.allclose(np.linalg.norm(g.normals, axis=1), 1, atol=1e-5)
    assert np.allclose(quat_rotate_z(g.quats), g.normals, atol=1e-5)
    assert np.allclose(1 / (1 + np.exp(-g.opacity_logit.astype(np.float64))), 0.95)


def test_watch_and_placeholder():
    w = mesh_to_gaussians(need(WATCH), n=5000, scale=0.01)
    assert w.n == 5000 and angle_to_z_deg(smallest_axis(w.means)) < 3.0
    assert sh_dc_to_rgb(w.sh[:, 0]).std(0).min() > 0.05  # RGB texture sampled
    p = mesh_to_gaussians(need(PLACEHOLDER), n=5000, scale=0.01)
    assert p.n == 5000 and angle_to_z_deg(smallest_axis(p.means)) < 3.0
    assert np.allclose(sh_dc_to_rgb(p.sh[:, 0]), 0.6, atol=1e-5)  # no colours: neutral grey


def test_seeded():
    a = mesh_to_gaussians(need(PLACEHOLDER), n=2000, seed=3)
    b = mesh_to_gaussians(PLACEHOLDER, n=2000, seed=3)
    c = mesh_to_gaussians(PLACEHOLDER, n=2000, seed=4)
    assert content_fingerprint(a) == content_fingerprint(b) != content_fingerprint(c)


def quad_with_texture(material):
    """Unit square in the z=0 plane, UV = (x, y), two triangles."""
    import trimesh

    verts = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    vis = trimesh.visual.TextureVisuals(uv=verts[:, :2].copy(), material=material)
    return trimesh.Trimesh(verts, faces, visual=vis, process=False)


def quadrant_image(alpha_right=255):
    from PIL import Image

    img = np.zeros((64, 64, 4), np.uint8)
    img[:32, :32] = (255, 0, 0, 255)        # image top-left  -> uv u<.5, v>.5
    img[:32, 32:] = (0, 255, 0, alpha_right)
    img[32:, :32] = (0, 0, 255, 255)
    img[32:, 32:] = (255, 255, 255, alpha_right)
    return Image.fromarray(img, "RGBA")


def test_texture_lookup_orientation_via_glb(tmp_path):
    import trimesh

    mat = trimesh.visual.material.PBRMaterial(baseColorTexture=quadrant_image(),
                                              baseColorFactor=[1.0, 1.0, 1.0, 1.0])
    path = tmp_path / "quad.glb"
    trimesh.Scene(quad_with_texture(mat)).export(str(path))
    g = mesh_to_gaussians(path, n=4000, center=False, align_axis=False)
    x, y = g.means[:, 0], g.means[:, 1]
    rgb = sh_dc_to_rgb(g.sh[:, 0])
    expect = {(0, 1): (1, 0, 0), (1, 1): (0, 1, 0), (0, 0): (0, 0, 1), (1, 0): (1, 1, 1)}
    for (qx, qy), colour in expect.items():
        sel = (np.abs(x - (0.25 + 0.5 * qx)) < 0.2) & (np.abs(y - (0.25 + 0.5 * qy)) < 0.2)
        assert sel.sum() > 100
        assert np.allclose(rgb[sel], colour, atol=2e-3), (qx, qy)


def test_texture_factor_and_alpha_mask(tmp_path):
    import trimesh

    mat = trimesh.visual.material.PBRMaterial(baseColorTexture=quadrant_image(alpha_right=0),
                                              baseColorFactor=[0.5, 0.5, 0.5, 1.0],
                                              alphaMode="MASK", alphaCutoff=0.5)
    path = tmp_path / "masked.glb"
    trimesh.Scene(quad_with_texture(mat)).export(str(path))
    g = mesh_to_gaussians(path, n=3000, center=False, align_axis=False)
    assert g.n == 3000
    assert g.means[:, 0].max() < 0.5 + 1.5 / 64  # right half cut out (up to bilinear blur)
    rgb = sh_dc_to_rgb(g.sh[:, 0])
    x, y = g.means[:, 0], g.means[:, 1]
    red = (y > 0.6) & (y < 0.95) & (x > 0.05) & (x < 0.4)  # away from the REPEAT-wrapped edges
    # sRGB texture * linear factor 0.5 (the factor passes through uint8 in trimesh)
    want = linear_to_srgb(srgb_to_linear(1.0) * 128 / 255)
    assert red.sum() > 300
    assert np.allclose(rgb[red, 0], want, atol=3e-3)
    assert np.allclose(rgb[red, 1:], 0, atol=1e-3)


def test_vertex_colours_interpolated(tmp_path):
    import trimesh

    verts = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    grey = np.array([0, 255, 255, 0], np.uint8)
    colours = np.stack([grey, grey, grey, np.full(4, 255, np.uint8)], 1)
    mesh = trimesh.Trimesh(verts, [[0, 1, 2], [0, 2, 3]], vertex_colors=colours, process=False)
    path = tmp_path / "vc.ply"
    mesh.export(str(path))
    g = mesh_to_gaussians(path, n=2000, center=False, align_axis=False)
    assert np.allclose(sh_dc_to_rgb(g.sh[:, 0])[:, 0], g.means[:, 0], atol=0.01)


def test_mesh_errors(tmp_path):
    with pytest.raises(SplatError, match="not found"):
        mesh_to_gaussians(tmp_path / "none.glb")
    (tmp_path / "x.fbx").write_text("x")
    with pytest.raises(SplatError, match="unsupported"):
        mesh_to_gaussians(tmp_path / "x.fbx")
    with pytest.raises(SplatError, match="no triangle mesh"):
        mesh_to_gaussians(need(DONUT))  # a splat PLY is a point cloud for trimesh
    with pytest.raises(SplatError, match="units"):
        mesh_to_gaussians(PLACEHOLDER, units="ft")


def test_bracelet_axis_sign_is_stable():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(500, 3)) * [1.0, 2.0, 0.1]
    assert np.allclose(bracelet_axis(pts), [0, 0, 1], atol=0.05)


# =========================================================================== procedural

@pytest.fixture(scope="module")
def bracelets():
    return {k: procedural_bracelet(k, n=8000) for k in BRACELET_KINDS}


def test_kinds_and_unknown():
    assert {"gold_bangle", "stone_bangle"} <= set(BRACELET_KINDS)
    with pytest.raises(SplatError) as e:
        procedural_bracelet("platinum_torc")
    assert "platinum_torc" in str(e.value)
    assert all(k in str(e.value) for k in BRACELET_KINDS)


@pytest.mark.parametrize("kind", BRACELET_KINDS)
def test_procedural_geometry(bracelets, kind):
    g = bracelets[kind].validate()
    assert g.n == 8000 and g.degree == 3
    r = np.linalg.norm(g.means[:, :2].astype(np.float64), axis=1)
    assert abs(r.min() - 0.034) < 1e-3
    assert angle_to_z_deg(smallest_axis(g.means)) < 2.0
    centre = 0.5 * (g.means.min(0) + g.means.max(0))
    assert np.abs(centre).max() < 5e-4
    assert g.means[:, 2].max() - g.means[:, 2].min() < 0.012  # a few mm wide, not a tube


def test_inner_radius_parameter():
    g = procedural_bracelet("gold_bangle", inner_radius=0.03, n=3000, seed=1)
    r = np.linalg.norm(g.means[:, :2].astype(np.float64), axis=1)
    assert abs(r.min() - 0.03) < 1e-3 and abs(r.max() - 0.03 - BAND_THICKNESS) < 1e-3


def test_gold_band_normals_point_outward(bracelets):
    g = bracelets["gold_bangle"]
    p, nrm = g.means.astype(np.float64), g.normals.astype(np.float64)
    r = np.linalg.norm(p[:, :2], axis=1)
    n_r = np.einsum("ij,ij->i", nrm[:, :2], p[:, :2] / r[:, None])
    dots = n_r * (r - (0.034 + BAND_THICKNESS / 2)) + nrm[:, 2] * p[:, 2]
    assert (dots > 0).all()


def test_stone_bangle_more_colourful(bracelets):
    gold = sh_dc_to_rgb(bracelets["gold_bangle"].sh[:, 0])
    stone = sh_dc_to_rgb(bracelets["stone_bangle"].sh[:, 0])
    assert hue_bins(gold) <= 2
    assert hue_bins(stone) >= hue_bins(gold) + 3


def test_specular_sh_matches_analytic_lobe():
    rng = np.random.default_rng(0)
    n = rng.normal(size=(200, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    d = rng.normal(size=(200, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    spec = rng.uniform(0, 1, size=(200, 3))
    sh = specular_sh(n, spec, LIGHT_DIR)
    got = np.einsum("nk,nkc->nc", sh_basis(d, 3), sh)
    ndl = n @ LIGHT_DIR
    mirror = 2 * ndl[:, None] * n - LIGHT_DIR
    want = np.maximum(ndl, 0)[:, None] * spec * lobe(np.einsum("ij,ij->i", -d, mirror))[:, None]
    assert np.abs(got - want).max() < 1e-9


def test_gold_highlight_plausible(bracelets):
    g = bracelets["gold_bangle"]
    nrm = g.normals.astype(np.float64)
    top = nrm @ LIGHT_DIR > 0.98  # facing the overhead light
    assert top.sum() > 50
    mirror = 2 * (nrm[top] @ LIGHT_DIR)[:, None] * nrm[top] - LIGHT_DIR
    sub = g.take(np.flatnonzero(top))
    at_mirror = eval_sh_rgb(sub, -mirror)        # camera in the mirror direction
    side = np.cross(mirror, [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side, axis=1, keepdims=True)
    at_side = eval_sh_rgb(sub, -side)            # camera 90 deg away
    peak = linear_to_srgb(np.array([1.0, 0.766, 0.336]))
    assert np.allclose(at_mirror, peak, atol=0.03)
    assert (at_mirror.mean(1) > at_side.mean(1) + 0.15).all()
    assert (at_mirror <= 1.0 + 1e-3).all()
    assert np.allclose(eval_sh_rgb(sub, mirror), GOLD.base, atol=1e-4)  # lobe zero opposite
    # Gaussians facing away from the light have no view dependence
    away = nrm @ LIGHT_DIR < 0
    assert np.abs(g.sh[away, 1:]).max() < 1e-6
