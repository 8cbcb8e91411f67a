"""Depth maps from files and from Hugging Face depth models (the analytic forearm proxy is in
stages/common/proxy.py, which several phases use).

Conventions (shared with :mod:`stages.io._calibration`):

* OpenCV camera frame (x right, y down, z forward), metres. ``K`` f64[3,3] in pixels with
  integer pixel centres (column ``u`` is centred at x = u). A pixel's camera ray is
  ``K^-1 [u, v, 1]`` (camera-z component 1).
* Depth is **z-depth** (camera z of the surface point, metres), never the ray length.
  Depth maps are ``float32[H, W]`` (stacks ``float32[n, H, W]``); invalid is NaN.
* ``pose`` f64[4,4] rigid object-to-camera: ``X_cam = R @ X_obj + t``.

Every problem a user can cause raises :class:`DepthError` (a ``ValueError``) with one line that
names the file/key and what was expected. ``cv2``, ``zarr``, ``torch`` and ``transformers`` are
imported inside functions.
"""

from __future__ import annotations

import json
import operator
from pathlib import Path
from typing import Sequence

import numpy as np

from stages.common.proxy import DepthError

DISPARITY_EPS = 1e-3                # relative disparity floor: relative depth lies in [1, 1000]
DEPTH_ARRAY_EXTS = (".npy", ".npz", ".zarr")
_DEPTH_MODEL_TYPES = ("zoedepth", "depth_pro", "glpn", "prompt_depth_anything")
_DISPARITY_MODEL_TYPES = ("depth_anything", "dpt")
_NO_TRANSFORMERS = ("depth.transformers needs the transformers package: "
                    "pip install 'wristflow[depth]'")


# --------------------------------------------------------------------------- checks


# --------------------------------------------------------------------------- ray casting


# --------------------------------------------------------------------------- depth files

class DepthFile:
    """Per-frame depth (metres) from a file or folder.

    Sources: ``.npy`` (T,H,W) or (H,W) (memory-mapped); ``.npz`` (key ``"depth"`` or its only
    array); ``.zarr`` (an array, or a group with an array ``"depth"``); one 16-bit PNG in mm;
    a folder of 16-bit PNGs in mm (sorted by file name: zero-pad the numbers). ``units`` ("m" or
    "mm") applies to npy/npz/zarr; PNGs are always mm. Values that are 0, negative or
    non-finite are invalid and read as NaN. A 2-D array or a single PNG is *static*: it has
    ``frames == 1`` and is returned for every frame index.
    """

    def __init__(self, path, *, units: str = "m"):
        p = Path(path)
        self.path = str(p)
        if units not in ("m", "mm"):
            raise DepthError(f"{p}: depth units must be 'm' or 'mm', got {units!r}")
        if not p.exists():
            raise DepthError(f"depth file not found: {p}")
        ext = p.suffix.lower()
        self._pngs: list[Path] | None = None
        self._arr = None
        if p.is_dir() and ext != ".zarr":
            self._pngs = sorted(q for q in p.iterdir()
                                if q.is_file() and q.suffix.lower() == ".png")
            if not self._pngs:
                raise DepthError(f"{p}: folder has no .png depth images")
            self._scale, self.static = 1e-3, False
            first = self._read_png(0)
        elif ext == ".png":
            self._pngs = [p]
            self._scale, self.static = 1e-3, True
            first = self._read_png(0)
        elif ext in DEPTH_ARRAY_EXTS:
            self._arr = self._open_array(p, ext)
            self._scale = 1.0 if units == "m" else 1e-3
            if self._arr.ndim not in (2, 3) or min(self._arr.shape) == 0:
                raise DepthError(f"{p}: depth array must be (T, H, W) or (H, W), got shape "
                                 f"{tuple(self._arr.shape)}")
            if not (np.issubdtype(self._arr.dtype, np.floating)
                    or np.issubdtype(self._arr.dtype, np.integer)):
                raise DepthError(f"{p}: depth array must hold numbers, got dtype "
                                 f"{self._arr.dtype}")
            self.static, first = self._arr.ndim == 2, None
        else:
            raise DepthError(f"{p}: unknown depth file type {p.suffix!r}; use .npy, .npz, "
                             f".zarr, a 16-bit .png or a folder of 16-bit .png files")
        h, w = first.shape if self._arr is None else self._arr.shape[-2:]
        self._size = (int(w), int(h))
        self._frames = 1 if self.static else (len(self._pngs) if self._arr is None
                                              else int(self._arr.shape[0]))

    @staticmethod
    def _open_array(p: Path, ext: str):
        if ext == ".npy":
            try:
                return np.load(p, mmap_mode="r", allow_pickle=False)
            except (ValueError, OSError) as e:
                raise DepthError(f"{p}: not a readable .npy array ({e})") from None
        if ext == ".npz":
            try:
                with np.load(p, allow_pickle=False) as z:
                    keys = list(z.keys())
                    if "depth" in keys:
                        return z["depth"]
                    if len(keys) == 1:
                        return z[keys[0]]
            except (ValueError, OSError) as e:
                raise DepthError(f"{p}: not a readable .npz archive ({e})") from None
            raise DepthError(f"{p}: .npz needs an array 'depth' (or exactly one array), has "
                             f"{keys}")
        import zarr

        try:
            node = zarr.open(str(p), mode="r")
        except Exception as e:  # zarr raises several types for a broken store
            raise DepthError(f"{p}: not a readable zarr store ({type(e).__name__}: {e})") from None
        if isinstance(node, zarr.Group):
            if "depth" not in node.array_keys():
                raise DepthError(f"{p}: zarr group needs an array 'depth', has "
                                 f"{sorted(node.array_keys())}")
            node = node["depth"]
        return node

    def _read_png(self, i: int) -> np.ndarray:
        import cv2

        q = self._pngs[i]
        img = cv2.imread(str(q), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise DepthError(f"{q}: not a readable PNG image")
        if img.dtype != np.uint16:
            raise DepthError(f"{q}: depth PNGs must be 16-bit (millimetres), got "
                             f"{img.dtype.itemsize * 8}-bit")
        if img.ndim != 2:
            raise DepthError(f"{q}: depth PNGs must have one channel, got {img.shape[2]}")
        if i > 0 and (img.shape[1], img.shape[0]) != self._size:
            raise DepthError(f"{q}: size {img.shape[1]}x{img.shape[0]} differs from the first "
                             f"depth image ({self._size[0]}x{self._size[1]})")
        return img

    @property
    def frames(self) -> int:
        """Number of frames (1 for a static single image, used for every frame)."""
        return self._frames

    @property
    def size(self) -> tuple[int, int]:
        """(W, H) of the stored depth maps, pixels."""
        return self._size

    def _raw(self, idx: list[int]) -> np.ndarray:
        """Stored values (any dtype) of frames idx, shape (n, H, W)."""
        if self._pngs is not None:
            return np.stack([self._read_png(i) for i in idx])
        if self.static:
            return np.asarray(self._arr[...])[None]
        if idx == list(range(idx[0], idx[0] + len(idx))):
            return np.asarray(self._arr[idx[0]: idx[0] + len(idx)])
        return np.stack([np.asarray(self._arr[i]) for i in idx])

    def read(self, indices: Sequence[int], size=None) -> np.ndarray:
        """f32[n, H, W] depth in metres (NaN = invalid) for frame ``indices`` (list of ints).

        ``size = (W, H)``: resize to that size with nearest-neighbour sampling (OpenCV
        ``INTER_NEAREST_EXACT``: the pixel-centre rule, never blends across depth edges).
        """
        try:
            idx = [operator.index(i) for i in indices]
        except TypeError:
            raise DepthError(f"{self.path}: frame indices must be integers, got "
                             f"{indices!r}") from None
        for i in idx:
            if i < 0 or (i >= self._frames and not self.static):
                raise DepthError(f"{self.path}: depth file has {self._frames} frames, frame "
                                 f"{i} requested")
        try:
            W, H = self._size if size is None else (operator.index(v) for v in size)
        except (TypeError, ValueError):
            W = H = 0
        if W <= 0 or H <= 0:
            raise DepthError(f"{self.path}: size must be (W, H) positive integers, got {size!r}")
        if not idx:
            return np.empty((0, int(H), int(W)), dtype=np.float32)
        raw = self._raw(sorted(set(idx)) if not self.static else [0])
        pos = {i: k for k, i in enumerate(sorted(set(idx)))}
        d = raw.astype(np.float32)
        if self._scale != 1.0:
            d *= np.float32(self._scale)
        d[~(np.isfinite(d) & (d > 0))] = np.nan
        if (W, H) != self._size:
            import cv2

            d = np.stack([cv2.resize(f, (W, H), interpolation=cv2.INTER_NEAREST_EXACT)
                          for f in d])
        if self.static:
            return np.repeat(d, len(idx), axis=0)
        return d[[pos[i] for i in idx]]


# --------------------------------------------------------------------------- depth models

class TransformersDepth:
    """A depth-estimation model in a LOCAL Hugging Face folder (never downloads).

    Loaded with ``AutoModelForDepthEstimation`` / ``AutoImageProcessor.from_pretrained(path,
    local_files_only=True)``. ``output``:

    * ``"depth"``: the model predicts depth (metres for metric models; larger = farther);
    * ``"disparity"``: relative inverse depth (Depth Anything V2 relative, DPT/MiDaS): each
      frame is divided by its maximum and converted as ``1 / max(d, 1e-3)``, a *relative*
      depth in [1, 1000] (1 = the nearest point), NOT metres;
    * ``"auto"``: "depth" if config.json has ``depth_estimation_type == "metric"`` or the model
      type is zoedepth / depth_pro / glpn / prompt_depth_anything; "disparity" for other
      depth_anything / dpt models; otherwise DepthError (pass the output explicitly).
    """

    def __init__(self, path, *, device: str = "cpu", output: str = "auto", batch_size: int = 4):
        p = Path(path)
        if not p.is_dir():
            raise DepthError(f"depth model folder not found: {p}")
        if not (p / "config.json").is_file():
            raise DepthError(f"{p}: no config.json; expected a local Hugging Face model folder "
                             f"(the output of save_pretrained)")
        try:
            cfg = json.loads((p / "config.json").read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise DepthError(f"{p / 'config.json'}: invalid JSON ({e})") from None
        if output not in ("auto", "depth", "disparity"):
            raise DepthError(f"depth model output must be 'auto', 'depth' or 'disparity', got "
                             f"{output!r}")
        if output == "auto":
            mt = cfg.get("model_type")
            if cfg.get("depth_estimation_type") == "metric" or mt in _DEPTH_MODEL_TYPES:
                output = "depth"
            elif mt in _DISPARITY_MODEL_TYPES:
                output = "disparity"
            else:
                raise DepthError(f"{p}: cannot tell whether model type {mt!r} predicts depth "
                                 f"or disparity; pass output='depth' or 'disparity'")
        self.path, self.output = str(p), output
        self.batch_size = max(1, int(batch_size))
        try:
            import torch
            import transformers
        except ImportError:
            raise DepthError(_NO_TRANSFORMERS) from None
        try:
            self.device = torch.device(device)
        except (RuntimeError, TypeError):
            raise DepthError(f"depth model device {device!r} is not a torch device") from None
        if self.device.type == "cuda" and not torch.cuda.is_available():
            raise DepthError(f"depth model device {device!r} requested but CUDA is not available")
        try:
            self.processor = transformers.AutoImageProcessor.from_pretrained(
                str(p), local_files_only=True)
            model = transformers.AutoModelForDepthEstimation.from_pretrained(
                str(p), local_files_only=True)
        except Exception as e:  # transformers raises many types; report one line
            msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise DepthError(f"{p}: could not load the depth model ({msg})") from None
        if self.device.type == "cpu":      # half-precision checkpoints: compute in float32
            model = model.float()
        self.model = model.eval().to(self.device)

    def predict(self, frames) -> np.ndarray:
        """u8[n, H, W, 3] RGB frames -> f32[n, H, W] depth (bilinear resize of the model output
        to H, W; "disparity" models converted as in the class docstring)."""
        import torch
        import torch.nn.functional as F

        f = np.asarray(frames)
        if f.ndim != 4 or f.shape[-1] != 3 or f.dtype != np.uint8:
            raise DepthError(f"TransformersDepth.predict: expected uint8 RGB frames of shape "
                             f"(n, H, W, 3), got {f.dtype} {f.shape}")
        n, H, W = f.shape[:3]
        out = np.empty((n, H, W), dtype=np.float32)
        with torch.no_grad():
            for a in range(0, n, self.batch_size):
                inputs = self.processor(images=list(f[a: a + self.batch_size]),
                                        return_tensors="pt")
                inputs = {k: (v.to(self.device, self.model.dtype if v.is_floating_point()
                                   else v.dtype) if torch.is_tensor(v) else v)
                          for k, v in inputs.items()}
                pred = self.model(**inputs).predicted_depth
                if pred.ndim == 4:
                    pred = pred[:, 0]
                pred = F.interpolate(pred[:, None].float(), size=(H, W), mode="bilinear",
                                     align_corners=False)[:, 0]
                if self.output == "disparity":
                    m = pred.amax(dim=(1, 2), keepdim=True).clamp_min(1e-12)
                    pred = 1.0 / (pred / m).clamp_min(DISPARITY_EPS)
                out[a: a + len(pred)] = pred.cpu().numpy()
        return out
