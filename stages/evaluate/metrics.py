"""Metrics of a run (whole clip): the per-frame scores of the `scores` stage (warping error of
Lai et al. 2018 of the preview, enhanced and final videos in the bracelet's region,
frame-to-frame consistency, the bracelet's fidelity to its plain render, ghosts, the contact
shadow's ring) reduced to the clip's; on the demo also pose error and PSNR/SSIM against the
oracle, and CLIP scores where a local model is given. Written as metrics.json (and per-frame
arrays)."""

from __future__ import annotations

from pydantic import Field

from dag import StageConfig, stage


class MetricsCfg(StageConfig):
    truth: bool = Field(False, description="the demo scene: also pose error against its truth")
    oracle: bool = Field(False, description="the demo scene: also PSNR/SSIM against the oracle "
                                            "(renders it)")
    clip: str | None = Field(None, description="local CLIP model folder (transformers, or "
                                               "open_clip where it imports) for the CLIP "
                                               "temporal consistency and CLIP score")
    clip_reference: str | None = Field(None, description="reference image of the bracelet for "
                                                         "the CLIP score (default: its plain "
                                                         "render at the placement frame)")
    clip_device: str = Field("cpu", description="torch device of the CLIP model")
    annotations: str | None = Field(None, description="hand-made annotations of a real clip "
                                    "(tests/data/annotations/*.json): score the bracelet's "
                                    "centre, axis, recall and stability against them")
    output: str | None = Field("out/{name}/metrics.json",
                               description="where metrics.json is copied ({name}: the run's name)")


def _inputs(c: MetricsCfg) -> dict:
    d = {"scores": "scores", "regions": "regions", "landmarks": "landmarks"}
    if c.clip is not None or c.oracle:
        d.update({"preview": "preview", "srgb": "srgb", "blend": "blend"})
    if c.annotations is not None:
        d["camera"] = "camera"
    if c.truth or c.oracle:
        d.update({"scene": "scene", "pose": "pose", "decode": "decode", "occlude": "occlude",
                  "splat": "splat"})
    if c.oracle:
        d["oracle"] = "oracle"
    if c.annotations is not None:
        d.update({"pose": "pose", "decode": "decode"})
    if c.clip is not None and c.clip_reference is None:
        d.update({"render": "render", "place": "place"})
    return d


def _external(c: MetricsCfg) -> dict:
    return {k: v for k, v in (("clip", c.clip), ("clip_reference", c.clip_reference),
                              ("annotations", c.annotations)) if v is not None}


def _mean(x):
    import numpy as np

    x = np.asarray(x, np.float64)
    return float(np.nanmean(x)) if np.isfinite(x).any() else None


def _median(x):
    import numpy as np

    x = np.asarray(x, np.float64)
    return float(np.nanmedian(x)) if np.isfinite(x).any() else None


@stage("metrics", impl="default", config=MetricsCfg, inputs=_inputs,
       outputs={"warp_preview": "f64[S] warping error in M per frame pair",
                "warp_enhanced": "f64[S] warping error in M per frame pair",
                "warp_final": "f64[S] warping error in M per frame pair",
                "ghost_pixels": "i64[T] per frame: smoothing's pixels off the refined frame",
                "ring_ratio": "f64[T] per frame: enhanced / preview next to the bracelet"},
       files=("metrics.json",), nokey=("output", "clip_device"), external=_external,
       exports=lambda c: {"metrics.json": c.output}, default=True, version=2)
def metrics(scores, regions, landmarks=None, camera=None, preview=None, srgb=None, blend=None,
            scene=None, pose=None, decode=None, occlude=None, splat=None, oracle=None,
            render=None, place=None, *, cfg: MetricsCfg, out_dir, progress) -> dict:
    """The report of the per-frame scores (stages/evaluate/scores.py); CLIP, truth-based and
    oracle scores on the whole clip where asked."""
    import json
    import math

    import numpy as np

    from stages.evaluate._scores import region_scores
    from stages.evaluate.scores import RING_WIDTHS, SCORES

    phases = progress(1 + (scene is not None and pose is not None) + (oracle is not None),
                      "scores")
    sc = {k: np.asarray(scores[k][:]) for k in SCORES}
    T = len(sc["psnr"])
    names = ("preview", "enhanced", "final")
    warp = {k: sc[f"warp_{k}"][:max(T - 1, 0)] for k in names}
    consistency = {k: _mean(sc[f"step_{k}"][:max(T - 1, 0)]) for k in names}
    ghosts = sc["ghost_pixels"].astype(np.int64)
    ring, ring_f = sc["ring_enhanced"], sc["ring_final"]
    ring_dark, ring_dark_f = sc["dark_enhanced"], sc["dark_final"]
    drawn = np.isfinite(ring)
    arm = bool(scores.attrs.get("arm"))
    ring_px = arm and bool(scores.attrs.get("widths"))
    phases()
    report = {
        "frames": int(T),
        "warping_error_in_M": {k: _mean(v) for k, v in warp.items()},
        "ghost_pixels": {"frames_with_any": int((ghosts > 0).sum()), "max": int(ghosts.max(
            initial=0)), "total": int(ghosts.sum()),
            "what": "pixels outside the grown bracelet mask where the final video differs "
                    "from the enhanced one by more than 40 levels"},
        "shadow_ring": {"frames": int(drawn.sum()),
                        "median_ratio_enhanced": _median(ring),
                        "median_ratio_final": _median(ring_f),
                        "darkened_px_per_frame_enhanced": _mean(np.where(drawn, ring_dark,
                                                                         np.nan)),
                        "darkened_px_per_frame_final": _mean(np.where(drawn, ring_dark_f,
                                                                      np.nan)),
                        "ring": (f"the arm (landmark mask), {RING_WIDTHS} wrist widths wide"
                                 if ring_px else "the arm (landmark mask), 0.5 % "
                                 "of the diagonal wide" if arm else
                                 "all pixels outside M_bg (no arm mask), 0.5 % of the "
                                 "diagonal wide"),
                        "what": "luminance ratio to the preview on the ring next to the "
                                "bracelet (1: no shadow); pixels darkened by 10 % or more"},
        "frame_to_frame_abs_diff_in_M": consistency,
        "final_vs_plain_render_in_M": {"psnr_db": _mean(sc["psnr"]), "ssim": _mean(sc["ssim"])},
        "clip": ({"skipped": "no local CLIP model given (metrics.clip)"} if cfg.clip is None
                 else _clip(cfg, {k: v["frames"][:] for k, v in (("preview", preview),
                                                                 ("enhanced", srgb),
                                                                 ("final", blend))},
                            regions, render, place, progress)),  # CLIP embeds whole videos
    }
    if scene is not None and pose is not None:
        from scipy.spatial.transform import Rotation

        est = pose["poses"][:]
        idx = [int(i) for i in (decode.attrs.get("indices") or range(len(est)))]
        truth = scene["bracelet_pose"].oindex[idx]
        rot = [math.degrees(Rotation.from_matrix(a[:3, :3].T @ b[:3, :3]).magnitude())
               for a, b in zip(est, truth)]
        trans = np.linalg.norm(est[:, :3, 3] - truth[:, :3, 3], axis=1)
        report["pose"] = {"median_rotation_deg": float(np.median(rot)),
                          "median_translation_mm": float(1000 * np.median(trans)),
                          "max_rotation_deg": float(np.max(rot)),
                          "max_translation_mm": float(1000 * np.max(trans))}
        report["occlusion_iou"] = _occlusion_iou(occlude, splat, scene, truth, idx)
        phases()
    if cfg.annotations is not None:
        from stages.evaluate.real import score_run

        report["annotations"] = score_run(cfg.annotations, pose, decode, camera, landmarks)
    if oracle is not None:
        orc = _blocks(oracle["frames"])
        region = _Frames(_blocks(regions["background"]), lambda a: ~np.asarray(a, bool))
        vids = {"preview": _blocks(preview["frames"]), "enhanced": _blocks(srgb["frames"]),
                "final": _blocks(blend["frames"])}
        report["vs_oracle_in_M_and_M_surr"] = {}
        for k, v in vids.items():
            sc = np.array([region_scores(v[t], orc[t], region[t]) for t in range(len(v))])
            report["vs_oracle_in_M_and_M_surr"][k] = {"psnr_db": _mean(sc[:, 0]),
                                                       "ssim": _mean(sc[:, 1])}
        phases()
    (out_dir / "metrics.json").write_text(json.dumps(report, indent=2))
    return {"warp_preview": warp["preview"], "warp_enhanced": warp["enhanced"],
            "warp_final": warp["final"], "ghost_pixels": ghosts, "ring_ratio": ring,
            "attrs": {"summary": report}}


BLOCK = 4   # zarr chunks per read: each zarr call costs ~10 ms beside the data's own


def _blocks(arr):
    """A FrameCache reading BLOCK chunks at a time (32 frames at the default chunk of 8):
    metrics walks several arrays several times."""
    from stages.common.frames import FrameCache

    return FrameCache(arr, BLOCK)


class _Frames:
    """frames[t] = fn(base[t]): a per-frame view (a mask from a stored map, ...), computed
    when asked, so that no whole-clip array is held."""

    def __init__(self, base, fn):
        self.base, self.fn = base, fn

    def __len__(self):
        return len(self.base)

    def __getitem__(self, t):
        return self.fn(self.base[t])


def _clip(cfg: MetricsCfg, vids, regions, render, place, progress) -> dict:
    """CLIP temporal consistency and CLIP score (stages/evaluate/clip.py) of each video, whole frames
    and cropped to the bracelet's region; the reference is the user's image or the plain
    render of the bracelet at the placement frame over white (a gallery picture)."""
    import numpy as np

    from stages.common.frames import mask_box
    from stages.evaluate.clip import clip_metrics

    if cfg.clip_reference is not None:
        import cv2

        img = cv2.imread(cfg.clip_reference, cv2.IMREAD_COLOR)
        if img is None:
            raise ValueError(f"metrics: cannot read the CLIP reference image "
                             f"{cfg.clip_reference}")
        ref = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    else:
        f = int(place.attrs["frame"])
        x0, y0, x1, y1 = (int(v) for v in render["box"][f])
        if x0 < 0:
            raise ValueError("metrics: the bracelet is not rendered at the placement frame; "
                             "give metrics.clip_reference (an image of the bracelet)")
        a = np.asarray(render["alpha"][f, y0:y1, x0:x1], np.float32)[..., None]
        c = np.asarray(render["rgb"][f, y0:y1, x0:x1], np.float32)
        ref = np.clip(255 * (a * c + (1 - a)), 0, 255).astype(np.uint8)
    bg = np.asarray(regions["background"][:], bool)
    T, H, W = bg.shape
    boxes = np.tile([0, 0, W, H], (T, 1))
    for t in range(T):
        c = mask_box(~bg[t])
        if c is not None:
            boxes[t] = [c[1].start, c[0].start, c[1].stop, c[0].stop]
    tick = progress(2 * len(vids) * T, "CLIP")
    whole = clip_metrics(vids, ref, cfg.clip, device=cfg.clip_device, progress=tick)
    crop = clip_metrics(vids, ref, cfg.clip, device=cfg.clip_device, crop_boxes=boxes,
                        progress=tick)
    return {"model": whole["model"], "reference": cfg.clip_reference or "plain render",
            **{k: {"temporal_consistency": whole[k]["temporal_consistency"],
                   "clip_score": whole[k]["clip_score"],
                   "temporal_consistency_bracelet_region": crop[k]["temporal_consistency"],
                   "clip_score_bracelet_region": crop[k]["clip_score"]} for k in vids}}


def _occlusion_iou(occlude, splat, scene, truth, idx) -> float:
    """IoU over the clip of the estimated visible bracelet (occlude.visible) and the true one:
    the bracelet rendered at its true pose (alpha >= 0.5) where it is in front of the scene's
    true depth."""
    import numpy as np

    from stages.common.frames import FrameCache
    from stages.splat.gaussians import from_view
    from stages.splat.raster import render

    g = from_view(splat)
    K = np.asarray(scene["K"][:], np.float64)
    D, vis = FrameCache(scene["depth"]), FrameCache(occlude["visible"])
    H, W = scene["depth"].shape[1:3]
    inter = union = 0
    for t, P in enumerate(truth):
        r = render(g, viewmat=P, K=K, width=W, height=H)   # only the bracelet's box
        v = np.asarray(vis[t], bool)
        n_est = int(v.sum())
        if r.box is None:
            union += n_est
            continue
        x0, y0, x1, y1 = r.box
        f = r.finished()
        true_vis = (f["alpha"] >= 0.5) & (f["depth"] <= D[idx[t]][y0:y1, x0:x1])
        both = int((true_vis & v[y0:y1, x0:x1]).sum())
        inter += both
        union += int(true_vis.sum()) + n_est - both
    return inter / union if union else float("nan")
