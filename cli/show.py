"""Pictures of artifacts for `flow show` and the report, drawn with OpenCV so that each explains
itself: frames as they are; a scalar map with units (depth in m, shading) colour-mapped with a
colour bar that names its units and range; masks as a translucent colour over the video frame
(the artifact's own frames, else camera's, else decode's, at the same index); the regions
stage's M / M_surr / M_bg in three colours with a legend; point tracks over the frame; normals
as (n + 1) / 2 RGB. Series (poses, per-frame numbers) and Gaussians are matplotlib plots.

A picture is u8[H', W', 3] sRGB: the frame's H x W pixels at the top left, a side panel
(colour bar or legend) to their right where there is one.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np

import dag
from stages.common.colour import linear_to_srgb

ONE_FRAME = (".png", ".jpg", ".jpeg")                # one frame (--frame)
ALL_FRAMES = (".mp4",)                               # every frame, as a video
PANEL_W = 128          # px, width of the side panel (colour bar or legend); even, for H.264
PANEL_MIN_H = 168      # px, the least height the panel's text and bar need
PANEL_BG = (28, 28, 28)
PANEL_FG = (235, 235, 235)
NO_FRAME_GREY = 64     # the backdrop of an overlay when no frames are computed
FONT_SCALE = 0.38      # cv2.FONT_HERSHEY_SIMPLEX: ~8 px per character, 12 px per line
LINE_H = 13
MASK_RGB = (255, 0, 200)                             # one mask: magenta, 55 % at weight 1
MASK_OPACITY = 0.55
REGION_STYLE = (("background", "M_bg", (60, 120, 255), 0.35),    # paper Sec. 3.2.1, blue
                ("surround", "M_surr", (40, 220, 80), 0.5),     # green
                ("bracelet", "M", (255, 0, 200), 0.6))          # magenta
UNIT_SYMBOLS = {"m", "mm", "cm", "px", "deg", "rad", "s", "ms", "dB", "%", "K"}


def check_suffix(path: Path) -> str:
    """The lower-case suffix of an output path, or a FlowError naming what is supported."""
    suf = Path(path).suffix.lower()
    if suf not in ONE_FRAME + ALL_FRAMES:
        raise dag.FlowError(f"-o {path}: cannot write {suf or 'a file without a suffix'}; "
                            f"supported: .png or .jpg/.jpeg (one frame), .mp4 (all frames)")
    return suf


def write_picture(img: np.ndarray, path: Path) -> Path:
    """Write u8[H,W,3] RGB as PNG or JPEG (by the suffix), atomically (temp file + rename)."""
    import cv2

    from stages.io._video_out import write_image

    suf = check_suffix(path)
    params = [cv2.IMWRITE_JPEG_QUALITY, 92] if suf in (".jpg", ".jpeg") else []
    try:
        return write_image(img, path, suf, params)
    except ValueError as e:      # VideoError (a ValueError) from the encoder: one line
        raise dag.FlowError(f"-o {path}: {e}") from None


# ----------------------------------------------------------------------------- maps
def _is_mask(a: np.ndarray, units: str) -> bool:
    """A 2-D frame a that is a mask or a 0..1 weight (bool, 'mask' / '1 = ...' / '0..1' in
    its units, or u8 holding only 0 and 1)."""
    u = units.lower()
    if a.dtype == bool or "mask" in u or "1 =" in u or "0..1" in u:
        return True
    return a.dtype == np.uint8 and int(a.max(initial=0)) <= 1


def _has_units(units: str) -> bool:
    """Whether units say what the values are (not empty, not 'a.u.', arbitrary units)."""
    u = units.strip().lower()
    return bool(u) and not u.startswith("a.u")


def _unit_symbol(units: str) -> str:
    """' m' for 'm z-depth', '' for units that start with no unit symbol ('linear')."""
    first = units.strip().split(" ")[0].rstrip(",;") if units.strip() else ""
    return f" {first}" if first in UNIT_SYMBOLS else ""


def _invalid(a: np.ndarray, units: str) -> np.ndarray:
    """bool[H,W] the pixels of a scalar map that hold no value: NaN, and 0 where the units say
    '0 = none' or '0 = unknown'."""
    bad = ~np.isfinite(a)
    u = units.lower()
    if "0 = none" in u or "0 = unknown" in u:
        bad |= a == 0
    return bad


def _ramp(norm: np.ndarray, units: str) -> np.ndarray:
    """u8[..., 3] RGB of values 0..1: grey in sRGB for linear light, else the turbo map."""
    import cv2

    if "linear" in units.lower():
        g = (linear_to_srgb(norm) * 255 + 0.5).astype(np.uint8)
        return np.repeat(g[..., None], 3, axis=-1)
    u8 = (np.clip(norm, 0, 1) * 255 + 0.5).astype(np.uint8)
    shape = u8.shape
    bgr = cv2.applyColorMap(u8.reshape(-1, 1), cv2.COLORMAP_TURBO)
    return bgr[:, 0, ::-1].reshape(*shape, 3).copy()


def map_range(arr, units: str) -> tuple[float, float]:
    """(lo, hi) of a [T,H,W] scalar map: its 1st and 99th percentiles over up to 8 frames
    (one range for every frame of a video), valid pixels only; (0, 1) when it has none. A
    maximum that fills more than a quarter of them (a far plane, as the proxy depth's) is left
    out, so that the rest is not squeezed into one colour; it shows as the top colour."""
    T = arr.shape[0]
    sample = np.asarray(arr[:: max(1, T // 8)], dtype=np.float32)
    vals = sample[~_invalid(sample, units)]
    if not vals.size:
        return 0.0, 1.0
    fill = vals == vals.max()
    if fill.mean() > 0.25 and not fill.all():
        vals = vals[~fill]
    lo, hi = (float(v) for v in np.percentile(vals, [1, 99]))
    return (lo, hi) if hi > lo else (lo, lo + max(abs(lo) * 1e-3, 1e-6))


def colorize(frame: np.ndarray, units: str = "", lo: float | None = None,
             hi: float | None = None, name: str = "") -> np.ndarray:
    """u8[H,W,3] sRGB picture of one frame of a map, frame-sized: u8[H,W,3] as is, normals
    (a unit-vector 3-channel map or one named normal(s)) as (n + 1) / 2 with black where the
    vector is zero (unknown), sRGB 0..1 scaled, other 3-channel maps as linear light, masks
    grey, scalars through the turbo map (linear light: grey) over lo..hi (default: the
    frame's 1st and 99th percentiles), black where no value."""
    a = np.asarray(frame)
    u = units.lower()
    if a.ndim == 3 and a.shape[2] == 3:
        if a.dtype == np.uint8:
            return a
        a = a.astype(np.float32)
        if name in ("normal", "normals") or "unit" in u or "normal" in u:
            rgb = (np.clip(a * 0.5 + 0.5, 0, 1) * 255 + 0.5).astype(np.uint8)
            rgb[~(np.abs(a).sum(axis=2) > 0)] = 0
            return rgb
        if "srgb" in u:
            return (np.clip(np.nan_to_num(a), 0, 1) * 255 + 0.5).astype(np.uint8)
        return (linear_to_srgb(np.nan_to_num(a)) * 255 + 0.5).astype(np.uint8)
    if a.ndim != 2:
        raise dag.FlowError(f"cannot draw an array of shape {a.shape} as an image")
    if _is_mask(a, units):
        g = (np.clip(a.astype(np.float32), 0, 1) * 255 + 0.5).astype(np.uint8)
        return np.repeat(g[..., None], 3, axis=2)
    a = a.astype(np.float32)
    bad = _invalid(a, units)
    if lo is None or hi is None:
        vals = a[~bad]
        lo, hi = (np.percentile(vals, [1, 99]) if vals.size else (0.0, 1.0))
    rgb = _ramp((a - lo) / max(hi - lo, 1e-12), units)
    rgb[bad] = 0
    return rgb


def overlay(frame_rgb: np.ndarray, weight: np.ndarray, colour, opacity: float) -> np.ndarray:
    """u8[H,W,3] frame_rgb with `colour` blended in at opacity x weight (weight f[H,W] 0..1,
    clipped); pixels of weight <= 0 keep the frame's bytes."""
    w = np.clip(np.nan_to_num(np.asarray(weight, np.float32)), 0, 1) * np.float32(opacity)
    out = frame_rgb.astype(np.float32) * (1 - w[..., None]) + \
        np.asarray(colour, np.float32) * w[..., None]
    out = np.clip(out + 0.5, 0, 255).astype(np.uint8)
    return np.where((w > 0)[..., None], out, frame_rgb)


# ----------------------------------------------------------------------------- side panel
def _text(img, s: str, x: int, y: int, colour=PANEL_FG) -> None:
    """Text at (x, y) (its baseline), smaller where it would run past the image's right edge."""
    import cv2

    font = cv2.FONT_HERSHEY_SIMPLEX
    width = cv2.getTextSize(s, font, FONT_SCALE, 1)[0][0]
    scale = FONT_SCALE * min(1.0, (img.shape[1] - x - 2) / max(width, 1))
    cv2.putText(img, s, (x, y), font, max(scale, 0.25), colour, 1, cv2.LINE_AA)


def _wrap(s: str, width: int = 15) -> list[str]:
    lines, cur = [], ""
    for word in s.split():
        if cur and len(cur) + 1 + len(word) > width:
            lines.append(cur)
            cur = word
        else:
            cur = f"{cur} {word}".strip()
    return lines + ([cur] if cur else [])


def _compose(main: np.ndarray, panel_fn: Callable[[np.ndarray], None]) -> np.ndarray:
    """u8[max(H, PANEL_MIN_H), W + PANEL_W, 3]: main at the top left, the panel (drawn by
    panel_fn onto a u8[h, PANEL_W, 3]) to its right, grey below main if the panel is taller."""
    H, W = main.shape[:2]
    h = max(H, PANEL_MIN_H)
    h += h % 2
    canvas = np.empty((h, W + PANEL_W, 3), np.uint8)
    canvas[:] = PANEL_BG
    canvas[:H, :W] = main
    panel = np.ascontiguousarray(canvas[:, W:])
    panel_fn(panel)
    canvas[:, W:] = panel
    return canvas


def _fmt(v: float, sym: str) -> str:
    return f"{v:.3g}{sym}"


def _colour_bar(panel, title: str, units: str, lo: float, hi: float, frame: np.ndarray,
                bad: np.ndarray, t: int) -> None:
    """The colour bar of a scalar map: its name and units, the bar from lo (bottom) to hi
    (top) with both labelled, and the frame's own min / max (and 'no value' if any)."""
    h = panel.shape[0]
    sym = _unit_symbol(units)
    y = 14
    _text(panel, title, 6, y)
    for line in _wrap(units)[:3]:
        y += LINE_H
        _text(panel, line, 6, y, (190, 190, 190))
    foot = 4 * LINE_H + 6
    y0, y1 = y + 10, h - foot
    ramp = _ramp(np.linspace(1.0, 0.0, max(y1 - y0, 2))[:, None].repeat(18, axis=1), units)
    panel[y0:y0 + len(ramp), 8:26] = ramp
    _text(panel, _fmt(hi, sym), 32, y0 + 9)
    _text(panel, _fmt(0.5 * (lo + hi), sym), 32, (y0 + y1) // 2 + 4)
    _text(panel, _fmt(lo, sym), 32, y1)
    vals = frame[~bad]
    y = y1 + LINE_H + 4
    _text(panel, f"frame {t}:", 6, y)
    if vals.size:
        _text(panel, f"min {_fmt(float(vals.min()), sym)}", 6, y + LINE_H)
        _text(panel, f"max {_fmt(float(vals.max()), sym)}", 6, y + 2 * LINE_H)
    if bad.any():
        panel[y + 3 * LINE_H - 8:y + 3 * LINE_H + 1, 6:15] = 0
        panel[y + 3 * LINE_H - 8, 6:15] = 120
        _text(panel, "no value", 20, y + 3 * LINE_H)


def _legend(panel, title: str, items: list[tuple[str, tuple]], notes: list[str]) -> None:
    y = 14
    _text(panel, title, 6, y)
    for label, colour in items:
        y += LINE_H + 4
        panel[y - 9:y + 1, 6:18] = colour
        _text(panel, label, 24, y)
    for note in notes:
        for line in _wrap(note):
            y += LINE_H
            _text(panel, line, 6, y, (190, 190, 190))


# ----------------------------------------------------------------------------- what to draw
def _frames_of(g) -> object | None:
    a = g["frames"] if "frames" in g else None
    return a if a is not None and a.dtype == np.uint8 and a.ndim == 4 else None


def backdrop(art, impl, plan, T: int, H: int, W: int) -> Callable[[int], np.ndarray]:
    """t -> u8[H,W,3] the video frame a [T,H,W] map of `art` lies on: the artifact's own
    `frames`, else the camera's, else decode's (done, of the same T, H, W); mid grey if none."""
    cands = []
    if "frames" in impl.outputs:
        cands.append(art)
    for name in ("camera", "decode"):
        if plan is not None and name in plan.nodes and name != art.stage:
            cands.append(plan.store.artifact(name, plan.nodes[name].key))
    for a in cands:
        if a is not art and not a.is_done():
            continue
        fr = _frames_of(a.group("r"))
        if fr is not None and tuple(fr.shape[:3]) == (T, H, W):
            return lambda t, fr=fr: np.asarray(fr[t])
    grey = np.full((H, W, 3), NO_FRAME_GREY, np.uint8)
    return lambda t: grey


def is_regions(impl) -> bool:
    """Whether an implementation's outputs are the regions stage's three masks."""
    return {"bracelet", "surround", "background"} <= set(impl.outputs)


def _units(arr, spec) -> str:
    return str(dict(arr.attrs).get("units", spec.units))


def _regions_painter(art, impl, plan):
    g = art.group("r")
    T, H, W = g["bracelet"].shape[:3]
    under = backdrop(art, impl, plan, T, H, W)

    def paint(t: int) -> np.ndarray:
        img = under(t)
        for name, _, colour, opacity in REGION_STYLE:
            img = overlay(img, np.asarray(g[name][t], np.float32), colour, opacity)
        items = [(f"{sym} {name}", colour) for name, sym, colour, _ in REGION_STYLE[::-1]]
        return _compose(img, lambda p: _legend(p, art.stage, items,
                                               [f"frame {t}, over the video frame"]))
    return T, paint


def _tracks_painter(art, impl, plan, output: str, H: int, W: int):
    import cv2

    g = art.group("r")
    tr = np.asarray(g[output][...], np.float32)          # [T,P,2] px, NaN where lost
    T, P = tr.shape[:2]
    under = backdrop(art, impl, plan, T, H, W)
    hues = (np.arange(P) * 180 // max(P, 1)).astype(np.uint8)
    cols = cv2.cvtColor(np.stack([hues, np.full(P, 230, np.uint8), np.full(P, 255, np.uint8)],
                                 axis=1)[None], cv2.COLOR_HSV2RGB)[0]

    def paint(t: int) -> np.ndarray:
        img = np.ascontiguousarray(under(t).copy())
        ok = np.isfinite(tr).all(axis=2)                 # [T,P]
        for i in range(P):
            c = tuple(int(v) for v in cols[i])
            run = []
            for k in range(T + 1):                       # polylines over runs of seen frames
                if k < T and ok[k, i]:
                    run.append(tr[k, i])
                    continue
                if len(run) > 1:
                    pts = np.round(np.array(run) * 4).astype(np.int32)   # 2 fractional bits
                    cv2.polylines(img, [pts], False, c, 1, cv2.LINE_AA, shift=2)
                run = []
            if ok[t, i]:
                x, y = (int(round(v * 4)) for v in tr[t, i])
                cv2.circle(img, (x, y), 12, (0, 0, 0), -1, cv2.LINE_AA, shift=2)
                cv2.circle(img, (x, y), 8, c, -1, cv2.LINE_AA, shift=2)
        seen = int(ok[t].sum())
        return _compose(img, lambda p: _legend(
            p, f"{art.stage}.{output}", [],
            [f"{P} points, {seen} seen at frame {t}", "line: path over the clip",
             f"dot: frame {t}"]))
    return T, paint


def _map_painter(art, impl, plan, output: str):
    """(T, t -> picture) of a per-frame [T,H,W] or [T,H,W,3] output."""
    g = art.group("r")
    arr, spec = g[output], impl.outputs[output]
    units = _units(arr, spec)
    T, H, W = arr.shape[:3]
    if arr.ndim == 4:
        return T, lambda t: colorize(arr[t], units, name=output)
    first = np.asarray(arr[T // 2])
    if _is_mask(first, units):
        under = backdrop(art, impl, plan, T, H, W)
        return T, lambda t: overlay(under(t), np.asarray(arr[t], np.float32), MASK_RGB,
                                    MASK_OPACITY)
    lo, hi = map_range(arr, units)
    if not _has_units(units):
        return T, lambda t: colorize(arr[t], units, lo, hi)

    def paint(t: int) -> np.ndarray:
        a = np.asarray(arr[t], np.float32)
        bad = _invalid(a, units)
        return _compose(colorize(a, units, lo, hi),
                        lambda p: _colour_bar(p, f"{art.stage}.{output}", units, lo, hi, a,
                                              bad, t))
    return T, paint


def _image_like(spec, arr) -> bool:
    return spec.per_t and len(spec.dims) in (3, 4) and arr.ndim >= 3 and arr.shape[1] > 8 \
        and arr.shape[2] > 8 and (arr.ndim == 3 or arr.shape[3] == 3)


def _frame_size(art, impl, plan) -> tuple[int, int] | None:
    """(H, W) of the video a point output of `art` lies on: its own frames, camera's, decode's."""
    cands = [art] if "frames" in impl.outputs else []
    for name in ("camera", "decode"):
        if plan is not None and name in plan.nodes:
            cands.append(plan.store.artifact(name, plan.nodes[name].key))
    for a in cands:
        if a.is_done():
            fr = _frames_of(a.group("r"))
            if fr is not None:
                return int(fr.shape[1]), int(fr.shape[2])
    return None


def save_artifact_picture(art, impl, output: str | None, frame: int | None, path: Path, *,
                          plan=None) -> Path:
    """Write a picture (.png / .jpg, one frame: `frame`, default the middle one) or a video
    (.mp4, all frames) of one output of a done artifact (output None: the first, or the
    regions stage's three masks together). plan (a dag.Plan holding the artifact) lets masks
    and tracks be drawn over the video frames. Bad requests raise dag.FlowError."""
    from stages.io._video_out import encode_mp4

    path = Path(path)
    suf = check_suffix(path)
    g = art.group("r")
    names = list(impl.outputs)
    if output is None and not names:
        where = f" in {art.dir / 'files'}" if impl.files else ""
        raise dag.FlowError(f"{art.stage} has no arrays to draw; its files: "
                            f"{', '.join(impl.files) or 'none'}{where}")
    if output is not None and output not in names:
        raise dag.FlowError(f"{art.stage} has no output {output!r}; outputs: {', '.join(names)}")
    painter = None
    if output is None and is_regions(impl):
        painter = _regions_painter(art, impl, plan)
    else:
        output = output or names[0]
        arr, spec = g[output], impl.outputs[output]
        if _image_like(spec, arr):
            painter = _map_painter(art, impl, plan, output)
        elif arr.ndim == 3 and arr.shape[2] == 2 and spec.per_t and "px" in _units(arr, spec):
            size = _frame_size(art, impl, plan)
            if size is not None:
                painter = _tracks_painter(art, impl, plan, output, *size)
    if painter is None:                                  # a plot
        if suf in ALL_FRAMES:
            raise dag.FlowError(f"{art.stage}.{output} is not a per-frame picture; write it "
                                f"as .png or .jpg")
        if output == "means" and "sh" in names:
            return _plot_gaussians(g, path)
        return _plot_series(np.asarray(g[output][...]), f"{art.stage}.{output}", path)
    T, paint = painter
    what = f"{art.stage}.{output}" if output else art.stage
    if suf in ALL_FRAMES:
        encode_mp4((paint(t) for t in range(T)), path, fps=float(g.attrs.get("fps", 30.0)))
        return path
    t = T // 2 if frame is None else frame
    if not 0 <= t < T:
        raise dag.FlowError(f"--frame {t} is out of range: {what} has {T} frames (0..{T - 1})")
    return write_picture(paint(t), path)


# ----------------------------------------------------------------------------- plots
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
    path.parent.mkdir(parents=True, exist_ok=True)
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
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


# ------------------------------------------------------------------ the `flow show` verb
import click  # noqa: E402

from cli._app import SET_OPT, STORE_OPT, _user_errors, main  # noqa: E402


@main.command("show")
@click.argument("config", type=click.Path(dir_okay=False))
@click.argument("what", metavar="STAGE[.OUTPUT]")
@click.option("--frame", "-t", type=int, default=None, help="Frame index (default: middle frame).")
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False),
              help="FILE.png or FILE.jpg for one frame, FILE.mp4 for all frames.")
@SET_OPT
@STORE_OPT
@_user_errors
def show_command(config, what, frame, output, overrides, store):
    """Save a picture of an artifact: frames as they are, depth and other maps with a colour
    bar of their units, masks, regions and tracks over the video frame, normals as RGB.

    \b
    Examples:
      flow show my.yaml depth --frame 10 -o depth.png
      flow show my.yaml regions -o regions.jpg       # M / M_surr / M_bg over the frame
      flow show my.yaml occlude.visible -o vis.mp4   # every frame
    """

    check_suffix(Path(output))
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
    path = save_artifact_picture(art, node.impl, out_name or None, frame, Path(output), plan=p)
    click.echo(str(path))
