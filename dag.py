"""The wristflow engine: stage registry, keys, config validation, planning and execution.

A stage is a pure function registered with `@stage(...)`. Its key is a hash of the stage name,
the implementation name, the normalised source of its module (and of the project modules it
imports) plus an explicit version, its parameters, its input artifacts' keys and the content
hash of its external files. Only stages whose key has no complete artifact run.

This module imports no stage implementation's heavy dependencies: a no-op `flow run` reads
done-markers and nothing else. The click CLI lives in `cli.py`.
"""

from __future__ import annotations

import ast
import dataclasses
import importlib
import importlib.util
import inspect
import json
import os
import re
import sys
import threading
import time
import traceback
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from store import ArraySpec, FileHashCache, Store, tokenize
from store.hashing import UnhashableError

ENGINE_VERSION = 1
BUILTIN_MODULES = ("stages.scene", "stages.video", "stages.splat")
PROJECT_PACKAGES = ("stages", "store")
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
@dataclass
class StageImpl:
    stage: str
    impl: str
    fn: Callable
    config: type  # pydantic model class (extra="forbid")
    outputs: dict[str, OutSpec]
    per_frame: bool
    inputs: Callable[[Any], dict[str, str]]  # cfg -> {role: upstream stage}
    prepare: Callable | None  # (cfg, **inputs) -> {"dims": {...}, "attrs": {...}}
    external: Callable[[Any], dict[str, str]]  # cfg -> {param name: path}; hashed by content
    files: tuple[str, ...]
    exports: Callable[[Any], dict[str, str]]  # cfg -> {file name: destination path}
    nokey: tuple[str, ...]  # params that don't change the result (e.g. export paths)
    version: int
    streaming: bool  # whole-clip generator yielding (t0, t1, arrays)
    available: Callable[[], str | None]  # None if usable, else why not
    module: str = ""

    @property
    def label(self) -> str:
        return f"{self.stage}:{self.impl}"


@dataclass
class StageDef:
    name: str
    order: int
    impls: dict[str, StageImpl] = field(default_factory=dict)
    default: str | None = None
    auto: bool = True  # run in a full `flow run` even when nothing depends on it
    doc: str = ""


REGISTRY: dict[str, StageDef] = {}
_REG_LOCK = threading.RLock()


def _const(v):
    return lambda *_a, **_k: v


def stage(name: str, *, impl: str = "default", config: type | None = None,
          outputs: dict[str, str] | None = None, per_frame: bool = False,
          inputs: dict[str, str] | Callable | None = None, prepare: Callable | None = None,
          external: Callable | None = None, files: tuple[str, ...] = (),
          exports: Callable | None = None, nokey: tuple[str, ...] = (), version: int = 1,
          default: bool = False, auto: bool = True, streaming: bool = False,
          available: Callable | None = None):
    """Register `fn` as implementation `impl` of stage `name`.

    outputs: {name: "dtype[dims] units"}; per-frame stages get `t=slice(t0, t1)` and return the
    chunk of every T output (other outputs are taken from the first chunk). inputs: {role:
    stage} or a function of the config; each role arrives as a keyword argument holding an
    `Inputs` view. Stages with files get `out_dir` (a Path) to write them in.
    """
    if config is None:
        from pydantic import BaseModel, ConfigDict

        class _Empty(BaseModel):
            model_config = ConfigDict(extra="forbid")
        config = _Empty

    def deco(fn):
        inp = inputs if callable(inputs) else _const(dict(inputs or {}))
        si = StageImpl(stage=name, impl=impl, fn=fn, config=config,
                       outputs={k: OutSpec.parse(v) for k, v in (outputs or {}).items()},
                       per_frame=per_frame, inputs=inp, prepare=prepare,
                       external=external or _const({}), files=tuple(files),
                       exports=exports or _const({}), nokey=tuple(nokey), version=version,
                       streaming=streaming, available=available or _const(None),
                       module=fn.__module__)
        with _REG_LOCK:
            sd = REGISTRY.get(name)
            if sd is None:
                sd = REGISTRY[name] = StageDef(name, len(REGISTRY), auto=auto)
            sd.impls[impl] = si
            sd.auto = sd.auto and auto
            if default or sd.default is None:
                sd.default = impl
            if not sd.doc and fn.__doc__:
                sd.doc = fn.__doc__.strip().splitlines()[0]
        return fn
    return deco


def load_modules(extra: tuple[str, ...] | list[str] = ()) -> None:
    """Import the built-in stage modules, entry-point plug-ins and `extra` modules."""
    for m in BUILTIN_MODULES + tuple(extra):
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
class _StripDocstrings(ast.NodeTransformer):
    def _strip(self, node):
        self.generic_visit(node)
        body = getattr(node, "body", None)
        if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant) \
                and isinstance(body[0].value.value, str):
            node.body = body[1:] or [ast.Pass()]
        return node

    visit_Module = visit_FunctionDef = visit_AsyncFunctionDef = visit_ClassDef = _strip


_FP_MEMO: dict[tuple, str] = {}


def _module_file(modname: str) -> Path | None:
    try:
        spec = importlib.util.find_spec(modname)
    except (ImportError, ValueError):
        return None
    if spec is None or not spec.origin or not spec.origin.endswith(".py"):
        return None
    return Path(spec.origin)


def _local_imports(tree: ast.AST, modname: str, is_pkg: bool) -> set[str]:
    """Project modules imported anywhere in `tree` (inside functions too)."""
    pkg = modname if is_pkg else modname.rpartition(".")[0]
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split(".") if pkg else []
                base = base[: len(base) - (node.level - 1)] if node.level > 1 else base
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            names = [mod] + [f"{mod}.{a.name}" for a in node.names]
        else:
            continue
        for n in names:
            if n and n.split(".")[0] in PROJECT_PACKAGES:
                found.add(n)
    return found


def fingerprint(modname: str) -> str:
    """Hash of the normalised source (AST without docstrings) of a module and the project
    modules it imports, transitively. Comments and formatting don't change it."""
    seen: dict[str, str] = {}
    todo = [modname]
    while todo:
        m = todo.pop()
        if m in seen:
            continue
        path = _module_file(m)
        if path is None:
            continue
        st = path.stat()
        memo_key = (str(path), st.st_size, st.st_mtime_ns)
        cached = _FP_MEMO.get(memo_key)
        if cached is None:
            tree = ast.parse(path.read_text(), filename=str(path))
            norm = ast.dump(_StripDocstrings().visit(tree), include_attributes=False)
            deps = sorted(_local_imports(ast.parse(path.read_text()), m,
                                         path.name == "__init__.py"))
            cached = json.dumps([tokenize(norm), deps])
            _FP_MEMO[memo_key] = cached
        digest, deps = json.loads(cached)
        seen[m] = digest
        todo.extend(d for d in deps if d not in seen)
    return tokenize(seen)


# ---------------------------------------------------------------------------------------------
# configuration
# ---------------------------------------------------------------------------------------------
GLOBAL_KEYS = {"name": str, "store": str, "chunk": int, "modules": list}
GLOBAL_DEFAULTS = {"name": "run", "store": ".flow", "chunk": 8, "modules": []}


@dataclass
class Config:
    values: dict  # the merged raw config (globals and stage sections)
    source: str
    stages: dict[str, tuple[StageImpl, Any]] = field(default_factory=dict)  # name -> (impl, cfg)
    deferred: dict[str, ConfigError] = field(default_factory=dict)  # absent sections that need keys

    @property
    def store(self) -> str:
        return self.values.get("store", GLOBAL_DEFAULTS["store"])

    @property
    def chunk(self) -> int:
        return self.values.get("chunk", GLOBAL_DEFAULTS["chunk"])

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


def load_config(path: str | os.PathLike | None = None, overrides=(), *,
                values: dict | None = None) -> Config:
    """Read a YAML config (or `values`), apply `key=value` overrides, validate every section."""
    import yaml

    if values is None:
        p = Path(path) if path is not None else default_config_path()
        if not p.exists():
            raise ConfigError(f"config file not found: {p}")
        try:
            values = yaml.safe_load(p.read_text()) or {}
        except yaml.YAMLError as e:
            raise ConfigError(f"config error: {p}: not valid YAML: {str(e).splitlines()[0]}")
        source = str(p)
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
    for k, t in GLOBAL_KEYS.items():
        if k in values and not isinstance(values[k], t) or (t is int and isinstance(values.get(k), bool)):
            raise ConfigError(f"config error: {k}: expected {_type_name(t)}, got {values[k]!r}")
    if values.get("chunk", 8) < 1:
        raise ConfigError("config error: chunk: must be at least 1")
    load_modules(values.get("modules", []))
    valid = sorted(GLOBAL_KEYS) + sorted(REGISTRY)
    for k in values:
        if k not in GLOBAL_KEYS and k not in REGISTRY:
            raise ConfigError(f"config error: {k}: unknown key; valid keys: {', '.join(valid)}")
    cfg = Config(values=values, source=source)
    from pydantic import ValidationError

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
        if until not in cfg.stages:
            raise ConfigError(f"--until {until}: unknown stage; stages: {', '.join(cfg.stages)}")
        targets = [until]
    else:
        targets = [n for n in cfg.stages if REGISTRY[n].auto]
        if lenient:
            targets = [n for n in targets if not _closure(graph, [n]) & set(cfg.deferred)]
    order = _topo(graph, _closure(graph, targets))
    st = Store(store if store is not None else cfg.store)
    fh = FileHashCache(st.root / "filehash.json" if keys else None)
    nodes: dict[str, Node] = {}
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
            node.key = _node_key(node, nodes, cfg, fh)
        nodes[name] = node
    fh.save()
    return Plan(cfg, nodes, targets, st)


def _node_key(node: Node, done: dict[str, Node], cfg: Config, fh: FileHashCache) -> str:
    si, c = node.impl, node.cfg
    params = c.model_dump(mode="python")
    for k in si.nokey:
        params.pop(k, None)
    for pname, path in si.external(c).items():
        if path is None:
            continue
        try:
            node.external_hashes[pname] = fh.hash_path(path)
        except FileNotFoundError:
            raise ConfigError(f"config error: {node.name}.{pname}: file not found: {path}") from None
        params[pname] = {"sha256": node.external_hashes[pname]}
    try:
        return tokenize({
            "engine": ENGINE_VERSION, "stage": node.name, "impl": si.impl,
            "code": fingerprint(si.module), "version": si.version, "params": params,
            "inputs": {role: done[up].key for role, up in node.inputs.items()},
            "chunk": cfg.chunk if (si.per_frame or si.streaming) else None,
        })[:32]
    except UnhashableError as e:
        raise ConfigError(f"config error: {node.name}: {e}") from None


def state_of(p: Plan, name: str) -> dict:
    """done / partial (n of m chunks) / stale (other keys exist) / missing, with size, seconds."""
    node = p.nodes[name]
    art = p.store.artifact(name, node.key)
    if art.is_done():
        info = art.done_info()
        return {"state": "done", "seconds": info.get("seconds"), "size": art.size_bytes()}
    if art.exists():
        plan_info = art.plan_info() or {}
        n = len(art.chunks_done())
        m = plan_info.get("n_chunks", "?")
        secs = sum(c.get("seconds", 0) for c in art.chunks_done().values())
        return {"state": f"partial {n}/{m}", "seconds": secs, "size": art.size_bytes()}
    if p.store.stage_keys(name):
        return {"state": "stale", "seconds": None, "size": 0}
    return {"state": "missing", "seconds": None, "size": 0}


# ---------------------------------------------------------------------------------------------
# execution
# ---------------------------------------------------------------------------------------------
class Inputs:
    """A read view of one upstream artifact: `view["frames"]` is a lazy zarr array."""

    def __init__(self, store: Store, stage_name: str, key: str):
        self.stage, self.key = stage_name, key
        self.artifact = store.artifact(stage_name, key)
        self._group = None

    @property
    def group(self):
        if self._group is None:
            self._group = self.artifact.group("r")
        return self._group

    def __getitem__(self, name: str):
        return self.group[name]

    def __contains__(self, name: str) -> bool:
        return name in self.artifact.done_info().get("outputs", [])

    @property
    def attrs(self) -> dict:
        return dict(self.group.attrs)

    def file(self, name: str) -> Path:
        return self.artifact.dir / "files" / name


def _bind_dims(si: StageImpl, views: dict[str, Inputs]) -> dict[str, int]:
    dims: dict[str, int] = {}
    for v in views.values():
        for name in v.artifact.done_info().get("outputs", []):
            arr = v[name]
            for d, n in zip(arr.attrs.get("dims", []), arr.shape):
                if not d.isdigit():
                    dims.setdefault(d, int(n))
    return dims


def _specs(si: StageImpl, dims: dict[str, int], chunk: int) -> list[ArraySpec]:
    out = []
    for name, o in si.outputs.items():
        try:
            shape = tuple(int(d) if d.isdigit() else dims[d] for d in o.dims)
        except KeyError as e:
            raise FlowError(f"stage {si.stage}: cannot size output {name!r}: axis {e} unknown")
        out.append(ArraySpec(name, o.dtype, shape, o.dims, o.units,
                             chunk if o.per_t else None))
    return out


def _open_inputs(store: Store, input_keys: dict[str, tuple[str, str]]) -> dict[str, Inputs]:
    return {role: Inputs(store, s, k) for role, (s, k) in input_keys.items()}


def _run_chunk(payload: dict) -> int:
    """One frame chunk of a per-frame stage; runs on a dask worker (thread or process)."""
    load_modules(payload["modules"])
    si = REGISTRY[payload["stage"]].impls[payload["impl"]]
    cfg = si.config.model_validate(payload["cfg"])
    store = Store(payload["store"])
    art = store.artifact(payload["stage"], payload["key"])
    views = _open_inputs(store, payload["inputs"])
    t0, t1, idx = payload["t0"], payload["t1"], payload["index"]
    start = time.perf_counter()
    out = si.fn(cfg=cfg, t=slice(t0, t1), **views)
    arrays = {k: v for k, v in out.items() if k in si.outputs and (si.outputs[k].per_t or idx == 0)}
    missing = [k for k, o in si.outputs.items() if k not in arrays and (o.per_t or idx == 0)]
    if missing:
        raise FlowError(f"stage {si.stage}: chunk {idx} did not return {missing}")
    art.write_chunk(idx, t0, t1, arrays, time.perf_counter() - start)
    return t1 - t0


@dataclass
class RunResult:
    manifest: dict
    ran: list[str]
    cached: list[str]
    manifest_path: Path | None = None


class _Progress:
    def __init__(self, quiet: bool):
        self.quiet = quiet

    def bar(self, name: str, total: int, unit: str = "frame"):
        from tqdm import tqdm

        return tqdm(total=total, desc=f"{name:>10}", unit=unit, file=sys.stderr,
                    disable=self.quiet, leave=True, dynamic_ncols=True, mininterval=0.2)

    def log(self, msg: str) -> None:
        if not self.quiet:
            print(msg, file=sys.stderr)


def run(p: Plan, *, force: str | None = None, workers: int | None = None,
        scheduler: str | None = None, quiet: bool = False, lock_timeout: float | None = None,
        argv: list[str] | None = None, nested: bool = False) -> RunResult:
    """Execute a plan: every needed stage without a complete artifact runs, in graph order."""
    if force is not None and force not in p.nodes:
        raise ConfigError(f"--force {force}: not in this run's stages: {', '.join(p.nodes)}")
    forced = p.downstream(force) & set(p.nodes) if force else set()
    run_id = uuid.uuid4().hex[:8]
    prog = _Progress(quiet)
    workers = workers or os.cpu_count() or 1
    manifest = {"run": run_id, "started": time.time(), "config_source": p.config.source,
                "config": p.config.resolved(), "argv": argv or [], "targets": p.targets,
                "force": force, "workers": workers, "scheduler": scheduler or "threads",
                "order": list(p.nodes), "stages": {}}
    ran, cached = [], []
    client = None
    try:
        for name, node in p.nodes.items():
            rec = _run_node(p, node, name in forced, workers, scheduler, prog, run_id,
                            lock_timeout, nested, client_box := {"client": client})
            client = client_box["client"]
            manifest["stages"][name] = rec
            (ran if rec["status"] != "cached" else cached).append(name)
            _export(p, node, prog)
    finally:
        manifest["finished"] = time.time()
        manifest["seconds"] = manifest["finished"] - manifest["started"]
        path = p.store.write_manifest(run_id, manifest)
        if client is not None:
            client.close()
    return RunResult(manifest, ran, cached, path)


def _run_node(p: Plan, node: Node, forced: bool, workers: int, scheduler: str | None,
              prog: _Progress, run_id: str, lock_timeout, nested: bool, client_box) -> dict:
    from store import ArtifactLock, LockTimeout

    art = p.store.artifact(node.name, node.key)
    base = {"impl": node.impl.impl, "key": node.key,
            "inputs": {r: p.nodes[u].key for r, u in node.inputs.items()},
            "external": node.external_hashes}
    if art.is_done() and not forced:
        return {**base, "status": "cached", "seconds": 0.0}
    lock = ArtifactLock(art.lock_path(), run_id, timeout=lock_timeout, on_wait=prog.log)
    try:
        lock.acquire()
    except LockTimeout as e:
        raise FlowError(str(e)) from None
    with lock:
        if art.is_done() and not forced:  # another run finished it while we waited
            return {**base, "status": "cached", "seconds": 0.0}
        if forced:
            art.reset()
        t_start = time.perf_counter()
        input_keys = {role: (up, p.nodes[up].key) for role, up in node.inputs.items()}
        views = _open_inputs(p.store, input_keys)
        si = node.impl
        attrs = {"stage": node.name, "impl": si.impl, "key": node.key,
                 "params": node.cfg.model_dump(mode="json"), "inputs": base["inputs"],
                 "external": node.external_hashes}
        try:
            if si.per_frame:
                status, nrun = _exec_per_frame(p, node, art, views, input_keys, attrs, workers,
                                               scheduler, prog, nested, client_box)
            else:
                status, nrun = _exec_whole(p, node, art, views, attrs, prog)
        except FlowError:
            raise
        except (ValueError, FileNotFoundError, OSError) as e:
            if os.environ.get("FLOW_DEBUG"):
                traceback.print_exc()
            raise FlowError(f"stage {node.name} ({si.impl}): {e}") from e
        seconds = time.perf_counter() - t_start
        art.finalize(attrs, seconds)
    return {**base, "status": "forced" if forced else status, "seconds": seconds,
            "chunks_run": nrun}


def _prep(si: StageImpl, cfg, views) -> dict:
    if si.prepare is not None:
        return si.prepare(cfg, **views) or {}
    return {"dims": _bind_dims(si, views), "attrs": {}}


def _exec_per_frame(p, node, art, views, input_keys, attrs, workers, scheduler, prog, nested,
                    client_box):
    si = node.impl
    prep = _prep(si, node.cfg, views)
    dims = prep.get("dims", {})
    if "T" not in dims:
        raise FlowError(f"stage {node.name}: per-frame stage has no T axis to map over")
    attrs.update(prep.get("attrs", {}))
    T, chunk = dims["T"], p.config.chunk
    bounds = [(i, t0, min(T, t0 + chunk)) for i, t0 in enumerate(range(0, T, chunk))]
    resumed = art.prepare(_specs(si, dims, chunk), attrs, len(bounds))
    done = art.chunks_done() if resumed else {}
    todo = [b for b in bounds if b[0] not in done]
    status = "resumed" if done else "ran"
    if done:
        prog.log(f"{node.name}: resuming at chunk {todo[0][0] if todo else len(bounds)} "
                 f"({len(done)} of {len(bounds)} chunks already done)")
    payloads = [{"modules": list(p.config.values.get("modules", [])), "stage": node.name,
                 "impl": si.impl, "cfg": node.cfg.model_dump(mode="python"),
                 "store": str(p.store.root), "key": node.key, "inputs": input_keys,
                 "index": i, "t0": t0, "t1": t1} for i, t0, t1 in todo]
    bar = prog.bar(node.name, T)
    bar.update(T - sum(t1 - t0 for _, t0, t1 in todo))
    try:
        if not payloads:
            pass
        elif scheduler:
            _run_distributed(payloads, scheduler, bar, client_box)
        elif nested or workers == 1 or len(payloads) == 1:
            for pl in payloads:
                bar.update(_run_chunk(pl))
        else:
            _run_threaded(payloads, workers, bar)
    finally:
        bar.close()
    return status, len(payloads)


def _run_threaded(payloads, workers, bar):
    import dask
    from dask.callbacks import Callback

    lock = threading.Lock()

    class _Bar(Callback):
        def _posttask(self, key, result, dsk, state, worker_id):
            if isinstance(result, int):
                with lock:
                    bar.update(result)

    tasks = [dask.delayed(_run_chunk, pure=False)(pl) for pl in payloads]
    with _Bar():
        dask.compute(*tasks, scheduler="threads", num_workers=workers)


def _run_distributed(payloads, address, bar, client_box):
    from distributed import Client, as_completed

    if client_box.get("client") is None:
        try:
            client_box["client"] = Client(address, timeout="10s")
        except OSError as e:
            raise FlowError(f"cannot reach dask scheduler at {address}: {e}") from None
    client = client_box["client"]
    futures = client.map(_run_chunk, payloads, pure=False)
    for fut in as_completed(futures):
        bar.update(fut.result())


def _exec_whole(p, node, art, views, attrs, prog):
    si = node.impl
    chunk = p.config.chunk
    kwargs = dict(views)
    if si.files:
        kwargs["out_dir"] = None  # filled below once the artifact folder exists
    if si.streaming:
        prep = _prep(si, node.cfg, views)
        dims = prep.get("dims", {})
        attrs.update(prep.get("attrs", {}))
        specs = _specs(si, dims, chunk)
        T = dims.get("T", 0)
        n_chunks = max(1, -(-T // chunk))
        resumed = art.prepare(specs, attrs, n_chunks)
        done = art.chunks_done() if resumed else {}
        if si.files:
            kwargs["out_dir"] = art.files_dir()
        bar = prog.bar(node.name, T)
        g = art.group("r+")
        try:
            for i, (t0, t1, arrays) in enumerate(si.fn(cfg=node.cfg, chunk=chunk, **kwargs)):
                if i not in done:
                    art.write_chunk(i, t0, t1, arrays, 0.0, group=g)
                bar.update(t1 - t0)
        finally:
            bar.close()
        return ("resumed" if done else "ran"), n_chunks - len(done)
    bar = prog.bar(node.name, 1, unit="step")
    try:
        return _exec_whole_once(p, node, art, attrs, kwargs, bar)
    finally:
        bar.close()


def _exec_whole_once(p, node, art, attrs, kwargs, bar):
    si, chunk = node.impl, p.config.chunk
    import shutil
    import tempfile

    import numpy as np

    tmp_files = None
    if si.files:
        (p.store.root / "tmp").mkdir(parents=True, exist_ok=True)
        tmp_files = Path(tempfile.mkdtemp(prefix=f"{node.name}-", dir=p.store.root / "tmp"))
        kwargs["out_dir"] = tmp_files
    try:
        start = time.perf_counter()
        out = si.fn(cfg=node.cfg, **kwargs) or {}
        attrs.update(out.pop("attrs", {}))
        arrays = {k: np.asarray(v) for k, v in out.items()}
        missing = set(si.outputs) - set(arrays)
        if missing:
            raise FlowError(f"stage {node.name}: did not return outputs {sorted(missing)}")
        dims: dict[str, int] = {}
        for k, o in si.outputs.items():
            a = arrays[k]
            if a.ndim != len(o.dims):
                raise FlowError(f"stage {node.name}: output {k} has {a.ndim} axes, declared "
                                f"{len(o.dims)} ({' '.join(o.dims)})")
            for d, n in zip(o.dims, a.shape):
                dims.setdefault(d, n)
        art.prepare(_specs(si, dims, chunk), attrs, 1)
        if tmp_files is not None:
            shutil.move(str(tmp_files), str(art.dir / "files"))
            tmp_files = None
        art.write_chunk(0, 0, dims.get("T", 1), {k: arrays[k] for k in si.outputs},
                        time.perf_counter() - start)
    finally:
        if tmp_files is not None:
            shutil.rmtree(tmp_files, ignore_errors=True)
    bar.update(1)
    return "ran", 1


def _export(p: Plan, node: Node, prog: _Progress) -> None:
    """Copy a stage's file outputs to the destinations its config names (outside the store)."""
    import shutil

    exports = node.impl.exports(node.cfg)
    if not exports:
        return
    art = p.store.artifact(node.name, node.key)
    hashes = art.done_info().get("file_hash", {})
    fh = FileHashCache(None)
    for fname, dest in exports.items():
        if not dest:
            continue
        src = art.dir / "files" / fname
        d = Path(dest)
        if d.exists() and fh.hash_path(d) == hashes.get(fname):
            continue
        d.parent.mkdir(parents=True, exist_ok=True)
        tmp = d.with_name(f".{d.name}.partial")
        shutil.copyfile(src, tmp)
        os.replace(tmp, d)
        prog.log(f"{node.name}: wrote {d}")


# ---------------------------------------------------------------------------------------------
# sweeps
# ---------------------------------------------------------------------------------------------
def _substitute(obj, mapping: dict[str, str]):
    if isinstance(obj, str):
        for k, v in mapping.items():
            obj = obj.replace("{" + k + "}", v)
        return obj
    if isinstance(obj, dict):
        return {k: _substitute(v, mapping) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_substitute(v, mapping) for v in obj]
    return obj


def sweep_points(spec: dict, base_dir: Path) -> list[tuple[str, dict]]:
    """Expand a sweep spec into (point name, config values) pairs: the product of `grid` lists.

    spec keys: base (config path relative to the sweep file; default the demo), set (fixed
    overrides), grid ({dotted key: [values]}), until, store. Strings may use {point}, {index}.
    """
    import itertools

    import yaml

    allowed = {"base", "set", "grid", "until", "store"}
    for k in spec:
        if k not in allowed:
            raise ConfigError(f"sweep error: {k}: unknown key; valid keys: {', '.join(sorted(allowed))}")
    grid = spec.get("grid") or {}
    if not isinstance(grid, dict) or not all(isinstance(v, list) and v for v in grid.values()):
        raise ConfigError("sweep error: grid: expected a mapping of dotted keys to non-empty lists")
    base = spec.get("base")
    base_path = (base_dir / base) if base else default_config_path()
    if not base_path.exists():
        raise ConfigError(f"sweep error: base: config not found: {base_path}")
    base_values = yaml.safe_load(base_path.read_text()) or {}
    for k, v in (spec.get("set") or {}).items():
        _apply_set(base_values, k, v)
    if spec.get("store"):
        base_values["store"] = spec["store"]
    keys = list(grid)
    points = []
    for i, combo in enumerate(itertools.product(*(grid[k] for k in keys))):
        values = json.loads(json.dumps(base_values))
        for k, v in zip(keys, combo):
            _apply_set(values, k, v)
        name = ",".join(f"{k}={v}" for k, v in zip(keys, combo)) or "base"
        slug = re.sub(r"[^A-Za-z0-9._=-]+", "_", name.replace(",", "__").replace("=", "-"))
        points.append((name, _substitute(values, {"point": slug, "index": str(i)})))
    return points


def run_sweep(path: Path, *, store: str | None = None, parallel: int = 2,
              quiet: bool = False) -> tuple[list[list[str]], int]:
    """Run every point of a sweep over one store, `parallel` points at a time on dask threads.

    Stages shared by several points have one key and so run once (the others wait on the
    artifact lock, then reuse it); a stopped sweep resumes from the store. Returns the summary
    table rows and the number of failed points.
    """
    import dask
    import yaml

    try:
        spec = yaml.safe_load(Path(path).read_text()) or {}
    except yaml.YAMLError as e:
        raise ConfigError(f"sweep error: {path}: not valid YAML: {str(e).splitlines()[0]}")
    points = sweep_points(spec, Path(path).resolve().parent)
    configs = [(name, load_config(values=v)) for name, v in points]  # validate all up front
    until = spec.get("until")
    from tqdm import tqdm

    bar = tqdm(total=len(configs), desc="     sweep", unit="point", file=sys.stderr,
               disable=quiet)
    lock = threading.Lock()

    def one(name, cfg):
        t = time.perf_counter()
        try:
            p = plan(cfg, until=until, store=store)
            res = run(p, workers=1, quiet=True, nested=True, argv=["sweep", str(path), name])
            outs = [d for n in p.nodes.values() for d in n.impl.exports(n.cfg).values() if d]
            row = [name, "ok", str(len(res.ran)), str(len(res.cached)),
                   f"{time.perf_counter() - t:.1f}", " ".join(outs)]
        except FlowError as e:
            row = [name, f"failed: {e}", "", "", f"{time.perf_counter() - t:.1f}", ""]
        with lock:
            bar.update(1)
        return row

    tasks = [dask.delayed(one, pure=False)(n, c) for n, c in configs]
    rows = list(dask.compute(*tasks, scheduler="threads", num_workers=parallel))
    bar.close()
    return rows, sum(1 for r in rows if r[1] != "ok")
