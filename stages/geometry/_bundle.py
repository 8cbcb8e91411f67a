"""Anchor depths refined from the motion itself (a small bundle adjustment).

The anchors are lifted to 3-D once, at the placement frame, with a depth that may be only
approximately right: the forearm proxy is a cylinder, a real forearm tapers. A depth error that
varies along the arm is a tilt of the anchor cloud, and PnP turns it into a rotation error that
grows as the arm turns. The tracked frames see the anchors from other directions (parallax), so
each anchor's depth along its placement-frame ray can be estimated jointly with the poses:

    min over d_i, P_t (t != ref)   sum_t,i rho(|pi(P_t P_ref^-1 d_i r_i) - x_t,i|^2)
                                   + sum_i ((d_i - d0_i) / sigma_d)^2

r_i = K^-1 [x_ref,i, 1] (so d_i is the camera z at the placement frame), P_ref fixed (the
user's placement), rho a Huber loss (1 px), d0 the lifted depth. Monocular motion cannot tell
the scale of the anchor cloud; the prior keeps it where the lift put it, while the shape (the
taper) comes from the motion.
"""

from __future__ import annotations

import numpy as np


def refine_depths(K, P_ref, ref_px, depth0, tracks, use, poses0, ref_frame: int, *,
                  sigma_d: float = 0.003, f_scale: float = 1.0, max_nfev: int = 50,
                  log=None):
    """(depth f64[P] m, poses f64[T,4,4]) after the joint refinement.

    K f64[3,3]; P_ref f64[4,4]; ref_px f[P,2] anchors at the placement frame; depth0 f[P] their
    initial camera z there; tracks f32[T,P,2]; use bool[T,P] observations to fit (visible PnP
    inliers); poses0 f64[T,4,4] initial poses. Frames without observations keep their pose.
    """
    import cv2
    from scipy.optimize import least_squares
    from scipy.sparse import lil_matrix
    from scipy.spatial.transform import Rotation

    from stages.common.camera import pixel_rays

    K = np.asarray(K, np.float64)
    Pn = len(depth0)
    rays = pixel_rays(K, ref_px)
    Pinv = np.linalg.inv(P_ref)
    use = np.asarray(use, bool) & np.isfinite(tracks).all(-1)
    use[ref_frame] = False
    frames = [t for t in range(len(poses0)) if t != ref_frame and use[t].sum() >= 6]
    if not frames:
        return np.asarray(depth0, np.float64), np.asarray(poses0, np.float64)
    ti, pi = np.nonzero(use[frames])           # observation -> (frame slot, anchor)
    obs = tracks[np.asarray(frames)[ti], pi].astype(np.float64)
    nf = len(frames)
    x0 = np.concatenate([np.concatenate([cv2.Rodrigues(poses0[t][:3, :3])[0].ravel(),
                                         poses0[t][:3, 3]]) for t in frames]
                        + [np.asarray(depth0, np.float64)])

    def unpack(x):
        cam = x[:6 * nf].reshape(nf, 6)
        return cam, x[6 * nf:]

    def residuals(x):
        cam, d = unpack(x)
        Xo = (d[:, None] * rays) @ Pinv[:3, :3].T + Pinv[:3, 3]      # anchors, bracelet frame
        R = Rotation.from_rotvec(cam[:, :3]).as_matrix()              # [nf,3,3]
        Xc = np.einsum("nij,nj->ni", R[ti], Xo[pi]) + cam[ti, 3:]
        z = np.maximum(Xc[:, 2], 1e-6)
        uv = np.stack([K[0, 0] * Xc[:, 0] / z + K[0, 2], K[1, 1] * Xc[:, 1] / z + K[1, 2]], 1)
        r_img = (uv - obs).ravel()
        return np.concatenate([r_img, (d - depth0) / sigma_d * f_scale])

    m = 2 * len(ti) + Pn
    sp = lil_matrix((m, 6 * nf + Pn), dtype=np.int8)
    rows = np.arange(len(ti))
    for j in range(6):
        sp[2 * rows, 6 * ti + j] = 1
        sp[2 * rows + 1, 6 * ti + j] = 1
    sp[2 * rows, 6 * nf + pi] = 1
    sp[2 * rows + 1, 6 * nf + pi] = 1
    sp[2 * len(ti) + np.arange(Pn), 6 * nf + np.arange(Pn)] = 1
    sol = least_squares(residuals, x0, jac_sparsity=sp, loss="huber", f_scale=f_scale,
                        x_scale="jac", max_nfev=max_nfev, method="trf",
                        # lsmr's default tolerances solve the trust-region step too loosely
                        # here: the demo then stalled at max_nfev with 2.4 deg pose error
                        # instead of converging in 6 evaluations to 0.86 deg
                        tr_options={"atol": 1e-12, "btol": 1e-12, "maxiter": 5000})
    if sol.status == 0 and log is not None:
        log(f"the anchor-depth bundle adjustment stopped after {sol.nfev} evaluations "
            "without converging")
    cam, d = unpack(sol.x)
    poses = np.array(poses0, np.float64, copy=True)
    for k, t in enumerate(frames):
        poses[t][:3, :3] = cv2.Rodrigues(cam[k, :3])[0]
        poses[t][:3, 3] = cam[k, 3:]
    return d, poses
