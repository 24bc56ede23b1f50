"""Equal-budget comparison of the search methods over seeds (``tuning.compare_methods``).

For each seed the methods share the training set, the delta estimate and the paper's
reference (common random numbers), and each gets the same rollout budget (a gradient
rollout counts ``tuning.search.GRAD_COST``). Every result is then scored on the same
held-out scenarios with the true sign in float64, against the paper's gains on them; the
summary gives per method the median, min and max of the held-out ITAE ratio, how many runs
meet all five goals, and the wall time. ``python -m benchmarks.run --only tuning`` calls it.
"""

from __future__ import annotations

import dataclasses
import os
import time

import numpy as np

from . import search
from .config import TuneConfig, quick_config
from .engine import RolloutSettings, population_metrics
from .gainsfile import load_document
from .params import THETA_NAMES
from .problem import Goals, goal_met, statistics
from .report import holdout_ratios

PROFILES = {
    # CI smoke: tiny horizons and sets, one seed (it checks the harness, not the spread)
    "smoke": dict(seeds=(0,), methods=("cmaes", "random", "gradient", "hybrid"),
                  config=dict(budget=2 * 4 * 16)),
    "quick": dict(seeds=(0, 1, 2), methods=("cmaes", "random", "hybrid", "gradient"),
                  config=dict(budget=8960, train_set=128, minibatch=128), holdout=256),
    "full": dict(seeds=(0, 1, 2, 3, 4), methods=("cmaes", "hybrid", "gradient", "random"),
                 config={}, holdout=512),
}


def _median(xs):
    xs = [x for x in xs]
    return float(np.median(xs)) if xs else float("nan")


def compare_methods(profile: str = "quick", *, seeds=None, methods=None, log=None,
                    devices=None, partial=None, from_runs=None, **config_over) -> dict:
    """Run each method on each seed with one budget; JSON-able summary (see module doc).

    ``partial``: a JSON path rewritten after every run with the training results so far
    (long comparisons keep what they did if interrupted). ``from_runs``: ``{method: [out
    directories of python -m tuning.optimize]}`` scored alongside instead of re-run."""
    from .tuner import Tuner, sample_batch
    from .params import from_gains
    import spacejax as sj

    if profile not in PROFILES:
        raise ValueError(f"profile = {profile!r} is invalid: must be one of {', '.join(PROFILES)}")
    prof = PROFILES[profile]
    seeds = tuple(prof["seeds"] if seeds is None else seeds)
    methods = tuple(prof["methods"] if methods is None else methods)
    log = log or (lambda m: None)
    base = quick_config if profile == "smoke" else TuneConfig
    runs = {m: [] for m in methods}
    results = []
    for m, dirs in (from_runs or {}).items():
        # results of earlier runs of the same settings (e.g. the default runs, whose CMA-ES
        # is exactly this comparison's: same training set, budget and arithmetic)
        runs.setdefault(m, [])
        for d in dirs:
            doc = load_document(os.path.join(d, "tuned_gains.json"))
            theta = np.array([doc["theta"][n] for n in THETA_NAMES])
            tr = doc["training"]
            res = search.SearchResult(theta=theta, ratios=tr["ratios"],
                                      key=(0 if tr["feasible"] else 1, 0.0), history=[],
                                      spent=tr["spent_rollouts"],
                                      wall_s=doc["timing"]["search_s"], finalists=[])
            results.append((m, doc["seeds"]["train"], theta,
                            np.asarray(doc["constraint"]["delta"]), res, res.wall_s))
    for seed in seeds:
        cfg = base(seed=seed, **{**prof["config"], **config_over})
        tuner = Tuner(cfg, log=log, devices=devices)
        tuner.setup()  # training set, delta and reference, shared by the methods
        ctx = tuner.ctx
        for m in methods:
            ctx.spent = 0.0
            method = dataclasses.replace(cfg, method=m)
            tuner.config = method
            tuner.method = tuner._make_method(ctx.theta0)
            t0 = time.perf_counter()
            res = search.run(tuner.method, ctx, cfg.budget, n_final=cfg.finalists)
            wall = time.perf_counter() - t0
            log(f"seed {seed} {m}: training ITAE {res.ratios['itae']:.3f} "
                f"feasible {res.key[0] == 0} in {wall:.0f} s")
            results.append((m, seed, res.theta, ctx.delta, res, wall))
            if partial:
                from spacejax.io import write_json

                write_json(partial, [{"method": r[0], "seed": r[1], "theta": r[2],
                                      "delta": r[3], "train": r[4].ratios,
                                      "train_feasible": r[4].key[0] == 0, "wall_s": r[5]}
                                     for r in results])
    # one held-out set for every result (the first seed's held-out seed), float64, true sign
    cfg0 = base(seed=seeds[0], **{**prof["config"], **config_over})
    n_ho = prof.get("holdout", cfg0.holdout)
    ho = sample_batch(cfg0, cfg0.holdout_seed, n_ho)
    goals = Goals(**cfg0.goals)
    settings = RolloutSettings(t_final=float(cfg0.t_final), dt=float(cfg0.dt), dtype="float64",
                               lam_bounds=tuple(cfg0.lam_bounds))
    log(f"scoring {len(results)} results on {n_ho} held-out scenarios ...")
    for m, seed, theta, delta, res, wall in results:
        paper = from_gains(sj.paper_gains(), delta).theta
        terms = population_metrics(np.stack([theta, paper]), ho, delta, settings,
                                   devices=devices)
        rat = holdout_ratios(statistics(terms[0], goals), statistics(terms[1], goals))
        met = goal_met(rat, goals)
        runs[m].append({"seed": seed, "train": res.ratios, "train_feasible": res.key[0] == 0,
                        "holdout": rat, "goals_met": met, "all_met": all(met.values()),
                        "wall_s": wall, "spent": res.spent,
                        "theta": [float(x) for x in theta]})
    summary = {}
    for m, rs in runs.items():
        it = [r["holdout"]["itae"] for r in rs]
        summary[m] = {"median_itae": _median(it), "min_itae": float(np.min(it)),
                      "max_itae": float(np.max(it)),
                      "all_goals_met": int(sum(r["all_met"] for r in rs)), "n": len(rs),
                      "median_wall_s": _median([r["wall_s"] for r in rs])}
    return {"profile": profile, "budget": cfg0.budget, "grad_cost": search.GRAD_COST,
            "seeds": list(seeds), "holdout": {"n": n_ho, "seed": cfg0.holdout_seed},
            "summary": summary, "runs": runs}


__all__ = ["compare_methods", "PROFILES"]
