"""A real clip: handpose3d cam1 with its own calibration and the placement in configs/video.yaml.
`flow run --until preview` must succeed, and the anchors PnP keeps must reproject closely."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import dag

ROOT = Path(__file__).resolve().parents[1]
CLIP = ROOT.parent / "shared" / "data" / "videos" / "handpose3d_cam1_test.mp4"


@pytest.mark.slow
@pytest.mark.skipif(not CLIP.exists(), reason="../shared/data is not present")
def test_real_clip_runs_to_preview_with_small_reprojection(tmp_path):
    store = tmp_path / "flowstore"
    sets = ["splat.n=8000"]
    args = [sys.executable, "-m", "cli", "run", "configs/video.yaml", "--until", "preview",
            "--store", str(store), "-q"] + [a for s in sets for a in ("--set", s)]
    r = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr
    p = dag.plan(dag.load_config(ROOT / "configs" / "video.yaml", sets), until="preview",
                 store=store)
    g = p.store.artifact("pose", p.nodes["pose"].key).group()
    rp, flag, inl = (np.asarray(g[k][...]) for k in ("reproj_px", "flag", "inliers"))
    solved = flag == 0
    med = float(np.nanmedian(rp[solved][1:]))
    print(f"real clip: {solved.sum()}/{len(flag)} frames solved, median inlier reprojection "
          f"{med:.2f} px, median inliers {np.median(inl[solved]):.0f}")
    assert solved.mean() >= 0.6
    assert med < 1.0
    prev = np.asarray(p.store.artifact("preview", p.nodes["preview"].key).group()["frames"][0])
    cam = np.asarray(p.store.artifact("camera", p.nodes["camera"].key).group()["frames"][0])
    assert (prev != cam).any(axis=-1).sum() > 200        # the bracelet is drawn on frame 0
