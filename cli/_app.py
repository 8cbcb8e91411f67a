"""The `flow` command group and its engine verbs: run, status, graph, gc, sweep (show, report,
gui and train live in their own modules of this package).

Logs and progress go to stderr, results to stdout. A user error exits 2 with one line.
Every option can also come from the environment: the shared ones as FLOW_SET, FLOW_STORE,
FLOW_WORKERS, FLOW_QUIET, FLOW_UNTIL, FLOW_FORCE, FLOW_SCHEDULER; the others under click's
automatic names, FLOW_<COMMAND>_<OPTION> (FLOW_GC_YES). `--help` shows each one.
"""

from __future__ import annotations

import functools
import os
import sys
from pathlib import Path

import click

import dag
import executor

CONFIG_ARG = click.argument("config", required=False, type=click.Path(dir_okay=False))
SET_OPT = click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
                       envvar="FLOW_SET",
                       help="Override a config key, e.g. --set scene.frames=16 (repeatable; "
                            "in $FLOW_SET separated by spaces).")
STORE_OPT = click.option("--store", envvar="FLOW_STORE", type=click.Path(file_okay=False),
                         help="Artifact store: a folder or s3://bucket/path (default: the "
                              "config's `store`, .flow).")
QUIET_OPT = click.option("--quiet", "-q", is_flag=True, envvar="FLOW_QUIET",
                         help="No progress bars or logs.")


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


class _EnvCommand(click.Command):
    """A verb whose --help shows each option's environment variable."""

    def __init__(self, *a, **k):
        super().__init__(*a, **k)
        for p in self.params:
            if isinstance(p, click.Option) and p.name != "help":
                p.show_envvar = True


class _LazyGroup(click.Group):
    """The verbs that live in their own modules (show, report, gui, train) are imported when a
    command line names them (or `--help` lists them), so `flow run` does not pay for them."""

    command_class = _EnvCommand

    LAZY = {"show": "cli.show", "report": "cli.report", "gui": "cli.gui", "train": "cli.train"}

    def list_commands(self, ctx):
        return sorted(set(super().list_commands(ctx)) | set(self.LAZY))

    def get_command(self, ctx, name):
        if name in self.LAZY and name not in self.commands:
            import importlib

            importlib.import_module(self.LAZY[name])  # the module registers its verb on main
        return super().get_command(ctx, name)


_EXIT_FREEZE = []


def _skip_the_last_collection() -> None:
    """At exit, leave every object out of the interpreter's last full garbage collection
    (gc.freeze in an atexit handler, which runs before it): after a run that loaded torch,
    numba and MediaPipe that pass took 1.2-1.5 s of a 25 s rerun (measured, 2 cores), for
    memory the process gives back anyway. Files are closed and artifacts durable by then."""
    if not _EXIT_FREEZE:
        import atexit
        import gc

        atexit.register(gc.freeze)
        _EXIT_FREEZE.append(True)


@click.group(cls=_LazyGroup, context_settings={"help_option_names": ["-h", "--help"],
                                               "auto_envvar_prefix": "FLOW"})
@click.version_option(package_name="wristflow")
def main():
    """wristflow: insert a virtual 3D bracelet onto a wrist in a video.

    The pipeline is a graph of cached stages. Each stage's result is stored under a key made
    from its code, parameters and inputs, so only what changed runs again and a stopped run
    resumes where it was. With no CONFIG, commands use the built-in demo (configs/demo.yaml).

    \b
    Examples:
      flow run                          # the demo: writes out/demo/video.mp4
      flow run my.yaml --until decode   # one stage and what it needs
      flow status my.yaml               # what is done, partial, missing
      flow show my.yaml scene.depth --frame 10 -o depth.png
    """
    _skip_the_last_collection()


@main.command()
@CONFIG_ARG
@click.option("--until", metavar="STAGE", envvar="FLOW_UNTIL",
              help="Run STAGE and what it needs, nothing downstream.")
@click.option("--force", metavar="STAGE", envvar="FLOW_FORCE",
              help="Recompute STAGE and everything downstream.")
@SET_OPT
@STORE_OPT
@click.option("--workers", type=click.IntRange(1, 256), default=None, envvar="FLOW_WORKERS",
              help="Threads for per-frame stages (default: the CPU count).")
@click.option("--scheduler", metavar="ADDR", envvar="FLOW_SCHEDULER",
              help="dask.distributed scheduler, e.g. tcp://host:8786.")
@QUIET_OPT
@click.option("--verbose", "-v", is_flag=True, envvar="FLOW_VERBOSE",
              help="Debug lines: each stage's key, inputs and folder; tracebacks of errors.")
@click.option("--dry-run", "-n", is_flag=True,
              help="Compute nothing: say per stage whether it is cached or would run, and why "
                   "(for a per-frame stage, how many chunks would run and how many are reused).")
@_user_errors
def run(config, until, force, overrides, store, workers, scheduler, quiet, verbose, dry_run):
    """Run the pipeline of CONFIG (default: the built-in demo).

    On a terminal each stage shows a progress bar; otherwise (a log file, a pipe) each stage
    that runs writes one timestamped line when it starts and one when it ends, with its time
    and frames per second."""
    cfg = dag.load_config(config, list(overrides))
    p = dag.plan(cfg, until=until, store=store)
    if dry_run:
        click.echo(_table(executor.dry_run(p, force), ["stage", "state", "why"]))
        return
    try:
        res = executor.run(p, force=force, workers=workers, scheduler=scheduler, quiet=quiet,
                           argv=sys.argv[1:], verbose=verbose)
    except KeyboardInterrupt as e:
        click.echo(f"flow: interrupted; finished stages are kept (manifest "
                   f"{getattr(e, 'manifest_path', '?')}); run again to resume", err=True)
        sys.stderr.flush()
        if getattr(e, "stop_now", False):
            os._exit(130)        # stages still running in threads: do not wait for them
        sys.exit(130)
    m = res.manifest
    hidden = _hidden_summary(p)
    if hidden and not quiet:
        click.echo(hidden, err=True)
    outputs = [d for d in executor.exported(p) if d.exists()]
    if until:
        video = executor.export_stage_video(p, p.targets[0])
        outputs += [video] if video is not None else []
    if not quiet:
        click.echo(f"ran {len(res.ran)} stage(s) ({', '.join(res.ran) or 'none'}), "
                   f"{len(res.cached)} cached, in {m['seconds']:.2f} s; manifest "
                   f"{res.manifest_path or '(none: read-only store)'}", err=True)
    for d in outputs:           # results on stdout, also when everything was cached
        click.echo(f"output: {d}")


def _hidden_summary(p: dag.Plan) -> str:
    """The pose stage's one line on the frames where the bracelet is hidden ('' if none)."""
    node = p.nodes.get("pose")
    if node is None:
        return ""
    art = p.store.artifact("pose", node.key)
    if not art.is_done():
        return ""
    from stages.common.checks import hidden_summary

    text = hidden_summary(list(art.attrs().get("hidden") or []))
    return f"pose: {text} (decoded frame numbers; see pose.shown)" if text else ""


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
@click.option("--until", metavar="STAGE", envvar="FLOW_UNTIL",
              help="Only STAGE and what it needs.")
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
@click.argument("configs", nargs=-1, type=click.Path(exists=True, dir_okay=False))
@STORE_OPT
@click.option("--config", "config", type=click.Path(dir_okay=False), default=None,
              help="Take the store folder from this config (without keeping its results).")
@click.option("--keep-runs", type=click.IntRange(0), default=None,
              help="Keep only the newest N manifests of ended runs (default: keep all). "
                   "Live runs and what CONFIGS need are kept whatever N is.")
@click.option("--dry-run", "-n", is_flag=True, help="Only list what would be removed.")
@click.option("--yes", "-y", is_flag=True, help="Remove without asking (for scripts).")
@_user_errors
def gc(configs, store, config, keep_runs, dry_run, yes):
    """Remove artifacts that no kept run manifest refers to, and leftovers of killed runs.

    Everything a named config (or sweep file) needs is kept, as is everything a live run made
    or will read. gc lists what would go and asks before removing anything (--yes: don't
    ask; --dry-run: only list). It never follows links and refuses a folder that is not a
    store. Example: `flow gc configs/demo.yaml configs/clips/cotracker_backpack.yaml
    --keep-runs 5 --dry-run`.
    """
    import store as st

    src = config or (configs[0] if configs else None)
    root = store or (dag.load_config(src).store if src else dag.GLOBAL_DEFAULTS["store"])
    keep = _config_keys(list(configs), root)
    try:
        where = st.Store(root)
    except ValueError as e:         # an s3:// store whose bucket does not answer
        raise dag.FlowError(f"gc: {e}") from None

    def collect(dry: bool):
        try:
            return st.collect(where, keep_runs=keep_runs, dry_run=dry, keep_keys=keep,
                              on_wait=lambda m: click.echo(f"gc: {m}", err=True))
        except st.GcRefused as e:
            raise dag.FlowError(str(e)) from None

    plan = collect(True)
    if not plan.removed and not (plan.partial_files or plan.tmp_dirs or plan.manifests_removed):
        click.echo(f"gc: nothing to remove in {root}; kept {plan.kept} artifact(s)"
                   + (f" ({plan.live_runs} live run(s))" if plan.live_runs else ""), err=True)
        return
    for name, size in plan.removed[:30]:
        click.echo(f"{'would remove' if dry_run or not yes else 'removing'} {name} "
                   f"({_fmt_size(size)})")
    if len(plan.removed) > 30:
        click.echo(f"... and {len(plan.removed) - 30} more")
    summary = (_gc_summary(plan) + f"; keeping {plan.kept} artifact(s)"
               + (f", {plan.kept_live} of them for {plan.live_runs} live run(s)"
                  if plan.live_runs else ""))
    if dry_run:
        click.echo(f"gc: would remove {summary}", err=True)
        return
    if not yes:
        if not sys.stdin.isatty():
            raise dag.FlowError(f"gc would remove {summary}; nothing removed: rerun with --yes "
                                "to remove it (--dry-run lists it)")
        if not click.confirm(f"Remove {summary}?", default=False, err=True):
            click.echo("gc: nothing removed", err=True)
            return
    rep = collect(False)
    click.echo(f"gc: removed {_gc_summary(rep)}; kept {rep.kept}", err=True)


def _gc_summary(rep) -> str:
    return (f"{len(rep.removed)} artifact(s), {_fmt_size(rep.bytes_freed)}, "
            f"{rep.partial_files} partial file(s), {rep.tmp_dirs} tmp leftover(s), "
            f"{rep.manifests_removed} manifest(s)")


def _config_keys(paths: list[str], root: str) -> set[tuple[str, str]]:
    """(stage, key) of every stage the configs (or every point of the sweep files) run."""
    out = set()
    for path in paths:
        sweep, points = executor.config_points(Path(path))
        cfgs = [dag.load_config(values=v) for _, v in points] if sweep else [dag.load_config(path)]
        for cfg in cfgs:
            p = dag.plan(cfg, store=root)
            out |= {(name, node.key) for name, node in p.nodes.items()}
    return out


@main.command()
@click.argument("sweep_file", type=click.Path(exists=True, dir_okay=False))
@STORE_OPT
@click.option("--parallel", type=click.IntRange(1, 64), default=2,
              help="Points run at once (dask threads).")
@QUIET_OPT
@_user_errors
def sweep(sweep_file, store, parallel, quiet):
    """Run a grid of configs (SWEEP.yaml) over one store; shared stages run once."""
    rows, failed = executor.run_sweep(Path(sweep_file), store=store, parallel=parallel, quiet=quiet)
    click.echo(_table(rows, ["point", "status", "ran", "cached", "seconds", "outputs"]))
    if failed:
        sys.exit(1)
