"""`flow gui`: the HTTP API through a client against the real server (token, 127.0.0.1 only,
preview against the demo's ground truth, anchors, tracking, saving into a config and a sweep,
strict JSON with lost tracks, 400 for bad requests, idle connections on a bounded pool, the
hidden frames' marks, the final look, picking the bracelet), and the page in headless Chromium
driven by Playwright (click, drag, slider, anchor, save, scrubbing across lost tracks, marks,
play and pause, final look, the bracelet list)."""

from __future__ import annotations

import base64
import contextlib
import json
import math
import select
import shutil
import socket
import threading
import time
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
# 8 frames at 2x the demo speed and half its size: the anchors are lost after frame ~4, so
# the pose stage hides the last frames (what the slider's marks show), and the flow until srgb
# takes seconds
TINY = ["scene.frames=48", "decode.end=8", "scene.width=320", "scene.height=240",
        "splat.n=2000"]
ARTIFACTS = ROOT / "out" / "test-artifacts"


@contextlib.contextmanager
def _serving(tmp, sets):
    cfg = tmp / "demo.yaml"
    shutil.copy(ROOT / "configs" / "demo.yaml", cfg)
    session = _gui.Session(cfg, sets, str(tmp / "store"))
    srv, url = _gui.serve(session)
    th = threading.Thread(target=srv.serve_forever, daemon=True)
    th.start()
    try:
        yield {"session": session, "server": srv, "url": url, "cfg": cfg, "tmp": tmp,
               "sets": sets, "token": url.split("token=")[1], "base": url.split("/?")[0]}
    finally:
        srv.shutdown()
        srv.server_close()


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with _serving(tmp_path_factory.mktemp("gui"), SETS) as srv:
        yield srv


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A server over the tiny demo (TINY), for the marks, the final look and the bracelet."""
    with _serving(tmp_path_factory.mktemp("gui-tiny"), TINY) as srv:
        yield srv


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


def test_json_sent_is_strict_with_null_for_non_finite_numbers():
    v = {"a": float("nan"), "b": np.float32("inf"), "c": np.array([[1.5, np.nan]], np.float32),
         "d": [np.int64(3), -math.inf, np.bool_(True), (np.float64(2.5), np.nan)],
         "e": {"f": np.array([np.inf, 0.25])}, "g": "NaN", "h": None}
    text = _gui.to_json(v)

    def refuse(c):
        raise AssertionError(f"{c} in {text}")

    assert json.loads(text, parse_constant=refuse) == {
        "a": None, "b": None, "c": [[1.5, None]], "d": [3, None, True, [2.5, None]],
        "e": {"f": [None, 0.25]}, "g": "NaN", "h": None}
    with pytest.raises(TypeError):                 # what it cannot carry still raises
        _gui.to_json({"x": object()})


def _strict(text: str):
    """JSON as the page's JSON.parse reads it: no NaN, Infinity."""
    def refuse(c):
        raise AssertionError(f"{c} in JSON the server sent: {text[:200]}")

    return json.loads(text, parse_constant=refuse)


@contextlib.contextmanager
def _a_lost_track(srv):
    """The session tracked at its placement (tracking it if needed), with track 0 lost (NaN,
    not visible) on every frame but the placement frame, as a real clip's lost track is; the
    session's own tracking is put back afterwards. Yields the placement as the page has it."""
    s = srv["session"]
    pl = _gui.Placement.from_dict(s.placement.as_dict(), s.T, s.W, s.H)
    if s._tracked_for(pl) is None:
        s.track(pl)
    saved = s.tracked
    tr = dict(saved, tracks=saved["tracks"].copy(), visible=saved["visible"].copy())
    others = np.arange(s.T) != pl.frame
    tr["tracks"][others, 0] = np.nan
    tr["visible"][others, 0] = False
    s.tracked = tr
    try:
        yield pl
    finally:
        s.tracked = saved


def test_preview_of_a_frame_with_a_lost_track_sends_null_not_nan(server):
    with _a_lost_track(server) as pl:
        t = (pl.frame + 5) % server["session"].T
        code, _, hdr = _req(server, "/api/preview", {"placement": pl.as_dict(), "t": t})
        assert code == 200
        info = _strict(hdr["X-Preview-Info"])
        assert info["posed_by"] == "tracking"
        assert info["tracks"][0] == [None, None] and info["visible"][0] is False
        assert all(None not in p for p, v in zip(info["tracks"], info["visible"]) if v)


def _bad(srv, path, raw: bytes, headers=None):
    """(code, error) of a POST with this raw body through a plain socket (any header)."""
    head = {"X-Flow-Token": srv["token"], "Content-Type": "application/json",
            "Content-Length": str(len(raw)), **(headers or {})}
    host, port = srv["server"].server_address[:2]
    with socket.create_connection((host, port), timeout=60) as c:
        c.sendall(f"POST {path} HTTP/1.0\r\n".encode()
                  + "".join(f"{k}: {v}\r\n" for k, v in head.items()).encode() + b"\r\n" + raw)
        resp = b""
        while chunk := c.recv(65536):
            resp += chunk
    status, _, body = resp.partition(b"\r\n\r\n")
    return int(status.split()[1]), body


def test_bad_requests_get_400_with_one_line_of_json(server):
    s = server["session"]
    pl = _gui.Placement.from_dict(s.placement.as_dict(), s.T, s.W, s.H).as_dict()
    before = server["cfg"].read_text()
    bad = [("/api/preview", {"placement": pl, "t": None}),
           ("/api/preview", {"placement": pl, "t": "x"}),
           ("/api/preview", {"placement": pl, "t": 2.5}),
           ("/api/preview", {"placement": pl, "t": True}),
           ("/api/preview", {"placement": pl, "t": [1]}),
           ("/api/preview", {"placement": pl, "t": -1}),
           ("/api/preview", {"placement": pl, "t": s.T}),
           ("/api/preview", {"placement": pl, "t": 10 ** 400}),
           ("/api/preview", {"placement": dict(pl, frame=None)}),
           ("/api/preview", {"placement": dict(pl, frame=1.5)}),
           ("/api/preview", {"placement": dict(pl, frame=s.T)}),
           ("/api/preview", {"placement": dict(pl, center="12")}),
           ("/api/preview", {"placement": dict(pl, center=[1, 2, 3])}),
           ("/api/preview", {"placement": dict(pl, width_px="wide")}),
           ("/api/preview", {"placement": 5}),
           ("/api/preview", {"placement": "x"}),
           ("/api/anchors", {"op": "set", "anchors": 5}),
           ("/api/anchors", {"op": "set", "anchors": [[1, 2], "a"]}),
           ("/api/anchors", {"op": "add", "point": None}),
           ("/api/anchors", {"op": "move", "index": True, "point": [1, 1]}),
           ("/api/anchors", {"op": "delete", "index": "0"}),
           ("/api/anchors", {"op": "detect", "placement": dict(pl, frame=None)}),
           ("/api/anchors", {"op": None}),
           ("/api/track", {"placement": dict(pl, frame="first")}),
           ("/api/track", {}),
           ("/api/save", {"placement": dict(pl, scale=None)}),
           ("/api/save", {"placement": {}})]
    for path, body in bad:
        code, raw, _ = _req(server, path, body)
        err = _strict(raw.decode())["error"]
        assert code == 400 and "\n" not in err and "Traceback" not in err, (path, body, raw)
    for raw in (b"{not json", b"[1, 2]", b"\xff\xfe\x00", b"[" * 100_000,
                b'{"placement": {"frame": 0, "width_px": NaN}}', b"null", b'"x"'):
        code, body = _bad(server, "/api/preview", raw)
        err = _strict(body.decode())["error"]
        assert code == 400 and "\n" not in err, (raw[:40], body)
    for length in ("-1", "abc", "99999999999"):
        code, body = _bad(server, "/api/track", b"{}", {"Content-Length": length})
        assert code == 400 and _strict(body.decode())["error"], (length, body)
    assert server["cfg"].read_text() == before                 # no bad save wrote anything
    assert _req(server, "/api/state")[0] == 200                # and the server still serves


def test_idle_connections_hold_no_thread_and_are_closed_after_the_timeout(server, monkeypatch):
    monkeypatch.setattr(_gui.server, "TIMEOUT_S", 3.0)
    base = threading.active_count()
    srv, url = _gui.serve(server["session"])
    th = threading.Thread(target=srv.serve_forever, daemon=True)
    th.start()
    host, port = srv.server_address[:2]
    try:
        idle = [socket.create_connection((host, port), timeout=10) for _ in range(50)]
        stalled = [socket.create_connection((host, port), timeout=10) for _ in range(3)]
        for c in stalled:                         # a request line, then nothing: holds a worker
            c.sendall(b"GET /api/state HTTP/1.0\r\n")
        time.sleep(0.3)
        # the pool, the idle watcher, the serve loop
        assert threading.active_count() <= base + _gui.server.WORKERS + 2 + 2
        t0 = time.monotonic()
        r = urllib.request.Request(url.split("/?")[0] + "/api/state",
                                   headers={"X-Flow-Token": url.split("token=")[1]})
        with urllib.request.urlopen(r, timeout=10) as resp:
            assert resp.status == 200 and json.loads(resp.read())["frames"] == 12
        assert time.monotonic() - t0 < 1.5        # answered while the 53 are still open
        assert select.select(idle + stalled, [], [], 0)[0] == []
        for c in idle + stalled:                  # closed by the server after TIMEOUT_S
            assert c.recv(1) == b""
        assert time.monotonic() - t0 < 3.0 + 5
        assert threading.active_count() <= base + _gui.server.WORKERS + 2 + 2
    finally:
        for c in idle + stalled:
            c.close()
        srv.shutdown()
        srv.server_close()


def test_detect_track_save_pins_no_detected_anchors_and_keeps_the_tracking(server, tmp_path):
    """Detected anchors are the place stage's own choice: save leaves them out; the values
    save writes are those track ran with, so `flow run` finds place, track, pose cached."""
    cfg = tmp_path / "demo.yaml"
    shutil.copy(ROOT / "configs" / "demo.yaml", cfg)
    store = server["tmp"] / "store"
    s = _gui.Session(cfg, SETS, str(store))
    d = s.placement.as_dict()                      # digits that a rounding save would change
    d = dict(d, center=[d["center"][0] + 1 / 3, d["center"][1] - 1 / 7],
             width_px=d["width_px"] + 1 / 9, roll_deg=d["roll_deg"] + math.pi)
    pl = _gui.Placement.from_dict(d, s.T, s.W, s.H)
    n = len(s.edit_anchors({"op": "detect", "placement": pl.as_dict()})["anchors"])
    assert n >= 8
    s.track(pl)
    s.save(pl)

    def cached(path):
        p = dag.plan(dag.load_config(path, SETS), until="pose", store=store)
        return [k for k in ("place", "track", "pose")
                if p.store.artifact(k, p.nodes[k].key).is_done()]

    sec = yaml.safe_load(cfg.read_text())["place"]
    assert "anchors" not in sec and sec["impl"] == "manual"
    assert cached(cfg) == ["place", "track", "pose"]
    s.edit_anchors({"op": "add", "point": [300.123456, 250.987654]})   # now edited: pinned
    s.track(pl)
    s.save(pl)
    sec = yaml.safe_load(cfg.read_text())["place"]
    assert len(sec["anchors"]) == n + 1 and sec["anchors"][-1] == [300.12, 250.99]
    assert cached(cfg) == ["place", "track", "pose"]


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


def _chromium():
    """(Chromium's path, playwright.sync_api), or the test is skipped."""
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        pytest.skip("headless Chromium (Debian's chromium package) is not installed here")
    return chromium, pytest.importorskip("playwright.sync_api",
                                         reason="playwright not installed")


@contextlib.contextmanager
def _page(url: str):
    """(page, errors): the GUI at `url` in headless Chromium, loaded until its canvas is
    ready; errors collects the page's uncaught errors. Skips where Chromium is absent."""
    chromium, sync_api = _chromium()
    errors = []
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium, headless=True,
                                    args=["--no-sandbox"])
        page = browser.new_page(viewport={"width": 1300, "height": 800})
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(url)
        page.wait_for_selector("canvas[data-ready]", timeout=60_000)
        try:
            yield page, errors
        finally:
            browser.close()


def test_the_page_scrubs_across_frames_with_a_lost_track(server):
    _chromium()                                        # skip before tracking, not after
    s = server["session"]
    with _a_lost_track(server) as pl, _page(server["url"]) as (page, errors):
        t = (pl.frame + 5) % s.T
        vis = s.tracked["visible"][t] & np.isfinite(s.tracked["tracks"][t]).all(-1)
        lost = f"{(~vis).sum()} of {len(vis)} tracks lost"
        page.focus("#frame")
        for _ in range((t - pl.frame) % s.T):          # scrub frame by frame, as a drag does
            page.keyboard.press("ArrowRight" if t > pl.frame else "ArrowLeft")
        page.wait_for_function(f"document.getElementById('info').textContent"
                               f".includes('tracks lost') && "
                               f"document.getElementById('frameval').textContent"
                               f".startsWith('{t} /')", timeout=60_000)
        page.wait_for_timeout(500)                     # let a queued preview land
        status = page.locator("#status")
        assert "err" not in (status.get_attribute("class") or ""), status.inner_text()
        info = page.locator("#info").inner_text()
        assert "pose from tracking" in info and lost in info, (info, lost)
        png = page.evaluate("document.getElementById('view').toDataURL('image/png')")
    assert not errors, errors
    shown = cv2.cvtColor(cv2.imdecode(np.frombuffer(base64.b64decode(png.split(",")[1]),
                                                    np.uint8), cv2.IMREAD_COLOR),
                         cv2.COLOR_BGR2RGB).astype(int)
    diff = [np.abs(shown - np.asarray(s.frames[i], int)).mean() for i in (t, pl.frame)]
    assert diff[0] < diff[1], diff                     # the canvas shows frame t, not frame 0


def test_the_page_in_headless_chromium(server):
    s = server["session"]
    cx, cy = 250.0, 225.0                    # near the demo's wrist
    hx, hy = 320.0, 240.0                    # dragged toward the hand
    ax, ay = 180.0, 260.0                    # a new anchor
    with _page(server["url"]) as (page, errors):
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
    assert not errors, errors
    sec = yaml.safe_load(server["cfg"].read_text())["place"]
    assert np.allclose(sec["center"], [cx, cy], atol=1.5)
    d = np.subtract(sec["hand"], sec["elbow"])
    assert abs(np.degrees(np.arctan2(d[1], d[0])) - np.degrees(np.arctan2(hy - cy, hx - cx))) < 2
    assert sec["roll_deg"] == roll
    assert any(np.hypot(x - ax, y - ay) < 1.5 for x, y in sec["anchors"])
    assert (ARTIFACTS / "gui.png").stat().st_size > 20_000


def _pose_artifact(srv):
    """The pose stage's artifact of the config as saved (what `flow run` would read)."""
    p = dag.plan(dag.load_config(srv["cfg"], srv["sets"]), until="pose", store=srv["tmp"] / "store")
    art = p.store.artifact("pose", p.nodes["pose"].key)
    assert art.is_done()                               # track ran this very config
    return art.group()


def test_track_sends_the_hidden_frames_the_pose_artifact_has(tiny):
    pl = json.loads(_req(tiny, "/api/state")[1])["placement"]
    assert _strict(_req(tiny, "/api/marks")[1].decode()) == {"tracked": False, "frames": 8,
                                                             "marks": []}
    code, body, _ = _req(tiny, "/api/track", {"placement": pl})
    assert code == 200, body
    r = _strict(body.decode())
    assert _req(tiny, "/api/save", {"placement": pl})[0] == 200
    g = _pose_artifact(tiny)
    hidden, shown, flag = list(g.attrs["hidden"]), np.asarray(g["shown"][:]), g["flag"][:]
    assert hidden, "the tiny scene should lose the anchors (see TINY)"
    assert r["hidden"] == hidden and r["shown"] == [round(float(v), 3) for v in shown]
    by_t = {m["t"]: m for m in r["marks"]}
    assert sorted(t for t, m in by_t.items() if m["kind"] == "hidden") == \
        np.flatnonzero(shown == 0).tolist()
    for h in hidden:                                    # each hidden frame says why
        for t in range(h["frames"][0], h["frames"][1] + 1):
            assert by_t[t]["kind"] == "hidden" and h["why"] in by_t[t]["why"], by_t[t]
    assert sorted(t for t, m in by_t.items() if m["kind"] == "fading") == \
        np.flatnonzero((shown > 0) & (shown < 1)).tolist()
    assert all(flag[t] != 0 for t, m in by_t.items() if m["kind"] == "flagged")
    assert set(by_t) >= set(np.flatnonzero((flag != 0) | (shown < 1)).tolist())
    assert _strict(_req(tiny, "/api/marks")[1].decode()) == {"tracked": True, "frames": 8,
                                                             "marks": r["marks"]}
    assert _gui.marks([1, 0.5, 0, 1], [{"frames": [2, 2], "why": "x"}], [0, 0, 2, 1]) == [
        {"t": 1, "kind": "fading", "why": "fading next to hidden frames (opacity 0.50)"},
        {"t": 2, "kind": "hidden", "why": "hidden: x"},
        {"t": 3, "kind": "flagged", "why": "pose interpolated (too few PnP inliers)"}]


def _bracelet_mask(preview, frame):
    """bool[H,W]: where the preview's bracelet is (it changed the frame by > 40 levels)."""
    return np.abs(preview.astype(int) - frame.astype(int)).max(-1) > 40


def test_final_look_runs_in_the_background_and_relights_the_bracelet(tiny):
    s = tiny["session"]
    pl = json.loads(_req(tiny, "/api/state")[1])["placement"]
    t = pl["frame"]
    t0 = time.monotonic()
    code, body, _ = _req(tiny, "/api/look", {"placement": pl, "t": t})
    assert code == 202 and time.monotonic() - t0 < 5, (code, body[:200])
    prog = _strict(body.decode())
    assert prog["state"] == "running" and prog["stage"] == "srgb" and prog["of"] > prog["done"]
    t1 = time.monotonic()                              # other requests are served meanwhile
    assert _req(tiny, "/api/state")[0] == 200 and time.monotonic() - t1 < 1.0
    deadline = time.monotonic() + 300
    while code == 202 and time.monotonic() < deadline:
        time.sleep(0.3)
        code, body, hdr = _req(tiny, "/api/look", {"placement": pl, "t": t})
    assert code == 200 and hdr["Content-Type"] == "image/jpeg", body[:200]
    info = _strict(hdr["X-Look-Info"])
    assert info["stage"] == "srgb" and info["t"] == t
    look = _img(body)
    frame = np.asarray(s.frames[t])
    prev = _img(_req(tiny, "/api/preview", {"placement": pl, "t": t})[1])
    m = _bracelet_mask(prev, frame)
    assert m.sum() > 100, m.sum()
    inside = np.abs(look.astype(int) - prev.astype(int))[m].mean()
    ys, xs = np.nonzero(m)
    far = np.ones(m.shape, bool)                       # M_bg keeps the input's bytes
    far[max(0, ys.min() - 60):ys.max() + 60, max(0, xs.min() - 60):xs.max() + 60] = False
    outside = np.abs(look.astype(int) - prev.astype(int))[far].mean()
    assert inside > 8 and outside < 0.5, (inside, outside)  # the same JPEG blocks far away
    t2 = time.monotonic()                              # every frame is in the store now
    for u in range(s.T):
        code, raw, hdr = _req(tiny, "/api/look", {"placement": pl, "t": u})
        assert code == 200 and _img(raw).shape == frame.shape
    assert time.monotonic() - t2 < 0.3 * s.T
    code = 202                                         # the smoothed look: blend
    while code == 202 and time.monotonic() < deadline:
        code, raw, hdr = _req(tiny, "/api/look", {"placement": pl, "t": t, "stage": "blend"})
        time.sleep(0.3)
    assert code == 200 and _strict(hdr["X-Look-Info"])["stage"] == "blend"
    for bad in ({"placement": pl, "t": t, "stage": "decode"}, {"placement": pl, "t": 99},
                {"placement": pl, "t": None}):
        code, raw, _ = _req(tiny, "/api/look", bad)
        assert code == 400 and "\n" not in _strict(raw.decode())["error"], (bad, raw)


def test_the_page_marks_hidden_frames_plays_and_shows_the_final_look(tiny):
    s = tiny["session"]
    with _page(tiny["url"]) as (page, errors):
        page.click("#track")
        page.wait_for_function("document.getElementById('status').textContent"
                               ".startsWith('tracked')", timeout=120_000)
        ticks = page.eval_on_selector_all(
            "#marks .tick", "ts => ts.map(e => [+e.dataset.t, e.className, e.title])")
        shown = np.asarray(_pose_artifact(tiny)["shown"][:])
        hidden = [t for t, c, _ in ticks if "hidden" in c]
        assert hidden and hidden == np.flatnonzero(shown == 0).tolist(), ticks
        assert all(title.startswith(f"frame {t}: hidden: ") for t, c, title in ticks
                   if "hidden" in c)
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(ARTIFACTS / "gui-marks.png"), full_page=True)

        def samples(seconds):
            out = []
            for _ in range(int(seconds / 0.05)):
                out.append(page.evaluate("[document.getElementById('view').dataset.t, "
                                         "document.getElementById('frameval').textContent]"))
                page.wait_for_timeout(50)
            return out

        page.click("#play")                    # 8 frames at 30 fps, looping
        seen = samples(1.5)
        assert page.locator("#play").inner_text() == "pause"
        drawn = sum(a[0] != b[0] for a, b in zip(seen, seen[1:]))
        labels = sum(a[1] != b[1] for a, b in zip(seen, seen[1:]))
        assert drawn >= 4 and labels >= 8, (drawn, labels, seen)
        page.click("#play")                    # pause
        page.wait_for_timeout(300)             # a preview in flight lands
        still = samples(0.6)
        assert len(set(map(tuple, still))) == 1 and page.locator("#play").inner_text() == "play"
        t = int(still[0][0])
        page.click("#look")                    # srgb is in the store (the test before)
        page.wait_for_selector("canvas[data-look=srgb]", timeout=120_000)
        assert page.locator("#status").inner_text().startswith("final look (srgb) of frame")
        page.focus("#frame")
        page.keyboard.press("ArrowLeft" if t else "ArrowRight")
        u = t - 1 if t else 1
        page.wait_for_selector(f"canvas[data-look=srgb][data-t='{u}']", timeout=30_000)
        page.locator("#s-roll").fill("10")     # a placement edit: back to the preview
        page.locator("#s-roll").dispatch_event("input")
        page.wait_for_selector("canvas[data-look='']", timeout=30_000)
        assert page.locator("#look").inner_text() == "final look"
        assert "stale" in page.locator("#marks").get_attribute("class")
        page.select_option("#kind", "silver_bangle")        # the bracelet list
        page.wait_for_function("document.getElementById('status').textContent"
                               ".startsWith('bracelet: silver_bangle')", timeout=60_000)
        assert s.splat_info() == {"impl": "builtin", "kind": "silver_bangle"}
        page.select_option("#kind", "file")
        assert page.locator("#path").is_visible()
        page.fill("#path", str(tiny["tmp"] / "missing.glb"))
        page.click("#load")
        page.wait_for_selector("#status.err", timeout=30_000)
        assert "file not found" in page.locator("#status").inner_text()
    assert not errors, errors
    assert s.splat_info()["kind"] == "silver_bangle"          # a bad file changed nothing


def test_pick_the_bracelet_by_kind_or_file_and_save_it(tiny):
    s, cfg = tiny["session"], tiny["cfg"]
    st = _strict(_req(tiny, "/api/state")[1].decode())
    assert "silver_bangle" in st["kinds"] and "glass_beads" in st["kinds"]
    pl = st["placement"]
    t = pl["frame"]
    frame = np.asarray(s.frames[t])

    def preview():
        return _img(_req(tiny, "/api/preview", {"placement": pl, "t": t})[1])

    def pick(body):
        code, raw, _ = _req(tiny, "/api/splat", body)
        return code, _strict(raw.decode())

    assert pick({"kind": "gold_bangle"})[0] == 200
    gold = preview()
    code, r = pick({"kind": "stone_bangle"})
    assert code == 200 and r["splat"] == {"impl": "builtin", "kind": "stone_bangle"}
    assert _strict(_req(tiny, "/api/state")[1].decode())["splat"] == r["splat"]
    stone = preview()
    m = _bracelet_mask(gold, frame) | _bracelet_mask(stone, frame)
    assert np.abs(gold.astype(int) - stone.astype(int))[m].mean() > 15   # another look
    garbage = tiny["tmp"] / "garbage.ply"
    garbage.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\n"
                        b"end_header\n1\n")
    (tiny["tmp"] / "notes.txt").write_text("not a bracelet")
    for body, says in [({"kind": "tin_bangle"}, "unknown kind"),
                       ({"path": str(tiny["tmp"] / "missing.ply")}, "file not found"),
                       ({"path": str(tiny["tmp"])}, "not a file"),
                       ({"path": str(tiny["tmp"] / "notes.txt")}, "unsupported file type"),
                       ({"path": str(garbage)}, "splat"),
                       ({"path": ""}, "expected a file name"),
                       ({}, "give kind"), ({"kind": "gold_bangle", "path": "x.ply"}, "give kind")]:
        code, r = pick(body)
        assert code == 400 and says in r["error"] and "\n" not in r["error"], (body, r)
    assert s.splat_info() == {"impl": "builtin", "kind": "stone_bangle"}   # unchanged
    # a file: the splat stage's own PLY of the stone bangle (3DGS), so the look is the same
    ply = tiny["tmp"] / "stone.ply"
    ps = dag.plan(s.cfg, until="splat", store=tiny["tmp"] / "store")
    shutil.copy(ps.store.artifact("splat", ps.nodes["splat"].key).files_dir() / "bracelet.ply",
                ply)
    code, r = pick({"path": str(ply)})
    assert code == 200 and r["splat"] == {"impl": "ply", "path": str(ply)}, r
    assert np.abs(preview().astype(int) - stone.astype(int))[m].mean() < 3
    assert _req(tiny, "/api/save", {"placement": pl})[0] == 200
    assert yaml.safe_load(cfg.read_text())["splat"] == {"impl": "ply", "path": str(ply)}
    code, r = pick({"kind": "silver_bangle"})
    assert code == 200
    assert _req(tiny, "/api/save", {"placement": pl})[0] == 200
    text = cfg.read_text()
    assert yaml.safe_load(text)["splat"] == {"impl": "builtin", "kind": "silver_bangle"}
    assert "# The built-in demo" in text
    saved = dag.plan(dag.load_config(cfg, TINY), until="splat", store=tiny["tmp"] / "store")
    ours = dag.plan(s.cfg, until="splat", store=tiny["tmp"] / "store")
    assert saved.nodes["splat"].key == ours.nodes["splat"].key
    assert saved.store.artifact("splat", saved.nodes["splat"].key).is_done()


def test_a_sweep_point_saves_the_bracelet_under_points(tmp_path):
    shutil.copy(ROOT / "configs" / "demo.yaml", tmp_path / "demo.yaml")
    sweep = tmp_path / "sweep.yaml"
    sweep.write_text("base: demo.yaml\nset:\n  scene.frames: 8\n  splat.n: 2000\n"
                     "grid:\n  scene.seed: [0, 1]\n")
    s = _gui.Session(sweep, [], str(tmp_path / "st"), "scene.seed=1")
    s.set_splat({"kind": "jade_beads"})
    s.save(s.placement)
    from executor import sweep_points

    vals = dict(sweep_points(yaml.safe_load(sweep.read_text()), tmp_path))
    assert vals["scene.seed=1"]["splat"] == {"impl": "builtin", "kind": "jade_beads", "n": 2000}
    assert vals["scene.seed=0"]["splat"]["kind"] == "gold_bangle"          # untouched
    ps = dag.plan(s.cfg, until="splat", store=tmp_path / "st")    # another impl: a PLY file
    ply = tmp_path / "jade.ply"
    shutil.copy(ps.store.artifact("splat", ps.nodes["splat"].key).files_dir() / "bracelet.ply",
                ply)
    s.set_splat({"path": str(ply)})
    s.save(s.placement)
    point = yaml.safe_load(sweep.read_text())["points"]["scene.seed=1"]
    assert point["splat"] == {"impl": "ply", "path": str(ply)}
    assert not [k for k in point if k.startswith("splat.")]
    vals = dict(sweep_points(yaml.safe_load(sweep.read_text()), tmp_path))
    assert vals["scene.seed=1"]["splat"] == {"impl": "ply", "path": str(ply)}   # n: not PLY's
    again = dag.plan(dag.load_config(values=vals["scene.seed=1"]), until="splat",
                     store=tmp_path / "st")
    assert again.nodes["splat"].key == dag.plan(s.cfg, until="splat",
                                                store=tmp_path / "st").nodes["splat"].key
