"""CLIP image-embedding metrics of a video ("From Gallery to Wrist", quantitative comparison).

* **Temporal Consistency**: the mean cosine similarity of the CLIP image embeddings of
  consecutive frames of a video (1 = frames the model cannot tell apart; flicker lowers it).
* **CLIP Score**: the mean cosine similarity of each frame's CLIP image embedding with the
  embedding of a reference image of the bracelet (image to image, not text): how much the
  rendered bracelet looks like the product.

Frames may first be cropped to a per-frame box (the bracelet's region), so that the scores
describe the bracelet rather than the whole scene.

The model is a LOCAL folder, never downloaded: a Hugging Face ``transformers`` CLIP folder (the
output of ``CLIPModel.save_pretrained``; ``config.json`` with ``model_type`` "clip", or
"clip_vision_model" for a ``CLIPVisionModelWithProjection``) or an ``open_clip`` folder
(``open_clip_config.json`` with ``open_clip_model.safetensors`` or ``open_clip_pytorch_model.bin``;
needs the ``open_clip`` package, which needs ``torchvision``). Preprocessing is done in torch,
CLIP style (shorter side resized with antialiased bicubic, centre crop, mean/std), without PIL or
torchvision.

Every problem a user can cause raises :class:`ClipModelError` (a ``ValueError``) with one line
that names the file and what was expected. ``torch``, ``transformers`` and ``open_clip`` are
imported inside functions.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from stages.common.checks import one_line, torch_device

OPENAI_CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
OPENAI_CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
_HF_WEIGHTS = ("model.safetensors", "model.safetensors.index.json", "pytorch_model.bin",
               "pytorch_model.bin.index.json")
_OC_WEIGHTS = ("open_clip_model.safetensors", "open_clip_pytorch_model.bin")
_HF_TYPES = ("clip", "clip_vision_model")
_RESERVED = ("model", "image_size", "reference_shape")
_NO_TRANSFORMERS = "CLIP metrics need the transformers package: pip install 'wristflow[depth]'"
_MODELS: dict[tuple[str, str], "ClipEmbedder"] = {}


class ClipModelError(ValueError):
    """A user-facing problem with a CLIP model folder or the metric inputs (one line of text)."""


def _read_json(f: Path) -> dict:
    try:
        d = json.loads(f.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ClipModelError(f"{f}: invalid JSON ({one_line(e)})") from None
    if not isinstance(d, dict):
        raise ClipModelError(f"{f}: expected a JSON object, got {type(d).__name__}")
    return d


# --------------------------------------------------------------------------- preprocessing

def _side(v, what: str, f: Path) -> int:
    """A square size from an int, [n, n], {"shortest_edge": n} or {"height": n, "width": n}."""
    if isinstance(v, dict):
        if "shortest_edge" in v:
            v = v["shortest_edge"]
        elif "height" in v and "width" in v and v["height"] == v["width"]:
            v = v["height"]
    elif isinstance(v, (list, tuple)) and len(v) == 2 and v[0] == v[1]:
        v = v[0]
    if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
        raise ClipModelError(f"{f}: {what} must be a positive int or a square size, got {v!r}")
    return v


def _stats(v, what: str, f: Path) -> tuple[float, float, float]:
    try:
        t = tuple(float(x) for x in v)
    except (TypeError, ValueError):
        t = ()
    if len(t) != 3 or not all(np.isfinite(t)) or (what.endswith("std") and min(t) <= 0):
        raise ClipModelError(f"{f}: {what} must be 3 finite numbers (std > 0), got {v!r}")
    return t


def _hf_preprocessing(p: Path, model_size: int) -> tuple[int, int, tuple, tuple]:
    """(crop size, resize shorter side, mean, std) from preprocessor_config.json if present."""
    f = p / "preprocessor_config.json"
    if not f.is_file():
        return model_size, model_size, OPENAI_CLIP_MEAN, OPENAI_CLIP_STD
    d = _read_json(f)
    crop = _side(d["crop_size"], "crop_size", f) if d.get("crop_size") is not None else None
    size = _side(d["size"], "size", f) if d.get("size") is not None else None
    crop = crop or size or model_size
    mean = _stats(d.get("image_mean", OPENAI_CLIP_MEAN), "image_mean", f)
    std = _stats(d.get("image_std", OPENAI_CLIP_STD), "image_std", f)
    return crop, max(size or crop, crop), mean, std


def _preprocess(frames, image_size: int, mean: Sequence[float], std: Sequence[float], *,
                resize: int | None = None, device="cpu"):
    """f32[N, 3, S, S] torch tensor (S = image_size) of u8[N, H, W, 3] or u8[H, W, 3] RGB frames.

    CLIP style, in torch: the shorter side is resized to ``resize`` (default image_size; the
    longer side to ``int(resize * long / short)``) with antialiased bicubic interpolation (the
    result rounded and clamped to 0..255, as the u8 PIL path does), then a centre crop of
    image_size x image_size, scaled to 0..1 and normalised by ``mean`` / ``std``.
    """
    import torch
    import torch.nn.functional as F

    f = np.asarray(frames)
    if f.ndim == 3:
        f = f[None]
    if f.ndim != 4 or f.shape[-1] != 3 or f.dtype != np.uint8 or 0 in f.shape:
        raise ClipModelError(f"CLIP embed: expected uint8 RGB frames of shape (N, H, W, 3) or "
                             f"(H, W, 3), got {f.dtype} {f.shape}")
    S = int(image_size)
    R = max(int(resize or S), S)
    H, W = f.shape[1:3]
    h, w = (R, max(R, int(R * W / H))) if H <= W else (max(R, int(R * H / W)), R)
    x = torch.from_numpy(np.ascontiguousarray(f)).to(device).permute(0, 3, 1, 2).float()
    if (h, w) != (H, W):
        x = F.interpolate(x, size=(h, w), mode="bicubic", align_corners=False, antialias=True)
        x = x.round_().clamp_(0.0, 255.0)
    top, left = (h - S) // 2, (w - S) // 2
    x = x[:, :, top: top + S, left: left + S] / 255.0
    m = torch.tensor(mean, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
    s = torch.tensor(std, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
    return (x - m) / s


# --------------------------------------------------------------------------- the model

class ClipEmbedder:
    """A loaded CLIP image tower and its preprocessing (made by :func:`load_clip`)."""

    def __init__(self, model, encode: Callable, *, path: str, device, image_size: int,
                 resize: int, mean: Sequence[float], std: Sequence[float]):
        self.model, self._encode, self.path, self.device = model, encode, path, device
        self.image_size, self.resize = int(image_size), int(resize)
        self.mean, self.std = tuple(mean), tuple(std)

    def __repr__(self) -> str:
        return f"ClipEmbedder({self.path!r}, image_size={self.image_size}, device={self.device})"

    def embed(self, frames_u8, batch: int = 16, progress=None) -> np.ndarray:
        """f32[N, D] L2-normalised image embeddings of u8[N, H, W, 3] RGB frames, one u8[H, W, 3]
        frame, or a sequence of u8[H, W, 3] frames of different sizes (e.g. crops).
        ``progress(n)`` is called with the number of frames done after each batch."""
        import torch

        if isinstance(frames_u8, np.ndarray) and frames_u8.ndim == 3:
            frames_u8 = frames_u8[None]
        n = len(frames_u8)
        if n == 0:
            raise ClipModelError("CLIP embed: no frames")
        batch = max(1, int(batch))
        dtype = next(self.model.parameters()).dtype
        out = []
        with torch.inference_mode():
            for a in range(0, n, batch):
                chunk = frames_u8[a: a + batch]
                if isinstance(chunk, np.ndarray):
                    x = self._prep(chunk)
                else:
                    x = torch.cat([self._prep(c) for c in chunk])
                e = self._encode(x.to(dtype)).float()
                out.append(torch.nn.functional.normalize(e, dim=-1).cpu().numpy())
                if progress is not None:
                    progress(len(x))
        return np.concatenate(out).astype(np.float32, copy=False)

    def _prep(self, f):
        return _preprocess(f, self.image_size, self.mean, self.std, resize=self.resize,
                           device=self.device)


def _load_transformers(p: Path, cfg: dict, dev) -> ClipEmbedder:
    mt = cfg.get("model_type")
    if not any((p / w).is_file() for w in _HF_WEIGHTS):
        raise ClipModelError(f"{p}: no weights ({' or '.join(_HF_WEIGHTS[::2])}) next to "
                             f"config.json")
    try:
        import torch
        import transformers
    except ImportError:
        raise ClipModelError(_NO_TRANSFORMERS) from None
    cls = transformers.CLIPModel if mt == "clip" else transformers.CLIPVisionModelWithProjection
    try:
        model, info = cls.from_pretrained(str(p), local_files_only=True,
                                          output_loading_info=True)
    except Exception as e:  # transformers/safetensors raise many types; report one line
        raise ClipModelError(f"{p}: could not load the CLIP model ({one_line(e)})") from None
    missing = sorted(k for k in info.get("missing_keys", ())
                     if k.startswith(("vision_model.", "visual_projection.")))
    if missing:
        raise ClipModelError(f"{p}: the weights lack {len(missing)} image-tower tensors (e.g. "
                             f"{missing[0]}); not a CLIP checkpoint for this config")
    if dev.type == "cpu":                  # half-precision checkpoints: compute in float32
        model = model.float()
    model = model.eval().to(dev)
    vc = getattr(model.config, "vision_config", model.config)
    crop, resize, mean, std = _hf_preprocessing(p, int(vc.image_size))

    if mt == "clip":
        def encode(x):
            o = model.get_image_features(pixel_values=x)
            return o if torch.is_tensor(o) else o.pooler_output
    else:
        def encode(x):
            return model(pixel_values=x).image_embeds
    return ClipEmbedder(model, encode, path=str(p), device=dev, image_size=crop, resize=resize,
                        mean=mean, std=std)


def _load_open_clip(p: Path, dev) -> ClipEmbedder:
    f = p / "open_clip_config.json"
    cfg = _read_json(f)
    weights = next((p / w for w in _OC_WEIGHTS if (p / w).is_file()), None)
    if weights is None:
        raise ClipModelError(f"{p}: open_clip folder without weights ({' or '.join(_OC_WEIGHTS)})")
    try:
        import open_clip
    except Exception as e:  # ImportError, or torchvision failing inside it
        raise ClipModelError(f"{p}: open_clip folder but open_clip is not importable "
                             f"({one_line(e)}; it needs torchvision); use a transformers CLIP "
                             f"folder instead") from None
    mc = cfg.get("model_cfg")
    if not isinstance(mc, dict) or not isinstance(mc.get("vision_cfg"), dict):
        raise ClipModelError(f"{f}: expected a model_cfg object with a vision_cfg")
    mc = dict(mc)
    if "hf_model_name" in (mc.get("text_cfg") or {}):
        raise ClipModelError(f"{f}: open_clip models with a Hugging Face text tower "
                             f"(text_cfg.hf_model_name) would download it; not supported")
    pc = cfg.get("preprocess_cfg") or {}
    size = pc.get("size", mc["vision_cfg"].get("image_size", 224))
    size = _side(size, "preprocess_cfg.size / vision_cfg.image_size", f)
    mean = _stats(pc.get("mean", OPENAI_CLIP_MEAN), "preprocess_cfg.mean", f)
    std = _stats(pc.get("std", OPENAI_CLIP_STD), "preprocess_cfg.std", f)
    custom = mc.pop("custom_text", False)
    try:
        if "multimodal_cfg" in mc:
            model = open_clip.CoCa(**mc)
        elif custom:
            model = open_clip.CustomTextCLIP(**mc)
        else:
            model = open_clip.CLIP(**mc)
        open_clip.load_checkpoint(model, str(weights))
    except Exception as e:
        raise ClipModelError(f"{p}: could not load the open_clip model ({one_line(e)})") from None
    model = model.float().eval().to(dev)
    return ClipEmbedder(model, model.encode_image, path=str(p), device=dev, image_size=size,
                        resize=size, mean=mean, std=std)


def load_clip(path: str | os.PathLike, device: str = "cpu") -> ClipEmbedder:
    """The CLIP model in a LOCAL folder (never downloads): a transformers folder (config.json of
    model_type "clip" or "clip_vision_model", weights in safetensors/bin) or an open_clip folder
    (open_clip_config.json + open_clip_model.safetensors / open_clip_pytorch_model.bin, only if
    ``import open_clip`` works). Preprocessing follows preprocessor_config.json when present
    (crop_size, size, image_mean, image_std), else the model's image size and OpenAI's mean/std."""
    p = Path(path)
    if not p.exists():
        raise ClipModelError(f"CLIP model folder not found: {p}")
    if not p.is_dir():
        raise ClipModelError(f"{p}: expected a CLIP model folder, got a file")
    dev = torch_device(device, "CLIP model", ClipModelError)
    if (p / "config.json").is_file():
        cfg = _read_json(p / "config.json")
        mt = cfg.get("model_type")
        if mt in _HF_TYPES:
            return _load_transformers(p, cfg, dev)
        if not (p / "open_clip_config.json").is_file():
            raise ClipModelError(f"{p}: config.json is of model type {mt!r}, expected a CLIP "
                                 f"model ({' or '.join(map(repr, _HF_TYPES))})")
    if (p / "open_clip_config.json").is_file():
        return _load_open_clip(p, dev)
    raise ClipModelError(f"{p}: neither a transformers CLIP folder (config.json) nor an open_clip "
                         f"folder (open_clip_config.json)")


def _cached(path, device: str) -> ClipEmbedder:
    key = (str(Path(path).resolve()), str(device))
    if key not in _MODELS:
        _MODELS[key] = load_clip(path, device)
    return _MODELS[key]


# --------------------------------------------------------------------------- metrics

def _unit64(emb, what: str) -> np.ndarray:
    e = np.asarray(emb, dtype=np.float64)
    if e.ndim != 2:
        raise ClipModelError(f"{what}: expected embeddings of shape (N, D), got {e.shape}")
    with np.errstate(all="ignore"):
        return e / np.linalg.norm(e, axis=1, keepdims=True)


def temporal_consistency(emb: np.ndarray) -> tuple[float, np.ndarray]:
    """(mean, f64[N-1] per pair) cosine similarity of consecutive embeddings f[N, D]; the mean
    is NaN when N < 2."""
    e = _unit64(emb, "temporal_consistency")
    per = np.einsum("nd,nd->n", e[:-1], e[1:]) if len(e) >= 2 else np.zeros(0)
    return (float(per.mean()) if len(per) else float("nan")), per


def clip_score(emb: np.ndarray, ref: np.ndarray) -> tuple[float, np.ndarray]:
    """(mean, f64[N]) cosine similarity of each embedding f[N, D] with the reference embedding
    ``ref`` f[D] or f[1, D]."""
    e = _unit64(emb, "clip_score")
    r = np.asarray(ref, dtype=np.float64)
    if r.ndim == 2 and r.shape[0] == 1:
        r = r[0]
    if r.shape != (e.shape[1],):
        raise ClipModelError(f"clip_score: reference embedding must have shape ({e.shape[1]},) "
                             f"or (1, {e.shape[1]}), got {r.shape}")
    with np.errstate(all="ignore"):
        per = e @ (r / np.linalg.norm(r))
    return (float(per.mean()) if len(per) else float("nan")), per


def _crops(video: np.ndarray, boxes, name: str) -> list[np.ndarray]:
    """u8 crops video[t, y0:y1, x0:x1] of int[T, 4] boxes (x0, y0, x1, y1), clipped to the frame."""
    b = np.asarray(boxes)
    T, H, W = video.shape[:3]
    if b.shape != (T, 4) or not np.issubdtype(b.dtype, np.number) or not np.isfinite(b).all():
        raise ClipModelError(f"crop_boxes for {name!r}: expected finite int[{T}, 4] "
                             f"(x0, y0, x1, y1) per frame, got {b.dtype} {b.shape}")
    b = np.rint(b).astype(np.int64)
    b[:, 0::2] = b[:, 0::2].clip(0, W)
    b[:, 1::2] = b[:, 1::2].clip(0, H)
    empty = np.flatnonzero((b[:, 2] <= b[:, 0]) | (b[:, 3] <= b[:, 1]))
    if len(empty):
        raise ClipModelError(f"crop_boxes for {name!r}: the box of frame {empty[0]} is empty "
                             f"inside the {W}x{H} frame ({len(empty)} frame(s) in all)")
    return [video[t, y0:y1, x0:x1] for t, (x0, y0, x1, y1) in enumerate(b)]


def clip_metrics(videos: dict[str, np.ndarray], reference_u8: np.ndarray, path, *,
                 device: str = "cpu", crop_boxes=None, progress=None,
                 batch: int = 16) -> dict[str, Any]:
    """Temporal Consistency and CLIP Score of each named video u8[T, H, W, 3] against the
    reference image ``reference_u8`` u8[H, W, 3] (embedded whole).

    Returns ``{name: {"temporal_consistency", "clip_score", "per_frame_consistency" (T-1
    floats), "per_frame_score" (T floats)}, ..., "model": str(path), "image_size",
    "reference_shape"}``. ``crop_boxes``: int[T, 4] (x0, y0, x1, y1) per frame (or a dict of
    them by video name): each frame is cropped to its box (the bracelet's region) before
    embedding. ``progress(n)`` gets the number of frames embedded after each batch. The model
    is loaded once per (resolved path, device).
    """
    ref = np.asarray(reference_u8)
    if ref.ndim != 3 or ref.shape[-1] != 3 or ref.dtype != np.uint8 or 0 in ref.shape:
        raise ClipModelError(f"clip reference image: expected uint8 RGB of shape (H, W, 3), got "
                             f"{ref.dtype} {ref.shape}")
    checked = {}
    for name, v in videos.items():
        if name in _RESERVED:
            raise ClipModelError(f"clip_metrics: a video may not be named {name!r} (reserved)")
        a = np.asarray(v)
        if a.ndim != 4 or a.shape[-1] != 3 or a.dtype != np.uint8 or 0 in a.shape:
            raise ClipModelError(f"video {name!r}: expected uint8 RGB frames of shape "
                                 f"(T, H, W, 3), got {a.dtype} {a.shape}")
        boxes = crop_boxes.get(name) if isinstance(crop_boxes, dict) else crop_boxes
        checked[name] = a if boxes is None else _crops(a, boxes, name)
    model = _cached(path, device)
    ref_emb = model.embed(ref, batch=1)
    out: dict[str, Any] = {}
    for name, frames in checked.items():
        emb = model.embed(frames, batch=batch, progress=progress)
        tc, per_tc = temporal_consistency(emb)
        cs, per_cs = clip_score(emb, ref_emb)
        out[name] = {"temporal_consistency": tc, "clip_score": cs,
                     "per_frame_consistency": [float(x) for x in per_tc],
                     "per_frame_score": [float(x) for x in per_cs]}
    out.update(model=str(path), image_size=model.image_size, reference_shape=list(ref.shape))
    return out
