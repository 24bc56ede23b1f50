"""The computed-torque baseline (CTC) of eq. (37), on the nominal model and blind to the
actuator faults."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .._pytree import positive_finite, pytree_dataclass, repr_with_units
from ..dynamics import coriolis_entries, inertia_coefficients, joint_trig, mass_entries
from ..joint import dbar_entries
from .base import ControlInfo, Observation, RefSample


@pytree_dataclass
class CTC:
    """Computed-torque baseline of eq. (37) on the nominal model, blind to Lambda.

    ``s_eps`` only sets the S = ed + s_eps e that is logged for comparison with SMFTC.
    """

    kp: object
    kv: object
    s_eps: object

    def __repr__(self):
        return repr_with_units(self, {"kp": "1/s^2", "kv": "1/s", "s_eps": "1/s"})

    def init(self, dtype=None):
        return ()

    def step(self, state, obs: Observation, ref: RefSample, model, dt):
        """One sample of eq. (37): (tau, state, info)."""
        q, qd = obs.q, obs.qd  # joint by joint on scalars, as in SMFTC.step
        e = tuple(q[1 + i] - ref.q[i] for i in range(2))
        ed = tuple(qd[1 + i] - ref.qd[i] for i in range(2))
        E = inertia_coefficients(model)
        trig = joint_trig(q)
        c1, _, c2, _, c12, _ = trig
        d00, d01, d02, *_ = mass_entries(E, c1, c12, c2)
        b11, b12, b22 = dbar_entries(E, c1, c12, c2)
        w = (qd[0], qd[1], qd[2])
        h = coriolis_entries(E, trig, w)
        hqd = [h[3 * i] * w[0] + h[3 * i + 1] * w[1] + h[3 * i + 2] * w[2] for i in range(3)]
        cbar = (hqd[1] - d01 * (hqd[0] / d00), hqd[2] - d02 * (hqd[0] / d00))  # eq. (12)
        a = tuple(ref.qdd[i] - self.kv * ed[i] - self.kp * e[i] for i in range(2))
        tau = (b11 * a[0] + b12 * a[1] + cbar[0], b12 * a[0] + b22 * a[1] + cbar[1])  # eq. (37)
        S = jnp.stack([ed[i] + self.s_eps * e[i] for i in range(2)])
        return jnp.stack(tau), state, ControlInfo(S=S, lam_hat=jnp.ones_like(S))


def ctc(kp=10.0, kv=6.0, *, s_eps=3.0) -> CTC:
    """Computed-torque controller tau = Dbar (qdd_d - kv ed - kp e) + Cbar, eq. (37).

    Args:
      kp: position gain [1/s^2] (Section 5: 10). kv: rate gain [1/s] (Section 5: 6).
      s_eps: slope of the S logged for plots (SMFTC's eps = 3 by default).
    """
    positive_finite("ctc", "kp", kp)
    positive_finite("ctc", "kv", kv)
    positive_finite("ctc", "s_eps", s_eps)
    return CTC(kp=np.asarray(kp, float), kv=np.asarray(kv, float), s_eps=np.asarray(s_eps, float))
