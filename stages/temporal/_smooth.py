"""Temporal smoothing (paper Sec. 3.3, supplement Sec. C).

* `optimise_sh`: for each frame t, the bracelet's SH colour coefficients (geometry fixed) are
  optimised with Adam (lr 1e-2 for the DC band, 1e-4 for the others) to minimise the
  Gaussian-weighted photometric error over a window of W frames around t, comparing the render
  at pose P_k with the refined frame k inside the bracelet mask (the printed formula compares
  every render with frame t; the intended target is frame k), warm-started from frame t-1.
  Renders are linear in the colours once the geometry is fixed, so each window frame is
  rasterised once (stages/splat/raster/weights.py) and every Adam step is a sparse product.
* `interpolate_ratio`: keyframe interpolation of the shadow as a ratio to the source frame,
  warped with dense optical flow (OpenCV DIS) of the source video and blended by temporal
  distance; where the flow fails its forward-backward and brightness checks
  (`flow_consistent`) the frame keeps its own ratio. A ratio keeps the video's own texture
  and noise in every frame and only moves the darkening; interpolating RGB would ghost the
  moving skin texture.
"""

from __future__ import annotations

import numpy as np

from stages.common.flow import flow, warp


def window_weights(W: int, sigma: float | None = None) -> np.ndarray:
    """f64[W] normalised Gaussian weights over offsets -(W//2)..W//2 (sigma default W/4)."""
    if W < 1 or W % 2 == 0:
        raise ValueError(f"smooth-bracelet: window must be an odd number >= 1, got {W}")
    s = sigma if sigma is not None else max(W / 4.0, 1e-6)
    o = np.arange(W) - W // 2
    g = np.exp(-0.5 * (o / s) ** 2)
    return g / g.sum()


class _Frame:
    """What one window frame needs: the render restricted to the pixels that enter the loss
    (bracelet mask, alpha >= 0.5) and the Gaussians that reach them, as a sparse matrix A
    (un-premultiplied colour = A @ colours), with its SH basis, target and mask (torch)."""

    def __init__(self, wts, basis, target, mask):
        import torch
        from scipy.sparse import csr_matrix

        h, w = wts.shape
        n_pix = h * w
        alpha = np.bincount(wts.pix, weights=wts.w, minlength=n_pix)
        m = mask.reshape(-1).astype(np.float64) * (alpha >= 0.5)
        sel = np.flatnonzero(m > 0)                     # only masked pixels enter the loss
        remap = np.full(n_pix, -1, np.int64)
        remap[sel] = np.arange(len(sel))
        inside = remap[wts.pix] >= 0
        used, gid = np.unique(wts.gid[inside], return_inverse=True)
        rows = remap[wts.pix[inside]]
        vals = (wts.w[inside] / alpha[wts.pix[inside]]).astype(np.float32)
        A = csr_matrix((vals, (rows, gid.reshape(-1))), shape=(len(sel), len(used)))

        def csr(a):
            import warnings

            with warnings.catch_warnings():         # "CSR support is in beta" and the like
                warnings.simplefilter("ignore", UserWarning)
                return torch.sparse_csr_tensor(torch.from_numpy(a.indptr.astype(np.int64)),
                                               torch.from_numpy(a.indices.astype(np.int64)),
                                               torch.from_numpy(a.data), size=a.shape,
                                               check_invariants=False)

        self.used = torch.from_numpy(used)
        self.A, self.AT = csr(A), csr(A.T.tocsr())
        self.basis = torch.as_tensor(np.asarray(basis[used], np.float32))    # [N_used,K]
        self.mask = torch.as_tensor(m[sel].astype(np.float32))
        self.msum = float(self.mask.sum())
        self.target = torch.as_tensor(target.reshape(-1, 3)[sel].astype(np.float32))

    def loss_grad(self, sh_used):
        """(masked mean squared error, d loss / d sh_used f32[N_used,K,3]) for the SH
        coefficients of the used Gaussians, sh_used f32[N_used,K,3] (torch)."""
        import torch

        lin = torch.bmm(self.basis[:, None, :], sh_used)[:, 0] + 0.5
        col = lin.clamp_min(0.0)
        r = self.A @ col - self.target
        loss = float((self.mask * (r * r).sum(1)).sum()) / self.msum
        g_col = (self.AT @ (self.mask[:, None] * r)) * (2.0 / self.msum) * (lin > 0)
        return loss, self.basis[:, :, None] * g_col[:, None, :]


def optimise_sh(sh0: np.ndarray, frames: list, window: int = 5, *, steps: int = 10,
                lr_dc: float = 1e-2, lr_rest: float = 1e-4, sigma: float | None = None,
                warmup: int = 0, progress=None) -> list:
    """Per-frame optimised SH coefficients, a list of f32[N,K,3] (None where nothing to fit).

    sh0: f32[N,K,3] the bracelet's coefficients; frames: per frame t a tuple
    (weights: _splat_weights.Weights or None, basis f[N,K] SH basis of the view directions,
    target f[h,w,3] refined frame over the weights' box in the render's colour space,
    mask f[h,w] bracelet mask over that box), or None when the bracelet is off-screen.

    The loss is quadratic in the (clamped) colours, so its gradient is two sparse products per
    window frame, written out; `_Adam` takes the steps (tests compare with autograd and
    torch.optim.Adam).
    warmup: extra steps on the first fitted frame's window, so that the warm start of the
    frames after it is the refined look and not the splat's stored colours (a scene-lit
    material can be far from them).
    """
    return [sh for _, sh in iter_optimise_sh(sh0, frames, window, steps=steps, lr_dc=lr_dc,
                                             lr_rest=lr_rest, sigma=sigma, warmup=warmup,
                                             progress=progress)]


def iter_optimise_sh(sh0: np.ndarray, frames, window: int = 5, *, steps: int = 10,
                     lr_dc: float = 1e-2, lr_rest: float = 1e-4, sigma: float | None = None,
                     warmup: int = 0, progress=None):
    """optimise_sh one frame at a time: yields (t, f32[N,K,3] or None) in frame order.
    `frames` only needs len() and [t] (a lazy sequence that builds a frame's weights when
    asked: only the window's frames are asked for, from t - W//2 to t + W//2)."""
    from stages.common.frames import one_torch_thread

    with one_torch_thread():     # small tensors: one thread is faster, the same bytes
        yield from _optimise_sh(sh0, frames, window, steps, lr_dc, lr_rest, sigma, warmup,
                                progress)


def _optimise_sh(sh0, frames, window, steps, lr_dc, lr_rest, sigma, warmup, progress):
    fit = SHFit(sh0, frames, window, steps=steps, lr_dc=lr_dc, lr_rest=lr_rest, sigma=sigma,
                warmup=warmup)
    for t in range(len(frames)):
        sh = fit.fit(t)
        if progress is not None:
            progress(1)
        yield t, sh


class SHFit:
    """The warm-started fit as a state machine: `fit(t)` for t = start, start + 1, ... takes
    frame t's Adam steps and returns its coefficients f32[N,K,3] (None: nothing to fit);
    `state()` is everything the next frame's fit depends on besides the frames (the
    coefficients, Adam's moments and step count, the pending warm-up) as one f32 vector, and
    `SHFit(..., start=t, state=v)` resumes from the `state()` taken after frame t - 1 with the
    same results, bit for bit, as the fit that never stopped (the state holds the float32
    tensors themselves; test_smooth_lib checks it)."""

    def __init__(self, sh0, frames, window, *, steps, lr_dc, lr_rest, sigma=None, warmup=0,
                 start: int = 0, state=None):
        import torch

        self.g, self.half, self.frames = window_weights(window, sigma), window // 2, frames
        self.steps, self.warmup, self.t = steps, warmup, start
        self.cache: dict[int, _Frame] = {}
        self.shape = tuple(np.shape(sh0))
        self.dc = torch.tensor(np.asarray(sh0[:, :1], np.float32))
        self.rest = torch.tensor(np.asarray(sh0[:, 1:], np.float32))
        params = [{"params": [self.dc], "lr": lr_dc}]
        if self.rest.shape[1]:
            params.append({"params": [self.rest], "lr": lr_rest})
        self.opt = _Adam(params)
        self.dc.grad, self.rest.grad = torch.zeros_like(self.dc), torch.zeros_like(self.rest)
        if state is not None:
            self._load(np.asarray(state, np.float32))

    def _tensors(self) -> list:
        return [self.dc, self.rest, *self.opt.m, *self.opt.v]

    @staticmethod
    def state_size(shape) -> int:
        """Length of state() for coefficients of shape (N, K, 3)."""
        n, k, c = (int(d) for d in shape)
        return 3 * n * k * c + 2          # values, Adam's two moments; step count, warm-up

    def state(self) -> np.ndarray:
        vals = [x.reshape(-1).numpy() for x in self._tensors()]
        return np.concatenate(vals + [np.array([self.opt.n, self.warmup], np.float32)])

    def _load(self, v: np.ndarray) -> None:
        import torch

        if v.shape != (self.state_size(self.shape),):
            raise ValueError(f"smooth-bracelet: a checkpoint of {v.shape} values does not fit "
                             f"coefficients of {self.shape}")
        o = 0
        for x in self._tensors():
            x.copy_(torch.from_numpy(v[o:o + x.numel()].reshape(x.shape)))
            o += x.numel()
        self.opt.n, self.warmup = int(v[o]), int(v[o + 1])

    def _get(self, k):
        if k not in self.cache and self.frames[k] is not None and self.frames[k][0] is not None:
            self.cache[k] = _Frame(*self.frames[k])
        return self.cache.get(k)

    def fit(self, t: int):
        if t != self.t:
            raise ValueError(f"SHFit: frame {t} asked, {self.t} is next")
        self.t += 1
        half, T = self.half, len(self.frames)
        for k in list(self.cache):
            if k < t - half:
                del self.cache[k]
        win = [(self.g[o + half], self._get(t + o)) for o in range(-half, half + 1)
               if 0 <= t + o < T]
        win = [(wk, f) for wk, f in win if f is not None and f.msum > 0]
        if self._get(t) is None or not win:
            return None
        import torch

        dc, rest = self.dc, self.rest
        norm = sum(wk for wk, _ in win)
        n_steps, self.warmup = self.steps + self.warmup, 0
        for _ in range(n_steps):
            dc.grad.zero_()
            rest.grad.zero_()
            for wk, f in win:
                _, gf = f.loss_grad(torch.cat([dc.index_select(0, f.used),
                                               rest.index_select(0, f.used)], 1))
                gf *= wk / norm
                dc.grad.index_add_(0, f.used, gf[:, :1])
                rest.grad.index_add_(0, f.used, gf[:, 1:])
            self.opt.step()
        return torch.cat([dc, rest], dim=1).numpy().copy()


class _Adam:
    """Adam (Kingma & Ba; torch.optim.Adam's defaults: betas 0.9 / 0.999, eps 1e-8, bias
    correction, no weight decay) over torch parameter groups [{"params": [p], "lr": lr}],
    stepping each parameter in place from its .grad.

    Not torch.optim.Adam: the first torch.optim optimizer a process builds imports
    torch._dynamo (~2 s on this machine, 4 % of the whole demo run), which nothing else in
    the pipeline needs. tests/test_smooth_lib.py compares the optimisation with autograd
    and torch.optim.Adam."""

    def __init__(self, groups, betas=(0.9, 0.999), eps=1e-8):
        import torch

        self.groups = [(p, float(g["lr"])) for g in groups for p in g["params"]]
        self.b1, self.b2, self.eps, self.n = betas[0], betas[1], eps, 0
        self.m = [torch.zeros_like(p) for p, _ in self.groups]
        self.v = [torch.zeros_like(p) for p, _ in self.groups]

    def step(self) -> None:
        import math

        self.n += 1
        c1, c2 = 1.0 - self.b1 ** self.n, math.sqrt(1.0 - self.b2 ** self.n)
        for (p, lr), m, v in zip(self.groups, self.m, self.v):
            g = p.grad
            m.mul_(self.b1).add_(g, alpha=1.0 - self.b1)
            v.mul_(self.b2).addcmul_(g, g, value=1.0 - self.b2)
            p.addcdiv_(m, v.sqrt().div_(c2).add_(self.eps), value=-lr / c1)


def keyframes(T: int, every: int) -> list[int]:
    """Uniform keyframes 0, every, 2 every, ... plus the last frame."""
    ks = list(range(0, T, max(1, every)))
    if ks[-1] != T - 1:
        ks.append(T - 1)
    return ks


def flow_consistent(fw: np.ndarray, bw: np.ndarray, g_src=None, g_dst=None, *,
                    tol_px: float = 1.0, tol_rel: float = 0.05,
                    tol_gray: float = 12.0) -> np.ndarray:
    """bool[H,W] where a flow can be trusted. fw the flow t -> k, bw the flow k -> t: pixel x
    passes where going to x + fw(x) and back lands within tol_px + tol_rel |fw(x)| px of x
    (occlusion boundaries fail it), and, given the two grey frames (u8 or f32 0..255), where
    frame k at x + fw(x) matches frame t at x within tol_gray levels (mean over 5 x 5 px; a
    dense flow smooths over content that is simply not there: a cut, something passing in
    front)."""
    back = warp(np.ascontiguousarray(bw, np.float32), fw)
    err = np.linalg.norm(fw + back, axis=2)
    ok = err <= tol_px + tol_rel * np.linalg.norm(fw, axis=2)
    if g_src is not None and g_dst is not None:
        import cv2

        seen = warp(np.asarray(g_dst, np.float32), fw)
        d = cv2.blur(np.abs(seen - np.asarray(g_src, np.float32)), (5, 5))  # not pixel luck
        ok &= d <= tol_gray
    return ok


def interpolate_ratio(t: int, ks: list[int], ratio_at, gray_at, dis=None, *, own=None,
                      tol_px: float = 1.0) -> np.ndarray:
    """f32[H,W,C] the ratio at frame t from its nearest keyframes: each keyframe's ratio warped
    into frame t with the flow t -> k, blended by temporal distance (exactly the keyframe's own
    ratio at a keyframe). With `own` (f[H,W,C], frame t's own ratio), a keyframe's ratio is
    only carried where the flow passes the forward-backward and brightness checks
    (flow_consistent); the other pixels take `own` instead, so a failed flow never moves a
    shadow onto them."""
    if t in ks:
        return ratio_at(t)
    i = int(np.searchsorted(ks, t))
    k0, k1 = ks[i - 1], ks[i]
    a = (t - k0) / (k1 - k0)
    g = gray_at(t)
    out = 0.0
    for k, w in ((k0, 1.0 - a), (k1, a)):
        gk = gray_at(k)
        fw = flow(g, gk, dis)
        r = warp(ratio_at(k), fw)
        if own is not None:
            ok = flow_consistent(fw, flow(gk, g, dis), g, gk, tol_px=tol_px)
            r = np.where(ok.reshape(ok.shape + (1,) * (r.ndim - 2)), r, own)
        out = out + w * r
    return np.asarray(out, np.float32)
