"""A store on object storage: any fsspec URL that zarr opens (s3:// through s3fs).

What replaces the local folder's guarantees:

* JSON (markers, done.json, plan.json, manifests) is one PUT, which S3 makes visible whole or
  not at all; each is written after the data it vouches for, as on a local store.
* Chunk reuse copies a chunk's objects on the server (CopyObject) where a local store
  hard-links them.
* File outputs (mp4, png, ply) are written into a local folder and uploaded at finalize, before
  done.json; readers get a local copy, downloaded once into a cache named by content hash.
* Locks are lease objects, created with a conditional PUT (If-None-Match: *), holding owner and
  expiry, renewed by a heartbeat thread (If-Match: the lease's ETag) and taken over only
  once expired (If-Match again, so two takers cannot both win). Leases need S3's conditional
  writes; other protocols read and write but cannot lock.

Credentials and endpoint come from the environment, as botocore reads them
(AWS_ACCESS_KEY_ID, AWS_SECRET_ACCESS_KEY, AWS_ENDPOINT_URL, AWS_DEFAULT_REGION, AWS_PROFILE):
dask workers inherit them from the environment they are started in.
"""

from __future__ import annotations

import json
import os
import socket
import tempfile
import threading
import time
import uuid
from pathlib import Path, PurePosixPath

from .lock import LockTimeout


def lease_seconds() -> float:
    """How long a lease lives without a heartbeat: $FLOW_LEASE_SECONDS, default 60."""
    try:
        return max(1.0, float(os.environ.get("FLOW_LEASE_SECONDS", "") or 60.0))
    except ValueError:
        return 60.0


def cache_dir() -> Path:
    """$XDG_CACHE_HOME/wristflow (~/.cache/wristflow): local copies of a remote store's files."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "wristflow"


class FsspecIO:
    """A store under an fsspec URL: the same calls as store.backend.LocalIO."""

    local = False

    def __init__(self, url: str):
        from fsspec.core import url_to_fs

        self.protocol = url.split("://", 1)[0]
        # no listing cache: markers and leases are written by other processes and machines
        self.options = {"use_listings_cache": False}
        if self.protocol in ("s3", "s3a"):
            # max_concurrency 1: a GET is one request (more makes s3fs HEAD first for the size)
            self.options["max_concurrency"] = 1
        try:
            self.fs, path = url_to_fs(url, **self.options)
        except (ImportError, ValueError) as e:
            raise ValueError(f"{url}: {e}") from None
        self.root = PurePosixPath(path.rstrip("/"))
        self._staged: dict[str, Path] = {}      # artifact files folder -> local folder
        bucket = str(self.root).split("/", 1)[0]
        try:
            ok = self.fs.exists(bucket)
        except OSError as e:
            raise ValueError(f"cannot reach {url}: {e}") from None
        if not ok:
            raise ValueError(f"{url}: bucket {bucket!r} does not exist; create it first")

    def url(self, path) -> str:
        return f"{self.protocol}://{path}"

    # -- objects ------------------------------------------------------------------------------
    def read_text(self, path) -> str:
        return self.fs.cat_file(str(path)).decode()

    def write_json(self, path, obj, sync: bool = True) -> None:
        self.fs.pipe_file(str(path), json.dumps(obj, indent=1, sort_keys=True,
                                                default=str).encode())

    def exists(self, path) -> bool:
        """An object (a name with a suffix: one HEAD) or a prefix with objects under it."""
        if PurePosixPath(str(path)).suffix:
            return self.is_file(path)
        return self.fs.exists(str(path))

    def is_file(self, path) -> bool:
        return self.are_files([path])

    def are_files(self, paths) -> bool:
        """Whether every one of `paths` is an object (HEADs sent concurrently)."""
        import asyncio

        from fsspec.asyn import sync

        async def head(p):
            bucket, key, _ = self.fs.split_path(str(p))
            try:
                await self.fs._call_s3("head_object", Bucket=bucket, Key=key)
                return True
            except FileNotFoundError:
                return False

        async def heads():
            return await asyncio.gather(*(head(p) for p in paths))
        if not hasattr(self.fs, "_call_s3"):
            return all(self.fs.isfile(str(p)) for p in paths)
        return all(sync(self.fs.loop, heads)) if paths else True

    def mkdir(self, path) -> None:
        """Nothing to do: object stores have no folders."""

    def unlink(self, path) -> None:
        try:
            self.fs.rm_file(str(path))
        except FileNotFoundError:
            pass

    def mtime(self, path) -> float:
        return self.fs.modified(str(path)).timestamp()

    def _ls(self, d) -> list[dict]:
        try:
            return self.fs.ls(str(d), detail=True)
        except FileNotFoundError:
            return []

    def read_jsons(self, d) -> dict[str, str]:
        names = [e["name"] for e in self._ls(d)
                 if e["type"] == "file" and e["name"].endswith(".json")]
        if not names:
            return {}
        got = self.fs.cat(names, on_error="omit")          # fetched concurrently
        return {PurePosixPath(k).stem: v.decode() for k, v in got.items()
                if isinstance(v, bytes)}

    def subdirs(self, d, links: bool = True) -> list[str]:
        return sorted(PurePosixPath(e["name"]).name for e in self._ls(d)
                      if e["type"] == "directory")

    def tree_size(self, d, own: bool = False) -> int:
        """Bytes under d (own is the same: copies are not shared)."""
        try:
            return sum(i.get("size", 0) for i in self.fs.find(str(d), detail=True).values())
        except FileNotFoundError:
            return 0

    def link_tree(self, src, dst) -> None:
        """Copy every object under src to the same place under dst, on the server."""
        src, dst = str(src).rstrip("/"), str(dst).rstrip("/")
        files = self.fs.find(src)
        if files:
            self.fs.copy(files, [dst + f[len(src):] for f in files])

    def delete_tree(self, d) -> None:
        """Remove everything under d: done.json first (no longer looks done), then the chunk
        markers (a kill from here on leaves a partial artifact whose chunks are redone)."""
        d = str(d).rstrip("/")
        self.unlink(f"{d}/done.json")
        for part in (f"{d}/chunks", d):
            try:
                files = self.fs.find(part)
                if files:
                    self.fs.rm(files)
            except FileNotFoundError:
                pass

    def zarr_store(self, path, mode: str):
        from zarr.storage import FsspecStore

        return FsspecStore.from_url(self.url(path), storage_options=self.options,
                                    read_only=mode == "r")

    # -- file outputs -------------------------------------------------------------------------
    def files_dir(self, d) -> Path:
        """A local folder a stage writes its files into; upload_files() sends them."""
        key = str(d)
        if key not in self._staged:
            self._staged[key] = Path(tempfile.mkdtemp(prefix="wf-files-"))
        return self._staged[key]

    def take_files(self, local: Path, d) -> None:
        self._staged[str(d)] = Path(local)

    def hash_files(self, d) -> dict[str, str]:
        from .hashing import hash_file

        local = self._staged.get(str(d))
        if local is None or not local.exists():
            return {}
        return {f.name: hash_file(f) for f in sorted(local.iterdir())
                if f.is_file() and not f.name.startswith(".")}

    def upload_files(self, d) -> None:
        import shutil

        local = self._staged.pop(str(d), None)
        if local is None:
            return
        files = [f for f in sorted(local.iterdir()) if f.is_file() and not f.name.startswith(".")]
        if files:
            self.fs.put([str(f) for f in files], [f"{d}/{f.name}" for f in files])
        shutil.rmtree(local, ignore_errors=True)

    def local_file(self, path, digest: str | None) -> Path:
        """A local copy of object `path`: cached under cache_dir()/objects by its content hash
        (so never stale), or fetched afresh when the hash is not known."""
        name = PurePosixPath(str(path)).name
        if digest is None:
            dest = Path(tempfile.mkdtemp(prefix="wf-file-")) / name
            self.fs.get_file(str(path), str(dest))
            return dest
        dest = cache_dir() / "objects" / digest[:2] / digest / name
        if not dest.is_file():
            dest.parent.mkdir(parents=True, exist_ok=True)
            part = dest.with_name(f".{name}.{os.getpid()}.{uuid.uuid4().hex[:6]}.partial")
            self.fs.get_file(str(path), str(part))
            os.replace(part, dest)
        return dest

    def get_file(self, path, dest: Path) -> None:
        self.fs.get_file(str(path), str(dest))

    def tmp_dir(self, prefix: str) -> Path:
        return Path(tempfile.mkdtemp(prefix=f"wf-{prefix}"))

    # -- conditional writes (S3) --------------------------------------------------------------
    def _s3(self, op: str, path, **kw):
        """One S3 call on object `path`; None when a condition (If-Match / If-None-Match)
        failed or another conditional write raced it."""
        from fsspec.asyn import sync

        if not hasattr(self.fs, "_call_s3"):
            raise ValueError(f"locks on a {self.protocol}:// store need conditional writes, "
                             "which wristflow uses on s3:// only")
        bucket, key, _ = self.fs.split_path(str(path))
        try:
            return sync(self.fs.loop, self.fs._call_s3, op, Bucket=bucket, Key=key, **kw)
        except FileExistsError:
            return None
        except OSError as e:
            if _precondition(e):
                return None
            raise

    def create(self, path, body: bytes) -> str | None:
        """PUT `body` only if no object is at `path`; its ETag, or None when one was."""
        r = self._s3("put_object", path, Body=body, IfNoneMatch="*")
        return None if r is None else r["ETag"]

    def replace(self, path, body: bytes, etag: str) -> str | None:
        """PUT `body` only if the object still has `etag`; its new ETag, or None."""
        r = self._s3("put_object", path, Body=body, IfMatch=etag)
        return None if r is None else r["ETag"]

    def read_lease(self, path) -> tuple[dict, str] | None:
        """(content, ETag) of a lease object, read in one GET; None when there is none."""
        from fsspec.asyn import sync

        bucket, key, _ = self.fs.split_path(str(path))

        async def get():
            r = await self.fs._call_s3("get_object", Bucket=bucket, Key=key)
            async with r["Body"] as body:
                return await body.read(), r["ETag"]
        try:
            data, etag = sync(self.fs.loop, get)
        except FileNotFoundError:
            return None
        try:
            info = json.loads(data or b"{}")
        except ValueError:
            info = {}
        return (info if isinstance(info, dict) else {}), etag

    # -- locks --------------------------------------------------------------------------------
    def lock(self, path, run_id: str, *, timeout: float | None = None, on_wait=None):
        return LeaseLock(self, path, run_id, timeout=timeout, on_wait=on_wait)

    def is_locked(self, path) -> bool:
        got = self.read_lease(path)
        return got is not None and _live(got[0])

    def store_lock(self, path, *, exclusive: bool, timeout: float | None, on_wait, what: str):
        return LeaseStoreLock(self, path, exclusive=exclusive, timeout=timeout,
                              on_wait=on_wait, what=what)


def _precondition(e: OSError) -> bool:
    """An s3fs error for HTTP 412 (a condition failed) or 409 (a conditional write raced)."""
    import errno

    text = str(e)
    return (e.errno in (errno.EINVAL, errno.EBUSY)
            and ("condition" in text.lower() or "conflict" in text.lower()))


def _live(info: dict) -> bool:
    try:
        return float(info.get("expires", 0)) > time.time()
    except (TypeError, ValueError):
        return False


def _who(info: dict) -> str:
    since = info.get("since")
    when = time.strftime("%H:%M:%S", time.localtime(since)) if since else "?"
    return (f"run {info.get('run', '?')} (pid {info.get('pid', '?')} on "
            f"{info.get('host', '?')}, since {when})")


class LeaseLock:
    """An exclusive lease on object `path`, with ArtifactLock's interface.

    Held while the object is ours and unexpired: a heartbeat thread renews it every third of
    `ttl` seconds. A lease whose holder died expires after ttl and is then taken over. If
    another run holds it, `on_wait(message)` is called once and it is polled for, up to
    `timeout` seconds (None: forever), after which LockTimeout says who holds it.
    """

    def __init__(self, io: FsspecIO, path, run_id: str, *, timeout: float | None = None,
                 on_wait=None, ttl: float | None = None):
        self.io, self.path, self.run_id = io, path, run_id
        self.timeout, self.on_wait = timeout, on_wait
        self.ttl = ttl or lease_seconds()
        self.owner = uuid.uuid4().hex
        self.lost = False               # the heartbeat found the lease taken over
        self._etag: str | None = None
        self._expires = 0.0
        self._stop: threading.Event | None = None
        self._since = time.time()

    @property
    def name(self) -> str:
        return PurePosixPath(str(self.path)).stem

    def _body(self) -> bytes:
        self._expires = time.time() + self.ttl
        return json.dumps({"owner": self.owner, "run": self.run_id, "pid": os.getpid(),
                           "host": socket.gethostname(), "since": self._since,
                           "expires": self._expires}).encode()

    def try_acquire(self) -> dict | None:
        """Take the lease if it is free or expired: None when taken, else who holds it."""
        for _ in range(5):                     # a few rounds of racing other takers
            etag = self.io.create(self.path, self._body())
            if etag is not None:
                break
            got = self.io.read_lease(self.path)
            if got is None:
                continue                       # released in between
            info, old = got
            if _live(info):
                return info
            etag = self.io.replace(self.path, self._body(), old)
            if etag is not None:
                break
        else:
            return {}
        self._etag, self.lost = etag, False
        self._stop = threading.Event()
        threading.Thread(target=self._beat, args=(self._stop,), daemon=True,
                         name=f"wf-lease-{self.name}").start()
        return None

    def acquire(self) -> "LeaseLock":
        deadline = None if self.timeout is None else time.monotonic() + self.timeout
        poll = min(0.5, self.ttl / 10)
        holder = None
        while True:
            info = self.try_acquire()
            if info is None:
                return self
            if holder is None:
                holder = _who(info)
                if self.on_wait is not None:
                    self.on_wait(f"waiting for {self.name}: locked by {holder}")
            if deadline is not None and time.monotonic() > deadline:
                raise LockTimeout(f"{self.name} is locked by {holder}; wait for it to finish "
                                  "or stop that run")
            time.sleep(poll)

    def _beat(self, stop: threading.Event) -> None:
        while not stop.wait(self.ttl / 3):
            try:
                etag = self.io.replace(self.path, self._body(), self._etag)
            except OSError:
                continue                        # a network hiccup: try again next beat
            if etag is None:
                self.lost = True                # expired and taken over
                return
            self._etag = etag

    def release(self) -> None:
        """Stop the heartbeat and delete the lease (while it is still ours and unexpired, no
        one else can have taken it over)."""
        if self._stop is None:
            return
        self._stop.set()
        self._stop = None
        if not self.lost and time.time() < self._expires:
            self.io.unlink(self.path)

    def __enter__(self) -> "LeaseLock":
        return self if self._stop is not None else self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


class LeaseStoreLock:
    """StoreLock on a remote store. Exclusive (gc): the lease at `path`, then a wait until no
    run is registering. Shared (a run registering): a lease of its own beside it
    (<path>.reg-<owner>), kept only while no exclusive lease is live. Reads after writes are
    consistent on S3, so a registration either is seen by gc or saw gc's lease."""

    def __init__(self, io: FsspecIO, path, *, exclusive: bool, timeout: float | None = None,
                 on_wait=None, what: str = "the store"):
        self.io, self.path, self.exclusive = io, PurePosixPath(str(path)), exclusive
        self.timeout, self.on_wait, self.what = timeout, on_wait, what
        self._held: LeaseLock | None = None

    def _registering(self) -> bool:
        prefix = f"{self.path.name}.reg-"
        return any(PurePosixPath(e["name"]).name.startswith(prefix)
                   and self.io.is_locked(e["name"]) for e in self.io._ls(self.path.parent))

    def __enter__(self) -> "LeaseStoreLock":
        deadline = None if self.timeout is None else time.monotonic() + self.timeout
        waited = False
        while True:
            if self.exclusive:
                if self._held is None:
                    lease = LeaseLock(self.io, self.path, "gc")
                    if lease.try_acquire() is None:
                        self._held = lease
                busy = self._held is None or self._registering()
            else:
                lease = LeaseLock(self.io, self.path.with_name(
                    f"{self.path.name}.reg-{uuid.uuid4().hex[:12]}"), "register")
                lease.try_acquire()
                busy = self.io.is_locked(self.path)
                if busy:
                    lease.release()
                else:
                    self._held = lease
            if not busy:
                return self
            if not waited:
                waited = True
                if self.on_wait is not None:
                    self.on_wait(f"waiting for {self.what}")
            if deadline is not None and time.monotonic() > deadline:
                if self._held is not None:
                    self._held.release()
                    self._held = None
                raise LockTimeout(f"{self.what} stayed busy for {self.timeout:.0f} s; try "
                                  "again when it is done")
            time.sleep(0.5)

    def __exit__(self, *exc) -> None:
        if self._held is not None:
            self._held.release()
            self._held = None



_OPEN: dict[str, FsspecIO] = {}
_OPEN_LOCK = threading.Lock()


def open_io(url: str) -> FsspecIO:
    """The FsspecIO of `url`, made once per process (a dask worker opens the store for every
    chunk it runs; the bucket is checked the first time)."""
    with _OPEN_LOCK:
        io = _OPEN.get(url)
        if io is None:
            io = _OPEN[url] = FsspecIO(url)
        return io
