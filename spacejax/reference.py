"""Desired joint trajectories q_rd(t): per-joint sinusoids with analytic derivatives."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ._numerics import sincos
from ._pytree import check_field, check_joint_shape, float_leaf, pytree_dataclass, repr_with_units


@pytree_dataclass
class SineReference:
    """q_rd,i(t) = offset_i + amplitude_i sin(omega_i t + phase_i). Leaves (2,) each.

    Attributes:
      amplitude: [rad]; omega: angular frequency [rad/s]; phase: [rad]; offset: [rad].
    """

    amplitude: object
    omega: object
    phase: object
    offset: object

    def __post_init__(self):
        for name in ("amplitude", "omega", "phase", "offset"):
            check_joint_shape("SineReference", name, getattr(self, name))
            check_field("SineReference", name, getattr(self, name), "finite",
                        lambda a: np.isfinite(a))
        check_field("SineReference", "omega", self.omega, ">= 0 [rad/s]", lambda a: a >= 0)

    def __repr__(self):
        return repr_with_units(self, {"amplitude": "rad", "omega": "rad/s", "phase": "rad",
                                      "offset": "rad"})


def sine_reference(amplitude=(1.0, 1.0), omega=(0.2 * np.pi, 0.2 * np.pi),
                   phase=(0.0, 0.5 * np.pi), offset=(0.0, 0.0)) -> SineReference:
    return SineReference(float_leaf(amplitude), float_leaf(omega), float_leaf(phase), float_leaf(offset))


def paper_reference() -> SineReference:
    """Section 5: theta1d = sin(0.2 pi t), theta2d = cos(0.2 pi t)."""
    return sine_reference()


def evaluate(ref: SineReference, t):
    """(q_rd, qd_rd, qdd_rd), each (2,), at time t [s] (batched leaves give (..., 2))."""
    A, w = jnp.asarray(ref.amplitude), jnp.asarray(ref.omega)
    phase, offset = jnp.asarray(ref.phase), jnp.asarray(ref.offset)
    # joint by joint on scalars (see faults.fault_gains)
    out = [_sine(A[..., i], w[..., i], phase[..., i], offset[..., i], t) for i in range(2)]
    return tuple(jnp.stack(parts, -1) for parts in zip(*out))


def _sine(A, w, phase, offset, t):
    s, c = sincos(w * t + phase)
    return offset + A * s, A * w * c, -A * w * w * s
