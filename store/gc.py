"""Garbage collection: drop artifacts that no run manifest refers to, and leftovers of kills."""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

from .artifact import Store
from .lock import is_locked


@dataclass
class GcReport:
    removed: list[str] = field(default_factory=list)  # "stage/key" of removed artifacts
    kept: int = 0
    partial_files: int = 0
    manifests_removed: int = 0
    bytes_freed: int = 0


def collect(store: Store, *, keep_runs: int | None = None, dry_run: bool = False) -> GcReport:
    """Remove artifacts not referenced by a kept manifest, stale `*.partial` files and free locks.

    keep_runs: keep only the newest N manifests (older ones are removed first); None keeps all.
    An artifact whose lock is held by a running process is never removed.
    """
    rep = GcReport()
    manifests = store.manifests()
    if keep_runs is not None and len(manifests) > keep_runs:
        old = manifests[: len(manifests) - keep_runs]
        manifests = manifests[len(manifests) - keep_runs:]
        for m in old:
            rep.manifests_removed += 1
            if not dry_run:
                os.remove(m["_path"])
    referenced = set()
    for m in manifests:
        for name, st in m.get("stages", {}).items():
            referenced.add((name, st.get("key")))
    for art in store.all_artifacts():
        if (art.stage, art.key) in referenced:
            rep.kept += 1
            continue
        if is_locked(art.lock_path()):
            rep.kept += 1
            continue
        rep.removed.append(f"{art.stage}/{art.key}")
        rep.bytes_freed += art.size_bytes()
        if not dry_run:
            shutil.rmtree(art.dir, ignore_errors=True)
            try:
                art.lock_path().unlink()
            except FileNotFoundError:
                pass
    busy = [a.dir for a in store.all_artifacts() if is_locked(a.lock_path())]
    for root, _dirs, files in os.walk(store.root):
        if any(Path(root).is_relative_to(b) for b in busy):
            continue  # a running write owns its temp files
        for f in files:
            if f.endswith(".partial"):
                p = Path(root) / f
                rep.partial_files += 1
                if not dry_run:
                    try:
                        p.unlink()
                    except FileNotFoundError:
                        pass
    return rep
