"""What every spacejax command line shares: a parser whose usage errors are one line and
exit status 2 (no usage block, no traceback), and :func:`run_main` to turn the library's
``ValueError`` into the same one line.

A tool writes ``main(argv)`` that parses with :class:`Parser`, raises :class:`UsageError`
or ``ValueError`` for bad input, and returns its exit status; its ``__main__`` guard is
``sys.exit(run_main(prog, main))``.
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import sys

__all__ = ["Parser", "UsageError", "error_line", "run_main", "check_out", "check_cpu_devices",
           "remove_outputs", "StopFlag"]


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


def check_out(out: str, *, force: bool, resume: bool) -> None:
    """Refuse an ``--out`` that cannot be used, before any work: not a directory, not empty
    (without ``--force`` or ``--resume``), or not writable (created if missing)."""
    if os.path.exists(out) and not os.path.isdir(out):
        raise UsageError(f"--out {out}: exists and is not a directory")
    if not resume and os.path.isdir(out) and os.listdir(out) and not force:
        raise UsageError(f"--out {out}: directory exists and is not empty (use --force to "
                         f"overwrite this command's outputs or --resume to continue)")
    try:
        os.makedirs(out, exist_ok=True)
        probe = os.path.join(out, f".write-test-{os.getpid()}")
        with open(probe, "w"):
            pass
        os.remove(probe)
    except OSError as e:
        raise UsageError(f"--out {out}: cannot write there ({e.strerror})") from None


def check_cpu_devices(n, cores: int) -> None:
    """``--cpu-devices``: None (one device, a thread per core) or 1 .. cores; more is
    refused, not clamped."""
    if n is None:
        return
    if n < 1:
        raise UsageError(f"--cpu-devices {n} is invalid: must be >= 1")
    if n > cores:
        raise UsageError(f"--cpu-devices {n} is invalid: this process may use {cores} cores "
                         f"(more host devices than cores only adds overhead)")


def remove_outputs(out: str, names) -> list[str]:
    """``--force``: remove only the files (and folders) named ``names`` that this command
    writes in ``out``; returns what was removed. Other files are left alone."""
    removed = []
    for name in names:
        p = os.path.join(out, name)
        if os.path.isdir(p) and not os.path.islink(p):
            shutil.rmtree(p)
            removed.append(name)
        elif os.path.lexists(p):
            os.remove(p)
            removed.append(name)
    return removed


class StopFlag:
    """Ctrl-C (SIGINT) sets a flag instead of raising inside JAX; long loops poll it
    (``flag()``) between units of work and stop cleanly. A second Ctrl-C raises
    KeyboardInterrupt as usual. Use as a context manager (restores the old handler)."""

    def __init__(self):
        self.set = False

    def __call__(self) -> bool:
        return self.set

    def _handler(self, signum, frame):
        if self.set:
            raise KeyboardInterrupt
        self.set = True

    def __enter__(self):
        self._old = signal.signal(signal.SIGINT, self._handler)
        return self

    def __exit__(self, *exc):
        signal.signal(signal.SIGINT, self._old)
        return False
