"""JAX-side helpers shared by the benchmark runner and its worker subprocesses.

Everything that touches spacejax lives here: the batched engines (``spacejax.run_sweep``,
or ``jit(vmap(simulate))``) and the conversions to the NumPy baselines.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time

import numpy as np

import jax
import jax.numpy as jnp

from spacejax import ctc, paper_robot, simulate, smftc
from spacejax.controllers import CTC, SMFTC, SMFTCGains

from spacejax import Scenarios, run_sweep, sample_scenarios
from spacejax.blocks import padded_lanes

from . import baselines

GAIN_NAMES = tuple(f.name for f in dataclasses.fields(SMFTCGains))


def make_controller(name: str, *, sign="hard"):
    """"smftc" (paper gains, projected lam_hat) or "ctc" (kp 10, kv 6)."""
    if name == "smftc":
        return smftc(sign=sign)
    if name == "ctc":
        return ctc()
    raise ValueError(f"controller = {name!r} is invalid: must be 'smftc' or 'ctc'")


# --------------------------------------------------------------------------------------
# scenarios
# --------------------------------------------------------------------------------------

def sample(seed: int, n: int) -> Scenarios:
    """n scenarios of the default ScenarioDistribution (numpy leaves)."""
    return sample_scenarios(seed, n)


def head(scenarios: Scenarios, n: int) -> Scenarios:
    """The first ``n`` scenarios."""
    return scenarios.take(slice(0, int(n)))


def scale_onsets(scenarios: Scenarios, t_final: float, nominal_horizon: float = 30.0) -> Scenarios:
    """Shrink fault onsets and ramps by t_final / nominal_horizon when the horizon is
    shorter than the distribution's 30 s, so that short (quick/smoke) runs still see the
    faults and a post-fault loss is not identically zero."""
    if t_final >= nominal_horizon:
        return scenarios
    f = t_final / nominal_horizon
    fault = dataclasses.replace(scenarios.fault, t_fault=np.asarray(scenarios.fault.t_fault) * f,
                                ramp=np.asarray(scenarios.fault.ramp) * f)
    return dataclasses.replace(scenarios, fault=fault)


def to_baseline(scenarios: Scenarios) -> dict:
    """The scenarios as baselines.scenario_arrays (NumPy, float64); the baselines take no
    per-scenario controller initial state (lam_hat0 / v0 must be None)."""
    if scenarios.lam_hat0 is not None or scenarios.v0 is not None:
        raise ValueError("scenarios.lam_hat0 / v0 are set: the NumPy baselines use the "
                         "controller's own initial state (accepted: None)")
    s = scenarios.numpy()
    return baselines.scenario_arrays(
        {k: np.asarray(getattr(s.robot, k)) for k in baselines.ROBOT_FIELDS},
        (s.fault.t_fault, s.fault.lam, s.fault.ramp),
        (s.reference.amplitude, s.reference.omega, s.reference.phase, s.reference.offset),
        s.x0.q, s.x0.qd)


def controller_to_baseline(c) -> dict:
    f = lambda a: np.asarray(a, dtype=np.float64)
    if isinstance(c, SMFTC):
        g = {k: float(getattr(c.gains, k)) for k in GAIN_NAMES}
        return baselines.controller_dict(
            "smftc", **g, v0=f(c.v0), lam_hat0=f(c.lam_hat0),
            lam_bounds=None if c.lam_bounds is None else tuple(float(x) for x in c.lam_bounds),
            sign=c.sign, sign_width=float(c.sign_width))
    if isinstance(c, CTC):
        return baselines.controller_dict("ctc", kp=float(c.kp), kv=float(c.kv))
    raise ValueError(f"controller {c!r}: not SMFTC or CTC")


def model_to_baseline(robot=None) -> dict:
    robot = paper_robot() if robot is None else robot
    return {k: float(getattr(robot, k)) for k in baselines.ROBOT_FIELDS}


# --------------------------------------------------------------------------------------
# batched rollouts
# --------------------------------------------------------------------------------------

@functools.lru_cache(maxsize=None)
def _vmapped(n_steps, dt, dtype_name):
    """jit(vmap(simulate)) over scenarios; the controller is an (unbatched) argument, so
    one compiled function serves every controller of the same structure."""
    nominal = paper_robot()
    t_final = n_steps * dt

    def one(controller, robot, fault, reference, x0):
        return simulate(robot, controller, fault, reference, t_final=t_final, dt=dt, x0=x0,
                        model=nominal, metrics_only=True, dtype=dtype_name)

    return jax.jit(jax.vmap(one, in_axes=(None, 0, 0, 0, 0)))


def _as_dtype(tree, dtype):
    def c(a):
        a = np.asarray(a)
        return jnp.asarray(a, dtype) if np.issubdtype(a.dtype, np.floating) else jnp.asarray(a)

    return jax.tree_util.tree_map(c, tree)


def plant_args(scenarios: Scenarios, dtype):
    """(robot, fault, reference, x0) of ``scenarios`` as JAX arrays, floats in ``dtype``."""
    return _as_dtype((scenarios.robot, scenarios.fault, scenarios.reference, scenarios.x0), dtype)


class Engine:
    """Metrics-only batched rollout of a fixed batch: ``engine()`` runs it once and returns
    the metrics as numpy arrays (after the computation finished).

    kind "sweep": spacejax.sweep.run_sweep on the first ``devices`` local devices, one
    thread each, the batch cut into one block per device (it caches its compiled block;
    a single block would keep all but one device idle); kind "vmap":
    jax.jit(jax.vmap(simulate)) on one device. "auto": sweep.
    ``warm_up()`` makes the first call and sets ``compile_s`` (sweep: its AOT compile;
    vmap: tracing + lowering + XLA compile durations from jax.monitoring).
    """

    def __init__(self, scenarios: Scenarios, controller, *, t_final, dt, dtype,
                 devices=None, kind="auto"):
        self.kind = "sweep" if kind == "auto" else kind
        self.n, self.dt, self.t_final = len(scenarios), dt, t_final
        self.dtype = jnp.dtype(dtype)
        devs = jax.local_devices()
        self.devices = devs if devices is None else devs[:devices]
        if self.kind == "sweep":
            chunk = padded_lanes(-(-self.n // len(self.devices)))
            self._call = lambda: run_sweep(scenarios, controller, t_final=t_final, dt=dt,
                                           chunk_size=chunk, devices=self.devices,
                                           dtype=self.dtype.name, threads=1)
        elif self.kind == "vmap":
            if len(self.devices) != 1:
                raise ValueError("the vmap engine runs on one device (use the sweep engine)")
            if scenarios.lam_hat0 is not None or scenarios.v0 is not None:
                raise ValueError("scenarios.lam_hat0 / v0 are set: the vmap engine uses the "
                                 "controller's own initial state (accepted: None; or use the "
                                 "sweep engine)")
            f = _vmapped(int(round(t_final / dt)), float(dt), self.dtype.name)
            args = (_as_dtype(controller, self.dtype), *plant_args(scenarios, self.dtype))
            self._call = lambda: f(*args)
        else:
            raise ValueError(f"engine kind = {kind!r} is invalid: must be auto, sweep or vmap")

    def __call__(self):
        out = self._call()
        if self.kind == "sweep":
            self.last_timing = out.timing
            return out.metrics  # numpy arrays: already waited for
        out = jax.block_until_ready(out)
        return jax.tree_util.tree_map(np.asarray, out)

    def warm_up(self):
        with CompileCounter() as cc:
            t0 = time.perf_counter()
            m = self()
            self.first_call_s = time.perf_counter() - t0
        self.compile_s = (float(self.last_timing["compile_s"]) if self.kind == "sweep"
                          else cc.seconds)
        self.n_compiles = cc.n_backend
        return m


def time_repeats(fn, repeats: int):
    """Wall times [s] of ``repeats`` calls of ``fn`` (which must block on its outputs)."""
    out = []
    for _ in range(max(1, int(repeats))):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def metrics_dict(m) -> dict:
    return {k: np.asarray(getattr(m, k)) for k in m._fields}


# --------------------------------------------------------------------------------------
# gradient of a tuning-like loss
# --------------------------------------------------------------------------------------

def tuning_loss_fn(scenarios: Scenarios, *, t_final, dt, checkpoint=None, dtype=jnp.float64,
                   sign="tanh", sign_width=0.05):
    """Local stand-in loss (used when the tuning package has no loss):
    loss(log_gains (7,)) = mean over scenarios of the post-fault ITAE summed over joints,
    SMFTC with a smooth sign (the hard sign's gradient is zero almost everywhere)."""
    nominal = paper_robot()
    robot, fault, reference, x0 = plant_args(scenarios, dtype)
    base = smftc(sign=sign, sign_width=sign_width)

    def loss(log_g):
        g = SMFTCGains(**{k: jnp.exp(log_g[i]) for i, k in enumerate(GAIN_NAMES)})
        c = dataclasses.replace(base, gains=g)

        def one(r, f, ref, x):
            m = simulate(r, c, f, ref, t_final=t_final, dt=dt, x0=x, model=nominal,
                         metrics_only=True, checkpoint=checkpoint, dtype=dtype)
            return jnp.sum(m.itae_post)

        return jnp.mean(jax.vmap(one)(robot, fault, reference, x0))

    g0 = smftc().gains
    p0 = jnp.log(jnp.asarray([float(getattr(g0, k)) for k in GAIN_NAMES], dtype))
    return loss, p0


def forward_mode_value_and_grad(loss):
    """(value, gradient) by forward mode: one JVP per parameter, vmapped (= jacfwd)."""

    def vg(p):
        basis = jnp.eye(p.shape[0], dtype=p.dtype)
        vals, tans = jax.vmap(lambda v: jax.jvp(loss, (p,), (v,)))(basis)
        return vals[0], tans

    return vg


def _tuning_loss():
    try:
        from tuning.loss import LossWeights, RolloutSpec, batch_fn
        from tuning.params import DELTA_FLOOR, from_gains
    except ImportError:
        return None
    return LossWeights, RolloutSpec, batch_fn, DELTA_FLOOR, from_gains


class LossProgram:
    """One jitted evaluation of a tuning-like loss on a batch, in ``mode`` "forward" (value
    only), "reverse" (value_and_grad, ``simulate(checkpoint=K)``) or "forward_mode" (one
    JVP per parameter, i.e. jacfwd).

    source "tuning": the tuning package's loss (``tuning.loss.batch_fn``: weighted
    post-fault ITAE, lam_hat error, effort and chattering, tanh sign of width 0.05,
    per-scenario gradients w.r.t. its 8 constrained parameters); "local": mean post-fault
    ITAE w.r.t. the 7 log-gains (:func:`tuning_loss_fn`); "auto": tuning when importable.

    ``fn(*args(shift))`` evaluates at parameters shifted by ``shift`` (new values, same
    shapes); ``summary(out)`` gives (loss value, gradient (n_params,) or None).
    """

    def __init__(self, scenarios: Scenarios, *, mode, t_final, dt, checkpoint=None, dtype="float64",
                 source="auto"):
        if mode not in ("forward", "reverse", "forward_mode"):
            raise ValueError(f"mode = {mode!r} is invalid")
        dtype = jnp.dtype(dtype)
        tl = _tuning_loss() if source in ("auto", "tuning") else None
        if source == "tuning" and tl is None:
            raise ValueError("the tuning package's loss is not importable")
        self.mode = mode
        if tl is not None:
            LossWeights, RolloutSpec, batch_fn, DELTA_FLOOR, from_gains = tl
            self.source = "tuning.loss.batch_fn"
            spec = RolloutSpec(t_final=t_final, dt=dt, checkpoint=checkpoint, sign="tanh",
                               dtype=dtype.name)
            w = LossWeights()
            self.fn = batch_fn(spec, {"forward": "value", "reverse": "rev", "forward_mode": "fwd"}[mode],
                               chunk=None, tau_limit=w.tau_limit)
            delta = np.array([DELTA_FLOOR, DELTA_FLOOR])
            theta0 = np.asarray(from_gains(None, delta).theta, float)
            scen = plant_args(scenarios, dtype)
            rest = tuple(jnp.asarray(x, dtype) for x in (delta, 0.05, w.vector(), w.diverged))
            self.args = lambda shift=0.0: (jnp.asarray(theta0 + shift, dtype), scen, *rest)
            self.n_params = theta0.size
            self.description = ("tuning.loss (LossWeights() defaults, unit scales), sign tanh "
                                f"width 0.05, {theta0.size} parameters")
        else:
            self.source = "local"
            loss, p0 = tuning_loss_fn(scenarios, t_final=t_final, dt=dt,
                                      checkpoint=checkpoint if mode == "reverse" else None, dtype=dtype)
            p0 = np.asarray(p0)
            self.fn = jax.jit({"forward": loss, "reverse": jax.value_and_grad(loss),
                               "forward_mode": forward_mode_value_and_grad(loss)}[mode])
            self.args = lambda shift=0.0: (jnp.asarray(p0 + shift, dtype),)
            self.n_params = p0.size
            self.description = "mean post-fault ITAE (local), sign tanh width 0.05, 7 log-gains"

    def summary(self, out):
        if self.source == "local":
            if self.mode == "forward":
                return float(out), None
            return float(out[0]), np.asarray(out[1])
        L, g = np.asarray(out[0]), np.asarray(out[1])
        return float(np.mean(L)), (None if self.mode == "forward" else g.mean(axis=0))


# --------------------------------------------------------------------------------------
# compile-event counting
# --------------------------------------------------------------------------------------

COMPILE_EVENTS = ("/jax/core/compile/jaxpr_trace_duration",
                  "/jax/core/compile/jaxpr_to_mlir_module_duration",
                  "/jax/core/compile/backend_compile_duration")


class CompileCounter:
    """Counts XLA backend compilations (and sums tracing + lowering + compile durations)
    via jax.monitoring while active (``with CompileCounter() as c: ...``)."""

    _installed = None

    def __init__(self):
        self.n_backend = 0
        self.seconds = 0.0
        self.names = []
        self._on = False
        if CompileCounter._installed is None:
            CompileCounter._installed = []
            jax.monitoring.register_event_duration_secs_listener(CompileCounter._dispatch)

    @staticmethod
    def _dispatch(event, duration, **kw):
        for c in CompileCounter._installed:
            c._event(event, duration, **kw)

    def _event(self, event, duration, **kw):
        if event in COMPILE_EVENTS:
            self.seconds += float(duration)
            if event == COMPILE_EVENTS[2]:
                self.n_backend += 1
                self.names.append(str(kw.get("fun_name", "?")))

    def __enter__(self):
        CompileCounter._installed.append(self)
        return self

    def __exit__(self, *exc):
        CompileCounter._installed.remove(self)
        return False


def rel_diff(a, b):
    """max |a - b| / max(|b|, tiny) over finite entries; inf when the non-finite entries
    differ (NaN where the other has none, inf of another sign)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    fa, fb = np.isfinite(a), np.isfinite(b)
    same_nan = np.array_equal(np.isnan(a), np.isnan(b))
    same_inf = np.array_equal(np.where(np.isinf(a), a, 0.0), np.where(np.isinf(b), b, 0.0))
    if np.any(fa != fb) or not (same_nan and same_inf):
        return math.inf
    if not fa.any():
        return 0.0
    d = np.abs(a[fa] - b[fb]) / np.maximum(np.abs(b[fb]), 1e-300)
    return float(d.max())
