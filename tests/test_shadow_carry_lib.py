"""Shadow smoothing that can only help (smooth-shadow), the ghost-pixel guard and the
contact-shadow measure of the metrics stage, and the contact shadow's calibration."""

import cv2
import numpy as np

from stages.enhance.shadow import REACH, contact_occlusion, contact_strength, wall_falloff
from stages.evaluate._scores import ghost_pixels, ring_darkening
from stages.temporal._smooth import flow_consistent, interpolate_ratio, keyframes
from stages.temporal.smooth_shadow import FlowCfg, carried_frame, shadow_ratio

rng = np.random.default_rng(3)


def _texture(h=160, w=200):
    t = cv2.GaussianBlur(rng.uniform(0, 255, (h, w)).astype(np.float32), (0, 0), 2.0)
    return np.clip(128 + 45 * (t - t.mean()) / t.std(), 0, 255)      # skin-pore contrast


def _shifted(img, dx):
    M = np.float32([[1, 0, dx], [0, 1, 0]])
    return np.clip(cv2.warpAffine(img, M, img.shape[::-1], borderMode=cv2.BORDER_REFLECT),
                   0, 255).astype(np.uint8)


def test_forward_backward_check_passes_a_true_motion_and_fails_where_content_vanishes():
    base = _texture()
    a, b = _shifted(base, 0.0), _shifted(base, 2.0)
    other = _texture()
    b[50:100, 60:120] = np.clip(other[50:100, 60:120], 0, 255).astype(np.uint8)  # new content
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    fw, bw = dis.calc(a, b, None), dis.calc(b, a, None)
    ok = flow_consistent(fw, bw, a, b)
    assert ok[10:40, 20:180].mean() > 0.95        # textured, moving: consistent
    assert ok[60:90, 70:110].mean() < 0.5         # the region that changed: mostly not
    # a reference written plainly: follow x -> x + fw(x) and back by nearest sampling
    ys, xs = np.mgrid[10:40, 20:180]
    x1 = np.clip(np.rint(xs + fw[ys, xs, 0]).astype(int), 0, 199)
    y1 = np.clip(np.rint(ys + fw[ys, xs, 1]).astype(int), 0, 159)
    err = np.hypot(fw[ys, xs, 0] + bw[y1, x1, 0], fw[ys, xs, 1] + bw[y1, x1, 1])
    assert np.mean((err <= 1.5) == flow_consistent(fw, bw)[10:40, 20:180]) > 0.9


def test_a_keyframe_shadow_is_not_carried_where_the_flow_fails():
    base = _texture()
    T = 9
    grays = [_shifted(base, 1.5 * t) for t in range(T)]
    grays[4][30:130, 40:160] = np.clip(_texture()[30:130, 40:160], 0, 255).astype(np.uint8)
    # frame 4: other content in the middle (a cut, something passing in front)
    ratios = []
    for t in range(T):
        r = np.ones((160, 200, 3), np.float32)
        x0 = int(round(80 + 1.5 * t))
        r[60:100, x0:x0 + 30] = 0.5
        ratios.append(r)
    own = np.ones((160, 200, 3), np.float32)      # frame 4's own shadow: none
    ks = keyframes(T, 8)
    got = interpolate_ratio(4, ks, lambda k: ratios[k], lambda k: grays[k], own=own)
    assert np.abs(got[70:90, 95:105] - 1.0).max() < 1e-6    # no blob moved onto frame 4
    free = interpolate_ratio(4, ks, lambda k: ratios[k], lambda k: grays[k])
    assert (free[60:100, 80:120] < 0.9).any()   # without the check the flow drags one in


def test_shadow_ratio_only_darkens_and_spares_bracelet_and_background():
    src = np.full((40, 50, 3), 150, np.uint8)
    enh = src.copy()
    enh[:, :10] = 200                              # brighter: never a shadow
    enh[:, 20:30] = 100                            # darker: a shadow
    bg = np.zeros((40, 50), bool)
    bg[:, 45:] = True
    enh[:, 45:] = 90
    m = np.zeros((40, 50), np.float32)
    m[:, 32:36] = 1.0
    enh[:, 32:36] = 10
    r = shadow_ratio(enh, src, bg, m, 1e-3, 2)
    assert r.max() <= 1.0
    assert np.all(r[:, :10] == 1.0) and np.all(r[:, 45:] == 1.0) and np.all(r[:, 30:38] == 1.0)
    assert np.all(r[:, 20:30] < 0.7)


def test_carried_frame_never_puts_a_shadow_outside_the_frames_own_support():
    cfg = FlowCfg()
    src = np.full((40, 60, 3), 180, np.uint8)
    enh = src.copy()
    enh[10:20, 10:20] = 140                       # the frame's own shadow
    bg = np.zeros((40, 60), bool)
    m = np.zeros((40, 60), np.float32)
    own = shadow_ratio(enh, src, bg, m, cfg.eps, cfg.bracelet_grow)
    carried = own.copy()
    carried[10:20, 10:20] = np.minimum(own[10:20, 10:20] + 0.05, 1.0)   # a slightly moved one
    carried[25:35, 40:55] = 0.2                   # a blob a wrong flow brought in
    out = carried_frame(src, enh, bg, m, carried, own, cfg)
    assert np.array_equal(out[25:35, 40:55], enh[25:35, 40:55])       # no ghost
    d = np.abs(out.astype(int) - enh.astype(int))
    assert d.max() <= 40 and (d[10:20, 10:20] > 0).any()             # the shadow moved a bit
    assert ghost_pixels(out[None], enh[None], m[None])[0] == 0


def test_ghost_pixels_match_a_plain_count():
    final = rng.integers(0, 256, (3, 30, 40, 3)).astype(np.uint8)
    refined = final.copy()
    refined[0, 5:8, 5:9] = np.clip(final[0, 5:8, 5:9].astype(int) + 60, 0, 255)
    refined[1, 20, 30, 2] = (int(final[1, 20, 30, 2]) + 128) % 256
    m = np.zeros((3, 30, 40), np.float32)
    m[1, 18:23, 28:33] = 1.0                      # frame 1's change is on the bracelet
    got = ghost_pixels(final, refined, m, grow=0)
    want = [int(((np.abs(final[t].astype(int) - refined[t].astype(int)).max(2) > 40)
                 & ~(m[t] > 0.01)).sum()) for t in range(3)]
    assert got.tolist() == want and want[0] > 0 and want[1] == 0


def test_ring_darkening_reads_a_darkened_ring_on_the_arm_only():
    H, W = 80, 100
    prev = np.full((1, H, W, 3), 160, np.uint8)
    m = np.zeros((1, H, W), np.float32)
    m[0, 30:50, 45:55] = 1.0
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (7, 7))
    near = cv2.dilate((m[0] > 0).astype(np.uint8), k) > 0
    enh = prev.copy()
    enh[0][near & ~(m[0] > 0)] = 150               # a contact shadow 3 px wide
    med, dark = ring_darkening(enh, prev, m, ring_px=3)
    lin = (150 / 255) ** 2.2 / (160 / 255) ** 2.2
    ring = (cv2.dilate((m[0] > 0.5).astype(np.uint8), k) > 0) & ~(
        cv2.dilate((m[0] > 0.01).astype(np.uint8),
                   cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))) > 0)
    assert abs(med[0] - lin) < 0.01 and dark[0] == ring.sum()    # 0.868 <= 0.9: all darkened
    arm = np.zeros((1, H, W), bool)
    arm[0, :, :50] = True                          # the arm: left of the band's middle
    enh2 = enh.copy()
    enh2[0][near & ~(m[0] > 0) & ~arm[0]] = 160    # no shadow on the floor side
    med2, _ = ring_darkening(enh2, prev, m, arm=arm, ring_px=3)
    assert abs(med2[0] - lin) < 0.01
    none, _ = ring_darkening(enh, prev, np.zeros_like(m))
    assert np.isnan(none[0])
    per_frame, dark_pf = ring_darkening(enh, prev, m, ring_px=np.array([3.0]))
    assert per_frame[0] == med[0] and dark_pf[0] == dark[0]       # a width per frame
    wide, _ = ring_darkening(enh, prev, m, ring_px=np.array([8.0]))
    assert wide[0] > med[0] + 0.03                 # a wider ring reaches past the shadow
    fallback, _ = ring_darkening(enh, prev, m, ring_px=np.array([np.nan]))
    assert np.isfinite(fallback[0])                # 0.5 % of the diagonal: 1 px -> 2 px


def test_contact_strength_follows_the_scenes_shading_contrast():
    flat = np.full(500, 0.5)
    assert contact_strength(flat, 0.25, 0.6) == 0.25
    ramp = np.linspace(0.2, 1.0, 500)              # p10 0.28, p90 0.92: contrast 0.70
    assert contact_strength(ramp, 0.25, 0.6) == 0.6
    mid = np.linspace(0.6, 1.0, 500)               # p10 0.64, p90 0.96: contrast 0.333
    assert abs(contact_strength(mid, 0.25, 0.6) - (1 - 0.64 / 0.96)) < 1e-6
    assert contact_strength(np.ones(5), 0.25, 0.6) == 0.25     # too few pixels


def test_contact_occlusion_darkens_the_skin_next_to_a_band_on_a_cylinder():
    # a band of centres at radius 35 mm, 7 mm wide, around a 32 mm arm along z
    th = np.linspace(0, 2 * np.pi, 200, endpoint=False)
    zs = np.linspace(-0.0035, 0.0035, 5)
    caster = np.array([[0.035 * np.cos(a), 0.035 * np.sin(a), z] for a in th for z in zs])
    z = np.linspace(-0.05, 0.05, 201)
    skin = np.stack([np.full_like(z, 0.032), np.zeros_like(z), z], 1)
    ao = contact_occlusion(skin, caster, height=0.008, strength=0.5)
    assert ao.min() < 0.75 and np.all(ao >= 0.5 - 1e-6)   # 3 mm under the centres: w 0.64
    assert np.all(ao[np.abs(z) >= 0.0035 + REACH * 0.008] == 1.0)   # beyond the reach: open
    assert 0.9 < ao[np.argmin(np.abs(z - 0.016))] < 0.99    # ~2 heights out: a little sky lost
    i = np.argsort(np.abs(z))
    assert np.all(np.diff(ao[i][::10]) >= -1e-6)  # darker toward the band


def test_contact_occlusion_matches_a_brute_force_nearest_centre():
    caster = rng.normal(0.0, 0.01, (400, 3))
    pts = rng.uniform(-0.06, 0.06, (3000, 3))
    d = np.sqrt(((pts[:, None, :] - caster[None]) ** 2).sum(-1)).min(1)
    want = 1.0 - 0.4 * wall_falloff(d, 0.008)
    got = contact_occlusion(pts, caster, height=0.008, strength=0.4)
    assert np.abs(got - want).max() < 1e-6          # the search's cut-off is where w ends at 0
    assert (want < 0.99).sum() > 100                                # the test reaches the band


def test_wall_falloff_is_the_view_factor_of_a_wall():
    # the share of a floor point's cosine-weighted sky that a long wall of height h at distance
    # d hides, by Monte Carlo over the hemisphere: w(d) is twice it, with the value at the
    # reach taken off and renormalised
    h = 0.008
    r = np.random.default_rng(3)
    u1, u2 = r.uniform(size=200_000), r.uniform(size=200_000)
    s, phi = np.sqrt(u1), 2 * np.pi * u2             # cosine-weighted directions about +z
    dirs = np.stack([s * np.cos(phi), s * np.sin(phi), np.sqrt(1 - u1)], 1)
    end = 1 - REACH * h / np.hypot(REACH * h, h)
    for d in (0.002, 0.008, 0.016, 0.03):
        toward = dirs[:, 0] > 0                      # the wall is the plane x = d, z in [0, h]
        t = d / np.where(toward, dirs[:, 0], 1.0)
        blocked = toward & (t * dirs[:, 2] <= h)
        F = blocked.mean()
        assert abs(wall_falloff(d, h) * (1 - end) + end - 2 * F) < 0.01, d
    assert wall_falloff(0.0, h) == 1.0 and wall_falloff(REACH * h, h) == 0.0


def test_box_fade_ends_the_shadow_smoothly_inside_the_frame_only():
    from stages.enhance.shadow import box_fade

    box = (slice(10, 50), slice(0, 30))              # touches the frame's left border
    ys, xs = np.nonzero(np.ones((40, 30), bool))
    f = box_fade(ys, xs, box, (100, 100), 8).reshape(40, 30)
    assert f[20, 0] == 1.0                            # the frame's border: no fade
    assert f[0, 15] < 0.05 and f[39, 15] < 0.05 and f[20, 29] < 0.05   # the box's inner sides
    assert f[20, 15] == 1.0 and np.all(f[8:32, :21] == 1.0)              # >= 8 px in: whole
    assert np.all(np.diff(f[:20, 15]) >= 0)                             # rising, no step
    assert np.abs(np.diff(f[:, 15])).max() < 0.25
    assert np.all(box_fade(ys, xs, box, (100, 100), 0) == 1.0)


def test_the_footprint_holds_every_frame_a_chunk_reads():
    """smooth-shadow declares the frames a chunk reads (its own and the keyframes on either
    side): run on recorded inputs, every chunk reads within its footprint, and reads its
    first and last frame (the footprint is no wider than it needs). The reference: the
    frames the stage function asked its inputs for."""
    from dag import REGISTRY
    from recording import Reads

    si = REGISTRY["smooth-shadow"].impls["flow"]
    H = W = 24
    for T, every, chunk in ((21, 4, 4), (21, 4, 8), (30, 8, 8), (17, 5, 4)):
        src = rng.integers(40, 200, (T, H, W, 3), dtype=np.uint8)
        enh = np.clip(src.astype(int) - 20, 0, 255).astype(np.uint8)
        bg = np.ones((T, H, W), np.uint8)
        bg[:, 6:18, 6:18] = 0
        m = np.zeros((T, H, W), np.float16)
        m[:, 10:14, 10:14] = 1.0
        cfg = FlowCfg(every=every)
        for t0 in range(0, T, chunk):
            t1 = min(T, t0 + chunk)
            by_role: dict = {}
            si.fn({"frames": Reads(enh, by_role)}, {"frames": Reads(src, by_role)},
                  {"background": Reads(bg, by_role), "bracelet": Reads(m, by_role)},
                  cfg=cfg, t=slice(t0, t1))
            seen = by_role[""]
            lo, hi = si.span_of(cfg, t0, t1, T)
            assert lo <= min(seen) and max(seen) < hi, (T, every, t0, sorted(seen), (lo, hi))
            assert min(seen) == lo and max(seen) == hi - 1, (T, every, t0, sorted(seen))
            ks = keyframes(T, every)
            # and the window it is declared within would have reached further
            assert hi - lo <= t1 - t0 + 2 * every
            assert all(k in seen for k in ks if lo <= k < hi)
