"""Temporal smoothing (paper Sec. 3.3, supplement Sec. C).

* `optimise_sh`: for each frame t, the bracelet's SH colour coefficients (geometry fixed) are
  optimised with Adam (lr 1e-2 for the DC band, 1e-4 for the others) to minimise the
  Gaussian-weighted photometric error over a window of W frames around t, comparing the render
  at pose P_k with the refined frame k inside the bracelet mask (the printed formula compares
  every render with frame t; the intended target is frame k), warm-started from frame t-1.
  Renders are linear in the colours once the geometry is fixed, so each window frame is
  rasterised once (stages/_splat_weights.py) and every Adam step is a sparse product.
* `interpolate_ratio`: keyframe interpolation of the shadow as a ratio to the source frame,
  warped with dense optical flow (OpenCV DIS) of the source video and blended by temporal
  distance. A ratio keeps the video's own texture and noise in every frame and only moves the
  darkening; interpolating RGB would ghost the moving skin texture.
"""

from __future__ import annotations

import numpy as np


def window_weights(W: int, sigma: float | None = None) -> np.ndarray:
    """f64[W] normalised Gaussian weights over offsets -(W//2)..W//2 (sigma default W/4)."""
    if W < 1 or W % 2 == 0:
        raise ValueError(f"smooth-bracelet: window must be an odd number >= 1, got {W}")
    s = sigma if sigma is not None else max(W / 4.0, 1e-6)
    o = np.arange(W) - W // 2
    g = np.exp(-0.5 * (o / s) ** 2)
    return g / g.sum()


class _Frame:
    """What one window frame needs: sparse weights, SH basis, target and mask (torch). Only
    the Gaussians that contribute to the frame (`used`) are evaluated."""

    def __init__(self, wts, basis, target, mask, torch):
        h, w = wts.shape
        self.n_pix = h * w
        used, local = np.unique(wts.gid, return_inverse=True)
        self.used = torch.as_tensor(used)
        self.pix = torch.as_tensor(wts.pix)
        self.gid = torch.as_tensor(local.reshape(-1))
        self.w = torch.as_tensor(wts.w, dtype=torch.float32)
        self.basis = torch.as_tensor(basis[used], dtype=torch.float32)    # [N_used,K]
        alpha = torch.zeros(self.n_pix).index_add_(0, self.pix, self.w)
        m = torch.as_tensor(mask.reshape(-1), dtype=torch.float32) * (alpha >= 0.5)
        keep = m > 0                                    # only masked pixels enter the loss
        self.sel = torch.nonzero(keep).squeeze(1)
        self.alpha = alpha.clamp_min(1e-6)[self.sel]
        self.mask = m[self.sel]
        self.target = torch.as_tensor(target.reshape(-1, 3), dtype=torch.float32)[self.sel]
        inside = keep[self.pix]                         # contributions to those pixels
        remap = torch.full((self.n_pix,), -1, dtype=torch.long)
        remap[self.sel] = torch.arange(len(self.sel))
        self.cpix = remap[self.pix[inside]]
        self.cgid = self.gid[inside]
        self.cw = self.w[inside]

    def render(self, sh, torch):
        """f32[n_masked,3] un-premultiplied colour of the masked pixels for SH sh [N,K,3]."""
        col = (torch.einsum("nk,nkc->nc", self.basis, sh[self.used]) + 0.5).clamp_min(0.0)
        out = torch.zeros(len(self.sel), 3).index_add_(0, self.cpix,
                                                         self.cw[:, None] * col[self.cgid])
        return out / self.alpha[:, None]


def optimise_sh(sh0: np.ndarray, frames: list, window: int = 5, *, steps: int = 10,
                lr_dc: float = 1e-2, lr_rest: float = 1e-4, sigma: float | None = None,
                progress=None) -> list:
    """Per-frame optimised SH coefficients, a list of f32[N,K,3] (None where nothing to fit).

    sh0: f32[N,K,3] the bracelet's coefficients; frames: per frame t a tuple
    (weights: _splat_weights.Weights or None, basis f[N,K] SH basis of the view directions,
    target f[h,w,3] refined frame over the weights' box in the render's colour space,
    mask f[h,w] bracelet mask over that box), or None when the bracelet is off-screen.
    """
    import torch

    g = window_weights(window, sigma)
    half = window // 2
    T = len(frames)
    cache: dict[int, _Frame] = {}

    def get(k):
        if k not in cache and frames[k] is not None and frames[k][0] is not None:
            wts, basis, target, mask = frames[k]
            cache[k] = _Frame(wts, basis, target, mask, torch)
        return cache.get(k)

    dc = torch.tensor(np.asarray(sh0[:, :1], np.float32), requires_grad=True)
    rest = torch.tensor(np.asarray(sh0[:, 1:], np.float32), requires_grad=True)
    params = [{"params": [dc], "lr": lr_dc}]
    if rest.shape[1]:
        params.append({"params": [rest], "lr": lr_rest})
    opt = torch.optim.Adam(params)
    out = []
    for t in range(T):
        for k in list(cache):
            if k < t - half:
                del cache[k]
        win = [(g[o + half], get(t + o)) for o in range(-half, half + 1) if 0 <= t + o < T]
        win = [(wk, f) for wk, f in win if f is not None and float(f.mask.sum()) > 0]
        if get(t) is None or not win:
            out.append(None)
        else:
            norm = sum(wk for wk, _ in win)
            for _ in range(steps):
                opt.zero_grad()
                sh = torch.cat([dc, rest], dim=1)
                loss = 0.0
                for wk, f in win:
                    err = ((f.render(sh, torch) - f.target) ** 2).sum(1)
                    loss = loss + (wk / norm) * (err * f.mask).sum() / f.mask.sum()
                loss.backward()
                opt.step()
            out.append(torch.cat([dc, rest], dim=1).detach().numpy().copy())
        if progress is not None:
            progress(1)
    return out


def flow(src_gray: np.ndarray, dst_gray: np.ndarray, dis=None) -> np.ndarray:
    """f32[H,W,2] DIS optical flow from src to dst: pixel x of src is at x + flow(x) in dst."""
    import cv2

    dis = dis or cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    return dis.calc(src_gray, dst_gray, None)


def warp(img: np.ndarray, fl: np.ndarray) -> np.ndarray:
    """img sampled at x + fl(x) (bilinear, border replicated): `img` of frame k seen in frame t
    when fl is the flow from t to k."""
    import cv2

    H, W = fl.shape[:2]
    xs, ys = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    return cv2.remap(img, xs + fl[..., 0], ys + fl[..., 1], cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE)


def keyframes(T: int, every: int) -> list[int]:
    """Uniform keyframes 0, every, 2 every, ... plus the last frame."""
    ks = list(range(0, T, max(1, every)))
    if ks[-1] != T - 1:
        ks.append(T - 1)
    return ks


def interpolate_ratio(t: int, ks: list[int], ratio_at, gray_at, dis=None) -> np.ndarray:
    """f32[H,W,C] the ratio at frame t from its nearest keyframes: each keyframe's ratio warped
    into frame t with the flow t -> k, blended by temporal distance (exactly the keyframe's own
    ratio at a keyframe)."""
    if t in ks:
        return ratio_at(t)
    i = int(np.searchsorted(ks, t))
    k0, k1 = ks[i - 1], ks[i]
    a = (t - k0) / (k1 - k0)
    g = gray_at(t)
    r0 = warp(ratio_at(k0), flow(g, gray_at(k0), dis))
    r1 = warp(ratio_at(k1), flow(g, gray_at(k1), dis))
    return ((1.0 - a) * r0 + a * r1).astype(np.float32)
