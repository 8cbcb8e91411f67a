"""The artifact store: one zarr v3 group per (stage, key), chunk completion markers, run manifests.

Layout under the store root::

    artifacts/<stage>/<key>/data/        zarr v3 group: one array per output, attrs
    artifacts/<stage>/<key>/files/       opaque file outputs (mp4, png), each hashed
    artifacts/<stage>/<key>/chunks/i.json  completion marker of frame chunk i (hashes, seconds)
    artifacts/<stage>/<key>/done.json    written last: the artifact is complete
    locks/<stage>-<key>.lock             per-artifact lock (store.lock)
    locks/run-<run>.lock                 held by a live run for as long as it runs
    locks/gc.lock                        held by gc (exclusive) and by a run registering (shared)
    runs/<time>-<run>.json               run manifests (config, keys, timings), written when a
                                         run starts (every key it will make or read) and again
                                         after each stage
    objects/<ab>/<cd...>.json            content addressing: the first chunk file written
                                         with a given layout and values (path, inode, size,
                                         mtime); later identical chunks are hard links to it
    tmp/                                 whole-clip stages' files being made; gc-* folders
                                         being deleted
    store.json                           marks the folder as a store (gc refuses others)
    filehash.json                        content hashes of external files by path/size/mtime

An output declared a delta (`dag.stage(delta=...)`) is stored as its bitwise XOR with an
input array (its attrs name it: `delta: {stage, key, name}`; plan.json's `bases`, done.json's
`refs`); `group("r")` / `array(name)` read its values back (DeltaArray).

Markers and done.json are written to a temp file and renamed, and only after the data they
vouch for is on disk, so an artifact that looks complete is complete. An artifact is deleted
by renaming its folder into tmp/ first (one atomic step) and removing it there, so a delete
that is killed midway leaves the artifact either whole or absent; one whose done.json outlived
its arrays (a store damaged by hand, or by an older gc) reads as not done.

All of this goes through the store's backend (store/backend.py): a local folder as described,
or an fsspec URL (store/remote.py: the same layout as objects, leases for locks, server-side
copies for links, file outputs staged locally and uploaded before done.json).
"""

from __future__ import annotations

import hashlib
import json
import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from .backend import LocalIO, is_url
from .hashing import tokenize

if TYPE_CHECKING:
    import numpy as np

SCHEMA = 1
_HASHER = ThreadPoolExecutor(max_workers=2, thread_name_prefix="wf-hash")


def _cast(data: np.ndarray, dtype) -> np.ndarray:
    """C-contiguous array in `dtype` (`data` itself when it already is one): the project's one
    float32 -> float16 cast (stages reach it through ``stages.common.frames._f16``).

    float32 -> float16 always goes through torch, a hard dependency, imported here on first use
    (never at import: a run that writes no float16 array, e.g. a no-op `flow run`, does not
    load it). Why torch: numpy's cast is ~10x slower on values that become float16 subnormals
    (|x| < 6.1e-5: tiny normal components, dark shading, float noise) than on others, ~30x
    slower than torch's there. Both round to nearest even, so the bytes are numpy's exact
    ``astype(np.float16)`` for every float32 but a signalling NaN, which torch returns quiet
    (tests/test_common.py); they no longer depend on what the process imported before (a
    resumed run used to write other bytes than an uninterrupted one). Other casts: numpy.
    """
    import numpy as np

    dtype = np.dtype(dtype)
    if dtype == np.float16 and data.dtype == np.float32:
        import torch

        src = np.require(data, requirements=("C", "W"))   # torch wants writable memory
        return torch.from_numpy(src).to(torch.float16).numpy()
    return np.ascontiguousarray(data, dtype=dtype)


def array_digest(a: np.ndarray) -> str:
    """xxh3-128 of an array's dtype, shape and C-order bytes: what identifies a chunk's
    values (chunk reuse, content addressing, content hashes). Not a cryptographic hash (the
    values are the user's own; an accidental collision is ~2^-64), 20x faster than sha256
    here (29 vs 1.5 GB/s on one core), which every output chunk pays."""
    import numpy as np
    import xxhash

    a = np.ascontiguousarray(a)
    h = xxhash.xxh3_128(a.dtype.str.encode() + repr(a.shape).encode())
    h.update(memoryview(a).cast("B"))
    return h.hexdigest()


@dataclass(frozen=True)
class ArraySpec:
    """Shape of one output array to create: dims are named axes, e.g. ('T','H','W','3')."""

    name: str
    dtype: str
    shape: tuple[int, ...]
    dims: tuple[str, ...]
    units: str = ""
    chunk_t: int | None = None  # frames per chunk along axis 0 (T outputs), else one chunk
    base: tuple[str, str, str] | None = None  # (stage, key, output): stored XOR that array


FRAME_CHUNK_BYTES = 64 * 1024   # a T array this big per frame is stored a frame per chunk


def frames_per_chunk(shape, dtype: str, chunk: int) -> int:
    """Frames per zarr chunk of a T output computed `chunk` frames at a time: one for arrays
    of frames and maps (so that a chunk recomputed after an edit of one frame stores that
    frame anew, and its other frames, being equal, once: content addressing), `chunk` for
    small per-frame values (one file of a few bytes per frame would cost a disk block)."""
    import numpy as np

    per_frame = int(np.prod(shape[1:], dtype=np.int64)) * np.dtype(dtype).itemsize
    return 1 if per_frame >= FRAME_CHUNK_BYTES else chunk


def t_chunk(ct, shape) -> int:
    """Frames per zarr chunk of a T array whose plan records `ct` (None: one chunk)."""
    T = int(shape[0])
    return max(1, min(int(ct or T or 1), T or 1))


def _zarr_chunks(index: int, t0: int, t1: int, ct: int | None) -> list[int]:
    """The zarr chunk indices along T holding frames [t0, t1) (task chunk `index` when the
    array is chunked like the tasks)."""
    if not ct:
        return [index]
    return list(range(t0 // ct, -(-t1 // ct)))


def create_array(g, s: ArraySpec):
    """The zarr array of one output in group g: its chunking (chunk_t frames along T) and
    codec. With `_cast` this decides the bytes a store holds, so both enter every stage's key
    (dag.engine_fingerprint)."""
    import zarr.codecs

    if s.chunk_t is not None and len(s.shape) > 0:
        chunks = (max(1, min(s.chunk_t, s.shape[0])),) + tuple(max(1, n) for n in s.shape[1:])
    else:
        chunks = tuple(max(1, n) for n in s.shape)
    if s.dtype in ("float32", "float64"):      # smooth maps (depth): bit planes compress
        codec = zarr.codecs.BloscCodec(cname="zstd", clevel=1, shuffle="bitshuffle",
                                       typesize=int(s.dtype[-2:]) // 8)   # 2.2x zstd alone
    else:                                       # u8 frames, f16 maps: bitshuffle gains nothing
        codec = zarr.codecs.ZstdCodec(level=1)
    a = g.create_array(s.name, shape=s.shape, dtype=s.dtype, chunks=chunks, compressors=codec,
                       fill_value=0, overwrite=True)
    a.attrs.update({"dims": list(s.dims), "units": s.units})
    if s.base is not None:
        a.attrs["delta"] = dict(zip(("stage", "key", "name"), s.base))
    return a


def _xor_into(out, other) -> None:
    """out ^= other bit for bit (same dtype and shape), in place: how a delta output is
    stored and read back (x ^ base ^ base == x exactly, for floats too, -0.0 and NaN
    payloads included)."""
    import numpy as np

    other = np.asarray(other)
    if other.dtype != out.dtype or other.shape != out.shape:
        raise ValueError(f"delta: {other.dtype}{list(other.shape)} against a base of "
                         f"{out.dtype}{list(out.shape)}")
    u = np.dtype(f"u{out.dtype.itemsize}")
    np.bitwise_xor(out.view(u), other.view(u), out=out.view(u))


class DeltaArray:
    """Read view of an output stored as its XOR with a base array (another artifact's
    output, itself maybe one): indexing gives the values. Has what stages use of a zarr array
    (shape, dtype, chunks, attrs, slicing, np.asarray)."""

    def __init__(self, stored, base):
        self.stored, self.base = stored, base
        self.shape, self.dtype, self.chunks = stored.shape, stored.dtype, stored.chunks
        self.ndim, self.size = len(self.shape), stored.size

    @property
    def attrs(self):
        return self.stored.attrs

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, sel):
        """The values at `sel`: the chain of stored XORs folded into the root base's values
        in place (one array of the selection's size in memory beside the one being read,
        however long the chain: blend -> smooth-shadow -> srgb -> preview -> camera)."""
        import numpy as np

        chain, a = [], self
        while isinstance(a, DeltaArray):
            chain.append(a.stored)
            a = a.base
        out = np.array(a[sel])                   # the root's values, a writable copy
        for stored in chain:
            _xor_into(out, stored[sel])
        return out

    def __array__(self, dtype=None, copy=None):
        import numpy as np

        a = self[...]
        return a if dtype is None else np.asarray(a, dtype)


class _ReadGroup:
    """An artifact's zarr group opened for reading whose `g[name]` resolves delta outputs
    (DeltaArray); everything else is the zarr group's."""

    def __init__(self, art: "Artifact", g):
        self._art, self._g = art, g

    def __getitem__(self, name: str):
        return self._art._resolve(self._g[name])

    def __contains__(self, name) -> bool:
        return name in self._g

    def __getattr__(self, name):
        return getattr(self._g, name)


class _Writing:
    """What chunk writes of one artifact share in a process (Artifact._writing)."""

    def __init__(self, art: "Artifact", stamp):
        self.art, self.stamp = art, stamp
        self.plan = art.plan_info() or {}
        self._lock = threading.Lock()
        self._group, self._arrays, self._layouts = None, {}, {}

    def array(self, name: str):
        with self._lock:
            if name not in self._arrays:
                if self._group is None:
                    self._group = self.art.group("r+")
                self._arrays[name] = self._group[name]
            return self._arrays[name]

    def ndim(self, name: str) -> int:
        return len(self.array(name).shape)

    def layout(self, name: str) -> str | None:
        """The array's zarr.json without its attributes (what content addressing keys on)."""
        with self._lock:
            if name not in self._layouts:
                try:
                    meta = json.loads((self.art.dir / "data" / name / "zarr.json").read_text())
                    meta.pop("attributes", None)
                    self._layouts[name] = json.dumps(meta, sort_keys=True)
                except (OSError, ValueError):
                    self._layouts[name] = None
            return self._layouts[name]


_WRITING: dict[str, _Writing] = {}
_WRITING_LOCK = threading.Lock()


def _stamp(st) -> list[int]:
    return [st.st_ino, st.st_size, st.st_mtime_ns]


def object_entry_holds(root: Path, entry: Path):
    """(path, stat) of the chunk file a content-addressing index entry names, while it is
    still the file the entry was written for (same inode, size and mtime); else None."""
    try:
        e = json.loads(entry.read_text())
        q = root / e["path"]
        sq = q.stat()
        return (q, sq) if _stamp(sq) == e["stat"] else None
    except (OSError, ValueError, KeyError, TypeError):
        return None


class Artifact:
    """One (stage, key) artifact in the store."""

    def __init__(self, store: "Store", stage: str, key: str):
        self.store = store
        self.stage = stage
        self.key = key
        self.dir = store.root / "artifacts" / stage / key
        self.io = store.io

    # -- state --------------------------------------------------------------------------------
    @property
    def done_path(self) -> Path:
        return self.dir / "done.json"

    def is_done(self) -> bool:
        """done.json is there and so is every array and file it lists."""
        return self._intact()          # False when done.json is missing (one request less)

    def damaged(self) -> bool:
        """done.json is there but an array or file it lists is gone (not done, and not a
        partial write to resume: it is recomputed from scratch)."""
        return self.io.exists(self.done_path) and not self._intact()

    def _intact(self) -> bool:
        try:
            info = self.done_info()
        except (OSError, ValueError):
            return False
        data = self.dir / "data"
        return self.io.are_files([data / "zarr.json"]
                                 + [data / name / "zarr.json" for name in info.get("outputs", [])]
                                 + [self.dir / "files" / f for f in info.get("files", [])])

    def done_info(self) -> dict:
        return json.loads(self.io.read_text(self.done_path))

    def exists(self) -> bool:
        return self.io.exists(self.dir)

    def chunks_done(self) -> dict[int, dict]:
        out = {}
        for stem, text in self.io.read_jsons(self.dir / "chunks").items():
            try:
                out[int(stem)] = json.loads(text)
            except ValueError:
                pass  # unreadable marker: the chunk is redone
        return out

    def part_hashes(self, markers: dict | None = None) -> dict[str, tuple[int, list | None]]:
        """Per T output: (frames per zarr chunk, the content hash of each of its zarr chunks in
        frame order, from the chunk markers; None where some are not known)."""
        ms = sorted((self.chunks_done() if markers is None else markers).values(),
                    key=lambda m: m["t0"])
        out = {}
        for name, _dtype, shape, dims, _units, ct in (self.plan_info() or {}).get("arrays", []):
            if dims[:1] == ["T"]:
                c = t_chunk(ct, shape)
                parts = [h for m in ms for h in m.get("parts", {}).get(name, [])]
                out[name] = (c, parts if len(parts) == -(-int(shape[0]) // c) else None)
        return out

    def plan_info(self) -> dict | None:
        try:
            return json.loads(self.io.read_text(self.dir / "plan.json"))
        except FileNotFoundError:
            return None

    def plan_info_safe(self) -> dict:
        """plan.json, or {} when it is missing or unreadable."""
        try:
            return self.plan_info() or {}
        except (OSError, ValueError):
            return {}

    def size_bytes(self, own: bool = False) -> int:
        """Bytes under the folder (own: counting a hard-linked chunk file shared with another
        artifact once per link, i.e. as 1/links of its size: what this artifact adds)."""
        return self.io.tree_size(self.dir, own)

    def lock_path(self) -> Path:
        return self.store.root / "locks" / f"{self.stage}-{self.key}.lock"

    # -- writing ------------------------------------------------------------------------------
    def reset(self) -> None:
        """Delete the artifact's folder: renamed into the store's tmp/ (one step: from then
        on the artifact is absent), then removed there (gc removes what a kill left)."""
        self.store.delete_dir(self.dir)

    def prepare(self, specs: list[ArraySpec], attrs: dict, n_chunks: int) -> bool:
        """Create the group and its arrays, or keep them for a resume if they match.

        Returns True when an earlier partial write with the same layout is being resumed.
        """
        import zarr

        plan = {"schema": SCHEMA, "n_chunks": n_chunks,
                "arrays": [[s.name, s.dtype, list(s.shape), list(s.dims), s.units, s.chunk_t]
                           for s in specs]}
        bases = {s.name: list(s.base) for s in specs if s.base is not None}
        if bases:
            plan["bases"] = bases
        old = self.plan_info()
        if old == plan and self.io.exists(self.dir / "data" / "zarr.json"):
            return True
        self.reset()
        self.store.mark()
        self.io.mkdir(self.dir)
        g = zarr.open_group(self.io.zarr_store(self.dir / "data", "w"), mode="w", zarr_format=3)
        g.update_attributes(attrs)     # one write of zarr.json (attrs.update: one per key)
        for s in specs:
            create_array(g, s)
        self.io.write_json(self.dir / "plan.json", plan)
        return False

    def attrs(self) -> dict:
        """The group's attrs, read from its zarr.json without importing zarr (a no-op run
        that only reads attrs stays cheap)."""
        try:
            return json.loads(self.io.read_text(self.dir / "data" / "zarr.json")).get(
                "attributes", {})
        except (OSError, ValueError):
            return {}

    def group(self, mode: str = "r"):
        """The zarr group; read-only ("r") it resolves delta outputs to their values, any
        other mode gives the stored arrays as they are (for writing)."""
        import zarr

        g = zarr.open_group(self.io.zarr_store(self.dir / "data", mode), mode=mode,
                            zarr_format=3)
        return _ReadGroup(self, g) if mode == "r" else g

    def array(self, name: str):
        """Output `name`'s values: the zarr array, or a DeltaArray over its base."""
        return self.group("r")[name]

    def _resolve(self, arr):
        d = arr.attrs.get("delta")
        if not d:
            return arr
        return DeltaArray(arr, self.store.artifact(d["stage"], d["key"]).array(d["name"]))

    def files_dir(self) -> Path:
        """The local folder a stage writes its file outputs into (a remote store's: a local
        one, uploaded at finalize)."""
        return self.io.files_dir(self.dir / "files")

    def take_files(self, folder: Path) -> None:
        """Make the finished local `folder` this artifact's file outputs (moved in locally,
        uploaded at finalize on a remote store)."""
        self.io.take_files(folder, self.dir / "files")

    def file_path(self, name: str) -> Path:
        """A local path of file output `name` (a remote store's is downloaded once into a local
        cache named by its content hash)."""
        p = self.dir / "files" / name
        if self.io.local:
            return p
        return self.io.local_file(p, self.done_info().get("file_hash", {}).get(name))

    def copy_file(self, name: str, dest: Path) -> None:
        """Copy file output `name` to the local path `dest`."""
        self.io.get_file(self.dir / "files" / name, dest)

    def done_mtime(self) -> float:
        """When done.json was written (seconds since the epoch)."""
        return self.io.mtime(self.done_path)

    def link_chunk(self, src: "Artifact", src_name: str, name: str, index: int, t0: int,
                   t1: int) -> list[str] | None:
        """Make frames [t0, t1) of output `name` (zarr chunk `index`) hard links to the same
        chunk of `src`'s output `src_name`, when both arrays have the same layout (shape,
        dtype, chunking, codecs) and src's chunk covers the same frames. Returns its
        per-chunk hashes ("parts"), or None when it cannot (the caller writes a copy)."""
        keys = ("shape", "data_type", "chunk_grid", "chunk_key_encoding", "codecs",
                "fill_value")
        try:
            a = json.loads(self.io.read_text(src.dir / "data" / src_name / "zarr.json"))
            b = json.loads(self.io.read_text(self.dir / "data" / name / "zarr.json"))
            m = json.loads(self.io.read_text(src.dir / "chunks" / f"{index}.json"))
        except (OSError, ValueError):
            return None
        parts = m.get("parts", {}).get(src_name)
        if any(a.get(k) != b.get(k) for k in keys) or (m.get("t0"), m.get("t1")) != (t0, t1) \
                or not parts or any(z.get("attributes", {}).get("delta") for z in (a, b)):
            return None                        # (a delta's stored bytes are not its values)
        try:
            ct = int(b["chunk_grid"]["configuration"]["chunk_shape"][0])
        except (KeyError, IndexError, TypeError, ValueError):
            return None
        for j in _zarr_chunks(index, t0, t1, ct):
            self.io.link_tree(src.dir / "data" / src_name / "c" / str(j),
                              self.dir / "data" / name / "c" / str(j))
        return list(parts)

    def write_chunk(self, index: int, t0: int, t1: int, arrays: dict[str, np.ndarray],
                    seconds: float, group=None, extra: dict | None = None,
                    linked: dict[str, list[str]] | None = None) -> None:
        """Write frames [t0, t1) of T outputs (and whole non-T outputs), then the marker.

        Each output's content hash is computed on a helper thread while zarr writes it. A T
        output also gets one hash per zarr chunk of frames ("parts": what chunk reuse compares
        downstream); its hash is that chunk's, or the digest of the parts' list. `extra` goes
        into the marker (a per-frame chunk's input signature). A delta output is hashed as
        its values and stored XOR its base's frames [t0, t1).
        """
        import numpy as np

        w = self._writing()
        g = group if group is not None or w is not None else self.group("r+")
        pending, parts = {}, {}
        bases = (w.plan if w is not None else self.plan_info() or {}).get("bases", {})
        arrs = {}
        for name, data in arrays.items():
            arr = arrs[name] = w.array(name) if w is not None else g[name]
            data = np.asarray(data)
            if not np.can_cast(data.dtype, arr.dtype, "same_kind"):
                raise TypeError(f"{self.stage}.{name}: stage returned {data.dtype}, the output "
                                f"is declared {arr.dtype}")
            data = _cast(data, arr.dtype)
            is_t = arr.attrs.get("dims", [None])[:1] == ["T"]
            want = ((t1 - t0,) + tuple(arr.shape[1:])) if is_t else tuple(arr.shape)
            if data.shape != want:
                raise ValueError(f"{self.stage}.{name}: chunk {index} has shape {data.shape}, "
                                 f"expected {want}")
            stored = data
            if name in bases:                     # stored XOR the base's frames
                b_stage, b_key, b_name = bases[name]
                base = self.store.artifact(b_stage, b_key).array(b_name)
                stored = np.asarray(base[t0:t1] if is_t else base[...])   # read fresh:
                if not stored.flags.writeable:                               # XORed in place
                    stored = stored.copy()
                try:
                    _xor_into(stored, data)
                except ValueError as e:
                    raise ValueError(f"{self.stage}.{name}: {e}") from None
            if is_t:
                c = int(arr.chunks[0])
                parts[name] = [_HASHER.submit(array_digest, data[j:j + c])
                               for j in range(0, len(data), c)]
                arr[t0:t1] = stored
            else:
                pending[name] = _HASHER.submit(array_digest, data)
                arr[...] = stored
        hashes = {name: f.result() for name, f in pending.items()}
        parts = {name: [f.result() for f in fs] for name, fs in parts.items()}
        for name, ps in parts.items():
            c = int(arrs[name].chunks[0])
            if name not in bases and t0 % c == 0:
                self._share(name, [(t0 // c + j, h) for j, h in enumerate(ps)])
        parts.update(linked or {})            # outputs stored as links (link_chunk)
        hashes.update({name: ps[0] if len(ps) == 1 else tokenize(ps)
                       for name, ps in parts.items()})
        self.io.write_json(self.dir / "chunks" / f"{index}.json",
                           {"t0": t0, "t1": t1, "hashes": hashes, "parts": parts,
                            "seconds": seconds, **(extra or {})}, sync=False)

    def _share(self, name: str, chunks: list[tuple[int, str]]) -> None:
        """Store zarr chunks with the same values once (content addressing): for each
        (chunk index, value hash) of output `name`, the store's objects/ index names the first
        file written with that layout and those values; a later one becomes a hard link to it.
        The index entry records the file's inode, size and mtime, and is trusted only while
        they hold (zarr replaces a chunk file by renaming a new one over it). Delta outputs
        are not shared (their stored bytes depend on their base). Files under 4 KiB, and
        chunks zarr did not write (all fill value), are left alone. A remote store has no
        links: each artifact keeps its own objects."""
        w = self._writing()
        if w is None:
            return
        layout = w.layout(name)
        if layout is None:
            return
        root = self.store.root
        ndim = w.ndim(name)
        for j, value_hash in chunks:
            # zarr's default chunk keys: c/j/0/0/... (one chunk across the other axes)
            f = self.dir.joinpath("data", name, "c", str(j), *["0"] * (ndim - 1))
            try:
                st = os.stat(f)
            except OSError:                       # not written (all fill value) or another
                continue                          # layout: left alone
            if st.st_size < 4096:
                continue
            key = hashlib.sha256((layout + value_hash).encode()).hexdigest()
            entry = root / "objects" / key[:2] / f"{key[2:]}.json"
            held = object_entry_holds(root, entry)
            if held is not None:
                q, sq = held
                if sq.st_ino != st.st_ino:
                    tmp = f.with_name(f".{f.name}.{os.getpid()}.{time.monotonic_ns()}.partial")
                    try:
                        os.link(q, tmp)
                        os.replace(tmp, f)
                    except OSError:          # another file system: keep the copy
                        tmp.unlink(missing_ok=True)
                continue
            try:                        # not atomic: a torn entry reads as none, is redone
                entry.parent.mkdir(parents=True, exist_ok=True)
                entry.write_text(json.dumps({"path": str(f.relative_to(root)),
                                             "stat": _stamp(st)}))
            except OSError:
                pass

    def _writing(self) -> "_Writing | None":
        """This artifact's plan, open output arrays and layouts, kept in this process for as
        long as its plan.json is the same file (a reset and a new prepare make a new one):
        a chunk write does not open the group and its arrays again. None on a remote store."""
        if not self.io.local:
            return None
        try:
            st = os.stat(self.dir / "plan.json")
        except OSError:
            return None
        stamp = (st.st_ino, st.st_mtime_ns, st.st_size)
        key = str(self.dir)
        with _WRITING_LOCK:
            w = _WRITING.get(key)
            if w is None or w.stamp != stamp:
                if len(_WRITING) >= 64:
                    _WRITING.clear()
                w = _WRITING[key] = _Writing(self, stamp)
        return w

    def adopt_chunk(self, donor: "Artifact", index: int, marker: dict, extra: dict) -> None:
        """Take chunk `index` of `donor` (same plan: same arrays, shapes, chunking) as this
        artifact's own: its zarr chunk files are hard-linked (no bytes copied or stored twice;
        copied where links fail), then the marker is written with the donor's hashes."""
        plan = self.plan_info() or {"arrays": []}
        for name, _dtype, shape, dims, _units, ct in plan["arrays"]:
            is_t = dims[:1] == ["T"]
            if not is_t and index != 0:
                continue
            src, dst = donor.dir / "data" / name / "c", self.dir / "data" / name / "c"
            if not is_t:
                self.io.link_tree(src, dst)
                continue
            for j in _zarr_chunks(index, int(marker["t0"]), int(marker["t1"]), t_chunk(ct, shape)):
                self.io.link_tree(src / str(j), dst / str(j))
        self.io.write_json(self.dir / "chunks" / f"{index}.json",
                           {"t0": marker["t0"], "t1": marker["t1"], "hashes": marker["hashes"],
                            "parts": marker.get("parts", {}), "seconds": 0.0,
                            "reused_from": donor.key, **extra}, sync=False)

    def write_files_hashes(self) -> dict[str, str]:
        return self.io.hash_files(self.dir / "files")

    def finalize(self, attrs: dict, seconds: float) -> dict:
        """Compute each output's content hash from the chunk markers, write attrs, mark done."""
        markers = self.chunks_done()
        plan = self.plan_info() or {"arrays": []}
        content = {}
        for name, dtype, shape, dims, _units, _ct in plan["arrays"]:
            parts = [markers[i]["hashes"][name] for i in sorted(markers)
                     if name in markers[i]["hashes"]]
            content[name] = tokenize([dtype, shape, parts])
        files = self.write_files_hashes()
        self.io.upload_files(self.dir / "files")       # a remote store's: before done.json
        g = self.group("r+")
        full = dict(attrs)
        full.update({"content_hash": content, "file_hash": files, "seconds": seconds,
                     "finished": time.time()})
        g.update_attributes(full)
        chunk_seconds = sum(m.get("seconds", 0.0) for m in markers.values())
        reused = sum(1 for m in markers.values() if "reused_from" in m)
        info = {"stage": self.stage, "key": self.key, "content_hash": content,
                "file_hash": files, "seconds": seconds, "chunk_seconds": chunk_seconds,
                "finished": time.time(), "outputs": [a[0] for a in plan["arrays"]],
                "files": sorted(files), "identity": attrs.get("identity"),
                "chunks": len(markers), "chunks_reused": reused,
                "bytes": self.size_bytes(own=True),
                "refs": sorted({(b[0], b[1]) for b in plan.get("bases", {}).values()})}
        self.io.write_json(self.done_path, info)
        return info


MARKER = "store.json"


class Store:
    """Root of the artifact store: a local folder (the fast path) or an fsspec URL such as
    s3://bucket/path (store/remote.py)."""

    def __init__(self, root: str | os.PathLike):
        if is_url(root):
            from .remote import open_io

            self.io = open_io(str(root))
            self.root = self.io.root
        else:
            self.root = Path(root).resolve()
            self.io = LocalIO(self.root)

    @property
    def url(self) -> str:
        """Where the store is, as `Store(url)` opens it again (a dask worker, say)."""
        return self.io.url(self.root)

    def filehash_path(self) -> Path:
        """The memo of external files' hashes (a remote store's is kept on this machine)."""
        if self.io.local:
            return self.root / "filehash.json"
        from .remote import cache_dir

        return cache_dir() / "filehash.json"

    def writable(self) -> bool:
        """Whether runs can write here: the folder (or the first existing one above it, where
        it would be made) takes a new file. A remote store is taken to be writable (a denied
        write fails the run with the server's error)."""
        import tempfile

        if not self.io.local:
            return True
        d = self.root
        while not d.exists() and d != d.parent:
            d = d.parent
        try:
            fd, probe = tempfile.mkstemp(prefix=".wf-probe-", dir=d)
        except OSError:
            return False
        os.close(fd)
        os.unlink(probe)
        return True

    def mark(self) -> None:
        """Write store.json once: what tells gc that this folder is a store."""
        m = self.root / MARKER
        if not self.io.exists(m):
            self.io.write_json(m, {"wristflow_store": SCHEMA})

    def is_store(self) -> bool:
        """store.json is there, or (a store from before the marker) an artifacts/ folder that
        is not a link."""
        a = self.root / "artifacts"
        if not self.io.local:
            return self.io.exists(self.root / MARKER) or self.io.exists(a)
        return (self.root / MARKER).is_file() or (a.is_dir() and not a.is_symlink())

    def delete_dir(self, d: Path) -> None:
        """Remove folder d of this store so that it is never half there and looking done (see
        the backends' delete_tree)."""
        self.io.delete_tree(d)

    def artifact(self, stage: str, key: str) -> Artifact:
        return Artifact(self, stage, key)

    def stage_keys(self, stage: str) -> list[str]:
        return self.io.subdirs(self.root / "artifacts" / stage)

    def all_artifacts(self) -> list[Artifact]:
        d = self.root / "artifacts"
        return [Artifact(self, s, k) for s in self.io.subdirs(d, links=False)
                for k in self.io.subdirs(d / s, links=False)]

    # -- live runs and gc ---------------------------------------------------------------------
    def lock(self, path: Path, run_id: str, *, timeout: float | None = None, on_wait=None):
        """An exclusive lock at `path` (an flock'ed file, or a lease on a remote store)."""
        return self.io.lock(path, run_id, timeout=timeout, on_wait=on_wait)

    def run_lock_path(self, run_id: str) -> Path:
        return self.root / "locks" / f"run-{run_id}.lock"

    def run_is_live(self, run_id: str) -> bool:
        """Some process holds the run's lock: it is running now."""
        return self.io.is_locked(self.run_lock_path(run_id))

    def gc_lock(self, *, exclusive: bool, timeout: float | None = None, on_wait=None):
        """gc holds it exclusively; a run holds it shared while it writes its first manifest."""
        return self.io.store_lock(self.root / "locks" / "gc.lock", exclusive=exclusive,
                                  timeout=timeout, on_wait=on_wait,
                                  what="flow gc" if not exclusive else "runs registering")

    # -- run manifests ------------------------------------------------------------------------
    def write_manifest(self, run_id: str, manifest: dict) -> Path:
        t = manifest.get("started", time.time())
        stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime(t)) + f".{int(t * 1e6) % 1000000:06d}"
        path = self.root / "runs" / f"{stamp}-{run_id}.json"
        self.io.write_json(path, manifest)
        return path

    def manifests(self) -> list[dict]:
        """Every readable run manifest, oldest first; m["_path"] is where it is."""
        d = self.root / "runs"
        out = []
        for stem, text in sorted(self.io.read_jsons(d).items()):
            try:
                m = json.loads(text)
            except ValueError:
                continue
            m["_path"] = str(d / f"{stem}.json")
            out.append(m)
        return out

    def remove_manifest(self, m: dict) -> None:
        self.io.unlink(type(self.root)(m["_path"]))
