"""Gradient-based tuning of the SMFTC gains through the differentiable simulator.

* :mod:`tuning.params`: unconstrained parametrisation with eq. (32), k2i = alpha/beta + rho_i.
* :mod:`tuning.delta`: delta_i (bound of xi of eq. (22)) estimated along rollouts.
* :mod:`tuning.loss`: the batch loss (ITAE, lam_hat error, effort, chattering, torque limit)
  with smoothed sign, forward- or reverse-mode gradients.
* :mod:`tuning.optimize`: Adam tuner with checkpoints and the ``python -m tuning.optimize`` CLI.
* :mod:`tuning.validate`: held-out validation with the true sign.
* :mod:`tuning.cmaes_baseline`: CMA-ES on the same loss and rollout budget.
* :mod:`tuning.worst_case`: projected gradient ascent over fault parameters.

See docs/tuning.md.
"""

from .loss import LossScales, LossWeights, Objective, RolloutSpec, width_schedule
from .optimize import TuneConfig, Tuner, load_controller, load_gains, quick_config, tune
from .params import constrain, from_gains, to_gains, unconstrain


def compare_methods(profile: str = "quick", **kw):
    """CMA-ES vs gradient descent on the same loss and rollout budget (see
    :func:`tuning.cmaes_baseline.compare_methods`)."""
    from .cmaes_baseline import compare_methods as _cm

    return _cm(profile=profile, **kw)


__all__ = ["TuneConfig", "Tuner", "tune", "quick_config", "load_gains", "load_controller",
           "LossWeights", "LossScales", "Objective", "RolloutSpec", "width_schedule",
           "constrain", "to_gains", "unconstrain", "from_gains", "compare_methods"]
