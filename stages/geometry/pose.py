"""The bracelet pose in every frame, and whether it is shown.

`joint` (default): the whole clip at once (stages/geometry/_joint.py): robust least squares on
SE(3) over all frames with the anchors' reprojection, the landmark stage's wrist centre,
forearm axis, arm width and hand-plane roll, and a constant-velocity prior; started from the
per-frame PnP below. `pnp` (supplement Sec. A): PnP with RANSAC (OpenCV SQPnP) refined by
Levenberg-Marquardt on the inliers, failed frames interpolated and flagged, then the bilateral
filter on translation and sign-aligned quaternions.

Both take the engine's `memo` (store/memo.py): a rerun after an edit takes each frame's
refined measurement and each re-detected anchor span's tracking from its previous artifact
where what they read is unchanged; the whole-clip solves run again.

Safe failure (both): each frame gets a confidence from what supports it; where it is too low the
bracelet fades out over a few frames and is hidden (`shown` 0), never held at a stale screen
position (`on_lost: hide`, the default; `hold` keeps the old behaviour; `error` stops the run).
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from dag import StageConfig, stage

POSES = {"tracks": "f32[T,P,2] px anchors measured against the placement frame (NaN = not)",
         "visible": "u8[T,P] 1 = measured",
         "anchors_obj": "f64[P,3] m, bracelet frame (depths refined from the motion)",
         "poses": "f64[T,4,4] bracelet-to-camera, m (smoothed)",
         "raw_poses": "f64[T,4,4] bracelet-to-camera, m (before smoothing)",
         "inliers": "i32[T] PnP inlier count",
         "inlier_mask": "u8[T,P] 1 = inlier",
         "reproj_px": "f32[T] median inlier reprojection error, px (NaN = not solved)",
         "flag": "u8[T] 0 solved, 1 interpolated, 2 held from the nearest solved frame",
         "confidence": "f32[T] 0..1 what supports the frame's pose",
         "shown": "f32[T] 0..1 the bracelet's opacity (0 = hidden)"}


class _Safe(StageConfig):
    on_lost: Literal["hide", "hold", "error"] = Field(
        "hide", description="a frame without enough support: fade out and hide the bracelet, "
                            "hold it at the estimate, or stop with an error")
    min_confidence: float = Field(0.5, ge=0, le=1, description="least support of a shown frame")
    fade: int = Field(3, ge=0, le=30, description="frames to fade in/out next to hidden ones")


class PnpCfg(_Safe):
    ransac_px: float = Field(2.0, gt=0, description="RANSAC inlier threshold, px")
    min_inliers: int = Field(6, ge=4)
    confidence: float = Field(0.999, gt=0, lt=1)
    iters: int = Field(200, ge=10)
    smooth: bool = Field(True, description="bilateral filter on the poses")
    sigma_t: float = Field(1.5, gt=0, description="frames")
    sigma_trans: float = Field(0.01, gt=0, description="m")
    sigma_rot_deg: float = Field(5.0, gt=0, description="degrees")
    flagged_weight: float = Field(0.1, ge=0, le=1, description="filter weight of flagged frames")
    refine: bool = Field(True, description="re-measure every anchor against the placement frame "
                                           "warped through the forearm proxy (no drift)")
    refine_iters: int = Field(2, ge=1, le=5)
    highpass: float = Field(2.0, gt=0, description="shading-invariant texture sigma, px")
    win: int = Field(15, ge=5, le=101, description="LK window of the refinement, px")
    work_side: int | None = Field(640, ge=64, description="refine on frames downscaled to this "
                                  "long side when larger (win and highpass are its pixels)")
    bundle: bool = Field(True, description="refine the anchors' depths jointly with the poses")
    bundle_sigma: float = Field(0.003, gt=0, description="prior std-dev of the lifted depths, m")


def _held(X, tracks, visible, P1, f0) -> dict:
    """solve_poses's result when no frame can be solved: P1 held everywhere (flag 2)."""
    import numpy as np

    T, P = visible.shape
    flag = np.full(T, 2, np.uint8)
    flag[f0] = 0
    return {"tracks": tracks, "visible": visible, "X": X,
            "res": {"poses": np.tile(P1, (T, 1, 1)), "inliers": np.zeros(T, np.int32),
                    "inlier_mask": np.zeros((T, P), bool), "flag": flag,
                    "reproj_px": np.full(T, np.nan, np.float32)}}


def _pnp(cfg: PnpCfg, track, place, camera, log, progress, lenient: bool = False,
         memo=None) -> dict:
    """Per-frame PnP on the (refined) anchor tracks, with the anchors' depths bundle-adjusted:
    {"tracks", "visible", "X", "res"} (res: solve_poses's dict). lenient: with fewer usable
    anchors at the placement frame than PnP needs, P1 is held everywhere (flag 2) instead of
    an error (the joint estimate's landmark terms then carry the clip)."""
    import numpy as np

    from stages.geometry._pose import PoseError, solve_poses

    K = np.asarray(camera["K"][:], dtype=np.float64)
    X, P1, f0 = place["anchors_obj"][:], place["pose"][:], int(place.attrs["frame"])
    tracks, visible = track["tracks"][:], track["visible"][:].astype(bool)
    if lenient and int(visible[f0].sum()) < cfg.min_inliers:
        log(f"{int(visible[f0].sum())} anchors at the placement frame: too few for PnP, the "
            f"pose rests on the landmarks")
        return _held(X, tracks, visible, P1, f0)

    def solve(tracks, visible, X):
        try:
            return solve_poses(X, tracks, visible, K, ref_frame=f0, ref_pose=P1,
                               ransac_px=cfg.ransac_px, min_inliers=cfg.min_inliers,
                               confidence=cfg.confidence, iters=cfg.iters)
        except PoseError as e:
            raise ValueError(f"pose: {e}") from None

    if memo is not None:        # three solves of the clip, ~0.3 s each: one memo entry each
        plain, names = solve, ("poses", "inliers", "inlier_mask", "reproj_px", "flag", "usable")

        def solve(tracks, visible, X):
            what = ["solve-poses", X, tracks, visible, K, f0, P1, cfg.ransac_px,
                    cfg.min_inliers, cfg.confidence, cfg.iters]
            got = memo(what, lambda: tuple(plain(tracks, visible, X)[k] for k in names))
            return dict(zip(names, got))

    res = solve(tracks, visible, X)
    if cfg.refine:
        tracks, visible = _refined(cfg, camera, place, K, X, P1, f0, res["poses"], progress,
                                   memo)
        res = solve(tracks, visible, X)
        if cfg.bundle:
            from stages.geometry._bundle import refine_depths
            from stages.geometry._pose import lift

            a = place["anchors"][:]
            d0 = X @ P1[2, :3] + P1[2, 3]
            use = visible & res["inlier_mask"]

            def bundle():
                said: list[str] = []
                d, _ = refine_depths(K, P1, a, d0, tracks, use, res["poses"], f0,
                                     sigma_d=cfg.bundle_sigma, log=said.append)
                return d, np.array(said, dtype=str)

            if memo is None:
                d, said = bundle()
            else:
                d, said = memo(["bundle", K, P1, a, d0, tracks, use, res["poses"], f0,
                                cfg.bundle_sigma], bundle)
            for line in said:
                log(str(line))
            X = lift(a, d, K, P1)
            res = solve(tracks, visible, X)
    return {"tracks": tracks, "visible": visible, "X": X, "res": res}


def _outputs(p: dict, poses, confidence, shown, attrs: dict) -> dict:
    import numpy as np

    res = p["res"]
    rp = res["reproj_px"]
    return {"tracks": p["tracks"].astype(np.float32), "visible": p["visible"].astype(np.uint8),
            "anchors_obj": p["X"], "poses": poses, "raw_poses": res["poses"],
            "inliers": res["inliers"].astype(np.int32),
            "inlier_mask": res["inlier_mask"].astype(np.uint8),
            "reproj_px": rp.astype(np.float32), "flag": res["flag"].astype(np.uint8),
            "confidence": np.asarray(confidence, np.float32),
            "shown": np.asarray(shown, np.float32),
            "attrs": {"flagged": int(np.sum(res["flag"] != 0)),
                      "median_reproj_px": float(np.nanmedian(rp)) if np.isfinite(rp).any()
                      else None,
                      "median_inliers": float(np.median(res["inliers"])), **attrs}}


# The precision of the poses (see dag.stage's settle): below it a rerun keeps the previous
# values, so that an edit of one frame does not move every frame's pose in its last digits
# (the solvers stop at steps under 1e-7 rad / m, the LK refinement at 0.005 px).
SETTLE = {"poses": 1e-6, "raw_poses": 1e-6, "anchors_obj": 1e-6, "tracks": 5e-3,
          "reproj_px": 5e-3, "confidence": 1e-4, "shown": 1e-4, "attrs": 1e-4}


@stage("pose", impl="pnp", config=PnpCfg, outputs=POSES,
       inputs={"track": "track", "place": "place", "camera": "camera"}, settle=SETTLE,
       version=2)
def pose_pnp(track, place, camera, *, cfg: PnpCfg, log, progress, memo=None) -> dict:
    """PnP + RANSAC per frame, interpolation of failed frames, bilateral smoothing."""
    import numpy as np

    from stages.geometry._pose import bilateral_filter
    from stages.geometry._safe import pnp_confidence, shown_weights

    p = _pnp(cfg, track, place, camera, log, progress, memo=memo)
    raw, flag = p["res"]["poses"], p["res"]["flag"]
    poses = raw
    if cfg.smooth:
        w = np.where(flag == 0, 1.0, cfg.flagged_weight)
        poses = bilateral_filter(raw, sigma_t=cfg.sigma_t, sigma_trans=cfg.sigma_trans,
                                 sigma_rot_deg=cfg.sigma_rot_deg, weights=w)
    n_bad = int(np.sum(flag != 0))
    if n_bad:
        log(f"{n_bad} of {len(flag)} frames had too few PnP inliers and were interpolated or "
            f"held (see pose.flag)")
    conf, why = pnp_confidence(flag)
    shown, hidden = shown_weights(conf, why, cfg.on_lost, cfg.min_confidence, cfg.fade, log)
    return _outputs(p, poses, conf, shown, {"hidden": hidden})


class JointCfg(PnpCfg):
    landmarks: bool = Field(True, description="use the landmark stage's wrist, forearm axis, "
                                              "width and hand plane")
    sigma_px: float = Field(2.0, gt=0, description="anchor reprojection noise, px")
    sigma_wrist_px: float = Field(0.12, gt=0, description="wrist-centre noise, wrist widths")
    sigma_axis_deg: float = Field(8.0, gt=0, description="forearm-axis noise, degrees")
    sigma_width: float = Field(0.08, gt=0, description="arm-width noise (log ratio)")
    sigma_roll_deg: float = Field(20.0, gt=0, description="hand-plane roll noise, degrees")
    sigma_acc_m: float = Field(0.001, gt=0, description="constant-velocity prior, m/frame^2")
    sigma_acc_deg: float = Field(0.3, gt=0, description="constant-velocity prior, "
                                                        "degrees/frame^2")
    sigma_pitch_deg: float | None = Field(40.0, gt=0, description="the forearm's tilt out of "
                                          "the image plane against the hand's own tilt in the "
                                          "3D hand landmarks (null: off; the hand tilts less "
                                          "than the forearm where the wrist bends)")
    max_center_widths: float = Field(1.0, gt=0, description="a frame whose wrist-centre "
                                     "disagrees with the landmarks by more wrist widths is "
                                     "not supported")
    max_axis_deg: float = Field(25.0, gt=0, description="... or whose axis disagrees by more")
    min_skin: float = Field(0.35, ge=0, le=1, description="least share of skin colour (the "
                            "hands' own, from the landmarks) where the bracelet sits; below: "
                            "the wrist is covered (a sleeve) and the bracelet hidden; 0: off")
    redetect: bool = Field(True, description="find anchors again where the tracked set thins "
                                             "and solve once more with them")
    redetect_below: int = Field(12, ge=0, description="... fewer supporting anchors than this")
    redetect_every: int = Field(10, ge=1, description="frames between re-detections")
    redetect_span: int = Field(12, ge=1, description="frames a new anchor is tracked each way")


def _inputs_joint(c) -> dict:
    base = {"track": "track", "place": "place", "camera": "camera"}
    return {**base, "landmarks": "landmarks"} if c.landmarks else base


@stage("pose", impl="joint", config=JointCfg, outputs=POSES, inputs=_inputs_joint,
       settle=SETTLE, default=True, version=1)
def pose_joint(track, place, camera, landmarks=None, *, cfg: JointCfg, log, progress,
               memo=None) -> dict:
    """Whole-clip robust least squares on SE(3): anchors, landmarks, constant velocity."""
    from stages.geometry._safe import joint_pose

    p = _pnp(cfg, track, place, camera, log, progress, lenient=True, memo=memo)
    poses, conf, why, attrs = joint_pose(cfg, p, place, camera, landmarks, log, memo=memo)
    from stages.geometry._safe import shown_weights

    shown, hidden = shown_weights(conf, why, cfg.on_lost, cfg.min_confidence, cfg.fade, log)
    return _outputs(p, poses, conf, shown, {"hidden": hidden, **attrs})


def _refined(cfg: PnpCfg, camera, place, K, X, P1, f0, guesses, progress, memo=None):
    """Anchor tracks re-measured against the placement frame (stages/geometry/_refine.py)."""
    from stages.common.frames import FrameCache, frame_keys
    from stages.common.proxy import cylinder_hits
    from stages.geometry._pose import lift
    from stages.geometry._refine import refine_tracks

    px = place.attrs["proxy"]
    r, zr = float(px["radius"]), tuple(px["z_range"])
    a = place["anchors"][:]
    Y = lift(a, cylinder_hits(K, P1, r, zr, a), K, P1)
    frames = camera["frames"]
    seq, Kw = FrameCache(frames), K
    H, W = frames.shape[1:3]
    small = None
    if cfg.work_side is not None and max(H, W) > cfg.work_side:
        # at the tracker's working resolution: window and high-pass sizes are its pixels
        from stages.common.camera import scale_intrinsics
        from stages.common.frames import Resized

        small = Resized(seq, cfg.work_side / max(H, W))
        seq, Kw = small, scale_intrinsics(K, (W, H), small.size)
    tr, vis = refine_tracks(seq, f0, Kw, P1, X, Y, r, zr, fallback=guesses,
                            highpass=cfg.highpass, win=cfg.win | 1, iters=cfg.refine_iters,
                            ransac_px=cfg.ransac_px, min_inliers=cfg.min_inliers,
                            progress=progress(frames.shape[0], "refine"), memo=memo,
                            frame_keys=frame_keys(camera) if memo is not None else None)
    if small is not None:
        tr = small.to_full(tr)
    return tr, vis
