"""Temporal smoothing on the demo: the final video flickers less than the enhanced one in the
bracelet (warping error, Lai et al. 2018) and stays close to it."""

from __future__ import annotations

import numpy as np
import pytest

import dag
import executor
from stages.evaluate._scores import warping_error

SETS = ["scene.frames=96", "decode.end=24", "splat.n=12000"]  # the demo's motion, 24 frames


@pytest.mark.slow
def test_final_flickers_less_than_the_enhanced_frames(tmp_path):
    out = tmp_path / "metrics.json"
    p = dag.plan(dag.load_config(None, SETS + [f"metrics.output={out}"]), until="metrics",
                 store=tmp_path / "st")
    executor.run(p, quiet=True, workers=2)

    def a(stage, name):
        return np.asarray(p.store.artifact(stage, p.nodes[stage].key).group()[name][...])

    src = a("camera", "frames")
    M = a("regions", "bracelet").astype(np.float32) > 0.5
    enh, fin, prev = a("srgb", "frames"), a("blend", "frames"), a("preview", "frames")
    e_enh = np.nanmean(warping_error(enh, src, M))
    e_fin = np.nanmean(warping_error(fin, src, M))
    e_prev = np.nanmean(warping_error(prev, src, M))     # the plain render: no enhancement
    d = fin[M].astype(np.float64) - enh[M].astype(np.float64)
    psnr = 10 * np.log10(255.0 ** 2 / np.mean(d ** 2))
    print(f"warping error in M: preview {e_prev:.5f}, enhanced {e_enh:.5f}, final {e_fin:.5f} "
          f"(ratio {e_fin / e_enh:.2f}); final vs enhanced in M: PSNR {psnr:.1f} dB")
    # the goal: final <= 0.5 x enhanced while staying faithful. Measured with the
    # default 2 Adam steps per frame: preview 0.00071, enhanced 0.00167, final 0.00080 (0.48 x)
    # at 26.2 dB to the enhanced frames in M; 3 steps gave 0.56 x at 27.9 dB, 1 step 0.39 x
    # at 24.1 dB. (Whole 96-frame clip: 0.68 x, below the preview's own 0.74 x: the source
    # video's flow misses the bracelet's edges, a floor no smoothing removes.)
    assert e_fin <= 0.5 * e_enh
    assert psnr > 25.0
    bg = a("regions", "background").astype(bool)
    assert np.array_equal(fin[bg], a("preview", "frames")[bg])     # still untouched
    import json

    m = json.loads(out.read_text())                            # the metrics stage agrees
    assert m["frames"] == len(src)
    assert abs(m["warping_error_in_M"]["final"] - e_fin) < 1e-9
    # first 24 frames of the roll, proxy depth: measured 2.0 deg; the full clip gives 0.87 deg
    assert m["pose"]["median_rotation_deg"] < 3.0 and m["pose"]["median_translation_mm"] < 6
    assert m["clip"]["skipped"].startswith("no local CLIP model")
    assert m["occlusion_iou"] > 0.85
