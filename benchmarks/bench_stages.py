"""A stage for the store-throughput benchmark: hands out precomputed frames, so the time
measured is the engine's (zarr writes, hashing, markers) and not the stage's."""

import numpy as np

from dag import StageConfig, stage

_FRAMES: dict = {}


def frames_for(frames: int, h: int, w: int, seed: int = 0) -> np.ndarray:
    key = (frames, h, w, seed)
    if key not in _FRAMES:
        rng = np.random.default_rng(seed)
        # smooth-ish content (compresses like video, unlike white noise)
        small = rng.integers(0, 255, (frames, h // 8, w // 8, 3), dtype=np.uint8)
        _FRAMES[key] = np.repeat(np.repeat(small, 8, axis=1), 8, axis=2)
    return _FRAMES[key]


class BenchCfg(StageConfig):
    frames: int = 300
    height: int = 480
    width: int = 640
    seed: int = 0


@stage("b_frames", impl="copy", config=BenchCfg, kind="per_frame", auto=False,
       outputs={"frames": "u8[T,H,W,3] sRGB"},
       prepare=lambda c: {"dims": {"T": c.frames, "H": c.height, "W": c.width}})
def b_frames(*, cfg, t):
    return {"frames": frames_for(cfg.frames, cfg.height, cfg.width, cfg.seed)[t]}
