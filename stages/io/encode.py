"""The `encode` stage: H.264 mp4 of a frames artifact at the source frame rate with the
source's audio (imageio-ffmpeg's ffmpeg; stages/io/_video_out.py), a contact-sheet PNG, and
optionally a side-by-side video of several stages (e.g. input | preview | final)."""

from __future__ import annotations

from pydantic import Field

from dag import StageConfig, stage


class EncodeCfg(StageConfig):
    input: str = Field("blend", description="stage whose `frames` are encoded: blend (the "
                                            "final video), srgb (enhanced), preview, decode")
    output: str | None = Field("out/{name}/video.mp4",
                               description="where the mp4 is copied ({name}: the run's name)")
    contact_sheet: str | None = Field("out/{name}/contact.png",
                                      description="where the sheet is copied")
    crf: int = Field(18, ge=0, le=51, description="x264 quality (lower is better)")
    audio: bool = Field(True, description="copy the source's audio track when it has one")
    sheet_frames: int = Field(12, ge=1, le=64)
    sides: list[str] = Field([], description="stages whose frames go left of the main video in "
                                             "a side-by-side mp4 (e.g. [camera, preview])")
    side_by_side: str | None = Field("out/{name}/side_by_side.mp4",
                                     description="where it is copied")


def _encode_inputs(c: EncodeCfg) -> dict:
    return {"frames": c.input, "source": "decode",
            **{f"side{i}": name for i, name in enumerate(c.sides)}}


# frames per segment the videos are encoded in (each from a key frame): what an edit of one
# frame re-encodes. Measured (x264 crf 18, 96 frames): against 32-frame segments 16 cost
# +5 % (backpack, 368x480, camera moving) and +12 % (cam1, 640x640, static) in file size
# and re-encode a segment in 0.3-0.5 s instead of 0.6-0.9 s; 8 cost +12 % and +39 %.
SEGMENT = 16


@stage("encode", impl="ffmpeg", config=EncodeCfg, inputs=_encode_inputs,
       files=("video.mp4", "contact.png", "side_by_side.mp4"),
       nokey=("output", "contact_sheet", "side_by_side"),
       exports=lambda c: {"video.mp4": c.output, "contact.png": c.contact_sheet,
                          "side_by_side.mp4": c.side_by_side if c.sides else None}, version=2)
def encode(frames, source, *, cfg: EncodeCfg, out_dir, progress, previous=None,
           **sides) -> dict:
    """Encode frames as H.264 mp4 at the source fps, with the source audio, and a contact
    sheet. The videos are encoded in segments (SEGMENT frames, each from a key frame) joined
    without re-encoding; a segment whose frames are the same as one of
    `previous` (the engine's: this stage's newest artifact of the same identity) is taken
    from it (a hard link), so an edit re-encodes the segments it touched."""
    import numpy as np

    from stages.common.frames import READ
    from stages.io._video_out import concat_mp4, contact_sheet

    arr = frames["frames"]
    T = arr.shape[0]
    sattrs = source.attrs
    fps = float(sattrs.get("fps", 30.0))
    chunk = READ
    tick = progress(T * (2 if cfg.sides else 1), "encode")
    audio = sattrs.get("source") if cfg.audio and sattrs.get("has_audio") else None
    old = set(previous.artifact.done_info().get("files", [])) if previous is not None else set()

    def read_frames(t0, t1):
        for c0 in range(t0, t1, chunk):
            part = arr[c0:min(t1, c0 + chunk)]
            yield from part
            tick(len(part))

    parts = _segments("video", [frames], T, read_frames, out_dir, previous, old, cfg.crf, fps,
                      "medium", tick)
    concat_mp4(parts, out_dir / "video.mp4", fps=fps, frames=T, audio_from=audio,
               audio_start_s=float(sattrs.get("audio_start_s", 0.0)))
    if cfg.sides:
        views = [sides[f"side{i}"] for i in range(len(cfg.sides))] + [frames]
        labels = cfg.sides + [cfg.input]
        Ts = min(v["frames"].shape[0] for v in views)
        parts = _segments("sides", views, Ts,
                          lambda t0, t1: _panels([v["frames"] for v in views], labels, t0, t1,
                                                 chunk, tick),
                          out_dir, previous, old, cfg.crf, fps, "veryfast", tick, labels)
        concat_mp4(parts, out_dir / "side_by_side.mp4", fps=fps, frames=Ts)
    picks = np.unique(np.linspace(0, T - 1, min(cfg.sheet_frames, T)).round().astype(int))
    contact_sheet([arr[int(i)] for i in picks], out_dir / "contact.png",
                  labels=[f"frame {int(i)}" for i in picks])
    return {"attrs": {"fps": fps, "frames": T, "audio": bool(audio)}}


def _segments(what, views, T, read, out_dir, previous, old, crf, fps, preset, tick,
              labels=()) -> list:
    """The segment files of one video, in order: seg-WHAT-T0-DIGEST.mp4, the digest naming
    the settings (crf, preset, fps, panel labels) and the content hashes of the zarr chunks
    of frames it shows (the inputs' chunk markers); one already in `previous` is
    hard-linked, the others encoded."""
    import os
    import shutil

    import xxhash

    from stages.io._video_out import encode_mp4

    # per input: frames per zarr chunk and each zarr chunk's content hash (its markers')
    tables = [v.artifact.part_hashes().get("frames", (1, None)) for v in views]
    out = []
    starts = list(range(0, T, SEGMENT))
    if len(starts) > 1 and T - starts[-1] < SEGMENT // 2:
        starts.pop()        # a last segment of 1-2 frames breaks the joined video's timing
    for t0, t1 in zip(starts, starts[1:] + [T]):
        name = None
        if all(h is not None for _c, h in tables):
            d = xxhash.xxh3_128(repr((what, (crf, preset, fps, *labels), t0, t1)).encode())
            for c, h in tables:
                d.update(repr(h[t0 // c:-(-t1 // c)]).encode())
            name = f"seg-{what}-{t0:06d}-{d.hexdigest()[:20]}.mp4"
        path = out_dir / (name or f"seg-{what}-{t0:06d}.mp4")
        if name is not None and name in old:
            src = previous.artifact.file_path(name)
            try:
                os.link(src, path)
            except OSError:
                shutil.copyfile(src, path)
            tick(t1 - t0)
        else:
            encode_mp4(read(t0, t1), path, fps=fps, crf=crf, preset=preset)
        out.append(path)
    return out


def _panels(arrays, labels, t0, t1, chunk, tick):
    """The side-by-side frames t0..t1: the arrays' frames next to each other, labelled."""
    import cv2
    import numpy as np

    for c0 in range(t0, t1, chunk):
        parts = [np.asarray(a[c0:min(t1, c0 + chunk)]) for a in arrays]
        for i in range(parts[0].shape[0]):
            panels = []
            for lab, p in zip(labels, parts):
                im = np.ascontiguousarray(p[i])
                cv2.putText(im, lab, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255),
                            2, cv2.LINE_AA)
                panels.append(im)
            yield np.hstack(panels)
        tick(parts[0].shape[0])
