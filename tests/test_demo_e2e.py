"""End to end: `flow run` on a small demo config makes a playable mp4 and a contact sheet, a
rerun computes nothing, and the scene stage's ground truth is self-consistent."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import textwrap

import numpy as np
import pytest

import dag
from stages.io import _video


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("demo")
    cfg = tmp / "demo.yaml"
    cfg.write_text(textwrap.dedent(f"""
        name: demo-small
        store: {tmp / 'flowstore'}
        chunk: 4
        scene: {{frames: 12, width: 192, height: 144, seed: 3}}
        decode: {{impl: scene}}
        camera: {{impl: scene}}
        place: {{impl: scene, min_distance: 3, quality: 0.001}}
        splat: {{impl: builtin, kind: stone_bangle, n: 3000}}
        encode: {{output: {tmp / 'out' / 'demo.mp4'}, contact_sheet: {tmp / 'out' / 'sheet.png'}}}
    """))
    r = subprocess.run([sys.executable, "-m", "cli", "run", str(cfg), "--workers", "2"],
                       cwd=tmp, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    return tmp, cfg, r


def test_flow_run_makes_a_playable_mp4_and_contact_sheet(demo):
    tmp, cfg, r = demo
    # stderr is not a terminal here: timestamped start/end lines per stage, no \r bars
    assert "\r" not in r.stderr
    assert re.search(r"\d\d:\d\d:\d\d decode +ran in [\d.]+ s \([\d.]+ frames/s\)", r.stderr)
    assert "output: " in r.stdout and str(tmp / "out" / "demo.mp4") in r.stdout
    info = _video.probe(tmp / "out" / "demo.mp4")
    assert info.src_frames == 12 and (info.src_width, info.src_height) == (192, 144)
    assert abs(info.src_fps - 30.0) < 0.01
    frames = list(_video.iter_frames(info))
    p = dag.plan(dag.load_config(cfg))
    truth = np.asarray(p.store.artifact("scene", p.nodes["scene"].key).group()["frames"][...])
    err = np.abs(np.stack(frames).astype(np.int16) - truth.astype(np.int16)).mean()
    assert err < 4.0  # the mp4 shows the scene (H.264 is lossy)
    import cv2

    sheet = cv2.imread(str(tmp / "out" / "sheet.png"))
    assert sheet is not None and sheet.shape[0] > 100


def test_rerun_computes_nothing_and_status_says_done(demo):
    tmp, cfg, _ = demo
    r = subprocess.run([sys.executable, "-m", "cli", "run", str(cfg), "-q"], cwd=tmp,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0
    runs = sorted((tmp / "flowstore" / "runs").glob("*.json"))
    m = json.loads(runs[-1].read_text())
    assert all(s["status"] == "cached" for s in m["stages"].values())
    every = {"scene", "decode", "camera", "splat", "landmarks", "place", "track", "pose", "depth",
             "render",
             "occlude", "preview", "decompose", "normals", "regions", "relight", "shadow", "srgb",
             "smooth-bracelet", "smooth-shadow", "blend", "scores", "metrics", "encode"}
    assert set(m["stages"]) == every
    r = subprocess.run([sys.executable, "-m", "cli", "status", str(cfg)], cwd=tmp,
                       capture_output=True, text=True, timeout=120)
    states = {ln.split()[0]: ln.split()[3] for ln in r.stdout.splitlines()[2:]}
    assert states == {name: "done" for name in every}


def test_show_depth_and_mask_pictures(demo):
    tmp, cfg, _ = demo
    import cv2

    for what in ("scene.depth", "scene.skin", "scene.normals", "decode"):
        out = tmp / f"{what}.png"
        r = subprocess.run([sys.executable, "-m", "cli", "show", str(cfg), what, "--frame", "5",
                            "-o", str(out)], cwd=tmp, capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr
        img = cv2.imread(str(out))      # the frame, and beside or under it a colour bar
        assert img.shape[0] >= 144 and img.shape[1] >= 192 and img.std() > 5, what
    mp4 = tmp / "depth.mp4"
    r = subprocess.run([sys.executable, "-m", "cli", "show", str(cfg), "scene.depth", "-o",
                        str(mp4)], cwd=tmp, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and _video.probe(mp4).src_frames == 12


def test_scene_ground_truth_is_self_consistent(demo):
    """True 3D wrist points projected with K and the true pose land on the skin mask, at the
    depth the depth map holds there."""
    tmp, cfg, _ = demo
    p = dag.plan(dag.load_config(cfg))
    g = p.store.artifact("scene", p.nodes["scene"].key).group()
    K = np.asarray(g["K"][...])
    poses = np.asarray(g["arm_pose"][...])
    depth = np.asarray(g["depth"][...])
    skin = np.asarray(g["skin"][...])
    r = float(g.attrs["wrist_radius_m"])
    z_wrist = float(np.asarray(g.attrs["bracelet_offset"])[2, 3])
    ang = np.linspace(0, 2 * np.pi, 90, endpoint=False)
    pts = np.stack([r * np.cos(ang), r * np.sin(ang), np.full_like(ang, z_wrist), np.ones_like(ang)])
    hits = 0
    for t in range(poses.shape[0]):
        cam = poses[t] @ pts
        normals = poses[t][:3, :3] @ np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)])
        facing = (normals * cam[:3]).sum(0) < -0.6 * np.linalg.norm(cam[:3], axis=0)
        uv = K @ cam[:3]
        u, v = uv[0] / uv[2], uv[1] / uv[2]
        for i in np.flatnonzero(facing):
            x, y = int(round(u[i])), int(round(v[i]))  # pixel centres at integers (OpenCV)
            assert skin[t, y, x] == 1
            # depth bilinearly interpolated at the exact projection (not the rounded pixel)
            x0, y0 = int(np.floor(u[i])), int(np.floor(v[i]))
            fx, fy = u[i] - x0, v[i] - y0
            d = depth[t, y0:y0 + 2, x0:x0 + 2].astype(np.float64)
            d_uv = (d[0, 0] * (1 - fx) * (1 - fy) + d[0, 1] * fx * (1 - fy)
                    + d[1, 0] * (1 - fx) * fy + d[1, 1] * fx * fy)
            assert abs(d_uv - cam[2, i]) < 1e-3
            hits += 1
    assert hits > 100


def test_flow_report_writes_a_self_contained_page(demo, tmp_path):
    import shutil
    from html.parser import HTMLParser

    tmp, cfg, _ = demo
    out = tmp_path / "report.html"
    r = subprocess.run([sys.executable, "-m", "cli", "report", str(cfg), "-o", str(out)],
                       cwd=tmp, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr

    class Tags(HTMLParser):
        def __init__(self):
            super().__init__()
            self.tags, self.srcs = [], []

        def handle_starttag(self, tag, attrs):
            self.tags.append(tag)
            self.srcs += [v for k, v in attrs if k == "src"]

    page = Tags()
    page.feed(out.read_text())
    assert page.tags.count("video") >= 1 and page.tags.count("img") >= 10
    assert all(s.startswith("data:") for s in page.srcs)        # nothing outside the file
    text = out.read_text()
    assert "warping_error_in_M" in text and "PnP inliers" in text and "encode" in text
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        pytest.skip("headless Chromium (Debian's chromium package) is not installed here")
    shot = tmp_path / "report.png"
    r = subprocess.run([chromium, "--headless", "--no-sandbox", "--disable-gpu",
                        f"--screenshot={shot}", "--window-size=1200,2000", out.as_uri()],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and shot.stat().st_size > 10000, r.stderr
