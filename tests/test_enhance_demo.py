"""The enhancement stages on the demo scene (`flow run --until enhance`) against its truth."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

import dag
import executor
from stages.evaluate._scores import region_scores

SETS = ["scene.frames=96", "decode.end=16", "splat.n=12000"]  # the demo's motion, 16 frames


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    store = tmp_path_factory.mktemp("enh") / "flowstore"
    p = dag.plan(dag.load_config(None, SETS), until="enhance", store=store)
    assert "srgb" in p.nodes                               # `enhance` is srgb's alias
    executor.run(p, quiet=True)  # workers: $FLOW_WORKERS or the CPU count
    return p


def _a(p, stage, name):
    return np.asarray(p.store.artifact(stage, p.nodes[stage].key).group()[name][...])


@pytest.mark.slow
def test_recovered_shading_follows_the_true_shading(run):
    S = _a(run, "decompose", "shading").astype(np.float32) @ [0.2126, 0.7152, 0.0722]
    n = len(S)                                              # decode takes the first n frames
    truth = _a(run, "scene", "shading")[:n].astype(np.float32)
    skin = _a(run, "scene", "skin")[:n] > 0
    # decompose works in the box around the bracelet's region (0 outside it): its skin pixels
    # off the bracelet (M grown 3 px), where the preview is the source frame
    import cv2

    M = _a(run, "regions", "bracelet") > 0.01
    near = np.stack([cv2.dilate(m.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0 for m in M])
    m = skin & (S > 0) & ~near
    assert m.sum() > 1000
    r = np.corrcoef(S[m], truth[m])[0, 1]
    print(f"shading correlation with the true shading on skin: {r:.3f}")
    assert r > 0.8


@pytest.mark.slow
def test_background_is_untouched_and_shadows_stay_in_the_surround(run):
    out, prev = _a(run, "srgb", "frames"), _a(run, "preview", "frames")
    bg = _a(run, "regions", "background").astype(bool)
    assert np.array_equal(out[bg], prev[bg])
    vis = _a(run, "shadow", "visibility").astype(np.float32)
    surr = _a(run, "regions", "surround").astype(np.float32)
    assert (vis < 1).any() and np.all(surr[vis < 1] > 0)
    S0 = _a(run, "relight", "shading").astype(np.float32)
    S1 = _a(run, "shadow", "shading").astype(np.float32)
    assert np.all(S1 <= S0 + 1e-3)                           # shadows only darken


@pytest.mark.slow
def test_shadow_lies_on_the_side_away_from_the_light(run):
    vis = _a(run, "shadow", "visibility").astype(np.float32)
    M = _a(run, "regions", "bracelet").astype(np.float32)
    L = _a(run, "relight", "light_dir")
    poses, K = _a(run, "pose", "poses"), _a(run, "camera", "K")
    ok = 0
    for t in range(len(vis)):
        ys, xs = np.nonzero(vis[t] < 0.5)
        if len(xs) < 20:
            continue
        by, bx = np.nonzero(M[t] > 0.5)
        c = poses[t][:3, 3]
        a, b = K @ c, K @ (c + 0.05 * L[t])
        light_img = b[:2] / b[2] - a[:2] / a[2]
        away = np.array([xs.mean() - bx.mean(), ys.mean() - by.mean()])
        ok += float(away @ light_img) < 0
    assert ok >= 0.8 * len(vis)


@pytest.mark.slow
def test_flow_show_draws_the_intrinsic_maps(run, tmp_path):
    cfg = tmp_path / "c.yaml"
    import cv2
    import yaml

    cfg.write_text(yaml.safe_dump({**run.config.values, "store": str(run.store.root)}))
    for what in ("decompose.albedo", "decompose.shading", "decompose.residual", "normals",
                 "regions.surround", "shadow.shading", "relight.sh"):
        out = tmp_path / f"{what}.png"
        r = subprocess.run([sys.executable, "-m", "cli", "show", str(cfg), what, "--frame", "3",
                            "-o", str(out)], capture_output=True, text=True, timeout=120)
        assert r.returncode == 0 and out.stat().st_size > 1000, r.stderr
        img = cv2.imread(str(out))                          # a picture of the map, not a blank
        print(f"flow show {what}: {img.shape}, std {img.std():.1f}")
        assert img.shape[0] >= 240 and img.std() > 5, what


@pytest.mark.slow
def test_enhanced_frames_are_closer_to_the_oracle_than_the_preview(run):
    p = dag.plan(run.config, until="oracle", store=run.store.root)
    executor.run(p, quiet=True)  # workers: $FLOW_WORKERS or the CPU count
    oracle = _a(p, "oracle", "frames")
    prev, enh = _a(run, "preview", "frames"), _a(run, "srgb", "frames")
    region = ~_a(run, "regions", "background").astype(bool)     # M and M_surr
    s_prev = np.array([region_scores(prev[t], oracle[t], region[t]) for t in range(len(prev))])
    s_enh = np.array([region_scores(enh[t], oracle[t], region[t]) for t in range(len(prev))])
    print(f"vs oracle in M+M_surr: preview PSNR {s_prev[:, 0].mean():.2f} dB SSIM "
          f"{s_prev[:, 1].mean():.4f}; enhanced PSNR {s_enh[:, 0].mean():.2f} dB SSIM "
          f"{s_enh[:, 1].mean():.4f}")
    assert s_enh[:, 0].mean() > s_prev[:, 0].mean()
    assert s_enh[:, 1].mean() > s_prev[:, 1].mean()
