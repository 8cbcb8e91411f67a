"""The enhancement network of "From Gallery to Wrist" (Sec. 3.2.1 "Network Architecture"): one
architecture, three instances (f_br, f_sh, f_sRGB), each mapping three condition images
c1, c2, c3 (f32[B, 3, H, W] in [-1, 1]) to one image f32[B, 3, H, W] in [-1, 1].

* **Single-step diffusion** (E2E-FT, Martin Garcia et al.): the conditions are encoded by the
  frozen Stable Diffusion VAE, E(c) = mode(q(z | c)) * scaling_factor; the UNet sees
  z_T = 0 concatenated with E(c1), E(c2), E(c3) (16 latent channels; its ``conv_in`` is widened
  Marigold style, see :func:`widen_conv_in`) at the fixed timestep 999 with a fixed "null" text
  embedding, and the clean latent is z0 = -eps (as the paper writes).
* **Enhanced decoder** (as L-CAD): a trainable encoder E_f over c1 + c2 + c3 (9 channels, full
  resolution) gives multi-scale features, each added, through a zero-initialised 1x1 conv, to
  the output of the VAE decoder's mid block and of each of its up blocks. E_f has the VAE
  encoder's architecture (conv_in, down blocks, mid block) and starts from its weights, its
  conv_in split over the three conditions, so that the whole network starts from pretrained
  Stable Diffusion parameters (paper Sec. "Optimization Target"). With the projections zero the
  decoder is exactly ``vae.decode``.

Trained: the UNet, E_f and the projections; frozen: the whole VAE (encoder, quant convs,
decoder). The base model is a LOCAL diffusers folder (``unet/`` and ``vae/``, as
``StableDiffusionPipeline.save_pretrained`` writes; ``text_encoder/`` + ``tokenizer/`` if present
give the CLIP embedding of the empty prompt), never downloaded. A trained network is saved as a
folder (``wristflow_net.json`` + ``model.safetensors``) that rebuilds without the base folder.

Every problem a user can cause raises :class:`NetError` (a ``ValueError``) with one line.
``torch`` is imported at module level (the classes are ``torch.nn.Module`` subclasses; import
this module only where the network is used); ``diffusers``, ``transformers`` and
``safetensors`` are imported inside functions.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import torch
from torch import nn

from stages.common.checks import one_line, torch_device

FORMAT = "wristflow_net"
FORMAT_VERSION = 1
CONFIG_FILE = "wristflow_net.json"
WEIGHTS_FILE = "model.safetensors"
TIMESTEP = 999
N_COND = 3
NULL_EMBED_LEN = 77                 # CLIP's context length
_NO_DIFFUSERS = "the enhancement network needs the diffusers package: pip install diffusers"


class NetError(ValueError):
    """A user-facing problem with an enhancement network, its folder or its inputs (one line)."""


def _diffusers():
    try:
        import diffusers
    except ImportError:
        raise NetError(_NO_DIFFUSERS) from None
    return diffusers


def _public(cfg) -> dict:
    """A plain JSON-able dict of a diffusers config (private ``_*`` keys dropped)."""
    return json.loads(json.dumps({k: v for k, v in dict(cfg).items() if not k.startswith("_")}))


def tiny_configs() -> tuple[dict, dict]:
    """(unet_cfg, vae_cfg): a small SD-shaped UNet2DConditionModel and AutoencoderKL that run in
    milliseconds on CPU at 32x32..64x64 (VAE down factor 2, UNet down factor 2)."""
    unet = dict(sample_size=16, in_channels=4, out_channels=4, layers_per_block=1,
                block_out_channels=(32, 64),
                down_block_types=("CrossAttnDownBlock2D", "DownBlock2D"),
                up_block_types=("UpBlock2D", "CrossAttnUpBlock2D"),
                cross_attention_dim=32, attention_head_dim=8, norm_num_groups=8)
    vae = dict(in_channels=3, out_channels=3, latent_channels=4, layers_per_block=1,
               block_out_channels=(32, 64),
               down_block_types=("DownEncoderBlock2D",) * 2,
               up_block_types=("UpDecoderBlock2D",) * 2,
               norm_num_groups=8, sample_size=32)
    return unet, vae


# --------------------------------------------------------------------------- UNet conv_in

def widen_conv_in(unet, n_cond: int = N_COND):
    """Widen ``unet.conv_in`` in place from C to C * (1 + n_cond) input channels and return the
    unet: channels 0..C-1 (the noisy latent) keep the pretrained weight, each condition's group
    gets the pretrained weight / n_cond (so the conditions' sum starts at the pretrained scale),
    the bias is copied; ``unet.config.in_channels`` is updated so save/load round-trips."""
    old = unet.conv_in
    c = old.in_channels
    if c != unet.config.in_channels:
        raise NetError(f"widen_conv_in: conv_in has {c} input channels but the unet config says "
                       f"{unet.config.in_channels}")
    if n_cond < 1:
        raise NetError(f"widen_conv_in: n_cond must be >= 1, got {n_cond}")
    new = torch.nn.Conv2d(c * (1 + n_cond), old.out_channels, old.kernel_size, old.stride,
                          old.padding, old.dilation, old.groups, old.bias is not None,
                          old.padding_mode, device=old.weight.device, dtype=old.weight.dtype)
    with torch.no_grad():
        w = old.weight
        new.weight.copy_(torch.cat([w] + [w / n_cond] * n_cond, dim=1))
        if old.bias is not None:
            new.bias.copy_(old.bias)
    new.weight.requires_grad_(old.weight.requires_grad)
    if new.bias is not None:
        new.bias.requires_grad_(old.bias.requires_grad)
    unet.conv_in = new
    unet.register_to_config(in_channels=c * (1 + n_cond))
    return unet


# --------------------------------------------------------------------------- modules

class ConditionEncoder(nn.Module):
    """E_f: the VAE encoder's conv_in, down blocks and mid block over the concatenated
    conditions. ``forward(x)`` -> [feature of each down block before its downsampler
    (scale 1, 2, 4, ...), feature after the mid block]."""

    def __init__(self, config: dict):
        super().__init__()
        _diffusers()
        from diffusers.models.autoencoders.vae import (
            Encoder,  # not loaded by `import diffusers`
        )
        bad = [t for t in config["down_block_types"] if t != "DownEncoderBlock2D"]
        if bad:
            raise NetError(f"E_f: only DownEncoderBlock2D VAE encoders are supported, got "
                           f"{bad[0]!r}")
        enc = Encoder(in_channels=config["in_channels"], out_channels=4,
                      down_block_types=tuple(config["down_block_types"]),
                      block_out_channels=tuple(config["block_out_channels"]),
                      layers_per_block=config["layers_per_block"],
                      norm_num_groups=config["norm_num_groups"], act_fn=config["act_fn"],
                      double_z=True,
                      mid_block_add_attention=config["mid_block_add_attention"])
        self.config = dict(config)
        self.conv_in, self.down_blocks, self.mid_block = enc.conv_in, enc.down_blocks, \
            enc.mid_block
        scale, self.scales, self.channels = 1, [], []
        for blk in self.down_blocks:
            self.scales.append(scale)
            self.channels.append(blk.resnets[-1].out_channels)
            if blk.downsamplers is not None:
                scale *= 2
        self.scales.append(scale)
        self.channels.append(self.mid_block.resnets[-1].out_channels)

    @staticmethod
    def config_like(vae_config, in_channels: int) -> dict:
        """The E_f config of the VAE encoder of ``vae_config`` with ``in_channels`` inputs."""
        g = dict(vae_config).get
        return {"in_channels": int(in_channels),
                "down_block_types": list(g("down_block_types")),
                "block_out_channels": list(g("block_out_channels")),
                "layers_per_block": int(g("layers_per_block", 1)),
                "norm_num_groups": int(g("norm_num_groups", 32)),
                "act_fn": g("act_fn", "silu"),
                "mid_block_add_attention": bool(g("mid_block_add_attention", True))}

    def init_from(self, vae_encoder) -> None:
        """Copy the VAE encoder's weights; conv_in's weight is tiled over the conditions and
        divided by their number (so E_f(c, c, c) starts as the VAE encoder's features)."""
        own = self.state_dict()
        src = {k: v for k, v in vae_encoder.state_dict().items() if k in own}
        w = src["conv_in.weight"]
        k = self.conv_in.in_channels // w.shape[1]
        if k * w.shape[1] != self.conv_in.in_channels:
            raise NetError(f"E_f: {self.conv_in.in_channels} input channels are not a "
                           f"multiple of the VAE's {w.shape[1]}")
        src["conv_in.weight"] = torch.cat([w / k] * k, dim=1)
        self.load_state_dict(src, strict=True)

    def forward(self, x):
        h = self.conv_in(x)
        feats = []
        for blk in self.down_blocks:
            for r in blk.resnets:
                h = r(h, temb=None)
            feats.append(h)
            if blk.downsamplers is not None:
                for d in blk.downsamplers:
                    h = d(h)
        feats.append(self.mid_block(h))
        return feats


class EnhancedDecoder(nn.Module):
    """The VAE decoder with E_f's features added (through zero-initialised 1x1 convs) to the
    outputs of its mid block and of each up block. ``forward(z, cond)`` with z the VAE latent
    (already divided by the scaling factor) and cond the concatenated conditions at full
    resolution; ``post_quant_conv`` (the VAE's, if any) is applied to z first, as
    ``AutoencoderKL.decode`` does. With the projections zero it equals
    ``vae.decode(z).sample``."""

    def __init__(self, vae_decoder, feature_encoder, post_quant_conv=None):
        super().__init__()
        self.decoder = vae_decoder
        self.post_quant_conv = post_quant_conv
        self.feature_encoder = feature_encoder
        by_scale = {s: i for i, s in enumerate(feature_encoder.scales[:-1])}
        up_scale = 1
        for up in vae_decoder.up_blocks:
            if getattr(up, "upsamplers", None) is not None:
                up_scale *= 2
        self.factor = up_scale
        outs = [(vae_decoder.mid_block.resnets[-1].out_channels, len(feature_encoder.scales)
                 - 1, up_scale)]
        for up in vae_decoder.up_blocks:
            if getattr(up, "upsamplers", None) is not None:
                up_scale //= 2
            if up_scale not in by_scale:
                raise NetError(f"enhanced decoder: E_f has no feature at 1/{up_scale} "
                               f"resolution for a decoder up block")
            outs.append((up.resnets[-1].out_channels, by_scale[up_scale], up_scale))
        if feature_encoder.scales[-1] != self.factor:
            raise NetError(f"enhanced decoder: E_f's mid feature is at 1/"
                           f"{feature_encoder.scales[-1]} resolution, the decoder's mid "
                           f"block at 1/{self.factor}")
        self.sources = [src for _, src, _ in outs]
        self.proj = nn.ModuleList()
        for ch, src, _ in outs:
            p = nn.Conv2d(feature_encoder.channels[src], ch, 1)
            nn.init.zeros_(p.weight)
            nn.init.zeros_(p.bias)
            self.proj.append(p)

    def _add(self, i, sample, feats):
        return sample + self.proj[i](feats[self.sources[i]]).to(sample.dtype)

    def forward(self, z, cond, latent_embeds=None):
        dec = self.decoder
        if cond.shape[0] != z.shape[0] or cond.shape[-2:] != (z.shape[-2] * self.factor,
                                                               z.shape[-1] * self.factor):
            raise NetError(f"enhanced decoder: conditions {tuple(cond.shape)} do not match "
                           f"the latent {tuple(z.shape)} (x{self.factor} resolution)")
        pdt = self.feature_encoder.conv_in.weight.dtype
        feats = self.feature_encoder(cond.to(pdt))
        if self.post_quant_conv is not None:
            z = self.post_quant_conv(z)
        sample = dec.conv_in(z)
        upscale_dtype = next(iter(dec.up_blocks.parameters())).dtype
        ck = (getattr(dec, "_gradient_checkpointing_func", None)
              if torch.is_grad_enabled() and getattr(dec, "gradient_checkpointing", False)
              else None)
        if ck is not None:
            sample = ck(dec.mid_block, sample, latent_embeds)
        else:
            sample = dec.mid_block(sample, latent_embeds)
        sample = self._add(0, sample.to(upscale_dtype), feats)
        for j, up in enumerate(dec.up_blocks):
            sample = ck(up, sample, latent_embeds) if ck is not None else up(sample,
                                                                              latent_embeds)
            sample = self._add(j + 1, sample, feats)
        if latent_embeds is None:
            sample = dec.conv_norm_out(sample)
        else:
            sample = dec.conv_norm_out(sample, latent_embeds)
        sample = dec.conv_act(sample)
        return dec.conv_out(sample)


class EnhanceNet(nn.Module):
    """f(c1, c2, c3) -> image: single-step SD UNet + enhanced VAE decoder (module docs).

    ``.unet`` (widened conv_in), ``.vae`` (frozen AutoencoderKL), ``.decoder``
    (:class:`EnhancedDecoder` sharing the VAE's decoder and post_quant_conv; its
    ``feature_encoder`` (E_f) and ``proj`` are trained), ``.null_embed`` the fixed text
    embedding f32[1, L, D] (a buffer, saved with the weights)."""

    def __init__(self, unet, vae, feature_encoder, null_embed, *, n_cond: int = N_COND,
                 timestep: int = TIMESTEP, null_text: str = "zeros"):
        super().__init__()
        self.unet, self.vae = unet, vae
        self.decoder = EnhancedDecoder(vae.decoder, feature_encoder, vae.post_quant_conv)
        self.register_buffer("null_embed", null_embed, persistent=True)
        self.n_cond, self.timestep, self.null_text = int(n_cond), int(timestep), null_text
        self.vae.requires_grad_(False)
        self.unet.requires_grad_(True)
        self.decoder.feature_encoder.requires_grad_(True)
        self.decoder.proj.requires_grad_(True)

    @property
    def scaling_factor(self) -> float:
        return float(self.vae.config.scaling_factor)

    @property
    def factor(self) -> int:
        """Image pixels per latent pixel (H and W must be multiples of it)."""
        return self.decoder.factor

    def trainable_parameters(self) -> list:
        """The UNet's, E_f's and the projections' parameters (the VAE stays frozen)."""
        return (list(self.unet.parameters()) + list(self.decoder.feature_encoder.parameters())
                + list(self.decoder.proj.parameters()))

    def encode_condition(self, c):
        """E(c) = mode(q(z | c)) * scaling_factor, without gradients (the VAE is frozen)."""
        with torch.no_grad():
            dt = self.vae.encoder.conv_in.weight.dtype
            return self.vae.encode(c.to(dt)).latent_dist.mode() * self.scaling_factor

    def _check(self, conds):
        shape = None
        for i, c in enumerate(conds, 1):
            if not torch.is_tensor(c) or c.ndim != 4 or c.shape[1] != 3 or 0 in c.shape:
                got = tuple(c.shape) if torch.is_tensor(c) else type(c).__name__
                raise NetError(f"enhancement network: c{i} must be a float tensor [B, 3, H, "
                               f"W], got {got}")
            if shape is None:
                shape = c.shape
            elif c.shape != shape:
                raise NetError(f"enhancement network: c{i} has shape {tuple(c.shape)}, c1 "
                               f"has {tuple(shape)}")
        f = self.factor
        if shape[-2] % f or shape[-1] % f:
            raise NetError(f"enhancement network: H and W must be multiples of {f}, got "
                           f"{shape[-2]}x{shape[-1]}")

    def latent(self, *conds):
        """z0 = -UNet(0 + E(c1) + E(c2) + E(c3), t=999, null text) (the SD latent)."""
        lat = [self.encode_condition(c) for c in conds]
        udt = self.unet.conv_in.weight.dtype
        x = torch.cat([torch.zeros_like(lat[0])] + lat, dim=1).to(udt)
        t = torch.full((x.shape[0],), self.timestep, dtype=torch.long, device=x.device)
        emb = self.null_embed.to(device=x.device, dtype=udt).expand(x.shape[0], -1, -1)
        return -self.unet(x, t, encoder_hidden_states=emb).sample

    def forward(self, c1, c2, c3, *more, clamp: bool | None = None):
        """image f[B, 3, H, W] of conditions c1, c2, c3 f[B, 3, H, W] in [-1, 1] (``more`` only
        for a net built with n_cond > 3). ``clamp`` to [-1, 1]: default in eval mode (in train
        mode the raw output keeps its gradients)."""
        conds = (c1, c2, c3) + more
        if len(conds) != self.n_cond:
            raise NetError(f"enhancement network: built for {self.n_cond} conditions, got "
                           f"{len(conds)}")
        self._check(conds)
        z0 = self.latent(*conds)
        out = self.decoder(z0 / self.scaling_factor, torch.cat(conds, dim=1))
        if clamp is None:
            clamp = not self.training
        return out.clamp(-1.0, 1.0) if clamp else out

    # ------------------------------------------------------------- constructors
    @classmethod
    def from_configs(cls, unet_cfg: dict, vae_cfg: dict, seed: int = 0, *,
                     n_cond: int = N_COND, null_embed_len: int = NULL_EMBED_LEN):
        """A randomly initialised network: after ``torch.manual_seed(seed)`` (the global RNG
        is restored afterwards) builds ``UNet2DConditionModel(**unet_cfg)`` then
        ``AutoencoderKL(**vae_cfg)``, widens the UNet (if its in_channels is the latent's),
        copies E_f from the VAE encoder; the null embedding is zeros."""
        return _build(unet_cfg, vae_cfg, seed=seed, n_cond=n_cond,
                      null_embed_len=null_embed_len)

    @classmethod
    def from_pretrained(cls, path, device="cpu", *, null_text: str = "auto"):
        """From a LOCAL diffusers Stable Diffusion folder (``unet/`` and ``vae/``; never
        downloads). ``null_text``: "auto" (the CLIP embedding of "" if the folder has
        ``text_encoder/`` and ``tokenizer/``, else zeros), "clip" or "zeros"."""
        return _from_pretrained(path, device, null_text)


# --------------------------------------------------------------------------- building

def _check_pair(unet, vae, n_cond: int, where: str) -> bool:
    """Whether the unet still needs widening; NetError if unet and vae do not fit together."""
    lc = int(vae.config.latent_channels)
    uc = unet.config
    for k in ("addition_embed_type", "class_embed_type", "encoder_hid_dim_type"):
        if uc.get(k) is not None:
            raise NetError(f"{where}: unet has {k}={uc.get(k)!r}; only plain SD 1.x/2.x text "
                           f"UNets are supported")
    if not isinstance(uc.cross_attention_dim, int):
        raise NetError(f"{where}: unet cross_attention_dim must be an int, got "
                       f"{uc.cross_attention_dim!r}")
    if uc.out_channels != lc:
        raise NetError(f"{where}: unet out_channels {uc.out_channels} != vae latent_channels {lc}")
    if uc.in_channels not in (lc, lc * (1 + n_cond)):
        raise NetError(f"{where}: unet in_channels {uc.in_channels} is neither the latent's {lc} "
                       f"nor {lc * (1 + n_cond)} (widened for {n_cond} conditions)")
    return uc.in_channels == lc


def _assemble(unet, vae, *, n_cond: int, null_embed, null_text: str, ef_config=None,
              init_ef: bool = True, where: str = "enhancement network"):
    if _check_pair(unet, vae, n_cond, where):
        widen_conv_in(unet, n_cond)
    if ef_config is None:
        ef_config = ConditionEncoder.config_like(vae.config, 3 * n_cond)
    try:
        ef = ConditionEncoder(ef_config)
    except NetError:
        raise
    except Exception as e:  # KeyError/TypeError from a hand-edited config, diffusers' errors
        raise NetError(f"{where}: invalid feature_encoder (E_f) config ({one_line(e)})") \
            from None
    if init_ef:
        ef.init_from(vae.encoder)
    if null_embed.ndim != 3 or null_embed.shape[0] != 1 or \
            null_embed.shape[2] != unet.config.cross_attention_dim:
        raise NetError(f"{where}: the null text embedding has shape {tuple(null_embed.shape)}, "
                       f"the unet expects [1, L, {unet.config.cross_attention_dim}]")
    net = EnhanceNet(unet, vae, ef, null_embed.to(torch.float32), n_cond=n_cond,
                     null_text=null_text)
    return net.eval()


def _build(unet_cfg: dict, vae_cfg: dict, *, seed: int = 0, n_cond: int = N_COND,
           null_embed_len: int = NULL_EMBED_LEN, ef_config=None, init_ef: bool = True,
           null_text: str = "zeros", where: str = "from_configs"):
    d = _diffusers()
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(seed))
        try:
            unet = d.UNet2DConditionModel.from_config(dict(unet_cfg))
            vae = d.AutoencoderKL.from_config(dict(vae_cfg))
        except Exception as e:  # diffusers raises many types for bad configs
            raise NetError(f"{where}: invalid unet/vae config ({one_line(e)})") from None
        null = torch.zeros(1, int(null_embed_len), int(unet.config.cross_attention_dim))
        return _assemble(unet, vae, n_cond=n_cond, null_embed=null, null_text=null_text,
                         ef_config=ef_config, init_ef=init_ef, where=where)


def _check_folder(p: Path, what: str) -> None:
    if not p.exists():
        raise NetError(f"{what} not found: {p}")
    if not p.is_dir():
        raise NetError(f"{p}: expected a {what}, got a file")


def _clip_null_embed(p: Path, dim: int):
    try:
        from transformers import CLIPTextModel, CLIPTokenizer
    except ImportError:
        raise NetError(f"{p}: the CLIP text encoder needs the transformers package; use "
                       f"null_text='zeros'") from None
    try:
        tok = CLIPTokenizer.from_pretrained(str(p), subfolder="tokenizer", local_files_only=True)
        te = CLIPTextModel.from_pretrained(str(p), subfolder="text_encoder",
                                           local_files_only=True).float().eval()
    except Exception as e:
        raise NetError(f"{p}: could not load text_encoder/ + tokenizer/ ({one_line(e)})") \
            from None
    n = int(min(tok.model_max_length, te.config.max_position_embeddings))
    ids = tok("", padding="max_length", max_length=n, truncation=True,
              return_tensors="pt").input_ids
    with torch.no_grad():
        emb = te(ids)[0].float()
    if emb.shape[-1] != dim:
        raise NetError(f"{p}: the text encoder gives {emb.shape[-1]}-d embeddings, the unet's "
                       f"cross_attention_dim is {dim}")
    return emb


def _from_pretrained(path, device, null_text: str):
    p = Path(path)
    _check_folder(p, "Stable Diffusion folder")
    if null_text not in ("auto", "clip", "zeros"):
        raise NetError(f"null_text must be 'auto', 'clip' or 'zeros', got {null_text!r}")
    dev = torch_device(device, "enhancement network", NetError)
    missing = [s for s in ("unet/config.json", "vae/config.json") if not (p / s).is_file()]
    if missing:
        hint = (" (it is a wristflow checkpoint: use load_checkpoint)"
                if (p / CONFIG_FILE).is_file() else "")
        raise NetError(f"{p}: not a diffusers Stable Diffusion folder, missing "
                       f"{' and '.join(missing)}{hint}")
    d = _diffusers()
    models = {}
    for sub, cls in (("unet", d.UNet2DConditionModel), ("vae", d.AutoencoderKL)):
        try:
            models[sub] = cls.from_pretrained(str(p), subfolder=sub, local_files_only=True,
                                              torch_dtype=torch.float32)
        except Exception as e:  # diffusers/safetensors raise many types; report one line
            raise NetError(f"{p / sub}: could not load the {cls.__name__} ({one_line(e)})") \
                from None
    dim = int(models["unet"].config.cross_attention_dim) \
        if isinstance(models["unet"].config.cross_attention_dim, int) else 0
    have = [s for s in ("text_encoder", "tokenizer") if (p / s).is_dir()]
    if null_text == "clip" and len(have) < 2:
        raise NetError(f"{p}: null_text='clip' needs text_encoder/ and tokenizer/")
    if null_text != "zeros" and len(have) == 2:
        null, src = _clip_null_embed(p, dim), "clip"
    else:
        null, src = torch.zeros(1, NULL_EMBED_LEN, dim), "zeros"
    net = _assemble(models["unet"], models["vae"], n_cond=N_COND, null_embed=null,
                    null_text=src, where=str(p))
    return net.to(dev)


# --------------------------------------------------------------------------- checkpoints

def _dedup_state(sd: dict) -> dict:
    """The state dict without aliases (the VAE's decoder is also the enhanced decoder's)."""
    seen, out = set(), {}
    for k, v in sd.items():
        key = (v.untyped_storage().data_ptr(), v.storage_offset(), tuple(v.shape),
               tuple(v.stride()))
        if v.numel() and key in seen:
            continue
        seen.add(key)
        out[k] = v.detach().cpu().contiguous()
    return out


def save_checkpoint(net, folder, extra: dict | None = None) -> Path:
    """Write ``folder/wristflow_net.json`` (unet/vae/E_f configs, format version, null text
    embedding length and source, ``extra``) and ``folder/model.safetensors`` (all weights and
    the null embedding). Returns the folder."""
    from safetensors.torch import save_file

    p = Path(folder)
    if p.exists() and not p.is_dir():
        raise NetError(f"{p}: expected a checkpoint folder, got a file")
    try:
        extra_j = json.loads(json.dumps({} if extra is None else dict(extra)))
    except (TypeError, ValueError) as e:
        raise NetError(f"save_checkpoint: extra must be a JSON-serialisable dict "
                       f"({one_line(e)})") from None
    cfg = {"format": FORMAT, "version": FORMAT_VERSION, "n_cond": net.n_cond,
           "timestep": net.timestep,
           "null_text": {"source": net.null_text, "length": int(net.null_embed.shape[1])},
           "unet": _public(net.unet.config), "vae": _public(net.vae.config),
           "feature_encoder": dict(net.decoder.feature_encoder.config), "extra": extra_j}
    p.mkdir(parents=True, exist_ok=True)
    tmp = p / (WEIGHTS_FILE + ".tmp")
    save_file(_dedup_state(net.state_dict()), str(tmp), metadata={"format": "pt"})
    os.replace(tmp, p / WEIGHTS_FILE)
    tmp = p / (CONFIG_FILE + ".tmp")
    tmp.write_text(json.dumps(cfg, indent=1) + "\n", encoding="utf-8")
    os.replace(tmp, p / CONFIG_FILE)
    return p


def _read_config(f: Path) -> dict:
    try:
        d = json.loads(f.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise NetError(f"{f}: invalid JSON ({one_line(e)})") from None
    if not isinstance(d, dict) or d.get("format") != FORMAT:
        raise NetError(f"{f}: not a wristflow network config (expected \"format\": {FORMAT!r})")
    if d.get("version") != FORMAT_VERSION:
        raise NetError(f"{f}: format version {d.get('version')!r}, this code reads "
                       f"{FORMAT_VERSION}")
    for k in ("unet", "vae", "feature_encoder"):
        if not isinstance(d.get(k), dict):
            raise NetError(f"{f}: missing the {k!r} config object")
    nt = d.get("null_text")
    if not isinstance(nt, dict) or not isinstance(nt.get("length"), int) or nt["length"] < 1:
        raise NetError(f"{f}: missing \"null_text\": {{\"length\": int, \"source\": str}}")
    if not isinstance(d.get("n_cond", N_COND), int) or not isinstance(d.get("timestep", 0), int):
        raise NetError(f"{f}: n_cond and timestep must be ints")
    return d


def load_checkpoint(folder, device="cpu") -> tuple[Any, dict]:
    """(net, extra) from a folder written by :func:`save_checkpoint`; rebuilt from the JSON alone
    (no base model folder) and the weights loaded strictly. The net is in eval mode."""
    p = Path(folder)
    _check_folder(p, "network checkpoint folder")
    dev = torch_device(device, "enhancement network", NetError)
    missing = [s for s in (CONFIG_FILE, WEIGHTS_FILE) if not (p / s).is_file()]
    if missing:
        hint = (" (it is a diffusers folder: use EnhanceNet.from_pretrained)"
                if (p / "unet" / "config.json").is_file() else "")
        raise NetError(f"{p}: not a wristflow network checkpoint, missing "
                       f"{' and '.join(missing)}{hint}")
    cfg = _read_config(p / CONFIG_FILE)
    nt = cfg["null_text"]
    net = _build(cfg["unet"], cfg["vae"], n_cond=cfg.get("n_cond", N_COND),
                 null_embed_len=nt["length"], ef_config=cfg["feature_encoder"], init_ef=False,
                 null_text=str(nt.get("source", "zeros")), where=str(p / CONFIG_FILE))
    net.timestep = int(cfg.get("timestep", TIMESTEP))
    _load_weights(net, p / WEIGHTS_FILE)
    return net.to(dev).eval(), cfg.get("extra") or {}


def _load_weights(net, f: Path) -> None:
    from safetensors.torch import load_file

    try:
        sd = load_file(str(f))
    except Exception as e:  # SafetensorError, OSError, ...
        raise NetError(f"{f}: corrupt or unreadable weights ({one_line(e)})") from None
    own = net.state_dict()
    unexpected = [k for k in sd if k not in own]
    if unexpected:
        raise NetError(f"{f}: unexpected tensor {unexpected[0]!r} ({len(unexpected)} in all); "
                       f"weights do not match {CONFIG_FILE}")
    groups: dict[tuple, list[str]] = {}
    for k, v in own.items():
        key = ((v.untyped_storage().data_ptr(), v.storage_offset(), tuple(v.shape))
               if v.numel() else k)
        groups.setdefault(key, []).append(k)
    missing = [ks[0] for ks in groups.values() if not any(k in sd for k in ks)]
    if missing:
        raise NetError(f"{f}: missing tensor {missing[0]!r} ({len(missing)} in all); weights do "
                       f"not match {CONFIG_FILE}")
    for k, v in sd.items():
        if tuple(v.shape) != tuple(own[k].shape):
            raise NetError(f"{f}: tensor {k!r} has shape {tuple(v.shape)}, {CONFIG_FILE} gives "
                           f"{tuple(own[k].shape)}")
    net.load_state_dict(sd, strict=False)
