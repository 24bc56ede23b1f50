"""The settings of a tuning run (:class:`TuneConfig`) and the named seed offsets.

Every scenario set of a run is drawn from its own seed, derived from ``seed``:

* training: ``seed``; held-out validation: ``seed + HOLDOUT_SEED_OFFSET``;
* the delta estimate: ``seed + DELTA_SEED_OFFSET``.

The per-scenario controller initial states are part of the scenarios
(``ScenarioDistribution.lam_hat0_min/max``, ``v0_max``), drawn with them.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .problem import Goals
from .search import METHODS

HOLDOUT_SEED_OFFSET = 10007
DELTA_SEED_OFFSET = 20011
#: the shifted members of the training mixture: seed + MIXTURE_SEED_OFFSET + 101 i (member
#: i of tuning.robustness.FAMILY); the validation mixture the finalists are re-scored on:
#: seed + SELECT_SEED_OFFSET (its base part) + 101 i (its members)
MIXTURE_SEED_OFFSET = 30011
SELECT_SEED_OFFSET = 40009
#: the start-transient set (TuneConfig.start_set): seed + START_SEED_OFFSET (its base part)
#: + 101 i (its members)
START_SEED_OFFSET = 50021
#: the stress set (TuneConfig.stress_set): seed + STRESS_SEED_OFFSET (training), + 1 (the
#: validation one)
STRESS_SEED_OFFSET = 60013

#: the training (and held-out) distribution: broader than spacejax.sweep's default, since
#: tuned gains are judged on scenarios the tuner never saw: earlier onsets, more and longer
#: ramps, +-30 % payload, initial joint-rate errors (see docs/tuning.md)
TRAIN_DIST = {"onset_min": 2.0, "onset_max": 22.0, "p_ramp": 0.5, "ramp_max": 8.0,
              "dqd0_max": 0.05, "m_rel": [0.0, 0.0, 0.3], "J_rel": [0.0, 0.0, 0.3]}
#: dispersion of the controller's initial state: lam_hat(0) ~ U[lo, hi] per joint (the paper
#: uses 1.5 in case 5.1 and (0.5, 0.8) in case 5.2), v(0) ~ U[-v0_max, v0_max]
LAM_HAT0_RANGE = (0.5, 1.5)
#: training limits = goals x (1 - MARGIN): the held-out p99 of max|tau| measured up to
#: ~0.15 above the training tail mean (docs/tuning.md)
MARGIN = 0.15
#: margin of the chattering limit: its held-out ratio came out below the training one in
#: every run (docs/tuning.md); lam_hat error: up to 0.1 above it
CHATTERING_MARGIN = 0.05
LAM_MARGIN = 0.1
#: training counts a success below (1 - SUCCESS_MARGIN) x 1e-2 rad of last-window RMS error
SUCCESS_MARGIN = 0.3
V0_MAX = 0.2
#: how a mixture's ratio constraints are split (TuneConfig.components)
COMPONENTS = ("members", "base-shifted", "base-initial-shifted", "base-faults-shifted", "pooled")


#: the largest budget accepted: 10^8 rollouts, about 1600 default runs (a day and more on
#: 2 cores); a larger one is a typo, not a run
MAX_BUDGET = 10 ** 8
#: the largest wall-clock budget accepted [s]: a week
MAX_TIME_BUDGET = 7 * 24 * 3600.0


def _int(name, v, lo, hi=None):
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo or \
            (hi is not None and v > hi):
        rule = f">= {lo}" if hi is None else f"in [{lo}, {hi}]"
        if name == "budget" and hi is not None:
            rule += " (10^8 rollouts: about 1600 default runs, more than a day on 2 cores)"
        raise ValueError(f"{name} = {v!r} is invalid: must be an integer {rule}")


def _pos(name, v):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
        raise ValueError(f"{name} = {v!r} is invalid: must be a finite number > 0")


@dataclasses.dataclass
class TuneConfig:
    """Everything that defines a tuning run (JSON-able; saved as config.json).

    Attributes:
      method: search method (``tuning.search.METHODS``). budget: rollouts to spend (one
        rollout: one scenario simulated once; a gradient rollout counts
        ``tuning.search.GRAD_COST``). population: candidates per CMA-ES generation /
        random-search batch. minibatch: scenarios per generation or gradient step.
        train_set: training scenarios (a multiple of minibatch), cycled in minibatches.
      finalists: best candidates (by minibatch rank) re-scored on the whole training set at
        the end, with as many of the method's own points (CMA-ES means).
      sigma0: CMA-ES initial step in theta units (log-gains). lr, mu: GradientAL's Adam
        rate and penalty. lr_final: None (a constant rate) or the rate a cosine schedule
        takes ``lr`` to over the budget; mu_final: None (a constant penalty) or the penalty a
        geometric ramp takes ``mu`` to over the budget. split: share of the budget the
        hybrid gives to CMA-ES.
      time_budget: seconds of search (compilation included), or None: the search stops at
        whichever of ``budget`` and ``time_budget`` comes first. A wall-clock budget makes
        the result depend on the machine and its load (equal-wall-clock comparisons,
        ``tuning.compare_methods(time_budget=...)``).
      t_final, dt: horizon and step [s]. dtype: training rollout dtype (validation is
        always float64).
      seed, holdout_seed, holdout: training seed, held-out seed and size (0: no validation).
      goals: :class:`tuning.problem.Goals` fields (limits and training margin).
      dist: ScenarioDistribution fields of the training and held-out scenarios.
      lam_hat0_range, v0_max: per-scenario controller initial state.
      delta: (2,) bounds of eq. (26), or None to estimate from ``delta_scenarios`` rollouts.
      lam_bounds: the lam_hat projection of the tuned controller.
      objective: what the search minimises (``tuning.search.OBJECTIVES``): the pooled mean
        ITAE ratio, or its worst scenario group ("worst-group"), or the mean of the worse half
        of the groups ("cvar-groups"); groups of at least ``group_min`` scenarios per
        minibatch (``tuning.robustness.group_masks``).
      mixture: share of every training minibatch drawn from the shifted distributions of
        ``tuning.robustness.FAMILY`` (equal parts, seeds of their own); 0: the training
        distribution alone.
      select_set: scenarios of a validation mixture (same composition, seeds of its own)
        the finalists are re-scored on; 0: re-scored on the training set.
      member_margin: with a mixture, the ratio constraints hold on every component; the
        shifted members' ratios are held to the goals tightened by this margin (None: each
        constraint's own margin, like the training distribution's).
      components: with a mixture, the components the ratio constraints hold on: "members"
        (the training distribution and each shifted member), "base-shifted" (the training
        distribution and all shifted members together), "base-initial-shifted" (the same with
        the ``initial`` member, whose torque peaks come at the start, on its own),
        "base-faults-shifted" (the same with the ``faults`` member on its own), or "pooled"
        (the whole batch only).
      component_groups: with a group objective and a mixture, each constraint component
        (``components``) is also a scenario group of the objective, so a shifted member
        held on its own also counts for ITAE (groups of fewer than ``group_min`` scenarios
        per minibatch are left out, as every group).
      grad_estimator, directions, smooth_sigma: the gradient methods' slopes: "tanh"
        (pathwise, every term), "mixed" (tanh for ITAE, antithetic Gaussian smoothing of the
        true-sign values with ``directions`` pairs at scale ``smooth_sigma`` for the
        constraints), "smooth" (smoothing for every term) or "fd" (central differences of
        the true-sign values along each searched entry, step ``smooth_sigma``, on the step's
        minibatch: 1 + 2 x 7 candidates per step); docs/tuning.md section 5.
      robustness: scenarios per shifted distribution in the report's robustness table.
      start_set, start_horizon, start_margin: the start-transient torque check: every
        candidate also runs ``start_set`` scenarios (half of the training distribution, half
        of the ``initial`` member, seeds of their own; 0: no check) over the first
        ``start_horizon`` seconds only, and the tail of its max|tau| there, on each half,
        is held to the torque goal
        tightened by ``start_margin`` against the paper's full-horizon tail on the same
        scenarios (docs/tuning.md section 9: the tuned torque tail comes from the start
        when lam_hat(0) is small).
      stress_set, stress_success: the stress check: every minibatch brings ``stress_set``
        more scenarios of :data:`tuning.robustness.STRESS` (deep faults under large, fast
        references; seeds of their own; 0: none), counted for success only: their success
        rate (training tolerance) must reach ``stress_success``. The finalists are re-scored
        on as many per validation minibatch.
      select_rule: how the finalists are chosen (``tuning.search.SELECT_RULES``): "margins"
        (feasible at the training limits first, then the least violation) or "goals" (then
        the finalists feasible at the goals themselves, by objective, before the rest).
      start: where the search starts: "paper" (the paper's gains), a shipped gains name
        ("default") or a gains file; the ratios are always against the paper's gains.
    """

    # the search
    method: str = "cmaes"
    budget: int = 64000
    time_budget: float | None = None
    population: int = 10
    minibatch: int = 128
    train_set: int = 512
    finalists: int = 5
    # method settings
    sigma0: float = 0.5
    lr: float = 0.05
    lr_final: float | None = None
    mu_final: float | None = None
    mu: float = 10.0
    split: float = 0.6
    # rollouts and seeds
    t_final: float = 30.0
    dt: float = 1e-3
    dtype: str = "float32"
    seed: int = 0
    holdout_seed: int | None = None
    holdout: int = 1000
    goals: dict = dataclasses.field(default_factory=lambda: Goals(
        margin=MARGIN, chattering_margin=CHATTERING_MARGIN, lam_margin=LAM_MARGIN,
        success_margin=SUCCESS_MARGIN).to_dict())
    # the training scenarios and the controller's bounds
    dist: dict = dataclasses.field(default_factory=lambda: dict(TRAIN_DIST))
    lam_hat0_range: tuple = LAM_HAT0_RANGE
    v0_max: float = V0_MAX
    delta: list | None = None
    delta_scenarios: int = 64
    lam_bounds: tuple = (0.1, 2.0)
    # robustness (tuning.robustness)
    objective: str = "mean"
    group_min: int = 16
    mixture: float = 0.0
    select_set: int = 0
    member_margin: float | None = 0.0
    components: str = "members"
    component_groups: bool = False
    # the start-transient and stress checks
    start_set: int = 0
    start_horizon: float = 0.5
    start_margin: float = 0.05
    stress_set: int = 0
    stress_success: float = 0.8
    select_rule: str = "margins"
    start: str = "paper"
    # gradient estimates
    grad_estimator: str = "tanh"
    directions: int = 8
    smooth_sigma: float = 0.1
    robustness: int = 1000

    def __post_init__(self):
        if self.holdout_seed is None:
            self.holdout_seed = int(self.seed) + HOLDOUT_SEED_OFFSET
        self.validate()

    def validate(self):
        from spacejax.rollout import n_steps_for

        if self.method not in METHODS:
            raise ValueError(f"method = {self.method!r} is invalid: must be one of "
                             f"{', '.join(METHODS)}")
        _int("budget", self.budget, 1, MAX_BUDGET)
        if self.time_budget is not None:
            _pos("time_budget", self.time_budget)
            if self.time_budget > MAX_TIME_BUDGET:
                raise ValueError(f"time_budget = {self.time_budget!r} is invalid: must be at "
                                 f"most {MAX_TIME_BUDGET:g} s (a week)")
        _int("population", self.population, 2)
        _int("minibatch", self.minibatch, 4)
        _int("train_set", self.train_set, 4)
        _int("finalists", self.finalists, 1)
        _int("holdout", self.holdout, 0)
        _int("delta_scenarios", self.delta_scenarios, 1)
        _int("robustness", self.robustness, 1)
        _int("select_set", self.select_set, 0)
        _int("group_min", self.group_min, 1)
        from .search import OBJECTIVES

        if self.objective not in OBJECTIVES:
            raise ValueError(f"objective = {self.objective!r} is invalid: must be one of "
                             f"{', '.join(OBJECTIVES)}")
        if isinstance(self.mixture, bool) or not isinstance(self.mixture, (int, float)) or \
                not 0 <= self.mixture < 1:
            raise ValueError(f"mixture = {self.mixture!r} is invalid: must be a share in [0, 1)")
        if self.member_margin is not None and (isinstance(self.member_margin, bool) or not isinstance(
                self.member_margin, (int, float)) or not 0 <= self.member_margin < 1):
            raise ValueError(f"member_margin = {self.member_margin!r} is invalid: must be in "
                             f"[0, 1) or None")
        from .search import GradientAL

        if self.grad_estimator not in GradientAL.ESTIMATORS:
            raise ValueError(f"grad_estimator = {self.grad_estimator!r} is invalid: must be one "
                             f"of {', '.join(GradientAL.ESTIMATORS)}")
        _int("directions", self.directions, 1)
        _pos("smooth_sigma", self.smooth_sigma)
        if not isinstance(self.component_groups, bool):
            raise ValueError(f"component_groups = {self.component_groups!r} is invalid: must "
                             f"be True or False")
        if self.component_groups and (self.objective == "mean" or not self.mixture):
            raise ValueError(f"component_groups = True is invalid with objective = "
                             f"{self.objective!r} and mixture = {self.mixture!r}: it needs a "
                             f"group objective (worst-group, cvar-groups) and a mixture > 0")
        if self.components not in COMPONENTS:
            raise ValueError(f"components = {self.components!r} is invalid: must be one of "
                             f"{', '.join(COMPONENTS)}")
        _int("start_set", self.start_set, 0)
        if self.start_set % 2 or 0 < self.start_set < 16:
            raise ValueError(f"start_set = {self.start_set} is invalid: must be 0 or an even "
                             f"number >= 16 (half from the training distribution, half from "
                             f"the 'initial' member)")
        if isinstance(self.start_horizon, bool) or not isinstance(self.start_horizon, (int, float)) \
                or not (math.isfinite(self.start_horizon) and
                        2 * self.dt <= self.start_horizon <= self.t_final):
            raise ValueError(f"start_horizon = {self.start_horizon!r} is invalid: must be in "
                             f"[2 dt, t_final] = [{2 * self.dt:g}, {self.t_final:g}] s")
        if isinstance(self.start_margin, bool) or not isinstance(self.start_margin, (int, float)) \
                or not 0 <= self.start_margin < 1:
            raise ValueError(f"start_margin = {self.start_margin!r} is invalid: must be in [0, 1)")
        from .search import SELECT_RULES

        if self.select_rule not in SELECT_RULES:
            raise ValueError(f"select_rule = {self.select_rule!r} is invalid: must be one of "
                             f"{', '.join(SELECT_RULES)}")
        _int("stress_set", self.stress_set, 0)
        if not isinstance(self.start, str) or not self.start:
            raise ValueError(f"start = {self.start!r} is invalid: must be 'paper', a shipped "
                             f"gains name or a gains file")
        if self.start != "paper":
            self.start_gains()
        if isinstance(self.stress_success, bool) or not isinstance(self.stress_success, (int, float)) \
                or not 0 < self.stress_success <= 1:
            raise ValueError(f"stress_success = {self.stress_success!r} is invalid: must be in (0, 1]")
        if self.select_set % self.minibatch:
            raise ValueError(f"select_set = {self.select_set} is invalid: must be a multiple of "
                             f"minibatch ({self.minibatch})")
        for name in ("seed", "holdout_seed"):
            _int(name, getattr(self, name), 0)
        from .robustness import SEEDS

        taken = {v: k for k, v in SEEDS.items()}
        for name, sd in self.derived_seeds().items():
            if sd in taken:
                raise ValueError(f"seed = {self.seed} is invalid: its {name} seed {sd} is the "
                                 f"seed of the robustness distribution '{taken[sd]}' (the check "
                                 f"must stay unseen: pick another seed)")
        if self.train_set % self.minibatch:
            raise ValueError(f"train_set = {self.train_set} is invalid: must be a multiple of "
                             f"minibatch ({self.minibatch})")
        for name in ("sigma0", "lr", "mu", "t_final", "dt"):
            _pos(name, getattr(self, name))
        for name in ("lr_final", "mu_final"):
            if getattr(self, name) is not None:
                _pos(name, getattr(self, name))
        if not (isinstance(self.split, (int, float)) and 0 < self.split < 1):
            raise ValueError(f"split = {self.split!r} is invalid: must be in (0, 1)")
        n_steps_for(self.t_final, self.dt)
        if self.dtype not in ("float32", "float64"):
            raise ValueError(f"dtype = {self.dtype!r} is invalid: must be float32 or float64")
        Goals(**self.goals)
        lo, hi = (tuple(self.lam_hat0_range) + (None, None))[:2]
        if not (len(tuple(self.lam_hat0_range)) == 2 and all(isinstance(x, (int, float)) for x in (lo, hi))
                and math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= hi):
            raise ValueError(f"lam_hat0_range = {self.lam_hat0_range!r} is invalid: must be "
                             f"(lo, hi) with 0 < lo <= hi")
        lo, hi = (tuple(self.lam_bounds) + (None, None))[:2]
        if not (len(tuple(self.lam_bounds)) == 2 and all(isinstance(x, (int, float)) for x in (lo, hi))
                and math.isfinite(lo) and math.isfinite(hi) and 0 < lo < hi):
            raise ValueError(f"lam_bounds = {self.lam_bounds!r} is invalid: must be (lo, hi) "
                             f"with 0 < lo < hi")
        if isinstance(self.v0_max, bool) or not isinstance(self.v0_max, (int, float)) or \
                not (math.isfinite(self.v0_max) and self.v0_max >= 0):
            raise ValueError(f"v0_max = {self.v0_max!r} is invalid: must be a finite number >= 0")
        self.distribution()
        if self.delta is not None:
            from .params import check_delta

            self.delta = [float(x) for x in check_delta(self.delta)]

    def derived_seeds(self) -> dict:
        """Every scenario seed this run trains, selects or validates on."""
        from .robustness import FAMILY

        s = int(self.seed)
        out = {"training": s, "held-out": int(self.holdout_seed), "delta": s + DELTA_SEED_OFFSET,
               "validation mixture": s + SELECT_SEED_OFFSET}
        for i, m in enumerate(FAMILY):
            out[f"training mixture ({m.name})"] = s + MIXTURE_SEED_OFFSET + 101 * i
            out[f"validation mixture ({m.name})"] = s + SELECT_SEED_OFFSET + 101 * (i + 1)
        if self.stress_set:
            out["stress set"] = s + STRESS_SEED_OFFSET
            out["validation stress set"] = s + STRESS_SEED_OFFSET + 1
        if self.start_set:
            out["start set"] = s + START_SEED_OFFSET
            i = [m.name for m in FAMILY].index("initial")
            out["start set (initial)"] = s + START_SEED_OFFSET + 101 * (i + 1)
        return out

    def mixture_seeds(self, kind: str) -> list:
        """(base, member 1, ...) seeds of the training ("train"), validation ("select") or
        start-transient ("start") mixture."""
        from .robustness import FAMILY

        s = int(self.seed)
        if kind == "train":
            return [s] + [s + MIXTURE_SEED_OFFSET + 101 * i for i in range(len(FAMILY))]
        off = SELECT_SEED_OFFSET if kind == "select" else START_SEED_OFFSET
        return [s + off] + [s + off + 101 * (i + 1) for i in range(len(FAMILY))]

    def start_gains(self):
        """The SMFTCGains the search starts from (None: the paper's)."""
        if self.start == "paper":
            return None
        import warnings

        from .gainsfile import load_gains

        try:
            with warnings.catch_warnings():  # a run that missed its goals is still a start
                warnings.simplefilter("ignore")
                return load_gains(self.start)
        except (OSError, ValueError, TypeError) as e:
            raise ValueError(f"start = {self.start!r} is invalid: must be 'paper', a shipped "
                             f"gains name or a gains file ({' '.join(str(e).split())})") from None

    def goals_(self) -> Goals:
        return Goals(**self.goals)

    def distribution(self):
        """The ScenarioDistribution of the training and held-out scenarios, with the
        controller initial state dispersed as ``lam_hat0_range`` and ``v0_max`` say."""
        from spacejax import ScenarioDistribution

        lo, hi = self.lam_hat0_range
        return ScenarioDistribution(**{**self.dist, "lam_hat0_min": lo, "lam_hat0_max": hi,
                                       "v0_max": self.v0_max})

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["lam_hat0_range"] = [float(x) for x in self.lam_hat0_range]
        d["lam_bounds"] = [float(x) for x in self.lam_bounds]
        return d

    @classmethod
    def for_method(cls, method: str, **over) -> "TuneConfig":
        """The config of ``method`` with its own defaults (``"gradient"``:
        :data:`GRADIENT_PRESET`), then ``over``."""
        return cls(method=method, **{**(GRADIENT_PRESET if method == "gradient" else {}), **over})

    @classmethod
    def from_dict(cls, d: dict) -> "TuneConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown config keys: {', '.join(sorted(unknown))}")
        d = dict(d)
        for k in ("lam_hat0_range", "lam_bounds"):
            if d.get(k) is not None:
                d[k] = tuple(d[k])
        return cls(**d)


#: what ``--method gradient`` runs unless told otherwise (``python -m tuning.optimize``,
#: :meth:`TuneConfig.for_method`; docs/tuning.md section 5): Adam on central differences
#: of the true-sign values (1 + 2 x 7 candidates per step: one value call at population 15),
#: its rate taken from 0.1 to 0.01 by a cosine over twice the CMA-ES budget, and its
#: penalty 3 (soft: the multipliers overshoot less on a noisy torque tail), ramped to 30 over
#: the last 30 % of the budget (stiff: the search ends feasible; docs/tuning.md section 5)
GRADIENT_PRESET = dict(grad_estimator="fd", lr=0.1, lr_final=0.01, population=15,
                       budget=128000, mu=3.0, mu_final=30.0)
#: the preset's entries that --quick keeps (its budget and population are the smoke run's)
PRESET_QUICK = ("grad_estimator", "lr", "lr_final", "mu", "mu_final")


def quick_config(**over) -> TuneConfig:
    """The ``--quick`` smoke settings: 6 s at 2 ms, faults between 1 and 4 s, 32 training
    and 32 held-out scenarios, 3 generations of 4."""
    kw = dict(budget=3 * 4 * 16, population=4, minibatch=16, train_set=32, t_final=6.0,
              dt=2e-3, holdout=32, delta_scenarios=2, robustness=16,
              select_set=16 if TuneConfig.select_set else 0,
              dist=dict(TRAIN_DIST, onset_min=1.0, onset_max=4.0, ramp_max=2.0))
    kw.update(over)
    return TuneConfig(**kw)


__all__ = ["TuneConfig", "quick_config", "TRAIN_DIST", "LAM_HAT0_RANGE", "V0_MAX",
           "HOLDOUT_SEED_OFFSET", "DELTA_SEED_OFFSET", "MIXTURE_SEED_OFFSET",
           "SELECT_SEED_OFFSET", "START_SEED_OFFSET", "STRESS_SEED_OFFSET", "MAX_BUDGET",
           "MAX_TIME_BUDGET", "GRADIENT_PRESET"]
