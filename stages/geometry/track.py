"""2-D tracking of the skin anchors through the clip, from the placement frame both ways.

`klt` (default): pyramidal Lucas-Kanade frame to frame with a forward-backward check; a point
that is lost stays lost (visible = 0, NaN coordinates), it is never silently re-seeded.
`cotracker`: CoTracker3 from a local clone of facebookresearch/co-tracker and a local checkpoint.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from dag import StageConfig, stage

TRACKS = {"tracks": "f32[T,P,2] px (NaN where lost)",
          "visible": "u8[T,P] 1 = tracked"}


class KltCfg(StageConfig):
    win: int = Field(21, ge=5, le=101, description="LK window, px (odd)")
    levels: int = Field(3, ge=0, le=8, description="pyramid levels")
    fb_thresh: float = Field(1.0, gt=0, description="forward-backward round-trip limit, px")
    min_ncc: float | None = Field(0.8, ge=-1, le=1, description="patch correlation check")
    highpass: float | None = Field(3.0, ge=0, description="track on the shading-free texture "
                                                          "(high-pass sigma, px; 0 = raw grey)")
    guide: Literal["dis", "none"] = Field("dis", description="start LK from DIS dense flow "
                                          "(large, fast motion) or at the old position")
    work_side: int | None = Field(640, ge=64, description="track on frames downscaled to this "
                                  "long side when larger (window sizes are in its pixels)")


def _result(tracks, visible) -> dict:
    import numpy as np

    vis = visible.astype(np.uint8)
    T = vis.shape[0]
    return {"tracks": tracks.astype(np.float32), "visible": vis,
            "attrs": {"visible_per_frame": vis.sum(1).astype(int).tolist(),
                      "lost_all": int(np.sum(vis.sum(1) == 0)), "frames": T}}


@stage("track", impl="klt", config=KltCfg, outputs=TRACKS,
       inputs={"camera": "camera", "place": "place"}, default=True, version=1)
def track_klt(camera, place, *, cfg: KltCfg, progress, memo=None) -> dict:
    """Pyramidal Lucas-Kanade with a forward-backward check. Each frame-to-frame step goes
    through the engine's memo: a rerun after an edit tracks again only the steps whose two
    frames or starting points changed."""
    from stages.common.frames import FrameCache, Resized, frame_keys
    from stages.geometry._track import klt_track

    frames = camera["frames"]
    seq, pts = FrameCache(frames), place["anchors"][:]
    side = max(frames.shape[1:3])
    small = None
    if cfg.work_side is not None and side > cfg.work_side:
        small = Resized(seq, cfg.work_side / side)
        seq, pts = small, small.to_small(pts)
    tracks, vis = klt_track(seq, int(place.attrs["frame"]), pts, win=cfg.win | 1,
                            levels=cfg.levels, fb_thresh=cfg.fb_thresh, min_ncc=cfg.min_ncc,
                            highpass=cfg.highpass or None,
                            guide=None if cfg.guide == "none" else cfg.guide,
                            progress=progress(frames.shape[0], "klt"), memo=memo,
                            frame_keys=frame_keys(camera) if memo is not None else None,
                            memo_key=[None if small is None else small.s])
    if small is not None:
        tracks = small.to_full(tracks)
    return _result(tracks, vis)


class CoTrackerCfg(StageConfig):
    repo: str = Field(..., description="local clone of facebookresearch/co-tracker")
    checkpoint: str | None = Field(None, description="CoTracker3 checkpoint (.pth)")
    entry: str = Field("cotracker3_offline", description="hubconf entry point")
    device: str = "cpu"


@stage("track", impl="cotracker", config=CoTrackerCfg, outputs=TRACKS,
       inputs={"camera": "camera", "place": "place"},
       external=lambda c: {"checkpoint": c.checkpoint}, nokey=("device",), version=1)
def track_cotracker(camera, place, *, cfg: CoTrackerCfg) -> dict:
    """CoTracker3 (local repository and checkpoint; never downloads)."""
    from stages.geometry._track import cotracker_track, load_cotracker

    model = load_cotracker(cfg.repo, cfg.checkpoint, entry=cfg.entry, device=cfg.device)
    tracks, vis = cotracker_track(model, camera["frames"][:], int(place.attrs["frame"]),
                                  place["anchors"][:], device=cfg.device)
    return _result(tracks, vis)
