"""CMA-ES baseline on the same loss and the same budget of rollouts.

CMA-ES (the optional ``cmaes`` package: ``pip install 'spacejax[cma]'``) searches the same
unconstrained 8-vector theta as the gradient tuner (so eq. (32) holds for every candidate)
and minimises the same :class:`tuning.loss.Objective` (same weights, scales, tanh width
schedule, scenario distribution). Only loss values are used (no gradients): all candidates
of a generation are scored on the same fresh batch of ``batch`` scenarios (common random
numbers), and the width follows the gradient run's schedule as a function of the fraction
of the rollout budget spent.

Budget: one *rollout* is one simulated scenario, whether or not a gradient is propagated
through it; a gradient iteration on B scenarios spends B rollouts, a CMA-ES generation
spends popsize x batch. Wall times exclude compilation (each method is warmed up first) and
the held-out evaluations.

:func:`compare_methods` runs both and returns held-out loss against rollouts and wall time
(a JSON-able dict; ``benchmarks`` calls it with ``profile=...``).
"""

from __future__ import annotations

import math
import time

import numpy as np

from .loss import Objective


def _require_cmaes():
    try:
        import cmaes  # noqa: F401
    except ImportError as e:  # pragma: no cover - optional dependency
        raise ImportError("the CMA-ES baseline needs the optional 'cmaes' package "
                          "(pip install 'spacejax[cma]')") from e
    return cmaes


def run_cmaes(objective: Objective, theta0, batches, width, budget_rollouts: int, *,
              batch: int = 4, sigma0: float = 0.5, popsize: int | None = None, seed: int = 0,
              on_generation=None, log=None) -> dict:
    """Minimise ``objective`` from ``theta0`` with CMA-ES until ``budget_rollouts`` are spent.

    Args:
      batches: ``batches(g, n)`` -> Scenarios for generation ``g`` (n scenarios).
      width: ``width(fraction_of_budget)`` -> tanh width.
      batch: scenarios per candidate evaluation. sigma0: initial step (log-gains / logits).
      popsize: CMA-ES population (default 4 + 3 ln 8 = 10).
      on_generation: ``callback(record, mean_theta)`` after each generation.

    Returns {"theta": final mean, "best_theta", "history": [per-generation records]}.
    """
    cmaes = _require_cmaes()
    theta0 = np.asarray(theta0, float)
    opt = cmaes.CMA(mean=theta0.copy(), sigma=sigma0, seed=seed, population_size=popsize)
    pop = opt.population_size
    per_gen = pop * batch
    n_gen = max(1, budget_rollouts // per_gen)
    hist, used, wall = [], 0, 0.0
    best = (math.inf, theta0.copy())
    # warm-up (compilation) outside the clock and the budget
    objective.evaluate(theta0, batches(0, batch), width(0.0), grad=False)
    for g in range(n_gen):
        t0 = time.perf_counter()
        sc = batches(g, batch)
        w = width(used / max(budget_rollouts, 1))
        sols, vals = [], []
        for _ in range(pop):
            x = opt.ask()
            v = objective.evaluate(x, sc, w, grad=False).loss
            sols.append((x, v if math.isfinite(v) else 1e30))
            vals.append(v)
        opt.tell(sols)
        used += per_gen
        wall += time.perf_counter() - t0
        i = int(np.nanargmin(np.where(np.isfinite(vals), vals, np.nan))) if np.isfinite(vals).any() else 0
        if math.isfinite(vals[i]) and vals[i] < best[0]:
            best = (float(vals[i]), np.asarray(sols[i][0]).copy())
        rec = {"generation": g, "rollouts": used, "wall_s": wall, "width": w,
               "best_loss": float(np.nanmin(vals)) if np.isfinite(vals).any() else None,
               "mean_loss": float(np.nanmean(np.where(np.isfinite(vals), vals, np.nan)))
               if np.isfinite(vals).any() else None, "sigma": float(getattr(opt, "_sigma", float("nan")))}
        hist.append(rec)
        if log:
            log(f"CMA-ES gen {g + 1}/{n_gen}: best {rec['best_loss']:.4g}, mean "
                f"{rec['mean_loss']:.4g}, sigma {rec['sigma']:.3g}, rollouts {used}")
        if on_generation:
            on_generation(rec, np.asarray(opt.mean).copy())
    return {"theta": np.asarray(opt.mean).copy(), "best_theta": best[1],
            "best_train_loss": best[0], "history": hist, "popsize": pop,
            "batch": batch, "generations": n_gen}


def heldout_losses(objective: Objective, thetas, scenarios, width) -> dict:
    """Held-out loss of each theta with the true sign ("hard"), and with the training sign
    at ``width`` ("train"; the same numbers for the straight-through signs, whose forward
    pass is the true sign, so they are not recomputed)."""
    out = {"hard": [], "train": []}
    same = objective.spec.sign in ("ste", "ste-step", "hard")
    for th in thetas:
        h = objective.evaluate(th, scenarios, width, grad=False, sign="hard").loss
        out["hard"].append(h)
        out["train"].append(h if same else objective.evaluate(th, scenarios, width,
                                                              grad=False).loss)
    return out


def _points(n, k):
    """About k indices spread over 0..n-1, always including the last."""
    if n <= 0:
        return []
    return sorted(set(np.linspace(0, n - 1, min(k, n)).round().astype(int).tolist()) | {n - 1})


def compare_on_tuner(tuner, *, n_heldout: int = 64, cma_batch: int | None = None,
                     points: int = 6, log=None) -> dict:
    """CMA-ES with the rollout budget of a finished gradient run (``tuner``), and the
    held-out loss of both against rollouts and wall time; adds ``report_lines``."""
    from spacejax.sweep import sample_scenarios

    c = tuner.config
    obj = tuner.objective
    budget = c.iters * c.batch
    cb = cma_batch or max(2, c.batch // 4)
    dist = c.distribution()
    heldout = sample_scenarios(c.holdout_seed + 1, n_heldout, dist)
    w_final = tuner.width(max(c.iters - 1, 0))
    from .params import from_gains
    import spacejax as sj

    theta0 = from_gains(sj.paper_gains(), tuner.delta).theta
    # gradient curve from the history (theta after each iteration)
    h = tuner.history
    idx = _points(len(h), points)
    gd_thetas = [theta0] + [np.asarray(h[i]["theta"]) for i in idx]
    gd_roll = [0] + [(i + 1) * c.batch for i in idx]
    cum = np.cumsum([r["time_s"] for r in h]) if h else np.zeros(0)
    first_compile = (h[0]["time_s"] - (h[1]["time_s"] if len(h) > 1 else 0.0)) if h else 0.0
    gd_wall = [0.0] + [float(cum[i] - max(first_compile, 0.0)) for i in idx]
    gd_loss = heldout_losses(obj, gd_thetas, heldout, w_final)

    cm_thetas, cm_roll, cm_wall = [theta0], [0], [0.0]

    def on_gen(rec, mean):
        cm_thetas.append(mean)
        cm_roll.append(rec["rollouts"])
        cm_wall.append(rec["wall_s"])

    t0 = time.perf_counter()
    res = run_cmaes(obj, theta0,
                    lambda g, n: sample_scenarios(c.seed + 30011, n, dist, start=g * n),
                    lambda f: float(c.width0 * (c.width1 / c.width0) ** min(max(f, 0.0), 1.0)),
                    budget, batch=cb, seed=c.seed, on_generation=on_gen, log=log)
    cma_total = time.perf_counter() - t0
    keep = _points(len(cm_thetas) - 1, points)
    sel = [0] + [k + 1 for k in keep]
    cm_loss = heldout_losses(obj, [cm_thetas[i] for i in sel], heldout, w_final)
    out = {
        "budget_rollouts": budget, "heldout_n": n_heldout, "heldout_seed": c.holdout_seed + 1,
        "width_final": w_final,
        "gradient": {"rollouts": gd_roll, "wall_s": gd_wall, "heldout_loss": gd_loss["hard"],
                     "heldout_loss_train_sign": gd_loss["train"], "batch": c.batch,
                     "mode": c.mode},
        "cmaes": {"rollouts": [cm_roll[i] for i in sel], "wall_s": [cm_wall[i] for i in sel],
                  "heldout_loss": cm_loss["hard"], "heldout_loss_train_sign": cm_loss["train"],
                  "popsize": res["popsize"], "batch": cb, "generations": res["generations"],
                  "total_s_with_compile": cma_total},
    }
    lines = ["## CMA-ES baseline (same loss, same rollout budget)", "",
             f"Budget {budget} rollouts; CMA-ES population {res['popsize']} x {cb} scenarios "
             f"per candidate ({res['generations']} generations), gradient {c.iters} x "
             f"{c.batch}. Held-out loss on {n_heldout} scenarios (seed {c.holdout_seed + 1}) "
             f"with the true sign (and with the training sign `{obj.spec.sign}` at width "
             f"{w_final:.3g}); wall time excludes compilation and held-out evaluations.", "",
             "| method | rollouts | wall [s] | held-out loss (true sign) | held-out loss (training sign) |",
             "|---|---|---|---|---|"]
    for name, d in (("gradient (Adam)", out["gradient"]), ("CMA-ES", out["cmaes"])):
        for r, w, l1, l2 in zip(d["rollouts"], d["wall_s"], d["heldout_loss"],
                                d["heldout_loss_train_sign"]):
            lines.append(f"| {name} | {r} | {w:.1f} | {l1:.4g} | {l2:.4g} |")
    lines.append("")
    out["report_lines"] = lines
    return out


PROFILES = {
    # every code path on tiny sizes (tests / benchmarks smoke): numbers meaningless
    "smoke": dict(iters=2, batch=2, t_final=0.4, dt=4e-3, holdout=0, delta=[0.05, 0.05],
                  dist={"onset_min": 0.05, "onset_max": 0.2, "ramp_min": 0.05, "ramp_max": 0.1}),
    "quick": dict(iters=8, batch=4, t_final=10.0, dt=2e-3, holdout=0, delta_scenarios=2,
                  dist={"onset_min": 2.0, "onset_max": 6.0, "ramp_max": 2.0}),
    "full": dict(iters=40, batch=16, holdout=0),
}


def compare_methods(profile: str = "quick", *, n_heldout: int | None = None, log=None,
                    **overrides) -> dict:
    """Run the gradient tuner and CMA-ES with the same budget; held-out loss vs rollouts
    and wall time for both. ``profile``: "smoke", "quick" or "full" (a TuneConfig preset);
    ``overrides``: TuneConfig fields."""
    import jax

    from .optimize import TuneConfig, Tuner

    if profile not in PROFILES:
        raise ValueError(f"profile = {profile!r} is invalid: must be one of {', '.join(PROFILES)}")
    jax.config.update("jax_enable_x64", True)
    cfg = TuneConfig(**{**PROFILES[profile], **overrides})
    n_h = n_heldout if n_heldout is not None else {"smoke": 2, "quick": 16, "full": 64}[profile]
    t0 = time.perf_counter()
    tuner = Tuner(cfg, None, log=log)
    tuner.setup()
    tuner.run()
    res = compare_on_tuner(tuner, n_heldout=n_h, cma_batch=max(1, cfg.batch // 4)
                           if profile == "smoke" else None, log=log)
    res.pop("report_lines", None)
    res["profile"] = profile
    res["config"] = cfg.to_dict()
    res["total_wall_s"] = time.perf_counter() - t0
    res["final"] = {"gradient_heldout_loss": res["gradient"]["heldout_loss"][-1],
                    "cmaes_heldout_loss": res["cmaes"]["heldout_loss"][-1]}
    return res


__all__ = ["run_cmaes", "compare_on_tuner", "compare_methods", "heldout_losses", "PROFILES"]
