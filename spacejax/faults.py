"""Actuator gain faults, eq. (14): the plant receives Lambda(t) tau, Lambda = diag(lam_1, lam_2)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ._pytree import check_field, check_joint_shape, float_leaf, pytree_dataclass, repr_with_units


@pytree_dataclass
class FaultScenario:
    """Per-joint gain fault. Leaves may carry a leading batch axis.

    Attributes:
      t_fault: (2,) onset time of each joint's fault [s], finite and >= 0.
      lam: (2,) residual gain after the fault, in (0, 1] (1 = healthy).
      ramp: (2,) duration of the degradation [s], >= 0: 0 is an abrupt step as in
        eq. (38); > 0 a linear (incipient) decline from 1 to ``lam`` over ``ramp`` seconds.
    """

    t_fault: object
    lam: object
    ramp: object

    def __post_init__(self):
        for name in ("t_fault", "lam", "ramp"):
            check_joint_shape("FaultScenario", name, getattr(self, name))
        check_field("FaultScenario", "t_fault", self.t_fault, "finite and >= 0 [s]",
                    lambda a: np.isfinite(a) & (a >= 0))
        check_field("FaultScenario", "lam", self.lam, "in (0, 1]",
                    lambda a: np.isfinite(a) & (a > 0) & (a <= 1))
        check_field("FaultScenario", "ramp", self.ramp, "finite and >= 0 [s]",
                    lambda a: np.isfinite(a) & (a >= 0))

    def __repr__(self):
        return repr_with_units(self, {"t_fault": "s", "ramp": "s"})


def step_fault(t_fault=(10.0, 15.0), lam=(0.3, 0.6), ramp=(0.0, 0.0)) -> FaultScenario:
    """Faults starting at ``t_fault`` leaving gains ``lam`` (abrupt unless ``ramp`` > 0)."""
    return FaultScenario(t_fault=float_leaf(t_fault), lam=float_leaf(lam), ramp=float_leaf(ramp))


def paper_fault() -> FaultScenario:
    """Eq. (38): joint 1 keeps 30 % of its gain from 10 s, joint 2 keeps 60 % from 15 s."""
    return step_fault((10.0, 15.0), (0.3, 0.6))


def no_fault() -> FaultScenario:
    """Lambda = I for all t (case 5.1)."""
    return step_fault((0.0, 0.0), (1.0, 1.0))


def fault_gains(fault: FaultScenario, t):
    """Lambda(t) diagonal (2,) at time t [s] (leaves with a leading batch axis give (..., 2))."""
    t_fault = jnp.asarray(fault.t_fault)
    ramp = jnp.asarray(fault.ramp)
    lam = jnp.asarray(fault.lam)
    # joint by joint on scalars: under vmap every intermediate is then one contiguous batch
    # vector (measured ~1.5x faster rollouts on CPU than (batch, 2) arrays)
    return jnp.stack([_gain(t_fault[..., i], ramp[..., i], lam[..., i], t) for i in range(2)], -1)


def _gain(t_fault, ramp, lam, t):
    abrupt = ramp <= 0
    frac_ramp = jnp.clip((t - t_fault) / jnp.where(abrupt, 1.0, ramp), 0.0, 1.0)
    frac = jnp.where(abrupt, (t >= t_fault).astype(frac_ramp.dtype), frac_ramp)
    return 1.0 - (1.0 - lam) * frac


def first_onset(fault: FaultScenario):
    """Earliest onset among faulty joints (lam < 1) [s]; 0 when no joint is faulty."""
    lam = jnp.asarray(fault.lam)
    t_fault = jnp.asarray(fault.t_fault)
    faulty = lam < 1
    return jnp.where(faulty.any(), jnp.min(jnp.where(faulty, t_fault, jnp.inf)), 0.0)
