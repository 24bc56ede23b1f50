"""Small numerical kernels for the hot loop.

``sincos`` is a polynomial sine/cosine made of multiply-adds: on CPU XLA's float64 sin/cos
cost ~15 ns each and dominated the rollout. Range reduction to [-pi/4, pi/4] uses a
three-part Cody-Waite split of pi/2; Taylor polynomials of degree 15/16 (float64) or 9/10
(float32) are accurate to rounding there (tests compare with jnp.sin/cos).

``materialize`` forces a value into its own buffer: XLA on CPU otherwise fuses the
producer into every consumer and recomputes it in each (an identity ``lax.cond`` on an
unbatched run-time predicate is a kernel boundary; ``optimization_barrier`` is not on CPU).

``smooth_sign``, ``ste_sign`` and ``safe_sqrt_abs`` are the sign and square-root functions
of the sliding-mode law with the derivatives that gradient-based tuning needs; they are
public through :mod:`spacejax.controllers`.
"""

from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np

_PIO2_1 = 1.5707963267341256e+00  # first 33 bits of pi/2
_PIO2_2 = 6.0771005065061922e-11  # next 33 bits
_PIO2_3 = 2.0222662487959506e-21  # remainder
# float32: pi/2 split so that n * part is exact in 24-bit arithmetic for |n| < 2^15
_PIO2_F = (1.5703125, 4.837512969970703125e-4, 7.54978995489188216e-8)


def _fact(n):
    out = 1.0
    for i in range(2, n + 1):
        out *= i
    return out


_SIN = [(-1.0) ** k / _fact(2 * k + 1) for k in range(8)]  # r - r^3/3! + ... + r^15/15!
_COS = [(-1.0) ** k / _fact(2 * k) for k in range(9)]  # 1 - r^2/2! + ... + r^16/16!
# float32: truncation error (pi/4)^11/11! = 2e-9 and (pi/4)^12/12! = 1e-10, far below its
# rounding (6e-8), so the degree-9/10 prefix of the same series suffices
_SIN_F, _COS_F = _SIN[:5], _COS[:6]


def _horner(coeffs, x):
    acc = coeffs[-1]
    for c in coeffs[-2::-1]:
        acc = acc * x + c
    return acc


def sincos(x):
    """(sin x, cos x) from multiply-adds.

    float64: within a few ulp of jnp.sin/cos for |x| < 1e5; float32: within ~1e-7 absolute
    for |x| < 1e3 (angles here are tens of radians at most).
    """
    x = jnp.asarray(x)
    n = jnp.round(x * (2.0 / np.pi))
    f64 = x.dtype == jnp.float64
    p1, p2, p3 = (_PIO2_1, _PIO2_2, _PIO2_3) if f64 else _PIO2_F
    r = ((x - n * p1) - n * p2) - n * p3
    r2 = r * r
    s = r * _horner(_SIN if f64 else _SIN_F, r2)
    c = _horner(_COS if f64 else _COS_F, r2)
    quad = n.astype(jnp.int32) & 3
    sin = jnp.where(quad == 0, s, jnp.where(quad == 1, c, jnp.where(quad == 2, -s, -c)))
    cos = jnp.where(quad == 0, c, jnp.where(quad == 1, -s, jnp.where(quad == 2, -c, s)))
    return sin, cos


def materialize(tree, pred):
    """Identity on ``tree``; ``pred`` must be an unbatched run-time boolean that is True."""
    # The false branch differs so that XLA cannot fold the conditional away.
    return jax.lax.cond(pred, lambda t: t, lambda t: jax.tree_util.tree_map(jnp.zeros_like, t), tree)


@jax.custom_jvp
def ste_sign(S, width):
    """sgn(S) forward; the derivative of tanh(S / width) backward (straight-through)."""
    return jnp.sign(S)


@ste_sign.defjvp
def _ste_sign_jvp(primals, tangents):
    S, width = primals
    dS, dw = tangents
    u = S / width
    sech2 = 1.0 - jnp.tanh(u) ** 2
    return jnp.sign(S), sech2 * (dS - u * dw) / width


class HardSignGradientWarning(UserWarning):
    """A derivative was taken through the true sign (``sign="hard"``)."""


HARD_SIGN_MESSAGE = (
    "differentiating an SMFTC with sign='hard': the sign's derivative is zero almost "
    "everywhere, so the gradient misses how the switching moves with the gains and "
    "disagrees with finite differences of the true-sign metrics. Differentiate "
    "smftc(sign='tanh', sign_width=w) (pathwise derivative of a smoothed law), or "
    "sign='ste' (true sign forward, tanh derivative); see docs/tuning.md")


@jax.custom_jvp
def hard_sign(S):
    """sgn(S); differentiating it warns once (:class:`HardSignGradientWarning`)."""
    return jnp.sign(S)


@hard_sign.defjvp
def _hard_sign_jvp(primals, tangents):
    (S,), (dS,) = primals, tangents
    # runs while JAX traces a derivative (jvp, grad, jacfwd, jacrev), not at every step
    warnings.warn(HARD_SIGN_MESSAGE, HardSignGradientWarning, stacklevel=2)
    return jnp.sign(S), jnp.zeros_like(dS)


def smooth_sign(S, kind: str, width):
    """sgn(S) (``"hard"``), a boundary-layer surrogate of half-width ``width`` (``"tanh"``,
    ``"sat"``), or ``"ste"``: the true sign with the tanh derivative for gradients."""
    if kind == "hard":
        return hard_sign(S)
    if kind == "ste":
        return ste_sign(S, jnp.asarray(width, S.dtype))
    if kind == "tanh":
        return jnp.tanh(S / width)
    return jnp.clip(S / width, -1.0, 1.0)  # "sat"


def safe_sqrt_abs(S):
    """sqrt(|S|) whose derivative at S = 0 is 0 rather than inf (double-where trick)."""
    a = jnp.abs(S)
    pos = a > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, a, 1.0)), 0.0)
