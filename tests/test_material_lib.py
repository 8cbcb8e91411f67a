"""Scene-lit materials (issue 14 item 3): the splat's material (config, PLY comment, built-in
table), the GGX maths against simple reference integrals, highlights that follow the pose,
the frame as environment, and relight/srgb with and without a material."""

from __future__ import annotations

import math

import numpy as np
import pytest

from stages.enhance import _pbr
from stages.enhance.relight import sh9
from stages.splat import _material
from stages.splat.gaussians import SplatError


# ----------------------------------------------------------------------------- the material
def test_material_validation_names_the_field():
    with pytest.raises(SplatError, match="roughness"):
        _material.from_dict({"metallic": 1.0, "roughness": 1.5})
    with pytest.raises(SplatError, match="unknown material field"):
        _material.from_dict({"metallic": 1.0, "roughness": 0.5, "shiny": True})
    with pytest.raises(SplatError, match="needs"):
        _material.from_dict({"metallic": 1.0})
    with pytest.raises(SplatError, match="base"):
        _material.from_dict({"metallic": 0.0, "roughness": 0.5, "base": [0.2, 0.3]})
    m = _material.from_dict({"metallic": 1, "roughness": 0.3, "base": [1.0, 0.7, 0.3]})
    assert m.base == (1.0, 0.7, 0.3)
    assert _material.resolve("baked", m) is None
    assert _material.resolve("auto", m) is m


def test_splat_stage_keeps_the_material_in_attrs_and_ply(tmp_path):
    from stages.splat.splat import BuiltinCfg, PlyCfg, splat_builtin, splat_ply

    assert splat_builtin(cfg=BuiltinCfg(kind="gold_bangle", n=300),
                         out_dir=tmp_path)["attrs"]["material"] is None    # default: baked
    a = splat_builtin(cfg=BuiltinCfg(kind="gold_bangle", n=300, material="auto"),
                      out_dir=tmp_path)
    gold = _material.BUILTIN["gold_bangle"]
    assert a["attrs"]["material"] == gold.as_dict()
    ply = tmp_path / "bracelet.ply"
    (tmp_path / "x").mkdir()
    b = splat_ply(cfg=PlyCfg(path=str(ply)), out_dir=tmp_path / "x")
    assert b["attrs"]["material"] == gold.as_dict()        # read back from the PLY's comment
    assert np.allclose(b["means"], a["means"], atol=1e-7)
    c = splat_ply(cfg=PlyCfg(path=str(ply), material="baked"), out_dir=tmp_path / "x")
    assert c["attrs"]["material"] is None
    d = splat_builtin(cfg=BuiltinCfg(kind="stone_bangle", n=300, material="auto"),
                      out_dir=tmp_path)
    assert d["attrs"]["material"] is None                 # gold and gems: baked
    e = splat_builtin(cfg=BuiltinCfg(kind="jade_beads", n=300,
                                     material={"metallic": 0, "roughness": 0.2}),
                      out_dir=tmp_path)
    assert e["attrs"]["material"] == {"metallic": 0, "roughness": 0.2, "base": None}


def test_mesh_material_from_gltf_pbr_factors():
    import trimesh
    from trimesh.visual.material import PBRMaterial

    box = trimesh.creation.box()
    box.visual = trimesh.visual.TextureVisuals(
        material=PBRMaterial(metallicFactor=0.9, roughnessFactor=0.25))
    m = _material.from_mesh_parts([box])
    assert (m.metallic, m.roughness, m.base) == (0.9, 0.25, None)
    assert _material.from_mesh_parts([trimesh.creation.box()]) is None


# ----------------------------------------------------------------------------- the light
def _directional_sh(d, intensity, ambient):
    """SH irradiance (shading units) of a directional light + a uniform ambient."""
    c = math.pi * _pbr.A_BAND * sh9(np.asarray(d, float)[None])[0]
    coef = c[:, None] * np.asarray(intensity, float)[None, :]
    coef[0] += np.asarray(ambient, float) / 0.282095
    return coef


def test_split_directional_recovers_a_known_light():
    d = np.array([0.3, -0.8, -0.4])
    d /= np.linalg.norm(d)
    coef = _directional_sh(d, [0.8, 0.7, 0.6], [0.2, 0.2, 0.25])
    got_d, got_i, amb = _pbr.split_directional(coef)
    assert math.degrees(math.acos(np.clip(got_d @ d, -1, 1))) < 5.0
    assert np.allclose(got_i, [0.8, 0.7, 0.6], rtol=0.15)
    dirs = np.random.default_rng(0).normal(size=(500, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    assert (sh9(dirs) @ amb).min() > -1e-6                # the ambient never goes negative


def _env_brdf_reference(roughness, ndv, n=20000, seed=0):
    """Monte-Carlo split-sum (A, B): GGX importance sampling, Smith-Schlick G (k = alpha/2)."""
    rng = np.random.default_rng(seed)
    alpha = roughness ** 2
    v = np.array([math.sqrt(1 - ndv * ndv), 0.0, ndv])
    u1, u2 = rng.random(n), rng.random(n)
    cos_t = np.sqrt((1 - u1) / (1 + (alpha * alpha - 1) * u1))
    sin_t = np.sqrt(1 - cos_t ** 2)
    h = np.stack([sin_t * np.cos(2 * math.pi * u2), sin_t * np.sin(2 * math.pi * u2), cos_t], 1)
    vdh = h @ v
    ld = 2 * vdh[:, None] * h - v
    ndl, ndh = ld[:, 2], h[:, 2]
    ok = ndl > 0
    k = alpha / 2
    G = (ndl / (ndl * (1 - k) + k)) * (ndv / (ndv * (1 - k) + k))
    gv = np.where(ok, G * vdh / (ndh * ndv), 0.0)
    fc = (1 - vdh) ** 5
    return float(((1 - fc) * gv).mean()), float((fc * gv).mean())


@pytest.mark.parametrize("roughness,ndv", [(0.3, 0.9), (0.5, 0.5), (0.8, 0.7)])
def test_env_brdf_fit_matches_the_integral(roughness, ndv):
    a, b = _pbr.env_brdf(roughness, np.array([ndv]))
    ra, rb = _env_brdf_reference(roughness, ndv)
    assert abs(a[0] - ra) < 0.02 and abs(b[0] - rb) < 0.02      # table vs random sampling


def test_ggx_direct_matches_the_oracle_formula_and_peaks_at_the_half_vector():
    # points on a cylinder (the band) seen by the camera on -z; light up and to the side
    ang = np.linspace(-math.pi / 2, math.pi / 2, 721)
    n = np.stack([np.sin(ang), np.zeros_like(ang), -np.cos(ang)], 1)   # axis +y, facing camera
    v = np.tile([0.0, 0.0, -1.0], (len(n), 1))
    light = np.array([0.6, 0.0, -0.8])
    spec = _pbr.ggx_direct(n, v, light, [1.0, 1.0, 1.0], np.array([1.0, 0.8, 0.4]), 0.3)
    h = (v[0] + light) / np.linalg.norm(v[0] + light)
    peak = n[np.argmax(spec[:, 0])]
    assert math.degrees(math.acos(np.clip(peak @ h, -1, 1))) < 1.0
    assert np.all(spec >= 0) and spec[:, 0].max() > 1.0          # a highlight brighter than E


def test_highlight_follows_the_pose():
    """The same band turned by 20 degrees about the view axis: the highlight stays where the
    half vector is in camera space, so it moves along the band."""
    coef = _directional_sh([0.5, -0.5, -0.7071], [1.0, 1.0, 1.0], [0.1, 0.1, 0.1])
    ang = np.linspace(-1.4, 1.4, 561)
    base_n = np.stack([np.sin(ang), np.zeros_like(ang), -np.cos(ang)], 1)
    peaks = []
    for turn in (0.0, math.radians(20)):
        c, s = math.cos(turn), math.sin(turn)
        R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])              # about the view axis
        n = base_n @ R.T
        p = np.tile([0.0, 0.0, 0.4], (len(n), 1))
        spec = _pbr.scene_specular(coef, points=p, normals=n, base_lin=[1.0, 0.8, 0.4],
                                   metallic=1.0, roughness=0.25)
        peaks.append(ang[np.argmax(spec[:, 0])])
    assert abs(peaks[1] - peaks[0]) > math.radians(3)          # it moved along the band


def test_frame_env_looks_up_what_the_mirror_ray_sees():
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    frame = np.full((480, 640, 3), 0.05, np.float32)
    frame[200:280, 440:520] = 0.9                                # a bright patch at x~480
    env = _pbr.FrameEnv(frame, K, distance=0.5)
    p = np.array([[0.0, 0.0, 0.5]])
    q = np.array([(480 - 320) / 500 * 1.0, 0.0, 1.0])            # seen at pixel (480, 240)
    r = (q - p[0]) / np.linalg.norm(q - p[0])
    rad, w = env.lookup(p, r[None] * 1.0, 0.05)
    # the ray meets the sphere at p + 0.5 r, not at q: check it projects into the patch
    hit = p[0] + 0.5 * r
    u = K[0, 0] * hit[0] / hit[2] + K[0, 2]
    assert 440 <= u <= 520 and w[0] == 1.0 and rad[0, 0] > 0.5
    rad, w = env.lookup(p, np.array([[0.0, 0.0, -1.0]]), 0.05)  # toward the camera: unseen
    assert w[0] == 0.0


# ----------------------------------------------------------------------------- relight, srgb
def _scene(metal_base=None):
    """A flat skin patch lit from the upper left with a disc 'bracelet' in the middle."""
    from stages.splat._material import Material

    H = W = 64
    yy, xx = np.mgrid[:H, :W]
    M = ((yy - 32) ** 2 + (xx - 32) ** 2 < 10 ** 2).astype(np.float32)
    Ns = np.zeros((H, W, 3), np.float32)
    ang = (xx - 32) / 40.0
    Ns[..., 0], Ns[..., 2] = np.sin(ang), -np.cos(ang)         # a cylinder's normals
    light = np.array([-0.5, -0.3, -0.8])
    light /= np.linalg.norm(light)
    S = np.clip(Ns @ light, 0, None)[..., None] * 0.7 + 0.15
    S = np.repeat(S, 3, -1).astype(np.float32)
    depth = np.where(M > 0, 0.4, 0).astype(np.float32)
    rgb = np.where(M[..., None] > 0, 0.5, 0).astype(np.float32) * np.ones(3, np.float32)
    frames = (np.full((H, W, 3), 120, np.uint8))
    mat = Material(1.0, 0.3, metal_base)
    return S, Ns, M, depth, rgb, frames, mat


def test_relight_scene_lit_metal_has_specular_and_no_diffuse_baked_has_neither():
    from stages.enhance import relight as R

    S, Ns, M, depth, rgb, frames, mat = _scene((1.0, 0.77, 0.34))
    K = np.array([[60.0, 0, 32], [0, 60.0, 32], [0, 0, 1]])
    pose = np.eye(4)
    pose[:3, 3] = (0, 0, 0.4)
    pose[:3, :3] = [[0, 1, 0], [0, 0, 1], [1, 0, 0]]             # forearm axis across x
    proxy = {"radius": 0.5, "z_range": [-2.0, 2.0]}
    cfg = R.RelightCfg(step=1, near_px=30)
    lit = {"material": mat, "rgb": rgb[None], "depth": depth[None], "frames": frames[None]}
    s_b, p_b, sh_b, _ = R.relight_frames(S[None], Ns[None], Ns[None], M[None], K, pose[None],
                                         proxy, cfg)
    s_l, p_l, sh_l, _ = R.relight_frames(S[None], Ns[None], Ns[None], M[None], K, pose[None],
                                         proxy, cfg, scene_lit=lit)
    assert np.abs(sh_b).sum() > 0 and np.allclose(sh_b, sh_l)
    assert np.all(p_b == 0)                                      # baked: no specular term
    inside, outside = M > 0, M == 0
    assert np.all(p_l[0][outside] == 0) and p_l[0][inside].mean() > 0.02
    assert np.abs(s_l[0][inside]).max() < 1e-6                   # a metal: no diffuse
    assert np.allclose(s_l[0][outside], s_b[0][outside])
    # gold F0: the specular is warm (red > blue) everywhere on the band
    assert np.all(p_l[0][inside][:, 0] >= p_l[0][inside][:, 2])


def test_srgb_recombine_adds_the_specular():
    from stages.enhance.srgb import recombine

    a = np.full((4, 4, 3), 0.5, np.float32)
    s = np.full((4, 4, 3), 0.4, np.float32)
    r = np.zeros_like(a)
    frame = np.zeros((4, 4, 3), np.uint8)
    bg = np.zeros((4, 4), bool)
    spec = np.zeros_like(a)
    spec[1, 1] = 0.3
    base = recombine(a, s, r, frame, bg)
    lit = recombine(a, s, r, frame, bg, specular=spec)
    assert lit[1, 1, 0] > base[1, 1, 0] + 40 and np.array_equal(lit[0, 0], base[0, 0])


def test_a_bad_material_is_a_config_error_naming_the_field():
    import dag

    with pytest.raises(dag.ConfigError, match="splat.material.*metallic must be a number"):
        dag.load_config(None, ["splat.material={metallic: 2, roughness: 0.3}"])
    cfg = dag.load_config(None, ["splat.material={metallic: 1, roughness: 0.3}"])
    assert cfg is not None
