"""Estimate delta_i, the bound on the disturbance xi_i of eq. (22), along rollouts.

Eq. (22): sigma = v - Dbar^-1 phi has sigma_dot = -k2/2 sgn(S) + xi with

    xi = -d/dt(Dbar^-1) phi - Dbar^-1 phi_dot = -d/dt (Dbar^-1 phi),

and eq. (26) requires 0 < rho_i <= 2 delta_i with |xi_i| <= delta_i.

Which Dbar and phi? The controller computes everything with its *nominal* model, and it is
the nominal-model residual that the super-twisting integral v has to cancel. Two facts:

* For the exact model at zero angular momentum, phi = Cbar - Hbar qd_r = 0 identically
  (Routh reduction with zero momentum leaves the Lagrangian system of Dbar, whose Coriolis
  term is exactly Hbar qd_r; checked in tests/test_tuning.py). So with a perfect model and
  the zero-momentum initial states used everywhere here, xi = 0 and any delta > 0 would do.
* With payload uncertainty (the default distribution perturbs m2, J2 by +-20 %) the plant
  conserves *its* zero momentum, so its base rate differs from the one the nominal model
  associates with the same joint rates: at the plant's states the nominal model sees a
  non-zero momentum D_nom[0, :] qd, and phi_nom(q, qd) != 0.

We therefore evaluate phi with the nominal model at the perturbed plant's recorded states
(q, qd) and differentiate along the trajectory with a JVP in the direction (qd, qdd), where
qdd is the plant's acceleration under the torque that reached the joints (Lambda tau, from
the plant's forward dynamics; no finite differences). delta_i is the largest |xi_i| over the
sampled scenarios and samples before any divergence, floored at ``floor`` (default 0.05,
:data:`tuning.params.DELTA_FLOOR`) so that rho_i keeps a usable range when the model is
nearly exact.

Not included: the multiplicative mismatch (Dbar_plant^-1 Dbar_nom - I) that multiplies the
whole commanded acceleration; like Lambda_tilde it is not a disturbance of the sigma
dynamics in the paper's analysis, which assumes an exact Dbar.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import spacejax as sj
from spacejax.dynamics import forward_dynamics

from .engine import cast_floats
from .params import DELTA_FLOOR


def xi_series(plant: sj.RobotParams, nominal: sj.RobotParams, q, qd, tau_applied):
    """xi (N, 2) of eq. (22) at states q, qd (N, 3) with applied torques (N, 2).

    phi and Dbar come from ``nominal`` at the plant's states; the direction of the JVP is
    (qd, qdd) with qdd from ``plant``'s forward dynamics.
    """

    def f(qq, ww):
        m = sj.joint_model(nominal, qq, ww)
        return jnp.linalg.solve(m.Dbar, m.phi)

    def one(qq, ww, tt):
        qdd = forward_dynamics(plant, qq, ww, tt)
        _, dfdt = jax.jvp(f, (qq, ww), (ww, qdd))
        return -dfdt

    return jax.vmap(one)(jnp.asarray(q), jnp.asarray(qd), jnp.asarray(tau_applied))


#: scenarios per batched trajectory call of estimate_delta
BATCH = 16
_xi_batch = jax.jit(jax.vmap(xi_series, in_axes=(0, None, 0, 0, 0)))


@functools.partial(jax.jit, static_argnames=("t_final", "dt", "decimate"))
def _trajectories(host, controller, nominal, *, t_final, dt, decimate):
    """Decimated trajectories of a numpy Scenarios batch (leading batch axis), each scenario
    with its own controller initial state; one vmapped simulate()."""
    from spacejax.controllers import with_initial_state

    def one(s):
        ctrl = with_initial_state(controller, s.lam_hat0, s.v0)
        return sj.simulate(s.robot, ctrl, s.fault, s.reference, t_final=t_final, dt=dt,
                           x0=s.x0, model=nominal, decimate=decimate, dtype=s.x0.q.dtype)

    return jax.vmap(one)(host)


class DeltaEstimate(NamedTuple):
    """delta (2,) used, raw max |xi| (2,), its 99th percentile (2,), floor, scenario count."""

    delta: np.ndarray
    max_abs_xi: np.ndarray
    p99_abs_xi: np.ndarray
    floor: float
    n_scenarios: int
    n_samples: int

    def to_dict(self) -> dict:
        return {"delta": [float(x) for x in self.delta],
                "max_abs_xi": [float(x) for x in self.max_abs_xi],
                "p99_abs_xi": [float(x) for x in self.p99_abs_xi],
                "floor": float(self.floor), "n_scenarios": int(self.n_scenarios),
                "n_samples": int(self.n_samples), "method": "max |xi_i| along rollouts, "
                "nominal-model phi at plant states, JVP along (qd, qdd)"}


def estimate_delta(scenarios, controller, *, nominal: sj.RobotParams | None = None,
                   t_final: float = 30.0, dt: float = 1e-3, decimate: int = 10,
                   floor: float = DELTA_FLOOR, dtype=None) -> DeltaEstimate:
    """delta_i = max(floor, max over scenarios and samples of |xi_i|).

    Args:
      scenarios: a ``spacejax.Scenarios`` batch (simulated with full trajectories, in
        batches of :data:`BATCH`).
      controller: the controller driving the rollouts (e.g. ``smftc(paper_gains())``).
      nominal: the controller's model (default paper_robot()).
      decimate: evaluate xi at every ``decimate``-th sample.
    """
    nominal = sj.paper_robot() if nominal is None else nominal
    n = len(scenarios)
    n_steps = round(t_final / dt)
    dec = decimate if n_steps % decimate == 0 else 1
    dtype = np.dtype(jnp.result_type(float) if dtype is None else dtype)
    size = min(BATCH, n)  # every call has this many scenarios (the last one padded)
    ctrl, nom = cast_floats(controller, dtype), cast_floats(nominal, dtype)
    all_xi = []
    for lo in range(0, n, size):  # trajectories in batches (memory ~ size x samples)
        real = min(size, n - lo)
        host = cast_floats(scenarios.take(np.minimum(np.arange(lo, lo + size), n - 1)).numpy(), dtype)
        tr = _trajectories(host, ctrl, nom, t_final=float(t_final), dt=float(dt), decimate=dec)
        applied = np.asarray(tr.lam) * np.asarray(tr.tau)
        xi = np.asarray(_xi_batch(host.robot, nom, tr.q, tr.qd, applied.astype(dtype)))[:real]
        keep = (np.asarray(tr.t) < np.asarray(tr.t_fail)[:, None])[:real]  # before divergence
        xi = xi[keep]
        all_xi.append(xi[np.all(np.isfinite(xi), axis=1)])
    xi = np.concatenate(all_xi) if all_xi else np.zeros((0, 2))
    mx = np.abs(xi).max(axis=0) if xi.size else np.zeros(2)
    p99 = np.percentile(np.abs(xi), 99, axis=0) if xi.size else np.zeros(2)
    delta = np.maximum(mx, float(floor))
    return DeltaEstimate(delta=delta, max_abs_xi=mx, p99_abs_xi=p99, floor=float(floor),
                         n_scenarios=n, n_samples=int(xi.shape[0]))


__all__ = ["xi_series", "estimate_delta", "DeltaEstimate"]
