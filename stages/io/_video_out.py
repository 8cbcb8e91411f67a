"""Writing videos and pictures: H.264 mp4 through imageio-ffmpeg's bundled ffmpeg (OpenCV's
wheels cannot write H.264), with the source's audio muxed back; PNG frames; contact sheets.

Frames are u8[H,W,3] sRGB (grey u8[H,W] is accepted and repeated). Reading and probing are in
stages/io/_video.py.
"""

from __future__ import annotations

import math
import os
import re
import subprocess
import tempfile
import uuid
from fractions import Fraction
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from stages.io._video import (
    _END,
    MP4_COPY_AUDIO,
    _err,
    _ffmpeg,
    _input_section,
    _run_ffmpeg,
    _streams,
)

SHEET_GAP = 4              # contact sheet: pixels between tiles and around the border
SHEET_LABEL_H = 18         # contact sheet: height of the label strip under each tile
SHEET_BG = (22, 22, 22)    # contact sheet background, RGB
SHEET_FG = (225, 225, 225)  # contact sheet label colour, RGB


# --------------------------------------------------------------------------- encoding


def _fps_arg(fps: float) -> str:
    """Frame rate as an exact ffmpeg rational: 29.97002997 -> '30000/1001', 20.0 -> '20/1'."""
    for max_den in (1001, 1_000_000):
        f = Fraction(fps).limit_denominator(max_den)
        if abs(float(f) - fps) <= 1e-7 * fps:
            break
    return f"{f.numerator}/{f.denominator}"


def _as_rgb_u8(frame, i: int, path) -> np.ndarray:
    """Check one frame for encoding: u8 HxW (grey) or HxWx3 -> contiguous u8[H,W,3]."""
    a = np.asarray(frame)
    if a.dtype != np.uint8:
        raise _err(path, f"frame {i} has dtype {a.dtype}; frames must be uint8 RGB")
    if a.ndim == 2:
        a = np.repeat(a[:, :, None], 3, axis=2)
    if a.ndim != 3 or a.shape[2] != 3:
        raise _err(path, f"frame {i} has shape {a.shape}; expected (H, W, 3) RGB")
    return np.ascontiguousarray(a)


def _pipe_video(frames: Iterable[np.ndarray], tmp: Path, out: Path, fps: float, crf: int,
                faststart: bool, preset: str = "medium") -> int:
    """Encode frames to H.264 mp4 ``tmp`` through ffmpeg's stdin; return the frame count.

    ``out`` (the final path) is only used in error messages.
    """
    it = iter(frames)
    try:
        first = _as_rgb_u8(next(it), 0, out)
    except StopIteration:
        raise _err(out, "no frames to encode") from None
    h, w = first.shape[:2]
    if w % 2 or h % 2:
        raise _err(out, f"frame size {w}x{h} is odd; H.264 yuv420p needs even width and height "
                        "(use probe()'s width/height or crop a pixel)")
    cmd = [_ffmpeg(), "-hide_banner", "-nostdin", "-loglevel", "error", "-y",
           "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{w}x{h}", "-framerate", _fps_arg(fps),
           "-i", "pipe:0", "-map", "0:v:0", "-c:v", "libx264", "-preset", preset,
           "-crf", str(int(crf)), "-pix_fmt", "yuv420p", "-colorspace", "smpte170m",
           *(["-movflags", "+faststart"] if faststart else []), "-f", "mp4", str(tmp)]
    with tempfile.TemporaryFile() as errf:
        proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=errf)
        n, frame = 0, first
        try:
            while frame is not None:
                if frame.shape != first.shape:
                    raise _err(out, f"frame {n} has shape {frame.shape} but frame 0 has {first.shape}")
                proc.stdin.write(frame.data)
                n += 1
                nxt = next(it, _END)
                frame = None if nxt is _END else _as_rgb_u8(nxt, n, out)
            proc.stdin.close()
            rc = proc.wait()
        except BrokenPipeError:  # ffmpeg died; its stderr says why
            rc = proc.wait() or -1
        except BaseException:  # bad frame, producer error, Ctrl-C: stop ffmpeg, re-raise
            proc.kill()
            proc.wait()
            raise
        finally:
            if not proc.stdin.closed:
                try:
                    proc.stdin.close()
                except BrokenPipeError:
                    pass
        if rc != 0:
            errf.seek(0)
            tail = errf.read().decode("utf-8", "replace").strip().splitlines()[-3:]
            raise _err(out, f"ffmpeg failed encoding H.264 (exit {rc}): {' | '.join(tail)}")
    return n


def _audio_source(path) -> tuple[str | None, float | None]:
    """(codec of the first audio stream or None, container duration in s or None)."""
    a = Path(os.fspath(path)).expanduser()
    if not a.is_file():
        raise _err(a, "audio source not found")
    log = _run_ffmpeg(["-i", str(a)], 60)[1]
    codecs = _streams(log, "Audio")
    m = re.search(r"Duration: (\d+):(\d+):(\d+(?:\.\d+)?)", "\n".join(_input_section(log)))
    dur = int(m.group(1)) * 3600 + int(m.group(2)) * 60 + float(m.group(3)) if m else None
    return (codecs[0] if codecs else None), dur


def _mux_audio(video: Path, audio_from: str, codec: str, start_s: float, duration_s: float,
               tmp: Path, out: Path) -> None:
    """Copy ``video``'s H.264 stream plus ``audio_from``'s first audio stream into ``tmp``.

    Audio starts at ``start_s`` of ``audio_from`` and is cut at ``duration_s`` (the video's
    length; the video is never shortened). The audio is stream-copied when mp4 can hold
    ``codec``, else (or if copying fails) re-encoded to AAC. ``out`` names errors.
    """
    tail = ""
    for mode in (["copy"] if codec in MP4_COPY_AUDIO else []) + ["aac"]:
        args = ["-loglevel", "error", "-y", "-i", str(video),
                *(["-ss", f"{start_s:.6f}"] if start_s > 0 else []), "-i", audio_from,
                "-map", "0:v:0", "-map", "1:a:0", "-c:v", "copy", "-c:a", mode,
                *(["-b:a", "192k"] if mode == "aac" else []), "-t", f"{duration_s:.6f}",
                "-movflags", "+faststart", "-f", "mp4", str(tmp)]
        rc, log = _run_ffmpeg(args, 600)
        if rc == 0:
            return
        tail = " | ".join(log.strip().splitlines()[-3:])
    raise _err(out, f"ffmpeg failed adding audio from {audio_from}: {tail}")


def _into_place(tmp_v: Path, tmp_av: Path, out: Path, audio_from, codec, start_s: float,
                n: int, fps: float) -> None:
    """Rename the finished video `tmp_v` to `out`, with `audio_from`'s audio (codec: its
    codec, None for none) muxed in through `tmp_av` and cut to the n frames' length."""
    if codec is not None:
        _mux_audio(tmp_v, str(audio_from), codec, float(start_s), (n + 0.5) / float(fps),
                   tmp_av, out)
        os.replace(tmp_av, out)
    else:
        os.replace(tmp_v, out)


def encode_mp4(frames: Iterable[np.ndarray], path, *, fps: float, audio_from: str | None = None,
               audio_start_s: float = 0.0, crf: int = 18, preset: str = "medium") -> None:
    """Encode u8[H,W,3] RGB frames to an H.264 (libx264, yuv420p, +faststart) mp4 at ``path``.

    Args:
        frames: any iterable (consumed once, streamed); all frames the same even size.
        fps: output frame rate; kept exactly (e.g. 29.97002997 is written as 30000/1001).
        audio_from: a media file whose first audio stream is added (if it has one; if not,
            the output simply has no audio), starting at ``audio_start_s`` seconds of it and
            cut to the video's length. For a clip cut from source frame ``s`` use
            ``audio_start_s = s / info.src_fps``.
        crf: x264 quality, 0 (lossless) .. 51; 18 is visually near-transparent.
        preset: x264 speed preset (ultrafast .. veryslow): file size at that quality.

    Writes to a hidden temporary file in the same folder and renames it into place, so
    ``path`` is never left half-written. Raises VideoError on bad input or ffmpeg failure.
    """
    out = Path(os.path.abspath(Path(os.fspath(path)).expanduser()))
    try:
        ok = math.isfinite(float(fps)) and float(fps) > 0
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise _err(out, f"fps={fps!r} is invalid; it must be a positive number")
    if not 0 <= int(crf) <= 51:
        raise _err(out, f"crf={crf!r} is invalid; x264 accepts 0..51")
    codec = None
    if audio_from is not None:
        codec, dur = _audio_source(audio_from)
        end_s = math.inf if dur is None else dur
        if codec and not 0 <= audio_start_s < end_s:
            raise _err(audio_from, f"audio_start_s={audio_start_s} is outside its audio "
                                   f"(0 .. {end_s:.3f} s)")
    out.parent.mkdir(parents=True, exist_ok=True)
    tag = f".{out.stem}.{uuid.uuid4().hex[:8]}"
    tmp_v, tmp_av = out.with_name(tag + ".video.mp4"), out.with_name(tag + ".partial.mp4")
    try:
        n = _pipe_video(frames, tmp_v, out, float(fps), int(crf), faststart=codec is None,
                        preset=preset)
        _into_place(tmp_v, tmp_av, out, audio_from, codec, audio_start_s, n, fps)
    finally:
        for t in (tmp_v, tmp_av):
            t.unlink(missing_ok=True)


def concat_mp4(parts: list, path, *, fps: float, frames: int, audio_from: str | None = None,
               audio_start_s: float = 0.0) -> None:
    """Join H.264 mp4 segments made by encode_mp4 with the same settings (each starts with a
    key frame) into one mp4 at ``path`` without re-encoding (ffmpeg's concat demuxer, stream
    copy), then add the audio as encode_mp4 does, cut to ``frames`` at ``fps``. Written to a
    temporary file renamed into place. Raises VideoError on failure."""
    out = Path(os.path.abspath(Path(os.fspath(path)).expanduser()))
    if not parts:
        raise _err(out, "no segments to join")
    codec = None
    if audio_from is not None:
        codec, _dur = _audio_source(audio_from)
    out.parent.mkdir(parents=True, exist_ok=True)
    tag = f".{out.stem}.{uuid.uuid4().hex[:8]}"
    lst, tmp_v = out.with_name(tag + ".list.txt"), out.with_name(tag + ".video.mp4")
    tmp_av = out.with_name(tag + ".partial.mp4")
    try:
        lst.write_text("".join("file '" + str(Path(p).resolve()).replace("'", "'\\''") + "'\n"
                               for p in parts))
        rc, log = _run_ffmpeg(["-loglevel", "error", "-y", "-f", "concat", "-safe", "0",
                               "-i", str(lst), "-map", "0:v:0", "-c", "copy",
                               *(["-movflags", "+faststart"] if codec is None else []),
                               "-f", "mp4", str(tmp_v)], 600)
        if rc != 0:
            tail = " | ".join(log.strip().splitlines()[-3:])
            raise _err(out, f"ffmpeg failed joining {len(parts)} segments: {tail}")
        _into_place(tmp_v, tmp_av, out, audio_from, codec, audio_start_s, frames, fps)
    finally:
        for t in (lst, tmp_v, tmp_av):
            t.unlink(missing_ok=True)


# --------------------------------------------------------------------------- images


def write_png(img: np.ndarray, path) -> None:
    """Write u8[H,W] (grey) or u8[H,W,3] (RGB) as a PNG, atomically (temp file + rename)."""
    write_image(img, path, ".png")


def write_image(img: np.ndarray, path, fmt: str = ".png", params=()) -> Path:
    """Write u8[H,W] (grey) or u8[H,W,3] (RGB) encoded as `fmt` (an OpenCV suffix: .png,
    .jpg, ...; `params` its imwrite flags), atomically: a temp file renamed into place."""
    import cv2

    a = np.asarray(img)
    if a.dtype != np.uint8 or not (a.ndim == 2 or (a.ndim == 3 and a.shape[2] == 3)):
        raise ValueError(f"write_image needs uint8 HxW or HxWx3 RGB, got {a.dtype} {a.shape}")
    ok, buf = cv2.imencode(fmt, a if a.ndim == 2 else cv2.cvtColor(np.ascontiguousarray(a),
                                                                     cv2.COLOR_RGB2BGR),
                           list(params))
    if not ok:
        raise _err(path, f"{fmt[1:].upper()} encoding failed")
    out = Path(os.fspath(path)).expanduser()
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        tmp.write_bytes(buf.tobytes())
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
    return out


def _fit_tile(frame: np.ndarray, tw: int, th: int) -> np.ndarray:
    """Scale u8 RGB/grey ``frame`` to fit (th, tw), centred on the sheet background."""
    import cv2

    a = np.asarray(frame)
    if a.dtype != np.uint8 or not (a.ndim == 2 or (a.ndim == 3 and a.shape[2] in (3, 4))):
        raise ValueError(f"contact_sheet frames must be uint8 HxW or HxWx3, got {a.dtype} {a.shape}")
    if a.ndim == 2:
        a = np.repeat(a[:, :, None], 3, axis=2)
    h, w = a.shape[:2]
    s = min(tw / w, th / h)
    nw, nh = max(1, round(w * s)), max(1, round(h * s))
    interp = cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR
    small = cv2.resize(a[:, :, :3], (nw, nh), interpolation=interp)
    tile = np.empty((th, tw, 3), np.uint8)
    tile[:] = SHEET_BG
    y, x = (th - nh) // 2, (tw - nw) // 2
    tile[y:y + nh, x:x + nw] = small
    return tile


def _draw_label(canvas: np.ndarray, text: str, x: int, y: int, max_w: int) -> None:
    """Draw ``text`` (ASCII) left-aligned in the label strip whose top-left is (x, y)."""
    import cv2

    font, scale = cv2.FONT_HERSHEY_SIMPLEX, 0.42
    text = text.encode("ascii", "replace").decode()
    while text and cv2.getTextSize(text, font, scale, 1)[0][0] > max_w - 4:
        text = text[:-3] + ".." if len(text) > 3 else text[:-1]
    (_, th), _ = cv2.getTextSize(text, font, scale, 1)
    base = y + (SHEET_LABEL_H + th) // 2
    cv2.putText(canvas, text, (x + 2, base), font, scale, SHEET_FG, 1, cv2.LINE_AA)


def contact_sheet(frames, path, *, labels: Sequence[str] | None = None, cols: int | None = None,
                  tile_width: int = 320) -> None:
    """Write a PNG grid of ``frames`` with a small label under each tile.

    Args:
        frames: u8[N,H,W,3] array or a sequence of u8 HxWx3 / HxW frames (any sizes).
        labels: one string per frame; default the frame's position ``"0", "1", ...``.
        cols: tiles per row; default ``ceil(sqrt(N))``.
        tile_width: tile width in pixels; tile height follows the first frame's aspect.

    Sheet size: width ``cols*tile_width + (cols+1)*SHEET_GAP``, height
    ``rows*(tile_h + SHEET_LABEL_H) + (rows+1)*SHEET_GAP``, ``rows = ceil(N / cols)``.
    """
    frames = list(frames)
    n = len(frames)
    if n == 0:
        raise ValueError("contact_sheet needs at least one frame")
    labels = [str(i) for i in range(n)] if labels is None else [str(s) for s in labels]
    if len(labels) != n:
        raise ValueError(f"contact_sheet got {len(labels)} labels for {n} frames")
    cols = max(1, min(n, int(cols) if cols else math.ceil(math.sqrt(n))))
    rows = math.ceil(n / cols)
    h0, w0 = np.asarray(frames[0]).shape[:2]
    tw = int(tile_width)
    th = max(1, round(h0 * tw / w0))
    g, cell_h = SHEET_GAP, th + SHEET_LABEL_H
    sheet = np.empty((rows * cell_h + (rows + 1) * g, cols * tw + (cols + 1) * g, 3), np.uint8)
    sheet[:] = SHEET_BG
    for i, (f, lab) in enumerate(zip(frames, labels)):
        r, c = divmod(i, cols)
        x, y = g + c * (tw + g), g + r * (cell_h + g)
        sheet[y:y + th, x:x + tw] = _fit_tile(f, tw, th)
        _draw_label(sheet, lab, x, y + th, tw)
    write_png(sheet, path)
