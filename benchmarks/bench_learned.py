"""The learned enhancers: training steps per second and inference ms per frame, for the tiny
configuration on this machine, and (with --sd) one network at Stable Diffusion 1.5 size with
random weights (the same architecture and cost as the real one; no weights are downloaded).

    python benchmarks/bench_learned.py [--size 64] [--steps 20] [--sd] [--sd-size 512]
        [--device cpu|cuda]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def sd15_configs():
    """UNet and VAE configs of Stable Diffusion 1.5 (the public model card's architecture)."""
    unet = dict(sample_size=64, in_channels=4, out_channels=4, layers_per_block=2,
                block_out_channels=(320, 640, 1280, 1280),
                down_block_types=("CrossAttnDownBlock2D",) * 3 + ("DownBlock2D",),
                up_block_types=("UpBlock2D",) + ("CrossAttnUpBlock2D",) * 3,
                cross_attention_dim=768, attention_head_dim=8)
    vae = dict(in_channels=3, out_channels=3, latent_channels=4, layers_per_block=2,
               block_out_channels=(128, 256, 512, 512),
               down_block_types=("DownEncoderBlock2D",) * 4,
               up_block_types=("UpDecoderBlock2D",) * 4, sample_size=512)
    return unet, vae


def bench(unet_cfg, vae_cfg, size, steps, device, batch):
    import numpy as np
    import torch

    from stages.enhance._diffusion_net import EnhanceNet
    from cli.train import TrainOpts, loss_fn

    net = EnhanceNet.from_configs(unet_cfg, vae_cfg, seed=0).to(device)
    c = [torch.rand(1, 3, size, size, device=device) * 2 - 1 for _ in range(3)]
    net.eval()
    with torch.inference_mode():
        net(*c)                                       # warm-up
        t0 = time.perf_counter()
        n_inf = max(2, steps // 4)
        for _ in range(n_inf):
            net(*c)
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        inf_ms = (time.perf_counter() - t0) / n_inf * 1000
    if steps == 0:                                     # inference only
        return inf_ms, float("nan"), sum(p.numel() for p in net.trainable_parameters())
    net.train()
    opt = torch.optim.AdamW(net.trainable_parameters(), lr=3e-5)
    cb = [torch.rand(batch, 3, size, size, device=device) * 2 - 1 for _ in range(3)]
    y = torch.rand(batch, 3, size, size, device=device) * 2 - 1
    o = TrainOpts()
    times = []
    for i in range(steps + 1):
        t0 = time.perf_counter()
        opt.zero_grad()
        loss_fn("f_sh", net(*cb), y, o).backward()
        opt.step()
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        if i:                                          # the first step allocates
            times.append(time.perf_counter() - t0)
    n_par = sum(p.numel() for p in net.trainable_parameters())
    return inf_ms, 1.0 / float(np.median(times)), n_par


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--batch", type=int, default=4, help="micro-batch of a training step")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--sd", action="store_true", help="also Stable Diffusion 1.5 size")
    ap.add_argument("--sd-size", type=int, default=512)
    ap.add_argument("--sd-steps", type=int, default=3, help="training steps at SD size (0: "
                                                            "inference only)")
    a = ap.parse_args()
    import torch

    from stages.enhance._diffusion_net import tiny_configs

    rows = [("tiny", a.size, *bench(*tiny_configs(), a.size, a.steps, a.device, a.batch))]
    if a.sd:
        rows.append(("SD1.5", a.sd_size, *bench(*sd15_configs(), a.sd_size, a.sd_steps,
                                                a.device, 1)))
    print(f"device {a.device}, torch threads {torch.get_num_threads()}")
    print(f"{'config':>7} {'px':>5} {'trainable':>11} {'infer ms/frame':>15} "
          f"{'train steps/s':>14} {'micro-batch':>12}")
    for (name, px, inf, sps, n), mb in zip(rows, [a.batch, 1]):
        print(f"{name:>7} {px:>5} {n:>11,} {inf:>15.1f} {sps:>14.3f} {mb:>12}")


if __name__ == "__main__":
    main()
