"""Tests for stages/io/_video.py (CPU only, a few seconds).

Real clips are read from the shared data folder (never copied into the repo); tests that need
them skip when it is absent. Synthetic clips are made with the bundled ffmpeg's lavfi sources.
"""

from __future__ import annotations

import dataclasses
import re
import subprocess
from pathlib import Path

import numpy as np
import pytest

from stages.io import _video as V
from stages.io import _video_out as V_out

VIDEOS = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "videos"
CAM1 = VIDEOS / "handpose3d_cam1_test.mp4"
PILLOW = VIDEOS / "cotracker_pillow.mp4"


def _need(path: Path) -> Path:
    if not path.is_file():
        pytest.skip(f"sample video not available: {path}")
    return path


def _ffmpeg_log(path) -> str:
    """stderr of `ffmpeg -i path` (stream descriptions)."""
    p = subprocess.run([V._ffmpeg(), "-hide_banner", "-nostdin", "-i", str(path)],
                       capture_output=True, text=True)
    return p.stderr


def _lavfi_clip(path: Path, video: str, audio: str | None, seconds: float = 2.0) -> Path:
    """Make a small H.264 mp4 from lavfi sources (optionally with an AAC sine track)."""
    cmd = [V._ffmpeg(), "-hide_banner", "-nostdin", "-loglevel", "error", "-y",
           "-f", "lavfi", "-i", video]
    if audio:
        cmd += ["-f", "lavfi", "-i", audio, "-c:a", "aac"]
    cmd += ["-t", str(seconds), "-c:v", "libx264", "-pix_fmt", "yuv420p", str(path)]
    subprocess.run(cmd, check=True)
    return path


def _frames(n: int, w: int = 64, h: int = 48) -> list[np.ndarray]:
    """n distinct smooth test frames u8[h,w,3] (gradients; frame i has brightness offset)."""
    y, x = np.mgrid[0:h, 0:w]
    return [np.stack([(x * 255 // w + 5 * i) % 256, y * 255 // h,
                      np.full_like(x, 40 + 10 * i)], -1).astype(np.uint8) for i in range(n)]


@pytest.fixture(scope="module")
def cam1():
    return V.probe(_need(CAM1))


# --------------------------------------------------------------------------- probe, real clips


def test_probe_cam1_exact(cam1):
    assert cam1.kind == "file" and cam1.path == str(CAM1.resolve())
    assert (cam1.src_frames, cam1.src_fps) == (378, 30.0)
    assert (cam1.src_width, cam1.src_height, cam1.width, cam1.height) == (720, 720, 720, 720)
    assert cam1.indices == tuple(range(378)) and cam1.frames == 378
    assert cam1.fps == 30.0 and cam1.has_audio is False


def test_probe_pillow_exact_count_not_container_estimate():
    info = V.probe(_need(PILLOW))
    # the mp4 header claims 149 frames; only 147 decode
    assert (info.src_frames, info.src_fps) == (147, 20.0)
    assert (info.src_width, info.src_height) == (368, 480)  # portrait: W=368, H=480
    small = V.probe(PILLOW, stride=2, max_side=256)
    assert (small.width, small.height) == (196, 256)  # 368*256/480 = 196.3 -> even 196
    assert small.fps == 10.0 and small.indices == tuple(range(0, 147, 2)) and small.frames == 74


def test_probe_selection_arithmetic(cam1):
    info = V.probe(CAM1, start=10, end=100, stride=3, max_side=256)
    assert info.indices == tuple(range(10, 100, 3)) and info.frames == 30
    assert (info.width, info.height, info.fps) == (256, 256, 10.0)
    assert V.probe(CAM1, start=370, end=1000).indices == tuple(range(370, 378))  # end clipped
    assert V.probe(CAM1, max_side=255).width == 254       # even and <= max_side
    assert V.probe(CAM1, max_side=2000).width == 720      # never upscales


# --------------------------------------------------------------------------- decoding


def test_iter_frames_shape_dtype_and_rgb_order(tmp_path):
    clip = _lavfi_clip(tmp_path / "red.mp4", "color=c=red:size=64x48:rate=10", None, 1.0)
    info = V.probe(clip)
    frames = list(V.iter_frames(info))
    assert len(frames) == info.frames == 10
    f = frames[0]
    assert f.dtype == np.uint8 and f.shape == (48, 64, 3)
    r, g, b = f.reshape(-1, 3).mean(0)
    assert r > 240 and g < 15 and b < 15  # RGB, not BGR


@pytest.mark.parametrize("clip,kw", [(CAM1, dict(max_side=128)),
                                     (PILLOW, dict(start=3, stride=2, max_side=128))])
def test_seek_matches_full_decode(clip, kw):
    info = V.probe(_need(clip), **kw)
    full = list(V.iter_frames(info))
    assert len(full) == info.frames and full[0].shape == (info.height, info.width, 3)
    no_pts = dataclasses.replace(info)  # loses probe's timestamps -> decode-from-0 path
    assert V._seek_pts(info) is not None and V._seek_pts(no_pts) is None
    for t0, t1 in [(0, 3), (1, 4), (37, 45), (info.frames - 5, None)]:
        want = full[t0:t1]
        for i in (info, no_pts):
            got = list(V.iter_frames(i, t0, t1))
            assert len(got) == len(want)
            assert all(np.array_equal(a, b) for a, b in zip(got, want)), (clip.name, t0, t1)


@pytest.mark.parametrize("ext,codec", [("mkv", "libx264"), ("webm", "libvpx-vp9"),
                                       ("avi", "mjpeg"), ("mov", "mpeg4")])
def test_other_containers(tmp_path, ext, codec):
    clip = tmp_path / f"t.{ext}"
    subprocess.run([V._ffmpeg(), "-hide_banner", "-nostdin", "-loglevel", "error", "-y", "-f",
                    "lavfi", "-i", "testsrc=size=64x48:rate=25", "-frames:v", "17", "-c:v", codec,
                    str(clip)], check=True)
    info = V.probe(clip)
    assert (info.src_frames, info.src_fps, info.width, info.height) == (17, 25.0, 64, 48)
    full = list(V.iter_frames(info))
    assert all(np.array_equal(a, b) for a, b in zip(V.iter_frames(info, 9), full[9:]))


def test_iter_frames_bad_range(cam1):
    with pytest.raises(V.VideoError, match=r"t0=400"):
        next(V.iter_frames(cam1, 400))
    with pytest.raises(V.VideoError, match=r"empty"):
        next(V.iter_frames(cam1, 5, 5))


# --------------------------------------------------------------------------- encoding


def test_round_trip_real_clip(tmp_path, cam1):
    info = V.probe(CAM1, start=100, end=130, max_side=256)
    src = list(V.iter_frames(info))
    out = tmp_path / "rt.mp4"
    V_out.encode_mp4(src, out, fps=info.fps)
    back_info = V.probe(out)
    back = list(V.iter_frames(back_info))
    assert back_info.frames == 30 and back_info.fps == pytest.approx(30.0, abs=1e-6)
    assert (back_info.width, back_info.height) == (256, 256) and not back_info.has_audio
    mad = float(np.mean([np.abs(a.astype(np.int16) - b).mean() for a, b in zip(src, back)]))
    assert mad < 3.0  # measured 1.83 (crf 18, 256x256)
    log = _ffmpeg_log(out)
    assert "Video: h264" in log and "yuv420p" in log
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp files left


@pytest.mark.parametrize("fps", [30000 / 1001, 29.97, 12.5])
def test_fractional_fps_preserved(tmp_path, fps):
    out = tmp_path / "f.mp4"
    V_out.encode_mp4(_frames(12, 32, 32), out, fps=fps)
    info = V.probe(out)
    assert info.frames == 12 and abs(info.src_fps - fps) < 0.01


def test_fps_rational():
    assert V_out._fps_arg(30000 / 1001) == "30000/1001"
    assert V_out._fps_arg(30000 / 1001 / 7) == "30000/7007"
    assert V_out._fps_arg(20.0) == "20/1"


def test_audio_copied_when_present(tmp_path):
    with_a = _lavfi_clip(tmp_path / "a.mp4", "testsrc=size=64x48:rate=10",
                         "sine=frequency=440:duration=2")
    no_a = _lavfi_clip(tmp_path / "na.mp4", "testsrc=size=64x48:rate=10", None)
    assert V.probe(with_a).has_audio and not V.probe(no_a).has_audio
    out = tmp_path / "out_a.mp4"
    V_out.encode_mp4(_frames(15), out, fps=10, audio_from=str(with_a), audio_start_s=0.5)
    info = V.probe(out)
    assert info.has_audio and info.frames == 15  # audio never shortens the video
    assert re.search(r"Audio: aac", _ffmpeg_log(out))
    out2 = tmp_path / "out_na.mp4"
    V_out.encode_mp4(_frames(15), out2, fps=10, audio_from=str(no_a))
    assert not V.probe(out2).has_audio and "Audio:" not in _ffmpeg_log(out2)
    with pytest.raises(V.VideoError, match=r"a\.mp4: audio_start_s=5.0 is outside its audio"):
        V_out.encode_mp4(_frames(3), out2, fps=10, audio_from=str(with_a), audio_start_s=5.0)
    with pytest.raises(V.VideoError, match=r"gone\.wav: audio source not found"):
        V_out.encode_mp4(_frames(3), out2, fps=10, audio_from=str(tmp_path / "gone.wav"))


def test_encode_errors_leave_nothing(tmp_path, monkeypatch):
    out = tmp_path / "x.mp4"

    def exploding():
        yield from _frames(3)
        raise RuntimeError("producer crashed")

    with pytest.raises(RuntimeError, match="producer crashed"):
        V_out.encode_mp4(exploding(), out, fps=10)
    with pytest.raises(V.VideoError, match=r"odd"):
        V_out.encode_mp4(_frames(2, 33, 20), out, fps=10)
    with pytest.raises(V.VideoError, match=r"frame 1 has shape"):
        V_out.encode_mp4([_frames(1)[0], _frames(1, 32, 32)[0]], out, fps=10)
    with pytest.raises(V.VideoError, match=r"no frames"):
        V_out.encode_mp4([], out, fps=10)
    with pytest.raises(V.VideoError, match=r"uint8"):
        V_out.encode_mp4([np.zeros((8, 8, 3), np.float32)], out, fps=10)
    with pytest.raises(V.VideoError, match=r"fps=0 is invalid"):
        V_out.encode_mp4(_frames(2), out, fps=0)
    fake = tmp_path / "fake_ffmpeg.sh"
    fake.write_text("#!/bin/sh\ncat > /dev/null\necho 'fake encoder exploded' >&2\nexit 3\n")
    fake.chmod(0o755)
    monkeypatch.setattr(V_out, "_ffmpeg", lambda: str(fake))  # the writer's ffmpeg
    with pytest.raises(V.VideoError, match=r"x\.mp4: ffmpeg failed .*exit 3.*fake encoder exploded"):
        V_out.encode_mp4(_frames(3), out, fps=10)
    assert list(tmp_path.iterdir()) == [fake]  # no output, no temp files


# --------------------------------------------------------------------------- folders


def _write_folder(folder: Path, n: int, w: int, h: int) -> list[np.ndarray]:
    folder.mkdir()
    imgs = []
    for i in range(1, n + 1):
        img = np.zeros((h, w, 3), np.uint8)
        img[..., 0] = 10 * i                          # red channel encodes the frame number
        img[..., 1] = np.arange(w, dtype=np.uint8)[None, :] * 3
        V_out.write_png(img, folder / f"f{i}.png")
        imgs.append(img)
    (folder / "notes.txt").write_text("not an image")
    return imgs


def test_folder_natural_order_and_even_crop(tmp_path):
    imgs = _write_folder(tmp_path / "frames", 12, 33, 21)
    info = V.probe(tmp_path / "frames")
    assert (info.kind, info.src_frames, info.src_fps, info.has_audio) == ("folder", 12, 30.0, False)
    assert (info.src_width, info.src_height, info.width, info.height) == (33, 21, 32, 20)
    frames = list(V.iter_frames(info))
    assert [int(f[0, 0, 0]) for f in frames] == [10 * i for i in range(1, 13)]  # f2 before f10
    assert np.array_equal(frames[4], imgs[4][:20, :32])  # odd size: cropped, not resampled
    sub = V.probe(tmp_path / "frames", start=2, stride=4)
    assert [int(f[0, 0, 0]) for f in V.iter_frames(sub, 1)] == [70, 110]


# --------------------------------------------------------------------------- errors


def test_probe_errors(tmp_path):
    with pytest.raises(V.VideoError, match=r"nope\.mp4: no such file or folder"):
        V.probe(tmp_path / "nope.mp4")
    (tmp_path / "empty").mkdir()
    with pytest.raises(V.VideoError, match=r"empty: folder has no image files"):
        V.probe(tmp_path / "empty")
    rnd = tmp_path / "random.mp4"
    rnd.write_bytes(np.random.default_rng(0).integers(0, 256, 20000, dtype=np.uint8).tobytes())
    with pytest.raises(V.VideoError, match=r"random\.mp4: not a readable video"):
        V.probe(rnd)
    (tmp_path / "zero.mp4").write_bytes(b"")
    with pytest.raises(V.VideoError, match=r"zero\.mp4: file is empty"):
        V.probe(tmp_path / "zero.mp4")
    odd = tmp_path / "odd"
    _write_folder(odd, 3, 32, 20)
    V_out.write_png(np.zeros((20, 40, 3), np.uint8), odd / "f3.png")
    with pytest.raises(V.VideoError, match=r"f3\.png: image is 40x20 but f1\.png .* is 32x20"):
        V.probe(odd)


def test_truncated_mp4(tmp_path):
    data = _need(CAM1).read_bytes()  # moov atom at the end: 30% has no index at all
    (tmp_path / "trunc.mp4").write_bytes(data[: int(len(data) * 0.3)])
    with pytest.raises(V.VideoError, match=r"trunc\.mp4: not a readable video .*truncated"):
        V.probe(tmp_path / "trunc.mp4")
    # faststart file (index first, like encode_mp4 writes): data ends early
    full = tmp_path / "fs.mp4"
    V_out.encode_mp4(_frames(60, 96, 64), full, fps=30, crf=10)
    data = full.read_bytes()
    (tmp_path / "fs_trunc.mp4").write_bytes(data[: int(len(data) * 0.3)])
    with pytest.raises(V.VideoError, match=r"fs_trunc\.mp4: video data is truncated or corrupt"):
        V.probe(tmp_path / "fs_trunc.mp4")


@pytest.mark.parametrize("kw,msg", [
    (dict(start=378), r"start=378 is past the last frame .*378 frames"),
    (dict(start=-1), r"start=-1 is invalid"),
    (dict(start=50, end=50), r"end=50 must be greater than start=50"),
    (dict(stride=0), r"stride=0 is invalid"),
    (dict(max_side=1), r"max_side=1 is invalid"),
])
def test_bad_selection(cam1, kw, msg):
    with pytest.raises(V.VideoError, match=r"handpose3d_cam1_test\.mp4: " + msg):
        V.probe(CAM1, **kw)


# --------------------------------------------------------------------------- images


def test_contact_sheet_grid(tmp_path):
    import cv2

    frames = np.stack(_frames(10, 64, 48))
    out = tmp_path / "sheet.png"
    V_out.contact_sheet(frames, out, cols=4, tile_width=80)
    sheet = cv2.imread(str(out))
    g, lh = V_out.SHEET_GAP, V_out.SHEET_LABEL_H
    assert sheet.shape == (3 * (60 + lh) + 4 * g, 4 * 80 + 5 * g, 3)  # 3 rows, tiles 80x60
    assert tuple(sheet[0, 0][::-1]) == V_out.SHEET_BG
    label = sheet[g + 60:g + 60 + lh, g:g + 80]
    assert label.max() > 150  # text was drawn
    V_out.contact_sheet(list(frames[:5]), out, labels=[f"t={i}" for i in range(5)], tile_width=40)
    assert cv2.imread(str(out)).shape[:2] == (2 * (30 + lh) + 3 * g, 3 * 40 + 4 * g)
    with pytest.raises(ValueError, match="labels"):
        V_out.contact_sheet(frames, out, labels=["a"])


def test_write_png_rgb_and_grey(tmp_path):
    import cv2

    img = np.zeros((4, 6, 3), np.uint8)
    img[..., 0] = 255
    V_out.write_png(img, tmp_path / "sub" / "red.png")
    assert tuple(cv2.imread(str(tmp_path / "sub" / "red.png"))[0, 0]) == (0, 0, 255)  # BGR file
    grey = np.arange(24, dtype=np.uint8).reshape(4, 6)
    V_out.write_png(grey, tmp_path / "g.png")
    assert np.array_equal(cv2.imread(str(tmp_path / "g.png"), cv2.IMREAD_UNCHANGED), grey)
    with pytest.raises(ValueError, match="uint8"):
        V_out.write_png(np.zeros((4, 4), np.float32), tmp_path / "f.png")


# --------------------------------------------------------------------------- damaged files
BACKPACK = VIDEOS / "cotracker_backpack.mp4"


def test_a_file_damaged_inside_its_frames_is_reported_not_cut_short(tmp_path):
    """Issue 15 item 6: bytes corrupted inside frame data pass the demux scan, and decoding
    used to stop early and give a short clip with exit 0. Now probe says the file is damaged
    and from which frame, unless allow_short, and an intact file whose decoder drops an edit
    list's priming frames (pillow: 149 packets, 147 frames) is not called damaged."""
    m4 = tmp_path / "m4.mp4"                      # MPEG-4 part 2: the demuxer checks less
    subprocess.run([V._ffmpeg(), "-hide_banner", "-nostdin", "-loglevel", "error", "-y", "-i",
                    str(_need(BACKPACK)), "-c:v", "mpeg4", "-q:v", "5", "-an", str(m4)],
                   check=True)
    assert V.probe(m4).src_frames == 87
    data = bytearray(m4.read_bytes())
    i = int(0.3 * len(data))
    data[i:i + 20000] = np.random.default_rng(0).integers(0, 256, 20000, np.uint8).tobytes()
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(bytes(data))
    with pytest.raises(V.VideoError, match=r"damaged: decoding fails at frame (\d+) of the 87"):
        V.probe(bad, start=0, end=60)
    short = V.probe(bad, allow_short=True)
    assert 0 < short.src_frames < 80 and "damaged" in short.damage
    assert V.damage(147, 149) is None and V.damage(11, 30) is not None
    assert V.probe(_need(PILLOW)).src_frames == 147   # intact: not damaged
