"""`flow gui`: place the bracelet in the browser (paper Fig. 3).

A local HTTP server (bound to 127.0.0.1 only, a free port, a random token that every request
must carry) serves one page of plain JavaScript (cli/gui/page.html, no build step) and a
small JSON API over a `Session`:

    GET  /?token=T                  the page
    GET  /api/state                 clip size and fps, placement, anchors, the bracelet and the
                                    built-in kinds, whether it is tracked
    POST /api/preview   {placement, t}     JPEG: frame t with the bracelet rendered at the
                                    placement (t = placement frame) or at the tracked pose,
                                    hidden behind the forearm proxy
    GET  /api/anchors               the anchors and where they come from
    POST /api/anchors   {op: add|move|delete|set|detect, ...}
    POST /api/track     {placement}        runs the flow until `pose` with this placement; the
                                    answer has the frame slider's marks (hidden, fading and
                                    flagged frames with their reasons)
    GET  /api/marks                 those marks for the tracked placement (none if untracked)
    POST /api/look      {placement, t, stage}  the relit look (`srgb`, or `blend`: smoothed)
                                    of frame t: JPEG once the flow has run until that stage
                                    for this placement; before that 202 with its progress
                                    (the first request starts the run in the background; the
                                    engine runs a stage for the whole clip, so every other
                                    frame and a second request are then read from the store)
    POST /api/splat     {kind} | {path}    the bracelet: a built-in kind or a file (3DGS PLY
                                    or a mesh); previews use it and `save` writes it
    POST /api/save      {placement}        writes the placement (and the bracelet picked) into
                                    the config (the keys `place: manual` reads), so the next
                                    `flow run` re-runs only what it invalidates

The token goes in the query (`?token=`) or the `X-Flow-Token` header. Bad input gets 400 with
`{"error": one line}`; JSON never carries NaN (a lost track's coordinates are null); WORKERS
threads handle requests and a connection silent for TIMEOUT_S is closed. viser (nerfstudio's
viewer) was considered: its gizmos and splat view are built in, but its React client draws in
WebGL, which headless test browsers render poorly, and its widgets are hard to drive from a
test; a page of plain JavaScript over a small API is tested end to end in Chromium.
"""

from __future__ import annotations

from pathlib import Path

import click

import dag
from cli._app import SET_OPT, STORE_OPT, _user_errors, main
from cli.gui.server import PAGE, TIMEOUT_S, WORKERS, make_handler, serve  # noqa: F401
from cli.gui.session import (LOOK_STAGES, MESH_EXTS, PICK_KEYS, PLACEMENT_KEYS,  # noqa: F401
                             GuiError, Placement, Session, marks, splat_pick, to_json)

# The session (the clip, placement, previews, anchors, tracking, the look) is in session.py,
# the HTTP server and its API in server.py; this module is the `flow gui` verb.


@main.command("gui")
@click.argument("config", type=click.Path(exists=True, dir_okay=False), required=False)
@click.option("--point", default=None, help="For a sweep file: the point (run) to place, by "
                                            "its name in `flow sweep`'s table.")
@click.option("--port", type=click.IntRange(0, 65535), default=0, show_default=True,
              help="Port on 127.0.0.1 (0: a free one). The server never listens elsewhere.")
@SET_OPT
@STORE_OPT
@_user_errors
def gui_command(config, point, port, overrides, store):
    """Place the bracelet in the browser: click the wrist, drag toward the hand, fine-tune
    position, rotation, scale and depth with live preview (with occlusion), edit the tracking
    anchors, track, and save the placement into CONFIG (without one: a copy of the demo,
    ./demo_placed.yaml). For a sweep file, --point names the run to place.

    Serves a local page on 127.0.0.1 with a random token and prints its URL; it opens
    nothing by itself. Ctrl-C stops it."""

    if config:
        path = Path(config)
    else:                    # never edit the packaged demo: place a copy in the working folder
        import shutil

        path = Path("demo_placed.yaml")
        if not path.exists():
            shutil.copyfile(dag.default_config_path(), path)
        click.echo(f"gui: no CONFIG given: placing the demo; saving writes {path}", err=True)
    click.echo("gui: preparing the frames (runs decode, camera and splat if needed)…",
               err=True)
    try:
        session = Session(path, list(overrides), store, point)
    except ValueError as e:
        raise dag.FlowError(f"gui: {e}") from None
    try:
        server, url = serve(session, port=port)
    except OSError as e:
        raise dag.FlowError(f"gui: cannot listen on 127.0.0.1:{port}: {e}") from None
    click.echo(url)
    click.echo("gui: open the URL above in a browser; Ctrl-C stops the server", err=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
