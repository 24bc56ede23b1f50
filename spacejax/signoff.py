"""Statistics a verification engineer signs off on (Hanson & Beard, NASA/TP-2010-216447):

* :func:`clopper_pearson_lower` / :func:`clopper_pearson_upper`: one-sided exact binomial
  bounds on a pass rate ("met in >= p of cases at confidence c");
* :func:`runs_needed`: how many runs show reliability p at confidence c when at most K of
  them may fail (K = 0: n = ceil(ln(1 - c) / ln(p)));
* :func:`percentile_bounds`: distribution-free (order-statistic) confidence bounds on a
  percentile of a metric;
* :func:`requirement_table`: all of it for a sweep and a list of requirements.

No SciPy: the regularized incomplete beta function is a continued fraction
(:func:`betainc`) and its inverse a bisection (:func:`beta_ppf`); the tests check both
against scipy.
"""

from __future__ import annotations

import math

import numpy as np

from .requirements import Requirement, evaluate, metric_values

__all__ = ["betainc", "beta_ppf", "binom_cdf", "clopper_pearson_lower", "clopper_pearson_upper",
           "runs_needed", "percentile_bounds", "check_confidence", "requirement_table",
           "PERCENTILES"]

PERCENTILES = (50, 90, 95, 99)
_TINY = 1e-300


def check_confidence(c, name: str = "confidence") -> float:
    """``c`` as a float in (0, 1), else ValueError naming ``name``."""
    try:
        v = float(c)
    except (TypeError, ValueError):
        raise ValueError(f"{name} {c!r} is invalid: must be a number in (0, 1)") from None
    if not (0.0 < v < 1.0):  # NaN fails too
        raise ValueError(f"{name} {c!r} is invalid: must be in (0, 1), e.g. 0.95")
    return v


def _betacf(a: float, b: float, x: float) -> float:
    """Continued fraction of the incomplete beta function (modified Lentz)."""
    qab, qap, qam = a + b, a + 1.0, a - 1.0
    c, d = 1.0, 1.0 - qab * x / qap
    d = 1.0 / (d if abs(d) > _TINY else _TINY)
    h = d
    for m in range(1, 200000):
        m2 = 2 * m
        aa = m * (b - m) * x / ((qam + m2) * (a + m2))
        d = 1.0 + aa * d
        d = 1.0 / (d if abs(d) > _TINY else _TINY)
        c = 1.0 + aa / c
        c = c if abs(c) > _TINY else _TINY
        h *= d * c
        aa = -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2))
        d = 1.0 + aa * d
        d = 1.0 / (d if abs(d) > _TINY else _TINY)
        c = 1.0 + aa / c
        c = c if abs(c) > _TINY else _TINY
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < 1e-16:
            return h
    raise ArithmeticError(f"betainc continued fraction did not converge (a={a}, b={b}, x={x})")


def betainc(a: float, b: float, x: float) -> float:
    """Regularized incomplete beta function I_x(a, b) for a, b > 0, 0 <= x <= 1."""
    if not (a > 0 and b > 0):
        raise ValueError(f"betainc: a = {a!r}, b = {b!r} are invalid: must be > 0")
    if not (0.0 <= x <= 1.0):
        raise ValueError(f"betainc: x = {x!r} is invalid: must be in [0, 1]")
    if x == 0.0 or x == 1.0:
        return float(x)
    lnfront = (math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b)
               + a * math.log(x) + b * math.log1p(-x))
    if x < (a + 1.0) / (a + b + 2.0):
        return math.exp(lnfront) * _betacf(a, b, x) / a
    return 1.0 - math.exp(lnfront) * _betacf(b, a, 1.0 - x) / b


def beta_ppf(q: float, a: float, b: float) -> float:
    """Quantile of the Beta(a, b) distribution: x with I_x(a, b) = q (bisection to the last
    representable x)."""
    if not (0.0 <= q <= 1.0):
        raise ValueError(f"beta_ppf: q = {q!r} is invalid: must be in [0, 1]")
    if q == 0.0:
        return 0.0
    if q == 1.0:
        return 1.0
    lo, hi = 0.0, 1.0
    for _ in range(2000):
        mid = 0.5 * (lo + hi)
        if mid <= lo or mid >= hi:
            break
        if betainc(a, b, mid) < q:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def binom_cdf(k: int, n: int, p: float) -> float:
    """P(X <= k) for X ~ Binomial(n, p)."""
    if k < 0:
        return 0.0
    if k >= n:
        return 1.0
    if p <= 0.0:
        return 1.0
    if p >= 1.0:
        return 0.0
    return betainc(n - k, k + 1, 1.0 - p)


def _check_counts(k, n):
    if not (isinstance(n, (int, np.integer)) and n >= 1):
        raise ValueError(f"n = {n!r} is invalid: must be an integer >= 1")
    if not (isinstance(k, (int, np.integer)) and 0 <= k <= n):
        raise ValueError(f"k = {k!r} is invalid: must be an integer in [0, n = {n}]")


def clopper_pearson_lower(k: int, n: int, confidence: float = 0.95) -> float:
    """One-sided exact lower bound on a binomial proportion: with ``k`` passes in ``n``
    runs, the true pass rate is >= this at ``confidence`` (0 for k = 0). Equals
    ``scipy.stats.binomtest(k, n, alternative='greater').proportion_ci(c).low``."""
    _check_counts(k, n)
    c = check_confidence(confidence)
    if k == 0:
        return 0.0
    return beta_ppf(1.0 - c, k, n - k + 1)


def clopper_pearson_upper(k: int, n: int, confidence: float = 0.95) -> float:
    """One-sided exact upper bound on a binomial proportion (1 for k = n)."""
    _check_counts(k, n)
    c = check_confidence(confidence)
    if k == n:
        return 1.0
    return beta_ppf(c, k + 1, n - k)


def runs_needed(reliability: float, confidence: float = 0.95, failures: int = 0) -> int:
    """The fewest runs n such that ``failures`` failures among them still show a pass rate
    >= ``reliability`` at ``confidence`` (one-sided Clopper-Pearson): K = 0 gives
    ceil(ln(1 - c) / ln(p)), 2995 for p = 0.999, c = 0.95 and 1109 for 0.9973."""
    p = check_confidence(reliability, "reliability")
    c = check_confidence(confidence)
    if isinstance(failures, bool) or not (isinstance(failures, (int, np.integer)) and failures >= 0):
        raise ValueError(f"failures {failures!r} is invalid: must be an integer >= 0")
    k = int(failures)
    # the bound reaches p iff P(at most k failures | failure rate 1 - p) <= 1 - c
    ok = lambda n: binom_cdf(k, n, 1.0 - p) <= 1.0 - c
    if k == 0:
        n = max(1, math.ceil(math.log1p(-c) / math.log(p)))
        while n > 1 and ok(n - 1):  # guard the rounding of the closed form
            n -= 1
        while not ok(n):
            n += 1
        return n
    lo, hi = k + 1, 2 * (k + 1)
    while not ok(hi):
        lo, hi = hi, 2 * hi
    while lo < hi:  # smallest n in [lo, hi] with ok(n); ok is monotone in n
        mid = (lo + hi) // 2
        if ok(mid):
            hi = mid
        else:
            lo = mid + 1
    return lo


def _order_rank(n: int, q: float, c: float, upper: bool):
    """1-based rank r of the order statistic bounding the q-quantile at confidence c:
    upper: smallest r with P(X_(r) >= xi_q) = P(Bin(n, q) <= r - 1) >= c;
    lower: largest s with P(X_(s) <= xi_q) = P(Bin(n, q) >= s) >= c. None if n is too small."""
    if upper:
        if binom_cdf(n - 1, n, q) < c:
            return None
        lo, hi = 1, n
        while lo < hi:
            mid = (lo + hi) // 2
            if binom_cdf(mid - 1, n, q) >= c:
                hi = mid
            else:
                lo = mid + 1
        return lo
    if 1.0 - binom_cdf(0, n, q) < c:
        return None
    lo, hi = 1, n
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if 1.0 - binom_cdf(mid - 1, n, q) >= c:
            lo = mid
        else:
            hi = mid - 1
    return lo


def percentile_bounds(values, q: float, confidence: float = 0.95) -> dict:
    """Distribution-free bounds on the ``q``-quantile (0 < q < 1) of the distribution the
    ``values`` are a sample of: ``upper`` is an order statistic that is >= the true quantile
    with probability >= ``confidence``, ``lower`` one that is <= it (each one-sided);
    ``estimate`` is the sample quantile x_(ceil(q n)). NaN values are refused; +inf (a
    diverged scenario) is a value like any other. A bound that n cannot give is None, with
    the runs it needs (``n_min_upper`` / ``n_min_lower``)."""
    v = np.sort(np.asarray(values, dtype=float).ravel())
    n = v.size
    c = check_confidence(confidence)
    if not (0.0 < q < 1.0):
        raise ValueError(f"q = {q!r} is invalid: must be in (0, 1)")
    if n == 0:
        raise ValueError("values is empty: no percentile")
    if np.isnan(v).any():
        raise ValueError("values hold NaN: drop the not-applicable entries first")
    r_up = _order_rank(n, q, c, True)
    r_lo = _order_rank(n, q, c, False)
    out = {"q": q, "n": int(n), "confidence": c,
           "estimate": float(v[max(0, math.ceil(q * n) - 1)]),
           "upper": None if r_up is None else float(v[r_up - 1]),
           "upper_rank": r_up,
           "lower": None if r_lo is None else float(v[r_lo - 1]),
           "lower_rank": r_lo}
    if r_up is None:  # P(all n below xi_q) = q^n must be <= 1 - c
        out["n_min_upper"] = math.ceil(math.log1p(-c) / math.log(q))
    if r_lo is None:
        out["n_min_lower"] = math.ceil(math.log1p(-c) / math.log1p(-q))
    return out


def _status(table):
    cols = table.columns() if hasattr(table, "columns") and callable(table.columns) else table
    return None if "status" not in cols else np.asarray(cols["status"])


def _rate(k: int, n: int, c: float) -> dict:
    return {"n_pass": int(k), "n": int(n), "n_fail": int(n - k), "rate": k / n,
            "lower_bound": clopper_pearson_lower(int(k), int(n), c), "confidence": c}


def requirement_table(table, requirements: list[Requirement], confidence: float = 0.95,
                      percentile_keys=("rms_post", "max_tau", "lam_error_last")) -> dict:
    """Per requirement and for all of them together: pass count, rate and one-sided
    Clopper-Pearson lower bound at ``confidence``; percentiles (p50, p90, p95, p99) of the
    ``percentile_keys`` metrics with their order-statistic bounds (over every scenario, a
    diverged one counting as +inf, NaN (not applicable) left out); and the per-scenario
    ``passed`` / ``margin`` arrays (not JSON: under ``"arrays"``)."""
    from .requirements import parse_requirement

    c = check_confidence(confidence)
    if not requirements:
        raise ValueError("requirements is empty: give at least one")
    per, arrays = [], {}
    all_pass = None
    for r in requirements:
        passed, margin = evaluate(r, table)
        arrays[r.text] = (passed, margin)
        all_pass = passed if all_pass is None else (all_pass & passed)
        per.append({"requirement": r.text, "unit": r.unit, **r.to_dict(),
                    **_rate(int(passed.sum()), passed.size, c)})
    together = {"requirement": " and ".join(r.text for r in requirements),
                **_rate(int(all_pass.sum()), all_pass.size, c)}
    pct = {}
    for key in percentile_keys:
        v = metric_values(parse_requirement(f"{key}<=0"), table)
        st = _status(table)
        if st is not None:
            v = np.where(st != 0, np.inf, v)
        fin = v[~np.isnan(v)]
        pct[key] = {"unit": parse_requirement(f"{key}<=0").unit, "n": int(fin.size),
                    "n_not_applicable": int(v.size - fin.size),
                    **{f"p{p}": (percentile_bounds(fin, p / 100, c) if fin.size else None)
                       for p in PERCENTILES}}
    return {"confidence": c, "requirements": per, "all": together, "percentiles": pct,
            "arrays": {"passed_all": all_pass, **arrays}}
