"""The `flow` command line: run, status, graph, show, report, gui, train, gc, sweep.

Logs and progress go to stderr, results to stdout. A user error exits 2 with one line.
Every option can also come from the environment with the FLOW_ prefix (FLOW_STORE, ...).
The group and the engine verbs are in `_app`; each other verb sits in the module it drives
and is imported only when a command line names it.
"""

from cli import gui, report, show, train  # noqa: F401,E402 - each registers its verb on `main`
from cli._app import main

__all__ = ["main"]
