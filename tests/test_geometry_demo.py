"""The geometry stages on the demo scene against its ground truth: poses from tracking + PnP
with true and with proxy depth, the occlusion mask against the true visibility, the preview.

True visibility = the bracelet rendered at its true pose (alpha >= 0.5) where it is in front of
the scene's true depth; the estimate uses the estimated pose and the chosen depth stage.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import dag
import executor

FRAMES = 96
SETS = [f"scene.frames={FRAMES}"]    # the default demo (its splat once exposed a bundle-adjustment stall)


def _arrays(p, stage, *names):
    g = p.store.artifact(stage, p.nodes[stage].key).group()
    return [np.asarray(g[n][...]) for n in names]


def _run(tmp, sets):
    cfg = dag.load_config(None, SETS + sets)
    p = dag.plan(cfg, until="preview", store=tmp)
    executor.run(p, quiet=True)  # workers: $FLOW_WORKERS or the CPU count
    return p


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    return tmp_path_factory.mktemp("geom") / "flowstore"


@pytest.fixture(scope="module")
def true_depth(store):
    return _run(store, ["depth.impl=scene", "place.lift=depth"])


@pytest.fixture(scope="module")
def proxy_depth(store):
    return _run(store, [])


def _pose_errors(p):
    (est,) = _arrays(p, "pose", "poses")
    (truth,) = _arrays(p, "scene", "bracelet_pose")
    rot = np.array([math.degrees(Rotation.from_matrix(a[:3, :3].T @ b[:3, :3]).magnitude())
                    for a, b in zip(est, truth)])
    trans = np.linalg.norm(est[:, :3, 3] - truth[:, :3, 3], axis=1)
    return rot, trans


def _true_visibility(p):
    from stages.splat.gaussians import from_view
    from stages.splat.raster import render

    g = from_view(p.store.artifact("splat", p.nodes["splat"].key).group())
    truth, D, K = _arrays(p, "scene", "bracelet_pose", "depth", "K")
    H, W = D.shape[1:]
    out = []
    for P, d in zip(truth, D):
        full = render(g, viewmat=P, K=K, width=W, height=H).full(H, W)
        a = full["alpha"]
        z = np.where(a > 1e-3, full["depth"] / np.maximum(a, 1e-3), 0)
        out.append((a >= 0.5) & (z <= d))
    return np.stack(out)


def _iou(a, b):
    return (a & b).sum() / max((a | b).sum(), 1)


@pytest.mark.slow
def test_poses_with_true_depth(true_depth):
    rot, trans = _pose_errors(true_depth)
    print(f"true depth: median rot {np.median(rot):.3f} deg, trans {1000 * np.median(trans):.3f} mm"
          f"; max {rot.max():.3f} deg, {1000 * trans.max():.3f} mm")
    assert np.median(rot) < 0.5 and np.median(trans) < 1e-3
    (flag,) = _arrays(true_depth, "pose", "flag")
    assert (flag == 0).mean() > 0.9


@pytest.mark.slow
def test_poses_with_proxy_depth(proxy_depth):
    rot, trans = _pose_errors(proxy_depth)
    print(f"proxy depth: median rot {np.median(rot):.3f} deg, trans {1000 * np.median(trans):.3f} "
          f"mm; max {rot.max():.3f} deg, {1000 * trans.max():.3f} mm")
    assert np.median(rot) < 1.0 and np.median(trans) < 3e-3


@pytest.mark.slow
@pytest.mark.parametrize("which", ["true_depth", "proxy_depth"])
def test_occlusion_iou(which, request):
    p = request.getfixturevalue(which)
    (vis,) = _arrays(p, "occlude", "visible")
    truth = _true_visibility(p)
    ious = np.array([_iou(a.astype(bool), b) for a, b in zip(vis, truth)])
    total = _iou(vis.astype(bool), truth)
    print(f"{which}: occlusion IoU over the clip {total:.4f}, per-frame min {ious.min():.4f}")
    # true depth: the bound. Proxy depth: measured 0.93; the proxy is a cylinder while
    # the scene's forearm is a cone, and its pose is ~1 deg / 2 mm off (see the pose test).
    assert total >= (0.97 if which == "true_depth" else 0.90)
    # the back of the bracelet is hidden: fewer pixels visible than the bracelet covers
    (alpha,) = _arrays(p, "render", "alpha")
    assert vis.sum() < 0.9 * (alpha >= 0.5).sum()


@pytest.mark.slow
def test_depth_scale_is_one_for_metric_depth(true_depth, proxy_depth):
    for p in (true_depth, proxy_depth):
        (s,) = _arrays(p, "occlude", "scale")
        assert np.nanmedian(np.abs(s - 1)) < 0.01


@pytest.mark.slow
def test_preview_changes_only_where_the_bracelet_is(proxy_depth):
    prev, = _arrays(proxy_depth, "preview", "frames")
    frames, = _arrays(proxy_depth, "camera", "frames")
    mask, = _arrays(proxy_depth, "occlude", "mask")
    outside = mask == 0
    assert np.array_equal(prev[outside], frames[outside])       # byte-for-byte
    inside = mask > 0.9
    assert np.abs(prev[inside].astype(int) - frames[inside].astype(int)).mean() > 5
