"""Per-file analysis for store/fingerprint.py: each project source file parsed once into its
top-level statements (normalised AST digest, the names each binds and reads, its imports),
memoised in-process by (path, size, mtime_ns) and on disk by the sha256 of the bytes.
"""

from __future__ import annotations

import ast
import hashlib
import json
import os
import re
import sys
import threading
from pathlib import Path

from .hashing import tokenize

PROJECT_PACKAGES = ("stages", "store")
FORMAT = 3  # bump when the per-file analysis below changes (invalidates the disk cache)

_DOTTED = re.compile(r"[A-Za-z_]\w*(?:\.[A-Za-z_]\w*)+")
_NAME = re.compile(r"[A-Za-z_]\w*")
_COMPOUND = (ast.If, ast.For, ast.AsyncFor, ast.While, ast.With, ast.AsyncWith, ast.Try,
             ast.Match) + ((ast.TryStar,) if hasattr(ast, "TryStar") else ())
_DYNAMIC = ("globals", "eval", "exec")  # a statement using these may read any module-level name


# ---------------------------------------------------------------------------------------------
# per-file analysis (pure function of the source bytes; JSON-able so it can be cached on disk)
# ---------------------------------------------------------------------------------------------
def _is_noop(s: ast.stmt) -> bool:
    """Docstrings and other bare constants, `pass`: no effect at run time."""
    return isinstance(s, ast.Pass) or (isinstance(s, ast.Expr) and isinstance(s.value, ast.Constant))


class _Strip(ast.NodeTransformer):
    """Drop docstrings (and any bare constant statement, `pass`) from every statement list."""

    def generic_visit(self, node):
        super().generic_visit(node)
        for fld in ("body", "orelse", "finalbody"):
            stmts = getattr(node, fld, None)
            if isinstance(stmts, list) and any(isinstance(s, ast.stmt) and _is_noop(s) for s in stmts):
                kept = [s for s in stmts if not _is_noop(s)]
                setattr(node, fld, kept or ([ast.Pass()] if fld == "body" else []))
        return node


def _is_main_guard(node: ast.stmt) -> bool:
    """`if __name__ == "__main__":` (not run on import)."""
    t = getattr(node, "test", None)
    return (isinstance(node, ast.If) and not node.orelse and isinstance(t, ast.Compare)
            and isinstance(t.left, ast.Name) and t.left.id == "__name__" and len(t.ops) == 1
            and isinstance(t.ops[0], ast.Eq) and isinstance(t.comparators[0], ast.Constant)
            and t.comparators[0].value == "__main__")


def _import_specs(node) -> list[list]:
    if isinstance(node, ast.Import):
        return [["i", a.name, a.asname] for a in node.names]
    return [["f", node.level or 0, node.module or "", a.name, a.asname] for a in node.names]


class _Scan(ast.NodeVisitor):
    """Names a statement uses (with their attribute chains), the imports in it (at module scope
    or inside a function / class body), and string constants that look like module names."""

    def __init__(self):
        self.refs: set[tuple[str, tuple[str, ...]]] = set()
        self.mods: set[str] = set()
        self.top: list[list] = []
        self.local: list[list] = []
        self.depth = 0

    def visit_Name(self, n):
        self.refs.add((n.id, ()))

    def visit_Attribute(self, n):
        chain, cur = [], n
        while isinstance(cur, ast.Attribute):
            chain.append(cur.attr)
            cur = cur.value
        if isinstance(cur, ast.Name):
            self.refs.add((cur.id, tuple(reversed(chain))))
        else:
            self.visit(cur)

    def _scope(self, n):
        self.depth += 1
        self.generic_visit(n)
        self.depth -= 1

    visit_FunctionDef = visit_AsyncFunctionDef = visit_ClassDef = visit_Lambda = _scope

    def _import(self, n):
        (self.top if self.depth == 0 else self.local).extend(_import_specs(n))

    visit_Import = visit_ImportFrom = _import

    def visit_Constant(self, n):
        if isinstance(n.value, str) and len(n.value) < 200:
            if _DOTTED.fullmatch(n.value):
                self.mods.add(n.value)  # maybe a module name (importlib)
            if _NAME.fullmatch(n.value) or _DOTTED.fullmatch(n.value):
                # maybe a forward reference ("Cfg" annotations pydantic resolves), getattr name
                parts = n.value.split(".")
                self.refs.add((parts[0], tuple(parts[1:])))


def _bound(node: ast.AST) -> set[str]:
    """Names a module-level statement binds (or deletes) in the module namespace."""
    out: set[str] = set()

    def walk(n):
        if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            out.add(n.name)
            return
        if isinstance(n, (ast.Lambda, ast.ListComp, ast.SetComp, ast.DictComp, ast.GeneratorExp,
                          ast.Import, ast.ImportFrom)):
            return
        if isinstance(n, ast.Name) and isinstance(n.ctx, (ast.Store, ast.Del)):
            out.add(n.id)
        elif isinstance(n, ast.ExceptHandler) and n.name:
            out.add(n.name)
        elif isinstance(n, (ast.MatchAs, ast.MatchStar)) and n.name:
            out.add(n.name)
        elif isinstance(n, ast.MatchMapping) and n.rest:
            out.add(n.rest)
        for c in ast.iter_child_nodes(n):
            walk(c)

    walk(node)
    return out


def _mutates(targets) -> bool:
    """An assignment target that changes an existing object (`X[k] = v`, `X.a = v`)."""
    return any(isinstance(n, (ast.Attribute, ast.Subscript)) and isinstance(n.ctx, ast.Store)
               for t in targets for n in ast.walk(t))


def _analyse(source: bytes, filename: str) -> list[list]:
    """One record per module-level statement that matters:
    [digest, kind, bound names, module-scope imports, nested imports, refs ("name.attr.attr"),
    module strings];
    kind: "import", "def" (binds names), "init" (binds none: run on import), "both"."""
    try:
        tree = ast.parse(source, filename=filename)
    except (SyntaxError, ValueError):
        # cannot be imported either; key on its bytes so any edit re-keys
        return [[tokenize(source), "init", [], [], [], [], []]]
    tree = _Strip().visit(tree)
    out = []
    for node in tree.body:
        if _is_noop(node) or _is_main_guard(node) or isinstance(node, (ast.Global, ast.Nonlocal)):
            continue
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            out.append([None, "import", [], _import_specs(node), [], [], []])
            continue
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names, kind = [node.name], "def"
        elif isinstance(node, (ast.Assign, ast.AnnAssign, ast.AugAssign)) or \
                type(node).__name__ == "TypeAlias":
            targets = node.targets if isinstance(node, ast.Assign) else [getattr(node, "target", None)
                                                                         or node.name]
            names = sorted(set().union(*(_bound(t) for t in targets)))
            kind = ("both" if _mutates(targets) else "def") if names else "init"
        elif isinstance(node, _COMPOUND) or isinstance(node, ast.Delete):
            names, kind = sorted(_bound(node)), "both"
        else:  # expressions (calls, registrations), raise, assert
            names, kind = [], "init"
        sc = _Scan()
        sc.visit(node)
        refs = sorted(".".join((r,) + c) for r, c in sc.refs)
        out.append([tokenize(ast.dump(node, include_attributes=False)), kind, names, sc.top,
                    sc.local, refs, sorted(sc.mods)])
    return out


# ---------------------------------------------------------------------------------------------
# memo (in-process by path, size, mtime; on disk by content)
# ---------------------------------------------------------------------------------------------
def _bind_name(spec: list) -> str:
    if spec[0] == "i":
        return spec[2] or spec[1].split(".")[0]
    return spec[4] or spec[3]


class _Module:
    """A parsed module: statements and who binds which name."""

    __slots__ = ("stmts", "defs", "imps", "stars", "init", "top", "is_pkg")

    def __init__(self, records: list[list], is_pkg: bool):
        self.is_pkg = is_pkg
        self.stmts = []
        self.defs: dict[str, list[int]] = {}  # name -> statements (not imports) binding it
        self.imps: dict[str, list[list]] = {}  # name -> import specs binding it, in source order
        self.stars: list[list] = []
        self.init: list[int] = []  # statements run on import that bind no name (or compound)
        self.top: list[list] = []  # every module-scope import spec
        for digest, kind, names, top, local, refs, mods in records:
            limps: dict[str, list[list]] = {}
            for spec in local:
                if spec[0] == "i" or spec[3] != "*":
                    limps.setdefault(_bind_name(spec), []).append(spec)
            for spec in top:
                self.top.append(spec)
                if spec[0] == "f" and spec[3] == "*":
                    self.stars.append(spec)
                else:
                    self.imps.setdefault(_bind_name(spec), []).append(spec)
            if kind == "import":
                continue
            i = len(self.stmts)
            split = [r.split(".") for r in refs]
            self.stmts.append((digest, limps, [(r[0], tuple(r[1:])) for r in split], mods))
            for n in names:
                self.defs.setdefault(n, []).append(i)
            if kind in ("init", "both"):
                self.init.append(i)


_MEMO: dict[tuple, _Module] = {}
_MEMO_LOCK = threading.Lock()


def _cache_dir() -> Path | None:
    d = os.environ.get("WRISTFLOW_CACHE")
    if d == "off":
        return None
    try:
        base = Path(d) if d else Path(os.environ.get("XDG_CACHE_HOME") or
                                      Path.home() / ".cache") / "wristflow"
    except RuntimeError:  # no home directory
        return None
    return base / f"fingerprint-{FORMAT}-py{sys.version_info[0]}{sys.version_info[1]}"


def _records(path: Path) -> list[list]:
    data = path.read_bytes()
    key = hashlib.sha256(data).hexdigest()
    cdir = _cache_dir()
    cfile = cdir / key[:2] / f"{key}.json" if cdir is not None else None
    if cfile is not None:
        try:
            return json.loads(cfile.read_text())
        except (OSError, ValueError):
            pass
    records = _analyse(data, str(path))
    if cfile is not None:
        _write_json_atomic(cfile, records)
    return records


def _write_json_atomic(f: Path, obj) -> None:
    """Write a cache file whole or not at all (a temp file renamed into place); a cache that
    cannot be written is skipped, never an error."""
    try:
        f.parent.mkdir(parents=True, exist_ok=True)
        tmp = f.with_name(f".{f.name}.{os.getpid()}.{threading.get_ident()}.tmp")
        tmp.write_text(json.dumps(obj, separators=(",", ":")))
        os.replace(tmp, f)
    except OSError:
        pass


def _parse(path: str, st: os.stat_result) -> _Module:
    memo_key = (path, st.st_size, st.st_mtime_ns)
    mod = _MEMO.get(memo_key)
    if mod is None:
        mod = _Module(_records(Path(path)), os.path.basename(path) == "__init__.py")
        with _MEMO_LOCK:
            for k in [k for k in _MEMO if k[0] == path]:  # older versions of the file
                del _MEMO[k]
            _MEMO[memo_key] = mod
    return mod


_EMPTY_PKG = _Module([], True)  # a namespace package (a folder without __init__.py)
