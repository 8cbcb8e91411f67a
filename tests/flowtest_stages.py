"""Small stages for engine tests: a per-frame source, a per-frame map, a whole-clip reduction.

Registered only when a config lists this module under `modules:`; none of them is `auto`, so
tests pick what runs with `--until`.
"""

import os
import time

import numpy as np

from dag import StageConfig, stage


class SrcCfg(StageConfig):
    frames: int = 40
    size: int = 16
    value: float = 1.0
    sleep: float = 0.0  # seconds per chunk, to let a test kill a run midway
    edit: int = -1      # t_noise: this frame is black


@stage("t_src", impl="gen", config=SrcCfg, kind="per_frame", auto=False,
       outputs={"img": "f32[T,H,W] a.u.", "scale": "f64[2] a.u."},
       prepare=lambda c: {"dims": {"T": c.frames, "H": c.size, "W": c.size},
                          "attrs": {"fps": 10.0}})
def t_src(*, cfg, t):
    if cfg.sleep:
        time.sleep(cfg.sleep)
    log = os.environ.get("FLOWTEST_LOG")
    if log:
        with open(log, "a") as f:
            f.write(f"t_src {t.start}\n")
    rng = np.random.default_rng(1234)
    base = rng.random((cfg.frames, cfg.size, cfg.size)).astype(np.float32)
    return {"img": base[t] * cfg.value, "scale": np.array([cfg.value, 2.0])}


class MapCfg(StageConfig):
    gain: float = 2.0
    sleep: float = 0.0  # seconds per chunk (a run that reads t_src for a while)


@stage("t_map", impl="mul", config=MapCfg, kind="per_frame", auto=False,
       inputs={"src": "t_src"}, outputs={"img": "f32[T,H,W] a.u."})
def t_map(src, *, cfg, t):
    if cfg.sleep:
        time.sleep(cfg.sleep)
    return {"img": np.asarray(src["img"][t]) * cfg.gain}


class SumCfg(StageConfig):
    offset: float = 0.0


@stage("t_sum", impl="np", config=SumCfg, auto=False, inputs={"m": "t_map"},
       outputs={"total": "f64[T] a.u."})
def t_sum(m, *, cfg):
    a = np.asarray(m["img"][...], dtype=np.float64)
    return {"total": a.sum(axis=(1, 2)) + cfg.offset}


class TalkCfg(StageConfig):
    steps: int = 3


@stage("t_talk", impl="np", config=TalkCfg, auto=False, inputs={"m": "t_map"},
       outputs={"n": "i64[1] count"}, aliases=("talk",))
def t_talk(m, *, cfg, log, progress):
    """A whole-clip stage that reports through the engine's log and progress."""
    tick = progress(cfg.steps, "steps")
    for _ in range(cfg.steps):
        tick()
    log(f"counted {cfg.steps} steps over {m['img'].shape[0]} frames")
    return {"n": np.array([cfg.steps])}


@stage("t_frames", impl="gen", config=SrcCfg, kind="per_frame", auto=False,
       outputs={"frames": "u8[T,H,W,3] sRGB"},
       prepare=lambda c: {"dims": {"T": c.frames, "H": c.size, "W": c.size + 4}})
def t_frames(*, cfg, t):
    n = t.stop - t.start
    return {"frames": np.full((n, cfg.size, cfg.size + 4, 3), 7, np.uint8)}


class NoCfg(StageConfig):
    pass


@stage("t_like", impl="sized", config=NoCfg, kind="per_frame", auto=False,
       inputs={"src": "t_frames"}, dims_from="src",
       outputs={"mask": "f32[T,H,W] sized like t_frames"})
def t_like(src, *, cfg, t, log):
    if t.start == 0:
        log("first chunk")
    return {"mask": np.asarray(src["frames"][t][..., 0], np.float32) / 255.0}


class EditCfg(StageConfig):
    frames: int = 40
    size: int = 8
    edit_frame: int = -1   # this frame gets +1 (an edited input frame)
    corner: bool = False   # only its pixel (size-1, size-1) gets it


@stage("t_edit", impl="gen", config=EditCfg, kind="per_frame", auto=False,
       outputs={"img": "f32[T,H,W] a.u.", "k": "f64[2] a.u."},
       prepare=lambda c: {"dims": {"T": c.frames, "H": c.size, "W": c.size}}, window=0)
def t_edit(*, cfg, t):
    rng = np.random.default_rng(7)
    base = rng.random((cfg.frames, cfg.size, cfg.size)).astype(np.float32)
    if 0 <= cfg.edit_frame < cfg.frames:
        if cfg.corner:
            base[cfg.edit_frame, -1, -1] += 1.0
        else:
            base[cfg.edit_frame] += 1.0
    return {"img": base[t], "k": np.array([1.0, 2.0])}


def _logged(name, t):
    log = os.environ.get("FLOWTEST_LOG")
    if log:
        with open(log, "a") as f:
            f.write(f"{name} {t.start}\n")


@stage("t_loc", impl="np", config=MapCfg, kind="per_frame", auto=False,
       inputs={"src": "t_edit"}, outputs={"img": "f32[T,H,W] a.u."}, window=0)
def t_loc(src, *, cfg, t):
    """Frame-local: frame t from input frame t."""
    _logged("t_loc", t)
    return {"img": np.asarray(src["img"][t]) * cfg.gain}


@stage("t_win", impl="np", config=MapCfg, kind="per_frame", auto=False,
       inputs={"src": "t_loc"}, outputs={"img": "f32[T,H,W] a.u."}, window=2)
def t_win(src, *, cfg, t):
    """Temporal: frame t is the mean of input frames t-2..t+2."""
    _logged("t_win", t)
    a = src["img"]
    T = a.shape[0]
    lo, hi = max(0, t.start - 2), min(T, t.stop + 2)
    x = np.asarray(a[lo:hi])
    out = [x[max(0, i - 2 - lo):i + 3 - lo].mean(axis=0) for i in range(t.start, t.stop)]
    return {"img": np.stack(out).astype(np.float32)}


@stage("t_warm", impl="np", config=MapCfg, kind="per_frame", auto=False,
       inputs={"src": "t_loc"}, outputs={"img": "f32[T,H,W] a.u."}, window=(3, 0))
def t_warm(src, *, cfg, t):
    """Causal with a warm-up (as `detect`): frame t is the running mean of input frames from
    3 before its chunk's start to t."""
    _logged("t_warm", t)
    lo = max(0, t.start - 3)
    x = np.asarray(src["img"][lo:t.stop])
    run = np.cumsum(x, axis=0) / np.arange(1, len(x) + 1)[:, None, None]
    return {"img": run[t.start - lo:].astype(np.float32)}


@stage("t_warmc", impl="np", config=MapCfg, kind="per_frame", auto=False,
       inputs={"camera": "camera"}, outputs={"img": "f32[T,H,W] a.u."}, window=(3, 0),
       dims_from="camera")
def t_warmc(camera, *, cfg, t):
    """t_warm over camera's frames (their mean over colours)."""
    _logged("t_warmc", t)
    lo = max(0, t.start - 3)
    x = np.asarray(camera["frames"][lo:t.stop], np.float32).mean(axis=3)
    run = np.cumsum(x, axis=0) / np.arange(1, len(x) + 1)[:, None, None]
    return {"img": run[t.start - lo:].astype(np.float32)}


def _keys(T: int) -> list[int]:
    return list(range(0, T, 4)) + ([T - 1] if (T - 1) % 4 else [])


def _key_footprint(cfg, t0, t1, T):
    ks = _keys(T)
    return max(k for k in ks if k <= t0), min(k for k in ks if k >= t1 - 1) + 1


@stage("t_key", impl="np", config=MapCfg, kind="per_frame", auto=False,
       inputs={"src": "t_loc"}, outputs={"img": "f32[T,H,W] a.u."}, window=4,
       footprint=_key_footprint)
def t_key(src, *, cfg, t):
    """As smooth-shadow: frame t is its input plus the mean of the keyframes (every 4th and
    the last) on either side of it (its own alone at a keyframe); window 4, but a chunk reads
    only its frames and the keyframes around them."""
    _logged("t_key", t)
    T = src["img"].shape[0]
    ks = _keys(T)
    out = []
    for i in range(t.start, t.stop):
        x = np.asarray(src["img"][i])
        if i not in ks:
            n = int(np.searchsorted(ks, i))
            x = x + 0.5 * (np.asarray(src["img"][ks[n - 1]]) + np.asarray(src["img"][ks[n]]))
        out.append(x)
    return {"img": np.stack(out).astype(np.float32)}


@stage("t_keyc", impl="np", config=MapCfg, kind="per_frame", auto=False,
       inputs={"camera": "camera"}, outputs={"img": "f32[T,H,W] a.u."}, window=4,
       footprint=_key_footprint, dims_from="camera")
def t_keyc(camera, *, cfg, t):
    """t_key over camera's frames (their mean over colours)."""
    _logged("t_keyc", t)
    T = camera["frames"].shape[0]
    ks = _keys(T)

    def f(i):
        return np.asarray(camera["frames"][i], np.float32).mean(axis=2)
    out = []
    for i in range(t.start, t.stop):
        n = int(np.searchsorted(ks, i))
        out.append(f(i) if i in ks else f(i) + 0.5 * (f(ks[n - 1]) + f(ks[n])))
    return {"img": np.stack(out).astype(np.float32)}


@stage("t_pair", impl="np", config=MapCfg, kind="per_frame", auto=False,
       inputs={"a": "t_src", "b": "t_loc"}, outputs={"img": "f32[T,H,W] a.u."},
       prepare=lambda c, a, b: {"dims": dict(zip("THW", b["img"].shape))},
       window=(0, 1), footprint=lambda c, t0, t1, T: {"b": (t0, t1)})
def t_pair(a, b, *, cfg, t):
    """As scores: frame t reads role a at t and t + 1 (a pair), role b at t only."""
    _logged("t_pair", t)
    T = a["img"].shape[0]
    nxt = np.asarray(a["img"][t.start + 1:min(T, t.stop + 1)]).mean(axis=(1, 2))
    nxt = np.concatenate([nxt, np.zeros(t.stop - t.start - len(nxt), np.float32)])
    return {"img": (np.asarray(b["img"][t]) + nxt[:, None, None]).astype(np.float32)}


@stage("t_size", impl="np", config=MapCfg, kind="per_frame", auto=False,
       inputs={"camera": "camera"}, outputs={"v": "f32[T] a.u."}, window=0,
       reads={"camera": ("K",)}, dims_from="camera")
def t_size(camera, *, cfg, t):
    """What a renderer reads of the camera: its intrinsics and its frames' size, no pixel."""
    _logged("t_size", t)
    _T, H, W, _ = camera["frames"].shape
    K = np.asarray(camera["K"][:])
    return {"v": (K[0, 0] * cfg.gain + H + W + np.arange(t.start, t.stop)).astype(np.float32)}


@stage("t_peek", impl="np", config=MapCfg, kind="per_frame", auto=False,
       inputs={"camera": "camera"}, outputs={"v": "f32[T] a.u."}, window=0,
       reads={"camera": ("K",)}, dims_from="camera")
def t_peek(camera, *, cfg, t):
    """Declares it reads the camera's K only, then reads its pixels."""
    return {"v": np.asarray(camera["frames"][t], np.float32).mean(axis=(1, 2, 3))}


@stage("t_any", impl="np", config=MapCfg, kind="per_frame", auto=False,
       inputs={"src": "t_loc"}, outputs={"img": "f32[T,H,W] a.u."})
def t_any(src, *, cfg, t):
    """No declared window (reads the whole clip's mean): every chunk reruns."""
    _logged("t_any", t)
    return {"img": np.asarray(src["img"][t]) - float(np.asarray(src["img"][...]).mean())}


# -- delta outputs (stored as their XOR with an input array) ----------------------------------
@stage("t_noise", impl="gen", config=SrcCfg, kind="per_frame", auto=False, window=0,
       outputs={"frames": "u8[T,H,W,3] sRGB", "map": "f16[T,H,W] a.u."},
       prepare=lambda c: {"dims": {"T": c.frames, "H": c.size, "W": c.size}})
def t_noise(*, cfg, t):
    """Incompressible frames and map: what a stored copy of them costs is their size."""
    rng = np.random.default_rng(t.start)
    n = t.stop - t.start
    frames = rng.integers(0, 256, (n, cfg.size, cfg.size, 3), dtype=np.uint8)
    if t.start <= cfg.edit < t.stop:
        frames[cfg.edit - t.start] = 0
    return {"frames": frames,
            "map": rng.standard_normal((n, cfg.size, cfg.size)).astype(np.float16)}


def draw(frames, t0, value):
    """frames with a 3 x 3 square of `value` at a place that moves with the frame index."""
    out = np.array(frames)
    for i in range(len(out)):
        y = (t0 + i) % (out.shape[1] - 3)
        out[i, y:y + 3, 2:5] = value
    return out


class DrawCfg(StageConfig):
    value: int = 255


@stage("t_draw", impl="np", config=DrawCfg, kind="per_frame", auto=False, window=0,
       inputs={"src": "t_noise"}, dims_from="src",
       outputs={"frames": "u8[T,H,W,3] sRGB", "map": "f16[T,H,W] a.u."},
       delta={"frames": "src.frames", "map": "src.map"})
def t_draw(src, *, cfg, t):
    """A composite: the input with a small square drawn in, stored as a delta of it."""
    m = np.array(src["map"][t])
    m[:, 0, 0] = np.float16(-0.0)
    return {"frames": draw(src["frames"][t], t.start, cfg.value), "map": m}


@stage("t_draw2", impl="np", config=DrawCfg, kind="per_frame", auto=False, window=0,
       inputs={"src": "t_draw"}, dims_from="src", outputs={"frames": "u8[T,H,W,3] sRGB"},
       delta={"frames": "src.frames"})
def t_draw2(src, *, cfg, t):
    """A delta of a delta: its base's values come through a chain."""
    return {"frames": draw(src["frames"][t], t.start + 5, 0)}


@stage("t_plain", impl="np", config=DrawCfg, kind="per_frame", auto=False, window=0,
       inputs={"src": "t_noise"}, dims_from="src", outputs={"frames": "u8[T,H,W,3] sRGB"})
def t_plain(src, *, cfg, t):
    """t_draw's frames stored as a plain copy (the reference)."""
    return {"frames": draw(src["frames"][t], t.start, cfg.value)}


@stage("t_same", impl="np", config=NoCfg, kind="per_frame", auto=False, window=0,
       inputs={"src": "t_draw"}, dims_from="src", outputs={"frames": "u8[T,H,W,3] sRGB"})
def t_same(src, *, cfg, t):
    """An unchanged pass-through of a delta output (its stored bytes are not its values)."""
    from dag import unchanged

    return {"frames": unchanged(src)}


@stage("t_bad_delta", impl="np", config=NoCfg, kind="per_frame", auto=False, window=0,
       inputs={"src": "t_noise"}, dims_from="src", outputs={"frames": "u8[T,H,W,3] sRGB"},
       delta={"frames": "src.map"})
def t_bad_delta(src, *, cfg, t):
    """Declares a delta against an array of another dtype and shape."""
    return {"frames": np.asarray(src["frames"][t])}


# -- settle: a whole-clip "solver" whose last digits move everywhere when one frame changes --
@stage("t_solve", impl="np", config=MapCfg, auto=False, inputs={"src": "t_loc"},
       outputs={"x": "f64[T] a.u.", "c": "f64[2] a.u.", "n": "i64[T] a.u."},
       settle={"x": 1e-6, "c": 1e-6, "attrs": 1e-6})
def t_solve(src, *, cfg):
    """x[t] = frame t's mean plus 1e-9 of the clip's total: an edit of one frame moves x
    there by its change and everywhere else by ~1e-9 (below the declared 1e-6)."""
    a = np.asarray(src["img"][...], np.float64)
    total = float(a.sum())
    x = a.mean(axis=(1, 2)) + 1e-9 * total
    return {"x": x, "c": np.array([1e-9 * total, 1.0]), "n": np.arange(len(x)),
            "attrs": {"total_e9": 1.0 + 1e-9 * total, "frames": len(x)}}


@stage("t_after", impl="np", config=MapCfg, kind="per_frame", auto=False,
       inputs={"s": "t_solve"}, outputs={"y": "f64[T] a.u."}, window=0)
def t_after(s, *, cfg, t):
    """Frame-local use of the solver's output (and its whole output c)."""
    _logged("t_after", t)
    return {"y": np.asarray(s["x"][t]) * cfg.gain + float(s["c"][0])}


# -- declared spread (flow run -n's predictions past a stage that has not run) ---------------
@stage("t_run", impl="np", config=NoCfg, auto=False, inputs={"cam": "camera"},
       outputs={"m": "f64[T] a.u."}, spread=("causal", 1))
def t_run(cam, *, cfg):
    """A running mean of the frames' means (a change reaches every later frame), smoothed
    over one frame either side (and the frame before a change)."""
    f = np.asarray(cam["frames"][...], np.float64).mean(axis=(1, 2, 3))
    run = np.cumsum(f) / np.arange(1, len(f) + 1)
    return {"m": np.convolve(np.pad(run, 1, mode="edge"), np.ones(3) / 3, mode="valid")}


@stage("t_memo", impl="np", config=NoCfg, auto=False, inputs={"cam": "camera"},
       outputs={"m": "f64[T] a.u."})
def t_memo(cam, *, cfg, memo):
    """A whole-clip stage whose per-frame part (each frame's mean, logged when computed) goes
    through the engine's memo, then a clip-wide step (minus the clip's mean)."""
    from stages.common.frames import frame_keys

    keys = frame_keys(cam)
    frames = cam["frames"]

    def mean(t):
        _logged("t_memo", slice(t, t + 1))
        return np.asarray(np.asarray(frames[t], np.float64).mean())

    m = np.array([float(memo(["mean", keys[t]], lambda t=t: mean(t))) for t in range(len(keys))])
    return {"m": m - m.mean()}


@stage("t_near", impl="np", config=NoCfg, kind="per_frame", auto=False, window=1,
       inputs={"r": "t_run"}, outputs={"y": "f64[T] a.u."},
       prepare=lambda c, r: {"dims": {"T": r["m"].shape[0]}})
def t_near(r, *, cfg, t):
    m = np.asarray(r["m"][...])
    lo, hi = max(0, t.start - 1), min(len(m), t.stop + 1)
    return {"y": np.array([m[max(lo, i - 1):min(hi, i + 2)].mean() for i in range(t.start,
                                                                                   t.stop)])}


# -- a streaming stage that takes its previous artifact's chunks where what it reads is equal --
def _stream_prepare(cfg, src):
    a = src["img"]
    return {"dims": {"T": a.shape[0]},
            "attrs": {"_reads": [np.asarray(a[t, :2, :2]).tobytes().hex()
                                 for t in range(a.shape[0])]}}


@stage("t_stream", impl="np", config=NoCfg, kind="streaming", auto=False,
       inputs={"src": "t_loc"}, outputs={"s": "f64[T] a.u."}, prepare=_stream_prepare,
       spread="causal")
def t_stream(src, *, cfg, chunk=8, attrs=None, previous=None):
    """A running sum of each frame's top-left 2 x 2 pixels (causal, whole clip); when those
    pixels are the same in every frame as for `previous`, its chunks are linked."""
    from dag import unchanged

    T = src["img"].shape[0]
    if previous is not None and previous.attrs.get("_reads") == attrs["_reads"]:
        for t0 in range(0, T, chunk):
            yield t0, min(T, t0 + chunk), {"s": unchanged(previous, "s")}
        return
    _logged("t_stream", slice(0, T))
    total = 0.0
    for t0 in range(0, T, chunk):
        vals = []
        for t in range(t0, min(T, t0 + chunk)):
            total += float(np.asarray(src["img"][t, :2, :2], np.float64).sum())
            vals.append(total)
        yield t0, t0 + len(vals), {"s": np.array(vals)}


@stage("t_ema", impl="np", config=NoCfg, kind="streaming", auto=False,
       inputs={"src": "t_loc"}, outputs={"e": "f64[T] a.u."},
       prepare=lambda c, src: {"dims": {"T": src["img"].shape[0]}},
       spread="causal", settle={"e": 1e-6})
def t_ema(src, *, cfg, chunk=8):
    """A running average of the frames' means (a tenth of the past kept per frame): a change
    fades through later frames and is below 1e-6 some 6 frames on."""
    T = src["img"].shape[0]
    _logged("t_ema", slice(0, T))
    e, out = 0.0, []
    for t in range(T):
        e = 0.1 * e + 0.9 * float(np.asarray(src["img"][t], np.float64).mean())
        out.append(e)
    for t0 in range(0, T, chunk):
        yield t0, min(T, t0 + chunk), {"e": np.array(out[t0:t0 + chunk])}


@stage("t_summary", impl="np", config=NoCfg, auto=False, inputs={"src": "t_edit"},
       outputs={"v": "f32[T] a.u."})
def t_summary(src, *, cfg):
    """A whole-clip stage like pose: a value per frame and a clip-wide summary in its attrs
    (which any edited frame moves)."""
    v = np.asarray(src["img"][...], np.float32).mean(axis=(1, 2))
    return {"v": v, "attrs": {"total": float(v.sum()), "frames": int(len(v))}}


def _summary_reader(name, reads):
    @stage(name, impl="np", config=MapCfg, kind="per_frame", auto=False,
           inputs={"src": "t_summary"}, outputs={"w": "f32[T] a.u."}, window=0,
           reads=reads)
    def read(src, *, cfg, t):
        _logged(name, t)
        w = np.asarray(src["v"][t], np.float32) * cfg.gain
        if name in ("t_by_total", "t_total_peek"):     # the clip-wide attr, declared or not
            w = w + np.float32(src.attrs["total"])
        return {"w": w}
    return read


_summary_reader("t_by_frame", None)                          # reads the input whole
_summary_reader("t_by_frame_only", {"src": ("v",)})          # the per-frame values only
_summary_reader("t_by_total", {"src": ("v", "@total")})      # ... and the summary attr
_summary_reader("t_total_peek", {"src": ("v",)})             # reads the attr undeclared
