"""The enhancement path (decompose -> normals -> regions -> relight -> shadow -> srgb, and with
--until blend the smoothing and the blend) on the built-in demo, in frames per second; also
preview vs enhanced against the oracle.

Everything up to the preview is computed first, in a child process, so the table times only
the enhancement stages and the peak memory printed is the enhancement path's alone. Prints
seconds per stage, the path's frames per second and the peak memory. --full also runs the
path with every stage's work box grown to the whole frame (decompose, normals and relight
margins of 100000 px: what the cost was before the stages worked on the bracelet's region),
side by side in the same process.

    python benchmarks/bench_enhance.py [--frames 48] [--size 1920x1080] [--until blend]
                                       [--full] [--workers N] [--oracle] [--set K=V ...]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

import dag  # noqa: E402
import executor  # noqa: E402
from _tables import print_stages  # noqa: E402


def _arr(p, stage, name):
    return np.asarray(p.store.artifact(stage, p.nodes[stage].key).group()[name][...])


def _preview(overrides: list[str], store: str, workers: int) -> None:
    """The path up to the preview (in a child process: its memory is not the path's)."""
    executor.run(dag.plan(dag.load_config(None, overrides), until="preview", store=store),
                 quiet=True, workers=workers)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=48)
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--oracle", action="store_true", help="also PSNR/SSIM against the oracle")
    ap.add_argument("--size", default="640x480", help="frame size WxH of the demo scene")
    ap.add_argument("--until", default="enhance", choices=("enhance", "blend"))
    ap.add_argument("--full", action="store_true", help="also the whole-frame work boxes")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a config override, e.g. splat.kind=silver_bangle (repeatable)")
    a = ap.parse_args()
    w, h = (int(v) for v in a.size.lower().split("x"))
    base = [f"scene.frames={a.frames}", f"scene.width={w}", f"scene.height={h}"] + a.set
    full = [f"{s}.margin=100000" for s in ("decompose", "normals", "relight")]
    cfg = dag.load_config(None, base)
    with tempfile.TemporaryDirectory() as tmp:
        import multiprocessing

        child = multiprocessing.get_context("spawn").Process(target=_preview,
                                                             args=(base, tmp, a.workers))
        child.start()
        child.join()
        if child.exitcode != 0:
            raise SystemExit(f"the preview path failed (exit code {child.exitcode})")
        print(f"demo enhancement path -> {a.until}, {a.frames} frames at {w}x{h}, "
              f"workers={a.workers}")
        runs = [("bracelet box", cfg)] + ([("whole frame", dag.load_config(None, base + full))]
                                          if a.full else [])
        fps = {}
        for label, c in runs:
            t0 = time.perf_counter()
            p = dag.plan(c, until=a.until, store=tmp)
            res = executor.run(p, quiet=True, workers=a.workers)
            wall = time.perf_counter() - t0
            print(f"-- {label}")
            print_stages(res.manifest, a.frames, width=16, skip_cached=True)
            fps[label] = a.frames / wall
            print(f"decompose -> {a.until}: {fps[label]:.2f} frames/s")
        if len(fps) == 2:
            print(f"speed-up of the bracelet box: {fps['bracelet box'] / fps['whole frame']:.2f}x")
        import resource

        print(f"peak memory (this process, the enhancement path): "
              f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")
        p = dag.plan(cfg, until=a.until, store=tmp)
        if a.oracle:
            from stages.evaluate._scores import region_scores

            po = dag.plan(cfg, until="oracle", store=tmp)
            executor.run(po, quiet=True, workers=a.workers)
            oracle, prev, enh = _arr(po, "oracle", "frames"), _arr(p, "preview", "frames"), \
                _arr(p, "srgb", "frames")
            region = ~_arr(p, "regions", "background").astype(bool)
            for name, x in (("preview", prev), ("enhanced", enh)):
                s = np.array([region_scores(x[t], oracle[t], region[t]) for t in range(len(x))])
                print(f"{name:<9} vs oracle in M+M_surr: PSNR {s[:, 0].mean():6.2f} dB  "
                      f"SSIM {s[:, 1].mean():.4f}")


if __name__ == "__main__":
    main()
