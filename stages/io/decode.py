"""The `decode` stage: frames u8[T,H,W,3] sRGB of a video file or a folder of images (`file`,
streamed chunk by chunk; `start`, `end`, `stride`, `max_side`), or of the demo scene (`scene`).
Reading and probing are in stages/io/_video.py."""

from __future__ import annotations

import functools

from pydantic import Field, model_validator

from dag import StageConfig, stage, unchanged

FRAMES = {"frames": "u8[T,H,W,3] sRGB"}


def _check_range(cfg):
    """Both decode configs: `end` (one past the last source frame) must come after `start`."""
    if cfg.end is not None and cfg.end <= cfg.start:
        raise ValueError(f"end ({cfg.end}) must be greater than start ({cfg.start})")
    return cfg


class DecodeFileCfg(StageConfig):
    path: str = Field(..., description="video file or folder of frames")
    start: int = Field(0, ge=0, description="first source frame")
    end: int | None = Field(None, ge=1, description="one past the last source frame")
    stride: int = Field(1, ge=1, description="keep every n-th frame")
    max_side: int | None = Field(None, ge=16, description="downscale so the longer side fits")
    allow_short: bool = Field(False, description="a damaged file: use the frames before the "
                                                 "damage instead of failing")

    _end_after_start = model_validator(mode="after")(_check_range)


def _probe(cfg: DecodeFileCfg):
    import os

    st = os.stat(cfg.path) if os.path.exists(cfg.path) else None
    stamp = (st.st_size, st.st_mtime_ns) if st else None
    return _probe_cached(cfg.path, stamp, cfg.start, cfg.end, cfg.stride, cfg.max_side,
                         cfg.allow_short)


@functools.lru_cache(maxsize=16)
def _probe_cached(path, _stamp, start, end, stride, max_side, allow_short):
    """probe() decodes the whole file to count frames: do it once per file version."""
    from stages.io._video import probe

    return probe(path, start=start, end=end, stride=stride, max_side=max_side,
                 allow_short=allow_short)


def _prepare_file(cfg: DecodeFileCfg) -> dict:
    info = _probe(cfg)
    attrs = {"fps": info.fps, "source": info.path, "kind": info.kind,
             "has_audio": info.has_audio, "src_fps": info.src_fps,
             "src_frames": info.src_frames, "indices": list(info.indices),
             "src_size": [info.src_width, info.src_height],
             "audio_start_s": info.indices[0] / info.src_fps if info.indices else 0.0}
    if info.kind == "folder":            # bookkeeping ("_": not read downstream)
        attrs["_frame_digests"] = _frame_digests(info)
    return {"dims": {"T": info.frames, "H": info.height, "W": info.width}, "attrs": attrs}


def _frame_digests(info) -> list[str]:
    """Per output frame of a frames folder, a digest of its image file's bytes."""
    from pathlib import Path

    import xxhash

    from stages.io._video import _list_images

    files = _list_images(Path(info.path))
    return [xxhash.xxh3_128_hexdigest(files[i].read_bytes()) for i in info.indices]


def _changed_frames(cfg: DecodeFileCfg, previous) -> set[int] | None:
    """For `flow run -n`: the frames whose image file differs from those `previous` (an
    artifact of the same identity) was decoded from; None for a video file (it is decoded
    whole to know) or another selection."""
    import os

    if not os.path.isdir(cfg.path):
        return None
    old = previous.attrs().get("_frame_digests")
    new = _frame_digests(_probe(cfg))
    if old is None or len(old) != len(new):
        return None
    return {t for t, (a, b) in enumerate(zip(old, new)) if a != b}


@stage("decode", impl="file", config=DecodeFileCfg, outputs=FRAMES, kind="streaming",
       prepare=_prepare_file, external=lambda c: {"path": c.path}, predict=_changed_frames,
       default=True, version=1)
def decode_file(*, cfg: DecodeFileCfg, log, chunk: int = 8, attrs=None, previous=None):
    """Decode a video file or a folder of frames into sRGB frames (streamed chunk by chunk).
    A folder's chunks whose image files are those `previous` (its newest artifact of the same
    identity) was decoded from are taken from it, not decoded again (one edited image decodes
    its chunk only)."""
    import numpy as np

    from dag import unchanged
    from stages.io._video import iter_frames

    info = _probe(cfg)
    if getattr(info, "damage", None):
        log(f"{cfg.path}: {info.damage}; allow_short: using frames 0..{info.src_frames - 1}")
    if cfg.end is not None and cfg.end > info.src_frames:
        log(f"end={cfg.end} is past the clip's end: {cfg.path} has {info.src_frames} frames, "
            f"so frames {cfg.start}..{info.indices[-1]} are decoded")
    new = (attrs or {}).get("_frame_digests")
    old = previous.attrs.get("_frame_digests") if previous is not None else None
    if info.kind == "folder" and new is not None and old is not None and len(old) == len(new) \
            and len(new) == info.frames:
        for t0 in range(0, info.frames, chunk):
            t1 = min(info.frames, t0 + chunk)
            if new[t0:t1] == old[t0:t1]:
                yield t0, t1, {"frames": unchanged(previous, "frames")}
            else:
                yield t0, t1, {"frames": np.stack(list(iter_frames(info, t0, t1)))}
        return
    buf, t0 = [], 0
    for frame in iter_frames(info):
        buf.append(frame)
        if len(buf) == chunk:
            yield t0, t0 + len(buf), {"frames": np.stack(buf)}
            t0, buf = t0 + len(buf), []
    if buf:
        yield t0, t0 + len(buf), {"frames": np.stack(buf)}
    if t0 + len(buf) != info.frames:
        raise ValueError(f"{cfg.path}: decoded {t0 + len(buf)} frames, expected {info.frames}")


class DecodeSceneCfg(StageConfig):
    start: int = Field(0, ge=0)
    end: int | None = Field(None, ge=1)
    stride: int = Field(1, ge=1)

    _end_after_start = model_validator(mode="after")(_check_range)


def _scene_indices(cfg: DecodeSceneCfg, n_src: int) -> list[int]:
    end = n_src if cfg.end is None else min(cfg.end, n_src)
    idx = list(range(cfg.start, end, cfg.stride))
    if not idx:
        raise ValueError(f"decode: start={cfg.start}, end={cfg.end} select no frame of the "
                         f"{n_src}-frame scene")
    return idx


def _prepare_scene(cfg: DecodeSceneCfg, scene) -> dict:
    src = scene["frames"]
    idx = _scene_indices(cfg, src.shape[0])
    fps = scene.attrs.get("fps", 30.0) / cfg.stride
    return {"dims": {"T": len(idx), "H": src.shape[1], "W": src.shape[2]},
            "attrs": {"fps": fps, "source": "scene", "kind": "scene", "has_audio": False,
                      "indices": idx, "audio_start_s": 0.0}}


@stage("decode", impl="scene", config=DecodeSceneCfg, outputs=FRAMES, kind="per_frame", window=0,
       inputs={"scene": "scene"}, prepare=_prepare_scene, version=1)
def decode_scene(scene, *, cfg: DecodeSceneCfg, t: slice) -> dict:
    """Take the frames of the built-in demo scene (from its first frame, every frame: links to
    the scene's chunks, no copy)."""
    idx = _scene_indices(cfg, scene["frames"].shape[0])[t]
    if cfg.stride == 1 and cfg.start == 0:
        return {"frames": unchanged(scene)}
    if cfg.stride == 1:
        return {"frames": scene["frames"][idx[0]:idx[-1] + 1]}
    return {"frames": scene["frames"].oindex[idx]}
