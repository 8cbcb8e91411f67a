"""A per-frame observer of the arm: wrist, forearm axis, hand plane, arm mask, with confidences.

`mediapipe` (default): MediaPipe's bundled models, offline (Pose `pose_landmark_full` for
shoulder/elbow/wrist and its segmentation, Hands for the 21 landmarks, world landmarks and
handedness, the selfie segmenter where no body is seen); one arm is followed through the clip
by continuity (stages/geometry/_observe.py). `none`: no observation (every confidence 0), for
users without MediaPipe and for the demo scene; `place: auto` then cannot run, and the pose
rests on the anchors alone.

Its outputs feed `place: auto` (where and how wide the wrist is, which frame shows it best)
and the pose stage's landmark terms and safe-failure checks (is the bracelet on the arm?).
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from dag import StageConfig, stage

LANDMARKS = {"wrist": "f32[T,2] px wrist-crease centre (NaN = not seen)",
             "wrist_conf": "f32[T] 0..1",
             "elbow": "f32[T,2] px (NaN = not seen)",
             "elbow_conf": "f32[T] 0..1",
             "axis": "f32[T,2] unit image direction wrist -> elbow (NaN = not seen)",
             "axis_conf": "f32[T] 0..1",
             "width_px": "f32[T] apparent forearm width near the wrist, px (NaN = not seen)",
             "width_conf": "f32[T] 0..1",
             "hand": "f32[T,21,2] px MediaPipe hand landmarks (NaN = no hand)",
             "hand_world": "f32[T,21,3] m MediaPipe world landmarks",
             "hand_score": "f32[T] 0..1",
             "palm_normal": "f32[T,3] camera-frame unit normal of the hand plane (NaN = none)",
             "mask": "u8[T,H,W] 1 = arm / person",
             "conf": "f32[T] 0..1 how well the followed wrist and forearm are seen"}


class MediapipeCfg(StageConfig):
    arm: Literal["auto", "left", "right"] = Field(
        "auto", description="the person's arm to follow (auto: the one best seen, or the one "
                            "nearest `seed`)")
    seed: list[float] | None = Field(None, min_length=2, max_length=2,
                                     description="[x, y] px near the wrist to follow, on "
                                                 "seed_frame")
    seed_frame: int = Field(0, ge=0)
    max_side: int = Field(640, ge=64, le=4096,
                          description="the models run on frames downscaled to this long side")


def _missing() -> str | None:
    from stages.geometry._observe import missing

    return missing()


@stage("landmarks", impl="mediapipe", config=MediapipeCfg, outputs=LANDMARKS,
       inputs={"camera": "camera"}, available=_missing, default=True, version=1)
def landmarks_mediapipe(camera, *, cfg: MediapipeCfg, log, progress, memo=None) -> dict:
    """MediaPipe Pose + Hands + segmentation per frame; one arm followed by continuity."""
    import numpy as np

    from stages.common.frames import FrameCache, frame_keys
    from stages.geometry._observe import observe

    frames = camera["frames"]
    T = frames.shape[0]
    if cfg.seed_frame >= T:
        raise ValueError(f"landmarks: seed_frame {cfg.seed_frame} is past the clip's {T} frames")
    out = observe(FrameCache(frames), arm=cfg.arm, seed=cfg.seed, seed_frame=cfg.seed_frame,
                  max_side=cfg.max_side, progress=progress(T, "mediapipe"), memo=memo,
                  frame_keys=frame_keys(camera) if memo is not None else None)
    attrs = dict(out.pop("attrs", {}) or {})
    conf = np.asarray(out["conf"], np.float32)
    seen = int(np.sum(conf > 0.3))
    attrs.update({"frames": T, "seen_frames": seen})
    if seen < T:
        log(f"the {attrs.get('arm', 'followed')} wrist is seen well in {seen} of {T} frames")
    res = {k: np.asarray(out[k]) for k in LANDMARKS}
    res["mask"] = res["mask"].astype(np.uint8)
    for k in LANDMARKS:
        if k != "mask":
            res[k] = res[k].astype(np.float32)
    res["attrs"] = attrs
    return res


class NoneCfg(StageConfig):
    pass


@stage("landmarks", impl="none", config=NoneCfg, outputs=LANDMARKS,
       inputs={"camera": "camera"}, version=1)
def landmarks_none(camera, *, cfg: NoneCfg) -> dict:
    """No observation: every position NaN, every confidence 0, an empty arm mask."""
    return empty(camera["frames"].shape[:3])


def empty(dims) -> dict:
    """The `none` observation for T, H, W frames."""
    import numpy as np

    T, H, W = (int(d) for d in dims)
    nan = np.float32("nan")
    return {"wrist": np.full((T, 2), nan, np.float32), "wrist_conf": np.zeros(T, np.float32),
            "elbow": np.full((T, 2), nan, np.float32), "elbow_conf": np.zeros(T, np.float32),
            "axis": np.full((T, 2), nan, np.float32), "axis_conf": np.zeros(T, np.float32),
            "width_px": np.full(T, nan, np.float32), "width_conf": np.zeros(T, np.float32),
            "hand": np.full((T, 21, 2), nan, np.float32),
            "hand_world": np.full((T, 21, 3), nan, np.float32),
            "hand_score": np.zeros(T, np.float32),
            "palm_normal": np.full((T, 3), nan, np.float32),
            "mask": np.zeros((T, H, W), np.uint8), "conf": np.zeros(T, np.float32),
            "attrs": {"arm": None, "frames": T, "seen_frames": 0, "observer": "none"}}
