"""Pictures of artifacts for `flow show` (and later the report): frames as images, depth and
scalar maps colour-mapped, masks grey, normals as RGB, poses and Gaussians as plots."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from stages.common.colour import linear_to_srgb


def colorize(frame: np.ndarray, units: str = "", lo: float | None = None,
             hi: float | None = None) -> np.ndarray:
    """u8[H,W,3] picture of one frame of a map: u8[H,W,3] as is, masks grey, normals as RGB,
    linear colour or shading tone-mapped to sRGB, other scalars through the turbo colour map."""
    import cv2

    a = np.asarray(frame)
    u = units.lower()
    if a.ndim == 3 and a.shape[2] == 3:
        if a.dtype == np.uint8:
            return a
        a = a.astype(np.float32)
        if "unit" in u or "normal" in u:
            return (np.clip(a * 0.5 + 0.5, 0, 1) * 255).astype(np.uint8)
        return (linear_to_srgb(a) * 255 + 0.5).astype(np.uint8)
    if a.ndim != 2:
        raise ValueError(f"cannot draw an array of shape {a.shape} as an image")
    a = a.astype(np.float32)
    if "mask" in u or (a.dtype == np.uint8 and a.max() <= 1):
        g = (np.clip(a, 0, 1) * 255).astype(np.uint8)
        return np.repeat(g[..., None], 3, axis=2)
    if "linear" in u:
        g = (linear_to_srgb(a) * 255 + 0.5).astype(np.uint8)
        return np.repeat(g[..., None], 3, axis=2)
    finite = np.isfinite(a)
    if lo is None or hi is None:
        vals = a[finite]
        lo, hi = (np.percentile(vals, [1, 99]) if vals.size else (0.0, 1.0))
    norm = np.clip((a - lo) / max(hi - lo, 1e-12), 0, 1)
    norm[~finite] = 0
    bgr = cv2.applyColorMap((norm * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    return bgr[..., ::-1].copy()


def _plot_series(arr: np.ndarray, name: str, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.5), dpi=110)
    if arr.ndim == 3 and arr.shape[1:] == (4, 4):  # poses: translation over time
        for i, lab in enumerate("xyz"):
            ax.plot(arr[:, i, 3], label=f"t{lab} (m)")
        ax.set_xlabel("frame")
        ax.set_title(f"{name}: translation")
    elif arr.ndim == 3 and arr.shape[2] == 2:  # point tracks: image-plane trajectories
        fig.set_size_inches(6, 5)
        cols = plt.cm.hsv(np.linspace(0, 1, arr.shape[1], endpoint=False))
        for i in range(arr.shape[1]):
            ax.plot(arr[:, i, 0], arr[:, i, 1], lw=0.8, color=cols[i])
            ok = np.isfinite(arr[:, i, 0])
            if ok.any():
                ax.plot(*arr[np.argmax(ok), i], "o", ms=2.5, color=cols[i])
        ax.invert_yaxis()
        ax.set_aspect("equal")
        ax.set_xlabel("x (px)")
        ax.set_ylabel("y (px)")
        ax.set_title(f"{name}: {arr.shape[1]} tracks (dot = first seen)")
    elif arr.ndim == 2 and arr.shape[0] > arr.shape[1]:
        for i in range(arr.shape[1]):
            ax.plot(arr[:, i], label=f"[{i}]")
        ax.set_xlabel("index")
        ax.set_title(name)
    else:
        m = arr.reshape(arr.shape[0], -1) if arr.ndim > 1 else arr[None]
        ax.imshow(m, cmap="viridis", aspect="auto")
        for (i, j), v in np.ndenumerate(m) if m.size <= 64 else []:
            ax.text(j, i, f"{v:.4g}", ha="center", va="center", color="w", fontsize=8)
        ax.set_title(name)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def _plot_gaussians(group, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    means = np.asarray(group["means"])
    sh = np.asarray(group["sh"][:, 0, :])
    rgb = np.clip(0.5 + 0.28209479177387814 * sh, 0, 1)
    fig, axes = plt.subplots(1, 2, figsize=(8, 4), dpi=110)
    for ax, (i, j, title) in zip(axes, [(0, 1, "top (x, y)"), (0, 2, "side (x, z)")]):
        ax.scatter(means[:, i] * 1000, means[:, j] * 1000, c=rgb, s=1, linewidths=0)
        ax.set_aspect("equal")
        ax.set_title(title)
        ax.set_xlabel("mm")
        ax.set_facecolor("#202020")
    fig.suptitle(f"{len(means)} Gaussians")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def save_artifact_picture(art, impl, output: str | None, frame: int | None, path: Path) -> Path:
    """Write a PNG (one frame) or an MP4 (all frames) of one output of a done artifact."""
    from stages.io._video_out import encode_mp4, write_png

    g = art.group("r")
    names = list(impl.outputs)
    if output is None:
        if not names and impl.files:
            raise ValueError(f"{art.stage} has only files: {', '.join(impl.files)} in {art.dir / 'files'}")
        output = names[0]
    if output not in names:
        raise ValueError(f"{art.stage} has no output {output!r}; outputs: {', '.join(names)}")
    if output == "means" and "sh" in names:
        return _plot_gaussians(g, path.with_suffix(".png"))
    arr = g[output]
    spec = impl.outputs[output]
    image_like = spec.per_t and len(spec.dims) in (3, 4) and arr.ndim >= 3 and arr.shape[1] > 8 \
        and arr.shape[2] > 8
    if not image_like:
        return _plot_series(np.asarray(arr[...]), f"{art.stage}.{output}", path.with_suffix(".png"))
    T = arr.shape[0]
    lo = hi = None
    if arr.dtype != np.uint8 and arr.ndim == 3:
        sample = np.asarray(arr[:: max(1, T // 8)], dtype=np.float32)
        lo, hi = np.percentile(sample[np.isfinite(sample)], [1, 99])
    if path.suffix.lower() == ".mp4":
        encode_mp4((colorize(arr[t], spec.units, lo, hi) for t in range(T)), path,
                   fps=float(g.attrs.get("fps", 30.0)))
        return path
    t = T // 2 if frame is None else frame
    if not 0 <= t < T:
        raise ValueError(f"--frame {t} is out of range: {art.stage}.{output} has {T} frames")
    write_png(colorize(arr[t], spec.units, lo, hi), path)
    return path


# ------------------------------------------------------------------ the `flow show` verb
import click  # noqa: E402

import dag  # noqa: E402
from cli._app import SET_OPT, STORE_OPT, _user_errors, main  # noqa: E402


@main.command("show")
@click.argument("config", type=click.Path(dir_okay=False))
@click.argument("what", metavar="STAGE[.OUTPUT]")
@click.option("--frame", "-t", type=int, default=None, help="Frame index (default: middle frame).")
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False),
              help="FILE.png for one frame, FILE.mp4 for all frames.")
@SET_OPT
@STORE_OPT
@_user_errors
def show_command(config, what, frame, output, overrides, store):
    """Save a picture of an artifact: frames as images, depth/masks/normals colour-mapped."""

    cfg = dag.load_config(config, list(overrides))
    stage_name, _, out_name = what.partition(".")
    p = dag.plan(cfg, until=stage_name if stage_name in cfg.stages else None, store=store)
    if stage_name not in p.nodes:
        raise dag.FlowError(f"unknown stage {stage_name!r}; stages: {', '.join(p.nodes)}")
    node = p.nodes[stage_name]
    art = p.store.artifact(stage_name, node.key)
    if not art.is_done():
        raise dag.FlowError(f"{stage_name} is not computed for this config; run "
                            f"`flow run {config} --until {stage_name}` first")
    path = save_artifact_picture(art, node.impl, out_name or None, frame, Path(output))
    click.echo(str(path))
