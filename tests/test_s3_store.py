"""The store on S3 (moto's server on 127.0.0.1): a small demo on a 2-process dask cluster
with no shared folder makes the same artifacts as on a local folder; a run killed with
SIGKILL resumes from its chunk markers; leases exclude, time out and are taken over once
expired; a rerun computes nothing; gc removes what nothing refers to."""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("s3fs")
moto_server = pytest.importorskip("moto.server")

import dag  # noqa: E402
import executor  # noqa: E402
import store as st  # noqa: E402
from store.remote import LeaseLock, open_io  # noqa: E402

BUCKET = "wristflow-test"
SMALL = {"name": "s3-small", "chunk": 2,
         "scene": {"frames": 6, "width": 128, "height": 96, "seed": 3},
         "decode": {"impl": "scene"}, "camera": {"impl": "scene"},
         "splat": {"impl": "builtin", "kind": "stone_bangle", "n": 2000}}
TARGETS = ("camera", "splat")   # per-frame chunks (scene, decode, camera) and a file (splat)


@pytest.fixture(scope="module")
def s3(tmp_path_factory):
    """Endpoint of a moto S3 server with an empty bucket; AWS_* point botocore at it (dask
    workers inherit them), the object cache goes under a temp folder."""
    logging.getLogger("werkzeug").setLevel(logging.ERROR)
    server = moto_server.ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    env = {"AWS_ENDPOINT_URL": f"http://{host}:{port}", "AWS_ACCESS_KEY_ID": "testing",
           "AWS_SECRET_ACCESS_KEY": "testing", "AWS_DEFAULT_REGION": "us-east-1",
           "XDG_CACHE_HOME": str(tmp_path_factory.mktemp("cache")), "FLOW_LEASE_SECONDS": "3"}
    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    import s3fs

    s3fs.S3FileSystem(skip_instance_cache=True).mkdir(BUCKET)
    try:
        yield env
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        server.stop()


def _plans(store: str, until: str, export: Path | None = None) -> dag.Plan:
    """The small demo's plan; export: where splat also copies its PLY (not in its key)."""
    splat = {**SMALL["splat"], **({"export": str(export)} if export else {})}
    return dag.plan(dag.load_config(values={**SMALL, "splat": splat, "store": store}),
                    until=until)


def _arrays(p: dag.Plan) -> dict:
    """{(stage, key): (done.json's content and file hashes, {output: bytes}, {file: bytes})}."""
    out = {}
    for name, node in p.nodes.items():
        art = p.store.artifact(name, node.key)
        info = art.done_info()
        g = art.group("r")
        out[(name, node.key)] = (
            {k: info[k] for k in ("content_hash", "file_hash", "outputs", "files")},
            {o: np.asarray(g[o][...]).tobytes() for o in info["outputs"]},
            {f: art.file_path(f).read_bytes() for f in info["files"]})
    return out


@pytest.fixture(scope="module")
def local_ref(tmp_path_factory):
    """The small demo on a local folder store (threads): what every S3 run must equal."""
    root = str(tmp_path_factory.mktemp("local") / "store")
    ref = {}
    for until in TARGETS:
        p = _plans(root, until)
        executor.run(p, workers=2, quiet=True)
        ref.update(_arrays(p))
    return ref


@pytest.fixture(scope="module")
def s3_demo(s3, local_ref, tmp_path_factory):
    """The small demo on S3, per-frame chunks on a LocalCluster of 2 worker processes that
    share no folder with this one (they open the store from its URL)."""
    distributed = pytest.importorskip("distributed")
    url = f"s3://{BUCKET}/demo"
    export = tmp_path_factory.mktemp("export") / "bracelet.ply"
    runs = []
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        for until in TARGETS:
            p = _plans(url, until, export)
            runs.append(executor.run(p, scheduler=cluster.scheduler_address, quiet=True))
    return url, runs, export


def test_demo_on_s3_cluster_is_byte_identical_to_local(s3_demo, local_ref):
    url, runs, export = s3_demo
    assert runs[0].ran == ["scene", "decode", "camera"] and runs[1].ran == ["splat"]
    got = {}
    for until in TARGETS:
        got.update(_arrays(_plans(url, until)))
    assert set(got) == set(local_ref)            # same stages, same keys
    for k, (info, arrays, files) in local_ref.items():
        assert got[k][0] == info, k               # content and file hashes in done.json
        assert got[k][1] == arrays, k             # every output's bytes
        assert got[k][2] == files, k              # the file outputs (splat's bracelet.ply)
    splat = next(k for k in local_ref if k[0] == "splat")
    assert export.read_bytes() == local_ref[splat][2]["bracelet.ply"]   # exported from S3
    io = open_io(url)
    assert not io.fs.find(f"{BUCKET}/demo/tmp")   # nothing staged in the bucket


def test_noop_rerun_status_and_dry_run_on_s3(s3_demo, s3, tmp_path, monkeypatch):
    url, _, _ = s3_demo
    for until in TARGETS:
        r = executor.run(_plans(url, until), quiet=True)
        assert r.ran == [] and set(r.cached) == set(_plans(url, until).nodes)
    monkeypatch.chdir(tmp_path)
    video = executor.export_stage_video(_plans(url, "camera"), "camera")   # --until camera
    assert video is not None and video.stat().st_size > 0
    cfg = tmp_path / "c.yaml"
    cfg.write_text(json.dumps({**SMALL, "store": url}))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    dry = subprocess.run([sys.executable, "-m", "cli", "run", str(cfg), "--until", "camera",
                          "-n"], capture_output=True, text=True, env=env, timeout=120)
    assert dry.returncode == 0, dry.stderr
    assert [ln.split()[1] for ln in dry.stdout.splitlines()[2:]] == ["cached"] * 3
    status = subprocess.run([sys.executable, "-m", "cli", "status", str(cfg), "--until",
                             "camera"], capture_output=True, text=True, env=env, timeout=120)
    assert status.returncode == 0, status.stderr
    assert [ln.split()[3] for ln in status.stdout.splitlines()[2:]] == ["done"] * 3


def test_killed_run_on_s3_resumes_from_its_markers(s3, local_ref, tmp_path, capsys):
    url = f"s3://{BUCKET}/killed"
    cfg = tmp_path / "c.yaml"
    cfg.write_text(json.dumps({**SMALL, "store": url}))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    cmd = [sys.executable, "-m", "cli", "run", str(cfg), "--until", "camera", "--workers", "1"]
    key = _plans(url, "camera").nodes["scene"].key
    io = open_io(url)
    markers = f"{BUCKET}/killed/artifacts/scene/{key}/chunks"
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True)
    try:
        deadline = time.monotonic() + 120
        while not io.read_jsons(markers) and time.monotonic() < deadline:
            assert proc.poll() is None, proc.stderr.read()
            time.sleep(0.2)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    before = {int(k): json.loads(v) for k, v in io.read_jsons(markers).items()}
    assert 0 < len(before) < 3            # killed mid-way through scene's 3 chunks
    capsys.readouterr()
    p = _plans(url, "camera")
    executor.run(p, workers=1)                   # the rerun, in this process
    err = capsys.readouterr().err
    assert "waiting for scene-" in err           # the dead run's lease, until it expired
    assert f"scene: resuming at chunk {min(set(range(3)) - set(before))}" in err
    art = p.store.artifact("scene", key)
    after = art.chunks_done()
    assert all(after[i] == m for i, m in before.items())   # done chunks were not redone
    assert art.done_info()["chunks"] == 3
    got = _arrays(p)
    assert all(got[k] == local_ref[k] for k in got)        # and the result is the same


def test_leases_exclude_time_out_and_are_taken_over_once_expired(s3):
    io = open_io(f"s3://{BUCKET}/leases")
    path = io.root / "locks" / "x.lock"
    a = LeaseLock(io, path, "run-a", ttl=3).acquire()
    waits = []
    b = LeaseLock(io, path, "run-b", ttl=2, timeout=3.5, on_wait=waits.append)
    t = time.monotonic()
    with pytest.raises(st.LockTimeout, match="x is locked by run run-a"):
        b.acquire()                       # held past its ttl: the heartbeat renews it
    assert time.monotonic() - t >= 3.5 and len(waits) == 1 and "run-a" in waits[0]
    assert io.is_locked(path)
    a._stop.set()                         # a's process dies: no heartbeat, no release
    t = time.monotonic()
    b.timeout = 10
    b.acquire()                           # taken over once a's lease has expired
    assert 1 < time.monotonic() - t < 8
    time.sleep(1)                         # a's heartbeat has stopped: b's lease stands
    assert json.loads(io.read_text(path))["run"] == "run-b" and not b.lost
    b.release()
    assert not io.is_locked(path)
    # two takers of one expired lease: exactly one wins
    io.write_json(path, {"owner": "dead", "run": "dead", "expires": time.time() - 1})
    takers = [LeaseLock(io, path, f"run-{i}", ttl=5) for i in range(4)]
    results = [None] * 4
    barrier = threading.Barrier(4)

    def take(i):
        barrier.wait()
        results[i] = takers[i].try_acquire()
    threads = [threading.Thread(target=take, args=(i,)) for i in range(4)]
    [th.start() for th in threads]
    [th.join() for th in threads]
    assert sum(r is None for r in results) == 1
    for lk, r in zip(takers, results):
        if r is None:
            lk.release()
    # a holder whose lease was taken over (it stalled past its expiry) learns so at its next
    # heartbeat, and its release leaves the new holder's lease alone
    c = LeaseLock(io, path, "run-c", ttl=1.5).acquire()
    io.write_json(path, {"owner": "other", "run": "other", "expires": time.time() + 60})
    time.sleep(1.2)
    assert c.lost
    c.release()
    assert json.loads(io.read_text(path))["run"] == "other"


def test_gc_lock_on_s3_waits_for_a_registering_run(s3):
    s = st.Store(f"s3://{BUCKET}/gclock")
    with s.gc_lock(exclusive=False):
        with pytest.raises(st.LockTimeout, match="runs registering"):
            with s.gc_lock(exclusive=True, timeout=1.0):
                pass
    with s.gc_lock(exclusive=True, timeout=1.0):
        with pytest.raises(st.LockTimeout, match="flow gc"):
            with s.gc_lock(exclusive=False, timeout=1.0):
                pass


def test_gc_on_s3_removes_what_no_kept_run_needs(s3_demo):
    url, _, _ = s3_demo
    s = st.Store(url)
    keep = {(n, node.key) for n, node in _plans(url, "camera").nodes.items()}
    dry = st.collect(s, keep_runs=0, keep_keys=keep, dry_run=True)
    assert [name.split("/")[0] for name, _ in dry.removed] == ["splat"]
    rep = st.collect(s, keep_runs=0, keep_keys=keep)
    assert rep.removed == dry.removed and rep.manifests_removed >= 2
    left = {(a.stage, a.key) for a in s.all_artifacts()}
    assert left == keep and all(s.artifact(*k).is_done() for k in keep)
    assert not s.manifests()
