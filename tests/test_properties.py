"""Property tests (hypothesis): canonical hashing and chunk-exact resume."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as hs

import dag
import executor
import store as st

TESTS = Path(__file__).resolve().parent

scalars = hs.one_of(hs.none(), hs.booleans(), hs.integers(-2**70, 2**70),
                    hs.floats(allow_nan=False, allow_infinity=True), hs.text(max_size=8))
values = hs.recursive(scalars, lambda kids: hs.one_of(
    hs.lists(kids, max_size=4), hs.dictionaries(hs.text(max_size=5), kids, max_size=4)),
    max_leaves=20)


def _reorder(v):
    """The same value with every dict's keys inserted in reverse order."""
    if isinstance(v, dict):
        return {k: _reorder(v[k]) for k in reversed(list(v))}
    if isinstance(v, list):
        return [_reorder(x) for x in v]
    return v


def _typed(v):
    """A type-aware canonical form: equal exactly when two values must hash alike."""
    if isinstance(v, dict):
        return ("d", tuple(sorted((k, _typed(x)) for k, x in v.items())))
    if isinstance(v, list):
        return ("l", tuple(_typed(x) for x in v))
    if isinstance(v, float) and v.is_integer() and abs(v) < 2**53:
        return ("f", float(int(v)))  # 0.0 and -0.0 are one value
    return (type(v).__name__, v)


@settings(max_examples=300, deadline=None)
@given(values)
def test_hash_ignores_dict_order(v):
    assert st.tokenize(v) == st.tokenize(_reorder(v))


@settings(max_examples=300, deadline=None)
@given(values, values)
def test_different_values_hash_differently(a, b):
    if _typed(a) != _typed(b):
        assert st.tokenize(a) != st.tokenize(b)
    else:
        assert st.tokenize(a) == st.tokenize(b)


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(frames=hs.integers(1, 30), chunk=hs.integers(1, 7), data=hs.data())
def test_resume_recomputes_exactly_the_missing_chunks(tmp_path, monkeypatch, frames, chunk, data):
    monkeypatch.syspath_prepend(str(TESTS))
    root = tmp_path / f"s{frames}-{chunk}"
    shutil.rmtree(root, ignore_errors=True)
    cfg = dag.load_config(values={"modules": ["flowtest_stages"], "store": str(root),
                                  "chunk": chunk, "t_src": {"frames": frames, "size": 8}})
    p = dag.plan(cfg, until="t_src")
    executor.run(p, quiet=True, workers=1)
    art = p.store.artifact("t_src", p.nodes["t_src"].key)
    before = np.asarray(art.group()["img"][...]).tobytes()
    n = -(-frames // chunk)
    lost = data.draw(hs.sets(hs.integers(0, n - 1), min_size=1))
    # as if the run had died: no done marker, the lost chunks' markers gone and data zeroed
    os.remove(art.done_path)
    g = art.group("r+")
    for i in lost:
        os.remove(art.dir / "chunks" / f"{i}.json")
        g["img"][i * chunk:min(frames, (i + 1) * chunk)] = 0
    log = tmp_path / "log.txt"
    log.write_text("")
    monkeypatch.setenv("FLOWTEST_LOG", str(log))
    r = executor.run(dag.plan(cfg, until="t_src"), quiet=True, workers=2)
    assert r.manifest["stages"]["t_src"]["chunks_run"] == len(lost)
    assert sorted(int(x) for x in log.read_text().split()[1::2]) == sorted(i * chunk for i in lost)
    assert np.asarray(art.group()["img"][...]).tobytes() == before


def test_fast_float16_cast_rounds_like_numpy():
    """(The cast always goes through torch now; tests/test_common.py covers every regime.)"""
    from store.artifact import _cast

    rng = np.random.default_rng(0)
    a = np.concatenate([rng.normal(size=1000), rng.normal(size=1000) * 1e-6,
                        [0.0, -0.0, 65504.0, 1e5, 6.1e-5, 5.96e-8, 2.9e-8]]).astype(np.float32)
    assert np.array_equal(_cast(a, np.float16), a.astype(np.float16))
