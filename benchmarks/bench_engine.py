"""Engine benchmarks, run by hand; prints a table.

    python benchmarks/bench_engine.py            # all
    python benchmarks/bench_engine.py --quick    # smaller sizes

1. no-op rerun of a 300-frame 640x480 config (the demo scene -> decode -> encode), seconds, as
   a whole `flow run` process and as the in-process plan + check;
2. store write throughput of the engine vs plain zarr writes of the same arrays (same chunks,
   same codec), MB/s and ratio, measured side by side in one run;
3. demo scene render fps (the library directly, and through the engine with 2 workers).
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path


HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

import dag  # noqa: E402
import executor  # noqa: E402


def _time(fn, repeat=3):
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def bench_noop(tmp: Path, frames: int) -> list[tuple[str, str]]:
    cfg_path = tmp / "noop.yaml"
    cfg_path.write_text(f"""
store: {tmp / 'store'}
scene: {{frames: {frames}, width: 640, height: 480, supersample: 1}}
decode: {{impl: scene}}
splat: {{impl: builtin, n: 2000}}
encode: {{input: decode, output: {tmp / 'out.mp4'}, contact_sheet: {tmp / 'sheet.png'}}}
""")
    t = time.perf_counter()
    subprocess.run([sys.executable, "-m", "cli", "run", str(cfg_path), "--until", "encode", "-q"], check=True,
                   cwd=HERE.parent)
    first = time.perf_counter() - t
    proc = _time(lambda: subprocess.run([sys.executable, "-m", "cli", "run", str(cfg_path), "--until", "encode", "-q"],
                                        check=True, cwd=HERE.parent))
    code = ("import sys,time; t=time.perf_counter(); import dag, executor; "
            f"c=dag.load_config({str(cfg_path)!r}); p=dag.plan(c, until='encode'); "
            "r=executor.run(p, quiet=True); assert not r.ran, r.ran; "
            "print(time.perf_counter()-t, 'torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True,
                         text=True, cwd=HERE.parent).stdout.split()
    return [(f"first run, {frames} frames 640x480 (scene+decode+encode+splat)", f"{first:.1f} s"),
            ("no-op rerun, whole `flow run` process", f"{proc:.2f} s"),
            ("no-op rerun, import + plan + check (in process)", f"{float(out[0]):.3f} s"),
            ("torch imported by a no-op run", out[1])]


def bench_store(tmp: Path, frames: int) -> list[tuple[str, str]]:
    import zarr
    import zarr.codecs

    from bench_stages import frames_for

    data = frames_for(frames, 480, 640)
    mb = data.nbytes / 1e6
    chunk = 8

    def new_array(name):
        """The same array layout and codec the engine's store uses."""
        d = tmp / name
        shutil.rmtree(d, ignore_errors=True)
        g = zarr.open_group(d, mode="w", zarr_format=3)
        return g.create_array("frames", shape=data.shape, dtype="uint8",
                              chunks=(chunk,) + data.shape[1:],
                              compressors=zarr.codecs.ZstdCodec(level=1), fill_value=0)

    def plain():
        a = new_array("plain.zarr")
        for t0 in range(0, frames, chunk):
            a[t0:t0 + chunk] = data[t0:t0 + chunk]

    def engine(workers):
        def go():
            s = tmp / f"estore{workers}"
            shutil.rmtree(s, ignore_errors=True)
            c = dag.load_config(values={"modules": ["bench_stages"], "store": str(s),
                                        "chunk": chunk, "b_frames": {"frames": frames}})
            executor.run(dag.plan(c, until="b_frames"), workers=workers, quiet=True)
        return go

    def plain_threads():
        from concurrent.futures import ThreadPoolExecutor

        a = new_array("plain2.zarr")
        with ThreadPoolExecutor(2) as ex:
            list(ex.map(lambda t0: a.__setitem__(slice(t0, t0 + chunk), data[t0:t0 + chunk]),
                        range(0, frames, chunk)))

    engine(1)()  # warm imports
    tp, te1, tp2, te2 = _time(plain), _time(engine(1)), _time(plain_threads), _time(engine(2))
    return [(f"plain zarr writes, 1 thread ({mb:.0f} MB u8)", f"{mb / tp:.0f} MB/s"),
            ("engine per-frame stage, 1 worker", f"{mb / te1:.0f} MB/s  (ratio {tp / te1:.2f})"),
            ("plain zarr writes, 2 threads", f"{mb / tp2:.0f} MB/s"),
            ("engine per-frame stage, 2 workers", f"{mb / te2:.0f} MB/s  (ratio {tp2 / te2:.2f})")]


def bench_scene(tmp: Path, frames: int) -> list[tuple[str, str]]:
    from stages.demo import _scene

    rows = []
    for ss in (1, 2):
        p = _scene.SceneParams(frames=frames, supersample=ss)
        _scene.render(p, 0, 1)
        t = time.perf_counter()
        _scene.render(p, 0, frames)
        rows.append((f"scene library render 640x480, supersample {ss} (2 frame threads)",
                     f"{frames / (time.perf_counter() - t):.2f} fps"))
    s = tmp / "scstore"
    c = dag.load_config(values={"store": str(s), "scene": {"frames": frames}})
    t = time.perf_counter()
    executor.run(dag.plan(c, until="scene"), workers=2, quiet=True)
    rows.append(("scene stage via the engine (2 workers, + zarr writes of 9 outputs)",
                 f"{frames / (time.perf_counter() - t):.2f} fps"))
    return rows


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="wfbench-"))
    try:
        rows = []
        rows += bench_noop(tmp, 60 if a.quick else 300)
        rows += bench_store(tmp, 96 if a.quick else 300)
        rows += bench_scene(tmp, 8 if a.quick else 32)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    w = max(len(r[0]) for r in rows)
    print(f"{'benchmark'.ljust(w)}  result")
    print(f"{'-' * w}  ------")
    for k, v in rows:
        print(f"{k.ljust(w)}  {v}")
    print(f"\n(machine: {os.cpu_count()} CPUs; python {sys.version.split()[0]})")


if __name__ == "__main__":
    main()
