"""Requirement parsing and evaluation (spacejax.requirements) and the sign-off statistics
(spacejax.signoff) against SciPy."""

import math

import numpy as np
import pytest
import scipy.stats as st

from spacejax import requirements as rq
from spacejax import signoff as so
from spacejax.metrics import Metrics


# ------------------------------------------------------------------------- parsing


@pytest.mark.parametrize("text, metric, op, thr, cols", [
    ("max_tau<=300", "max_tau", "<=", 300.0, ["max_tau_1", "max_tau_2"]),
    (" rms_post <= 0.05 ", "rms_post", "<=", 0.05, ["rms_error_post_1", "rms_error_post_2"]),
    ("max_tau_2<150", "max_tau_2", "<", 150.0, ["max_tau_2"]),
    ("t_fail>1e3", "t_fail", ">", 1000.0, ["t_fail"]),
    ("max_momentum>=-1", "max_momentum", ">=", -1.0, ["max_momentum"]),
    ("status==ok", "status", "==", 0.0, ["status"]),
    ("status!=bound", "status", "!=", 2.0, ["status"]),
    ("status==non-finite", "status", "==", 1.0, ["status"]),
])
def test_parse(text, metric, op, thr, cols):
    r = rq.parse_requirement(text)
    assert (r.metric, r.op, r.threshold, r.columns()) == (metric, op, thr, cols)
    assert rq.parse_requirement(r.text) == r  # the canonical text parses back


@pytest.mark.parametrize("text, words", [
    ("max_torque<=300", ["max_torque", "unknown", "max_tau [N m]", "rms_post [rad]"]),
    ("max_tau=300", ["'='", "<="]),
    ("max_tau=<300", ["'=<'", "<="]),
    ("max_tau==300", ["'=='", "<= < >= >"]),
    ("status<=ok", ["status", "== or !="]),
    ("status==broken", ["broken", "ok, non-finite, bound"]),
    ("max_tau<=nan", ["nan", "finite number in N m"]),
    ("rms_post<=inf", ["inf", "finite number"]),
    ("rms_post<=abc", ["abc", "finite number"]),
    ("max_tau 300", ["METRIC OP VALUE"]),
    ("t_fail_1>3", ["t_fail_1", "unknown"]),  # t_fail is not per joint
])
def test_bad_requirements_name_the_expression_and_what_is_accepted(text, words):
    with pytest.raises(ValueError) as e:
        rq.parse_requirement(text)
    msg = str(e.value)
    assert repr(text) in msg
    for w in words:
        assert w in msg, (w, msg)


def test_every_metric_maps_to_metrics_fields_with_a_unit():
    assert {f for f, _, _ in rq.METRICS.values()} == set(Metrics._fields)
    assert all(u for _, u, _ in rq.METRICS.values())
    assert set(rq.PER_JOINT) < set(Metrics._fields)


def test_duplicates_refused():
    with pytest.raises(ValueError, match="twice"):
        rq.parse_requirements(["max_tau<=3", "max_tau <= 3.0"])


# ------------------------------------------------------------------------- evaluation


def _cols():
    # 5 scenarios: per-joint max_tau, status, lam_settling_time with NaN (healthy joints)
    return {"max_tau_1": np.array([10.0, 300.0, 5.0, 400.0, 1.0], np.float32),
            "max_tau_2": np.array([20.0, 100.0, 301.0, 1.0, np.inf]),
            "status": np.array([0, 0, 0, 0, 2], np.int32),
            "rms_error_last_1": np.array([0.001, 0.02, 0.0, 0.0, np.inf]),
            "rms_error_last_2": np.array([0.0, 0.0, 0.01, 0.0, np.inf]),
            "lam_settling_time_1": np.array([np.nan, 2.0, np.nan, np.inf, np.inf]),
            "lam_settling_time_2": np.array([np.nan, np.nan, 7.0, 1.0, np.inf])}


def test_evaluate_pass_and_signed_margin_in_units():
    c = _cols()
    p, m = rq.evaluate(rq.parse_requirement("max_tau<=300"), c)
    np.testing.assert_array_equal(p, [True, True, False, False, False])
    np.testing.assert_array_equal(m, [280.0, 0.0, -1.0, -100.0, -np.inf])
    p, m = rq.evaluate(rq.parse_requirement("max_tau<300"), c)  # strict: margin 0 fails
    np.testing.assert_array_equal(p, [True, False, False, False, False])
    p, m = rq.evaluate(rq.parse_requirement("max_tau_1>=5"), c)
    np.testing.assert_array_equal(p, [True, True, True, True, False])
    np.testing.assert_array_equal(m, [5.0, 295.0, 0.0, 395.0, -4.0])
    p, m = rq.evaluate(rq.parse_requirement("status==ok"), c)
    np.testing.assert_array_equal(p, [True, True, True, True, False])
    np.testing.assert_array_equal(m, [1, 1, 1, 1, -1])
    p, m = rq.evaluate(rq.parse_requirement("lam_settling_time<=5"), c)  # NaN: not applicable
    np.testing.assert_array_equal(p, [True, True, False, False, False])
    np.testing.assert_array_equal(m, [np.nan, 3.0, -2.0, -np.inf, -np.inf])


def test_default_requirements_are_the_success_rule():
    c = _cols()
    reqs = rq.default_requirements(0.01)
    assert [r.text for r in reqs] == ["status==ok", "rms_last<0.01"]
    together = np.logical_and(*[rq.evaluate(r, c)[0] for r in reqs])
    last = np.fmax(c["rms_error_last_1"], c["rms_error_last_2"])
    np.testing.assert_array_equal(together, (c["status"] == 0) & (last < 0.01))
    np.testing.assert_array_equal(together, [True, False, False, True, False])


def test_missing_column_is_named():
    with pytest.raises(ValueError, match="no column chattering_1"):
        rq.evaluate(rq.parse_requirement("chattering<=3"), _cols())


# ------------------------------------------------------------------------- statistics


@pytest.mark.parametrize("a, b, x", [(1, 1, 0.3), (5, 3, 0.7), (0.5, 0.5, 0.01), (1000, 3, 0.999),
                                     (2995, 1, 0.999), (30, 70, 0.31), (1e4, 12, 0.9985)])
def test_betainc_is_scipys(a, b, x):
    assert so.betainc(a, b, x) == pytest.approx(st.beta.cdf(x, a, b), rel=1e-11, abs=1e-300)


@pytest.mark.parametrize("q, a, b", [(0.05, 1, 1), (0.05, 937, 64), (0.95, 3, 998),
                                     (0.01, 99990, 11), (0.5, 2, 2), (1e-6, 4, 5)])
def test_beta_ppf_is_scipys(q, a, b):
    assert so.beta_ppf(q, a, b) == pytest.approx(st.beta.ppf(q, a, b), rel=1e-11)


@pytest.mark.parametrize("k, n, c", [(0, 10, 0.95), (1, 10, 0.95), (937, 1000, 0.95),
                                     (1000, 1000, 0.95), (2995, 2995, 0.95), (1109, 1109, 0.95),
                                     (99990, 100000, 0.99), (999999, 1000000, 0.95),
                                     (5, 100, 0.5), (50, 100, 0.9)])
def test_clopper_pearson_lower_is_scipys_one_sided_exact_bound(k, n, c):
    lo = so.clopper_pearson_lower(k, n, c)
    ref = st.binomtest(k, n, alternative="greater").proportion_ci(confidence_level=c).low
    # the two-sided exact interval at confidence 2c - 1 has the same lower end
    two = st.binomtest(k, n).proportion_ci(confidence_level=2 * c - 1, method="exact").low
    assert lo == pytest.approx(ref, rel=1e-9, abs=1e-300)
    assert lo == pytest.approx(two, rel=1e-9, abs=1e-300)
    up = so.clopper_pearson_upper(k, n, c)
    ref_up = st.binomtest(k, n, alternative="less").proportion_ci(confidence_level=c).high
    assert up == pytest.approx(ref_up, rel=1e-9)


def test_zero_failures_bound_is_exact_and_conservative_unlike_wilson():
    # with n passes of n, the CP bound solves p^n = 1 - c
    for n in (10, 1109, 2995):
        assert so.clopper_pearson_lower(n, n, 0.95) == pytest.approx(0.05 ** (1 / n), rel=1e-12)
    wilson = st.binomtest(100, 100, alternative="greater").proportion_ci(0.95, method="wilson").low
    assert so.clopper_pearson_lower(100, 100, 0.95) < wilson  # Wilson claims more


@pytest.mark.parametrize("p, c, k, n", [(0.999, 0.95, 0, 2995), (0.9973, 0.95, 0, 1109)])
def test_runs_needed_the_papers_numbers(p, c, k, n):
    assert so.runs_needed(p, c, k) == n
    assert n == math.ceil(math.log(1 - c) / math.log(p))


@pytest.mark.parametrize("p, c, k", [(0.999, 0.95, 1), (0.999, 0.95, 5), (0.99, 0.9, 3),
                                     (0.9973, 0.99, 2), (0.9, 0.5, 0)])
def test_runs_needed_with_failures_is_the_smallest_n_scipy_accepts(p, c, k):
    n = so.runs_needed(p, c, k)
    ok = lambda m: st.binomtest(m - k, m, alternative="greater").proportion_ci(c).low >= p
    assert ok(n) and not ok(n - 1)


@pytest.mark.parametrize("args, name", [((1.0, 0.95), "reliability"), ((0.9, 0.0), "confidence"),
                                        ((0.9, float("nan")), "confidence"),
                                        ((0.9, 0.95, -1), "failures"),
                                        ((0.9, 0.95, 1.5), "failures")])
def test_runs_needed_refuses_bad_input_by_name(args, name):
    with pytest.raises(ValueError, match=name):
        so.runs_needed(*args)


def test_percentile_bounds_ranks_are_scipys_binomial_order_statistics():
    rng = np.random.default_rng(0)
    for n, q, c in [(100, 0.9, 0.95), (1000, 0.99, 0.95), (59, 0.95, 0.95), (300, 0.5, 0.9)]:
        x = rng.normal(size=n)
        b = so.percentile_bounds(x, q, c)
        r = b["upper_rank"]  # smallest r with P(Bin(n, q) <= r - 1) >= c
        assert st.binom.cdf(r - 1, n, q) >= c > st.binom.cdf(r - 2, n, q)
        s = b["lower_rank"]  # largest s with P(Bin(n, q) >= s) >= c
        assert st.binom.sf(s - 1, n, q) >= c > st.binom.sf(s, n, q)
        xs = np.sort(x)
        assert b["upper"] == xs[r - 1] and b["lower"] == xs[s - 1]
        assert b["lower"] <= b["estimate"] <= b["upper"]
    # 59 runs are the fewest whose maximum bounds p95 at 95 % (Wilks)
    assert so.percentile_bounds(np.arange(59.0), 0.95, 0.95)["upper_rank"] == 59
    b = so.percentile_bounds(np.arange(58.0), 0.95, 0.95)
    assert b["upper"] is None and b["n_min_upper"] == 59


def test_percentile_upper_bound_covers_the_true_quantile_at_its_confidence():
    rng = np.random.default_rng(1)
    reps, n, q, c = 4000, 200, 0.9, 0.9
    true = st.expon.ppf(q)
    cover = np.mean([so.percentile_bounds(rng.exponential(size=n), q, c)["upper"] >= true
                     for _ in range(reps)])
    # exact coverage P(Bin(n, q) <= r - 1) of the rank used, within 3 standard errors
    r = so.percentile_bounds(np.arange(float(n)), q, c)["upper_rank"]
    exact = st.binom.cdf(r - 1, n, q)
    assert exact >= c
    assert abs(cover - exact) < 3 * math.sqrt(exact * (1 - exact) / reps)


def test_requirement_table_counts_rates_and_bounds():
    c = _cols()
    reqs = rq.parse_requirements(["max_tau<=300", "status==ok"])
    t = so.requirement_table(c, reqs, 0.9, percentile_keys=("max_tau",))
    a, b = t["requirements"]
    assert (a["n_pass"], a["n_fail"], a["rate"]) == (2, 3, 0.4)
    assert a["lower_bound"] == pytest.approx(
        st.binomtest(2, 5, alternative="greater").proportion_ci(0.9).low, rel=1e-9)
    assert (b["n_pass"], t["all"]["n_pass"]) == (4, 2)
    np.testing.assert_array_equal(t["arrays"]["passed_all"], [True, True, False, False, False])
    p = t["percentiles"]["max_tau"]["p50"]  # diverged scenario counts as +inf
    assert p["n"] == 5 and p["estimate"] == 301.0  # x_(3) of 20, 300, 301, 400, inf


def test_bad_confidence_named():
    for c in (0, 1, 1.5, -0.1, float("nan"), "x"):
        with pytest.raises(ValueError, match="confidence"):
            so.clopper_pearson_lower(3, 4, c)


def test_docs_list_every_metric_with_its_unit():
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "docs" / "sweeps.md").read_text()
    for name, (_, unit, _) in rq.METRICS.items():
        row = [ln for ln in text.splitlines() if ln.startswith("| `") and f"`{name}`" in ln.split("|")[1]]
        assert row, f"docs/sweeps.md has no metric row for {name}"
        assert f"| {unit} |" in row[0], (name, unit, row[0])


def test_margin_of_metrics_equals_evaluate_and_traces_in_jax():
    import jax
    import jax.numpy as jnp

    c = _cols()
    n = 5
    fields = {f: (np.stack([c[f"{f}_1"], c[f"{f}_2"]], axis=1) if f"{f}_1" in c
                  else np.asarray(c[f]) if f in c else np.zeros((n, 2) if f in rq.PER_JOINT else n))
              for f in Metrics._fields}
    m = Metrics(**fields)
    for text in ("max_tau<=300", "max_tau_1>=5", "status==ok", "lam_settling_time<=5"):
        r = rq.parse_requirement(text)
        np.testing.assert_array_equal(rq.margin_of_metrics(r, m), rq.evaluate(r, c)[1])
    r = rq.parse_requirement("max_tau<=300")
    g = jax.grad(lambda t: rq.margin_of_metrics(r, m._replace(max_tau=t)).sum())(
        jnp.asarray([[10.0, 20.0], [300.0, 100.0]]))
    np.testing.assert_array_equal(g, [[0.0, -1.0], [-1.0, 0.0]])  # the worse joint's
