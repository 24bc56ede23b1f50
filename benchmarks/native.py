"""Optional native-code (C) reference of the closed loop, next to the NumPy baselines.

Two kernels, selected by ``kernel=``:

* ``"scalar"`` (default): ``benchmarks/native/closed_loop.c``, one scenario at a time, libm
  sin/cos/tanh, no FMA contraction: agrees with NumPy to a few ulps per step;
* ``"batch"``: ``benchmarks/native/closed_loop_batch.c``, the same model, discretisation and
  metrics written for SIMD (lanes of ``lanes(dtype)`` scenarios in structure-of-arrays
  layout, branch-free step, polynomial sin/cos/tanh, FMA contraction allowed, built with
  ``-march=native -fopenmp-simd``): the fast native reference. Its float64 metrics agree
  with the scalar kernel to ~1e-13 relative for CTC and the smooth-sign SMFTC (the hard
  sign can follow a different chattering path after a last-bit difference, see
  tests/test_native.py), and a scenario's metrics are bitwise independent of its lane,
  of the batch size and of the thread count.

``benchmarks/native/closed_loop.c`` is a C99 port of :func:`benchmarks.baselines.rollout_vectorised`
(same model, same discretisation: controller sampled every dt with zero-order hold, its
memory by forward Euler, one classical RK4 plant step per dt with Lambda(t) at the stage
times, the left-point metrics of ``baselines._Metrics`` with freeze-on-divergence). It is
written from the model, not from spacejax's JAX code, and it needs no JAX.

Each shared library is built on first use with the system C compiler (``$CC`` if set, else
``cc``, ``gcc`` or ``clang`` from the PATH) into ``benchmarks/native/build/`` (keyed by a
hash of the source, the shared header ``closed_loop_common.h``, the compiler and the
flags, so an edited source or header is rebuilt), and loaded
with :mod:`ctypes`. Nothing here raises at import: :func:`available` says whether the
library can be built and loaded, :func:`unavailable_reason` why not.

Inputs are those of ``rollout_vectorised``: a scenario dict from
:func:`benchmarks.baselines.scenario_arrays` and a controller dict from
:func:`benchmarks.baselines.controller_dict` (plus the controller's robot model as a dict of
``baselines.ROBOT_FIELDS``). The output is the same dict of metric arrays.
"""

from __future__ import annotations

import ctypes
import hashlib
import math
import os
import shutil
import statistics
import subprocess
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from . import baselines as bl

HERE = Path(__file__).resolve().parent / "native"
SOURCE = HERE / "closed_loop.c"
SOURCE_BATCH = HERE / "closed_loop_batch.c"
HEADERS = (HERE / "closed_loop_common.h",)  # included by both kernels
BUILD_DIR = HERE / "build"
KERNELS = ("scalar", "batch")

# flat layout of closed_loop.c (checked against cl_layout_* when the library is loaded)
NS, NC, NM, NO = 31, 19, 27, 5
_SIGNS = {"hard": 0, "ste": 0, "tanh": 1, "sat": 2}  # "ste": the true sign forward
_PER_JOINT = bl.METRIC_FIELDS[:12]  # two columns each, in this order
_DTYPES = {"float64": (np.float64, ctypes.c_double, "f64"),
           "float32": (np.float32, ctypes.c_float, "f32")}

BASE_FLAGS = ["-std=c99", "-O3", "-fPIC", "-shared", "-pthread",
              # no contraction into FMA (NumPy rounds every operation), no -ffast-math
              # (the divergence checks need NaN/inf); errno is never read
              "-ffp-contract=off", "-fno-math-errno"]
ARCH_FLAGS = ["-march=native"]
# the batch kernel: FMA contraction allowed (still no -ffast-math: NaN/inf checks, and the
# polynomial range reduction needs IEEE rounding); `#pragma omp simd` needs -fopenmp-simd
BATCH_FLAGS = ["-std=c99", "-O3", "-fPIC", "-shared", "-pthread", "-ffp-contract=fast",
               "-fno-math-errno", "-fopenmp-simd"]
# tried in order: full-width AVX-512 (gcc prefers 256-bit vectors on some AVX-512 CPUs by
# default), native, portable
BATCH_ARCH_FLAGS = (["-march=native", "-mprefer-vector-width=512"], ["-march=native"], [])

_lock = threading.Lock()
_libs: dict = {}  # (kernel, tag) -> (rollout fn, lanes, math fn), or the Exception of the failure


def compiler() -> str | None:
    """Path of the C compiler that would be used, or None."""
    cc = os.environ.get("CC")
    if cc:
        found = shutil.which(cc)
        if found:
            return found
    for name in ("cc", "gcc", "clang"):
        found = shutil.which(name)
        if found:
            return found
    return None


def _check_kernel(kernel):
    if kernel not in KERNELS:
        raise ValueError(f"kernel = {kernel!r} is invalid: must be one of {list(KERNELS)}")


def _build(tag: str, kernel: str = "scalar") -> Path:
    cc = compiler()
    if cc is None:
        raise RuntimeError("no C compiler found ($CC, cc, gcc or clang on the PATH)")
    source, base, archs, stem = ((SOURCE, BASE_FLAGS, (ARCH_FLAGS, []), "closed_loop")
                                 if kernel == "scalar" else
                                 (SOURCE_BATCH, BATCH_FLAGS, BATCH_ARCH_FLAGS, "closed_loop_batch"))
    if not source.is_file():
        raise RuntimeError(f"source {source} is missing")
    defs = ["-DCL_FLOAT"] if tag == "f32" else []
    src = source.read_bytes() + b"".join(h.read_bytes() for h in HEADERS)  # the build key
    errors = []
    for arch in archs:  # retry with fewer flags if the compiler rejects them
        flags = base + arch + defs
        key = hashlib.sha256(src + "\0".join([cc] + flags).encode()).hexdigest()[:16]
        lib = BUILD_DIR / f"{stem}_{tag}_{key}.so"
        if lib.is_file():
            return lib
        BUILD_DIR.mkdir(parents=True, exist_ok=True)
        gi = BUILD_DIR / ".gitignore"
        if not gi.exists():
            gi.write_text("*\n")
        fd, tmp = tempfile.mkstemp(suffix=".so", prefix=f".{lib.stem}-", dir=BUILD_DIR)
        os.close(fd)
        try:
            cp = subprocess.run([cc, *flags, "-o", tmp, str(source), "-lm"],
                                capture_output=True, text=True, timeout=120)
            if cp.returncode == 0:
                os.replace(tmp, lib)  # atomic: concurrent builders do not clash
                for stale in BUILD_DIR.glob(f"{stem}_{tag}_*.so"):  # older sources / flags
                    if stale != lib:
                        try:
                            stale.unlink()
                        except OSError:
                            pass
                return lib
            errors.append(f"{cc} {' '.join(flags)}: {cp.stderr.strip()[-2000:]}")
        except (OSError, subprocess.SubprocessError) as e:
            errors.append(f"{cc}: {type(e).__name__}: {e}")
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
    raise RuntimeError(f"building {source.name} failed:\n" + "\n".join(errors))


def _open(tag: str, kernel: str):
    """(rollout fn, lanes, math fn or None) of a freshly built and loaded library."""
    lib = ctypes.CDLL(str(_build(tag, kernel)))
    real = ctypes.c_double if tag == "f64" else ctypes.c_float
    batch = kernel == "batch"
    layout = getattr(lib, f"clb_layout_{tag}" if batch else f"cl_layout_{tag}")
    layout.argtypes, layout.restype = [ctypes.POINTER(ctypes.c_int)], ctypes.c_int
    lay = (ctypes.c_int * 6)()
    layout(lay)
    got, want = tuple(lay)[:5], (NS, NC, NM, NO, ctypes.sizeof(real))
    if got != want or (batch and lay[5] < 1):
        raise RuntimeError(f"layout of the library {tuple(lay)} != {want} expected")
    fn = getattr(lib, f"rollout_batch_{tag}" if batch else f"rollout_{tag}")
    p = ctypes.POINTER(real)
    fn.argtypes = [p, ctypes.c_int, p, p, real, real, ctypes.c_int, p, ctypes.c_int, p]
    fn.restype = ctypes.c_int
    math_fn = None
    if batch:
        math_fn = getattr(lib, f"clb_math_{tag}")
        math_fn.argtypes = [ctypes.c_int, p, ctypes.c_int, p]
        math_fn.restype = ctypes.c_int
    return fn, (int(lay[5]) if batch else 1), math_fn


def _load_all(tag: str, kernel: str = "scalar"):
    """(rollout fn, lanes, math fn) for "f64" / "f32" and a kernel (built and loaded once)."""
    with _lock:
        got = _libs.get((kernel, tag))
        if got is None:
            try:
                got = _open(tag, kernel)
            except Exception as e:  # remembered: available() reports it
                got = e
            _libs[(kernel, tag)] = got
    if isinstance(got, Exception):
        raise RuntimeError(f"native closed loop ({kernel} kernel) unavailable: {got}") from got
    return got


def _load(tag: str, kernel: str = "scalar"):
    """The ctypes rollout function for "f64" / "f32" (built and loaded once)."""
    return _load_all(tag, kernel)[0]


def available(dtype: str = "float64", kernel: str = "scalar") -> bool:
    """True when the library of ``kernel`` ("scalar" or "batch") for ``dtype`` builds and
    loads (it is built now if needed). Never raises; :func:`unavailable_reason` gives the
    reason when False."""
    if kernel not in KERNELS or dtype not in _DTYPES:
        return False
    try:
        _load(_DTYPES[dtype][2], kernel)
        return True
    except Exception:
        return False


def unavailable_reason(dtype: str = "float64", kernel: str = "scalar") -> str:
    """'' when :func:`available`, else why not."""
    if dtype not in _DTYPES:
        return f"dtype = {dtype!r} is invalid: must be one of {sorted(_DTYPES)}"
    if kernel not in KERNELS:
        return f"kernel = {kernel!r} is invalid: must be one of {list(KERNELS)}"
    if available(dtype, kernel):
        return ""
    return str(_libs.get((kernel, _DTYPES[dtype][2]), "no C compiler found"))


def lanes(dtype: str = "float64") -> int:
    """Scenarios per SIMD group of the batch kernel (CLB_W of closed_loop_batch.c): batches
    that are a multiple of it leave no padding lanes. Raises RuntimeError if unavailable."""
    if dtype not in _DTYPES:
        raise ValueError(f"dtype = {dtype!r} is invalid: must be one of {sorted(_DTYPES)}")
    return _load_all(_DTYPES[dtype][2], "batch")[1]


def batch_math(which: str, x, dtype: str = "float64") -> np.ndarray:
    """The batch kernel's own polynomial ``which`` = "sin", "cos" or "tanh", elementwise
    (for accuracy tests)."""
    names = {"sin": 0, "cos": 1, "tanh": 2}
    if which not in names:
        raise ValueError(f"which = {which!r} is invalid: must be one of {list(names)}")
    if dtype not in _DTYPES:
        raise ValueError(f"dtype = {dtype!r} is invalid: must be one of {sorted(_DTYPES)}")
    np_t, c_t, tag = _DTYPES[dtype]
    fn = _load_all(tag, "batch")[2]
    xa = np.ascontiguousarray(np.asarray(x, dtype=np_t).ravel())
    out = np.empty_like(xa)
    p = lambda a: a.ctypes.data_as(ctypes.POINTER(c_t))
    if fn(names[which], p(xa), xa.size, p(out)) != 0:
        raise ValueError("closed_loop_batch.c rejected the inputs")
    return out.reshape(np.shape(x))


# --------------------------------------------------------------------------------------
# packing
# --------------------------------------------------------------------------------------

def _arr(sc, key, shape, n):
    if key not in sc:
        raise ValueError(f"scenario dict lacks {key!r} (build it with baselines.scenario_arrays)")
    a = np.asarray(sc[key], dtype=np.float64)
    if a.shape != (n,) + shape:
        raise ValueError(f"scenario {key!r} has shape {a.shape}, expected {(n,) + shape}")
    return a


def pack_scenarios(sc: dict) -> np.ndarray:
    """(n, NS) float64 rows in closed_loop.c's layout."""
    if not isinstance(sc, dict) or "q0" not in sc or "robot" not in sc:
        raise ValueError("sc must be a scenario dict from baselines.scenario_arrays "
                         "(keys robot, t_fault, lam, ramp, amplitude, omega, phase, offset, q0, qd0)")
    q0 = np.asarray(sc["q0"])
    if q0.ndim != 2 or q0.shape[1] != 3:
        raise ValueError(f"scenario 'q0' has shape {q0.shape}, expected (n, 3)")
    n = q0.shape[0]
    rob = sc["robot"]
    missing = [k for k in bl.ROBOT_FIELDS if k not in rob]
    if missing:
        raise ValueError(f"scenario robot lacks {missing}")
    cols = [np.broadcast_to(np.asarray(rob[k], dtype=np.float64), (n,))[:, None]
            for k in bl.ROBOT_FIELDS]
    cols += [_arr(sc, k, (2,), n) for k in ("t_fault", "lam", "ramp", "amplitude", "omega",
                                             "phase", "offset")]
    cols += [_arr(sc, "q0", (3,), n), _arr(sc, "qd0", (3,), n)]
    out = np.ascontiguousarray(np.concatenate(cols, axis=1))
    assert out.shape == (n, NS)
    return out


def pack_controller(ctrl: dict) -> np.ndarray:
    """(NC,) float64 in closed_loop.c's layout, from baselines.controller_dict."""
    if not isinstance(ctrl, dict) or "kind" not in ctrl:
        raise ValueError("ctrl must be a dict from baselines.controller_dict")
    c = np.zeros(NC)
    kind = ctrl["kind"]

    def num(k, shape=()):
        if k not in ctrl:
            raise ValueError(f"{kind} controller dict lacks {k!r}")
        a = np.asarray(ctrl[k], dtype=np.float64)
        if a.shape != shape:
            raise ValueError(f"controller {k!r} has shape {a.shape}, expected {shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"controller {k!r} = {ctrl[k]!r} is not finite")
        return a

    if kind == "smftc":
        c[0] = 0
        c[1:8] = [num(k) for k in ("k11", "k12", "k21", "k22", "alpha", "Gamma", "eps")]
        c[8:10], c[10:12] = num("v0", (2,)), num("lam_hat0", (2,))
        if np.any(c[10:12] == 0):
            raise ValueError(f"lam_hat0 = {ctrl['lam_hat0']!r} must be nonzero (tau divides by it)")
        b = ctrl.get("lam_bounds")
        if b is not None:
            lo, hi = (float(x) for x in b)
            if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
                raise ValueError(f"lam_bounds = {b!r} must be finite (lo, hi) with lo <= hi")
            c[12:15] = 1.0, lo, hi
        sign = ctrl.get("sign", "hard")
        if sign not in _SIGNS:
            raise ValueError(f"sign = {sign!r} is invalid: must be one of {sorted(_SIGNS)}")
        c[15] = _SIGNS[sign]
        width = float(ctrl.get("sign_width", 1.0))
        if sign in ("tanh", "sat") and not (width > 0 and math.isfinite(width)):
            raise ValueError(f"sign_width = {width!r} must be positive and finite")
        c[16] = width
    elif kind == "ctc":
        c[0] = 1
        c[17], c[18] = num("kp"), num("kv")
    else:
        raise ValueError(f"kind = {kind!r} is invalid: must be 'smftc' or 'ctc'")
    return c


def pack_model(model: dict) -> np.ndarray:
    if not isinstance(model, dict):
        raise ValueError("model must be a dict of baselines.ROBOT_FIELDS (floats)")
    missing = [k for k in bl.ROBOT_FIELDS if k not in model]
    if missing:
        raise ValueError(f"model lacks {missing}")
    out = np.array([float(np.asarray(model[k]).reshape(())) for k in bl.ROBOT_FIELDS])
    if not np.all(np.isfinite(out)):
        raise ValueError(f"model has non-finite fields: {model!r}")
    return out


def unpack_metrics(m: np.ndarray) -> dict:
    """(n, NM) rows -> the dict of rollout_vectorised (per-joint (n, 2), else (n,))."""
    out = {k: m[:, 2 * i:2 * i + 2].copy() for i, k in enumerate(_PER_JOINT)}
    out["max_momentum"] = m[:, 24].copy()
    out["status"] = m[:, 25].astype(np.int64)
    out["t_fail"] = m[:, 26].copy()
    return out


def _prepare(sc, ctrl, model, t_final, dt, threads, dtype, window, lam_band, bounds):
    if dtype not in _DTYPES:
        raise ValueError(f"dtype = {dtype!r} is invalid: must be one of {sorted(_DTYPES)}")
    if isinstance(threads, bool) or not isinstance(threads, (int, np.integer)) or threads < 1:
        raise ValueError(f"threads = {threads!r} must be a positive integer")
    try:
        t_final, dt = float(t_final), float(dt)
    except (TypeError, ValueError):
        raise ValueError(f"t_final = {t_final!r} and dt = {dt!r} must be numbers") from None
    if not (dt > 0 and math.isfinite(dt) and t_final > 0 and math.isfinite(t_final)):
        raise ValueError(f"t_final = {t_final!r} and dt = {dt!r} must be positive and finite")
    n_steps = bl._check_grid(t_final, dt)
    if n_steps > 2**31 - 1:
        raise ValueError(f"t_final / dt = {n_steps} steps is too many")
    window = min(5.0, t_final) if window is None else float(window)
    if len(bounds) != 3:
        raise ValueError(f"bounds = {bounds!r} must be (e_max, qd_max, tau_max)")
    opts = np.array([window, float(lam_band), *(float(b) for b in bounds)])
    np_t, c_t, tag = _DTYPES[dtype]
    scen = pack_scenarios(sc)
    if scen.shape[0] > 2**31 - 1:
        raise ValueError("too many scenarios")
    cast = lambda a: np.ascontiguousarray(a, dtype=np_t)
    return (cast(scen), cast(pack_controller(ctrl)), cast(pack_model(model)), cast(opts),
            t_final, dt, n_steps, int(threads), np_t, c_t, tag)


def _call(fn, scen, cvec, mvec, opts, t_final, dt, n_steps, threads, np_t, c_t):
    n = scen.shape[0]
    out = np.empty((n, NM), dtype=np_t)
    p = lambda a: a.ctypes.data_as(ctypes.POINTER(c_t))
    rc = fn(p(scen), n, p(cvec), p(mvec), t_final, dt, n_steps, p(opts), threads, p(out))
    if rc != 0:
        raise ValueError(f"the native closed loop rejected the inputs (code {rc})")
    return out


def rollout_native(sc: dict, ctrl: dict, model: dict, *, t_final, dt, threads=1,
                   dtype="float64", window=None, lam_band=0.1,
                   bounds=(math.pi, 100.0, 1e6), kernel="scalar") -> dict:
    """Fixed-step closed loop of the batch in C; same inputs, defaults and output as
    :func:`benchmarks.baselines.rollout_vectorised`: a dict of baselines.METRIC_FIELDS,
    per-joint metrics (n, 2), max_momentum and t_fail (n,) in ``dtype``, status (n,) int64
    (0 ok, 1 non-finite, 2 out of bounds). ``threads``: POSIX threads over the scenarios
    (the results do not depend on it). ``dtype``: "float64" or "float32" (all arithmetic
    in that precision). ``kernel``: "scalar" (closed_loop.c) or "batch" (closed_loop_batch.c,
    SIMD lanes, threads over groups of :func:`lanes` scenarios). Raises ValueError for bad
    inputs and RuntimeError when the library cannot be built (see :func:`available`)."""
    _check_kernel(kernel)
    args = _prepare(sc, ctrl, model, t_final, dt, threads, dtype, window, lam_band, bounds)
    *a, tag = args
    return unpack_metrics(_call(_load(tag, kernel), *a))


def time_native(sc: dict, ctrl: dict, model: dict, *, t_final, dt, threads=1, dtype="float64",
                repeats=3, kernel="scalar", **kw) -> float:
    """Scenario-steps per second, n * n_steps / wall, of :func:`rollout_native` (median
    wall over ``repeats`` calls; building and packing are outside the timing); ``kernel``
    as there."""
    _check_kernel(kernel)
    if isinstance(repeats, bool) or not isinstance(repeats, (int, np.integer)) or repeats < 1:
        raise ValueError(f"repeats = {repeats!r} must be a positive integer")
    unknown = set(kw) - {"window", "lam_band", "bounds"}
    if unknown:
        raise ValueError(f"unknown arguments {sorted(unknown)}")
    args = _prepare(sc, ctrl, model, t_final, dt, threads, dtype, kw.get("window"),
                    kw.get("lam_band", 0.1), kw.get("bounds", (math.pi, 100.0, 1e6)))
    *a, tag = args
    fn = _load(tag, kernel)
    n, n_steps = a[0].shape[0], a[6]
    if n == 0:
        raise ValueError("no scenarios to time")
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        _call(fn, *a)
        times.append(time.perf_counter() - t0)
    return n * n_steps / statistics.median(times)
