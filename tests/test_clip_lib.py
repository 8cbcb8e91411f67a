"""stages.evaluate.clip: CLIP embeddings, Temporal Consistency and CLIP Score on a tiny random CLIP model
saved with save_pretrained (the real loading path, no stubs), and the loader's error messages."""

from __future__ import annotations

import json
import shutil
import sys
import types
from pathlib import Path

import numpy as np
import pytest

from stages.evaluate import clip as _clip
from stages.evaluate.clip import (
    ClipModelError,
    clip_metrics,
    clip_score,
    load_clip,
    temporal_consistency,
)

tr = pytest.importorskip("transformers")
torch = pytest.importorskip("torch")


def _tiny_clip(folder: Path) -> Path:
    cfg = tr.CLIPConfig(
        text_config=dict(hidden_size=32, intermediate_size=37, num_hidden_layers=2,
                         num_attention_heads=4, vocab_size=99, max_position_embeddings=16),
        vision_config=dict(hidden_size=32, intermediate_size=37, num_hidden_layers=2,
                           num_attention_heads=4, image_size=32, patch_size=8),
        projection_dim=16)
    torch.manual_seed(0)
    tr.CLIPModel(cfg).save_pretrained(folder)
    return folder


@pytest.fixture(scope="module")
def clip_dir(tmp_path_factory) -> Path:
    return _tiny_clip(tmp_path_factory.mktemp("hf") / "clip")


@pytest.fixture(scope="module")
def model(clip_dir):
    return load_clip(clip_dir)


def _frames(n=4, h=40, w=56, seed=0) -> np.ndarray:
    """Smooth colour gradients with a moving bright square (not noise)."""
    y, x = np.mgrid[0:h, 0:w]
    out = np.empty((n, h, w, 3), np.uint8)
    for t in range(n):
        out[t, ..., 0] = 255 * x / w
        out[t, ..., 1] = 255 * y / h
        out[t, ..., 2] = 80 + 10 * t
        out[t, 10:20, 10 + 2 * t: 20 + 2 * t] = 255
    return out


def _single_line(e: pytest.ExceptionInfo) -> str:
    msg = str(e.value)
    assert msg and "\n" not in msg
    return msg


def test_embed_shape_norm_and_determinism(model):
    f = _frames()
    e = model.embed(f, batch=3)
    assert model.image_size == 32
    assert e.shape == (4, 16) and e.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(e, axis=1), 1.0, atol=1e-5)
    np.testing.assert_array_equal(e, model.embed(f, batch=3))     # deterministic
    np.testing.assert_allclose(e, model.embed(f, batch=4), atol=1e-5)
    assert model.embed(f[0]).shape == (1, 16)                     # one frame
    np.testing.assert_allclose(model.embed(f[0])[0], e[0], atol=1e-5)
    ticks = []
    model.embed(f, batch=3, progress=ticks.append)
    assert ticks == [3, 1]
    with pytest.raises(ClipModelError, match=r"\(N, H, W, 3\)") as ei:
        model.embed(f.astype(np.float32))
    _single_line(ei)


def test_same_frame_twice_and_self_score(model):
    f = _frames(1)
    e = model.embed(np.concatenate([f, f]))
    tc, per = temporal_consistency(e)
    assert per.shape == (1,) and per.dtype == np.float64
    assert abs(tc - 1.0) < 1e-5
    cs, per_s = clip_score(e[:1], e[0])
    assert per_s.shape == (1,) and abs(cs - 1.0) < 1e-5
    cs2, _ = clip_score(e, e[:1])                                  # ref as [1, D]
    assert abs(cs2 - 1.0) < 1e-5


def test_metric_functions_edge_cases():
    tc, per = temporal_consistency(np.ones((1, 4)))
    assert np.isnan(tc) and per.shape == (0,)
    e = np.array([[1.0, 0.0], [0.0, 2.0], [-3.0, 0.0]])            # not unit: normalised
    tc, per = temporal_consistency(e)
    np.testing.assert_allclose(per, [0.0, 0.0])
    cs, per = clip_score(e, [2.0, 0.0])
    np.testing.assert_allclose(per, [1.0, 0.0, -1.0])
    assert abs(cs) < 1e-12
    with pytest.raises(ClipModelError, match="reference embedding"):
        clip_score(e, np.ones(3))
    with pytest.raises(ClipModelError, match=r"\(N, D\)"):
        temporal_consistency(np.ones(4))


def test_noise_frame_lowers_consistency(model):
    still = np.repeat(_frames(1), 5, axis=0)
    tc_still, per_still = temporal_consistency(model.embed(still))
    assert abs(tc_still - 1.0) < 1e-5
    noisy = still.copy()
    noisy[2] = np.random.default_rng(0).integers(0, 256, noisy[2].shape, dtype=np.uint8)
    tc_noisy, per_noisy = temporal_consistency(model.embed(noisy))
    assert tc_noisy < tc_still - 1e-3
    assert per_noisy[0] > per_noisy[1] and per_noisy[3] > per_noisy[2]   # pairs with frame 2


def test_preprocess_non_square():
    f = np.random.default_rng(1).integers(0, 256, (2, 30, 70, 3), dtype=np.uint8)
    x = _clip._preprocess(f, 32, _clip.OPENAI_CLIP_MEAN, _clip.OPENAI_CLIP_STD)
    assert tuple(x.shape) == (2, 3, 32, 32) and x.dtype == torch.float32
    tall = _clip._preprocess(f[0].transpose(1, 0, 2), 24, (0, 0, 0), (1, 1, 1), resize=28)
    assert tuple(tall.shape) == (1, 3, 24, 24)
    assert 0.0 <= float(tall.min()) and float(tall.max()) <= 1.0
    # no resize needed: a centre crop of the pixels, scaled to 0..1 and normalised
    g = np.zeros((1, 32, 40, 3), np.uint8)
    g[..., 0] = np.arange(40, dtype=np.uint8)
    y = _clip._preprocess(g, 32, (0.5, 0, 0), (0.25, 1, 1))
    np.testing.assert_allclose(y[0, 0, 0].numpy(), (np.arange(4, 36) / 255.0 - 0.5) / 0.25,
                               rtol=1e-6)


def test_preprocessor_config_changes_embedding(clip_dir, model, tmp_path):
    d = tmp_path / "clip_custom"
    shutil.copytree(clip_dir, d)
    (d / "preprocessor_config.json").write_text(json.dumps({
        "crop_size": {"height": 32, "width": 32}, "size": {"shortest_edge": 32},
        "image_mean": [0.2, 0.3, 0.9], "image_std": [0.26862954, 0.26130258, 0.27577711]}))
    m2 = load_clip(d)
    assert (m2.image_size, m2.resize, m2.mean) == (32, 32, (0.2, 0.3, 0.9))
    f = _frames(2)
    assert np.abs(m2.embed(f) - model.embed(f)).max() > 1e-3
    (d / "preprocessor_config.json").write_text(json.dumps({"crop_size": 24, "size": 28}))
    m3 = load_clip(d)
    assert (m3.image_size, m3.resize, m3.mean) == (24, 28, _clip.OPENAI_CLIP_MEAN)
    (d / "preprocessor_config.json").write_text(json.dumps({"image_std": [1, 0, 1]}))
    with pytest.raises(ClipModelError, match="image_std") as ei:
        load_clip(d)
    _single_line(ei)


def test_clip_metrics_with_crop_boxes(clip_dir):
    T = 5
    video = _frames(T, 60, 80)
    ref = _frames(1, 24, 24)[0]
    boxes = np.array([[5 + t, 4, 45 + t, 34] for t in range(T)])
    boxes[0] = [-10, -10, 30, 1000]                                 # clipped to the frame
    ticks = []
    r = clip_metrics({"ours": video, "still": np.repeat(video[:1], T, 0)}, ref, clip_dir,
                     crop_boxes=boxes, progress=ticks.append)
    assert r["model"] == str(clip_dir) and r["image_size"] == 32
    assert r["reference_shape"] == [24, 24, 3]
    for name in ("ours", "still"):
        v = r[name]
        assert len(v["per_frame_consistency"]) == T - 1 and len(v["per_frame_score"]) == T
        assert all(isinstance(x, float) for x in v["per_frame_score"])
        assert -1.0 <= v["clip_score"] <= 1.0 and -1.0 <= v["temporal_consistency"] <= 1.0
        assert v["temporal_consistency"] == pytest.approx(np.mean(v["per_frame_consistency"]))
    assert sum(ticks) == 2 * T
    # the metrics are those of the cropped frames embedded directly
    m = _clip._cached(clip_dir, "cpu")
    e = m.embed([video[t, b[1]:b[3], b[0]:b[2]] for t, b in enumerate(np.maximum(boxes, 0))])
    _, per = clip_score(e, m.embed(ref))
    np.testing.assert_allclose(r["ours"]["per_frame_score"], per, atol=1e-6)
    assert _clip._cached(clip_dir, "cpu") is m                      # loaded once
    # without boxes, and the errors
    r2 = clip_metrics({"ours": video[:2]}, ref, clip_dir)
    assert len(r2["ours"]["per_frame_consistency"]) == 1
    bad = boxes.copy()
    bad[3] = [70, 10, 70, 20]
    with pytest.raises(ClipModelError, match="frame 3 is empty") as ei:
        clip_metrics({"ours": video}, ref, clip_dir, crop_boxes=bad)
    _single_line(ei)
    with pytest.raises(ClipModelError, match=r"int\[5, 4\]"):
        clip_metrics({"ours": video}, ref, clip_dir, crop_boxes=boxes[:3])
    with pytest.raises(ClipModelError, match="reference image"):
        clip_metrics({"ours": video}, ref[..., :2], clip_dir)
    with pytest.raises(ClipModelError, match="reserved"):
        clip_metrics({"model": video}, ref, clip_dir)


def test_clip_vision_model_folder(clip_dir, model, tmp_path):
    full = tr.CLIPModel.from_pretrained(clip_dir, local_files_only=True)
    vis = tr.CLIPVisionModelWithProjection(full.config.vision_config)
    vis.config.projection_dim = full.config.projection_dim
    vis = tr.CLIPVisionModelWithProjection(vis.config)
    vis.vision_model.load_state_dict(full.vision_model.state_dict())
    vis.visual_projection.load_state_dict(full.visual_projection.state_dict())
    vis.save_pretrained(tmp_path / "vis")
    f = _frames(2)
    np.testing.assert_allclose(load_clip(tmp_path / "vis").embed(f), model.embed(f), atol=1e-5)


def test_load_errors(clip_dir, tmp_path):
    with pytest.raises(ClipModelError, match="not found") as ei:
        load_clip(tmp_path / "nothing")
    assert "nothing" in _single_line(ei)
    (tmp_path / "file.bin").write_bytes(b"x")
    with pytest.raises(ClipModelError, match="got a file") as ei:
        load_clip(tmp_path / "file.bin")
    assert "file.bin" in _single_line(ei)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ClipModelError, match="neither") as ei:
        load_clip(empty)
    _single_line(ei)
    bert = tmp_path / "bert"
    bert.mkdir()
    (bert / "config.json").write_text(json.dumps({"model_type": "bert"}))
    with pytest.raises(ClipModelError, match="'bert'") as ei:
        load_clip(bert)
    assert str(bert) in _single_line(ei)
    (bert / "config.json").write_text("{not json")
    with pytest.raises(ClipModelError, match="invalid JSON") as ei:
        load_clip(bert)
    _single_line(ei)
    noweights = tmp_path / "noweights"
    noweights.mkdir()
    shutil.copy(clip_dir / "config.json", noweights)
    with pytest.raises(ClipModelError, match="no weights") as ei:
        load_clip(noweights)
    assert str(noweights) in _single_line(ei)
    (noweights / "model.safetensors").write_bytes(b"garbage" * 10)
    with pytest.raises(ClipModelError, match="could not load") as ei:
        load_clip(noweights)
    _single_line(ei)
    with pytest.raises(ClipModelError, match="not a torch device"):
        load_clip(clip_dir, device="gpu0")


def test_weights_of_another_model_are_rejected(clip_dir, tmp_path):
    """A CLIP config with weights that lack the image tower must not load as a random model."""
    from safetensors.torch import save_file

    d = tmp_path / "textonly"
    d.mkdir()
    shutil.copy(clip_dir / "config.json", d)
    full = tr.CLIPModel.from_pretrained(clip_dir, local_files_only=True)
    save_file({k: v.contiguous() for k, v in full.state_dict().items()
               if k.startswith("text_model.")}, str(d / "model.safetensors"),
              metadata={"format": "pt"})
    with pytest.raises(ClipModelError, match="image-tower") as ei:
        load_clip(d)
    _single_line(ei)


def _open_clip_folder(folder: Path) -> Path:
    folder.mkdir()
    (folder / "open_clip_config.json").write_text(json.dumps({
        "model_cfg": {"embed_dim": 16, "vision_cfg": {"image_size": 32, "layers": 2,
                                                      "width": 32, "patch_size": 8},
                      "text_cfg": {"context_length": 16, "vocab_size": 99, "width": 32,
                                   "heads": 4, "layers": 2}},
        "preprocess_cfg": {"mean": [0.5, 0.5, 0.5], "std": [0.5, 0.5, 0.5]}}))
    (folder / "open_clip_model.safetensors").write_bytes(b"")
    return folder


def test_open_clip_folder_without_open_clip(tmp_path, monkeypatch):
    d = _open_clip_folder(tmp_path / "oc")
    monkeypatch.setitem(sys.modules, "open_clip", None)             # import open_clip fails
    with pytest.raises(ClipModelError, match="open_clip folder but open_clip is not "
                                             "importable") as ei:
        load_clip(d)
    assert "torchvision" in _single_line(ei) and str(d) in str(ei.value)
    (d / "open_clip_model.safetensors").unlink()
    with pytest.raises(ClipModelError, match="without weights"):
        load_clip(d)


def test_open_clip_glue_with_a_fake_module(tmp_path, monkeypatch):
    """The open_clip path's own code (config, preprocessing, normalisation) with a stand-in
    module; the real package is tested by the next test where it imports."""
    d = _open_clip_folder(tmp_path / "oc")
    seen = {}

    class FakeCLIP(torch.nn.Module):
        def __init__(self, **kw):
            super().__init__()
            seen["kw"] = kw
            self.proj = torch.nn.Linear(3, 16)

        def encode_image(self, x):
            seen["x"] = x
            return self.proj(x.mean(dim=(2, 3)))

    fake = types.SimpleNamespace(CLIP=FakeCLIP, CustomTextCLIP=FakeCLIP, CoCa=FakeCLIP,
                                 load_checkpoint=lambda m, p: seen.setdefault("ckpt", p))
    monkeypatch.setitem(sys.modules, "open_clip", fake)
    m = load_clip(d)
    assert (m.image_size, m.mean, m.std) == (32, (0.5,) * 3, (0.5,) * 3)
    assert seen["kw"]["embed_dim"] == 16 and seen["ckpt"].endswith("open_clip_model.safetensors")
    e = m.embed(_frames(3))
    assert e.shape == (3, 16)
    np.testing.assert_allclose(np.linalg.norm(e, axis=1), 1.0, atol=1e-5)
    assert tuple(seen["x"].shape) == (3, 3, 32, 32) and float(seen["x"].min()) >= -1.0


def test_open_clip_real(tmp_path):
    try:
        import open_clip
    except Exception as e:
        pytest.skip(f"open_clip is not importable ({type(e).__name__}: {e})")
    cfg = {"embed_dim": 16, "vision_cfg": {"image_size": 32, "layers": 2, "width": 32,
                                           "patch_size": 8, "head_width": 8},
           "text_cfg": {"context_length": 16, "vocab_size": 99, "width": 32, "heads": 4,
                        "layers": 2}}
    d = tmp_path / "oc"
    d.mkdir()
    (d / "open_clip_config.json").write_text(json.dumps({"model_cfg": cfg,
                                                          "preprocess_cfg": {}}))
    torch.manual_seed(0)
    ref = open_clip.CLIP(**cfg).eval()
    torch.save(ref.state_dict(), d / "open_clip_pytorch_model.bin")
    m = load_clip(d)
    f = _frames(2)
    x = _clip._preprocess(f, 32, _clip.OPENAI_CLIP_MEAN, _clip.OPENAI_CLIP_STD)
    with torch.no_grad():
        want = torch.nn.functional.normalize(ref.encode_image(x), dim=-1).numpy()
    np.testing.assert_allclose(m.embed(f), want, atol=1e-5)


@pytest.mark.slow
def test_metrics_stage_reports_clip_with_a_local_model(clip_dir, tmp_path):
    """The metrics stage on a short demo with the tiny model: every video gets both scores,
    whole-frame and in the bracelet's region; the model's bytes are part of the stage key."""
    import json

    import dag
    import executor

    out = tmp_path / "m.json"
    sets = ["scene.frames=10", "splat.n=3000", f"metrics.clip={clip_dir}",
            f"metrics.output={out}"]
    p = dag.plan(dag.load_config(None, sets), until="metrics", store=tmp_path / "st")
    executor.run(p, quiet=True)  # workers: $FLOW_WORKERS or the CPU count
    m = json.loads(out.read_text())["clip"]
    assert m["reference"] == "plain render"
    for v in ("preview", "enhanced", "final"):
        for k in ("temporal_consistency", "clip_score", "temporal_consistency_bracelet_region",
                  "clip_score_bracelet_region"):
            assert -1.0 <= m[v][k] <= 1.0 + 1e-6
    assert m["preview"]["temporal_consistency"] > 0.9     # consecutive demo frames are alike
    key = p.nodes["metrics"].key
    (clip_dir / "config.json").touch()                    # same bytes: same key
    assert dag.plan(dag.load_config(None, sets), until="metrics",
                    store=tmp_path / "st").nodes["metrics"].key == key
