"""smooth-bracelet's rerun after an edit (issue 16): it resumes the warm-started SH fit from
the checkpoint of the chunk before the first frame whose fit reads a change, and stops at the
first chunk end where the fit's state is back within the video's precision of the previous
run's. Checked on a small scene against fresh runs of the same stage function."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dag import Unchanged
from stages.splat._bracelets import procedural_bracelet
from stages.temporal.smooth_bracelet import (
    RGB_SETTLE,
    ShWindowCfg,
    _fit_inputs,
    smooth_sh_window,
)

T, H, W, CHUNK = 32, 240, 320, 8
K = np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]])


class _Arr(np.ndarray):
    chunks = (8,)


class _View(dict):
    """An Inputs view's face: arrays by name, attrs, its artifact's done_info."""

    def __init__(self, arrays, attrs=None):
        super().__init__({k: np.asarray(v).view(_Arr) for k, v in arrays.items()})
        self.attrs = attrs or {}
        self.artifact = self

    def done_info(self):
        return {"content_hash": {"sh": "bangle"}}


@pytest.fixture(scope="module")
def scene():
    g = procedural_bracelet("gold_bangle", n=150)    # checkpoints at every chunk (86 KB)
    poses = []
    for t in range(T):
        P = np.eye(4)
        P[:3, :3] = Rotation.from_euler("xy", [60 + 0.5 * t, 20], degrees=True).as_matrix()
        P[:3, 3] = [0.0, 0.0, 0.45]
        poses.append(P)
    rng = np.random.default_rng(3)
    base = rng.uniform(60, 200, (1, 1, 1, 3)) + rng.normal(0, 4, (T, H, W, 3))
    frames = np.clip(base, 0, 255).astype(np.uint8)
    return {"splat": _View({k: getattr(g, k) for k in ("means", "log_scales", "quats",
                                                       "opacity_logit", "sh")}),
            "pose": _View({"poses": np.stack(poses), "shown": np.ones(T, np.float32)}),
            "place": _View({}, {"scale": 1.0}),
            "camera": _View({"frames": frames, "K": K}),
            "regions": _View({"bracelet": np.ones((T, H, W), np.uint8)}),
            "frames": frames}


def _run(scene, frames, previous=None):
    """(the chunks as yielded, rgb, state, the prepared attrs) of one run over `frames`."""
    cfg = ShWindowCfg(window=3, steps=2)
    views = {k: scene[k] for k in ("splat", "pose", "place", "camera", "regions")}
    views["srgb"] = _View({"frames": frames})
    attrs = _fit_inputs(cfg, **views)["attrs"]
    chunks = list(smooth_sh_window(**views, cfg=cfg, chunk=CHUNK, attrs=attrs,
                                   previous=previous, progress=lambda n, what: lambda k=1: None))
    rgb = np.zeros((T, H, W, 3), np.float16)
    state = None
    for t0, t1, arrays in chunks:
        for name, v in arrays.items():
            if isinstance(v, Unchanged):
                v = v.view[v.name][t0:t1]
            if name == "rgb":
                rgb[t0:t1] = v
            else:
                state = np.zeros((T,) + v.shape[1:], np.float32) if state is None else state
                state[t0:t1] = v
    return chunks, rgb, state, attrs


def _computed(chunks):
    return [t0 for t0, _, a in chunks if not isinstance(a["rgb"], Unchanged)]


def test_a_rerun_resumes_at_the_chunk_the_edit_reaches_and_stops_where_it_has_faded(scene):
    _, rgb0, state0, attrs0 = _run(scene, scene["frames"])
    assert np.abs(rgb0).max() > 0.1 and state0[CHUNK - 1].any() and not state0[0].any()
    previous = _View({"rgb": rgb0, "state": state0}, attrs0)
    same, rgb, _, _ = _run(scene, scene["frames"], previous)
    assert _computed(same) == []                      # nothing changed: all taken
    # a faint edit of frame 13 (one level in a few pixels the fit reads)
    small = scene["frames"].copy()
    small[13, 100:104, 150:170] += 1
    chunks, rgb, state, _ = _run(scene, small, previous)
    _, fresh_rgb, fresh_state, _ = _run(scene, small)
    done = _computed(chunks)
    # frame 13's change reaches the fits of frames 12..14 (window 3): chunk 8..15 first
    assert done[0] == 8 and 0 not in done
    assert done == list(range(8, 8 + CHUNK * len(done), CHUNK)) and 24 not in done
    for t0 in done:                  # resumed from the checkpoint: the fresh values
        np.testing.assert_allclose(state[t0:t0 + CHUNK], fresh_state[t0:t0 + CHUNK],
                                   rtol=0, atol=1e-6)
        assert np.abs(rgb[t0:t0 + CHUNK].astype(np.float32)
                      - fresh_rgb[t0:t0 + CHUNK]).max() <= 1e-3
    # where it stopped, the fresh run shows the same video within the stage's precision
    stop = done[-1] + CHUNK
    assert np.abs(rgb0[stop:].astype(np.float32) - fresh_rgb[stop:]).max() <= RGB_SETTLE + 1e-3


def test_an_edit_whose_change_stays_in_the_fit_refits_every_later_chunk(scene):
    _, rgb0, state0, attrs0 = _run(scene, scene["frames"])
    previous = _View({"rgb": rgb0, "state": state0}, attrs0)
    big = scene["frames"].copy()
    big[13] = 255 - big[13]           # a very different look: Adam's moments keep it long
    chunks, rgb, state, _ = _run(scene, big, previous)
    _, fresh_rgb, fresh_state, _ = _run(scene, big)
    assert _computed(chunks) == [8, 16, 24]
    np.testing.assert_allclose(state[8:], fresh_state[8:], rtol=0, atol=1e-6)
    assert np.abs(rgb[8:].astype(np.float32) - fresh_rgb[8:]).max() <= 1e-3
    assert np.abs(rgb[8:].astype(np.float32) - rgb0[8:]).max() > 2 * RGB_SETTLE  # it shows


def test_checkpoints_thin_out_to_their_share_of_the_frames_and_the_rerun_resumes_at_one(
        scene, monkeypatch):
    """checkpoint_every keeps the checkpoints within CHECKPOINT_SHARE of the raw frames (every
    chunk, every k-th, or none); with every 2nd chunk, an edit of frame 13 (chunk 8..15)
    resumes at the checkpoint before frame 8 (frame 0) and may stop at chunk starts 16, 32."""
    from stages.temporal import smooth_bracelet as sb

    # 120 frames of 720 x 720 (CHECKPOINT_SHARE 10 %): 18.7 MB for checkpoints, 14 chunk
    # ends to put them at
    assert sb.CHECKPOINT_SHARE == 0.10
    assert sb.checkpoint_every(120, 720, 720, 100_000, 8) == 1    # 400 KB each: 46 fit
    assert sb.checkpoint_every(120, 720, 720, 800_000, 8) == 3    # 3.2 MB: 5 fit
    assert sb.checkpoint_every(96, 480, 640, 2_880_002, 8) == 0   # the demo's degree-3 splat
    assert sb.checkpoint_every(8, 720, 720, 100_000, 8) == 0      # one chunk: no chunk end
    per = 3 * 150 * 16 * 3 + 2                # this scene's state
    monkeypatch.setattr(sb, "CHECKPOINT_SHARE", 2.5 * 4 * per / (T * H * W * 3))
    assert sb.checkpoint_every(T, H, W, per, CHUNK) == 2
    _, rgb0, state0, attrs0 = _run(scene, scene["frames"])
    assert [t for t in range(T) if state0[t].any()] == [15]   # after chunk 1 only
    previous = _View({"rgb": rgb0, "state": state0}, attrs0)
    small = scene["frames"].copy()
    small[13, 100:104, 150:170] += 1
    chunks, rgb, state, _ = _run(scene, small, previous)
    _, fresh_rgb, fresh_state, _ = _run(scene, small)
    done = _computed(chunks)
    assert done[0] == 0 and done in ([0, 8], [0, 8, 16, 24])
    np.testing.assert_allclose(state[:done[-1] + CHUNK], fresh_state[:done[-1] + CHUNK],
                               rtol=0, atol=1e-6)
