"""What the enhancement and smoothing do on the real clips, run by hand: a table and a sheet.

    python benchmarks/bench_look.py                  # every configs/clips/*.yaml
    python benchmarks/bench_look.py cotracker_pillow # one clip
    python benchmarks/bench_look.py --set shadow.contact_max=0.3

Each clip runs `flow run configs/clips/CLIP.yaml` (the whole pipeline) in the shared store, then
prints its metrics: warping error in M of preview / enhanced / final and the final's ratio to
the other two, ghost pixels (what smoothing changed by more than 40 levels outside the grown
bracelet mask: frames with any, most in a frame), and the contact shadow on the skin ring next
to the bracelet (median ratio to the preview, enhanced and final; pixels darkened by 10 % or
more per frame). It also writes out/clips/CLIP_look.png: for up to 8 frames where the bracelet
is drawn, a crop around it of preview | enhanced | final | enhanced / preview (grey = 1,
darker = shadow, white = the relit bracelet).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))

import dag  # noqa: E402
import executor  # noqa: E402


def _crop_rows(v, frames: list[int]) -> np.ndarray | None:
    import cv2

    rows = []
    for i in frames:
        M = np.asarray(v["regions"]["bracelet"][i], np.float32)
        ys, xs = np.nonzero(M > 0.01)
        if not len(xs):
            continue
        H, W = M.shape
        cy, cx = int(ys.mean()), int(xs.mean())
        h = max(24, int(1.2 * max(np.ptp(ys), np.ptp(xs))))
        sl = (slice(max(0, cy - h), min(H, cy + h)), slice(max(0, cx - h), min(W, cx + h)))
        ims = [np.asarray(v[n]["frames"][i])[sl] for n in ("preview", "srgb", "blend")]
        lin = [(a.astype(np.float32) / 255) ** 2.2 for a in ims[:2]]
        r = (lin[1].mean(2) + 1e-3) / (lin[0].mean(2) + 1e-3)
        gray = np.clip(255 * (0.5 + 2.5 * (r - 1)), 0, 255).astype(np.uint8)
        row = np.concatenate(ims + [np.repeat(gray[..., None], 3, 2)], 1)
        s = 200 / row.shape[0]
        row = cv2.resize(row, None, fx=s, fy=s, interpolation=cv2.INTER_NEAREST)
        cv2.putText(row, f"{i}", (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 0), 1)
        rows.append(row)
    if not rows:
        return None
    w = max(r.shape[1] for r in rows)
    return np.concatenate([np.pad(r, ((0, 2), (0, w - r.shape[1]), (0, 0))) for r in rows])


def run_clip(path: Path, sets: list[str], workers: int) -> dict:
    import cv2

    cfg = dag.load_config(str(path), sets)
    p = dag.plan(cfg)
    executor.run(p, quiet=True, workers=workers)
    v = {n: executor.Inputs(p.store, n, p.nodes[n].key)
         for n in ("preview", "srgb", "blend", "regions", "metrics", "pose")}
    m = v["metrics"].attrs["summary"]
    shown = np.flatnonzero(np.asarray(v["pose"]["shown"][:]) > 0)
    picks = [int(shown[k]) for k in np.linspace(0, len(shown) - 1, min(8, len(shown))).astype(int)
             ] if len(shown) else []
    sheet = _crop_rows(v, picks)
    out = ROOT / "out" / "clips" / f"{path.stem}_look.png"
    if sheet is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(out), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
    return {"clip": path.stem, "m": m, "sheet": out if sheet is not None else None}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("clips", nargs="*", help="names in configs/clips (default: all)")
    ap.add_argument("--set", action="append", default=[], dest="sets", metavar="KEY=VALUE")
    ap.add_argument("--workers", type=int, default=1)
    a = ap.parse_args()
    names = a.clips or sorted(p.stem for p in (ROOT / "configs" / "clips").glob("*.yaml"))
    rows = [run_clip(ROOT / "configs" / "clips" / f"{n}.yaml", a.sets, a.workers) for n in names]
    print(f"{'clip':<20} {'warp prev':>9} {'enh':>7} {'final':>7} {'f/enh':>6} {'f/prev':>6} "
          f"{'ghost fr':>8} {'max':>5} {'ring fr':>7} {'ring enh':>8} {'final':>6} {'dark px':>7}")
    for r in rows:
        m = r["m"]
        w, g, s = m["warping_error_in_M"], m["ghost_pixels"], m["shadow_ring"]

        def f(x, fmt):
            return format(x, fmt) if x is not None else "-"

        print(f"{r['clip']:<20} {f(w['preview'], '9.4f')} {f(w['enhanced'], '7.4f')} "
              f"{f(w['final'], '7.4f')} {f(w['final'] / w['enhanced'], '6.3f')} "
              f"{f(w['final'] / w['preview'], '6.3f')} {g['frames_with_any']:>8} {g['max']:>5} "
              f"{s['frames']:>7} {f(s['median_ratio_enhanced'], '8.3f')} "
              f"{f(s['median_ratio_final'], '6.3f')} "
              f"{f(s['darkened_px_per_frame_enhanced'], '7.0f')}")
    for r in rows:
        if r["sheet"] is not None:
            print(f"sheet: {r['sheet'].relative_to(ROOT)}")


if __name__ == "__main__":
    main()
