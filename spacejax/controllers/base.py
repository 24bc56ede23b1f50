"""Types shared by the controllers: what a controller measures (:class:`Observation`),
the reference it tracks (:class:`RefSample`) and what it logs (:class:`ControlInfo`).

A controller is any pytree with ``init(dtype) -> state`` and
``step(state, obs, ref, model, dt) -> (tau, state, info)``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax


class Observation(NamedTuple):
    """What a controller measures at a sample: time [s], q (3,) [rad], qd (3,) [rad/s]."""

    t: jax.Array
    q: jax.Array
    qd: jax.Array


class RefSample(NamedTuple):
    """Desired joint angle, rate and acceleration, each (2,)."""

    q: jax.Array
    qd: jax.Array
    qdd: jax.Array


class ControlInfo(NamedTuple):
    """Per-sample outputs for logs: sliding variable S (2,) and fault estimate lam_hat (2,)."""

    S: jax.Array
    lam_hat: jax.Array
