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


@stage("encode", impl="ffmpeg", config=EncodeCfg, inputs=_encode_inputs,
       files=("video.mp4", "contact.png", "side_by_side.mp4"),
       nokey=("output", "contact_sheet", "side_by_side"),
       exports=lambda c: {"video.mp4": c.output, "contact.png": c.contact_sheet,
                          "side_by_side.mp4": c.side_by_side if c.sides else None}, version=1)
def encode(frames, source, *, cfg: EncodeCfg, out_dir, progress, **sides) -> dict:
    """Encode frames as H.264 mp4 at the source fps, with the source audio, and a contact sheet."""
    import numpy as np

    from stages.io._video_out import contact_sheet, encode_mp4

    arr = frames["frames"]
    T = arr.shape[0]
    sattrs = source.attrs
    fps = float(sattrs.get("fps", 30.0))
    chunk = arr.chunks[0]
    tick = progress(T * (2 if cfg.sides else 1), "encode")

    def gen():
        for t0 in range(0, T, chunk):
            part = arr[t0:min(T, t0 + chunk)]
            yield from part
            tick(len(part))

    audio = sattrs.get("source") if cfg.audio and sattrs.get("has_audio") else None
    encode_mp4(gen(), out_dir / "video.mp4", fps=fps, audio_from=audio,
               audio_start_s=float(sattrs.get("audio_start_s", 0.0)), crf=cfg.crf)
    if cfg.sides:
        _side_by_side([sides[f"side{i}"]["frames"] for i in range(len(cfg.sides))] + [arr],
                      cfg.sides + [cfg.input], out_dir / "side_by_side.mp4", fps, cfg.crf, tick)
    picks = np.unique(np.linspace(0, T - 1, min(cfg.sheet_frames, T)).round().astype(int))
    contact_sheet([arr[int(i)] for i in picks], out_dir / "contact.png",
                  labels=[f"frame {int(i)}" for i in picks])
    return {"attrs": {"fps": fps, "frames": T, "audio": bool(audio)}}


def _side_by_side(arrays, labels, path, fps: float, crf: int, tick=lambda n: None) -> None:
    """Panels of several frame arrays (same T, H, W) in one mp4, each labelled."""
    import cv2
    import numpy as np

    from stages.io._video_out import encode_mp4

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
            tick(parts[0].shape[0])

    encode_mp4(gen(), path, fps=fps, crf=crf, preset="veryfast")   # a viewing aid: speed first
