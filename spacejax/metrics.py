"""Closed-loop metrics: :class:`Metrics`, the status codes, the success threshold and the
accumulator that the rollout advances once per step.

The accumulator is a visible stage of the data path: :func:`init` before the scan,
:func:`update` in every step (on scalars: per-joint sums are pairs, so that under vmap each
is one contiguous batch vector) and :func:`finalize` after it.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

__all__ = ["Metrics", "OK", "NONFINITE", "BOUND", "STATUS_NAMES", "SUCCESS_TOL", "SUMMARY_KEYS", "Accumulator",
           "init", "update", "finalize"]

OK, NONFINITE, BOUND = 0, 1, 2
STATUS_NAMES = {OK: "ok", NONFINITE: "non-finite", BOUND: "bound exceeded"}
#: success: not diverged and RMS joint error over the last window below this [rad]
SUCCESS_TOL = 1e-2
#: scalar keys (max over the two joints) that sweep summaries, worst cases and figures use
SUMMARY_KEYS = ("rms_error_post", "max_tau", "lam_error_last")


class Metrics(NamedTuple):
    """Scalar and per-joint (2,) summaries of one run (units in brackets).

    Windows: ``all`` is the whole run; ``post`` starts at the first fault onset (the whole
    run when nothing fails); ``last`` is the final ``window`` seconds.
    """

    rms_error: jax.Array  # (2,) [rad] whole run
    rms_error_post: jax.Array  # (2,) [rad] after the first fault
    rms_error_last: jax.Array  # (2,) [rad] last window
    max_error: jax.Array  # (2,) [rad]
    max_error_post: jax.Array  # (2,) [rad]
    itae: jax.Array  # (2,) int t |e| dt [rad s^2]
    itae_post: jax.Array  # (2,) int (t - t_post) |e| dt over t >= t_post [rad s^2]
    max_tau: jax.Array  # (2,) max |tau| [N m]
    control_effort: jax.Array  # (2,) int tau^2 dt [N^2 m^2 s]
    chattering: jax.Array  # (2,) total variation of tau per second [N m / s]
    lam_error_last: jax.Array  # (2,) mean |lam_hat - lam| over the last window
    lam_settling_time: jax.Array  # (2,) time after the joint's onset until |lam_hat - lam|
    #                              stays below ``lam_band`` [s]; inf if it never does,
    #                              NaN for a joint that does not fail (not applicable),
    #                              -inf for a fault whose onset is past the last step
    #                              (it never acted within the run)
    max_momentum: jax.Array  # () max |D[0,:] qd| [kg m^2/s]
    status: jax.Array  # () int: 0 ok, 1 non-finite, 2 bound exceeded
    t_fail: jax.Array  # () time of divergence [s], inf if none


class Accumulator(NamedTuple):
    """Running sums of :class:`Metrics`; per-joint fields are pairs of scalars."""

    sse: tuple
    sse_post: tuple
    sse_last: tuple
    max_e: tuple
    max_e_post: tuple
    itae: tuple
    itae_post: tuple
    max_tau: tuple
    effort: tuple
    tv: tuple
    tau_prev: tuple
    lam_err_last: tuple
    last_out: tuple
    max_mom: jax.Array
    status: jax.Array
    t_fail: jax.Array


_PAIRS = Accumulator._fields[:13]


def init(dtype) -> Accumulator:
    """The accumulator before the first step."""
    z = (jnp.zeros((), dtype),) * 2
    return Accumulator(*([z] * 12), last_out=(jnp.full((), -jnp.inf, dtype),) * 2,
                max_mom=jnp.zeros((), dtype), status=jnp.zeros((), jnp.int32),
                t_fail=jnp.full((), jnp.inf, dtype))


def update(acc: Accumulator, *, k, t, dt, alive, e, tau, lam, lam_hat, momentum, status, t_fail,
           t_post, t_last, t_onset, lam_final, lam_band) -> Accumulator:
    """The accumulator after one step.

    Args (scalars, or pairs of scalars per joint):
      k: step number (the first step starts the torque variation); t: its time [s]; dt: step.
      alive: the scenario had not diverged before this step (diverged ones add nothing).
      e: joint errors pair [rad]; tau: commanded torques pair [N m]; lam: true gains pair;
      lam_hat: the (2,) estimate the controller used.
      momentum: zero-argument function giving the angular momentum D[0, :] qd at the step's
        start (called after the per-joint sums, keeping the traced program in its order).
      status, t_fail: the scenario's status and divergence time after this step.
      t_post: start of the post-fault window; t_last: start of the last window [s].
      t_onset: per-joint fault onsets; lam_final: per-joint final gains (< 1: faulty joint).
      lam_band: band for the lam_hat settling time.
    """
    wt = jnp.where(alive, dt, 0.0)
    post = t >= t_post
    last = t >= t_last
    first = k == 0
    lam_hat = (lam_hat[0], lam_hat[1])
    new = {f: [] for f in _PAIRS}
    for j in range(2):  # per joint, on scalars
        tau_m = jnp.where(alive, tau[j], 0.0)
        e_m = jnp.where(alive, e[j], 0.0)
        ae = jnp.abs(e_m)
        lam_err = jnp.abs(lam_hat[j] - lam[j])
        out = (lam_err > lam_band) & (t >= t_onset[j]) & (lam_final[j] < 1)
        a = {f: getattr(acc, f)[j] for f in _PAIRS}
        for f, v in dict(
            sse=a["sse"] + wt * e_m**2,
            sse_post=a["sse_post"] + jnp.where(post, wt, 0.0) * e_m**2,
            sse_last=a["sse_last"] + jnp.where(last, wt, 0.0) * e_m**2,
            max_e=jnp.maximum(a["max_e"], ae),
            max_e_post=jnp.maximum(a["max_e_post"], jnp.where(post, ae, 0.0)),
            itae=a["itae"] + wt * t * ae,
            itae_post=a["itae_post"] + jnp.where(post, wt * (t - t_post), 0.0) * ae,
            max_tau=jnp.maximum(a["max_tau"], jnp.abs(tau_m)),
            effort=a["effort"] + wt * tau_m**2,
            tv=a["tv"] + jnp.where(first | ~alive, 0.0, jnp.abs(tau_m - a["tau_prev"])),
            tau_prev=tau_m,
            lam_err_last=a["lam_err_last"] + jnp.where(last & alive, dt, 0.0) * lam_err,
            last_out=jnp.where(out & alive, t, a["last_out"]),
        ).items():
            new[f].append(v)
    mom = momentum()
    return Accumulator(**{f: tuple(v) for f, v in new.items()},
                       max_mom=jnp.maximum(acc.max_mom, jnp.where(alive, jnp.abs(mom), 0.0)),
                       status=status, t_fail=t_fail)


def finalize(acc: Accumulator, *, t_final, t_post, t_last, dt, fault) -> Metrics:
    """:class:`Metrics` of a run from its final accumulator (``fault``: its FaultScenario)."""
    acc = acc._replace(**{f: jnp.stack(getattr(acc, f)) for f in _PAIRS})
    dtype = acc.sse.dtype
    diverged = acc.status != OK
    bad = lambda v: jnp.where(diverged, jnp.inf, v)
    span = lambda a: jnp.maximum(a, dt)
    t_onset = jnp.asarray(fault.t_fault, dtype)
    faulty = jnp.asarray(fault.lam) < 1
    never_settled = acc.last_out >= t_final - 1.5 * dt
    settle = jnp.where(faulty, jnp.maximum(acc.last_out + dt - t_onset, 0.0), jnp.nan)
    settle = jnp.where(faulty & never_settled, jnp.inf, settle)
    not_started = faulty & (t_onset > t_final - 0.5 * dt)  # no step at or after the onset
    settle = jnp.where(not_started, -jnp.inf, settle)
    return Metrics(
        rms_error=bad(jnp.sqrt(acc.sse / t_final)),
        rms_error_post=bad(jnp.sqrt(acc.sse_post / span(t_final - t_post))),
        rms_error_last=bad(jnp.sqrt(acc.sse_last / span(t_final - t_last))),
        max_error=bad(acc.max_e),
        max_error_post=bad(acc.max_e_post),
        itae=bad(acc.itae),
        itae_post=bad(acc.itae_post),
        max_tau=acc.max_tau,
        control_effort=acc.effort,
        chattering=acc.tv / t_final,
        lam_error_last=bad(acc.lam_err_last / span(t_final - t_last)),
        lam_settling_time=bad(settle),
        max_momentum=acc.max_mom,
        status=acc.status,
        t_fail=acc.t_fail,
    )
