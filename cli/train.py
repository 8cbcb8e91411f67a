"""`flow train f_br|f_sh|f_srgb|all CONFIG`: training of the enhancement networks (paper Sec.
3.2.4) on the samples `datagen` wrote (one artifact per shard of a sweep, or one for a config).

AdamW at 3e-5, batches of 16 (gradient accumulation over micro-batches when memory is short);
the shading networks f_br and f_sh minimise L1 plus the multi-scale gradient loss (Li & Snavely,
MegaDepth: L1 of the x and y differences at K = 4 scales, each half the last), f_sRGB plain L1;
`all` trains them in the paper's order, f_br, f_sh, f_srgb. Every `every` steps (and at the end)
the checkpoint (stages/enhance/_diffusion_net.py's format, which the `diffusion` enhancers load), the
optimiser state, the loss log (loss.csv) and its plot (loss.png) are written; a run that finds
them resumes where they stopped.
"""

from __future__ import annotations

import csv
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

NETS = {"f_br": "br", "f_sh": "sh", "f_srgb": "srgb"}
ORDER = ("f_br", "f_sh", "f_srgb")


@dataclass
class TrainOpts:
    steps: int = 1000
    batch: int = 16
    micro_batch: int = 4
    lr: float = 3e-5
    every: int = 100
    device: str = "cpu"
    base: str | None = None          # a local Stable Diffusion folder (diffusers layout)
    tiny: bool = False               # or the tiny test configuration
    lambda_l1: float = 1.0
    lambda_grad: float = 0.5
    scales: int = 4
    seed: int = 0


def load_samples(config: Path, store: str | None, net: str) -> tuple[np.ndarray, np.ndarray]:
    """(conditions f16[N,3,S,S,3], targets f16[N,S,S,3]) for a network from every shard of a
    datagen sweep (or the one datagen artifact of a config); all must be computed."""
    import dag
    from executor import config_points

    sweep, points = config_points(config)
    configs = [(name, dag.load_config(values=v)) for name, v in points]
    conds, targets, missing = [], [], []
    k = NETS[net]
    for name, cfg in configs:
        p = dag.plan(cfg, until="datagen", store=store)
        art = p.store.artifact("datagen", p.nodes["datagen"].key)
        if not art.is_done():
            missing.append(name)
            continue
        g = art.group()
        conds.append(np.asarray(g[f"{k}_cond"][...]))
        targets.append(np.asarray(g[f"{k}_target"][...]))
    if missing:
        how = f"flow sweep {config}" if sweep else f"flow run {config} --until datagen"
        raise dag.FlowError(f"train: {len(missing)} of {len(configs)} datagen shard(s) are not "
                            f"computed (e.g. {missing[0]}); run `{how}` first")
    return np.concatenate(conds), np.concatenate(targets)


def gradient_loss(pred, target, scales: int = 4):
    """Multi-scale gradient loss: sum over K scales of the L1 of the x and y differences."""
    import torch.nn.functional as F

    total = 0.0
    p, t = pred, target
    for k in range(scales):
        if k:
            p, t = F.avg_pool2d(p, 2), F.avg_pool2d(t, 2)
            if min(p.shape[-2:]) < 2:
                break
        dx = (p[..., :, 1:] - p[..., :, :-1]) - (t[..., :, 1:] - t[..., :, :-1])
        dy = (p[..., 1:, :] - p[..., :-1, :]) - (t[..., 1:, :] - t[..., :-1, :])
        total = total + dx.abs().mean() + dy.abs().mean()
    return total


def loss_fn(net: str, pred, target, o: TrainOpts):
    l1 = (pred - target).abs().mean()
    if net == "f_srgb":
        return l1
    return o.lambda_l1 * l1 + o.lambda_grad * gradient_loss(pred, target, o.scales)


def _to_tensor(a, device):
    """f16[..., S, S, 3] 0..1 -> f32[..., 3, S, S] -1..1."""
    import torch

    x = torch.from_numpy(np.asarray(a, np.float32)).clamp(0, 1) * 2 - 1
    return x.movedim(-1, -3).contiguous().to(device)


def _plot(log: list[dict], path: Path, net: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.2), dpi=100)
    ax.plot([r["step"] for r in log], [r["loss"] for r in log], lw=1)
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_title(f"{net} training loss")
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def train(net: str, conds: np.ndarray, targets: np.ndarray, out: Path, o: TrainOpts,
          *, progress: bool = True) -> dict:
    """Train one network; returns {"steps", "first_loss", "last_loss", "seconds",
    "steps_per_s", "checkpoint"}. Resumes from out/ when a checkpoint and state are there."""
    import torch
    from tqdm import tqdm

    from stages.enhance._diffusion_net import (
        EnhanceNet,
        load_checkpoint,
        save_checkpoint,
        tiny_configs,
    )

    if net not in NETS:
        raise ValueError(f"train: unknown network {net!r}; one of {', '.join(NETS)}")
    if o.batch % o.micro_batch:
        raise ValueError(f"train: batch {o.batch} is not a multiple of micro_batch "
                         f"{o.micro_batch}")
    out.mkdir(parents=True, exist_ok=True)
    ck, state_f, log_f = out / "checkpoint", out / "state.pt", out / "loss.csv"
    size = int(conds.shape[-2])
    torch.manual_seed(o.seed)
    step, log = 0, []
    if (ck / "wristflow_net.json").is_file() and state_f.is_file():
        model, extra = load_checkpoint(ck, device=o.device)
        if extra.get("net") != net:
            raise ValueError(f"train: {ck} holds {extra.get('net')}, not {net}")
        state = torch.load(state_f, map_location=o.device, weights_only=False)
        step = int(state["step"])
        if log_f.is_file():
            with open(log_f) as f:
                log = [{"step": int(r["step"]), "loss": float(r["loss"])}
                       for r in csv.DictReader(f) if int(r["step"]) <= step]
    elif o.tiny:
        ucfg, vcfg = tiny_configs()
        model, state = EnhanceNet.from_configs(ucfg, vcfg, seed=o.seed).to(o.device), None
    elif o.base:
        model, state = EnhanceNet.from_pretrained(o.base, device=o.device), None
    else:
        raise ValueError("train: give a local Stable Diffusion folder (--base) or --tiny")
    model.train()
    opt = torch.optim.AdamW(model.trainable_parameters(), lr=o.lr)
    if state is not None:
        opt.load_state_dict(state["opt"])
        for g in opt.param_groups:
            g["lr"] = o.lr
    rng = np.random.default_rng([o.seed, step])
    n = len(conds)
    accum = o.batch // o.micro_batch
    t0 = time.perf_counter()
    start = step
    first = log[0]["loss"] if log else None

    def save():
        save_checkpoint(model, ck, {"net": net, "size": size, "step": step,
                                    "lr": o.lr, "batch": o.batch})
        torch.save({"opt": opt.state_dict(), "step": step}, state_f)
        with open(log_f, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=["step", "loss"])
            w.writeheader()
            w.writerows(log)
        if log:
            _plot(log, out / "loss.png", net)

    bar = tqdm(total=o.steps, initial=min(step, o.steps), desc=f"train {net}", unit="step",
               disable=not progress)
    try:
        while step < o.steps:
            opt.zero_grad(set_to_none=True)
            total = 0.0
            for _ in range(accum):
                idx = rng.integers(n, size=o.micro_batch)
                c = _to_tensor(conds[idx], o.device)              # [B,3,3,S,S]
                y = _to_tensor(targets[idx], o.device)
                pred = model(c[:, 0], c[:, 1], c[:, 2])
                loss = loss_fn(net, pred, y, o) / accum
                loss.backward()
                total += float(loss.detach())
            opt.step()
            step += 1
            log.append({"step": step, "loss": total})
            first = total if first is None else first
            bar.update(1)
            bar.set_postfix(loss=f"{total:.4f}")
            if step % o.every == 0 or step == o.steps:
                save()
    finally:
        bar.close()
    if step == start and not (ck / "wristflow_net.json").is_file():
        save()
    secs = time.perf_counter() - t0
    res = {"net": net, "steps": step, "first_loss": first, "last_loss": log[-1]["loss"]
           if log else None, "seconds": round(secs, 2),
           "steps_per_s": round((step - start) / secs, 3) if step > start else None,
           "checkpoint": str(ck)}
    (out / "summary.json").write_text(json.dumps(res, indent=2))
    return res


# ------------------------------------------------------------------ the `flow train` verb
import click  # noqa: E402

import dag  # noqa: E402
from cli._app import STORE_OPT, _user_errors, main  # noqa: E402


@main.command("train")
@click.argument("net", type=click.Choice(["f_br", "f_sh", "f_srgb", "all"]))
@click.argument("config", type=click.Path(exists=True, dir_okay=False))
@click.option("-o", "--out", "out_dir", type=click.Path(file_okay=False), default="out/train",
              show_default=True, help="Folder of one subfolder per network (checkpoint, "
                                      "state.pt, loss.csv, loss.png).")
@click.option("--base", type=click.Path(exists=True, file_okay=False), default=None,
              help="Local Stable Diffusion folder (diffusers layout: unet/, vae/) to start from.")
@click.option("--tiny", is_flag=True, help="The tiny test network instead (CPU-sized).")
@click.option("--steps", type=click.IntRange(1), default=1000, show_default=True)
@click.option("--batch", type=click.IntRange(1), default=16, show_default=True)
@click.option("--micro-batch", type=click.IntRange(1), default=4, show_default=True,
              help="Samples per forward pass; gradients accumulate to --batch.")
@click.option("--lr", type=float, default=3e-5, show_default=True, help="AdamW learning rate.")
@click.option("--every", type=click.IntRange(1), default=100, show_default=True,
              help="Steps between checkpoints.")
@click.option("--device", default="cpu", show_default=True, help="torch device, e.g. cuda.")
@STORE_OPT
@_user_errors
def train_command(net, config, out_dir, base, tiny, steps, batch, micro_batch, lr, every, device, store):
    """Train an enhancement network (or all three, in the paper's order f_br, f_sh, f_srgb) on
    the datagen samples of CONFIG: a datagen sweep (configs/datagen.yaml, run it first with
    `flow sweep`) or a config with a computed datagen stage. A run that finds a checkpoint in
    OUT/NET resumes from it."""

    if not base and not tiny:
        raise dag.FlowError("train: give --base SD_FOLDER (a local Stable Diffusion) or --tiny")
    o = TrainOpts(steps=steps, batch=batch, micro_batch=micro_batch, lr=lr, every=every,
                         device=device, base=base, tiny=tiny)
    for n in (ORDER if net == "all" else (net,)):
        conds, targets = load_samples(Path(config), store, n)
        try:
            res = train(n, conds, targets, Path(out_dir) / n, o)
        except ValueError as e:
            raise dag.FlowError(str(e)) from None
        click.echo(f"{n}: {res['steps']} steps, loss {res['first_loss']:.4f} -> "
                   f"{res['last_loss']:.4f}, checkpoint {res['checkpoint']}")
