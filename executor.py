"""Execution of a plan (see dag.py): per-frame stages over frame chunks on dask (threads, or a
dask.distributed cluster), whole-clip stages once, streaming stages chunk by chunk; run
manifests; exports of file outputs; sweeps of many keyed runs over one store.

Every stage runs under its artifact's lock, writes its chunks, and is marked done only after
the data is on disk, so a killed run resumes at its first incomplete chunk.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import sys
import threading
import time
import traceback
import uuid
from dataclasses import dataclass
from pathlib import Path

from dag import (REGISTRY, ConfigError, FlowError, Node, Plan, StageImpl, SweepSpec, Unchanged,
                 _apply_set,
                 _model_error,
                 default_config_path, load_config, load_modules, plan, read_yaml)
from store import ArraySpec, FileHashCache, LockTimeout, Store
from store.artifact import frames_per_chunk

MEMO = "memo"        # an artifact's folder of memoised sub-computations (store/memo.py)


class Inputs:
    """A read view of one upstream artifact: `view["frames"]` is a lazy zarr array. reads:
    the outputs whose values may be read (None: all); the others come as `Described`."""

    def __init__(self, store: Store, stage_name: str, key: str,
                 reads: tuple[str, ...] | None = None, reader: str = ""):
        self.stage, self.key = stage_name, key
        self.artifact = store.artifact(stage_name, key)
        self._group = None
        self.reads, self.reader = reads, reader

    @property
    def group(self):
        if self._group is None:
            self._group = self.artifact.group("r")
        return self._group

    def __getitem__(self, name: str):
        arr = self.group[name]
        if self.reads is not None and name not in self.reads:
            return Described(arr, f"{self.reader}: reads {self.stage}.{name}'s values but "
                                  f"declares reads {{{self.stage!r}: {self.reads!r}}} for "
                                  f"that input; name it there")
        return arr

    def __contains__(self, name: str) -> bool:
        return name in self.artifact.done_info().get("outputs", [])

    @property
    def attrs(self) -> dict:
        a = dict(self.group.attrs)
        if self.reads is None:
            return a
        said = attr_names(self.reads)
        return _DeclaredAttrs({k: v for k, v in a.items() if k in said}, set(a) - said, self)

    def file(self, name: str) -> Path:
        """A local path of the file output `name` (downloaded from a remote store)."""
        return self.artifact.file_path(name)


def attr_names(reads: tuple[str, ...]) -> set[str]:
    """The attrs a `reads` entry of one role names ("@name")."""
    return {n[1:] for n in reads if n.startswith("@")}


class _DeclaredAttrs(dict):
    """An input's attrs as a stage that declared `reads` for it sees them: the declared ones;
    asking for another that the input has raises (it is not in the chunk signatures)."""

    def __init__(self, declared: dict, others: set, view: "Inputs"):
        super().__init__(declared)
        self._others, self._view = others, view

    def _check(self, k):
        if k in self._others:
            v = self._view
            raise FlowError(f"{v.reader}: reads {v.stage}'s attr {k!r} but declares reads "
                            f"{{{v.stage!r}: {v.reads!r}}} for that input; name it there as "
                            f"'@{k}'")

    def __getitem__(self, k):
        self._check(k)
        return super().__getitem__(k)

    def get(self, k, default=None):
        self._check(k)
        return super().get(k, default)

    def __contains__(self, k):
        self._check(k)
        return super().__contains__(k)


class Described:
    """An input array a per-frame stage declared it does not read (`reads`): its shape, dtype,
    chunks and attrs, and an error for its values (they are not in the chunk signatures)."""

    def __init__(self, arr, why: str):
        self.shape, self.dtype, self.chunks = tuple(arr.shape), arr.dtype, arr.chunks
        self.ndim, self.attrs, self._why = len(self.shape), arr.attrs, why

    def __getitem__(self, _sel):
        raise FlowError(self._why)

    def __array__(self, *_a, **_k):
        raise FlowError(self._why)


def _open_inputs(store: Store, input_keys: dict[str, tuple[str, str]],
                 si: StageImpl | None = None) -> dict[str, Inputs]:
    reads = (si.reads if si is not None and si.per_frame else None) or {}
    who = f"stage {si.stage}/{si.impl}" if si is not None else ""
    return {role: Inputs(store, s, k, reads.get(role), who)
            for role, (s, k) in input_keys.items()}


def _bind_dims(views: dict[str, Inputs]) -> dict[str, int]:
    """Axis sizes named by the inputs' arrays (e.g. T, H, W of decode.frames)."""
    dims: dict[str, int] = {}
    for v in views.values():
        for name in v.artifact.done_info().get("outputs", []):
            arr = v[name]
            for d, n in zip(arr.attrs.get("dims", []), arr.shape):
                if not d.isdigit():
                    dims.setdefault(d, int(n))
    return dims


def _specs(si: StageImpl, dims: dict[str, int], chunk: int,
           views: dict[str, "Inputs"]) -> list[ArraySpec]:
    out = []
    for name, o in si.outputs.items():
        try:
            shape = tuple(int(d) if d.isdigit() else dims[d] for d in o.dims)
        except KeyError as e:
            raise FlowError(f"stage {si.stage}: cannot size output {name!r}: axis {e} unknown")
        base = None
        if name in si.delta:                       # stored as its XOR with an input array
            role, src = si.delta[name]
            v = views.get(role)
            arr = v[src] if v is not None and src in v else None
            if arr is None or tuple(arr.shape) != shape or str(arr.dtype) != o.dtype:
                raise FlowError(f"stage {si.stage}/{si.impl}: output {name} is declared a delta "
                                f"of {role}.{src}, which is not an input array of "
                                f"{o.dtype}{list(shape)}")
            base = (v.stage, v.key, src)
        ct = frames_per_chunk(shape, o.dtype, chunk) if o.per_t else None
        if base is not None:          # stored XOR its base: chunked as the base is
            ct = v[src].chunks[0]
        out.append(ArraySpec(name, o.dtype, shape, o.dims, o.units, ct, base))
    return out


def _prepare(si: StageImpl, cfg, views) -> dict:
    """{"dims": axis sizes, "attrs": metadata} from the stage's prepare() or its inputs."""
    if si.prepare is not None:
        return si.prepare(cfg, **views) or {}
    return {"dims": _bind_dims(views), "attrs": {}}


def _wants(fn) -> set[str]:
    """Which of the engine's helpers (`log`, `progress`, `attrs`, `previous`, `memo`) a stage
    takes."""
    import inspect

    try:
        params = inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return set()
    return {n for n in ("log", "progress", "attrs", "previous", "memo") if n in params}


class StageLog:
    """What the engine hands a stage as `log`: one line per call, prefixed with the stage's
    name, on stderr unless the run is quiet, and kept (attrs["log"] of the artifact)."""

    def __init__(self, stage_name: str, emit):
        self.stage, self.lines, self._emit = stage_name, [], emit  # emit: None when quiet
        self._lock = threading.Lock()

    def __call__(self, msg: str) -> None:
        line = " ".join(str(msg).split())
        with self._lock:
            self.lines.append(line)
        if self._emit is not None:
            self._emit(f"{self.stage}: {line}")


class StageProgress:
    """What the engine hands a whole-clip stage as `progress`: `progress(total, what)` opens a
    bar under the stage's own (hidden when quiet) and returns its `update(n=1)`."""

    def __init__(self, stage_name: str, quiet: bool):
        self.stage, self.quiet, self.bars = stage_name, quiet, []

    def __call__(self, total: int, what: str = ""):
        from tqdm import tqdm

        desc = f"{self.stage} ({what})" if what else self.stage
        bar = tqdm(total=int(total), desc=desc, unit="frame", file=sys.stderr,
                   disable=self.quiet, leave=False, dynamic_ncols=True, mininterval=0.2)
        self.bars.append(bar)
        return lambda n=1: bar.update(n)

    def close(self) -> None:
        for b in self.bars:
            b.close()
        self.bars = []


def _run_chunk(payload: dict) -> int:
    """One frame chunk of a per-frame stage; runs on a dask worker (thread or process)."""
    load_modules(payload["modules"])
    si = REGISTRY[payload["stage"]].impls[payload["impl"]]
    cfg = si.config.model_validate(payload["cfg"])
    store = Store(payload["store"])
    art = store.artifact(payload["stage"], payload["key"])
    views = _open_inputs(store, payload["inputs"], si)
    t0, t1, idx = payload["t0"], payload["t1"], payload["index"]
    start = time.perf_counter()
    extra, wants = {}, _wants(si.fn)
    if "log" in wants:
        quiet = payload.get("quiet", False)
        extra["log"] = StageLog(payload["stage"],
                                None if quiet else (lambda line: print(line, file=sys.stderr)))
    if "progress" in wants:  # per-frame progress is the engine's bar of chunks
        extra["progress"] = lambda total, what="": (lambda n=1: None)
    if "attrs" in wants:     # what the stage's prepare() found about the whole clip
        extra["attrs"] = art.attrs()
    out = si.fn(cfg=cfg, t=slice(t0, t1), **views, **extra)
    wanted = [k for k, o in si.outputs.items() if o.per_t or idx == 0]
    missing = [k for k in wanted if k not in out]
    if missing:
        raise FlowError(f"stage {si.stage}: chunk {idx} did not return {missing}")
    extra = {"sig": payload["sig"]} if payload.get("sig") else None
    arrays, linked = {}, {}
    for k in wanted:
        v = out[k]
        if isinstance(v, Unchanged):       # the input's frames: links, not a copy
            parts = art.link_chunk(v.view.artifact, v.name, k, idx, t0, t1)
            if parts is not None:
                linked[k] = parts
                continue
            v = v.view[v.name][t0:t1]
        arrays[k] = v
    art.write_chunk(idx, t0, t1, arrays, time.perf_counter() - start, extra=extra,
                    linked=linked)
    return t1 - t0


# ---------------------------------------------------------------------------------------------
# chunk reuse: a per-frame stage with a declared window whose key changed only because its
# inputs changed in some frames recomputes only the chunks whose inputs changed
# ---------------------------------------------------------------------------------------------
def chunk_signatures(p: Plan, node: Node, bounds, prepared: dict | None = None
                     ) -> dict[int, str] | None:
    """Per chunk i of `bounds` [(i, t0, t1)] (every chunk of the clip: the last one ends at
    T, which footprints read), a digest of everything the chunk's outputs may depend on: for
    each input, the content hashes of its T outputs' zarr chunks that overlap [t0 - window,
    t1 + window) (or the stage's footprint for it), of its other outputs, and of the attrs
    its stage wrote; and the attrs the stage's own prepare() gave (clip-level facts its
    chunks read). None when
    the stage declares no window or an input lacks per-chunk hashes (not done, or from before
    they were kept)."""
    from store import tokenize

    if node.impl.reach_of(node.cfg) is None or not node.impl.per_frame:
        return None
    reads = node.impl.reads or {}
    ins = []
    for role, up in sorted(node.inputs.items()):
        art = p.store.artifact(up, p.nodes[up].key)
        if not art.is_done():
            return None
        markers = art.chunks_done()
        tables = art.part_hashes(markers)
        arrays = (art.plan_info() or {"arrays": []})["arrays"]
        whole = {}
        if role in reads:      # only what it reads; the others' shapes (its outputs' sizes)
            tables = {n: v for n, v in tables.items() if n in reads[role]}
            whole["(shapes)"] = [[a[0], a[1], a[2]] for a in arrays if a[0] not in reads[role]]
        if any(ps is None for _c, ps in tables.values()):
            return None                            # no per-chunk hashes: no reuse
        for name, _dt, _shape, dims, _u, _ct in arrays:
            if dims[:1] != ["T"] and (role not in reads or name in reads[role]):
                whole[name] = next((m["hashes"][name] for m in markers.values()
                                    if name in m.get("hashes", {})), None)
        only = attr_names(reads[role]) if role in reads else None
        ins.append((role, tables, sorted(whole.items()), _stage_attrs(art, only)))
    if prepared:
        ins.append(("(prepared)", {}, [], tokenize(prepared)))
    if node.external_hashes:            # the contents of the files the stage reads itself
        ins.append(("(external)", {}, sorted(node.external_hashes.items()), ""))
    out = {}
    T = max((t1 for _i, _t0, t1 in bounds), default=0)
    si = node.impl
    for i, t0, t1 in bounds:
        sig = []
        for role, tables, whole, attrs in ins:
            lo, hi = si.span_of(node.cfg, t0, t1, T, role) if role in node.inputs else (0, 0)
            sig.append([role, {n: ps[lo // c:-(-hi // c)] for n, (c, ps) in tables.items()},
                        whole, attrs])
        out[i] = tokenize(sig)
    return out


# what the engine writes into an artifact's attrs; the rest came from the stage (e.g. place's
# proxy) and is read by stages downstream, so it enters chunk signatures
_ENGINE_ATTRS = {"stage", "impl", "key", "identity", "params", "inputs", "external",
                 "content_hash", "file_hash", "seconds", "finished", "log", "settled"}


def _within(a, b, tol: float) -> bool:
    """a and b (same shape and dtype) agree within tol: the same NaNs and infinities,
    |a - b| <= tol elsewhere (integers and booleans: equal, or within tol). One comparison
    pass over the arrays; only the elements that differ are looked at further."""
    import numpy as np

    ne = np.not_equal(a, b)                 # NaN != NaN: a NaN pair is looked at below
    if not ne.any():
        return True
    x, y = a[ne], b[ne]
    if a.dtype.kind in "fc":
        # at float32 at least (a difference of close floats is exact there: Sterbenz)
        wide = np.promote_types(a.dtype, np.float32)
        x, y = x.astype(wide, copy=False), y.astype(wide, copy=False)
        with np.errstate(invalid="ignore", over="ignore"):
            ok = (np.abs(x - y) <= tol) | (np.isnan(x) & np.isnan(y))
        return bool(ok.all())
    if a.dtype.kind in "iub":
        return bool(np.all(np.abs(x.astype(np.int64) - y.astype(np.int64)) <= tol))
    return False


def _attrs_within(a, b, rtol: float) -> bool:
    """Two attrs trees agree: same structure and values, numbers within rtol of each other."""
    import math
    import numbers

    if isinstance(a, bool) or isinstance(b, bool) or a is None or b is None:
        return a == b
    if isinstance(a, numbers.Real) and isinstance(b, numbers.Real):
        a, b = float(a), float(b)
        if math.isnan(a) or math.isnan(b):
            return math.isnan(a) and math.isnan(b)
        return a == b or abs(a - b) <= rtol * max(abs(a), abs(b))
    if isinstance(a, dict) and isinstance(b, dict):
        return set(a) == set(b) and all(_attrs_within(a[k], b[k], rtol) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_attrs_within(x, y, rtol) for x, y in zip(a, b))
    return a == b


def _stage_attrs(art, only: set | None = None) -> str:
    """The attrs a stage wrote that stages downstream may read (not the engine's, not those
    whose names start with "_": a stage's own bookkeeping, such as decode's source digests);
    `only`: those a reader declared (reads "@name"), where it declared reads for the input."""
    from store import tokenize

    return tokenize({k: v for k, v in sorted(art.attrs().items())
                     if k not in _ENGINE_ATTRS and not k.startswith("_")
                     and (only is None or k in only)})


def _layout(plan: dict | None) -> dict | None:
    """An artifact's plan without the keys of the artifacts its delta outputs are stored
    against: a delta's stored chunk may be taken by an artifact whose base is another key of
    the same stage, where the chunk signature vouches that the base's frames are the same."""
    if not plan or "bases" not in plan:
        return plan
    return {**plan, "bases": {n: [b[0], b[2]] for n, b in plan["bases"].items()}}


def find_donor(p: Plan, node: Node, plan_info: dict | None = None):
    """(artifact, its chunk markers) of the newest other done artifact of this stage with the
    same identity (stage, impl, code, params, chunking, window) and, given plan_info, the same
    array layout; or None: the artifact whose unchanged chunks a new key may reuse."""
    best = None
    for key in p.store.stage_keys(node.name):
        if key == node.key:
            continue
        d = p.store.artifact(node.name, key)
        try:
            info = d.done_info() if d.is_done() else None
        except (OSError, ValueError):
            info = None
        if not info or info.get("identity") != node.identity or (
                plan_info is not None and _layout(d.plan_info()) != _layout(plan_info)):
            continue
        if best is None or info.get("finished", 0) > best[1]:
            best = (d, info.get("finished", 0))
    return None if best is None else (best[0], best[0].chunks_done())


def dry_run(p: Plan, force: str | None = None) -> list[list[str]]:
    """What `flow run -n` prints: per stage, whether it is cached or would run, why, and how
    much of it: for a per-frame stage whose inputs are computed, how many chunks would run
    (their signatures against the previous artifact's); past stages that have not run yet, a
    prediction from how far a change spreads through each (a per-frame stage's window, a
    whole-clip stage's declared spread, which frames of a frames folder changed). "at most":
    a stage upstream keeps values within its precision (settle), so fewer may run."""
    forced = p.downstream(force) if force else set()
    chunk = p.config.chunk
    rows = []
    pending: set[str] = set()
    # per stage that runs: (frames whose values may change, or None for all; exact); "cached"
    change: dict[str, tuple[set[int] | None, bool] | str] = {}
    for name, node in p.nodes.items():
        art = p.store.artifact(name, node.key)
        if art.is_done() and name not in forced:
            rows.append([name, "cached", ""])
            change[name] = "cached"     # its changes: against what a stage downstream read
            continue
        pending.add(name)
        si = node.impl
        why = ("forced" if name in forced else "damaged" if art.damaged() else
               "inputs change first" if set(node.inputs.values()) & pending else
               "new key" if p.store.stage_keys(name) else "never computed")
        donor = None if name in forced else find_donor(p, node)
        T = _frames_of(donor[0]) if donor else None
        frames, exact, detail = None, True, None
        if si.per_frame and not set(node.inputs.values()) & pending:
            T = next((n for up in node.inputs.values()
                      if (n := _frames_of(p.store.artifact(up, p.nodes[up].key)))), T)
            if T:
                bounds = [(i, t0, min(T, t0 + chunk)) for i, t0 in enumerate(range(0, T, chunk))]
                prepared = None
                if si.prepare is not None and si.window is not None:
                    views = _open_inputs(p.store, {r: (up, p.nodes[up].key)
                                                   for r, up in node.inputs.items()}, si)
                    prepared = _prepare(si, node.cfg, views).get("attrs")
                sigs = chunk_signatures(p, node, bounds, prepared)
                if sigs and donor is not None:
                    run = [(t0, t1) for i, t0, t1 in bounds
                           if not ((m := donor[1].get(i)) and m.get("sig") == sigs[i])]
                    frames = {t for t0, t1 in run for t in range(t0, t1)}
                    detail = (f"{len(run)} of {len(bounds)} chunks "
                              f"({len(bounds) - len(run)} reused from {donor[0].key[:12]})")
        if detail is None:
            frames, exact, how, run = _predict(p, node, donor, change, T)
            detail = _described(si, frames, exact, how, T, chunk, donor, run)
        # a stage that settles may change fewer frames than predicted: downstream, at most
        change[name] = (frames, exact and not si.settle)
        rows.append([name, "would run", f"{why}; {detail}"])
    return rows


def _predict(p: Plan, node: Node, donor, change: dict, T: int | None):
    """(frames of `node` that may change, exact, how) before its inputs are computed: from
    its inputs' predicted changes spread by its window or declared spread; all frames when it
    has no previous artifact of its identity to reuse or compare."""
    si = node.impl
    if donor is None:
        return None, True, "no previous artifact with these parameters", None
    if not T:
        return None, True, "no frame axis", None
    if si.predict is not None and not node.inputs:
        try:
            got = si.predict(node.cfg, donor[0])
        except (OSError, ValueError):
            got = None
        return (got, True, "changed source frames" if got is not None else "its source changed",
                None)
    read = donor[0].attrs().get("inputs") or {}      # the input keys the previous one read
    ups = [_read_part(p, si, role, up,
                      (_changed_between(p, up, read.get(role), p.nodes[up].key), True)
                      if change.get(up, "cached") == "cached" else change[up])
           for role, up in node.inputs.items()]
    exact = all(e for _f, e in ups)
    if any(f is None for f, _e in ups):
        return None, exact, "an input may change every frame", None
    changed = set().union(*[f for f, _e in ups]) if ups else set()
    if not changed:
        return set(), exact, "inputs unchanged", set()
    if si.per_frame:
        if si.window is None:
            return None, exact, "no declared window", None
        # its outputs change within the window of a changed frame; but a chunk reruns where
        # its window reaches an input chunk holding one (chunk signatures see chunks)
        c, (wb, wa) = p.config.chunk, si.reach_of(node.cfg)
        # per role: its changed frames, and the chunks holding them
        by_role = [(role, f, {x // c for x in f}) for role, (f, _e) in zip(node.inputs, ups)
                   if f]

        def reaches(t0, t1):     # do frames [t0, t1) read a changed frame (chunk: held one)?
            for role, _f, held in by_role:
                lo, hi = si.span_of(node.cfg, t0, t1, T, role)
                if lo < hi and any(j in held for j in range(lo // c, (hi - 1) // c + 1)):
                    return True
            return False
        run = {i for i in range(-(-T // c)) if reaches(i * c, min(T, i * c + c))}
        if si.footprint is None:
            # frame t reads frames t - wb .. t + wa: a change at f reaches f - wa .. f + wb
            out = {t for f in changed for t in range(max(0, f - wa), min(T, f + wb + 1))}
        else:                    # frame t changes where its own footprint holds a change
            out = set()
            for t in range(T):
                for role, f, _held in by_role:
                    lo, hi = si.span_of(node.cfg, t, t + 1, T, role)
                    if any(lo <= x < hi for x in f):
                        out.add(t)
                        break
        how = f"window {wb}" if wb == wa else f"window {wb} before, {wa} after"
        return out, exact, how + (", footprint" if si.footprint is not None else ""), run
    kind, reach = si.spread(node.cfg)
    if kind == "window":
        return ({t for c in changed for t in range(max(0, c - reach), min(T, c + reach + 1))},
                exact, f"declared spread: window {reach}", None)
    if kind == "causal":
        return (set(range(max(0, min(changed) - reach), T)), exact, "declared spread: causal",
                None)
    return None, exact, "declared spread: all frames", None


def _read_part(p: Plan, si: StageImpl, role: str, up: str, got: tuple) -> tuple:
    """An input's predicted change (frames, exact) as the stage sees it: a role whose `reads`
    names none of the input's T outputs sees only its other outputs (a per-frame input
    writes them with its first chunk), so changed frames past that chunk change nothing."""
    frames, exact = got
    names = (si.reads or {}).get(role)
    if names is None or not frames:
        return got
    up_si = p.nodes[up].impl
    if any(up_si.outputs[n].per_t for n in names if n in up_si.outputs):
        return got
    if not up_si.per_frame or min(frames) < p.config.chunk:
        return None, exact
    return set(), exact


def _changed_between(p: Plan, stage: str, old_key: str | None, key: str) -> set[int] | None:
    """The frames in which artifact `key` of a stage (done) differs from `old_key` (what a
    previous artifact downstream read): from their per-chunk content hashes; None (all) where
    that cannot be told (the old one is gone, a whole output or the attrs differ)."""
    if old_key == key:
        return set()
    if old_key is None:
        return None
    a, b = p.store.artifact(stage, old_key), p.store.artifact(stage, key)
    if not (a.is_done() and b.is_done()) or _stage_attrs(a) != _stage_attrs(b):
        return None
    pa, pb = a.plan_info() or {}, b.plan_info() or {}
    if [x[:4] + x[5:] for x in pa.get("arrays", [])] != \
            [x[:4] + x[5:] for x in pb.get("arrays", [])]:
        return None
    ma, mb = a.chunks_done(), b.chunks_done()
    ta, tb = a.part_hashes(ma), b.part_hashes(mb)
    out: set[int] = set()
    for name, _dt, shape, dims, _u, _ct in pb.get("arrays", []):
        if dims[:1] != ["T"]:
            ha = next((m["hashes"].get(name) for m in ma.values() if name in m["hashes"]), 0)
            hb = next((m["hashes"].get(name) for m in mb.values() if name in m["hashes"]), 1)
            if ha != hb:
                return None
            continue
        T, (c, xa), (_c, xb) = int(shape[0]), ta[name], tb[name]
        if xa is None or xb is None:
            return None
        for j, (u, v) in enumerate(zip(xa, xb)):
            if u != v:
                out.update(range(j * c, min(T, j * c + c)))
    return out


def _described(si, frames, exact, how, T, chunk, donor, run) -> str:
    """A dry-run row's detail from a prediction (see _predict)."""
    if frames is None:
        n = "every chunk" if si.per_frame or si.streaming else "whole clip"
        return f"{n} ({how}{'; at most' if not exact else ''})"
    verb = "at most " if not exact else ""
    if si.per_frame:
        return (f"{verb}{len(run)} of {-(-T // chunk)} chunks ({how}; the rest reused from "
                f"{donor[0].key[:12]})")
    what = (f"frames {min(frames)}..{max(frames)} may change" if frames else
            "no frame changes")
    return f"whole clip; {verb}{what} ({how})"


def _frames_of(art) -> int | None:
    """Frames an artifact covers: the length of its first output along T (None: no T)."""
    for _name, _dtype, shape, dims, _units, _ct in (art.plan_info() or {}).get("arrays", []):
        if dims[:1] == ["T"]:
            return int(shape[0])
    return None


@dataclass
class RunResult:
    manifest: dict
    ran: list[str]
    cached: list[str]
    manifest_path: Path | None = None


class _Run:
    """State of one run: where chunks go (threads, distributed, inline), progress, lock owner."""

    def __init__(self, p: Plan, workers: int, scheduler: str | None, quiet: bool,
                 lock_timeout: float | None, nested: bool):
        self.p, self.workers, self.scheduler = p, workers, scheduler
        self.quiet, self.lock_timeout, self.nested = quiet, lock_timeout, nested
        self.run_id = uuid.uuid4().hex[:8]
        self.client = None
        # Progress bars only on a terminal; elsewhere (a log file, a pipe, CI) one
        # timestamped line when a stage starts and one when it ends.
        self.bars = not quiet and sys.stderr.isatty()
        self.width = max([len(n) for n in p.nodes] + [10])
        self.verbose = False
        self.stop_now = False       # a second Ctrl-C: the CLI exits without waiting
        self.reused: dict[str, tuple[int, str]] = {}   # stage -> (chunks reused, donor key)
        self._memos: list = []                          # (stage, store.memo.Memo) this run
        self.filehash = None        # the store's file-hash memo, loaded by the first export

    def say(self, msg: str) -> None:
        """A line the user must see even with --quiet (an interrupt)."""
        print(msg if self.bars else f"{time.strftime('%H:%M:%S')} {msg}", file=sys.stderr)

    # -- output -------------------------------------------------------------------------------
    def bar(self, name: str, total: int, unit: str = "frame"):
        from tqdm import tqdm

        return tqdm(total=total, desc=f"{name:>{self.width}}", unit=unit, file=sys.stderr,
                    disable=not self.bars, leave=True, dynamic_ncols=True, mininterval=0.2)

    def log(self, msg: str) -> None:
        if not self.quiet:
            self.say(msg)

    def line(self, name: str, what: str) -> None:
        """`HH:MM:SS stage  what`, stage names aligned (no terminal: every stage's start and
        end; on a terminal the bars say it)."""
        if not self.quiet and not self.bars:
            self.log(f"{name:<{self.width}}  {what}")

    def debug(self, msg: str) -> None:
        if self.verbose:
            self.log(f"debug: {msg}")

    def _helpers(self, node: Node, attrs: dict) -> dict:
        """`log` and `progress` for a whole-clip or streaming stage that takes them; the log's
        lines end up in the artifact's attrs["log"]."""
        wants = _wants(node.impl.fn)
        out = {}
        if "log" in wants:
            log = StageLog(node.name, self.log)  # _Run.log prints nothing when quiet
            attrs["log"] = log.lines  # the same list: filled while the stage runs
            out["log"] = log
        if "progress" in wants:
            out["progress"] = StageProgress(node.name, not self.bars)
        return out

    def _memo(self, node: Node, folder: Path | None, donor):
        """The `memo` of a whole-clip or streaming stage (store/memo.py): entries in `folder`,
        looked up in its previous artifact's (donor) too; one line says how many it took."""
        from store.memo import Memo

        prev = donor[0].dir / MEMO if donor is not None and folder is not None else None
        memo = Memo(folder, prev)
        self._memos.append((node.name, memo))
        return memo

    def close(self) -> None:
        if self.client is not None:
            self.client.close()

    # -- one stage ----------------------------------------------------------------------------
    def node(self, node: Node, forced: bool) -> dict:
        p = self.p
        art = p.store.artifact(node.name, node.key)
        base = {"impl": node.impl.impl, "key": node.key,
                "inputs": {r: p.nodes[u].key for r, u in node.inputs.items()},
                "external": node.external_hashes}
        if art.is_done() and not forced:
            self.debug(f"{node.name}: cached {node.key} ({art.dir})")
            return {**base, "status": "cached", "seconds": 0.0}
        self.debug(f"{node.name}: key {node.key} impl {node.impl.impl} inputs {base['inputs']}")
        lock = p.store.lock(art.lock_path(), self.run_id, timeout=self.lock_timeout,
                            on_wait=self.log)
        try:
            lock.acquire()
        except LockTimeout as e:
            raise FlowError(str(e)) from None
        with lock:
            if art.is_done() and not forced:  # another run finished it while we waited
                return {**base, "status": "cached", "seconds": 0.0}
            if forced:
                art.reset()
            elif art.damaged():   # marked done, but arrays or files are gone: from scratch
                self.log(f"{node.name}: artifact {node.key} is marked done but has lost its "
                         "data; recomputing it")
                art.reset()
            t_start = time.perf_counter()
            self.line(node.name, "started")
            input_keys = {role: (up, p.nodes[up].key) for role, up in node.inputs.items()}
            si = node.impl
            views = _open_inputs(p.store, input_keys, si)
            attrs = {"stage": node.name, "impl": si.impl, "key": node.key,
                     "identity": node.identity,
                     "params": node.cfg.model_dump(mode="json"), "inputs": base["inputs"],
                     "external": node.external_hashes}
            try:
                if si.per_frame:
                    status, nrun = self._per_frame(node, art, views, input_keys, attrs)
                elif si.streaming:
                    status, nrun = self._streaming(node, art, views, attrs)
                else:
                    status, nrun = self._whole(node, art, views, attrs)
            except FlowError:
                raise
            except (ValueError, OSError) as e:  # bad input data: one line, not a traceback
                if os.environ.get("FLOW_DEBUG") or self.verbose:
                    traceback.print_exc()
                raise FlowError(f"stage {node.name} ({si.impl}): {e}") from e
            seconds = time.perf_counter() - t_start
            for name, memo in self._memos:
                if name == node.name and memo.summary():
                    attrs["_memo"] = {"taken": memo.hits, "computed": memo.misses}
                    self.line(node.name, memo.summary())
            if lock.lost:           # a remote store's lease expired and was taken over
                raise FlowError(f"stage {node.name}: another run took over its lock on the "
                                "store (this one stalled past the lease); run again")
            art.finalize(attrs, seconds)
            frames = _frames_of(art)
            rate = f" ({frames / seconds:.1f} frames/s)" if frames and seconds > 0 else ""
            self.line(node.name, f"{status} in {seconds:.2f} s{rate}")
        rec = {**base, "status": "forced" if forced else status, "seconds": seconds,
               "chunks_run": nrun}
        if node.name in self.reused:
            rec["chunks_reused"], rec["reused_from"] = self.reused[node.name]
        return rec

    def _per_frame(self, node, art, views, input_keys, attrs):
        si, chunk = node.impl, self.p.config.chunk
        prep = _prepare(si, node.cfg, views)
        dims = prep.get("dims", {})
        if "T" not in dims:
            raise FlowError(f"stage {node.name}: per-frame stage has no T axis to map over")
        attrs.update(prep.get("attrs", {}))
        T = dims["T"]
        bounds = [(i, t0, min(T, t0 + chunk)) for i, t0 in enumerate(range(0, T, chunk))]
        resumed = art.prepare(_specs(si, dims, chunk, views), attrs, len(bounds))
        done = art.chunks_done() if resumed else {}
        todo = [b for b in bounds if b[0] not in done]
        if done:
            self.log(f"{node.name}: resuming at chunk {todo[0][0] if todo else len(bounds)} "
                     f"({len(done)} of {len(bounds)} chunks already done)")
        sigs = chunk_signatures(self.p, node, bounds, prep.get("attrs"))
        donor = find_donor(self.p, node, art.plan_info()) if sigs and todo else None
        if donor is not None:
            kept = []
            for b in todo:
                m = donor[1].get(b[0])
                if m is not None and m.get("sig") == sigs[b[0]] and (m["t0"], m["t1"]) == b[1:]:
                    art.adopt_chunk(donor[0], b[0], m, {"sig": sigs[b[0]]})
                else:
                    kept.append(b)
            if len(kept) < len(todo):
                self.reused[node.name] = (len(todo) - len(kept), donor[0].key)
                self.line(node.name, f"reuses {len(todo) - len(kept)} of {len(bounds)} chunks "
                                     f"of {donor[0].key[:12]} (inputs unchanged there)")
            todo = kept
        payloads = [{"modules": list(self.p.config.values.get("modules", [])), "quiet": self.quiet,
                     "stage": node.name, "impl": si.impl,
                     "cfg": node.cfg.model_dump(mode="python"), "store": self.p.store.url,
                     "key": node.key, "inputs": input_keys, "index": i, "t0": t0, "t1": t1,
                     "sig": sigs[i] if sigs else None}
                    for i, t0, t1 in todo]
        bar = self.bar(node.name, T)
        bar.update(T - sum(t1 - t0 for _, t0, t1 in todo))
        try:
            if not payloads:
                pass
            elif self.scheduler:
                self._distributed(payloads, bar)
            elif self.nested or self.workers == 1 or len(payloads) == 1:
                for pl in payloads:
                    bar.update(_run_chunk(pl))
            else:
                self._threaded(payloads, bar)
        finally:
            bar.close()
        return ("resumed" if done else "ran"), len(payloads)

    def _threaded(self, payloads, bar):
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
            dask.compute(*tasks, scheduler="threads", num_workers=self.workers)

    def _distributed(self, payloads, bar):
        from distributed import Client, as_completed

        if self.client is None:
            try:
                self.client = Client(self.scheduler, timeout="10s")
            except OSError as e:
                raise FlowError(f"cannot reach dask scheduler at {self.scheduler}: {e}") from None
        for fut in as_completed(self.client.map(_run_chunk, payloads, pure=False)):
            bar.update(fut.result())

    def _streaming(self, node, art, views, attrs):
        """A whole-clip generator of (t0, t1, arrays): chunks are written as they come."""
        import numpy as np

        si, chunk = node.impl, self.p.config.chunk
        prep = _prepare(si, node.cfg, views)
        dims = prep.get("dims", {})
        attrs.update(prep.get("attrs", {}))
        T = dims.get("T", 0)
        n_chunks = max(1, -(-T // chunk))
        resumed = art.prepare(_specs(si, dims, chunk, views), attrs, n_chunks)
        done = art.chunks_done() if resumed else {}
        kwargs = dict(views)
        if si.files:
            kwargs["out_dir"] = art.files_dir()
        bar = self.bar(node.name, T)
        g = art.group("r+")
        helpers = self._helpers(node, attrs)
        kwargs.update(helpers)
        wants = _wants(si.fn)
        if "attrs" in wants:
            kwargs["attrs"] = dict(attrs)
        settle = si.settle if self.p.config.settle else {}
        donor = find_donor(self.p, node, art.plan_info()) \
            if {"previous", "memo"} & wants or settle else None
        prev = Inputs(self.p.store, node.name, donor[0].key) if donor is not None else None
        if "previous" in wants:       # its own newest artifact of the same identity, or None
            kwargs["previous"] = prev
        if "memo" in wants:
            kwargs["memo"] = self._memo(node, art.dir / MEMO if self.p.store.io.local
                                        else None, donor)
        kept = {k: 0 for k in settle if k != "attrs"}
        try:
            for i, (t0, t1, arrays) in enumerate(si.fn(cfg=node.cfg, chunk=chunk, **kwargs)):
                if i not in done:
                    if prev is not None:          # within its precision of the previous
                        for k in kept:            # chunk: that chunk, linked (see settle)
                            v = arrays.get(k)
                            if isinstance(v, Unchanged) or v is None:
                                continue
                            old = np.asarray(prev[k][t0:t1])
                            v = np.asarray(v)
                            if old.shape == v.shape and old.dtype == v.dtype and \
                                    _within(v, old, settle[k]):
                                arrays[k] = Unchanged(prev, k)
                                kept[k] += 1
                    linked = {}
                    for k, v in list(arrays.items()):
                        if isinstance(v, Unchanged):   # the same values as that artifact's
                            parts = art.link_chunk(v.view.artifact, v.name, k, i, t0, t1)
                            arrays.pop(k)
                            if parts is not None:
                                linked[k] = parts
                            else:
                                arrays[k] = v.view[v.name][t0:t1]
                    art.write_chunk(i, t0, t1, arrays, 0.0, group=g, linked=linked or None)
                bar.update(t1 - t0)
        finally:
            bar.close()
            if "progress" in helpers:
                helpers["progress"].close()
        if prev is not None and kept:
            attrs["settled"] = {"from": prev.key, "kept": kept,
                                "of": {k: n_chunks for k in kept}}
            self.line(node.name, "kept the previous values within its precision: " + ", ".join(
                f"{k} {kept[k]}/{n_chunks}" for k in kept))
        return ("resumed" if done else "ran"), n_chunks - len(done)

    def _whole(self, node, art, views, attrs):
        """A whole-clip stage: one call; output shapes come from what it returns."""
        import numpy as np

        si, chunk = node.impl, self.p.config.chunk
        kwargs = dict(views)
        tmp_files = None
        if si.files:  # written aside, moved in once the artifact folder is laid out
            tmp_files = self.p.store.io.tmp_dir(f"{node.name}-")
            kwargs["out_dir"] = tmp_files
        bar = self.bar(node.name, 1, unit="step")
        memo = None
        try:
            start = time.perf_counter()
            helpers = self._helpers(node, attrs)
            kwargs.update(helpers)
            wants = _wants(si.fn)
            donor = find_donor(self.p, node) if {"previous", "memo"} & wants else None
            if "previous" in wants:     # its newest artifact of the same identity
                kwargs["previous"] = (Inputs(self.p.store, node.name, donor[0].key)
                                      if donor is not None else None)
            if "memo" in wants:         # written aside, moved in as the files are
                memo = kwargs["memo"] = self._memo(
                    node, self.p.store.io.tmp_dir(f"{node.name}-memo-")
                    if self.p.store.io.local else None, donor)
            try:
                out = dict(si.fn(cfg=node.cfg, **kwargs) or {})
            finally:
                if "progress" in helpers:
                    helpers["progress"].close()
            own = out.pop("attrs", {}) or {}
            missing = set(si.outputs) - set(out)
            if missing:
                raise FlowError(f"stage {node.name}: did not return outputs {sorted(missing)}")
            arrays = {k: np.asarray(out[k]) for k in si.outputs}
            dims: dict[str, int] = {}
            for k, o in si.outputs.items():
                if arrays[k].ndim != len(o.dims):
                    raise FlowError(f"stage {node.name}: output {k} has {arrays[k].ndim} axes, "
                                    f"declared {len(o.dims)} ({' '.join(o.dims)})")
                for d, n in zip(o.dims, arrays[k].shape):
                    dims.setdefault(d, n)
            if si.settle and self.p.config.settle:
                own = self._settle(node, arrays, own, attrs)
            attrs.update(own)
            art.prepare(_specs(si, dims, chunk, views), attrs, 1)
            if tmp_files is not None:
                art.take_files(tmp_files)
                tmp_files = None
            if memo is not None and memo.folder is not None and memo.folder.exists():
                if (art.dir / MEMO).exists():    # an earlier attempt's, resumed into
                    shutil.rmtree(art.dir / MEMO)
                os.replace(memo.folder, art.dir / MEMO)
            art.write_chunk(0, 0, dims.get("T", 1), arrays, time.perf_counter() - start)
            bar.update(1)
        finally:
            bar.close()
            if tmp_files is not None:
                shutil.rmtree(tmp_files, ignore_errors=True)
            if memo is not None and memo.folder is not None and memo.folder.exists():
                shutil.rmtree(memo.folder, ignore_errors=True)   # not moved in: it failed
        return "ran", 1

    def _settle(self, node: Node, arrays: dict, own: dict, attrs: dict) -> dict:
        """Where the new outputs of a whole-clip stage declaring `settle` are within its
        tolerances of the previous artifact of the same identity (per frame chunk of a T
        output, whole for the others, numeric attrs relatively), keep the previous values
        (arrays is changed in place); the stage's attrs, settled or not, are returned. The
        counts go into attrs["settled"] and one line."""
        import numpy as np

        donor = find_donor(self.p, node)
        if donor is None:
            return own
        d, chunk = donor[0], self.p.config.chunk
        kept, of = {}, {}
        for name, tol in node.impl.settle.items():
            if name == "attrs":
                continue
            a = arrays[name]
            try:
                old = np.asarray(d.array(name)[...])
            except (KeyError, OSError, ValueError):
                continue
            if old.shape != a.shape or old.dtype != a.dtype:
                continue
            per_t = node.impl.outputs[name].per_t
            blocks = ([slice(t0, t0 + chunk) for t0 in range(0, len(a), chunk)] if per_t
                      else [slice(None)])
            n = 0
            for sl in blocks:
                if _within(a[sl], old[sl], tol):
                    a[sl] = old[sl]
                    n += 1
            kept[name], of[name] = n, len(blocks)
        if "attrs" in node.impl.settle:
            prev = {k: v for k, v in d.attrs().items() if k in own}
            if set(prev) == set(own) and _attrs_within(own, prev, node.impl.settle["attrs"]):
                own = prev
                kept["attrs"], of["attrs"] = 1, 1
        attrs["settled"] = {"from": d.key, "kept": kept, "of": of}
        self.line(node.name, "kept the previous values within its precision: " + ", ".join(
            f"{k} {kept[k]}/{of[k]}" for k in kept))
        return own

    def export(self, node: Node) -> None:
        """Copy a stage's file outputs to the destinations its config names (outside the store)."""
        exports = node.impl.exports(node.cfg)
        if not any(exports.values()):
            return
        art = self.p.store.artifact(node.name, node.key)
        hashes = art.done_info().get("file_hash", {})
        # an export already there is checked by its hash, memoised by path / size / mtime in
        # the store (a cached run does not read the videos again)
        if self.filehash is None:       # one memo per run, read once
            self.filehash = FileHashCache(self.p.store.filehash_path())
        fh = self.filehash
        for fname, dest in exports.items():
            if not dest:
                continue
            d = export_path(dest, self.p)
            if d.exists() and fh.hash_path(d) == hashes.get(fname):
                continue
            tmp = d.with_name(f".{d.name}.partial")
            try:
                d.parent.mkdir(parents=True, exist_ok=True)
                art.copy_file(fname, tmp)
                os.replace(tmp, d)
            except OSError as e:         # a full disk, no permission, a file where a folder is
                tmp.unlink(missing_ok=True)
                raise FlowError(f"{node.name}: cannot write {d}: {e.strerror or e}; the result "
                                f"is in the store ({art.dir / 'files' / fname})") from None
            self.log(f"{node.name}: wrote {d}")
        fh.save()


def export_path(dest: str, p: Plan) -> Path:
    """An export destination with `{name}` replaced by the run's name (dag.run_name)."""
    return Path(str(dest).replace("{name}", p.config.run_name))


def exported(p: Plan) -> list[Path]:
    """Every file this plan's stages export, where it goes (whether copied now or earlier)."""
    out = []
    for node in p.nodes.values():
        for dest in node.impl.exports(node.cfg).values():
            if dest:
                out.append(export_path(dest, p))
    return out


def export_stage_video(p: Plan, stage: str) -> Path | None:
    """`--until STAGE` of a stage whose output is video frames (preview, srgb, blend, ...)
    in a plan without encode: its frames as out/{name}/<stage>.mp4 (H.264 at the source
    fps, no audio), written again only when the artifact is newer. None when the stage has
    no u8 frames output or is not done."""
    node = p.nodes.get(stage)
    if node is None or "encode" in p.nodes:
        return None
    art = p.store.artifact(stage, node.key)
    if not art.is_done() or "frames" not in art.done_info().get("outputs", []):
        return None
    arr = art.group()["frames"]
    if arr.dtype != "uint8" or arr.ndim != 4 or arr.shape[-1] != 3:
        return None
    dest = export_path(f"out/{{name}}/{stage}.mp4", p)
    if dest.exists() and dest.stat().st_mtime >= art.done_mtime():
        return dest
    from stages.common.frames import READ
    from stages.io._video_out import encode_mp4

    fps = 30.0
    if "decode" in p.nodes:
        fps = float(p.store.artifact("decode", p.nodes["decode"].key).group().attrs.get("fps",
                                                                                        fps))
    T, step = arr.shape[0], max(READ, arr.chunks[0])
    encode_mp4((f for t0 in range(0, T, step) for f in arr[t0:min(T, t0 + step)]), dest,
               fps=fps)             # written aside and renamed into place
    return dest


def _schedule(p: Plan, r: _Run, forced: set):
    """Yield (stage, record) as stages finish. A stage starts once all its inputs are done; up
    to two independent stages run at once (a whole-clip stage, mostly on one core, beside
    another stage), so the order is the graph's but not strictly sequential. The first error
    stops new starts and is raised once the running stages have finished."""
    from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait

    order = list(p.nodes)
    if r.workers == 1 or r.nested or r.scheduler:
        for name in order:
            yield name, r.node(p.nodes[name], name in forced)
        return
    done: set[str] = set()
    running: dict = {}
    error = None
    interrupted = False
    pool = ThreadPoolExecutor(max_workers=2, thread_name_prefix="flow-stage")
    try:
        while True:
            if error is None and not interrupted:
                for name in order:
                    if (name not in done and name not in running.values() and len(running) < 2
                            and all(u in done for u in p.nodes[name].inputs.values())):
                        running[pool.submit(r.node, p.nodes[name], name in forced)] = name
            if not running:
                break
            try:
                finished, _ = wait(running, return_when=FIRST_COMPLETED)
            except KeyboardInterrupt:
                if interrupted:          # the second Ctrl-C: stop now, leave them running
                    r.stop_now = True
                    raise
                interrupted = True
                r.say(f"interrupted: finishing {', '.join(running.values())} (done chunks are "
                      "kept either way); Ctrl-C again to stop now")
                continue
            for fut in finished:
                name = running.pop(fut)
                try:
                    rec = fut.result()
                except BaseException as e:     # noqa: BLE001 - re-raised below
                    error = error or e
                    continue
                done.add(name)
                yield name, rec
    finally:
        pool.shutdown(wait=not r.stop_now, cancel_futures=True)
    if error is not None:
        raise error
    if interrupted:
        raise KeyboardInterrupt


def default_workers() -> int:
    """Threads for per-frame chunks when a run names none: $FLOW_WORKERS, else the CPU count."""
    env = os.environ.get("FLOW_WORKERS", "").strip()
    if env:
        try:
            n = int(env)
        except ValueError:
            raise ConfigError(f"FLOW_WORKERS={env!r}: expected a whole number of threads") from None
        if n < 1:
            raise ConfigError(f"FLOW_WORKERS={env!r}: expected at least 1")
        return n
    return os.cpu_count() or 1


def run(p: Plan, *, force: str | None = None, workers: int | None = None,
        scheduler: str | None = None, quiet: bool = False, lock_timeout: float | None = None,
        argv: list[str] | None = None, nested: bool = False, verbose: bool = False
        ) -> RunResult:
    """Execute a plan: every needed stage without a complete artifact runs, in graph order.

    force: recompute that stage and everything downstream of it. workers: threads for
    per-frame chunks (default: CPU count). scheduler: a dask.distributed address. nested: run
    chunks inline (inside a sweep, whose points are already parallel). lock_timeout: seconds to
    wait for an artifact another run holds (None: wait as long as it takes).
    """
    if force is not None and force not in p.nodes:
        raise ConfigError(f"--force {force}: not in this run's stages: {', '.join(p.nodes)}")
    forced = p.downstream(force) if force else set()
    for d in exported(p):          # before minutes of work, not after
        if d.is_dir():
            raise FlowError(f"cannot export to {d}: it is a folder; give a file path")
    r = _Run(p, workers or default_workers(), scheduler, quiet, lock_timeout, nested)
    r.verbose = verbose and not quiet
    if not p.store.writable():
        return _read_only(p, r, forced, argv)
    manifest = {"run": r.run_id, "started": time.time(), "config_source": p.config.source,
                "config": p.config.resolved(), "argv": argv or [], "targets": p.targets,
                "force": force, "workers": r.workers, "scheduler": scheduler or "threads",
                "order": list(p.nodes), "stages": {}}
    ran, cached, interrupt = [], [], None
    # Registered before any stage runs: the manifest names every key this run will make or
    # read, and the run's lock says it is live, so gc keeps all of it (also what it finished
    # before a crash: the manifest is rewritten after each stage).
    manifest.update(status="running", planned={n: node.key for n, node in p.nodes.items()})
    live = p.store.lock(p.store.run_lock_path(r.run_id), r.run_id)
    try:
        live.acquire()
        with p.store.gc_lock(exclusive=False, on_wait=r.log):
            path = p.store.write_manifest(r.run_id, manifest)
    except BaseException:
        live.release()
        r.close()
        raise
    try:
        for name, rec in _schedule(p, r, forced):
            manifest["stages"][name] = rec
            (ran if rec["status"] != "cached" else cached).append(name)
            r.export(p.nodes[name])
            if rec["status"] != "cached":      # what a cached stage needs is in `planned`
                p.store.write_manifest(r.run_id, manifest)
        manifest["status"] = "finished"
    except KeyboardInterrupt as e:
        manifest["status"] = "interrupted"
        e.stop_now = r.stop_now                  # the CLI exits at once when True
        interrupt = e
        raise
    except BaseException:
        manifest["status"] = "failed"
        raise
    finally:
        manifest["finished"] = time.time()
        manifest["seconds"] = manifest["finished"] - manifest["started"]
        try:
            path = p.store.write_manifest(r.run_id, manifest)
            if interrupt is not None:
                interrupt.manifest_path = path   # the CLI says where it is
        finally:
            live.release()
            p.store.io.unlink(p.store.run_lock_path(r.run_id))
            r.close()
    return RunResult(manifest, ran, cached, path)


def _read_only(p: Plan, r: _Run, forced: set, argv) -> RunResult:
    """A run on a store it cannot write: fine when every stage is cached (exports are made,
    no manifest is written), one clear error when something would have to be computed."""
    todo = [n for n, node in p.nodes.items()
            if n in forced or not p.store.artifact(n, node.key).is_done()]
    if todo:
        more = f" and {len(todo) - 4} more" if len(todo) > 4 else ""
        raise FlowError(f"the store {p.store.root} is read-only and {len(todo)} stage(s) need "
                        f"computing ({', '.join(todo[:4])}{more}); give a writable --store")
    r.log(f"the store {p.store.root} is read-only: every stage is cached, no manifest written")
    for name in p.nodes:
        r.export(p.nodes[name])
    manifest = {"run": r.run_id, "started": time.time(), "argv": argv or [], "status": "finished",
                "read_only": True, "stages": {n: {"key": node.key, "status": "cached"}
                                              for n, node in p.nodes.items()}}
    return RunResult(manifest | {"seconds": 0.0}, [], list(p.nodes), None)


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


def sweep_points(spec: dict, base_dir: Path, sweep_name: str | None = None
                 ) -> list[tuple[str, dict]]:
    """Expand a sweep spec into (point name, config values) pairs: the product of `grid` lists.

    spec keys: base (config path relative to the sweep file; default the demo), set (fixed
    overrides), grid ({dotted key: [values]}), points ({point name: {dotted key: value}}, what
    `flow gui --point` saves for one point), until, store. Strings may use {point}, {index}.
    sweep_name: each point's `name` becomes <sweep_name>/<point> (unless `set` names one), so
    its default exports go to out/<sweep_name>/<point>/.
    """
    import itertools

    from pydantic import ValidationError

    try:
        sp = SweepSpec.model_validate(spec)
    except ValidationError as e:
        raise _model_error("sweep error", e, SweepSpec) from None
    grid = sp.grid
    base_path = (base_dir / sp.base) if sp.base else default_config_path()
    base_values = read_yaml(base_path, "sweep base config")
    for k, v in sp.set.items():
        _apply_set(base_values, k, v)
    if sp.store:
        base_values["store"] = sp.store
    keys = list(grid)
    points = []
    for i, combo in enumerate(itertools.product(*(grid[k] for k in keys))):
        values = json.loads(json.dumps(base_values))
        for k, v in zip(keys, combo):
            _apply_set(values, k, v)
        name = ",".join(f"{k}={v}" for k, v in zip(keys, combo)) or "base"
        for k, v in (sp.points.get(name) or {}).items():
            _apply_set(values, k, v)
        slug = re.sub(r"[^A-Za-z0-9._=-]+", "_", name.replace(",", "__").replace("=", "-"))
        if sweep_name and "name" not in sp.set:     # exports: out/<sweep>/<point>/...
            values["name"] = f"{sweep_name}/{slug}"
        points.append((name, _substitute(values, {"point": slug, "index": str(i)})))
    unknown = set(sp.points) - {n for n, _ in points}
    if unknown:
        raise ConfigError(f"sweep error: points: no such point {sorted(unknown)[0]!r}; points: "
                          f"{', '.join(n for n, _ in points)}")
    return points


def config_points(path: Path) -> tuple[bool, list[tuple[str, dict]]]:
    """(is_sweep, [(point name, config values)]) of a file that is either a sweep (it has a
    `grid`) or one config (a single point named "config")."""
    spec = read_yaml(Path(path), "config")
    if isinstance(spec, dict) and "grid" in spec:
        return True, sweep_points(spec, Path(path).resolve().parent, Path(path).stem)
    return False, [("config", spec)]


def run_sweep(path: Path, *, store: str | None = None, parallel: int = 2,
              quiet: bool = False) -> tuple[list[list[str]], int]:
    """Run every point of a sweep over one store, `parallel` points at a time on dask threads.

    Stages shared by several points have one key and so run once (the others wait on the
    artifact lock, then reuse it); a stopped sweep resumes from the store. Returns the summary
    table rows and the number of failed points.
    """
    import dask

    spec = read_yaml(Path(path), "sweep")
    if not isinstance(spec, dict):
        raise ConfigError(f"sweep error: {path}: the top level must be a mapping")
    points = sweep_points(spec, Path(path).resolve().parent, Path(path).stem)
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
