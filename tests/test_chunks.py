"""Chunk-level invalidation (issue 16 item 1): a per-frame stage with a declared window whose
key changed only because its inputs changed in some frames recomputes only the chunks whose
inputs (within the window) changed, takes the others from the previous artifact by hard link,
and the store grows by what changed. Also the dry run's counts and the real decode path."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

import dag
import executor
from dag import FlowError, StageError, stage

TESTS = Path(__file__).resolve().parent


@pytest.fixture(autouse=True)
def _tests_on_path(monkeypatch):
    monkeypatch.syspath_prepend(str(TESTS))


def _frames_folder(tmp_path, shape=(48, 64, 3), n: int = 24) -> Path:
    """A folder of n random PNGs f000.png, f001.png, ... (a clip for decode's `file` impl)."""
    import cv2

    folder = tmp_path / "frames"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for i in range(n):
        cv2.imwrite(str(folder / f"f{i:03d}.png"), rng.integers(0, 255, shape, np.uint8))
    return folder


def _edit_png(folder: Path, i: int) -> None:
    """Invert an 8 x 8 patch in the corner of image i of the folder (an edit of one frame)."""
    import cv2

    img = cv2.imread(str(folder / f"f{i:03d}.png"))
    img[:8, :8] = 255 - img[:8, :8]
    cv2.imwrite(str(folder / f"f{i:03d}.png"), img)


def _folder_values(tmp_path, folder: Path, store: str = "s", toy: bool = True) -> dict:
    """Config values of a frames-folder clip in chunks of 4 (toy: with the test stages)."""
    return {"store": str(tmp_path / store), "chunk": 4,
            **({"modules": ["flowtest_stages"]} if toy else {}),
            "decode": {"impl": "file", "path": str(folder)}}


def _run_then_edit(tmp_path, until: str, toy: bool = True):
    """(folder, values): a 24-frame folder clip run up to `until`, then frame 10 edited."""
    folder = _frames_folder(tmp_path)
    values = _folder_values(tmp_path, folder, toy=toy)
    executor.run(dag.plan(dag.load_config(values=values), until=until), quiet=True)
    _edit_png(folder, 10)
    return folder, values


def _dry_then_run(tmp_path, until: str, log, monkeypatch):
    """After _run_then_edit(until): (the dry run's why per stage, the plan, the run's result,
    the start frames of `until`'s chunks that ran, the config values)."""
    _, values = _run_then_edit(tmp_path, until)
    p = dag.plan(dag.load_config(values=values), until=until)
    rows = {row[0]: row[2] for row in executor.dry_run(p)}
    monkeypatch.setenv("FLOWTEST_LOG", str(log))
    log.write_text("")
    r = executor.run(p, quiet=True)
    starts = sorted(int(ln.split()[1]) for ln in log.read_text().split("\n")
                    if ln.split()[:1] == [until])
    return rows, p, r, starts, values


def _cfg(tmp_path, edit=-1, gain=2.0):
    return dag.load_config(values={"modules": ["flowtest_stages"], "chunk": 4,
                                   "store": str(tmp_path / "store"),
                                   "t_edit": {"frames": 40, "size": 8, "edit_frame": edit},
                                   "t_loc": {"gain": gain}})


def _run(tmp_path, until, log, monkeypatch, **kw):
    log.write_text("")
    monkeypatch.setenv("FLOWTEST_LOG", str(log))
    p = dag.plan(_cfg(tmp_path, **kw), until=until)
    r = executor.run(p, quiet=True, workers=2)
    ran = {}
    for line in log.read_text().split("\n"):
        if line:
            name, t0 = line.split()
            ran.setdefault(name, set()).add(int(t0) // 4)
    return r, p, ran


def _fresh(tmp_path, until, edit):
    """The plan of a full recomputation up to `until` with frame `edit` edited, run in a
    clean store (what a rerun must equal)."""
    q = dag.plan(dag.load_config(values={**_cfg(tmp_path, edit=edit).values,
                                         "store": str(tmp_path / "clean")}), until=until)
    executor.run(q, quiet=True, workers=2)
    return q


def _arr(p, stage, name="img"):
    return np.asarray(p.store.artifact(stage, p.nodes[stage].key).group()[name][...])


def test_one_changed_frame_reruns_only_its_chunk_and_its_window(tmp_path, monkeypatch):
    log = tmp_path / "log.txt"
    _run(tmp_path, "t_win", log, monkeypatch)
    _run(tmp_path, "t_any", log, monkeypatch)
    # frame 17 changes: chunk 4 (frames 16..19) of t_loc; t_win's window of 2 frames reaches
    # chunk 4 only (frames 14..21 are in chunks 3..5: chunks 3 and 5 read frames 16..17 and
    # 18..19 through the window, frame 17 is one of them)
    r, p, ran = _run(tmp_path, "t_win", log, monkeypatch, edit=17)
    assert ran["t_loc"] == {4}
    assert ran["t_win"] == {3, 4, 5}
    rec = r.manifest["stages"]
    assert rec["t_loc"]["chunks_reused"] == 9 and rec["t_win"]["chunks_reused"] == 7
    # the result is exactly a full recomputation's
    q = _fresh(tmp_path, "t_win", 17)
    np.testing.assert_array_equal(_arr(p, "t_loc"), _arr(q, "t_loc"))
    np.testing.assert_array_equal(_arr(p, "t_win"), _arr(q, "t_win"))
    # the store holds the reused chunks once (hard links): the new t_loc adds ~1/10 of one
    arts = [p.store.artifact("t_loc", k) for k in p.store.stage_keys("t_loc")]
    new = p.store.artifact("t_loc", p.nodes["t_loc"].key)
    old = next(a for a in arts if a.key != new.key)

    def files(a):
        return [f for f in (a.dir / "data" / "img" / "c").rglob("*") if f.is_file()]

    shared = {f.stat().st_ino for f in files(old)}
    added = sum(f.stat().st_size for f in files(new) if f.stat().st_ino not in shared)
    assert 0 < added < 0.2 * sum(f.stat().st_size for f in files(old))
    # a stage that declares no window reruns every chunk
    _, _, ran = _run(tmp_path, "t_any", log, monkeypatch, edit=17)
    assert ran["t_any"] == set(range(10))


def test_a_footprint_reruns_the_chunks_whose_keyframes_changed_not_the_whole_window(
        tmp_path, monkeypatch):
    """t_key (window 4, keyframes every 4 frames and the last, chunks of 4): frame 17 (chunk
    4, frames 16..19) changes keyframe 16, read by chunk 3 (frames 13..15 lie between 12 and
    16) and chunk 4; chunk 5 starts at keyframe 20 and reads 20..24: it is kept, where the
    window alone would rerun it. The result is a full recomputation's; the dry run counts 2
    of 10 chunks; a footprint outside the window is an error."""
    log = tmp_path / "log.txt"
    _run(tmp_path, "t_key", log, monkeypatch)
    r, p, ran = _run(tmp_path, "t_key", log, monkeypatch, edit=17)
    assert ran["t_key"] == {3, 4}
    assert r.manifest["stages"]["t_key"]["chunks_reused"] == 8
    q = _fresh(tmp_path, "t_key", 17)
    np.testing.assert_array_equal(_arr(p, "t_key"), _arr(q, "t_key"))
    # against the last run, frame 17 returns to its value and frame 2 (chunk 0) changes:
    # chunk 1 starts at keyframe 4 and reads 4..8, so chunks 0, 3 and 4 run
    _, _, ran = _run(tmp_path, "t_key", log, monkeypatch, edit=2)
    assert ran["t_key"] == {0, 3, 4}
    # the dry run predicts it from an edited PNG: frame 10 (chunk 2, frames 8..11; keyframe
    # 8) reaches chunks 1 (frames 5..7 read 8) and 2, not 3 (12..15 read 12..16)
    rows, _, _, starts, _ = _dry_then_run(tmp_path, "t_keyc", log, monkeypatch)
    assert "2 of 6 chunks (window 4, footprint" in rows["t_keyc"], rows["t_keyc"]
    assert {t0 // 4 for t0 in starts} == {1, 2}
    si = dag.REGISTRY["t_key"].impls["np"]
    assert si.span_of(si.config(), 12, 16, 40) == (12, 17)
    assert si.span_of(si.config(), 36, 40, 40) == (36, 40)
    bad = dag.StageImpl(**{**si.__dict__, "footprint": lambda c, t0, t1, T: (0, T)})
    with pytest.raises(StageError, match="footprint"):
        bad.span_of(si.config(), 12, 16, 40)
    with pytest.raises(StageError, match="footprint"):
        stage("t_badfoot", kind="whole", footprint=lambda c, a, b, T: (a, b))(lambda: {})


def test_a_footprint_per_role_narrows_only_that_role(tmp_path, monkeypatch):
    """t_pair (window (0, 1)) reads role a one frame past its chunk, role b (t_loc) on its
    own frames ({"b": (t0, t1)}): frame 16 of t_loc (chunk 4's first) reruns chunk 4 only,
    where the window alone would rerun chunk 3 too; equal to a fresh run."""
    log = tmp_path / "log.txt"
    _run(tmp_path, "t_pair", log, monkeypatch)
    r, p, ran = _run(tmp_path, "t_pair", log, monkeypatch, edit=16)
    assert ran["t_pair"] == {4}
    assert r.manifest["stages"]["t_pair"]["chunks_reused"] == 9
    q = _fresh(tmp_path, "t_pair", 16)
    np.testing.assert_array_equal(_arr(p, "t_pair"), _arr(q, "t_pair"))
    si = dag.REGISTRY["t_pair"].impls["np"]
    assert si.span_of(si.config(), 12, 16, 40, "a") == (12, 17)
    assert si.span_of(si.config(), 12, 16, 40, "b") == (12, 16)
    assert si.span_of(si.config(), 36, 40, 40, "a") == (36, 40)


def test_a_one_sided_window_reruns_the_chunks_it_reaches_forward_only(tmp_path, monkeypatch):
    """window=(3, 0) (a warm-up before each chunk, nothing after): frame 17 (chunk 4, frames
    16..19) reaches chunk 5 (which reads from frame 17), not chunk 3 (nor chunk 6, from 21);
    the result is a full recomputation's. The dry run predicts it from an edited PNG."""

    log = tmp_path / "log.txt"
    _run(tmp_path, "t_warm", log, monkeypatch)
    r, p, ran = _run(tmp_path, "t_warm", log, monkeypatch, edit=17)
    assert ran["t_warm"] == {4, 5}
    q = _fresh(tmp_path, "t_warm", 17)
    np.testing.assert_allclose(_arr(p, "t_warm"), _arr(q, "t_warm"), rtol=0, atol=1e-6)
    # frame 10 of a frames folder (chunk 2, frames 8..11) reaches chunk 3 (reads from 9)
    rows, _, _, starts, _ = _dry_then_run(tmp_path, "t_warmc", log, monkeypatch)
    assert "2 of 6 chunks (window 3 before, 0 after" in rows["t_warmc"], rows["t_warmc"]
    assert starts == [8, 12]


def test_a_stage_that_reads_only_the_camera_intrinsics_keeps_every_chunk_after_a_pixel_edit(
        tmp_path, monkeypatch):
    """reads={"camera": ("K",)}: an edited PNG changes the camera's frames in chunk 2, not its
    K nor its frames' size, so none of the stage's chunks runs again (the dry run says so
    too) and the artifact is a fresh run's; reading the undeclared pixels is an error."""
    log = tmp_path / "log.txt"
    rows, p, r, _, values = _dry_then_run(tmp_path, "t_size", log, monkeypatch)
    assert "1 of 6 chunks" in rows["camera"], rows["camera"]
    assert "0 of 6 chunks" in rows["t_size"], rows["t_size"]
    assert "t_size" not in log.read_text()
    assert r.manifest["stages"]["t_size"]["chunks_reused"] == 6
    q = dag.plan(dag.load_config(values={**values, "store": str(tmp_path / "clean")}),
                 until="t_size")
    executor.run(q, quiet=True)
    np.testing.assert_array_equal(_arr(p, "t_size", "v"), _arr(q, "t_size", "v"))
    with pytest.raises(FlowError, match=r"t_peek/np: reads camera.frames's values but "
                                        r"declares reads"):
        executor.run(dag.plan(dag.load_config(values=values), until="t_peek"), quiet=True)
    with pytest.raises(StageError, match="reads is for per-frame stages"):
        stage("t_reads_whole", impl="np", reads={"camera": ("K",)})(lambda camera, *, cfg: {})


def test_a_changed_parameter_reuses_nothing(tmp_path, monkeypatch):
    log = tmp_path / "log.txt"
    _run(tmp_path, "t_loc", log, monkeypatch)
    r, _, ran = _run(tmp_path, "t_loc", log, monkeypatch, gain=3.0)   # another identity
    assert ran["t_loc"] == set(range(10)) and "chunks_reused" not in r.manifest["stages"]["t_loc"]


def test_dry_run_says_how_many_chunks_would_run(tmp_path, monkeypatch):
    import cli

    log = tmp_path / "log.txt"
    _run(tmp_path, "t_loc", log, monkeypatch)
    cfg = tmp_path / "c.yaml"
    cfg.write_text(f"modules: [flowtest_stages]\nchunk: 4\nstore: {tmp_path / 'store'}\n"
                   "t_edit: {frames: 40, size: 8, edit_frame: 17}\n")
    # t_edit's key changed (its own parameter): it must run before t_loc's chunks are known
    r = CliRunner().invoke(cli.main, ["run", str(cfg), "--until", "t_loc", "-n"])
    assert r.exit_code == 0, r.output
    rows = {ln.split()[0]: ln for ln in r.output.splitlines()[2:]}
    assert "would run" in rows["t_edit"] and "inputs change first" in rows["t_loc"]
    monkeypatch.setenv("FLOWTEST_LOG", str(log))
    executor.run(dag.plan(dag.load_config(cfg), until="t_edit"), quiet=True)
    log.write_text("")
    r = CliRunner().invoke(cli.main, ["run", str(cfg), "--until", "t_loc", "-n"])
    rows = {ln.split()[0]: ln for ln in r.output.splitlines()[2:]}
    assert "cached" in rows["t_edit"] and "1 of 10 chunks (9 reused from" in rows["t_loc"]
    assert not log.read_text().count("t_loc")           # a dry run computes nothing


def test_an_edited_png_of_a_folder_reruns_one_chunk_of_the_camera(tmp_path):
    """The real path: decode of a frames folder, then camera (per-frame, window 0)."""
    import cv2

    folder, values = _run_then_edit(tmp_path, "camera", toy=False)
    os.utime(folder / "f010.png", None)
    p = dag.plan(dag.load_config(values=values), until="camera")
    rows = {r[0]: r[2] for r in executor.dry_run(p)}       # predicted before decode runs
    assert "frames 10..10 may change (changed source frames)" in rows["decode"]
    assert rows["camera"].startswith("inputs change first; 1 of 6 chunks (window 0")
    r = executor.run(p, quiet=True)
    rec = r.manifest["stages"]
    assert rec["decode"]["status"] == "ran"                # the source is read again
    assert rec["camera"]["chunks_run"] == 1 and rec["camera"]["chunks_reused"] == 5
    frames = np.asarray(p.store.artifact("camera", p.nodes["camera"].key).group()["frames"][10])
    img = cv2.cvtColor(cv2.imread(str(folder / "f010.png")), cv2.COLOR_BGR2RGB)
    assert (frames[:8, :8] == img[:8, :8]).all()


def test_camera_stores_links_to_decodes_frames_not_a_copy(tmp_path):
    """Issue 16 item 3: a stage output returned as dag.unchanged(input) is stored as hard
    links to the input's zarr chunks, and reads back the same."""
    values = {"store": str(tmp_path / "s"), "chunk": 4,
              "scene": {"frames": 8, "width": 160, "height": 120}, "decode": {"impl": "scene"},
              "camera": {"impl": "fov"}}
    p = dag.plan(dag.load_config(values=values), until="camera")
    executor.run(p, quiet=True)
    dec = p.store.artifact("decode", p.nodes["decode"].key)
    cam = p.store.artifact("camera", p.nodes["camera"].key)
    np.testing.assert_array_equal(np.asarray(cam.group()["frames"][...]),
                                  np.asarray(dec.group()["frames"][...]))
    ino = {f.relative_to(dec.dir / "data" / "frames").as_posix(): f.stat().st_ino
           for f in (dec.dir / "data" / "frames" / "c").rglob("*") if f.is_file()}
    got = {f.relative_to(cam.dir / "data" / "frames").as_posix(): f.stat().st_ino
           for f in (cam.dir / "data" / "frames" / "c").rglob("*") if f.is_file()}
    assert got == ino and len(got) == 2                   # 8 frames in chunks of 4
    assert cam.done_info()["content_hash"]["frames"] == dec.done_info()["content_hash"]["frames"]


def _solved(tmp_path, store, edit, settle=True):
    p = dag.plan(dag.load_config(values={**_cfg(tmp_path, edit=edit).values, "settle": settle,
                                         "store": str(tmp_path / store)}), until="t_after")
    return p


def test_a_whole_clip_stage_keeps_values_within_its_precision(tmp_path, monkeypatch):
    """t_solve (whole clip) moves every frame by ~1e-9 when frame 17 changes; it declares
    settle 1e-6, so only chunk 4 of its output changes and t_after reruns that chunk alone.
    The kept values are within the tolerance of a fresh computation, and exactly it where
    they changed; `settle: false` stores the fresh values (and reruns every chunk)."""
    log = tmp_path / "log.txt"
    monkeypatch.setenv("FLOWTEST_LOG", str(log))
    executor.run(_solved(tmp_path, "store", -1), quiet=True, workers=2)
    log.write_text("")
    p = _solved(tmp_path, "store", 17)
    r = executor.run(p, quiet=True, workers=2)
    ran = {int(ln.split()[1]) // 4 for ln in log.read_text().splitlines() if "t_after" in ln}
    assert ran == {4}
    art = p.store.artifact("t_solve", p.nodes["t_solve"].key)
    settled = art.attrs()["settled"]
    assert settled["kept"] == {"x": 9, "c": 1, "attrs": 1} and settled["of"]["x"] == 10
    assert r.manifest["stages"]["t_after"]["chunks_reused"] == 9
    # the reused chunks of a 1-D output are there (hard links of files, not of folders)
    after = p.store.artifact("t_after", p.nodes["t_after"].key)
    x_kept = np.asarray(art.array("x")[...])
    np.testing.assert_allclose(np.asarray(after.array("y")[...]),
                               x_kept * 2.0 + float(art.array("c")[0]), rtol=1e-12)
    fresh = _solved(tmp_path, "fresh", 17)
    executor.run(fresh, quiet=True, workers=2)
    fa = fresh.store.artifact("t_solve", fresh.nodes["t_solve"].key)
    x, fx = np.asarray(art.array("x")[...]), np.asarray(fa.array("x")[...])
    assert not np.array_equal(x, fx)                      # kept values: not the fresh ones,
    np.testing.assert_allclose(x, fx, rtol=0, atol=1e-6)  # but within the tolerance of them
    np.testing.assert_array_equal(x[16:20], fx[16:20])    # the changed chunk: the fresh one
    assert art.attrs()["total_e9"] != fa.attrs()["total_e9"]
    # off: the fresh result, under other keys, every chunk downstream again
    log.write_text("")
    q = _solved(tmp_path, "store", 17, settle=False)
    assert q.nodes["t_solve"].key != p.nodes["t_solve"].key
    executor.run(q, quiet=True, workers=2)
    qa = q.store.artifact("t_solve", q.nodes["t_solve"].key)
    np.testing.assert_array_equal(np.asarray(qa.array("x")[...]), fx)
    assert "settled" not in qa.attrs()
    ran = {int(ln.split()[1]) // 4 for ln in log.read_text().splitlines() if "t_after" in ln}
    assert ran == set(range(10))


def test_settle_is_refused_where_it_cannot_apply():
    with pytest.raises(dag.StageError, match="not an output"):
        dag.stage("t_bad", impl="a", outputs={"x": "f64[T] a.u."}, settle={"y": 1e-6})
    with pytest.raises(dag.StageError, match="whole-clip"):
        dag.stage("t_bad", impl="b", kind="per_frame", outputs={"x": "f64[T] a.u."},
                  settle={"x": 1e-6})
    with pytest.raises(dag.StageError, match=">= 0"):
        dag.stage("t_bad", impl="c", outputs={"x": "f64[T] a.u."}, settle={"x": -1})


def test_dry_run_predicts_chunks_past_stages_that_have_not_run(tmp_path):
    """An edited PNG (frame 10 of 24, chunks of 4): `flow run -n` says which source frames
    changed, and carries them through camera (window 0), t_run (whole clip, declared causal
    spread from one frame before) and t_near (window 1); the run then does what it said.
    A calibration file is an input too: its new contents rerun every chunk of camera."""

    folder, values = _run_then_edit(tmp_path, "t_near")
    p = dag.plan(dag.load_config(values=values), until="t_near")
    rows = {r[0]: r[2] for r in executor.dry_run(p)}
    assert "frames 9..23 may change (declared spread: causal)" in rows["t_run"]
    # t_run's frames 9..23 are in its chunks 2..5; t_near's chunk 1 (4..7) reads frame 8
    # through its window: 5 chunks
    assert "5 of 6 chunks (window 1" in rows["t_near"]
    # camera computed first: t_run's input is then cached, and what changed in it is read
    # from its chunks' hashes against those t_run's previous artifact read (chunk 2)
    executor.run(dag.plan(dag.load_config(values=values), until="camera"), quiet=True)
    rows = {r[0]: r[2] for r in executor.dry_run(p)}
    assert "cached" in rows["camera"] or rows["camera"] == ""
    assert "frames 7..23 may change (declared spread: causal)" in rows["t_run"]
    r = executor.run(p, quiet=True)
    rec = r.manifest["stages"]
    assert rec["t_near"]["chunks_run"] == 5 and rec["t_near"]["chunks_reused"] == 1
    # a changed parameter: nothing to compare with, every chunk
    q = dag.plan(dag.load_config(values={**values, "chunk": 6}), until="t_near")
    rows = {r[0]: r[2] for r in executor.dry_run(q)}
    assert "no previous artifact with these parameters" in rows["camera"]
    # camera from a calibration file: same identity when the file changes, but no chunk of
    # it may be reused (the file's contents are part of every chunk's signature)
    cal = tmp_path / "cam.yaml"
    cal.write_text("fx: 50\nfy: 50\ncx: 32\ncy: 24\n")
    values["camera"] = {"impl": "file", "path": str(cal)}
    executor.run(dag.plan(dag.load_config(values=values), until="camera"), quiet=True)
    cal.write_text("fx: 60\nfy: 60\ncx: 32\ncy: 24\n")
    r = executor.run(dag.plan(dag.load_config(values=values), until="camera"), quiet=True)
    assert r.manifest["stages"]["camera"]["chunks_run"] == 6


def test_a_streaming_stage_takes_its_previous_chunks_where_what_it_reads_is_equal(
        tmp_path, monkeypatch):
    """t_stream reads only the top-left pixels of each frame: an edit of another pixel
    (frame 17's corner) gives it equal reads, and it links its previous artifact's chunks
    instead of computing; an edit it reads recomputes (and the values are a fresh run's)."""
    log = tmp_path / "log.txt"
    monkeypatch.setenv("FLOWTEST_LOG", str(log))

    def plan(store, **edit):
        v = _cfg(tmp_path, edit=17).values
        v = {**v, "store": str(tmp_path / store), "t_edit": {**v["t_edit"], **edit}}
        return dag.plan(dag.load_config(values=v), until="t_stream")

    def values(p):
        return np.asarray(p.store.artifact("t_stream", p.nodes["t_stream"].key)
                          .array("s")[...])

    executor.run(plan("s", edit_frame=-1), quiet=True)
    log.write_text("")
    p = plan("s", corner=True)
    executor.run(p, quiet=True)
    assert "t_stream" not in log.read_text()             # taken, not computed
    art = p.store.artifact("t_stream", p.nodes["t_stream"].key)
    old = next(p.store.artifact("t_stream", k) for k in p.store.stage_keys("t_stream")
               if k != art.key)
    f_new = art.dir / "data" / "s" / "c" / "0"
    f_old = old.dir / "data" / "s" / "c" / "0"
    assert f_new.stat().st_ino == f_old.stat().st_ino    # hard links
    fresh = plan("fresh", corner=True)
    executor.run(fresh, quiet=True)
    np.testing.assert_array_equal(values(p), values(fresh))
    log.write_text("")
    q = plan("s")                                         # frame 17 all +1: it reads it
    executor.run(q, quiet=True)
    assert "t_stream" in log.read_text()
    fresh = plan("fresh")
    executor.run(fresh, quiet=True)
    np.testing.assert_array_equal(values(q), values(fresh))
    assert not np.array_equal(values(q), values(p))


def test_a_streaming_stage_settles_the_chunks_its_change_has_faded_from(tmp_path):
    """t_ema (streaming, causal, settle 1e-6): frame 17's change fades tenfold a frame; the
    chunks where it is below 1e-6 keep the previous values (links), the others are fresh."""
    def plan(store, edit):
        return dag.plan(dag.load_config(values={**_cfg(tmp_path, edit=edit).values,
                                                "store": str(tmp_path / store)}), until="t_ema")

    def values(p):
        return np.asarray(p.store.artifact("t_ema", p.nodes["t_ema"].key).array("e")[...])

    executor.run(plan("s", -1), quiet=True)
    old = values(plan("s", -1))
    p = plan("s", 17)
    executor.run(p, quiet=True)
    fresh = plan("fresh", 17)
    executor.run(fresh, quiet=True)
    got, want = values(p), values(fresh)
    settled = p.store.artifact("t_ema", p.nodes["t_ema"].key).attrs()["settled"]
    k = settled["kept"]["e"]
    moved = np.abs(want - old).reshape(10, 4).max(axis=1)
    assert k == int((moved <= 1e-6).sum()) and 5 <= k < 10   # chunks 0..3 and the faded ones
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)
    for i in np.flatnonzero(moved > 1e-6):                    # changed chunks: fresh values
        np.testing.assert_array_equal(got[4 * i:4 * i + 4], want[4 * i:4 * i + 4])
    assert not np.array_equal(got, want)


def test_within_agrees_with_a_plain_reference():
    """executor._within (settle's comparison, vectorised) against the plain definition: the
    same NaNs and infinities, |a - b| <= tol in float64 elsewhere."""
    from executor import _within

    def reference(a, b, tol):
        a, b = a.astype(np.float64).ravel(), b.astype(np.float64).ravel()
        for x, y in zip(a, b):
            if np.isnan(x) or np.isnan(y) or np.isinf(x) or np.isinf(y):
                if not (x == y or (np.isnan(x) and np.isnan(y))):
                    return False
            elif abs(x - y) > tol:
                return False
        return True

    rng = np.random.default_rng(0)
    for dtype in (np.float16, np.float32, np.float64):
        for trial in range(40):
            a = rng.normal(0, 1, 50).astype(dtype)
            b = (a + rng.normal(0, 1e-3, 50) * (trial % 3)).astype(dtype)
            if trial % 4 == 1:
                a[3] = b[3] = np.nan
            if trial % 5 == 2:
                a[7], b[7] = np.inf, (np.inf if trial % 2 else 1.0)
            if trial % 7 == 3:
                b[9] = np.nan
            tol = 2e-3
            assert _within(a, b, tol) == reference(a, b, tol), (dtype, trial)
    for dtype in (np.uint8, np.int16, np.bool_):
        for trial in range(12):
            a = rng.integers(0, 2 if dtype is np.bool_ else 200, 50).astype(dtype)
            b = a.copy()
            b[trial % 50] = (not a[trial % 50]) if dtype is np.bool_ else a[trial % 50] + trial % 3
            for tol in (0, 1):
                assert _within(a, b, tol) == reference(a, b, tol), (dtype, trial, tol)


def test_a_whole_clip_stage_takes_its_memoised_parts_from_its_previous_artifact(tmp_path,
                                                                                monkeypatch):
    """t_memo (whole clip) memoises each frame's mean by the frame's content key: after an
    edit of frame 10 only that frame's mean is computed, the others are taken from the
    previous artifact (hard links); the result is a fresh run's. On a second edit the chain
    holds (the entries were linked into the new artifact, so gc of the first loses nothing)."""
    import shutil


    # 72 KiB frames: a frame per zarr chunk, so each frame has its own content key
    folder = _frames_folder(tmp_path, (128, 192, 3))
    log = tmp_path / "log.txt"
    monkeypatch.setenv("FLOWTEST_LOG", str(log))

    def run(store="s"):
        values = _folder_values(tmp_path, folder, store)
        log.write_text("")
        p = dag.plan(dag.load_config(values=values), until="t_memo")
        r = executor.run(p, quiet=True)
        art = p.store.artifact("t_memo", p.nodes["t_memo"].key)
        done = sorted(int(ln.split()[1]) for ln in log.read_text().split("\n")
                      if ln.startswith("t_memo"))
        return p, r, art, done

    _, _, first, done = run()
    assert done == list(range(24)) and len(list((first.dir / "memo").iterdir())) == 24
    _edit_png(folder, 10)
    p, r, art, done = run()
    assert done == [10]
    assert art.attrs()["_memo"] == {"taken": 23, "computed": 1}
    _, _, fresh, _ = run("fresh")
    np.testing.assert_allclose(np.asarray(art.array("m")[...]),
                               np.asarray(fresh.array("m")[...]), rtol=0, atol=1e-12)
    old = {f.name: f.stat().st_ino for f in (first.dir / "memo").iterdir()}
    new = {f.name: f.stat().st_ino for f in (art.dir / "memo").iterdir()}
    assert len(new) == 24 and sum(old.get(k) == v for k, v in new.items()) == 23
    shutil.rmtree(first.dir)                # as gc would: the entries live on in art's
    _edit_png(folder, 3)
    _, _, _, done = run()
    assert done == [3]


def test_decode_of_a_folder_decodes_only_the_chunks_of_edited_images(tmp_path,
                                                                      monkeypatch):
    """Frame 10 of a 24-frame folder edited (chunks of 4): decode reads chunk 2's images
    again and links the others to its previous artifact; the frames equal a fresh decode."""

    from stages.io import _video

    read = []
    real = _video.iter_frames

    def iter_frames(info, t0=0, t1=None):
        read.append((t0, info.frames if t1 is None else t1))
        return real(info, t0, t1)

    monkeypatch.setattr(_video, "iter_frames", iter_frames)
    # 72 KiB frames: a frame per zarr chunk, so each frame has its own content key
    folder = _frames_folder(tmp_path, (128, 192, 3))

    def run(store):
        values = _folder_values(tmp_path, folder, store, toy=False)
        p = dag.plan(dag.load_config(values=values), until="decode")
        executor.run(p, quiet=True)
        return p.store.artifact("decode", p.nodes["decode"].key)

    first = run("s")
    _edit_png(folder, 10)
    read.clear()
    art = run("s")
    assert art.key != first.key and read == [(8, 12)]
    np.testing.assert_array_equal(np.asarray(art.array("frames")[...]),
                                  np.asarray(run("fresh").array("frames")[...]))


def test_a_reader_that_declares_no_attrs_of_its_input_skips_its_clip_wide_summary(
        tmp_path, monkeypatch):
    """reads={"src": ("v",)}: the input's attrs (a whole-clip stage's summary of every frame,
    like pose's median reprojection error) are not in the chunk signatures, so an edit of frame
    17 reruns the chunk holding it only; a reader that names the attr ("@total"), or declares
    no reads, reruns every chunk; reading an undeclared attr is an error naming the fix."""
    log = tmp_path / "log.txt"
    for until in ("t_by_frame", "t_by_frame_only", "t_by_total"):
        _run(tmp_path, until, log, monkeypatch)
    ran = {}
    for until in ("t_by_frame", "t_by_frame_only", "t_by_total"):
        r, p, got = _run(tmp_path, until, log, monkeypatch, edit=17)
        ran[until] = got.get(until, set())
        fresh = _fresh(tmp_path, until, 17)
        np.testing.assert_array_equal(_arr(p, until, "w"), _arr(fresh, until, "w"))
    assert ran["t_by_frame_only"] == {17 // 4}
    assert ran["t_by_frame"] == ran["t_by_total"] == set(range(10))
    with pytest.raises(FlowError, match=r"t_total_peek/np: reads t_summary's attr 'total' "
                                        r"but declares reads .* name it there as '@total'"):
        executor.run(dag.plan(_cfg(tmp_path, edit=17), until="t_total_peek"), quiet=True)
