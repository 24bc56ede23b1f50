"""Full 3-DOF dynamics of the free-floating robot, eq. (7): D(q) qdd + H(q, qd) qd = [0, tau].

Two implementations of the same model:

* ``method="energy"`` is the definition: the kinetic energy of eqs. (1)-(5) with the base
  velocity eliminated by zero linear momentum (eqs. (2)-(3)); D is its Hessian in qd and H
  is built from the Christoffel symbols of D, so Property 1 (Ddot - 2H skew) holds exactly.
* ``method="closed"`` (default, fast) is the appendix's closed form with its typos corrected
  (E3 and H(1,2), H(2,1), H(2,2); see docs/model.md). Tests check the two agree.

q = [theta0, theta1, theta2] (base attitude and the two joint angles, relative) [rad].
All functions act on one state; use ``jax.vmap`` for batches (of states or robots).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ._numerics import sincos
from .params import RobotParams

_METHODS = ("closed", "energy")


def _check_method(method):
    if method not in _METHODS:
        raise ValueError(f"method = {method!r} is invalid: must be one of {_METHODS}")


def barycentric_offsets(robot: RobotParams):
    """N0, N1, N2 of eq. (3) [m]: the base velocity is N0 e0' + N1 e1' + N2 e2'."""
    M = robot.m0 + robot.m1 + robot.m2
    n0 = -(robot.m1 + robot.m2) * robot.l0 / M
    n1 = -(robot.m1 * robot.a1 + robot.m2 * robot.l1) / M
    n2 = -robot.m2 * robot.a2 / M
    return n0, n1, n2


def inertia_coefficients(robot: RobotParams):
    """E1..E6 of the appendix [kg m^2], with E3 corrected.

    The appendix prints E3's link-1 term as m1 (N1 + l1)^2; the velocity of link 1's mass
    centre has N2 as its e2' coefficient (eq. (3)), so the term is m1 N2^2.
    The appendix's d1, d2 are the a1, a2 of eq. (1).
    """
    m0, m1, m2 = robot.m0, robot.m1, robot.m2
    l0, l1, a1, a2 = robot.l0, robot.l1, robot.a1, robot.a2
    n0, n1, n2 = barycentric_offsets(robot)
    e1 = 0.5 * (m0 * n0**2 + (m1 + m2) * (n0 + l0) ** 2 + robot.J0)
    e2 = 0.5 * (m0 * n1**2 + m1 * (n1 + a1) ** 2 + m2 * (n1 + l1) ** 2 + robot.J1)
    e3 = 0.5 * (m0 * n2**2 + m1 * n2**2 + m2 * (n2 + a2) ** 2 + robot.J2)  # corrected
    e4 = m0 * n0 * n1 + m1 * (n0 + l0) * (n1 + a1) + m2 * (n0 + l0) * (n1 + l1)
    e5 = m0 * n0 * n2 + m1 * (n0 + l0) * n2 + m2 * (n0 + l0) * (n2 + a2)
    e6 = m0 * n1 * n2 + m1 * (n1 + a1) * n2 + m2 * (n1 + l1) * (n2 + a2)
    return e1, e2, e3, e4, e5, e6


def joint_trig(q):
    """(c1, s1, c2, s2, c12, s12): cos/sin of theta1, theta2 and theta1 + theta2.

    Two polynomial sincos and one angle-sum identity (see ``_numerics.sincos``).
    """
    s1, c1 = sincos(q[1])
    s2, c2 = sincos(q[2])
    return c1, s1, c2, s2, c1 * c2 - s1 * s2, s1 * c2 + c1 * s2


def mass_entries(E, c1, c12, c2):
    """Upper triangle (d00, d01, d02, d11, d12, d22) of D from the appendix (0-based)."""
    e1, e2, e3, e4, e5, e6 = E
    d22 = 2 * e3
    d12 = 2 * e3 + e6 * c2
    d11 = 2 * e2 + 2 * e3 + 2 * e6 * c2
    d02 = 2 * e3 + e5 * c12 + e6 * c2
    d01 = 2 * e2 + 2 * e3 + e4 * c1 + e5 * c12 + 2 * e6 * c2
    d00 = 2 * (e1 + e2 + e3 + e4 * c1 + e5 * c12 + e6 * c2)
    return d00, d01, d02, d11, d12, d22


def _sym3(d00, d01, d02, d11, d12, d22):
    return jnp.stack([jnp.stack([d00, d01, d02]), jnp.stack([d01, d11, d12]),
                      jnp.stack([d02, d12, d22])])


def coriolis_closed(E, trig, qd):
    """Closed-form 3x3 Coriolis/centrifugal matrix H(q, qd) from the inertia coefficients
    ``E`` and ``joint_trig(q)``."""
    h = coriolis_entries(E, trig, qd)
    return jnp.stack([jnp.stack(h[0:3]), jnp.stack(h[3:6]), jnp.stack(h[6:9])])


def coriolis_entries(E, trig, qd):
    """The nine entries of H (row-major) from shared trig values; qd may be a tuple."""
    e1, e2, e3, e4, e5, e6 = E
    c1, s1, c2, s2, c12, s12 = trig
    w0, w1, w2 = qd[0], qd[1], qd[2]
    w01, w012 = w0 + w1, w0 + w1 + w2
    h00 = -(e4 * w1 * s1 + e5 * (w1 + w2) * s12 + e6 * w2 * s2)
    h01 = -(e4 * w01 * s1 + e5 * w012 * s12 + e6 * w2 * s2)  # corrected
    h02 = -(e5 * s12 + e6 * s2) * w012
    h10 = e4 * w0 * s1 + e5 * w0 * s12 - e6 * w2 * s2  # corrected
    h11 = -e6 * w2 * s2  # corrected
    h12 = -e6 * w012 * s2
    h20 = e5 * w0 * s12 + e6 * w01 * s2
    h21 = e6 * w01 * s2
    h22 = jnp.zeros_like(h21)
    return h00, h01, h02, h10, h11, h12, h20, h21, h22


def accelerations(E, trig, qd, tau):
    """qdd as a tuple of three scalars from shared trig values (the rollout's hot path).

    qd: three joint-rate scalars; tau: two torque scalars reaching the joints.
    """
    c1, _, c2, _, c12, _ = trig
    h = coriolis_entries(E, trig, qd)
    w0, w1, w2 = qd
    r0 = -(h[0] * w0 + h[1] * w1 + h[2] * w2)
    r1 = tau[0] - (h[3] * w0 + h[4] * w1 + h[5] * w2)
    r2 = tau[1] - (h[6] * w0 + h[7] * w1)
    return solve_sym3(*mass_entries(E, c1, c12, c2), (r0, r1, r2), stack=False)


def kinetic_energy(robot: RobotParams, q, qd):
    """Kinetic energy T of eqs. (4)-(5) [J], base velocity from eq. (3) (zero momentum)."""
    phi = jnp.cumsum(q)  # absolute angles of B0, B1, B2
    phid = jnp.cumsum(qd)
    edot = [phid[i] * jnp.stack([-jnp.sin(phi[i]), jnp.cos(phi[i])]) for i in range(3)]
    n0, n1, n2 = barycentric_offsets(robot)
    r0d = n0 * edot[0] + n1 * edot[1] + n2 * edot[2]  # eq. (3)
    r1d = r0d + robot.l0 * edot[0] + robot.a1 * edot[1]
    r2d = r0d + robot.l0 * edot[0] + robot.l1 * edot[1] + robot.a2 * edot[2]
    trans = robot.m0 * r0d @ r0d + robot.m1 * r1d @ r1d + robot.m2 * r2d @ r2d
    rot = robot.J0 * phid[0] ** 2 + robot.J1 * phid[1] ** 2 + robot.J2 * phid[2] ** 2
    return 0.5 * (trans + rot)


def _mass_energy(robot, q):
    return jax.hessian(kinetic_energy, argnums=2)(robot, q, jnp.zeros_like(q))


def christoffel(mass_fn, q):
    """Gamma[i, j, k] = 1/2 (dD_ij/dq_k + dD_ik/dq_j - dD_jk/dq_i) for ``mass_fn(q)``."""
    dD = jax.jacfwd(mass_fn)(q)  # dD[i, j, k] = dD_ij / dq_k
    return 0.5 * (dD + jnp.einsum("ikj->ijk", dD) - jnp.einsum("jki->ijk", dD))


def mass_matrix(robot: RobotParams, q, *, method: str = "closed"):
    """D(q) of eq. (7), (3, 3) [kg m^2]; symmetric positive definite, independent of theta0."""
    _check_method(method)
    q = jnp.asarray(q)
    if method == "energy":
        return _mass_energy(robot, q)
    c1, _, c2, _, c12, _ = joint_trig(q)
    return _sym3(*mass_entries(inertia_coefficients(robot), c1, c12, c2))


def coriolis_matrix(robot: RobotParams, q, qd, *, method: str = "closed"):
    """H(q, qd) of eq. (7), (3, 3) [kg m^2 / s], from Christoffel symbols of D."""
    _check_method(method)
    q, qd = jnp.asarray(q), jnp.asarray(qd)
    if method == "energy":
        return christoffel(lambda x: _mass_energy(robot, x), q) @ qd
    return coriolis_closed(inertia_coefficients(robot), joint_trig(q), qd)


def _adjugate3(d00, d01, d02, d11, d12, d22):
    a00 = d11 * d22 - d12 * d12
    a01 = d02 * d12 - d01 * d22
    a02 = d01 * d12 - d02 * d11
    a11 = d00 * d22 - d02 * d02
    a12 = d01 * d02 - d00 * d12
    a22 = d00 * d11 - d01 * d01
    inv_det = 1.0 / (d00 * a00 + d01 * a01 + d02 * a02)
    return a00, a01, a02, a11, a12, a22, inv_det


def _adj_solve(adj, r):
    a00, a01, a02, a11, a12, a22, inv_det = adj
    r0, r1, r2 = r[0], r[1], r[2]
    return ((a00 * r0 + a01 * r1 + a02 * r2) * inv_det,
            (a01 * r0 + a11 * r1 + a12 * r2) * inv_det,
            (a02 * r0 + a12 * r1 + a22 * r2) * inv_det)


def solve_sym3(d00, d01, d02, d11, d12, d22, r, stack=True):
    """Solve the symmetric 3x3 system D x = r by the adjugate (no pivoting: D is SPD)."""
    x = _adj_solve(_adjugate3(d00, d01, d02, d11, d12, d22), r)
    return jnp.stack(x) if stack else x


def forward_dynamics(robot: RobotParams, q, qd, tau, *, method: str = "closed"):
    """Accelerations qdd (3,) [rad/s^2] of eq. (7) for joint torques tau (2,) [N m].

    tau is the torque that reaches the joints (after any actuator fault, Lambda tau).
    """
    _check_method(method)
    q, qd, tau = jnp.asarray(q), jnp.asarray(qd), jnp.asarray(tau)
    rhs = jnp.concatenate([jnp.zeros_like(tau[:1]), tau])
    if method == "energy":
        D = mass_matrix(robot, q, method="energy")
        H = coriolis_matrix(robot, q, qd, method="energy")
        return jnp.linalg.solve(D, rhs - H @ qd)
    return jnp.stack(accelerations(inertia_coefficients(robot), joint_trig(q),
                                   (qd[0], qd[1], qd[2]), (tau[0], tau[1])))


def angular_momentum(robot: RobotParams, q, qd, *, method: str = "closed"):
    """Total angular momentum about the system mass centre, D[0, :] qd [kg m^2 / s]."""
    return mass_matrix(robot, q, method=method)[0] @ jnp.asarray(qd)


def energy(robot: RobotParams, q, qd, *, method: str = "closed"):
    """Kinetic energy 1/2 qd^T D qd [J] (the potential energy is zero, Section 2)."""
    qd = jnp.asarray(qd)
    return 0.5 * qd @ mass_matrix(robot, q, method=method) @ qd
