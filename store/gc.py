"""Garbage collection: drop artifacts that no kept run manifest (nor a config the user names)
refers to, and the leftovers of killed runs and killed collections.

Safety rules (each has a test in tests/test_gc.py):

* gc holds the store's gc lock exclusively, and a run registers (writes its first manifest,
  which names every key it will make or read) under the same lock held shared. So a run is
  either registered before gc decides, and everything it needs is kept, or it starts after.
* Artifacts of live runs (their run lock is held) and artifacts being written (their own lock
  is held) are never removed, whatever --keep-runs says.
* An artifact is removed by renaming its folder into tmp/ (atomic) and deleting it there: a
  killed gc leaves it whole or absent, never "done" without its data.
* Links are never followed: a linked stage or artifact folder is not the store's to delete,
  and a folder that is not a store is refused.

On a remote store (s3://) the locks are leases (store/remote.py) and an artifact is deleted
done.json first, then its chunk markers, then the rest: a killed gc leaves it absent or
partial (its chunks are redone), never done without its data. It has no `*.partial` files
and no tmp/ (whole-clip stages stage their files locally).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from .artifact import Store
from .lock import LockTimeout, is_locked


class GcRefused(ValueError):
    """gc did nothing: one line says why (runs kept registering past the timeout, ...)."""


class NotAStore(GcRefused):
    """gc was pointed at a folder that is not a wristflow store."""


@dataclass
class GcReport:
    removed: list[tuple[str, int]] = field(default_factory=list)  # ("stage/key", bytes)
    kept: int = 0
    kept_live: int = 0          # kept because a live run needs them
    live_runs: int = 0
    partial_files: int = 0
    tmp_dirs: int = 0           # leftovers in tmp/: killed deletes, killed whole-clip stages
    manifests_removed: int = 0
    bytes_freed: int = 0


def collect(store: Store, *, keep_runs: int | None = None, dry_run: bool = False,
            keep_keys=(), lock_timeout: float | None = 60.0, on_wait=None) -> GcReport:
    """Remove artifacts not referenced by a kept manifest nor listed in keep_keys, stale
    `*.partial` files and tmp/ leftovers.

    keep_runs: keep only the newest N manifests of finished runs (older ones are removed
    first); None keeps all. Manifests of live runs are always kept. keep_keys: (stage, key)
    pairs to keep in any case (what the configs a user names need). dry_run: change nothing,
    report what would go. lock_timeout: seconds to wait for runs that are registering.
    """
    if not store.io.exists(store.root):
        return GcReport()
    if not store.is_store():
        raise NotAStore(f"{store.root} is not a wristflow store (no store.json or artifacts/ "
                        "folder); nothing removed")
    try:
        with store.gc_lock(exclusive=True, timeout=lock_timeout, on_wait=on_wait):
            return _collect(store, keep_runs, dry_run, set(keep_keys))
    except LockTimeout as e:
        raise GcRefused(f"gc: {e}") from None


def _collect(store: Store, keep_runs, dry_run, keep_keys) -> GcReport:
    rep = GcReport()
    manifests = store.manifests()
    live = [m for m in manifests if store.run_is_live(str(m.get("run", "")))]
    rep.live_runs = len(live)
    ended = [m for m in manifests if m not in live]
    if keep_runs is not None and len(ended) > keep_runs:
        old, ended = ended[: len(ended) - keep_runs], ended[len(ended) - keep_runs:]
        for m in old:
            rep.manifests_removed += 1
            if not dry_run:
                store.remove_manifest(m)
    live_keys = {k for m in live for k in _keys(m)}
    referenced = live_keys | keep_keys | {k for m in ended for k in _keys(m)}
    arts = store.all_artifacts()
    busy = {a.dir for a in arts if store.io.is_locked(a.lock_path())}   # being written now
    referenced = _with_bases(store, referenced | {(a.stage, a.key) for a in arts
                                                  if a.dir in busy})
    for art in arts:
        if (art.stage, art.key) in referenced or art.dir in busy:
            rep.kept += 1
            rep.kept_live += (art.stage, art.key) in live_keys
            continue
        size = art.size_bytes()
        rep.removed.append((f"{art.stage}/{art.key}", size))
        rep.bytes_freed += size
        if not dry_run:
            store.delete_dir(art.dir)
            store.io.unlink(art.lock_path())
    if store.io.local:      # a remote store has none of these: objects are whole, tmp/ is
        _partials(store, busy, rep, dry_run)      # local, and chunks are not content-linked
        _tmp_leftovers(store, rep, dry_run)
        if not dry_run:
            _stale_objects(store)
    return rep


def _stale_objects(store: Store) -> None:
    """Drop objects/ index entries whose file is gone or was replaced (the chunk it named
    went with its artifact; the other links to it are ordinary files and stay)."""
    d = store.root / "objects"
    if not d.is_dir() or d.is_symlink():
        return
    from .artifact import object_entry_holds

    for entry in d.glob("*/*.json"):
        if object_entry_holds(store.root, entry) is None:
            entry.unlink(missing_ok=True)


def _with_bases(store: Store, keys: set) -> set:
    """keys and, transitively, the artifacts their delta outputs are stored against (an
    output kept as its XOR with another artifact's array cannot outlive that array)."""
    out, todo = set(keys), list(keys)
    while todo:
        stage, key = todo.pop()
        info = store.artifact(stage, key).plan_info_safe()
        for b in info.get("bases", {}).values():
            ref = (b[0], b[1])
            if ref not in out:
                out.add(ref)
                todo.append(ref)
    return out


def _keys(manifest: dict) -> set[tuple[str, str]]:
    """(stage, key) of what a manifest's run made or read, and of what it planned to."""
    out = {(name, st.get("key")) for name, st in manifest.get("stages", {}).items()}
    out |= set(manifest.get("planned", {}).items())
    return out


def _partials(store: Store, busy: set, rep: GcReport, dry_run: bool) -> None:
    """`*.partial` files of killed writes: in artifacts/ (outside the `busy` artifact folders,
    being written), runs/ and the store's own top-level files. os.walk does not follow
    links."""
    places = [store.root / "artifacts", store.root / "runs"]
    found = [store.root / f for f in os.listdir(store.root) if f.endswith(".partial")
             and (store.root / f).is_file() and not (store.root / f).is_symlink()]
    for place in places:
        if not place.is_dir() or place.is_symlink():
            continue
        for root, dirs, files in os.walk(place):
            r = Path(root)
            dirs[:] = [d for d in dirs if (r / d) not in busy]
            found += [r / f for f in files if f.endswith(".partial")]
    for p in found:
        rep.partial_files += 1
        if not dry_run:
            p.unlink(missing_ok=True)


def _tmp_leftovers(store: Store, rep: GcReport, dry_run: bool) -> None:
    """tmp/gc-* (a delete that was killed) and tmp/<stage>-* (files of a whole-clip stage that
    was killed), the latter only when no artifact of that stage is being written."""
    import shutil

    tmp = store.root / "tmp"
    if not tmp.is_dir() or tmp.is_symlink():
        return
    locks = store.root / "locks"
    writing = {p.stem.rsplit("-", 1)[0] for p in locks.glob("*.lock")
               if not p.name.startswith(("run-", "gc.")) and is_locked(p)} \
        if locks.is_dir() else set()
    for d in sorted(tmp.iterdir()):
        if d.is_symlink():
            if not dry_run:
                d.unlink()
            rep.tmp_dirs += 1
            continue
        if not d.name.startswith("gc-") and d.name.rsplit("-", 1)[0] in writing:
            continue
        rep.tmp_dirs += 1
        if not dry_run:
            shutil.rmtree(d, ignore_errors=True) if d.is_dir() else d.unlink(missing_ok=True)
