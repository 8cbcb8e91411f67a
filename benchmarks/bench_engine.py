"""Engine benchmarks (issue 16), run by hand; prints one table per section.

    python benchmarks/bench_engine.py                  # all sections (~9 min on 2 cores)
    python benchmarks/bench_engine.py --quick          # smaller sizes, fewer rounds (~3 min)
    python benchmarks/bench_engine.py --only noop      # one section: noop | edit | write | render

noop    CPU time (user+sys of the whole process tree, from getrusage(RUSAGE_CHILDREN)) of a
        cached, nothing-to-do `flow run` of configs/demo.yaml and of a 3-stage config
        (scene -> decode -> encode, 300 frames), and of `flow status`, next to DVC's
        `dvc repro` / `dvc status` and Snakemake's `snakemake -n` / `snakemake --cores 1` on
        a 10-stage chain of `python -c` stages over 300 small .npy frames (each stage reads the
        previous stage's folder and writes its own). Each round runs every command once, in a
        rotated order; a row gives the medians over the rounds and the median of the per-round
        ratios flow/peer. A run that did not report "nothing to do" is left out and counted.
edit    DVC on the same chain: `dvc repro` after one of the 300 input files changed, next to
        `dvc repro --force` (the full run). Snakemake's rerun is shown as well (it compares
        folder mtimes, which an in-place edit of a file inside the folder does not change).
write   Store write throughput: Artifact.prepare / write_chunk / finalize vs plain zarr writes
        of the same array, with the chunks and codecs that store.artifact.create_array gives
        (read off an array it made, not written down here), for a u8 video and an f16 map.
render  Demo scene render fps: the library directly and through the engine (2 workers).

The peers are taken from --peers (default /work/peers/bin), else from PATH; a missing one
gives "not installed" rows. Subprocesses get PYTHONPATH=<this checkout>, so a copy of the
tree (`git archive HEAD | tar -x -C DIR`) measures that copy, not the installed package.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(ROOT))

DEMO = ROOT / "configs" / "demo.yaml"
PEERS = Path("/work/peers/bin")
N_STAGES = 10          # the peers' chain
NOTHING_TO_DO = {      # what each tool prints when it did nothing
    "flow": re.compile(r"ran 0 stage"),
    "dvc": re.compile(r"up to date"),
    "snakemake": re.compile(r"Nothing to be done"),
}


# -- helpers ----------------------------------------------------------------------------------
def print_table(title: str, header: list[str], rows: list[list[str]], left: int = 1) -> None:
    """A plain-text table: the first `left` columns left-aligned, the others right-aligned."""
    cols = [header] + rows
    w = [max(len(str(r[i])) for r in cols) for i in range(len(header))]

    def line(r):
        return "  ".join(str(c).ljust(w[i]) if i < left else str(c).rjust(w[i])
                         for i, c in enumerate(r))

    print(f"\n## {title}\n")
    print(line(header))
    print("  ".join("-" * n for n in w))
    for r in rows:
        print(line(r))
    sys.stdout.flush()


def _env() -> dict:
    env = dict(os.environ, PYTHONPATH=str(ROOT), DVC_NO_ANALYTICS="1")
    env.pop("FLOW_STORE", None)
    return env


@dataclass
class Sample:
    cpu: float      # s, user + sys of the process and its children
    wall: float     # s
    out: str        # stdout + stderr
    rc: int


def measure(cmd: list[str], cwd: Path) -> Sample:
    """Run cmd to completion; its CPU time is the RUSAGE_CHILDREN delta around it (we run one
    child at a time)."""
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    p = subprocess.run(cmd, cwd=cwd, env=_env(), stdout=subprocess.PIPE,
                       stderr=subprocess.STDOUT, text=True)
    wall = time.perf_counter() - t
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
    return Sample(cpu, wall, p.stdout, p.returncode)


def _check(cmd: list[str], cwd: Path) -> Sample:
    s = measure(cmd, cwd)
    if s.rc:
        raise RuntimeError(f"{' '.join(cmd)} exited {s.rc}:\n{s.out[-3000:]}")
    return s


def _peer(peers: Path, name: str) -> str | None:
    p = peers / name
    return str(p) if p.is_file() and os.access(p, os.X_OK) else shutil.which(name)


def _med(xs) -> float:
    return statistics.median(xs) if xs else float("nan")


# -- the peers' 10-stage chain ----------------------------------------------------------------
# One stage: every .npy of folder argv[1] + 1, saved under the same name in folder argv[2].
_STEP = ('import sys, pathlib as P, numpy as np; a, b = map(P.Path, sys.argv[1:3]); '
         'b.mkdir(exist_ok=True); '
         '[np.save(b / f.name, np.load(f) + 1) for f in sorted(a.glob("*.npy"))]')


def _step_cmd(i: int) -> str:
    return f"{sys.executable} -c '{_STEP}' data/s{i - 1:02d} data/s{i:02d}"


def _frames_folder(d: Path, n: int) -> None:
    import numpy as np

    d.mkdir(parents=True)
    rng = np.random.default_rng(0)
    for i in range(n):       # 48 x 64 x 3 u8 (9 KB): a small frame
        np.save(d / f"f{i:04d}.npy", rng.integers(0, 255, (48, 64, 3), dtype=np.uint8))


def make_dvc(d: Path, dvc: str, frames: int) -> Sample:
    """A git-less DVC repo with the chain; runs it once (returns that run)."""
    d.mkdir(parents=True)
    _check([dvc, "init", "--no-scm", "-q"], d)
    for k, v in (("core.analytics", "false"), ("core.check_update", "false")):
        subprocess.run([dvc, "config", k, v], cwd=d, env=_env(), capture_output=True)
    _frames_folder(d / "data" / "s00", frames)
    stages = {f"s{i:02d}": {"cmd": _step_cmd(i), "deps": [f"data/s{i - 1:02d}"],
                            "outs": [f"data/s{i:02d}"]} for i in range(1, N_STAGES + 1)}
    (d / "dvc.yaml").write_text(json.dumps({"stages": stages}, indent=1))   # JSON is YAML
    return _check([dvc, "repro", "-q"], d)


def make_snakemake(d: Path, smk: str, frames: int) -> Sample:
    """The same chain as a Snakefile (directory outputs); runs it once."""
    _frames_folder(d / "data" / "s00", frames)
    rules = [f'rule all:\n    input: "data/s{N_STAGES:02d}"\n']
    for i in range(1, N_STAGES + 1):
        rules.append(f'rule s{i:02d}:\n    input: "data/s{i - 1:02d}"\n'
                     f'    output: directory("data/s{i:02d}")\n'
                     f'    shell: {_step_cmd(i)!r}\n')
    (d / "Snakefile").write_text("\n".join(rules))
    return _check([smk, "--cores", "1", "--quiet"], d)


# -- noop -------------------------------------------------------------------------------------
@dataclass
class Cmd:
    name: str
    tool: str                     # key of NOTHING_TO_DO
    argv: list[str] | None        # None: not installed
    cwd: Path
    samples: list[Sample | None] = field(default_factory=list)   # None: not a no-op
    bad: int = 0


def _nothing_to_do(c: Cmd, out: str) -> bool:
    """The run reported that it did nothing (flow status: every stage is done)."""
    if c.name.startswith("flow status"):
        states = [ln.split()[3] for ln in out.splitlines()[2:] if len(ln.split()) > 3]
        return bool(states) and all(st == "done" for st in states)
    return not c.tool or bool(NOTHING_TO_DO[c.tool].search(out))


def _flow(verb: str, store: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "cli", verb, str(DEMO), "--store", str(store), *extra]


def bench_noop(tmp: Path, a) -> None:
    work = tmp / "work"          # cwd of the flow runs: encode's outputs go under work/out
    work.mkdir()
    frames3 = 16 if a.quick else 300
    demo_frames = ["--set", f"scene.frames={a.demo_frames}"] if a.demo_frames else []
    three = ["--until", "encode", "--set", f"scene.frames={frames3}", "--set",
             "scene.supersample=1", "--set", "encode.input=decode", "--set", "encode.sides=[]"]
    s_demo, s_three = tmp / "flow-demo", tmp / "flow-3"
    notes = []

    t = time.perf_counter()
    first = _check(_flow("run", s_demo, "-q", *demo_frames), work)
    notes.append(f"flow demo first run (fills the store): {first.wall:.0f} s wall, "
                 f"{first.cpu:.0f} s CPU")
    first3 = _check(_flow("run", s_three, "-q", *three), work)
    notes.append(f"flow 3-stage first run ({frames3} frames): {first3.wall:.0f} s wall")
    n_stages = sum(1 for ln in _check(_flow("status", s_demo, *demo_frames), work).out
                   .splitlines()[2:] if ln.strip())

    dvc, smk = _peer(a.peers, "dvc"), _peer(a.peers, "snakemake")
    if dvc:
        s = make_dvc(tmp / "dvc", dvc, a.chain_frames)
        notes.append(f"dvc chain first run: {s.wall:.0f} s wall")
    if smk:
        s = make_snakemake(tmp / "smk", smk, a.chain_frames)
        notes.append(f"snakemake chain first run: {s.wall:.0f} s wall")
    notes.append(f"setup {time.perf_counter() - t:.0f} s")

    cmds = [Cmd("flow run demo", "flow", _flow("run", s_demo, *demo_frames), work),
            Cmd("flow status demo", "flow", _flow("status", s_demo, *demo_frames), work),
            Cmd("flow run 3-stage", "flow", _flow("run", s_three, *three), work),
            Cmd("dvc repro", "dvc", [dvc, "repro"] if dvc else None, tmp / "dvc"),
            Cmd("dvc status", "dvc", [dvc, "status"] if dvc else None, tmp / "dvc"),
            Cmd("snakemake -n", "snakemake", [smk, "-n"] if smk else None, tmp / "smk"),
            Cmd("snakemake --cores 1", "snakemake", [smk, "--cores", "1"] if smk else None,
                tmp / "smk"),
            Cmd("python -c pass", "", [sys.executable, "-c", "pass"], work)]
    live = [c for c in cmds if c.argv]
    for c in live:           # warm the page cache; not counted
        measure(c.argv, c.cwd)
    for r in range(a.pairs):
        k = r % len(live)
        for c in live[k:] + live[:k]:
            s = measure(c.argv, c.cwd)
            ok = s.rc == 0 and _nothing_to_do(c, s.out)
            c.samples.append(s if ok else None)
            c.bad += not ok
            if not ok and a.verbose:
                print(f"[{c.name} round {r}: not a no-op]\n{s.out[-1500:]}", file=sys.stderr)
    by = {c.name: c for c in cmds}

    demo_label = f"flow run, demo ({n_stages} stages, {a.demo_frames or 96} frames)"
    pairs = [(demo_label, "flow run demo", "dvc repro"),
             (demo_label, "flow run demo", "dvc status"),
             (demo_label, "flow run demo", "snakemake -n"),
             (demo_label, "flow run demo", "snakemake --cores 1"),
             (f"flow status, demo ({n_stages} stages)", "flow status demo", "dvc status"),
             (f"flow status, demo ({n_stages} stages)", "flow status demo", "snakemake -n"),
             (f"flow run, 3 stages ({frames3} frames)", "flow run 3-stage", "dvc repro"),
             (f"flow run, 3 stages ({frames3} frames)", "flow run 3-stage",
              "snakemake --cores 1")]
    chain = f"{N_STAGES} stages x {a.chain_frames} .npy"
    rows = []
    for label, f, p in pairs:
        cf, cp = by[f], by[p]
        peer = f"{p} ({chain})"
        if cp.argv is None:
            rows.append([label, peer, "", "not installed", "", "", ""])
            continue
        both = [(x, y) for x, y in zip(cf.samples, cp.samples) if x and y]
        fc, pc = _med([x.cpu for x, _ in both]), _med([y.cpu for _, y in both])
        fw, pw = _med([x.wall for x, _ in both]), _med([y.wall for _, y in both])
        rows.append([label, peer, f"{fc:.2f}", f"{pc:.2f}",
                     f"{_med([x.cpu / y.cpu for x, y in both]):.2f}", f"{fw:.2f} / {pw:.2f}",
                     f"{len(both)}"])
    py = [s.cpu for s in by["python -c pass"].samples if s]
    print_table(f"No-op CPU, flow vs peers ({a.pairs} interleaved rounds, medians)",
                ["flow command", "peer command", "flow CPU s", "peer CPU s", "flow/peer",
                 "wall s flow / peer", "pairs"], rows, left=2)
    print(f"\nCPU = user+sys of the process tree. For scale: `python -c pass` {_med(py):.3f} s "
          "CPU.")
    for c in cmds:
        if c.bad:
            print(f"note: {c.bad} of {a.pairs} runs of `{c.name}` did not report nothing to do "
                  "(left out; the code changed under the store?)")
    print("; ".join(notes))


# -- edit -------------------------------------------------------------------------------------
def bench_edit(tmp: Path, a) -> None:
    import numpy as np

    dvc, smk = _peer(a.peers, "dvc"), _peer(a.peers, "snakemake")
    rows = []
    chain = f"{N_STAGES} stages x {a.chain_frames} .npy"
    rounds = 1 if a.quick else 3

    def edit(d: Path, r: int):
        f = d / "data" / "s00" / f"f{a.chain_frames // 2:04d}.npy"
        x = np.load(f)
        x[:8, :8] = (x[:8, :8] + 1 + r) % 255          # an 8 x 8 patch, rewritten in place
        with open(f, "r+b") as fh:                      # in place: the folder's mtime stays
            np.save(fh, x)

    if not dvc:
        rows.append([f"dvc ({chain})", "not installed", "", "", ""])
    else:
        d = tmp / "dvc-edit"
        make_dvc(d, dvc, a.chain_frames)
        full, re_ = [], []
        for r in range(rounds):          # alternate which of the two goes first
            if r % 2:
                full.append(_check([dvc, "repro", "--force"], d))
            edit(d, r)
            re_.append(_check([dvc, "repro"], d))
            if not r % 2:
                full.append(_check([dvc, "repro", "--force"], d))
        ran = _med([len(re.findall(r"Running stage", x.out)) for x in re_])
        mf, me = _med([x.wall for x in full]), _med([x.wall for x in re_])
        rows.append([f"dvc repro ({chain})", f"{mf:.1f}", f"{me:.1f}", f"{me / mf:.2f}",
                     f"{ran:.0f} of {N_STAGES}"])
    if smk:
        d = tmp / "smk-edit"
        d.mkdir()
        make_snakemake(d, smk, a.chain_frames)
        edit(d, 0)
        e = _check([smk, "--cores", "1"], d)
        ran = f"0 of {N_STAGES} (folder mtime unchanged)" \
            if NOTHING_TO_DO["snakemake"].search(e.out) \
            else f"{len(re.findall(r'^rule s', e.out, re.M))} of {N_STAGES}"
        f = _check([smk, "--cores", "1", "--forceall", "--quiet"], d)
        rows.append([f"snakemake --cores 1 ({chain})", f"{f.wall:.1f}", f"{e.wall:.1f}",
                     f"{e.wall / f.wall:.2f}", ran])
    else:
        rows.append([f"snakemake ({chain})", "not installed", "", "", ""])
    print_table(f"One changed input frame (of {a.chain_frames}), peers; wall s, median of "
                f"{rounds}", ["tool", "full run s", "after the edit s", "ratio",
                              "stages rerun"], rows)
    print("flow's own edit benchmark: benchmarks/bench_edit.py (a real clip).")


# -- write ------------------------------------------------------------------------------------
def _video(t: int, h: int, w: int):
    """u8 [T,H,W,3] sRGB, smooth-ish (8x8 blocks of noise + a moving gradient): compresses
    like video, unlike white noise."""
    import numpy as np

    rng = np.random.default_rng(0)
    small = rng.integers(0, 64, (t, h // 8, w // 8, 3), dtype=np.uint8)
    x = np.repeat(np.repeat(small, 8, axis=1), 8, axis=2)
    ramp = (np.arange(w, dtype=np.uint16)[None, None, :, None] + 4 * np.arange(t)[:, None,
                                                                                 None, None])
    return (x + (ramp % 192).astype(np.uint8)).astype(np.uint8)


def _map(t: int, h: int, w: int):
    """f16 [T,H,W] m, a depth-like map: a tilted plane with a bump, plus sensor noise."""
    import numpy as np

    rng = np.random.default_rng(1)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32) / max(h, w)
    out = np.empty((t, h, w), np.float16)
    for i in range(t):
        bump = 0.2 * np.exp(-((xx - 0.3 - i / (2 * t)) ** 2 + (yy - 0.4) ** 2) / 0.02)
        out[i] = 0.6 + 0.3 * yy - bump + rng.normal(0, 1e-3, (h, w)).astype(np.float32)
    return out


def bench_write(tmp: Path, a) -> None:
    import zarr

    from store import ArraySpec, Store
    from store.artifact import create_array, frames_per_chunk

    t = 32 if a.quick else 96
    chunk_t = 8                 # frames per task (write_chunk); zarr chunks as the engine's
    reps = 3 if a.quick else 7
    arrays = [("u8 video", ArraySpec("frames", "uint8", (t, 480, 640, 3), ("T", "H", "W", "3"),
                                     "sRGB", frames_per_chunk((t, 480, 640, 3), "uint8",
                                                              chunk_t)), _video(t, 480, 640)),
              ("f16 map", ArraySpec("depth", "float16", (t, 480, 640), ("T", "H", "W"), "m",
                                    frames_per_chunk((t, 480, 640), "float16", chunk_t)),
               _map(t, 480, 640))]
    rows, codecs = [], set()
    for label, spec, data in arrays:
        ref = create_array(zarr.open_group(tmp / f"ref-{spec.name}", mode="w", zarr_format=3),
                           spec)
        layout = dict(chunks=ref.chunks, filters=ref.filters, serializer=ref.serializer,
                      compressors=ref.compressors, fill_value=ref.fill_value)
        codecs.add(", ".join(type(c).__name__ + "(" + ", ".join(
            f"{k}={v}" for k, v in c.to_dict().get("configuration", {}).items()) + ")"
            for c in ref.compressors) or "no compressor")
        spans = [(i, t0, min(t0 + chunk_t, t)) for i, t0 in enumerate(range(0, t, chunk_t))]
        root = tmp / "w"

        def plain():
            g = zarr.open_group(root / "plain.zarr", mode="w", zarr_format=3)
            arr = g.create_array(spec.name, shape=spec.shape, dtype=spec.dtype, **layout)
            for _i, t0, t1 in spans:
                arr[t0:t1] = data[t0:t1]

        def engine():
            art = Store(root / "store").artifact("bench", "k")
            art.prepare([spec], {"bench": True}, len(spans))
            g = art.group("r+")
            for i, t0, t1 in spans:
                art.write_chunk(i, t0, t1, {spec.name: data[t0:t1]}, 0.0, group=g)
            art.finalize({"bench": True}, 0.0)

        def timed(fn):
            shutil.rmtree(root, ignore_errors=True)
            root.mkdir()
            s = time.perf_counter()
            fn()
            return time.perf_counter() - s

        timed(plain), timed(engine)             # warm
        tp, te = [], []
        for r in range(reps):
            for fn, out in ((plain, tp), (engine, te))[::1 if r % 2 == 0 else -1]:
                out.append(timed(fn))
        mb = data.nbytes / 1e6
        shutil.rmtree(root, ignore_errors=True)
        rows.append([f"{label} {'x'.join(map(str, spec.shape))} ({mb:.0f} MB, chunks of "
                     f"{ref.chunks[0]} frames)", f"{mb / _med(tp):.0f}", f"{mb / _med(te):.0f}",
                     f"{_med([p / e for p, e in zip(tp, te)]):.2f}"])
    print_table(f"Store write throughput, one writer thread ({reps} interleaved pairs, medians)",
                ["array", "plain zarr MB/s", "engine MB/s", "engine/plain"], rows)
    print("engine/plain: the median of the per-pair ratios (not the ratio of the two medians). "
          f"Codec (from store.artifact.create_array): {'; '.join(sorted(codecs))}. The engine "
          "also hashes each chunk (helper thread) and writes a marker per chunk and done.json.")


# -- render -----------------------------------------------------------------------------------
def bench_render(tmp: Path, a) -> None:
    import dag
    import executor
    from stages.demo import _scene

    frames = 8 if a.quick else 32
    rows = []
    for ss in (1, 2):
        p = _scene.SceneParams(frames=frames, supersample=ss)
        _scene.render(p, 0, 1)
        t = time.perf_counter()
        _scene.render(p, 0, frames)
        rows.append([f"scene library render 640x480, supersample {ss} (2 frame threads)",
                     f"{frames / (time.perf_counter() - t):.2f}"])
    c = dag.load_config(DEMO, [f"store={tmp / 'scstore'}", f"scene.frames={frames}"])
    t = time.perf_counter()
    executor.run(dag.plan(c, until="scene"), workers=2, quiet=True)
    rows.append(["scene stage via the engine (demo.yaml, 2 workers, + zarr writes)",
                 f"{frames / (time.perf_counter() - t):.2f}"])
    print_table(f"Demo scene render, {frames} frames", ["what", "fps"], rows)


SECTIONS = {"noop": bench_noop, "edit": bench_edit, "write": bench_write,
            "render": bench_render}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smaller sizes, fewer rounds")
    ap.add_argument("--only", choices=sorted(SECTIONS), action="append",
                    help="run only this section (repeatable)")
    ap.add_argument("--pairs", type=int, help="no-op rounds (default 10, --quick 3)")
    ap.add_argument("--peers", type=Path, default=PEERS, help="folder of dvc and snakemake")
    ap.add_argument("--chain-frames", type=int,
                    help="files per stage of the peers' chain (default 300, --quick 100)")
    ap.add_argument("--demo-frames", type=int,
                    help="scene.frames of the demo (default: demo.yaml's; --quick 8)")
    ap.add_argument("-v", "--verbose", action="store_true", help="show runs that did work")
    a = ap.parse_args()
    if a.pairs is None:
        a.pairs = 3 if a.quick else 10
    if a.demo_frames is None and a.quick:
        a.demo_frames = 8
    if a.chain_frames is None:
        a.chain_frames = 100 if a.quick else 300
    try:
        head = subprocess.run(["git", "-C", str(ROOT), "log", "-1", "--format=%h %cI"],
                              capture_output=True, text=True).stdout.strip() or "not a git checkout"
        dirty = subprocess.run(["git", "-C", str(ROOT), "status", "--short", "-uno"],
                               capture_output=True, text=True).stdout.strip()
    except OSError:
        head, dirty = "unknown", ""
    print(f"wristflow bench_engine, {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; "
          f"code {ROOT} at {head}{' + uncommitted edits' if dirty else ''}; "
          f"{os.cpu_count()} CPUs, {platform.machine()}, python {sys.version.split()[0]}")
    t0 = time.perf_counter()
    for name in a.only or list(SECTIONS):
        tmp = Path(tempfile.mkdtemp(prefix=f"wfbench-{name}-"))
        try:
            t = time.perf_counter()
            SECTIONS[name](tmp, a)
            print(f"({name}: {time.perf_counter() - t:.0f} s)")
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    print(f"\ntotal {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
