"""Gradient-based tuning of the SMFTC gains through the differentiable simulator.

* :mod:`tuning.params`: unconstrained parametrisation with eq. (32), k2i = alpha/beta + rho_i.
* :mod:`tuning.delta`: delta_i (bound of xi of eq. (22)) estimated along rollouts.
* :mod:`tuning.loss`: the batch loss (ITAE, lam_hat error, effort, chattering, torque limit)
  with a smoothed or straight-through sign, forward- or reverse-mode gradients.
* :mod:`tuning.optimize`: Adam tuner with checkpoints and the ``python -m tuning.optimize`` CLI.
* :mod:`tuning.validate`: held-out validation with the true sign.
* :mod:`tuning.cmaes_baseline`: CMA-ES on the same loss and rollout budget.
* :mod:`tuning.worst_case`: projected gradient ascent over fault parameters.
* :mod:`tuning.bench`: time and peak memory per gradient (``python -m tuning.bench``).

Names are imported lazily, so ``python -m tuning.optimize`` does not import itself twice.
See docs/tuning.md.
"""

import importlib

_EXPORTS = {
    "TuneConfig": "optimize", "Tuner": "optimize", "tune": "optimize",
    "quick_config": "optimize", "load_gains": "optimize", "load_controller": "optimize",
    "LossWeights": "loss", "LossScales": "loss", "Objective": "loss", "RolloutSpec": "loss",
    "width_schedule": "loss",
    "constrain": "params", "to_gains": "params", "unconstrain": "params",
    "from_gains": "params",
    "estimate_delta": "delta",
    "run_cmaes": "cmaes_baseline",
    "worst_fault": "worst_case",
    "holdout_table": "validate",
}

__all__ = sorted(_EXPORTS) + ["compare_methods"]


def __getattr__(name):
    mod = _EXPORTS.get(name)
    if mod is None:
        raise AttributeError(f"module 'tuning' has no attribute {name!r}")
    return getattr(importlib.import_module(f".{mod}", __name__), name)


def compare_methods(profile: str = "quick", **kw):
    """CMA-ES vs gradient descent on the same loss and rollout budget (see
    :func:`tuning.cmaes_baseline.compare_methods`); returns a JSON-able dict."""
    from .cmaes_baseline import compare_methods as _cm

    return _cm(profile=profile, **kw)
