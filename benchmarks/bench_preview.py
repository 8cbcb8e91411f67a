"""The preview path (decode -> preview) on the built-in demo, in frames per second.

Runs `flow run --until preview` on the demo config into a fresh store, first with the scene
(the demo's video source) computed in a separate run, so the table separates the pipeline
from the synthetic video it reads. Prints seconds per stage and the path's frames per second.

    python benchmarks/bench_preview.py [--frames 96] [--depth proxy|scene] [--workers N]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import dag  # noqa: E402
import executor  # noqa: E402
from _tables import print_stages  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=96)
    ap.add_argument("--depth", default="proxy", choices=["proxy", "scene"])
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    a = ap.parse_args()
    sets = [f"scene.frames={a.frames}", f"depth.impl={a.depth}"]
    if a.depth == "scene":
        sets.append("place.lift=depth")
    with tempfile.TemporaryDirectory() as tmp:
        cfg = dag.load_config(None, sets)
        executor.run(dag.plan(cfg, until="scene", store=tmp), quiet=True, workers=a.workers)
        t0 = time.perf_counter()
        res = executor.run(dag.plan(cfg, until="preview", store=tmp), quiet=True, workers=a.workers)
        wall = time.perf_counter() - t0
    print(f"demo preview path, {a.frames} frames, depth={a.depth}, workers={a.workers}")
    print_stages(res.manifest, a.frames)
    print(f"{'total':<10} {'':<8} {wall:7.2f} {1000 * wall / a.frames:9.1f}")
    print(f"decode -> preview: {a.frames / wall:.1f} frames/s (scene generation excluded)")


if __name__ == "__main__":
    main()
