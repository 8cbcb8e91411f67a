"""What supports each frame's bracelet pose, and the fade-out / hide that follows from it.

A pose stage ends with a confidence per frame (0..1) and a reason for every unsupported frame;
`shown_weights` turns them into the bracelet's opacity: frames below the threshold are hidden,
and the bracelet fades in and out over `fade` frames next to them, so it is never left behind
at a stale screen position. `joint_pose` runs the whole-clip estimator (stages/geometry/_joint)
with the landmark stage's observations, calibrated against the placement, and scores each frame.

Conventions: poses f64[T,4,4] bracelet-to-camera (m), the bracelet's +z along the forearm toward
the hand; pixels (x, y) with integer pixel centres; T frames.
"""

from __future__ import annotations

import math
from collections import Counter

import numpy as np

from stages.common.checks import hidden_summary as summary

LOST = "tracking lost"
OUT = "wrist out of view"
NOT_SEEN = "wrist not found"  # landmarks and anchors both lost: behind something, blurred, gone
OFF = "drawn off the arm"
COVERED = "wrist covered (no skin where the bracelet would sit)"
DISAGREE = "pose disagrees with the landmarks"
SEEN = 0.3          # a landmark confidence above this counts as an observation ...
SUPPORT = 0.5       # ... and one at least this confident (wrist and axis) supports a frame


def pnp_confidence(flag) -> tuple[np.ndarray, list]:
    """Per-frame PnP support: solved 1, interpolated between solved frames 0.6 for gaps of up to
    two frames (else 0), held past the ends 0. Returns (f32[T], reasons list[str | None])."""
    flag = np.asarray(flag)
    conf = np.where(flag == 0, 1.0, 0.0)
    t = 0
    while t < len(flag):
        if flag[t] == 1:
            e = t
            while e < len(flag) and flag[e] == 1:
                e += 1
            if e - t <= 2:
                conf[t:e] = 0.6
            t = e
        else:
            t += 1
    why = [None if c > 0 else LOST for c in conf]
    return conf.astype(np.float32), why


def ranges(idx) -> list[tuple[int, int]]:
    """[(first, last), ...] runs of consecutive ints in sorted idx."""
    out: list[tuple[int, int]] = []
    for i in idx:
        i = int(i)
        if out and i == out[-1][1] + 1:
            out[-1] = (out[-1][0], i)
        else:
            out.append((i, i))
    return out


def shown_weights(conf, why, on_lost: str, min_conf: float, fade: int, log=None):
    """(shown f32[T] opacity 0..1, hidden [{"frames": [a, b], "why": str}]) from the per-frame
    confidence f[T] and reasons. on_lost: "hide" (below min_conf: 0, fading in over `fade`
    frames either side; a shown run shorter than 2 * fade + 1 frames between two hidden ones
    is hidden too), "hold" (always 1; the low frames are only reported), "error" (raise)."""
    conf = np.asarray(conf, np.float64)
    T = len(conf)
    is_low = ~(conf >= min_conf)
    low = np.flatnonzero(is_low)
    if on_lost == "hide" and fade > 0:
        # a bracelet that would fade back in for fewer than 2 * fade + 1 frames between two
        # hidden runs stays hidden: fading out, in and out again flickers
        spans = ranges(low)
        for (_, b0), (a1, _) in zip(spans, spans[1:]):
            if a1 - b0 - 1 < 2 * fade + 1:
                low = np.union1d(low, np.arange(b0 + 1, a1))
    hidden = []
    for a, b in ranges(low):
        reasons = Counter(why[i] or LOST for i in range(a, b + 1) if is_low[i])
        hidden.append({"frames": [a, b], "why": reasons.most_common(1)[0][0]})
    text = summary(hidden)
    if on_lost == "error" and hidden:
        raise ValueError(f"pose: too little support: {text.split(', ', 1)[1]} (pose.on_lost: "
                         f"error; `hide` hides those frames instead)")
    if on_lost == "hold":
        if hidden and log is not None:
            log(f"low support, held anyway (pose.on_lost: hold): {text.split(', ', 1)[1]}")
        return np.ones(T, np.float32), []
    shown = np.ones(T, np.float64)
    if len(low):
        d = np.abs(np.arange(T)[:, None] - low[None, :]).min(axis=1)
        shown = np.clip(d / (fade + 1.0), 0.0, 1.0)
    if text and log is not None:
        log(text)
    return shown.astype(np.float32), hidden


# ----------------------------------------------------------------------------- joint
def _proj(K, X):
    with np.errstate(invalid="ignore", divide="ignore"):
        return (X[..., :2] / X[..., 2:3]) * np.array([K[0, 0], K[1, 1]]) + K[:2, 2]


def image_axis(K, poses, length: float = 0.05):
    """(centre f64[T,2] px, unit f64[T,2] image direction of the bracelet's -z (to the elbow),
    camera z f64[T] of the centre)."""
    c = poses[:, :3, 3]
    e = c - length * poses[:, :3, 2]
    pc, pe = _proj(K, c), _proj(K, e)
    d = pe - pc
    n = np.linalg.norm(d, axis=1, keepdims=True)
    return pc, d / np.where(n > 1e-9, n, np.nan), c[:, 2]


def _angle(a, b):
    """Directed angle (degrees, 0..180) between 2-D directions a, b f[T,2]."""
    dot = np.sum(a * b, axis=1)
    cr = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return np.degrees(np.abs(np.arctan2(cr, dot)))


def calibrate(K, poses, ok, lm: dict) -> dict | None:
    """How the landmark observations relate to this placement, from the frames `ok` bool[T]
    whose pose is trusted (solved by PnP): the object z of the wrist crease (median of the
    crease's position along the projected axis), the effective arm radius seen by the width
    term, the hand-plane normal in the object frame, and the wrist width in px. None when the
    landmarks do not follow the placed arm (their wrist lies off the bracelet's axis by more
    than 1.5 widths, or more than 4 widths along it, on the trusted frames)."""
    pc, ax, z = image_axis(K, poses)
    wconf, width = lm["wrist_conf"], lm["width_px"]
    use = ok & (wconf > SEEN) & np.isfinite(lm["wrist"]).all(1)
    if not use.any():
        return None
    rel = lm["wrist"][use] - pc[use]
    along = -np.sum(rel * ax[use], axis=1)          # px toward the hand (+z)
    perp = np.abs(rel[:, 0] * ax[use, 1] - rel[:, 1] * ax[use, 0])
    wpx = np.where(np.isfinite(width[use]), width[use], np.nan)
    fx = K[0, 0]
    # px per metre along the axis at the centre (foreshortening included)
    c = poses[use, :3, 3]
    e = c + 0.05 * poses[use, :3, 2]
    ppm = np.linalg.norm(_proj(K, e) - _proj(K, c), axis=1) / 0.05
    wmed = float(np.nanmedian(wpx)) if np.isfinite(wpx).any() else float(
        np.median(2 * 0.03 * fx / z[use]))
    if np.median(perp) > 1.5 * wmed or not -1.0 * wmed < np.median(along) < 4.0 * wmed:
        return None
    z_w = float(np.median(along / np.maximum(ppm, 1e-9)))
    good_w = np.isfinite(wpx) & (lm["width_conf"][use] > SEEN)
    radius = float(np.median(wpx[good_w] * z[use][good_w] / (2 * fx))) if good_w.any() else None
    n = lm["palm_normal"][use]
    hs = lm["hand_score"][use] > 0.5
    fin = np.isfinite(n).all(1) & hs
    normal_obj = None
    if fin.sum() >= 1:
        R = poses[use][fin, :3, :3]
        no = np.einsum("tji,tj->ti", R, n[fin])       # R^T n
        m = no.mean(0)
        if np.linalg.norm(m) > 0.5:
            normal_obj = m / np.linalg.norm(m)
    return {"wrist_z": z_w, "radius": radius, "palm_normal_obj": normal_obj,
            "width_px": wmed, "frames": int(use.sum())}


def landmark_init(K, init, flag, lm: dict, cal: dict) -> np.ndarray:
    """Start poses for the frames PnP could not solve (flag != 0) where the landmarks see the
    wrist and forearm: the centre `wrist_z` up the observed axis from the crease, at the depth
    the observed width gives (else the start pose's), the axis in the image's direction at
    the start pose's pitch, the roll kept from the start pose (minimal rotation of its axis)."""
    import cv2

    from stages.common.camera import pixel_rays

    out = np.array(init, np.float64)
    fx = K[0, 0]
    seen = (lm["wrist_conf"] > SEEN) & (lm["axis_conf"] > SEEN) & np.isfinite(
        lm["wrist"]).all(1) & np.isfinite(lm["axis"]).all(1)
    for t in np.flatnonzero((np.asarray(flag) != 0) & seen):
        P = out[t]
        z = P[2, 3]
        w = lm["width_px"][t]
        if cal.get("radius") and np.isfinite(w) and lm["width_conf"][t] > SEEN and w > 1:
            z = 2.0 * fx * cal["radius"] / w
        a = lm["axis"][t] / np.linalg.norm(lm["axis"][t])        # toward the elbow
        c_px = lm["wrist"][t] + a * (cal["wrist_z"] * fx / z)
        C = z * pixel_rays(K, c_px)
        d_old = P[:3, 2]
        d = np.array([-a[0], -a[1], 0.0])
        pitch = float(np.clip(d_old[2], -0.9, 0.9))              # keep the old out-of-plane part
        d = d * np.sqrt(1.0 - pitch * pitch) + np.array([0.0, 0.0, pitch])
        d /= np.linalg.norm(d)
        v = np.cross(d_old, d)
        sn = np.linalg.norm(v)
        if sn > 1e-9:                            # (opposite axes: left to the solver)
            rvec = v / sn * math.atan2(sn, float(np.dot(d_old, d)))
            out[t, :3, :3] = cv2.Rodrigues(rvec.reshape(3, 1))[0] @ P[:3, :3]
        out[t, :3, 3] = C
    return out


def joint_pose(cfg, p: dict, place, camera, landmarks, log, memo=None):
    """The whole-clip estimate and its per-frame support: (poses f64[T,4,4], confidence f64[T],
    reasons list, attrs)."""
    from stages.geometry._joint import estimate_poses

    K = np.asarray(camera["K"][:], np.float64)
    _, H, W, _ = camera["frames"].shape
    res = p["res"]
    init, flag = res["poses"], res["flag"]
    f0 = int(place.attrs["frame"])
    P1 = np.asarray(place["pose"][:], np.float64)
    lm = None
    cal = None
    if landmarks is not None:
        lm = {k: np.asarray(landmarks[k][:], np.float64) for k in
              ("wrist", "wrist_conf", "axis", "axis_conf", "width_px", "width_conf",
               "palm_normal", "hand_score", "conf")}
        if not (lm["conf"] > SEEN).any():
            lm = None
        else:
            cal = calibrate(K, init, flag == 0, lm)
            if cal is None:
                log("the landmarks follow another arm than the placed one (or never see its "
                    "wrist on a tracked frame): their terms are not used")
                lm = None
    kw = {}
    if lm is not None:
        wpx = cal["width_px"]
        kw.update(wrist_px=lm["wrist"], wrist_conf=lm["wrist_conf"],
                  wrist_obj=(0.0, 0.0, cal["wrist_z"]), axis_px=lm["axis"],
                  axis_conf=lm["axis_conf"], sigma_wrist_px=cfg.sigma_wrist_px * wpx,
                  sigma_axis_deg=cfg.sigma_axis_deg)
        if cal["radius"] is not None:
            # a low-confidence width is mostly a walk across the arm run into the body or a
            # held object: kept out, as it drags the depth for as long as it lasts
            kw.update(width_px=lm["width_px"],
                      width_conf=np.where(lm["width_conf"] >= SUPPORT, lm["width_conf"], 0.0),
                      radius=cal["radius"], sigma_width=cfg.sigma_width)
        if cal["palm_normal_obj"] is not None:
            kw.update(palm_normal=lm["palm_normal"], palm_conf=lm["hand_score"],
                      palm_normal_obj=cal["palm_normal_obj"], sigma_roll_deg=cfg.sigma_roll_deg)
        if getattr(cfg, "sigma_pitch_deg", None) is not None:
            from stages.geometry._hand import hand_tilt_deg, straightness

            # the hand's own tilt, a running median over 11 frames (the per-frame 3D
            # landmarks scatter by ~15 deg), trusted as far as the hand continues the forearm
            tilt = running_median(hand_tilt_deg(landmarks["hand_world"][:], lm["hand_score"]),
                                  5)
            w = lm["hand_score"] * straightness(landmarks["hand"][:], lm["axis"])
            if (np.isfinite(tilt) & (w > 0)).any():
                kw.update(pitch_deg=tilt, pitch_conf=w, sigma_pitch_deg=cfg.sigma_pitch_deg)
    if lm is not None:
        init = landmark_init(K, init, flag, lm, cal)
    for v, c in _TERMS:
        if v in kw:   # an observation of confidence 0 goes in as none (the solver drops it
            on = np.asarray(kw[c]) > 0      # either way), so its value is not in the memo key
            on = on.reshape(on.shape + (1,) * (np.ndim(kw[v]) - on.ndim))
            kw[v] = np.where(on, np.asarray(kw[v], np.float64), np.nan)

    def solve(init):
        args = dict(ref_frame=f0, ref_pose=P1, anchors_obj=p["X"], tracks=p["tracks"],
                    visible=p["visible"] & np.isfinite(p["tracks"]).all(2),
                    sigma_px=cfg.sigma_px, sigma_acc_m=cfg.sigma_acc_m,
                    sigma_acc_deg=cfg.sigma_acc_deg, **kw)
        if memo is None:
            return estimate_poses(K, init, **args)
        return _unpacked(memo(["joint-solve", K, np.asarray(init, np.float64), args],
                              lambda: _packed(estimate_poses(K, init, **args))))

    out = solve(init)
    added = 0
    if getattr(cfg, "redetect", False):
        conf1, _ = _score(cfg, out, lm, cal, K, W, H, None)
        added = _add_anchors(cfg, p, out, conf1, place, camera, landmarks, K, memo,
                             None if cal is None else cal["width_px"])
        if added:
            log(f"{added} anchors found again where the tracked set thinned")
            out = solve(out["poses"])
    poses = out["poses"]
    from stages.common.frames import FrameCache, frame_keys

    conf, why = _score(cfg, out, lm, cal, K, W, H, landmarks, FrameCache(camera["frames"]),
                       memo=memo, keys=frame_keys(camera) if memo is not None else None)
    off = np.array([w == OFF for w in why])
    attrs = {"landmarks_used": lm is not None, "off_arm": int(off.sum()),
             "redetected_anchors": added,
             "calibration": None if cal is None else {
                 k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in cal.items()},
             "joint": {"cost": float(out.get("cost", np.nan)), "nfev": int(out.get("nfev", 0)),
                       "message": str(out.get("message", ""))}}
    return poses, conf, why, attrs


# the joint estimate's (observation, its confidence) pairs
_TERMS = (("wrist_px", "wrist_conf"), ("axis_px", "axis_conf"), ("width_px", "width_conf"),
          ("palm_normal", "palm_conf"), ("pitch_deg", "pitch_conf"))


def _packed(out: dict) -> tuple:
    """estimate_poses's result as arrays for a memo (its run time left out)."""
    pf = out["per_frame"]
    names = sorted(pf)
    return (np.asarray(out["poses"], np.float64), np.array(names, dtype=str),
            np.stack([np.asarray(pf[k], np.float64) for k in names]),
            np.array([out["cost"], out["nfev"], out["sigma_px"]], np.float64),
            np.array(str(out["message"]), dtype=str))


def _unpacked(v) -> dict:
    poses, names, per, nums, msg = v
    return {"poses": poses, "per_frame": {str(k): per[i] for i, k in enumerate(names)},
            "cost": float(nums[0]), "nfev": int(nums[1]), "sigma_px": float(nums[2]),
            "message": str(msg)}


def _score(cfg, out, lm, cal, K, W, H, landmarks, frames=None, memo=None, keys=None):
    """(confidence f64[T], reasons) of a joint estimate; landmarks (for the arm mask) None:
    the off-arm check is skipped."""
    poses = out["poses"]
    T = len(poses)
    pf = out["per_frame"]
    inl = np.nan_to_num(np.asarray(pf["anchor_inliers"], np.float64))
    m = cfg.min_inliers
    c_a = np.clip((inl - m / 2.0) / m, 0.0, 1.0)
    why: list = [None] * T
    conf = c_a.copy()
    pc, ax, z = image_axis(K, poses)
    if lm is not None:
        wpx = np.where(np.isfinite(lm["width_px"]), lm["width_px"], cal["width_px"])
        seen = (lm["wrist_conf"] > SEEN) & (lm["axis_conf"] > SEEN)
        e_w = np.asarray(pf.get("wrist_err_px", np.full(T, np.nan)), np.float64) / wpx
        e_ax = np.asarray(pf.get("axis_err_deg", np.full(T, np.nan)), np.float64)
        agree = (e_w <= cfg.max_center_widths) & (e_ax <= cfg.max_axis_deg)
        # an observation that agrees with the estimate supports it (0.75..1 by its confidence)
        # when both its wrist and its axis are confident (a held object merged into the arm
        # mask gives an axis of confidence ~0.4: seen on the teddy clip)
        c_obs = np.minimum(lm["wrist_conf"], lm["axis_conf"])
        c_l = np.where(seen & agree & (c_obs >= SUPPORT), 0.5 + 0.5 * c_obs, 0.0)
        conf = np.maximum(c_a, c_l)
        bad = seen & ~agree & np.isfinite(e_w)
        conf = np.where(bad, np.minimum(conf, 0.25), conf)
        for t in np.flatnonzero(bad):
            why[t] = DISAGREE
    inside = np.isfinite(pc).all(1) & (pc[:, 0] >= 0) & (pc[:, 0] <= W - 1) & (
        pc[:, 1] >= 0) & (pc[:, 1] <= H - 1) & (z > 0)
    for t in np.flatnonzero(~inside):
        conf[t], why[t] = 0.0, OUT
    off = np.zeros(T, bool)
    if landmarks is not None and lm is not None:
        off = off_arm(landmarks["mask"], pc, inside, cal["width_px"] * 0.5)
        for t in np.flatnonzero(off):
            conf[t], why[t] = 0.0, OFF
    if landmarks is not None and lm is not None and frames is not None and cfg.min_skin > 0:
        model = skin_model(frames, landmarks["hand"], lm["hand_score"], memo=memo, keys=keys)
        wpx = np.where(np.isfinite(lm["width_px"]), lm["width_px"], cal["width_px"])
        sk = skin_fraction(frames, model, pc, ax, wpx, conf >= cfg.min_confidence)
        # a sleeve stays: judge the median of 5 frames (a real bracelet, a highlight or a
        # blurred frame lowers one frame's share)
        sk = running_median(sk, 2)
        for t in np.flatnonzero(sk < cfg.min_skin):
            conf[t], why[t] = 0.0, COVERED
    for t in range(T):
        if conf[t] < cfg.min_confidence and why[t] is None:
            why[t] = (NOT_SEEN if lm is not None and lm["conf"][t] <= SEEN and c_a[t] == 0
                      else LOST)
    return conf, why


def _add_anchors(cfg, p, out, conf, place, camera, landmarks, K, memo=None,
                 width_px=None) -> int:
    """Re-detect anchors where the set thins (stages/geometry/_redetect.py) and append them to
    p's tracks, visible, X and inlier mask; returns how many."""
    from stages.common.frames import FrameCache, frame_keys
    from stages.geometry._redetect import keyframes, redetect

    inl = np.nan_to_num(np.asarray(out["per_frame"]["anchor_inliers"], np.float64))
    keys = keyframes(conf, inl, min_conf=cfg.min_confidence, thin=cfg.redetect_below,
                     every=cfg.redetect_every)
    if not keys:
        return 0
    a = place.attrs
    px = a["proxy"]
    tr, vis, X = redetect(FrameCache(camera["frames"]), K, out["poses"], keys,
                          proxy=(float(px["radius"]), tuple(px["z_range"])),
                          hz=float(a["half_width"]), band=dict(a["band"]),
                          arm_mask=None if landmarks is None else landmarks["mask"],
                          span=cfg.redetect_span, klt={"guide": "dis", "highpass": 3.0},
                          # a new anchor must follow the first estimate within a fifth of a
                          # wrist width (at least 4 px): that estimate rests on the landmarks
                          verify_px=max(4.0, 0.2 * width_px) if width_px else 4.0,
                          memo=memo, frame_keys=frame_keys(camera) if memo else None,
                          mask_keys=(frame_keys(landmarks, "mask")
                                     if memo and landmarks is not None else None))
    if len(X) == 0:
        return 0
    p["tracks"] = np.concatenate([p["tracks"], tr], 1)
    p["visible"] = np.concatenate([p["visible"], vis], 1)
    p["X"] = np.concatenate([p["X"], X], 0)
    res = p["res"]
    res["inlier_mask"] = np.concatenate([res["inlier_mask"], vis], 1)
    return int(len(X))


def running_median(x, half: int) -> np.ndarray:
    """f64[T]: the median of the finite values of x f[T] within +-half frames of each frame
    that is finite itself (NaN stays NaN)."""
    x = np.asarray(x, np.float64)
    out = np.full(len(x), np.nan)
    for t in np.flatnonzero(np.isfinite(x)):
        w = x[max(0, t - half):t + half + 1]
        out[t] = float(np.median(w[np.isfinite(w)]))
    return out


def skin_model(frames, hands, hand_score, max_frames: int = 40, memo=None, keys=None):
    """(mean f64[2], inverse covariance f64[2,2]) of the skin's (Cr, Cb) in the palm polygons
    of up to max_frames frames with a confident hand (score > 0.5), or None when no hand is
    seen (stages/geometry/_skin.model). memo, keys: a stage's memo and the frames' content
    keys (the model is taken from it where its frames and hands are the previous run's)."""
    from stages.geometry import _skin

    idx = np.flatnonzero(np.asarray(hand_score) > 0.5)
    return _skin.model_memo(frames, [(int(t), hands[t]) for t in idx], max_frames=max_frames,
                            memo=memo, keys=keys)


def skin_fraction(frames, model, pc, ax, width_px, shown) -> np.ndarray:
    """f64[T]: the share of skin-coloured samples (Mahalanobis distance < 3 to `model`) on a
    7x7 grid over where the bracelet sits (0.6 widths along the axis by 0.7 across, around
    the projected centre pc f[T,2], axis ax f[T,2]); NaN where not judged (hidden frames, no
    model, or the grid is off the image)."""
    from stages.geometry import _skin

    T = len(pc)
    out = np.full(T, np.nan)
    if model is None:
        return out
    g = np.linspace(-0.5, 0.5, 7)
    for t in np.flatnonzero(np.asarray(shown)):
        w = width_px[t] if np.isfinite(width_px[t]) else np.nan
        if not (np.isfinite(pc[t]).all() and np.isfinite(ax[t]).all() and np.isfinite(w)):
            continue
        u = ax[t] / np.linalg.norm(ax[t])
        n = np.array([-u[1], u[0]])
        pts = (pc[t][None, None] + 0.6 * w * g[:, None, None] * u
               + 0.7 * w * g[None, :, None] * n).reshape(-1, 2)
        img = np.asarray(frames[t])
        H, W = img.shape[:2]
        ok = (pts[:, 0] >= 0) & (pts[:, 0] <= W - 1) & (pts[:, 1] >= 0) & (pts[:, 1] <= H - 1)
        if ok.mean() < 0.5:
            continue
        q = np.round(pts[ok]).astype(int)
        d2 = _skin.distance2(img[q[:, 1], q[:, 0]].astype(np.uint8), model)
        out[t] = float(np.mean(d2 < _skin.SKIN_D2))
    return out


def off_arm(mask, pc, inside, tol_px: float) -> np.ndarray:
    """bool[T]: frames whose projected bracelet centre pc f[T,2] lies farther than tol_px from
    the arm mask u8[T,H,W] (frames with an empty mask are not judged)."""
    import cv2

    T = len(pc)
    out = np.zeros(T, bool)
    for t in np.flatnonzero(inside):
        m = np.asarray(mask[t])
        if not m.any():
            continue
        x, y = int(round(pc[t, 0])), int(round(pc[t, 1]))
        if m[y, x]:
            continue
        r = int(max(2, math.ceil(tol_px)))
        y0, y1, x0, x1 = max(0, y - r), y + r + 1, max(0, x - r), x + r + 1
        win = m[y0:y1, x0:x1]
        if not win.any():
            out[t] = True
            continue
        d = cv2.distanceTransform((win == 0).astype(np.uint8), cv2.DIST_L2, 3)
        out[t] = d[y - y0, x - x0] > tol_px
    return out
