"""Strict canonical hashing of parameters, and content hashes of external files.

`tokenize(value)` turns a value into a sha256 hex digest that is the same in every process and on
every run. Only values with one obvious canonical form are accepted; anything else raises
`UnhashableError` (a random or id-based fallback would silently defeat the cache).
"""

from __future__ import annotations

import dataclasses
import enum
import hashlib
import json
import math
import os
import struct
import sys
import threading
from pathlib import Path


class UnhashableError(TypeError):
    """A parameter has no deterministic canonical form."""


def _feed(h, value, path: str) -> None:
    """Feed a canonical, type-tagged encoding of `value` into hash `h`. numpy is not imported
    for it: a value can only be a numpy one once something else has imported numpy (a no-op
    run that hashes plain config values never loads it)."""
    np = sys.modules.get("numpy")
    if value is None:
        h.update(b"N")
    elif isinstance(value, bool):
        h.update(b"T" if value else b"F")
    elif isinstance(value, enum.Enum):
        _feed(h, value.value, path)
    elif isinstance(value, int) or (np is not None and isinstance(value, np.integer)):
        s = str(int(value)).encode()
        h.update(b"i%d:" % len(s) + s)
    elif isinstance(value, float) or (np is not None and isinstance(value, np.floating)):
        f = float(value)
        if math.isnan(f):
            raise UnhashableError(f"{path or 'value'}: NaN has no canonical hash")
        if f.is_integer() and abs(f) < 2**53:
            f = float(int(f))  # -0.0 and 0.0 hash alike
        h.update(b"f" + struct.pack("<d", f))
    elif isinstance(value, str):
        b = value.encode()
        h.update(b"s%d:" % len(b) + b)
    elif isinstance(value, bytes):
        h.update(b"b%d:" % len(value) + value)
    elif isinstance(value, (list, tuple)):
        h.update(b"l%d[" % len(value))
        for i, v in enumerate(value):
            _feed(h, v, f"{path}[{i}]")
        h.update(b"]")
    elif isinstance(value, dict):
        keys = list(value)
        if not all(isinstance(k, str) for k in keys):
            raise UnhashableError(f"{path or 'value'}: dict keys must be strings, got {keys!r}")
        h.update(b"d%d{" % len(keys))
        for k in sorted(keys):
            _feed(h, k, path)
            _feed(h, value[k], f"{path}.{k}" if path else k)
        h.update(b"}")
    elif np is not None and isinstance(value, np.ndarray):
        if value.dtype == object:
            raise UnhashableError(f"{path or 'value'}: object arrays have no canonical hash")
        a = np.ascontiguousarray(value)
        h.update(b"a" + a.dtype.str.encode() + repr(a.shape).encode())
        h.update(a.tobytes())
    elif hasattr(value, "model_dump") and callable(value.model_dump):  # pydantic v2 model
        h.update(b"M" + type(value).__name__.encode())
        _feed(h, value.model_dump(mode="python"), path)
    elif dataclasses.is_dataclass(value) and not isinstance(value, type):
        h.update(b"D" + type(value).__name__.encode())
        _feed(h, {f.name: getattr(value, f.name) for f in dataclasses.fields(value)}, path)
    elif isinstance(value, Path):
        raise UnhashableError(
            f"{path or 'value'}: a path is hashed by its content; declare it as an external input"
        )
    else:
        raise UnhashableError(
            f"{path or 'value'}: cannot hash a value of type {type(value).__name__} deterministically"
        )


def tokenize(value) -> str:
    """sha256 hex of the canonical encoding of `value`; raises UnhashableError."""
    h = hashlib.sha256()
    _feed(h, value, "")
    return h.hexdigest()


def hash_file(path: Path) -> str:
    """sha256 hex of a file's bytes, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


class FileHashCache:
    """Content hashes of external files, memoised by (path, size, mtime) in a JSON file.

    A folder hashes as the sorted list of (relative name, content hash) of the files inside it.
    """

    def __init__(self, cache_path: Path | None):
        self.cache_path = cache_path
        self._lock = threading.Lock()
        self._memo: dict[str, list] = {}
        self._dirty = False
        if cache_path is not None and cache_path.exists():
            try:
                self._memo = json.loads(cache_path.read_text())
            except (OSError, ValueError):
                self._memo = {}

    def hash_path(self, path: str | os.PathLike) -> str:
        p = Path(path).resolve()
        if p.is_dir():
            parts = []
            for f in sorted(q for q in p.rglob("*") if q.is_file()):
                parts.append([str(f.relative_to(p)), self._hash_one(f)])
            return tokenize(parts)
        if not p.exists():
            raise FileNotFoundError(f"input file not found: {path}")
        return self._hash_one(p)

    def _hash_one(self, p: Path) -> str:
        st = p.stat()
        stamp = [st.st_size, st.st_mtime_ns]
        k = str(p)
        with self._lock:
            hit = self._memo.get(k)
            if hit is not None and hit[:2] == stamp:
                return hit[2]
        digest = hash_file(p)
        with self._lock:
            self._memo[k] = stamp + [digest]
            self._dirty = True
        return digest

    def save(self) -> None:
        if self.cache_path is None or not self._dirty:
            return
        with self._lock:
            try:
                self.cache_path.parent.mkdir(parents=True, exist_ok=True)
                tmp = self.cache_path.with_suffix(f".{os.getpid()}.tmp")
                tmp.write_text(json.dumps(self._memo))
                os.replace(tmp, self.cache_path)
            except OSError:     # a read-only store: the memo is only a cache, hash again
                return
            self._dirty = False
