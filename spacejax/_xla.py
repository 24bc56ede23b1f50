"""XLA:CPU setting that spacejax asks for when it is imported (before JAX starts).

Since JAX 0.7, XLA on CPU runs a compiled program as a sequence of "thunks", one per fused
kernel, with a dispatch cost of about a microsecond each. A rollout step is ~180 small
kernels, so most of a step went to dispatch. XLA's ``SmallWhileLoopHoistingPass`` compiles a
while loop whose buffers are smaller than ``xla_cpu_small_while_loop_byte_threshold``
(1 kB by default) into one function instead. Raising the threshold puts the whole rollout
scan in one function: measured 1.4-3x faster on the sweep and 4x on the gradients on this
project's 2-core CPU (see README, "Performance"); with FMA-free code the results are
bit-identical to XLA's default (tests/test_xla.py).

The setting is applied only if it can still take effect (JAX's backends not yet
initialised), only if the user's XLA_FLAGS do not already set ``xla_backend_extra_options``,
and not at all with ``SPACEJAX_XLA_DEFAULTS=1`` in the environment. It affects every while
loop of the process compiled for CPU; it does nothing on GPU.
"""

from __future__ import annotations

import os
import warnings

SMALL_LOOP_THRESHOLD = 1_000_000_000  # bytes; the rollout of 10^6 scenarios per device fits
SMALL_LOOP_FLAG = ("--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold="
                   f"{SMALL_LOOP_THRESHOLD}")
OPT_OUT_ENV = "SPACEJAX_XLA_DEFAULTS"

#: what happened at import: "applied", or why not (for summaries and the tests)
state = "not attempted"


def backends_started() -> bool | None:
    """Whether JAX has started its backends (XLA_FLAGS no longer count); None if unknown."""
    try:
        from jax._src import xla_bridge

        return bool(xla_bridge.backends_are_initialized())
    except Exception:  # pragma: no cover - private API moved
        return None


def _warn_if_cpu():
    try:
        import jax

        cpu = jax.default_backend() == "cpu"
    except Exception:  # pragma: no cover
        cpu = False
    if cpu:
        warnings.warn("JAX was started before spacejax was imported, so spacejax's XLA:CPU "
                      "setting (about 2x faster rollouts) is not in effect: import spacejax "
                      f"before running JAX code, or start Python with XLA_FLAGS={SMALL_LOOP_FLAG}",
                      RuntimeWarning, stacklevel=4)


def request_small_loop_kernels() -> str:
    """Add :data:`SMALL_LOOP_FLAG` to XLA_FLAGS when that can still take effect; returns
    and records in :data:`state` "applied" or the reason it was not."""
    global state
    flags = os.environ.get("XLA_FLAGS", "")
    started = backends_started()
    if os.environ.get(OPT_OUT_ENV, "") not in ("", "0"):
        if SMALL_LOOP_FLAG in flags.split() and started is False:  # inherited from a parent
            os.environ["XLA_FLAGS"] = " ".join(f for f in flags.split() if f != SMALL_LOOP_FLAG)
        state = f"{OPT_OUT_ENV} set: not applied"
    elif SMALL_LOOP_FLAG in flags.split():  # e.g. inherited from a parent spacejax process
        state = "applied"
    elif "xla_backend_extra_options" in flags:
        state = "user XLA_FLAGS set xla_backend_extra_options: not applied"
    elif started is not False:
        state = "JAX already initialised: not applied"
        _warn_if_cpu()
    else:
        os.environ["XLA_FLAGS"] = (flags + " " + SMALL_LOOP_FLAG).strip()
        state = "applied"
    return state
