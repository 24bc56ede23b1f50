"""What every spacejax command line shares: a parser whose usage errors are one line and
exit status 2 (no usage block, no traceback), and :func:`run_main` to turn the library's
``ValueError`` into the same one line.

A tool writes ``main(argv)`` that parses with :class:`Parser`, raises :class:`UsageError`
or ``ValueError`` for bad input, and returns its exit status; its ``__main__`` guard is
``sys.exit(run_main(prog, main))``.
"""

from __future__ import annotations

import argparse
import sys

__all__ = ["Parser", "UsageError", "error_line", "run_main"]


class UsageError(ValueError):
    """Bad command-line input: reported as one line, exit status 2."""


class Parser(argparse.ArgumentParser):
    """argparse whose errors raise :class:`UsageError` instead of printing usage and exiting."""

    def error(self, message):
        raise UsageError(message)


def error_line(prog: str, exc) -> str:
    """``python -m X: error: message`` on one line (whitespace of the message collapsed)."""
    return f"{prog}: error: {' '.join(str(exc).split())}"


def run_main(prog: str, main, argv=None) -> int:
    """``main(argv)``'s exit status; a ValueError (UsageError included) escaping it becomes
    one line on stderr and status 2, ``--help`` status 0."""
    try:
        return main(argv)
    except ValueError as e:
        print(error_line(prog, e), file=sys.stderr)
        return 2
    except SystemExit as e:  # --help, --version
        return int(e.code or 0) if not isinstance(e.code, str) else 2
