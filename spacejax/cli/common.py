"""What every spacejax command line shares: a parser whose usage errors are one line and
exit status 2 (no usage block, no traceback), and :func:`run_main` to turn the library's
``ValueError`` into the same one line.

A tool writes ``main(argv)`` that parses with :class:`Parser`, raises :class:`UsageError`
or ``ValueError`` for bad input, and returns its exit status; its ``__main__`` guard is
``sys.exit(run_main(prog, main))``.
"""

from __future__ import annotations

import argparse
import errno
import os
import shutil
import sys

from .. import _interrupt
from .._interrupt import Interrupted
from ..io import DirLock, LockedError

__all__ = ["Parser", "UsageError", "error_line", "run_main", "command", "check_out", "check_out_file",
           "check_cpu_devices",
           "remove_outputs", "StopFlag", "Interrupted", "lock_out", "is_disk_full",
           "check_resources"]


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
    one line on stderr and status 2, ``--help`` status 0; Ctrl-C (at any phase: the flag of
    spacejax/_interrupt.py, installed here if it is not yet) one line and status 130."""
    _interrupt.install()
    try:
        status = main(argv)
    except ValueError as e:
        print(error_line(prog, e), file=sys.stderr)
        return 2
    except SystemExit as e:  # --help, --version
        return int(e.code or 0) if not isinstance(e.code, str) else 2
    except Interrupted as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return 130
    if status == 0 and _interrupt.requested():  # Ctrl-C after the last poll point
        print(f"{prog}: interrupted after its outputs were written (they are complete)",
              file=sys.stderr)
        return 130
    return status


def command(prog: str, run):
    """``main(argv=None)`` for a tool whose body ``run(argv)`` raises ``ValueError`` for bad
    input: its exit status through :func:`run_main` (one line and 2 for bad input)."""

    def main(argv=None) -> int:
        return run_main(prog, run, argv)

    main.__doc__ = f"``{prog}``: its exit status (bad input: one line on stderr and 2)."
    return main


def lock_out(out: str, prog: str) -> DirLock:
    """Take ``out``'s lock (``out/.spacejax.lock``, held until the process ends): a second
    command writing into the same folder is refused at once, in one line naming the first
    (its pid and command)."""
    try:
        return DirLock(out, prog).acquire()
    except LockedError as e:
        raise UsageError(f"--out {out}: {e}") from None


def is_disk_full(e: BaseException) -> bool:
    return isinstance(e, OSError) and e.errno in (errno.ENOSPC, errno.EDQUOT)


def check_resources(what: str, *, memory: float = 0.0, disk: float = 0.0, out: str = ".",
                    hint: str = "") -> None:
    """Refuse, before any work, a run whose estimated peak memory or disk use [bytes]
    exceeds what this machine has (physical memory; free space under ``out``)."""
    from ..xla import total_memory

    def gb(x):
        return f"{x / 1e9:.3g} GB"

    mem = total_memory()
    if memory and mem and memory > mem:
        raise UsageError(f"{what} needs about {gb(memory)} of memory, this machine has "
                         f"{gb(mem)}{hint}")
    if disk:
        probe = out
        while probe and not os.path.exists(probe):
            probe = os.path.dirname(probe)
        free = shutil.disk_usage(probe or ".").free
        if disk > free:
            raise UsageError(f"{what} needs about {gb(disk)} of disk, {probe or '.'} has "
                             f"{gb(free)} free{hint}")


def check_out(out: str, *, force: bool, resume: bool, lock: str | None = None):
    """Refuse an ``--out`` that cannot be used, before any work: not a directory, in use by
    another run (with ``lock``, the command's name: its lock is taken and returned, see
    :func:`lock_out`), not empty (without ``--force`` or ``--resume``), or not writable
    (created if missing)."""
    if not str(out).strip():
        raise UsageError(f"--out {out!r} is invalid: must name a directory (use . for the "
                         f"current one)")
    if os.path.exists(out) and not os.path.isdir(out):
        raise UsageError(f"--out {out}: exists and is not a directory")
    try:
        os.makedirs(out, exist_ok=True)
        probe = os.path.join(out, f".write-test-{os.getpid()}")
        with open(probe, "w"):
            pass
        os.remove(probe)
    except OSError as e:
        raise UsageError(f"--out {out}: cannot write there ({e.strerror})") from None
    lock_file = os.path.join(out, DirLock.NAME)
    existed = os.path.exists(lock_file)
    held = lock_out(out, lock) if lock else None
    if not resume and not force and [f for f in os.listdir(out) if f != DirLock.NAME]:
        if held is not None:
            held.release()
            if not existed:  # leave the folder as it was
                os.remove(lock_file)
        raise UsageError(f"--out {out}: directory exists and is not empty (use --force to "
                         f"overwrite this command's outputs or --resume to continue)")
    return held


def check_out_file(path, flag: str = "--out") -> None:
    """Refuse an output *file* whose folder does not exist or is not writable (before any
    work); None passes."""
    if path is None:
        return
    d = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(d) or not os.access(d, os.W_OK):
        raise UsageError(f"{flag} {path}: its folder does not exist or is not writable")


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
    """``flag()`` is True once Ctrl-C was pressed (spacejax/_interrupt.py: a flag instead
    of an exception inside JAX); long loops poll it between units of work and stop cleanly.
    A second Ctrl-C ends the process at once (exit 130). The context manager installs the
    handler if it is not yet installed (it stays: a Ctrl-C is never a traceback)."""

    def __call__(self) -> bool:
        return _interrupt.requested()

    @property
    def set(self) -> bool:
        return _interrupt.requested()

    def __enter__(self):
        _interrupt.install()
        return self

    def __exit__(self, *exc):
        return False
