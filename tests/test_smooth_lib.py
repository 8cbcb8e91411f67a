"""Temporal smoothing maths: render weights, SH window optimisation, flow interpolation."""

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from stages.splat._bracelets import procedural_bracelet
from stages.splat.gaussians import eval_sh_rgb, sh_basis
from stages.splat.raster import render
from stages.splat.raster.weights import composite, weights
from stages.temporal._smooth import (
    SHFit,
    interpolate_ratio,
    keyframes,
    optimise_sh,
    window_weights,
)

K = np.array([[554.3, 0, 319.5], [0, 554.3, 239.5], [0, 0, 1.0]])


def _pose(deg):
    P = np.eye(4)
    P[:3, :3] = Rotation.from_euler("xy", [60 + deg, 20], degrees=True).as_matrix()
    P[:3, 3] = [0.0, 0.0, 0.45]
    return P


@pytest.fixture(scope="module")
def bangle():
    return procedural_bracelet("gold_bangle", n=4000)


def test_weights_reproduce_the_renderer_exactly(bangle):
    P = _pose(0)
    fr = render(bangle, viewmat=P, K=K, width=320, height=240)
    wt = weights(bangle, viewmat=P, K=K, width=320, height=240)
    assert wt.box == fr.box
    C = composite(wt, eval_sh_rgb(bangle, wt.dirs))
    assert np.abs(C - fr.color).max() < 1e-6           # float64 sums either way
    assert np.abs(composite(wt, np.ones((bangle.n, 3)))[..., 0] - fr.alpha).max() < 1e-6


@pytest.mark.parametrize("W", [1, 5, 9])
def test_window_weights_are_a_normalised_gaussian(W):
    g = window_weights(W)
    assert len(g) == W and g.sum() == pytest.approx(1.0)
    assert np.allclose(g, g[::-1]) and np.argmax(g) == W // 2
    if W > 1:
        o = np.arange(W) - W // 2
        s = W / 4
        assert np.allclose(g / g[W // 2], np.exp(-0.5 * (o / s) ** 2))
    with pytest.raises(ValueError, match="odd"):
        window_weights(4)


def test_sh_optimisation_converges_to_a_target_colour_and_touches_only_colour(bangle):
    target_rgb = np.array([0.2, 0.5, 0.8], np.float32)
    frames = []
    geometry = {k: getattr(bangle, k).copy() for k in ("means", "log_scales", "quats",
                                                          "opacity_logit")}
    for t in range(5):
        wt = weights(bangle, viewmat=_pose(2 * t), K=K, width=320, height=240)
        h, w = wt.shape
        frames.append((wt, sh_basis(wt.dirs, bangle.degree), np.broadcast_to(target_rgb,
                       (h, w, 3)).copy(), np.ones((h, w), np.float32)))

    def err(sh, t):
        wt, basis, target, _ = frames[t]
        col = np.maximum(np.einsum("nk,nkc->nc", basis, sh) + 0.5, 0)
        prem = composite(wt, col)
        a = composite(wt, np.ones_like(col))[..., 0]
        m = a >= 0.5
        return np.abs(prem[m] / a[m, None] - target_rgb).mean()

    before = err(bangle.sh, 2)
    out = optimise_sh(bangle.sh, frames, window=3, steps=60, lr_dc=5e-2)
    after = err(out[2], 2)
    assert after < 0.2 * before
    assert all(o.shape == bangle.sh.shape for o in out)
    for k, v in geometry.items():
        assert np.array_equal(getattr(bangle, k), v)    # geometry is never touched
    rest_change = np.abs(out[-1][:, 1:] - bangle.sh[:, 1:]).max()
    dc_change = np.abs(out[-1][:, 0] - bangle.sh[:, 0]).max()
    assert rest_change < dc_change                       # lr 1e-4 vs the DC's
    # warmup: the extra steps on the first frame's window start it from the target's look
    cold = optimise_sh(bangle.sh, frames, window=3, steps=2, lr_dc=5e-2)
    warm = optimise_sh(bangle.sh, frames, window=3, steps=2, lr_dc=5e-2, warmup=60)
    assert err(warm[0], 0) < 0.5 * err(cold[0], 0)
    assert err(warm[4], 4) < err(cold[4], 4)


def test_the_fit_resumed_from_its_state_gives_the_uninterrupted_fit(bangle):
    """A rerun resumes the warm-started fit from a chunk's checkpoint (smooth-bracelet's
    `state`): from there it must compute what the fit that never stopped computed, for a
    degree-3 splat (two parameter groups) and the warm-up still pending at the checkpoint."""
    rng = np.random.default_rng(1)
    frames = []
    for t in range(6):
        wt = weights(bangle, viewmat=_pose(2 * t), K=K, width=320, height=240)
        h, w = wt.shape
        frames.append(None if t == 0 else (wt, sh_basis(wt.dirs, bangle.degree),
                                           rng.uniform(0, 1, (h, w, 3)).astype(np.float32),
                                           np.ones((h, w), np.float32)))
    assert bangle.degree > 0
    kw = dict(steps=3, lr_dc=5e-2, lr_rest=1e-3, warmup=4)
    whole = SHFit(bangle.sh, frames, 3, **kw)
    ref, states = [], []
    for t in range(6):
        ref.append(whole.fit(t))
        states.append(whole.state())
    assert ref[0] is None and states[0][-1] == 4      # the warm-up still to come
    assert states[0].shape == (SHFit.state_size(bangle.sh.shape),)
    for cut in (1, 2, 4):         # before the warm-up, just after it, later
        again = SHFit(bangle.sh, frames, 3, start=cut, state=states[cut - 1], **kw)
        for t in range(cut, 6):
            sh = again.fit(t)
            assert (sh is None) == (ref[t] is None)
            if sh is not None:       # the same float32 operations on the same values
                assert np.abs(sh - ref[t]).max() <= 1e-7
    with pytest.raises(ValueError, match="next"):
        again.fit(2)
    with pytest.raises(ValueError, match="does not fit"):
        SHFit(bangle.sh, frames, 3, start=2, state=states[0][:-3], **kw)


def test_flow_interpolation_is_exact_at_keyframes_and_follows_a_translation():
    rng = np.random.default_rng(0)
    base = cv2.GaussianBlur(rng.uniform(0, 255, (200, 260)).astype(np.float32), (0, 0), 2.0)
    shift = 1.5                                          # px per frame, to the right
    T = 9
    grays, ratios = [], []
    for t in range(T):
        M = np.float32([[1, 0, shift * t], [0, 1, 0]])
        grays.append(np.clip(cv2.warpAffine(base, M, (260, 200), borderMode=cv2.BORDER_REFLECT),
                             0, 255).astype(np.uint8))
        r = np.ones((200, 260, 3), np.float32)
        x0 = int(round(100 + shift * t))
        r[80:120, x0:x0 + 30] = 0.5                       # a shadow moving with the content
        ratios.append(r)
    ks = keyframes(T, 8)
    assert ks == [0, 8]
    got0 = interpolate_ratio(0, ks, lambda k: ratios[k], lambda k: grays[k])
    assert np.array_equal(got0, ratios[0])
    mid = interpolate_ratio(4, ks, lambda k: ratios[k], lambda k: grays[k])
    inner = (slice(85, 115), slice(int(100 + 4 * shift) + 4, int(100 + 4 * shift) + 26))
    assert np.abs(mid[inner] - 0.5).max() < 0.05         # the shadow is where it moved to
    assert np.abs(mid[40:60, 30:80] - 1.0).max() < 1e-3  # and nowhere else


def _optimise_sh_reference(sh0, frames, window, steps, lr_dc, lr_rest):
    """The SH window optimisation written plainly: dense torch renders of every window frame
    from the weights, autograd, torch Adam."""
    import torch

    g = window_weights(window)
    half = window // 2
    dc = torch.tensor(sh0[:, :1], requires_grad=True)
    rest = torch.tensor(sh0[:, 1:], requires_grad=True)
    opt = torch.optim.Adam([{"params": [dc], "lr": lr_dc}, {"params": [rest], "lr": lr_rest}])
    out = []
    for t in range(len(frames)):
        win = [(g[o + half], frames[t + o]) for o in range(-half, half + 1)
               if 0 <= t + o < len(frames)]
        norm = sum(w for w, _ in win)
        for _ in range(steps):
            opt.zero_grad()
            sh = torch.cat([dc, rest], 1)
            loss = 0.0
            for wk, (wt, basis, target, mask) in win:
                h, w = wt.shape
                col = (torch.einsum("nk,nkc->nc", torch.tensor(basis, dtype=torch.float32), sh)
                       + 0.5).clamp_min(0)
                pix, gid = torch.tensor(wt.pix), torch.tensor(wt.gid)
                wv = torch.tensor(wt.w)
                prem = torch.zeros(h * w, 3).index_add(0, pix, wv[:, None] * col[gid])
                a = torch.zeros(h * w).index_add(0, pix, wv)
                m = torch.tensor(mask.reshape(-1)) * (a >= 0.5)
                pred = prem / a.clamp_min(1e-6)[:, None]
                e = ((pred - torch.tensor(target.reshape(-1, 3))) ** 2).sum(1)
                loss = loss + (wk / norm) * (e * m).sum() / m.sum()
            loss.backward()
            opt.step()
        out.append(torch.cat([dc, rest], 1).detach().numpy().copy())
    return out


def test_sh_optimisation_matches_a_plain_autograd_reference(bangle):
    rng = np.random.default_rng(1)
    frames = []
    for t in range(4):
        wt = weights(bangle, viewmat=_pose(3 * t), K=K, width=320, height=240)
        h, w = wt.shape
        target = rng.uniform(0.2, 0.9, (h, w, 3)).astype(np.float32)
        mask = (rng.uniform(size=(h, w)) > 0.3).astype(np.float32)
        frames.append((wt, sh_basis(wt.dirs, bangle.degree), target, mask))
    sh0 = bangle.sh.astype(np.float32)
    fast = optimise_sh(sh0, frames, window=3, steps=4, lr_dc=1e-2, lr_rest=1e-3)
    ref = _optimise_sh_reference(sh0, frames, 3, 4, 1e-2, 1e-3)
    for a, b in zip(fast, ref):
        assert np.abs(a - b).max() < 1e-5                # float32 Adam on float64 gradients
    assert np.abs(fast[-1] - sh0).max() > 1e-2            # and it did move


def test_warping_error_is_zero_for_content_moving_with_the_flow_and_sees_flicker():
    from stages.evaluate._scores import warping_error, warping_errors

    rng = np.random.default_rng(2)
    base = cv2.GaussianBlur(rng.uniform(0, 255, (120, 160, 3)).astype(np.float32), (0, 0), 3)
    src = np.stack([np.clip(cv2.warpAffine(base, np.float32([[1, 0, 1.0 * t], [0, 1, 0.5 * t]]),
                                           (160, 120), borderMode=cv2.BORDER_REFLECT), 0, 255)
                    for t in range(6)]).astype(np.uint8)
    gain = 1 + 0.1 * rng.standard_normal(6)[:, None, None, None]
    flicker = np.clip(src * gain, 0, 255).astype(np.uint8)
    region = np.zeros(src.shape[:3], bool)
    region[:, 40:80, 50:110] = True
    e = warping_errors({"same": src, "flicker": flicker}, src, region)
    assert np.nanmean(e["same"]) < 2e-4                   # resampling error only
    assert np.nanmean(e["flicker"]) > 20 * np.nanmean(e["same"])
    # the region's box gives the same score as the whole frame, up to the flow's edge effects
    full = warping_errors({"flicker": flicker}, src, region, margin=10_000)["flicker"]
    assert np.allclose(full, e["flicker"], rtol=0.1)
    assert np.array_equal(warping_error(flicker, src, region), e["flicker"])
