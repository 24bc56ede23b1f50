import atexit
import os
import shutil
import tempfile

# One persistent JAX compilation cache for the whole test session (this process and every
# command line the tests start, which inherit the environment): a program that another
# process of the same session already compiled, with the same XLA flags, is loaded instead
# of compiled again (spacejax's --compile-cache, tested in test_sweep.py to change no
# result). A fresh folder per session, removed at the end, so CI's fresh clone and a
# developer's run behave alike and nothing is reused across sessions. Measured on the
# 2-core VM: three CLI-heavy slow tests 219 -> 154 s of CPU. A JAX_COMPILATION_CACHE_DIR
# of the user's own is kept; SPACEJAX_TEST_COMPILE_CACHE=0 turns the session cache off.
# Tests whose claim depends on compiling (Ctrl-C during compilation, the --compile-cache
# option itself) start their commands without these two variables (CACHE_ENV).
CACHE_ENV = ("JAX_COMPILATION_CACHE_DIR", "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS")
if os.environ.get("SPACEJAX_TEST_COMPILE_CACHE", "1") != "0" and CACHE_ENV[0] not in os.environ:
    _cache = tempfile.mkdtemp(prefix="spacejax-test-jax-cache-")
    atexit.register(shutil.rmtree, _cache, ignore_errors=True)
    os.environ[CACHE_ENV[0]] = _cache
    os.environ.setdefault(CACHE_ENV[1], "0.5")  # spacejax.xla.CACHE_MIN_COMPILE_S

import jax  # noqa: E402  (after the cache settings, which JAX reads when imported)

# Physics checks run in float64; float32 paths are exercised with explicit dtypes.
jax.config.update("jax_enable_x64", True)
