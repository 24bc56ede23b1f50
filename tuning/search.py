"""Search methods over theta on the constrained problem of :mod:`tuning.problem`.

All methods share one :class:`Context`: the training set (split into equal minibatches,
cycled by generation), the paper's reference statistics on each minibatch, the rollout
settings and the budget. The budget is counted in *rollouts* (one scenario simulated once
with the true sign); a tanh-Jacobian rollout (8 forward-mode tangents plus the true-sign
value) costs :data:`GRAD_COST` rollouts, the ratio of their measured wall times (see
docs/tuning.md), so that "equal budget" means about equal compute and every run stays
deterministic (a wall-clock budget would make the result depend on the machine's load).

Methods (each ``step(ctx)`` spends some budget and returns the candidates it scored):

* :class:`CMAES`: CMA-ES (the ``cmaes`` package) with epsilon-constrained ranks: a
  violation below a tolerance that shrinks to 0 over the first 60 % of the budget counts
  as feasible, so the objective steers the search while the constraints tighten; it only
  uses ranks, so the true-sign statistics serve directly.
* :class:`RandomSearch`: Gaussian samples around the start (the floor).
* :class:`GradientAL`: an augmented Lagrangian whose multipliers follow the true-sign
  constraint values, minimised by Adam; values are true-sign, slopes come from the tanh
  rollout (the estimator that matches finite differences of the true-sign metrics, while
  the straight-through sign does not: docs/tuning.md).
* :class:`Hybrid`: CMA-ES for a share of the budget, then GradientAL from its best point.

:func:`run` drives a method to the budget and then picks the result: the best candidates
(by their minibatch rank) are re-scored on the whole training set and the best of those by
the feasibility-first order is returned.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np

from .engine import TERMS, RolloutSettings, population_grads, population_metrics
from .params import N_THETA
from .problem import (Goals, SUCCESS_TOL, rank_key, ratios, statistics, tail_count, tail_mean,
                      violation)
from .robustness import group_masks

#: theta entries CMA-ES does not move: u_alpha. Only alpha / beta (in k2i) and alpha Gamma
#: (eq. (20)) reach the controller, and beta and Gamma already move both; a search over
#: alpha too spends its steps along a direction that changes nothing.
FIXED = (2,)
#: cost of one tanh-Jacobian rollout in true-sign rollouts (measured: docs/tuning.md)
GRAD_COST = 25.0
METHODS = ("cmaes", "hybrid", "gradient", "random")
_I = {t: i for i, t in enumerate(TERMS)}


class Context:
    """Training data, reference statistics, settings and the budget of one search.

    Args:
      train: the training ``spacejax.Scenarios`` (N, each with its lam_hat0 and v0).
      delta: (2,) bounds of eq. (26). theta0: (8,) start (the paper's gains).
      settings: :class:`~tuning.engine.RolloutSettings`. goals: :class:`~tuning.problem.Goals`.
      minibatch: scenarios per generation / iteration (divides N).
      population: candidates per value call (every value call has this shape, so one
        compilation serves the run). devices: host devices to shard over (None: all).
    """

    def __init__(self, train, delta, theta0, settings: RolloutSettings, goals: Goals,
                 *, minibatch: int, population: int, devices=None, log=None,
                 objective: str = "mean", group_min: int = 16, select=None,
                 components=None, select_components=None, member_margin=None,
                 component_groups=False, start=None, start_components=None, start_settings=None,
                 start_margin=0.05,
                 stress=None, select_stress=None, stress_success=0.8, select_rule="margins"):
        n = len(train)
        if minibatch < 1 or n % minibatch:
            raise ValueError(f"minibatch = {minibatch!r} is invalid: must divide the training "
                             f"set size ({n})")
        if objective not in OBJECTIVES:
            raise ValueError(f"objective = {objective!r} is invalid: must be one of "
                             f"{', '.join(OBJECTIVES)}")
        self.train, self.delta, self.settings, self.goals = train, np.asarray(delta, float), settings, goals
        self.theta0 = np.asarray(theta0, float)
        self.minibatch, self.population, self.devices = minibatch, population, devices
        self.objective, self.group_min = objective, int(group_min)
        if select_rule not in SELECT_RULES:
            raise ValueError(f"select_rule = {select_rule!r} is invalid: must be one of "
                             f"{', '.join(SELECT_RULES)}")
        self.select_rule = select_rule
        self.parts = [train.take(np.arange(i, i + minibatch)) for i in range(0, n, minibatch)]
        # mixture components (0: the training distribution, 1..: shifted members): the ratio
        # constraints hold on every component, not only on the pooled batch
        comp = np.zeros(n, int) if components is None else np.asarray(components, int)
        # the shifted members' ratios are held to the goals tightened by ``member_margin``
        # instead of each constraint's own margin (None: the same margins as the rest); a
        # member has few scenarios per minibatch, so its ratios are noisier
        m = goals.margins()
        self.member_scale = {k: 1.0 if member_margin is None else
                             (1.0 - m[k]) / (1.0 - float(member_margin)) for k in m}
        self.comp = [comp[i:i + minibatch] for i in range(0, n, minibatch)]
        self.spent = 0.0
        self.log = log or (lambda msg: None)
        self.masks = [group_masks(p) for p in self.parts]
        self.component_groups = bool(component_groups)
        if self.component_groups:  # each constraint component is a group of the objective too
            self.masks = [with_components(m, c) for m, c in zip(self.masks, self.comp)]
        self.ref_terms = [self.values(self.theta0[None], k, count=False)[0]
                          for k in range(len(self.parts))]
        self.ref = [self.stats(t) for t in self.ref_terms]  # the paper's gains, per part
        self.ref_all = self.stats(np.concatenate(self.ref_terms))
        # where the finalists are re-scored: a validation set of its own, or the training set
        if select is not None and len(select) % minibatch:
            raise ValueError(f"select set of {len(select)} scenarios: must be a multiple of "
                             f"minibatch ({minibatch})")
        self.select_parts = self.parts if select is None else [
            select.take(np.arange(i, i + minibatch)) for i in range(0, len(select), minibatch)]
        self.select_on = "training set" if select is None else "validation set"
        sel_ref = self.ref_terms if select is None else [
            self._eval(self.theta0[None], b)[0] for b in self.select_parts]
        self.select_ref_terms = np.concatenate(sel_ref)
        self.select_ref = self.stats(self.select_ref_terms)
        self.select_masks = group_masks(train if select is None else select)
        self.select_comp = (comp if select is None else
                            (np.zeros(len(select), int) if select_components is None
                             else np.asarray(select_components, int)))
        if self.component_groups:
            self.select_masks = with_components(self.select_masks, self.select_comp)
        self._init_start(start, start_components, start_settings, start_margin)
        # the stress set (TuneConfig.stress_set): deep faults under fast references, counted
        # for success only, one part per minibatch (and all of the validation one at the end)
        self.stress_success = float(stress_success)
        self.stress_parts = None if stress is None else [
            stress.take(np.arange(i, i + len(stress) // len(self.parts)))
            for i in range(0, len(stress), len(stress) // len(self.parts))]
        self.select_stress = stress if select_stress is None else select_stress

    # -- the start transient (TuneConfig.start_set) -----------------------------------------
    def _init_start(self, start, components, settings, margin):
        """The start-transient torque check: ``start`` scenarios simulated over the short
        horizon of ``settings`` only. The tuned gains' torque tail is set by the first
        second when the controller starts far from the truth (lam_hat(0) small: tau ~
        1/lam_hat), and that tail is what a few scenarios per minibatch cannot hold; a short
        rollout costs t_start / t_final of a full one, so many scenarios are cheap. The
        paper's torque tail per component comes from full-horizon rollouts (once); a
        candidate's max|tau| over the start is a lower bound of its full-horizon one."""
        self.start = start
        if start is None:
            return
        self.start_settings = settings
        self.start_comp = (np.zeros(len(start), int) if components is None
                           else np.asarray(components, int))
        self.start_cost = float(settings.t_final) / float(self.settings.t_final)
        full = population_metrics(self.theta0[None], start, self.delta, self.settings,
                                  devices=self.devices)[0]
        itau = _I["max_tau"]
        share = self.goals.tau_tail
        self.start_ref = {int(c): tail_mean(full[self.start_comp == c, itau], share)
                          for c in np.unique(self.start_comp)}
        # the start ratio is compared with the torque limit of the training distribution
        # (goals.tau (1 - margin)): rescale so that it is held to goals.tau (1 - start_margin)
        self.start_scale = (1.0 - self.goals.margins()["tau"]) / (1.0 - float(margin))

    def start_ratios(self, thetas):
        """(P,) largest start-transient torque-tail ratio over the start set's components
        (candidate's start tail / the paper's full-horizon tail), or None without a start
        set."""
        if self.start is None:
            return None
        thetas = np.atleast_2d(np.asarray(thetas, float))
        terms = population_metrics(thetas, self.start, self.delta, self.start_settings,
                                   devices=self.devices)
        self.spent += thetas.shape[0] * len(self.start) * self.start_cost
        itau, share = _I["max_tau"], self.goals.tau_tail
        out = np.zeros(thetas.shape[0])
        for i, t in enumerate(terms):
            tau = np.where(np.isfinite(t[:, itau]), t[:, itau], np.inf)
            out[i] = max(tail_mean(tau[self.start_comp == c], share) / ref
                         for c, ref in self.start_ref.items())
        return out

    def stress_rates(self, thetas, part=None):
        """(P,) success rates (training tolerance) of ``thetas`` on the stress set's part
        ``part`` (None: the whole validation stress set), or None without one."""
        if self.stress_parts is None:
            return None
        batch = self.select_stress if part is None else self.stress_parts[part]
        thetas = np.atleast_2d(np.asarray(thetas, float))
        terms = population_metrics(thetas, batch, self.delta, self.settings, devices=self.devices)
        self.spent += thetas.shape[0] * len(batch)
        return np.array([self.stats(t)["success"] for t in terms])

    def extras(self, thetas, part=None) -> list:
        """Per candidate, what the start-transient and stress checks add to its ratios
        (``[{}...]`` without them): ``start_tau`` and ``stress_success``."""
        thetas = np.atleast_2d(thetas)
        out = [{} for _ in range(thetas.shape[0])]
        for key, val in (("start_tau", self.start_ratios(thetas)),
                         ("stress_success", self.stress_rates(thetas, part))):
            if val is not None:
                for d, v in zip(out, val):
                    d[key] = float(v)
        return out

    def with_extra(self, rat: dict, extra) -> dict:
        """``rat`` with the checks of :meth:`extras`: the torque ratio the larger of itself
        and the start ratio; the stress set's success rate, held to ``stress_success``."""
        if not extra:
            return rat
        rat = dict(rat, **extra)
        if "start_tau" in extra:  # held to goals.tau (1 - start_margin)
            rat["tau_main"] = rat["tau"]
            rat["tau"] = max(rat["tau"], extra["start_tau"] * self.start_scale)
        if "stress_success" in extra:
            rat["stress_limit"] = self.stress_success
        return rat

    def _eval(self, thetas, batch) -> np.ndarray:
        thetas = np.atleast_2d(np.asarray(thetas, float))
        p = thetas.shape[0]
        if p > self.population:
            raise ValueError(f"{p} candidates: at most population = {self.population}")
        pad = np.concatenate([thetas, np.repeat(thetas[:1], self.population - p, axis=0)])
        return population_metrics(pad, batch, self.delta, self.settings,
                                  devices=self.devices)[:p]

    def values(self, thetas, part: int, *, count=True) -> np.ndarray:
        """True-sign terms (P, minibatch, 6) of up to ``population`` thetas on one part."""
        out = self._eval(thetas, self.parts[part])
        if count:
            self.spent += out.shape[0] * self.minibatch
        return out

    def grads(self, theta, part: int):
        """True-sign terms (minibatch, 6) and tanh Jacobians (minibatch, 6, 8) at theta."""
        val, jac = population_grads(np.asarray(theta, float)[None], self.parts[part],
                                    self.delta, self.settings, devices=self.devices)
        self.spent += GRAD_COST * self.minibatch
        return val[0], jac[0]

    def stats(self, terms) -> dict:
        """Training statistics (success with the training tolerance)."""
        return statistics(terms, self.goals, success_tol=self.goals.train_success_tol())

    def component_ratios(self, rat, terms, ref_terms, comp) -> dict:
        """``rat`` with each ratio constraint (torque tail, chattering, lam error) the
        largest of the pooled one and each mixture component's (its own scenarios against
        the paper's on them): a tail or mean pooled over a mixture is set by its harshest
        component and lets the others loose."""
        cs = np.unique(comp)
        if len(cs) < 2:
            return rat
        rat = dict(rat, pooled={k: rat[k] for k in ("tau", "chattering", "lam")})
        scale = getattr(self, "member_scale", {})
        for c in cs:
            m = comp == c
            rc = ratios(self.stats(terms[m]), self.stats(ref_terms[m]))
            for k in ("tau", "chattering", "lam"):
                rat[k] = max(rat[k], rc[k] * (scale.get(k, 1.0) if c > 0 else 1.0))
        return rat

    def score(self, terms, part: int, extra=None) -> tuple[dict, tuple]:
        """Ratios and rank key of one candidate's terms on minibatch ``part``; ``extra``:
        its :meth:`extras` entry, if any."""
        rat = ratios(self.stats(terms), self.ref[part])
        rat = self.component_ratios(rat, terms, self.ref_terms[part], self.comp[part])
        rat = self.with_extra(rat, extra)
        rat["objective"] = objective_value(self.objective, terms, self.ref_terms[part],
                                           self.masks[part], rat["itae"], self.group_min)
        return rat, rank_key(rat, self.goals)

    def rescore(self, thetas) -> list[tuple[dict, tuple]]:
        """Ratios and keys of thetas on the whole selection set (the validation set when
        there is one, else the training set; all its parts)."""
        thetas = np.atleast_2d(thetas)
        per = [self._eval(thetas, b) for b in self.select_parts]
        self.spent += thetas.shape[0] * self.minibatch * len(self.select_parts)
        extra = self.extras(thetas)
        out = []
        for i in range(thetas.shape[0]):
            terms = np.concatenate([per[k][i] for k in range(len(self.select_parts))])
            rat = ratios(self.stats(terms), self.select_ref)
            rat = self.component_ratios(rat, terms, self.select_ref_terms, self.select_comp)
            rat = self.with_extra(rat, extra[i])
            rat["objective"] = objective_value(self.objective, terms, self.select_ref_terms,
                                               self.select_masks, rat["itae"], self.group_min)
            out.append((rat, rank_key(rat, self.goals)))
        return out


def with_components(masks: dict, comp) -> dict:
    """``masks`` with one more group per mixture component (``component=K``) when the batch
    has more than one (``Context(component_groups=True)``)."""
    comp = np.asarray(comp, int)
    cs = np.unique(comp)
    return masks if len(cs) < 2 else {**masks, **{f"component={k}": comp == k for k in cs}}


#: what the search minimises: the pooled mean ITAE ratio, the worst scenario group's ratio,
#: or the mean of the worse half of the groups (CVaR_0.5 over groups)
OBJECTIVES = ("mean", "worst-group", "cvar-groups")


def objective_value(objective: str, terms, ref_terms, masks: dict, pooled: float,
                    group_min: int = 16) -> float:
    """The search objective of one candidate's terms against the paper's on the same
    scenarios: ``pooled`` (the mean ITAE ratio) for "mean"; else the ITAE ratio per
    scenario group (:func:`tuning.robustness.group_ratios`, groups of at least
    ``group_min`` scenarios) reduced to its maximum ("worst-group") or the mean of its
    larger half ("cvar-groups"). A shifted distribution that re-weights the groups cannot
    push the pooled ratio above the worst group's (a ratio of sums is at most the largest
    ratio of its parts)."""
    if objective == "mean":
        return pooled
    from .robustness import group_ratios

    t, r = np.asarray(terms, float), np.asarray(ref_terms, float)
    ok, ok_r = t[:, _I["diverged"]] == 0, r[:, _I["diverged"]] == 0
    g = group_ratios(t[:, _I["itae"]], r[:, _I["itae"]], ok, ok_r, masks, min_count=group_min)
    vals = sorted((v if math.isfinite(v) else math.inf for v in g.values()), reverse=True)
    if not vals:
        return pooled
    if objective == "worst-group":
        return max(vals[0], pooled)
    k = max(1, int(math.ceil(len(vals) / 2)))
    return max(float(np.mean(vals[:k])), pooled)


@dataclasses.dataclass
class Candidate:
    theta: np.ndarray
    ratios: dict
    key: tuple
    spent: float
    method: str
    part: int
    #: search seconds when the candidate's step ended (compilation included; 0 in
    #: checkpoints written before the time budget existed)
    wall: float = 0.0


class CMAES:
    """CMA-ES on epsilon-constrained ranks (``sigma0`` in theta units: log-gains, logits),
    over the theta entries not in ``fixed`` (default :data:`FIXED`: alpha stays at theta0's)."""

    name = "cmaes"

    def __init__(self, theta0, *, sigma0=0.3, population=10, seed=0, budget=None,
                 eps_share=0.6, fixed=FIXED):
        from cmaes import CMA

        self.theta0 = np.asarray(theta0, float).copy()
        self.free = np.array([i for i in range(len(self.theta0)) if i not in set(fixed)])
        self.opt = CMA(mean=self.theta0[self.free].copy(), sigma=sigma0,
                       population_size=population, seed=seed)
        self.gen = 0
        self.means = []
        self.budget, self.eps_share, self.eps0 = budget, eps_share, None

    def rescale(self, budget: float):
        """A wall-clock budget's rollout equivalent, re-estimated after every step
        (:func:`run`): the epsilon schedule follows it."""
        self.budget = float(budget)

    def epsilon(self, spent: float) -> float:
        """Violation tolerated as feasible (epsilon-constrained ranking): the first
        generation's median violation, shrinking quadratically to 0 at ``eps_share`` of the
        budget; 0 without a budget (plain feasibility-first)."""
        if not self.budget or not self.eps0:
            return 0.0
        f = max(0.0, 1.0 - spent / (self.eps_share * self.budget))
        return self.eps0 * f * f

    def full(self, x) -> np.ndarray:
        """The (8,) theta of a point of the search space (fixed entries from theta0)."""
        th = self.theta0.copy()
        th[self.free] = np.asarray(x, float)
        return th

    def center(self):
        return self.full(self.opt.mean)

    def finalists(self, k: int) -> list:
        """The last ``k`` distribution means: averages over a generation, so less favoured
        by the luck of one minibatch than the best single candidates."""
        return [m for m in self.means[-k:]] + [self.center()]

    # cmaes drops its random state when pickled (and draws a fresh one when loaded), and
    # stores the covariance as its upper triangle, mirrored on loading, while the matrix in
    # memory is symmetric only to rounding (the lower triangle differed in its last bits, and
    # the resumed run's gains in their last 2-3 digits): keep both exactly, so that a resumed
    # run asks for the same candidates as an uninterrupted one
    def __getstate__(self):
        return {**self.__dict__, "_rng_state": self.opt._rng.get_state(),
                "_C_exact": np.array(self.opt._C, copy=True)}

    def __setstate__(self, state):
        rng = state.pop("_rng_state")
        c_exact = state.pop("_C_exact", None)
        self.__dict__.update(state)
        self.opt._rng.set_state(rng)
        if c_exact is not None:
            self.opt._C = c_exact

    def step(self, ctx: Context) -> list[Candidate]:
        part = self.gen % len(ctx.parts)
        zs = np.stack([self.opt.ask() for _ in range(self.opt.population_size)])
        xs = np.stack([self.full(z) for z in zs])
        terms = ctx.values(xs, part)
        extra = ctx.extras(xs, part)
        scored = [ctx.score(t, part, extra[i]) for i, t in enumerate(terms)]
        viol = [violation(r, ctx.goals) for r, _ in scored]
        if self.eps0 is None:  # the first generation sets the starting tolerance
            finite = [v for v in viol if math.isfinite(v)]
            self.eps0 = float(np.median(finite)) if finite else 0.0
        eps = self.epsilon(ctx.spent)
        order = sorted(range(len(xs)), key=lambda i: _eps_key(scored[i][0], viol[i], eps))
        rank = np.empty(len(xs))
        rank[order] = np.arange(len(xs))
        self.opt.tell([(zs[i], float(rank[i])) for i in range(len(zs))])
        self.means.append(self.center())
        self.gen += 1
        return [Candidate(xs[i], scored[i][0], scored[i][1], ctx.spent, self.name, part)
                for i in range(len(xs))]


def _eps_key(rat: dict, v: float, eps: float) -> tuple:
    """Feasibility-first with violations up to ``eps`` counted as feasible."""
    if v <= eps:
        f = rat.get("objective", rat["itae"])
        return (0, f if math.isfinite(f) else math.inf)
    return (1, v)


class RandomSearch:
    """theta0 + sigma N(0, I) samples, ``population`` at a time."""

    name = "random"

    def __init__(self, theta0, *, sigma=0.6, population=10, seed=0):
        self.theta0 = np.asarray(theta0, float)
        self.sigma, self.population = sigma, population
        self.rng = np.random.default_rng(seed)
        self.gen = 0

    def center(self):
        return self.theta0

    def finalists(self, k: int) -> list:
        return []

    def step(self, ctx: Context) -> list[Candidate]:
        part = self.gen % len(ctx.parts)
        xs = self.theta0 + self.sigma * self.rng.standard_normal((self.population, N_THETA))
        terms = ctx.values(xs, part)
        extra = ctx.extras(xs, part)
        self.gen += 1
        out = []
        for i, (x, t) in enumerate(zip(xs, terms)):
            rat, key = ctx.score(t, part, extra[i])
            out.append(Candidate(x, rat, key, ctx.spent, self.name, part))
        return out


def axis_points(theta, entries, h: float) -> np.ndarray:
    """(2 len(entries), 8): ``theta + h e_i`` and ``theta - h e_i`` for each entry ``i``, in
    that order: the points of a central difference along each entry."""
    pts = []
    for i in entries:
        for sg in (+1, -1):
            t = np.asarray(theta, float).copy()
            t[i] += sg * h
            pts.append(t)
    return np.stack(pts)


def batch_gradients(val, jac, ref: dict, goals: Goals) -> dict:
    """Objective and constraint values (true sign) with their gradients (tanh slopes).

    Returns {name: (value g, gradient (8,))} for the log-ITAE objective and the constraints
    written as g <= 0 (relative to the training limits); diverged scenarios and non-finite
    Jacobian rows are left out.
    """
    lim = goals.limits()
    ok = (val[:, _I["diverged"]] == 0) & np.all(np.isfinite(jac.reshape(len(val), -1)), axis=1)
    ok &= np.all(np.isfinite(val), axis=1)
    if ok.sum() < 2:
        return {}
    v, J = val[ok], jac[ok]
    out = {}
    itae = v[:, _I["itae"]].mean()
    out["itae"] = (math.log(max(itae, 1e-300) / ref["itae"]),
                   J[:, _I["itae"]].mean(axis=0) / max(itae, 1e-300))
    tau = v[:, _I["max_tau"]]
    top = np.argsort(tau)[-tail_count(len(tau), goals.tau_tail):]
    out["tau"] = (tail_mean(tau, goals.tau_tail) / ref["tau_tail"] / lim["tau"] - 1.0,
                  J[top, _I["max_tau"]].mean(axis=0) / ref["tau_tail"] / lim["tau"])
    out["chattering"] = (v[:, _I["chattering"]].mean() / ref["chattering"] / lim["chattering"] - 1.0,
                         J[:, _I["chattering"]].mean(axis=0) / ref["chattering"] / lim["chattering"])
    out["lam"] = (v[:, _I["lam_error"]].mean() / ref["lam"] / lim["lam"] - 1.0,
                  J[:, _I["lam_error"]].mean(axis=0) / ref["lam"] / lim["lam"])
    # success: hinge on the last-window RMS error above half the tolerance (smooth push on
    # the scenarios that are about to count as failures)
    r = v[:, _I["rms_last"]] / SUCCESS_TOL
    act = r > 0.5
    out["success"] = (float(np.mean(np.maximum(r - 0.5, 0.0))),
                      (J[act, _I["rms_last"]].sum(axis=0) / SUCCESS_TOL / len(r)) if act.any()
                      else np.zeros(N_THETA))
    return out


class GradientAL:
    """Augmented Lagrangian ``log f + sum_i psi(g_i; lam_i, mu)``, minimised by Adam.

    ``psi(g; l, mu) = (max(0, l + mu g)^2 - l^2) / (2 mu)``; after every step the
    multipliers follow the true-sign constraint values, ``l <- max(0, l + mu g)``. The
    slopes come from ``estimator`` (:attr:`ESTIMATORS`; "fd": central differences of the
    true-sign values, docs/tuning.md section 5); with a ``budget``, ``lr_final`` and
    ``mu_final`` schedule the step size (:meth:`rate`) and the penalty (:meth:`penalty`).
    """

    name = "gradient"
    CONSTRAINTS = ("tau", "chattering", "lam", "success")

    ESTIMATORS = ("tanh", "mixed", "smooth", "fd")

    def __init__(self, theta0, *, lr=0.05, mu=10.0, clip=1.0, seed=0, estimator="tanh",
                 directions=8, sigma=0.1, fixed=FIXED, lr_final=None, budget=None, spent0=0.0,
                 mu_final=None):
        if estimator not in self.ESTIMATORS:
            raise ValueError(f"estimator = {estimator!r} is invalid: must be one of "
                             f"{', '.join(self.ESTIMATORS)}")
        self.estimator, self.directions, self.sigma = estimator, int(directions), float(sigma)
        self.free = np.array([i for i in range(N_THETA) if i not in set(fixed)])
        self.rng = np.random.default_rng(seed)
        self.theta = np.asarray(theta0, float).copy()
        self.lr, self.clip = float(lr), float(clip)
        self.lr_final = None if lr_final is None else float(lr_final)
        self.budget, self.spent0 = budget, float(spent0)
        self.tx = self._transform()
        self.opt_state = self.tx.init(self.theta)
        self.mu = float(mu)
        self.mu_final = None if mu_final is None else float(mu_final)
        self.lam = {c: 0.0 for c in self.CONSTRAINTS}
        self.it = 0
        self.skipped = 0
        self.iterates = []

    def _transform(self):
        import optax

        return optax.chain(optax.clip_by_global_norm(self.clip), optax.scale_by_adam())

    def _progress(self, spent: float) -> float | None:
        """The share of the budget spent (from ``spent0``, where a hybrid's gradient phase
        begins), or None without a budget."""
        if not self.budget or self.budget <= self.spent0:
            return None
        return min(1.0, max(0.0, (spent - self.spent0) / (self.budget - self.spent0)))

    def rate(self, spent: float) -> float:
        """Adam's step size after ``spent`` rollouts: ``lr``, or with ``lr_final`` a cosine
        from ``lr`` to ``lr_final`` over the budget."""
        f = self._progress(spent)
        if self.lr_final is None or f is None:
            return self.lr
        return self.lr_final + 0.5 * (self.lr - self.lr_final) * (1.0 + math.cos(math.pi * f))

    #: the share of the budget after which the penalty ramps to ``mu_final``
    MU_RAMP_FROM = 0.7

    def penalty(self, spent: float) -> float:
        """The augmented Lagrangian's ``mu`` after ``spent`` rollouts: ``mu``, or with
        ``mu_final`` ``mu`` up to :attr:`MU_RAMP_FROM` of the budget and then a geometric
        ramp to ``mu_final`` at its end (soft while the search moves far, so that the
        multipliers do not overshoot on a noisy tail; stiff at the end, so that it ends
        feasible)."""
        f = self._progress(spent)
        if self.mu_final is None or f is None:
            return self.mu
        r = max(0.0, (f - self.MU_RAMP_FROM) / (1.0 - self.MU_RAMP_FROM))
        return self.mu * (self.mu_final / self.mu) ** r

    def rescale(self, budget: float):
        """A wall-clock budget's rollout equivalent (:func:`run`): the step-size and penalty
        schedules follow it."""
        self.budget = float(budget)

    # A checkpoint holds plain state only: the optax transform is a chain of closures
    # (it cannot be pickled), so it is rebuilt from (lr, clip) on load, and the optimiser
    # state is kept as its numpy leaves and put back into the structure of a fresh init.
    def __getstate__(self):
        import jax

        st = {k: v for k, v in self.__dict__.items() if k not in ("tx", "opt_state")}
        st["opt_leaves"] = [np.asarray(x) for x in jax.tree_util.tree_leaves(self.opt_state)]
        return st

    def __setstate__(self, state):
        import jax

        state = {"lr_final": None, "budget": None, "spent0": 0.0, "mu_final": None,
                 **state}  # older checkpoints
        leaves = state.pop("opt_leaves")
        self.__dict__.update(state)
        self.tx = self._transform()
        tree = jax.tree_util.tree_structure(self.tx.init(self.theta))
        if tree.num_leaves != len(leaves):
            raise ValueError(f"optimiser state has {len(leaves)} arrays: this optax "
                             f"version's Adam state has {tree.num_leaves}")
        self.opt_state = jax.tree_util.tree_unflatten(tree, [jax.numpy.asarray(x) for x in leaves])

    def center(self):
        return self.theta

    def finalists(self, k: int) -> list:
        """The current iterate and the average of the last ``k`` iterates."""
        return [self.theta] + ([np.mean(self.iterates[-k:], axis=0)] if self.iterates else [])

    def step(self, ctx: Context) -> list[Candidate]:
        part = self.it % len(ctx.parts)
        if self.estimator == "fd":
            cands, parts = self._central(ctx, part)
            return self._update(cands, parts, ctx.spent)
        if self.estimator == "smooth":
            val = ctx.values(self.theta[None], part)[0]
            jac = np.zeros((len(val), len(TERMS), N_THETA))
        else:
            val, jac = ctx.grads(self.theta, part)
        rat, key = ctx.score(val, part, ctx.extras(self.theta[None], part)[0])
        cand = Candidate(self.theta.copy(), rat, key, ctx.spent, self.name, part)
        parts = batch_gradients(val, jac, ctx.ref[part], ctx.goals)
        if parts and self.estimator != "tanh":
            parts = self._smoothed(ctx, part, parts)
        return self._update([cand], parts, ctx.spent)

    def _update(self, cands: list, parts: dict, spent: float) -> list[Candidate]:
        """One Adam step on the augmented Lagrangian from the values and slopes ``parts``
        (:func:`batch_gradients`' format); ``cands``: the step's scored candidates;
        ``spent``: the rollouts spent so far (the step size's schedule)."""
        self.it += 1
        if not parts:
            self.skipped += 1
            return cands
        g = parts["itae"][1].copy()
        mu = self.penalty(spent)
        for c in self.CONSTRAINTS:
            gc, dgc = parts[c]
            force = max(0.0, self.lam[c] + mu * gc)
            g += force * dgc
            self.lam[c] = force
        if not np.all(np.isfinite(g)):
            self.skipped += 1
            return cands
        upd, self.opt_state = self.tx.update(g, self.opt_state, self.theta)
        self.theta = self.theta - self.rate(spent) * np.asarray(upd, float)
        self.iterates.append(self.theta.copy())
        return cands

    def _central(self, ctx, part) -> tuple[list, dict]:
        """Central differences of the true-sign values along each searched entry (step
        ``sigma`` in theta units) on the step's minibatch, common scenarios: 1 + 2 x
        (searched entries) candidates, every one scored and kept as a candidate of the
        search. The slope of a batch statistic at the scale the tuner moves, with the true
        sign (docs/tuning.md section 5: the smoothed rollout is another system for the
        chattering and torque terms)."""
        pts = np.concatenate([self.theta[None], axis_points(self.theta, self.free, self.sigma)])
        terms = np.concatenate([ctx.values(pts[i:i + ctx.population], part)
                                for i in range(0, len(pts), ctx.population)])
        extra = ctx.extras(pts, part)
        cands = []
        for j in range(len(pts)):
            rat, key = ctx.score(terms[j], part, extra[j])
            cands.append(Candidate(pts[j], rat, key, ctx.spent, self.name, part))
        vals = [batch_values(t, ctx.ref[part], ctx.goals) for t in terms]
        if not vals[0] or any(not v for v in vals[1:]):
            return cands, {}
        out = {}
        for k in vals[0]:
            g = np.zeros(N_THETA)
            for n, i in enumerate(self.free):
                g[i] = (vals[1 + 2 * n][k] - vals[2 + 2 * n][k]) / (2 * self.sigma)
            out[k] = (vals[0][k], g)
        return cands, out


    def _smoothed(self, ctx, part, parts) -> dict:
        """The constraint slopes (and with "smooth" the ITAE slope too) replaced by
        antithetic Gaussian smoothing of the true-sign values on the same minibatch
        (``directions`` pairs theta +- sigma u, u ~ N(0, I) over the searched entries):
        unbiased for the smoothed true-sign constraint, where the tanh slopes of chattering
        and torque have the wrong sign (docs/tuning.md section 5)."""
        u = self.rng.standard_normal((self.directions, len(self.free)))
        pts = []
        for d in u:
            for sg in (+1, -1):
                t = self.theta.copy()
                t[self.free] += sg * self.sigma * d
                pts.append(t)
        pts = np.stack(pts)
        terms = np.concatenate([ctx.values(pts[i:i + ctx.population], part)
                                for i in range(0, len(pts), ctx.population)])
        vals = [batch_values(t, ctx.ref[part], ctx.goals) for t in terms]
        names = [k for k in parts if k != "itae" or self.estimator == "smooth"]
        out = dict(parts)
        for k in names:
            f = np.array([v.get(k, np.nan) for v in vals])
            if not np.all(np.isfinite(f)):
                continue  # keep the pathwise slope where a perturbed point has no value
            diff = (f[0::2] - f[1::2]) / (2 * self.sigma)
            g = np.zeros(N_THETA)
            g[self.free] = diff @ u / self.directions
            out[k] = (parts[k][0], g)
        return out


def batch_values(val, ref: dict, goals: Goals) -> dict:
    """The values of :func:`batch_gradients` (log ITAE ratio and the constraints g <= 0)
    without slopes."""
    jac = np.zeros((len(val), len(TERMS), N_THETA))
    return {k: v for k, (v, _) in batch_gradients(val, jac, ref, goals).items()}


class Hybrid:
    """CMA-ES for ``split`` of the budget, then :class:`GradientAL` from its best point."""

    name = "hybrid"

    def __init__(self, theta0, *, budget, split=0.6, sigma0=0.3, population=10, seed=0,
                 lr=0.03, mu=10.0, estimator="tanh", directions=8, sigma=0.1, lr_final=None,
                 mu_final=None):
        self.cma = CMAES(theta0, sigma0=sigma0, population=population, seed=seed,
                         budget=split * budget)
        self.switch = split * budget
        self.grad = None
        self.best = None
        self.split = float(split)
        self.kw = dict(lr=lr, mu=mu, seed=seed, estimator=estimator, directions=directions,
                       sigma=sigma, lr_final=lr_final, mu_final=mu_final)
        self.budget = float(budget)

    def rescale(self, budget: float):
        """A wall-clock budget's rollout equivalent (:func:`run`): the switch to the
        gradient stays at ``split`` of it."""
        self.budget = float(budget)
        if self.grad is None:
            self.switch = self.split * float(budget)
            self.cma.rescale(self.switch)
        else:
            self.grad.rescale(budget)

    def center(self):
        return self.grad.center() if self.grad is not None else self.cma.center()

    def finalists(self, k: int) -> list:
        out = self.cma.finalists(k // 2)
        return out + (self.grad.finalists(k // 2) if self.grad is not None else [])

    def step(self, ctx: Context) -> list[Candidate]:
        if self.grad is None and ctx.spent < self.switch:
            out = self.cma.step(ctx)
            for c in out:
                if self.best is None or c.key < self.best.key:
                    self.best = c
            return out
        if self.grad is None:
            start = self.best.theta if self.best is not None else self.cma.center()
            self.grad = GradientAL(start, budget=self.budget, spent0=ctx.spent, **self.kw)
        out = self.grad.step(ctx)
        for c in out:
            c.method = "hybrid-gradient"
        return out


def make_method(name: str, theta0, *, budget: float, population: int, seed: int, **kw):
    """A search method by name (see :data:`METHODS`)."""
    if name == "cmaes":
        return CMAES(theta0, population=population, seed=seed, budget=budget, **kw)
    if name == "random":
        return RandomSearch(theta0, population=population, seed=seed, **kw)
    if name == "gradient":
        return GradientAL(theta0, seed=seed, budget=budget, **kw)
    if name == "hybrid":
        return Hybrid(theta0, budget=budget, population=population, seed=seed, **kw)
    raise ValueError(f"method = {name!r} is invalid: must be one of {', '.join(METHODS)}")


@dataclasses.dataclass
class SearchResult:
    theta: np.ndarray
    ratios: dict  # on the whole training set
    key: tuple
    history: list  # one dict per scored candidate
    spent: float
    wall_s: float
    finalists: list
    #: rollouts spent by the search steps (``spent`` adds the selection's re-scoring), and
    #: the rollouts spent before the last step began (a step is never cut: the last one may
    #: end past the budget)
    search_spent: float = 0.0
    last_step_from: float = 0.0


def _record(c: Candidate) -> dict:
    return {"spent": c.spent, "wall_s": getattr(c, "wall", 0.0), "method": c.method,
            "part": c.part, "feasible": c.key[0] == 0, "score": c.key[1], "ratios": c.ratios,
            "theta": [float(x) for x in c.theta]}


#: how the finalists are chosen (TuneConfig.select_rule)
SELECT_RULES = ("margins", "goals")


def goal_violation(rat: dict, goals: Goals, share: float = 0.5) -> float:
    """The violation of ``rat`` at the goals tightened by ``share`` of the training
    margins (the start check held to the torque limit so tightened, the success rate as
    counted in training)."""
    m = goals.margins()
    g0 = Goals(**{**goals.to_dict(), "tau_margin": share * m["tau"],
                  "chattering_margin": share * m["chattering"], "lam_margin": share * m["lam"]})
    r0 = dict(rat)
    if "start_tau" in rat:
        r0["tau"] = max(rat.get("tau_main", rat["tau"]), rat["start_tau"])
    return violation(r0, g0)


def selection_key(rat: dict, key: tuple, goals: Goals, rule: str = "margins") -> tuple:
    """The order of the finalists. "margins": feasibility-first at the training limits
    (``key``). "goals": the same, then the finalists feasible with half the training
    margins (the validation set is unseen and larger than a minibatch) by their
    objective, then the rest by violation: when no finalist holds the full margins on the
    validation set, the least violation alone picks by the last digits of a tail ratio and
    can take the worst ITAE of them (measured, docs/tuning.md section 9)."""
    if rule == "margins" or key[0] == 0:
        return (0,) + tuple(key) if rule == "goals" else tuple(key)
    if goal_violation(rat, goals) == 0:
        f = rat.get("objective", rat["itae"])
        return (1, 0, f if math.isfinite(f) else math.inf)
    return (2,) + tuple(key)


def select(ctx: Context, candidates: list, extra, n_final: int) -> tuple:
    """Re-score the best ``n_final`` distinct candidates (by their minibatch rank) and the
    method's own ``extra`` points (e.g. CMA-ES means) on the whole training set; (theta,
    ratios, key, finalists) of the best by :func:`selection_key` (``ctx.select_rule``)."""
    ranked = sorted(candidates, key=lambda c: c.key)
    picks, seen = [], set()
    for c in ranked:
        k = tuple(np.round(c.theta, 12))
        if k not in seen:
            seen.add(k)
            picks.append(c.theta)
        if len(picks) >= n_final:
            break
    picks += [np.asarray(x, float) for x in extra]
    thetas = np.stack(picks)
    final = []
    for lo in range(0, len(thetas), ctx.population):
        final += ctx.rescore(thetas[lo:lo + ctx.population])
    rule = getattr(ctx, "select_rule", "margins")
    best = min(range(len(thetas)),
               key=lambda i: selection_key(final[i][0], final[i][1], ctx.goals, rule))
    finalists = [{"theta": [float(x) for x in thetas[i]], "ratios": final[i][0],
                  "feasible": final[i][1][0] == 0, "score": final[i][1][1],
                  "source": "candidate" if i < len(thetas) - len(extra) else "method"}
                 for i in range(len(thetas))]
    return thetas[best], final[best][0], final[best][1], finalists


def run(method, ctx: Context, budget: float, *, n_final: int | None = None,
        progress=None, candidates: list | None = None, after_step=None,
        time_budget: float | None = None, clock=None) -> SearchResult:
    """Step ``method`` until ``budget`` rollouts are spent, or ``time_budget`` seconds of
    search have passed (whichever comes first), then :func:`select`.

    ``candidates``: the list the scored candidates are appended to (a resumed run passes the
    restored one). ``after_step()`` runs after every step (the tuner checkpoints there),
    before ``progress(spent, budget, best, elapsed_s)``. ``clock()``: the search seconds so
    far (default: since this call; a resumed run passes one that adds the time before the
    interruption). With a ``time_budget`` the methods' budget-dependent schedules (CMA-ES's
    epsilon, the hybrid's switch) follow the rollouts the time buys at the rate so far, and
    the run is no longer the same bit for bit from one machine or load to another.
    """
    t0 = time.perf_counter()
    clock = clock or (lambda: time.perf_counter() - t0)
    cands = [] if candidates is None else candidates
    best = min(cands, key=lambda c: c.key) if cands else None
    last_from = ctx.spent

    def more() -> bool:
        return ctx.spent < budget and (time_budget is None or clock() < time_budget)

    while more():
        last_from = ctx.spent
        out = method.step(ctx)
        now = clock()
        for c in out:
            c.wall = now
        cands += out
        for c in out:
            if best is None or c.key < best.key:
                best = c
        if time_budget is not None and now > 0 and hasattr(method, "rescale"):
            method.rescale(min(float(budget), ctx.spent * time_budget / now))
        if after_step:
            after_step()
        if progress:
            progress(ctx.spent, budget, best, time.perf_counter() - t0)
    n_final = ctx.population if n_final is None else n_final
    search_spent = ctx.spent
    theta, rat, key, finalists = select(ctx, cands, method.finalists(n_final), n_final)
    return SearchResult(theta=theta, ratios=rat, key=key, history=[_record(c) for c in cands],
                        spent=ctx.spent, wall_s=time.perf_counter() - t0, finalists=finalists,
                        search_spent=search_spent, last_step_from=last_from)


__all__ = ["GRAD_COST", "METHODS", "Context", "Candidate", "CMAES", "RandomSearch",
           "GradientAL", "Hybrid", "make_method", "batch_gradients", "axis_points", "select", "run",
           "SearchResult", "SELECT_RULES", "selection_key", "goal_violation"]
