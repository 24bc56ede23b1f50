"""Reduced joint dynamics, eqs. (9)-(15): Dbar(q) qdd_r + Cbar(q, qd) = Lambda tau.

With q_r = [theta1, theta2] and the base row (9) eliminated. Hbar holds the Christoffel
symbols of Dbar w.r.t. q_r (the quasi-linearisation of eq. (13)) and phi = Cbar - Hbar qd_r.
At zero angular momentum the reduced system is the Lagrangian system of Dbar (Routh
reduction with zero momentum has no gyroscopic term), so phi = 0 there; it is non-zero
only with momentum or a model that differs from the plant.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from .dynamics import coriolis_closed, inertia_coefficients, joint_trig, mass_entries
from .params import RobotParams


class JointModel(NamedTuple):
    """Terms of the reduced joint model at one state.

    Attributes:
      Dbar: (2, 2) joint-space inertia D22 - D21 D11^-1 D12 [kg m^2].
      Hbar: (2, 2) Christoffel matrix of Dbar w.r.t. q_r [kg m^2 / s].
      Cbar: (2,) Coriolis/centrifugal term of eq. (12) [N m].
      phi: (2,) Cbar - Hbar qd_r of eq. (15) [N m].
    """

    Dbar: jax.Array
    Hbar: jax.Array
    Cbar: jax.Array
    phi: jax.Array


def dbar_entries(E, c1, c12, c2):
    """(Dbar11, Dbar12, Dbar22) of the joint-space inertia eq. (12), from the inertia
    coefficients ``E`` and the cosines c1, c12, c2 (scalars or batch vectors)."""
    d00, d01, d02, d11, d12, d22 = mass_entries(E, c1, c12, c2)
    inv = 1.0 / d00
    return d11 - d01 * d01 * inv, d12 - d01 * d02 * inv, d22 - d02 * d02 * inv


def dbar_hbar_entries(E, trig, qd_r):
    """As :func:`dbar_and_hbar`, with Hbar as nested tuples of scalars ((h11, h12), (h21, h22))."""
    c1, s1, c2, s2, c12, s12 = trig
    z = jnp.zeros_like(c1)
    f = lambda a, b, c: dbar_entries(E, a, b, c)
    b, db1 = jax.jvp(f, (c1, c12, c2), (-s1, -s12, z))
    _, db2 = jax.jvp(f, (c1, c12, c2), (z, -s12, -s2))
    # dB[k][i][j] = d Dbar_ij / d theta_{k+1}
    mat = lambda e: ((e[0], e[1]), (e[1], e[2]))
    dB = (mat(db1), mat(db2))
    w = (qd_r[0], qd_r[1])
    H = tuple(tuple(sum(0.5 * (dB[k][i][j] + dB[j][i][k] - dB[i][j][k]) * w[k] for k in range(2))
                    for j in range(2)) for i in range(2))  # eq. (13)
    return b, H


def dbar_and_hbar(E, trig, qd_r):
    """Dbar entries (b11, b12, b22) and Hbar (2, 2) from shared trig values.

    The partial derivatives of Dbar w.r.t. theta1 and theta2 are JVPs through the trig
    values (d cos(x)/dx = -sin(x)), so no sin/cos is evaluated twice.
    """
    b, H = dbar_hbar_entries(E, trig, qd_r)
    return b, jnp.stack([jnp.stack(H[0]), jnp.stack(H[1])])


def inv_sym2(b11, b12, b22):
    inv_det = 1.0 / (b11 * b22 - b12 * b12)
    return b22 * inv_det, -b12 * inv_det, b11 * inv_det


def joint_inertia(robot: RobotParams, q):
    """Dbar(q) (2, 2) [kg m^2], eq. (12)."""
    c1, _, c2, _, c12, _ = joint_trig(jnp.asarray(q))
    b11, b12, b22 = dbar_entries(inertia_coefficients(robot), c1, c12, c2)
    return jnp.stack([jnp.stack([b11, b12]), jnp.stack([b12, b22])])


def joint_model(robot: RobotParams, q, qd) -> JointModel:
    """Dbar, Hbar, Cbar and phi of eqs. (12)-(15) at the full state (q, qd)."""
    q, qd = jnp.asarray(q), jnp.asarray(qd)
    E = inertia_coefficients(robot)
    trig = joint_trig(q)
    c1, _, c2, _, c12, _ = trig
    (b11, b12, b22), Hbar = dbar_and_hbar(E, trig, qd[1:])
    d00, d01, d02, *_ = mass_entries(E, c1, c12, c2)
    hqd = coriolis_closed(E, trig, qd) @ qd
    # eq. (12): Cbar = (H2. - D21 D11^-1 H1.) qd, written with the Coriolis vector H qd
    Cbar = hqd[1:] - jnp.stack([d01, d02]) * (hqd[0] / d00)
    Dbar = jnp.stack([jnp.stack([b11, b12]), jnp.stack([b12, b22])])
    return JointModel(Dbar=Dbar, Hbar=Hbar, Cbar=Cbar, phi=Cbar - Hbar @ qd[1:])


def base_rate(robot: RobotParams, q, qd_r):
    """theta0_dot = -D11^-1 D12 qd_r [rad/s]: zero angular momentum, integral of eq. (9)."""
    q = jnp.asarray(q)
    qd_r = jnp.asarray(qd_r)
    c1, _, c2, _, c12, _ = joint_trig(q)
    d00, d01, d02, *_ = mass_entries(inertia_coefficients(robot), c1, c12, c2)
    return -(d01 * qd_r[0] + d02 * qd_r[1]) / d00


def joint_accelerations(robot: RobotParams, q, qd, tau):
    """qdd_r (2,) from the reduced model (12): Dbar^-1 (tau - Cbar) [rad/s^2]."""
    m = joint_model(robot, q, qd)
    return jnp.linalg.solve(m.Dbar, jnp.asarray(tau) - m.Cbar)
