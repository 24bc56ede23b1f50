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


#: the test files that take longest (``--durations``, 2026-12-21), run first: with
#: ``--dist loadfile`` the workers take files in collection order, so the long files start
#: early and the short ones fill in at the end, instead of one worker finishing alone
_LONG_FIRST = ("test_sweep.py", "test_tuner.py", "test_blocks.py", "test_derivative_cost.py",
               "test_tuning.py", "test_benchmarks.py", "test_integrity.py", "test_shards.py",
               "test_docs.py", "test_xla.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(_LONG_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable within a file
