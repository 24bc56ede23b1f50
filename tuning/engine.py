"""Population rollouts: the metrics of P gain candidates on the same N scenarios in one call.

The tuner scores a whole population (CMA-ES generation, random-search batch, or one
gradient iterate) at once: the P x N (candidate, scenario) pairs are flattened into one
batch axis, cut into fixed-shape blocks run on every local device (:mod:`spacejax.blocks`,
like ``spacejax.run_sweep``) and vmapped over :func:`spacejax.simulate` with ``metrics_only=True``. Every scenario carries
its own controller initial state (lam_hat0, v0), (``Scenarios.lam_hat0``, ``Scenarios.v0``),
so training covers what the user does not know about the estimator's start. The gains are
arguments, not constants: one compilation per device serves every candidate of a run.

The P x N pairs run in blocks of :data:`BLOCK` lanes through one single-device program
(:mod:`spacejax.blocks`), spread over the host devices: the terms do not depend on the
number of devices, bit for bit, with XLA's default (FMA) code generation.

:func:`population_metrics` uses the true sign (what is judged); :func:`population_grads`
returns the per-scenario metric values under the *true* sign together with their
derivatives under the tanh sign (``jax.jacfwd`` over theta), the gradient estimator of
:mod:`tuning.search` (see docs/tuning.md for the finite-difference check behind it).
"""

from __future__ import annotations

import dataclasses
import jax
import jax.numpy as jnp
import numpy as np

import spacejax as sj
from spacejax.blocks import MIN_BLOCK, default_threads, run_blocks
from spacejax.controllers import DEFAULT_LAM_HAT0, DEFAULT_V0

from .params import N_THETA, to_gains

#: per-scenario metric terms returned by the engine (joints summed unless noted)
TERMS = ("itae", "chattering", "max_tau", "lam_error", "rms_last", "diverged")
#: lanes (candidate x scenario pairs) per single-device call
BLOCK = 128


@dataclasses.dataclass(frozen=True)
class RolloutSettings:
    """Static settings of the training rollouts (hashable: part of the compile key)."""

    t_final: float = 30.0
    dt: float = 1e-3
    dtype: str = "float32"
    lam_bounds: tuple = (0.1, 2.0)
    width: float = 0.02  # tanh width of the gradient rollouts [rad/s]


def _terms(m) -> jax.Array:
    """(6,) per-scenario terms of a Metrics (see TERMS)."""
    return jnp.stack([jnp.sum(m.itae_post), jnp.sum(m.chattering), jnp.max(m.max_tau),
                      jnp.mean(m.lam_error_last), jnp.max(m.rms_error_last),
                      (m.status != 0).astype(m.max_tau.dtype)])


def _one(settings: RolloutSettings, sign: str, nominal):
    def run(theta, delta, robot, fault, reference, x0, lam_hat0, v0):
        ctrl = sj.smftc(to_gains(theta, delta), lam_hat0=lam_hat0, v0=v0, sign=sign,
                        sign_width=settings.width, lam_bounds=settings.lam_bounds)
        m = sj.simulate(robot, ctrl, fault, reference, t_final=settings.t_final,
                        dt=settings.dt, x0=x0, model=nominal, metrics_only=True,
                        dtype=settings.dtype)
        return _terms(m)

    return run


_CACHE: dict = {}


def _compiled(settings: RolloutSettings, kind: str):
    key = (settings, kind)
    if key in _CACHE:
        return _CACHE[key]
    nominal = jax.tree_util.tree_map(lambda a: jnp.asarray(a, settings.dtype), sj.paper_robot())
    if kind == "value":
        one = _one(settings, "hard", nominal)
    else:  # "grad:<sign>": true-sign values, Jacobians of the rollout with that sign
        hard, smooth = _one(settings, "hard", nominal), _one(settings, kind[5:], nominal)

        def one(theta, delta, *sc):
            val = hard(theta, delta, *sc)
            jac = jax.jacfwd(lambda th: smooth(th, delta, *sc))(theta)
            return val, jac
    vm = jax.vmap(one, in_axes=(0, None, 0, 0, 0, 0, 0, 0))
    fn = jax.jit(lambda delta, lanes: vm(lanes[0], delta, *lanes[1:]))
    _CACHE[key] = fn
    return fn


def initial_states(scen) -> tuple[np.ndarray, np.ndarray]:
    """(lam_hat0, v0), each (N, 2), of a Scenarios batch (SMFTC defaults where None)."""
    n = len(scen)
    lam = DEFAULT_LAM_HAT0 if scen.lam_hat0 is None else scen.lam_hat0
    v0 = DEFAULT_V0 if scen.v0 is None else scen.v0
    return (np.broadcast_to(np.asarray(lam, float), (n, 2)),
            np.broadcast_to(np.asarray(v0, float), (n, 2)))


def cast_floats(tree, dtype):
    """The pytree with its float leaves as numpy ``dtype``; other leaves as numpy, unchanged."""
    def c(a):
        a = np.asarray(a)
        return a.astype(dtype) if np.issubdtype(a.dtype, np.floating) else a

    return jax.tree_util.tree_map(c, tree)


def _flat_args(thetas, scen, dtype):
    """(P*N) flattened candidate and scenario arrays: candidate-major."""
    p = thetas.shape[0]
    s = scen.numpy()
    sc = (s.robot, s.fault, s.reference, sj.PlantState(*s.x0), *initial_states(s))
    sc = cast_floats(jax.tree_util.tree_map(lambda a: np.tile(a, (p,) + (1,) * (np.ndim(a) - 1)), sc), dtype)
    th = cast_floats(np.repeat(np.asarray(thetas, float), len(s), axis=0), dtype)
    return th, sc


def _devices(cpu_devices: int | None) -> list:
    devs = jax.local_devices()
    n_dev = len(devs) if cpu_devices is None else max(1, min(int(cpu_devices), len(devs)))
    return devs[:n_dev]


def _run(kind, thetas, batch, delta, settings, devices):
    dt = np.dtype(settings.dtype)
    th, sc = _flat_args(thetas, batch, dt)
    m = th.shape[0]
    block = min(BLOCK, max(MIN_BLOCK, m))  # a function of the call's size, not of the devices
    devs = _devices(devices)
    return run_blocks(_compiled(settings, kind), (th,) + tuple(sc), m, block=block,
                      devices=devs, shared=(np.asarray(delta, dt),), threads=default_threads(devs))


def population_metrics(thetas, batch, delta, settings: RolloutSettings, *,
                       devices: int | None = None) -> np.ndarray:
    """True-sign terms (P, N, 6) of candidates ``thetas`` (P, 8) on ``batch``."""
    thetas = np.atleast_2d(np.asarray(thetas, float))
    if thetas.shape[1] != N_THETA:
        raise ValueError(f"thetas has shape {thetas.shape}: must be (P, {N_THETA})")
    out = np.asarray(_run("value", thetas, batch, delta, settings, devices), float)
    return out.reshape(thetas.shape[0], len(batch), len(TERMS))


def population_grads(thetas, batch, delta, settings: RolloutSettings, *,
                     devices: int | None = None, sign: str = "tanh") -> tuple[np.ndarray, np.ndarray]:
    """True-sign terms (P, N, 6) and the Jacobians (P, N, 6, 8) of the terms of the rollout
    with ``sign`` ("tanh" by default; "ste" for the straight-through sign)."""
    thetas = np.atleast_2d(np.asarray(thetas, float))
    val, jac = _run(f"grad:{sign}", thetas, batch, delta, settings, devices)
    p, n = thetas.shape[0], len(batch)
    return (np.asarray(val, float).reshape(p, n, len(TERMS)),
            np.asarray(jac, float).reshape(p, n, len(TERMS), N_THETA))


__all__ = ["TERMS", "RolloutSettings", "initial_states", "population_metrics",
           "population_grads"]
