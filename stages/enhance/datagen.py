"""Training data for the learned enhancers (paper Sec. 3.2.3): well-lit images with bracelet
masks and normals are decomposed (the decompose stage's retinex, the normals stage's
depth-to-normals) and their shading degraded with the paper's two augmentation pipelines
(stages/enhance/_augment.py), giving (conditions, target) pairs for each network:

    f_br   (M·S_aug, M_bg·S, N)             -> M·S          bracelet relighting
    f_sh   (M·S, M_bg·S, M_surr·S_shadowaug) -> S            shadow generation
    f_srgb (sRGB(A·S), A, S)                -> the image    sRGB refinement

Each sample is a square crop around the bracelet, resized to `size`. A dataset is a sweep over
`datagen.shard` (configs/datagen.yaml): every shard is its own keyed artifact, and sample i of
shard k is drawn with the generator seeded by (seed, k, i), so a stopped sweep resumes at the
shards it lacks and a larger sweep reuses the shards it already has; each shard's files/
samples.png pictures its first samples. Values are stored as they
are (linear shading and albedo, sRGB 0..1, normals as (n + 1) / 2); `flow train` maps them to
the networks' [-1, 1].

Sources: `oracle` (the demo scene with the physically rendered gold bangle: exact masks, depth
and so normals) and `folder` (real photos with masks, and normals maps where you have them).
"""

from __future__ import annotations

from pydantic import Field, field_validator

from dag import StageConfig, stage

NETS = ("br", "sh", "srgb")
DATA = {f"{n}_cond": "f16[N,3,S,S,3] the three conditions c1 c2 c3" for n in NETS}
DATA.update({f"{n}_target": "f16[N,S,S,3] the target" for n in NETS})
DATA.update({"mask": "f16[N,S,S] bracelet mask M", "source": "i32[N] frame / image index"})


class DatagenOracleCfg(StageConfig):
    shard: int = Field(0, ge=0, description="which shard of the dataset (a sweep's grid key)")
    samples: int = Field(8, ge=1, le=4096, description="samples in this shard")
    size: int = Field(64, ge=16, le=1024, description="crop side, px (a multiple of 8)")
    seed: int = Field(0, description="dataset seed; sample i of shard k uses (seed, k, i)")
    expand: float = Field(3.0, ge=1.2, le=10, description="crop side / the bracelet's extent")
    min_mask_px: int = Field(30, ge=1, description="frames with a smaller bracelet are skipped")

    @field_validator("size")
    @classmethod
    def _multiple_of_8(cls, v: int) -> int:
        if v % 8:
            raise ValueError(f"size must be a multiple of 8 (the VAE's factor), got {v}")
        return v


def _crop_box(M, expand, H, W):
    """(y0, x0, side) of a square around the mask's box, inside the frame."""
    import numpy as np

    # a bracelet the pose stage fades out has M < 0.5 everywhere: its own support then
    ys, xs = np.nonzero(M > 0.5) if (M > 0.5).any() else np.nonzero(M > 0)
    cy, cx = (ys.min() + ys.max()) / 2, (xs.min() + xs.max()) / 2
    side = int(min(max(np.ptp(ys) + 1, np.ptp(xs) + 1) * expand, H, W))
    y0 = int(np.clip(round(cy - side / 2), 0, H - side))
    x0 = int(np.clip(round(cx - side / 2), 0, W - side))
    return y0, x0, side


def _regions(M):
    """(M_bg, M_surr) f32 in a crop, as the regions stage makes them (box scaled 1.6x; a 2 px
    margin, for crops of a few dozen px)."""
    import numpy as np

    from stages.enhance.regions import region_masks

    bg, surr = region_masks(M, 1.6, 2)
    return bg.astype(np.float32), surr.astype(np.float32)


def make_sample(img_u8, M, N, rng, *, size: int) -> dict:
    """The three networks' (conditions, target) for one image crop: img_u8 u8[s,s,3] sRGB, M
    f[s,s] bracelet mask, N f[s,s,3] unit normals (0 = unknown), all already cropped; resized
    to `size` here. Returns {"br_cond": f32[3,S,S,3], "br_target": f32[S,S,3], ..., "mask",
    "params"}."""
    import cv2
    import numpy as np

    from stages.common.colour import to_linear, to_srgb
    from stages.enhance._augment import grayscale, relight_augment, shadow_augment
    from stages.enhance.decompose import decompose

    def rs(a, interp=cv2.INTER_AREA):
        return cv2.resize(np.ascontiguousarray(a, np.float32), (size, size), interpolation=interp)

    img = rs(img_u8.astype(np.float32) / 255.0)
    M = np.clip(rs(M), 0, 1)
    N = rs(N, cv2.INTER_LINEAR)
    n = np.linalg.norm(N, axis=-1, keepdims=True)
    N = np.where(n > 0.5, N / np.maximum(n, 1e-9), 0.0).astype(np.float32)
    A, S, _ = decompose(to_linear(img))
    A, S = A.astype(np.float32), S.astype(np.float32)
    bg, surr = _regions(M)
    gray = grayscale(S).astype(np.float32)
    s_br, p_br = relight_augment(gray, N, M, rng)
    s_sh, p_sh = shadow_augment(gray, M, rng)
    m3, bg3, surr3 = M[..., None], bg[..., None], surr[..., None]
    rep = lambda g: np.repeat(np.asarray(g, np.float32)[..., None], 3, axis=-1)   # noqa: E731
    normals01 = np.where(n > 0.5, (N + 1) / 2, 0.5).astype(np.float32)
    return {"br_cond": np.stack([m3 * rep(s_br), bg3 * S, normals01]),
            "br_target": m3 * S,
            "sh_cond": np.stack([m3 * S, bg3 * S, surr3 * rep(s_sh)]),
            "sh_target": S,
            "srgb_cond": np.stack([np.clip(to_srgb(A * S), 0, 1), A, S]),
            "srgb_target": img,
            "mask": M, "params": {"relight": p_br, "shadow": p_sh}}


def _sheet(samples: list, path, n: int = 6) -> None:
    """A picture of the first n samples: per row, each network's three conditions and its
    target (shading shown as sRGB of its value, clipped), with labels."""
    import cv2
    import numpy as np

    from stages.common.colour import to_srgb

    def show(a, is_srgb):
        a = np.clip(np.asarray(a, np.float32), 0, 1)
        return (255 * (a if is_srgb else to_srgb(a))).astype(np.uint8)

    raw = {"br": (False, False, True), "sh": (False, False, False),
           "srgb": (True, False, False)}          # True: already display values (sRGB, N)
    rows = []
    for smp in samples[:n]:
        tiles = []
        for k in NETS:
            c, tgt = smp[f"{k}_cond"], smp[f"{k}_target"]
            tiles += [show(c[j], raw[k][j]) for j in range(3)]
            tiles += [show(tgt, k == "srgb"), np.zeros((c.shape[1], 4, 3), np.uint8)]
        rows.append(np.concatenate(tiles, 1))
    img = np.concatenate(rows, 0)
    scale = max(1, int(np.ceil(96 / samples[0]["mask"].shape[0])))
    img = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    bar = np.full((18, img.shape[1], 3), 32, np.uint8)
    w = img.shape[1] / 3
    labels = ("f_br: M.S_aug | M_bg.S | N -> M.S", "f_sh: M.S | M_bg.S | M_surr.S_aug -> S",
              "f_srgb: sRGB(A.S) | A | S -> image")
    for i, k in enumerate(labels):
        cv2.putText(bar, k, (int(i * w) + 4, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                    (230, 230, 230), 1, cv2.LINE_AA)
    cv2.imwrite(str(path), cv2.cvtColor(np.concatenate([bar, img], 0), cv2.COLOR_RGB2BGR))


def _stack(samples: list, source: list) -> dict:
    import numpy as np

    out = {k: np.stack([s[k] for s in samples]).astype(np.float16) for k in DATA
           if k != "source"}
    out["source"] = np.asarray(source, np.int32)
    out["attrs"] = {"params": [_jsonable(s["params"]) for s in samples]}
    return out


def _jsonable(obj):
    import numpy as np

    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


@stage("datagen", impl="oracle", config=DatagenOracleCfg, outputs=DATA, auto=False,
       inputs={"oracle": "oracle", "camera": "camera"}, files=("samples.png",), default=True,
       version=1)
def datagen_oracle(oracle, camera, *, cfg: DatagenOracleCfg, out_dir, progress) -> dict:
    """One shard of training samples from the demo's oracle frames (the physically rendered
    bangle: exact mask; normals from the oracle's depth)."""
    import numpy as np

    from stages.enhance.normals import normals_from_depth

    masks = oracle["mask"]
    T, H, W = masks.shape
    area = np.array([(np.asarray(masks[t]) > 0.5).sum() for t in range(T)])
    usable = np.flatnonzero(area >= cfg.min_mask_px)
    if not len(usable):
        raise ValueError("datagen: the bangle is not visible in any oracle frame")
    K = np.asarray(camera["K"][:], np.float64)
    samples, source = [], []
    tick = progress(cfg.samples, "samples")
    for i in range(cfg.samples):
        tick()
        rng = np.random.default_rng([cfg.seed, cfg.shard, i])
        t = int(usable[rng.integers(len(usable))])
        M = np.asarray(masks[t], np.float32)
        y0, x0, s = _crop_box(M, cfg.expand, H, W)
        c = (slice(y0, y0 + s), slice(x0, x0 + s))
        N = normals_from_depth(np.asarray(oracle["depth"][t], np.float32)[None], K)[0]
        samples.append(make_sample(np.asarray(oracle["frames"][t])[c], M[c], N[c], rng,
                                   size=cfg.size))
        source.append(t)
    _sheet(samples, out_dir / "samples.png")
    return _stack(samples, source)


class DatagenFolderCfg(StageConfig):
    path: str = Field(..., description="folder of NAME.jpg|png with NAME_mask.png (and "
                                       "optionally NAME_normals.npy, f[H,W,3] camera-frame)")
    shard: int = Field(0, ge=0)
    samples: int = Field(8, ge=1, le=4096)
    size: int = Field(64, ge=16, le=1024)
    seed: int = 0
    expand: float = Field(3.0, ge=1.2, le=10)

    _multiple_of_8 = field_validator("size")(DatagenOracleCfg._multiple_of_8.__func__)


def _folder_items(path: str) -> list:
    from pathlib import Path

    p = Path(path)
    if not p.is_dir():
        raise ValueError(f"datagen: {path} is not a folder")
    items = []
    for f in sorted(p.iterdir()):
        if f.suffix.lower() in (".jpg", ".jpeg", ".png") and not f.stem.endswith(("_mask",)):
            m = f.with_name(f.stem + "_mask.png")
            if m.is_file():
                items.append((f, m, f.with_name(f.stem + "_normals.npy")))
    if not items:
        raise ValueError(f"datagen: no NAME.jpg/png with a NAME_mask.png in {path}")
    return items


@stage("datagen", impl="folder", config=DatagenFolderCfg, outputs=DATA, auto=False,
       inputs={}, external=lambda c: {"path": c.path}, files=("samples.png",), version=1)
def datagen_folder(*, cfg: DatagenFolderCfg, out_dir) -> dict:
    """One shard of training samples from real photos with bracelet masks. Without a normals
    map the normals are unknown (0), which f_br then sees as a flat 0.5 condition."""
    import cv2
    import numpy as np

    items = _folder_items(cfg.path)
    samples, source = [], []
    for i in range(cfg.samples):
        rng = np.random.default_rng([cfg.seed, cfg.shard, i])
        j = int(rng.integers(len(items)))
        f, m, nf = items[j]
        img = cv2.imread(str(f), cv2.IMREAD_COLOR)
        M = cv2.imread(str(m), cv2.IMREAD_GRAYSCALE)
        if img is None or M is None:
            raise ValueError(f"datagen: cannot read {f} or its mask")
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        M = M.astype(np.float32) / 255.0
        if M.shape != img.shape[:2] or (M > 0.5).sum() < 4:
            raise ValueError(f"datagen: {m.name}: mask must match the image and mark the "
                             "bracelet")
        N = (np.load(nf).astype(np.float32) if nf.is_file()
             else np.zeros(img.shape[:2] + (3,), np.float32))
        H, W = M.shape
        y0, x0, s = _crop_box(M, cfg.expand, H, W)
        c = (slice(y0, y0 + s), slice(x0, x0 + s))
        samples.append(make_sample(img[c], M[c], N[c], rng, size=cfg.size))
        source.append(j)
    _sheet(samples, out_dir / "samples.png")
    return _stack(samples, source)
