"""The tuning loss: a weighted sum of closed-loop metrics, averaged over fault scenarios.

Per scenario b (joints summed, metrics from :func:`spacejax.simulate`, ``metrics_only``)::

    terms_b = [ itae_post_1 + itae_post_2,             # post-fault ITAE [rad s^2]
                lam_error_last_1 + lam_error_last_2,   # mean |lam_hat - lam|, last window
                control_effort_1 + control_effort_2,   # int tau^2 dt [N^2 m^2 s]
                chattering_1 + chattering_2,           # total variation of tau / s [N m/s]
                sum_i (rms_error_last_i / 1e-2)^2,     # last window vs the success tolerance
                sum_i relu(max|tau_i| - tau_limit)^2 / tau_limit^2 ]   # 0 without a limit

    L_b = sum_k (w_k / s_k) terms_b[k]        if the run stayed within bounds
    L_b = w_diverged                          if it diverged (a constant: no gradient)

    loss = mean_b L_b

``w`` are :class:`LossWeights`; ``s`` are :class:`LossScales`, by default the batch means of
the terms under the initial gains (the paper's), so that each weight is the share of that
term in the initial loss (which is then sum(w) up to the penalty terms). The torque-limit
term is not rescaled (s = 1): it is already relative to the limit.

The sign in eqs. (18)-(20) is smoothed for gradients (``sign="tanh"``, tanh(S / width));
the width is an argument (not a compile-time constant) so a continuation schedule that
shrinks it costs no recompilation (see :func:`width_schedule`).

Gradients: ``mode="fwd"`` (``jax.jacfwd`` over the 8 parameters, memory independent of the
horizon) or ``mode="rev"`` (``jax.value_and_grad`` with ``simulate(..., checkpoint=K)``).
Both give per-scenario gradients; non-finite ones are dropped (and counted) before
averaging, and the caller skips the update altogether if the result is non-finite.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import spacejax as sj

from .params import N_THETA, to_gains

TERMS = ("itae", "lam", "effort", "chattering", "last", "tau")
#: tolerance of the success criterion on the last-window RMS error [rad] (spacejax.sweep)
SUCCESS_TOL = 1e-2
MODES = ("value", "fwd", "rev")


@dataclasses.dataclass(frozen=True)
class LossWeights:
    """Weights of the loss terms (see the module docstring); all >= 0.

    Attributes:
      itae: post-fault ITAE. lam: fault-estimate error over the last window.
      effort: control effort. chattering: total variation of tau per second.
      last: squared last-window RMS error relative to the success tolerance (1e-2 rad),
        a smooth push on the scenarios that would count as failures (off by default).
      tau: penalty above ``tau_limit`` [N m] (off when tau_limit is None).
      diverged: loss of a diverged scenario (constant; counted in the loss, no gradient).
    """

    itae: float = 1.0
    lam: float = 0.3
    effort: float = 0.05
    chattering: float = 0.4
    last: float = 0.0
    tau: float = 3.0
    tau_limit: float | None = 200.0
    diverged: float = 20.0

    def __post_init__(self):
        for f in ("itae", "lam", "effort", "chattering", "last", "tau", "diverged"):
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v >= 0):
                raise ValueError(f"LossWeights.{f} = {v!r} is invalid: must be a finite number >= 0")
        if self.tau_limit is not None and not (isinstance(self.tau_limit, (int, float))
                                               and math.isfinite(self.tau_limit)
                                               and self.tau_limit > 0):
            raise ValueError(f"LossWeights.tau_limit = {self.tau_limit!r} is invalid: must be "
                             f"a finite number > 0 [N m] or None")

    def vector(self) -> np.ndarray:
        return np.array([self.itae, self.lam, self.effort, self.chattering, self.last,
                         self.tau if self.tau_limit is not None else 0.0])

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


class LossScales(NamedTuple):
    """Normalisers s_k (6,) of the terms (see the module docstring)."""

    values: np.ndarray

    @staticmethod
    def ones() -> "LossScales":
        return LossScales(np.ones(len(TERMS)))

    @staticmethod
    def from_terms(terms, diverged) -> "LossScales":
        """Means of the terms over the non-diverged scenarios (tiny or missing ones -> 1)."""
        t = np.asarray(terms, float)
        ok = ~np.asarray(diverged, bool) & np.all(np.isfinite(t), axis=1)
        s = t[ok].mean(axis=0) if ok.any() else np.ones(len(TERMS))
        s = np.where(np.isfinite(s) & (s > 1e-12), s, 1.0)
        s[TERMS.index("tau")] = 1.0
        return LossScales(s)

    def to_dict(self) -> dict:
        return {k: float(v) for k, v in zip(TERMS, self.values)}


@dataclasses.dataclass(frozen=True)
class RolloutSpec:
    """Static settings of the training rollouts (hashable: part of the compile key).

    t_final, dt: horizon and step [s]. checkpoint: chunk length K for reverse mode
    (``simulate(checkpoint=K)``; must divide the number of steps; ignored by fwd/value).
    v0, lam_hat0, lam_bounds: SMFTC initial state and lam_hat projection (the defaults of
    :func:`spacejax.smftc`, as in ``spacejax.sweep.make_controller("smftc")``).
    sign: "tanh" or "sat" for training, "hard" for validation. dtype: rollout float dtype.
    window: last window for the *_last metrics [s] (default min(5, t_final)).
    """

    t_final: float = 30.0
    dt: float = 1e-3
    checkpoint: int | None = None
    v0: tuple = (0.1, 0.1)
    lam_hat0: tuple = (1.5, 1.5)
    lam_bounds: tuple | None = (0.1, 2.0)
    sign: str = "tanh"
    dtype: str = "float64"
    window: float | None = None

    @property
    def n_steps(self) -> int:
        from spacejax.rollout import n_steps_for

        return n_steps_for(self.t_final, self.dt)

    def controller(self, gains, width=0.05):
        """The SMFTC of these settings; ``sign="ste"`` is spacejax's straight-through sign
        (true sign forward, tanh derivative), ``"ste-step"`` :class:`StepSTESMFTC`."""
        if self.sign == "ste-step":
            return step_ste_smftc(gains, width, v0=self.v0, lam_hat0=self.lam_hat0,
                                  lam_bounds=self.lam_bounds)
        return sj.smftc(gains, v0=self.v0, lam_hat0=self.lam_hat0, sign=self.sign,
                        sign_width=width, lam_bounds=self.lam_bounds)


# --------------------------------------------------------------------------------------
# step-level straight-through estimator (the sign-level one is spacejax's sign="ste")
# --------------------------------------------------------------------------------------

@functools.partial(jax.custom_jvp, nondiff_argnums=(6,))
def _step_ste(hard, smooth, state, obs, ref, model, dt):
    return hard.step(state, obs, ref, model, dt)


@_step_ste.defjvp
def _step_ste_jvp(dt, primals, tangents):
    hard, smooth, state, obs, ref, model = primals
    _, t_smooth, *t_rest = tangents
    out = hard.step(state, obs, ref, model, dt)
    _, tan = jax.jvp(lambda c, s, o, r, m: c.step(s, o, r, m, dt),
                     (smooth, state, obs, ref, model), (t_smooth, *t_rest))
    return out, tan


@functools.partial(jax.tree_util.register_dataclass, data_fields=["hard", "smooth"],
                   meta_fields=[])
@dataclasses.dataclass(frozen=True)
class StepSTESMFTC:
    """Straight-through at the level of the whole controller step: the true-sign step
    (``hard``) forward, the derivative of the tanh step (``smooth``, same gains) at the same
    point. Unlike ``sign="ste"``, the explicit sensitivities use tanh(S / w) too, so the
    chattering that k1 causes under the true sign is invisible to the gradient."""

    hard: object
    smooth: object

    def init(self, dtype=None):
        return self.hard.init(dtype)

    def step(self, state, obs, ref, model, dt):
        return _step_ste(self.hard, self.smooth, state, obs, ref, model, dt)


def step_ste_smftc(gains, width, *, v0=(0.1, 0.1), lam_hat0=(1.5, 1.5), lam_bounds=(0.1, 2.0)):
    kw = dict(v0=v0, lam_hat0=lam_hat0, lam_bounds=lam_bounds)
    return StepSTESMFTC(hard=sj.smftc(gains, sign="hard", **kw),
                        smooth=sj.smftc(gains, sign="tanh", sign_width=width, **kw))


def default_checkpoint(n_steps: int) -> int:
    """Divisor of n_steps closest to sqrt(n_steps) (the memory-optimal chunk for one level)."""
    r = math.sqrt(n_steps)
    divs = [d for d in range(1, int(r * 4) + 2) if n_steps % d == 0]
    return min(divs, key=lambda d: (abs(math.log(d / r)), d))


def scenario_terms(theta, sc, delta, width, *, spec: RolloutSpec, nominal, tau_limit,
                   checkpoint=None):
    """(terms (6,), diverged ()) of one scenario ``sc`` = (robot, fault, reference, x0)."""
    robot, fault, reference, x0 = sc
    gains = to_gains(theta, delta)
    ctrl = spec.controller(gains, width)
    m = sj.simulate(robot, ctrl, fault, reference, t_final=spec.t_final, dt=spec.dt, x0=x0,
                    model=nominal, metrics_only=True, checkpoint=checkpoint,
                    dtype=spec.dtype, window=spec.window)
    if tau_limit is None:
        tau_pen = jnp.zeros((), m.max_tau.dtype)
    else:
        tau_pen = jnp.sum(jax.nn.relu(m.max_tau - tau_limit) ** 2) / tau_limit**2
    last = jnp.sum((m.rms_error_last / SUCCESS_TOL) ** 2)
    terms = jnp.stack([jnp.sum(m.itae_post), jnp.sum(m.lam_error_last),
                       jnp.sum(m.control_effort), jnp.sum(m.chattering), last, tau_pen])
    return terms, m.status != 0


def scenario_loss(theta, sc, delta, width, coef, penalty, **kw):
    """L_b of one scenario and its (terms, diverged) as aux."""
    terms, div = scenario_terms(theta, sc, delta, width, **kw)
    safe = jnp.where(jnp.isfinite(terms), terms, 0.0)
    bad = div | ~jnp.all(jnp.isfinite(terms))
    L = jnp.where(bad, jax.lax.stop_gradient(jnp.asarray(penalty, safe.dtype)),
                  jnp.sum(jnp.asarray(coef, safe.dtype) * safe))
    return L, (terms, bad)


_BATCH_FNS: dict = {}


def batch_fn(spec: RolloutSpec, mode: str, *, chunk: int | None, tau_limit, nominal=None):
    """Jitted ``f(theta, scen, delta, width, coef, penalty)`` over a batch.

    ``scen`` is a tuple (robot, fault, reference, x0) with a leading batch axis.
    Returns (L (B,), grad (B, 8) or None, terms (B, 6), bad (B,)). ``chunk``: scenarios run
    together with ``vmap`` inside a sequential ``lax.map`` (None: the whole batch at once).
    """
    if mode not in MODES:
        raise ValueError(f"mode = {mode!r} is invalid: must be one of {MODES}")
    key = (spec, mode, chunk, tau_limit, None if nominal is None else
           tuple(float(np.asarray(x)) for x in jax.tree_util.tree_leaves(nominal)))
    if key in _BATCH_FNS:
        return _BATCH_FNS[key]
    nominal = sj.paper_robot() if nominal is None else nominal
    ck = None
    if mode == "rev":
        ck = spec.checkpoint if spec.checkpoint is not None else default_checkpoint(spec.n_steps)
    kw = dict(spec=spec, nominal=nominal, tau_limit=tau_limit, checkpoint=ck)

    def per(theta, s, delta, width, coef, penalty):
        f = lambda th: scenario_loss(th, s, delta, width, coef, penalty, **kw)
        if mode == "value":
            L, (terms, bad) = f(theta)
            return L, jnp.zeros((0,), L.dtype), terms, bad
        if mode == "rev":
            (L, (terms, bad)), g = jax.value_and_grad(f, has_aux=True)(theta)
            return L, g, terms, bad
        # forward mode: one JVP per parameter (vmapped), primal computed once
        def f2(th):
            L, (terms, bad) = f(th)
            return L, (L, terms, bad)

        g, (L, terms, bad) = jax.jacfwd(f2, has_aux=True)(theta)
        return L, g, terms, bad

    def run(theta, scen, delta, width, coef, penalty):
        g = lambda s: per(theta, s, delta, width, coef, penalty)
        n = jax.tree_util.tree_leaves(scen)[0].shape[0]
        if chunk is None or chunk >= n:
            return jax.vmap(g)(scen)
        if chunk <= 1:
            return jax.lax.map(g, scen)
        return jax.lax.map(g, scen, batch_size=chunk)

    plain = jax.jit(run)
    devices = jax.local_devices()
    if len(devices) == 1:
        fn = plain
    else:
        # several local devices (e.g. one host device per core, as the tuning CLI asks for):
        # each takes an equal share of the batch, like spacejax.sweep.run_sweep; a batch the
        # device count does not divide runs unsharded
        from spacejax.sweep import shard_batch
        from jax.sharding import Mesh, PartitionSpec as P

        mesh = Mesh(np.array(devices), ("batch",))
        rep = P()
        sharded = jax.jit(shard_batch(run, mesh, (rep, P("batch"), rep, rep, rep, rep),
                                      P("batch")))

        def fn(theta, scen, *rest):
            n = jax.tree_util.tree_leaves(scen)[0].shape[0]
            return (sharded if n % len(devices) == 0 else plain)(theta, scen, *rest)

    _BATCH_FNS[key] = fn
    return fn


class BatchEval(NamedTuple):
    """Loss of a batch: loss (mean of L_b), grad (8,) or None, per-scenario L, terms, bad
    (diverged or non-finite), grad_dropped: scenarios whose gradient was non-finite (left
    out of the mean), grad_clipped: scenario gradients shortened by the robust cap."""

    loss: float
    grad: np.ndarray | None
    L: np.ndarray
    terms: np.ndarray
    bad: np.ndarray
    grad_dropped: int
    grad_clipped: int = 0

    @property
    def n_diverged(self) -> int:
        return int(np.sum(self.bad))


def sim_tuple(scenarios):
    """(robot, fault, reference, x0) of a spacejax.sweep.Scenarios, numpy leaves."""
    s = scenarios.numpy() if hasattr(scenarios, "numpy") else scenarios
    return (s.robot, s.fault, s.reference, sj.PlantState(*s.x0))


class Objective:
    """The loss of a parameter vector on batches of scenarios.

    Args:
      spec: :class:`RolloutSpec` (horizon, step, checkpoint, controller initial state).
      weights: :class:`LossWeights`.
      delta: (2,) disturbance bounds of the parametrisation.
      scales: :class:`LossScales` (default ones; see :meth:`calibrate`).
      mode: gradient mode "fwd" or "rev". chunk: scenarios per vmap (None: whole batch).
      nominal: the controller's model (default paper_robot()).
      robust: cap each scenario's gradient norm at ``robust`` x the batch median before
        averaging (None: plain mean), so that one scenario whose tangents blow up cannot
        dominate the step.
    """

    def __init__(self, spec: RolloutSpec, weights: LossWeights, delta, *, scales=None,
                 mode="fwd", chunk=None, nominal=None, robust=None):
        if mode not in ("fwd", "rev"):
            raise ValueError(f"mode = {mode!r} is invalid: must be 'fwd' or 'rev'")
        self.spec, self.weights, self.mode, self.chunk = spec, weights, mode, chunk
        self.delta = np.asarray(delta, float)
        self.scales = LossScales.ones() if scales is None else scales
        self.nominal = sj.paper_robot() if nominal is None else nominal
        self.n_rollouts = 0
        self.robust = robust

    @property
    def coef(self) -> np.ndarray:
        return self.weights.vector() / np.asarray(self.scales.values, float)

    def _call(self, mode, theta, scenarios, width, spec=None):
        spec = self.spec if spec is None else spec
        fn = batch_fn(spec, mode, chunk=self.chunk, tau_limit=self.weights.tau_limit,
                      nominal=self.nominal)
        scen = sim_tuple(scenarios)
        dt = np.dtype(spec.dtype)
        out = fn(jnp.asarray(theta, dt), scen, jnp.asarray(self.delta, dt),
                 jnp.asarray(width, dt), jnp.asarray(self.coef, dt),
                 jnp.asarray(self.weights.diverged, dt))
        self.n_rollouts += len(scenarios)
        return [np.asarray(x) for x in out]

    def evaluate(self, theta, scenarios, width, *, grad=True, sign=None) -> BatchEval:
        """Loss (and gradient) of ``theta`` on ``scenarios`` at sign width ``width``.

        ``sign`` overrides the spec's smoothing (e.g. "hard" for validation; value only).
        """
        spec = self.spec if sign is None else dataclasses.replace(self.spec, sign=sign)
        L, g, terms, bad = self._call(self.mode if grad else "value", theta, scenarios, width,
                                      spec)
        loss = float(np.mean(L)) if np.all(np.isfinite(L)) else float("nan")
        if not grad:
            return BatchEval(loss, None, L, terms, bad, 0, 0)
        good = np.all(np.isfinite(g), axis=1)
        g = np.where(good[:, None], g, 0.0)
        n_clipped = 0
        if self.robust is not None and good.sum() >= 2:
            # robust aggregation: no scenario may pull harder than robust x the median norm
            norms = np.linalg.norm(g, axis=1)
            cap = self.robust * np.median(norms[good])
            over = good & (norms > cap) & (cap > 0)
            g[over] *= (cap / norms[over])[:, None]
            n_clipped = int(over.sum())
        gsum = g[good].sum(axis=0) if good.any() else np.full(N_THETA, np.nan)
        return BatchEval(loss, gsum / len(L), L, terms, bad, int((~good).sum()), n_clipped)

    def calibrate(self, theta, scenarios, width) -> LossScales:
        """Set the scales to the batch means of the terms at ``theta`` (value only)."""
        saved = self.scales
        self.scales = LossScales.ones()
        try:
            ev = self.evaluate(theta, scenarios, width, grad=False)
        finally:
            self.scales = saved
        self.scales = LossScales.from_terms(ev.terms, ev.bad)
        return self.scales


def width_schedule(it: int, n_iters: int, w0: float, w1: float) -> float:
    """Geometric continuation of the boundary-layer width: w0 at it = 0 down to w1 at the
    last iteration (constant when w0 == w1)."""
    if n_iters <= 1 or w0 == w1:
        return float(w1 if n_iters <= 1 else w0)
    f = min(max(it / (n_iters - 1), 0.0), 1.0)
    return float(w0 * (w1 / w0) ** f)


__all__ = ["TERMS", "LossWeights", "LossScales", "RolloutSpec", "Objective", "BatchEval",
           "scenario_terms", "scenario_loss", "batch_fn", "width_schedule",
           "default_checkpoint", "sim_tuple"]
