"""The enhancement path (decompose -> normals -> regions -> relight -> shadow -> srgb) on the
built-in demo at 640x480, in frames per second; also preview vs enhanced against the oracle.

Everything up to the preview is computed first in a separate run, so the table times only
the enhancement stages. Prints seconds per stage and the path's frames per second.

    python benchmarks/bench_enhance.py [--frames 48] [--workers N] [--oracle]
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


def _arr(p, stage, name):
    return np.asarray(p.store.artifact(stage, p.nodes[stage].key).group()[name][...])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=48)
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--oracle", action="store_true", help="also PSNR/SSIM against the oracle")
    a = ap.parse_args()
    cfg = dag.load_config(None, [f"scene.frames={a.frames}"])
    with tempfile.TemporaryDirectory() as tmp:
        executor.run(dag.plan(cfg, until="preview", store=tmp), quiet=True, workers=a.workers)
        t0 = time.perf_counter()
        p = dag.plan(cfg, until="enhance", store=tmp)
        res = executor.run(p, quiet=True, workers=a.workers)
        wall = time.perf_counter() - t0
        st = res.manifest["stages"]
        print(f"demo enhancement path, {a.frames} frames at 640x480, workers={a.workers}")
        print(f"{'stage':<10} {'status':<8} {'s':>7} {'ms/frame':>9}")
        for name in res.manifest["order"]:
            r = st[name]
            if r["status"] != "cached":
                print(f"{name:<10} {r['status']:<8} {r['seconds']:7.2f} "
                      f"{1000 * r['seconds'] / a.frames:9.1f}")
        print(f"decompose -> srgb: {a.frames / wall:.1f} frames/s")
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
