"""`flow train f_br|f_sh|f_srgb|all CONFIG`: training of the enhancement networks (paper Sec.
3.2.4) on the samples `datagen` wrote (one artifact per shard of a sweep, or one for a config).

AdamW at 3e-5, batches of 16 (gradient accumulation over micro-batches when memory is short);
the shading networks f_br and f_sh minimise L1 plus the multi-scale gradient loss (Li & Snavely,
MegaDepth: L1 of the x and y differences at K = 4 scales, each half the last), f_sRGB plain L1;
`all` trains them in the paper's order, f_br, f_sh, f_srgb. Every `every` steps (and at the end)
the checkpoint (stages/enhance/_diffusion_net.py's format, which the `diffusion` enhancers load),
the optimiser state, the loss log (loss.csv, also appended to after every step) and its plot
(loss.png) are written; a run that finds them resumes where they stopped. Interrupted (Ctrl-C,
SIGINT or SIGTERM), training writes all of them at the last finished step before it stops
(TrainInterrupted says where they are).

`--tiny` is CPU-sized: the tiny network, trained at 32 px (the samples resized) on batches of
4, so that the README's `flow train all configs/datagen.yaml --tiny --steps 200` takes about 5
minutes on two CPU cores (at 64 px on batches of 16 a step took 2.5 to 15 s: half an hour to
hours).
"""

from __future__ import annotations

import contextlib
import csv
import json
import os
import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

NETS = {"f_br": "br", "f_sh": "sh", "f_srgb": "srgb"}
ORDER = ("f_br", "f_sh", "f_srgb")
TINY_BATCH = 4       # --tiny: batch (and micro-batch) of the CPU-sized training
TINY_SIZE = 32       # --tiny: training side, px (the tiny net's attention at 64 px costs 3x)
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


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
    size: int | None = None          # train at this side, px (samples resized); None: theirs


class TrainInterrupted(Exception):
    """Training stopped by Ctrl-C / SIGINT / SIGTERM after writing its checkpoint, optimiser
    state and loss log at the last finished step (resume: run the same command again)."""

    def __init__(self, net: str, step: int, steps: int, out: Path, signum: int | None):
        self.net, self.step, self.out, self.signum = net, step, out, signum
        why = signal.Signals(signum).name if signum else "KeyboardInterrupt"
        super().__init__(f"train {net} interrupted ({why}) at step {step} of {steps}; wrote "
                         f"checkpoint {out / 'checkpoint'}, loss log {out / 'loss.csv'} "
                         f"(run the same command again to resume)")

    @property
    def exit_code(self) -> int:
        """128 + the signal's number, the shell's convention (130 for Ctrl-C)."""
        return 128 + int(self.signum or signal.SIGINT)


class _StopSignals:
    """While entered (in the main thread): SIGINT and SIGTERM raise KeyboardInterrupt, and
    `signum` records which came; inside `held()` they are only recorded and raised when it
    ends, so that a step's update or a checkpoint is never half done. Restores the previous
    handlers on exit."""

    def __init__(self):
        self.signum: int | None = None
        self._holding = self._pending = False
        self._old: dict = {}

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for s in STOP_SIGNALS:
                self._old[s] = signal.signal(s, self._on)
        return self

    def __exit__(self, *exc):
        for s, h in self._old.items():
            signal.signal(s, h)
        self._old = {}

    def _on(self, signum, frame):
        self.signum = signum
        if self._holding:
            self._pending = True
            return
        raise KeyboardInterrupt

    @contextlib.contextmanager
    def held(self, *, then_raise: bool = True):
        """Record SIGINT / SIGTERM in the block; raise KeyboardInterrupt after it if one came
        (then_raise) or forget it (the final save of an interrupted run)."""
        was, self._holding = self._holding, True
        try:
            yield
        finally:
            self._holding = was
        if self._pending and not was:
            self._pending = False
            if then_raise:
                raise KeyboardInterrupt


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


def resize_samples(conds: np.ndarray, targets: np.ndarray, size: int
                   ) -> tuple[np.ndarray, np.ndarray]:
    """(conds f16[N,3,size,size,3], targets f16[N,size,size,3]) resized (area averaging) from
    f[N,3,S,S,3] and f[N,S,S,3]; the arrays as they are when S == size."""
    import cv2

    S = int(conds.shape[-2])
    if S == size:
        return conds, targets

    def rs(a):
        flat = np.asarray(a, np.float32).reshape(-1, S, S, 3)
        out = [cv2.resize(x, (size, size), interpolation=cv2.INTER_AREA) for x in flat]
        return np.stack(out).reshape(*a.shape[:-3], size, size, 3).astype(np.float16)
    return rs(conds), rs(targets)


def _write_log(log: list[dict], path: Path) -> None:
    """loss.csv (step,loss rows), atomically (temp file + rename)."""
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["step", "loss"])
        w.writeheader()
        w.writerows(log)
    os.replace(tmp, path)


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
    "steps_per_s", "checkpoint"}. Resumes from out/ when a checkpoint and state are there.
    Ctrl-C / SIGINT / SIGTERM (in the main thread) stop it after the checkpoint, state and
    loss log of the last finished step are written: TrainInterrupted."""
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
    if o.size is not None:
        if o.size < 8 or o.size % 8:
            raise ValueError(f"train: size {o.size} must be a multiple of 8 (at least 8)")
        conds, targets = resize_samples(conds, targets, o.size)
    out.mkdir(parents=True, exist_ok=True)
    ck, state_f, log_f = out / "checkpoint", out / "state.pt", out / "loss.csv"
    size = int(conds.shape[-2])
    torch.manual_seed(o.seed)
    step, log = 0, []
    if (ck / "wristflow_net.json").is_file() and state_f.is_file():
        model, extra = load_checkpoint(ck, device=o.device)
        if extra.get("net") != net:
            raise ValueError(f"train: {ck} holds {extra.get('net')}, not {net}")
        if int(extra.get("size") or size) != size:
            raise ValueError(f"train: {ck} was trained at {extra.get('size')} px, these samples "
                             f"are {size} px (give --size {extra.get('size')} or another -o)")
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
        tmp = state_f.with_name(f".{state_f.name}.tmp")
        torch.save({"opt": opt.state_dict(), "step": step}, tmp)
        os.replace(tmp, state_f)
        _write_log(log, log_f)
        if log:
            _plot(log, out / "loss.png", net)

    def summary(**more):
        secs = time.perf_counter() - t0
        res = {"net": net, "steps": step, "first_loss": first, "last_loss": log[-1]["loss"]
               if log else None, "seconds": round(secs, 2),
               "steps_per_s": round((step - start) / secs, 3) if step > start else None,
               "checkpoint": str(ck), **more}
        (out / "summary.json").write_text(json.dumps(res, indent=2))
        return res

    def append_row():                        # the live log: one row per step, as it comes
        with open(log_f, "a", newline="") as f:
            f.write(f"{step},{log[-1]['loss']!r}\n")

    _write_log(log, log_f)
    bar = tqdm(total=o.steps, initial=min(step, o.steps), desc=f"train {net}", unit="step",
               disable=not progress)
    stop = _StopSignals()
    try:
        with stop:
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
                    with stop.held():                 # the update and its count go together
                        opt.step()
                        step += 1
                        log.append({"step": step, "loss": total})
                        append_row()
                        first = total if first is None else first
                    bar.update(1)
                    bar.set_postfix(loss=f"{total:.4f}")
                    if step % o.every == 0 or step == o.steps:
                        with stop.held():
                            save()
            except KeyboardInterrupt:
                with stop.held(then_raise=False):  # a second Ctrl-C does not cut the save
                    save()
                    summary(interrupted=signal.Signals(stop.signum).name if stop.signum
                            else "KeyboardInterrupt")
                raise TrainInterrupted(net, step, o.steps, out, stop.signum) from None
    finally:
        bar.close()
    if step == start and not (ck / "wristflow_net.json").is_file():
        save()
    return summary()


# ------------------------------------------------------------------ the `flow train` verb
import sys  # noqa: E402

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
@click.option("--tiny", is_flag=True, help=f"The tiny test network instead, CPU-sized: trained "
              f"at {TINY_SIZE} px on batches of {TINY_BATCH} unless --size / --batch say.")
@click.option("--steps", type=click.IntRange(1), default=1000, show_default=True)
@click.option("--batch", type=click.IntRange(1), default=None,
              help=f"Samples per step (default: 16; {TINY_BATCH} with --tiny).")
@click.option("--micro-batch", type=click.IntRange(1), default=None,
              help="Samples per forward pass; gradients accumulate to --batch (default: 4, "
                   "or --batch if smaller).")
@click.option("--size", type=click.IntRange(8), default=None,
              help=f"Train at SIZE px, a multiple of 8 (the samples are resized; default: "
                   f"their own size, {TINY_SIZE} with --tiny).")
@click.option("--lr", type=float, default=3e-5, show_default=True, help="AdamW learning rate.")
@click.option("--every", type=click.IntRange(1), default=100, show_default=True,
              help="Steps between checkpoints.")
@click.option("--device", default="cpu", show_default=True, help="torch device, e.g. cuda.")
@STORE_OPT
@_user_errors
def train_command(net, config, out_dir, base, tiny, steps, batch, micro_batch, size, lr, every,
                  device, store):
    """Train an enhancement network (or all three, in the paper's order f_br, f_sh, f_srgb) on
    the datagen samples of CONFIG: a datagen sweep (configs/datagen.yaml, run it first with
    `flow sweep`) or a config with a computed datagen stage. A run that finds a checkpoint in
    OUT/NET resumes from it. Ctrl-C (or SIGTERM) writes the checkpoint and loss log of the last
    finished step, says where they are and exits 130 (143)."""

    if not base and not tiny:
        raise dag.FlowError("train: give --base SD_FOLDER (a local Stable Diffusion) or --tiny")
    batch = batch or (TINY_BATCH if tiny else 16)
    o = TrainOpts(steps=steps, batch=batch, micro_batch=micro_batch or min(4, batch), lr=lr,
                  every=every, device=device, base=base, tiny=tiny,
                  size=size or (TINY_SIZE if tiny else None))
    done, n = [], net
    with _StopSignals() as stop:             # SIGTERM too, before training begins
        try:
            for n in (ORDER if net == "all" else (net,)):
                conds, targets = load_samples(Path(config), store, n)
                if size is None and o.size is not None and o.size > conds.shape[-2]:
                    o.size = None                     # --tiny never enlarges small samples
                try:
                    res = train(n, conds, targets, Path(out_dir) / n, o)
                except ValueError as e:
                    raise dag.FlowError(str(e)) from None
                click.echo(f"{n}: {res['steps']} steps, loss {res['first_loss']:.4f} -> "
                           f"{res['last_loss']:.4f}, checkpoint {res['checkpoint']}")
                done.append(n)
        except TrainInterrupted as e:
            click.echo(f"flow: {e}", err=True)
            sys.exit(e.exit_code)
        except KeyboardInterrupt:
            why = signal.Signals(stop.signum).name if stop.signum else "KeyboardInterrupt"
            fin = f"; finished before it: {', '.join(done)} in {out_dir}" if done else ""
            click.echo(f"flow: train {n} interrupted ({why}) before its first step; nothing of "
                       f"it written{fin}", err=True)
            sys.exit(128 + int(stop.signum or signal.SIGINT))
