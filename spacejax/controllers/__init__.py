"""Controllers with one interface: ``init(dtype) -> state`` and
``step(state, obs, ref, model, dt) -> (tau, state, info)``.

* :func:`smftc` is the adaptive sliding-mode fault-tolerant controller of eqs. (16)-(20)
  (module ``sliding_mode``; its defaults are :data:`DEFAULT_V0`, :data:`DEFAULT_LAM_HAT0`
  and :data:`DEFAULT_LAM_BOUNDS`).
* :func:`ctc` is the computed-torque baseline of eq. (37), using the nominal model
  (module ``computed_torque``).
* :class:`Observation`, :class:`RefSample` and :class:`ControlInfo` are the shared types
  (module ``base``).

Controllers are pytrees (gains are leaves), so ``vmap`` over gains, ``grad`` w.r.t. gains
and batches of controllers need no special code.
"""

from .._numerics import HardSignGradientWarning, safe_sqrt_abs, smooth_sign, ste_sign
from .base import ControlInfo, Observation, RefSample
from .computed_torque import CTC, ctc
from .sliding_mode import (DEFAULT_LAM_BOUNDS, DEFAULT_LAM_HAT0, DEFAULT_V0, SIGNS, SMFTC,
                           SMFTCGains, SMFTCState, paper_gains, smftc, with_initial_state)

__all__ = ["SMFTC", "SMFTCGains", "SMFTCState", "smftc", "paper_gains", "with_initial_state",
           "DEFAULT_V0", "DEFAULT_LAM_HAT0", "DEFAULT_LAM_BOUNDS", "SIGNS", "CTC", "ctc",
           "Observation", "RefSample", "ControlInfo", "smooth_sign", "ste_sign",
           "safe_sqrt_abs", "HardSignGradientWarning"]
