"""`python -m pcljax ...` is the `pcljax` command."""

from pcljax.cli import main

main()
