"""The `flow` command line: run, status, graph, show, report, gui, train, gc, sweep.

Logs and progress go to stderr, results to stdout. A user error exits 2 with one line.
Every option can also come from the environment (FLOW_SET, FLOW_STORE, ...; `--help`).
The group and the engine verbs are in `_app`; each other verb sits in the module it drives
(gui, report, show, train) and is imported only when a command line names it (or --help
lists the verbs): a no-op `flow run` does not pay for them.
"""

from cli._app import main

__all__ = ["main"]
