"""Bad placements through the CLI: one clear line and exit status 2, never a traceback."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(tmp: Path, place: str, *extra: str):
    if place.startswith("{") and "impl" not in place:
        place = "{impl: manual, " + place[1:]
    cfg = tmp / "c.yaml"
    cfg.write_text(textwrap.dedent(f"""
        name: bad
        store: {tmp / 'st'}
        chunk: 4
        scene: {{frames: 4, width: 192, height: 144}}
        decode: {{impl: scene}}
        camera: {{impl: scene}}
        splat: {{impl: builtin, n: 2000}}
        landmarks: {{impl: none}}
        place: {place}
    """))
    return subprocess.run([sys.executable, "-m", "cli", "run", str(cfg), "--until", "pose", "-q",
                           *extra], cwd=tmp, capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("place, message", [
    ("{center: [500, 40], elbow: [40, 70], hand: [150, 70], depth: 0.4}", "outside the 192x144"),
    ("{center: [90, 70], elbow: [90, 70], hand: [90, 70], depth: 0.4}", "coincide"),
    ("{center: [90, 70], elbow: [40, 70], hand: [150, 70], depth: -0.4}", "place.depth"),
    ("{center: [90, 70], elbow: [40, 70], hand: [150, 70], depth: 0.4, anchors: [[10, 10]]}",
     "usable anchors"),
    ("{center: [90, 70], elbow: [40, 70], hand: [150, 70]}", "cycle"),
])
def test_bad_placement_is_one_line(tmp_path, place, message):
    r = _run(tmp_path, place)
    assert r.returncode == 2, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and message in lines[0], r.stderr
    assert "Traceback" not in r.stderr
