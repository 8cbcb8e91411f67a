"""An edited frame of a real clip (issue 16): the rerun of place, landmarks, track and pose takes
what their memos hold from the previous run and gives, output for output, what a fresh run of
the edited clip gives."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import dag
import executor
from stages.geometry._observe import missing

ROOT = Path(__file__).resolve().parents[1]
CLIP = ROOT.parent / "shared" / "data" / "videos" / "handpose3d_cam1_test.mp4"


@pytest.mark.slow
@pytest.mark.skipif(not CLIP.exists(), reason="../shared/data is not present")
@pytest.mark.skipif(missing() is not None, reason=str(missing()))
def test_an_edited_frame_reruns_from_the_memos_and_equals_a_fresh_run(tmp_path):
    cv2 = pytest.importorskip("cv2")
    from stages.io import _video

    folder = tmp_path / "frames"
    folder.mkdir()
    info = _video.probe(CLIP, start=230, end=262, max_side=640)
    for i, fr in enumerate(_video.iter_frames(info)):
        cv2.imwrite(str(folder / f"f{i:04d}.png"), cv2.cvtColor(fr, cv2.COLOR_RGB2BGR))

    def run(store):
        sets = [f"store={store}", "decode.impl=file", f"decode.path={folder}",
                "decode.start=0", "decode.end=null", "decode.max_side=null",
                "camera.size=[720,720]", "splat.n=4000", "settle=false"]
        p = dag.plan(dag.load_config(ROOT / "configs" / "video.yaml", sets), until="pose")
        r = executor.run(p, quiet=True, workers=2)
        return p, r

    run(tmp_path / "a")
    edited = folder / "f0017.png"
    img = cv2.imread(str(edited))
    img[8:16, 8:16] = 255 - img[8:16, 8:16]          # a corner, away from the arm
    cv2.imwrite(str(edited), img)
    pa, ra = run(tmp_path / "a")
    pb, rb = run(tmp_path / "b")
    for stage in ("place", "landmarks", "track", "pose"):
        assert ra.manifest["stages"][stage]["status"] == "ran"
        ga = pa.store.artifact(stage, pa.nodes[stage].key).group()
        gb = pb.store.artifact(stage, pb.nodes[stage].key).group()
        memo = dict(ga.attrs).get("_memo") or {}
        # about half or more of each stage's parts come from the previous run's memo (track
        # and pose recompute from frame 17 on: the edit moves the dense flow a little there,
        # so pose's whole-clip solves of the refined tracks are computed again too)
        taken, computed = memo.get("taken", 0), memo.get("computed", 0)
        assert taken >= 0.45 * (taken + computed), (stage, memo)
        if stage == "place":        # frame 0's anchors: the edit of frame 17 leaves them
            assert memo == {"taken": 1, "computed": 0}, memo
            assert dict(ga.attrs).get("box") == dict(gb.attrs).get("box")
        for k in sorted(gb.array_keys()):
            x, y = np.asarray(ga[k][...]), np.asarray(gb[k][...])
            assert x.shape == y.shape and np.array_equal(
                x, y, equal_nan=x.dtype.kind == "f"), (stage, k)
