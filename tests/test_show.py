"""`flow show` pictures that explain themselves, on a 4-frame demo run: depth with a colour bar
naming its units and range, masks as a translucent colour over the video frame (the frame's own
bytes elsewhere), the regions stage's three masks with a legend, anchor tracks over the frame,
normals as (n + 1) / 2, JPEG as well as PNG and MP4; bad requests are one line and exit 2. And
the report's metrics table: units and which way is better."""

from __future__ import annotations

import textwrap
from html.parser import HTMLParser

import numpy as np
import pytest
from click.testing import CliRunner

import cli
import dag
import executor

T, H, W = 4, 120, 160


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("show")
    cfg = tmp / "demo.yaml"
    # hold the pose where 4 frames move too far for the anchors (these tests are about the
    # pictures, not the tracking)
    cfg.write_text(textwrap.dedent(f"""
        name: show-small
        store: {tmp / 'st'}
        chunk: 4
        scene: {{frames: {T}, width: {W}, height: {H}, seed: 3}}
        decode: {{impl: scene}}
        camera: {{impl: scene}}
        place: {{impl: scene, min_distance: 3, quality: 0.001}}
        splat: {{impl: builtin, kind: stone_bangle, n: 2000}}
        pose: {{on_lost: hold}}
        metrics: {{truth: true, output: {tmp / 'out' / 'metrics.json'}}}
    """))
    plan = dag.plan(dag.load_config(cfg), until="metrics")
    executor.run(plan, quiet=True)
    return tmp, cfg, plan


def _arrays(plan, stage):
    return plan.store.artifact(stage, plan.nodes[stage].key).group("r")


def _show(cfg, *args):
    return CliRunner().invoke(cli.main, ["show", str(cfg), *args], catch_exceptions=False)


def _read(path):
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert img is not None, path
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _picture(demo, what, frame, name, *more):
    tmp, cfg, _ = demo
    out = tmp / name
    r = _show(cfg, what, "--frame", str(frame), "-o", str(out), *more)
    assert r.exit_code == 0, r.output
    return _read(out)


def _first_frame_with(mask):
    hits = [t for t in range(mask.shape[0]) if np.asarray(mask[t]).any()]
    assert hits, "the demo has no frame with the bracelet in view"
    return hits[0]


def test_depth_has_a_colour_bar_with_units_and_range(demo, monkeypatch):
    from cli import show

    said = []
    draw = show._text
    monkeypatch.setattr(show, "_text", lambda img, s, *a, **k: (said.append(s),
                                                                draw(img, s, *a, **k)))
    img = _picture(demo, "scene.depth", 1, "depth.png")
    assert img.shape[0] >= H and img.shape[1] == W + show.PANEL_W      # wider than the frame
    depth = np.asarray(_arrays(demo[2], "scene")["depth"][1], np.float32)
    lo, hi = show.map_range(_arrays(demo[2], "scene")["depth"], "m z-depth")
    assert np.array_equal(img[:H, :W], show.colorize(depth, "m z-depth", lo, hi))
    bar = img[:, W + 8:W + 26].reshape(-1, 3)                         # the colour bar's strip
    bar = bar[np.any(bar != show.PANEL_BG, axis=1)]
    assert len(bar) > 60 and len(np.unique(bar, axis=0)) > 30       # a ramp, not a block
    # labelled: the name, the units, both ends of the bar and the frame's min / max, in m
    assert "scene.depth" in said and any("z-depth" in s for s in said)
    assert f"{hi:.3g} m" in said and f"{lo:.3g} m" in said
    assert f"min {depth.min():.3g} m" in said and f"max {depth.max():.3g} m" in said


def test_a_mask_is_drawn_over_the_video_frame(demo):
    plan = demo[2]
    vis = np.asarray(_arrays(plan, "occlude")["visible"][...]) > 0
    t = _first_frame_with(vis)
    img = _picture(demo, "occlude.visible", t, "visible.png")
    frame = np.asarray(_arrays(plan, "camera")["frames"][t])
    assert img.shape == frame.shape
    assert np.array_equal(img[~vis[t]], frame[~vis[t]])                # the frame's bytes
    on = img[vis[t]].astype(int) - frame[vis[t]].astype(int)
    assert np.abs(on).mean() > 20                                     # a colour over it ...
    assert (on[:, 0] > on[:, 1]).mean() > 0.9 and (on[:, 2] > on[:, 1]).mean() > 0.9  # magenta


def test_regions_in_three_colours_with_a_legend(demo):
    from cli import show

    plan = demo[2]
    g = _arrays(plan, "regions")
    M = np.asarray(g["bracelet"][...], np.float32)
    t = _first_frame_with(M > 0.5)
    img = _picture(demo, "regions", t, "regions.png").astype(int)
    frame = np.asarray(_arrays(plan, "camera")["frames"][t]).astype(int)
    bg = np.asarray(g["background"][t]) > 0
    surr = np.asarray(g["surround"][t], np.float32) > 0.5
    d = img[:H, :W] - frame
    assert (d[bg][:, 2] > 0).mean() > 0.95 and (d[bg][:, 2] > d[bg][:, 0]).mean() > 0.95
    assert (d[surr][:, 1] > d[surr][:, 0]).mean() > 0.95                    # M_surr: green
    m = M[t] > 0.5
    assert (d[m][:, 1] < 0).mean() > 0.9                                     # M: magenta
    panel = img[:, W:].reshape(-1, 3)
    for _, _, colour, _ in show.REGION_STYLE:                                 # the legend
        assert (panel == colour).all(axis=1).sum() >= 50, colour


def test_tracks_are_drawn_over_the_frame(demo):
    plan = demo[2]
    tracks = np.asarray(_arrays(plan, "track")["tracks"][0])               # frame 0: placement
    ok = np.isfinite(tracks).all(axis=1)
    assert ok.sum() >= 3
    img = _picture(demo, "track", 0, "tracks.png")
    frame = np.asarray(_arrays(plan, "camera")["frames"][0])
    assert img.shape[1] > W
    for x, y in np.round(tracks[ok]).astype(int):                          # a dot on each
        assert np.abs(img[y, x].astype(int) - frame[y, x]).sum() > 30
    changed = np.argwhere(np.abs(img[:H, :W].astype(int) - frame).sum(axis=2) > 0)
    near = np.min(np.linalg.norm(changed[:, None, ::-1] - tracks[ok][None], axis=2), axis=1)
    assert changed.size and np.percentile(near, 90) < 6   # only around the (lost-after) points


def test_normals_are_half_plus_half_n(demo):
    n = np.asarray(_arrays(demo[2], "scene")["normals"][2], np.float32)
    img = _picture(demo, "scene.normals", 2, "normals.png")
    assert img.shape == (H, W, 3)
    known = np.abs(n).sum(axis=2) > 0
    want = np.clip((n + 1) / 2, 0, 1) * 255
    assert np.abs(img[known] - want[known]).max() <= 1.0


def test_jpeg_and_mp4(demo):
    from cli import show
    from stages.io import _video

    tmp = demo[0]
    png = _picture(demo, "depth", 2, "d.png")
    jpg = _picture(demo, "depth", 2, "d.jpg")
    assert (tmp / "d.jpg").read_bytes()[:3] == b"\xff\xd8\xff"               # a JPEG
    assert jpg.shape == png.shape and np.abs(jpg.astype(int) - png).mean() < 4
    r = _show(demo[1], "regions", "-o", str(tmp / "regions.mp4"))
    assert r.exit_code == 0, r.output
    info = _video.probe(tmp / "regions.mp4")
    assert info.src_frames == T and info.src_width == W + show.PANEL_W


@pytest.mark.parametrize("args,needle", [
    (["scene.depth", "--frame", "99", "-o", "x.png"], "--frame 99 is out of range"),
    (["scene.depth", "--frame", "-1", "-o", "x.png"], "has 4 frames (0..3)"),
    (["scene.nope", "-o", "x.png"], "scene has no output 'nope'; outputs: frames"),
    (["scene.depth", "-o", "x.gif"], "supported: .png or .jpg/.jpeg"),
    (["scene.depth", "-o", "x"], "supported: .png"),
    (["pose.poses", "-o", "x.mp4"], "not a per-frame picture"),
    (["nostage", "-o", "x.png"], "unknown stage 'nostage'"),
])
def test_bad_requests_are_one_line_and_exit_2(demo, args, needle):
    r = _show(demo[1], *args[:-1], str(demo[0] / args[-1]))
    lines = r.output.strip().splitlines()
    assert r.exit_code == 2 and len(lines) == 1, r.output
    assert lines[0].startswith("flow: error: ") and needle in lines[0], lines[0]


def test_report_metrics_table_gives_units_and_which_way_is_better(demo, tmp_path):
    from cli import report

    class Table(HTMLParser):
        def __init__(self):
            super().__init__()
            self.rows, self.cell, self.where, self.captions = [], None, None, []

        def handle_starttag(self, tag, attrs):
            if tag == "tr":
                self.rows.append([])
            elif tag in ("td", "th"):
                self.cell = ""
            elif tag == "figcaption":
                self.where = "caption"

        def handle_endtag(self, tag):
            if tag in ("td", "th"):
                self.rows[-1].append(self.cell)
                self.cell = None

        def handle_data(self, data):
            if self.cell is not None:
                self.cell += data
            elif self.where == "caption":
                self.captions.append(data)
                self.where = None

    plan = dag.plan(dag.load_config(demo[1]), lenient=True)
    page = Table()
    page.feed(report.build(plan, tmp_path / "report.html").read_text())
    head = next(r for r in page.rows if r and r[0] == "metric")
    assert head == ["metric", "key", "value", "unit", "better"]
    rows = {r[1]: dict(zip(head, r)) for r in page.rows if len(r) == 5 and r[0] != "metric"}
    warp = rows["warping_error_in_M / final"]
    assert warp["metric"].startswith("warping error in M") and warp["better"] == \
        "lower is better" and warp["unit"] == "MSE, sRGB 0..1"
    psnr = rows["final_vs_plain_render_in_M / psnr_db"]
    assert psnr["unit"] == "dB" and psnr["better"] == "higher is better"
    assert rows["pose / median_rotation_deg"]["unit"] == "deg"
    assert rows["occlusion_iou"]["better"] == "higher is better"
    assert rows["ghost_pixels / what"]["unit"] == "" and rows["frames"]["better"] == ""
    assert any(c.startswith("regions, frame") for c in page.captions)        # the 3 masks
