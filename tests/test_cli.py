"""The `flow` CLI through click's CliRunner and through a real subprocess."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from click.testing import CliRunner

import cli

TESTS = Path(__file__).resolve().parent


@pytest.fixture()
def cfg_file(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(TESTS))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")]))
    p = tmp_path / "c.yaml"
    p.write_text(textwrap.dedent(f"""
        modules: [flowtest_stages]
        store: {tmp_path / 'flowstore'}
        chunk: 8
        t_src: {{frames: 20, size: 32}}
    """))
    return p


def _invoke(*args):
    r = CliRunner().invoke(cli.main, list(args), catch_exceptions=False)
    return r


def test_run_status_graph_show_gc(cfg_file, tmp_path):
    r = _invoke("run", str(cfg_file), "--until", "t_sum", "-q")
    assert r.exit_code == 0, r.output
    r = _invoke("status", str(cfg_file), "--until", "t_sum")
    assert r.exit_code == 0
    lines = r.output.splitlines()
    assert lines[0].split() == ["stage", "impl", "key", "state", "size", "seconds"]
    rows = {ln.split()[0]: ln.split() for ln in lines[2:]}
    assert rows["t_src"][3] == "done" and rows["t_sum"][3] == "done"
    r = _invoke("status", str(cfg_file), "--until", "t_sum", "--set", "t_map.gain=9")
    rows = {ln.split()[0]: ln.split() for ln in r.output.splitlines()[2:]}
    assert rows["t_src"][3] == "done" and rows["t_map"][3] == "stale"
    r = _invoke("graph", str(cfg_file), "--dot")
    assert r.exit_code == 0 and "digraph" in r.output
    png = tmp_path / "img.png"
    r = _invoke("show", str(cfg_file), "t_src.img", "--frame", "3", "-o", str(png))
    assert r.exit_code == 0, r.output
    import cv2

    img = cv2.imread(str(png))
    assert img.shape == (32, 32, 3) and img.std() > 10  # a colour-mapped picture, not blank
    plot = tmp_path / "total.png"
    assert _invoke("show", str(cfg_file), "t_sum.total", "-o", str(plot)).exit_code == 0
    assert cv2.imread(str(plot)) is not None
    r = _invoke("gc", "--config", str(cfg_file), "--dry-run")
    assert r.exit_code == 0


@pytest.mark.parametrize("args,needle", [
    (["--set", "t_map.gian=3"], "t_map.gian: unknown key; valid keys: impl, gain"),
    (["--set", "t_src.frames=many"], "t_src.frames: expected int"),
    (["--until", "nope"], "--until nope: unknown stage"),
    (["--set", "oops"], "expected key=value"),
])
def test_bad_input_exits_2_with_one_line(cfg_file, args, needle):
    r = CliRunner().invoke(cli.main, ["run", str(cfg_file), *args])
    assert r.exit_code == 2
    out = r.output.strip().splitlines()
    assert len(out) == 1 and needle in out[0], r.output


def test_show_refuses_an_uncomputed_stage(cfg_file, tmp_path):
    r = CliRunner().invoke(cli.main, ["show", str(cfg_file), "t_map", "-o", str(tmp_path / "x.png")])
    assert r.exit_code == 2 and "not computed" in r.output


def _sub(args, cwd, **kw):
    return subprocess.run([sys.executable, "-m", "cli", *args], cwd=cwd, capture_output=True,
                          text=True, timeout=120, **kw)


def test_real_subprocess_help_and_errors(cfg_file, tmp_path):
    r = _sub(["--help"], tmp_path)
    assert r.returncode == 0 and "run" in r.stdout and "sweep" in r.stdout
    r = _sub(["run", "--help"], tmp_path)
    assert "--until" in r.stdout and "--scheduler" in r.stdout
    bad = tmp_path / "bad.yaml"
    bad.write_text("t_src: {frames: [1}\n")
    r = _sub(["run", str(bad)], tmp_path)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    assert "not valid YAML" in r.stderr
    r = _sub(["run", str(tmp_path / "missing.yaml")], tmp_path)
    assert r.returncode == 2 and "config file not found" in r.stderr


def test_noop_rerun_imports_no_torch(cfg_file, tmp_path):
    assert _sub(["run", str(cfg_file), "--until", "t_sum", "-q"], tmp_path).returncode == 0
    code = ("import sys, dag, executor; c = dag.load_config(sys.argv[1]); "
            "r = executor.run(dag.plan(c, until='t_sum'), quiet=True); "
            "print(len(r.ran), 'torch' in sys.modules, 'cv2' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", code, str(cfg_file)], capture_output=True,
                       text=True, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["0", "False", "False"]


def test_sweep_prints_a_summary_table(cfg_file, tmp_path):
    sw = tmp_path / "sw.yaml"
    sw.write_text(textwrap.dedent(f"""
        base: {cfg_file.name}
        until: t_sum
        grid:
          t_map.gain: [1.5, 2.5]
    """))
    r = _invoke("sweep", str(sw), "--parallel", "2", "-q")
    assert r.exit_code == 0, r.output
    lines = r.output.strip().splitlines()
    assert lines[0].split()[:4] == ["point", "status", "ran", "cached"]
    body = [ln.split() for ln in lines[2:]]
    assert [b[0] for b in body] == ["t_map.gain=1.5", "t_map.gain=2.5"]
    assert all(b[1] == "ok" for b in body)
    # t_src is shared: it ran in exactly one of the two points
    assert sorted(int(b[2]) for b in body) == [2, 3]
    bad = tmp_path / "bad_sweep.yaml"
    bad.write_text("grid: {t_map.gain: 3}\n")
    r = CliRunner().invoke(cli.main, ["sweep", str(bad)])
    assert r.exit_code == 2 and "non-empty lists" in r.output


def test_options_come_from_the_environment_under_the_readme_names(cfg_file, tmp_path):
    """FLOW_SET, FLOW_UNTIL, FLOW_QUIET, FLOW_STORE work as the README says, and --help
    names them (issue 15 item 12)."""
    import dag

    env = {"FLOW_SET": "t_src.frames=12 t_map.gain=4", "FLOW_UNTIL": "t_map", "FLOW_QUIET": "1",
           "FLOW_STORE": str(tmp_path / "envstore")}
    r = CliRunner().invoke(cli.main, ["run", str(cfg_file)], env=env, catch_exceptions=False)
    assert r.exit_code == 0, r.output
    assert r.output == ""                                  # quiet
    cfg = dag.load_config(cfg_file, ["t_src.frames=12", "t_map.gain=4"])
    p = dag.plan(cfg, until="t_map", store=tmp_path / "envstore")
    art = p.store.artifact("t_map", p.nodes["t_map"].key)
    assert art.is_done() and art.group()["img"].shape[0] == 12
    assert not (tmp_path / "envstore" / "artifacts" / "t_sum").exists()   # FLOW_UNTIL
    assert not (tmp_path / "flowstore").exists()                          # FLOW_STORE
    helptext = CliRunner().invoke(cli.main, ["run", "--help"]).output
    for name in ("FLOW_SET", "FLOW_UNTIL", "FLOW_QUIET", "FLOW_STORE", "FLOW_WORKERS"):
        assert name in helptext


def test_runs_name_their_outputs_and_say_where_they_are(tmp_path, monkeypatch):
    """Issue 15 item 10: default exports go to out/<name>/ (a --set variant to its own
    subfolder, a sweep point to out/<sweep>/<point>/), the run prints them on stdout also
    when everything was cached, and --until preview exports the preview's video."""
    import dag
    import executor

    demo = dag.load_config(None)
    assert demo.run_name == "demo"
    assert dag.load_config(None, ["scene.frames=16"]).run_name == "demo/scene.frames=16"
    assert dag.run_name({"name": "demo"}, None, [("splat.path", "/a b/x.ply")]) == \
        "demo/splat.path=_a_b_x.ply"
    p = dag.plan(demo, store=tmp_path / "s")
    dests = {str(d) for d in executor.exported(p)}
    assert {"out/demo/video.mp4", "out/demo/contact.png", "out/demo/side_by_side.mp4",
            "out/demo/metrics.json"} <= dests
    _, points = executor.config_points(Path(cli.__file__).parents[1] / "configs/sweep.yaml")
    names = [dag.load_config(values=v).run_name for _, v in points]
    assert len(set(names)) == len(points) and all(n.startswith("sweep/") for n in names)

    monkeypatch.chdir(tmp_path)
    args = ["run", "--until", "preview", "--store", str(tmp_path / "s"), "-q",
            "--set", "scene.frames=8", "--set", "scene.width=320", "--set", "scene.height=240"]
    for _ in range(2):                                    # computed, then all cached
        r = CliRunner().invoke(cli.main, args, catch_exceptions=False)
        assert r.exit_code == 0, r.output
        shown = [ln.split(": ", 1)[1] for ln in r.stdout.splitlines() if ln.startswith("output: ")]
        assert len(shown) == 1 and shown[0].endswith("preview.mp4")
        assert (tmp_path / shown[0]).stat().st_size > 0
        assert shown[0].startswith("out/demo/scene.frames=8,scene.width=320")


def test_a_log_file_gets_timestamped_stage_lines_and_no_progress_bars(cfg_file, tmp_path):
    """Issue 15 item 11: stderr not a terminal -> no \\r bars, one line per stage start/end."""
    import re

    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")]))
    r = subprocess.run([sys.executable, "-m", "cli", "run", str(cfg_file), "--until", "t_sum"],
                       cwd=Path(cli.__file__).parents[1], env=env, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "\r" not in r.stderr
    lines = [ln for ln in r.stderr.splitlines() if re.match(r"\d\d:\d\d:\d\d t_", ln)]
    assert [ln.split()[1:3] for ln in lines] == [
        ["t_src", "started"], ["t_src", "ran"], ["t_map", "started"], ["t_map", "ran"],
        ["t_sum", "started"], ["t_sum", "ran"]]
    assert re.search(r"t_src +ran in [\d.]+ s \([\d.]+ frames/s\)", r.stderr)


def test_bad_stores_and_destinations_are_one_line_errors(cfg_file, tmp_path, monkeypatch):
    """Issue 15 item 7: the store is a file; an export path is a folder (refused before any
    stage runs); a read-only store works when all is cached and says why when it is not."""
    import store as st

    def one_line_error(args):
        r = CliRunner().invoke(cli.main, args)
        assert r.exit_code == 2, r.output
        lines = r.output.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("flow: error:"), r.output
        return lines[0]

    f = tmp_path / "afile"
    f.write_text("x")
    bad = tmp_path / "bad.yaml"
    bad.write_text(cfg_file.read_text().replace(f"store: {tmp_path / 'flowstore'}", f"store: {f}"))
    assert "is a file, not a folder" in one_line_error(["run", str(bad), "--until", "t_sum"])
    folder = tmp_path / "already_a_folder"
    folder.mkdir()
    msg = one_line_error(["run", "--store", str(tmp_path / "s2"), "--set",
                          f"encode.output={folder}"])
    assert "it is a folder" in msg and not (tmp_path / "s2" / "artifacts").exists()
    # read-only: cached runs work, a run that must compute says so
    assert CliRunner().invoke(cli.main, ["run", str(cfg_file), "--until", "t_map", "-q"]
                              ).exit_code == 0
    monkeypatch.setattr(st.Store, "writable", lambda self: False)
    r = CliRunner().invoke(cli.main, ["run", str(cfg_file), "--until", "t_map"])
    assert r.exit_code == 0 and "read-only" in r.output, r.output
    assert "is read-only and 1 stage(s) need computing (t_sum)" in one_line_error(
        ["run", str(cfg_file), "--until", "t_sum"])


def test_an_export_to_a_full_disk_is_one_line_and_leaves_no_partial(tmp_path, monkeypatch):
    import errno
    import json
    import shutil

    import dag
    import executor

    dest = tmp_path / "out" / "v.mp4"
    p = dag.plan(dag.load_config(None, [f"encode.output={dest}", "encode.contact_sheet=null"]),
                 store=tmp_path / "s")
    node = p.nodes["encode"]
    art = p.store.artifact("encode", node.key)
    (art.dir / "files").mkdir(parents=True)
    (art.dir / "files" / "video.mp4").write_bytes(b"x" * 1000)
    art.done_path.write_text(json.dumps({"file_hash": {}, "outputs": [], "files": []}))

    def full(src, dst):
        Path(dst).write_bytes(b"x" * 10)                 # what a full disk leaves half-written
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(shutil, "copyfile", full)
    r = executor._Run(p, 1, None, True, None, False)
    with pytest.raises(dag.FlowError, match="cannot write .*v.mp4: No space left on device"):
        r.export(node)
    assert not dest.exists() and list(dest.parent.iterdir()) == []
