"""Honest validation: tuned gains with the *true* sign on held-out scenarios.

:func:`holdout_table` runs each controller (tuned SMFTC, paper SMFTC, CTC) with
``spacejax.sweep.run_sweep`` on the same held-out scenarios (a seed the tuner never saw),
SMFTC always with ``sign="hard"``, and summarises per controller:

* ``itae_mean``, ``itae_p95``: post-fault ITAE summed over the two joints [rad s^2]; the
  mean is over runs that did not diverge, the 95th percentile over all (a diverged run
  counts as +inf);
* ``success``: share of runs that did not diverge and whose last-window RMS error is below
  1e-2 rad on both joints (``SweepResult.success``);
* ``tau_p99``: 99th percentile over runs of max |tau| (worse joint) [N m];
* ``chattering``: mean over runs of the total variation of tau per second, summed over the
  joints [N m / s];
* ``lam_error``: mean over non-diverged runs of |lam_hat - lam| over the last window,
  averaged over the joints (not applicable to CTC, which has no estimate).

:func:`goal_check` compares tuned against paper gains with the Pareto goal of issue 5.
"""

from __future__ import annotations

import math

import numpy as np

import spacejax as sj

#: Pareto goal relative to the paper gains: (key, comparison, factor)
GOAL = (("itae_mean", "<=", 0.1), ("success", ">=", 0.995), ("tau_p99", "<=", 1.2),
        ("chattering", "<=", 1.5), ("lam_error", "<=", 1.5))
COLUMNS = (("itae_mean", "mean post-fault ITAE [rad s²]"),
           ("itae_p95", "p95 post-fault ITAE [rad s²]"),
           ("success", "success rate"),
           ("tau_p99", "p99 max \\|τ\\| [N m]"),
           ("chattering", "chattering [N m/s]"),
           ("lam_error", "mean \\|λ̂ − λ\\|, last window"))


def summarize(result, *, has_estimate=True) -> dict:
    """The table row of one ``spacejax.sweep.SweepResult``."""
    m = result.metrics
    div = np.asarray(result.diverged, bool)
    itae = np.asarray(m.itae_post, float).sum(axis=1)
    itae = np.where(div | ~np.isfinite(itae), np.inf, itae)
    ok = ~div
    tau = np.nanmax(np.asarray(m.max_tau, float), axis=1)
    chat = np.asarray(m.chattering, float).sum(axis=1)
    lam = np.asarray(m.lam_error_last, float).mean(axis=1)
    row = {
        "n": int(len(itae)), "n_diverged": int(div.sum()),
        "itae_mean": float(itae[ok].mean()) if ok.any() else math.inf,
        "itae_p95": float(np.percentile(itae, 95)),
        "success": float(np.mean(result.success)),
        "tau_p99": float(np.percentile(np.where(np.isfinite(tau), tau, np.inf), 99)),
        "chattering": float(np.mean(np.where(np.isfinite(chat), chat, np.inf))),
        "lam_error": (float(lam[ok & np.isfinite(lam)].mean()) if (ok & np.isfinite(lam)).any()
                      else math.inf) if has_estimate else None,
    }
    return row


def holdout_table(scenarios, controllers: dict, *, t_final=30.0, dt=1e-3, dtype="float64",
                  chunk_size=256, progress=False, nominal=None) -> tuple[dict, dict]:
    """Rows ``{name: summarize(...)}`` and per-scenario values for the histograms.

    ``controllers``: ``{name: controller}`` (e.g. SMFTC objects with sign="hard", ctc()).
    Returns (rows, values) with values[name] = {"itae": (N,), "tau": (N,), ...}.
    """
    from spacejax.sweep import run_sweep

    rows, values = {}, {}
    for name, ctrl in controllers.items():
        res = run_sweep(scenarios, ctrl, t_final=t_final, dt=dt, chunk_size=chunk_size,
                        progress=progress, dtype=dtype, nominal=nominal)
        rows[name] = summarize(res, has_estimate=isinstance(ctrl, sj.SMFTC))
        rows[name]["run_s"] = float(res.timing["total_s"])
        m = res.metrics
        itae = np.asarray(m.itae_post, float).sum(axis=1)
        values[name] = {"itae": np.where(res.diverged, np.inf, itae),
                        "tau": np.nanmax(np.asarray(m.max_tau, float), axis=1),
                        "success": np.asarray(res.success)}
    return rows, values


def goal_check(tuned: dict, paper: dict) -> list[dict]:
    """One entry per goal: key, target, value (ratio to paper, or the rate), pass."""
    out = []
    for key, op, fac in GOAL:
        if key == "success":
            val, target = tuned[key], fac
        else:
            a, b = tuned.get(key), paper.get(key)
            if a is None or b is None:
                out.append({"key": key, "op": op, "target": fac, "value": None, "pass": None})
                continue
            val = a / b if b not in (0, 0.0) and math.isfinite(b) else math.inf
            target = fac
        ok = val <= target if op == "<=" else val >= target
        out.append({"key": key, "op": op, "target": target, "value": float(val),
                    "pass": bool(ok)})
    return out


def fmt(v) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    return f"{v:.4g}"


def markdown_table(rows: dict) -> str:
    names = list(rows)
    head = "| controller | " + " | ".join(lbl for _, lbl in COLUMNS) + " | diverged |\n"
    head += "|---" * (len(COLUMNS) + 2) + "|\n"
    body = ""
    for n in names:
        r = rows[n]
        cells = []
        for k, _ in COLUMNS:
            v = r.get(k)
            cells.append(f"{100 * v:.2f} %" if (k == "success" and v is not None) else fmt(v))
        body += f"| {n} | " + " | ".join(cells) + f" | {r['n_diverged']}/{r['n']} |\n"
    return head + body


def markdown_goal(checks: list[dict]) -> str:
    s = "| goal (tuned vs paper gains) | target | measured | met |\n|---|---|---|---|\n"
    for c in checks:
        what = "success rate" if c["key"] == "success" else f"{c['key']} ratio"
        s += (f"| {what} | {c['op']} {c['target']:g} | {fmt(c['value'])} | "
              f"{'n/a' if c['pass'] is None else ('yes' if c['pass'] else 'NO')} |\n")
    return s


__all__ = ["summarize", "holdout_table", "goal_check", "markdown_table", "markdown_goal",
           "GOAL", "COLUMNS"]
