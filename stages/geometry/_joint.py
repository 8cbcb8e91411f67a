"""Whole-clip bracelet pose: one robust least-squares problem over every frame's pose.

Per-frame PnP followed by filtering (:mod:`stages.geometry._pose`) decides each frame alone,
so a near-planar or sparse anchor set can flip the tilt or pop the scale for one frame before
the filter ever sees it. :func:`estimate_poses` instead minimises, over all T poses at once,

    sum_k rho(c_k * |r_k / sigma_k|^2)

where each residual r_k is one of these terms (every residual is divided by its sigma, the
robust loss ``rho`` is applied to all, a confidence c_k in 0..1 multiplies the squared
residual, i.e. the residual is scaled by sqrt(c_k); NaN observations are dropped):

* anchors: ``pi(K P_t X_i) - x_{t,i}`` (px / sigma_px) for visible, finite tracks;
* wrist: ``pi(K P_t wrist_obj) - wrist_px[t]`` (px / sigma_wrist_px), weight wrist_conf;
* forearm axis: the signed image angle ``atan2(d x a, d . a)`` between the projected object -z
  direction ``d = pi(P_t (-0.05 z)) - pi(P_t 0)`` (toward the elbow) and the observed direction
  ``a = axis_px[t]`` (directed; rad / sigma_axis), weight axis_conf;
* width: ``log(w_pred / width_px[t]) / sigma_width`` with ``w_pred = 2 fx radius / z_t``, z_t
  the camera z-depth of the bracelet centre: the apparent diameter of a cylinder of ``radius``
  seen side-on (for a centre on the optical axis the exact silhouette, 2 f r / sqrt(z^2 - r^2),
  differs by < 0.5 % at 0.3 m for r = 3 cm; off-axis obliquity and the foreshortening of an axis
  pointing at the camera are ignored);
  it fixes depth and scale;
* roll: the hand-plane normal in the object frame ``R_t^T n_t`` against ``palm_normal_obj``,
  only the signed angle between their xy projections (rotation about object z; rad /
  sigma_roll), weight palm_conf;
* motion prior (constant velocity), every consecutive triple: ``t_{t+1} - 2 t_t + t_{t-1}``
  (m / sigma_acc_m) and ``log(R_t^T R_{t+1}) - log(R_{t-1}^T R_t)`` (deg / sigma_acc_deg);
* reference: ``ref_frame``'s pose is held at ``ref_pose`` exactly (default), or tied to it by
  a soft prior when ``ref_sigma=(m, deg)`` is given;
* tilt (optional): the axis's tilt out of the image plane (:func:`pitch_deg`) against an
  observed ``pitch_deg[t]`` (deg / sigma_pitch_deg), weight pitch_conf: the hand's own tilt in
  MediaPipe's 3D hand landmarks, the one single-view cue for it besides the anchors;
* a weak prior toward ``init`` (camera-frame rotation vector of ``R_t init_t^T`` in deg /
  sigma_init_deg, default 90, and ``t_t - init_t`` in m / sigma_init_m, default 0.1): it only
  holds directions nothing else observes (without it, landmark-only clips let the forearm's
  out-of-image-plane tilt drift freely, since the constant-velocity prior does not penalise a
  steady drift); ``None`` for both disables it.

Parametrisation: frame t is ``R_t = Exp(w_t) R0_t``, ``t_t = t0_t + v_t`` with (w_t, v_t) in
R^6 and ``P0_t = init[t]``; i.e. a rotation about the bracelet's own centre plus a shift of the
centre, the SO(3) x R^3 form of ``exp(xi) init`` . It is chosen over the SE(3) exponential at
the camera origin because rotation and translation are then decoupled (rotating about the
camera origin swings a bracelet 0.5 m away by 9 mm per degree), which keeps the normal
equations well conditioned.

Solver (default ``solver="lm"``): Levenberg-Marquardt with iteratively reweighted robust loss
(weights rho'(r^2), the loss applied to every residual) and a direct sparse LU solve
(``scipy.sparse.linalg.splu``) of the normal equations, which are banded (a frame couples to
at most two neighbours through the prior). The Jacobian is sparse and mixed: analytic for the
anchor reprojections (the bulk of the rows), central differences for the landmark terms
(every frame perturbed at once, since their rows depend on one frame) and forward differences
with frames coloured mod 3 for the motion prior; the linearisation point is rebased after
every accepted step. Why not ``least_squares(method="trf", jac_sparsity=...)``: that is
implemented too (``solver="scipy"``, same residuals, Jacobian sparsity given, the sparse
trust-region step by LSMR) and reaches the same minimum, but measured 10-20x slower (about
87 ms/frame on 400 frames x 150 anchors: ~18 full residual evaluations per finite-difference
Jacobian and ~100 iterations because the inexact LSMR steps converge slowly), against ~3-6 ms
per frame for "lm" (one core, ~15 function evaluations), well under the 20 ms/frame target.

After a first solve, anchors whose reprojection error exceeds ``reject_px`` are dropped and the
problem is solved again from there (soft_l1 is not redescending: gross outliers would otherwise
bias the pose a little). Long clips can be cut into overlapping windows (``window``/``overlap``)
solved in order, each warm-started from its predecessor in the overlap and blended with it
there (weights ramping linearly; translation linear, rotation geodesic); not needed for speed
at 400 frames (the full problem is faster), but it bounds memory on very long clips.

Conventions
* Camera: OpenCV (x right, y down, z forward); K f64[3,3] px with integer pixel centres; points
  are (x, y) = (column, row) px.
* Poses are f64[4,4] rigid bracelet(object)-to-camera matrices, metres: ``X_cam = R X_obj + t``.
  Object frame: origin at the bracelet centre on the forearm axis, +z along the forearm toward
  the hand (-z toward the elbow), x / y span the cross-section.
* Fixed letters: T frames, P anchors.

What is observable: anchors (>= 4 well spread) fix the whole pose. The landmark terms alone
(wrist, axis, width) fix the image position of the wrist point, the image direction of the
forearm and the depth: 4 of 6 degrees of freedom per frame. The roll about the forearm is fixed
only by the palm normal; the out-of-image-plane tilt of the forearm only weakly (a tilt about
the wrist point moves the centre's depth by the wrist's 2 cm offset times the angle, seen by
the width term: 1 % width noise ~ 5 mm ~ 15 deg of tilt per frame) and is otherwise carried by
the motion prior from frames (or the reference) that do observe it and held by the init prior.

Every problem a caller can cause raises :class:`JointError` (a ``ValueError``) with one line.
``scipy`` is imported inside functions so importing this module is cheap.
"""

from __future__ import annotations

import math
import time

import numpy as np

from stages.common.camera import check_K, check_pose

LOSSES = ("linear", "soft_l1", "huber", "cauchy", "arctan")
AXIS_LEN = 0.05     # m: the axis term projects the centre and centre - AXIS_LEN * z


class JointError(ValueError):
    """A joint-pose input problem the caller can fix (bad shape, bad option, nothing to fit)."""


# ----------------------------------------------------------------------------- checks
def _arr(x, shape: tuple, name: str, dtype=np.float64) -> np.ndarray:
    """``x`` as ``dtype`` with ``shape`` (None = any size) or JointError naming both shapes."""
    try:
        a = np.asarray(x, dtype=dtype)
    except (TypeError, ValueError):
        raise JointError(f"{name}: expected an array of numbers") from None
    if a.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, a.shape)):
        want = "(" + ", ".join("?" if s is None else str(s) for s in shape) + ")"
        raise JointError(f"{name}: expected shape {want}, got {tuple(a.shape)}")
    return a


def _conf(c, t_n: int, name: str) -> np.ndarray:
    """Per-frame confidence f64[T] in 0..1 (None -> ones; NaN -> 0)."""
    if c is None:
        return np.ones(t_n)
    a = _arr(c, (t_n,), name)
    a = np.where(np.isfinite(a), a, 0.0)
    if (a < 0).any() or (a > 1).any():
        raise JointError(f"{name}: expected values in 0..1")
    return a


def _positive(**kw) -> None:
    for k, v in kw.items():
        if not (isinstance(v, (int, float, np.floating, np.integer)) and math.isfinite(v)
                and v > 0):
            raise JointError(f"{k}: expected a finite number > 0, got {v!r}")


# ----------------------------------------------------------------------------- SO(3)
def _skew(w: np.ndarray) -> np.ndarray:
    z = np.zeros(w.shape[:-1])
    return np.stack([np.stack([z, -w[..., 2], w[..., 1]], -1),
                     np.stack([w[..., 2], z, -w[..., 0]], -1),
                     np.stack([-w[..., 1], w[..., 0], z], -1)], -2)


def _exp(w: np.ndarray) -> np.ndarray:
    """Rotation matrices f64[...,3,3] of rotation vectors w f64[...,3] (rad), Rodrigues."""
    th2 = np.sum(w * w, axis=-1)
    th = np.sqrt(th2)
    small = th < 1e-6
    ts = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th2 / 6.0, np.sin(ts) / ts)
    b = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(ts)) / (ts * ts))
    W = _skew(w)
    return np.eye(3) + a[..., None, None] * W + b[..., None, None] * (W @ W)


def _log(R: np.ndarray) -> np.ndarray:
    """Rotation vectors f64[...,3] (rad) of rotations R f64[...,3,3] (angles < pi)."""
    v = 0.5 * np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                        R[..., 1, 0] - R[..., 0, 1]], axis=-1)
    s = np.linalg.norm(v, axis=-1)
    c = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    th = np.arctan2(s, c)
    small = s < 1e-9
    f = np.where(small, 1.0 + th * th / 6.0, th / np.where(small, 1.0, s))
    return v * f[..., None]


def _angle_deg(Ra, Rb) -> np.ndarray:
    return np.degrees(np.linalg.norm(_log(np.swapaxes(Ra, -1, -2) @ Rb), axis=-1))


def _interp_pose(Pa: np.ndarray, Pb: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Poses f64[N,4,4] from Pa toward Pb by s f[N] in 0..1 (linear t, geodesic R)."""
    out = np.tile(np.eye(4), (len(s), 1, 1))
    d = _log(np.swapaxes(Pa[:, :3, :3], -1, -2) @ Pb[:, :3, :3])
    out[:, :3, :3] = Pa[:, :3, :3] @ _exp(d * s[:, None])
    out[:, :3, 3] = (1 - s[:, None]) * Pa[:, :3, 3] + s[:, None] * Pb[:, :3, 3]
    return out


def _project_cam(K: np.ndarray, Xc: np.ndarray) -> np.ndarray:
    """Pinhole projection of camera points f[...,3]; depth clamped to 1e-6 m (stays finite)."""
    z = np.maximum(Xc[..., 2], 1e-6)
    x, y = Xc[..., 0] / z, Xc[..., 1] / z
    return np.stack([K[0, 0] * x + K[0, 1] * y + K[0, 2], K[1, 1] * y + K[1, 2]], axis=-1)


def pitch_deg(z: np.ndarray, t: np.ndarray) -> np.ndarray:
    """f64[...]: the tilt out of the image plane of the unit camera-frame direction z f[...,3]
    (the bracelet's +z, toward the hand: ``R[..., :, 2]``) at the point t f[...,3], degrees, the
    hand end toward the camera positive (place's pitch_deg): minus the angle between z and the
    plane normal to the viewing ray through t."""
    ray = t / np.maximum(np.linalg.norm(t, axis=-1, keepdims=True), 1e-12)
    s = np.clip(np.sum(z * ray, axis=-1), -1.0, 1.0)
    return -np.degrees(np.arcsin(s))


def _signed_angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Signed angle (rad) from 2-D vectors a to b, f[...,2] -> f[...]."""
    return np.arctan2(a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0],
                      a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1])


# ----------------------------------------------------------------------------- the problem
class _Problem:
    """One window of frames: data arrays, residual function, sparsity, per-frame errors."""

    def __init__(self, K, init, d: dict, frames: np.ndarray, fixed: dict | None,
                 anchor_keep: np.ndarray | None, orig: np.ndarray | None = None):
        self.K, self.d = K, d
        orig = init if orig is None else orig          # the caller's init (the weak prior)
        self.Ri, self.ti = orig[:, :3, :3].copy(), orig[:, :3, 3].copy()
        self.frames = frames                       # global frame indices of this window
        n = len(frames)
        self.n = n
        self.R0 = init[:, :3, :3].copy()
        self.t0 = init[:, :3, 3].copy()
        self.fixed = fixed                         # {"local": i, "pose": f64[4,4]} or None
        free = np.ones(n, bool)
        if fixed is not None:
            free[fixed["local"]] = False
            self.R0[fixed["local"]] = fixed["pose"][:3, :3]
            self.t0[fixed["local"]] = fixed["pose"][:3, 3]
        self.free = np.flatnonzero(free)
        self.col = np.full(n, -1)
        self.col[self.free] = np.arange(len(self.free))
        # anchors: flat observation list (frame-local index, anchor index)
        if d["tracks"] is not None:
            use = d["usable"][frames]
            if anchor_keep is not None:
                use = use & anchor_keep
            self.ai, self.aj = np.nonzero(use)
            self.auv = d["tracks"][frames][self.ai, self.aj].astype(np.float64)
            self.aX = d["anchors"][self.aj]
        else:
            self.ai = self.aj = np.zeros(0, int)
            self.auv, self.aX = np.zeros((0, 2)), np.zeros((0, 3))

        def sel(key, conf_key, ok_key):
            if d[key] is None:
                return np.zeros(0, int), np.zeros(0)
            idx = np.flatnonzero(d[ok_key][frames] & (d[conf_key][frames] > 0))
            return idx, np.sqrt(d[conf_key][frames][idx])

        self.wi, self.ww = sel("wrist_px", "wrist_conf", "wrist_ok")
        self.xi, self.xw = sel("axis_px", "axis_conf", "axis_ok")
        self.di, self.dw = sel("width_px", "width_conf", "width_ok")
        self.ri, self.rw = sel("palm_normal", "palm_conf", "palm_ok")
        self.pi, self.pw = sel("pitch_deg", "pitch_conf", "pitch_ok")
        self.triples = np.arange(1, n - 1) if n >= 3 else np.zeros(0, int)
        self.init_prior = d["sigma_init"] is not None and len(self.free) > 0
        self.ref_soft = d["ref_soft"] if (fixed is None and d["ref_local"] is not None
                                          and d["ref_local"](frames) is not None) else None

    # -- poses from parameters
    def poses(self, x: np.ndarray):
        xi = np.zeros((self.n, 6))
        xi[self.free] = x.reshape(-1, 6)
        R = _exp(xi[:, :3]) @ self.R0
        t = self.t0 + xi[:, 3:]
        return R, t

    def pose_matrices(self, x: np.ndarray) -> np.ndarray:
        R, t = self.poses(x)
        out = np.tile(np.eye(4), (self.n, 1, 1))
        out[:, :3, :3], out[:, :3, 3] = R, t
        return out

    # -- raw (unweighted, unwhitened) errors of each term
    def errors(self, R, t, anchors: bool = True) -> dict:
        d, K = self.d, self.K
        e = {}
        if anchors and len(self.ai):
            Xc = np.einsum("nij,nj->ni", R[self.ai], self.aX) + t[self.ai]
            e["anchor"] = _project_cam(K, Xc) - self.auv
        if len(self.wi):
            i = self.wi
            Xc = R[i] @ d["wrist_obj"] + t[i]
            e["wrist"] = _project_cam(K, Xc) - d["wrist_px"][self.frames[i]]
        if len(self.xi):
            i = self.xi
            c = _project_cam(K, t[i])
            el = _project_cam(K, t[i] - AXIS_LEN * R[i][:, :, 2])
            e["axis"] = _signed_angle(el - c, d["axis_px"][self.frames[i]])
        if len(self.di):
            i = self.di
            pred = 2.0 * K[0, 0] * d["radius"] / np.maximum(t[i, 2], 1e-6)
            e["width"] = np.log(pred / d["width_px"][self.frames[i]])
        if len(self.ri):
            i = self.ri
            n_obj = np.einsum("nji,nj->ni", R[i], d["palm_normal"][self.frames[i]])
            e["roll"] = _signed_angle(n_obj[:, :2], d["palm_obj"][None, :2])
        if len(self.pi):
            i = self.pi
            e["pitch"] = pitch_deg(R[i][:, :, 2], t[i]) - d["pitch_deg"][self.frames[i]]
        return e

    # -- whitened residual blocks
    def anchor_res(self, R, t) -> np.ndarray:
        """f64[2N] anchor residuals (px / sigma_px), rows (x, y) per observation."""
        if not len(self.ai):
            return np.zeros(0)
        Xc = np.einsum("nij,nj->ni", R[self.ai], self.aX) + t[self.ai]
        return ((_project_cam(self.K, Xc) - self.auv) / self.d["sigma_px"]).ravel()

    def anchor_jac(self, R, t):
        """Analytic Jacobian of :meth:`anchor_res` w.r.t. (w, v) of each row's frame at x = 0:
        f64[2N,6] (left rotation perturbation: d(Exp(w) y)/dw = -[y]x)."""
        K = self.K
        y = np.einsum("nij,nj->ni", R[self.ai], self.aX)
        Xc = y + t[self.ai]
        z = np.maximum(Xc[:, 2], 1e-6)
        du = np.stack([K[0, 0] / z, K[0, 1] / z,
                       -(K[0, 0] * Xc[:, 0] + K[0, 1] * Xc[:, 1]) / z ** 2], -1)
        dv = np.stack([np.zeros_like(z), K[1, 1] / z, -K[1, 1] * Xc[:, 1] / z ** 2], -1)
        D = np.stack([du, dv], 1) / self.d["sigma_px"]          # [N,2,3]
        Jw = -D @ _skew(y)                                      # [N,2,3]
        return np.concatenate([Jw, D], axis=2).reshape(-1, 6)

    def land_res(self, R, t):
        """(f64[m] whitened landmark + soft-reference residuals, int[m] frame of each row)."""
        d = self.d
        e = self.errors(R, t, anchors=False)
        out, fr = [], []
        if "wrist" in e:
            out.append((e["wrist"] * (self.ww / d["sigma_wrist_px"])[:, None]).ravel())
            fr.append(np.repeat(self.wi, 2))
        if "axis" in e:
            out.append(e["axis"] * self.xw / d["sigma_axis"])
            fr.append(self.xi)
        if "width" in e:
            out.append(e["width"] * self.dw / d["sigma_width"])
            fr.append(self.di)
        if "roll" in e:
            out.append(e["roll"] * self.rw / d["sigma_roll"])
            fr.append(self.ri)
        if "pitch" in e:
            out.append(e["pitch"] * self.pw / d["sigma_pitch"])
            fr.append(self.pi)
        if self.ref_soft is not None:
            i = d["ref_local"](self.frames)
            P = d["ref_pose"]
            out.append((t[i] - P[:3, 3]) / self.ref_soft[0])
            out.append(np.degrees(_log(P[:3, :3].T @ R[i])) / self.ref_soft[1])
            fr.append(np.full(6, i))
        if self.init_prior:
            i = self.free
            dw = np.degrees(_log(R[i] @ np.swapaxes(self.Ri[i], -1, -2)))
            dv = t[i] - self.ti[i]
            out.append(np.concatenate([dw / d["sigma_init"][1], dv / d["sigma_init"][0]],
                                      axis=1).ravel())
            fr.append(np.repeat(i, 6))
        if not out:
            return np.zeros(0), np.zeros(0, int)
        return np.concatenate(out), np.concatenate(fr)

    def prior_res(self, R, t) -> np.ndarray:
        """f64[6 (n-2)] constant-velocity residuals: per triple k, 3 translation rows
        (m / sigma_acc_m) then 3 rotation rows (deg / sigma_acc_deg)."""
        if not len(self.triples):
            return np.zeros(0)
        d = self.d
        k = self.triples
        acc_t = t[k + 1] - 2 * t[k] + t[k - 1]
        rel = _log(np.swapaxes(R[:-1], -1, -2) @ R[1:])       # [n-1,3]: log(R_t^T R_{t+1})
        acc_r = np.degrees(rel[1:] - rel[:-1])
        return np.concatenate([acc_t / d["sigma_acc_m"], acc_r / d["sigma_acc_deg"]],
                              axis=1).ravel()

    def residuals(self, x: np.ndarray) -> np.ndarray:
        R, t = self.poses(x)
        return np.concatenate([self.anchor_res(R, t), self.land_res(R, t)[0],
                               self.prior_res(R, t)])

    def _prior_rows(self):
        """(row, frame) dependency pairs of the prior block (3 frames per row)."""
        m = 6 * len(self.triples)
        k = np.repeat(self.triples, 6)
        rows = np.tile(np.arange(m), 3)
        return rows, np.concatenate([k - 1, k, k + 1])

    def sparsity(self):
        """Jacobian sparsity (rows x 6 n_free, scipy sparse) of :meth:`residuals`."""
        from scipy.sparse import coo_matrix

        fl = self.land_res(self.R0, self.t0)[1]
        single = np.concatenate([np.repeat(self.ai, 2), fl])
        pr, pf = self._prior_rows()
        r = np.concatenate([np.arange(len(single)), len(single) + pr])
        f = np.concatenate([single, pf])
        nrow = len(single) + 6 * len(self.triples)
        c = self.col[f]
        keep = c >= 0
        r, c = r[keep], c[keep]
        rr = np.repeat(r, 6)
        cc = (c[:, None] * 6 + np.arange(6)[None]).ravel()
        S = coo_matrix((np.ones(len(rr), np.int8), (rr, cc)), shape=(nrow, 6 * len(self.free)))
        return S.tocsr()

    def jacobian(self, R, t, h: float = 1e-6):
        """Sparse Jacobian (CSR) of the residuals at the poses (R, t), w.r.t. the free frames'
        (w, v) at x = 0: anchors analytic, landmark terms by central differences perturbing
        every frame at once (their rows depend on one frame), the prior by forward differences
        with frames coloured mod 3 (its rows depend on 3 consecutive frames)."""
        from scipy.sparse import coo_matrix

        rows, cols, vals = [], [], []
        nf = len(self.free)
        na = 2 * len(self.ai)
        if na:
            Ja = self.anchor_jac(R, t)
            c = self.col[np.repeat(self.ai, 2)]
            ok = c >= 0
            rows.append(np.repeat(np.flatnonzero(ok), 6))
            cols.append((c[ok][:, None] * 6 + np.arange(6)).ravel())
            vals.append(Ja[ok].ravel())
        r_l, f_l = self.land_res(R, t)
        nl = len(r_l)
        if nl:
            c = self.col[f_l]
            ok = c >= 0
            for j in range(6):
                dp, dm = self._perturb(R, t, j, h, None), self._perturb(R, t, j, -h, None)
                g = (self.land_res(*dp)[0] - self.land_res(*dm)[0]) / (2 * h)
                rows.append(na + np.flatnonzero(ok))
                cols.append(c[ok] * 6 + j)
                vals.append(g[ok])
        r_p = self.prior_res(R, t)
        if len(r_p):
            pr, pf = self._prior_rows()
            for colour in range(3):
                sel = (pf % 3 == colour) & (self.col[pf] >= 0)
                if not sel.any():
                    continue
                for j in range(6):
                    g = (self.prior_res(*self._perturb(R, t, j, h, colour)) - r_p) / h
                    rows.append(na + nl + pr[sel])
                    cols.append(self.col[pf[sel]] * 6 + j)
                    vals.append(g[pr[sel]])
        nrow = na + nl + len(r_p)
        if not rows:
            return coo_matrix((nrow, 6 * nf)).tocsr()
        return coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                          shape=(nrow, 6 * nf)).tocsr()

    def _perturb(self, R, t, j, h, colour):
        """Poses with parameter j (0-2 rotation, 3-5 translation) of every frame (colour None)
        or of the frames f with f % 3 == colour moved by h."""
        sel = np.ones(self.n, bool) if colour is None else (np.arange(self.n) % 3 == colour)
        R2, t2 = R.copy(), t.copy()
        if j < 3:
            w = np.zeros(3)
            w[j] = h
            R2[sel] = _exp(w) @ R[sel]
        else:
            t2[sel, j - 3] += h
        return R2, t2

    def rebase(self, x: np.ndarray) -> None:
        """Fold the update x into R0 / t0 (the linearisation point), so x = 0 again."""
        self.R0, self.t0 = self.poses(x)


# ----------------------------------------------------------------------------- solve
def _rho(z: np.ndarray, loss: str):
    """scipy's robust losses on z = r^2: (rho(z), rho'(z))."""
    if loss == "linear":
        return z, np.ones_like(z)
    if loss == "soft_l1":
        q = np.sqrt(1.0 + z)
        return 2.0 * (q - 1.0), 1.0 / q
    if loss == "huber":
        big = z > 1.0
        sq = np.sqrt(np.where(big, z, 1.0))
        return np.where(big, 2.0 * sq - 1.0, z), np.where(big, 1.0 / sq, 1.0)
    if loss == "cauchy":
        return np.log1p(z), 1.0 / (1.0 + z)
    return np.arctan(z), 1.0 / (1.0 + z * z)               # arctan


def _solve(prob: _Problem, loss: str, max_nfev: int, solver: str):
    """Minimise the window's robust cost. Returns (poses f64[n,4,4], cost, nfev, message)."""
    if len(prob.free) == 0:
        return prob.pose_matrices(np.zeros(0)), 0.0, 0, "no free frames"
    x0 = np.zeros(6 * len(prob.free))
    if solver == "scipy":
        from scipy.optimize import least_squares

        if len(prob.residuals(x0)) == 0:
            return prob.pose_matrices(x0), 0.0, 0, "no residuals"
        res = least_squares(prob.residuals, x0, jac_sparsity=prob.sparsity(), method="trf",
                            loss=loss, f_scale=1.0, max_nfev=max_nfev, xtol=1e-10,
                            ftol=1e-8, gtol=1e-8, tr_solver="lsmr")
        return prob.pose_matrices(res.x), float(res.cost), int(res.nfev), str(res.message)
    return _lm(prob, loss, max_nfev)


def _lm(prob: _Problem, loss: str, max_nfev: int, ftol: float = 1e-10, xtol: float = 1e-7):
    """Levenberg-Marquardt with iteratively reweighted robust loss (IRLS weights rho'(r^2))
    and a direct sparse solve of the (banded) normal equations."""
    from scipy.sparse import diags
    from scipy.sparse.linalg import splu

    def cost_of(R, t):
        r = np.concatenate([prob.anchor_res(R, t), prob.land_res(R, t)[0],
                            prob.prior_res(R, t)])
        return r, 0.5 * float(np.sum(_rho(r * r, loss)[0]))

    R, t = prob.poses(np.zeros(6 * len(prob.free)))
    r, cost = cost_of(R, t)
    nfev, lam, msg = 1, 1e-3, "max_nfev reached"
    if len(r) == 0:
        return prob.pose_matrices(np.zeros(6 * len(prob.free))), 0.0, nfev, "no residuals"
    while nfev < max_nfev:
        J = prob.jacobian(R, t)
        w = _rho(r * r, loss)[1]
        JtW = J.T.multiply(w[None, :]).tocsr()
        A = (JtW @ J).tocsc()
        g = JtW @ r
        dA = A.diagonal()
        if np.max(np.abs(g)) < 1e-10:
            msg = "gradient ~ 0"
            break
        improved = False
        while nfev < max_nfev:
            try:
                lu = splu((A + diags(lam * (dA + 1e-9 * max(dA.max(), 1.0)))).tocsc())
                dx = -lu.solve(g)
            except RuntimeError:
                lam *= 10.0
                continue
            Rn, tn = prob.poses(dx)
            rn, cn = cost_of(Rn, tn)
            nfev += 1
            if np.isfinite(cn) and cn < cost:
                improved = True
                break
            lam *= 4.0
            if lam > 1e12:
                break
        if not improved:
            msg = "no further decrease"
            break
        rel = (cost - cn) / max(cost, 1e-300)
        step = float(np.max(np.abs(dx)))
        prob.rebase(dx)
        R, t, r, cost = Rn, tn, rn, cn
        lam = max(lam / 3.0, 1e-9)
        if rel < ftol:
            msg = "ftol: relative cost decrease below tolerance"
            break
        if step < xtol:
            msg = "xtol: step below tolerance"
            break
    return prob.pose_matrices(np.zeros(6 * len(prob.free))), cost, nfev, msg


def _window_starts(t_n: int, window: int, overlap: int) -> list[int]:
    step = window - overlap
    starts = list(range(0, max(t_n - window, 0) + 1, step))
    if starts[-1] + window < t_n:
        starts.append(t_n - window)
    return starts


def estimate_poses(K, init, *, ref_frame=None, ref_pose=None,
                   anchors_obj=None, tracks=None, visible=None,
                   wrist_px=None, wrist_conf=None, wrist_obj=(0, 0, 0.02),
                   axis_px=None, axis_conf=None,
                   width_px=None, width_conf=None, radius=0.03,
                   palm_normal=None, palm_conf=None, palm_normal_obj=None,
                   sigma_px=2.0, sigma_wrist_px=8.0, sigma_axis_deg=6.0, sigma_width=0.06,
                   sigma_roll_deg=15.0, sigma_acc_m=0.004, sigma_acc_deg=2.0,
                   loss="soft_l1", window=None, overlap=None, max_nfev=100,
                   reject_px=None, ref_sigma=None, sigma_init_m=0.1, sigma_init_deg=90.0,
                   pitch_deg=None, pitch_conf=None, sigma_pitch_deg=20.0, solver="lm",
                   progress=None) -> dict:
    """Jointly estimate all T bracelet poses of a clip (see the module docstring for the terms).

    K: f64[3,3] px. init: f[T,4,4] initial object-to-camera poses (e.g. per-frame PnP, or the
    reference pose repeated); the solution is a local refinement of it.
    ref_frame / ref_pose: the user's placement frame and its f64[4,4] pose, both or neither;
    that frame is held at ref_pose exactly, unless ``ref_sigma=(sigma_m, sigma_deg)`` asks
    for a soft prior instead.
    anchors_obj: f[P,3] object-frame anchors (m; NaN rows unusable). tracks: f[T,P,2] px.
    visible: bool[T,P] (None: every finite track). All three or none.
    wrist_px: f[T,2] px (NaN: none), wrist_conf f[T] 0..1, wrist_obj: the object-frame point
    (m) the wrist observation corresponds to.
    axis_px: f[T,2] image direction of the forearm toward the elbow (any length; NaN / zero
    length: none), axis_conf f[T].
    width_px: f[T] apparent arm width at the bracelet centre (px; NaN / <= 0: none),
    width_conf f[T]; radius: arm radius (m).
    palm_normal: f[T,3] camera-frame hand-plane normal (NaN: none), palm_conf f[T],
    palm_normal_obj: f[3] the same normal in the object frame (required with palm_normal).
    sigma_*: the noise scale of each term (px, px, deg, log-ratio, deg, m, deg).
    loss: scipy's robust loss for every residual (``"soft_l1"``, ``"huber"``, ``"cauchy"``,
    ``"arctan"``, ``"linear"``), f_scale 1 on the whitened residuals.
    window / overlap: solve overlapping windows of ``window`` frames (overlap default
    window // 4, >= 3 recommended) in order and blend them in the overlap; None: one problem.
    max_nfev: function-evaluation limit per solve (Jacobian evaluations not counted).
    reject_px: after a first solve, drop anchor observations with error > reject_px (default
    5 sigma_px) and solve again; 0 disables the second pass.
    sigma_init_m / sigma_init_deg: the weak prior toward init (module docstring); both None
    disables it.
    solver: ``"lm"`` (default; own sparse Levenberg-Marquardt) or ``"scipy"``
    (``least_squares(method="trf", jac_sparsity=...)``, slower, for cross-checking).
    progress: optional callable(done, total) called after each window's solve.

    Returns {"poses": f64[T,4,4], "per_frame": {"anchor_rms_px", "anchor_inliers",
    "wrist_err_px", "axis_err_deg", "width_err", "roll_err_deg"} each f64[T], "cost": float
    (sum over windows of the final robust cost), "nfev": int (total), "message": str (last
    solve's), "sigma_px": float, "seconds": float}. anchor_rms_px: RMS over the inlier anchors
    (error <= 3 sigma_px), each weighted by its robust-loss weight rho'(r^2) (NaN: none);
    anchor_inliers: their count; wrist_err_px, axis_err_deg, roll_err_deg: absolute errors;
    width_err: signed log(pred / observed); NaN where a frame has no such observation (NaN,
    or confidence 0).
    """
    t_start = time.perf_counter()
    k = check_K(K, error=JointError)
    P0 = _arr(init, (None, 4, 4), "init")
    t_n = P0.shape[0]
    if t_n < 1:
        raise JointError("init: no frames (T = 0)")
    for i in range(t_n):
        check_pose(P0[i], f"init[{i}]", error=JointError)
    _positive(sigma_px=sigma_px, sigma_wrist_px=sigma_wrist_px, sigma_axis_deg=sigma_axis_deg,
              sigma_width=sigma_width, sigma_roll_deg=sigma_roll_deg, sigma_acc_m=sigma_acc_m,
              sigma_acc_deg=sigma_acc_deg, radius=radius)
    if solver not in ("lm", "scipy"):
        raise JointError(f"solver: expected 'lm' or 'scipy', got {solver!r}")
    if loss not in LOSSES:
        raise JointError(f"loss: expected one of {', '.join(LOSSES)}, got {loss!r}")
    if isinstance(max_nfev, bool) or not isinstance(max_nfev, (int, np.integer)) \
            or max_nfev < 1:
        raise JointError(f"max_nfev: expected an int >= 1, got {max_nfev!r}")
    d: dict = {"sigma_px": float(sigma_px), "sigma_wrist_px": float(sigma_wrist_px),
               "sigma_axis": math.radians(sigma_axis_deg), "sigma_width": float(sigma_width),
               "sigma_roll": math.radians(sigma_roll_deg), "sigma_acc_m": float(sigma_acc_m),
               "sigma_acc_deg": float(sigma_acc_deg), "radius": float(radius)}

    # reference
    if (ref_frame is None) != (ref_pose is None):
        raise JointError("ref_frame and ref_pose: give both or neither")
    ref_T = None
    if ref_frame is not None:
        if isinstance(ref_frame, bool) or not isinstance(ref_frame, (int, np.integer)) \
                or not 0 <= ref_frame < t_n:
            raise JointError(f"ref_frame: expected an int in 0..{t_n - 1}, got {ref_frame!r}")
        ref_frame = int(ref_frame)
        ref_T = check_pose(ref_pose, "ref_pose", error=JointError)
    d["pitch_deg"] = None
    if pitch_deg is not None:
        pd = _arr(pitch_deg, (t_n,), "pitch_deg")
        if np.any(np.abs(pd[np.isfinite(pd)]) >= 90):
            raise JointError("pitch_deg: expected degrees in (-90, 90) (NaN: none)")
        _positive(sigma_pitch_deg=sigma_pitch_deg)
        d["pitch_deg"], d["sigma_pitch"] = pd, float(sigma_pitch_deg)
        d["pitch_ok"] = np.isfinite(pd)
    d["pitch_conf"] = _conf(pitch_conf, t_n, "pitch_conf")
    d["sigma_init"] = None
    if sigma_init_m is not None or sigma_init_deg is not None:
        if sigma_init_m is None or sigma_init_deg is None:
            raise JointError("sigma_init_m and sigma_init_deg: give both or neither")
        _positive(sigma_init_m=sigma_init_m, sigma_init_deg=sigma_init_deg)
        d["sigma_init"] = (float(sigma_init_m), float(sigma_init_deg))
    if ref_sigma is not None:
        rs = _arr(ref_sigma, (2,), "ref_sigma")
        if not (np.isfinite(rs).all() and (rs > 0).all()):
            raise JointError(f"ref_sigma: expected (sigma_m, sigma_deg) > 0, got {rs.tolist()}")
        d["ref_soft"] = rs
    else:
        d["ref_soft"] = None
    d["ref_pose"] = ref_T

    def ref_local(frames):
        if ref_frame is None:
            return None
        hit = np.flatnonzero(frames == ref_frame)
        return int(hit[0]) if len(hit) else None
    d["ref_local"] = ref_local

    # anchors
    given = [a is not None for a in (anchors_obj, tracks)]
    if any(given) and not all(given):
        raise JointError("anchors_obj and tracks: give both or neither")
    d["tracks"] = None
    if all(given):
        X = _arr(anchors_obj, (None, 3), "anchors_obj")
        p = len(X)
        tr = _arr(tracks, (t_n, p, 2), "tracks")
        fin = np.isfinite(tr).all(axis=2) & np.isfinite(X).all(axis=1)[None]
        vis = fin if visible is None else _arr(visible, (t_n, p), "visible", dtype=bool) & fin
        d.update(anchors=X, tracks=tr, usable=vis)
    elif visible is not None:
        raise JointError("visible: given without anchors_obj and tracks")

    # landmark terms
    d["wrist_px"] = d["axis_px"] = d["width_px"] = d["palm_normal"] = None
    if wrist_px is not None:
        d["wrist_px"] = _arr(wrist_px, (t_n, 2), "wrist_px")
        d["wrist_ok"] = np.isfinite(d["wrist_px"]).all(axis=1)
        d["wrist_obj"] = _arr(wrist_obj, (3,), "wrist_obj")
        if not np.isfinite(d["wrist_obj"]).all():
            raise JointError("wrist_obj: expected 3 finite numbers")
    d["wrist_conf"] = _conf(wrist_conf, t_n, "wrist_conf")
    if axis_px is not None:
        a = _arr(axis_px, (t_n, 2), "axis_px")
        d["axis_px"] = a
        with np.errstate(invalid="ignore"):
            d["axis_ok"] = np.isfinite(a).all(axis=1) & (np.hypot(a[:, 0], a[:, 1]) > 0)
    d["axis_conf"] = _conf(axis_conf, t_n, "axis_conf")
    if width_px is not None:
        w = _arr(width_px, (t_n,), "width_px")
        d["width_px"] = w
        with np.errstate(invalid="ignore"):
            d["width_ok"] = np.isfinite(w) & (w > 0)
    d["width_conf"] = _conf(width_conf, t_n, "width_conf")
    if palm_normal is not None:
        n = _arr(palm_normal, (t_n, 3), "palm_normal")
        if palm_normal_obj is None:
            raise JointError("palm_normal_obj: required with palm_normal")
        no = _arr(palm_normal_obj, (3,), "palm_normal_obj")
        if not np.isfinite(no).all() or np.hypot(no[0], no[1]) < 1e-6:
            raise JointError("palm_normal_obj: expected a finite vector with an xy component")
        d["palm_normal"], d["palm_obj"] = n, no
        with np.errstate(invalid="ignore"):
            d["palm_ok"] = np.isfinite(n).all(axis=1) & (np.linalg.norm(n, axis=1) > 0)
    d["palm_conf"] = _conf(palm_conf, t_n, "palm_conf")
    if d["tracks"] is None and all(d[kk] is None for kk in ("wrist_px", "axis_px", "width_px",
                                                             "palm_normal")):
        raise JointError("estimate_poses: no observations (give tracks and/or landmark terms)")

    # windows
    if window is None:
        window_n, ov = t_n, 0
    else:
        if isinstance(window, bool) or not isinstance(window, (int, np.integer)) or window < 3:
            raise JointError(f"window: expected an int >= 3, got {window!r}")
        window_n = min(int(window), t_n)
        ov = window_n // 4 if overlap is None else overlap
        if isinstance(ov, bool) or not isinstance(ov, (int, np.integer)) \
                or not 0 <= ov < window_n:
            raise JointError(f"overlap: expected an int in 0..{window_n - 1}, got {overlap!r}")
        ov = int(ov)
    starts = [0] if window_n >= t_n else _window_starts(t_n, window_n, ov)
    rej = 5.0 * sigma_px if reject_px is None else float(reject_px)

    poses = P0.copy()
    if ref_T is not None and d["ref_soft"] is None:
        poses[ref_frame] = ref_T
    total_cost, total_nfev, msg = 0.0, 0, ""
    done_to = 0                                          # frames [0, done_to) are final
    for wi_, s in enumerate(starts):
        frames = np.arange(s, min(s + window_n, t_n))
        loc = ref_local(frames)
        fixed = {"local": loc, "pose": ref_T} if (loc is not None and d["ref_soft"] is None) \
            else None
        prob = _Problem(k, poses[frames], d, frames, fixed, None)
        sol, cost, nfev, msg = _solve(prob, loss, max_nfev, solver)
        total_nfev += nfev
        if rej > 0 and len(prob.ai):
            pr1 = _Problem(k, sol, d, frames, fixed, None)
            R, t = pr1.poses(np.zeros(6 * len(pr1.free)))
            err = np.linalg.norm(pr1.errors(R, t)["anchor"], axis=1)
            bad = err > rej
            if bad.any():
                keep = np.ones((len(frames), d["usable"].shape[1]), bool)
                keep[pr1.ai[bad], pr1.aj[bad]] = False
                prob2 = _Problem(k, sol, d, frames, fixed, keep, orig=P0[frames])
                sol, cost, nfev, msg = _solve(prob2, loss, max_nfev, solver)
                total_nfev += nfev
        # blend into the running result over the overlap with the already-final frames
        n_ov = max(0, done_to - s)
        if n_ov > 0:
            sfr = (np.arange(n_ov) + 1.0) / (n_ov + 1.0)     # weight of the new window
            if fixed is not None:
                sfr[frames[:n_ov] == ref_frame] = 1.0
            sol[:n_ov] = _interp_pose(poses[frames[:n_ov]], sol[:n_ov], sfr)
        poses[frames] = sol
        done_to = frames[-1] + 1
        total_cost += cost
        if progress is not None:
            progress(wi_ + 1, len(starts))

    per = _per_frame(k, poses, d, t_n, rej)
    return {"poses": poses, "per_frame": per, "cost": total_cost, "nfev": total_nfev,
            "message": msg, "sigma_px": float(sigma_px),
            "seconds": time.perf_counter() - t_start}


def _per_frame(K, poses, d, t_n, rej) -> dict:
    """Per-frame diagnostics of the final poses (all terms, all observations)."""
    frames = np.arange(t_n)
    d2 = dict(d, ref_soft=None, sigma_init=None)
    prob = _Problem(K, poses, d2, frames, None, None)
    x = np.zeros(6 * t_n)
    R, t = prob.poses(x)
    e = prob.errors(R, t)

    def nan():
        return np.full(t_n, np.nan)

    out = {"anchor_rms_px": nan(), "anchor_inliers": np.zeros(t_n), "wrist_err_px": nan(),
           "axis_err_deg": nan(), "width_err": nan(), "roll_err_deg": nan()}
    if "anchor" in e:
        err = np.linalg.norm(e["anchor"], axis=1)
        inl = err <= 3.0 * d["sigma_px"]
        r2 = (err / d["sigma_px"]) ** 2
        w = 1.0 / np.sqrt(1.0 + r2)                      # soft_l1 rho'(r^2)
        fi = prob.ai[inl]
        out["anchor_inliers"] = np.bincount(fi, minlength=t_n).astype(np.float64)
        sw = np.bincount(fi, weights=w[inl], minlength=t_n)
        swe = np.bincount(fi, weights=w[inl] * err[inl] ** 2, minlength=t_n)
        with np.errstate(invalid="ignore", divide="ignore"):
            out["anchor_rms_px"] = np.where(sw > 0, np.sqrt(swe / sw), np.nan)
    if "wrist" in e:
        out["wrist_err_px"][prob.wi] = np.linalg.norm(e["wrist"], axis=1)
    if "axis" in e:
        out["axis_err_deg"][prob.xi] = np.degrees(np.abs(e["axis"]))
    if "width" in e:
        out["width_err"][prob.di] = e["width"]
    if "roll" in e:
        out["roll_err_deg"][prob.ri] = np.degrees(np.abs(e["roll"]))
    return out


# ----------------------------------------------------------------------------- support
def _ramp(x, lo, hi) -> np.ndarray:
    return np.clip((np.asarray(x, np.float64) - lo) / (hi - lo), 0.0, 1.0)


def support(result, *, min_inliers=6, max_wrist_px=24.0, max_axis_deg=18.0, max_width=0.18,
            max_roll_deg=45.0, landmark_cap=0.8) -> np.ndarray:
    """Per-frame confidence f64[T] in 0..1 of :func:`estimate_poses`'s ``result``.

    Anchors: ``s_a = ramp(n_inl; min_inliers / 2 -> 2 min_inliers)`` (0 at or below half of
    min_inliers inliers, 1 from twice min_inliers, linear between).
    Landmarks: each observed term k in (wrist, axis, width, roll) scores its agreement
    ``g_k = max(0, 1 - (e_k / max_k)^2)`` (e_k the absolute per-frame error, max_k its limit;
    a missing observation scores 0); ``s_l = landmark_cap * (g_wrist + g_axis + g_width +
    g_roll) / 4``: all four agreeing give landmark_cap (< 1: landmarks alone leave the tilt
    weakly determined), wrist + axis + width alone at most 0.75 landmark_cap.
    Combined: ``1 - (1 - s_a) (1 - s_l)``, so independent evidence adds up; a frame with no
    anchor inliers and no landmark observation gets 0.
    """
    if not isinstance(result, dict) or "per_frame" not in result:
        raise JointError("support: expected the dict returned by estimate_poses")
    _positive(min_inliers=min_inliers, max_wrist_px=max_wrist_px, max_axis_deg=max_axis_deg,
              max_width=max_width, max_roll_deg=max_roll_deg)
    if not 0 <= landmark_cap <= 1:
        raise JointError(f"landmark_cap: expected 0..1, got {landmark_cap!r}")
    pf = result["per_frame"]
    n = np.asarray(pf["anchor_inliers"], np.float64)
    s_a = _ramp(n, min_inliers / 2.0, 2.0 * min_inliers)

    def g(key, lim):
        e = np.abs(np.asarray(pf[key], np.float64))
        return np.where(np.isfinite(e), np.clip(1.0 - (e / lim) ** 2, 0.0, 1.0), 0.0)

    s_l = landmark_cap * (g("wrist_err_px", max_wrist_px) + g("axis_err_deg", max_axis_deg)
                          + g("width_err", max_width) + g("roll_err_deg", max_roll_deg)) / 4
    return 1.0 - (1.0 - s_a) * (1.0 - s_l)
