"""`python -m cli`: the `flow` command."""

from cli import main

main()
