"""The adaptive sliding-mode fault-tolerant controller (SMFTC) of eqs. (16)-(20).

Its default initial state and projection are the public constants :data:`DEFAULT_V0`,
:data:`DEFAULT_LAM_HAT0` and :data:`DEFAULT_LAM_BOUNDS` (Section 5 of the paper), the one
place that states them.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .._numerics import safe_sqrt_abs, smooth_sign
from .._pytree import (check_field, float_leaf, is_concrete, positive_finite, pytree_dataclass,
                       repr_with_units)
from ..dynamics import inertia_coefficients, joint_trig
from ..joint import dbar_hbar_entries, inv_sym2
from .base import ControlInfo, Observation, RefSample

SIGNS = ("hard", "tanh", "sat", "ste")
#: initial v of eq. (19) (Section 5)
DEFAULT_V0 = (0.1, 0.1)
#: initial fault estimate lam_hat (Section 5, case 5.1; case 5.2 uses (0.5, 0.8))
DEFAULT_LAM_HAT0 = (1.5, 1.5)
#: (lo, hi) projection of lam_hat after each update
DEFAULT_LAM_BOUNDS = (0.1, 2.0)


@pytree_dataclass
class SMFTCGains:
    """Gains of eqs. (16)-(20); all positive and finite.

    Attributes:
      k11, k12: super-twisting proportional gains of eq. (18) [s^-1/2 ... per joint].
      k21, k22: integral (v) gains of eq. (19).
      alpha: Lyapunov weight; it also scales the adaptation rate of eq. (20).
      Gamma: adaptation gain of eq. (20).
      eps: sliding-surface slope of eq. (16) [1/s].
    """

    k11: object
    k12: object
    k21: object
    k22: object
    alpha: object
    Gamma: object
    eps: object

    def __post_init__(self):
        for name in ("k11", "k12", "k21", "k22", "alpha", "Gamma", "eps"):
            positive_finite("SMFTCGains", name, getattr(self, name))

    def __repr__(self):
        return repr_with_units(self, {"eps": "1/s"})


def paper_gains() -> SMFTCGains:
    """Section 5: k11 = 0.15, k12 = 0.8, k21 = 0.1, k22 = 0.2, alpha = 4.5, Gamma = 0.1, eps = 3."""
    return SMFTCGains(k11=0.15, k12=0.8, k21=0.1, k22=0.2, alpha=4.5, Gamma=0.1, eps=3.0)


class SMFTCState(NamedTuple):
    v: jax.Array  # (2,) super-twisting integral term, eq. (19)
    lam_hat: jax.Array  # (2,) diagonal of Lambda_hat, eq. (20)


@pytree_dataclass(static=("sign",))
class SMFTC:
    """Adaptive sliding-mode fault-tolerant controller, eqs. (16)-(20). Build with :func:`smftc`."""

    gains: SMFTCGains
    v0: object
    lam_hat0: object
    lam_bounds: object  # (lo, hi) or None for the literal law
    sign_width: object
    sign: str = "hard"

    def __repr__(self):
        return (f"SMFTC(gains={self.gains!r}, v0={self.v0}, lam_hat0={self.lam_hat0}, "
                f"lam_bounds={self.lam_bounds}, sign={self.sign!r}, sign_width={self.sign_width})")

    def init(self, dtype=None) -> SMFTCState:
        return SMFTCState(v=jnp.asarray(self.v0, dtype), lam_hat=jnp.asarray(self.lam_hat0, dtype))

    def step(self, state: SMFTCState, obs: Observation, ref: RefSample, model, dt):
        """One sample of eqs. (16)-(20): (tau, new state, info)."""
        # Joint by joint on scalars: under vmap each intermediate is one contiguous batch
        # vector (the (2,) outputs are stacked at the end and sliced apart by the rollout).
        g = self.gains
        k1, k2 = (g.k11, g.k12), (g.k21, g.k22)
        q, qd = obs.q, obs.qd
        qd_r = (qd[1], qd[2])
        e = tuple(q[1 + i] - ref.q[i] for i in range(2))
        ed = tuple(qd_r[i] - ref.qd[i] for i in range(2))
        S = tuple(ed[i] + g.eps * e[i] for i in range(2))  # eq. (16)
        sg = tuple(smooth_sign(S[i], self.sign, self.sign_width) for i in range(2))
        E = inertia_coefficients(model)
        (b11, b12, b22), H = dbar_hbar_entries(E, joint_trig(q), qd_r)
        v, lam_hat = (state.v[0], state.v[1]), (state.lam_hat[0], state.lam_hat[1])
        # eq. (18) with Dbar (Dbar^-1 Hbar qd_r) = Hbar qd_r, so no inverse is needed here.
        w = tuple(-k1[i] * safe_sqrt_abs(S[i]) * sg[i] + v[i] + ref.qdd[i] - g.eps * ed[i]
                  for i in range(2))
        dbar_w = (b11 * w[0] + b12 * w[1], b12 * w[0] + b22 * w[1])
        tau = tuple((dbar_w[i] + (H[i][0] * qd_r[0] + H[i][1] * qd_r[1])) / lam_hat[i]
                    for i in range(2))
        v_new = tuple(v[i] - 0.5 * dt * k2[i] * sg[i] for i in range(2))  # eq. (19), Euler
        i11, i12, i22 = inv_sym2(b11, b12, b22)
        r = (i11 * sg[0] + i12 * sg[1], i12 * sg[0] + i22 * sg[1])
        # eq. (20), diagonal of alpha Gamma Dbar^-T sgn(S) tau^T (Lambda_hat is diagonal)
        lam_new = tuple(lam_hat[i] + dt * g.alpha * g.Gamma * r[i] * tau[i] for i in range(2))
        if self.lam_bounds is not None:
            lam_new = tuple(jnp.clip(x, self.lam_bounds[0], self.lam_bounds[1]) for x in lam_new)
        st = jnp.stack
        return st(tau), SMFTCState(v=st(v_new), lam_hat=st(lam_new)), ControlInfo(
            S=st(S), lam_hat=state.lam_hat)


def smftc(gains: SMFTCGains | None = None, *, v0=DEFAULT_V0, lam_hat0=DEFAULT_LAM_HAT0,
          sign="hard", sign_width=0.05, lam_bounds=DEFAULT_LAM_BOUNDS) -> SMFTC:
    """The SMFTC of eqs. (16)-(20).

    Args:
      gains: :class:`SMFTCGains` (default :func:`paper_gains`).
      v0: (2,) initial v of eq. (19). Section 5 uses (0.1, 0.1).
      lam_hat0: (2,) initial fault estimate; Section 5 uses (1.5, 1.5) in case 5.1 and
        (0.5, 0.8) in case 5.2.
      sign: ``"hard"`` (true sgn), ``"tanh"`` (tanh(S/w)), ``"sat"`` (clip(S/w, -1, 1)) or
        ``"ste"`` (true sgn forward, tanh derivative backward): all but "hard" give useful
        gradients for tuning.
      sign_width: boundary-layer width w of the smooth signs [rad/s]; ignored for "hard".
      lam_bounds: (lo, hi) projection of lam_hat after each update (default (0.1, 2.0)),
        or None for the literal eq. (20), which lets lam_hat cross zero (see docs).
    """
    gains = paper_gains() if gains is None else gains
    if not isinstance(gains, SMFTCGains):
        raise ValueError(f"gains = {gains!r} is invalid: must be an SMFTCGains")
    if sign not in SIGNS:
        raise ValueError(f"sign = {sign!r} is invalid: must be one of {SIGNS}")
    check_field("smftc", "v0", v0, "finite", np.isfinite)
    check_field("smftc", "lam_hat0", lam_hat0, "finite and non-zero",
                lambda a: np.isfinite(a) & (a != 0))
    if np.shape(v0) != (2,) or np.shape(lam_hat0) != (2,):
        raise ValueError(f"v0 and lam_hat0 must have shape (2,), got {np.shape(v0)} and "
                         f"{np.shape(lam_hat0)}")
    if sign != "hard":
        positive_finite("smftc", "sign_width", sign_width)
    if lam_bounds is not None:
        if np.shape(lam_bounds) != (2,):
            raise ValueError(f"lam_bounds = {lam_bounds!r} is invalid: must be (lo, hi) or None")
        lo, hi = lam_bounds
        check_field("smftc", "lam_bounds", lo, "lo > 0 and finite", lambda a: np.isfinite(a) & (a > 0))
        if all(not hasattr(x, "aval") for x in (lo, hi)) and not (np.isfinite(hi) and hi > lo):
            raise ValueError(f"lam_bounds = {tuple(lam_bounds)!r} is invalid: must have lo < hi, both finite")
        if all(is_concrete(x) for x in (lo, hi, lam_hat0)):
            lh = np.asarray(lam_hat0, float)
            if np.any((lh < float(lo)) | (lh > float(hi))):
                raise ValueError(f"smftc.lam_hat0 = {tuple(lh.tolist())!r} is invalid: must be "
                                 f"inside lam_bounds [{float(lo):g}, {float(hi):g}] (the "
                                 f"projection of eq. (20) keeps lam_hat there)")
        lam_bounds = float_leaf(lam_bounds)
    return SMFTC(gains=gains, v0=float_leaf(v0), lam_hat0=float_leaf(lam_hat0),
                 lam_bounds=lam_bounds, sign_width=float_leaf(sign_width), sign=sign)


def with_initial_state(controller, lam_hat0=None, v0=None):
    """``controller`` with its initial fault estimate and/or v replaced (an SMFTC), or
    unchanged (None values, or a controller without that state, such as CTC). Works on
    traced values, e.g. per scenario inside ``vmap``; no validation."""
    if not isinstance(controller, SMFTC):
        return controller
    kw = {k: v for k, v in (("lam_hat0", lam_hat0), ("v0", v0)) if v is not None}
    return dataclasses.replace(controller, **kw) if kw else controller
