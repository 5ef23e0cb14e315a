"""The ``cabbie`` console script: the CLI, with Ctrl-C during its start-up one line too.

Loading the CLI imports the heavy libraries (torch, numba, pyarrow: seconds); an interrupt then
would print Python's KeyboardInterrupt traceback, so the import is deferred into ``main``, the
one place that can catch it. Once a command runs, Click answers Ctrl-C itself ("Aborted!").
"""

from __future__ import annotations

import sys

#: The exit status of a command stopped by Ctrl-C (128 + SIGINT), as shells report it.
INTERRUPTED = 130


def main() -> None:
    """Run the CLI; Ctrl-C at any point prints one line and exits 130."""
    try:
        from cabbie.cli import main as cli_main  # deferred: the interrupt may come while loading

        cli_main()
    except KeyboardInterrupt:
        sys.stderr.write("interrupted\n")
        raise SystemExit(INTERRUPTED) from None
