"""The learned enhancers end to end at tiny sizes: training data from the demo's oracle as a
sweep of shards (resume, reuse), training that overfits a handful of samples and resumes from
its checkpoint, and the `diffusion` relight / shadow / srgb on a short demo with checkpoints
the test makes; clear errors for bad checkpoint paths."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import dag
import executor

pytest.importorskip("diffusers", reason="the diffusion extra is not installed")

ROOT = Path(__file__).resolve().parents[1]
# so short a demo moves too far between frames for the anchors to be tracked: the pose
# stage would (rightly) hide the bracelet; these tests are about the enhancers, so hold it
DEMO = ["scene.frames=8", "splat.n=2000", "pose.on_lost=hold"]


def _sweep(tmp_path, shards):
    (tmp_path / "demo.yaml").write_text((ROOT / "configs" / "demo.yaml").read_text())
    f = tmp_path / "datagen.yaml"
    f.write_text("base: demo.yaml\nset:\n  scene.frames: 8\n  splat.n: 2000\n"
                 "  datagen.samples: 3\n  datagen.size: 32\n"
                 f"until: datagen\ngrid:\n  datagen.shard: {list(range(shards))}\n")
    return f


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("datagen")
    store = str(tmp / "st")
    rows, failed = executor.run_sweep(_sweep(tmp, 2), store=store, parallel=1, quiet=True)
    assert failed == 0, rows
    return {"tmp": tmp, "store": store, "first": rows}


@pytest.mark.slow
def test_datagen_sweep_resumes_and_a_larger_sweep_reuses_its_shards(data):
    rows, failed = executor.run_sweep(_sweep(data["tmp"], 3), store=data["store"], parallel=1,
                                 quiet=True)
    assert failed == 0
    ran = {r[0]: int(r[2]) for r in rows}
    assert ran["datagen.shard=0"] == 0 and ran["datagen.shard=1"] == 0   # reused
    assert ran["datagen.shard=2"] >= 1                                   # only the new one
    from cli import train as _train

    conds, targets = _train.load_samples(data["tmp"] / "datagen.yaml", data["store"], "f_br")
    assert conds.shape == (9, 3, 32, 32, 3) and targets.shape == (9, 32, 32, 3)
    assert np.isfinite(conds.astype(np.float32)).all()
    # the same shard, drawn again from its seeds, gives the same samples (keyed, seeded)
    c2, _ = _train.load_samples(data["tmp"] / "datagen.yaml", data["store"], "f_br")
    assert np.array_equal(conds, c2)
    # and its bracelet target is the bracelet's shading only (zero outside M)
    cfg = dag.load_config(values=dict(__import__("executor").sweep_points(
        dag.read_yaml(data["tmp"] / "datagen.yaml"), data["tmp"]))["datagen.shard=0"])
    p = dag.plan(cfg, until="datagen", store=data["store"])
    g = p.store.artifact("datagen", p.nodes["datagen"].key).group()
    m = np.asarray(g["mask"][...]) == 0
    assert np.all(np.asarray(g["br_target"][...])[m] == 0)


def test_train_missing_shards_is_one_line(tmp_path):
    from cli import train as _train

    with pytest.raises(dag.FlowError, match="not computed") as e:
        _train.load_samples(_sweep(tmp_path, 2), str(tmp_path / "empty"), "f_br")
    assert "\n" not in str(e.value) and "flow sweep" in str(e.value)


@pytest.mark.slow
def test_tiny_network_overfits_a_handful_of_samples_and_resumes(data, tmp_path):
    from cli import train as _train

    conds, targets = _train.load_samples(data["tmp"] / "datagen.yaml", data["store"], "f_sh")
    conds, targets = conds[:4], targets[:4]
    o = _train.TrainOpts(steps=40, batch=4, micro_batch=2, lr=2e-3, every=20, tiny=True)
    res = _train.train("f_sh", conds, targets, tmp_path / "f_sh", o, progress=False)
    print(f"f_sh tiny: loss {res['first_loss']:.4f} -> {res['last_loss']:.4f} in 40 steps, "
          f"{res['steps_per_s']} steps/s")
    assert res["last_loss"] < 0.5 * res["first_loss"]
    log = (tmp_path / "f_sh" / "loss.csv").read_text().splitlines()
    assert log[0] == "step,loss" and len(log) == 41
    assert (tmp_path / "f_sh" / "loss.png").stat().st_size > 1000
    # resume: 10 more steps continue from step 40 with the saved optimiser
    o2 = _train.TrainOpts(**{**o.__dict__, "steps": 50})
    res2 = _train.train("f_sh", conds, targets, tmp_path / "f_sh", o2, progress=False)
    assert res2["steps"] == 50 and len((tmp_path / "f_sh" / "loss.csv").read_text()
                                       .splitlines()) == 51
    from stages.enhance._diffusion_net import load_checkpoint

    net, extra = load_checkpoint(tmp_path / "f_sh" / "checkpoint")
    assert extra["net"] == "f_sh" and extra["step"] == 50 and extra["size"] == 32


def _tiny_checkpoints(folder: Path, seed: int = 0) -> dict:
    from stages.enhance._diffusion_net import EnhanceNet, save_checkpoint, tiny_configs

    out = {}
    for i, n in enumerate(("f_br", "f_sh", "f_srgb")):
        u, v = tiny_configs()
        save_checkpoint(EnhanceNet.from_configs(u, v, seed=seed + i), folder / n,
                        {"net": n, "size": 32, "step": 0})
        out[n] = folder / n
    return out


@pytest.mark.slow
def test_diffusion_enhancers_run_end_to_end_on_a_short_demo(tmp_path):
    ck = _tiny_checkpoints(tmp_path / "ck")
    sets = DEMO + ["relight.impl=diffusion", f"relight.checkpoint={ck['f_br']}",
                   "shadow.impl=diffusion", f"shadow.checkpoint={ck['f_sh']}",
                   "srgb.impl=diffusion", f"srgb.checkpoint={ck['f_srgb']}"]
    p = dag.plan(dag.load_config(None, sets), until="srgb", store=tmp_path / "st")
    executor.run(p, quiet=True, workers=2)

    def a(stage, name):
        return np.asarray(p.store.artifact(stage, p.nodes[stage].key).group()[name][...])

    S = a("relight", "shading").astype(np.float32)
    assert S.shape == (8, 480, 640, 3) and np.isfinite(S).all()
    assert a("relight", "sh").shape == (8, 9, 3)
    M = a("regions", "bracelet").astype(np.float32)
    S0 = a("decompose", "shading").astype(np.float32)
    out = M[..., None] == 0
    assert np.allclose(S[out.repeat(3, -1)], S0[out.repeat(3, -1)], atol=1e-3)  # only in M
    fin, prev, bg = a("srgb", "frames"), a("preview", "frames"), a("regions", "background")
    assert fin.dtype == np.uint8 and np.array_equal(fin[bg.astype(bool)],
                                                     prev[bg.astype(bool)])
    # a new checkpoint's bytes change the key: swapping checkpoints re-runs only what follows
    other = _tiny_checkpoints(tmp_path / "ck2", seed=10)
    p2 = dag.plan(dag.load_config(None, [s for s in sets if "srgb.checkpoint" not in s]
                                  + [f"srgb.checkpoint={other['f_srgb']}"]), until="srgb",
                  store=tmp_path / "st")
    assert p2.nodes["relight"].key == p.nodes["relight"].key
    assert p2.nodes["srgb"].key != p.nodes["srgb"].key


def test_bad_checkpoint_paths_are_one_line(tmp_path):
    r = subprocess.run([sys.executable, "-m", "cli", "run", "--until", "relight",
                        "--set", "scene.frames=4", "--set", "relight.impl=diffusion",
                        "--set", f"relight.checkpoint={tmp_path / 'nope'}",
                        "--store", str(tmp_path / "st")],
                       capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert r.returncode == 2
    err = [ln for ln in r.stderr.splitlines() if ln.startswith("flow: error")]
    assert len(err) == 1 and "nope" in err[0], r.stderr
    bad = tmp_path / "notack"
    bad.mkdir()
    (bad / "config.json").write_text(json.dumps({"_class_name": "UNet2DConditionModel"}))
    from stages.enhance._diffusion_net import NetError, load_checkpoint

    with pytest.raises(NetError) as e:
        load_checkpoint(bad)
    assert "\n" not in str(e.value)


def test_datagen_from_a_folder_of_photos_with_masks(tmp_path):
    import cv2

    rng = np.random.default_rng(0)
    img = cv2.GaussianBlur(rng.uniform(0, 255, (120, 160, 3)).astype(np.float32), (0, 0), 3)
    mask = np.zeros((120, 160), np.uint8)
    mask[50:70, 70:80] = 255
    cv2.imwrite(str(tmp_path / "a.jpg"), img.astype(np.uint8))
    cv2.imwrite(str(tmp_path / "a_mask.png"), mask)
    sets = ["datagen.impl=folder", f"datagen.path={tmp_path}", "datagen.samples=2",
            "datagen.size=32"]
    p = dag.plan(dag.load_config(None, sets), until="datagen", store=tmp_path / "st")
    assert list(p.nodes) == ["datagen"]                    # needs no video
    executor.run(p, quiet=True)
    g = p.store.artifact("datagen", p.nodes["datagen"].key).group()
    assert g["srgb_cond"].shape == (2, 3, 32, 32, 3)
    assert np.asarray(g["mask"][...]).max() > 0.5
    sheet = cv2.imread(str(p.store.artifact("datagen", p.nodes["datagen"].key).dir / "files"
                           / "samples.png"))
    assert sheet is not None and sheet.shape[1] > 3 * 4 * 96      # 3 nets x 4 tiles, >= 96 px
    with pytest.raises(dag.FlowError, match="no NAME"):
        executor.run(dag.plan(dag.load_config(None, ["datagen.impl=folder",
                                                f"datagen.path={tmp_path / 'st'}"]),
                         until="datagen", store=tmp_path / "st2"), quiet=True)


@pytest.mark.slow
def test_flow_train_command(data, tmp_path):
    r = subprocess.run([sys.executable, "-m", "cli", "train", "f_br",
                        str(data["tmp"] / "datagen.yaml"), "--tiny", "--steps", "2",
                        "--batch", "2", "--micro-batch", "1", "--every", "1", "-o",
                        str(tmp_path), "--store", data["store"]],
                       capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("f_br: 2 steps, loss")
    assert (tmp_path / "f_br" / "checkpoint" / "model.safetensors").is_file()
    r = subprocess.run([sys.executable, "-m", "cli", "train", "f_br",
                        str(data["tmp"] / "datagen.yaml"), "--store", data["store"]],
                       capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert r.returncode == 2 and "--base" in r.stderr and "--tiny" in r.stderr


@pytest.mark.slow
def test_flow_run_with_a_diffusion_enhancer_in_a_fresh_process(tmp_path):
    """What a user runs: a fresh `flow run` whose frame chunks load the checkpoint on two
    threads at once (this once failed with "diffusers.models has no attribute
    autoencoders": diffusers' lazy imports are not thread safe), and whose relight shading is
    the network's, not the physical relight's."""
    ck = _tiny_checkpoints(tmp_path)["f_br"]
    base = ["chunk=2", "scene.frames=4", "splat.n=2000", "pose.on_lost=hold"]
    learned = base + ["relight.impl=diffusion", f"relight.checkpoint={ck}"]
    store = tmp_path / "st"
    r = subprocess.run([sys.executable, "-m", "cli", "run", "--until", "relight", "--workers",
                        "2", *(a for s in learned for a in ("--set", s)), "--store", str(store),
                        "-q"], capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert r.returncode == 0, r.stderr
    # ... and the network made the shading: the physical relight on the same inputs (every
    # upstream artifact the CLI run wrote, reused) gives another shading in the bracelet
    pn = dag.plan(dag.load_config(None, learned), until="relight", store=store)
    pp = dag.plan(dag.load_config(None, base), until="relight", store=store)
    assert pn.nodes["relight"].impl.impl == "diffusion" and pp.nodes["relight"].impl.impl \
        == "physical"
    assert all(dag.state_of(pn, k)["state"] == "done" for k in pn.nodes)   # the CLI's artifacts
    assert {k: n.key for k, n in pp.nodes.items() if k != "relight"} == \
        {k: n.key for k, n in pn.nodes.items() if k != "relight"}
    assert executor.run(pp, quiet=True, workers=2).ran == ["relight"]

    def a(p, stage, name):
        return np.asarray(p.store.artifact(stage, p.nodes[stage].key).group()[name][...],
                          np.float32)

    M = a(pn, "regions", "bracelet") > 0.5
    assert M.sum() > 500                                   # the bracelet is in the frames
    net, phys = a(pn, "relight", "shading")[M], a(pp, "relight", "shading")[M]
    diff = np.abs(net - phys).mean()
    print(f"relight shading in M (mean, linear): diffusion {net.mean():.3f}, physical "
          f"{phys.mean():.3f}, mean |difference| {diff:.3f}")
    # The untrained net's output has nothing to do with the physical shading: measured mean
    # |difference| 0.33 (mean shading 0.55 vs 0.25). 0.05 is 6x below that and 200x above the
    # float16 storage's rounding (<= 2.4e-4 below 1), so it fails only if the network's output
    # did not reach the stage's shading.
    assert diff > 0.05
