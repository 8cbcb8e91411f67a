"""Symbol-level code fingerprints: a stage is keyed on the code it can reach, not on its file.

`fingerprint(module, entry)` hashes the normalised AST (docstrings, comments, formatting and
positions dropped) of function `entry` of `module`, decorators included, and of every project
symbol it reaches, transitively:

* a name resolves to the top-level definitions of its module that bind it (a function, a whole
  class body, every assignment to it), or to what an import binds it to: `from X import n` is
  symbol n of X (a submodule if n is one), `import a.b as m` / `from a import b` (b a module) then
  `m.attr` is symbol attr of that module, a module used bare (passed on, `getattr`) is all of it;
  re-exports are followed to the definition; relative imports and imports inside function
  bodies (bindings of that function) count alike; a string constant naming a project module
  (`"stages.x.y"`, e.g. for importlib) is all of that module, one that is an identifier is
  looked up like a name (forward references such as `x: "Cfg"`);
* taking anything from a module also takes its import-time statements that bind no name
  (module-level `if` / `try` / calls / registrations), those of its parent packages and of the
  project modules it imports at its top level;
* which module an imported name comes from is part of the hash (also for third-party modules,
  whose own code is not followed), so `import numpy as np` -> `import cupy as np` re-keys.

Names that resolve to nothing in the project (builtins, locals, third-party) are ignored; names
that merely look alike (a local variable named like a module-level function) are followed too:
over-inclusion costs a needless rerun, under-inclusion a stale cache.

Project modules are those under `packages` (default: `stages`, `store`) and the entry module's
own top-level package. Files are located without importing anything (a no-op `flow run` must
not import stage implementations). Each file's analysis is memoised in-process by (path, size,
mtime_ns) and on disk by the sha256 of its bytes (so a fresh process does not parse the project
again): `$WRISTFLOW_CACHE` (`off` disables it), else `$XDG_CACHE_HOME/wristflow`, else
`~/.cache/wristflow`.

The hash depends only on module names, symbol names and AST dumps, sorted: it is the same in
every process and on every machine with the same Python minor version (the AST dump format
differs between Python versions).
"""

from __future__ import annotations

import importlib.machinery
import importlib.util
import json
import os
import sys
import threading
from pathlib import Path

from store._code_analysis import (  # noqa: F401 - _MEMO and the rest are used by tests too
    _DYNAMIC,
    _EMPTY_PKG,
    _MEMO,
    PROJECT_PACKAGES,
    _cache_dir,
    _Module,
    _parse,
    _write_json_atomic,
)

from .hashing import tokenize


# ---------------------------------------------------------------------------------------------
# resolution
# ---------------------------------------------------------------------------------------------
class _Resolver:
    """Closures of the nodes entries reach. Nodes: ("sym", M, name): the statements of M that
    bind name; ("bind", M, name): the imports that bind name in M; ("mod", M): all of M;
    ("init", M): M's import-time statements that bind no name.

    It remembers every file it read and every folder it listed (with their size / mtime), so
    it can be reused for as long as none of them changed (`valid`)."""

    def __init__(self, roots, path=None):
        self.roots = set(roots)
        self.path = path
        self.files: dict[str, tuple[int, int]] = {}  # path -> (size, mtime_ns) when read
        self.dirs: dict[str, tuple[int, dict[str, bool]]] = {}  # dir -> (mtime_ns, {name: is dir})
        self._loc: dict[str, tuple | None] = {}
        self._mods: dict[str, _Module | None] = {}
        self._lk: dict[tuple[str, str], list[tuple]] = {}
        self._exp: dict[tuple, tuple[str, list[tuple]]] = {}
        self._closures: dict[tuple, tuple[list[str], set]] = {}
        self._stack: set[tuple[str, str]] = set()
        self._cycle = False

    def valid(self) -> bool:
        try:
            for f, sig in self.files.items():
                st = os.stat(f)
                if (st.st_size, st.st_mtime_ns) != sig:
                    return False
            for d, (mt, _) in self.dirs.items():
                if os.stat(d).st_mtime_ns != mt:
                    return False
        except OSError:
            return False
        return True

    # -- modules --------------------------------------------------------------------------------
    def _listing(self, d: str) -> dict[str, bool]:
        got = self.dirs.get(d)
        if got is None:
            try:
                mt = os.stat(d).st_mtime_ns
                with os.scandir(d) as it:
                    names = {e.name: e.is_dir() for e in it}
            except OSError:
                mt, names = -1, {}
            got = self.dirs[d] = (mt, names)
        return got[1]

    def _locate(self, m: str):
        """(file or None, package dirs or None) of project module m, without importing it."""
        if m in self._loc:
            return self._loc[m]
        loc = None
        parts = m.split(".")
        if parts[0] in self.roots and all(parts):
            if len(parts) == 1:
                loc = self._locate_root(m)
            else:
                parent = self._locate(".".join(parts[:-1]))
                if parent is not None and parent[1]:
                    loc = self._find_in(parent[1], parts[-1])
            if loc is None and self.path is None:
                loc = self._from_sys_modules(m)
        self._loc[m] = loc
        return loc

    def _locate_root(self, m: str):
        try:
            if self.path is None:
                spec = importlib.util.find_spec(m)
            else:
                spec = importlib.machinery.PathFinder.find_spec(m, list(self.path))
        except (ImportError, ValueError):
            return None
        if spec is None:
            return None
        dirs = [str(d) for d in spec.submodule_search_locations or []] or None
        origin = spec.origin if spec.has_location and spec.origin else None
        if origin is not None and not origin.endswith(".py"):
            return None  # an extension module: nothing to parse
        if origin is None and dirs is None:
            return None
        for d in dirs or ():
            self._listing(d)
        return (origin, dirs)

    def _find_in(self, dirs, name: str):
        namespace = []
        for d in dirs:
            entries = self._listing(d)
            sub = os.path.join(d, name)
            if entries.get(name) is True:
                if self._listing(sub).get("__init__.py") is False:
                    return (os.path.join(sub, "__init__.py"), [sub])
            if entries.get(name + ".py") is False:
                return (os.path.join(d, name + ".py"), None)
            if entries.get(name) is True:
                namespace.append(sub)
        return (None, namespace) if namespace else None

    @staticmethod
    def _from_sys_modules(m: str):
        mod = sys.modules.get(m)
        f = getattr(mod, "__file__", None)
        if not f or not f.endswith(".py"):
            return None
        dirs = getattr(mod, "__path__", None)
        return (f, [str(d) for d in dirs] if dirs else None)

    def module(self, m: str) -> _Module | None:
        if m in self._mods:
            return self._mods[m]
        loc = self._locate(m)
        mod = None
        if loc is not None and loc[0] is None:
            mod = _EMPTY_PKG
        elif loc is not None:
            try:
                st = os.stat(loc[0])
                self.files[loc[0]] = (st.st_size, st.st_mtime_ns)
                mod = _parse(loc[0], st)
            except OSError:
                pass
        self._mods[m] = mod
        return mod

    @staticmethod
    def _absolute(m: str, is_pkg: bool, level: int, name: str) -> str:
        if not level:
            return name
        parts = m.split(".") if is_pkg else m.split(".")[:-1]
        if level > 1:
            parts = parts[:max(0, len(parts) - (level - 1))]
        return ".".join(parts + ([name] if name else []))

    # -- names ----------------------------------------------------------------------------------
    def _spec_targets(self, m: str, mod: _Module, spec: list) -> list[tuple]:
        """What an import spec of module m binds its name to (modules are ("mod", X))."""
        if spec[0] == "i":
            target = spec[1] if spec[2] else spec[1].split(".")[0]
            out = [("init", spec[1])]
            if self.module(target) is not None:
                out.append(("mod", target))
            return out
        base = self._absolute(m, mod.is_pkg, spec[1], spec[2])
        return [("init", base)] + self.attribute(base, spec[3])

    def _spec_loads(self, m: str, mod: _Module, spec: list) -> list[tuple]:
        """init nodes of the modules an import spec loads."""
        if spec[0] == "i":
            return [("init", spec[1])]
        base = self._absolute(m, mod.is_pkg, spec[1], spec[2])
        out = [("init", base)]
        if spec[3] != "*" and self.module(f"{base}.{spec[3]}") is not None:
            out.append(("init", f"{base}.{spec[3]}"))
        return out

    def lookup(self, m: str, name: str) -> list[tuple]:
        """Nodes for attribute `name` of module m (following re-exports)."""
        key = (m, name)
        got = self._lk.get(key)
        if got is not None:
            return got
        mod = self.module(m)
        if mod is None:
            return []
        if key in self._stack:
            self._cycle = True
            return []
        outer, self._cycle = self._cycle, False
        self._stack.add(key)
        try:
            out: list[tuple] = [("init", m)]
            if name in mod.defs:
                out.append(("sym", m, name))
            if name in mod.imps:
                out.append(("bind", m, name))
                for spec in mod.imps[name]:
                    out += self._spec_targets(m, mod, spec)
            if mod.is_pkg and self.module(f"{m}.{name}") is not None:
                out.append(("mod", f"{m}.{name}"))
            if len(out) == 1:
                for spec in mod.stars:
                    out += self.lookup(self._absolute(m, mod.is_pkg, spec[1], spec[2]), name)
        finally:
            self._stack.discard(key)
        if not self._cycle:  # a result cut short by a cycle is not kept
            self._lk[key] = out
        self._cycle = self._cycle or outer
        return out

    def attribute(self, m: str, name: str) -> list[tuple]:
        """`lookup`, for a name that must exist (`from m import name`, `m.name`): one not
        found statically is served by the module's `__getattr__` or set dynamically, so it
        takes that `__getattr__`, else the whole module."""
        found = self.lookup(m, name)
        if found and not any(f[0] != "init" for f in found):
            mod = self.module(m)
            found = found + [("sym", m, "__getattr__") if "__getattr__" in mod.defs
                             else ("mod", m)]
        return found

    def _chain(self, targets: list[tuple], chain: tuple[str, ...]) -> list[tuple]:
        """Follow attribute accesses through modules; a symbol ends the chain."""
        if not chain:
            return targets
        out = []
        for t in targets:
            if t[0] != "mod":
                out.append(t)
                continue
            found = self.attribute(t[1], chain[0])
            out += found if any(f[0] == "mod" and f[1] == t[1] for f in found) \
                else self._chain(found, chain[1:])
        return out

    def _stmt_edges(self, m: str, mod: _Module, i: int) -> list[tuple]:
        _digest, limps, refs, mods = mod.stmts[i]
        out: list[tuple] = []
        for specs in limps.values():
            for spec in specs:
                out += self._spec_loads(m, mod, spec)
        for root, chain in refs:
            targets: list[tuple] = []
            for spec in limps.get(root, ()):
                targets += self._spec_targets(m, mod, spec)
            if root in mod.defs or root in mod.imps or mod.stars or mod.is_pkg:
                targets += self.lookup(m, root)
            if root in _DYNAMIC and not chain:
                targets.append(("mod", m))
            out += self._chain(targets, chain)
        for s in mods:
            if s.split(".")[0] in self.roots and self.module(s) is not None:
                out.append(("mod", s))
        return out

    # -- nodes ----------------------------------------------------------------------------------
    def expand(self, node: tuple) -> tuple[str, list[tuple]]:
        """(digest string or "" when empty, edges) of a node."""
        got = self._exp.get(node)
        if got is not None:
            return got
        kind, m = node[0], node[1]
        mod = self.module(m)
        if mod is None:
            got = self._exp[node] = ("", [])
            return got
        edges: list[tuple] = [] if kind == "init" else [("init", m)]
        if kind == "sym":
            idx = mod.defs.get(node[2], [])
        elif kind == "bind":
            idx = []
        elif kind == "mod":
            idx = range(len(mod.stmts))
            edges += [("sym", m, name) for name in mod.defs]
            for name, specs in mod.imps.items():
                edges.append(("bind", m, name))
                for spec in specs:
                    edges += self._spec_targets(m, mod, spec)
            for spec in mod.stars:
                base = self._absolute(m, mod.is_pkg, spec[1], spec[2])
                edges += [("init", base), ("mod", base)]
        else:  # init
            idx = mod.init
            if "." in m:
                edges.append(("init", m.rpartition(".")[0]))
            for spec in mod.top:
                edges += self._spec_loads(m, mod, spec)
        for i in idx:
            edges += self._stmt_edges(m, mod, i)
        if kind == "bind":
            body = json.dumps(mod.imps.get(node[2], []), separators=(",", ":"))
        else:
            body = ",".join(mod.stmts[i][0] for i in idx)
        text = f"{kind}:{m}:{node[2] if len(node) > 2 else ''}:{body}" \
            if body or kind in ("sym", "mod") else ""
        got = self._exp[node] = (text, edges)
        return got

    def closure(self, start: tuple) -> tuple[list[str], set[tuple]]:
        """(sorted digest strings, nodes with content) of everything `start` reaches."""
        got = self._closures.get(start)
        if got is not None:
            return got
        seen: set[tuple] = set()
        texts, nodes = [], set()
        todo = [start]
        while todo:
            n = todo.pop()
            if n in seen:
                continue
            seen.add(n)
            text, edges = self.expand(n)
            if text:
                texts.append(text)
                nodes.add(n)
            todo.extend(e for e in edges if e not in seen)
        got = self._closures[start] = (sorted(texts), nodes)
        return got


_WORLDS: dict[tuple, _Resolver] = {}
_WORLD_LOCK = threading.RLock()


def _world_key(modname: str, packages, path) -> tuple:
    """(roots, path, key of _WORLDS) of the resolver that serves `modname`."""
    roots = tuple(sorted(set(packages) | {modname.split(".")[0]}))
    path = tuple(str(p) for p in path) if path is not None else None
    return roots, path, (roots, path, tuple(sys.path) if path is None else None)


def _closure(modname: str, entry: str | None, packages, path) -> tuple[list[str], set[tuple]]:
    roots, path, key = _world_key(modname, packages, path)
    with _WORLD_LOCK:
        r = _WORLDS.get(key)
        if r is None or not r.valid():
            if len(_WORLDS) >= 16:
                _WORLDS.clear()
            r = _WORLDS[key] = _Resolver(roots, path)
        mod = r.module(modname)
        if mod is None:
            return [], set()
        start = ("sym", modname, entry) if entry is not None and entry in mod.defs \
            else ("mod", modname)
        return r.closure(start)


# ---------------------------------------------------------------------------------------------
# finished digests, persisted: a no-op `flow run` in a fresh process stats the files instead of
# resolving again
# ---------------------------------------------------------------------------------------------
_INDEX: dict[str, dict] = {}
_INDEX_LOCK = threading.Lock()


def _index_file(packages, path) -> Path | None:
    cdir = _cache_dir()
    if cdir is None:
        return None
    roots = sorted(set(packages))
    where = [str(p) for p in path] if path is not None else list(sys.path)
    key = tokenize({"roots": roots, "path": where, "cwd": os.getcwd() if "" in where else ""})
    return cdir / "index" / f"{key[:32]}.json"


def _stamps_hold(idx: dict) -> bool:
    """True while every file the digests were computed from, and every folder listed to find
    them, still has the size / mtime it had then."""
    try:
        for f, (size, mt) in idx["files"].items():
            st = os.stat(f)
            if st.st_size != size or st.st_mtime_ns != mt:
                return False
        for d, mt in idx["dirs"].items():
            if os.stat(d).st_mtime_ns != mt:
                return False
    except (OSError, KeyError, TypeError, ValueError):
        return False
    return True


def _load_index(f: Path) -> dict:
    with _INDEX_LOCK:
        idx = _INDEX.get(str(f))
        if idx is None:
            try:
                idx = json.loads(f.read_text())
            except (OSError, ValueError):
                idx = {}
            _INDEX[str(f)] = idx
        return idx


def _save_index(f: Path, r: "_Resolver", digests: dict[str, str]) -> None:
    idx = {"files": {k: list(v) for k, v in r.files.items()},
           "dirs": {k: v[0] for k, v in r.dirs.items()}, "digests": digests}
    with _INDEX_LOCK:
        _INDEX[str(f)] = idx
    _write_json_atomic(f, idx)


def fingerprint(modname: str, entry: str | None = None, *, packages=PROJECT_PACKAGES,
                path=None) -> str:
    """sha256 of the normalised code function `entry` of module `modname` reaches (all of the
    module when entry is None or not a top-level name of it). path: directories to look for
    the project packages in instead of the import system (for tests).

    Finished digests are kept on disk with the size / mtime of every file read and folder
    listed to compute them; while those all hold, a new process reuses the digest (a few
    hundred stat calls instead of resolving the project again)."""
    packages = tuple(sorted(set(packages) | {modname.split(".")[0]}))
    f = _index_file(packages, path)
    name = f"{modname}:{entry or ''}"
    if f is not None:
        idx = _load_index(f)
        hit = idx.get("digests", {}).get(name)
        if hit is not None and _stamps_hold(idx):
            return hit
    digest = tokenize(_closure(modname, entry, packages, path)[0])
    if f is not None:
        with _WORLD_LOCK:
            r = _WORLDS.get(_world_key(modname, packages, path)[2])
        if r is not None and r.valid():
            idx = _load_index(f)
            digests = dict(idx.get("digests", {})) if _stamps_hold(idx) and \
                set(idx.get("files", {})) <= set(r.files) else {}
            digests[name] = digest
            _save_index(f, r, digests)
    return digest


def dependencies(modname: str, entry: str | None = None, *, packages=PROJECT_PACKAGES,
                 path=None) -> set[tuple[str, str]]:
    """The (module, symbol) pairs `fingerprint(modname, entry)` hashes: a symbol's definition
    or its import binding; (module, "*") for a whole module; (module, "<init>") for a module's
    import-time statements (listed only where there are some)."""
    out = set()
    for n in _closure(modname, entry, packages, path)[1]:
        if n[0] in ("sym", "bind"):
            out.add((n[1], n[2]))
        elif n[0] == "mod":
            out.add((n[1], "*"))
        else:
            out.add((n[1], "<init>"))
    return out
