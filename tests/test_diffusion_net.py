"""stages.enhance._diffusion_net: the single-step SD UNet + enhanced decoder network on tiny random
diffusers models (real UNet2DConditionModel / AutoencoderKL, no stubs): the widened conv_in,
the enhanced decoder's zero start, gradients, loading a diffusers folder, checkpoints and the
one-line errors."""

from __future__ import annotations

import copy
import json
import shutil
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")
diffusers = pytest.importorskip("diffusers")

from stages.enhance._diffusion_net import (
    CONFIG_FILE,
    WEIGHTS_FILE,
    ConditionEncoder,
    EnhancedDecoder,
    EnhanceNet,
    NetError,
    load_checkpoint,
    save_checkpoint,
    tiny_configs,
    widen_conv_in,
)

S = 32          # image side; the tiny VAE's latent is 16x16


@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    """Tiny models: thread start-up dominates and a busy machine makes 2+ threads much slower."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def cfgs():
    return tiny_configs()


def _conds(b=1, s=S, seed=1):
    g = torch.Generator().manual_seed(seed)
    return [torch.rand(b, 3, s, s, generator=g) * 2 - 1 for _ in range(3)]


def _perturb(net, seed=2):
    """Non-zero projections and a nudged UNet, so that every part affects the output."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in net.decoder.proj.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * 0.02)
        w = net.unet.conv_in.weight
        w.add_(torch.randn(w.shape, generator=g) * 0.01)


# Outputs of two networks with the same bytes of weights, on the same input, computed along
# different code paths (weights read from a diffusers folder or a checkpoint vs built in memory:
# other memory layouts and alignments make oneDNN/MKL pick other CPU kernels, which sum in
# another order). Each of the ~140 conv/linear layers on the way (UNet + enhanced decoder) sums
# up to 1152 float32 products; reordering such a sum moves it by a few float32 roundoffs
# (2^-24 = 6e-8) relative to its O(1) terms, and the GroupNorms and attention softmaxes carry
# that through the depth of the network. Measured on the tiny nets over 10 inputs: <= 1.5e-5
# between contiguous and channels_last runs (and 1-4 threads), <= 8.4e-6 from a float64
# evaluation. 1e-4 is ~7x that, on outputs in [-1, 1]; a real difference in weights is not
# hidden by it since the weights themselves are compared byte for byte (and scaling one
# conv_out weight by 1.001 already moves the output by 2.3e-4).
OUT_ATOL = 1e-4


def _same_bytes(a, b) -> bool:
    """The same dtype, shape and bytes (unlike torch.equal, -0.0 != 0.0 and NaN == NaN)."""
    if a.dtype != b.dtype or a.shape != b.shape:
        return False
    return torch.equal(a.detach().cpu().contiguous().reshape(-1).view(torch.uint8),
                       b.detach().cpu().contiguous().reshape(-1).view(torch.uint8))


def _same_weights(x, y) -> None:
    sa, sb = x.state_dict(), y.state_dict()
    assert sa.keys() == sb.keys()
    differ = [k for k in sa if not _same_bytes(sa[k], sb[k])]
    assert not differ, f"{len(differ)} tensors differ, first {differ[:3]}"


def _close_outputs(got, want) -> None:
    torch.testing.assert_close(got, want, rtol=0, atol=OUT_ATOL)


def _one_line_error(fn, match: str) -> str:
    with pytest.raises(NetError, match=match) as ei:
        fn()
    msg = str(ei.value)
    assert msg and "\n" not in msg, msg
    return msg


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory, cfgs):
    net = EnhanceNet.from_configs(*cfgs, seed=3)
    _perturb(net)
    folder = save_checkpoint(net, tmp_path_factory.mktemp("ck") / "net",
                             extra={"stage": "f_br", "step": 7, "lr": 3e-5})
    return net, folder


# --------------------------------------------------------------------------- (a) conv_in

def test_widened_conv_in_keeps_the_pretrained_output(cfgs, tmp_path):
    torch.manual_seed(0)
    unet = diffusers.UNet2DConditionModel(**cfgs[0]).eval()
    ref = copy.deepcopy(unet)
    w0 = unet.conv_in.weight.detach().clone()
    assert widen_conv_in(unet, n_cond=3) is unet
    assert unet.config.in_channels == 16 and unet.conv_in.in_channels == 16
    w = unet.conv_in.weight.detach()
    assert torch.equal(w[:, :4], w0)
    for k in range(3):
        assert torch.allclose(w[:, 4 + 4 * k: 8 + 4 * k], w0 / 3)
    assert torch.equal(unet.conv_in.bias, ref.conv_in.bias)

    g = torch.Generator().manual_seed(0)
    x, a = (torch.randn(1, 4, 16, 16, generator=g) for _ in range(2))
    emb = torch.randn(1, 5, cfgs[0]["cross_attention_dim"], generator=g)
    # 1e-5 on outputs of ~1: a 16-channel conv_in sums in another order than the 4-channel one
    # (and w0 / 3 is rounded); measured <= 1.7e-6 here and across memory layouts
    with torch.no_grad():
        want = ref(x, 999, encoder_hidden_states=emb).sample
        got = unet(torch.cat([x, torch.zeros(1, 12, 16, 16)], 1), 999,
                   encoder_hidden_states=emb).sample
        assert torch.allclose(got, want, atol=1e-5)
        # Marigold-style init: three equal conditions sum to the pretrained response
        got = unet(torch.cat([torch.zeros(1, 4, 16, 16), a, a, a], 1), 999,
                   encoder_hidden_states=emb).sample
        assert torch.allclose(got, ref(a, 999, encoder_hidden_states=emb).sample, atol=1e-5)

    unet.save_pretrained(tmp_path / "u")                       # the config round-trips
    back = diffusers.UNet2DConditionModel.from_pretrained(tmp_path / "u", local_files_only=True)
    assert back.config.in_channels == 16 and back.conv_in.weight.shape[1] == 16


# --------------------------------------------------------------------------- (b) decoder

@pytest.mark.parametrize("post_quant", [True, False])
def test_enhanced_decoder_starts_as_the_vae_decoder(cfgs, post_quant):
    torch.manual_seed(0)
    vae = diffusers.AutoencoderKL(**cfgs[1], use_post_quant_conv=post_quant).eval()
    ef = ConditionEncoder(ConditionEncoder.config_like(vae.config, 9))
    ef.init_from(vae.encoder)
    dec = EnhancedDecoder(vae.decoder, ef, vae.post_quant_conv)
    assert dec.factor == 2 and len(dec.proj) == 1 + len(vae.decoder.up_blocks)
    assert all(not p.any() for p in dec.proj.parameters())

    g = torch.Generator().manual_seed(1)
    z = torch.randn(1, 4, 16, 16, generator=g)
    c = torch.rand(1, 3, S, S, generator=g) * 2 - 1
    cond = torch.cat([c, c, c], 1)
    with torch.no_grad():
        want = vae.decode(z).sample
        got = dec(z, cond)
        assert got.shape == (1, 3, S, S)
        # the same modules on the same tensors, plus the zero projections' exact zeros: the
        # same arithmetic, bit-identical in practice (1e-6 is slack, ~8 ulp of outputs ~1.5)
        assert torch.allclose(got, want, atol=1e-6)
        # E_f starts from the VAE encoder: three equal conditions give its features
        assert torch.allclose(ef.conv_in(cond), vae.encoder.conv_in(c), atol=1e-5)
        dec.proj[1].weight.normal_(0, 0.05)
        assert (dec(z, cond) - want).abs().max() > 1e-3
    _one_line_error(lambda: dec(z, cond[..., :16, :16]), "do not match the latent")


# --------------------------------------------------------------------------- (c) forward

def test_forward_shape_and_gradients(cfgs):
    net = EnhanceNet.from_configs(*cfgs, seed=0)
    assert net.factor == 2 and net.unet.config.in_channels == 16
    assert net.null_embed.shape == (1, 77, 32) and not net.null_embed.any()
    c = _conds(b=2)
    with torch.no_grad():
        out = net(*c)                                          # eval mode: clamped
    assert out.shape == (2, 3, S, S) and torch.isfinite(out).all() and out.abs().max() <= 1

    trainable = {id(p) for p in net.trainable_parameters()}
    assert trainable == {id(p) for p in net.parameters() if p.requires_grad}
    assert not any(p.requires_grad for p in net.vae.parameters())

    net.train()
    net(*c).abs().mean().backward()
    ef = net.decoder.feature_encoder
    assert net.unet.conv_in.weight.grad.abs().sum() > 0
    assert net.unet.conv_out.weight.grad.abs().sum() > 0
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in net.decoder.proj.parameters()
               if p.dim() > 1)
    assert ef.conv_in.weight.grad is not None           # zero at the start (zero projections)
    for p in list(net.vae.encoder.parameters()) + list(net.vae.quant_conv.parameters()) \
            + list(net.vae.decoder.parameters()):
        assert p.grad is None
    with torch.no_grad():                               # once the projections move, E_f learns
        for p in net.decoder.proj.parameters():
            p.normal_(0, 0.02)
    net.zero_grad()
    net(*c).abs().mean().backward()
    assert ef.conv_in.weight.grad.abs().sum() > 0 and ef.mid_block.resnets[0].conv1.weight.grad \
        .abs().sum() > 0
    assert net.vae.encoder.conv_in.weight.grad is None


# --------------------------------------------------------------------------- (d) diffusers folder

def test_from_pretrained_matches_from_configs(cfgs, tmp_path):
    sd = tmp_path / "sd"
    torch.manual_seed(0)
    diffusers.UNet2DConditionModel(**cfgs[0]).save_pretrained(sd / "unet")
    diffusers.AutoencoderKL(**cfgs[1]).save_pretrained(sd / "vae")
    a = EnhanceNet.from_pretrained(sd)
    b = EnhanceNet.from_configs(*cfgs, seed=0)
    assert a.null_text == "zeros" and not a.training
    _same_weights(a, b)                                        # the same bytes loaded
    c = _conds()
    _perturb(a)
    _perturb(b)
    _same_weights(a, b)
    with torch.no_grad():                                      # other kernels: OUT_ATOL
        _close_outputs(a(*c), b(*c))


def test_from_pretrained_uses_the_clip_empty_prompt(cfgs, tmp_path):
    tr = pytest.importorskip("transformers")
    sd = tmp_path / "sd"
    torch.manual_seed(0)
    diffusers.UNet2DConditionModel(**cfgs[0]).save_pretrained(sd / "unet")
    diffusers.AutoencoderKL(**cfgs[1]).save_pretrained(sd / "vae")
    te = tr.CLIPTextModel(tr.CLIPTextConfig(
        vocab_size=8, hidden_size=32, intermediate_size=37, num_hidden_layers=1,
        num_attention_heads=4, max_position_embeddings=16)).eval()
    te.save_pretrained(sd / "text_encoder")
    vocab = {"<|startoftext|>": 0, "<|endoftext|>": 1, "a</w>": 2, "a": 3}
    tr.CLIPTokenizer(vocab=vocab, merges=[], model_max_length=16).save_pretrained(
        sd / "tokenizer")
    net = EnhanceNet.from_pretrained(sd)
    ids = torch.tensor([[0] + [1] * 15])                       # BOS, then EOS/padding
    with torch.no_grad():
        want = te(ids)[0]
    assert net.null_text == "clip" and net.null_embed.shape == (1, 16, 32)
    assert torch.allclose(net.null_embed, want, atol=1e-6)
    assert not EnhanceNet.from_pretrained(sd, null_text="zeros").null_embed.any()
    back, _ = load_checkpoint(save_checkpoint(net, tmp_path / "ck"))   # kept in the checkpoint
    assert back.null_text == "clip" and _same_bytes(back.null_embed, net.null_embed)
    shutil.rmtree(sd / "tokenizer")
    _one_line_error(lambda: EnhanceNet.from_pretrained(sd, null_text="clip"),
                    "needs text_encoder/ and tokenizer/")


# --------------------------------------------------------------------------- (e) checkpoints

def test_checkpoint_round_trip(checkpoint):
    net, folder = checkpoint
    cfg = json.loads((folder / CONFIG_FILE).read_text())
    assert cfg["format"] == "wristflow_net" and cfg["version"] == 1
    assert cfg["unet"]["in_channels"] == 16 and cfg["feature_encoder"]["in_channels"] == 9
    back, extra = load_checkpoint(folder)
    assert extra == {"stage": "f_br", "step": 7, "lr": 3e-5}
    assert not back.training
    _same_weights(net, back)                                   # the same bytes loaded
    c = _conds(seed=5)
    with torch.no_grad():       # weights in other buffers (alignment picks kernels): OUT_ATOL
        _close_outputs(back(*c), net(*c))
    # the VAE decoder is stored once (the enhanced decoder shares it) and stays shared
    assert back.decoder.decoder is back.vae.decoder


# --------------------------------------------------------------------------- (f) errors

def _rewrite_weights(folder: Path, edit) -> None:
    from safetensors.torch import load_file, save_file

    f = folder / WEIGHTS_FILE
    sd = load_file(str(f))
    edit(sd)
    save_file(sd, str(f))


def test_errors_are_one_line(checkpoint, cfgs, tmp_path):
    net, ck = checkpoint
    fp, lc = EnhanceNet.from_pretrained, load_checkpoint
    (tmp_path / "file").write_text("x")
    (tmp_path / "empty").mkdir()
    for fn in (fp, lc):
        _one_line_error(lambda: fn(tmp_path / "nope"), "not found")
        _one_line_error(lambda: fn(tmp_path / "file"), "got a file")
    _one_line_error(lambda: fp(tmp_path / "empty"),
                    r"missing unet/config\.json and vae/config\.json$")
    _one_line_error(lambda: lc(tmp_path / "empty"),
                    r"missing wristflow_net\.json and model\.safetensors$")
    _one_line_error(lambda: fp(ck), "wristflow checkpoint: use load_checkpoint")

    sd = tmp_path / "sd"                        # configs without weights
    for sub, cls, cfg in (("unet", diffusers.UNet2DConditionModel, cfgs[0]),
                          ("vae", diffusers.AutoencoderKL, cfgs[1])):
        (sd / sub).mkdir(parents=True)
        (sd / sub / "config.json").write_text(json.dumps({"_class_name": cls.__name__, **cfg}))
        if sub == "unet":
            _one_line_error(lambda: fp(sd), r"missing vae/config\.json$")
    _one_line_error(lambda: fp(sd), "could not load the UNet2DConditionModel")
    _one_line_error(lambda: lc(sd), "it is a diffusers folder")
    _one_line_error(lambda: fp(sd, device="gpu:x"), "not a torch device")

    def broken(name, edit_json=None, edit_weights=None, raw=None):
        f = tmp_path / name
        shutil.copytree(ck, f)
        if edit_json is not None:
            d = json.loads((f / CONFIG_FILE).read_text())
            edit_json(d)
            (f / CONFIG_FILE).write_text(json.dumps(d))
        if edit_weights is not None:
            _rewrite_weights(f, edit_weights)
        if raw is not None:
            (f / WEIGHTS_FILE).write_bytes(raw)
        return f

    _one_line_error(lambda: lc(broken("corrupt", raw=b"\x10\x00\x00\x00not safetensors")),
                    "corrupt or unreadable weights")
    f = broken("badjson")
    (f / CONFIG_FILE).write_text("{not json")
    _one_line_error(lambda: lc(f), "invalid JSON")
    _one_line_error(lambda: lc(broken("version", edit_json=lambda d: d.update(version=99))),
                    "format version 99")
    key = "decoder.proj.0.weight"
    _one_line_error(lambda: lc(broken("missing", edit_weights=lambda s: s.pop(key))),
                    f"missing tensor '{key}'")
    _one_line_error(lambda: lc(broken("extra", edit_weights=lambda s: s.update(
        {"foo.bar": torch.zeros(1)}))), "unexpected tensor 'foo.bar'")
    _one_line_error(lambda: lc(broken("shape", edit_weights=lambda s: s.update(
        {key: torch.zeros(1, 1, 1, 1)}))), f"tensor '{key}' has shape")
    _one_line_error(lambda: lc(broken("wide", edit_json=lambda d: d["unet"].update(
        in_channels=7))), "unet in_channels 7")
    _one_line_error(lambda: lc(broken("ef", edit_json=lambda d: d["feature_encoder"].pop(
        "act_fn"))), "invalid feature_encoder")

    _one_line_error(lambda: save_checkpoint(net, tmp_path / "x", extra={"a": object()}),
                    "JSON-serialisable")
    c = _conds()
    _one_line_error(lambda: net(c[0], c[1], c[2][:, :, :30, :30]), "c3 has shape")
    odd = [x[:, :, :31, :31] for x in c]
    _one_line_error(lambda: net(*odd), "multiples of 2")
    _one_line_error(lambda: net(c[0][:, :1], c[1], c[2]), r"c1 must be a float tensor")
