"""Ctrl-C for the command-line tools: a flag, never an exception inside JAX.

A ``KeyboardInterrupt`` raised while XLA compiles or runs unwinds through threads that
JAX still uses; measured: a 55-line traceback, then a segfault (exit 139). So the tools
install :func:`install` as early as they can (``python -m spacejax.X`` and ``python -m
tuning.X`` install it when the ``spacejax`` package is first imported, before JAX is), and
then:

* the first SIGINT only sets a flag. Long loops poll it (:func:`check` in the block
  executor, :func:`requested` between the phases of a command) and stop at the next unit
  of work with :class:`Interrupted`, which the tools turn into one line and exit 130;
* a second SIGINT writes one line and ends the process at once (``os._exit(130)``): the
  result files are written atomically, so what is on disk stays whole.

Library users who never call :func:`install` see no change: the flag is never set.
"""

from __future__ import annotations

import os
import signal
import sys
import threading

__all__ = ["Interrupted", "install", "installed", "requested", "check", "reset"]

_state = {"requested": False, "installed": False}


class Interrupted(Exception):
    """Ctrl-C was pressed; raised at the next poll point (:func:`check`)."""

    def __init__(self, where: str = ""):
        super().__init__(f"interrupted{(' ' + where) if where else ''}")
        self.where = where


def _handler(signum, frame):
    if _state["requested"]:
        try:
            os.write(2, b"\ninterrupted again: stopped at once (files already written are "
                        b"whole; --resume continues where a checkpoint exists)\n")
        finally:
            os._exit(130)
    _state["requested"] = True


def install() -> bool:
    """Install the flag-setting SIGINT handler (main thread only; idempotent). Returns
    whether it is installed."""
    if _state["installed"]:
        return True
    if threading.current_thread() is not threading.main_thread():
        return False
    try:
        signal.signal(signal.SIGINT, _handler)
    except (ValueError, OSError):  # pragma: no cover - embedded interpreters
        return False
    _state["installed"] = True
    return True


def installed() -> bool:
    return _state["installed"]


def requested() -> bool:
    """True once Ctrl-C was pressed (and the handler is installed)."""
    return _state["requested"]


def check(where: str = "") -> None:
    """Raise :class:`Interrupted` if Ctrl-C was pressed."""
    if _state["requested"]:
        raise Interrupted(where)


def reset() -> None:
    """Clear the flag (tests, or a tool that handled the interruption and goes on)."""
    _state["requested"] = False


def _install_if_command_line() -> None:
    """Called on ``import spacejax``: while ``python -m PKG.MOD`` imports the package
    (``sys.argv[0]`` is still ``"-m"`` then), install the handler before JAX is imported,
    so a Ctrl-C during start-up is a flag too."""
    if sys.argv[:1] == ["-m"]:
        install()
