"""Gain tuning of the SMFTC through the simulator, on the constrained goal.

* :mod:`tuning.params`: unconstrained theta with eq. (32), k2i = alpha/beta + rho_i, built in.
* :mod:`tuning.delta`: delta_i (bound of xi of eq. (22)) estimated along rollouts.
* :mod:`tuning.engine`: population rollouts (P candidates x N scenarios in one call, each
  scenario with its own controller initial state), true-sign values and tanh Jacobians.
* :mod:`tuning.problem`: the judged goal as a constrained problem (goals, statistics,
  feasibility-first order).
* :mod:`tuning.search`: CMA-ES, random search, augmented-Lagrangian gradient descent and
  the hybrid, on one rollout budget.
* :mod:`tuning.config`, :mod:`tuning.tuner`, :mod:`tuning.report`, :mod:`tuning.cli`: the
  run's settings, the run with checkpoints, validation and outputs, ``python -m
  tuning.optimize``.
* :mod:`tuning.gainsfile`: gains files; ``load_gains("default")`` is the shipped result.
* :mod:`tuning.compare`: equal-budget comparison of the methods over seeds.
* :mod:`tuning.gradcheck`: finite differences of the true-sign metrics against tanh and
  straight-through gradients (``python -m tuning.gradcheck``).
* :mod:`tuning.loss`, :mod:`tuning.worst_case`: the weighted-sum loss with a smoothed or
  straight-through sign (used by the gradient benchmarks) and the worst-case fault search.

Names are imported lazily, so ``python -m tuning.optimize`` does not import itself twice.
See docs/tuning.md.
"""

import importlib

# under ``python -m tuning.X``: Ctrl-C is a flag from here on, before JAX is imported
# (spacejax/_interrupt.py)
import spacejax._interrupt  # noqa: F401

_EXPORTS = {
    "TuneConfig": "config", "quick_config": "config",
    "Tuner": "tuner",
    "Goals": "problem",
    "load_gains": "gainsfile", "load_controller": "gainsfile",
    "constrain": "params", "to_gains": "params", "unconstrain": "params",
    "from_gains": "params",
    "estimate_delta": "delta",
    "compare_methods": "compare",
    "worst_fault": "worst_case",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    mod = _EXPORTS.get(name)
    if mod is None:
        raise AttributeError(f"module 'tuning' has no attribute {name!r}")
    return getattr(importlib.import_module(f".{mod}", __name__), name)
