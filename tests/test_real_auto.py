"""Real footage with default settings: `place: auto` end to end on a shared clip, scored
against its hand-made annotations, and the safe-failure path on a copy of it in which the
camera pans away so that the wrist leaves the frame."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import dag
import executor

ROOT = Path(__file__).resolve().parents[1]
CLIP = ROOT.parent / "shared" / "data" / "videos" / "handpose3d_cam1_test.mp4"
CALIB = ROOT.parent / "shared" / "data" / "calibration" / "c1.dat"
ANN = ROOT / "tests" / "data" / "annotations" / "handpose3d_cam1_test.json"


def _mediapipe_missing():
    from stages.geometry._observe import missing

    return missing()


pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not CLIP.exists(), reason="../shared/data is not present"),
    pytest.mark.skipif(_mediapipe_missing() is not None, reason="MediaPipe is not installed"),
]


def _run(tmp_path, decode: dict, extra: dict | None = None):
    import yaml

    doc = {"name": "auto-test", "store": str(tmp_path / "store"), "chunk": 8,
           "decode": decode,
           "camera": {"impl": "opencv-dat", "path": str(CALIB)},
           "splat": {"n": 4000}, **(extra or {})}
    path = tmp_path / "clip.yaml"
    path.write_text(yaml.safe_dump(doc))
    cfg = dag.load_config(str(path), [])
    p = dag.plan(cfg, until="pose")
    executor.run(p, quiet=True, workers=2)
    return p, {n: executor.Inputs(p.store, n, p.nodes[n].key)
               for n in ("pose", "place", "decode", "camera", "landmarks")}


def test_place_auto_end_to_end_on_a_real_clip(tmp_path):
    from stages.evaluate.real import score_run

    _, v = _run(tmp_path, {"impl": "file", "path": str(CLIP), "start": 230, "end": 262,
                           "max_side": 320})
    pl = v["place"].attrs["placement"]
    assert 0 <= pl["frame"] < 32
    s = score_run(str(ANN), v["pose"], v["decode"], v["camera"], v["landmarks"])
    print({k: s[k] for k in ("visible", "recall", "center_err_median", "axis_err_median",
                             "ok_fraction", "off_arm")})
    assert s["visible"] >= 6                      # source frames 230, 235, ..., 260
    assert s["recall"] >= 0.8
    assert s["center_err_median"] <= 0.5          # wrist widths
    assert s["axis_err_median"] <= 12.0           # degrees
    assert s["off_arm"] == 0 and s["shown_not_visible"] == 0


def test_wrist_leaving_the_frame_hides_the_bracelet(tmp_path):
    """The camera pans: from frame 16 the picture slides right 40 px a frame (black comes in
    from the left), so from about frame 20 the wrist is out of view and from frame 24 the
    frame is black. The bracelet must be hidden there, never left at its last position."""
    import cv2

    from stages.geometry._safe import image_axis
    from stages.io._video import iter_frames, probe

    frames = list(iter_frames(probe(str(CLIP), start=230, end=262, max_side=320)))
    folder = tmp_path / "pan"
    folder.mkdir()
    for t, f in enumerate(frames):
        shift = max(0, (t - 15) * 40)
        g = np.zeros_like(f)
        if shift < f.shape[1]:
            g[:, shift:] = f[:, :f.shape[1] - shift]
        cv2.imwrite(str(folder / f"{t:03d}.png"), cv2.cvtColor(g, cv2.COLOR_RGB2BGR))
    p, v = _run(tmp_path, {"impl": "file", "path": str(folder)}, {"place": {"frame": 8}})
    shown = np.asarray(v["pose"]["shown"][:])
    hidden = v["pose"].attrs["hidden"]
    print(hidden)
    assert (shown[24:] == 0).all()                # black frames: nothing to show
    assert shown[:14].mean() >= 0.8               # before the pan it is shown
    assert hidden and hidden[-1]["frames"][1] == 31
    K = np.asarray(v["camera"]["K"][:])
    c, _, _ = image_axis(K, np.asarray(v["pose"]["poses"][:]))
    H, W = frames[0].shape[:2]
    on = shown > 0
    assert np.isfinite(c[on]).all()
    assert ((c[on, 0] >= 0) & (c[on, 0] <= W - 1) & (c[on, 1] >= 0) & (c[on, 1] <= H - 1)).all()
    from cli._app import _hidden_summary

    assert _hidden_summary(p).startswith("pose: bracelet hidden in ")
