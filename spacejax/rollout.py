"""Closed-loop rollout: one ``lax.scan`` of sample -> control -> RK4 plant step.

Discretisation: the controller samples every ``dt`` and its torque is held over the step
(zero-order hold); its memory (v, lam_hat) is advanced by forward Euler at the sample rate.
The plant is the full 3-DOF model of eq. (7) with Lambda(t) tau, integrated by classical
RK4 over each step, with Lambda evaluated at the RK4 stage times.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import metrics
from .controllers import Observation, RefSample
from ._numerics import materialize
from .dynamics import accelerations, inertia_coefficients, joint_trig, mass_entries
from .faults import FaultScenario, fault_gains, first_onset, no_fault
from .joint import base_rate
from .params import RobotParams
from .reference import SineReference, evaluate, paper_reference

# Metrics and the status codes live in spacejax.metrics (re-exported here for old imports)
from .metrics import BOUND, NONFINITE, OK, STATUS_NAMES, Metrics  # noqa: E402,F401


class PlantState(NamedTuple):
    """q (3,) [rad] and qd (3,) [rad/s], with q = [theta0, theta1, theta2]."""

    q: jax.Array
    qd: jax.Array


class Trajectory(NamedTuple):
    """Time series (time first) of a run, decimated, plus its metrics.

    t (N,) [s]; q, qd (N, 3); tau (N, 2) commanded torque [N m]; S (N, 2); lam (N, 2) true
    gains; lam_hat (N, 2) estimate; e (N, 2) joint error q_r - q_rd [rad]; status () and
    t_fail () as in :class:`Metrics`; metrics: :class:`Metrics`.
    """

    t: jax.Array
    q: jax.Array
    qd: jax.Array
    tau: jax.Array
    S: jax.Array
    lam: jax.Array
    lam_hat: jax.Array
    e: jax.Array
    status: jax.Array
    t_fail: jax.Array
    metrics: Metrics

    def plot(self, **kw):
        """Tracking, S, torque and lam_hat panels (see :func:`spacejax.plots.plot_trajectory`)."""
        from .plots import plot_trajectory

        return plot_trajectory(self, **kw)


def initial_state(robot: RobotParams, reference: SineReference | None = None, *,
                  theta0=0.0, dq_r=(0.0, 0.0), qd_r=(0.0, 0.0)) -> PlantState:
    """Zero-momentum initial state: q_r(0) = q_rd(0) + dq_r, joint rates qd_r and the base
    rate from conservation of angular momentum (theta0_dot = -D11^-1 D12 qd_r)."""
    reference = paper_reference() if reference is None else reference
    q_d0, _, _ = evaluate(reference, 0.0)
    q = jnp.concatenate([jnp.reshape(jnp.asarray(theta0, q_d0.dtype), (1,)),
                         q_d0 + jnp.asarray(dq_r, q_d0.dtype)])
    qd_r = jnp.asarray(qd_r, q_d0.dtype)
    w0 = base_rate(robot, q, qd_r)
    return PlantState(q=q, qd=jnp.concatenate([jnp.reshape(w0, (1,)), qd_r]))


def _rk4(E, fault, q, w, tau, t, dt, bar, trig0):
    """One classical RK4 step of eq. (7) with Lambda(t) tau held over the step; q, w and the
    result are triples of scalars; trig0 = joint_trig at q (shared with the caller)."""

    def f(q, w, tt, trig=None):
        trig = bar(joint_trig(q)) if trig is None else trig
        lam = fault_gains(fault, tt)
        return bar((w, accelerations(E, trig, w, (lam[0] * tau[0], lam[1] * tau[1]))))

    def axpy(y, a, k):
        return tuple(yi + a * ki for yi, ki in zip(y, k))

    k1q, k1w = f(q, w, t, trig0)
    k2q, k2w = f(axpy(q, 0.5 * dt, k1q), axpy(w, 0.5 * dt, k1w), t + 0.5 * dt)
    k3q, k3w = f(axpy(q, 0.5 * dt, k2q), axpy(w, 0.5 * dt, k2w), t + 0.5 * dt)
    k4q, k4w = f(axpy(q, dt, k3q), axpy(w, dt, k3w), t + dt)
    comb = lambda y, a, b, c, d: tuple(yi + dt / 6 * (ai + 2 * bi + 2 * ci + di)
                                       for yi, ai, bi, ci, di in zip(y, a, b, c, d))
    return comb(q, k1q, k2q, k3q, k4q), comb(w, k1w, k2w, k3w, k4w)


def _scalars(a):
    """A small array as a tuple of its scalar entries (a scalar stays as it is)."""
    a = jnp.asarray(a)
    return tuple(jnp.ravel(a)[i] for i in range(a.size)) if a.ndim else a


def _split_tree(tree):
    return jax.tree_util.tree_map(_scalars, tree)


def _join_tree(flat, template):
    """Inverse of _split_tree, with shapes from ``template`` (a tree of shape structs)."""
    leaves = jax.tree_util.tree_structure(template).flatten_up_to(flat)
    shapes = [t.shape for t in jax.tree_util.tree_leaves(template)]
    arrs = [jnp.stack(x).reshape(sh) if sh else x for x, sh in zip(leaves, shapes)]
    return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(template), arrs)


def _all(flags):
    out = flags[0]
    for f in flags[1:]:
        out = out & f
    return out


def _make_step(robot, model, controller, fault, reference, dt, t_post, t_last, lam_band,
               bounds, cs_template):
    """The scan body. The carry is flat: state (q, qd) as triples of scalars, the
    controller's memory split into scalars and the metric sums as pairs, so that under vmap
    every carried and intermediate value is one contiguous batch vector (structure of
    arrays; measured ~1.5x faster on CPU than (batch, 2) and (batch, 3) arrays)."""
    e_max, qd_max, tau_max = bounds
    lam_true_final = jnp.asarray(fault.lam)
    t_onset = jnp.asarray(fault.t_fault)

    E_plant = inertia_coefficients(robot)

    def step(carry, k):
        (q, w), cs_flat, acc = carry
        dtype = q[0].dtype
        t = k.astype(dtype) * dt
        # k >= 0 is always true but unknown to XLA: each bar(...) is a kernel boundary that
        # stops XLA from recomputing shared values in every consumer (_numerics.materialize).
        bar = lambda tree: materialize(tree, k >= 0)
        rq, rqd, rqdd = bar(evaluate(reference, t))
        ref = RefSample(q=rq, qd=rqd, qdd=rqdd)
        obs = Observation(t=t, q=jnp.stack(q), qd=jnp.stack(w))
        cs = _join_tree(cs_flat, cs_template)
        tau_v, cs_new, info = controller.step(cs, obs, ref, model, dt)
        # the controller's outputs feed the four RK4 stages and the new memory: without this
        # barrier forward-mode gradients measured 1.3-1.6x slower (the sweep is unaffected)
        tau, cs_new_flat = bar(((tau_v[0], tau_v[1]), _split_tree(cs_new)))
        trig0 = bar(joint_trig(q))
        q_new, w_new = _rk4(E_plant, fault, q, w, tau, t, dt, bar, trig0)
        lam = fault_gains(fault, t)
        e = (q[1] - rq[0], q[2] - rq[1])
        alive = acc.status == OK
        # divergence: flag once, freeze the scenario at its last good state
        fin = lambda xs: [jnp.isfinite(x) for x in xs]
        finite = _all(fin(q_new) + fin(w_new) + fin(tau)
                      + fin(jax.tree_util.tree_leaves(cs_new_flat)))
        in_bounds = _all([jnp.abs(x) <= e_max for x in e] + [jnp.abs(x) <= qd_max for x in w_new]
                         + [jnp.abs(x) <= tau_max for x in tau])
        fail_now = alive & ~(finite & in_bounds)
        status = jnp.where(fail_now, jnp.where(finite, BOUND, NONFINITE), acc.status)
        t_fail = jnp.where(fail_now, t, acc.t_fail)
        keep, status, t_fail = bar((alive & ~fail_now, status, t_fail))
        sel = lambda new, old: jax.tree_util.tree_map(lambda a, b: jnp.where(keep, a, b), new, old)
        x_next = sel((q_new, w_new), (q, w))
        cs_next = sel(cs_new_flat, cs_flat)

        def momentum():  # angular momentum D[0, :] qd at the step's start
            c1, _, c2, _, c12, _ = trig0
            d00, d01, d02, *_ = mass_entries(E_plant, c1, c12, c2)
            return d00 * w[0] + d01 * w[1] + d02 * w[2]

        acc = metrics.update(acc, k=k, t=t, dt=dt, alive=alive, e=e, tau=tau, lam=lam,
                             lam_hat=info.lam_hat, momentum=momentum,
                             status=status, t_fail=t_fail, t_post=t_post, t_last=t_last,
                             t_onset=t_onset, lam_final=lam_true_final, lam_band=lam_band)
        rec = (t, obs.q, obs.qd, tau_v, info.S, lam, info.lam_hat, jnp.stack(e))
        return (x_next, cs_next, acc), rec

    return step


def _cast(tree, dtype):
    def c(x):
        if x is None:
            return None
        a = jnp.asarray(x)
        return a.astype(dtype) if jnp.issubdtype(a.dtype, jnp.floating) or jnp.issubdtype(a.dtype, jnp.integer) else a

    return jax.tree_util.tree_map(c, tree)


def _rollout(robot, model, controller, fault, reference, x0, *, n_steps, dt, decimate,
             metrics_only, window, lam_band, bounds, checkpoint=None):
    dtype = x0.q.dtype
    t_final = n_steps * dt
    t_post = first_onset(fault).astype(dtype)
    t_last = jnp.asarray(t_final - window, dtype)
    cs0 = controller.init(dtype)
    step = _make_step(robot, model, controller, fault, reference, dt, t_post, t_last, lam_band,
                      bounds, jax.tree_util.tree_map(
                          lambda a: jax.ShapeDtypeStruct(jnp.shape(a), jnp.result_type(a)), cs0))
    carry = ((_scalars(x0.q), _scalars(x0.qd)), _split_tree(cs0), metrics.init(dtype))
    if metrics_only:
        def body(c, k):
            c, _ = step(c, k)
            return c, None

        # Steps run in blocks (an inner scan): measured ~20 % faster than one flat scan on
        # CPU. With ``checkpoint``, each block is rematerialised in reverse mode.
        blk = checkpoint or next(b for b in (10, 8, 5, 4, 2, 1) if n_steps % b == 0)

        def block(c, kb):
            c, _ = jax.lax.scan(body, c, kb * blk + jnp.arange(blk, dtype=jnp.int32))
            return c, None

        if checkpoint is not None:
            block = jax.checkpoint(block)
        carry, _ = jax.lax.scan(block, carry, jnp.arange(n_steps // blk, dtype=jnp.int32))
        return metrics.finalize(carry[2], t_final=t_final, t_post=t_post, t_last=t_last, dt=dt,
                                fault=fault)

    def block(c, kb):
        c, recs = jax.lax.scan(step, c, kb * decimate + jnp.arange(decimate, dtype=jnp.int32))
        return c, jax.tree_util.tree_map(lambda r: r[0], recs)

    carry, recs = jax.lax.scan(block, carry, jnp.arange(n_steps // decimate, dtype=jnp.int32))
    m = metrics.finalize(carry[2], t_final=t_final, t_post=t_post, t_last=t_last, dt=dt,
                                fault=fault)
    t, q, qd, tau, S, lam, lam_hat, e = recs
    return Trajectory(t=t, q=q, qd=qd, tau=tau, S=S, lam=lam, lam_hat=lam_hat, e=e,
                      status=m.status, t_fail=m.t_fail, metrics=m)


_rollout_jit = jax.jit(_rollout, static_argnames=("n_steps", "dt", "decimate", "metrics_only",
                                                  "window", "lam_band", "bounds", "checkpoint"))


def n_steps_for(t_final, dt) -> int:
    """Number of steps of length dt in t_final; ValueError unless t_final is a multiple."""
    if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt = {dt!r} is invalid: must be a finite number > 0 [s]")
    if not (isinstance(t_final, (int, float)) and math.isfinite(t_final) and t_final > 0):
        raise ValueError(f"t_final = {t_final!r} is invalid: must be a finite number > 0 [s]")
    n = round(t_final / dt)
    if n < 1 or abs(n * dt - t_final) > 1e-9 * max(1.0, t_final):
        raise ValueError(f"t_final = {t_final!r} is invalid: must be a whole multiple of dt = {dt!r}")
    if n > MAX_STEPS:
        raise ValueError(f"t_final = {t_final!r} is invalid: {n} steps of dt = {dt!r}; a rollout "
                         f"takes at most {MAX_STEPS} steps (its step counter is int32)")
    return n


#: most steps of one rollout (the scan's int32 step counter)
MAX_STEPS = 2 ** 31 - 1


#: the rollout dtypes: float16 and bfloat16 overflow the bounds (1e6 N m) and lose momentum
DTYPES = ("float32", "float64")


def check_dtype(dtype):
    """The rollout dtype (None: float64 with x64, else float32); anything but float32 and
    float64 is refused by name, and float64 without 64-bit JAX (it would silently run in
    float32)."""
    try:
        d = jnp.dtype(dtype) if dtype is not None else jnp.dtype(jnp.result_type(float))
    except TypeError:
        d = None
    if d is None or d.name not in DTYPES:
        raise ValueError(f"dtype = {dtype!r} is invalid: must be one of {', '.join(DTYPES)}")
    if d.name == "float64" and not jax.config.jax_enable_x64:
        raise ValueError(f"dtype = {dtype!r} is invalid without 64-bit JAX (it would run in "
                         f"float32): call jax.config.update('jax_enable_x64', True) first")
    return d


def simulate(robot: RobotParams, controller, fault: FaultScenario | None = None,
             reference: SineReference | None = None, *, t_final: float = 30.0,
             dt: float = 1e-3, x0: PlantState | None = None, model: RobotParams | None = None,
             decimate: int = 1, metrics_only: bool = False, window: float | None = None,
             lam_band: float = 0.1, bounds=(math.pi, 100.0, 1e6), dtype=None,
             checkpoint: int | None = None):
    """Run the closed loop from t = 0 to t_final.

    Args:
      robot: plant parameters (:class:`RobotParams`).
      controller: :func:`smftc` or :func:`ctc` (anything with ``init``/``step``).
      fault: :class:`FaultScenario` (default :func:`no_fault`).
      reference: :class:`SineReference` (default :func:`paper_reference`).
      t_final: horizon [s], a whole multiple of ``dt``. dt: sample and RK4 step [s].
      x0: initial :class:`PlantState` (default :func:`initial_state`: q_r = q_rd(0), rest).
      model: parameters the controller believes (default: the plant's, i.e. exact model).
      decimate: keep every ``decimate``-th sample in the trajectory.
      metrics_only: return :class:`Metrics` only (memory independent of the horizon).
      window: length of the final window for ``*_last`` metrics [s] (default min(5, t_final)).
      lam_band: band for the lam_hat settling time.
      bounds: (max |e| [rad], max |qd| [rad/s], max |tau| [N m]); leaving them, or a
        non-finite value, flags the run as diverged (status) and freezes it there.
      dtype: float dtype of the rollout (default: float64 if x64 is enabled, else float32).
      checkpoint: with ``metrics_only``, rematerialise reverse-mode gradients in chunks of
        this many steps (``jax.checkpoint``): memory ~ n_steps / checkpoint carries instead
        of one per step. Must divide the number of steps. Values are unchanged.

    Returns:
      :class:`Trajectory` (fields t, q, qd, tau, S, lam, lam_hat, e, status, t_fail, metrics)
      or :class:`Metrics` when ``metrics_only``.
    """
    n = n_steps_for(t_final, dt)
    if not isinstance(robot, RobotParams):
        raise ValueError(f"robot = {robot!r} is invalid: must be a RobotParams")
    if not (hasattr(controller, "init") and hasattr(controller, "step")):
        raise ValueError(f"controller = {controller!r} is invalid: must come from smftc() or ctc()")
    if not isinstance(decimate, int) or decimate < 1 or n % decimate:
        raise ValueError(f"decimate = {decimate!r} is invalid: must be a positive integer "
                         f"dividing the number of steps ({n})")
    window = min(5.0, float(t_final)) if window is None else window
    if not (isinstance(window, (int, float)) and 0 < window <= t_final):
        raise ValueError(f"window = {window!r} is invalid: must be in (0, t_final]")
    if checkpoint is not None and (not isinstance(checkpoint, int) or checkpoint < 1
                                   or n % checkpoint or not metrics_only):
        raise ValueError(f"checkpoint = {checkpoint!r} is invalid: must be a positive integer "
                         f"dividing the number of steps ({n}), with metrics_only=True")
    bounds = tuple(bounds) if isinstance(bounds, (tuple, list)) else bounds
    if not (isinstance(bounds, tuple) and len(bounds) == 3 and all(
            isinstance(b, (int, float, np.floating, np.integer)) and not isinstance(b, bool)
            and b > 0 for b in bounds)):  # NaN fails b > 0
        raise ValueError(f"bounds = {bounds!r} is invalid: must be three numbers > 0 (max |e| "
                         f"[rad], max |qd| [rad/s], max |tau| [N m]; inf for none)")
    if not (isinstance(lam_band, (int, float, np.floating)) and lam_band > 0):
        raise ValueError(f"lam_band = {lam_band!r} is invalid: must be a number > 0")
    fault = no_fault() if fault is None else fault
    reference = paper_reference() if reference is None else reference
    model = robot if model is None else model
    dtype = check_dtype(dtype)
    robot, model, controller, fault, reference = _cast((robot, model, controller, fault, reference), dtype)
    x0 = initial_state(robot, reference) if x0 is None else x0
    if not (isinstance(x0, tuple) and len(x0) == 2):
        raise ValueError(f"x0 = {x0!r} is invalid: must be a PlantState(q, qd)")
    for name, v in zip(("q", "qd"), x0):
        if np.shape(v) != (3,):
            raise ValueError(f"x0.{name} has shape {np.shape(v)}: must be (3,) "
                             f"([theta0, theta1, theta2]; vmap simulate for a batch)")
    x0 = PlantState(*_cast(tuple(x0), dtype))
    return _rollout_jit(robot, model, controller, fault, reference, x0, n_steps=n, dt=float(dt),
                        decimate=decimate, metrics_only=bool(metrics_only), window=float(window),
                        lam_band=float(lam_band), bounds=tuple(float(b) for b in bounds),
                        checkpoint=checkpoint)
