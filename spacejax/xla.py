"""XLA:CPU options for spacejax's scripts: the one place that writes ``XLA_FLAGS``.

XLA reads ``XLA_FLAGS`` once, when JAX starts its backends (the first array or device
query), so :func:`configure` must run before that. ``import spacejax`` changes nothing: the
command-line tools (``python -m spacejax.sweep``, ``python -m spacejax.paper``, the
benchmarks) and the notebook's first cell call :func:`configure` explicitly, like the
scripts of other JAX libraries set their XLA options.

Settings (see docs/performance.md for the measurements):

* ``small_loops``: raise ``xla_cpu_small_while_loop_byte_threshold`` so that XLA compiles
  each rollout loop into one function instead of one dispatched kernel per fused op (since
  JAX 0.7 a rollout step is ~180 small kernels at ~1 us dispatch each). Measured 1.4-3x
  faster sweeps and 4x faster gradients on this project's 2-core CPU; with FMA-free code
  bit-identical to XLA's default. It changes every while loop the process compiles for CPU
  (it does nothing on GPU). ``SPACEJAX_XLA_DEFAULTS=1`` in the environment turns it off.
* ``reproducible``: FMA-free code on x86 (``--xla_cpu_max_isa=AVX``). XLA contracts
  a*b + c into an FMA differently for lanes that fall in a vectorised loop's scalar
  remainder, and for a batch of one; the hard-sign sliding mode amplifies last-bit
  differences. The sweep and the tuner pad every call to a multiple of
  ``spacejax.blocks.LANES`` lanes, which makes them (and ``resimulate``) independent of
  chunk size, device count and threads with FMA code; without FMA, one-by-one
  ``simulate()`` calls agree with them too (1.2-1.6x slower). Default True here (a
  notebook mixes both); the sweep CLI (unless ``--fma-free``) and the tuner CLI run FMA code.
* ``wide_vectors``: ``--xla_cpu_prefer_vector_width=512`` on x86 CPUs with AVX-512 (XLA
  prefers 256-bit vectors by default). Measured on this project's 2-core AVX-512 VM, sweep
  of 2048 x 10 s: float32 2.8e7 -> 4.0e7 scenario-steps/s (1.4x), float64 1.4e7 -> 1.6e7;
  chunk sizes still agree bit for bit (the blocks are padded to 16 lanes, one 512-bit
  float32 vector). Off by default; the sweep CLI turns it on. Ignored with
  ``reproducible`` (FMA-free code has no AVX-512).
* ``cpu_devices``: ``--xla_force_host_platform_device_count=N`` host devices (harmless on
  GPU hosts). Not needed for parallelism: the block executor runs a thread per core on
  one device.

A flag the user's ``XLA_FLAGS`` already sets is never overridden.
"""

from __future__ import annotations

import os
import platform
import warnings

__all__ = ["configure", "cpu_count", "state", "backends_started", "SMALL_LOOP_FLAG",
           "REPRODUCIBLE_FLAG", "WIDE_VECTOR_FLAG", "OPT_OUT_ENV", "has_avx512",
           "use_compile_cache"]

SMALL_LOOP_THRESHOLD = 1_000_000_000  # bytes; the rollout of 10^6 scenarios per device fits
SMALL_LOOP_FLAG = ("--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold="
                   f"{SMALL_LOOP_THRESHOLD}")
#: FMA-free code generation on x86 (AVX without FMA/AVX2)
REPRODUCIBLE_FLAG = "--xla_cpu_max_isa=AVX"
#: 512-bit vectors where the CPU has them (XLA:CPU prefers 256 bits)
WIDE_VECTOR_FLAG = "--xla_cpu_prefer_vector_width=512"
DEVICE_COUNT_KEY = "xla_force_host_platform_device_count"
#: environment variable: "1" keeps XLA's default while-loop code (no small_loops flag)
OPT_OUT_ENV = "SPACEJAX_XLA_DEFAULTS"

_STATE: dict = {}


def state() -> dict:
    """What the last :func:`configure` call did, per setting (empty before any call)."""
    return dict(_STATE)


def backends_started() -> bool | None:
    """Whether JAX has started its backends (XLA_FLAGS no longer count); None if unknown."""
    try:
        from jax._src import xla_bridge

        return bool(xla_bridge.backends_are_initialized())
    except Exception:  # pragma: no cover - private API moved
        return None


def cpu_count() -> int:
    """Cores this process may use (its CPU affinity), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def total_memory() -> int | None:
    """Memory this process may use [bytes]: physical memory, or a smaller cgroup limit
    (None where neither can be read)."""
    total = None
    try:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):  # pragma: no cover - non-POSIX
        pass
    for path in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        try:
            with open(path) as fh:
                text = fh.read().strip()
        except OSError:
            continue
        if text.isdigit() and (total is None or int(text) < total):
            total = int(text)
    return total


def _flags() -> list[str]:
    return os.environ.get("XLA_FLAGS", "").split()


def _add(flag: str, key: str, started) -> str | None:
    """Append ``flag`` unless XLA_FLAGS mention ``key`` or JAX has started; None when
    added, else the reason."""
    flags = _flags()
    if flag in flags:
        return "already set"
    if any(key in f for f in flags):
        return "user XLA_FLAGS: not applied"
    if started is not False:
        return ("JAX already initialised: not applied" if started
                else "unknown JAX state: not applied")
    os.environ["XLA_FLAGS"] = " ".join(flags + [flag])
    return None


def _small_loops(started) -> str:
    flags = _flags()
    if os.environ.get(OPT_OUT_ENV, "") not in ("", "0"):
        if SMALL_LOOP_FLAG in flags and started is False:  # inherited from a parent process
            os.environ["XLA_FLAGS"] = " ".join(f for f in flags if f != SMALL_LOOP_FLAG)
        return f"{OPT_OUT_ENV} set: not applied"
    if SMALL_LOOP_FLAG not in flags and "xla_backend_extra_options" in " ".join(flags):
        return "user XLA_FLAGS set xla_backend_extra_options: not applied"
    why = _add(SMALL_LOOP_FLAG, "xla_backend_extra_options", started)
    return "applied" if why in (None, "already set") else why


def _reproducible(started) -> str:
    if platform.machine().lower() not in ("x86_64", "amd64"):
        return "not x86: flag not applied"
    why = _add(REPRODUCIBLE_FLAG, "xla_cpu_max_isa", started)
    return "fma-free" if why in (None, "already set") else why


def has_avx512() -> bool:
    """Whether this x86 CPU reports AVX-512F (Linux /proc/cpuinfo; False if unknown)."""
    if platform.machine().lower() not in ("x86_64", "amd64"):
        return False
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("flags"):
                    return "avx512f" in line.split()
    except OSError:
        pass
    return False


def _wide_vectors(started, reproducible: bool) -> str:
    if reproducible:
        return "fma-free code: not applied"
    if not has_avx512():
        return "no AVX-512: not applied"
    why = _add(WIDE_VECTOR_FLAG, "xla_cpu_prefer_vector_width", started)
    return "512-bit" if why in (None, "already set") else why


def _cpu_devices(n: int, started) -> str:
    why = _add(f"--{DEVICE_COUNT_KEY}={n}", DEVICE_COUNT_KEY, started)
    return f"{n} host devices" if why in (None, "already set") else why


def configure(*, small_loops: bool = True, reproducible: bool = True,
              cpu_devices: int | None = None, wide_vectors: bool = False) -> dict:
    """Add spacejax's XLA:CPU flags to ``XLA_FLAGS`` while that can still take effect.

    Args:
      small_loops: one compiled function per rollout loop (skipped with
        ``SPACEJAX_XLA_DEFAULTS=1``).
      reproducible: FMA-free code on x86 (one-by-one simulate() calls then agree with
        sweeps bit for bit; sweeps and resimulate agree with each other either way).
      cpu_devices: number of host devices to ask for (None: leave the count alone).
      wide_vectors: 512-bit vectors on AVX-512 CPUs (not with ``reproducible``).

    Returns a note per setting, e.g. ``{"small_loops": "applied", "reproducible":
    "fma-free", "cpu_devices": "2 host devices", "wide_vectors": "off"}`` (``"off"`` for a setting not asked
    for), also kept for :func:`state`. Warns (RuntimeWarning) when JAX has already started,
    since the flags can then no longer take effect.
    """
    if cpu_devices is not None and not (isinstance(cpu_devices, int) and cpu_devices >= 1):
        raise ValueError(f"cpu_devices = {cpu_devices!r} is invalid: must be an integer >= 1 "
                         f"or None")
    started = backends_started()
    notes = {"small_loops": _small_loops(started) if small_loops else "off",
             "reproducible": _reproducible(started) if reproducible else "off",
             "cpu_devices": _cpu_devices(cpu_devices, started) if cpu_devices else "off",
             "wide_vectors": _wide_vectors(started, reproducible) if wide_vectors else "off"}
    late = [k for k, v in notes.items() if "already initialised" in v]
    if late:
        warnings.warn(f"spacejax.xla.configure() was called after JAX started, so "
                      f"{', '.join(late)} cannot take effect: call it before running JAX code, "
                      f"or set XLA_FLAGS before starting Python", RuntimeWarning, stacklevel=2)
    _STATE.clear()
    _STATE.update(notes)
    return dict(notes)


#: programs that compile faster than this are not written to the persistent cache [s]
CACHE_MIN_COMPILE_S = 0.5


def use_compile_cache(path) -> str:
    """Use JAX's persistent compilation cache in the folder ``path`` (created if missing):
    a later process compiling the same program with the same XLA flags loads it instead
    (measured on the 2-core VM: a sweep block 2.4 s -> 0.16 s). Programs compiling in
    under :data:`CACHE_MIN_COMPILE_S` are not stored. Safe to call after JAX started (it is
    a JAX option, not an XLA flag). Returns the absolute path; ValueError if the folder
    cannot be created or written."""
    import jax

    p = os.path.abspath(os.path.expanduser(os.fspath(path)))
    try:
        os.makedirs(p, exist_ok=True)
        ok = os.access(p, os.W_OK | os.X_OK)
    except OSError as e:
        raise ValueError(f"compile cache {path!r}: cannot create it ({e.strerror})") from None
    if not ok:
        raise ValueError(f"compile cache {path!r}: not writable")
    jax.config.update("jax_compilation_cache_dir", p)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", CACHE_MIN_COMPILE_S)
    return p
