"""`flow report`: one self-contained HTML page for a config's computed run: the videos, the
metrics table, per-frame plots, a picture of each stage's artifact on a few frames, and the
stage graph with each stage's time. Everything is embedded (data URIs), so the file can be
mailed or opened offline. Plots with matplotlib (Agg)."""

from __future__ import annotations

import base64
import fnmatch
import html
import io
import json
import tempfile
from pathlib import Path

import numpy as np


def _uri(data: bytes, mime: str) -> str:
    return f"data:{mime};base64,{base64.b64encode(data).decode()}"


def _fig_uri(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return _uri(buf.getvalue(), "image/png")


def _plots(arrays: dict) -> list[tuple[str, str]]:
    """(title, png data URI) per-frame plots of whatever the run has."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = []
    if "inliers" in arrays:
        fig, ax = plt.subplots(figsize=(7, 2.6))
        ax.plot(arrays["inliers"], label="PnP inliers")
        if "flag" in arrays:
            bad = np.flatnonzero(arrays["flag"] != 0)
            ax.plot(bad, arrays["inliers"][bad], "rx", label="interpolated / held")
        ax.set_xlabel("frame")
        ax.legend(fontsize=8)
        fig.tight_layout()
        out.append(("Tracking: PnP inliers per frame", _fig_uri(fig)))
    if "shown" in arrays:
        from stages.geometry._safe import summary

        fig, ax = plt.subplots(figsize=(7, 2.6))
        ax.plot(arrays["confidence"], label="support (confidence)")
        ax.plot(arrays["shown"], label="bracelet opacity (shown)")
        for h in arrays["hidden"]:
            a, b = h["frames"]
            ax.axvspan(a - 0.5, b + 0.5, color="red", alpha=0.15, lw=0)
        ax.set_ylim(-0.05, 1.05)
        ax.set_xlabel("frame")
        ax.legend(fontsize=8)
        fig.tight_layout()
        title = "Where the bracelet is shown (red: hidden"
        text = summary(arrays["hidden"])
        out.append((title + (f"; {text}" if text else ", none") + ")", _fig_uri(fig)))
    if "pose_err" in arrays:
        fig, ax = plt.subplots(figsize=(7, 2.6))
        ax.plot(arrays["pose_err"][0], label="rotation error (deg)")
        ax.plot(arrays["pose_err"][1], label="translation error (mm)")
        ax.set_xlabel("frame")
        ax.legend(fontsize=8)
        fig.tight_layout()
        out.append(("Pose error against the demo's truth", _fig_uri(fig)))
    warp = {k: arrays[k] for k in ("warp_preview", "warp_enhanced", "warp_final") if k in arrays}
    if warp:
        fig, ax = plt.subplots(figsize=(7, 2.6))
        for k, v in warp.items():
            ax.plot(v, label=k.replace("warp_", ""))
        ax.set_xlabel("frame pair")
        ax.set_ylabel("warping error in M\n(MSE, lower is better)")
        ax.legend(fontsize=8)
        fig.tight_layout()
        out.append(("Warping error (Lai et al. 2018) in M per frame pair: mean squared "
                    "difference of sRGB 0..1 to the flow-warped next frame (lower is better)",
                    _fig_uri(fig)))
    return out


def _timeline(stages: list[tuple[str, str, float, str]]):
    """A horizontal bar chart of each stage's seconds, in graph order."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 0.28 * len(stages) + 0.8))
    names = [s[0] for s in stages][::-1]
    secs = [s[2] for s in stages][::-1]
    ax.barh(names, secs, color="#4a7fb5")
    ax.set_xlabel("seconds")
    fig.tight_layout()
    return _fig_uri(fig)


def build(plan, out_path: Path, *, frames: int = 3) -> Path:
    """Write the report of `plan` (a dag.Plan whose stages are computed) to out_path."""
    from cli import show as _viz

    rows, pictures, videos, arrays = [], [], [], {}
    metrics = None
    tmp = Path(tempfile.mkdtemp(prefix="flow-report-"))
    for name, node in plan.nodes.items():
        art = plan.store.artifact(name, node.key)
        done = art.is_done()
        info = art.done_info() if done else {}
        deps = ", ".join(node.inputs.values())
        rows.append((name, node.impl.impl, float(info.get("seconds", 0.0) or 0.0),
                     deps if deps else "-", "done" if done else "missing"))
        if not done:
            continue
        g = art.group("r")
        if name == "pose":
            arrays["inliers"] = np.asarray(g["inliers"][...])
            arrays["flag"] = np.asarray(g["flag"][...])
            if "shown" in g:
                arrays["shown"] = np.asarray(g["shown"][...])
                arrays["confidence"] = np.asarray(g["confidence"][...])
                arrays["hidden"] = list(g.attrs.get("hidden") or [])
        if name == "metrics":
            for k in ("warp_preview", "warp_enhanced", "warp_final"):
                arrays[k] = np.asarray(g[k][...])
            if "metrics.json" in info.get("files", []):
                metrics = json.loads(art.file_path("metrics.json").read_text())
        if name == "encode":
            for f in ("video.mp4", "side_by_side.mp4"):
                if f in info.get("files", []):
                    videos.append((f, _uri(art.file_path(f).read_bytes(), "video/mp4")))
            continue
        outs = [o for o, spec in node.impl.outputs.items()
                if spec.per_t and len(spec.dims) in (3, 4)]
        if not outs:
            continue
        T = g[outs[0]].shape[0]
        picks = sorted({int(round(x)) for x in np.linspace(0, T - 1, min(frames, T))})
        which = None if _viz.is_regions(node.impl) else outs[0]   # regions: M, M_surr, M_bg
        for t in picks:
            png = tmp / f"{name}_{t}.png"
            try:
                _viz.save_artifact_picture(art, node.impl, which, t, png, plan=plan)
            except (ValueError, dag.FlowError):
                break
            pictures.append((name if which is None else f"{name}.{which}", t,
                             _uri(png.read_bytes(), "image/png")))
    if "scene" in plan.nodes and "pose" in plan.nodes and "inliers" in arrays:
        sa = plan.store.artifact("scene", plan.nodes["scene"].key)
        pa = plan.store.artifact("pose", plan.nodes["pose"].key)
        da = plan.store.artifact("decode", plan.nodes["decode"].key) if "decode" in plan.nodes \
            else None
        if sa.is_done() and pa.is_done() and da is not None and da.is_done():
            from scipy.spatial.transform import Rotation

            est = np.asarray(pa.group("r")["poses"][...])
            idx = dict(da.group("r").attrs).get("indices") or list(range(len(est)))
            tru = np.asarray(sa.group("r")["bracelet_pose"].oindex[[int(i) for i in idx]])
            rot = [float(np.degrees(Rotation.from_matrix(a[:3, :3].T @ b[:3, :3]).magnitude()))
                   for a, b in zip(est, tru)]
            arrays["pose_err"] = (np.array(rot),
                                  1000 * np.linalg.norm(est[:, :3, 3] - tru[:, :3, 3], axis=1))
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(_page(plan, rows, pictures, videos, _plots(arrays), metrics,
                              _timeline([(r[0], r[1], r[2], r[3]) for r in rows])))
    return out_path


# What each number of metrics.json is (stages/evaluate/metrics.py, real.py, clip.py): key path
# pattern ('*' and '?' as in fnmatch, one pattern per key) -> (what, unit, better): better is
# "lower", "higher" or "" (neither: a count, a description, a diagnostic to read).
METRIC_INFO: list[tuple[tuple[str, ...], str, str, str]] = [
    (("frames",), "frames scored", "frames", ""),
    (("warping_error_in_M", "*"), "warping error in M (Lai et al. 2018)",
     "MSE, sRGB 0..1", "lower"),
    (("ghost_pixels", "frames_with_any"), "frames with ghost pixels", "frames", "lower"),
    (("ghost_pixels", "max"), "ghost pixels, worst frame", "px", "lower"),
    (("ghost_pixels", "total"), "ghost pixels, all frames", "px", "lower"),
    (("shadow_ring", "frames"), "frames with a skin ring", "frames", ""),
    (("shadow_ring", "median_ratio_*"), "skin ring luminance / preview (1: no shadow)",
     "ratio", ""),
    (("shadow_ring", "darkened_px_*"), "skin ring pixels darkened by >= 10 %", "px / frame",
     ""),
    (("frame_to_frame_abs_diff_in_M", "*"), "frame-to-frame |difference| in M",
     "sRGB 0..1", "lower"),
    (("final_vs_plain_render_in_M", "psnr_db"), "final vs plain render in M: PSNR", "dB",
     "higher"),
    (("final_vs_plain_render_in_M", "ssim"), "final vs plain render in M: SSIM", "0..1",
     "higher"),
    (("vs_oracle_in_M_and_M_surr", "*", "psnr_db"), "vs the oracle in M and M_surr: PSNR",
     "dB", "higher"),
    (("vs_oracle_in_M_and_M_surr", "*", "ssim"), "vs the oracle in M and M_surr: SSIM",
     "0..1", "higher"),
    (("pose", "*_rotation_deg"), "pose rotation error vs truth", "deg", "lower"),
    (("pose", "*_translation_mm"), "pose translation error vs truth", "mm", "lower"),
    (("occlusion_iou",), "occlusion mask IoU vs truth", "0..1", "higher"),
    (("clip", "*", "temporal_consistency"), "CLIP temporal consistency", "cosine", "higher"),
    (("clip", "*", "clip_score"), "CLIP score vs the reference", "cosine", "higher"),
    (("clip", "*", "per_frame_*"), "CLIP per frame", "cosine", "higher"),
    (("annotations", "recall"), "shown where the wrist is visible (recall)", "0..1",
     "higher"),
    (("annotations", "ok*"), "frames within the centre and axis tolerances", "", "higher"),
    (("annotations", "center_err*"), "bracelet centre error vs annotation", "wrist widths",
     "lower"),
    (("annotations", "along*"), "centre error along the forearm", "wrist widths", "lower"),
    (("annotations", "perp*"), "centre error across the forearm", "wrist widths", "lower"),
    (("annotations", "axis_err*"), "bracelet axis error vs annotation", "deg", "lower"),
    (("annotations", "off_arm*"), "frames shown off the arm", "frames", "lower"),
    (("annotations", "shown_not_visible"), "shown where the wrist is not visible", "frames",
     "lower"),
    (("annotations", "changes", "tilt*"), "frame-to-frame tilt change", "deg", "lower"),
    (("annotations", "changes", "scale*"), "frame-to-frame scale change", "fraction",
     "lower"),
    (("annotations", "*"), "annotations", "frames", ""),
]


def describe_metric(path: tuple[str, ...]) -> tuple[str, str, str]:
    """(what, unit, better) of a metrics.json key path; ('', '', '') if METRIC_INFO has none."""
    for pattern, what, unit, better in METRIC_INFO:
        if len(pattern) == len(path) and all(fnmatch.fnmatchcase(k, p)
                                             for k, p in zip(path, pattern)):
            return what, unit, better
    return "", "", ""


def _fmt_value(v) -> str:
    if isinstance(v, float):
        return f"{v:.5g}"
    if isinstance(v, list) and len(v) > 6:
        nums = [x for x in v if isinstance(x, (int, float))]
        mean = f", mean {np.mean(nums):.4g}" if nums and len(nums) == len(v) else ""
        return f"{len(v)} values{mean}"
    return str(v)


def _metrics_table(m: dict, prefix: tuple[str, ...] = ()) -> list[tuple[str, str, str, str,
                                                                        str]]:
    """(key, what, value, unit, better) rows of metrics.json, nested keys joined by ' / '."""
    out = []
    for k, v in m.items():
        path = prefix + (str(k),)
        if isinstance(v, dict):
            out += _metrics_table(v, path)
            continue
        what, unit, better = describe_metric(path)
        if isinstance(v, str):                   # a description or a path: no unit, no order
            unit, better = "", ""
        out.append((" / ".join(path), what, _fmt_value(v), unit,
                    f"{better} is better" if better else ""))
    return out


def _page(plan, rows, pictures, videos, plots, metrics, timeline) -> str:
    e = html.escape
    name = e(str(plan.config.values.get("name", "run")))
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>wristflow report: "
             f"{name}</title><style>body{{font-family:sans-serif;margin:24px;max-width:1200px}}"
             f"table{{border-collapse:collapse}}td,th{{border:1px solid #ccc;padding:3px 8px;"
             f"font-size:13px}}img,video{{max-width:100%}}figure{{display:inline-block;"
             f"margin:6px;width:30%;vertical-align:top}}figcaption{{font-size:12px}}</style>"
             f"</head><body><h1>wristflow report: {name}</h1>"]
    if videos:
        parts.append("<h2>Videos</h2>")
        for f, uri in videos:
            parts.append(f"<p>{e(f)}</p><video controls muted loop src='{uri}'></video>")
    if metrics:
        parts.append("<h2>Metrics</h2><table><tr><th>metric</th><th>key</th><th>value</th>"
                     "<th>unit</th><th>better</th></tr>")
        parts += [f"<tr><td>{e(what)}</td><td><code>{e(k)}</code></td><td>{e(v)}</td>"
                  f"<td>{e(unit)}</td><td>{e(better)}</td></tr>"
                  for k, what, v, unit, better in _metrics_table(metrics)]
        parts.append("</table>")
    if plots:
        parts.append("<h2>Per frame</h2>")
        parts += [f"<h3>{e(t)}</h3><img alt='{e(t)}' src='{u}'>" for t, u in plots]
    parts.append("<h2>Stages</h2><table><tr><th>stage</th><th>impl</th><th>seconds</th>"
                 "<th>inputs</th><th>state</th></tr>")
    parts += [f"<tr><td>{e(r[0])}</td><td>{e(r[1])}</td><td>{r[2]:.2f}</td><td>{e(r[3])}</td>"
              f"<td>{e(r[4])}</td></tr>" for r in rows]
    parts.append(f"</table><img alt='stage times' src='{timeline}'>")
    if pictures:
        parts.append("<h2>Artifacts</h2>")
        parts += [f"<figure><img alt='{e(w)} frame {t}' src='{u}'><figcaption>{e(w)}, frame {t}"
                  f"</figcaption></figure>" for w, t, u in pictures]
    parts.append("</body></html>")
    return "\n".join(parts)


# ------------------------------------------------------------------ the `flow report` verb
import click  # noqa: E402

import dag  # noqa: E402
from cli._app import SET_OPT, STORE_OPT, _user_errors, main  # noqa: E402


@main.command("report")
@click.argument("config", type=click.Path(dir_okay=False), required=False)
@click.option("-o", "--output", type=click.Path(dir_okay=False), default="out/report.html",
              show_default=True, help="Where the HTML page is written.")
@click.option("--frames", type=click.IntRange(1, 12), default=3, show_default=True,
              help="Frames pictured per stage.")
@SET_OPT
@STORE_OPT
@_user_errors
def report_command(config, output, frames, overrides, store):
    """Write one self-contained HTML page for a computed run: videos, metrics, per-frame
    plots, a picture of each stage's artifact and the stage graph with its times."""

    cfg = dag.load_config(config, list(overrides))
    p = dag.plan(cfg, store=store, lenient=True)
    if not any(p.store.artifact(n, node.key).is_done() for n, node in p.nodes.items()):
        raise dag.FlowError("nothing of this config is computed yet; run `flow run` first")
    click.echo(str(build(p, Path(output), frames=frames)))
