"""Memoised sub-computations of a whole-clip stage (issue 16: a changed frame recomputes only
what it touches, inside a whole-clip stage too).

A whole-clip or streaming stage function that takes `memo` gets a `Memo`: `memo(what,
compute)` returns `compute()`'s arrays, or the arrays stored under the digest of `what`
(everything the computation reads: frame content hashes, points, poses, options) by this
artifact or by the stage's previous artifact of the same identity (same code and
parameters). An entry taken from the previous artifact is hard-linked into the new one, so
the chain of reruns keeps it and gc of the old artifact loses nothing. Entries are a cache:
they are not part of the artifact's outputs or content hash, and a missing or unreadable
entry is computed again. Only a local store keeps them (on object storage every call
computes).

    tracks, visible = memo(["klt", frame_hashes, points, options],
                           lambda: klt_track(...))
"""

from __future__ import annotations

import os
import threading
from pathlib import Path

import numpy as np

from store.backend import _link_tree
from store.hashing import tokenize


class Memo:
    """memo(what, compute) -> compute()'s arrays (an array or a tuple of them), stored under
    tokenize(what) in `folder` and looked up in `previous` (another artifact's folder)."""

    def __init__(self, folder: Path | None, previous: Path | None = None):
        self.folder, self.previous = folder, previous
        self.hits = self.misses = 0
        self._lock = threading.Lock()

    def __call__(self, what, compute):
        if self.folder is None:
            self.misses += 1
            return compute()
        key = tokenize(what)
        got = self._load(self.folder / f"{key}.npz")
        if got is None and self.previous is not None:
            old = self.previous / f"{key}.npz"
            got = self._load(old)
            if got is not None:
                _link_tree(old, self.folder / f"{key}.npz")    # a copy on another file system
        if got is not None:
            with self._lock:
                self.hits += 1
            return got
        value = compute()
        self._save(self.folder / f"{key}.npz", value)
        with self._lock:
            self.misses += 1
        return value

    @staticmethod
    def _load(path: Path):
        try:
            with np.load(path, allow_pickle=False) as z:
                n = int(z["n"])
                parts = tuple(z[f"a{i}"] for i in range(max(n, 1)))
        except (OSError, KeyError, ValueError):
            return None
        return parts[0] if n == 0 else parts

    def _save(self, path: Path, value) -> None:
        parts = value if isinstance(value, tuple) else (value,)
        arrays = {f"a{i}": np.asarray(v) for i, v in enumerate(parts)}
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
        with open(tmp, "wb") as f:
            # compressed: masks (a frame's skin region) shrink to a few KiB
            np.savez_compressed(f, n=np.int64(len(parts) if isinstance(value, tuple) else 0),
                                **arrays)
        os.replace(tmp, path)

    def summary(self) -> str:
        n = self.hits + self.misses
        return f"{self.hits} of {n} sub-computations taken from its previous artifact" if n \
            else ""
