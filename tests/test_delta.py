"""Delta outputs (issue 16 item 3, a lean store): an output declared `delta=` is stored as its
bitwise XOR with an input array, so a composite that changes a small region of its input
costs that region, not a copy; readers get the exact values, content hashes are the values',
gc keeps what a kept delta is stored against, and links never pass its stored bytes on."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import dag
import executor
from store import gc

TESTS = Path(__file__).resolve().parent


@pytest.fixture(autouse=True)
def _tests_on_path(monkeypatch):
    monkeypatch.syspath_prepend(str(TESTS))


def _plan(tmp_path, until, edit=-1):
    cfg = dag.load_config(values={"modules": ["flowtest_stages"], "chunk": 4,
                                  "store": str(tmp_path / "store"),
                                  "t_noise": {"frames": 12, "size": 64, "edit": edit}})
    return dag.plan(cfg, until=until)


def _run(tmp_path, until, edit=-1):
    p = _plan(tmp_path, until, edit)
    executor.run(p, quiet=True, workers=2)
    return p


def _art(p, stage):
    return p.store.artifact(stage, p.nodes[stage].key)


def _bytes(art, name) -> int:
    return sum(f.stat().st_size for f in (art.dir / "data" / name).rglob("*") if f.is_file())


def test_a_delta_output_reads_back_its_exact_values_and_stores_only_what_changed(tmp_path):
    from flowtest_stages import draw

    runs = {until: _run(tmp_path, until) for until in ("t_draw2", "t_plain", "t_same")}
    p = runs["t_draw2"]
    noise = np.asarray(_art(p, "t_noise").array("frames")[...])
    drawn = draw(noise, 0, 255)
    d, plain, two = _art(p, "t_draw"), _art(runs["t_plain"], "t_plain"), _art(p, "t_draw2")
    np.testing.assert_array_equal(d.array("frames")[...], drawn)
    np.testing.assert_array_equal(plain.array("frames")[...], drawn)
    np.testing.assert_array_equal(two.array("frames")[...], draw(drawn, 5, 0))   # a chain
    # slices, single frames and the engine's input views give the same values
    view = executor.Inputs(p.store, "t_draw", d.key)["frames"]
    np.testing.assert_array_equal(view[5], drawn[5])
    np.testing.assert_array_equal(view[3:9, 10:20], drawn[3:9, 10:20])
    np.testing.assert_array_equal(np.asarray(view), drawn)
    # floats bit for bit, -0.0 included
    m = np.asarray(_art(p, "t_noise").array("map")[...]).copy()
    m[:, 0, 0] = np.float16(-0.0)
    got = np.asarray(d.array("map")[...])
    assert got.dtype == np.float16 and got.view(np.uint16).tobytes() == m.view(np.uint16).tobytes()
    # the content hash is the values' (the same as a plain copy's), the stored bytes are few
    assert d.done_info()["content_hash"]["frames"] == plain.done_info()["content_hash"]["frames"]
    assert _bytes(d, "frames") < 0.1 * _bytes(plain, "frames")
    assert _bytes(two, "frames") < 0.1 * _bytes(plain, "frames")
    assert d.done_info()["refs"] == [["t_noise", _art(p, "t_noise").key]]
    # a pass-through of a delta output is a copy of its values, not links to its XOR bytes
    same = _art(runs["t_same"], "t_same")
    np.testing.assert_array_equal(same.array("frames")[...], drawn)
    def inodes(a):
        return {f.stat().st_ino for f in (a.dir / "data" / "frames" / "c").rglob("*")
                if f.is_file()}

    assert inodes(same) and not inodes(same) & inodes(d)
    assert inodes(same) == inodes(plain)       # the same values as t_plain's: stored once


def test_gc_keeps_the_arrays_a_kept_delta_is_stored_against(tmp_path):
    from flowtest_stages import draw

    p = _run(tmp_path, "t_draw2")
    _run(tmp_path, "t_plain")                       # not kept: gc must remove it
    two = _art(p, "t_draw2")
    rep = gc.collect(p.store, keep_runs=0, keep_keys={("t_draw2", two.key)})
    assert {r[0].split("/")[0] for r in rep.removed} == {"t_plain"}
    assert _art(p, "t_draw").is_done() and _art(p, "t_noise").is_done()
    noise = np.asarray(_art(p, "t_noise").array("frames")[...])
    np.testing.assert_array_equal(two.array("frames")[...], draw(draw(noise, 0, 255), 5, 0))


def test_a_delta_against_an_array_of_another_layout_is_a_clear_error(tmp_path):
    p = _plan(tmp_path, "t_bad_delta")
    with pytest.raises(dag.FlowError, match=r"t_bad_delta/np: output frames is declared a "
                                            r"delta of src.map"):
        executor.run(p, quiet=True, workers=1)
    with pytest.raises(dag.StageError, match="must be 'role.output'"):
        dag.stage("t_x", outputs={"a": "u8[T] x"}, delta={"a": "src"})


def test_chunks_with_the_same_values_are_stored_once_across_keys(tmp_path):
    """Content addressing: t_noise's `value` changes its key, not its frames; the second
    artifact's chunk files are links to the first's, the store barely grows, and both read
    their values after gc removed the first."""
    def run(value):
        cfg = dag.load_config(values={"modules": ["flowtest_stages"], "chunk": 4,
                                      "store": str(tmp_path / "store"),
                                      "t_noise": {"frames": 12, "size": 128, "value": value}})
        p = dag.plan(cfg, until="t_noise")
        executor.run(p, quiet=True, workers=2)
        return p, _art(p, "t_noise")

    def du():
        seen = {(f.stat().st_ino, f.stat().st_size) for f in (tmp_path / "store").rglob("*")
                if f.is_file()}
        return sum(size for _ino, size in seen)

    p1, a1 = run(1.0)
    one = du()
    p2, a2 = run(2.0)
    assert a1.key != a2.key
    files = sorted((a1.dir / "data" / "frames" / "c").rglob("*"))
    files = [f for f in files if f.is_file()]
    assert len(files) == 3 and all(
        f.stat().st_ino == (a2.dir / f.relative_to(a1.dir)).stat().st_ino for f in files)
    assert du() - one < 0.05 * _bytes(a1, "frames")
    want = np.asarray(a1.array("frames")[...])
    rep = gc.collect(p2.store, keep_runs=0, keep_keys={("t_noise", a2.key)})
    assert [r[0] for r in rep.removed] == [f"t_noise/{a1.key}"]
    np.testing.assert_array_equal(a2.array("frames")[...], want)
    entries = list((tmp_path / "store" / "objects").glob("*/*.json"))
    assert not [e for e in entries                  # gc dropped those naming removed files
                if not (tmp_path / "store" / json.loads(e.read_text())["path"]).exists()]


def test_a_delta_stage_reuses_its_unchanged_chunks_after_an_edit_upstream(tmp_path):
    """t_draw is stored against t_noise; frame 5 of t_noise changes (a new key): t_draw
    recomputes chunk 1 only, and the chunks it took from its previous artifact (XORs against
    the old t_noise, equal there) read back as a fresh run's values, also after gc removed
    the old artifacts."""
    from flowtest_stages import draw

    _run(tmp_path, "t_draw2")
    r = executor.run(_plan(tmp_path, "t_draw2", edit=5), quiet=True, workers=2)
    p = _plan(tmp_path, "t_draw2", edit=5)
    rec = r.manifest["stages"]
    assert rec["t_draw"]["chunks_run"] == 1 and rec["t_draw"]["chunks_reused"] == 2
    assert rec["t_draw2"]["chunks_run"] == 1 and rec["t_draw2"]["chunks_reused"] == 2
    noise = np.asarray(_art(p, "t_noise").array("frames")[...])
    assert not noise[5].any() and noise[4].any()
    drawn = draw(noise, 0, 255)
    np.testing.assert_array_equal(_art(p, "t_draw").array("frames")[...], drawn)
    np.testing.assert_array_equal(_art(p, "t_draw2").array("frames")[...], draw(drawn, 5, 0))
    gc.collect(p.store, keep_runs=1)
    assert len(p.store.stage_keys("t_noise")) == 1 and len(p.store.stage_keys("t_draw")) == 1
    np.testing.assert_array_equal(_art(p, "t_draw2").array("frames")[...], draw(drawn, 5, 0))


def test_frame_keys_of_a_delta_output_follow_its_values(tmp_path):
    """stages.common.frames.frame_keys: per frame a key of the content from the chunk
    markers; for a delta output (t_draw2 over t_draw over t_noise) the keys join the chain's
    bases, so they are equal exactly where the values are, across an edit of frame 5."""
    from executor import Inputs
    from stages.common.frames import frame_keys

    def view(p, stage):
        return Inputs(p.store, stage, p.nodes[stage].key)

    def run(edit):      # 160 x 160 frames: a frame per zarr chunk (keys per frame)
        cfg = dag.load_config(values={"modules": ["flowtest_stages"], "chunk": 4,
                                      "store": str(tmp_path / "store"),
                                      "t_noise": {"frames": 12, "size": 160, "edit": edit}})
        p = dag.plan(cfg, until="t_draw2")
        executor.run(p, quiet=True, workers=2)
        return p

    a, b = run(-1), run(5)
    for stage in ("t_noise", "t_draw", "t_draw2"):
        ka, kb = frame_keys(view(a, stage)), frame_keys(view(b, stage))
        va = np.asarray(_art(a, stage).array("frames")[...])
        vb = np.asarray(_art(b, stage).array("frames")[...])
        assert len(ka) == len(kb) == 12
        assert [ka[t] == kb[t] for t in range(12)] == \
            [np.array_equal(va[t], vb[t]) for t in range(12)], stage
        assert ka[5] != kb[5] and ka[4] == kb[4]
