"""Initial bracelet pose P1 on one frame, and the skin anchors that tracking follows.

`auto` (default) needs nothing but the video: it picks the frame where the landmark stage sees
the wrist and forearm best, puts the centre a configurable distance up the forearm from the
wrist crease (default one wrist width, where a bracelet is worn), aligns the axis with the
forearm (not the hand), takes the width from the arm mask, and loosens the anchor detection
until there are enough anchors. `manual` takes the placement a person gives (or the GUI
writes): wrist centre, two points along the forearm, depth, roll, pitch, scale. `hand`
derives that placement from MediaPipe's hand landmarks on the placement frame, then goes on
as `manual`. `scene` takes the
demo scene's true pose. All then pick the anchors (good features on the skin in a band around
the bracelet, or the config's own list) and lift them to 3-D in the bracelet frame (supplement
Sec. A) with either the forearm proxy (a cylinder coaxial with the bracelet) or the depth stage.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from dag import StageConfig, stage

PLACE = {"pose": "f64[4,4] bracelet-to-camera P1, m",
         "anchors": "f32[P,2] px at the placement frame",
         "anchors_obj": "f64[P,3] m, bracelet frame"}
Pixel = list[float]


class _Common(StageConfig):
    frame: int = Field(0, ge=0, description="placement frame (index into the decoded frames)")
    scale: float = Field(1.0, gt=0, le=100, description="bracelet size factor")
    anchors: list[Pixel] | None = Field(None, description="anchor pixels [[x, y], ...]; "
                                                          "default: detected on the skin")
    max_anchors: int = Field(150, ge=1, le=5000)
    min_anchors: int = Field(8, ge=4, description="fewer usable anchors is an error")
    min_distance: int = Field(7, ge=1, description="px between detected anchors")
    quality: float = Field(0.01, gt=0, lt=1, description="good-features quality level")
    band_gap: float = Field(0.004, ge=0, description="m between the bracelet's edge and the band")
    band_elbow: float = Field(0.06, ge=0, description="m of band toward the elbow")
    band_hand: float = Field(0.0, ge=0, description="m of band toward the hand (0: forearm "
                                                    "only, since the hand bends at the wrist)")
    min_facing: float = Field(0.5, ge=0, lt=1, description="cosine between the proxy's normal "
                                                        "and the view ray an anchor needs")
    lift: Literal["proxy", "depth"] = Field(
        "proxy", description="lift anchors to 3-D with the forearm proxy or the depth stage")
    proxy_radius: float = Field(0.95, gt=0.3, le=1.5, description="proxy radius / inner radius")
    proxy_elbow: float = Field(7.0, gt=0, description="proxy length toward the elbow, radii")
    proxy_hand: float = Field(2.0, gt=0, description="proxy length toward the hand, radii")


class _Pose(StageConfig):
    """A placement's depth (or the apparent width that gives it), roll and pitch: `manual`
    reads them, `hand` takes them over the landmarks' guess, the GUI edits them (its
    `Placement` validates with `ManualCfg`)."""

    depth: float | None = Field(None, gt=0, description="camera z of the bracelet centre, m")
    width_px: float | None = Field(None, gt=0, description="apparent wrist width, px (gives the "
                                                           "depth when depth is unset; `hand`: "
                                                           "default from the palm width)")
    roll_deg: float = 0.0
    pitch_deg: float = Field(0.0, ge=-89, le=89, description="hand end toward the camera")


class ManualCfg(_Pose, _Common):
    center: Pixel = Field(..., min_length=2, max_length=2, description="wrist centre [x, y] px")
    elbow: Pixel = Field(..., min_length=2, max_length=2, description="forearm point, elbow side")
    hand: Pixel = Field(..., min_length=2, max_length=2, description="forearm point, hand side")


class HandCfg(_Pose, _Common):
    hand_index: int = Field(0, ge=0, description="which detected hand, best score first")
    min_score: float = Field(0.5, ge=0, le=1, description="least MediaPipe hand confidence")


class ScenePlaceCfg(_Common):
    pass


class AutoCfg(_Common):
    @model_validator(mode="before")
    @classmethod
    def _manual_keys(cls, v):
        if isinstance(v, dict):
            given = [k for k in ("center", "elbow", "hand", "depth", "width_px") if k in v]
            if given:
                raise ValueError(f"{', '.join(given)}: keys of a placement by hand; add "
                                 f"`impl: manual` to the place section (the default, `auto`, "
                                 f"places the bracelet from the landmark stage)")
        return v

    frame: int | None = Field(None, ge=0, description="placement frame (default: where the "
                                                       "wrist and forearm are seen best)")
    offset_widths: float = Field(0.5, ge=-0.5, le=4, description="bracelet centre, wrist "
                                 "widths up the forearm from the wrist crease (the real "
                                 "bracelets in the pillow and backpack clips sit at 0.46 and "
                                 "0.49, annotated)")
    width_factor: float = Field(1.0, gt=0.3, le=3, description="bracelet inner diameter / "
                                "measured wrist width")
    roll_deg: float = 0.0
    pitch_deg: float | None = Field(None, ge=-89, le=89, description="the forearm's tilt, hand "
                                    "end toward the camera (default: the hand's own tilt in "
                                    "MediaPipe's 3D hand landmarks around the placement frame, "
                                    "0 where no hand is seen)")
    want_anchors: int = Field(24, ge=4, description="loosen the detection until this many")
    min_anchors: int = Field(4, ge=4, description="fewer usable anchors is an error")


def _inputs_auto(c) -> dict:
    return {"camera": "camera", "splat": "splat", "landmarks": "landmarks",
            **({"depth": "depth"} if c.lift == "depth" else {})}


def _needs_depth(c) -> bool:
    return c.lift == "depth" or (isinstance(c, ManualCfg) and c.depth is None
                                 and c.width_px is None)


def _inputs_manual(c) -> dict:
    return {"camera": "camera", "splat": "splat", **({"depth": "depth"} if _needs_depth(c) else {})}


def _inputs_scene(c) -> dict:
    return {**_inputs_manual(c), "scene": "scene", "decode": "decode"}


def _frame_of(cfg, camera):
    T = camera["frames"].shape[0]
    if cfg.frame >= T:
        raise ValueError(f"place: frame {cfg.frame} is past the clip's {T} frames")
    return camera["frames"][cfg.frame]


def _finish(cfg, P1, camera, splat, depth, min_ok: int | None = None, memo=None) -> dict:
    """Anchors, their lift, and the outputs shared by every implementation; through the
    stage's memo when it has one, keyed on all that this reads (the placement frame's content
    key, K, P1, the splat's artifact, the depth frame's key where the lift reads depth, the
    settings): a rerun after a frame elsewhere in the clip changed takes it, and renders
    nothing (nor starts numba)."""
    import json

    import numpy as np

    what = _finish_key(cfg, P1, camera, splat, depth, min_ok) if memo is not None else None
    if what is None:
        return _anchors(cfg, P1, camera, splat, depth, min_ok)

    def compute():
        out = _anchors(cfg, P1, camera, splat, depth, min_ok)
        attrs = json.dumps(out["attrs"], sort_keys=True, default=lambda o: o.item())
        return (out["pose"], out["anchors"], out["anchors_obj"],
                np.frombuffer(attrs.encode(), np.uint8))

    pose, anchors, obj, attrs = memo(what, compute)
    return {"pose": pose, "anchors": anchors, "anchors_obj": obj,
            "attrs": json.loads(np.asarray(attrs, np.uint8).tobytes().decode())}


def _finish_key(cfg, P1, camera, splat, depth, min_ok):
    """What _anchors reads, as a memo key; None where a content key is unknown."""
    import numpy as np

    from stages.common.frames import frame_keys

    keys = frame_keys(camera)
    splat_key = getattr(splat, "key", None)
    if keys is None or splat_key is None or not 0 <= cfg.frame < len(keys):
        return None
    depth_key = None
    if cfg.lift == "depth":
        dk = frame_keys(depth, "depth") if depth is not None else None
        if dk is None or cfg.frame >= len(dk):
            return None
        depth_key = dk[cfg.frame]
    return ["place-anchors", keys[cfg.frame], np.asarray(camera["K"][:], np.float64),
            np.asarray(P1, np.float64), splat_key, depth_key, min_ok, cfg]


def _anchors(cfg, P1, camera, splat, depth, min_ok: int | None = None) -> dict:
    import numpy as np

    from stages.common.proxy import cylinder_hits
    from stages.geometry import _place
    from stages.geometry._pose import lift, sample_depth
    from stages.geometry._track import detect_anchors
    from stages.splat.gaussians import from_view
    from stages.splat.raster import render

    frame = _frame_of(cfg, camera)
    H, W = frame.shape[:2]
    K = np.asarray(camera["K"][:], dtype=np.float64)
    if P1[2, 3] <= 0:
        raise ValueError("place: the bracelet is behind the camera (depth <= 0)")
    g = from_view(splat)
    r_in = _place.inner_radius(g.means, cfg.scale)
    hz = _place.half_width(g.means, cfg.scale)
    r_px, z_range = _place.forearm_proxy(cfg, r_in)
    fr = render(g, viewmat=P1, K=K, width=W, height=H, scale=cfg.scale)
    if fr.box is None:
        raise ValueError("place: the bracelet is entirely off-screen at the placement frame; "
                         "check center/depth")
    D = None
    if cfg.lift == "depth":
        D = np.asarray(depth["depth"][cfg.frame], dtype=np.float32)
    if cfg.anchors is not None:
        pts = np.asarray(cfg.anchors, dtype=np.float32).reshape(-1, 2)
        for i, p in enumerate(pts):
            _place.check_in_frame(p, W, H, f"anchor {i}")
    else:
        import cv2

        band = {"gap": cfg.band_gap, "elbow": cfg.band_elbow, "hand": cfg.band_hand,
                "min_facing": cfg.min_facing}
        mask = _place.anchor_mask(K, P1, H, W, r_px, z_range, hz, band, fr.full(H, W)["alpha"],
                                  depth=D, r_in=r_in)
        gray = cv2.cvtColor(np.ascontiguousarray(frame), cv2.COLOR_RGB2GRAY)
        pts = detect_anchors(gray, mask, max_points=cfg.max_anchors, quality=cfg.quality,
                             min_distance=cfg.min_distance)
    if D is None:
        z = cylinder_hits(K, P1, r_px, z_range, pts)
    else:
        z = sample_depth(D, pts)
    X = lift(pts, z, K, P1)
    good = np.all(np.isfinite(X), axis=1)
    if good.sum() < (cfg.min_anchors if min_ok is None else min_ok):
        src = "given" if cfg.anchors is not None else "found on the skin around the bracelet"
        raise ValueError(f"place: only {int(good.sum())} usable anchors {src} (need "
                         f"{cfg.min_anchors}); check the placement, widen band_elbow/band_hand "
                         f"or give place.anchors")
    pts, X = pts[good], X[good]
    return {"pose": P1, "anchors": pts.astype(np.float32), "anchors_obj": X,
            "attrs": {"frame": cfg.frame, "scale": cfg.scale, "inner_radius": r_in,
                      "half_width": hz, "lift": cfg.lift, "box": list(fr.box),
                      "proxy": {"radius": r_px, "z_range": list(z_range)},
                      "band": {"gap": cfg.band_gap, "elbow": cfg.band_elbow,
                               "hand": cfg.band_hand, "min_facing": cfg.min_facing},
                      "dropped_anchors": int((~good).sum())}}


def _manual(cfg: ManualCfg, camera, splat, depth, min_ok: int | None = None,
            memo=None) -> dict:
    import numpy as np

    from stages.geometry import _place

    frame = _frame_of(cfg, camera)
    H, W = frame.shape[:2]
    for what in ("center", "elbow", "hand"):
        _place.check_in_frame(getattr(cfg, what), W, H, what)
    K = np.asarray(camera["K"][:], dtype=np.float64)
    if cfg.depth is not None:
        z = cfg.depth
    else:
        from stages.splat.gaussians import from_view

        r = _place.inner_radius(from_view(splat).means, cfg.scale)
        if cfg.width_px is not None:
            z = _place.depth_from_width(K, r, cfg.width_px)
        else:
            z = _place.depth_at_center(np.asarray(depth["depth"][cfg.frame]), cfg.center, r)
    try:
        P1 = _place.pose_from_placement(K, cfg.center, cfg.elbow, cfg.hand, z,
                                        roll_deg=cfg.roll_deg, pitch_deg=cfg.pitch_deg)
    except _place.PlaceError as e:
        raise ValueError(str(e)) from None
    return _finish(cfg, P1, camera, splat, depth, min_ok, memo)


@stage("place", impl="manual", config=ManualCfg, outputs=PLACE, inputs=_inputs_manual,
       version=1)
def place_manual(camera, splat, depth=None, *, cfg: ManualCfg, memo=None) -> dict:
    """Initial pose from the wrist centre, two forearm points, depth, roll, pitch and scale."""
    return _manual(cfg, camera, splat, depth, memo=memo)


def _mediapipe_missing() -> str | None:
    from stages.geometry._hand import missing

    return missing()


@stage("place", impl="hand", config=HandCfg, outputs=PLACE, inputs=_inputs_manual,
       available=_mediapipe_missing, version=1)
def place_hand(camera, splat, depth=None, *, cfg: HandCfg, memo=None) -> dict:
    """`manual` with the centre, forearm points and wrist width from MediaPipe's hand landmarks
    on the placement frame; attrs["placement"] holds them (and the hand's score, handedness)."""
    import numpy as np

    from stages.geometry import _hand

    frame = np.asarray(_frame_of(cfg, camera))
    H, W = frame.shape[:2]
    hands = _hand.detect_hands(frame, max_hands=max(2, cfg.hand_index + 1),
                               min_score=cfg.min_score)
    if len(hands) <= cfg.hand_index:
        found = (f"only {len(hands)} hand(s) found, so no place.hand_index {cfg.hand_index}"
                 if hands else "no hand found")
        raise ValueError(f"place: {found} on frame {cfg.frame} (MediaPipe, score >= "
                         f"{cfg.min_score}); place the bracelet by hand (place.impl: manual, "
                         f"or flow gui)")
    h = hands[cfg.hand_index]
    pl = _hand.placement_from_hand(h, W, H)
    if cfg.width_px is not None:
        pl["width_px"] = cfg.width_px
    kept = cfg.model_dump(include=set(_Common.model_fields) | set(_Pose.model_fields))
    man = ManualCfg(**{**kept, **pl})        # pl's centre, forearm points and width_px win
    out = _manual(man, camera, splat, depth, memo=memo)
    out["attrs"]["placement"] = {**pl, "score": h.score, "handedness": h.handedness}
    return out


@stage("place", impl="scene", config=ScenePlaceCfg, outputs=PLACE, inputs=_inputs_scene,
       version=1)
def place_scene(camera, splat, scene, decode, depth=None, *, cfg: ScenePlaceCfg,
                memo=None) -> dict:
    """The demo scene's true bracelet pose at the placement frame."""
    import numpy as np

    _frame_of(cfg, camera)
    src = decode.attrs.get("indices") or list(range(camera["frames"].shape[0]))
    P1 = np.asarray(scene["bracelet_pose"][int(src[cfg.frame])], dtype=np.float64)
    return _finish(cfg, P1, camera, splat, depth, memo=memo)


def best_frame(landmarks, W: int, H: int) -> int | None:
    """The frame where the followed wrist and forearm are seen best (wrist, axis and width
    confidence), with the wrist at least 5 % of the frame inside; ties go to the middle."""
    import numpy as np

    c = (np.asarray(landmarks["conf"][:], np.float64)
         * np.asarray(landmarks["axis_conf"][:], np.float64)
         * np.sqrt(np.asarray(landmarks["width_conf"][:], np.float64)))
    w = np.asarray(landmarks["wrist"][:], np.float64)
    m = 0.05 * min(W, H)
    with np.errstate(invalid="ignore"):
        ok = (np.isfinite(w).all(1) & (w[:, 0] >= m) & (w[:, 0] <= W - 1 - m)
              & (w[:, 1] >= m) & (w[:, 1] <= H - 1 - m)
              & np.isfinite(np.asarray(landmarks["width_px"][:], np.float64)))
    c = np.where(ok, np.nan_to_num(c), 0.0)
    if not (c > 0.05).any():
        return None
    T = len(c)
    mid = np.abs(np.arange(T) - (T - 1) / 2) / max(T, 1)
    return int(np.argmax(c - 0.02 * mid))


def placement_from_landmarks(landmarks, f: int, W: int, H: int, offset_widths: float,
                             width_factor: float = 1.0) -> dict:
    """`manual`'s keys at frame f: the centre offset_widths wrist widths from the crease up
    the forearm axis (kept inside the frame), forearm points one width either side, width_px."""
    import numpy as np

    w = np.asarray(landmarks["wrist"][f], np.float64)
    a = np.asarray(landmarks["axis"][f], np.float64)
    wpx = float(landmarks["width_px"][f])
    a = a / np.linalg.norm(a)
    c = w + offset_widths * wpx * a
    c = np.clip(c, [1, 1], [W - 2, H - 2])
    arm = max(wpx, 4.0)
    e = np.clip(c + arm * a, [0, 0], [W - 1, H - 1])
    h = np.clip(c - arm * a, [0, 0], [W - 1, H - 1])
    return {"center": c.tolist(), "elbow": e.tolist(), "hand": h.tolist(),
            "width_px": wpx * width_factor}


def hand_pitch(landmarks, f: int, span: int = 10, min_frames: int = 3) -> float | None:
    """The forearm's tilt out of the image plane at frame f, degrees, hand end toward the
    camera (pose_from_placement's pitch_deg): the median over the confident hands within
    +-span frames that continue the forearm (_hand.straightness >= 0.5) of their own tilt
    (_hand.hand_tilt_deg); one view sees this tilt from nothing else. None with fewer than
    min_frames such hands."""
    import numpy as np

    from stages.geometry._hand import hand_tilt_deg, straightness

    T = int(landmarks["hand_score"].shape[0])
    a, b = max(0, f - span), min(T, f + span + 1)
    t = hand_tilt_deg(landmarks["hand_world"][a:b], landmarks["hand_score"][a:b])
    # only hands that continue the forearm: a bent wrist tilts the hand, not the arm
    t = t[(straightness(landmarks["hand"][a:b], landmarks["axis"][a:b]) >= 0.5)
          & np.isfinite(t)]
    return float(np.median(t)) if len(t) >= min_frames else None


@stage("place", impl="auto", config=AutoCfg, outputs=PLACE, inputs=_inputs_auto,
       default=True, version=1)
def place_auto(camera, splat, landmarks, depth=None, *, cfg: AutoCfg, log, memo=None) -> dict:
    """The placement from the landmark stage on the frame that shows the arm best."""
    import numpy as np

    T, H, W, _ = camera["frames"].shape
    f = cfg.frame if cfg.frame is not None else best_frame(landmarks, W, H)
    if f is None:
        raise ValueError("place: the landmark stage sees no wrist and forearm on any frame "
                         "(landmarks.impl: mediapipe); place the bracelet by hand "
                         "(place.impl: manual, or flow gui)")
    if f >= T:
        raise ValueError(f"place: frame {f} is past the clip's {T} frames")
    if not (np.isfinite(np.asarray(landmarks["wrist"][f])).all()
            and np.isfinite(np.asarray(landmarks["axis"][f])).all()
            and np.isfinite(float(landmarks["width_px"][f]))):
        raise ValueError(f"place: the landmark stage does not see the wrist, forearm axis and "
                         f"width on frame {f}; choose another place.frame or leave it unset")
    pl = placement_from_landmarks(landmarks, f, W, H, cfg.offset_widths, cfg.width_factor)
    pitch = cfg.pitch_deg
    if pitch is None:
        pitch = hand_pitch(landmarks, f)
        if pitch is None:
            pitch = 0.0
        else:
            log(f"forearm tilt {pitch:+.0f} deg (hand end toward the camera), from the hand's "
                f"3D landmarks around frame {f}")
    base = cfg.model_dump(include=set(_Common.model_fields))
    base["frame"] = f
    tries = [(cfg.quality, cfg.min_distance, cfg.band_elbow),
             (cfg.quality / 3, max(3, cfg.min_distance - 2), cfg.band_elbow * 1.5),
             (cfg.quality / 10, 3, cfg.band_elbow * 2),
             (cfg.quality / 30, 2, cfg.band_elbow * 3)]
    best, err = None, None
    for i, (q, md, be) in enumerate(tries):
        man = ManualCfg(**{**base, **pl, "quality": q, "min_distance": md, "band_elbow": be,
                           "roll_deg": cfg.roll_deg, "pitch_deg": pitch})
        try:
            # the last try takes any anchor at all: the pose stage's landmark terms carry the
            # frames the anchors cannot
            out = _manual(man, camera, splat, depth, min_ok=1 if i == len(tries) - 1 else None,
                          memo=memo)
        except ValueError as e:
            err = e
            continue
        if best is None or len(out["anchors"]) > len(best[0]["anchors"]):
            best = (out, (q, md, be))
        if len(out["anchors"]) >= cfg.want_anchors:
            break
    if best is None:
        raise err
    out, used = best
    if len(out["anchors"]) < cfg.min_anchors:
        log(f"only {len(out['anchors'])} anchors on the skin around the bracelet: the pose "
            f"rests on the landmarks")
    if used != tries[0]:
        log(f"anchor detection loosened to quality {used[0]:.4g}, min_distance {used[1]}, "
            f"band_elbow {used[2]:.3g} m: {len(out['anchors'])} anchors")
    lm = {k: float(np.asarray(landmarks[k][f])) for k in ("conf", "axis_conf", "width_conf")}
    out["attrs"]["placement"] = {**pl, "frame": f, "pitch_deg": pitch, **lm,
                                 "anchor_settings": {"quality": used[0], "min_distance": used[1],
                                                     "band_elbow": used[2]}}
    return out
