"""Per-frame bracelet pose from the tracked anchors (supplement Sec. A): PnP with RANSAC
(OpenCV SQPnP) refined by Levenberg-Marquardt on the inliers, failed frames interpolated and
flagged, then the bilateral filter on translation and sign-aligned quaternions."""

from __future__ import annotations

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
         "flag": "u8[T] 0 solved, 1 interpolated, 2 held from the nearest solved frame"}


class PnpCfg(StageConfig):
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
    bundle: bool = Field(True, description="refine the anchors' depths jointly with the poses")
    bundle_sigma: float = Field(0.003, gt=0, description="prior std-dev of the lifted depths, m")


@stage("pose", impl="pnp", config=PnpCfg, outputs=POSES,
       inputs={"track": "track", "place": "place", "camera": "camera"}, default=True, version=1)
def pose_pnp(track, place, camera, *, cfg: PnpCfg, log, progress) -> dict:
    """PnP + RANSAC per frame, interpolation of failed frames, bilateral smoothing."""
    import numpy as np

    from stages.geometry._pose import PoseError, bilateral_filter, solve_poses

    K = np.asarray(camera["K"][:], dtype=np.float64)
    X, P1, f0 = place["anchors_obj"][:], place["pose"][:], int(place.attrs["frame"])

    def solve(tracks, visible, X):
        try:
            return solve_poses(X, tracks, visible, K, ref_frame=f0, ref_pose=P1,
                               ransac_px=cfg.ransac_px, min_inliers=cfg.min_inliers,
                               confidence=cfg.confidence, iters=cfg.iters)
        except PoseError as e:
            raise ValueError(f"pose: {e}") from None

    tracks, visible = track["tracks"][:], track["visible"][:].astype(bool)
    res = solve(tracks, visible, X)
    if cfg.refine:
        tracks, visible = _refined(cfg, camera, place, K, X, P1, f0, res["poses"], progress)
        res = solve(tracks, visible, X)
        if cfg.bundle:
            from stages.geometry._bundle import refine_depths
            from stages.geometry._pose import lift

            a = place["anchors"][:]
            d0 = X @ P1[2, :3] + P1[2, 3]
            d, _ = refine_depths(K, P1, a, d0, tracks, visible & res["inlier_mask"],
                                 res["poses"], f0, sigma_d=cfg.bundle_sigma, log=log)
            X = lift(a, d, K, P1)
            res = solve(tracks, visible, X)
    raw, flag = res["poses"], res["flag"]
    poses = raw
    if cfg.smooth:
        w = np.where(flag == 0, 1.0, cfg.flagged_weight)
        poses = bilateral_filter(raw, sigma_t=cfg.sigma_t, sigma_trans=cfg.sigma_trans,
                                 sigma_rot_deg=cfg.sigma_rot_deg, weights=w)
    n_bad = int(np.sum(flag != 0))
    if n_bad:
        log(f"{n_bad} of {len(flag)} frames had too few PnP inliers and were interpolated or "
            f"held (see pose.flag)")
    rp = res["reproj_px"]
    return {"tracks": tracks.astype(np.float32), "visible": visible.astype(np.uint8),
            "anchors_obj": X,
            "poses": poses, "raw_poses": raw, "inliers": res["inliers"].astype(np.int32),
            "inlier_mask": res["inlier_mask"].astype(np.uint8), "reproj_px": rp.astype(np.float32),
            "flag": flag.astype(np.uint8),
            "attrs": {"flagged": n_bad,
                      "median_reproj_px": float(np.nanmedian(rp)) if np.isfinite(rp).any()
                      else None,
                      "median_inliers": float(np.median(res["inliers"]))}}


def _refined(cfg: PnpCfg, camera, place, K, X, P1, f0, guesses, progress):
    """Anchor tracks re-measured against the placement frame (stages/geometry/_refine.py)."""
    from stages.common.frames import FrameCache
    from stages.common.proxy import cylinder_hits
    from stages.geometry._pose import lift
    from stages.geometry._refine import refine_tracks

    px = place.attrs["proxy"]
    r, zr = float(px["radius"]), tuple(px["z_range"])
    a = place["anchors"][:]
    Y = lift(a, cylinder_hits(K, P1, r, zr, a), K, P1)
    frames = camera["frames"]
    return refine_tracks(FrameCache(frames), f0, K, P1, X, Y, r, zr, fallback=guesses,
                         highpass=cfg.highpass, win=cfg.win | 1, iters=cfg.refine_iters,
                         ransac_px=cfg.ransac_px, min_inliers=cfg.min_inliers,
                         progress=progress(frames.shape[0], "refine"))
