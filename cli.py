"""The `flow` command line: run, status, graph, show, report, gui, train, gc, sweep.

Logs and progress go to stderr, results to stdout. A user error exits 2 with one line.
Every option can also come from the environment with the FLOW_ prefix (FLOW_STORE, ...).
"""

from __future__ import annotations

import functools
import sys
from pathlib import Path

import click

import dag

CONFIG_ARG = click.argument("config", required=False, type=click.Path(dir_okay=False))
SET_OPT = click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
                       help="Override a config key, e.g. --set scene.frames=16 (repeatable).")
STORE_OPT = click.option("--store", envvar="FLOW_STORE", type=click.Path(file_okay=False),
                         help="Artifact store folder (default: the config's `store`, .flow).")


def _user_errors(fn):
    @functools.wraps(fn)
    def wrapper(*a, **k):
        try:
            return fn(*a, **k)
        except dag.FlowError as e:
            click.echo(f"flow: error: {e}", err=True)
            sys.exit(2)
    return wrapper


def _fmt_size(n: int) -> str:
    for unit in ("B", "KB", "MB", "GB"):
        if n < 1024 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return str(n)


def _table(rows: list[list[str]], header: list[str]) -> str:
    widths = [max(len(str(r[i])) for r in rows + [header]) for i in range(len(header))]
    line = lambda r: "  ".join(str(c).ljust(w) for c, w in zip(r, widths)).rstrip()
    return "\n".join([line(header), line(["-" * w for w in widths])] + [line(r) for r in rows])


@click.group(context_settings={"help_option_names": ["-h", "--help"],
                               "auto_envvar_prefix": "FLOW"})
@click.version_option(package_name="wristflow")
def main():
    """wristflow: insert a virtual 3D bracelet onto a wrist in a video.

    The pipeline is a graph of cached stages. Each stage's result is stored under a key made
    from its code, parameters and inputs, so only what changed runs again and a stopped run
    resumes where it was. With no CONFIG, commands use the built-in demo (configs/demo.yaml).

    \b
    Examples:
      flow run                          # the demo: writes out/demo.mp4
      flow run my.yaml --until decode   # one stage and what it needs
      flow status my.yaml               # what is done, partial, missing
      flow show my.yaml scene.depth --frame 10 -o depth.png
    """


@main.command()
@CONFIG_ARG
@click.option("--until", metavar="STAGE", help="Run STAGE and what it needs, nothing downstream.")
@click.option("--force", metavar="STAGE", help="Recompute STAGE and everything downstream.")
@SET_OPT
@STORE_OPT
@click.option("--workers", type=click.IntRange(1, 256), default=None,
              help="Threads for per-frame stages (default: CPU count).")
@click.option("--scheduler", metavar="ADDR", help="dask.distributed scheduler, e.g. tcp://host:8786.")
@click.option("--quiet", "-q", is_flag=True, help="No progress bars or logs.")
@_user_errors
def run(config, until, force, overrides, store, workers, scheduler, quiet):
    """Run the pipeline of CONFIG (default: the built-in demo)."""
    cfg = dag.load_config(config, list(overrides))
    p = dag.plan(cfg, until=until, store=store)
    res = dag.run(p, force=force, workers=workers, scheduler=scheduler, quiet=quiet,
                  argv=sys.argv[1:])
    m = res.manifest
    if not quiet:
        click.echo(f"ran {len(res.ran)} stage(s) ({', '.join(res.ran) or 'none'}), "
                   f"{len(res.cached)} cached, in {m['seconds']:.2f} s; manifest "
                   f"{res.manifest_path}", err=True)


def _status_rows(p: dag.Plan) -> list[list[str]]:
    rows = []
    for name, node in p.nodes.items():
        st = dag.state_of(p, name)
        secs = "" if st["seconds"] is None else f"{st['seconds']:.2f}"
        rows.append([name, node.impl.impl, node.key[:12], st["state"],
                     _fmt_size(st["size"]) if st["size"] else "", secs])
    return rows


@main.command()
@CONFIG_ARG
@click.option("--until", metavar="STAGE", help="Only STAGE and what it needs.")
@SET_OPT
@STORE_OPT
@_user_errors
def status(config, until, overrides, store):
    """Show each stage of CONFIG: key, done / partial n/m chunks / missing / stale, size, time."""
    cfg = dag.load_config(config, list(overrides))
    p = dag.plan(cfg, until=until, store=store, lenient=True)
    click.echo(_table(_status_rows(p), ["stage", "impl", "key", "state", "size", "seconds"]))


@main.command()
@CONFIG_ARG
@SET_OPT
@click.option("--dot", is_flag=True, help="Print Graphviz dot instead of text.")
@_user_errors
def graph(config, overrides, dot):
    """Print the stage graph of CONFIG (text, or Graphviz with --dot)."""
    cfg = dag.load_config(config, list(overrides))
    p = dag.plan(cfg, keys=False, lenient=True)
    if dot:
        lines = ["digraph wristflow {", "  rankdir=LR;", "  node [shape=box, fontname=Helvetica];"]
        for name, n in p.nodes.items():
            lines.append(f'  "{name}" [label="{name}\\n{n.impl.impl}"];')
            for role, up in n.inputs.items():
                lines.append(f'  "{up}" -> "{name}" [label="{role}"];')
        lines.append("}")
        click.echo("\n".join(lines))
        return
    for name, n in p.nodes.items():
        ins = ", ".join(f"{up}" if up == r else f"{r}={up}" for r, up in n.inputs.items())
        outs = ", ".join(list(n.impl.outputs) + list(n.impl.files))
        doc = (n.impl.fn.__doc__ or "").strip().splitlines()[:1]
        click.echo(f"{name} [{n.impl.impl}]" + (f" <- {ins}" if ins else "") + f" -> {outs}"
                   + (f"\n    {doc[0]}" if doc else ""))


@main.command()
@click.argument("config", type=click.Path(dir_okay=False))
@click.argument("what", metavar="STAGE[.OUTPUT]")
@click.option("--frame", "-t", type=int, default=None, help="Frame index (default: middle frame).")
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False),
              help="FILE.png for one frame, FILE.mp4 for all frames.")
@SET_OPT
@STORE_OPT
@_user_errors
def show(config, what, frame, output, overrides, store):
    """Save a picture of an artifact: frames as images, depth/masks/normals colour-mapped."""
    from stages import _viz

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
    path = _viz.save_artifact_picture(art, node.impl, out_name or None, frame, Path(output))
    click.echo(str(path))


@main.command()
@click.argument("config", type=click.Path(dir_okay=False), required=False)
@click.option("-o", "--output", type=click.Path(dir_okay=False), default="out/report.html",
              show_default=True, help="Where the HTML page is written.")
@click.option("--frames", type=click.IntRange(1, 12), default=3, show_default=True,
              help="Frames pictured per stage.")
@SET_OPT
@STORE_OPT
@_user_errors
def report(config, output, frames, overrides, store):
    """Write one self-contained HTML page for a computed run: videos, metrics, per-frame
    plots, a picture of each stage's artifact and the stage graph with its times."""
    from stages import _report

    cfg = dag.load_config(config, list(overrides))
    p = dag.plan(cfg, store=store, lenient=True)
    if not any(p.store.artifact(n, node.key).is_done() for n, node in p.nodes.items()):
        raise dag.FlowError("nothing of this config is computed yet; run `flow run` first")
    click.echo(str(_report.build(p, Path(output), frames=frames)))


@main.command()
@STORE_OPT
@click.option("--config", "config", type=click.Path(dir_okay=False), default=None,
              help="Take the store folder from this config.")
@click.option("--keep-runs", type=click.IntRange(0), default=None,
              help="Keep only the newest N run manifests (default: keep all).")
@click.option("--dry-run", "-n", is_flag=True, help="Only say what would be removed.")
@_user_errors
def gc(store, config, keep_runs, dry_run):
    """Remove artifacts that no run manifest refers to, and leftovers of killed runs."""
    import store as st

    root = store or (dag.load_config(config).store if config else dag.GLOBAL_DEFAULTS["store"])
    rep = st.collect(st.Store(root), keep_runs=keep_runs, dry_run=dry_run)
    verb = "would remove" if dry_run else "removed"
    for r in rep.removed:
        click.echo(f"{verb} {r}")
    click.echo(f"{verb} {len(rep.removed)} artifact(s), {_fmt_size(rep.bytes_freed)}, "
               f"{rep.partial_files} partial file(s), {rep.manifests_removed} manifest(s); "
               f"kept {rep.kept}", err=True)


@main.command()
@click.argument("sweep_file", type=click.Path(exists=True, dir_okay=False))
@STORE_OPT
@click.option("--parallel", type=click.IntRange(1, 64), default=2,
              help="Points run at once (dask threads).")
@click.option("--quiet", "-q", is_flag=True, help="No progress bars or logs.")
@_user_errors
def sweep(sweep_file, store, parallel, quiet):
    """Run a grid of configs (SWEEP.yaml) over one store; shared stages run once."""
    rows, failed = dag.run_sweep(Path(sweep_file), store=store, parallel=parallel, quiet=quiet)
    click.echo(_table(rows, ["point", "status", "ran", "cached", "seconds", "outputs"]))
    if failed:
        sys.exit(1)


@main.command()
@click.argument("config", type=click.Path(exists=True, dir_okay=False), required=False)
@click.option("--point", default=None, help="For a sweep file: the point (run) to place, by "
                                            "its name in `flow sweep`'s table.")
@click.option("--port", type=click.IntRange(0, 65535), default=0, show_default=True,
              help="Port on 127.0.0.1 (0: a free one). The server never listens elsewhere.")
@SET_OPT
@STORE_OPT
@_user_errors
def gui(config, point, port, overrides, store):
    """Place the bracelet in the browser: click the wrist, drag toward the hand, fine-tune
    position, rotation, scale and depth with live preview (with occlusion), edit the tracking
    anchors, track, and save the placement into CONFIG (without one: a copy of the demo,
    ./demo_placed.yaml). For a sweep file, --point names the run to place.

    Serves a local page on 127.0.0.1 with a random token and prints its URL; it opens
    nothing by itself. Ctrl-C stops it."""
    from stages import _gui

    if config:
        path = Path(config)
    else:                    # never edit the packaged demo: place a copy in the working folder
        import shutil

        path = Path("demo_placed.yaml")
        if not path.exists():
            shutil.copyfile(dag.default_config_path(), path)
        click.echo(f"gui: no CONFIG given: placing the demo; saving writes {path}", err=True)
    click.echo("gui: preparing the frames (runs decode, camera and splat if needed)…",
               err=True)
    try:
        session = _gui.Session(path, list(overrides), store, point)
    except ValueError as e:
        raise dag.FlowError(f"gui: {e}") from None
    try:
        server, url = _gui.serve(session, port=port)
    except OSError as e:
        raise dag.FlowError(f"gui: cannot listen on 127.0.0.1:{port}: {e}") from None
    click.echo(url)
    click.echo("gui: open the URL above in a browser; Ctrl-C stops the server", err=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()


@main.command()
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
def train(net, config, out_dir, base, tiny, steps, batch, micro_batch, lr, every, device, store):
    """Train an enhancement network (or all three, in the paper's order f_br, f_sh, f_srgb) on
    the datagen samples of CONFIG: a datagen sweep (configs/datagen.yaml, run it first with
    `flow sweep`) or a config with a computed datagen stage. A run that finds a checkpoint in
    OUT/NET resumes from it."""
    from stages import _train

    if not base and not tiny:
        raise dag.FlowError("train: give --base SD_FOLDER (a local Stable Diffusion) or --tiny")
    o = _train.TrainOpts(steps=steps, batch=batch, micro_batch=micro_batch, lr=lr, every=every,
                         device=device, base=base, tiny=tiny)
    for n in (_train.ORDER if net == "all" else (net,)):
        conds, targets = _train.load_samples(Path(config), store, n)
        try:
            res = _train.train(n, conds, targets, Path(out_dir) / n, o)
        except ValueError as e:
            raise dag.FlowError(str(e)) from None
        click.echo(f"{n}: {res['steps']} steps, loss {res['first_loss']:.4f} -> "
                   f"{res['last_loss']:.4f}, checkpoint {res['checkpoint']}")


if __name__ == "__main__":  # pragma: no cover
    main()
