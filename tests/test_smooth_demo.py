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
    print(f"warping error in M: preview {e_prev:.6f}, enhanced {e_enh:.6f}, final {e_fin:.6f} "
          f"(ratio {e_fin / e_enh:.3f}); final vs enhanced in M: PSNR {psnr:.2f} dB")
    # The goal: final <= 0.5 x enhanced while staying faithful (> 25 dB to the enhanced
    # frames in M). Measured with the defaults (2 Adam steps per frame, lr_dc 8e-3), on this
    # 2-core machine, 2026-12-20 (fourth session): enhanced 0.001633, final 0.000792 = 0.485 x
    # at 25.37 dB. THE MARGINS ARE THIN: 0.015 on the ratio, 0.4 dB on PSNR. History: lr_dc
    # 8.5e-3 gave enhanced 0.001719, final 0.000810 = 0.471 x at 25.52 dB until the contact
    # shadow's falloff became a view factor (stages/enhance/shadow.py): the enhanced frames
    # flicker less (0.001719 -> 0.001633) while the final stays at 0.000809, so the ratio
    # rose to 0.495 and lr_dc came down to 8e-3 (7.5e-3: 0.475 x at 25.20 dB). More than half
    # of the final's error is in M's soft edge (M 0.5..0.95, a tenth of M's pixels): the band's
    # outline jitters against the skin with the estimated pose, and neither the colour
    # smoothing nor the shadow (all shadow off: the same edge error) can remove that. Earlier:
    # lr_dc 1e-2 gave 0.480 x at 26.22 dB with the older enhancement, then 0.496 x with the old
    # smooth-shadow and 0.500 x with the one that never carries the bracelet out of M; sweeps
    # (steps x lr_dc -> ratio, PSNR, older enhancement): 2 x 1e-2 0.480 x 26.22 dB; 2 x 8.5e-3
    # 0.455 x 25.75; 2 x 8e-3 0.447 x 25.58; 2 x 7e-3 0.429 x 25.23; 3 x 1e-2 0.563 x 27.9.
    # Longer windows do not help (W 7: 0.502 x, W 9 sigma 2: 0.505 x): they average frames
    # seen at other poses. Float differences between machines moved the ratio by ~0.005
    # (generic, non-AVX code paths: 0.485 vs 0.480). The ratio is bounded below by the
    # preview's own (the plain render, nothing to flicker) and every setting that moves toward
    # it costs fidelity.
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
