"""Small helpers shared by the per-frame stages."""

from __future__ import annotations

import threading
from contextlib import contextmanager

import numpy as np


def frame_keys(view, name: str = "frames") -> list[str] | None:
    """Per frame t of an input's T output, a key of its content without reading it: the
    content hash of the zarr chunk holding it (from the chunk markers) and t's place in that
    chunk, joined with its base's key for an output stored as a delta; equal keys, equal
    frames. None where the hashes are not known (e.g. a view that is not an artifact). For a
    stage's memo (store/memo.py) and digests of what a stage reads."""
    art = getattr(view, "artifact", None)
    if art is None:
        return None
    return _keys_of(art, name)


def _keys_of(art, name: str) -> list[str] | None:
    try:
        plan = art.plan_info() or {}
        c, hashes = art.part_hashes().get(name, (1, None))
    except (AttributeError, OSError, ValueError):
        return None
    if hashes is None:
        return None
    T = next(int(a[2][0]) for a in plan.get("arrays", []) if a[0] == name)
    keys = [f"{hashes[t // c]}:{t % c}" for t in range(T)]
    base = plan.get("bases", {}).get(name)
    if base is not None:              # stored XOR its base: the value is the pair's
        under = _keys_of(art.store.artifact(base[0], base[1]), base[2])
        if under is None or len(under) != T:
            return None
        keys = [f"{k}^{u}" for k, u in zip(keys, under)]
    return keys


def mask_box(mask: np.ndarray, margin: int = 0):
    """(rows, cols) slices of the box around the True pixels of bool mask [H,W], grown by
    `margin` px and clipped to the frame; None when the mask is empty."""
    m = np.asarray(mask, bool)
    ys = np.flatnonzero(m.any(axis=1))      # rows and columns holding a True pixel: no
    if len(ys) == 0:                        # index list of every pixel
        return None
    xs = np.flatnonzero(m.any(axis=0))
    H, W = mask.shape[:2]
    return (slice(max(0, ys[0] - margin), min(H, ys[-1] + margin + 1)),
            slice(max(0, xs[0] - margin), min(W, xs[-1] + margin + 1)))


def grow_mask(mask: np.ndarray, px: int) -> np.ndarray:
    """bool[H,W] the True pixels of `mask` grown by `px` px (a disc; px <= 0: the mask as is)."""
    import cv2

    m = np.asarray(mask).astype(np.uint8)
    if px <= 0:
        return m > 0
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * px + 1, 2 * px + 1))
    return cv2.dilate(m, k) > 0


def work_box(background: np.ndarray, margin: int):
    """(rows, cols) slices of the box enhancement works in for one frame: everything outside
    M_bg (bool[H,W], regions' background) grown by `margin` px of context; None when the whole
    frame is background (the bracelet is not drawn). Enhancement costs what the bracelet
    covers, not what the frame does."""
    return mask_box(~np.asarray(background, bool), margin)


def blend_u8(base: np.ndarray, weight: np.ndarray, rgb: np.ndarray) -> np.ndarray:
    """u8[n,H,W,3] base frames with weight * rgb + (1 - weight) * base, in place of base.

    base u8[n,H,W,3] sRGB; weight f[n,H,W] 0..1; rgb f[n,H,W,3] sRGB 0..1. Only the box where
    weight > 0 is computed, so the other pixels keep their bytes exactly."""
    for i in range(len(base)):
        c = mask_box(weight[i] > 0)
        if c is None:
            continue
        m = np.asarray(weight[i][c], np.float32)[..., None]
        mix = m * np.asarray(rgb[i][c], np.float32) + (1.0 - m) * (base[i][c] / np.float32(255.0))
        base[i][c] = np.clip(np.rint(mix * 255.0), 0, 255).astype(np.uint8)
    return base


def _f16(a):
    """float16 copy of `a` (cast to float32 first), NaN and +-inf -> 0: the store's one
    float32 -> float16 cast (``store.artifact._cast``: by torch, the same bytes as numpy's
    exact cast, but fast on float16 subnormals, whatever the process imported before)."""
    from store.artifact import _cast

    if getattr(a, "dtype", None) == np.float16:     # already float16: a copy, no round trip
        a = np.array(a)
        if not np.isfinite(a).all():
            np.nan_to_num(a, copy=False, nan=0.0, posinf=0.0, neginf=0.0)
        return a
    a = np.nan_to_num(np.asarray(a, np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    return _cast(a, np.float16)


class Resized:
    """frames[t] of a sequence downscaled (INTER_AREA) by `s` < 1, for work at a lower
    resolution; points map as x_small = (x + 0.5) s - 0.5 (`to_small`, `to_full`)."""

    def __init__(self, frames, s: float):
        self.frames, self.s = frames, float(s)
        h, w = np.asarray(frames[0]).shape[:2]
        self.size = (max(1, int(round(w * s))), max(1, int(round(h * s))))

    def __len__(self):
        return len(self.frames)

    def __getitem__(self, t):
        import cv2

        return cv2.resize(np.asarray(self.frames[t]), self.size, interpolation=cv2.INTER_AREA)

    def to_small(self, pts):
        return (np.asarray(pts, np.float32) + 0.5) * self.s - 0.5

    def to_full(self, pts):
        return (np.asarray(pts, np.float32) + 0.5) / self.s - 0.5


READ = 8   # frames per zarr call at least


class FrameCache:
    """frames[t] over a chunked zarr array, reading each chunk once (`blocks` zarr chunks at
    a time: each zarr call costs ~10 ms beside the data's own)."""

    def __init__(self, arr, blocks: int = 1):
        # at least READ frames a call (arrays of frames are stored a frame per zarr chunk)
        self.arr, self.c = arr, max(arr.chunks[0], READ) * blocks
        self._k, self._buf = None, None

    def __len__(self):
        return self.arr.shape[0]

    def __getitem__(self, t):
        k = t // self.c
        if k != self._k:
            self._k, self._buf = k, self.arr[k * self.c:(k + 1) * self.c]
        return self._buf[t - k * self.c]


_THREADS = {"lock": threading.Lock(), "users": 0, "saved": 1}


@contextmanager
def one_torch_thread():
    """torch on one intra-op thread inside the block (the count is restored when the last
    block open in any thread closes). For small tensors (a work box, a bracelet's Gaussians)
    torch's thread pool costs more than it brings, the more so beside the engine's other
    threads on few cores: the SH fit of smooth-bracelet at 1080p on 2 cores with another
    stage running went from 0.71 to 0.12 s a frame, the same numbers bit for bit. Only the
    speed depends on the thread count, never a value."""
    import torch

    st = _THREADS
    with st["lock"]:
        if st["users"] == 0:
            st["saved"] = torch.get_num_threads()
        st["users"] += 1
        torch.set_num_threads(1)
    try:
        yield
    finally:
        with st["lock"]:
            st["users"] -= 1
            if st["users"] == 0:
                torch.set_num_threads(st["saved"])
