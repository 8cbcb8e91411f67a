"""decode / encode / splat through the engine, on the real sample data in ../shared/data."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import dag
import executor
from stages.io import _video
from stages.splat import gaussians as _gaussians

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
needs_data = pytest.mark.skipif(not DATA.exists(), reason=f"sample data not found at {DATA}")


def _run(tmp_path, until, **sections):
    values = {"store": str(tmp_path / "flowstore"), "chunk": 8}
    values.update(sections)
    p = dag.plan(dag.load_config(values=values), until=until)
    return executor.run(p, quiet=True), p  # workers: $FLOW_WORKERS or the CPU count


def _arr(p, stage, out):
    return np.asarray(p.store.artifact(stage, p.nodes[stage].key).group()[out][...])


@needs_data
def test_video_round_trip_decode_encode_decode(tmp_path):
    clip = DATA / "videos" / "handpose3d_cam1_test.mp4"
    out = tmp_path / "rt.mp4"
    r, p = _run(tmp_path, "encode",
                decode={"impl": "file", "path": str(clip), "start": 10, "end": 40,
                        "max_side": 256},
                encode={"input": "decode", "output": str(out),
                        "contact_sheet": str(tmp_path / "sheet.png")})
    assert r.ran == ["decode", "encode"]
    frames = _arr(p, "decode", "frames")
    assert frames.shape == (30, 256, 256, 3)
    info = _video.probe(out)
    assert info.src_frames == 30 and abs(info.src_fps - 30.0) < 0.01
    # decode the encoded file again through the engine
    r2, p2 = _run(tmp_path, "decode", decode={"impl": "file", "path": str(out)})
    again = _arr(p2, "decode", "frames")
    err = np.abs(again.astype(np.int16) - frames.astype(np.int16)).mean()
    assert again.shape == frames.shape and err < 3.0  # H.264 crf 18 is lossy: ~1.8 measured
    assert (tmp_path / "sheet.png").exists()
    # the same clip at another path has the same key: files enter by content
    import shutil

    moved = tmp_path / "moved.mp4"
    shutil.copy(clip, moved)
    r3, p3 = _run(tmp_path, "decode", decode={"impl": "file", "path": str(moved), "start": 10,
                                              "end": 40, "max_side": 256})
    assert r3.ran == [] and p3.nodes["decode"].key == p.nodes["decode"].key


def test_decode_folder_and_bad_input(tmp_path):       # makes its own frames: runs anywhere
    import cv2

    d = tmp_path / "frames"
    d.mkdir()
    for i in range(5):
        cv2.imwrite(str(d / f"img{i + 1}.png"), np.full((32, 48, 3), 40 * i, np.uint8))
    _, p = _run(tmp_path, "decode", decode={"impl": "file", "path": str(d)})
    f = _arr(p, "decode", "frames")
    assert f.shape == (5, 32, 48, 3) and list(f[:, 0, 0, 0]) == [0, 40, 80, 120, 160]
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(np.random.default_rng(0).bytes(5000))
    with pytest.raises(dag.FlowError, match="bad.mp4"):
        _run(tmp_path, "decode", decode={"impl": "file", "path": str(bad)})


@needs_data
def test_splat_ply_round_trip_through_the_stage(tmp_path):
    src = DATA / "splats" / "kacytran_try_iter7000_point_cloud.ply"
    exp = tmp_path / "b.ply"
    _, p = _run(tmp_path, "splat", splat={"impl": "ply", "path": str(src), "export": str(exp)})
    g0 = _gaussians.read_ply(src)
    g1 = _gaussians.read_ply(exp)
    assert g1.degree == 3 and g1.n == 9080
    np.testing.assert_array_equal(g0.sh, g1.sh)
    np.testing.assert_array_equal(_arr(p, "splat", "means"), g0.means)
    _, p = _run(tmp_path, "splat", splat={"impl": "ply", "path": str(src), "units": "mm"})
    np.testing.assert_allclose(_arr(p, "splat", "means"), g0.means / 1000, rtol=1e-6)


@needs_data
def test_splat_mesh_and_builtin(tmp_path):
    mesh = DATA / "meshes" / "sketchfab_rowley_bracelet_cuff.glb"
    _, p = _run(tmp_path, "splat", splat={"impl": "mesh", "path": str(mesh), "n": 3000,
                                          "scale": 0.035})
    means = _arr(p, "splat", "means")
    assert means.shape == (3000, 3) and np.abs(means.mean(0)).max() < 0.01
    _, p = _run(tmp_path, "splat", splat={"impl": "builtin", "kind": "gold_bangle", "n": 4000})
    m = _arr(p, "splat", "means")
    r = np.hypot(m[:, 0], m[:, 1])
    assert abs(r.min() - 0.034) < 1e-3 and _arr(p, "splat", "sh").shape == (4000, 16, 3)
    with pytest.raises(dag.FlowError, match="gold_bangle"):
        _run(tmp_path, "splat", splat={"impl": "builtin", "kind": "tin_foil"})


def test_encode_copies_the_source_audio_and_keeps_fps(tmp_path):
    import subprocess

    import imageio_ffmpeg

    src = tmp_path / "with_audio.mp4"
    subprocess.run([imageio_ffmpeg.get_ffmpeg_exe(), "-v", "error", "-f", "lavfi", "-i",
                    "testsrc=size=96x64:rate=25:duration=2", "-f", "lavfi", "-i",
                    "sine=frequency=440:duration=2", "-c:v", "libx264", "-pix_fmt", "yuv420p",
                    "-c:a", "aac", "-shortest", str(src)], check=True)
    out = tmp_path / "enc.mp4"
    _run(tmp_path, "encode", decode={"impl": "file", "path": str(src)},
         encode={"input": "decode", "output": str(out), "contact_sheet": None})
    info = _video.probe(out)
    assert info.has_audio and abs(info.src_fps - 25.0) < 0.01 and info.src_frames == 50
    out2 = tmp_path / "silent.mp4"
    _run(tmp_path, "encode", decode={"impl": "file", "path": str(src)},
         encode={"input": "decode", "output": str(out2), "audio": False})
    assert not _video.probe(out2).has_audio


def test_decode_says_when_end_is_past_the_clip(tmp_path):
    clip = Path(__file__).resolve().parents[1].parent / "shared/data/videos/cotracker_backpack.mp4"
    if not clip.is_file():
        pytest.skip("sample video not available")
    res, p = _run(tmp_path, "decode", decode={"impl": "file", "path": str(clip), "start": 80,
                                              "end": 500})
    g = p.store.artifact("decode", p.nodes["decode"].key).group()
    assert g["frames"].shape[0] == 7                      # 80..86: clamped, and said
    assert any("end=500 is past the clip's end" in ln and "87 frames" in ln
               for ln in g.attrs["log"])


def test_encode_reencodes_only_the_segments_an_edit_touched(tmp_path):
    """40 frames in chunks of 8: segments of SEGMENT (16: 0..15, 16..31, 32..39). An edited
    PNG in frame 35 re-encodes the last; the others are the previous artifact's files (hard
    links), so the new video's frames before it decode exactly as before; the joined video
    has every frame at the source rate and shows the edit."""
    import cv2

    from stages.io.encode import SEGMENT

    k = 35 // SEGMENT                              # the edited frame's segment

    folder = tmp_path / "frames"
    folder.mkdir()
    rng = np.random.default_rng(3)
    base = rng.integers(0, 255, (48, 64, 3), np.uint8)
    for i in range(40):
        cv2.imwrite(str(folder / f"f{i:03d}.png"), np.roll(base, i, axis=1))
    sections = dict(decode={"impl": "file", "path": str(folder)},
                    encode={"input": "decode", "output": str(tmp_path / "a.mp4"),
                            "contact_sheet": None})
    _, p = _run(tmp_path, "encode", **sections)
    art0 = p.store.artifact("encode", p.nodes["encode"].key)
    segs0 = sorted(f for f in art0.done_info()["files"] if f.startswith("seg-video-"))
    assert len(segs0) == -(-40 // SEGMENT) and 40 % SEGMENT >= SEGMENT // 2
    img = np.roll(base, 35, axis=1)
    img[10:30, 10:40] = 255
    cv2.imwrite(str(folder / "f035.png"), img)
    sections["encode"]["output"] = str(tmp_path / "b.mp4")
    _, q = _run(tmp_path, "encode", **sections)
    art1 = q.store.artifact("encode", q.nodes["encode"].key)
    segs1 = sorted(f for f in art1.done_info()["files"] if f.startswith("seg-video-"))
    assert segs1[:k] == segs0[:k] and segs1[k] != segs0[k] and k > 0
    assert all(art1.file_path(x).stat().st_ino == art0.file_path(y).stat().st_ino
               for x, y in zip(segs1[:k], segs0[:k]))
    a, b = (list(_video.iter_frames(_video.probe(tmp_path / n))) for n in ("a.mp4", "b.mp4"))
    assert len(a) == len(b) == 40 and abs(_video.probe(tmp_path / "b.mp4").src_fps - 30) < 0.01
    assert all(np.array_equal(x, y) for x, y in zip(a[:k * SEGMENT], b[:k * SEGMENT]))
    assert np.abs(b[35].astype(int) - a[35].astype(int)).max() > 100      # the edit shows
    assert b[35][14:26, 14:36].mean() > 240                                 # (lossy edges)
