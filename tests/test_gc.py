"""gc safety (issue 15, items 1-4): a live run keeps what it made and will read, a killed gc
leaves every artifact whole or absent, links are never followed, what named configs need is
kept, and nothing goes without asking. The run and kill cases are real processes."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import dag
import executor
import store as st

TESTS = Path(__file__).resolve().parent
ROOT = TESTS.parent


@pytest.fixture(autouse=True)
def _tests_on_path(monkeypatch):
    monkeypatch.syspath_prepend(str(TESTS))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(TESTS), str(ROOT),
                                                      os.environ.get("PYTHONPATH", "")]))


def _config(tmp_path: Path, name: str = "c.yaml", **sections) -> Path:
    body = {"t_src": "{frames: 24, size: 16}", **sections}
    text = f"modules: [flowtest_stages]\nstore: {tmp_path / 'store'}\nchunk: 4\n"
    text += "".join(f"{k}: {v}\n" for k, v in body.items())
    p = tmp_path / name
    p.write_text(text)
    return p


def _flow(*args, cwd, check=True, **kw):
    r = subprocess.run([sys.executable, "-m", "cli", *args], cwd=cwd, capture_output=True,
                       text=True, timeout=300, **kw)
    if check:
        assert r.returncode == 0, r.stderr
    return r


def _plan(cfg_path: Path, until="t_sum", overrides=()):
    return dag.plan(dag.load_config(cfg_path, list(overrides)), until=until)


def _intact_or_absent(store: st.Store):
    """No artifact is marked done without all of its data: every frame of a done one is there
    (the test stages' images are never all zero; a lost chunk reads as zeros)."""
    for art in store.all_artifacts():
        assert not art.damaged(), art.dir
        if art.is_done():
            img = np.asarray(art.group()["img"][...])
            assert (img.reshape(len(img), -1).max(axis=1) > 0).all(), art.dir


def test_gc_during_a_run_keeps_what_the_run_made_and_will_read(tmp_path):
    cfg = _config(tmp_path, t_map="{gain: 2.0, sleep: 0.4}")
    p = _plan(cfg)
    src = p.store.artifact("t_src", p.nodes["t_src"].key)
    run = subprocess.Popen([sys.executable, "-m", "cli", "run", str(cfg), "--until", "t_sum",
                            "--workers", "1", "-q"], cwd=tmp_path, stderr=subprocess.PIPE,
                           text=True)
    deadline = time.time() + 120
    while not src.is_done() and time.time() < deadline:   # t_src done, t_map reading it
        time.sleep(0.02)
    assert src.is_done() and run.poll() is None
    gc = _flow("gc", "--config", str(cfg), "--yes", cwd=tmp_path)
    assert src.is_done(), gc.stderr        # before the fix: removed, and the run failed
    assert "live run" in gc.stderr
    assert run.wait(timeout=120) == 0, run.stderr.read()
    total = np.asarray(p.store.artifact("t_sum", p.nodes["t_sum"].key).group()["total"][...])
    img = np.asarray(src.group()["img"][...])
    np.testing.assert_allclose(total, (2.0 * img).sum(axis=(1, 2)), rtol=1e-6)
    # ended, the run's manifest says what it finished, and gc keeps its artifacts
    assert st.collect(p.store).removed == []


def test_a_killed_gc_leaves_every_artifact_whole_or_absent(tmp_path):
    cfg = _config(tmp_path, t_src="{frames: 96, size: 48}")
    for gain in range(1, 9):                               # 8 t_map artifacts, 24 chunks each
        executor.run(_plan(cfg, "t_map", [f"t_map.gain={gain}"]), quiet=True, workers=2)
    store = _plan(cfg).store
    n0 = len(store.all_artifacts())
    for trial in range(3):
        gc = subprocess.Popen([sys.executable, "-m", "cli", "gc", "--config", str(cfg),
                               "--keep-runs", "0", "--yes"], cwd=tmp_path,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.time() + 60
        while (gc.poll() is None and time.time() < deadline
               and len(store.all_artifacts()) == n0):
            time.sleep(0.001)
        time.sleep(0.002 * trial)
        gc.send_signal(signal.SIGKILL)
        gc.wait()
        _intact_or_absent(store)
        n0 = len(store.all_artifacts())
    # leftovers of the kills are cleaned by the next gc, and every config still runs right
    executor.run(_plan(cfg, "t_map", ["t_map.gain=3"]), quiet=True, workers=2)
    st.collect(store, keep_runs=1)
    assert not [d for d in (store.root / "tmp").iterdir() if d.name.startswith("gc-")]
    p = _plan(cfg, "t_map", ["t_map.gain=3"])
    a = p.store.artifact("t_map", p.nodes["t_map"].key)
    s = p.store.artifact("t_src", p.nodes["t_src"].key)
    np.testing.assert_allclose(np.asarray(a.group()["img"][...]),
                               3.0 * np.asarray(s.group()["img"][...]), rtol=1e-6)


def test_an_artifact_marked_done_without_its_arrays_is_recomputed(tmp_path):
    cfg = _config(tmp_path)
    p = _plan(cfg, "t_map")
    executor.run(p, quiet=True, workers=1)
    art = p.store.artifact("t_map", p.nodes["t_map"].key)
    import shutil

    shutil.rmtree(art.dir / "data" / "img")   # what a killed older gc left: done.json, no data
    assert art.damaged() and not art.is_done()
    assert dag.state_of(p, "t_map")["state"] != "done"
    r = executor.run(_plan(cfg, "t_map"), quiet=True, workers=1)
    assert r.ran == ["t_map"] and art.is_done()
    src = p.store.artifact("t_src", p.nodes["t_src"].key)
    np.testing.assert_allclose(np.asarray(art.group()["img"][...]),
                               2.0 * np.asarray(src.group()["img"][...]), rtol=1e-6)


def test_gc_follows_no_link_and_refuses_a_folder_that_is_not_a_store(tmp_path):
    cfg = _config(tmp_path)
    p = _plan(cfg, "t_src")
    executor.run(p, quiet=True, workers=1)
    outside = tmp_path / "precious"
    (outside / "k").mkdir(parents=True)
    (outside / "k" / "done.json").write_text("{}")
    (outside / "keep.partial").write_text("mine")
    (p.store.root / "artifacts" / "linked").symlink_to(outside, target_is_directory=True)
    (p.store.root / "artifacts" / "t_src" / "other").symlink_to(outside / "k")
    rep = st.collect(p.store, keep_runs=0)
    assert (outside / "k" / "done.json").exists() and (outside / "keep.partial").exists()
    assert all(not r.startswith("linked/") and r != "t_src/other" for r, _ in rep.removed)
    with pytest.raises(st.NotAStore, match="not a wristflow store"):
        st.collect(st.Store(outside))
    assert (outside / "keep.partial").exists()
    r = _flow("gc", "--store", str(outside), "--yes", cwd=tmp_path, check=False)
    assert r.returncode == 2 and "not a wristflow store" in r.stderr
    assert "Traceback" not in r.stderr


def test_gc_cleans_tmp_leftovers_but_not_those_of_a_stage_being_written(tmp_path):
    cfg = _config(tmp_path)
    p = _plan(cfg, "t_src")
    executor.run(p, quiet=True, workers=1)
    tmp = p.store.root / "tmp"
    for d in ("gc-t_src-abc-1-2", "t_sum-x1y2", "t_src-q9"):
        (tmp / d).mkdir(parents=True)
        (tmp / d / "f").write_text("x")
    holder = st.ArtifactLock(p.store.root / "locks" / "t_src-feedbeef.lock", "other").acquire()
    try:
        rep = st.collect(p.store)
    finally:
        holder.release()
    assert sorted(d.name for d in tmp.iterdir()) == ["t_src-q9"] and rep.tmp_dirs == 2


def test_gc_keeps_what_named_configs_need_and_asks_first(tmp_path):
    clip = _config(tmp_path, "clip.yaml", t_map="{gain: 7.0}")
    _flow("run", str(clip), "--until", "t_map", "-q", cwd=tmp_path)
    for gain in (1, 2, 3):                                  # newer runs fill --keep-runs 1
        _flow("run", str(clip), "--until", "t_map", "-q", "--set", f"t_map.gain={gain}",
              cwd=tmp_path)
    p = _plan(clip, "t_map")
    kept = p.store.artifact("t_map", p.nodes["t_map"].key)
    # no terminal and no --yes: it says what would go and removes nothing
    r = _flow("gc", "--config", str(clip), "--keep-runs", "1", cwd=tmp_path, check=False,
              stdin=subprocess.DEVNULL)
    assert r.returncode == 2 and "--yes" in r.stderr and len(p.store.stage_keys("t_map")) == 4
    assert "would remove t_map/" in r.stdout
    # keeping the config's keys (what `flow gc CONFIG` does) keeps its result; the other
    # unreferenced points go
    keys = {(n, node.key) for n, node in p.nodes.items()}
    rep = st.collect(p.store, keep_runs=1, keep_keys=keys)
    assert kept.is_done() and len(p.store.stage_keys("t_map")) == 2 and len(rep.removed) == 2


def test_flow_gc_with_a_config_keeps_every_artifact_that_config_needs(tmp_path):
    """`flow gc CONFIG` plans CONFIG (keys only, nothing runs) and keeps its artifacts even
    with --keep-runs 0; an artifact no config and no run needs goes."""
    store = st.Store(tmp_path / "s")
    p = dag.plan(dag.load_config(None), store=store.root)
    for stage, key in [("splat", p.nodes["splat"].key), ("splat", "f" * 32)]:
        art = store.artifact(stage, key)
        (art.dir / "data").mkdir(parents=True)
        (art.dir / "data" / "zarr.json").write_text("{}")
        art.done_path.write_text('{"outputs": [], "files": []}')
    store.mark()
    demo = ROOT / "configs" / "demo.yaml"
    r = _flow("gc", str(demo), "--store", str(store.root), "--keep-runs", "0", "--yes",
              cwd=tmp_path)
    assert store.stage_keys("splat") == [p.nodes["splat"].key], r.stderr
