"""`flow gui`'s HTTP server: the page and the JSON API over a Session (bound to
127.0.0.1, a token on every request, WORKERS request threads, silent connections closed
after TIMEOUT_S)."""

from __future__ import annotations

import hmac
import json
import queue
import secrets
import selectors
import socket
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import parse_qs, urlparse

import numpy as np

import dag
from cli.gui.session import GuiError, Placement, Session, _one_line, to_json

PAGE = Path(__file__).with_name("page.html")
WORKERS = 8             # request threads: at most this many requests are handled at once
TIMEOUT_S = 10.0        # s a connection may stay silent, before or within its request


def _jpeg(img: np.ndarray, quality: int = 88) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise GuiError("could not encode the preview")
    return buf.tobytes()


def make_handler(session: Session, token: str):
    class Handler(BaseHTTPRequestHandler):
        server_version = "wristflow-gui"
        timeout = TIMEOUT_S                         # a silent client frees its worker

        def log_message(self, fmt, *args):          # quiet: the terminal shows the URL only
            pass

        def _authorised(self) -> bool:
            q = parse_qs(urlparse(self.path).query)
            given = self.headers.get("X-Flow-Token") or (q.get("token") or [""])[0]
            return hmac.compare_digest(given.encode(), token.encode())

        def _send(self, code: int, body: bytes, ctype: str, extra: dict | None = None):
            self.send_response(code)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            for k, v in (extra or {}).items():
                self.send_header(k, v)
            self.end_headers()
            self.wfile.write(body)

        def _json(self, code: int, obj) -> None:
            self._send(code, to_json(obj).encode(), "application/json")

        def _body(self) -> dict:
            n = self.headers.get("Content-Length") or "0"
            if not n.isdigit():
                raise GuiError(f"bad Content-Length {n!r}")
            if int(n) > 10_000_000:
                raise GuiError("request too large")
            try:
                raw = self.rfile.read(int(n))
            except TimeoutError:
                raise GuiError(f"request body: nothing for {TIMEOUT_S:g} s") from None
            if len(raw) < int(n):
                raise GuiError("request body is shorter than its Content-Length")

            def no_constant(c):
                raise GuiError(f"request body: {c} is not JSON")

            try:
                d = json.loads(raw or b"{}", parse_constant=no_constant)
            except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as e:
                raise GuiError(f"request body is not JSON ({str(e).splitlines()[0]})") from None
            if not isinstance(d, dict):
                raise GuiError("request body must be a JSON object")
            return d

        @staticmethod
        def _placement(d: dict) -> Placement:
            """The request's `placement`, checked against the session's clip."""
            return Placement.from_dict(d.get("placement") or {}, session.T, session.W, session.H)

        def _dispatch(self, method: str) -> None:
            if not self._authorised():
                self._json(403, {"error": "missing or wrong token (open the URL flow gui "
                                          "printed)"})
                return
            path = urlparse(self.path).path
            try:
                if method == "GET" and path in ("/", "/index.html"):
                    self._send(200, PAGE.read_bytes(), "text/html; charset=utf-8")
                elif method == "GET" and path == "/api/state":
                    self._json(200, session.state())
                elif method == "GET" and path == "/api/anchors":
                    st = session.state()
                    self._json(200, {"anchors": st["anchors"],
                                     "anchors_source": st["anchors_source"]})
                elif method == "POST" and path == "/api/preview":
                    d = self._body()
                    pl = self._placement(d)
                    img, info = session.preview(pl, d.get("t", pl.frame))
                    self._send(200, _jpeg(img), "image/jpeg", {"X-Preview-Info": to_json(info)})
                elif method == "POST" and path == "/api/anchors":
                    self._json(200, session.edit_anchors(self._body()))
                elif method == "POST" and path == "/api/track":
                    self._json(200, session.track(self._placement(self._body())))
                elif method == "GET" and path == "/api/marks":
                    self._json(200, session.marks())
                elif method == "POST" and path == "/api/look":
                    d = self._body()
                    pl = self._placement(d)
                    img, info = session.look(pl, d.get("t", pl.frame), d.get("stage", "srgb"))
                    if img is None:                 # still running: how far it is
                        self._json(202, info)
                    else:
                        self._send(200, _jpeg(img), "image/jpeg", {"X-Look-Info": to_json(info)})
                elif method == "POST" and path == "/api/splat":
                    self._json(200, session.set_splat(self._body()))
                elif method == "POST" and path == "/api/save":
                    self._json(200, session.save(self._placement(self._body())))
                else:
                    self._json(404, {"error": f"no such endpoint: {method} {path}"})
            except (ValueError, dag.FlowError) as e:     # GuiError, config and stage errors
                self._json(400, {"error": _one_line(e)})
            except Exception as e:                  # noqa: BLE001 - reported to the page
                self._json(500, {"error": f"{type(e).__name__}: {_one_line(e)}"})

        def do_GET(self):
            self._dispatch("GET")

        def do_POST(self):
            self._dispatch("POST")

    return Handler


class _Server(ThreadingHTTPServer):
    """A ThreadingHTTPServer with a fixed pool of WORKERS request threads instead of a thread
    per connection. A connection waits for its first bytes in one watcher thread (a selector,
    no thread of its own) and is closed after TIMEOUT_S of silence; once it has sent something
    a worker handles it, and the handler's socket timeout frees the worker from a client that
    stalls mid-request. The threads are daemons, so Ctrl-C never waits on a request."""

    daemon_threads = True
    request_queue_size = 64                         # the listen backlog (socketserver: 5)

    def __init__(self, address, handler, workers: int = WORKERS):
        super().__init__(address, handler)
        self.idle_s = TIMEOUT_S
        self._jobs = queue.SimpleQueue()            # (socket, address) | None: stop
        self._new = queue.SimpleQueue()             # accepted, for the watcher to register
        self._wake_r, self._wake_w = socket.socketpair()
        self._closing = False
        self._pool = [threading.Thread(target=self._work, name=f"flow-gui-{i}", daemon=True)
                      for i in range(workers)]
        self._pool.append(threading.Thread(target=self._watch, name="flow-gui-idle",
                                           daemon=True))
        for th in self._pool:
            th.start()

    def process_request(self, request, client_address):
        self._new.put((request, client_address))
        self._wake_w.send(b"x")

    def _work(self) -> None:
        while (job := self._jobs.get()) is not None:
            self.process_request_thread(*job)       # handles, reports errors, closes

    def _watch(self) -> None:
        waiting = {}                                # socket -> (address, deadline)
        with selectors.DefaultSelector() as sel:
            sel.register(self._wake_r, selectors.EVENT_READ)
            while not self._closing:
                now = time.monotonic()
                first = min((d for _, d in waiting.values()), default=None)
                ready = sel.select(None if first is None else max(0.0, first - now))
                for key, _ in ready:
                    if key.fileobj is self._wake_r:
                        self._wake_r.recv(4096)
                    else:                           # it sent something (or hung up)
                        sel.unregister(key.fileobj)
                        self._jobs.put((key.fileobj, waiting.pop(key.fileobj)[0]))
                while not self._new.empty():
                    sock, addr = self._new.get()
                    sel.register(sock, selectors.EVENT_READ)
                    waiting[sock] = (addr, time.monotonic() + self.idle_s)
                now = time.monotonic()
                for sock in [k for k, (_, d) in waiting.items() if d <= now]:
                    sel.unregister(sock)
                    del waiting[sock]
                    self.shutdown_request(sock)
        for sock in waiting:
            self.shutdown_request(sock)

    def server_close(self):
        super().server_close()
        if not self._closing:
            self._closing = True
            self._wake_w.send(b"x")
            for _ in self._pool[:-1]:
                self._jobs.put(None)
            self._pool[-1].join(timeout=5)
            self._wake_r.close()
            self._wake_w.close()


def serve(session: Session, *, port: int = 0, token: str | None = None):
    """(server, url): an HTTP server on 127.0.0.1 (never another interface) at `port` (0: a
    free one) requiring `token` (default: a random one), handling WORKERS requests at a time
    and closing connections silent for TIMEOUT_S. Call serve_forever()."""
    token = token or secrets.token_urlsafe(24)
    server = _Server(("127.0.0.1", port), make_handler(session, token))
    host, prt = server.server_address[:2]
    return server, f"http://{host}:{prt}/?token={token}"
