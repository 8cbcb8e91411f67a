"""The `scores` stage computes the metrics' per-frame measures chunk by chunk (so that an edit
rescores only its chunks): against the simple reference, the same _scores functions run over
the whole clip at once, it gives the same numbers at every frame, chunk boundaries included
(pair scores read the next chunk's first frame); metrics.json is their reduction."""

from __future__ import annotations

import json

import numpy as np

import dag
import executor


def test_scores_by_chunk_equal_the_whole_clip_reference(tmp_path):
    from stages.evaluate._scores import (
        ghost_pixels,
        region_scores,
        ring_darkening,
        skin_rings,
        warping_errors,
    )

    out = tmp_path / "metrics.json"
    p = dag.plan(dag.load_config(None, ["scene.frames=24", "splat.n=3000",
                                        f"metrics.output={out}"]),
                 until="metrics", store=tmp_path / "st")
    executor.run(p, quiet=True, workers=2)

    def arr(stage, name):
        return np.asarray(p.store.artifact(stage, p.nodes[stage].key).array(name)[...])

    src, soft = arr("camera", "frames"), arr("regions", "bracelet").astype(np.float32)
    bg = arr("regions", "background").astype(bool)
    vids = {"preview": arr("preview", "frames"), "enhanced": arr("srgb", "frames"),
            "final": arr("blend", "frames")}
    M = soft > 0.5
    sc = p.store.artifact("scores", p.nodes["scores"].key)
    got = {k: np.asarray(sc.array(k)[...]) for k in ("warp_preview", "warp_enhanced",
                                                     "warp_final", "psnr", "ssim",
                                                     "ghost_pixels", "ring_enhanced",
                                                     "step_final")}
    ref = warping_errors(vids, src, M)
    for k in ("preview", "enhanced", "final"):
        np.testing.assert_allclose(got[f"warp_{k}"][:-1], ref[k], rtol=1e-9, atol=1e-12)
        assert np.isnan(got[f"warp_{k}"][-1])
    fid = np.array([region_scores(vids["final"][t], vids["preview"][t], M[t])
                    for t in range(len(src))])
    np.testing.assert_allclose(got["psnr"], fid[:, 0], rtol=1e-9, equal_nan=True)
    np.testing.assert_allclose(got["ssim"], fid[:, 1], rtol=1e-9, equal_nan=True)
    np.testing.assert_array_equal(got["ghost_pixels"],
                                  ghost_pixels(vids["final"], vids["enhanced"], soft))
    ring, _ = ring_darkening(vids["enhanced"], vids["preview"], soft,
                             rings=skin_rings(soft, bg))          # the demo sees no arm
    np.testing.assert_allclose(got["ring_enhanced"], ring, rtol=1e-9, equal_nan=True)
    step = [np.abs(vids["final"][t + 1].astype(np.float32) - vids["final"][t].astype(
        np.float32))[M[t + 1] & M[t]].mean() / 255.0 if (M[t + 1] & M[t]).any() else np.nan
        for t in range(len(src) - 1)]
    np.testing.assert_allclose(got["step_final"][:-1], step, rtol=1e-6, equal_nan=True)
    assert np.isfinite(got["warp_final"][:-1]).any() and np.isfinite(got["psnr"]).any()
    # the report is their reduction
    m = json.loads(out.read_text())
    assert m["frames"] == 24
    assert abs(m["warping_error_in_M"]["final"] - np.nanmean(ref["final"])) < 1e-12
    assert abs(m["final_vs_plain_render_in_M"]["psnr_db"] - np.nanmean(fid[:, 0])) < 1e-9
