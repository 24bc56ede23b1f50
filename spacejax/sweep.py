"""Monte-Carlo fault sweeps: batch rollouts of :class:`Scenarios` in fixed-shape blocks on
every local device, their per-scenario metrics (:class:`SweepResult`), worst cases and
re-simulation.

* :func:`run_sweep` evaluates the scenarios in blocks of ``chunk_size`` with one
  single-device ``jit(vmap(simulate(..., metrics_only=True)))`` per device
  (:mod:`spacejax.blocks`); it compiles once per block shape and device memory does not
  grow with N or the horizon. A
  scenario's own SMFTC initial state (``Scenarios.lam_hat0`` / ``v0``) is applied inside the
  vmap.
* :func:`resimulate` gives full trajectories of chosen scenarios (e.g. the worst).
* :func:`shard_batch` is the ``shard_map`` of the installed JAX with its replication
  check off, for batch code that wants a mesh (the sweep and the tuner no longer do: a
  ``shard_map`` program has other last bits than the single-device one).

Scenario distributions are in :mod:`spacejax.scenarios`, envelopes in
:mod:`spacejax.envelope`, figures in :mod:`spacejax.plots` (their old names stay importable
from here) and the command line in :mod:`spacejax.cli.sweep`, which this module never imports
(``python -m spacejax.sweep`` runs it). See docs/sweeps.md.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import sys
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from . import xla
from .blocks import (LANES, check_threads, compile_for, default_threads, iter_blocks, n_blocks,
                     run_blocks, take_block)
from .controllers import CTC, SMFTC, SMFTCGains, ctc, smftc, with_initial_state
from .io import load_gains, write_csv_columns
from .metrics import OK, STATUS_NAMES, SUCCESS_TOL, SUMMARY_KEYS, Metrics
from .params import RobotParams, paper_robot
from .rollout import check_dtype, n_steps_for, simulate
from .scenarios import ScenarioDistribution, Scenarios, sample_scenarios

try:  # JAX >= 0.6 exports shard_map at the top level
    _shard_map = jax.shard_map
    _SHARD_MAP_CHECK = {"check_vma": False}
except AttributeError:  # pragma: no cover - older JAX
    from jax.experimental.shard_map import shard_map as _shard_map

    _SHARD_MAP_CHECK = {"check_rep": False}

__all__ = [
    "ScenarioDistribution", "Scenarios", "sample_scenarios", "make_controller", "CONTROLLERS",
    "run_sweep", "SweepResult", "resimulate", "load_gains",
    "SUCCESS_TOL", "shard_batch", "SweepInterrupted", "ShortSweepWarning",
]

CONTROLLERS = ("smftc", "smftc-literal", "ctc")
_PERCENTILES = (50, 90, 95, 99)
#: FMA-free code on x86 (see spacejax.xla); kept under its old name
REPRODUCIBLE_XLA_FLAG = xla.REPRODUCIBLE_FLAG


def shard_batch(f, mesh, in_specs, out_specs):
    """``shard_map(f, mesh=mesh, in_specs=..., out_specs=...)`` of the installed JAX
    (``jax.shard_map`` or ``jax.experimental.shard_map``), with its replication check off:
    each device runs ``f`` on its share of the batch."""
    return _shard_map(f, mesh=mesh, in_specs=in_specs, out_specs=out_specs, **_SHARD_MAP_CHECK)


def make_controller(name: str, gains: SMFTCGains | None = None, *, lam_bounds=None):
    """``"smftc"`` (projected lam_hat, the default; ``lam_bounds`` (lo, hi), default
    (0.1, 2.0)), ``"smftc-literal"`` (eq. (20) as printed, lam_bounds=None) or ``"ctc"``
    (computed torque, eq. (37))."""
    if lam_bounds is not None and name != "smftc":
        raise ValueError(f"lam_bounds apply only to the projected smftc, not to {name!r}")
    if name == "smftc":
        return smftc(gains) if lam_bounds is None else smftc(gains, lam_bounds=tuple(lam_bounds))
    if name == "smftc-literal":
        return smftc(gains, lam_bounds=None)
    if name == "ctc":
        if gains is not None:
            raise ValueError("gains apply only to the smftc controllers, not to ctc")
        return ctc()
    raise ValueError(f"controller = {name!r} is invalid: must be one of {', '.join(CONTROLLERS)}")


def _controller_name(controller) -> str:
    if isinstance(controller, SMFTC):
        return "smftc" if controller.lam_bounds is not None else "smftc-literal"
    if isinstance(controller, CTC):
        return "ctc"
    return type(controller).__name__


_COMPILED: dict = {}


def _compiled_sweep(devices, args, *, n_steps, dt, window, lam_band, bounds):
    """``{device: compiled}``: jit(vmap(simulate)) for these argument shapes, compiled
    ahead of time once per device and cached per device (a sweep on two devices after one
    on the first compiles for the second only); args = (controller, nominal, one block).
    The flag is True if anything was compiled."""
    leaves, treedef = jax.tree_util.tree_flatten(args)
    key = (treedef, tuple((np.shape(x), str(x.dtype)) for x in leaves), n_steps, dt, window,
           lam_band, bounds)
    missing = [d for d in devices if (key, d.id) not in _COMPILED]
    if missing:
        local = _batch_fn(n_steps=n_steps, dt=dt, window=window, lam_band=lam_band,
                          bounds=bounds, dtype=args[2].x0.q.dtype, decimate=None)
        for d, c in compile_for(local, args, missing).items():
            _COMPILED[(key, d.id)] = c
    return {d: _COMPILED[(key, d.id)] for d in devices}, bool(missing)


@functools.lru_cache(maxsize=32)
def _batch_fn(*, n_steps, dt, window, lam_band, bounds, dtype, decimate):
    """jit of ``(controller, nominal, lanes) -> vmap(simulate)``, each lane a scenario with
    its own controller initial state: metrics only (decimate None: the sweep) or
    Trajectories (resimulate). Both run in blocks of spacejax.blocks, the same lanes."""
    t_final = n_steps * dt

    def one(sc, controller, nominal):
        controller = with_initial_state(controller, sc.lam_hat0, sc.v0)  # per scenario
        return simulate(sc.robot, controller, sc.fault, sc.reference, t_final=t_final, dt=dt,
                        x0=sc.x0, model=nominal, metrics_only=decimate is None,
                        decimate=decimate or 1, window=window, lam_band=lam_band,
                        bounds=bounds, dtype=dtype)

    return jax.jit(lambda controller, nominal, sc:
                   jax.vmap(one, in_axes=(0, None, None))(sc, controller, nominal))


class ShortSweepWarning(UserWarning):
    """Most fault onsets fall at or after the horizon (see :func:`run_sweep`)."""


class SweepInterrupted(Exception):
    """``run_sweep(should_stop=...)`` stopped after ``done`` of ``n`` scenarios."""

    def __init__(self, done: int, n: int):
        super().__init__(f"sweep stopped after {done} of {n} scenarios")
        self.done, self.n = done, n


def _warn_short(scenarios: Scenarios, t_final: float) -> None:
    """Warn when most scenarios have a fault that starts at or after t_final: a sweep too
    short for its faults (their post-fault metrics then cover no fault)."""
    t = np.asarray(scenarios.fault.t_fault, float)
    lam = np.asarray(scenarios.fault.lam, float)
    faulty = lam < 1.0
    late = np.any(faulty & (t >= float(t_final)), axis=-1)
    if faulty.any() and late.mean() > 0.5:
        import warnings

        warnings.warn(f"{int(late.sum())} of {len(late)} scenarios have a fault onset at or after "
                      f"t_final = {float(t_final):g} s: those faults never act within the run "
                      f"(lengthen t_final or move the onsets earlier)", ShortSweepWarning,
                      stacklevel=3)


def _cast_float(tree, dtype):
    def c(a):
        a = np.asarray(a)
        numeric = np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)
        return a.astype(dtype) if numeric else a

    return jax.tree_util.tree_map(c, tree)


class _Bar:
    """Plain-text progress line on stderr: done/total, percent, scenarios/s, ETA."""

    def __init__(self, stream=None, width=30):
        self.stream = sys.stderr if stream is None else stream
        self.width = width

    def __call__(self, done, total, elapsed):
        frac = done / total if total else 1.0
        fill = int(round(self.width * frac))
        rate = done / elapsed if elapsed > 0 else float("nan")
        eta = (total - done) / rate if rate and rate == rate and rate > 0 else float("nan")
        eta_s = f"{eta:5.0f}s" if eta == eta else "    ?"
        self.stream.write(f"\r[{'#' * fill}{'.' * (self.width - fill)}] {done}/{total} "
                          f"{100 * frac:5.1f}%  {rate:8.1f} scenarios/s  ETA {eta_s}")
        if done >= total:
            self.stream.write("\n")
        self.stream.flush()


def run_sweep(scenarios: Scenarios, controller="smftc", *, t_final: float = 30.0,
              dt: float = 1e-3, chunk_size: int = 256, nominal: RobotParams | None = None,
              progress: bool | Callable = False, devices=None, dtype=None,
              window: float | None = None, lam_band: float = 0.1,
              bounds=(math.pi, 100.0, 1e6), success_tol: float = SUCCESS_TOL,
              store=None, should_stop: Callable | None = None,
              threads: int | None = None) -> "SweepResult":
    """Closed-loop metrics of every scenario.

    Args:
      scenarios: :class:`Scenarios` (e.g. from :func:`sample_scenarios`).
      controller: an :func:`~spacejax.smftc` / :func:`~spacejax.ctc` object or a name in
        ``CONTROLLERS``.
      t_final, dt: horizon and step [s] (as in :func:`~spacejax.simulate`).
      chunk_size: scenarios per single-device call (a block, :mod:`spacejax.blocks`);
        capped at N. Every call runs a multiple of ``spacejax.blocks.LANES`` lanes (the
        block is padded with copies of its last scenario, and the padding dropped), so one
        compilation per device serves all blocks; a free device takes the next block.
      nominal: the model the controller believes (default paper_robot()); the plant is each
        scenario's robot.
      progress: True for a progress line on stderr, or ``callback(done, total, elapsed_s)``.
      devices: devices to run the blocks on (default ``jax.local_devices()``).
      threads: concurrent blocks per device (default: on CPU the cores this process may
        use divided among the devices, else 1): XLA:CPU runs calls on one device
        concurrently, so one CPU device uses every core with one compilation.
      dtype: float dtype of the rollouts (default: float64 with x64, else float32).
      window, lam_band, bounds: passed to simulate().
      success_tol: success = status ok and max over joints of rms_error_last < success_tol.
      store: a :class:`spacejax.store.ChunkStore`: every finished block is written there as
        it completes, and the blocks it already holds (a resumed sweep) are read, not run.
      should_stop: called after every block; when it returns True the sweep stops there
        and raises :class:`SweepInterrupted` (what is done is in ``store``).

    Results do not depend on ``chunk_size`` or on the number of devices, bit for bit, with
    XLA's default (FMA) code generation: every block runs through the same single-device
    program (a ``shard_map`` over a mesh compiled another program, with other last bits,
    which the hard-sign sliding mode amplifies over long runs; see docs/sweeps.md).
    """
    # long by its docstring and argument checks; the block loop is spacejax.blocks
    if not isinstance(scenarios, Scenarios):
        raise ValueError(f"scenarios = {scenarios!r} is invalid: must be Scenarios")
    if isinstance(controller, str):
        controller = make_controller(controller)
    n_steps = n_steps_for(t_final, dt)
    window = min(5.0, float(t_final)) if window is None else float(window)
    if not (isinstance(chunk_size, (int, np.integer)) and chunk_size >= 1):
        raise ValueError(f"chunk_size = {chunk_size!r} is invalid: must be an integer >= 1")
    nominal = paper_robot() if nominal is None else nominal
    dtype = np.dtype(check_dtype(dtype))
    devices = list(jax.local_devices() if devices is None else devices)
    n_dev = len(devices)
    threads = default_threads(devices) if threads is None else check_threads(threads)
    n = len(scenarios)
    if n == 0:
        raise ValueError("scenarios is empty: a sweep needs at least one scenario")
    if not devices:
        raise ValueError("devices = [] is invalid: give at least one device (default: "
                         "jax.local_devices())")
    chunk = min(int(chunk_size), n)
    n_chunks = n_blocks(n, chunk)
    if store is not None and getattr(store, "block", None) not in (None, chunk):
        raise ValueError(f"chunk_size = {chunk} differs from the store's block size "
                         f"{store.block}")

    host = _cast_float(scenarios.numpy(), dtype)
    shared = (_cast_float(controller, dtype), _cast_float(nominal, dtype))
    bar = _Bar() if progress is True else (progress if callable(progress) else None)
    _warn_short(scenarios, t_final)
    t0 = time.perf_counter()
    compiled, fresh = _compiled_sweep(devices, shared + (take_block(host, 0, chunk, n)[0],),
                                      n_steps=n_steps, dt=float(dt), window=window,
                                      lam_band=float(lam_band),
                                      bounds=tuple(float(b) for b in bounds))
    t_compiled = time.perf_counter()
    index = np.asarray(scenarios.index)
    todo = store.missing(n_chunks) if store is not None else list(range(n_chunks))
    outs = {k: store.read(k) for k in range(n_chunks) if k not in todo} if store else {}
    for k in outs:  # a resumed block must hold this sweep's scenarios of that block
        got = store.read_index(k)
        want = index[k * chunk:(k + 1) * chunk]
        if not np.array_equal(got, want):
            from .store import DamagedChunks

            raise DamagedChunks(store.dir, {k: f"holds other scenarios than block {k} "
                                               f"({len(got)} rows, expected {len(want)})"})
    done = sum(len(o.status) for o in outs.values())
    for k, real, out in iter_blocks(compiled, host, n, block=chunk, devices=devices,
                                    shared=shared, threads=threads, which=todo):
        if store is not None:
            store.write(k, out, index[k * chunk:k * chunk + real])
        outs[k] = out
        done += real
        if bar:
            bar(done, n, time.perf_counter() - t_compiled)
        if should_stop is not None and done < n and should_stop():
            raise SweepInterrupted(done, n)
    outs = [outs[k] for k in range(n_chunks)]
    metrics = Metrics(*[np.concatenate([o[i] for o in outs]) for i in range(len(Metrics._fields))])
    t_end = time.perf_counter()
    run_s = max(t_end - t_compiled, 1e-12)
    timing = dict(compile_s=t_compiled - t0, run_s=run_s, total_s=t_end - t0, n_compiles=int(fresh),
                  n_steps=n_steps, scenarios_per_s=n / run_s,
                  scenario_steps_per_s=n * n_steps / run_s)
    config = dict(controller=_controller_name(controller), t_final=float(t_final), dt=float(dt),
                  dtype=dtype.name, chunk_size=chunk, n_chunks=n_chunks, n_devices=n_dev,
                  threads_per_device=threads,
                  devices=[str(d) for d in devices], window=window, lam_band=float(lam_band),
                  bounds=[float(b) for b in bounds], success_tol=float(success_tol))
    return SweepResult(scenarios=scenarios.numpy(), metrics=metrics, timing=timing, config=config)


def _scalar(a):
    """Worse joint of a per-scenario (N,) or (N, 2) metric. NaN means "not applicable"
    (e.g. lam_settling_time of a healthy joint): ignored unless both joints are NaN."""
    a = np.asarray(a, dtype=float)
    if a.ndim == 2:
        a = np.fmax.reduce(a, axis=1)
    return a


def _stats(v):
    v = np.asarray(v, dtype=float)
    fin = v[np.isfinite(v)]
    d = {"n": int(fin.size), "n_nonfinite": int(v.size - fin.size)}
    if fin.size:
        for p, x in zip(_PERCENTILES, np.percentile(fin, _PERCENTILES)):
            d[f"p{p}"] = float(x)
        d["mean"] = float(fin.mean())
        d["max"] = float(fin.max())
    else:
        for p in _PERCENTILES:
            d[f"p{p}"] = None
        d["mean"] = d["max"] = None
    return d


@dataclasses.dataclass
class SweepResult:
    """Per-scenario metrics of a sweep (numpy), its scenarios, timing and configuration.

    Attributes:
      scenarios: :class:`Scenarios` with numpy leaves.
      metrics: :class:`~spacejax.Metrics` of numpy arrays with a leading axis N.
      timing: compile_s, run_s (excluding compilation), total_s, n_compiles, n_steps,
        scenarios_per_s and scenario_steps_per_s (both over run_s).
      config: controller, t_final, dt, dtype, chunk_size, n_devices, ... of the run.
    """

    scenarios: Scenarios
    metrics: Metrics
    timing: dict
    config: dict

    def __len__(self):
        return len(self.scenarios)

    @property
    def status(self) -> np.ndarray:
        return np.asarray(self.metrics.status)

    @property
    def diverged(self) -> np.ndarray:
        return self.status != OK

    @property
    def success(self) -> np.ndarray:
        """Status ok and max over joints of the last-window RMS error < success_tol [rad]."""
        last = _scalar(self.metrics.rms_error_last)
        return (~self.diverged) & (last < self.config.get("success_tol", SUCCESS_TOL))

    def scalar(self, key: str) -> np.ndarray:
        """Metric ``key`` per scenario, the worse joint for per-joint metrics (NaN, "not
        applicable", only where both joints are NaN)."""
        if key not in Metrics._fields:
            raise ValueError(f"key = {key!r} is invalid: must be one of "
                             f"{', '.join(Metrics._fields)}")
        return _scalar(getattr(self.metrics, key))

    def columns(self) -> dict:
        """Scenario parameters, then metrics (per joint ``name_1``, ``name_2``), status,
        status_name, success and max-over-joints ``name_max`` of the summary keys."""
        cols = self.scenarios.columns()
        for name in Metrics._fields:
            a = np.asarray(getattr(self.metrics, name))
            if a.ndim == 2:
                for j in range(a.shape[1]):
                    cols[f"{name}_{j + 1}"] = a[:, j]
            else:
                cols[name] = a
        cols["status_name"] = np.array([STATUS_NAMES.get(int(s), str(int(s))) for s in self.status])
        cols["success"] = self.success
        for k in SUMMARY_KEYS:
            cols[f"{k}_max"] = self.scalar(k)
        return cols

    def to_rows(self, idx=None) -> list[dict]:
        """One dict per scenario (Python scalars) with the keys of :meth:`columns`; all
        scenarios, or those at positions ``idx`` in that order."""
        cols = self.columns()
        idx = range(len(self)) if idx is None else [int(i) for i in np.atleast_1d(idx)]
        conv = lambda v: v.item() if hasattr(v, "item") else v
        return [{k: conv(v[i]) for k, v in cols.items()} for i in idx]

    def write_csv(self, path) -> None:
        """Write :meth:`to_rows` as CSV (floats with full precision, inf as 'inf'),
        atomically, a block of rows at a time (:func:`spacejax.io.write_csv_columns`)."""
        write_csv_columns(path, self.columns())

    def worst(self, k: int = 5, key: str = "rms_error_post") -> np.ndarray:
        """Positions of the ``k`` worst scenarios, worst first: diverged ones (earliest
        ``t_fail`` first), then by ``key`` (worse joint) descending, NaN last; ties keep
        their order."""
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 0:
            raise ValueError(f"k = {k!r} is invalid: must be an integer >= 0")
        v = self.scalar(key)
        rank = np.where(np.isnan(v), -np.inf, v)
        t_fail = np.asarray(self.metrics.t_fail, dtype=float)
        order = np.lexsort((np.arange(len(v)), -rank, t_fail, ~self.diverged))
        return order[:int(k)]

    def summary(self) -> dict:
        """Success rate, counts by status and percentiles of the summary keys.

        Percentiles (p50, p90, p95, p99, mean, max) are over scenarios with status ok and a
        finite value; ``n`` counts those, ``n_diverged`` the diverged scenarios left out
        (whatever their value) and ``n_nonfinite`` the scenarios with status ok whose value
        is not finite (e.g. a NaN "not applicable").
        """
        ok = ~self.diverged
        succ = self.success
        counts = {name: int(np.sum(self.status == code)) for code, name in STATUS_NAMES.items()}
        out = {"n": len(self), "n_success": int(succ.sum()),
               "success_rate": float(succ.mean()) if len(self) else float("nan"),
               "status_counts": counts, "n_diverged": int(self.diverged.sum())}
        for k in SUMMARY_KEYS:
            out[k] = {**_stats(self.scalar(k)[ok]), "n_diverged": int((~ok).sum())}
        return out


def resimulate(scenarios: Scenarios, idx, controller, *, t_final=30.0, dt=1e-3, nominal=None,
               decimate=10, dtype=None, window: float | None = None, lam_band: float = 0.1,
               bounds=(math.pi, 100.0, 1e6), devices=None) -> list:
    """Full (decimated) :class:`~spacejax.Trajectory` of the scenarios at positions ``idx``
    (numpy leaves), in the order of ``idx``.

    They run as a batch through the sweep's executor (:mod:`spacejax.blocks`: blocks of a
    multiple of ``LANES`` lanes, one compilation), with the sweep's casts, so each
    trajectory's metrics equal those :func:`run_sweep` gave that scenario, bit for bit, with
    XLA's default (FMA) code as well as FMA-free (tested). Arguments as in run_sweep and
    simulate(); ``decimate`` must divide the number of steps.
    """
    if not isinstance(scenarios, Scenarios):
        raise ValueError(f"scenarios = {scenarios!r} is invalid: must be Scenarios")
    if isinstance(controller, str):
        controller = make_controller(controller)
    idx = np.atleast_1d(np.asarray(idx))
    idx = idx.astype(np.int64) if idx.size == 0 else idx
    if idx.ndim != 1 or not np.issubdtype(idx.dtype, np.integer) or (
            idx.size and (idx.min() < 0 or idx.max() >= len(scenarios))):
        raise ValueError(f"idx = {idx!r} is invalid: must be integer positions in "
                         f"[0, {len(scenarios)})")
    n_steps = n_steps_for(t_final, dt)
    if not isinstance(decimate, (int, np.integer)) or decimate < 1 or n_steps % decimate:
        raise ValueError(f"decimate = {decimate!r} is invalid: must be a positive integer "
                         f"dividing the number of steps ({n_steps})")
    if idx.size == 0:
        return []
    window = min(5.0, float(t_final)) if window is None else float(window)
    nominal = paper_robot() if nominal is None else nominal
    dtype = np.dtype(check_dtype(dtype))
    fn = _batch_fn(n_steps=n_steps, dt=float(dt), window=window, lam_band=float(lam_band),
                   bounds=tuple(float(b) for b in bounds), dtype=dtype, decimate=int(decimate))
    host = _cast_float(scenarios.take(idx), dtype)
    shared = (_cast_float(controller, dtype), _cast_float(nominal, dtype))
    devices = list(jax.local_devices() if devices is None else devices)
    out = run_blocks(fn, host, len(idx), block=LANES, devices=devices, shared=shared,
                     threads=default_threads(devices))
    return [jax.tree_util.tree_map(lambda a: a[j], out) for j in range(len(idx))]


_MOVED = {"main": "spacejax.cli.sweep.main", "envelope_grid": "spacejax.envelope_grid",
          "EnvelopeGrid": "spacejax.EnvelopeGrid"}  # gone from here: no import circles


def __getattr__(name):  # old import paths of the sweep figures: spacejax.sweep.figure_*
    if name in ("figure_histograms", "figure_envelope", "figure_worst"):
        from . import plots

        return getattr(plots, name)
    if name in _MOVED:
        raise AttributeError(f"spacejax.sweep.{name} has moved: use {_MOVED[name]}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


if __name__ == "__main__":  # python -m spacejax.sweep: the library module never imports its CLI
    from spacejax.cli.common import run_main
    from spacejax.cli.sweep import PROG, main

    sys.exit(run_main(PROG, main))
