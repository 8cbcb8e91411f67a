"""Renderer speed: ms per frame of stages/splat/raster/__init__.py on a procedural gold bangle.

    python benchmarks/bench_render.py            # 640x480 and 1280x720, 20k / 50k / 200k
    python benchmarks/bench_render.py --quick    # 640x480, 20k and 50k, fewer repeats
    python benchmarks/bench_render.py --sizes 640x480 --n 50000 --torch-tile 4 --no-ref

The bangle (axis +z, 7.4 cm wide) sits 0.45 m in front of the camera, tilted 60 degrees about
the camera x axis; fx gives a 60 degree horizontal field of view at each size, principal point
at the image centre ((W-1)/2, (H-1)/2). Only the screen box is rendered (box="auto").

Columns: numba forward; torch forward (no_grad); torch forward + backward (grad w.r.t. sh of
sum(color * random weights)); then the dense float64 reference (O(N * pixels)) on a subset it
can do in a few seconds: a 64x48 crop on the bangle's left rim and the Gaussians whose extent
touches it (at most --ref-n of them), with the numba path timed on that same subset (explicit
box = the crop) and the ratio ref / numba. Times are medians after one warm-up run.
"""

from __future__ import annotations

import argparse
import math
import resource
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from stages.splat import raster as R  # noqa: E402
from stages.splat._bracelets import procedural_bracelet  # noqa: E402

FIELDS = ("means", "log_scales", "quats", "opacity_logit", "sh")


def camera(w: int, h: int, tilt_deg: float = 60.0, dist: float = 0.45):
    fx = 0.5 * w / math.tan(math.radians(30.0))
    K = np.array([[fx, 0.0, (w - 1) / 2], [0.0, fx, (h - 1) / 2], [0.0, 0.0, 1.0]])
    a = math.radians(tilt_deg)
    V = np.eye(4)
    V[:3, :3] = [[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]]
    V[2, 3] = dist
    return V, K


def median_ms(fn, repeats: int) -> float:
    fn()  # warm-up (JIT, allocator)
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return 1e3 * float(np.median(ts))


def torch_tensors(g, requires_grad_sh=False):
    import torch

    ts = [torch.from_numpy(getattr(g, k)) for k in FIELDS]
    if requires_grad_sh:
        ts[4] = ts[4].clone().requires_grad_(True)
    return ts


def bench_row(g, w, h, args, backends):
    import torch

    V, K = camera(w, h)
    cam = dict(viewmat=V, K=K, width=w, height=h)
    row = {"box": R.render(g, backend=backends[0], **cam).box}
    if "numba" in backends:
        row["numba"] = median_ms(lambda: R.render(g, backend="numba", **cam), args.repeats)
    ts = torch_tensors(g)

    def fwd():
        with torch.no_grad():
            R.render_torch(*ts, tile=args.torch_tile, **cam)

    row["torch"] = median_ms(fwd, max(3, args.repeats // 2))
    tg = torch_tensors(g, requires_grad_sh=True)
    x0, y0, x1, y1 = row["box"]
    wimg = np.random.default_rng(0).uniform(0, 1, (y1 - y0, x1 - x0, 3))
    wimg = torch.from_numpy(wimg.astype(np.float32))

    def fwd_bwd():
        tg[4].grad = None
        fr = R.render_torch(*tg, tile=args.torch_tile, **cam)
        (fr.color * wimg).sum().backward()

    row["torch_fb"] = median_ms(fwd_bwd, max(3, args.repeats // 2))
    return row


def bench_reference(g, w, h, args, box, backends):
    """Dense reference vs the fast path on the same crop and Gaussian subset."""
    import torch

    from stages.splat.raster.reference import render_reference

    V, K = camera(w, h)
    cam = dict(viewmat=V, K=K, width=w, height=h)
    x0, y0, x1, y1 = box
    cy = (y0 + y1) // 2
    crop = (x0, max(cy - 24, 0), min(x0 + 64, w), min(cy + 24, h))
    # Gaussians whose opacity-aware pixel extent touches the crop
    bb = R._project_numba(*(getattr(g, k) for k in FIELDS), R._camera(V, K, w, h)).bbox \
        if "numba" in backends else None
    if bb is None:
        with torch.no_grad():
            bb = R._project_torch(*torch_tensors(g), R._camera(V, K, w, h))[1]
    hit = np.flatnonzero((bb[:, 0] <= bb[:, 1]) & (bb[:, 0] < crop[2]) & (bb[:, 1] >= crop[0])
                         & (bb[:, 2] < crop[3]) & (bb[:, 3] >= crop[1]))
    if len(hit) > args.ref_n:
        hit = np.sort(np.random.default_rng(0).choice(hit, args.ref_n, replace=False))
    sub = g.take(hit)
    t = time.perf_counter()
    ref = render_reference(*(getattr(sub, k) for k in FIELDS), box=crop, **cam)
    ref_ms = 1e3 * (time.perf_counter() - t)
    be = backends[0]
    fast_ms = median_ms(lambda: R.render(sub, box=crop, backend=be, **cam), args.repeats)
    fr = R.render(sub, box=crop, backend=be, **cam)
    err = max(float(np.abs(getattr(fr, k) - ref[k].numpy()).max())
              for k in ("color", "alpha", "depth", "normal"))
    return {"crop": f"{crop[2] - crop[0]}x{crop[3] - crop[1]}", "n": len(hit), "ref": ref_ms,
            "fast": fast_ms, "be": be, "err": err}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="640x480, 20k and 50k, fewer repeats")
    ap.add_argument("--sizes", nargs="+", help="WxH, e.g. 640x480 1280x720")
    ap.add_argument("--n", nargs="+", type=int, help="Gaussian counts")
    ap.add_argument("--repeats", type=int, help="timed runs per cell (median)")
    ap.add_argument("--torch-tile", type=int, default=16, help="tile size of the torch path")
    ap.add_argument("--ref-n", type=int, default=3000, help="max Gaussians for the reference")
    ap.add_argument("--no-ref", action="store_true", help="skip the dense reference")
    args = ap.parse_args(argv)
    sizes = args.sizes or (["640x480"] if args.quick else ["640x480", "1280x720"])
    counts = args.n or ([20000, 50000] if args.quick else [20000, 50000, 200000])
    args.repeats = args.repeats or (3 if args.quick else 7)
    ok, why = R.numba_status()
    backends = ["numba", "torch"] if ok else ["torch"]
    import torch

    print(f"# torch {torch.__version__}, {torch.get_num_threads()} threads; numba: "
          f"{'yes' if ok else why}; torch tile {args.torch_tile}; medians of {args.repeats} "
          f"(torch: {max(3, args.repeats // 2)})", flush=True)
    head = (f"{'size':>9} {'N':>7} {'box':>9} {'numba ms':>9} {'torch ms':>9} {'t f+b ms':>9} | "
            f"{'ref subset':>16} {'ref ms':>8} {'fast ms':>8} {'ref/fast':>9} {'max err':>8}")
    print(head)
    print("-" * len(head))
    for n in counts:
        t = time.perf_counter()
        g = procedural_bracelet("gold_bangle", n=n)
        print(f"# built {n} Gaussians in {time.perf_counter() - t:.1f} s", file=sys.stderr,
              flush=True)
        for size in sizes:
            w, h = (int(v) for v in size.lower().split("x"))
            row = bench_row(g, w, h, args, backends)
            x0, y0, x1, y1 = row["box"]
            nb = row.get("numba", float("nan"))
            line = (f"{size:>9} {n:>7} {f'{x1 - x0}x{y1 - y0}':>9} {nb:>9.1f} "
                    f"{row['torch']:>9.1f} {row['torch_fb']:>9.1f} |")
            if not args.no_ref:
                r = bench_reference(g, w, h, args, row["box"], backends)
                line += (f" {r['crop'] + ' ' + str(r['n']) + ' G':>16} {r['ref']:>8.0f} "
                         f"{r['fast']:>8.2f} {r['ref'] / r['fast']:>8.0f}x {r['err']:>8.1e}")
            print(line, flush=True)
    print(f"# peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6:.2f} GB; "
          f"'fast' = {backends[0]} on the reference's subset", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
