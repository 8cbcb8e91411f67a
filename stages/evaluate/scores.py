"""The `scores` stage: the per-frame measures behind the metrics report, chunk by chunk (so
that an edit of a few frames rescores only their chunks): the warping error (Lai et al. 2018)
of the preview, enhanced and final videos in the bracelet's region M, their frame-to-frame
change in M, the final video against the plain render (PSNR/SSIM in M), smoothing's ghost
pixels and the contact shadow on the skin ring next to the bracelet. A pair score at frame t
is that of frames t and t+1 (NaN at the last frame). `metrics` reduces them to metrics.json."""

from __future__ import annotations

from dag import StageConfig, frames_dims, stage

VIDEOS = ("preview", "enhanced", "final")
RING_WIDTHS = 0.15   # the contact-shadow ring: this share of the wrist's width (~8 mm of skin)

SCORES = {**{f"warp_{k}": "f64[T] warping error in M of frames t, t+1 (sRGB 0..1, squared)"
             for k in VIDEOS},
          **{f"step_{k}": "f64[T] mean |frame t+1 - frame t| in M, 0..1" for k in VIDEOS},
          "psnr": "f64[T] dB, final vs preview (the plain render) in M",
          "ssim": "f64[T] final vs preview in M",
          "ghost_pixels": "i64[T] smoothing's pixels off the refined frame",
          "ring_enhanced": "f64[T] luminance ratio enhanced / preview on the skin ring",
          "ring_final": "f64[T] luminance ratio final / preview on the skin ring",
          "dark_enhanced": "i64[T] ring pixels darkened by 10 % or more (enhanced)",
          "dark_final": "i64[T] ring pixels darkened by 10 % or more (final)"}


class ScoresCfg(StageConfig):
    pass


def _prepare(cfg, camera, regions, landmarks=None, **_views) -> dict:
    """The clip-level facts every chunk's ring uses: whether the landmark stage saw an arm
    (its mask then bounds the ring) and the wrist width standing in for frames without one.
    They are the artifact's attrs, so they are part of every chunk's signature."""
    import numpy as np

    from stages.common.frames import READ

    arm = False
    if landmarks is not None and "mask" in landmarks:
        m = landmarks["mask"]
        if tuple(m.shape) == tuple(regions["background"].shape):
            c = max(READ, m.chunks[0])
            arm = any(bool(np.asarray(m[t0:t0 + c]).any()) for t0 in range(0, m.shape[0], c))
    widths, width = False, None
    if arm and "width_px" in landmarks:
        w = np.asarray(landmarks["width_px"][:], np.float64)
        fin = np.isfinite(w)
        widths = bool(fin.any())
        # the stand-in only where some frame needs one (else one frame's width moving would
        # change it, and with it every chunk's signature)
        width = float(np.nanmedian(w)) if widths and not fin.all() else None
    return {"dims": frames_dims(camera),
            "attrs": {"arm": arm, "widths": widths, "median_width_px": width}}


def _footprint(cfg, t0: int, t1: int, T: int) -> dict:
    """The landmarks (the ring's arm mask and widths) are read on the chunk's own frames;
    the videos and regions one frame further (the window)."""
    return {"landmarks": (t0, t1)}


# a frame's pairs read the next frame: the window is nothing before a chunk, one frame after
@stage("scores", impl="default", config=ScoresCfg, kind="per_frame", window=(0, 1),
       footprint=_footprint,
       inputs={"camera": "camera", "preview": "preview", "srgb": "srgb", "blend": "blend",
               "regions": "regions", "landmarks": "landmarks"},
       outputs=SCORES, prepare=_prepare, default=True, version=1)
def scores(camera, preview, srgb, blend, regions, landmarks, *, cfg: ScoresCfg, t: slice,
           attrs) -> dict:
    """The per-frame scores of frames t (pairs: t and t+1)."""
    import numpy as np

    from stages.evaluate._scores import (
        ghost_pixels,
        region_scores,
        ring_darkening,
        skin_rings,
        warping_errors,
    )

    T = camera["frames"].shape[0]
    t0, t1 = t.start, t.stop
    hi = min(T, t1 + 1)                      # the pairs need the next chunk's first frame
    src = np.asarray(camera["frames"][t0:hi])
    soft = np.asarray(regions["bracelet"][t0:hi], np.float32)
    M = soft > 0.5
    vids = {"preview": np.asarray(preview["frames"][t0:hi]),
            "enhanced": np.asarray(srgb["frames"][t0:hi]),
            "final": np.asarray(blend["frames"][t0:hi])}
    n = t1 - t0
    out = {}
    warp = warping_errors(vids, src, M)
    for k, name in zip(("preview", "enhanced", "final"), VIDEOS):
        w = np.full(n, np.nan)
        w[:len(warp[k])] = warp[k][:n]
        out[f"warp_{name}"] = w
        v, s = vids[k], np.full(n, np.nan)
        for i in range(min(n, len(v) - 1)):
            both = M[i + 1] & M[i]
            if both.any():
                s[i] = np.abs(v[i + 1].astype(np.float32) - v[i].astype(np.float32))[both].mean() \
                    / 255.0
        out[f"step_{name}"] = s
    fid = np.array([region_scores(vids["final"][i], vids["preview"][i], M[i])
                    for i in range(n)], np.float64).reshape(n, 2)
    out["psnr"], out["ssim"] = fid[:, 0], fid[:, 1]
    out["ghost_pixels"] = ghost_pixels(vids["final"][:n], vids["enhanced"][:n], soft[:n])
    bg = np.asarray(regions["background"][t0:t1], bool)
    arm = np.asarray(landmarks["mask"][t0:t1]) > 0 if attrs.get("arm") else None
    ring_px = None
    if arm is not None and attrs.get("widths"):
        w = np.asarray(landmarks["width_px"][t0:t1], np.float64)
        stand_in = attrs.get("median_width_px")
        ring_px = RING_WIDTHS * np.where(np.isfinite(w), w,
                                         np.nan if stand_in is None else stand_in)
    rings = skin_rings(soft[:n], bg, arm=arm, ring_px=ring_px)
    out["ring_enhanced"], out["dark_enhanced"] = ring_darkening(
        vids["enhanced"][:n], vids["preview"][:n], soft[:n], rings=rings)
    out["ring_final"], out["dark_final"] = ring_darkening(
        vids["final"][:n], vids["preview"][:n], soft[:n], rings=rings)
    return out
