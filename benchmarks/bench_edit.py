"""One edited frame of a real clip: what a rerun recomputes, how long it takes next to the full
run, and how much the store grows (issue 16, chunk-level invalidation). Prints a table.

The clip is handpose3d cam1 (shared data), frames START..START+N (--start, --frames)
exported at 640x640 as a PNG folder and run with configs/video.yaml's placement and
calibration. Then an 8 x 8 patch of one PNG (away from the arm) is inverted and the flow runs
again.

    python benchmarks/bench_edit.py [--frames 120] [--start 230] [--edit 60] [--workers 2]
                                    [--rounds 3] [--set settle=false --exact] [--in-process]

--exact runs the edited clip once more, fresh, in another store and lists every array of
every stage that differs from the rerun's (with settle=false none should).

Each run is a whole `flow run` process, as a user runs it after editing a frame: its time
includes starting Python and importing what the stages that run need (MediaPipe, torch,
numba), which a rerun pays as much as a full run does. --in-process times executor.run in
this one process instead (the rerun then finds everything imported by the full run: the
numbers of the stops before 2026-12-21, which flattered the rerun by ~8 s).

--rounds N repeats the pair (a full run into a fresh store, then the edit and the rerun) N
times and prints each pair and the median of their ratios: on a shared machine the same full
run has taken 83 to 135 s within an hour. The per-stage table is the last round's.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))

import dag  # noqa: E402
import executor  # noqa: E402

CLIP = ROOT.parent / "shared" / "data" / "videos" / "handpose3d_cam1_test.mp4"
START = 230


def _inodes(path: Path) -> set[int]:
    return {os.lstat(os.path.join(r, f)).st_ino for r, _d, fs in os.walk(path) for f in fs}


def _new_bytes(path: Path, old: set[int]) -> int:
    """Bytes under path in files (each inode once) that were not in the store before."""
    seen, total = set(), 0
    for root, _dirs, files in os.walk(path):
        for f in files:
            st = os.lstat(os.path.join(root, f))
            if st.st_ino not in old and st.st_ino not in seen:
                seen.add(st.st_ino)
                total += st.st_size
    return total


def _du(path: Path) -> int:
    """Bytes on disk under path, each hard-linked file once (as `du` counts)."""
    seen, total = set(), 0
    for root, _dirs, files in os.walk(path):
        for f in files:
            st = os.lstat(os.path.join(root, f))
            if st.st_ino not in seen:
                seen.add(st.st_ino)
                total += st.st_size
    return total


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--start", type=int, default=START,
                    help=f"first frame of the clip to export (default {START}; the clip has 378, "
                         f"so 300 frames need --start 78 or less)")
    ap.add_argument("--edit", type=int, default=60, help="which frame gets the patch")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=1, help="full run + rerun pairs (median)")
    ap.add_argument("--in-process", action="store_true",
                    help="time executor.run in this process (warm imports for the rerun)")
    ap.add_argument("--set", dest="sets", action="append", default=[],
                    help="a config override for both runs, e.g. settle=false")
    ap.add_argument("--exact", action="store_true",
                    help="after the last rerun, run the edited clip fresh in another store "
                         "and compare every array of every stage (use with --set "
                         "settle=false: settled values differ from fresh ones within their "
                         "tolerances)")
    a = ap.parse_args()
    import cv2

    from stages.io import _video

    with tempfile.TemporaryDirectory(prefix="wfedit-") as tmp:
        tmp = Path(tmp)
        folder = tmp / "frames"
        folder.mkdir()
        info = _video.probe(CLIP, start=a.start, end=a.start + a.frames, max_side=640)
        for i, fr in enumerate(_video.iter_frames(info)):
            cv2.imwrite(str(folder / f"f{i:04d}.png"), cv2.cvtColor(fr, cv2.COLOR_RGB2BGR))
        cfg_path = ROOT / "configs" / "video.yaml"
        edited = folder / f"f{a.edit:04d}.png"
        original = edited.read_bytes()
        pairs = []
        for k in range(a.rounds):
            store = tmp / f"store{k}"
            sets = [f"store={store}", "decode.impl=file", f"decode.path={folder}",
                    "decode.start=0", "decode.end=null", "decode.max_side=null",
                    "camera.size=[720,720]", f"encode.output={tmp / 'v.mp4'}",
                    f"encode.contact_sheet={tmp / 'c.png'}",
                    f"encode.side_by_side={tmp / 's.mp4'}", f"metrics.output={tmp / 'm.json'}",
                    *a.sets]

            def run(sets=sets):
                p = dag.plan(dag.load_config(cfg_path, sets))
                t = time.perf_counter()
                if a.in_process:
                    r = executor.run(p, quiet=True, workers=a.workers)
                    return time.perf_counter() - t, r, p
                cmd = [sys.executable, "-m", "cli", "run", str(cfg_path), "--quiet",
                       "--workers", str(a.workers), *sum((["--set", s] for s in sets), [])]
                done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
                wall = time.perf_counter() - t
                if done.returncode != 0:
                    sys.exit(f"flow run failed ({done.returncode}):\n{done.stderr[-3000:]}")
                m = p.store.manifests()[-1]          # oldest first: the last is the run just made
                return wall, executor.RunResult(m, [], [], None), p

            edited.write_bytes(original)
            full, _, _ = run()
            size0 = _du(store)
            before = _inodes(store)
            img = cv2.imread(str(edited))
            img[8:16, 8:16] = 255 - img[8:16, 8:16]
            cv2.imwrite(str(edited), img)
            dry = subprocess.run([sys.executable, "-m", "cli", "run", str(cfg_path), "-n",
                                  *sum((["--set", s] for s in sets), [])], cwd=ROOT,
                                 capture_output=True, text=True).stdout
            edit, r, rerun = run()
            size1 = _du(store)
            grew = {name: _new_bytes(store / "artifacts" / name / st["key"], before)
                    for name, st in r.manifest["stages"].items()}
            pairs.append((full, edit))
            if a.exact and k == a.rounds - 1:
                differ = _compare(rerun, r, cfg_path, sets, tmp / "fresh", a.workers)
            shutil.rmtree(store)
    how = "in one process" if a.in_process else "each run a whole flow run process"
    print(f"handpose3d cam1, frames {a.start}..{a.start + a.frames - 1} ({a.frames} frames) at "
          f"640x640, frame {a.edit} edited (8x8 patch), workers={a.workers}, {how}"
          + "".join(f", {s}" for s in a.sets))
    for k, (f, e) in enumerate(pairs):
        print(f"round {k + 1}: full run {f:.1f} s; rerun after the edit {e:.1f} s "
              f"({e / f:.2f}x)")
    if len(pairs) > 1:
        print(f"median ratio {statistics.median(e / f for f, e in pairs):.2f}x "
              f"(full runs {min(f for f, _ in pairs):.0f}-{max(f for f, _ in pairs):.0f} s, "
              f"reruns {min(e for _, e in pairs):.1f}-{max(e for _, e in pairs):.1f} s)")
    print(f"store {size0 / 2**20:.0f} MiB -> {size1 / 2**20:.0f} MiB "
          f"(+{(size1 - size0) / max(size0, 1):.1%} of the first run's store)")
    print(f"{'stage':>16} {'status':>8} {'chunks run':>11} {'reused':>7} {'s':>7} "
          f"{'new MiB':>8}")
    for name, st in r.manifest["stages"].items():
        print(f"{name:>16} {st['status']:>8} {str(st.get('chunks_run', '')):>11} "
              f"{str(st.get('chunks_reused', '')):>7} {st['seconds']:7.2f} "
              f"{grew[name] / 2**20:8.2f}")
    if a.exact:
        print(f"\nfresh run of the edited clip against the rerun: "
              f"{len(differ)} array(s) differ" + "".join(f"\n  {d}" for d in differ))
    print("\nflow run -n before the rerun said:\n" + dry)


def _compare(p, r, cfg_path, sets, store: Path, workers: int) -> list[str]:
    """The stage.output names whose arrays differ between the rerun (its plan p, its result
    r) and a fresh run of the same config in `store` (NaN equal to NaN)."""
    import numpy as np

    q = dag.plan(dag.load_config(cfg_path, [*sets, f"store={store}"]))
    executor.run(q, quiet=True, workers=workers)
    differ = []
    for name, node in q.nodes.items():
        fresh = q.store.artifact(name, node.key).group("r")
        rerun = p.store.artifact(name, r.manifest["stages"][name]["key"]).group("r")
        for k in sorted(fresh.array_keys()):
            x, y = np.asarray(fresh[k][...]), np.asarray(rerun[k][...])
            if x.shape != y.shape or not np.array_equal(x, y, equal_nan=x.dtype.kind in "fc"):
                differ.append(f"{name}.{k}")
    return differ


if __name__ == "__main__":
    main()
