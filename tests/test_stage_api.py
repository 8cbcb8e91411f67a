"""The stage API: registration errors, kinds, dims_from, config bases and validators, the
global and sweep schemas, aliases, and the log/progress the engine hands stages (quiet runs
print nothing)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import dag
import executor

TESTS = Path(__file__).resolve().parent


@pytest.fixture(autouse=True)
def _tests_on_path(monkeypatch):
    monkeypatch.syspath_prepend(str(TESTS))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")]))


@pytest.fixture
def scratch_registry():
    """Stages a test registers under t_api_* names are removed again afterwards."""
    before = set(dag.REGISTRY)
    yield
    for name in set(dag.REGISTRY) - before:
        del dag.REGISTRY[name]
    for a in [a for a, n in dag.ALIASES.items() if n not in dag.REGISTRY]:
        del dag.ALIASES[a]


def _cfg(tmp_path, **sections):
    values = {"modules": ["flowtest_stages"], "store": str(tmp_path / "store"), "chunk": 4}
    values.update(sections)
    return dag.load_config(values=values)


# ---------------------------------------------------------------------------------- registration
def test_duplicate_implementation_is_an_error(scratch_registry):
    @dag.stage("t_api_dup", impl="a", outputs={"x": "f32[N] a.u."})
    def one(*, cfg):
        return {}

    with pytest.raises(dag.StageError, match=r"t_api_dup: implementation 'a' is registered twice"):
        @dag.stage("t_api_dup", impl="a", outputs={"x": "f32[N] a.u."})
        def other(*, cfg):
            return {}
    dag.stage("t_api_dup", impl="a", outputs={"x": "f32[N] a.u."})(one)  # re-import: same function


def test_second_default_is_an_error(scratch_registry):
    dag.stage("t_api_def", impl="a", default=True)(lambda *, cfg: {})
    dag.stage("t_api_def", impl="b")(lambda *, cfg: {})
    assert dag.REGISTRY["t_api_def"].default == "a"
    with pytest.raises(dag.StageError, match=r"two default implementations \('a' and 'c'\)"):
        dag.stage("t_api_def", impl="c", default=True)(lambda *, cfg: {})


def test_kind_is_checked_and_dims_from_excludes_prepare(scratch_registry):
    with pytest.raises(dag.StageError, match=r"kind must be one of per_frame, whole, streaming"):
        dag.stage("t_api_kind", kind="perframe")
    with pytest.raises(dag.StageError, match=r"dims_from or prepare, not both"):
        dag.stage("t_api_kind", kind="per_frame", dims_from="camera", prepare=lambda c: {})


def test_every_builtin_stage_config_is_strict_and_forbids_extras():
    dag.load_modules()
    for sd in dag.REGISTRY.values():
        for si in sd.impls.values():
            assert issubclass(si.config, dag.StageConfig), (sd.name, si.impl)
            assert si.config.model_config.get("extra") == "forbid"
            assert si.config.model_config.get("strict") is True


@pytest.mark.parametrize("section,match", [
    ({"smooth-bracelet": {"window": 4}}, r"smooth-bracelet\.window: .*window must be odd"),
    ({"decode": {"impl": "file", "path": "x.mp4", "start": 10, "end": 10}},
     r"decode: .*end \(10\) must be greater than start \(10\)"),
    ({"datagen": {"size": 60}}, r"datagen\.size: .*multiple of 8"),
    ({"chunk": 0}, r"config error: chunk: .*greater than or equal to 1"),
    ({"modules": "flowtest_stages"}, r"config error: modules: expected list"),
    ({"t_map": {"gain": "2"}}, r"t_map\.gain: expected float"),   # strict: no "2" for 2.0
])
def test_validators_fail_with_one_line(tmp_path, section, match):
    with pytest.raises(dag.ConfigError, match=match) as e:
        _cfg(tmp_path, **section)
    assert "\n" not in str(e.value)


def test_sweep_spec_is_validated(tmp_path):
    with pytest.raises(dag.ConfigError, match=r"sweep error: grdi: unknown key; valid keys: "
                                              r"base, grid, points, set, store, until"):
        executor.sweep_points({"grdi": {}}, tmp_path)
    with pytest.raises(dag.ConfigError, match=r"grid: expected a mapping of dotted keys to "
                                              r"non-empty lists \(t_map.gain"):
        executor.sweep_points({"grid": {"t_map.gain": []}}, tmp_path)


# ---------------------------------------------------------------------------------- running
def test_dims_from_sizes_outputs_like_the_input(tmp_path):
    cfg = _cfg(tmp_path, t_frames={"frames": 10, "size": 6})
    p = dag.plan(cfg, until="t_like")
    executor.run(p, quiet=True, workers=1)
    art = p.store.artifact("t_like", p.nodes["t_like"].key)
    mask = np.asarray(art.group()["mask"][...])
    assert mask.shape == (10, 6, 10)
    np.testing.assert_allclose(mask, 7 / 255.0, rtol=1e-6)


def test_alias_is_declared_by_the_stage(tmp_path):
    dag.load_modules()
    assert dag.ALIASES["enhance"] == "srgb"            # the built-in one
    p = dag.plan(_cfg(tmp_path), until="talk")
    assert p.targets == ["t_talk"]


def _flow(args, cwd):
    return subprocess.run([sys.executable, "-m", "cli", *args], cwd=cwd, capture_output=True,
                          text=True, timeout=120)


def test_stage_log_and_progress_go_through_the_engine(tmp_path):
    """A stage's log line reaches stderr (and the artifact's attrs) on a normal run; a quiet
    run prints nothing at all, on stdout or stderr."""
    c = tmp_path / "c.yaml"
    c.write_text(f"modules: [flowtest_stages]\nstore: {tmp_path / 's'}\nchunk: 4\n"
                 "t_src: {frames: 8}\n")
    q = _flow(["run", str(c), "--until", "t_talk", "-q"], tmp_path)
    assert q.returncode == 0, q.stderr
    assert q.stderr == "" and q.stdout == ""
    q = _flow(["run", str(c), "--until", "t_like", "-q"], tmp_path)
    assert q.returncode == 0 and q.stderr == "" and q.stdout == ""
    loud = _flow(["run", str(c), "--until", "t_talk", "--force", "t_talk"], tmp_path)
    assert loud.returncode == 0, loud.stderr
    assert "t_talk: counted 3 steps over 8 frames" in loud.stderr
    cfg = dag.load_config(c)
    p = dag.plan(cfg, until="t_talk")
    done = p.store.artifact("t_talk", p.nodes["t_talk"].key)
    assert done.is_done()
    assert dict(done.group().attrs)["log"] == ["counted 3 steps over 8 frames"]


def test_dag_does_not_import_the_executor(tmp_path):
    code = ("import sys, dag; c = dag.load_config(None); dag.plan(c, keys=False); "
            "print('executor' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       cwd=tmp_path, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "False"
