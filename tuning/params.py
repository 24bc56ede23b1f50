"""Unconstrained parametrisation of the SMFTC gains with the Lyapunov constraint built in.

The stability proof of Lei & Chen (Section 4) needs, per joint i, eq. (31)-(32)::

    k1i > 0,     k2i = alpha / beta + rho_i,     0 < rho_i <= 2 delta_i   (eq. (26))

where beta > 0 is the weight of sigma in the Lyapunov function (28) and delta_i bounds the
disturbance xi_i of eq. (22) (:mod:`tuning.delta` estimates it). The tuner therefore never
touches k21, k22 directly: it moves an unconstrained vector ``theta`` (8,) ::

    theta = [u_k11, u_k12, u_alpha, u_beta, u_Gamma, u_eps, v_rho1, v_rho2]

    k11, k12, alpha, beta, Gamma, eps = exp(clip(u, -LOG_BOUND, LOG_BOUND))   (positive)
    rho_i = 2 delta_i * sigmoid(clip(v_i, -LOGIT_BOUND, LOGIT_BOUND))           in (0, 2 delta_i]
    k2i   = alpha / beta + rho_i                                              (eq. (32))

so every ``theta`` in R^8 maps to gains that satisfy the constraint exactly (up to rounding
of one addition). Log-parametrised positives make an optimizer step a *relative* change,
which suits gains that differ by orders of magnitude; the clips keep the values finite and
strictly inside their ranges for any input (their gradient is zero beyond the clip).

Note that alpha appears twice: in k2i (through alpha / beta) and as a factor of the
adaptation rate alpha * Gamma of eq. (20).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from spacejax.controllers import SMFTCGains, paper_gains

#: names of the entries of the unconstrained vector theta
THETA_NAMES = ("k11", "k12", "alpha", "beta", "Gamma", "eps", "rho1", "rho2")
POSITIVE_NAMES = THETA_NAMES[:6]
N_THETA = len(THETA_NAMES)
#: log-space clip of the positive parameters: values stay in [exp(-25), exp(25)]
LOG_BOUND = 25.0
#: logit clip of rho_i / (2 delta_i): stays in [sigmoid(-30), sigmoid(30)] (inside (0, 1])
LOGIT_BOUND = 30.0
#: default floor of delta_i (see tuning.delta); the paper never gives delta
DELTA_FLOOR = 0.05


class Constrained(NamedTuple):
    """All gains of one theta: the SMFTCGains fields plus beta, rho (2,) and delta (2,)."""

    k11: jax.Array
    k12: jax.Array
    k21: jax.Array
    k22: jax.Array
    alpha: jax.Array
    Gamma: jax.Array
    eps: jax.Array
    beta: jax.Array
    rho: jax.Array
    delta: jax.Array

    def gains(self) -> SMFTCGains:
        return _gains(self)

    def to_dict(self) -> dict:
        """Plain floats (rho and delta as 2-lists), for JSON and reports."""
        out = {}
        for k, v in self._asdict().items():
            a = np.asarray(v, dtype=float)
            out[k] = float(a) if a.ndim == 0 else [float(x) for x in a]
        return out


def _gains(c: Constrained) -> SMFTCGains:
    # Built without __init__ so that tracers pass (validation only inspects concrete values,
    # but this also avoids re-validating inside every traced call).
    return jax.tree_util.tree_unflatten(
        jax.tree_util.tree_structure(paper_gains()),
        [c.k11, c.k12, c.k21, c.k22, c.alpha, c.Gamma, c.eps])


def check_delta(delta) -> np.ndarray:
    """delta as a (2,) float array; ValueError unless finite and > 0."""
    d = np.broadcast_to(np.asarray(delta, dtype=float), (2,)).copy()
    if not (np.all(np.isfinite(d)) and np.all(d > 0)):
        raise ValueError(f"delta = {tuple(float(x) for x in d)!r} is invalid: must be two "
                         f"finite numbers > 0")
    return d


def constrain(theta, delta) -> Constrained:
    """Map an unconstrained theta (8,) to the gains (jit/grad friendly)."""
    theta = jnp.asarray(theta)
    delta = jnp.asarray(delta, theta.dtype)
    pos = jnp.exp(jnp.clip(theta[:6], -LOG_BOUND, LOG_BOUND))
    k11, k12, alpha, beta, Gamma, eps = (pos[i] for i in range(6))
    rho = 2.0 * delta * jax.nn.sigmoid(jnp.clip(theta[6:8], -LOGIT_BOUND, LOGIT_BOUND))
    k2 = alpha / beta + rho  # eq. (32)
    return Constrained(k11=k11, k12=k12, k21=k2[0], k22=k2[1], alpha=alpha, Gamma=Gamma,
                       eps=eps, beta=beta, rho=rho, delta=delta)


def to_gains(theta, delta) -> SMFTCGains:
    """SMFTCGains of theta (leaves are JAX scalars; usable inside jit and grad)."""
    return constrain(theta, delta).gains()


def unconstrain(k11, k12, alpha, beta, Gamma, eps, rho, delta) -> np.ndarray:
    """Inverse of :func:`constrain` (numpy); ValueError if a value is out of range."""
    delta = check_delta(delta)
    rho = np.broadcast_to(np.asarray(rho, dtype=float), (2,))
    pos = np.array([k11, k12, alpha, beta, Gamma, eps], dtype=float)
    if not (np.all(np.isfinite(pos)) and np.all(pos > 0)):
        raise ValueError(f"k11, k12, alpha, beta, Gamma, eps = {tuple(pos)} are invalid: "
                         f"must be finite and > 0")
    frac = rho / (2.0 * delta)
    if not (np.all(frac > 0) and np.all(frac <= 1)):
        raise ValueError(f"rho = {tuple(float(r) for r in rho)} is invalid: must lie in "
                         f"(0, 2 delta] = (0, {tuple(float(x) for x in 2 * delta)}]")
    frac = np.clip(frac, 1e-12, 1.0 - 1e-12)
    u = np.log(pos)
    v = np.log(frac) - np.log1p(-frac)
    return np.clip(np.concatenate([u, v]), [-LOG_BOUND] * 6 + [-LOGIT_BOUND] * 2,
                   [LOG_BOUND] * 6 + [LOGIT_BOUND] * 2)


class Init(NamedTuple):
    """Result of :func:`from_gains`: theta, the gains it represents and how well k2 matches."""

    theta: np.ndarray
    constrained: Constrained
    k2_target: np.ndarray
    exact: bool
    note: str


def from_gains(gains: SMFTCGains | None = None, delta=(DELTA_FLOOR, DELTA_FLOOR), *,
               beta: float | None = None) -> Init:
    """theta representing ``gains`` (default: the paper's) as closely as eq. (32) allows.

    k11, k12, alpha, Gamma, eps are kept. beta and rho are chosen so that
    alpha / beta + rho_i = k2i with 0 < rho_i <= 2 delta_i: the ratio c = alpha / beta must
    lie in [max(0, k21 - 2 delta_1, k22 - 2 delta_2), min(k21, k22)). When that interval is
    non-empty, c is its midpoint (both rho_i strictly inside their ranges); ``beta`` given
    overrides this if it is feasible. Otherwise no (beta, rho) reproduces both k2i: c is
    half the smaller k2i and each rho_i is the nearest feasible value, and ``exact`` is
    False (``note`` says which k2i changed).
    """
    g = paper_gains() if gains is None else gains
    delta = check_delta(delta)
    k2 = np.array([float(g.k21), float(g.k22)])
    alpha = float(g.alpha)
    lo = max(0.0, float(np.max(k2 - 2.0 * delta)))
    hi = float(np.min(k2))
    exact = lo < hi
    if beta is not None:
        c = alpha / float(beta)
        if not (lo <= c < hi):
            raise ValueError(f"beta = {beta!r} is infeasible: alpha / beta = {c:.6g} must lie "
                             f"in [{lo:.6g}, {hi:.6g}) for k21, k22 = {tuple(k2)} and delta = "
                             f"{tuple(delta)}")
    elif exact:
        c = 0.5 * (lo + hi)
    else:
        c = 0.5 * hi
    rho = np.clip(k2 - c, 1e-12 * 2 * delta, 2.0 * delta)
    theta = unconstrain(float(g.k11), float(g.k12), alpha, alpha / c, float(g.Gamma),
                        float(g.eps), rho, delta)
    con = constrain(jnp.asarray(theta), jnp.asarray(delta))
    k2_got = np.array([float(con.k21), float(con.k22)])
    if exact:
        note = (f"exact: alpha/beta = {c:.6g} (beta = {alpha / c:.6g}), rho = "
                f"({rho[0]:.6g}, {rho[1]:.6g}) reproduce k21, k22 = ({k2[0]:.6g}, {k2[1]:.6g})")
    else:
        note = (f"infeasible: k21, k22 = ({k2[0]:.6g}, {k2[1]:.6g}) need rho_i = k2i - "
                f"alpha/beta <= 2 delta_i = ({2 * delta[0]:.6g}, {2 * delta[1]:.6g}) for one "
                f"alpha/beta; using alpha/beta = {c:.6g}, so k21, k22 = ({k2_got[0]:.6g}, "
                f"{k2_got[1]:.6g})")
    return Init(theta=theta, constrained=con, k2_target=k2, exact=bool(exact), note=note)


def constraint_residual(c: Constrained) -> np.ndarray:
    """|k2i - (alpha / beta + rho_i)| (2,) (zero up to rounding by construction)."""
    k2 = np.array([float(c.k21), float(c.k22)])
    return np.abs(k2 - (float(c.alpha) / float(c.beta) + np.asarray(c.rho, float)))


def describe(c: Constrained) -> str:
    """One line with alpha, beta, rho and the derived k2 side by side."""
    rho = np.asarray(c.rho, float)
    d = np.asarray(c.delta, float)
    return (f"alpha {float(c.alpha):.4g}, beta {float(c.beta):.4g}, alpha/beta "
            f"{float(c.alpha) / float(c.beta):.4g}, rho ({rho[0]:.4g}, {rho[1]:.4g}) <= 2 delta "
            f"({2 * d[0]:.4g}, {2 * d[1]:.4g}) -> k21 {float(c.k21):.4g}, k22 {float(c.k22):.4g}")


def finite_theta(theta) -> bool:
    a = np.asarray(theta, dtype=float)
    return a.shape == (N_THETA,) and bool(np.all(np.isfinite(a)))


__all__ = ["THETA_NAMES", "N_THETA", "LOG_BOUND", "LOGIT_BOUND", "DELTA_FLOOR", "Constrained",
           "constrain", "to_gains", "unconstrain", "from_gains", "Init", "check_delta",
           "constraint_residual", "describe", "finite_theta"]

