"""The tuning run: setup (delta, training set, reference), the search loop with checkpoints,
and resume.

A run is deterministic given its config: the training scenarios come from fixed seeds,
every value call has one shape, the budget is counted in rollouts (not seconds) and the
CLI asks XLA for FMA-free code, so the result does not depend on the number of host
devices, and an interrupted and resumed run ends exactly where an uninterrupted one does.
"""

from __future__ import annotations

import os
import pickle
import time

import numpy as np

import spacejax as sj
from spacejax.io import atomic_write

from . import search
from .config import DELTA_SEED_OFFSET, STRESS_SEED_OFFSET, TuneConfig
from .engine import RolloutSettings
from .params import check_delta, from_gains


def sample_batch(config: TuneConfig, seed: int, n: int):
    """n scenarios of the config's distribution, each with its controller initial state
    (``Scenarios.lam_hat0``, ``Scenarios.v0``): ``python -m spacejax.sweep --seed SEED
    --lam-hat0 LO,HI --v0 V0`` with the same distribution flags draws the same ones."""
    from spacejax.sweep import sample_scenarios

    return sample_scenarios(seed, n, config.distribution()).numpy()


def training_set(config: TuneConfig, kind: str = "train"):
    """(scenarios, mixture component of each) of the training set (``kind="train"``:
    ``train_set`` scenarios) or the validation mixture (``"select"``: ``select_set``) of a
    config: with ``mixture`` > 0 every minibatch
    holds that share of the shifted distributions of :data:`tuning.robustness.FAMILY`
    (seeds of their own, never the family's), else the training distribution alone (the
    validation set then draws it from ``seed + SELECT_SEED_OFFSET``)."""
    from .robustness import base_fields, mixture

    c = config
    if kind == "start":
        return start_set(c)
    n = c.train_set if kind == "train" else c.select_set
    seeds = c.mixture_seeds(kind)
    if not c.mixture:
        return sample_batch(c, seeds[0], n), np.zeros(n, int)
    sc, comp = mixture(c.distribution(), seeds, n, c.minibatch, c.mixture,
                       base=base_fields(c), t_final=float(c.t_final))
    return sc, constraint_groups(c, comp)


def stress_set(config: TuneConfig, kind: str = "train"):
    """The stress scenarios (:data:`tuning.robustness.STRESS`): ``stress_set`` per
    minibatch of the training set (``kind="train"``) or of the validation mixture
    (``"select"``; None without one: the finalists then meet the training stress set)."""
    from .robustness import STRESS, base_fields

    c = config
    n = c.train_set if kind == "train" else c.select_set
    if not c.stress_set or not n:
        return None
    return STRESS.sample(c.stress_set * (n // c.minibatch), base=base_fields(c),
                         t_final=float(c.t_final),
                         seed=c.seed + STRESS_SEED_OFFSET + (kind != "train"))


def start_set(config: TuneConfig):
    """(scenarios, component) of the start-transient check: half of ``start_set`` from the
    training distribution (component 0), half from the ``initial`` member of
    :data:`tuning.robustness.FAMILY` (component 1), seeds of their own. The start
    transient is where the controller's initial state acts; what the other members shift
    (faults, onsets, payload, references) acts later and is held by the minibatches."""
    from .robustness import NAMES, base_fields, concat, family
    from spacejax.sweep import sample_scenarios

    c = config
    seeds = c.mixture_seeds("start")
    half = c.start_set // 2
    init = family(["initial"])[0]
    own = sample_scenarios(seeds[0], c.start_set - half, c.distribution()).numpy()
    mem = sample_scenarios(seeds[1 + NAMES.index("initial")], half,
                           init.distribution(base_fields(c), float(c.t_final))).numpy()
    return concat([own, mem]), np.repeat([0, 1], [c.start_set - half, half])


def constraint_groups(config: TuneConfig, comp) -> np.ndarray:
    """The mixture components the ratio constraints hold on (``TuneConfig.components``)."""
    comp = np.asarray(comp, int)
    if config.components == "base-shifted":
        return (comp > 0).astype(int)
    own = {"base-initial-shifted": "initial", "base-faults-shifted": "faults"}
    if config.components in own:  # one member on its own (group 2), the rest together (1)
        from .robustness import NAMES

        alone = NAMES.index(own[config.components]) + 1
        return np.where(comp == 0, 0, np.where(comp == alone, 2, 1))
    if config.components == "pooled":
        return np.zeros_like(comp)
    return comp


def mixture_text(config: TuneConfig) -> str:
    from .robustness import FAMILY, mixture_counts

    nb, per = mixture_counts(config.minibatch, config.mixture, len(FAMILY))
    return (f"each minibatch {nb} of the training distribution and {per} of each of "
            + ", ".join(m.name for m in FAMILY))


class CheckpointError(ValueError):
    """A checkpoint file that cannot be read back (the message names it)."""


class Tuner:
    """One tuning run. ``out``: checkpoint directory (None: nothing is written)."""

    STATE = "state.pkl"

    def __init__(self, config: TuneConfig, out: str | None = None, *, log=None,
                 devices: int | None = None):
        self.config, self.out = config, out
        self.log = log or (lambda msg: None)
        self.devices = devices
        self.ctx = None
        self.method = None
        self.candidates: list = []
        self.delta_info: dict = {}
        self.timing = {"setup_s": 0.0, "search_s": 0.0}
        self.result = None

    # -- setup --------------------------------------------------------------------------
    def settings(self) -> RolloutSettings:
        c = self.config
        return RolloutSettings(t_final=float(c.t_final), dt=float(c.dt), dtype=c.dtype,
                               lam_bounds=tuple(float(x) for x in c.lam_bounds))

    def _delta(self):
        c = self.config
        if c.delta is not None:
            self.delta_info = {"delta": list(c.delta), "method": "given"}
            return check_delta(c.delta)
        from .delta import estimate_delta
        from spacejax.sweep import sample_scenarios

        self.log(f"estimating delta from {c.delta_scenarios} rollouts ...")
        sc = sample_scenarios(c.seed + DELTA_SEED_OFFSET, c.delta_scenarios, c.distribution())
        est = estimate_delta(sc, sj.smftc(sj.paper_gains()), t_final=c.t_final, dt=c.dt,
                             dtype="float64")
        self.delta_info = est.to_dict()
        return est.delta

    def setup(self):
        c = self.config
        t0 = time.perf_counter()
        delta = self._delta()
        init = from_gains(sj.paper_gains(), delta)
        self.init_note = init.note
        train, comp = training_set(c)
        select, sel_comp = training_set(c, "select") if c.select_set else (None, None)
        start, start_comp = training_set(c, "start") if c.start_set else (None, None)
        self.log(f"training set: {c.train_set} scenarios in minibatches of {c.minibatch}"
                 + (f" ({mixture_text(c)})" if c.mixture else "")
                 + (f"; validation mixture of {c.select_set}" if select is not None else "")
                 + (f"; start-transient set of {c.start_set} ({c.start_horizon:g} s)"
                    if start is not None else "")
                 + (f"; {c.stress_set} stress scenarios per minibatch" if c.stress_set else "")
                 + "; reference (paper gains) ...")
        self.ctx = search.Context(train, delta, init.theta, self.settings(), c.goals_(),
                                  minibatch=c.minibatch, population=c.population,
                                  devices=self.devices, log=self.log, objective=c.objective,
                                  group_min=c.group_min, select=select, components=comp,
                                  select_components=sel_comp, member_margin=c.member_margin,
                                  component_groups=c.component_groups,
                                  start=start, start_components=start_comp,
                                  start_settings=self.start_settings(),
                                  start_margin=c.start_margin, stress=stress_set(c),
                                  select_stress=stress_set(c, "select"),
                                  stress_success=c.stress_success, select_rule=c.select_rule)
        x0 = init.theta
        if c.start != "paper":  # the search starts there; the ratios stay against the paper's
            st = from_gains(c.start_gains(), delta)
            x0 = st.theta
            self.log(f"the search starts from {c.start}" + (f" ({st.note})" if st.note else ""))
        self.method = self._make_method(x0)
        self.timing["setup_s"] = time.perf_counter() - t0

    def _make_method(self, theta0):
        c = self.config
        est = dict(estimator=c.grad_estimator, directions=c.directions, sigma=c.smooth_sigma)
        kw = {"cmaes": dict(sigma0=c.sigma0), "random": {},
              "gradient": dict(lr=c.lr, mu=c.mu, lr_final=c.lr_final, mu_final=c.mu_final,
                               **est),
              "hybrid": dict(split=c.split, sigma0=c.sigma0, lr=c.lr, mu=c.mu,
                             lr_final=c.lr_final, mu_final=c.mu_final, **est)}[c.method]
        return search.make_method(c.method, theta0, budget=c.budget, population=c.population,
                                  seed=c.seed, **kw)

    def start_settings(self) -> RolloutSettings:
        """The training settings over the start-transient horizon."""
        import dataclasses

        return dataclasses.replace(self.settings(), t_final=float(self.config.start_horizon))

    @property
    def delta(self) -> np.ndarray:
        return self.ctx.delta

    # -- checkpoints ----------------------------------------------------------------------
    def save(self):
        if self.out is None:
            return
        blob = pickle.dumps({"method": self.method, "spent": self.ctx.spent,
                             "candidates": self.candidates, "delta_info": self.delta_info,
                             "timing": self.timing})
        def write(tmp):
            with open(tmp, "wb") as fh:
                fh.write(blob)

        atomic_write(os.path.join(self.out, self.STATE), write)

    def load(self):
        """Restore the search state of ``out`` (after :meth:`setup`)."""
        path = os.path.join(self.out, self.STATE)
        try:
            with open(path, "rb") as fh:
                st = pickle.load(fh)
            method, spent, cands = st["method"], float(st["spent"]), list(st["candidates"])
        except FileNotFoundError:
            raise CheckpointError(f"checkpoint {path} is missing: start without --resume") from None
        except Exception as e:  # truncated or foreign file
            raise CheckpointError(f"checkpoint {path} is unreadable ({type(e).__name__}): "
                                  f"delete the directory or start again with --force") from None
        self.method, self.ctx.spent, self.candidates = method, spent, cands
        self.delta_info = st.get("delta_info", self.delta_info)
        self.timing.update(st.get("timing", {}))

    # -- the loop -------------------------------------------------------------------------
    def run(self, progress=None):
        """:func:`tuning.search.run` to the budget, checkpointing after every step."""
        c = self.config
        last = [time.perf_counter()]

        def after_step():
            now = time.perf_counter()
            self.timing["search_s"] += now - last[0]
            last[0] = now
            self.save()

        shown = None if progress is None else (
            lambda spent, budget, best, _: progress(spent, budget, best, self.timing["search_s"]))
        res = search.run(self.method, self.ctx, c.budget, n_final=c.finalists,
                         candidates=self.candidates, after_step=after_step, progress=shown,
                         time_budget=c.time_budget,
                         clock=lambda: self.timing["search_s"] + time.perf_counter() - last[0])
        self.timing["select_s"] = time.perf_counter() - last[0]
        self.result = {"theta": res.theta, "ratios": res.ratios, "feasible": res.key[0] == 0,
                       "finalists": res.finalists,
                       "spent": {"budget": c.budget, "time_budget_s": c.time_budget,
                                 "search": res.search_spent,
                                 "last_step_from": res.last_step_from,
                                 "selection": res.spent - res.search_spent,
                                 "total": res.spent}}
        return self.result

    def history(self) -> list:
        return [search._record(x) for x in self.candidates]


__all__ = ["Tuner", "sample_batch", "CheckpointError"]
