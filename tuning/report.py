"""After the search: held-out validation with the true sign, the gains file, report.md and
the figures.

The held-out scenarios come from the training distribution with their own seed
(``holdout_seed``), each with its own controller initial state; tuned and paper SMFTC are
run in float64 with the true sign on exactly the same scenarios, CTC too (it has no
estimator, so the initial state does not apply). The five goals are checked on the judged
statistics (p99 of max|tau|, not the training surrogate).
"""

from __future__ import annotations

import math
import os
import platform
import time

import numpy as np

import spacejax as sj

from .engine import RolloutSettings, population_metrics
from .search import GRAD_COST
from .params import THETA_NAMES, constrain
from .problem import Goals, goal_met, ratios, statistics

GAINS_FILE = "tuned_gains.json"
REPORT_FILE = "report.md"
FIGURES = {"search": "search_curve.png", "case52": "case52_before_after.png",
           "holdout": "holdout_itae_hist.png"}
GAIN_FIELDS = ("k11", "k12", "k21", "k22", "alpha", "Gamma", "eps")
GOAL_TEXT = {"itae": ("mean post-fault ITAE", "<="), "success": ("success rate", ">="),
             "tau": ("p99 max|tau|", "<="), "chattering": ("chattering", "<="),
             "lam": ("lam_hat error", "<=")}


def holdout_ratios(stats: dict, ref: dict) -> dict:
    """The judged ratios (p99 against p99) of held-out statistics against the paper's."""
    return ratios(stats, ref, tau="tau_p99")


def validate(theta, delta, config, *, batch=None, devices=None, with_ctc=True, log=None):
    """Held-out rows (tuned, paper, CTC), ratios and goal check of ``theta``."""
    from .tuner import sample_batch
    from .params import from_gains

    log = log or (lambda m: None)
    c = config
    t0 = time.perf_counter()
    batch = sample_batch(c, c.holdout_seed, c.holdout) if batch is None else batch
    log(f"validating on {len(batch)} held-out scenarios (seed {c.holdout_seed}, true sign, "
        f"float64) ...")
    settings = RolloutSettings(t_final=float(c.t_final), dt=float(c.dt), dtype="float64",
                               lam_bounds=tuple(float(x) for x in c.lam_bounds))
    paper = from_gains(sj.paper_gains(), delta).theta
    terms = population_metrics(np.stack([np.asarray(theta, float), paper]), batch, delta,
                               settings, devices=devices)
    goals = Goals(**c.goals)
    rows = {"tuned": statistics(terms[0], goals), "paper": statistics(terms[1], goals)}
    values = {"tuned": terms[0][:, 0], "paper": terms[1][:, 0]}
    if with_ctc:
        from spacejax.sweep import run_sweep

        res = run_sweep(batch, sj.ctc(), t_final=c.t_final, dt=c.dt, dtype="float64")
        m = res.metrics
        div = np.asarray(res.diverged, bool)
        itae = np.asarray(m.itae_post, float).sum(axis=1)
        tau = np.nanmax(np.asarray(m.max_tau, float), axis=1)
        rows["CTC"] = {"itae": float(itae[~div].mean()) if (~div).any() else math.inf,
                       "success": float(np.mean(res.success)),
                       "tau_p99": float(np.percentile(tau, 99)), "tau_tail": None,
                       "chattering": float(np.mean(np.asarray(m.chattering).sum(axis=1))),
                       "lam": None, "n_diverged": int(div.sum())}
        values["CTC"] = np.where(div, np.inf, itae)
    rat = holdout_ratios(rows["tuned"], rows["paper"])
    met = goal_met(rat, goals)
    return {"n": len(batch), "seed": c.holdout_seed, "sign": "hard", "dtype": "float64",
            "rows": rows, "ratios": rat, "goal_met": met, "all_met": all(met.values()),
            "time_s": time.perf_counter() - t0}, values


def case52(gains_by_name: dict, config, *, decimate=20):
    """Case 5.2 (faults of eq. (38), lam_hat0 = (0.5, 0.8)), true sign, float64."""
    T = 30.0
    out = {}
    for name, g in gains_by_name.items():
        ctrl = sj.smftc(g, lam_hat0=(0.5, 0.8), lam_bounds=tuple(config.lam_bounds))
        out[name] = sj.simulate(sj.paper_robot(), ctrl, sj.paper_fault(), t_final=T, dt=1e-3,
                                decimate=decimate, dtype="float64")
    out["CTC"] = sj.simulate(sj.paper_robot(), sj.ctc(), sj.paper_fault(), t_final=T, dt=1e-3,
                             decimate=decimate, dtype="float64")
    return out


def _traj_row(tr) -> dict:
    m = tr.metrics
    f = lambda a: [float(x) for x in np.asarray(a)]
    return {"status": int(m.status), "itae_post": f(m.itae_post), "max_tau": f(m.max_tau),
            "chattering": f(m.chattering), "lam_error_last": f(m.lam_error_last)}


def search_curve(history) -> dict:
    """Best feasible training objective (ITAE ratio) against rollouts spent."""
    xs, ys, best = [], [], math.inf
    for r in history:
        if r["feasible"] and r["score"] < best:
            best = r["score"]
        xs.append(r["spent"])
        ys.append(best)
    return {"spent": xs, "best_feasible_itae": ys}


def figures(out, history, trajs, values) -> dict:
    from spacejax import plots

    made = {}
    curve = search_curve(history)
    ys = [y if math.isfinite(y) else np.nan for y in curve["best_feasible_itae"]]
    if any(np.isfinite(ys)):
        fig = plots.plot_loss_curve({"best feasible (training set)": ys}, best=False,
                                    xlabel="scored candidate", ylabel="ITAE ratio to paper",
                                    title="search progress")
        plots.save_figure(fig, os.path.join(out, FIGURES["search"]))
        made["search"] = FIGURES["search"]
    if trajs:
        fig = plots.plot_tracking(trajs, sj.paper_fault(), error_scale="symlog",
                                  title="case 5.2 (faults of eq. (38)), true sign: before / after tuning")
        plots.save_figure(fig, os.path.join(out, FIGURES["case52"]))
        made["case52"] = FIGURES["case52"]
    if values:
        fig = plots.plot_histograms(values, log_x=True,
                                    xlabel="post-fault ITAE, sum over joints [rad s²]",
                                    title="held-out scenarios, true sign")
        plots.save_figure(fig, os.path.join(out, FIGURES["holdout"]))
        made["holdout"] = FIGURES["holdout"]
    return made


def _versions() -> dict:
    import jax

    return {"spacejax": sj.__version__, "jax": jax.__version__, "numpy": np.__version__,
            "python": platform.python_version(), "machine": platform.machine()}


def goals_summary(validation=None, robustness=None) -> dict:
    """Whether the gains met their goals: ``goals_met`` True (every goal on the held-out set
    and on every robustness distribution), False (which are missed: ``goals_missed``, by
    set), or None (nothing was validated)."""
    missed, checked = {}, False
    if validation is not None:
        checked = True
        m = [k for k, ok in validation["goal_met"].items() if not ok]
        if m:
            missed["held-out"] = m
    if robustness is not None:
        checked = True
        for name, v in robustness["distributions"].items():
            m = [k for k, ok in v["goal_met"].items() if not ok]
            if m:
                missed[name] = m
    return {"goals_met": (not missed) if checked else None, "goals_missed": missed}


def goals_line(doc: dict) -> str:
    """One line for the CLI's summary: met, missed (which, where), or not checked."""
    met = doc.get("goals_met")
    if met is None:
        return "goals: not checked (no held-out validation)"
    if met:
        n = len((doc.get("robustness") or {}).get("distributions", {}))
        return ("goals: all five met on the held-out set"
                + (f" and on all {n} robustness distributions" if n else ""))
    return ("goals: MISSED - " + "; ".join(f"{where}: {', '.join(ks)}"
                                          for where, ks in doc["goals_missed"].items())
            + " (tuned_gains.json records goals_met: false)")


def gains_document(tuner, *, validation=None, robustness=None, extra=None) -> dict:
    c = tuner.config
    res = tuner.result
    con = constrain(res["theta"], tuner.delta)
    f = lambda x: float(np.asarray(x))
    doc = {
        **goals_summary(validation, robustness),
        "gains": {k: f(getattr(con, k)) for k in GAIN_FIELDS},
        "constraint": {"equation": "k2i = alpha / beta + rho_i, 0 < rho_i <= 2 delta_i (eq. 32)",
                       "alpha": f(con.alpha), "beta": f(con.beta),
                       "alpha_over_beta": f(con.alpha) / f(con.beta),
                       "rho": [float(x) for x in np.asarray(con.rho)],
                       "delta": [float(x) for x in tuner.delta],
                       "k2": [f(con.k21), f(con.k22)]},
        "theta": {n: float(v) for n, v in zip(THETA_NAMES, res["theta"])},
        "controller": {"lam_bounds": [float(x) for x in c.lam_bounds], "sign": "hard",
                       "tuned_for": {"lam_hat0_range": list(c.lam_hat0_range),
                                     "v0_max": c.v0_max}},
        "training": {"ratios": res["ratios"], "feasible": res["feasible"],
                     "finalists": res["finalists"], "spent_rollouts": tuner.ctx.spent,
                     "spent": res.get("spent"), "selected_on": tuner.ctx.select_on,
                     "objective": c.objective, "n_candidates": len(tuner.candidates)},
        "delta_estimate": tuner.delta_info,
        "seeds": {"train": c.seed, "holdout": c.holdout_seed},
        "versions": _versions(),
        "config": c.to_dict(),
    }
    if validation is not None:
        doc["validation"] = validation
    if robustness is not None:
        doc["robustness"] = robustness
    if extra:
        doc.update(extra)
    return doc


def _fmt(v):
    if v is None:
        return "n/a"
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    return f"{v:.4g}"


def markdown_rows(rows: dict) -> str:
    cols = (("itae", "mean post-fault ITAE [rad s²]"), ("success", "success"),
            ("tau_p99", "p99 max \\|τ\\| [N m]"), ("chattering", "chattering [N m/s]"),
            ("lam", "mean \\|λ̂ − λ\\|, last 5 s"), ("n_diverged", "diverged"))
    s = "| controller | " + " | ".join(l for _, l in cols) + " |\n" + "|---" * (len(cols) + 1) + "|\n"
    for name, r in rows.items():
        cells = [f"{100 * r[k]:.2f} %" if k == "success" else _fmt(r.get(k)) for k, _ in cols]
        s += f"| {name} | " + " | ".join(cells) + " |\n"
    return s


def markdown_goals(validation: dict, goals: Goals) -> str:
    s = "| goal (tuned / paper) | target | measured | met |\n|---|---|---|---|\n"
    for k, (text, op) in GOAL_TEXT.items():
        target = getattr(goals, k)
        v = validation["ratios"][k]
        shown = f"{100 * v:.2f} %" if k == "success" else _fmt(v)
        tgt = f"{100 * target:g} %" if k == "success" else f"{target:g}"
        s += f"| {text} | {op} {tgt} | {shown} | {'yes' if validation['goal_met'][k] else '**no**'} |\n"
    return s


def step_cost_text(config) -> str:
    """What one step of the run's method costs in rollouts, in words (a tanh Jacobian
    counts :data:`GRAD_COST`, each smoothing pair 2, a value 1, per minibatch scenario)."""
    mb = config.minibatch
    gen = f"a generation costs {config.population} x {mb} rollouts"
    if config.method in ("cmaes", "random"):
        return gen
    est = config.grad_estimator
    from .params import N_THETA
    from .search import FIXED

    per = ((GRAD_COST if est in ("tanh", "mixed") else 1.0)
           + (2 * config.directions if est in ("mixed", "smooth") else 0)
           + (2 * (N_THETA - len(FIXED)) if est == "fd" else 0))
    grad = f"a gradient step ({est} slopes) costs {per:g} x {mb} rollouts"
    return grad if config.method == "gradient" else f"{gen}, {grad}"


def budget_text(spent: dict | None, config) -> str:
    """What the run spent, against its budget, in words: the search's steps are never cut,
    so the last one may end past the budget (said, with its cost); the finalists'
    re-scoring comes after the budget (said, with its size)."""
    if not spent:
        return f"Budget {config.budget} rollouts."
    b, srch, sel = spent["budget"], spent["search"], spent["selection"]
    s = f"Search budget {b:.0f} rollouts, {srch:.0f} spent by the search"
    tb = spent.get("time_budget_s")
    if tb is not None and srch < b:
        s += (f" (stopped by the time budget of {tb:g} s of search: the result depends on "
              f"the machine and its load)")
    elif srch > b:
        last = srch - spent["last_step_from"]
        s += (f" (its last step began at {spent['last_step_from']:.0f}, with "
              f"{b - spent['last_step_from']:.0f} left, and cost {last:.0f}: a step is never "
              f"cut; {step_cost_text(config)})")
    s += (f"; then {sel:.0f} to re-score the finalists after the budget; "
          f"{spent['total']:.0f} rollouts in all.")
    return s


def render_report(tuner, doc, figs) -> str:
    c = tuner.config
    res = tuner.result
    goals = Goals(**c.goals)
    con = constrain(res["theta"], tuner.delta)
    s = ["# SMFTC gain tuning report", "",
         f"Method `{c.method}`. {budget_text(res.get('spent'), c)} Training set of "
         f"{c.train_set} scenarios in minibatches of {c.minibatch}, "
         f"{c.t_final:g} s at dt = {c.dt:g} s ({c.dtype}, true sign), seeds train {c.seed}, "
         f"held-out {c.holdout_seed}. Controller initial state per scenario: lam_hat(0) ~ "
         f"U{list(c.lam_hat0_range)}, v(0) ~ U[-{c.v0_max:g}, {c.v0_max:g}].", "",
         "## Gains (eq. (32) holds by construction)", "",
         "| | " + " | ".join(GAIN_FIELDS) + " | beta | rho1 | rho2 |",
         "|---" * (len(GAIN_FIELDS) + 4) + "|"]
    paper = sj.paper_gains()
    s.append("| paper | " + " | ".join(f"{float(getattr(paper, k)):.4g}" for k in GAIN_FIELDS)
             + " | | | |")
    rho = np.asarray(con.rho, float)
    s.append("| tuned | " + " | ".join(f"{float(np.asarray(getattr(con, k))):.4g}" for k in GAIN_FIELDS)
             + f" | {float(np.asarray(con.beta)):.4g} | {rho[0]:.4g} | {rho[1]:.4g} |")
    s += ["", f"delta = ({tuner.delta[0]:.4g}, {tuner.delta[1]:.4g}) "
          f"({tuner.delta_info.get('method', '')}).", "",
          f"Search objective `{c.objective}`" + (f" (scenario groups of at least {c.group_min})"
                                                   if c.objective != "mean" else "")
          + (f"; training mixture: {c.mixture:g} of every minibatch from the shifted family"
             if c.mixture else "")
          + f"; finalists re-scored on the {tuner.ctx.select_on}"
          + (f" ({c.select_set} scenarios)" if c.select_set else "") + ".", "",
          f"## {'Validation mixture' if c.select_set else 'Training set'} (the result's "
          "ratios where it was selected; the constrained problem, limits tightened by the margins "
          + ", ".join(f"{k} {v:g}" for k, v in goals.margins().items())
          + f"; success below {goals.train_success_tol():g} rad)", "",
          "| ITAE ratio | success | tau (tail mean / paper tail mean) | chattering | lam error | feasible |",
          "|---|---|---|---|---|---|",
          "| " + " | ".join(_fmt(res["ratios"][k]) for k in ("itae", "success", "tau", "chattering", "lam"))
          + f" | {'yes' if res['feasible'] else 'no'} |", ""]
    v = doc.get("validation")
    if v is not None:
        s += [f"## Held-out validation ({v['n']} scenarios, seed {v['seed']}, true sign, float64)", "",
              markdown_rows(v["rows"]), "", markdown_goals(v, goals), ""]
        if not v["all_met"]:
            s += ["**This run does not meet every goal** (rows marked no).", ""]
    rob = doc.get("robustness")
    if rob is not None:
        from .robustness import markdown as rob_markdown

        s += [f"## Robustness: shifted distributions ({rob['n']} scenarios each, seeds the "
              f"tuner never trained or selected on, true sign, float64)", "",
              "Ratios tuned / paper on the same scenarios, goals as in the held-out table "
              "(`python -m tuning.robustness --gains tuned_gains.json` recomputes it).", "",
              rob_markdown(rob, goals), ""]
    if doc.get("goals_met") is False:
        s += ["**Goals missed**: " + "; ".join(f"{w}: {', '.join(k)}"
                                                for w, k in doc["goals_missed"].items()), ""]
    s += ["## Case 5.2 (true sign)", "",
          "| controller | post-fault ITAE | max abs tau | chattering | lam error |",
          "|---|---|---|---|---|"]
    for k, r in doc.get("case52", {}).items():
        j = lambda a: " / ".join(f"{x:.3g}" for x in a)
        s.append(f"| {k} | {j(r['itae_post'])} | {j(r['max_tau'])} | {j(r['chattering'])} | "
                 f"{j(r['lam_error_last']) if k != 'CTC' else 'n/a'} |")
    tm = doc.get("timing", {})
    s += ["", "Time: " + ", ".join(f"{k} {val:.1f} s" for k, val in tm.items()
                                   if isinstance(val, (int, float))) + ".", ""]
    if figs:
        s += ["## Figures", ""] + [f"![{k}]({p})" for k, p in figs.items()] + [""]
    return "\n".join(s)


def postprocess(tuner, out: str, *, log=None, devices=None, extra=None) -> dict:
    """Validation, figures, tuned_gains.json and report.md in ``out``."""
    from spacejax.io import write_json

    c = tuner.config
    validation, values = (None, None)
    t0 = time.perf_counter()
    if c.holdout > 0:
        validation, values = validate(tuner.result["theta"], tuner.delta, c, devices=devices,
                                      log=log)
    t_val = time.perf_counter() - t0
    t0 = time.perf_counter()
    from . import robustness

    rob = robustness.evaluate(tuner.result["theta"], tuner.delta, lam_bounds=c.lam_bounds,
                              t_final=c.t_final, dt=c.dt, n=c.robustness, goals=Goals(**c.goals),
                              base=robustness.base_fields(c), devices=devices, log=log)
    t_rob = time.perf_counter() - t0
    tuned = sj.SMFTCGains(**{k: float(np.asarray(getattr(constrain(tuner.result["theta"], tuner.delta), k)))
                             for k in GAIN_FIELDS})
    trajs = case52({"paper gains": sj.paper_gains(), "tuned gains": tuned}, c)
    figs = figures(out, tuner.history(), trajs, values)
    doc = gains_document(tuner, validation=validation, robustness=rob,
                         extra={"case52": {k: _traj_row(t) for k, t in trajs.items()},
                                "figures": figs,
                                "timing": {**tuner.timing, "validation_s": t_val,
                                           "robustness_s": t_rob},
                                **(extra or {})})
    write_json(os.path.join(out, GAINS_FILE), doc)
    with open(os.path.join(out, REPORT_FILE), "w") as fh:
        fh.write(render_report(tuner, doc, figs))
    return doc


__all__ = ["validate", "holdout_ratios", "case52", "gains_document", "postprocess",
           "render_report", "search_curve", "GAINS_FILE", "REPORT_FILE"]
