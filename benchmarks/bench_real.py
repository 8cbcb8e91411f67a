"""Real-footage benchmark, run by hand; prints a table for every annotated clip.

    python benchmarks/bench_real.py                       # every configs/clips/*.yaml
    python benchmarks/bench_real.py cotracker_pillow      # one clip
    python benchmarks/bench_real.py --set decode.max_side=null   # e.g. the source resolution

Each clip runs `flow run configs/clips/CLIP.yaml --until pose` (default settings: landmarks,
place: auto, klt, pose: joint) in the shared store, then is scored against its hand-made
annotations (tests/data/annotations/CLIP_test.json or CLIP.json): frames scored, recall of
visible frames, centre error (wrist widths) and axis error (degrees) medians, the fraction of
visible frames within 0.25 widths and 10 degrees, frames shown where the wrist is not
visible, frames drawn off the arm, the 95th percentile frame-to-frame tilt and scale change,
and the seconds per frame of landmarks + place + track + pose. It also writes
out/clips/CLIP_check.png: every 5th frame with the annotation (green: crease and forearm
axis), the bracelet's centre and axis (red; grey when hidden) and the landmark wrist (blue).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))

import dag  # noqa: E402
import executor  # noqa: E402


def _ann_path(cfg) -> Path | None:
    m = cfg.values.get("metrics") or {}
    p = m.get("annotations")
    return ROOT / p if p and (ROOT / p).exists() else None


def run_clip(path: Path, sets: list[str], workers: int) -> dict:
    from stages.evaluate.real import bracelet_image, score_run

    cfg = dag.load_config(str(path), sets)
    p = dag.plan(cfg, until="pose")
    t = time.perf_counter()
    res = executor.run(p, quiet=True, workers=workers)
    wall = time.perf_counter() - t
    st = p.store
    views = {n: executor.Inputs(st, n, p.nodes[n].key) for n in
             ("pose", "decode", "camera", "landmarks", "place")}
    T = views["camera"]["frames"].shape[0]
    secs = 0.0
    for n in ("landmarks", "place", "track", "pose"):
        info = st.artifact(n, p.nodes[n].key).done_info()
        secs += float(info.get("seconds", 0.0))
    ann = _ann_path(cfg)
    row = {"clip": path.stem, "frames": T, "ran": res.ran, "wall_s": wall,
           "ms_per_frame": 1000 * secs / T, "score": None}
    if ann is not None:
        row["score"] = score_run(str(ann), views["pose"], views["decode"], views["camera"],
                                 views["landmarks"])
    _sheet(path.stem, views, ann, bracelet_image)
    return row


def _sheet(name, v, ann_path, bracelet_image, every: int = 5, cols: int = 8):
    import cv2

    frames = v["camera"]["frames"]
    T, H, W = frames.shape[:3]
    K = v["camera"]["K"][:]
    poses = v["pose"]["poses"][:]
    shown = v["pose"]["shown"][:]
    c, a = bracelet_image(K, poses)
    lw = v["landmarks"]["wrist"][:]
    idx = list(v["decode"].attrs.get("indices") or range(T))
    src_w = (v["decode"].attrs.get("src_size") or [W, H])[0]
    s = W / float(src_w)
    ann = None
    if ann_path:
        from stages.evaluate import _annotations

        ann = _annotations.load(str(ann_path))
    tiles = []
    tw = 240
    k = tw / W
    for t in range(0, T, every):
        img = np.ascontiguousarray(frames[t])
        img = cv2.resize(img, (tw, int(round(H * k))), interpolation=cv2.INTER_AREA)

        def P(x):
            return (int(round((x[0] + 0.5) * k - 0.5)), int(round((x[1] + 0.5) * k - 0.5)))

        if ann is not None and idx[t] in ann.frames:
            f = ann.frames[idx[t]]
            if f.get("visible", True):
                w0 = (np.asarray(f["wrist"], float) + 0.5) * s - 0.5
                ax = [(np.asarray(q, float) + 0.5) * s - 0.5 for q in f["axis"]]
                cv2.line(img, P(ax[0]), P(ax[1]), (0, 255, 0), 1)
                cv2.circle(img, P(w0), 3, (0, 255, 0), 1)
            else:
                cv2.putText(img, "not visible", (4, 28), cv2.FONT_HERSHEY_SIMPLEX, 0.35,
                            (0, 255, 0), 1)
        if np.isfinite(lw[t]).all():
            cv2.circle(img, P(lw[t]), 2, (0, 128, 255), -1)
        if np.isfinite(c[t]).all() and np.isfinite(a[t]).all():
            col = (255, 0, 0) if shown[t] > 0 else (150, 150, 150)
            e = c[t] + 0.08 * W * a[t]
            cv2.line(img, P(c[t]), P(e), col, 1)
            cv2.circle(img, P(c[t]), 3, col, -1)
        cv2.putText(img, f"{t} {'shown' if shown[t] > 0 else 'HIDDEN'}", (4, 12),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 0), 1)
        tiles.append(img)
    while len(tiles) % cols:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.concatenate(tiles[i:i + cols], 1) for i in range(0, len(tiles), cols)]
    out = ROOT / "out" / "clips" / f"{name}_check.png"
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), cv2.cvtColor(np.concatenate(rows, 0), cv2.COLOR_RGB2BGR))


def _f(x, fmt="{:.2f}"):
    return "-" if x is None or (isinstance(x, float) and not np.isfinite(x)) else fmt.format(x)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("clips", nargs="*", help="clip config names (default: all)")
    ap.add_argument("--set", dest="sets", action="append", default=[])
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    paths = sorted((ROOT / "configs" / "clips").glob("*.yaml"))
    if args.clips:
        paths = [q for q in paths if q.stem in args.clips]
    rows = [run_clip(q, args.sets, args.workers) for q in paths]
    hdr = ["clip", "scored", "recall", "ctr med", "axis med", "ok", "shown!vis", "off arm",
           "tilt p95", "scale p95", "ms/frame"]
    print(" | ".join(f"{h:>10s}" for h in hdr))
    for r in rows:
        s = r["score"] or {}
        ch = s.get("changes") or {}
        vals = [r["clip"][:10], str(s.get("visible", "-")), _f(s.get("recall")),
                _f(s.get("center_err_median")), _f(s.get("axis_err_median"), "{:.1f}"),
                _f(s.get("ok_fraction")), str(s.get("shown_not_visible", "-")),
                str(s.get("off_arm", "-")), _f(ch.get("tilt_p95"), "{:.1f}"),
                _f(ch.get("scale_p95"), "{:.3f}"), _f(r["ms_per_frame"], "{:.0f}")]
        print(" | ".join(f"{v:>10s}" for v in vals))


if __name__ == "__main__":
    main()
