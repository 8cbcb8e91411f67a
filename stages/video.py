"""Video I/O stages: `decode` (a video file, a folder of frames, or the demo scene) and `encode`
(H.264 mp4 through imageio-ffmpeg with the source audio, plus a contact-sheet PNG)."""

from __future__ import annotations

import functools

from pydantic import BaseModel, ConfigDict, Field

from dag import stage

FRAMES = {"frames": "u8[T,H,W,3] sRGB"}


class DecodeFileCfg(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)
    path: str = Field(..., description="video file or folder of frames")
    start: int = Field(0, ge=0, description="first source frame")
    end: int | None = Field(None, ge=1, description="one past the last source frame")
    stride: int = Field(1, ge=1, description="keep every n-th frame")
    max_side: int | None = Field(None, ge=16, description="downscale so the longer side fits")


def _probe(cfg: DecodeFileCfg):
    import os

    st = os.stat(cfg.path) if os.path.exists(cfg.path) else None
    stamp = (st.st_size, st.st_mtime_ns) if st else None
    return _probe_cached(cfg.path, stamp, cfg.start, cfg.end, cfg.stride, cfg.max_side)


@functools.lru_cache(maxsize=16)
def _probe_cached(path, _stamp, start, end, stride, max_side):
    """probe() decodes the whole file to count frames: do it once per file version."""
    from ._video import probe

    return probe(path, start=start, end=end, stride=stride, max_side=max_side)


def _prepare_file(cfg: DecodeFileCfg) -> dict:
    info = _probe(cfg)
    return {"dims": {"T": info.frames, "H": info.height, "W": info.width},
            "attrs": {"fps": info.fps, "source": info.path, "kind": info.kind,
                      "has_audio": info.has_audio, "src_fps": info.src_fps,
                      "src_frames": info.src_frames, "indices": list(info.indices),
                      "src_size": [info.src_width, info.src_height],
                      "audio_start_s": info.indices[0] / info.src_fps if info.indices else 0.0}}


@stage("decode", impl="file", config=DecodeFileCfg, outputs=FRAMES, streaming=True,
       prepare=_prepare_file, external=lambda c: {"path": c.path}, default=True, version=1)
def decode_file(*, cfg: DecodeFileCfg, chunk: int = 8):
    """Decode a video file or a folder of frames into sRGB frames (streamed chunk by chunk)."""
    import numpy as np

    from ._video import iter_frames

    info = _probe(cfg)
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


class DecodeSceneCfg(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)
    start: int = Field(0, ge=0)
    end: int | None = Field(None, ge=1)
    stride: int = Field(1, ge=1)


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


@stage("decode", impl="scene", config=DecodeSceneCfg, outputs=FRAMES, per_frame=True,
       inputs={"scene": "scene"}, prepare=_prepare_scene, version=1)
def decode_scene(scene, *, cfg: DecodeSceneCfg, t: slice) -> dict:
    """Take the frames of the built-in demo scene."""
    idx = _scene_indices(cfg, scene["frames"].shape[0])[t]
    if cfg.stride == 1:
        return {"frames": scene["frames"][idx[0]:idx[-1] + 1]}
    return {"frames": scene["frames"].oindex[idx]}


class EncodeCfg(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)
    input: str = Field("decode", description="stage whose `frames` are encoded")
    output: str | None = Field("out/video.mp4", description="where the mp4 is copied")
    contact_sheet: str | None = Field("out/contact.png", description="where the sheet is copied")
    crf: int = Field(18, ge=0, le=51, description="x264 quality (lower is better)")
    audio: bool = Field(True, description="copy the source's audio track when it has one")
    sheet_frames: int = Field(12, ge=1, le=64)
    sides: list[str] = Field([], description="stages whose frames go left of the main video in "
                                             "a side-by-side mp4 (e.g. [camera, preview])")
    side_by_side: str | None = Field("out/side_by_side.mp4", description="where it is copied")


def _encode_inputs(c: EncodeCfg) -> dict:
    return {"frames": c.input, "source": "decode",
            **{f"side{i}": name for i, name in enumerate(c.sides)}}


@stage("encode", impl="ffmpeg", config=EncodeCfg, inputs=_encode_inputs,
       files=("video.mp4", "contact.png", "side_by_side.mp4"),
       nokey=("output", "contact_sheet", "side_by_side"),
       exports=lambda c: {"video.mp4": c.output, "contact.png": c.contact_sheet,
                          "side_by_side.mp4": c.side_by_side if c.sides else None}, version=1)
def encode(frames, source, *, cfg: EncodeCfg, out_dir, **sides) -> dict:
    """Encode frames as H.264 mp4 at the source fps, with the source audio, and a contact sheet."""
    import numpy as np

    from ._video import contact_sheet, encode_mp4

    arr = frames["frames"]
    T = arr.shape[0]
    sattrs = source.attrs
    fps = float(sattrs.get("fps", 30.0))
    chunk = arr.chunks[0]

    def gen():
        for t0 in range(0, T, chunk):
            yield from arr[t0:min(T, t0 + chunk)]

    audio = sattrs.get("source") if cfg.audio and sattrs.get("has_audio") else None
    encode_mp4(gen(), out_dir / "video.mp4", fps=fps, audio_from=audio,
               audio_start_s=float(sattrs.get("audio_start_s", 0.0)), crf=cfg.crf)
    if cfg.sides:
        _side_by_side([sides[f"side{i}"]["frames"] for i in range(len(cfg.sides))] + [arr],
                      cfg.sides + [cfg.input], out_dir / "side_by_side.mp4", fps, cfg.crf)
    picks = np.unique(np.linspace(0, T - 1, min(cfg.sheet_frames, T)).round().astype(int))
    contact_sheet([arr[int(i)] for i in picks], out_dir / "contact.png",
                  labels=[f"frame {int(i)}" for i in picks])
    return {"attrs": {"fps": fps, "frames": T, "audio": bool(audio)}}


def _side_by_side(arrays, labels, path, fps: float, crf: int) -> None:
    """Panels of several frame arrays (same T, H, W) in one mp4, each labelled."""
    import cv2
    import numpy as np

    from ._video import encode_mp4

    T = min(a.shape[0] for a in arrays)
    chunk = arrays[-1].chunks[0]

    def gen():
        for t0 in range(0, T, chunk):
            parts = [np.asarray(a[t0:min(T, t0 + chunk)]) for a in arrays]
            for i in range(parts[0].shape[0]):
                panels = []
                for lab, p in zip(labels, parts):
                    im = np.ascontiguousarray(p[i])
                    cv2.putText(im, lab, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255),
                                2, cv2.LINE_AA)
                    panels.append(im)
                yield np.hstack(panels)

    encode_mp4(gen(), path, fps=fps, crf=crf, preset="veryfast")   # a viewing aid: speed first
