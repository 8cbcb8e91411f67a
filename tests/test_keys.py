"""Stage keys as precise as the code: the symbol-level fingerprint of store/fingerprint.py.

1. on the real code, which helpers a stage is keyed on (and which it is not);
2. did / did-not-run on a real store: the project's code copied to tmp_path, a small
   file -> camera -> splat -> place -> track -> pose run, then edits of the copied helpers;
3. the resolver on small synthetic packages (relative and lazy imports, module attributes,
   re-exports, class bodies, import-time statements).
"""

from __future__ import annotations

import ast
import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

import dag
from store import fingerprint as fp
from store.fingerprint import dependencies, fingerprint

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def _own_cache(tmp_path_factory, monkeypatch):
    """Each test session gets its own on-disk analysis cache."""
    monkeypatch.setenv("WRISTFLOW_CACHE", str(tmp_path_factory.getbasetemp() / "fpcache"))


def _modules(deps) -> set[str]:
    return {m for m, _ in deps}


# ---------------------------------------------------------------------------------------------
# 1. the real code
# ---------------------------------------------------------------------------------------------
def test_dag_uses_the_symbol_level_fingerprint():
    assert dag.fingerprint is fingerprint
    assert dag.dependencies is dependencies


def test_place_manual_is_not_keyed_on_the_mediapipe_hand_code():
    manual = dependencies("stages.geometry.place", "place_manual")
    hand = dependencies("stages.geometry.place", "place_hand")
    assert "stages.geometry._hand" not in _modules(manual)
    assert ("stages.geometry._hand", "detect_hands") in hand
    assert ("stages.geometry._hand", "placement_from_hand") in hand
    assert ("stages.geometry._hand", "missing") in hand  # via available=_mediapipe_missing
    # what place_manual really uses is there: its config class, the placement helpers
    assert {("stages.geometry.place", "ManualCfg"), ("stages.geometry.place", "_Common"),
            ("stages.geometry.place", "PLACE"), ("stages.geometry.place", "_inputs_manual"),
            ("stages.geometry.place", "_finish"),
            ("stages.geometry._place", "pose_from_placement")} <= manual
    # the other stages of its module are not
    assert ("stages.geometry.place", "place_hand") not in manual
    assert ("stages.geometry.place", "place_scene") not in manual
    assert ("stages.geometry.place", "HandCfg") not in manual


def test_bilateral_filter_keys_pose_not_track():
    pose = dependencies("stages.geometry.pose", "pose_pnp")
    track = dependencies("stages.geometry.track", "track_klt")
    assert ("stages.geometry._pose", "bilateral_filter") in pose
    assert ("stages.geometry._pose", "bilateral_filter") not in track
    assert "stages.geometry._pose" not in _modules(track)


def test_real_fingerprints_are_stable_across_processes():
    entries = [("stages.geometry.place", "place_manual"), ("stages.geometry.pose", "pose_pnp"),
               ("stages.io.decode", "decode_file")]
    here = [fingerprint(m, e) for m, e in entries]
    code = ("import json; from store.fingerprint import fingerprint; "
            f"print(json.dumps([fingerprint(m, e) for m, e in {entries!r}]))")
    env = dict(os.environ, PYTHONHASHSEED="123", WRISTFLOW_CACHE="off")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True,
                         text=True, check=True).stdout
    assert json.loads(out) == here


def test_no_op_plan_imports_no_stage_implementation(tmp_path):
    code = ("import sys, dag; c = dag.load_config(None, ['store=%s']); dag.plan(c); "
            "print('torch' in sys.modules, 'cv2' in sys.modules, 'stages.geometry._pose' in sys.modules)"
            % (tmp_path / "s"))
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         check=True).stdout.split()
    assert out == ["False", "False", "False"]


# ---------------------------------------------------------------------------------------------
# 2. did / did-not-run on a real store
# ---------------------------------------------------------------------------------------------
def _copy_project(dst: Path) -> Path:
    dst.mkdir()
    for name in ("dag.py", "executor.py"):
        shutil.copy2(ROOT / name, dst / name)
    for name in ("store", "stages", "cli", "configs"):  # __pycache__ too: numba's kernel cache
        shutil.copytree(ROOT / name, dst / name, ignore=shutil.ignore_patterns("*.partial"))
    return dst


def _frames(d: Path, n=6, H=120, W=160) -> Path:
    import cv2

    rng = np.random.default_rng(0)
    base = cv2.GaussianBlur(rng.random((H + 20, W + 20, 3)).astype(np.float32), (0, 0), 1.5)
    base = (255 * (base - base.min()) / (base.max() - base.min())).astype(np.uint8)
    d.mkdir()
    for t in range(n):  # a texture sliding 1 px a frame: KLT follows it
        cv2.imwrite(str(d / f"{t:03d}.png"), base[10:10 + H, 10 + t:10 + t + W])
    return d


def _statuses(store: Path) -> dict[str, str]:
    m = json.loads(sorted((store / "runs").glob("*.json"))[-1].read_text())
    return {n: m["stages"][n]["status"] for n in m["order"]}


def _insert_statement(path: Path, func: str, stmt: str) -> None:
    """Put `stmt` first in the body of top-level function `func` (after its docstring)."""
    text = path.read_text()
    node = next(n for n in ast.parse(text).body if isinstance(n, ast.FunctionDef) and n.name == func)
    first = node.body[1] if ast.get_docstring(node) is not None else node.body[0]
    lines = text.splitlines(keepends=True)
    indent = " " * first.col_offset
    lines.insert(first.lineno - 1, f"{indent}{stmt}\n")
    path.write_text("".join(lines))


@pytest.mark.slow
def test_edits_rerun_exactly_the_stages_keyed_on_them(tmp_path):
    proj = _copy_project(tmp_path / "proj")
    frames = _frames(tmp_path / "frames")
    store = tmp_path / "s"
    (tmp_path / "c.yaml").write_text(textwrap.dedent(f"""
        store: {store}
        decode: {{impl: file, path: {frames}}}
        splat: {{impl: builtin, n: 200}}
        place: {{impl: manual, center: [80, 60], elbow: [20, 60], hand: [140, 60], depth: 0.25,
                 min_distance: 3, band_hand: 0.03}}
        pose: {{impl: pnp}}
    """))
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(proj), os.environ.get("PYTHONPATH", "")]))

    def flow():
        r = subprocess.run([sys.executable, "-m", "cli", "run", str(tmp_path / "c.yaml"),
                            "--until", "pose", "-q"], cwd=proj, env=env, capture_output=True,
                           text=True, timeout=300)
        assert r.returncode == 0, r.stderr
        return _statuses(store)

    stages = ["decode", "camera", "splat", "place", "track", "pose"]
    first = flow()
    assert sorted(first) == sorted(stages) and set(first.values()) == {"ran"}
    assert set(flow().values()) == {"cached"}

    def keys():
        return {e: fingerprint(m, e, path=[proj]) for m, e in [
            ("stages.geometry.place", "place_manual"), ("stages.geometry.place", "place_hand"),
            ("stages.geometry.pose", "pose_pnp"), ("stages.geometry.track", "track_klt")]}

    # (a) the MediaPipe hand code: place (manual) is not keyed on it, nothing reruns
    before = keys()
    _insert_statement(proj / "stages/geometry/_hand.py", "detect_hands", "_unused = 0")
    after = keys()
    assert after["place_hand"] != before["place_hand"]
    assert {k: v for k, v in after.items() if k != "place_hand"} == \
        {k: v for k, v in before.items() if k != "place_hand"}
    assert set(flow().values()) == {"cached"}

    # (b) a helper pose uses: pose runs again, nothing before it
    _insert_statement(proj / "stages/geometry/_pose.py", "bilateral_filter", "_unused = 0")
    st = flow()
    assert st["pose"] == "ran"
    assert all(st[s] == "cached" for s in ["decode", "camera", "splat", "place", "track"]), st
    # ... and a module constant only pose's code reads (checked on the keys, without a run)
    pose_src = proj / "stages/geometry/_pose.py"
    pose_deps = dependencies("stages.geometry.pose", "pose_pnp", path=[proj])
    const = next(c for c in ("MIN_SPREAD", "AMBIGUITY_CHI2")
                 if ("stages.geometry._pose", c) in pose_deps)
    before = keys()
    original = pose_src.read_text()
    lines = original.splitlines(keepends=True)
    i = next(i for i, ln in enumerate(lines) if ln.startswith(f"{const} = "))
    lines.insert(i + 1, f"{const} = {const} * 1\n")  # same value, different code
    pose_src.write_text("".join(lines))
    after = keys()
    assert after["pose_pnp"] != before["pose_pnp"]
    assert after["place_manual"] == before["place_manual"] and after["track_klt"] == before["track_klt"]
    pose_src.write_text(original)  # back as it was (keys come from content, not mtimes)
    assert keys() == before

    # (c) a comment and a docstring edit of a stage file (and of a helper): nothing reruns
    stage_src = proj / "stages/geometry/pose.py"
    text = stage_src.read_text()
    tree = ast.parse(text)
    fn = next(n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == "pose_pnp")
    doc = fn.body[0].value
    assert isinstance(doc, ast.Constant) and isinstance(doc.value, str)
    lines = text.splitlines(keepends=True)
    lines.insert(doc.lineno - 1, " " * doc.col_offset + "# a new comment\n")
    lines.insert(fn.lineno - 1, "# a comment above the stage\n\n")
    text = "".join(lines).replace(doc.value.split("\n")[0], "A reworded docstring.", 1)
    stage_src.write_text(text)
    text = pose_src.read_text()
    pose_src.write_text(text.replace('    """Edge-preserving', '    """Reworded: edge-preserving', 1))
    assert pose_src.read_text() != text
    assert set(flow().values()) == {"cached"}


# ---------------------------------------------------------------------------------------------
# 3. the resolver on synthetic packages
# ---------------------------------------------------------------------------------------------
def _write(root: Path, files: dict[str, str]) -> None:
    for rel, src in files.items():
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(textwrap.dedent(src).lstrip())


def _deps(tmp_path, mod, entry):
    return dependencies(mod, entry, packages=("pkg",), path=[tmp_path])


def _fp(tmp_path, mod, entry):
    return fingerprint(mod, entry, packages=("pkg",), path=[tmp_path])


def _edit(path: Path, old: str, new: str) -> None:
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new, 1))


BASIC = {
    "pkg/__init__.py": '''
        """The package."""
        from .impl import thing
        VERSION = 1
    ''',
    "pkg/impl.py": '''
        import numpy as np

        def thing(x):
            return helper(x) + np.float64(1.0)

        def helper(x):
            return x * 2

        def unrelated():
            return 3
    ''',
    "pkg/sub/__init__.py": "",
    "pkg/sub/tools.py": '''
        LIMIT = 5
        OTHER = 6

        def clamp(x):
            return min(x, LIMIT)

        def unused():
            return OTHER
    ''',
    "pkg/util.py": '''
        def g():
            return 1

        def h():
            return 2
    ''',
    "pkg/sub/rel.py": '''
        from . import tools
        from ..util import g
        from .tools import clamp as c

        def uses_relative():
            return tools.LIMIT + g() + c(1)
    ''',
    "pkg/stagemod.py": '''
        from dag import stage
        from pkg.sub.tools import LIMIT

        def _inputs(c):
            return {"x": "y"}

        class Cfg:
            size: int = LIMIT

        @stage("s", config=Cfg, inputs=_inputs)
        def lazy():
            """Imports inside the function are its own bindings."""
            from pkg.impl import thing
            import pkg.util as u
            return thing(u.g())

        def chained():
            import pkg.sub.tools
            return pkg.sub.tools.clamp(3)

        def from_module():
            from pkg.sub import tools
            return tools.clamp(1)

        def whole_module(name):
            from pkg.sub import tools
            return getattr(tools, name)

        def reexported():
            from pkg import thing
            return thing(1)

        def neighbour():
            return 1
    ''',
}


def test_lazy_imports_decorators_and_attribute_access(tmp_path):
    _write(tmp_path, BASIC)
    d = _deps(tmp_path, "pkg.stagemod", "lazy")
    # the decorator: the config class (whole body, so LIMIT), the inputs callable
    assert {("pkg.stagemod", "lazy"), ("pkg.stagemod", "Cfg"), ("pkg.stagemod", "_inputs"),
            ("pkg.stagemod", "LIMIT"), ("pkg.sub.tools", "LIMIT")} <= d
    # lazy imports: thing and what it calls; u.g is g only
    assert {("pkg.impl", "thing"), ("pkg.impl", "helper"), ("pkg.util", "g")} <= d
    assert ("pkg.impl", "unrelated") not in d and ("pkg.util", "h") not in d
    assert ("pkg.stagemod", "neighbour") not in d and ("pkg.stagemod", "chained") not in d
    assert ("pkg.sub.tools", "clamp") not in d
    # third-party code is not followed, but which module np is counts
    assert ("pkg.impl", "np") in d and "numpy" not in _modules(d)


def test_module_attribute_chains_and_whole_modules(tmp_path):
    _write(tmp_path, BASIC)
    for entry in ("chained", "from_module"):
        d = _deps(tmp_path, "pkg.stagemod", entry)
        assert {("pkg.sub.tools", "clamp"), ("pkg.sub.tools", "LIMIT")} <= d, entry
        assert ("pkg.sub.tools", "unused") not in d and ("pkg.sub.tools", "OTHER") not in d
        assert ("pkg.sub.tools", "*") not in d
    d = _deps(tmp_path, "pkg.stagemod", "whole_module")  # passed to getattr: all of it
    assert {("pkg.sub.tools", "*"), ("pkg.sub.tools", "unused"), ("pkg.sub.tools", "OTHER")} <= d


def test_relative_imports_and_reexports(tmp_path):
    _write(tmp_path, BASIC)
    d = _deps(tmp_path, "pkg.sub.rel", "uses_relative")
    assert {("pkg.sub.tools", "LIMIT"), ("pkg.util", "g"), ("pkg.sub.tools", "clamp")} <= d
    assert ("pkg.util", "h") not in d and ("pkg.sub.tools", "unused") not in d
    d = _deps(tmp_path, "pkg.stagemod", "reexported")  # pkg re-exports impl.thing
    assert {("pkg", "thing"), ("pkg.impl", "thing"), ("pkg.impl", "helper")} <= d
    assert ("pkg", "VERSION") not in d and ("pkg.impl", "unrelated") not in d


def test_class_bodies_and_module_level_statements(tmp_path):
    _write(tmp_path, {
        "pkg/__init__.py": "",
        "pkg/reg.py": '''
            REGISTRY = {}
            REGISTRY["x"] = 1            # binds no name: part of everything taken from reg

            try:
                FAST = True
            except ImportError:
                FAST = False

            if __name__ == "__main__":   # not run on import: not part of anything
                print("main")

            def get(k):
                return REGISTRY[k]

            def other():
                return 0
        ''',
        "pkg/cls.py": '''
            from pkg import reg

            SCALE = 2.0

            def _scaled(x):
                return x * SCALE

            class Model:
                """Whole class body."""
                bias = 1.0

                def apply(self, x):
                    return _scaled(x) + self.bias + reg.get("x")

            def entry():
                return Model().apply(1.0)

            def other():
                return SCALE
        ''',
    })
    d = _deps(tmp_path, "pkg.cls", "entry")
    assert {("pkg.cls", "Model"), ("pkg.cls", "_scaled"), ("pkg.cls", "SCALE"),
            ("pkg.reg", "get"), ("pkg.reg", "REGISTRY"), ("pkg.reg", "<init>")} <= d
    assert ("pkg.cls", "other") not in d and ("pkg.reg", "other") not in d
    f0 = _fp(tmp_path, "pkg.cls", "entry")
    reg = tmp_path / "pkg/reg.py"
    _edit(reg, 'print("main")', 'print("main!")')       # under the __main__ guard
    _edit(reg, "def other():\n    return 0", "def other():\n    return 10")
    assert _fp(tmp_path, "pkg.cls", "entry") == f0
    _edit(reg, 'REGISTRY["x"] = 1', 'REGISTRY["x"] = 2')  # an import-time statement
    f1 = _fp(tmp_path, "pkg.cls", "entry")
    assert f1 != f0
    _edit(reg, "FAST = False", "FAST = None")             # inside a module-level try
    assert _fp(tmp_path, "pkg.cls", "entry") != f1


def test_only_real_code_changes_change_the_fingerprint(tmp_path):
    _write(tmp_path, BASIC)
    impl = tmp_path / "pkg/impl.py"
    f0 = _fp(tmp_path, "pkg.stagemod", "lazy")
    # comments, formatting, docstrings: no change
    _edit(impl, "def helper(x):\n    return x * 2",
          'def helper(x):  # doubled\n    """Twice x."""\n\n    return (x *\n            2)')
    assert _fp(tmp_path, "pkg.stagemod", "lazy") == f0
    # a function the entry does not reach: no change
    _edit(impl, "return 3", "return 4")
    assert _fp(tmp_path, "pkg.stagemod", "lazy") == f0
    # the helper's code: a change, seen in the same process (the file's size and mtime moved)
    _edit(impl, "2)", "3)")
    f1 = _fp(tmp_path, "pkg.stagemod", "lazy")
    assert f1 != f0
    # which third-party module a name is bound to counts
    _edit(impl, "import numpy as np", "import numpy.ma as np")
    assert _fp(tmp_path, "pkg.stagemod", "lazy") != f1


def test_reexport_moves_follow_the_definition(tmp_path):
    _write(tmp_path, BASIC)
    f0 = _fp(tmp_path, "pkg.stagemod", "reexported")
    # thing now comes from another module, same code: a different definition site re-keys
    (tmp_path / "pkg/impl2.py").write_text("def thing(x):\n    return x\n")
    _edit(tmp_path / "pkg/__init__.py", "from .impl import thing", "from .impl2 import thing")
    d = _deps(tmp_path, "pkg.stagemod", "reexported")
    assert ("pkg.impl2", "thing") in d and "pkg.impl" not in _modules(d)
    assert _fp(tmp_path, "pkg.stagemod", "reexported") != f0


def test_star_imports_strings_naming_modules_and_dynamic_names(tmp_path):
    _write(tmp_path, {
        "pkg/__init__.py": "",
        "pkg/base.py": "def f():\n    return 1\n\ndef g():\n    return 2\n",
        "pkg/star.py": "from pkg.base import *\n",
        "pkg/plugin.py": "X = 1\n",
        "pkg/lazy.py": '''
            import importlib

            def via_star():
                from pkg.star import f
                return f()

            def via_string():
                return importlib.import_module("pkg.plugin").X

            def via_globals(name):
                return globals()[name]

            def other():
                return 5
        ''',
    })
    d = _deps(tmp_path, "pkg.lazy", "via_star")
    assert ("pkg.base", "f") in d and ("pkg.base", "g") not in d
    assert ("pkg.plugin", "*") in _deps(tmp_path, "pkg.lazy", "via_string")
    assert ("pkg.lazy", "other") in _deps(tmp_path, "pkg.lazy", "via_globals")


def test_parent_package_init_statements_count(tmp_path):
    _write(tmp_path, {
        "pkg/__init__.py": "import os\nos.environ.setdefault('PKG_MODE', 'fast')\n",
        "pkg/a.py": "def f():\n    return 1\n",
        "pkg/b.py": "def entry():\n    from pkg.a import f\n    return f()\n",
    })
    d = _deps(tmp_path, "pkg.b", "entry")
    assert ("pkg", "<init>") in d and ("pkg.a", "f") in d
    f0 = _fp(tmp_path, "pkg.b", "entry")
    _edit(tmp_path / "pkg/__init__.py", "'fast'", "'slow'")
    assert _fp(tmp_path, "pkg.b", "entry") != f0


def test_disk_cache_gives_the_same_fingerprint(tmp_path, monkeypatch):
    _write(tmp_path, BASIC)
    warm = _fp(tmp_path, "pkg.stagemod", "lazy")
    fp._MEMO.clear()
    fp._WORLDS.clear()
    assert _fp(tmp_path, "pkg.stagemod", "lazy") == warm  # from the disk cache
    monkeypatch.setenv("WRISTFLOW_CACHE", "off")
    fp._MEMO.clear()
    fp._WORLDS.clear()
    assert _fp(tmp_path, "pkg.stagemod", "lazy") == warm  # parsed again
    # a corrupt cache entry is ignored
    cache = tmp_path / "cache"
    monkeypatch.setenv("WRISTFLOW_CACHE", str(cache))
    fp._MEMO.clear()
    fp._WORLDS.clear()
    _fp(tmp_path, "pkg.stagemod", "lazy")
    for f in cache.rglob("*.json"):
        f.write_text("{not json")
    fp._MEMO.clear()
    fp._WORLDS.clear()
    assert _fp(tmp_path, "pkg.stagemod", "lazy") == warm


def test_a_persisted_fingerprint_is_reused_by_a_new_process_and_changes_with_the_source(
        tmp_path):
    """Issue 16 item 2: a fresh process takes a finished digest from the on-disk index while
    every file and folder it was computed from keeps its size / mtime (it resolves nothing:
    the resolver is made to fail), and computes a new one after an edit of a reached file."""
    _write(tmp_path, BASIC)
    cache = tmp_path / "cache"
    code = ("import sys, json; from store import fingerprint as fp\n"
            "if sys.argv[2] == 'index-only':\n"
            "    def _no(*a, **k): raise AssertionError('resolved again')\n"
            "    fp._closure = _no\n"
            "print(fp.fingerprint('pkg.sub.rel', 'uses_relative', packages=('pkg',), "
            "path=[sys.argv[1]]))\n")

    def fresh(mode):
        env = dict(os.environ, WRISTFLOW_CACHE=str(cache), PYTHONPATH=str(ROOT))
        r = subprocess.run([sys.executable, "-c", code, str(tmp_path), mode], env=env,
                           capture_output=True, text=True, cwd=ROOT)
        assert r.returncode == 0, r.stderr[-2000:]
        return r.stdout.strip()

    first = fresh("compute")
    assert list(cache.glob("*/index/*.json"))             # the persisted digests
    assert fresh("index-only") == first                  # no resolving in the new process
    _edit(tmp_path / "pkg/sub/tools.py", "LIMIT = 5", "LIMIT = 7")  # reached: clamp, LIMIT
    edited = fresh("compute")
    assert edited != first
    assert edited == _fp(tmp_path, "pkg.sub.rel", "uses_relative")   # same as in-process
    assert fresh("index-only") == edited
    _edit(tmp_path / "pkg/util.py", "return 2", "return 3")   # h: not reached, same digest
    assert fresh("compute") == edited


def test_unknown_entry_or_unparseable_module(tmp_path):
    _write(tmp_path, BASIC)
    (tmp_path / "pkg/broken.py").write_text("def f(:\n")
    assert _deps(tmp_path, "pkg.broken", "f") == {("pkg.broken", "*"), ("pkg.broken", "<init>")}
    f0 = _fp(tmp_path, "pkg.broken", "f")
    (tmp_path / "pkg/broken.py").write_text("def f(: \n")
    assert _fp(tmp_path, "pkg.broken", "f") != f0
    # an entry that is not a top-level name (a lambda, a factory): all of its module
    assert ("pkg.impl", "*") in _deps(tmp_path, "pkg.impl", "<lambda>")


def test_engine_code_that_decides_stored_bytes_enters_every_key(tmp_path, monkeypatch):
    """Issue 15 item 9: the float cast and the array layout/codec (dag.ENGINE_CODE) and
    ENGINE_VERSION are in every stage's key; other engine code (gc, locks) is not."""
    proj = _copy_project(tmp_path / "proj")
    before = dag.engine_fingerprint(path=[proj])
    _insert_statement(proj / "store/artifact.py", "_cast", "_unused = 0")
    assert dag.engine_fingerprint(path=[proj]) != before
    shutil.copy2(ROOT / "store/artifact.py", proj / "store/artifact.py")
    _insert_statement(proj / "store/artifact.py", "create_array", "_unused = 0")
    assert dag.engine_fingerprint(path=[proj]) != before
    shutil.copy2(ROOT / "store/artifact.py", proj / "store/artifact.py")
    assert dag.engine_fingerprint(path=[proj]) == before
    _insert_statement(proj / "store/gc.py", "collect", "_unused = 0")   # not a byte of data
    assert dag.engine_fingerprint(path=[proj]) == before
    # and the fingerprint with the version reaches every stage's key
    cfg = dag.load_config(None, ["scene.frames=4"])
    keys = {n: node.key for n, node in dag.plan(cfg, store=tmp_path / "s").nodes.items()}
    monkeypatch.setattr(dag, "ENGINE_VERSION", dag.ENGINE_VERSION + 1)
    bumped = {n: node.key for n, node in dag.plan(cfg, store=tmp_path / "s").nodes.items()}
    assert keys.keys() == bumped.keys() and all(keys[n] != bumped[n] for n in keys)
