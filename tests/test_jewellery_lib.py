"""Tests of the jewellery-like built-in bracelets (stages/splat/_bracelets.py: jade_beads,
glass_beads, brushed_silver, natural-stone beaded) and the oracle's per-kind metals
(stages/demo/_oracle.py: silver_bangle beside gold_bangle)."""
import numpy as np
import pytest

from stages.demo import _oracle as O
from stages.demo import _scene as S
from stages.splat._bracelets import (
    BRACELET_KINDS,
    SILVER,
    bead_count,
    procedural_bracelet,
)
from stages.splat.gaussians import sh_dc_to_rgb

R_IN = 0.034
N = 3000
_LUMA = np.array([0.2126, 0.7152, 0.0722])
TINY = S.SceneParams(frames=2, width=160, height=120, seed=1)


def _beads(g, bead_r, inner_radius=R_IN):
    """Per-bead (index from the angle) mean DC colour f64[B,3] sRGB, fitted centre f64[B,3] m,
    diameter f64[B] m (2 x mean distance to the centre) and within-bead colour std f64[B] of
    the Gaussians on bead surfaces (cord samples dropped: within 0.8 mm of the cord's circle)."""
    count = bead_count(inner_radius, bead_r)
    p = g.means.astype(np.float64)
    rgb = sh_dc_to_rgb(g.sh[:, 0].astype(np.float64))
    centre_r = inner_radius + bead_r
    r = np.hypot(p[:, 0], p[:, 1])
    on_bead = np.hypot(r - centre_r, p[:, 2]) > 0.0008
    idx = np.round(np.arctan2(p[:, 1], p[:, 0]) / (2 * np.pi / count)).astype(int) % count
    means, centres, diam, std = [], [], [], []
    for i in range(count):
        sel = on_bead & (idx == i)
        assert sel.sum() > 20, (i, sel.sum())
        c = p[sel].mean(0)
        means.append(rgb[sel].mean(0))
        centres.append(c)
        diam.append(2 * np.linalg.norm(p[sel] - c, axis=1).mean())
        std.append(rgb[sel].std(0).max())
    return np.array(means), np.array(centres), np.array(diam), np.array(std)


@pytest.fixture(scope="module")
def kinds():
    return {k: procedural_bracelet(k, n=N) for k in BRACELET_KINDS}


def test_every_kind_builds(kinds):
    assert {"jade_beads", "glass_beads", "brushed_silver", "beaded"} <= set(BRACELET_KINDS)
    for k, g in kinds.items():
        g.validate()
        assert g.n == N and g.degree == 3, k
        assert np.isfinite(g.sh).all(), k


def test_jade_bead_layout(kinds):
    """26 beads of 9 mm (within the 8-10 mm band) touching around a 34 mm inner radius."""
    count = bead_count(R_IN, 0.0045)
    assert count == 26                                       # floor(pi / asin(4.5 / 38.5))
    _, centres, diam, _ = _beads(kinds["jade_beads"], 0.0045)
    assert ((diam > 0.008) & (diam < 0.010)).all(), diam
    np.testing.assert_allclose(diam, 0.009, atol=3e-4)       # tolerance: sampling noise
    # neighbours touch: chord between centres minus the diameter, both averaged over the beads
    # (single-bead fits from ~100 samples are +-0.5 mm noisy); nominal gap 0.26 mm
    gap = 2 * np.hypot(centres[:, 0], centres[:, 1]).mean() * np.sin(np.pi / count) - diam.mean()
    assert -2e-4 < gap < 8e-4, gap
    assert bead_count(0.03, 0.0045) < count                  # computed from the radius


def test_jade_colours_natural_and_varied(kinds):
    means, _, _, std = _beads(kinds["jade_beads"], 0.0045)
    assert (means[:, 1] > means[:, 0]).all() and (means[:, 1] > means[:, 2]).all(), means
    assert np.abs(means.mean(0) - (0.30, 0.55, 0.38)).max() < 0.08   # around natural jade
    assert means.std(0).max() > 0.01                         # each bead its own green
    assert (means.max(1) - means.min(1)).max() < 0.45        # no saturated cartoon colour
    assert np.median(std) > 0.005 and std.max() < 0.12       # subtle mottling within a bead


@pytest.mark.parametrize("kind, bead_r", [("beaded", 0.0035), ("glass_beads", 0.004)])
def test_other_beads_not_cartoonish(kinds, kind, bead_r):
    g = kinds[kind]
    count = 24 if kind == "beaded" else bead_count(R_IN, bead_r)
    p = g.means.astype(np.float64)
    rgb = sh_dc_to_rgb(g.sh[:, 0].astype(np.float64))
    r = np.hypot(p[:, 0], p[:, 1])
    on_bead = np.hypot(r - R_IN - bead_r, p[:, 2]) > 0.0008
    idx = np.round(np.arctan2(p[:, 1], p[:, 0]) / (2 * np.pi / count)).astype(int) % count
    means = np.array([rgb[on_bead & (idx == i)].mean(0) for i in range(count)])
    assert (means.max(1) - means.min(1)).max() < 0.45, means
    if kind == "beaded":   # stones repeat every 4 beads, each bead varied around its stone
        assert np.median(np.abs(means[:-4] - means[4:]).max(1)) > 5e-3
    else:                  # smoky glass: dark
        assert (means @ _LUMA).max() < 0.35


def test_highlights(kinds):
    """Highlight strength = mean |SH band 1-3|: glass > jade; brushed silver < silver and its
    base darker (less mirror-like)."""
    def hl(k):
        return np.abs(kinds[k].sh[:, 1:].astype(np.float64)).mean()

    def lum(k):
        return (sh_dc_to_rgb(kinds[k].sh[:, 0].astype(np.float64)) @ _LUMA).mean()

    assert hl("glass_beads") > 2 * hl("jade_beads")
    assert hl("brushed_silver") < 0.6 * hl("silver_bangle")
    assert lum("brushed_silver") < lum("silver_bangle") - 0.05


def test_bead_colours_deterministic():
    a = procedural_bracelet("jade_beads", n=N, seed=0)
    b = procedural_bracelet("jade_beads", n=N, seed=0)
    c = procedural_bracelet("jade_beads", n=N, seed=1)
    for k in ("means", "log_scales", "quats", "opacity_logit", "sh"):
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k))
    ma, mc = _beads(a, 0.0045)[0], _beads(c, 0.0045)[0]
    assert np.abs(ma - mc).max() > 0.01                      # another seed: other bead colours


# --------------------------------------------------------------------------- oracle

@pytest.fixture(scope="module")
def gold_silver():
    return (O.render_oracle(TINY, 0, 1, aa=2, shadow_rays=8),
            O.render_oracle(TINY, 0, 1, kind="silver_bangle", aa=2, shadow_rays=8))


def test_oracle_silver_vs_gold(gold_silver):
    gold, silver = gold_silver
    for k in ("mask", "shadow", "depth"):                    # same geometry, same shadow
        np.testing.assert_array_equal(gold[k], silver[k])
    band = gold["mask"][0] == 1
    assert band.sum() > 20
    outside = gold["mask"][0] == 0
    np.testing.assert_array_equal(gold["frames"][0][outside], silver["frames"][0][outside])
    g = gold["frames"][0][band].astype(np.float64).mean(0)
    s = silver["frames"][0][band].astype(np.float64).mean(0)

    def sat(c):
        return (c.max() - c.min()) / c.max()

    assert sat(s) < 0.5 * sat(g), (g, s)                     # silver: nearly neutral
    assert s[2] / s[0] > g[2] / g[0] + 0.2                   # gold is yellow: little blue
    assert np.abs(O._METALS["silver_bangle"][1] - (np.array(SILVER.base) ** 2.2)).max() < 0.02


def test_oracle_unsupported_kind_fails_clearly():
    with pytest.raises(ValueError, match=r"glass_beads, got 'stone_bangle'"):
        O.render_oracle(TINY, 0, 1, kind="stone_bangle")


def test_oracle_stage_config_kind():
    from pydantic import ValidationError

    from stages.demo.oracle import OracleCfg

    assert OracleCfg().kind == "gold_bangle"
    assert OracleCfg(kind="silver_bangle").kind == "silver_bangle"
    assert OracleCfg(kind="beaded").kind == "beaded"          # the bead kinds: spheres
    with pytest.raises(ValidationError, match="cannot render bracelet kind 'stone_bangle'"):
        OracleCfg(kind="stone_bangle")
