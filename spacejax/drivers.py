"""What drives failures: for every dispersed input of a sweep, its Spearman rank correlation
with each metric and each requirement margin, the failure rate by input decile, a figure
(one panel per input: input against margin, failures marked) and one sentence naming the
strongest driver.

An input is *dispersed* when its column is not constant over the sweep (with the default
distribution: onsets, residual gains, ramps, payload mass and inertia, reference amplitude
and frequency, initial angle offsets; lam_hat0 and v0 when sampled).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["INPUTS", "dispersed_inputs", "rankdata", "spearman", "decile_failure_rates",
           "failure_drivers", "figure_drivers"]

#: candidate input columns with their units (what sample_scenarios disperses)
INPUTS = {
    **{f"lam_{j}": "1" for j in (1, 2)},
    **{f"t_fault_{j}": "s" for j in (1, 2)},
    **{f"ramp_{j}": "s" for j in (1, 2)},
    **{f"amplitude_{j}": "rad" for j in (1, 2)},
    **{f"omega_{j}": "rad/s" for j in (1, 2)},
    **{f"dq0_{j}": "rad" for j in (1, 2)},
    **{f"qd0_{j}": "rad/s" for j in (1, 2)},
    "m0": "kg", "m1": "kg", "m2": "kg", "J0": "kg m^2", "J1": "kg m^2", "J2": "kg m^2",
    **{f"lam_hat0_{j}": "1" for j in (1, 2)},
    **{f"v0_{j}": "1" for j in (1, 2)},
}


def dispersed_inputs(cols: dict) -> list[str]:
    """The INPUTS columns of ``cols`` that take more than one value."""
    out = []
    for k in INPUTS:
        if k in cols:
            v = np.asarray(cols[k], dtype=float)
            if v.size and np.nanmax(v) > np.nanmin(v):
                out.append(k)
    return out


def rankdata(x) -> np.ndarray:
    """Ranks 1..n, ties given their average rank (as scipy.stats.rankdata); +-inf rank at
    the ends."""
    x = np.asarray(x, dtype=float)
    order = np.argsort(x, kind="mergesort")
    xs = x[order]
    n = x.size
    ranks = np.empty(n, float)
    if n == 0:
        return ranks
    new = np.concatenate([[True], xs[1:] != xs[:-1]])
    starts = np.flatnonzero(new)
    ends = np.concatenate([starts[1:], [n]])
    avg = (starts + ends + 1) / 2.0  # mean of ranks start+1 .. end
    ranks[order] = np.repeat(avg, ends - starts)
    return ranks


def spearman(x, y) -> float:
    """Spearman's rank correlation of the pairs where both are not NaN (NaN if fewer than 3
    pairs or either is constant there)."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    keep = ~(np.isnan(x) | np.isnan(y))
    x, y = x[keep], y[keep]
    if x.size < 3:
        return float("nan")
    rx, ry = rankdata(x), rankdata(y)
    rx -= rx.mean()
    ry -= ry.mean()
    den = math.sqrt(float(rx @ rx) * float(ry @ ry))
    return float(rx @ ry / den) if den > 0 else float("nan")


class _Ranks:
    """Spearman's rho of many inputs against many targets with each array ranked once
    (where a target has NaN, its pairs are dropped and the inputs ranked again for it)."""

    def __init__(self, inputs: dict):
        self.x = {k: np.asarray(v, dtype=float) for k, v in inputs.items()}
        self._full = {}

    @staticmethod
    def centred(a):
        r = rankdata(a)
        return r - r.mean()

    def target(self, y):
        """What :meth:`rho` needs of a target: its centred ranks, or None if it has NaN."""
        y = np.asarray(y, dtype=float)
        return None if np.isnan(y).any() or y.size < 3 else self.centred(y)

    def rho(self, name, y, ry) -> float:
        x = self.x[name]
        if ry is None or np.isnan(x).any():
            return spearman(x, y)
        if name not in self._full:
            self._full[name] = self.centred(x)
        rx = self._full[name]
        den = math.sqrt(float(rx @ rx) * float(ry @ ry))
        return float(rx @ ry / den) if den > 0 else float("nan")


def decile_failure_rates(x, failed) -> dict:
    """Failure rate in each decile bin of input ``x`` (bins by the sample's deciles; an
    input with mass points, e.g. lam = 1 on healthy joints, gets fewer, merged bins)."""
    x = np.asarray(x, dtype=float)
    failed = np.asarray(failed, dtype=bool)
    edges = np.unique(np.quantile(x, np.linspace(0, 1, 11)))
    if edges.size == 1:
        edges = np.array([edges[0], edges[0]])
    b = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, edges.size - 2)
    n = np.bincount(b, minlength=edges.size - 1)
    k = np.bincount(b, weights=failed.astype(float), minlength=edges.size - 1)
    rate = np.where(n > 0, k / np.maximum(n, 1), np.nan)
    return {"edges": edges.tolist(), "n": n.tolist(), "n_fail": k.astype(int).tolist(),
            "rate": rate.tolist()}


def failure_drivers(cols: dict, requirements, passed: dict, margins: dict,
                    metrics=("rms_post", "max_tau", "lam_error_last")) -> dict:
    """The drivers analysis of a sweep table.

    Args:
      cols: the sweep's columns (SweepResult.columns() or read from scenarios.parquet).
      requirements: the Requirement objects; passed / margins: ``{req.text: array}`` and
        ``passed["all"]`` for all of them together.
      metrics: metric names (spacejax.requirements.METRICS) to correlate as well.

    Returns a JSON-able dict: ``inputs`` (per input: unit, Spearman rho with failing (all
    requirements), with each requirement's margin and each metric, failure rate by decile),
    ``ranking`` (inputs by |rho with failing|, strongest first) and ``sentence``.
    """
    from .requirements import METRICS, metric_values, parse_requirement

    failed = ~np.asarray(passed["all"], dtype=bool)
    n, k = failed.size, int(failed.sum())
    names = dispersed_inputs(cols)
    mvals = {m: metric_values(parse_requirement(f"{m}<=0"), cols) for m in metrics}
    ranks = _Ranks({name: cols[name] for name in names})
    inputs = {name: {"unit": INPUTS[name], "rho_failed": None, "rho_margin": {},
                     "rho_metric": {}} for name in names}
    fail_f = failed.astype(float)
    targets = ([("rho_failed", None, fail_f)] if 0 < k < n else []) + \
        [("rho_margin", r.text, np.asarray(margins[r.text], float)) for r in requirements] + \
        [("rho_metric", m, v) for m, v in mvals.items()]
    for slot, key, y in targets:  # target-major: each target ranked once
        ry = ranks.target(y)
        for name in names:
            rho = ranks.rho(name, y, ry)
            if key is None:
                inputs[name][slot] = rho
            else:
                inputs[name][slot][key] = rho
    for name in names:
        inputs[name]["deciles"] = decile_failure_rates(np.asarray(cols[name], float), failed)
    if 0 < k < n:
        key = lambda nm: abs(inputs[nm]["rho_failed"] or 0.0)
        basis = "failing"
    else:  # nothing (or everything) failed: rank by the margin of the tightest requirement
        tight = _tightest(requirements, margins)
        key = lambda nm: abs(np.nan_to_num(inputs[nm]["rho_margin"][tight], nan=0.0))
        basis = f"margin of {tight}"
    ranking = sorted(names, key=key, reverse=True)
    return {"n": n, "n_fail": k, "inputs": inputs, "ranking": ranking, "basis": basis,
            "sentence": _sentence(inputs, ranking, n, k, basis)}


def _tightest(requirements, margins):
    """The requirement whose median finite margin relative to its spread is smallest."""
    best, score = requirements[0].text, math.inf
    for r in requirements:
        m = np.asarray(margins[r.text], float)
        m = m[np.isfinite(m)]
        if r.metric == "status" or m.size < 2 or np.ptp(m) == 0:
            continue
        s = float(np.median(m) / np.ptp(m))
        if s < score:
            best, score = r.text, s
    return best


def _sentence(inputs, ranking, n, k, basis) -> str:
    if not ranking:
        return "No input is dispersed in this sweep: nothing to rank."
    top = ranking[0]
    d = inputs[top]
    if basis == "failing":
        rates = [r for r in d["deciles"]["rate"] if r == r]
        lo_bin, hi_bin = d["deciles"]["rate"][0], d["deciles"]["rate"][-1]
        nxt = f"; next: {ranking[1]} (rho {inputs[ranking[1]]['rho_failed']:+.2f})" \
            if len(ranking) > 1 and inputs[ranking[1]]["rho_failed"] is not None else ""
        return (f"The strongest driver of the {k} failures in {n} scenarios is {top} "
                f"(Spearman rho {d['rho_failed']:+.2f} with failing; failure rate "
                f"{100 * lo_bin:.1f} % in its lowest decile, {100 * hi_bin:.1f} % in its "
                f"highest, at most {100 * max(rates):.1f} %){nxt}.")
    rho = d["rho_margin"][basis.split("margin of ", 1)[1]]
    what = "No scenario failed" if k == 0 else "Every scenario failed"
    if rho is None or rho != rho:  # a constant margin (e.g. status): nothing correlates
        return f"{what} ({n} scenarios); no input correlates with the {basis}."
    return (f"{what} ({n} scenarios); the input most correlated with the {basis} is "
            f"{top} (Spearman rho {rho:+.2f}).")


def figure_drivers(cols: dict, drivers: dict, requirement, margin, passed_all,
                   max_points: int = 20000, seed: int = 0):
    """One panel per dispersed input (in the ranking's order): the input against the
    ``margin`` of ``requirement``, failing scenarios (any requirement) in red; a margin of
    -inf (diverged) is drawn at the bottom edge as a triangle. At most ``max_points`` passing
    scenarios are drawn (a fixed random subset); every failure is."""
    import matplotlib.pyplot as plt

    names = drivers["ranking"]
    ncol = min(4, max(1, len(names)))
    nrow = max(1, math.ceil(len(names) / ncol))
    fig, axes = plt.subplots(nrow, ncol, figsize=(3.4 * ncol, 2.6 * nrow), squeeze=False)
    m = np.asarray(margin, float)
    failed = ~np.asarray(passed_all, bool)
    fin = m[np.isfinite(m)]
    lo = float(fin.min()) if fin.size else -1.0
    hi = float(fin.max()) if fin.size else 1.0
    pad = 0.05 * (hi - lo if hi > lo else 1.0)
    floor = lo - pad
    y = np.where(np.isneginf(m), floor, np.where(np.isposinf(m), hi + pad, m))
    ok_idx = np.flatnonzero(~failed)
    if ok_idx.size > max_points:
        ok_idx = np.sort(np.random.default_rng(seed).choice(ok_idx, max_points, replace=False))
    bad_idx = np.flatnonzero(failed)
    unit = getattr(requirement, "unit", "")
    for ax, name in zip(axes.ravel(), names):
        x = np.asarray(cols[name], float)
        ax.scatter(x[ok_idx], y[ok_idx], s=5, c="tab:blue", alpha=0.45, lw=0, rasterized=True,
                   label="pass")
        inf_bad = bad_idx[np.isneginf(m[bad_idx])]
        fin_bad = bad_idx[~np.isneginf(m[bad_idx])]
        ax.scatter(x[fin_bad], y[fin_bad], s=6, c="tab:red", lw=0, label="fail")
        ax.scatter(x[inf_bad], y[inf_bad], s=10, c="tab:red", marker="v", lw=0,
                   label="fail, diverged")
        ax.axhline(0.0, color="k", lw=0.6)
        d = drivers["inputs"][name]
        rho = d["rho_failed"] if d["rho_failed"] is not None else d["rho_margin"][requirement.text]
        ax.set_title(f"{name}  rho {rho:+.2f}", fontsize=9)
        ax.set_xlabel(f"{name} [{INPUTS[name]}]", fontsize=8)
        ax.tick_params(labelsize=7)
    for ax in axes[:, 0]:
        ax.set_ylabel(f"margin [{unit}]", fontsize=8)
    for ax in axes.ravel()[len(names):]:
        ax.axis("off")
    fig.suptitle(f"failure drivers: margin of {requirement.text} (> 0 passes); red: fails "
                 f"any requirement ({drivers['n_fail']} of {drivers['n']}); rho: with failing",
                 fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.3 / (2.6 * nrow)))
    return fig
