"""The wristflow engine's model: stage registry, keys, config schemas and planning.

A stage is a pure function registered with `@stage(...)`. Its key is a hash of the stage name,
the implementation name, a code fingerprint (the normalised source of the stage function and
of the project code it really reaches, transitively: store/fingerprint.py), its `version`, its
parameters, its input artifacts' keys and the content hash of its external files. Only stages
whose key has no complete artifact run.

This module imports no stage implementation's heavy dependencies, and not the executor: a
no-op `flow run` reads done-markers and nothing else. Execution and sweeps live in
`executor.py`, the click CLI in `cli/`.
"""

from __future__ import annotations

import importlib
import json
import os
import re
import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, get_origin

from pydantic import BaseModel, ConfigDict, Field, field_validator

from store import FileHashCache, Store, tokenize
from store.hashing import UnhashableError

ENGINE_VERSION = 2   # 2: arrays of frames and maps stored a frame per zarr chunk
HERE = Path(__file__).resolve().parent


class FlowError(Exception):
    """A user-facing error: the CLI prints its one-line message and exits 2."""


class ConfigError(FlowError):
    pass


# ---------------------------------------------------------------------------------------------
# output specs: "u8[T,H,W,3] sRGB"
# ---------------------------------------------------------------------------------------------
_DTYPES = {"u8": "uint8", "u16": "uint16", "i32": "int32", "i64": "int64", "f16": "float16",
           "f32": "float32", "f64": "float64", "bool": "bool"}
_SPEC_RE = re.compile(r"^\s*(\w+)\[([^\]]*)\]\s*(.*)$")


@dataclass(frozen=True)
class OutSpec:
    dtype: str
    dims: tuple[str, ...]
    units: str

    @property
    def per_t(self) -> bool:
        return bool(self.dims) and self.dims[0] == "T"

    @classmethod
    def parse(cls, s: str) -> "OutSpec":
        m = _SPEC_RE.match(s)
        if not m or m.group(1) not in _DTYPES:
            raise ValueError(f"bad output spec {s!r}; expected e.g. 'f32[T,H,W] m'")
        dims = tuple(d.strip() for d in m.group(2).split(",") if d.strip())
        return cls(_DTYPES[m.group(1)], dims, m.group(3).strip())


# ---------------------------------------------------------------------------------------------
# registry
# ---------------------------------------------------------------------------------------------
KINDS = ("per_frame", "whole", "streaming")


class StageConfig(BaseModel):
    """Base of every stage implementation's config: unknown keys are errors, types are strict
    (no "3" for 3). Subclasses add fields and validators (pydantic v2). Schemas are built on
    first use (defer_build): a run validates only the implementations its config picks."""

    model_config = ConfigDict(extra="forbid", strict=True, defer_build=True)


class StageError(FlowError):
    """A stage registration that cannot be right (a duplicate implementation, two defaults)."""


@dataclass
class StageImpl:
    stage: str
    impl: str
    fn: Callable
    config: type  # a StageConfig subclass (pydantic, extra="forbid")
    outputs: dict[str, OutSpec]
    kind: str  # per_frame: mapped over frame chunks; whole: one call; streaming: yields chunks
    inputs: Callable[[Any], dict[str, str]]  # cfg -> {role: upstream stage}
    prepare: Callable | None  # (cfg, **inputs) -> {"dims": {...}, "attrs": {...}}
    external: Callable[[Any], dict[str, str]]  # cfg -> {param name: path}; hashed by content
    files: tuple[str, ...]
    exports: Callable[[Any], dict[str, str]]  # cfg -> {file name: destination path}
    nokey: tuple[str, ...]  # params that don't change the result (e.g. export paths)
    version: int
    available: Callable[[], str | None]  # None if usable, else why not
    aliases: tuple[str, ...] = ()
    module: str = ""
    window: Any = None  # per-frame: frames either side of a chunk its output reads (or cfg ->)
    delta: dict[str, tuple[str, str]] = field(default_factory=dict)  # output -> (role, output)
    settle: dict[str, float] = field(default_factory=dict)  # output (or "attrs") -> tolerance
    spread: Callable[[Any], tuple[str, int]] = lambda _c: ("all", 0)  # whole-clip: dry runs
    predict: Callable | None = None  # (cfg, previous artifact) -> changed frames | None
    reads: dict[str, tuple[str, ...]] | None = None  # per-frame: role -> outputs read (values)
    footprint: Callable | None = None  # per-frame: (cfg, t0, t1, T) -> input frames [lo, hi)

    @property
    def per_frame(self) -> bool:
        return self.kind == "per_frame"

    def window_of(self, cfg) -> int | tuple[int, int] | None:
        """The declared window for a config (a function of it, e.g. a keyframe spacing)."""
        return self.window(cfg) if callable(self.window) else self.window

    def reach_of(self, cfg) -> tuple[int, int] | None:
        """The declared window as (frames before a chunk, frames after it), or None."""
        w = self.window_of(cfg)
        if w is None:
            return None
        before, after = (w, w) if isinstance(w, int) else (int(w[0]), int(w[1]))
        if before < 0 or after < 0:
            raise StageError(f"stage {self.stage}/{self.impl}: window {w!r} must be frames >= 0")
        return before, after

    def span_of(self, cfg, t0: int, t1: int, T: int, role: str | None = None
                ) -> tuple[int, int] | None:
        """The frames [lo, hi) of input `role` that the outputs of frames [t0, t1) depend on:
        the declared footprint (its entry for the role, when it gives one per role), else
        the window around them (clipped to the clip); None without a window."""
        reach = self.reach_of(cfg)
        if reach is None:
            return None
        lo, hi = max(0, t0 - reach[0]), min(T, t1 + reach[1])
        if self.footprint is None:
            return lo, hi
        got = self.footprint(cfg, t0, t1, T)
        if isinstance(got, dict):
            if role not in got:
                return lo, hi
            got = got[role]
        try:
            a, b = int(got[0]), int(got[1])
        except (TypeError, ValueError, IndexError):
            a, b = -1, -1
        if not lo <= a <= b <= hi:
            raise StageError(f"stage {self.stage}/{self.impl}: footprint of frames "
                             f"[{t0}, {t1}){f' for {role}' if role else ''} is {got!r}, not "
                             f"frames [lo, hi) within its window [{lo}, {hi})")
        return a, b

    @property
    def streaming(self) -> bool:
        return self.kind == "streaming"


@dataclass
class StageDef:
    name: str
    order: int
    impls: dict[str, StageImpl] = field(default_factory=dict)
    default: str | None = None
    explicit_default: bool = False
    auto: bool = True  # run in a full `flow run` even when nothing depends on it


REGISTRY: dict[str, StageDef] = {}
ALIASES: dict[str, str] = {}  # other names of a stage for --until, declared by the stage
_REG_LOCK = threading.RLock()


def _const(v):
    return lambda *_a, **_k: v


@dataclass(frozen=True)
class Unchanged:
    """What a per-frame stage returns for an output that is one of its inputs' outputs over
    the same frames, byte for byte (camera's frames when nothing is undistorted): the engine
    stores links to the input's zarr chunks instead of a copy (or the copy, where the two
    arrays' layouts differ)."""

    view: Any       # the input (an executor.Inputs)
    name: str       # its output


def unchanged(view, name: str = "frames") -> Unchanged:
    return Unchanged(view, name)


def frames_dims(view) -> dict[str, int]:
    """T, H, W of an input view's `frames` (u8[T,H,W,3]): what `dims_from=` sizes outputs by."""
    T, H, W = (int(n) for n in view["frames"].shape[:3])
    return {"T": T, "H": H, "W": W}


class _Empty(StageConfig):
    pass


def stage(name: str, *, impl: str = "default", config: type | None = None,
          outputs: dict[str, str] | None = None, kind: str = "whole",
          inputs: dict[str, str] | Callable | None = None, dims_from: str | None = None,
          prepare: Callable | None = None, external: Callable | None = None,
          files: tuple[str, ...] = (), exports: Callable | None = None,
          nokey: tuple[str, ...] = (), version: int = 1, default: bool = False,
          auto: bool = True, available: Callable | None = None, aliases: tuple[str, ...] = (),
          window: int | Callable | None = None, delta: dict[str, str] | None = None,
          settle: dict[str, float] | None = None, spread=None, predict: Callable | None = None,
          reads: dict[str, tuple[str, ...] | list[str]] | None = None,
          footprint: Callable | None = None):
    """Register `fn` as implementation `impl` of stage `name`.

    kind: "per_frame" (mapped over frame chunks, resumable chunk by chunk: the function gets
    `t=slice(t0, t1)` and returns the chunk of every T output; other outputs are taken from
    the first chunk), "whole" (one call for the clip; output shapes from what it returns) or
    "streaming" (a generator of (t0, t1, arrays), written as they come).
    outputs: {name: "dtype[dims] units"}. inputs: {role: stage} or a function of the config;
    each role arrives as a keyword argument holding an `Inputs` view. dims_from: the input role
    whose `frames` give the T, H, W axes of the outputs (the common case); prepare: (cfg,
    **inputs) -> {"dims": ..., "attrs": ...} for anything else. Stages with files get `out_dir`
    (a Path) to write them in. A stage function that takes `log` or `progress` keyword
    arguments gets the engine's: `log(msg)` (one line, kept in the artifact) and
    `progress(total, what) -> update(n=1)`; stages never print or draw bars themselves. A
    per-frame stage function that takes `attrs` gets its artifact's attrs (what its prepare()
    found about the whole clip; they enter every chunk's signature); a streaming one gets
    them too. A whole-clip or streaming stage function that takes `previous` gets its own
    newest other artifact of the same identity (an `Inputs` view, or None), to take what it
    would compute the same from it: a streaming stage may yield `unchanged(previous, name)`
    for a chunk (stored as links), a whole-clip one may link its files (encode's segments).
    A whole-clip or streaming stage function that takes `memo` gets a store.memo.Memo:
    memo(what, compute) returns compute()'s arrays or those stored under the digest of `what`
    (all the sub-computation reads) by it or its previous artifact of the same identity, so a
    rerun recomputes only the parts whose inputs changed (pose: each frame's refinement).
    aliases: other names for `--until`.
    window: for a per-frame stage, how many frames either side of a chunk the chunk's outputs
    depend on (0: only its own frames), a pair (before, after) for a one-sided window (a
    causal stage's warm-up: (W, 0)), or a function of the config giving one. With it, a run
    whose key changed only because inputs changed in some frames reuses the previous
    artifact's chunks whose inputs are unchanged (executor: chunk reuse). None (the
    default): the stage may read any frame, so every chunk is recomputed.
    delta: {output: "role.output"}: store the output as its bitwise difference (XOR) from
    that input array (same shape and dtype), for outputs that copy most of an input and change
    a region (the composites, relit shading): unchanged values are stored as zeros, which
    compress to almost nothing. Readers get the values (`Artifact.array`); nothing else
    changes for the stage.
    settle: for a whole-clip or streaming stage, {output: absolute tolerance, "attrs":
    relative tolerance (whole only)}:
    the precision of its results. When the stage runs again under a new key (its inputs
    changed somewhere) and a frame chunk of a T output (or a whole non-T output, or its
    numeric attrs) is within that tolerance of the previous artifact of the same identity,
    the previous values are kept there, so that a change below the stage's own precision (a
    whole-clip solver's last digits moving everywhere after an edit of one frame) does not
    invalidate every chunk downstream. Values stay within the tolerance of the fresh result:
    they are always compared with it. Outputs not named are stored as computed.
    The global key `settle: false` turns it off (the artifact is then the fresh result).
    spread: for a whole-clip or streaming stage, how far a change of input frames spreads in
    its outputs, for `flow run -n`'s predictions: "all" (the default: a solve over the clip),
    "causal" (the changed frames and every later one), ("causal", W) (from W frames before),
    an int W (W frames either side), or a function of the config giving one of these.
    predict: for a stage without inputs, (cfg, previous artifact) -> the set of frames whose
    source changed since it (None: unknown, all), e.g. the edited images of a frames folder.
    reads: for a per-frame stage, {role: (output, ...)}: the only outputs of that input whose
    values it reads, and "@name" for each of its attrs it reads; the others give their shape,
    dtype and array attrs (reading their values, or an undeclared attr of the input, raises
    an error naming the declaration). A chunk's signature then holds only those outputs'
    hashes (and the others' shapes) and those attrs: the camera's intrinsics K, say, for a
    stage that draws the bracelet at the camera's size, which need not run again where only
    pixels changed; or the per-frame poses without the pose stage's clip-wide summaries
    (median reprojection error, ...), which move with any frame. Roles not named are read
    whole.
    footprint: for a per-frame stage with a window whose chunks read less than the window
    around them, (cfg, t0, t1, T) -> (lo, hi): the input frames [lo, hi) the outputs of
    frames [t0, t1) depend on, within the window (smooth-shadow: its own frames and the
    keyframes on either side, not every frame up to the keyframe spacing); or {role: (lo,
    hi)} for the roles that read less than the window (scores: the next frame of the videos,
    only its own frames of the landmarks). Chunk signatures and `flow run -n` then look at
    those frames only; one outside the window is an error.
    """
    if kind not in KINDS:
        raise StageError(f"stage {name}/{impl}: kind must be one of {', '.join(KINDS)}, got {kind!r}")
    if dims_from is not None and prepare is not None:
        raise StageError(f"stage {name}/{impl}: give dims_from or prepare, not both")
    if dims_from is not None:
        role = dims_from
        prepare = lambda cfg, **views: {"dims": frames_dims(views[role])}  # noqa: E731
    config = _Empty if config is None else config
    deltas = {}
    for out_name, src in (delta or {}).items():
        d_role, _, d_name = src.partition(".")
        if out_name not in (outputs or {}) or not d_role or not d_name:
            raise StageError(f"stage {name}/{impl}: delta {out_name!r}: {src!r} must be "
                             "'role.output' for one of the stage's outputs")
        deltas[out_name] = (d_role, d_name)
    for out_name, tol in (settle or {}).items():
        if out_name != "attrs" and out_name not in (outputs or {}):
            raise StageError(f"stage {name}/{impl}: settle {out_name!r} is not an output")
        if not isinstance(tol, (int, float)) or tol < 0:
            raise StageError(f"stage {name}/{impl}: settle {out_name!r}: tolerance must be a "
                             f"number >= 0, got {tol!r}")
    spread_fn = spread if callable(spread) else _const(spread)
    if not callable(spread):
        _spread_of(name, impl, spread)            # refused here, not at the first dry run

    if settle and kind == "per_frame":
        raise StageError(f"stage {name}/{impl}: settle is for whole-clip stages (kind whole or "
                         "streaming)")
    if settle and kind == "streaming" and "attrs" in settle:
        raise StageError(f"stage {name}/{impl}: a streaming stage's attrs cannot settle")
    if reads is not None and kind != "per_frame":
        raise StageError(f"stage {name}/{impl}: reads is for per-frame stages")
    if footprint is not None and (kind != "per_frame" or window is None
                                  or not callable(footprint)):
        raise StageError(f"stage {name}/{impl}: footprint is a function (cfg, t0, t1, T) -> "
                         f"(lo, hi) for per-frame stages with a window")
    if reads is not None and not all(isinstance(r, str) and not isinstance(v, str)
                                     and all(isinstance(n, str) for n in v)
                                     for r, v in reads.items()):
        raise StageError(f"stage {name}/{impl}: reads must be {{role: (output, ...)}}, "
                         f"got {reads!r}")

    def deco(fn):
        inp = inputs if callable(inputs) else _const(dict(inputs or {}))
        si = StageImpl(stage=name, impl=impl, fn=fn, config=config,
                       outputs={k: OutSpec.parse(v) for k, v in (outputs or {}).items()},
                       kind=kind, inputs=inp, prepare=prepare,
                       external=external or _const({}), files=tuple(files),
                       exports=exports or _const({}), nokey=tuple(nokey), version=version,
                       available=available or _const(None), aliases=tuple(aliases),
                       module=fn.__module__, window=window, delta=deltas,
                       settle={k: float(v) for k, v in (settle or {}).items()},
                       spread=lambda c: _spread_of(name, impl, spread_fn(c)), predict=predict,
                       reads=None if reads is None else {r: tuple(v) for r, v in reads.items()},
                       footprint=footprint)
        with _REG_LOCK:
            sd = REGISTRY.get(name)
            if sd is None:
                sd = REGISTRY[name] = StageDef(name, len(REGISTRY), auto=auto)
            old = sd.impls.get(impl)
            if old is not None and (old.module, old.fn.__qualname__) != (si.module, fn.__qualname__):
                raise StageError(f"stage {name}: implementation {impl!r} is registered twice "
                                 f"({old.module}.{old.fn.__qualname__} and "
                                 f"{si.module}.{fn.__qualname__})")
            if default and sd.explicit_default and sd.default != impl:
                raise StageError(f"stage {name}: two default implementations "
                                 f"({sd.default!r} and {impl!r})")
            sd.impls[impl] = si
            sd.auto = sd.auto and auto
            if default:
                sd.default, sd.explicit_default = impl, True
            elif sd.default is None:
                sd.default = impl
            for a in aliases:
                if ALIASES.get(a, name) != name:
                    raise StageError(f"stage {name}: alias {a!r} already names {ALIASES[a]!r}")
                ALIASES[a] = name
        return fn
    return deco


def _spread_of(name: str, impl: str, v) -> tuple[str, int]:
    """A declared spread as (kind, reach): ("all", 0), ("causal", W) or ("window", W)."""
    if v is None or v == "all":
        return ("all", 0)
    if v == "causal":
        return ("causal", 0)
    if isinstance(v, int) and not isinstance(v, bool) and v >= 0:
        return ("window", v)
    if (isinstance(v, (tuple, list)) and len(v) == 2 and v[0] == "causal"
            and isinstance(v[1], int) and v[1] >= 0):
        return ("causal", int(v[1]))
    raise StageError(f"stage {name}/{impl}: spread must be 'all', 'causal', ('causal', W) or "
                     f"a window W >= 0, got {v!r}")


def load_modules(extra: tuple[str, ...] | list[str] = ()) -> None:
    """Import the built-in stage modules, entry-point plug-ins and `extra` modules."""
    from stages import BUILTIN

    for m in BUILTIN + tuple(extra):
        if m not in sys.modules:
            try:
                importlib.import_module(m)
            except ImportError as e:
                raise ConfigError(f"cannot import stage module {m!r}: {e}") from None
    if not getattr(load_modules, "_eps", False):
        load_modules._eps = True
        from importlib.metadata import entry_points

        for ep in entry_points(group="wristflow.plugins"):
            try:
                ep.load()
            except Exception as e:  # a broken plug-in must not break the built-in stages
                print(f"flow: plug-in {ep.name!r} failed to load: {e}", file=sys.stderr)


# ---------------------------------------------------------------------------------------------
# code fingerprints
# ---------------------------------------------------------------------------------------------
# Symbol-level: a stage is keyed on the code its function reaches (store/fingerprint.py).
from store.fingerprint import dependencies, fingerprint  # noqa: E402,F401

# The engine code that decides a stored array's bytes whatever the stage computed: the one
# float cast and the array layout / codec. Their fingerprints enter every key with
# ENGINE_VERSION, so an edit there recomputes everything; bump ENGINE_VERSION for any other
# engine change that changes bytes (tests/test_keys.py checks both reach every key).
ENGINE_CODE = (("store.artifact", "_cast"), ("store.artifact", "create_array"))


def engine_fingerprint(path=None) -> str:
    """ENGINE_VERSION and the fingerprints of ENGINE_CODE (path: see fingerprint)."""
    return tokenize([ENGINE_VERSION] + [fingerprint(m, e, path=path) for m, e in ENGINE_CODE])


# ---------------------------------------------------------------------------------------------
# configuration
# ---------------------------------------------------------------------------------------------
class GlobalConfig(BaseModel):
    """The keys of a config that belong to no stage."""

    model_config = ConfigDict(extra="forbid", strict=True)
    name: str = Field("run", description="name of the run (manifests, reports)")
    store: str = Field(".flow", description="artifact store folder")
    chunk: int = Field(8, ge=1, description="frames per chunk of per-frame artifacts")
    modules: list[str] = Field(default_factory=list,
                               description="extra Python modules that register stages")
    settle: bool = Field(True, description="a rerun of a whole-clip stage that declares its "
                         "precision keeps the previous values where the new ones are within it "
                         "(false: every artifact is its inputs' fresh result, bit for bit)")


GLOBAL_KEYS = tuple(GlobalConfig.model_fields)
GLOBAL_DEFAULTS = GlobalConfig().model_dump()


class SweepSpec(BaseModel):
    """A sweep file: the product of `grid` lists over a base config, run over one store."""

    model_config = ConfigDict(extra="forbid", strict=False)
    base: str | None = Field(None, description="config path relative to the sweep file "
                                               "(default: the demo)")
    set: dict[str, Any] = Field(default_factory=dict, description="fixed overrides")
    grid: dict[str, list[Any]] = Field(default_factory=dict,
                                       description="dotted key -> non-empty list of values")
    points: dict[str, dict[str, Any]] = Field(default_factory=dict,
                                              description="point name -> its own overrides")
    until: str | None = None
    store: str | None = None

    @field_validator("grid")
    @classmethod
    def _non_empty(cls, v):
        for k, vals in v.items():
            if not vals:
                raise ValueError(f"{k}: expected a non-empty list")
        return v

    @field_validator("set", "points", mode="before")
    @classmethod
    def _none_is_empty(cls, v):
        return {} if v is None else v


def _model_error(what: str, err, model: type) -> ConfigError:
    """One line for a validation error of the global keys or a sweep spec."""
    e = err.errors()[0]
    loc = ".".join(str(x) for x in e["loc"])
    if e["type"] == "extra_forbidden":
        return ConfigError(f"{what}: {loc}: unknown key; valid keys: "
                           f"{', '.join(sorted(model.model_fields))}")
    if model is SweepSpec and e["loc"] and e["loc"][0] == "grid":
        detail = (f"{e['loc'][1]}: got {e.get('input')!r}" if len(e["loc"]) > 1
                  else e["msg"].removeprefix("Value error, "))
        return ConfigError(f"{what}: grid: expected a mapping of dotted keys to non-empty "
                           f"lists ({detail})")
    fld = model.model_fields.get(str(e["loc"][0])) if e["loc"] else None
    ann = getattr(fld, "annotation", None)
    ann = get_origin(ann) or ann  # list[str] -> list
    expected = f"expected {_type_name(ann)}, " if isinstance(ann, type) else ""
    return ConfigError(f"{what}: {loc}: {expected}{e['msg'].lower()} (got {e.get('input')!r})")


@dataclass
class Config:
    values: dict  # the merged raw config (globals and stage sections)
    source: str
    stages: dict[str, tuple[StageImpl, Any]] = field(default_factory=dict)  # name -> (impl, cfg)
    deferred: dict[str, ConfigError] = field(default_factory=dict)  # absent sections that need keys

    run_name: str = "run"  # where default exports go: out/{name}/ (see load_config)

    @property
    def store(self) -> str:
        return self.values.get("store", GLOBAL_DEFAULTS["store"])

    @property
    def chunk(self) -> int:
        return self.values.get("chunk", GLOBAL_DEFAULTS["chunk"])

    @property
    def settle(self) -> bool:
        return bool(self.values.get("settle", GLOBAL_DEFAULTS["settle"]))

    def resolved(self) -> dict:
        out = {k: self.values.get(k, GLOBAL_DEFAULTS[k]) for k in GLOBAL_KEYS}
        for name, (si, cfg) in self.stages.items():
            if cfg is not None:
                out[name] = {"impl": si.impl, **cfg.model_dump(mode="json")}
        return out


def default_config_path() -> Path:
    return HERE / "configs" / "demo.yaml"


def parse_set(items: list[str] | tuple[str, ...]) -> list[tuple[str, Any]]:
    """`key=value` overrides; values parse as YAML scalars (`3`, `0.5`, `true`, `[1,2]`)."""
    import yaml

    out = []
    for it in items:
        if "=" not in it:
            raise ConfigError(f"--set {it!r}: expected key=value, e.g. --set scene.frames=16")
        k, v = it.split("=", 1)
        try:
            out.append((k.strip(), yaml.safe_load(v) if v != "" else ""))
        except yaml.YAMLError:
            out.append((k.strip(), v))
    return out


def _apply_set(values: dict, key: str, value) -> None:
    parts = key.split(".")
    d = values
    for p in parts[:-1]:
        nxt = d.get(p)
        if nxt is None:
            nxt = d[p] = {}
        if not isinstance(nxt, dict):
            raise ConfigError(f"--set {key}: {p!r} is not a section")
        d = nxt
    d[parts[-1]] = value


def _type_name(t) -> str:
    return {int: "integer", float: "number", str: "string", bool: "boolean", list: "list",
            dict: "mapping"}.get(t, getattr(t, "__name__", str(t)))


def _pydantic_error(section: str, err, model: type) -> ConfigError:
    e = err.errors()[0]
    loc = ".".join(str(x) for x in (section,) + tuple(e["loc"]))
    valid = ", ".join(["impl"] + list(model.model_fields))
    if e["type"] == "extra_forbidden":
        return ConfigError(f"config error: {loc}: unknown key; valid keys: {valid}")
    if e["type"] == "missing":
        return ConfigError(f"config error: {loc}: required key is missing")
    fld = model.model_fields.get(str(e["loc"][0])) if e["loc"] else None
    expected = ""
    if fld is not None:
        ann = fld.annotation
        expected = f"expected {getattr(ann, '__name__', None) or str(ann).replace('typing.', '')}, "
    return ConfigError(f"config error: {loc}: {expected}{e['msg'].lower()} "
                       f"(got {e.get('input')!r})")


def read_yaml(path: Path, what: str = "config"):
    """The parsed YAML file at `path` ({} if empty); a missing or malformed file is a
    ConfigError of one line (`what` names the kind of file in the message)."""
    import yaml

    if not path.exists():
        raise ConfigError(f"{what} file not found: {path}")
    try:
        # libyaml's loader where the wheel has it (4x faster; the same documents)
        return yaml.load(path.read_text(), Loader=getattr(yaml, "CSafeLoader",
                                                          yaml.SafeLoader)) or {}
    except yaml.YAMLError as e:
        raise ConfigError(f"{what} error: {path}: not valid YAML: {str(e).splitlines()[0]}") from None


def load_config(path: str | os.PathLike | None = None, overrides=(), *,
                values: dict | None = None) -> Config:
    """Read a YAML config (or `values`), apply `key=value` overrides, validate every section."""
    if values is None:
        p = Path(path) if path is not None else default_config_path()
        values = read_yaml(p, "config")
        source = path = str(p)
    else:
        values = json.loads(json.dumps(values))
        source = "<dict>"
    if not isinstance(values, dict):
        raise ConfigError(f"config error: {source}: the top level must be a mapping")
    pairs = parse_set(overrides) if overrides and isinstance(overrides[0], str) else overrides
    for k, v in pairs:
        # switching a stage's implementation drops the file's keys meant for the old one
        if k.count(".") == 1 and k.endswith(".impl") and isinstance(values.get(k[:-5]), dict) \
                and values[k[:-5]].get("impl") != v:
            values[k[:-5]] = {}
        _apply_set(values, k, v)
    from pydantic import ValidationError

    try:
        GlobalConfig.model_validate({k: values[k] for k in GLOBAL_KEYS if k in values})
    except ValidationError as e:
        raise _model_error("config error", e, GlobalConfig) from None
    load_modules(values.get("modules", []))
    valid = sorted(GLOBAL_KEYS) + sorted(REGISTRY)
    for k in values:
        if k not in GLOBAL_KEYS and k not in REGISTRY:
            raise ConfigError(f"config error: {k}: unknown key; valid keys: {', '.join(valid)}")
    cfg = Config(values=values, source=source, run_name=run_name(values, path, pairs))
    for name, sd in sorted(REGISTRY.items(), key=lambda kv: kv[1].order):
        section = values.get(name) or {}
        if not isinstance(section, dict):
            raise ConfigError(f"config error: {name}: expected mapping, got {section!r}")
        section = dict(section)
        impl = section.pop("impl", sd.default)
        if impl not in sd.impls:
            raise ConfigError(f"config error: {name}.impl: unknown implementation {impl!r}; "
                              f"available: {describe_impls(sd)}")
        si = sd.impls[impl]
        try:
            cfg.stages[name] = (si, si.config.model_validate(section))
        except ValidationError as e:
            err = _pydantic_error(name, e, si.config)
            if name in values:
                raise err from None
            # the section is absent: only an error if a run needs this stage
            cfg.stages[name] = (si, None)
            cfg.deferred[name] = err
    return cfg


def run_name(values: dict, path, overrides=()) -> str:
    """The name `{name}` stands for in export paths (out/{name}/video.mp4 ...): the config's
    `name`, else its file's stem (the demo: "demo"), and for a run with --set overrides a
    subfolder named after them, so that variants do not overwrite each other's outputs
    (`flow run --set scene.frames=16`: out/demo/scene.frames=16/)."""
    base = values.get("name") or (Path(path).stem if path is not None else GLOBAL_DEFAULTS["name"])
    extra = ",".join(f"{k}={v}" for k, v in overrides if k != "name")
    if not extra:
        return str(base)
    slug = re.sub(r"[^A-Za-z0-9._=,+-]+", "_", extra)
    if len(slug) > 80:
        slug = slug[:60] + "-" + tokenize(extra)[:12]
    return f"{base}/{slug}"


def describe_impls(sd: StageDef) -> str:
    parts = []
    for n, si in sd.impls.items():
        why = si.available()
        parts.append(n if why is None else f"{n} (unavailable: {why})")
    return ", ".join(parts)


# ---------------------------------------------------------------------------------------------
# planning
# ---------------------------------------------------------------------------------------------
@dataclass
class Node:
    name: str
    impl: StageImpl
    cfg: Any
    inputs: dict[str, str]  # role -> upstream stage
    key: str = ""
    external_hashes: dict[str, str] = field(default_factory=dict)
    identity: str = ""  # the key without the inputs' keys: same stage, code, params, chunking


@dataclass
class Plan:
    config: Config
    nodes: dict[str, Node]  # topological order
    targets: list[str]
    store: Store

    def downstream(self, name: str) -> set[str]:
        out = {name}
        changed = True
        while changed:
            changed = False
            for n in self.nodes.values():
                if n.name not in out and any(u in out for u in n.inputs.values()):
                    out.add(n.name)
                    changed = True
        return out


def _closure(graph: dict[str, dict[str, str]], targets: list[str]) -> set[str]:
    need, todo = set(), list(targets)
    while todo:
        n = todo.pop()
        if n not in need:
            need.add(n)
            todo.extend(graph[n].values())
    return need


def _topo(graph: dict[str, dict[str, str]], names: set[str]) -> list[str]:
    order, state = [], {}

    def visit(n, path):
        if state.get(n) == 2:
            return
        if state.get(n) == 1:
            raise ConfigError(f"stage graph has a cycle: {' -> '.join(path + [n])}")
        state[n] = 1
        for u in sorted(graph[n].values(), key=lambda s: REGISTRY[s].order):
            visit(u, path + [n])
        state[n] = 2
        order.append(n)

    for n in sorted(names, key=lambda s: REGISTRY[s].order):
        visit(n, [])
    return order


def plan(cfg: Config, *, until: str | None = None, store: str | os.PathLike | None = None,
         keys: bool = True, lenient: bool = False) -> Plan:
    """Resolve the graph, the stages needed for the targets, and (if `keys`) each one's key.

    lenient: leave out targets that need a stage whose section is missing required keys
    (for `flow status` and `flow graph`, which show what can be planned).
    """
    graph = {}
    for name, (si, c) in cfg.stages.items():
        ins = si.inputs(c) if c is not None else {}
        for role, up in ins.items():
            if up not in cfg.stages:
                raise ConfigError(f"stage {name}: input {role!r} names unknown stage {up!r}")
        graph[name] = ins
    if until is not None:
        until = ALIASES.get(until, until) if until not in cfg.stages else until
        if until not in cfg.stages:
            raise ConfigError(f"--until {until}: unknown stage; stages: {', '.join(cfg.stages)}")
        targets = [until]
    else:
        targets = [n for n in cfg.stages if REGISTRY[n].auto]
        if lenient:
            targets = [n for n in targets if not _closure(graph, [n]) & set(cfg.deferred)]
    order = _topo(graph, _closure(graph, targets))
    try:
        st = Store(store if store is not None else cfg.store)
    except ValueError as e:            # a URL whose protocol or bucket does not answer
        raise ConfigError(f"config error: store: {e}") from None
    if st.io.local and st.root.exists() and not st.root.is_dir():
        raise ConfigError(f"config error: store: {st.root} is a file, not a folder; give a "
                          "folder (it is made if missing)")
    fh = FileHashCache(st.filehash_path() if keys else None)
    nodes: dict[str, Node] = {}
    engine = engine_fingerprint() if keys else ""
    for name in order:
        si, c = cfg.stages[name]
        if name in cfg.deferred:
            raise cfg.deferred[name]
        why = si.available()
        if why is not None:
            raise ConfigError(f"stage {name}: implementation {si.impl!r} is unavailable: {why}; "
                              f"available: {describe_impls(REGISTRY[name])}")
        node = Node(name, si, c, graph[name])
        if keys:
            node.key = _node_key(node, nodes, cfg, fh, engine)
        nodes[name] = node
    fh.save()
    return Plan(cfg, nodes, targets, st)


def _node_key(node: Node, done: dict[str, Node], cfg: Config, fh: FileHashCache,
              engine: str) -> str:
    si, c = node.impl, node.cfg
    params = c.model_dump(mode="python")
    for k in si.nokey:
        params.pop(k, None)
    plain = dict(params)     # the identity names external files, the key their contents
    for pname, path in si.external(c).items():
        if path is None:
            continue
        try:
            node.external_hashes[pname] = fh.hash_path(path)
        except FileNotFoundError:
            raise ConfigError(f"config error: {node.name}.{pname}: file not found: {path}") from None
        params[pname] = {"sha256": node.external_hashes[pname]}
    try:
        what = {"engine": engine, "stage": node.name, "impl": si.impl,
                "code": fingerprint(si.module, si.fn.__name__), "version": si.version,
                "params": params, "chunk": cfg.chunk if (si.per_frame or si.streaming) else None,
                "window": si.window_of(c), "delta": {k: list(v) for k, v in si.delta.items()}}
        if si.settle:     # settled values differ from fresh ones (within the tolerances)
            what["settle"] = sorted(si.settle.items()) if cfg.settle else None
        # identity: the same computation on other data (other inputs, other contents of
        # its external files): what chunk reuse and settle take a previous artifact from
        node.identity = tokenize({**what, "params": plain})[:32]
        return tokenize({**what, "inputs": {role: done[up].key
                                            for role, up in node.inputs.items()}})[:32]
    except UnhashableError as e:
        raise ConfigError(f"config error: {node.name}: {e}") from None


def state_of(p: Plan, name: str) -> dict:
    """done / partial (n of m chunks) / stale (other keys exist) / missing, with size, seconds."""
    node = p.nodes[name]
    art = p.store.artifact(name, node.key)
    if art.is_done():
        info = art.done_info()        # the size finalize recorded: no walk of the tree
        size = info.get("bytes")
        return {"state": "done", "seconds": info.get("seconds"),
                "size": art.size_bytes() if size is None else size}
    if art.exists():
        chunks = art.chunks_done()
        m = (art.plan_info() or {}).get("n_chunks", "?")
        secs = sum(c.get("seconds", 0) for c in chunks.values())
        return {"state": f"partial {len(chunks)}/{m}", "seconds": secs, "size": art.size_bytes()}
    if p.store.stage_keys(name):
        return {"state": "stale", "seconds": None, "size": 0}
    return {"state": "missing", "seconds": None, "size": 0}
