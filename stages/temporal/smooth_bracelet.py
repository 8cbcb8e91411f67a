"""The `smooth-bracelet` stage (paper Sec. 3.3): per frame, the bracelet's SH colour
coefficients optimised with Adam against the refined frames of a Gaussian window of W frames
(warm-started from the previous frame), then the bracelet re-rendered from the compositing
weights. The maths is in stages/temporal/_smooth.py; `none` passes srgb's frames through."""

from __future__ import annotations

from pydantic import Field, field_validator

from dag import StageConfig, stage

REBRACELET = {"rgb": "f16[T,H,W,3] sRGB 0..1, the re-rendered bracelet (not premultiplied)"}
SH_WINDOW = {**REBRACELET,
             "state": "f32[T,S] the fit's state after the last frame of each checkpointed "
                      "chunk (0 elsewhere): a rerun resumes there"}
# Half an 8-bit level: a warm-started fit's change that fades through the clip after an edit
# stops at the chunks where it no longer shows in the video (the stage's settle).
RGB_SETTLE = 0.5 / 255
# A rerun after an edit stops refitting at the first chunk end past the change where the fit's
# state is back within the video's precision of the previous run's: coefficients that move no
# colour by RGB_SETTLE, Adam's moments within RESUME_TOL of their scale (see _close); it takes
# that run's chunks from there.
RESUME_TOL = 1e-2
# The checkpoints may take this share of the clip's raw frames (u8 RGB) at most: a checkpoint
# at every chunk for the real clips' degree-0 bracelets at 640 px (7 %), none for the demo's
# degree-3 splat (11.5 MB each)
CHECKPOINT_SHARE = 0.10


class ShWindowCfg(StageConfig):
    window: int = Field(5, ge=1, le=31, description="W frames (odd) around each frame")
    sigma: float | None = Field(None, gt=0, description="Gaussian window std-dev, frames "
                                                        "(default W/4)")
    steps: int = Field(2, ge=1, le=1000, description="Adam steps per frame (warm-started; "
                                                     "fewer = smoother, more = closer to "
                                                     "each refined frame; see "
                                                     "tests/test_smooth_demo.py)")
    lr_dc: float = Field(8e-3, gt=0, description="Adam step of the DC colours (see "
                                                  "tests/test_smooth_demo.py)")
    lr_rest: float = Field(1e-4, gt=0)
    warmup: int = Field(0, ge=0, le=1000, description="extra Adam steps on the first frame's "
                                                      "window (the start from the refined look)")

    @field_validator("window")
    @classmethod
    def _odd(cls, v: int) -> int:
        if v % 2 == 0:
            raise ValueError(f"window must be odd (the frame and as many on each side), got {v}")
        return v


class _Frames:
    """The fit's frames, built when the optimiser asks for them (it asks for the window around
    the frame it fits, in frame order) and dropped once behind it: a few frames' weights in
    memory instead of the clip's. [t]: (weights, SH basis, target, mask) or None."""

    def __init__(self, T: int, build, keep: int):
        self.T, self.build, self.keep, self.cache = T, build, keep, {}

    def __len__(self) -> int:
        return self.T

    def __getitem__(self, t: int):
        if t not in self.cache:
            for k in [k for k in self.cache if k < t - self.keep]:
                del self.cache[k]
            self.cache[t] = self.build(t)
        return self.cache[t]


def _fit_inputs(cfg, splat, pose, place, camera, srgb, regions, **_views) -> dict:
    """dims, and per frame a digest of everything the fit reads of that frame (its pose and
    opacity, the refined frame and bracelet region: their content keys from the chunk
    markers, else their pixels in the box it fits in), with K, the scale and the splat's
    content: where a rerun's digests all equal its previous artifact's, the fit would compute
    the same values, so the stage takes that artifact's chunks."""
    import numpy as np
    import xxhash

    from dag import frames_dims
    from stages.common.frames import FrameCache, frame_keys
    from stages.splat.gaussians import from_view
    from stages.splat.raster.weights import fit_box

    dims = frames_dims(camera)
    T, H, W = dims["T"], dims["H"], dims["W"]
    g = from_view(splat)
    K = np.asarray(camera["K"][:], np.float64)
    scale = float(place.attrs.get("scale", 1.0))
    poses = np.asarray(pose["poses"][:], np.float64)
    shown = np.asarray(pose["shown"][:]) if "shown" in pose else np.ones(T)
    clip = xxhash.xxh3_128()
    for part in (K.tobytes(), repr(scale).encode(), repr(T).encode(),
                 repr(sorted((splat.artifact.done_info().get("content_hash") or {}).items()))
                 .encode()):
        clip.update(part)
    keys = frame_keys(srgb), frame_keys(regions, "bracelet")
    if keys[0] is not None and keys[1] is not None:   # no pixel read: the frames' keys
        out = []
        for t in range(T):
            h = clip.copy()
            for part in (poses[t].tobytes(), np.float64(shown[t]).tobytes(),
                         keys[0][t].encode(), keys[1][t].encode()):
                h.update(part)
            out.append(h.hexdigest())
        return _with_state_size(dims, g, out)
    SRGB, BR = FrameCache(srgb["frames"]), FrameCache(regions["bracelet"])
    out = []
    for t in range(T):
        h = clip.copy()
        h.update(poses[t].tobytes())
        h.update(np.float64(shown[t]).tobytes())
        box = fit_box(g, viewmat=poses[t], K=K, width=W, height=H, scale=scale) \
            if shown[t] > 0 else None
        h.update(repr(box).encode())
        if box is not None:
            x0, y0, x1, y1 = box
            h.update(np.ascontiguousarray(SRGB[t][y0:y1, x0:x1]).tobytes())
            h.update(np.ascontiguousarray(BR[t][y0:y1, x0:x1]).tobytes())
        out.append(h.hexdigest())
    return _with_state_size(dims, g, out)


def _with_state_size(dims, g, digests) -> dict:
    from stages.temporal._smooth import SHFit

    dims["S"] = SHFit.state_size(g.sh.shape)
    return {"dims": dims, "attrs": {"_fit_digests": digests}}


@stage("smooth-bracelet", impl="sh-window", config=ShWindowCfg, outputs=SH_WINDOW,
       kind="streaming",
       inputs={"splat": "splat", "pose": "pose", "place": "place", "camera": "camera",
               "srgb": "srgb", "regions": "regions"},
       prepare=_fit_inputs, spread=lambda c: ("causal", c.window // 2),
       settle={"rgb": RGB_SETTLE}, default=True, version=3)
def smooth_sh_window(splat, pose, place, camera, srgb, regions, *, cfg: ShWindowCfg,
                     chunk: int = 8, progress, attrs=None, previous=None):
    """Per frame, the bracelet's SH colours fitted (Adam) to the refined frames of a window;
    each frame re-rendered as soon as its fit is done and written chunk by chunk. Where what
    the fit reads is the same in every frame as for `previous` (the engine's: this stage's
    newest artifact of the same identity), its chunks are taken instead (a change away from
    the bracelet does not refit the clip)."""
    import numpy as np

    from stages.common.frames import FrameCache, one_torch_thread
    from stages.splat.gaussians import from_view, sh_basis
    from stages.splat.raster.weights import composite, weights
    from stages.temporal._smooth import SHFit

    T, H, W, _ = camera["frames"].shape
    half = cfg.window // 2
    n_state = SHFit.state_size(np.shape(splat["sh"]))
    every = checkpoint_every(T, H, W, n_state, chunk)
    # chunk starts the fit can resume at (a checkpoint at the frame before) or stop before
    marks = [0] + [c * chunk for c in range(1, -(-T // chunk)) if every and c % every == 0]
    digests = (attrs or {}).get("_fit_digests")
    before = (previous.attrs.get("_fit_digests") if previous is not None and
              "state" in previous else None)
    if digests is None or before is None or len(before) != T:
        before = None
    start = 0
    if before is not None:
        diff = [t for t in range(T) if digests[t] != before[t]]
        if not diff:
            yield from _taken(previous, 0, T, T, chunk)
            return
        # frame t's fit reads frames t-half..t+half: the first one that reads a change, from
        # the checkpoint before it
        start = max(m for m in marks if m <= max(0, diff[0] - half))
        yield from _taken(previous, 0, start, T, chunk)
    g = from_view(splat)
    SRGB, BR = FrameCache(srgb["frames"]), FrameCache(regions["bracelet"])
    K = np.asarray(camera["K"][:], np.float64)
    scale = float(place.attrs.get("scale", 1.0))
    poses = pose["poses"][:]
    shown = np.asarray(pose["shown"][:]) if "shown" in pose else np.ones(T)

    def build(t):
        if not shown[t] > 0:                    # hidden by the pose stage: nothing to fit
            return None
        wt = weights(g, viewmat=poses[t], K=K, width=W, height=H, scale=scale)
        if wt is None:
            return None
        x0, y0, x1, y1 = wt.box
        target = np.asarray(SRGB[t][y0:y1, x0:x1], np.float32) / 255.0
        mask = np.asarray(BR[t][y0:y1, x0:x1], np.float32)
        return wt, sh_basis(wt.dirs, g.degree), target, mask

    frames = _Frames(T, build, keep=cfg.window)
    fit = SHFit(g.sh, frames, cfg.window, steps=cfg.steps, lr_dc=cfg.lr_dc,
                lr_rest=cfg.lr_rest, sigma=cfg.sigma, warmup=cfg.warmup, start=start,
                state=np.asarray(previous["state"][start - 1]) if start else None)
    tick = progress(T, "SH")
    tick(start)
    buf = np.zeros((min(chunk, T), H, W, 3), np.float16)
    t0 = start
    with one_torch_thread():     # small tensors: one thread is faster, the same bytes
        for t in range(start, T):
            sh = fit.fit(t)
            tick(1)
            fr = frames[t]
            if fr is not None and sh is not None:
                wt, basis = fr[0], fr[1]            # the weights and basis the fit used
                col = np.maximum(np.einsum("nk,nkc->nc", basis, sh.astype(np.float64)) + 0.5,
                                 0.0)
                x0, y0, x1, y1 = wt.box
                prem = composite(wt, col)
                alpha = composite(wt, np.ones((len(col), 1)))
                buf[t - t0, y0:y1, x0:x1] = (np.clip(prem / np.maximum(alpha, 1e-6), 0, 1)
                                             * (alpha > 1e-4))
            if t + 1 - t0 == len(buf) or t + 1 == T:
                state = np.zeros((t + 1 - t0, n_state), np.float32)
                if t + 1 in marks:
                    state[-1] = fit.state()
                yield t0, t + 1, {"rgb": buf[:t + 1 - t0].copy(), "state": state}
                buf[:] = 0
                t0 = t + 1
                if before is not None and t0 in marks and \
                        digests[max(0, t0 - half):] == before[max(0, t0 - half):] and \
                        _close(state[-1], np.asarray(previous["state"][t]), g.sh.shape):
                    # the frames ahead read what they read before, from a state back within
                    # RESUME_TOL of the one they started from: the previous run's chunks
                    yield from _taken(previous, t0, T, T, chunk)
                    return


def _taken(previous, a: int, b: int, T: int, chunk: int):
    """The chunks starting at frames a, a + chunk, ... before b, taken from `previous`."""
    from dag import unchanged

    for t0 in range(a, b, chunk):
        yield t0, min(T, t0 + chunk), {k: unchanged(previous, k) for k in SH_WINDOW}


def checkpoint_every(T: int, H: int, W: int, n_state: int, chunk: int) -> int:
    """Chunks between the fit's checkpoints (0: none): every chunk when they fit in
    CHECKPOINT_SHARE of the clip's raw frames, sparser when they do not (a degree-3 splat of
    20 000 Gaussians has an 11.5 MB state: the demo's 96 frames take none)."""
    n_chunks = -(-T // chunk)
    fit = int(CHECKPOINT_SHARE * T * H * W * 3 // (4 * n_state))
    if fit < 1 or n_chunks < 2:
        return 0
    return max(1, -(-(n_chunks - 1) // fit))


def _close(a, b, shape) -> bool:
    """Two fit states that go on to the same video within its precision: the same step count
    and warm-up, coefficients whose difference moves no colour by more than the settle of
    `rgb` (half an 8-bit level; a colour is 0.5 + sum_k Y_k sh_k, and |Y_k| is bounded), and
    Adam's moments within RESUME_TOL of each other (relative to their largest magnitude)."""
    import numpy as np

    n = int(np.prod(shape))
    if a.shape != b.shape or not np.array_equal(a[-2:], b[-2:]):
        return False
    if float(np.max(np.abs(a[:n] - b[:n]), initial=0.0)) * _basis_bound(int(shape[1])) > \
            RGB_SETTLE:
        return False
    for part in (1, 2):
        x, y = a[part * n:(part + 1) * n], b[part * n:(part + 1) * n]
        scale = float(np.max(np.abs(y), initial=0.0))
        if float(np.max(np.abs(x - y), initial=0.0)) > RESUME_TOL * scale:
            return False
    return True


def _basis_bound(K: int) -> float:
    """sum_k max over directions |Y_k| of the real SH basis with K functions (sampled on
    4 000 directions, plus 5 % for the samples' gaps)."""
    import numpy as np

    from stages.splat.gaussians import sh_basis

    i = np.arange(4000) + 0.5
    z = 1.0 - 2.0 * i / 4000
    r, phi = np.sqrt(1.0 - z * z), np.pi * (1.0 + 5 ** 0.5) * i
    dirs = np.stack([r * np.cos(phi), r * np.sin(phi), z], 1)
    degree = int(round(K ** 0.5)) - 1
    return 1.05 * float(np.abs(sh_basis(dirs, degree)).max(axis=0).sum())


class NoSmoothCfg(StageConfig):
    pass


@stage("smooth-bracelet", impl="none", config=NoSmoothCfg, outputs=REBRACELET, kind="per_frame",
       window=0,
       inputs={"srgb": "srgb", "camera": "camera"},
       dims_from="camera", version=1)
def smooth_none(srgb, camera, *, cfg: NoSmoothCfg, t: slice) -> dict:
    """No SH smoothing: the refined frames themselves."""
    import numpy as np

    return {"rgb": (np.asarray(srgb["frames"][t], np.float32) / 255.0).astype(np.float16)}
