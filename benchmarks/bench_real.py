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


def two_view(sets: list[str]) -> dict | None:
    """The handpose3d cam0 and cam1 poses of the same frames, mapped through the calibration
    (R_01 = R_1 R_0^T from rot_trans_c0/c1.dat): the angle between the bracelet axes, and the
    whole rotation once the constant roll offset about the axis (each view places its own
    roll) is removed; and per view, its 3D axis against the axis triangulated from both views'
    image axes, with that axis's tilt out of the image plane and the view's own (as
    place.pitch_deg: hand end toward the camera positive); frames shown in both views."""
    cal = ROOT.parent / "shared" / "data" / "calibration"

    def rt(path):
        rows = [ln.split() for ln in path.read_text().splitlines()]
        nums = [[float(x) for x in r] for r in rows if r and not r[0].endswith(":")
                and not r[0].startswith("#")]
        return np.array(nums[:3])

    if not (cal / "rot_trans_c1.dat").exists():
        return None
    R01 = rt(cal / "rot_trans_c1.dat") @ rt(cal / "rot_trans_c0.dat").T
    poses, shown, Ks = [], [], []
    for cam in ("cam0", "cam1"):
        cfg = dag.load_config(str(ROOT / "configs" / "clips" / f"handpose3d_{cam}.yaml"), sets)
        p = dag.plan(cfg, until="pose")
        v = executor.Inputs(p.store, "pose", p.nodes["pose"].key)
        if not p.store.artifact("pose", p.nodes["pose"].key).is_done():
            return None
        poses.append(np.asarray(v["poses"][:]))
        shown.append(np.asarray(v["shown"][:]) > 0)
        Ks.append(np.asarray(executor.Inputs(p.store, "camera", p.nodes["camera"].key)["K"][:]))
    n = min(len(poses[0]), len(poses[1]))
    both = shown[0][:n] & shown[1][:n]
    if not both.any():
        return {"frames": 0}
    A = np.einsum("ij,tjk->tik", R01, poses[0][:n, :3, :3])[both]
    B = poses[1][:n, :3, :3][both]
    ax = np.degrees(np.arccos(np.clip(np.sum(A[:, :, 2] * B[:, :, 2], 1), -1, 1)))
    D = np.einsum("tji,tjk->tik", A, B)                 # A^T B: a roll about z if they agree
    phi = float(np.median(np.arctan2(D[:, 1, 0], D[:, 0, 0])))
    c, s_ = np.cos(phi), np.sin(phi)
    Rz = np.array([[c, -s_, 0], [s_, c, 0], [0, 0, 1]])
    E = np.einsum("ji,tjk->tik", Rz, D)
    full = np.degrees(np.arccos(np.clip((np.trace(E, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    # which view is wrong: the forearm's 3D direction triangulated from the two image axes
    # (each view's axis and the ray through its centre span a plane; the planes meet in it),
    # against each view's own 3D axis (the image axes are accurate; the tilt out of the image
    # plane is what one view alone hardly sees)
    from stages.evaluate.real import bracelet_image
    from stages.geometry._joint import pitch_deg

    planes = []
    for K, P in zip(Ks, poses):
        c, a = bracelet_image(K, P[:n])                 # image centre and axis direction
        r = [np.einsum("ij,tj->ti", np.linalg.inv(K), np.c_[q, np.ones(n)]) for q in (c, c + a)]
        nrm = np.cross(r[0], r[1])
        planes.append(nrm / np.linalg.norm(nrm, axis=1, keepdims=True))
    a1 = np.cross(planes[0] @ R01.T, planes[1])
    a1 /= np.linalg.norm(a1, axis=1, keepdims=True)
    a1 *= np.sign(np.sum(a1 * poses[1][:n, :3, 2], axis=1))[:, None]
    a0 = a1 @ R01
    out = {"frames": int(both.sum()), "axis_median_deg": float(np.median(ax)),
           "axis_p95_deg": float(np.percentile(ax, 95)), "rotation_median_deg":
           float(np.median(full)), "roll_offset_deg": float(np.degrees(phi))}
    for k, (a, P) in enumerate(zip((a0, a1), poses)):
        err = np.degrees(np.arccos(np.clip(np.sum(a * P[:n, :3, 2], axis=1), -1, 1)))
        out[f"cam{k}_vs_triangulated_deg"] = float(np.median(err[both]))
        # tilt out of the image plane, hand end toward the camera positive (place.pitch_deg)
        out[f"cam{k}_pitch_true_deg"] = float(np.median(pitch_deg(a, P[:n, :3, 3])[both]))
        out[f"cam{k}_pitch_ours_deg"] = float(np.median(
            pitch_deg(P[:n, :3, 2], P[:n, :3, 3])[both]))
    return out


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
    if not args.clips or {"handpose3d_cam0", "handpose3d_cam1"} <= set(args.clips):
        tv = two_view(args.sets)
        if tv:
            print("two-view (handpose3d cam0 vs cam1 through rot_trans_c1.dat): "
                  + ", ".join(f"{k} {_f(v) if isinstance(v, float) else v}"
                              for k, v in tv.items()))


if __name__ == "__main__":
    main()
