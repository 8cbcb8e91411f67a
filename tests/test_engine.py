"""Engine behaviour: what runs and what does not after each kind of change, resume after a
SIGKILL, locks, gc, sweeps and the distributed scheduler, on the small stages of
flowtest_stages.py."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import dag
import executor
import store as st

TESTS = Path(__file__).resolve().parent


@pytest.fixture(autouse=True)
def _tests_on_path(monkeypatch):
    monkeypatch.syspath_prepend(str(TESTS))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")]))


def _cfg(tmp_path, **sections):
    values = {"modules": ["flowtest_stages"], "store": str(tmp_path / "store"), "chunk": 8}
    values.update(sections)
    return dag.load_config(values=values)


def _run(tmp_path, until="t_sum", force=None, workers=2, **sections):
    cfg = _cfg(tmp_path, **sections)
    p = dag.plan(cfg, until=until)
    return executor.run(p, force=force, workers=workers, quiet=True), p


def _read(p: dag.Plan, stage: str, out: str) -> np.ndarray:
    return np.asarray(p.store.artifact(stage, p.nodes[stage].key).group()[out][...])


# ---------------------------------------------------------------------------------------------
# cache behaviour
# ---------------------------------------------------------------------------------------------
def test_unchanged_config_runs_nothing(tmp_path):
    r1, p = _run(tmp_path)
    assert r1.ran == ["t_src", "t_map", "t_sum"]
    r2, _ = _run(tmp_path)
    assert r2.ran == [] and r2.cached == ["t_src", "t_map", "t_sum"]
    total = _read(p, "t_sum", "total")
    img = _read(p, "t_src", "img")
    np.testing.assert_allclose(total, (img * 2.0).sum(axis=(1, 2)), rtol=1e-6)


def test_changed_parameter_reruns_that_stage_and_dependants_only(tmp_path):
    _run(tmp_path)
    r, p = _run(tmp_path, t_map={"gain": 3.0})
    assert r.ran == ["t_map", "t_sum"] and r.cached == ["t_src"]
    np.testing.assert_allclose(_read(p, "t_map", "img"), _read(p, "t_src", "img") * 3.0)
    r, _ = _run(tmp_path, t_sum={"offset": 1.0})
    assert r.ran == ["t_sum"]


def test_until_runs_only_what_the_stage_needs(tmp_path):
    r, p = _run(tmp_path, until="t_map")
    assert r.ran == ["t_src", "t_map"] and "t_sum" not in p.nodes


def test_force_reruns_stage_and_downstream(tmp_path):
    _run(tmp_path)
    r, _ = _run(tmp_path, force="t_map")
    assert r.ran == ["t_map", "t_sum"] and r.cached == ["t_src"]


def test_non_frame_output_of_per_frame_stage_is_written(tmp_path):
    _, p = _run(tmp_path, until="t_src", t_src={"value": 3.0})
    np.testing.assert_array_equal(_read(p, "t_src", "scale"), [3.0, 2.0])


def _module_copy(tmp_path) -> Path:
    d = tmp_path / "mods"
    d.mkdir()
    shutil.copy(TESTS / "flowtest_stages.py", d / "flowtest_stages.py")
    return d


def _flow(args, cwd, env_path, check=True, **kw):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(env_path), os.environ.get("PYTHONPATH", "")]))
    r = subprocess.run([sys.executable, "-m", "cli", *args], cwd=cwd, env=env,
                       capture_output=True, text=True, timeout=120, **kw)
    if check and r.returncode != 0:
        raise AssertionError(f"flow {args} failed ({r.returncode}):\n{r.stderr}")
    return r


def _last_manifest(store_dir: Path) -> dict:
    return json.loads(sorted((store_dir / "runs").glob("*.json"))[-1].read_text())


def _ran(store_dir: Path) -> list[str]:
    m = _last_manifest(store_dir)
    return [n for n in m["order"] if m["stages"][n]["status"] != "cached"]


def test_comment_edit_runs_nothing_code_edit_reruns_dependants(tmp_path):
    mods = _module_copy(tmp_path)
    (tmp_path / "c.yaml").write_text(f"modules: [flowtest_stages]\nstore: {tmp_path / 's'}\n")
    args = ["run", str(tmp_path / "c.yaml"), "--until", "t_sum", "-q"]
    _flow(args, tmp_path, mods)
    assert _ran(tmp_path / "s") == ["t_src", "t_map", "t_sum"]
    src = mods / "flowtest_stages.py"
    # a comment, a docstring and reformatting: nothing runs
    text = src.read_text()
    text = text.replace("def t_map(src, *, cfg, t):\n",
                        "def t_map(src, *, cfg, t):  # a new comment\n    \"\"\"Doc.\"\"\"\n\n")
    src.write_text(text)
    _flow(args, tmp_path, mods)
    assert _ran(tmp_path / "s") == []
    # a real code change in t_map: it and its dependants run, not its module neighbour t_src
    src.write_text(text.replace("* cfg.gain}", "* cfg.gain + 0.0}"))
    _flow(args, tmp_path, mods)
    assert _ran(tmp_path / "s") == ["t_map", "t_sum"]
    # a change in a helper the module shares (here the config class of t_src): t_src re-keys
    src.write_text(src.read_text().replace("size: int = 16", "size: int = 16  # px\n    spare: int = 0"))
    _flow(args, tmp_path, mods)
    assert _ran(tmp_path / "s") == ["t_src", "t_map", "t_sum"]


def test_code_edit_in_one_module_reruns_only_its_stage_and_dependants(tmp_path):
    mods = _module_copy(tmp_path)
    (mods / "flowtest_tail.py").write_text(textwrap.dedent('''
        import numpy as np
        from dag import stage

        @stage("t_tail", impl="a", auto=False, inputs={"m": "t_map"}, outputs={"x": "f64[T] a.u."})
        def t_tail(m, *, cfg):
            return {"x": np.asarray(m["img"][...]).mean(axis=(1, 2)).astype(np.float64)}
    '''))
    (tmp_path / "c.yaml").write_text(
        f"modules: [flowtest_stages, flowtest_tail]\nstore: {tmp_path / 's'}\n")
    args = ["run", str(tmp_path / "c.yaml"), "--until", "t_tail", "-q"]
    _flow(args, tmp_path, mods)
    tail = mods / "flowtest_tail.py"
    tail.write_text(tail.read_text().replace(".mean(axis=(1, 2))", ".mean(axis=(2, 1))"))
    _flow(args, tmp_path, mods)
    assert _ran(tmp_path / "s") == ["t_tail"]


# ---------------------------------------------------------------------------------------------
# resume after SIGKILL
# ---------------------------------------------------------------------------------------------
def test_sigkilled_per_frame_stage_resumes_and_is_byte_identical(tmp_path, monkeypatch):
    mods = TESTS
    store_dir = tmp_path / "s"
    (tmp_path / "c.yaml").write_text(textwrap.dedent(f"""
        modules: [flowtest_stages]
        store: {store_dir}
        chunk: 4
        t_src: {{frames: 48, size: 24, sleep: 0.25}}
    """))
    log = tmp_path / "log.txt"
    env = dict(os.environ, FLOWTEST_LOG=str(log),
               PYTHONPATH=os.pathsep.join([str(mods), os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.Popen([sys.executable, "-m", "cli", "run", str(tmp_path / "c.yaml"),
                             "--until", "t_src", "--workers", "1", "-q"], cwd=tmp_path, env=env)
    cfg = dag.load_config(tmp_path / "c.yaml")
    p = dag.plan(cfg, until="t_src")
    art = p.store.artifact("t_src", p.nodes["t_src"].key)
    deadline = time.time() + 60
    while len(art.chunks_done()) < 4 and time.time() < deadline:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done_before = set(art.chunks_done())
    n_before = len(done_before)
    assert 4 <= n_before < 12 and not art.is_done()
    assert dag.state_of(p, "t_src")["state"] == f"partial {n_before}/12"  # what `flow status` shows
    log.write_text("")
    monkeypatch.setenv("FLOWTEST_LOG", str(log))
    # the rerun computes only the missing chunks
    r = executor.run(dag.plan(dag.load_config(tmp_path / "c.yaml"), until="t_src"), workers=1,
                quiet=True)
    rec = r.manifest["stages"]["t_src"]
    assert rec["status"] == "resumed" and rec["chunks_run"] == 12 - n_before
    computed = sorted(int(x) for x in log.read_text().split()[1::2])
    assert computed == [4 * i for i in range(12) if i not in done_before]
    # byte-identical to an uninterrupted run in another store
    clean = dag.load_config(tmp_path / "c.yaml", ["store=" + str(tmp_path / "clean")])
    pc = dag.plan(clean, until="t_src")
    executor.run(pc, workers=2, quiet=True)
    a = np.asarray(art.group()["img"][...])
    b = _read(pc, "t_src", "img")
    assert a.tobytes() == b.tobytes()
    ha = art.done_info()["content_hash"]
    hb = pc.store.artifact("t_src", pc.nodes["t_src"].key).done_info()["content_hash"]
    assert ha == hb


# ---------------------------------------------------------------------------------------------
# hashing
# ---------------------------------------------------------------------------------------------
def test_hash_is_stable_across_processes_and_canonical():
    value = {"b": [1, 2.5, "x", None, True], "a": {"z": np.arange(6, dtype=np.int16).reshape(2, 3)}}
    here = st.tokenize(value)
    code = ("import numpy as np, store; print(store.tokenize({'a': {'z': np.arange(6, "
            "dtype=np.int16).reshape(2, 3)}, 'b': [1, 2.5, 'x', None, True]}))")
    other = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                           check=True, env=dict(os.environ, PYTHONHASHSEED="123")).stdout.strip()
    assert here == other
    assert st.tokenize({"x": 1, "y": 2}) == st.tokenize({"y": 2, "x": 1})
    assert st.tokenize([1, 2]) != st.tokenize([2, 1])
    assert st.tokenize(1) != st.tokenize("1") != st.tokenize(1.5)
    assert st.tokenize(np.zeros(3, np.float32)) != st.tokenize(np.zeros(3, np.float64))


@pytest.mark.parametrize("bad", [object(), {1, 2}, Path("/tmp"), float("nan"), {1: "a"},
                                 np.array([object()]), lambda: 0])
def test_unhashable_values_are_rejected(bad):
    with pytest.raises(st.UnhashableError):
        st.tokenize({"p": bad})


def test_external_files_enter_by_content(tmp_path):
    cache = st.FileHashCache(tmp_path / "fh.json")
    f = tmp_path / "a.bin"
    f.write_bytes(b"hello")
    h1 = cache.hash_path(f)
    g = tmp_path / "b.bin"
    g.write_bytes(b"hello")
    assert cache.hash_path(g) == h1
    f.write_bytes(b"hellO")
    assert cache.hash_path(f) != h1
    cache.save()
    assert st.FileHashCache(tmp_path / "fh.json").hash_path(g) == h1


# ---------------------------------------------------------------------------------------------
# locks, gc, distributed, sweep
# ---------------------------------------------------------------------------------------------
def test_second_run_waits_for_the_lock_or_says_who_holds_it(tmp_path):
    cfg = _cfg(tmp_path)
    p = dag.plan(cfg, until="t_src")
    art = p.store.artifact("t_src", p.nodes["t_src"].key)
    holder = st.ArtifactLock(art.lock_path(), "holder-run").acquire()
    with pytest.raises(dag.FlowError, match="locked by run holder-run"):
        executor.run(p, quiet=True, lock_timeout=0.3)
    threading.Timer(0.4, holder.release).start()
    r = executor.run(p, quiet=True, lock_timeout=10)
    assert r.ran == ["t_src"]


def test_two_concurrent_runs_share_work_without_corruption(tmp_path):
    results = []

    def go():
        results.append(_run(tmp_path, t_src={"sleep": 0.05})[0])

    th = [threading.Thread(target=go) for _ in range(2)]
    [t.start() for t in th]
    [t.join() for t in th]
    ran = sorted(len(r.ran) for r in results)
    assert sum(ran) == 3  # each stage computed exactly once between the two runs
    _, p = _run(tmp_path)
    np.testing.assert_allclose(_read(p, "t_map", "img"), _read(p, "t_src", "img") * 2)


def test_gc_removes_unreferenced_artifacts(tmp_path):
    _run(tmp_path, t_map={"gain": 2.0})
    r, p = _run(tmp_path, t_map={"gain": 5.0})
    store_ = p.store
    assert len(store_.stage_keys("t_map")) == 2
    (store_.root / "artifacts" / "t_src" / "junk.partial").write_text("x")
    rep = st.collect(store_, keep_runs=1)
    assert store_.stage_keys("t_map") == [p.nodes["t_map"].key]
    assert store_.stage_keys("t_src") == [p.nodes["t_src"].key]
    assert rep.partial_files == 1 and len(rep.removed) == 2
    assert _run(tmp_path, t_map={"gain": 5.0})[0].ran == []


def test_distributed_scheduler_gives_the_same_result(tmp_path):
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        cfg = _cfg(tmp_path / "d")
        p = dag.plan(cfg, until="t_map")
        r = executor.run(p, scheduler=cluster.scheduler_address, quiet=True)
    assert r.ran == ["t_src", "t_map"]
    _, q = _run(tmp_path / "l", until="t_map")
    assert p.nodes["t_map"].key == q.nodes["t_map"].key  # keys do not depend on the store
    np.testing.assert_array_equal(_read(p, "t_map", "img"), _read(q, "t_map", "img"))


def test_sweep_runs_shared_stages_once_and_resumes(tmp_path):
    base = tmp_path / "base.yaml"
    base.write_text(f"modules: [flowtest_stages]\nstore: {tmp_path / 's'}\n")
    sw = tmp_path / "sweep.yaml"
    sw.write_text(textwrap.dedent("""
        base: base.yaml
        until: t_sum
        grid:
          t_src.value: [1.0, 2.0]
          t_map.gain: [2.0, 3.0, 4.0]
    """))
    rows, failed = executor.run_sweep(sw, parallel=3, quiet=True)
    assert failed == 0 and len(rows) == 6
    s = st.Store(tmp_path / "s")
    assert len(s.stage_keys("t_src")) == 2 and len(s.stage_keys("t_map")) == 6
    runs_src = sum(1 for m in s.manifests() if m["stages"]["t_src"]["status"] == "ran")
    assert runs_src == 2
    rows, failed = executor.run_sweep(sw, parallel=3, quiet=True)
    assert all(r[2] == "0" for r in rows)  # a second sweep computes nothing


# ---------------------------------------------------------------------------------------------
# config validation
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("section,match", [
    ({"t_map": {"gian": 2}}, r"t_map\.gian: unknown key; valid keys: impl, gain"),
    ({"t_map": {"gain": "lots"}}, r"t_map\.gain: expected float"),
    ({"t_map": {"impl": "nope"}}, r"t_map\.impl: unknown implementation 'nope'; available: mul"),
    ({"nonsense": 1}, r"nonsense: unknown key; valid keys: chunk, modules, name, settle, store"),
    ({"chunk": "eight"}, r"chunk: expected integer"),
])
def test_bad_configs_fail_with_one_clear_line(tmp_path, section, match):
    with pytest.raises(dag.ConfigError, match=match) as e:
        _cfg(tmp_path, **section)
    assert "\n" not in str(e.value)


def test_set_overrides_any_key(tmp_path):
    base = tmp_path / "c.yaml"
    base.write_text(f"modules: [flowtest_stages]\nstore: {tmp_path / 's'}\n")
    cfg = dag.load_config(base, ["t_map.gain=7", "t_src.frames=9", "chunk=3"])
    assert cfg.stages["t_map"][1].gain == 7.0 and cfg.stages["t_src"][1].frames == 9
    assert cfg.chunk == 3


# ---------------------------------------------------------------------------------------------
# Ctrl-C (issue 15 item 8)
# ---------------------------------------------------------------------------------------------
def _interrupted_run(tmp_path, signals: int):
    store_dir = tmp_path / "s"
    cfg = tmp_path / "c.yaml"
    cfg.write_text(textwrap.dedent(f"""
        modules: [flowtest_stages]
        store: {store_dir}
        chunk: 4
        t_src: {{frames: 16, size: 8}}
        t_map: {{sleep: 1.5}}
    """))
    env = dict(os.environ,
               PYTHONPATH=os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.Popen([sys.executable, "-m", "cli", "run", str(cfg), "--until", "t_sum",
                             "--workers", "2"], cwd=tmp_path, env=env, stderr=subprocess.PIPE,
                            text=True)
    p = dag.plan(dag.load_config(cfg), until="t_sum")
    src = p.store.artifact("t_src", p.nodes["t_src"].key)
    deadline = time.time() + 60
    while not src.is_done() and time.time() < deadline:
        time.sleep(0.02)
    time.sleep(0.3)                                        # t_map is sleeping in its chunks
    t0 = time.time()
    for _ in range(signals):
        proc.send_signal(signal.SIGINT)
        time.sleep(0.2)
    _, err = proc.communicate(timeout=60)
    return proc.returncode, err, time.time() - t0, p, store_dir


def test_ctrl_c_finishes_the_running_stage_records_it_and_says_so(tmp_path):
    rc, err, _, p, store_dir = _interrupted_run(tmp_path, 1)
    assert rc == 130 and "interrupted: finishing t_map" in err and "Aborted!" not in err
    assert "Traceback" not in err
    m = _last_manifest(store_dir)
    assert m["status"] == "interrupted" and m["stages"]["t_map"]["status"] == "ran"
    assert "t_sum" not in m["stages"]                      # nothing new starts
    assert p.store.artifact("t_map", p.nodes["t_map"].key).is_done()


def test_a_second_ctrl_c_stops_now(tmp_path):
    rc, err, seconds, p, store_dir = _interrupted_run(tmp_path, 2)
    assert rc == 130 and "Traceback" not in err
    assert seconds < 1.5               # t_map needs 2 x 1.5 s more (4 chunks, 2 threads)
    m = _last_manifest(store_dir)
    assert m["status"] == "interrupted" and "t_map" not in m["stages"]
    assert not p.store.artifact("t_map", p.nodes["t_map"].key).is_done()
