"""Equal-budget comparison of the search methods over seeds (``tuning.compare_methods``).

For each seed the methods share the training set, the delta estimate and the paper's
reference (common random numbers), and each gets the same rollout budget (a gradient
rollout counts ``tuning.search.GRAD_COST``), or with ``time_budget`` the same seconds of
search (the ``wallclock`` profile: every function each method calls is compiled by an
untimed warm-up step first, so compilation counts as zero for every method alike). Every result is then scored on the same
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
from .config import MAX_BUDGET, TuneConfig, _pos, quick_config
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
    # issue 27, part 3: the default run's search time (about 60 s on 2 cores) for every
    # method, ten seeds, one common held-out set of 1000; the incumbents every 10 s scored
    # on all of it for the time to target (256 could not resolve the 99.5 % success goal)
    "wallclock": dict(seeds=tuple(range(10)), methods=("cmaes", "gradient", "hybrid", "random"),
                      config={}, holdout=1000, time_budget=60.0, trace_n=1000,
                      trace_every=10.0),
}


def method_config(cfg: TuneConfig, method: str) -> TuneConfig:
    """``cfg`` for ``method`` with the method's own defaults (:meth:`TuneConfig.for_method`:
    the gradient's estimator, step sizes and population) where ``cfg`` has the plain
    defaults; the budget stays ``cfg``'s (equal rollouts), as does anything the comparison
    set."""
    from .config import GRADIENT_PRESET

    if method != "gradient":
        return dataclasses.replace(cfg, method=method)
    plain = TuneConfig()
    own = {k: v for k, v in GRADIENT_PRESET.items()
           if k != "budget" and getattr(cfg, k) == getattr(plain, k)}
    return dataclasses.replace(cfg, method=method, **own)


def incumbents(history: list, times) -> list:
    """The index into ``history`` (records of :func:`tuning.search._record`, with their
    ``wall_s``) of the best candidate so far, by the search's own order (feasible first,
    then the score), at each of ``times``; None before the first candidate."""
    out, best, i = [], None, 0
    order = sorted(range(len(history)), key=lambda k: history[k]["wall_s"])
    for t in times:
        while i < len(order) and history[order[i]]["wall_s"] <= t:
            r = history[order[i]]
            key = (not r["feasible"], r["score"])
            if best is None or key < best[0]:
                best = (key, order[i])
            i += 1
        out.append(None if best is None else best[1])
    return out


def time_to_target(trace: list, target: float):
    """The first time of ``trace`` ([(t, ratios, all goals met)]) at which the incumbent met
    all five goals with an ITAE ratio <= ``target``; None if it never did."""
    for t, rat, met in trace:
        if met and rat["itae"] <= target:
            return t
    return None


def _median(xs):
    xs = [x for x in xs]
    return float(np.median(xs)) if xs else float("nan")


def compare_methods(profile: str = "quick", *, seeds=None, methods=None, log=None,
                    devices=None, partial=None, from_runs=None, time_budget=None,
                    trace_n=None, trace_every=None, **config_over) -> dict:
    """Run each method on each seed with one budget; JSON-able summary (see module doc).

    ``partial``: a JSON path rewritten after every run with the training results so far
    (long comparisons keep what they did if interrupted). ``from_runs``: ``{method: [out
    directories of python -m tuning.optimize]}`` scored alongside instead of re-run.
    ``time_budget``: seconds of search per run instead of the rollout budget (default: the
    profile's); with ``trace_n`` > 0 the incumbent of every run at every ``trace_every``
    seconds is scored on the first ``trace_n`` held-out scenarios (the training dtype), and
    the summary gives the time at which it first met all five goals with an ITAE ratio at
    or below CMA-ES's median final one."""
    from .tuner import Tuner, sample_batch

    if profile not in PROFILES:
        raise ValueError(f"profile = {profile!r} is invalid: must be one of {', '.join(PROFILES)}")
    prof = PROFILES[profile]
    seeds = tuple(prof["seeds"] if seeds is None else seeds)
    methods = tuple(prof["methods"] if methods is None else methods)
    log = log or (lambda m: None)
    base = quick_config if profile == "smoke" else TuneConfig
    time_budget = prof.get("time_budget") if time_budget is None else time_budget
    trace_n = int(prof.get("trace_n", 0) if trace_n is None else trace_n)
    trace_every = float(prof.get("trace_every", 10.0) if trace_every is None else trace_every)
    if time_budget is not None:
        _pos("time_budget", time_budget)
    if trace_n < 0 or not (trace_every > 0 and np.isfinite(trace_every)):
        raise ValueError(f"trace_n = {trace_n!r}, trace_every = {trace_every!r} are invalid: "
                         f"trace_n must be >= 0 and trace_every a finite number > 0")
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
        if time_budget is not None and seed == seeds[0]:
            for m in methods:  # untimed warm-up: compile what every method calls
                tuner.config = method_config(cfg, m)
                ctx.population = tuner.config.population
                warm = tuner._make_method(ctx.theta0)
                warm.step(ctx)
                if m == "hybrid":  # its gradient part too
                    warm.switch = 0.0
                    warm.step(ctx)
                log(f"warm-up: {m} compiled")
        for m in methods:
            ctx.spent = 0.0
            method = method_config(cfg, m)
            tuner.config = method
            ctx.population = method.population  # the shape of its value calls
            tuner.method = tuner._make_method(ctx.theta0)
            t0 = time.perf_counter()
            if time_budget is None:
                res = search.run(tuner.method, ctx, method.budget, n_final=cfg.finalists)
            else:
                res = search.run(tuner.method, ctx, MAX_BUDGET, n_final=cfg.finalists,
                                 time_budget=float(time_budget))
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
    paper_stats = {}
    for m, seed, theta, delta, res, wall in results:
        terms = population_metrics(theta[None], ho, delta, settings, devices=devices)
        rat = holdout_ratios(statistics(terms[0], goals),
                             _paper_stats(paper_stats, ho, delta, settings, goals, devices))
        met = goal_met(rat, goals)
        runs[m].append({"seed": seed, "train": res.ratios, "train_feasible": res.key[0] == 0,
                        "holdout": rat, "goals_met": met, "all_met": all(met.values()),
                        "wall_s": wall, "spent": res.spent, "search_spent": res.search_spent,
                        "theta": [float(x) for x in theta]})
        if time_budget is not None and trace_n:
            runs[m][-1]["_history"] = res.history
            runs[m][-1]["_delta"] = np.asarray(delta, float)
    if time_budget is not None and trace_n:
        _trace(runs, ho, trace_n, float(time_budget), trace_every, goals, cfg0, devices, log)
    summary = {}
    target = _median([r["holdout"]["itae"] for r in runs.get("cmaes", [])])
    for m, rs in runs.items():
        it = [r["holdout"]["itae"] for r in rs]
        summary[m] = {"median_itae": _median(it), "min_itae": float(np.min(it)),
                      "max_itae": float(np.max(it)),
                      "all_goals_met": int(sum(r["all_met"] for r in rs)), "n": len(rs),
                      "median_wall_s": _median([r["wall_s"] for r in rs]),
                      "median_search_rollouts": _median([r.get("search_spent", r["spent"])
                                                         for r in rs])}
        if rs and "trace" in rs[0]:
            for r in rs:
                r["time_to_target_s"] = time_to_target(r["trace"], target)
            tt = [r["time_to_target_s"] for r in rs]
            summary[m]["reached_target"] = int(sum(t is not None for t in tt))
            summary[m]["median_time_to_target_s"] = _median([t for t in tt if t is not None])
    out = {"profile": profile, "budget": cfg0.budget, "grad_cost": search.GRAD_COST,
           "seeds": list(seeds), "holdout": {"n": n_ho, "seed": cfg0.holdout_seed},
           "summary": summary, "runs": runs}
    if time_budget is not None:
        out.update(time_budget_s=float(time_budget), budget=None,
                   trace={"n": trace_n, "every_s": trace_every, "target_itae": target,
                          "dtype": cfg0.dtype} if trace_n else None)
    return out


def _paper_stats(cache: dict, batch, delta, settings, goals, devices):
    """The paper's gains' statistics on ``batch`` for this ``delta`` (one per seed), computed
    once per cache."""
    from .params import from_gains
    import spacejax as sj

    key = tuple(np.asarray(delta, float))
    if key not in cache:
        paper = from_gains(sj.paper_gains(), delta).theta
        cache[key] = statistics(population_metrics(paper[None], batch, delta, settings,
                                                   devices=devices)[0], goals)
    return cache[key]


def _trace(runs, ho, n, time_budget, every, goals, cfg, devices, log):
    """Score every run's incumbent at every ``every`` seconds on the first ``n`` held-out
    scenarios (the training dtype): ``run["trace"] = [(t, ratios, all goals met)]``."""
    sub = ho.take(np.arange(min(n, len(ho))))
    settings = RolloutSettings(t_final=float(cfg.t_final), dt=float(cfg.dt), dtype=cfg.dtype,
                               lam_bounds=tuple(cfg.lam_bounds))
    times = list(np.arange(every, time_budget + 1e-9, every))
    ref = {}
    log(f"tracing the incumbents every {every:g} s on {len(sub)} held-out scenarios ...")
    for m, rs in runs.items():
        for r in rs:
            hist, delta = r.pop("_history"), r.pop("_delta")
            paper = _paper_stats(ref, sub, delta, settings, goals, devices)
            idx = incumbents(hist, times)
            uniq = sorted({i for i in idx if i is not None})
            scored = {}
            if uniq:
                th = np.stack([np.asarray(hist[i]["theta"], float) for i in uniq])
                terms = population_metrics(th, sub, delta, settings, devices=devices)
                for i, t in zip(uniq, terms):
                    rat = holdout_ratios(statistics(t, goals), paper)
                    scored[i] = (rat, all(goal_met(rat, goals).values()))
            r["trace"] = [(float(t), *scored[i]) for t, i in zip(times, idx) if i is not None]
            r["trace_theta"] = [hist[i]["theta"] for i in idx if i is not None]


__all__ = ["compare_methods", "PROFILES", "incumbents", "time_to_target", "method_config"]
