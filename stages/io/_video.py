"""Video and image-sequence I/O for wristflow.

Conventions used throughout:

* Frames are ``numpy.uint8`` arrays of shape ``(H, W, 3)`` in sRGB **RGB** order (not BGR).
* Frame *indices* in ``VideoInfo.indices`` count decoded source frames from 0; output frame
  ``t`` is source frame ``info.indices[t]``.
* Times are seconds (``float``), rates are frames per second.

Decoding goes through OpenCV's FFmpeg backend (``cv2.VideoCapture(..., cv2.CAP_FFMPEG)``);
container sanity checks and encoding go through imageio-ffmpeg's bundled ``ffmpeg`` binary
(OpenCV's wheels cannot write H.264). ``cv2``, ``imageio_ffmpeg`` and ``PIL`` are imported
inside functions so importing this module is cheap.

Every problem a user can cause (missing/corrupt file, bad range, ffmpeg failure) raises
:class:`VideoError` with one line naming the file and what is wrong.
"""

from __future__ import annotations

import math
import operator
import os
import re
import subprocess
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
FOLDER_FPS = 30.0          # frame rate assumed for a folder of images (it has none of its own)
MP4_COPY_AUDIO = {"aac", "mp3", "alac", "ac3", "eac3"}   # codecs stream-copied into .mp4
SCAN_TIMEOUT_S = 120.0     # limit for the demux-only ffmpeg sanity scan in probe()
_END = object()            # end-of-iterator sentinel


class VideoError(ValueError):
    """A user-facing problem with a video/frames input or output (one line of text)."""


@dataclass(frozen=True)
class VideoInfo:
    """What :func:`probe` found, plus the selection and output size to decode at.

    ``width``/``height`` are the output size in pixels (always even). When they differ from the
    source by at most one pixel per axis the frame is cropped at the right/bottom (pixel
    coordinates unchanged); otherwise it is resized, so x scales by ``width / src_width`` and y
    by ``height / src_height`` (equal up to rounding to even numbers).
    """

    path: str                  # absolute path of the file or folder
    kind: str                  # "file" or "folder"
    src_frames: int            # exact number of decodable frames in the source
    src_fps: float             # source frame rate (FOLDER_FPS for folders)
    src_width: int             # source frame width, pixels
    src_height: int            # source frame height, pixels
    indices: tuple[int, ...]   # selected source frame indices (start/end/stride)
    width: int                 # output width, pixels, even
    height: int                # output height, pixels, even
    fps: float                 # output frame rate = src_fps / stride
    has_audio: bool            # the file has at least one audio stream

    @property
    def frames(self) -> int:
        """Number of output frames (``len(indices)``)."""
        return len(self.indices)


# --------------------------------------------------------------------------- helpers


def _err(path, what: str) -> VideoError:
    """Build a one-line VideoError ``"<path>: <what>"``."""
    return VideoError(f"{path}: " + " ".join(str(what).split()))


@lru_cache(maxsize=1)
def _ffmpeg() -> str:
    """Path of imageio-ffmpeg's bundled ffmpeg binary."""
    import imageio_ffmpeg

    return imageio_ffmpeg.get_ffmpeg_exe()


def _run_ffmpeg(args: list[str], timeout: float) -> tuple[int, str]:
    """Run ffmpeg with ``args``; return (exit code, stderr text). Never reads stdin."""
    cmd = [_ffmpeg(), "-hide_banner", "-nostdin", *args]
    try:
        p = subprocess.run(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                           stderr=subprocess.PIPE, timeout=timeout)
    except subprocess.TimeoutExpired:
        return -1, f"[error] ffmpeg timed out after {timeout:.0f} s"
    return p.returncode, p.stderr.decode("utf-8", "replace")


def _natural_key(name: str) -> list:
    """Sort key so that ``frame2`` sorts before ``frame10``."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def _even_size(src_w: int, src_h: int, max_side: int | None) -> tuple[int, int]:
    """Output (width, height): fit in ``max_side`` keeping aspect, rounded to even numbers."""
    s = 1.0 if max_side is None else min(1.0, max_side / max(src_w, src_h))

    def even(x: float, cap: int) -> int:
        v = 2 * int(round(x / 2.0))
        return max(2, v - 2 if v > cap else v)

    cap_w = src_w if max_side is None else min(src_w, max_side)
    cap_h = src_h if max_side is None else min(src_h, max_side)
    return even(src_w * s, cap_w), even(src_h * s, cap_h)


def _select(path, n: int, start: int, end: int | None, stride: int) -> tuple[int, ...]:
    """Validate start/end/stride against ``n`` source frames; return the selected indices."""
    try:
        start, stride = operator.index(start), operator.index(stride)
        end = n if end is None else operator.index(end)
    except TypeError:
        raise _err(path, f"start/end/stride must be integers (got {start!r}, {end!r}, {stride!r})")
    if stride < 1:
        raise _err(path, f"stride={stride} is invalid; it must be >= 1")
    if start < 0:
        raise _err(path, f"start={start} is invalid; it must be >= 0")
    if start >= n:
        raise _err(path, f"start={start} is past the last frame (the source has {n} frames, 0..{n - 1})")
    if end <= start:
        raise _err(path, f"end={end} must be greater than start={start}")
    return tuple(range(start, min(end, n), stride))


# --------------------------------------------------------------------------- probe: files


def _input_section(log: str) -> list[str]:
    """Lines of ffmpeg's log that describe the *input* (before 'Output #'/'Stream mapping')."""
    return re.split(r"Output #|Stream mapping", log, maxsplit=1)[0].splitlines()


def _streams(log: str, kind: str) -> list[str]:
    """Codec names of the input's streams of ``kind`` ('Video' or 'Audio') in an ffmpeg log."""
    pat = re.compile(rf"Stream #\d+:\d+\S*: {kind}: (\w+)")
    return [m.group(1) for ln in _input_section(log) if (m := pat.search(ln))]


def _error_lines(log: str) -> list[str]:
    """ffmpeg log lines at level error/fatal (log made with ``-loglevel level+info``)."""
    lines = log.replace("\r", "\n").splitlines()
    return [re.sub(r"^\[[^]]*@ 0x[0-9a-f]+\] ", "", ln).replace("[error] ", "").replace("[fatal] ", "")
            for ln in lines if "[error]" in ln or "[fatal]" in ln]


def _packets(log: str) -> int | None:
    """Video packets a demux-only scan copied (its last `frame=` stats line), if it says."""
    m = re.findall(r"frame=\s*(\d+)", log)
    return int(m[-1]) if m else None


# Decoders may drop a few packets of an intact file (an edit list's priming frames: pillow
# holds 149 packets and decodes to 147); more missing than this means decoding broke off.
DAMAGE_SLACK = 4


def damage(decoded: int, packets: int | None) -> str | None:
    """A one-line description when `decoded` frames fall short of the file's `packets` by
    more than DAMAGE_SLACK (and at least 2 %): the file is damaged from frame `decoded` on."""
    if packets is None or packets - decoded <= max(DAMAGE_SLACK, packets // 50):
        return None
    return (f"the file is damaged: decoding fails at frame {decoded} of the {packets} it "
            f"holds (frames {decoded}..{packets - 1} are lost)")


def _scan_file(path: str) -> tuple[bool, str]:
    """Demux every video packet (no decoding) to catch unreadable/truncated files quickly.

    Returns (has_audio, full log). Raises VideoError when ffmpeg reports any error.
    Damage the demuxer cannot see (corrupt bytes inside a frame's data) shows later, when
    decoding yields fewer frames than the packets counted here (see `damage`).
    """
    rc, log = _run_ffmpeg(["-loglevel", "level+info", "-i", path,
                           "-map", "0:v:0?", "-c", "copy", "-f", "null", "-"], SCAN_TIMEOUT_S)
    errors = _error_lines(log)
    if "Error opening input" in log or "Input #" not in log:
        first = errors[0] if errors else f"ffmpeg exit code {rc}"
        hint = ("; the file is truncated, still being written, or not a video"
                if "moov atom not found" in first else "")
        raise _err(path, f"not a readable video (ffmpeg: {first}){hint}")
    if not _streams(log, "Video"):
        raise _err(path, "has no video stream")
    if errors:
        raise _err(path, f"video data is truncated or corrupt (ffmpeg: {errors[-1]}); "
                         "re-encode or re-download it")
    return bool(_streams(log, "Audio")), log


def _open_capture(path: str):
    """Open ``path`` with OpenCV's FFmpeg backend or raise VideoError."""
    import cv2

    cap = cv2.VideoCapture(path, cv2.CAP_FFMPEG)
    if not cap.isOpened():
        cap.release()
        raise _err(path, "OpenCV's FFmpeg backend cannot open this video")
    return cap


def _count_frames(path: str) -> tuple[int, int, int, float, tuple[float, ...]]:
    """Decode the whole file (grab only, no colour conversion) to count frames exactly.

    Returns (frames, width, height, fps, pts_ms) where pts_ms[i] is frame i's timestamp in ms.
    Width/height come from the first decoded frame (after any rotation OpenCV applies).
    """
    import cv2

    cap = _open_capture(path)
    try:
        fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        if not cap.grab():
            raise _err(path, "contains no decodable video frames")
        ok, first = cap.retrieve()
        if not ok or first is None:
            raise _err(path, "the first video frame cannot be decoded")
        pts = [cap.get(cv2.CAP_PROP_POS_MSEC)]
        while cap.grab():
            pts.append(cap.get(cv2.CAP_PROP_POS_MSEC))
    finally:
        cap.release()
    n = len(pts)
    if not (math.isfinite(fps) and fps > 0):
        span = (pts[-1] - pts[0]) / 1000.0
        fps = (n - 1) / span if n > 1 and span > 0 else FOLDER_FPS
    return n, int(first.shape[1]), int(first.shape[0]), fps, tuple(pts)


def _file_stamp(path: str) -> tuple[int, int]:
    """(size in bytes, mtime in ns): tells whether a file changed since it was probed."""
    st = os.stat(path)
    return st.st_size, st.st_mtime_ns


# --------------------------------------------------------------------------- probe: folders


def _list_images(folder: Path) -> list[Path]:
    """Image files in ``folder`` (not hidden), natural order."""
    files = [p for p in folder.iterdir()
             if p.suffix.lower() in IMAGE_EXTS and not p.name.startswith(".") and p.is_file()]
    return sorted(files, key=lambda p: _natural_key(p.name))


def _image_size(p: Path) -> tuple[int, int]:
    """(width, height) from the image header, or VideoError naming the file."""
    from PIL import Image

    try:
        with Image.open(p) as im:
            return int(im.size[0]), int(im.size[1])
    except Exception as e:  # PIL raises many types for bad files
        raise _err(p, f"cannot read image ({type(e).__name__}: {e})")


def _read_image(p: Path) -> np.ndarray:
    """Decode an image file to u8[H,W,3] **BGR** (EXIF orientation ignored, like its header)."""
    import cv2

    flags = cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION
    img = cv2.imdecode(np.fromfile(str(p), dtype=np.uint8), flags)
    if img is None:
        raise _err(p, "cannot decode image")
    return img


def _probe_folder(folder: Path) -> tuple[int, int, int]:
    """Check a folder of frames; return (frames, width, height)."""
    files = _list_images(folder)
    if not files:
        raise _err(folder, f"folder has no image files ({' '.join(IMAGE_EXTS)})")
    w, h = _image_size(files[0])
    for p in files[1:]:
        if _image_size(p) != (w, h):
            ws, hs = _image_size(p)
            raise _err(p, f"image is {ws}x{hs} but {files[0].name} (the first frame) is {w}x{h}; "
                          "all frames in a folder must have the same size")
    _read_image(files[0])
    return len(files), w, h


# --------------------------------------------------------------------------- probe


def probe(path, *, start: int = 0, end: int | None = None, stride: int = 1,
          max_side: int | None = None, allow_short: bool = False) -> VideoInfo:
    """Inspect a video file or a folder of frames and fix the selection and output size.

    Args:
        path: a video file (anything FFmpeg reads: mp4, mov, avi, mkv, webm, ...) or a folder of
            png/jpg/jpeg/bmp/tif images (natural order: frame2 before frame10; same size).
        start, end, stride: select source frames ``range(start, min(end, src_frames), stride)``.
        max_side: if set, the longer output side is at most this many pixels (keeps aspect).
        allow_short: a file whose decoding breaks off early (`damage`) is read up to the
            damage (VideoInfo.damage says so) instead of raising VideoError.

    The frame count is exact: the file is fully decoded once (grab only; ~0.15 s for
    378 frames of 720x720 MPEG-4) after a fast demux-only FFmpeg scan that rejects truncated or
    corrupt files. Raises VideoError for anything wrong.
    """
    p = Path(os.path.abspath(Path(os.fspath(path)).expanduser()))
    if not p.exists():
        raise _err(p, "no such file or folder")
    p = p.resolve()
    if max_side is not None and (not isinstance(max_side, (int, np.integer)) or max_side < 2):
        raise _err(p, f"max_side={max_side!r} is invalid; use None or an integer >= 2")
    pts = None
    if p.is_dir():
        kind, has_audio, src_fps, broken = "folder", False, FOLDER_FPS, None
        n, sw, sh = _probe_folder(p)
    elif p.is_file():
        kind = "file"
        if p.stat().st_size == 0:
            raise _err(p, "file is empty (0 bytes)")
        has_audio, log = _scan_file(str(p))
        n, sw, sh, src_fps, pts = _count_frames(str(p))
        broken = damage(n, _packets(log))
        if broken and not allow_short:
            raise _err(p, f"{broken}; re-encode or re-download it, or set decode.allow_short: "
                          f"true to use frames 0..{n - 1}")
    else:
        raise _err(p, "is neither a regular file nor a folder")
    indices = _select(p, n, start, end, stride)
    w, h = _even_size(sw, sh, None if max_side is None else int(max_side))
    info = VideoInfo(path=str(p), kind=kind, src_frames=n, src_fps=float(src_fps),
                     src_width=sw, src_height=sh, indices=indices, width=w, height=h,
                     fps=float(src_fps) / int(stride), has_audio=has_audio)
    if broken:
        object.__setattr__(info, "damage", broken)   # hidden, like _pts_ms below
    if pts is not None:
        # Hidden (not a dataclass field: not in asdict/repr/eq) but kept by pickle. Lets
        # iter_frames verify a seek landed on the right frame; without it, it decodes from 0.
        object.__setattr__(info, "_pts_ms", (_file_stamp(str(p)), pts))
    return info


# --------------------------------------------------------------------------- decoding


def _to_output(bgr: np.ndarray, info: VideoInfo) -> np.ndarray:
    """Source BGR frame -> output u8[height, width, 3] RGB (crop to even or INTER_AREA resize)."""
    import cv2

    h, w = bgr.shape[:2]
    if (w, h) != (info.src_width, info.src_height):
        raise _err(info.path, f"frame size changed from {info.src_width}x{info.src_height} to {w}x{h}")
    if (info.width, info.height) != (w, h):
        if 0 <= w - info.width <= 1 and 0 <= h - info.height <= 1:
            bgr = bgr[:info.height, :info.width]
        else:
            down = info.width <= w and info.height <= h
            interp = cv2.INTER_AREA if down else cv2.INTER_LINEAR
            bgr = cv2.resize(bgr, (info.width, info.height), interpolation=interp)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _seek_pts(info: VideoInfo) -> tuple[float, ...] | None:
    """Per-frame timestamps recorded by probe, if still valid and strictly increasing."""
    stamp_pts = getattr(info, "_pts_ms", None)
    if stamp_pts is None:
        return None
    stamp, pts = stamp_pts
    try:
        if _file_stamp(info.path) != stamp or len(pts) != info.src_frames:
            return None
    except OSError:
        return None
    return pts if all(b > a for a, b in zip(pts, pts[1:])) else None


def _iter_file(info: VideoInfo, sel: Sequence[int]) -> Iterator[np.ndarray]:
    """Decode source frames ``sel`` (increasing) from a video file, sequentially.

    Seeks to the first wanted frame when probe's timestamps let us verify the seek (the frame
    after seeking must carry the timestamp frame ``sel[0]`` had in the full decode); otherwise,
    or if the check fails, decodes from frame 0 and skips. Pixels are identical either way.
    """
    import cv2

    wanted, first, last = set(sel), sel[0], sel[-1]
    cap = _open_capture(info.path)
    pos, grabbed = 0, False
    try:
        pts = _seek_pts(info) if first > 0 else None
        if pts is not None:
            cap.set(cv2.CAP_PROP_POS_FRAMES, first)
            if cap.grab() and abs(cap.get(cv2.CAP_PROP_POS_MSEC) - pts[first]) < 0.5:
                pos, grabbed = first, True
            else:  # the backend landed elsewhere: start over from frame 0
                cap.release()
                cap = _open_capture(info.path)
        while pos <= last:
            if not grabbed and not cap.grab():
                raise _err(info.path, f"decoding stopped at frame {pos} of {info.src_frames}")
            grabbed = False
            if pos in wanted:
                ok, bgr = cap.retrieve()
                if not ok or bgr is None:
                    raise _err(info.path, f"frame {pos} cannot be decoded")
                yield _to_output(bgr, info)
            pos += 1
    finally:
        cap.release()


def _iter_folder(info: VideoInfo, sel: Sequence[int]) -> Iterator[np.ndarray]:
    """Read images ``sel`` of a folder (natural order) as output frames."""
    files = _list_images(Path(info.path))
    if len(files) != info.src_frames:
        raise _err(info.path, f"folder now has {len(files)} images but had {info.src_frames} "
                              "when probed; probe it again")
    for i in sel:
        bgr = _read_image(files[i])
        if bgr.shape[:2] != (info.src_height, info.src_width):
            raise _err(files[i], f"image is {bgr.shape[1]}x{bgr.shape[0]} but the frames "
                                 f"are {info.src_width}x{info.src_height}")
        yield _to_output(bgr, info)


def iter_frames(info: VideoInfo, t0: int = 0, t1: int | None = None) -> Iterator[np.ndarray]:
    """Yield output frames ``t0 .. t1-1`` (indices into ``info.indices``).

    Each frame is u8[info.height, info.width, 3], RGB. ``t1=None`` means ``info.frames``;
    ``t1`` past the end is clipped. Decoding is sequential and skips unselected frames.
    """
    t1 = info.frames if t1 is None else min(int(t1), info.frames)
    t0 = int(t0)
    if not 0 <= t0 < info.frames or t1 <= t0:
        raise _err(info.path, f"frame range t0={t0}, t1={t1} is empty or outside "
                              f"0..{info.frames} output frames")
    sel = info.indices[t0:t1]
    if info.kind == "folder":
        return _iter_folder(info, sel)
    return _iter_file(info, sel)
