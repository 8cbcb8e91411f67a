"""Where a store's bytes live. `LocalIO` is a folder on this machine (the fast path: plain os
calls, atomic renames, hard links, flock); `store.remote.FsspecIO` is an fsspec URL such as
s3://bucket/path (single PUTs, server-side copies, leases). `Store` and `Artifact` do all
their I/O through one of the two, by the same small set of calls, on paths under the root.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path


def is_url(root) -> bool:
    """A store given as `protocol://...` (not a local folder)."""
    return "://" in str(root)


def _atomic_json(path: Path, obj, sync: bool = True) -> None:
    """Write JSON to a temp file and rename it into place (a reader sees the old file or the
    new one, never half of one). sync: fsync it first. Chunk markers skip that: the zarr chunk
    files they vouch for are not fsynced either (zarr does not), so a marker's fsync would
    promise nothing after a power cut; after a killed process both are in the page cache.
    done.json is fsynced, once per artifact."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{time.monotonic_ns()}.partial")
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1, sort_keys=True, default=str)
        if sync:
            f.flush()
            os.fsync(f.fileno())
    os.replace(tmp, path)


def _link_file(src: str, dst: str) -> None:
    try:
        os.link(src, dst)
    except FileExistsError:
        os.unlink(dst)
        try:
            os.link(src, dst)
        except OSError:
            shutil.copy2(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def _link_tree(src: Path, dst: Path) -> None:
    """Hard-link every file under src to the same place under dst (a copy where a link
    fails: another file system). zarr replaces a chunk file by renaming a new one over it, so
    a link is never written through. src may be one file (the chunk of a 1-D array). Plain
    os calls on strings: a chunk's reuse links thousands of these small trees."""
    s, d = os.fspath(src), os.fspath(dst)
    try:
        with os.scandir(s) as it:
            entries = list(it)
    except NotADirectoryError:
        os.makedirs(os.path.dirname(d), exist_ok=True)
        _link_file(s, d)
        return
    except FileNotFoundError:
        return
    stack = [(d, entries)]
    while stack:
        out, entries = stack.pop()
        try:
            os.mkdir(out)
        except FileExistsError:
            pass
        except FileNotFoundError:
            os.makedirs(out, exist_ok=True)
        for e in entries:
            target = os.path.join(out, e.name)
            if e.is_dir(follow_symlinks=False):
                with os.scandir(e.path) as it:
                    stack.append((target, list(it)))
            else:
                _link_file(e.path, target)


def _dir_size(p: Path, own: bool = False) -> int:
    total = 0
    stack = [os.fspath(p)]
    while stack:
        try:
            it = os.scandir(stack.pop())
        except OSError:
            continue
        with it:
            for e in it:
                try:
                    if e.is_dir(follow_symlinks=False):
                        stack.append(e.path)
                        continue
                    st = e.stat(follow_symlinks=False)
                except OSError:
                    continue
                total += st.st_size // max(1, st.st_nlink) if own else st.st_size
    return total


class LocalIO:
    """A store in a local folder: what the store always did, call for call."""

    local = True

    def __init__(self, root: Path):
        self.root = root

    def url(self, path: Path) -> str:
        return str(path)

    # -- objects ------------------------------------------------------------------------------
    def read_text(self, path: Path) -> str:
        return path.read_text()

    def write_json(self, path: Path, obj, sync: bool = True) -> None:
        _atomic_json(path, obj, sync)

    def exists(self, path: Path) -> bool:
        return path.exists()

    def is_file(self, path: Path) -> bool:
        return path.is_file()

    def are_files(self, paths) -> bool:
        return all(p.is_file() for p in paths)

    def mkdir(self, path: Path) -> None:
        path.mkdir(parents=True)

    def unlink(self, path: Path) -> None:
        path.unlink(missing_ok=True)

    def mtime(self, path: Path) -> float:
        return path.stat().st_mtime

    def read_jsons(self, d: Path) -> dict[str, str]:
        """{stem: text} of the *.json files in folder d (unreadable ones left out)."""
        out = {}
        if d.exists():
            for f in d.glob("*.json"):
                try:
                    out[f.stem] = f.read_text()
                except OSError:
                    pass
        return out

    def subdirs(self, d: Path, links: bool = True) -> list[str]:
        """Sorted names of the folders in d (links: also links to folders)."""
        if not d.exists():
            return []
        return sorted(p.name for p in d.iterdir()
                      if p.is_dir() and (links or not p.is_symlink()))

    def tree_size(self, d: Path, own: bool = False) -> int:
        return _dir_size(d, own) if d.exists() else 0

    def link_tree(self, src: Path, dst: Path) -> None:
        _link_tree(src, dst)

    def delete_tree(self, d: Path) -> None:
        """Remove folder d of this store without ever following a link out of it: renamed
        into tmp/gc-* first (atomic), then removed. A link is unlinked, not followed."""
        if d.is_symlink():
            d.unlink()
            return
        if not d.exists():
            return
        tmp = self.root / "tmp"
        tmp.mkdir(parents=True, exist_ok=True)
        aside = tmp / f"gc-{d.parent.name}-{d.name}-{os.getpid()}-{time.monotonic_ns()}"
        try:
            os.replace(d, aside)
        except OSError:          # another file system (a stage folder linked elsewhere)
            (d / "done.json").unlink(missing_ok=True)   # first: no longer looks done
            shutil.rmtree(d, ignore_errors=True)
            return
        shutil.rmtree(aside, ignore_errors=True)

    def zarr_store(self, path: Path, mode: str):
        return path

    # -- files outputs ------------------------------------------------------------------------
    def files_dir(self, d: Path) -> Path:
        d.mkdir(parents=True, exist_ok=True)
        return d

    def take_files(self, local: Path, d: Path) -> None:
        """Move a folder of finished file outputs into the store as folder d."""
        shutil.move(str(local), str(d))

    def upload_files(self, d: Path) -> None:
        """Nothing to do: files_dir() is the store's own folder."""

    def local_file(self, path: Path, digest: str | None) -> Path:
        return path

    def get_file(self, path: Path, dest: Path) -> None:
        shutil.copyfile(path, dest)

    def hash_files(self, d: Path) -> dict[str, str]:
        from .hashing import hash_file

        out = {}
        if d.exists():
            for f in sorted(d.iterdir()):
                if f.is_file() and not f.name.startswith("."):
                    out[f.name] = hash_file(f)
        return out

    def tmp_dir(self, prefix: str) -> Path:
        """A fresh folder for a whole-clip stage's files (under the store's tmp/: the same file
        system, so moving it in is a rename; gc removes what a kill left)."""
        import tempfile

        (self.root / "tmp").mkdir(parents=True, exist_ok=True)
        return Path(tempfile.mkdtemp(prefix=prefix, dir=self.root / "tmp"))

    # -- locks --------------------------------------------------------------------------------
    def lock(self, path: Path, run_id: str, *, timeout: float | None = None, on_wait=None):
        from .lock import ArtifactLock

        return ArtifactLock(path, run_id, timeout=timeout, on_wait=on_wait)

    def is_locked(self, path: Path) -> bool:
        from .lock import is_locked

        return is_locked(path)

    def store_lock(self, path: Path, *, exclusive: bool, timeout: float | None, on_wait,
                   what: str):
        from .lock import StoreLock

        return StoreLock(path, exclusive=exclusive, timeout=timeout, on_wait=on_wait, what=what)
