"""Physics checks of the full model (eq. (7)) and the reduced joint model (eqs. (9)-(15)).

References used here, from the most to the least independent of spacejax:

* a sympy derivation of T from eqs. (1)-(5) (``test_sympy_reference_matches_closed_form``);
* the Lagrange Coriolis vector ``Ddot qd - dT/dq`` built from ``kinetic_energy`` alone,
  which does not depend on how H is factored (``_lagrange_coriolis``);
* ``method="energy"`` (Hessian of T, Christoffel symbols) against ``method="closed"``;
* the appendix transcribed AS PRINTED (``_printed_*``), to pin down each typo.

Indices in test names follow the paper (1-based: H(1,2) is ``H[0, 1]``).
All checks run in float64 (tests/conftest.py) unless they say otherwise.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import sympy as sp
from jax.test_util import check_grads
from scipy.integrate import solve_ivp

from spacejax import (RobotParams, angular_momentum, base_rate, coriolis_matrix, energy,
                      forward_dynamics, inertia_coefficients, joint_accelerations,
                      joint_inertia, joint_model, kinetic_energy, mass_matrix, paper_robot)

METHODS = ("closed", "energy")
N_BATCH = 512


# --------------------------------------------------------------------------- helpers

def random_robots(seed: int, n: int) -> RobotParams:
    """n valid robots (batched leaves): log-uniform masses/inertias/lengths, a_i in [0, l_i].

    The first two robots sit on the boundary of the admissible a_i (a = 0 and a = l).
    """
    rng = np.random.default_rng(seed)

    def logu(lo, hi):
        return np.exp(rng.uniform(np.log(lo), np.log(hi), n))

    l1, l2 = logu(0.2, 5.0), logu(0.2, 5.0)
    u1, u2 = rng.uniform(0.0, 1.0, n), rng.uniform(0.0, 1.0, n)
    u1[:2], u2[:2] = (0.0, 1.0), (1.0, 0.0)
    return RobotParams(m0=logu(1.0, 200.0), m1=logu(0.1, 20.0), m2=logu(0.1, 20.0),
                       J0=logu(0.5, 200.0), J1=logu(0.01, 10.0), J2=logu(0.01, 10.0),
                       l0=logu(0.1, 3.0), l1=l1, l2=l2, a1=u1 * l1, a2=u2 * l2)


def random_states(seed: int, n: int):
    """q (n, 3) [rad] (|theta0| < 4 pi, |theta_i| < 2 pi), qd (n, 3) [rad/s], tau (n, 2) [N m]."""
    rng = np.random.default_rng(seed)
    q = rng.uniform(-np.pi, np.pi, (n, 3)) * np.array([4.0, 2.0, 2.0])
    qd = rng.normal(0.0, 1.5, (n, 3))
    tau = rng.normal(0.0, 5.0, (n, 2))
    return q, qd, tau


def robot_at(robots: RobotParams, i: int) -> RobotParams:
    return jax.tree_util.tree_map(lambda x: x[i], robots)


def robot_at_slice(robots: RobotParams, rows: slice) -> RobotParams:
    return jax.tree_util.tree_map(lambda x: x[rows], robots)


def rel_err(a, b, axes=(-2, -1)):
    """Per-sample max |a - b| / max |b| over ``axes``."""
    a, b = np.asarray(a), np.asarray(b)
    return np.max(np.abs(a - b), axis=axes) / np.max(np.abs(b), axis=axes)


def christoffel_matrix(mass_fn, q, qd):
    """H_ij = sum_k 1/2 (dD_ij/dq_k + dD_ik/dq_j - dD_jk/dq_i) qd_k (test's own copy)."""
    dD = jax.jacfwd(mass_fn)(q)  # dD[i, j, k] = dD_ij / dq_k
    gamma = 0.5 * (dD + jnp.transpose(dD, (0, 2, 1)) - jnp.transpose(dD, (2, 0, 1)))
    return gamma @ qd


def _lagrange_coriolis(robot, q, qd):
    """c = d/dt(dT/dqd) - D qdd - dT/dq = (d/dq dT/dqd) qd - dT/dq, from T alone.

    Independent of any factorisation c = H qd, so it judges H qd unambiguously.
    """
    p = lambda x: jax.grad(kinetic_energy, argnums=2)(robot, x, qd)
    return jax.jvp(p, (q,), (qd,))[1] - jax.grad(kinetic_energy, argnums=1)(robot, q, qd)


def _ddot(robot, q, qd, method):
    """dD/dt = (dD/dq) qd by forward-mode autodiff."""
    return jax.jvp(lambda x: mass_matrix(robot, x, method=method), (q,), (qd,))[1]


# --------------------------------------------------------------- appendix, AS PRINTED

def _printed_E(robot):
    """E1..E6 exactly as printed in the appendix, with its d1, d2 read as a1, a2.

    E3's link-1 term is printed m1 (N1 + l1)^2 (the typo under test).
    """
    m0, m1, m2, J0, J1, J2 = robot.m0, robot.m1, robot.m2, robot.J0, robot.J1, robot.J2
    l0, l1, d1, d2 = robot.l0, robot.l1, robot.a1, robot.a2
    M = m0 + m1 + m2
    N0, N1, N2 = -(m1 + m2) * l0 / M, -(m1 * d1 + m2 * l1) / M, -m2 * d2 / M  # eq. (3)
    E1 = 0.5 * (m0 * N0**2 + m1 * (N0 + l0) ** 2 + m2 * (N0 + l0) ** 2 + J0)
    E2 = 0.5 * (m0 * N1**2 + m1 * (N1 + d1) ** 2 + m2 * (N1 + l1) ** 2 + J1)
    E3 = 0.5 * (m0 * N2**2 + m1 * (N1 + l1) ** 2 + m2 * (N2 + d2) ** 2 + J2)  # as printed
    E4 = m0 * N0 * N1 + m1 * (N0 + l0) * (N1 + d1) + m2 * (N0 + l0) * (N1 + l1)
    E5 = m0 * N0 * N2 + m1 * (N0 + l0) * N2 + m2 * (N0 + l0) * (N2 + d2)
    E6 = m0 * N1 * N2 + m1 * (N1 + d1) * N2 + m2 * (N1 + l1) * (N2 + d2)
    return E1, E2, E3, E4, E5, E6


def _corrected_E3(robot):
    m0, m1, m2 = robot.m0, robot.m1, robot.m2
    N2 = -m2 * robot.a2 / (m0 + m1 + m2)
    return 0.5 * (m0 * N2**2 + m1 * N2**2 + m2 * (N2 + robot.a2) ** 2 + robot.J2)


def _printed_D(E, q):
    E1, E2, E3, E4, E5, E6 = E
    c1, c2, c12 = jnp.cos(q[1]), jnp.cos(q[2]), jnp.cos(q[1] + q[2])
    D11 = 2 * (E1 + E2 + E3 + E4 * c1 + E5 * c12 + E6 * c2)
    D12 = 2 * E2 + 2 * E3 + E4 * c1 + E5 * c12 + 2 * E6 * c2
    D13 = 2 * E3 + E5 * c12 + E6 * c2
    D22 = 2 * E2 + 2 * E3 + 2 * E6 * c2
    D23 = 2 * E3 + E6 * c2
    D33 = 2 * E3 + 0 * c1
    return jnp.array([[D11, D12, D13], [D12, D22, D23], [D13, D23, D33]])


def _printed_H(E, q, qd):
    """The appendix's H, every entry as printed (1-based names, 0-based storage)."""
    _, _, _, E4, E5, E6 = E
    s1, s2, s12 = jnp.sin(q[1]), jnp.sin(q[2]), jnp.sin(q[1] + q[2])
    w0, w1, w2 = qd[0], qd[1], qd[2]
    H11 = -E4 * w1 * s1 - E5 * (w1 + w2) * s12 - E6 * w2 * s2
    H12 = -2 * E4 * (w0 + w1) * s1 - E5 * (w1 + w2) * s12 - E6 * w2 * s2  # as printed
    H13 = -E5 * (w0 + w1 + w2) * s12 - E6 * (w0 + w1 + w2) * s2
    H21 = E5 * w0 * s12 - E6 * w2 * s2  # as printed
    H22 = E4 * w0 * s1 - E6 * w2 * s2  # as printed
    H23 = -E6 * (w0 + w1 + w2) * s2
    H31 = E5 * w0 * s12 + E6 * (w0 + w1) * s2
    H32 = E6 * (w0 + w1) * s2
    H33 = 0 * s1
    return jnp.array([[H11, H12, H13], [H21, H22, H23], [H31, H32, H33]])


def _printed_model(robot):
    """D and H of the appendix exactly as printed (E3 and H typos included)."""
    E = _printed_E(robot)
    return (lambda q: _printed_D(E, q)), (lambda q, qd: _printed_H(E, q, qd))


def _printed_forward_dynamics(robot, q, qd, tau):
    D_fn, H_fn = _printed_model(robot)
    rhs = jnp.concatenate([jnp.zeros(1), tau])
    return jnp.linalg.solve(D_fn(q), rhs - H_fn(q, qd) @ qd)


# ------------------------------------------------ the shared batch of robots and states

N_PAPER = 8  # the first N_PAPER rows are the paper's robot (Section 5, a_i = l_i / 2)


def _with_paper_robot(robots: RobotParams) -> RobotParams:
    return jax.tree_util.tree_map(lambda p, r: np.concatenate([np.full(N_PAPER, p), r]),
                                  paper_robot(), robots)


ROBOTS = _with_paper_robot(random_robots(0, N_BATCH - N_PAPER))
Q, QD, TAU = random_states(1, N_BATCH)
PSI = np.random.default_rng(3).normal(size=(N_BATCH, 3))
TH0 = np.random.default_rng(7).uniform(-50.0, 50.0, N_BATCH)
Q_ZERO = np.zeros(3)
Q_90 = np.array([0.0, np.pi / 2, np.pi / 2])


def _terms(r, q, qd, tau, psi, th0):
    """Every quantity the batched tests compare, at one robot/state (vmapped, jitted once)."""
    out = {}
    for m in METHODS:
        D = mass_matrix(r, q, method=m)
        H = coriolis_matrix(r, q, qd, method=m)
        Ddot = _ddot(r, q, qd, m)
        out.update({
            f"D_{m}": D, f"H_{m}": H, f"Ddot_{m}": Ddot,
            f"D_shift_{m}": mass_matrix(r, q.at[0].set(th0), method=m),
            f"qdd_{m}": forward_dynamics(r, q, qd, tau, method=m),
            f"L_{m}": angular_momentum(r, q, qd, method=m),
            f"T_{m}": energy(r, q, qd, method=m),
            f"quad_{m}": psi @ (Ddot - 2 * H) @ psi,
        })
    out["T"] = kinetic_energy(r, q, qd)
    out["T_shift"] = kinetic_energy(r, q.at[0].set(th0), qd)
    out["c_lagrange"] = _lagrange_coriolis(r, q, qd)
    # the appendix as printed
    E_true = inertia_coefficients(r)
    out["E_printed"] = jnp.stack(_printed_E(r))
    out["E_spacejax"] = jnp.stack(E_true)
    out["E3_corrected"] = _corrected_E3(r)
    out["D_printed_formula_true_E"] = _printed_D(E_true, q)
    out["D_printed"] = _printed_model(r)[0](q)
    out["H_printed"] = _printed_H(E_true, q, qd)  # E3 does not enter H
    out["qdd_printed"] = _printed_forward_dynamics(r, q, qd, tau)
    out["D_zero"] = mass_matrix(r, jnp.asarray(Q_ZERO), method="energy")
    out["D_90"] = mass_matrix(r, jnp.asarray(Q_90), method="energy")
    # reduced joint model
    qd0 = qd.at[0].set(base_rate(r, q, qd[1:]))  # zero angular momentum
    out["qd0"] = qd0
    out["L0"] = angular_momentum(r, q, qd0)
    out["qdd_closed_0"] = forward_dynamics(r, q, qd0, tau)
    out["acc_red"] = joint_accelerations(r, q, qd, tau)
    out["acc_red_0"] = joint_accelerations(r, q, qd0, tau)
    De = out["D_energy"]
    out["Dbar"] = joint_inertia(r, q)
    out["schur"] = De[1:, 1:] - jnp.outer(De[1:, 0], De[0, 1:]) / De[0, 0]
    out["Dbar_dot"] = jax.jvp(lambda x: joint_inertia(r, x), (q,), (qd,))[1]
    out["Hbar_ref"] = christoffel_matrix(
        lambda qr: joint_inertia(r, jnp.concatenate([q[:1], qr])), q[1:], qd[1:])
    for tag, v in (("", qd), ("0", qd0), ("1", qd0.at[0].add(0.5))):
        jm = joint_model(r, q, v)
        out.update({f"jm{tag}_{k}": getattr(jm, k) for k in jm._fields})
    return out


# The tests need no optimised code, and XLA's CPU back end is the slow part of the suite.
# Without the (MLIR) fusion emitters the _terms_batch program compiles in about half the
# CPU time (measured: 8.5 -> 4.7 s on the 2-core VM); the results are checked the same way.
_FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True,
                 "xla_cpu_use_fusion_emitters": False}
_terms_batch = jax.jit(jax.vmap(_terms), compiler_options=_FAST_COMPILE)


@pytest.fixture(scope="module")
def terms():
    return {k: np.asarray(v) for k, v in _terms_batch(ROBOTS, Q, QD, TAU, PSI, TH0).items()}


# ------------------------------------------------------------- 1. D is SPD, cyclic th0

@pytest.mark.parametrize("method", METHODS)
def test_mass_matrix_spd_and_independent_of_theta0(terms, method):
    D = terms[f"D_{method}"]
    scale = np.max(np.abs(D), axis=(1, 2))
    asym = np.max(np.abs(D - np.swapaxes(D, 1, 2)), axis=(1, 2)) / scale
    assert asym.max() <= 1e-14, asym.max()
    eig = np.linalg.eigvalsh(D)
    assert eig.min() > 0.0, eig.min()
    np.linalg.cholesky(D)  # raises LinAlgError if any D is not positive definite
    print(f"\n[{method}] min eig(D)/max eig(D) over {N_BATCH} robots/states: "
          f"{(eig[:, 0] / eig[:, -1]).min():.3e}")
    # theta0 is cyclic: D (and T) do not depend on it
    assert rel_err(terms[f"D_shift_{method}"], D).max() <= 1e-13
    if method == "closed":  # theta0 does not even enter the closed form
        assert rel_err(terms["D_shift_closed"], D).max() <= 1e-15
    np.testing.assert_allclose(terms["T_shift"], terms["T"], rtol=1e-12)
    assert np.ptp(Q[:, 0] - TH0) > 10.0  # the shift is not trivial


def test_mass_matrix_spd_on_grid_paper_robot():
    g = np.linspace(-np.pi, np.pi, 64)
    t1, t2 = np.meshgrid(g, g)
    qg = np.stack([np.zeros(t1.size), t1.ravel(), t2.ravel()], 1)
    Dg = np.asarray(jax.jit(jax.vmap(lambda q: mass_matrix(paper_robot(), q)))(qg))
    assert np.linalg.eigvalsh(Dg).min() > 0.0


@pytest.mark.parametrize("method", METHODS)
def test_energy_is_half_qd_D_qd(terms, method):
    """energy() = 1/2 qd^T D qd equals T of eqs. (4)-(5) (D really is the Hessian of T)."""
    np.testing.assert_allclose(terms[f"T_{method}"], terms["T"], rtol=1e-11)
    assert np.all(terms["T"] > 0)


# ------------------------------------------------------------------------ 2. Property 1

@pytest.mark.parametrize("method", METHODS)
def test_property1_skew_symmetry(terms, method):
    """Ddot - 2H is skew symmetric (Property 1), Ddot by jax.jvp of mass_matrix along qd."""
    Ddot = terms[f"Ddot_{method}"]
    S = Ddot - 2 * terms[f"H_{method}"]
    scale = np.max(np.abs(Ddot), axis=(1, 2))
    sym_part = np.max(np.abs(S + np.swapaxes(S, 1, 2)), axis=(1, 2)) / scale
    print(f"\n[{method}] max |S + S^T| / max |Ddot| = {sym_part.max():.3e}")
    assert sym_part.max() <= 1e-12
    quad = np.abs(terms[f"quad_{method}"]) / (scale * np.sum(PSI**2, 1))
    assert quad.max() <= 1e-12
    assert np.median(scale) > 1e-2  # non-vacuous: Ddot is not zero


# ------------------------------------------------------- 3. closed form == energy model

def test_closed_form_matches_energy_model(terms):
    """Closed form (appendix, corrected) == Hessian/Christoffel model, 1e-10 relative."""
    t = terms
    errs = {
        "D": rel_err(t["D_closed"], t["D_energy"]).max(),
        "H": rel_err(t["H_closed"], t["H_energy"]).max(),
        "H qd": rel_err(np.einsum("nij,nj->ni", t["H_closed"], QD), t["c_lagrange"],
                        axes=-1).max(),
        "qdd": rel_err(t["qdd_closed"], t["qdd_energy"], axes=-1).max(),
        "L": (np.abs(t["L_closed"] - t["L_energy"]) / np.abs(t["L_energy"])).max(),
        "T": (np.abs(t["T_closed"] - t["T_energy"]) / t["T_energy"]).max(),
    }
    print(f"\nclosed vs energy over {N_BATCH} robots/states, max relative difference: "
          + ", ".join(f"{k} {v:.2e}" for k, v in errs.items()))
    for k, v in errs.items():
        assert v <= 1e-10, (k, v)
    # the energy model's own H qd is the Lagrange Coriolis vector too
    assert rel_err(np.einsum("nij,nj->ni", t["H_energy"], QD), t["c_lagrange"],
                   axes=-1).max() <= 1e-10


# --------------------------------------------------------------- 4. sympy reference

@pytest.fixture(scope="module")
def sympy_model():
    """D, H, T of eqs. (1)-(5) by sympy, lambdified: D = Hessian of T, H by Christoffel."""
    th = sp.symbols("theta0:3")
    w = sp.symbols("w0:3")
    m0, m1, m2, J0, J1, J2, l0, l1, a1, a2 = sp.symbols(
        "m0 m1 m2 J0 J1 J2 l0 l1 a1 a2", positive=True)
    phi = [th[0], th[0] + th[1], th[0] + th[1] + th[2]]
    phid = [w[0], w[0] + w[1], w[0] + w[1] + w[2]]
    e = [sp.Matrix([sp.cos(p), sp.sin(p)]) for p in phi]  # eq. (1)
    edot = [sp.Matrix([-sp.sin(p), sp.cos(p)]) * pd for p, pd in zip(phi, phid)]
    v0 = sp.Matrix(sp.symbols("vx vy"))
    v1 = v0 + l0 * edot[0] + a1 * edot[1]  # time derivative of eq. (1)
    v2 = v0 + l0 * edot[0] + l1 * edot[1] + a2 * edot[2]
    sol = sp.solve(list(m0 * v0 + m1 * v1 + m2 * v2), list(v0), dict=True)[0]  # eq. (2)
    r0d, r1d, r2d = (v.subs(sol) for v in (v0, v1, v2))
    # eq. (3) as printed agrees with the solution of eq. (2)
    M = m0 + m1 + m2
    N0, N1, N2 = -(m1 + m2) * l0 / M, -(m1 * a1 + m2 * l1) / M, -m2 * a2 / M
    eq3 = [N0 * edot[0] + N1 * edot[1] + N2 * edot[2],
           (N0 + l0) * edot[0] + (N1 + a1) * edot[1] + N2 * edot[2],
           (N0 + l0) * edot[0] + (N1 + l1) * edot[1] + (N2 + a2) * edot[2]]
    for a, b in zip((r0d, r1d, r2d), eq3):
        assert sp.simplify(a - b) == sp.zeros(2, 1)
    assert e[0].norm() != 0  # e_i are unit vectors along the body x axes
    T = sp.Rational(1, 2) * (m0 * r0d.dot(r0d) + m1 * r1d.dot(r1d) + m2 * r2d.dot(r2d)
                             + J0 * phid[0] ** 2 + J1 * phid[1] ** 2 + J2 * phid[2] ** 2)
    D = sp.hessian(T, w)  # eqs. (4)-(7)
    H = sp.Matrix(3, 3, lambda i, j: sum(
        sp.Rational(1, 2) * (sp.diff(D[i, j], th[k]) + sp.diff(D[i, k], th[j])
                             - sp.diff(D[j, k], th[i])) * w[k] for k in range(3)))
    args = (th, w, (m0, m1, m2, J0, J1, J2, l0, l1, a1, a2))
    return {name: sp.lambdify(args, expr, modules="numpy", cse=True)
            for name, expr in (("T", T), ("D", D), ("H", H))}


def test_sympy_reference_matches_closed_form(sympy_model):
    worst = {"T": 0.0, "D": 0.0, "H": 0.0, "qdd": 0.0}
    cases = [(paper_robot(), Q[i], QD[i], TAU[i]) for i in range(3)]
    cases += [(robot_at(ROBOTS, i), Q[i], QD[i], TAU[i]) for i in range(N_PAPER, N_PAPER + 12)]
    for robot, q, qd, tau in cases:
        p = tuple(float(getattr(robot, n)) for n in
                  ("m0", "m1", "m2", "J0", "J1", "J2", "l0", "l1", "a1", "a2"))
        T_s = float(sympy_model["T"](tuple(q), tuple(qd), p))
        D_s = np.array(sympy_model["D"](tuple(q), tuple(qd), p), float)
        H_s = np.array(sympy_model["H"](tuple(q), tuple(qd), p), float)
        qdd_s = np.linalg.solve(D_s, np.concatenate([[0.0], tau]) - H_s @ qd)
        worst["T"] = max(worst["T"], abs(float(kinetic_energy(robot, q, qd)) - T_s) / T_s)
        worst["D"] = max(worst["D"], rel_err(mass_matrix(robot, q), D_s))
        worst["H"] = max(worst["H"], rel_err(coriolis_matrix(robot, q, qd), H_s))
        worst["qdd"] = max(worst["qdd"], rel_err(forward_dynamics(robot, q, qd, tau), qdd_s,
                                                 axes=-1))
    print("\nspacejax closed form vs sympy, max relative difference: "
          + ", ".join(f"{k} {v:.2e}" for k, v in worst.items()))
    for k, v in worst.items():
        assert v <= 1e-11, (k, v)


# -------------------------------------------------------- 5. the appendix typo table

PAPER, RANDOM = slice(0, N_PAPER), slice(N_PAPER, None)


def test_appendix_E_coefficients_with_d_equal_a(terms):
    """Read E1..E6 off the energy-derived D at theta = 0 and 90 deg: with the appendix's
    d_i read as a_i, the printed E1, E2, E4, E5, E6 are right and E3 is not; reading d_i
    as l_i instead breaks E2 (so d_i means a_i)."""
    D0, D90 = terms["D_zero"], terms["D_90"]
    E3 = D0[:, 2, 2] / 2
    E6 = D0[:, 1, 2] - 2 * E3
    E5 = D0[:, 0, 2] - 2 * E3 - E6
    E2 = (D90[:, 1, 1] - 2 * E3) / 2
    E4 = D0[:, 0, 1] - 2 * E2 - 2 * E3 - E5 - 2 * E6
    E1 = D0[:, 0, 0] / 2 - (E2 + E3 + E4 + E5 + E6)
    E_read = np.stack([E1, E2, E3, E4, E5, E6], 1)
    scale = np.max(np.abs(E_read), 1, keepdims=True)
    err_printed = np.abs(terms["E_printed"] - E_read) / scale
    assert err_printed[:, [0, 1, 3, 4, 5]].max() <= 1e-12
    assert err_printed[:, 2].min() > 1e-6  # E3 as printed is wrong for every robot
    assert (np.abs(terms["E_spacejax"] - E_read) / scale).max() <= 1e-12
    # d_i = l_i (the other possible reading) gives a wrong E2 where a1 != l1
    k = N_PAPER + 5
    r_l = dataclasses.replace(robot_at(ROBOTS, k), a1=float(ROBOTS.l1[k]),
                              a2=float(ROBOTS.l2[k]))
    assert abs(float(_printed_E(r_l)[1]) - E2[k]) / scale[k, 0] > 1e-3


def test_appendix_E3_as_printed_is_wrong(terms):
    """E3 printed with m1 (N1 + l1)^2; D(3,3) = 2 E3 of the energy model needs m1 N2^2."""
    D33 = terms["D_energy"][:, 2, 2]
    np.testing.assert_allclose(2 * terms["E3_corrected"], D33, rtol=1e-12)
    np.testing.assert_allclose(terms["E_spacejax"][:, 2], terms["E3_corrected"], rtol=1e-14)
    assert np.min(np.abs(2 * terms["E_printed"][:, 2] - D33) / D33) > 1e-6
    # the whole printed D (its formula is right) inherits the error through E3
    assert rel_err(terms["D_printed"], terms["D_energy"]).min() > 1e-6
    # paper robot: the printed E3 is 14.63 kg m^2 instead of 3.655 kg m^2
    np.testing.assert_allclose(terms["E_printed"][0, 2], 14.628, atol=1e-3)
    np.testing.assert_allclose(terms["E3_corrected"][0], 3.6549, atol=1e-4)


def test_appendix_D_formula_as_printed_is_correct(terms):
    """The printed D(i,j) formulas are right once E3 is corrected."""
    assert rel_err(terms["D_printed_formula_true_E"], terms["D_energy"]).max() <= 1e-12


WRONG_H = ((1, 2), (2, 1), (2, 2))


def _check_printed_H_entry(terms, i, j):
    """Printed H(i,j) disagrees with the Christoffel H of the energy model, spacejax's
    corrected entry agrees, and putting the printed entry alone into the corrected H makes
    H qd differ from the factorisation-free Lagrange Coriolis vector."""
    a, b = i - 1, j - 1
    ref, H_closed = terms["H_energy"], terms["H_closed"]
    scale = np.max(np.abs(ref), axis=(1, 2))
    assert np.max(np.abs(H_closed[:, a, b] - ref[:, a, b]) / scale) <= 1e-12
    bad = np.abs(terms["H_printed"][:, a, b] - ref[:, a, b]) / scale
    H_mixed = H_closed.copy()
    H_mixed[:, a, b] = terms["H_printed"][:, a, b]
    c = terms["c_lagrange"]
    c_scale = np.max(np.abs(c), axis=1)
    good = np.abs(np.einsum("nij,nj->ni", H_closed, QD) - c).max(1) / c_scale
    mixed = np.abs(np.einsum("nij,nj->ni", H_mixed, QD) - c).max(1) / c_scale
    assert good.max() <= 1e-11
    for rows in (PAPER, RANDOM):
        assert np.median(bad[rows]) > 1e-3 and np.mean(bad[rows] > 1e-8) > 0.95
        assert np.median(mixed[rows]) > 1e-3


def test_appendix_H12_as_printed_is_wrong(terms):
    """H(1,2) = -(E4 (w0+w1) s1 + E5 (w0+w1+w2) s12 + E6 w2 s2), not the printed
    -2 E4 (w0+w1) s1 - E5 (w1+w2) s12 - E6 w2 s2."""
    _check_printed_H_entry(terms, 1, 2)


def test_appendix_H21_as_printed_is_wrong(terms):
    """H(2,1) = E4 w0 s1 + E5 w0 s12 - E6 w2 s2, not the printed E5 w0 s12 - E6 w2 s2."""
    _check_printed_H_entry(terms, 2, 1)


def test_appendix_H22_as_printed_is_wrong(terms):
    """H(2,2) = -E6 w2 s2, not the printed E4 w0 s1 - E6 w2 s2."""
    _check_printed_H_entry(terms, 2, 2)


def test_appendix_other_H_entries_as_printed_are_correct(terms):
    scale = np.max(np.abs(terms["H_energy"]), axis=(1, 2))
    for i in range(1, 4):
        for j in range(1, 4):
            if (i, j) in WRONG_H:
                continue
            err = np.abs(terms["H_printed"][:, i - 1, j - 1]
                         - terms["H_energy"][:, i - 1, j - 1]) / scale
            assert err.max() <= 1e-12, (i, j, err.max())


def test_appendix_printed_H_violates_property1(terms):
    """Ddot - 2 H_printed is not skew (Ddot does not involve E3, so this holds for the
    fully printed model too); with spacejax's H it is."""
    Ddot = terms["Ddot_energy"]
    scale = np.max(np.abs(Ddot), axis=(1, 2))
    for H, ok in ((terms["H_printed"], False), (terms["H_closed"], True)):
        S = Ddot - 2 * H
        sym = np.max(np.abs(S + np.swapaxes(S, 1, 2)), axis=(1, 2)) / scale
        if ok:
            assert sym.max() <= 1e-12
        else:
            assert np.median(sym[PAPER]) > 1e-2 and np.median(sym[RANDOM]) > 1e-2


def test_appendix_printed_coriolis_vector_is_wrong(terms):
    """H_printed qd != the Lagrange Coriolis vector Ddot qd - dT/dq (rows 1 and 2; row 3
    is right); the fully printed model (E3 and H typos) gives wrong accelerations."""
    c = terms["c_lagrange"]
    err = (np.abs(np.einsum("nij,nj->ni", terms["H_printed"], QD) - c)
           / np.max(np.abs(c), axis=1, keepdims=True))
    assert err[:, 2].max() <= 1e-12
    qdd_err = rel_err(terms["qdd_printed"], terms["qdd_energy"], axes=-1)
    for rows in (PAPER, RANDOM):
        assert np.median(err[rows, 0]) > 1e-2 and np.median(err[rows, 1]) > 1e-2
        assert np.median(qdd_err[rows]) > 1e-2


# -------------------------------------------- 6. open loop: momentum and energy balance

def _tau_open_loop(t):
    return jnp.array([jnp.sin(t), 0.5 * jnp.cos(2 * t)])


def _open_loop(dynamics, robot, t_end=20.0):
    """Integrate [q, qd, W] with W the work of the torques (W' = tau . qd_r), from rest."""

    @jax.jit
    def rhs(t, y):
        tau = _tau_open_loop(t)
        qdd = dynamics(robot, y[:3], y[3:6], tau)
        return jnp.concatenate([y[3:6], qdd, (tau @ y[4:6])[None]])

    y0 = np.array([0.3, -0.4, 0.8, 0.0, 0.0, 0.0, 0.0])
    sol = solve_ivp(lambda t, y: np.asarray(rhs(t, y)), (0.0, t_end), y0, method="DOP853",
                    rtol=1e-10, atol=1e-12, t_eval=np.linspace(0.0, t_end, 401))
    assert sol.success, sol.message
    return sol.y.T


@pytest.mark.parametrize("which", ["paper", "random"])
def test_open_loop_conserves_momentum_and_energy_balance(which):
    robot = paper_robot() if which == "paper" else robot_at(ROBOTS, N_PAPER + 3)
    Y = _open_loop(forward_dynamics, robot)
    q, qd, W = Y[:, :3], Y[:, 3:6], Y[:, 6]
    L = np.asarray(jax.vmap(lambda a, b: angular_momentum(robot, a, b))(q, qd))
    D = np.asarray(jax.vmap(lambda a: mass_matrix(robot, a))(q))
    L_scale = np.max(np.abs(D[:, 0, :] * qd))  # size of the individual momentum terms
    T = np.asarray(jax.vmap(lambda a, b: energy(robot, a, b))(q, qd))
    dL, dE = np.max(np.abs(L)) / L_scale, np.max(np.abs(T - T[0] - W)) / np.max(T)
    print(f"\n[{which}] max |L| / L_scale = {dL:.2e}, max |T - T0 - W| / max T = {dE:.2e}")
    assert dL <= 1e-8 and dE <= 1e-8
    # the motion is not trivial: the base turned and energy went in and out
    assert np.ptp(q[:, 0]) > 1e-3 and np.max(T) > 1e-2 and np.min(np.diff(T)) < 0
    # zero momentum means theta0_dot is the base_rate of the joint rates
    th0d = np.asarray(jax.vmap(lambda a, b: base_rate(robot, a, b))(q, qd[:, 1:]))
    assert np.max(np.abs(th0d - qd[:, 0])) <= 1e-8 * np.max(np.abs(qd))


def test_open_loop_printed_appendix_breaks_conservation():
    """The same check on the appendix as printed fails: it is not a vacuous check."""
    robot = paper_robot()
    Y = _open_loop(_printed_forward_dynamics, robot)
    q, qd, W = Y[:, :3], Y[:, 3:6], Y[:, 6]
    D_fn, _ = _printed_model(robot)
    D = np.asarray(jax.vmap(D_fn)(q))
    L = np.einsum("nj,nj->n", D[:, 0, :], qd)
    T = 0.5 * np.einsum("ni,nij,nj->n", qd, D, qd)
    assert np.max(np.abs(L)) / np.max(np.abs(D[:, 0, :] * qd)) > 1e-3
    assert np.max(np.abs(T - T[0] - W)) / np.max(T) > 1e-3


# ---------------------------------------------------------- 7. reduced joint model

def test_reduced_model_matches_full_model(terms):
    """Eq. (12): Dbar^-1 (tau - Cbar) equals the joint rows of eq. (7) at zero momentum
    (theta0_dot = base_rate) and, since the elimination (9)-(11) is exact, at any state."""
    L0 = np.abs(terms["L0"]) / (terms["D_closed"][:, 0, 0] * np.abs(terms["qd0"]).max(1))
    assert L0.max() <= 1e-13
    for red, full in ((terms["acc_red_0"], terms["qdd_closed_0"][:, 1:]),
                      (terms["acc_red"], terms["qdd_energy"][:, 1:])):
        err = rel_err(red, full, axes=-1).max()
        print(f"\nreduced vs full joint accelerations: max relative difference {err:.2e}")
        assert err <= 1e-10


def test_reduced_inertia_is_schur_complement(terms):
    """Dbar = D22 - D21 D11^-1 D12 with D from mass_matrix(method="energy")."""
    assert rel_err(terms["Dbar"], terms["schur"]).max() <= 1e-11
    np.testing.assert_allclose(terms["jm_Dbar"], terms["Dbar"], rtol=1e-13)
    assert np.linalg.eigvalsh(terms["Dbar"]).min() > 0  # Dbar is SPD (Section 3)


def test_reduced_hbar_is_christoffel_of_dbar(terms):
    """Hbar of eq. (13) = Christoffel symbols of Dbar w.r.t. q_r (jax.jacfwd of
    joint_inertia) contracted with qd_r."""
    assert rel_err(terms["jm_Hbar"], terms["Hbar_ref"]).max() <= 1e-11
    assert np.median(np.abs(terms["Hbar_ref"]).max((1, 2))) > 1e-2


def test_reduced_property1_skew(terms):
    """Dbar_dot - 2 Hbar is skew symmetric."""
    S = terms["Dbar_dot"] - 2 * terms["jm_Hbar"]
    scale = np.abs(terms["Dbar_dot"]).max((1, 2))
    assert np.max(np.abs(S + np.swapaxes(S, 1, 2)).max((1, 2)) / scale) <= 1e-12
    assert np.median(scale) > 1e-2


def test_phi_zero_at_zero_momentum_nonzero_with_momentum(terms):
    """phi = Cbar - Hbar qd_r (eq. (15)) vanishes at zero angular momentum (Routh reduction
    with zero momentum leaves the Lagrangian system of Dbar) and not otherwise."""
    Hq0 = np.einsum("nij,nj->ni", terms["jm0_Hbar"], terms["qd0"][:, 1:])
    err0 = np.abs(terms["jm0_phi"]).max(1) / np.abs(Hq0).max(1)
    print(f"\nmax |phi| / |Hbar qd_r| at zero momentum: {err0.max():.2e}")
    assert err0.max() <= 1e-11
    assert np.median(np.abs(terms["jm0_Cbar"]).max(1)) > 1e-2  # Cbar itself is not zero
    np.testing.assert_allclose(terms["jm0_Cbar"], Hq0, rtol=1e-9, atol=1e-12)
    # with momentum (theta0_dot off the base rate by 0.5 rad/s) phi is clearly non-zero
    rel1 = np.abs(terms["jm1_phi"]).max(1) / np.abs(terms["jm1_Cbar"]).max(1)
    assert np.median(rel1) > 1e-2


def test_phi_equals_routh_terms_with_momentum():
    """With angular momentum p = D[0, :] qd, phi is exactly Routh's momentum terms:
    phi_i = p sum_j (dA_i/dq_j - dA_j/dq_i) qd_j - p^2 / (2 D11^2) dD11/dq_i with
    A = D12 / D11 (q = q_r). So phi vanishes exactly when p does."""

    def routh(r, q, qd):
        D = lambda qr: mass_matrix(r, jnp.concatenate([q[:1], qr]))
        A = lambda qr: D(qr)[0, 1:] / D(qr)[0, 0]
        dA = jax.jacfwd(A)(q[1:])  # dA[i, j] = dA_i / dq_j
        dD11 = jax.grad(lambda qr: D(qr)[0, 0])(q[1:])
        p = angular_momentum(r, q, qd)
        D11 = D(q[1:])[0, 0]
        return (p * (dA - dA.T) @ qd[1:] - p**2 / (2 * D11**2) * dD11,
                joint_model(r, q, qd).phi)

    n = 64
    qd = QD[:n].copy()
    qd[:, 0] += np.linspace(-2.0, 2.0, n)  # a spread of momenta, p = 0 only by accident
    pred, phi = jax.jit(jax.vmap(routh), compiler_options=_FAST_COMPILE)(
        robot_at_slice(ROBOTS, slice(0, n)), Q[:n], qd)
    err = np.abs(np.asarray(phi) - pred).max(1) / np.abs(phi).max(1)
    print(f"\nmax |phi - Routh momentum terms| / |phi| = {err.max():.2e}")
    assert err.max() <= 1e-9
    assert np.median(np.abs(phi).max(1)) > 1e-2


# ------------------------------------------------------------------------ 8. gradients

def _grad_case(k=N_PAPER + 4):
    robot = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), robot_at(ROBOTS, k))
    return robot, jnp.asarray(Q[k]), jnp.asarray(QD[k]), jnp.asarray(TAU[k])


@pytest.mark.parametrize("wrt", ["q", "qd", "tau", "robot"])
def test_check_grads_forward_dynamics(wrt):
    """check_grads (fwd and rev, order 1) of the closed form, one argument at a time."""
    robot, q, qd, tau = _grad_case()
    args = dict(robot=robot, q=q, qd=qd, tau=tau)

    def f(x):
        a = {**args, wrt: x}
        return forward_dynamics(a["robot"], a["q"], a["qd"], a["tau"])

    check_grads(f, (args[wrt],), order=1, modes=("fwd", "rev"))


def test_check_grads_reduced_model():
    robot, q, qd, tau = _grad_case()
    check_grads(lambda r, x, v: joint_accelerations(r, x, v, tau), (robot, q, qd), order=1,
                modes=("fwd", "rev"))


# --------------------------------------------------- 9. vmap, jit and float32

def test_vmap_over_states_equals_loop():
    robot = paper_robot()
    n = 6
    batched = np.asarray(jax.vmap(lambda q, qd, tau: forward_dynamics(robot, q, qd, tau))(
        Q[:n], QD[:n], TAU[:n]))
    loop = np.stack([forward_dynamics(robot, Q[i], QD[i], TAU[i]) for i in range(n)])
    np.testing.assert_allclose(batched, loop, rtol=1e-13, atol=0)
    assert np.ptp(batched, axis=0).min() > 1e-6


def test_vmap_over_robot_params_equals_loop():
    """RobotParams with batched leaves (perturbed masses) under vmap == a loop of robots."""
    base = paper_robot()
    s = 1.0 + 0.1 * np.arange(5)
    robots = dataclasses.replace(base, m1=3.0 * s, m2=3.0 * s[::-1], J1=1.0 * s)
    q, qd, tau = Q[0], QD[0], TAU[0]
    fd = lambda r: forward_dynamics(r, q, qd, tau)
    loop = np.stack([fd(dataclasses.replace(base, m1=3.0 * s[k], m2=3.0 * s[::-1][k],
                                            J1=1.0 * s[k])) for k in range(len(s))])
    # every leaf batched (the unperturbed ones broadcast) ...
    full = jax.tree_util.tree_map(lambda x: np.broadcast_to(x, s.shape), robots)
    np.testing.assert_allclose(jax.vmap(fd)(full), loop, rtol=1e-13, atol=0)
    # ... and only the perturbed leaves batched, with in_axes built from the pytree
    axes = jax.tree_util.tree_map(lambda x: 0 if np.ndim(x) else None, robots)
    np.testing.assert_allclose(jax.vmap(fd, in_axes=(axes,))(robots), loop, rtol=1e-13,
                               atol=0)
    assert np.ptp(loop[:, 0]) > 1e-6  # the perturbation changes the result


def test_jit_equals_eager(terms):
    """Eager calls agree with the jitted, vmapped batch (and with a plain jit)."""
    k = N_PAPER + 9
    robot, q, qd, tau = robot_at(ROBOTS, k), Q[k], QD[k], TAU[k]
    eager = {
        "D_closed": mass_matrix(robot, q),
        "H_closed": coriolis_matrix(robot, q, qd),
        "qdd_closed": forward_dynamics(robot, q, qd, tau),
        "D_energy": mass_matrix(robot, q, method="energy"),
        "acc_red": joint_accelerations(robot, q, qd, tau),
        "jm_Hbar": joint_model(robot, q, qd).Hbar,
    }
    for name, v in eager.items():
        np.testing.assert_allclose(v, terms[name][k], rtol=1e-12, atol=1e-14, err_msg=name)
    jitted = jax.jit(forward_dynamics)(robot, q, qd, tau)
    np.testing.assert_allclose(jitted, eager["qdd_closed"], rtol=1e-12, atol=1e-14)


def _f32_terms(r, q, qd, tau):
    jm = joint_model(r, q, qd)
    out = {"jm_Dbar": jm.Dbar, "jm_Hbar": jm.Hbar,
           "acc_red": joint_accelerations(r, q, qd, tau)}
    for m in METHODS:
        out.update({f"D_{m}": mass_matrix(r, q, method=m),
                    f"H_{m}": coriolis_matrix(r, q, qd, method=m),
                    f"qdd_{m}": forward_dynamics(r, q, qd, tau, method=m),
                    f"L_{m}": angular_momentum(r, q, qd, method=m),
                    f"T_{m}": energy(r, q, qd, method=m)})
    return out


def test_float32_inputs_give_float32_outputs(terms):
    """float32 robot and states give float32 results within ~1e-4 of float64."""
    k = N_PAPER + 11
    robot32 = jax.tree_util.tree_map(np.float32, robot_at(ROBOTS, k))
    args32 = [jnp.asarray(x[k], jnp.float32) for x in (Q, QD, TAU)]
    out32 = jax.jit(_f32_terms, compiler_options=_FAST_COMPILE)(robot32, *args32)
    for name, v in out32.items():
        assert v.dtype == jnp.float32, (name, v.dtype)
        ref = terms[name][k]
        assert ref.dtype == np.float64
        err = np.max(np.abs(np.asarray(v, np.float64) - ref)) / np.max(np.abs(ref))
        assert err <= 1e-4, (name, err)
    # eager, and a python-float robot (weak types) with float32 states, stay float32
    assert base_rate(robot32, args32[0], args32[1][1:]).dtype == jnp.float32
    assert forward_dynamics(paper_robot(), *args32).dtype == jnp.float32


# ------------------------------- the paper's equations downstream of the model (17)-(29)

def _controller_case(k=N_PAPER + 20):
    rng = np.random.default_rng(11)
    robot, q, qd = robot_at(ROBOTS, k), jnp.asarray(Q[k]), jnp.asarray(QD[k])
    lam = np.diag(rng.uniform(0.3, 1.0, 2))  # true gain fault Lambda
    lam_hat = np.diag(rng.uniform(0.5, 1.5, 2))  # its estimate
    v = rng.normal(size=2)
    q_rd, qd_rd, qdd_rd = rng.normal(size=2), rng.normal(size=2), rng.normal(size=2)
    return robot, q, qd, lam, lam_hat, v, q_rd, qd_rd, qdd_rd


def test_eq17_needs_lambda_tau_not_P_tau():
    """S = e_dot + eps e (16) differentiated along the plant, which receives Lambda tau:
    S_dot = Dbar^-1 Lambda tau - Dbar^-1 phi - (Dbar^-1 Hbar qd_r + qdd_rd - eps e_dot)
    holds with Lambda (eq. (15)); with the printed P (P11 = alpha I of eq. (28)) it does
    not. Substituting the controller (18) then gives eq. (21) with Lambda_tilde tau."""
    robot, q, qd, lam, lam_hat, v, q_rd, qd_rd, qdd_rd = _controller_case()
    eps, alpha, k1 = 3.0, 4.5, np.array([0.15, 0.8])  # Section 5
    m = joint_model(robot, q, qd)
    Dbar, Hbar, phi = (np.asarray(x) for x in (m.Dbar, m.Hbar, m.phi))
    Dinv = np.linalg.inv(Dbar)
    e, e_dot = np.asarray(q[1:]) - q_rd, np.asarray(qd[1:]) - qd_rd
    S = e_dot + eps * e
    ff = Dinv @ Hbar @ np.asarray(qd[1:]) + qdd_rd - eps * e_dot
    tau = np.linalg.solve(lam_hat, Dbar @ (-k1 * np.sqrt(np.abs(S)) * np.sign(S) + v + ff))
    qdd = np.asarray(forward_dynamics(robot, q, qd, lam @ tau))  # the plant, eq. (7)
    S_dot = qdd[1:] - qdd_rd + eps * e_dot
    for gain, ok in ((lam, True), (alpha * np.eye(2), False)):  # Lambda vs P11
        eq17 = Dinv @ gain @ tau - Dinv @ phi - ff
        err = np.max(np.abs(eq17 - S_dot)) / np.max(np.abs(S_dot))
        assert (err <= 1e-10) if ok else (err > 1e-2), (ok, err)
    sigma = v - Dinv @ phi
    eq21 = Dinv @ (lam - lam_hat) @ tau - k1 * np.sqrt(np.abs(S)) * np.sign(S) + sigma
    np.testing.assert_allclose(eq21, S_dot, rtol=1e-10, atol=1e-12)


def test_eq29_lyapunov_derivative_needs_hat_lambda_dot():
    """V = z^T P z + 1/2 tr(Lt^T Gamma^-1 Lt) (28) with Lt = Lambda - Lambda_hat and
    Lambda constant, so Lt_dot = -Lambda_hat_dot: along z_dot = A z + B (27),
    V_dot = -z^T Q z + 2 B^T P z - tr(Lt^T Gamma^-1 Lambda_hat_dot). The printed
    '- tr(Lt^T Gamma^-1 Lt_dot)' has the wrong sign; with the corrected term the adaptive
    law (20) cancels 2 B^T P z and, with k2i = alpha/beta + rho_i (32), V_dot is
    -z1^T Q11 z1 (34)."""
    rng = np.random.default_rng(5)
    alpha, beta, gamma = 4.5, 0.7, 0.1
    k1, rho = np.array([0.15, 0.8]), np.array([0.05, 0.1])
    k2 = alpha / beta + rho  # eq. (32)
    z = rng.normal(size=4)
    z1 = z[:2]
    Dinv = np.linalg.inv(np.array([[5.0, 1.2], [1.2, 2.0]]))
    Lt = np.diag(rng.uniform(-0.5, 0.5, 2))
    tau = rng.normal(size=2)
    P = np.diag([alpha, alpha, beta, beta])
    R = np.diag(1 / np.abs(z1))
    A = np.zeros((4, 4))
    for i in range(2):
        A[i, i] = -k1[i] / (2 * abs(z1[i]))
        A[i, i + 2] = 1 / (2 * abs(z1[i]))
        A[i + 2, i] = -(k2[i] - rho[i]) / (2 * abs(z1[i]))
    B = 0.5 * np.concatenate([R @ Dinv @ Lt @ tau, np.zeros(2)])
    lam_hat_dot = np.diag(np.diag(alpha * gamma * Dinv.T @ np.outer(np.sign(z1), tau)))  # (20)
    z_dot, Lt_dot = A @ z + B, -lam_hat_dot

    def V(z, Lt):
        return z @ P @ z + 0.5 * jnp.trace(Lt.T @ Lt) / gamma

    V_dot = float(jax.jvp(V, (z, Lt), (z_dot, Lt_dot))[1])
    Q = -(A.T @ P + P @ A)
    corrected = -z @ Q @ z + 2 * B @ P @ z - np.trace(Lt.T @ lam_hat_dot) / gamma
    printed = -z @ Q @ z + 2 * B @ P @ z - np.trace(Lt.T @ Lt_dot) / gamma
    np.testing.assert_allclose(corrected, V_dot, rtol=1e-12)
    assert abs(printed - V_dot) > 1e-3 * abs(V_dot)
    Q11 = np.diag(k1 * alpha / np.abs(z1))
    np.testing.assert_allclose(V_dot, -z1 @ Q11 @ z1, rtol=1e-12)  # eq. (34)
    assert abs(2 * B @ P @ z) > 1e-3  # the cancelled term is not zero by itself
