"""`flow gui`: the HTTP API through a client against the real server (token, 127.0.0.1 only,
preview against the demo's ground truth, anchors, tracking, saving into a config and a sweep),
and the page in headless Chromium driven by Playwright (click, drag, slider, anchor, save)."""

from __future__ import annotations

import json
import shutil
import threading
import urllib.error
import urllib.request
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

import dag
import executor
from cli import gui as _gui

ROOT = Path(__file__).resolve().parents[1]
SETS = ["scene.frames=48", "decode.end=12", "splat.n=3000"]   # 12 frames at 2x the demo speed
ARTIFACTS = ROOT / "out" / "test-artifacts"


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("gui")
    cfg = tmp / "demo.yaml"
    shutil.copy(ROOT / "configs" / "demo.yaml", cfg)
    session = _gui.Session(cfg, SETS, str(tmp / "store"))
    srv, url = _gui.serve(session)
    th = threading.Thread(target=srv.serve_forever, daemon=True)
    th.start()
    yield {"session": session, "server": srv, "url": url, "cfg": cfg, "tmp": tmp,
           "token": url.split("token=")[1], "base": url.split("/?")[0]}
    srv.shutdown()
    srv.server_close()


def _req(srv, path, body=None, token=True):
    headers = {"Content-Type": "application/json"}
    if token:
        headers["X-Flow-Token"] = srv["token"] if token is True else token
    data = None if body is None else json.dumps(body).encode()
    r = urllib.request.Request(srv["base"] + path, data=data, headers=headers,
                               method="POST" if body is not None else "GET")
    try:
        with urllib.request.urlopen(r, timeout=120) as resp:
            return resp.status, resp.read(), dict(resp.headers)
    except urllib.error.HTTPError as e:
        return e.code, e.read(), dict(e.headers)


def _img(raw: bytes) -> np.ndarray:
    return cv2.cvtColor(cv2.imdecode(np.frombuffer(raw, np.uint8), cv2.IMREAD_COLOR),
                        cv2.COLOR_BGR2RGB)


def test_requests_without_the_token_are_refused_and_it_binds_only_localhost(server):
    assert server["server"].server_address[0] == "127.0.0.1"
    assert server["url"].startswith("http://127.0.0.1:")
    assert _req(server, "/api/state", token=False)[0] == 403
    assert _req(server, "/api/state", token="wrong")[0] == 403
    assert _req(server, "/api/preview", {"placement": {}}, token=False)[0] == 403
    code, body, _ = _req(server, "/api/state")
    assert code == 200 and json.loads(body)["frames"] == 12
    with urllib.request.urlopen(server["url"], timeout=30) as r:       # token in the query
        assert b"<canvas" in r.read()
    with pytest.raises(urllib.error.HTTPError) as e:
        urllib.request.urlopen(server["base"] + "/", timeout=30)
    assert e.value.code == 403


def _true_visibility(srv):
    """The demo's truth at frame 0: the bracelet at its true pose in front of the true depth."""
    from stages.splat.raster import render

    s = srv["session"]
    p = dag.plan(dag.load_config(srv["cfg"], SETS), until="scene", store=srv["tmp"] / "store")
    executor.run(p, quiet=True)
    g = p.store.artifact("scene", p.nodes["scene"].key).group()
    P, D = np.asarray(g["bracelet_pose"][0]), np.asarray(g["depth"][0])
    f = render(s.gauss, viewmat=P, K=s.K, width=s.W, height=s.H).finished(s.H, s.W)
    return (f["alpha"] >= 0.5) & (f["depth"] <= D)


def test_preview_renders_the_bracelet_where_the_truth_has_it(server):
    code, body, _ = _req(server, "/api/state")
    st = json.loads(body)
    pl = st["placement"]                      # the demo starts from its true pose
    code, raw, hdr = _req(server, "/api/preview", {"placement": pl, "t": 0})
    assert code == 200 and hdr["Content-Type"] == "image/jpeg"
    info = json.loads(hdr["X-Preview-Info"])
    assert info["posed_by"] == "placement" and info["ms"] < 1000
    img = _img(raw)
    frame = np.asarray(server["session"].frames[0])
    changed = np.abs(img.astype(int) - frame.astype(int)).max(-1) > 40
    truth = _true_visibility(server)
    iou = (changed & truth).sum() / (changed | truth).sum()
    assert iou > 0.7, iou                    # JPEG and the proxy's occlusion vs true depth
    moved = dict(pl, center=[pl["center"][0] + 20, pl["center"][1]])
    img2 = _img(_req(server, "/api/preview", {"placement": moved, "t": 0})[1])
    ch2 = np.abs(img2.astype(int) - frame.astype(int)).max(-1) > 40
    shift = np.nonzero(ch2)[1].mean() - np.nonzero(changed)[1].mean()
    assert 15 < shift < 25, shift
    bad = dict(pl, center=[-5, 10])
    code, body, _ = _req(server, "/api/preview", {"placement": bad, "t": 0})
    assert code == 400 and "outside" in json.loads(body)["error"]


def test_anchors_list_and_edit(server):
    st = json.loads(_req(server, "/api/state")[1])
    pl = st["placement"]
    assert json.loads(_req(server, "/api/anchors")[1])["anchors_source"] in ("auto", "config")
    r = json.loads(_req(server, "/api/anchors", {"op": "detect", "placement": pl})[1])
    n = len(r["anchors"])
    assert n >= 8 and r["anchors_source"] == "detected"
    r = json.loads(_req(server, "/api/anchors", {"op": "add", "point": [300, 250]})[1])
    assert len(r["anchors"]) == n + 1 and r["anchors"][-1] == [300.0, 250.0]
    r = json.loads(_req(server, "/api/anchors", {"op": "move", "index": n,
                                                 "point": [301.5, 249]})[1])
    assert r["anchors"][n] == [301.5, 249.0] and r["anchors_source"] == "edited"
    r = json.loads(_req(server, "/api/anchors", {"op": "delete", "index": 0})[1])
    assert len(r["anchors"]) == n
    code, body, _ = _req(server, "/api/anchors", {"op": "add", "point": [9999, 1]})
    assert code == 400 and "outside" in json.loads(body)["error"]
    assert _req(server, "/api/anchors", {"op": "explode"})[0] == 400
    assert _req(server, "/api/anchors", {"op": "delete", "index": 999})[0] == 400


def test_track_then_scrub_shows_the_tracked_pose(server):
    pl = json.loads(_req(server, "/api/state")[1])["placement"]
    code, body, _ = _req(server, "/api/track", {"placement": pl})
    assert code == 200, body
    r = json.loads(body)
    assert r["frames"] == 12 and r["flagged"] <= 2
    info = json.loads(_req(server, "/api/preview", {"placement": pl, "t": 6})[2]["X-Preview-Info"])
    assert info["posed_by"] == "tracking" and len(info["tracks"]) == len(info["visible"])
    moved = dict(pl, roll_deg=pl["roll_deg"] + 5)            # a new placement: not tracked
    info = json.loads(_req(server, "/api/preview", {"placement": moved, "t": 6})[2]
                      ["X-Preview-Info"])
    assert info["posed_by"] == "placement"


def test_save_writes_the_place_keys_and_only_place_and_below_rerun(server):
    cfg = server["cfg"]
    before = dag.plan(dag.load_config(cfg, SETS), store=server["tmp"] / "store")
    pl = json.loads(_req(server, "/api/state")[1])["placement"]
    pl = dict(pl, roll_deg=12.5, width_px=pl["width_px"] * 1.02)
    code, body, _ = _req(server, "/api/save", {"placement": pl})
    assert code == 200, body
    text = cfg.read_text()
    assert "# The built-in demo" in text                      # the file's comments are kept
    sec = yaml.safe_load(text)["place"]
    assert sec["impl"] == "manual" and sec["roll_deg"] == 12.5
    assert sec["band_hand"] == 0.02                           # other place keys are kept
    assert np.allclose(sec["center"], pl["center"], atol=0.01)
    assert len(sec["anchors"]) >= 8                           # the edited anchors
    after = dag.plan(dag.load_config(cfg, SETS), store=server["tmp"] / "store")
    same = [n for n in ("scene", "decode", "camera", "splat") if
            before.nodes[n].key == after.nodes[n].key]
    assert same == ["scene", "decode", "camera", "splat"]
    assert before.nodes["place"].key != after.nodes["place"].key
    assert after.store.artifact("camera", after.nodes["camera"].key).is_done()
    assert not after.store.artifact("place", after.nodes["place"].key).is_done()
    c = dag.load_config(cfg, SETS).stages["place"][1]         # what the place stage reads
    assert c.roll_deg == 12.5 and c.depth is None


def test_a_sweep_point_is_placed_and_saved_under_points(tmp_path):
    shutil.copy(ROOT / "configs" / "demo.yaml", tmp_path / "demo.yaml")
    sweep = tmp_path / "sweep.yaml"
    sweep.write_text("# a sweep\nbase: demo.yaml\nset:\n  scene.frames: 8\n  splat.n: 2000\n"
                     "grid:\n  splat.kind: [gold_bangle, stone_bangle]\n")
    with pytest.raises(dag.ConfigError, match="choose a point"):
        _gui.Session(sweep, [], str(tmp_path / "st"))
    s = _gui.Session(sweep, [], str(tmp_path / "st"), "splat.kind=stone_bangle")
    pl = _gui.Placement.from_dict(dict(s.placement.as_dict(), roll_deg=3.0), s.T, s.W, s.H)
    s.save(pl)
    spec = yaml.safe_load(sweep.read_text())
    pt = spec["points"]["splat.kind=stone_bangle"]
    assert pt["place.impl"] == "manual" and pt["place.roll_deg"] == 3.0
    from executor import sweep_points

    vals = dict(sweep_points(spec, tmp_path))
    assert vals["splat.kind=stone_bangle"]["place"]["roll_deg"] == 3.0
    assert vals["splat.kind=gold_bangle"]["place"].get("impl") == "scene"   # untouched


def test_the_page_in_headless_chromium(server):
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        pytest.skip("headless Chromium (Debian's chromium package) is not installed here")
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright not installed")
    s = server["session"]
    cx, cy = 250.0, 225.0                    # near the demo's wrist
    hx, hy = 320.0, 240.0                    # dragged toward the hand
    ax, ay = 180.0, 260.0                    # a new anchor
    errors = []
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium, headless=True,
                                    args=["--no-sandbox"])
        page = browser.new_page(viewport={"width": 1300, "height": 800})
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(server["url"])
        page.wait_for_selector("canvas[data-ready]", timeout=60_000)
        box = page.locator("#view").bounding_box()
        sx, sy = box["width"] / s.W, box["height"] / s.H

        def at(x, y):
            return box["x"] + x * sx, box["y"] + y * sy

        page.mouse.move(*at(cx, cy))
        page.mouse.down()
        page.mouse.move(*at(hx, hy), steps=5)
        page.mouse.up()
        sl = page.locator("#s-roll").bounding_box()        # drag the roll slider's thumb
        y_mid = sl["y"] + sl["height"] / 2
        v0 = float(page.locator("#s-roll").input_value())
        x0 = sl["x"] + sl["width"] * (v0 + 180) / 360
        page.mouse.move(x0, y_mid)
        page.mouse.down()
        page.mouse.move(sl["x"] + sl["width"] * 0.75, y_mid, steps=8)
        page.mouse.up()
        roll = float(page.locator("#s-roll").input_value())
        assert abs(roll - 90) < 5 and float(page.locator("#v-roll").inner_text()) == roll
        page.check("input[name=mode][value=anchors]")
        page.click("#detect")
        page.wait_for_function("document.getElementById('status').textContent"
                               ".includes('detected')", timeout=60_000)
        page.mouse.click(*at(ax, ay))
        page.wait_for_function("document.getElementById('status').textContent"
                               ".includes('edited')", timeout=60_000)
        page.click("#save")
        page.wait_for_selector("body[data-saved]", timeout=60_000)
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(ARTIFACTS / "gui.png"), full_page=True)
        browser.close()
    assert not errors, errors
    sec = yaml.safe_load(server["cfg"].read_text())["place"]
    assert np.allclose(sec["center"], [cx, cy], atol=1.5)
    d = np.subtract(sec["hand"], sec["elbow"])
    assert abs(np.degrees(np.arctan2(d[1], d[0])) - np.degrees(np.arctan2(hy - cy, hx - cx))) < 2
    assert sec["roll_deg"] == roll
    assert any(np.hypot(x - ax, y - ay) < 1.5 for x, y in sec["anchors"])
    assert (ARTIFACTS / "gui.png").stat().st_size > 20_000
