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


def test_each_chunk_reads_within_its_footprint_and_the_landmarks_on_its_own_frames():
    """scores declares that its chunk [t0, t1) reads the videos and regions to t1 (pairs)
    and the landmarks on [t0, t1) only: run on recorded inputs (an arm mask and widths on),
    every role's reads lie within its footprint, which they fill."""
    from dag import REGISTRY
    from recording import Reads

    si = REGISTRY["scores"].impls["default"]
    rng = np.random.default_rng(5)
    T, H, W = 13, 32, 40
    vid = {k: rng.integers(0, 255, (T, H, W, 3), dtype=np.uint8)
           for k in ("camera", "preview", "srgb", "blend")}
    soft = np.zeros((T, H, W), np.float16)
    soft[:, 10:20, 12:24] = 1.0
    bg = np.ones((T, H, W), np.uint8)
    bg[:, 6:24, 8:28] = 0
    arm = np.zeros((T, H, W), np.uint8)
    arm[:, 4:28, 4:36] = 1
    width = np.full(T, 12.0, np.float32)
    cfg = si.config()
    for t0 in range(0, T, 4):
        t1 = min(T, t0 + 4)
        seen: dict = {}
        si.fn(*[{"frames": Reads(vid[k], seen, k)} for k in ("camera", "preview", "srgb",
                                                             "blend")],
              {"bracelet": Reads(soft, seen, "regions"),
               "background": Reads(bg, seen, "regions")},
              {"mask": Reads(arm, seen, "landmarks"),
               "width_px": Reads(width, seen, "landmarks")},
              cfg=cfg, t=slice(t0, t1),
              attrs={"arm": True, "widths": True, "median_width_px": None})
        assert set(seen) == {"camera", "preview", "srgb", "blend", "regions", "landmarks"}
        for role, frames in seen.items():
            lo, hi = si.span_of(cfg, t0, t1, T, role)
            assert set(frames) == set(range(lo, hi)), (role, t0, sorted(frames), (lo, hi))
        assert si.span_of(cfg, t0, t1, T, "landmarks") == (t0, t1)
