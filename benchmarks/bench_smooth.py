"""smooth-bracelet seconds per frame at W = 5 and 9, and the whole `flow run` on the default demo
in frames per second (scene generation excluded).

    python benchmarks/bench_smooth.py [--frames 48] [--workers N] [--steps 2]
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=48)
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--steps", type=int, default=2)
    a = ap.parse_args()
    base = [f"scene.frames={a.frames}", f"smooth-bracelet.steps={a.steps}"]
    with tempfile.TemporaryDirectory() as tmp:
        cfg = dag.load_config(None, base)
        executor.run(dag.plan(cfg, until="scene", store=tmp), quiet=True, workers=a.workers)
        t0 = time.perf_counter()
        res = executor.run(dag.plan(cfg, store=tmp), quiet=True, workers=a.workers)
        wall = time.perf_counter() - t0
        rows = []
        for W in (5, 9):                 # each alone (in the whole run it overlaps others)
            c = dag.load_config(None, base + [f"smooth-bracelet.window={W}"])
            r = executor.run(dag.plan(c, until="smooth-bracelet", store=tmp), quiet=True,
                        workers=a.workers, force="smooth-bracelet")
            rows.append((W, r.manifest["stages"]["smooth-bracelet"]["seconds"]))
    print(f"demo {a.frames} frames 640x480, {a.steps} Adam steps per frame, workers={a.workers}")
    print(f"{'W':>3} {'s/frame':>8}")
    for W, s in rows:
        print(f"{W:>3} {s / a.frames:8.3f}")
    print(f"whole flow run (decode -> encode): {wall:.1f} s, {a.frames / wall:.2f} frames/s")
    print(f"{'stage':>16} {'s':>6}")
    for name, st in sorted(res.manifest["stages"].items(), key=lambda kv: -kv[1]["seconds"]):
        if st["seconds"]:
            print(f"{name:>16} {st['seconds']:6.2f}")


if __name__ == "__main__":
    main()
