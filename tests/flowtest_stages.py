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


@stage("t_map", impl="mul", config=MapCfg, kind="per_frame", auto=False,
       inputs={"src": "t_src"}, outputs={"img": "f32[T,H,W] a.u."})
def t_map(src, *, cfg, t):
    return {"img": np.asarray(src["img"][t]) * cfg.gain}


class SumCfg(StageConfig):
    offset: float = 0.0


@stage("t_sum", impl="np", config=SumCfg, auto=False, inputs={"m": "t_map"},
       outputs={"total": "f64[T] a.u."})
def t_sum(m, *, cfg):
    a = np.asarray(m["img"][...], dtype=np.float64)
    return {"total": a.sum(axis=(1, 2)) + cfg.offset}
