"""spacejax.reliability: the estimators on analytic limit states with known probability
(FORM is exact for a linear g), the design-point search against the analytic u*, two
failure regions, determinism, the standard-space map against the sampler's distribution,
and the command line's bad input."""

import math

import numpy as np
import pytest

import spacejax as sj
from spacejax import reliability as R
from spacejax.cli import sweep as sweep_cli


def _phi_tail(beta):
    return 0.5 * math.erfc(beta / math.sqrt(2))


class Linear:
    """g(u) = beta - a.u / |a| per configuration (a dict config index -> (beta, a)); other
    configurations never fail. Failure probability sum_c P(c) Phi(-beta_c)."""

    def __init__(self, dist, per_config):
        self.dist, self.configs, self.runs = dist, R.configurations(dist), 0
        self.per = {c: (b, np.asarray(a, float) / np.linalg.norm(a))
                    for c, (b, a) in per_config.items()}

    def _g(self, u, cfg):
        g = np.full(len(u), 10.0)
        for c, (b, a) in self.per.items():
            sel = np.asarray(cfg) == c
            g[sel] = b - u[sel] @ a
        return g

    def margins(self, u, cfg):
        self.runs += len(u)
        return self._g(np.asarray(u), cfg)[:, None], None

    def value(self, u, cfg):
        return self.margins(u, cfg)[0][:, 0]

    def gradient(self, u, cfg, binding=None):
        self.runs += len(u) * (R.D + 1)
        grad = np.zeros((len(u), R.D))
        for c, (b, a) in self.per.items():
            grad[np.asarray(cfg) == c] = -a
        return self._g(np.asarray(u), cfg), grad


ONE = sj.ScenarioDistribution(p_fail=(0.0, 1.0, 0.0), p_joint1=1.0, p_ramp=0.0)
A = np.zeros(R.D)
A[[0, 3, 7]] = (1.0, 2.0, -1.0)


@pytest.mark.parametrize("method", ["subset", "form-is", "cross-entropy"])
def test_linear_limit_state_estimate_matches_phi_minus_beta(method):
    beta = 3.5  # P = 2.33e-4
    ls = Linear(ONE, {0: (beta, A)})
    r = R.estimate(ls, method=method, budget=20_000, seed=1)
    p = _phi_tail(beta)
    assert r.interval[0] <= p <= r.interval[1], (r.estimate, r.interval, p)
    assert r.rel_std_error < 0.3
    assert r.runs <= 20_000


def test_gradient_design_point_lands_on_the_analytic_one():
    beta = 3.0
    ls = Linear(ONE, {0: (beta, A)})
    r = R.estimate(ls, method="form-is", budget=5_000, seed=0)
    u_star = beta * A / np.linalg.norm(A)
    np.testing.assert_allclose(r.design[0]["u"], u_star, atol=1e-6)
    assert r.design[0]["beta"] == pytest.approx(beta, abs=1e-6)


def test_two_failure_regions_are_both_found():
    """Faults on either joint: two configurations, each with its own failure region; one
    design point would miss half of the probability."""
    dist = sj.ScenarioDistribution(p_fail=(0.0, 1.0, 0.0), p_joint1=0.5, p_ramp=0.0)
    b1, b2 = 3.2, 3.4
    a2 = np.zeros(R.D)
    a2[[1, 9]] = (-1.0, 1.0)
    ls = Linear(dist, {0: (b1, A), 1: (b2, a2)})
    names = [c.name for c in ls.configs]
    assert names == ["joint 1 step", "joint 2 step"]
    p = 0.5 * _phi_tail(b1) + 0.5 * _phi_tail(b2)
    r = R.estimate(ls, method="form-is", budget=20_000, seed=3)
    assert [round(d["beta"], 6) for d in r.design] == [b1, b2]
    assert r.interval[0] <= p <= r.interval[1]
    assert r.estimate > 0.75 * p  # not the half a single design point would give


def test_cross_entropy_finds_both_failure_regions():
    """The same two regions without gradients: the proposal keeps a Gaussian per set of
    failing joints and a probability per configuration, and reports the most likely
    failing sample of each."""
    dist = sj.ScenarioDistribution(p_fail=(0.0, 1.0, 0.0), p_joint1=0.5, p_ramp=0.0)
    b1, b2 = 3.2, 3.4
    a2 = np.zeros(R.D)
    a2[[1, 9]] = (-1.0, 1.0)
    p = 0.5 * _phi_tail(b1) + 0.5 * _phi_tail(b2)
    r = R.estimate(Linear(dist, {0: (b1, A), 1: (b2, a2)}), method="cross-entropy",
                   budget=20_000, seed=3)
    assert sorted(d["configuration"] for d in r.design[1:]) == ["joint 1 step", "joint 2 step"]
    assert min(r.design[0]["q"]) > 0.2  # both configurations keep their share of the samples
    assert r.interval[0] <= p <= r.interval[1]
    assert r.estimate > 0.75 * p


@pytest.mark.parametrize("method", ["subset", "cross-entropy"])
def test_same_seed_same_bits(method):
    a = R.estimate(Linear(ONE, {0: (3.0, A)}), method=method, budget=3_000, seed=7)
    b = R.estimate(Linear(ONE, {0: (3.0, A)}), method=method, budget=3_000, seed=7)
    assert a.to_dict() == b.to_dict()


class Corner:
    """g(u) = b - min(-u_0, -u_5): failure needs both coordinates deep (a parallel system,
    not a half-space: FORM is not exact); P = Phi(-b)^2."""

    combine = staticmethod(np.minimum)

    def __init__(self, b):
        self.dist, self.configs, self.runs, self.b = ONE, R.configurations(ONE), 0, b

    def value(self, u, cfg):
        self.runs += len(u)
        u = np.asarray(u)
        return self.b - self.combine(-u[:, 0], -u[:, 5])


class Series(Corner):
    """g(u) = b - max(-u_0, -u_5): failure when either coordinate is deep (a series system:
    two lobes in one configuration, where one Gaussian fits neither); P = 1 - (1 - Phi(-b))^2."""

    combine = staticmethod(np.maximum)


def test_cross_entropy_fits_one_component_per_lobe():
    """Two lobes in one configuration: the proposal becomes a two-Gaussian mixture, one
    component on each lobe, and the estimate holds P."""
    b = 3.5
    p = 1 - (1 - _phi_tail(b)) ** 2
    r = R.estimate(Series(b), method="cross-entropy", budget=10_000, seed=0)
    comps = r.design[0]["proposal"][0]["components"]
    assert len(comps) == 2, comps
    deep = sorted((int(np.argmin(c["mu"])), min(c["mu"])) for c in comps)
    assert [d[0] for d in deep] == [0, 5] and all(d[1] < -b for d in deep), deep
    assert r.interval[0] <= p <= r.interval[1] and r.rel_std_error < 0.05


def test_cross_entropy_spreads_a_share_over_the_configurations_of_a_failing_set():
    """Only "joint 1 step + joint 2 step" fails: the levels give the other three
    configurations with both joints faulty almost no proposal, and before the sampling a
    quarter of the set's probability is spread back over all four by their probabilities
    (on the simulator's case B this took the intervals' coverage from 15/20 to 19/20,
    docs/reliability.md); the estimate still holds P."""
    dist = sj.ScenarioDistribution()
    names = [c.name for c in R.configurations(dist)]
    both = [i for i, n in enumerate(names) if "joint 1" in n and "joint 2" in n]
    target = names.index("joint 1 step + joint 2 step")
    ls = Linear(dist, {target: (3.5, A)})
    probs = np.array([c.prob for c in ls.configs])
    p = probs[target] * _phi_tail(3.5)
    r = R.estimate(ls, method="cross-entropy", budget=10_000, seed=0)
    q = np.array(r.design[0]["q"])
    mass = q[both].sum()
    for c in both:
        assert q[c] >= 0.25 * mass * probs[c] / probs[both].sum() - 1e-12, (names[c], q)
    assert r.interval[0] <= p <= r.interval[1], (r.estimate, p)
    no_spread = R._adaptive_cross_entropy(Linear(dist, {target: (3.5, A)}),
                                          np.random.default_rng(0), 10_000, within=0.0)
    assert min(no_spread["q"][c] for c in both if c != target) < 0.01, no_spread["q"]


class AnyOf(Corner):
    """g(u) = b - max_i u_i over all 24 coordinates: a series system of 24 lobes, which no
    Gaussian (nor a mixture of two) follows; P = 1 - (1 - Phi(-b))^24."""

    def value(self, u, cfg):
        self.runs += len(u)
        return self.b - np.asarray(u).max(axis=1)


def test_too_slow_separates_the_measured_cases():
    """The switch rule on the level records measured on the simulator's cases
    (docs/reliability.md, P(g <= level) per level): A and B come down about tenfold per
    level and go on; C, whose margin jumps, does not, and switches; a level at 0 never
    switches."""
    lv = lambda *ps: [{"level": 0.5, "p_level": p} for p in ps]
    assert not R._too_slow(lv(0.1, 0.019, 0.0042), 0.1)  # A, seed 4's third level
    assert not R._too_slow(lv(0.1, 0.025, 0.013), 0.1)  # B, seed 3
    assert R._too_slow(lv(0.1, 0.041, 0.023), 0.1)  # C, seed 1
    assert R._too_slow(lv(0.1, 0.067, 0.051), 0.1)  # C, seed 0
    assert R._too_slow(lv(0.1, 0.043, 0.021), 0.1)  # C, seed 8: the closest to the bound
    assert not R._too_slow(lv(0.1, 0.067), 0.1)  # not yet at the third level
    assert not R._too_slow(lv(0.1, 0.067)[:2] + [{"level": 0.0, "p_level": 0.05}], 0.1)


def test_slow_cross_entropy_levels_go_on_as_subset_simulation():
    """Where the cross-entropy levels come down too slowly (24 lobes), the default method
    spends the rest of the budget on subset simulation and says so; over 20 seeds (19
    switched, measured) its intervals hold P and the spread is the one it reports. The
    cross-entropy levels alone, without the switch: spread 0.24 over 10 seeds, every run
    short of the region (measured when the switch was added)."""
    b = 3.5
    p = 1 - (1 - _phi_tail(b)) ** R.D
    runs = [R.estimate(AnyOf(b), budget=10_000, seed=s) for s in range(20)]
    switched = [r for r in runs if r.method == "cross-entropy, then subset"]
    assert len(switched) >= 15, [r.method for r in runs]
    for r in switched:
        assert "subset simulation" in r.message and r.design[0]["cross_entropy_runs"] == 3000
        assert 9900 <= r.runs <= 10_000, r.runs
    est = np.array([r.estimate for r in runs]) / p
    covered = sum(r.interval[0] <= p <= r.interval[1] for r in runs)
    assert covered >= 17, covered
    assert abs(est.mean() - 1) < 3 * est.std(ddof=1) / math.sqrt(len(est)) + 0.02, est
    assert est.std(ddof=1) < 0.2, est


class Flat(Corner):
    """g = -1 where u_0 > b, else +1: a status margin (``status==ok``), with no distance to
    follow; P = Phi(-b)."""

    def value(self, u, cfg):
        self.runs += len(u)
        return np.where(np.asarray(u)[:, 0] > self.b, -1.0, 1.0)


@pytest.mark.parametrize("method", ["subset", "cross-entropy"])
def test_a_flat_margin_gives_plain_sampling_not_a_vanishing_estimate(method):
    """Ties: with the margin +-1 every level's p0 quantile is +1, shared by all samples.
    Subset simulation used to count each such level as a factor p0 = 0.1 and returned about
    1e-4 for P = 6.2e-3 (and 1e-28 for 2.3e-4 at b = 3.5); now it sees that the margin is flat, spends the budget on plain sampling
    (with the exact interval) and says so. The default switches to it (its levels cannot
    come down either)."""
    b = 2.5
    p = _phi_tail(b)
    runs = [R.estimate(Flat(b), method=method, budget=10_000, seed=s) for s in range(10)]
    for r in runs:
        assert "the margin is flat" in r.message and 0.3 < r.estimate / p < 3, (r.estimate, p)
    assert sum(r.interval[0] <= p <= r.interval[1] for r in runs) >= 8


@pytest.mark.parametrize("beta", [3.09, 3.72, 4.26])  # P = 1e-3, 1e-4, 1e-5
def test_subset_spends_the_whole_budget(beta):
    """The levels are planned so that the budget is spent, whatever the number of levels
    (before: budget / 5 per level, 74 % of the budget at P = 1e-4)."""
    budget = 3000
    r = R.estimate(Linear(ONE, {0: (beta, A)}), method="subset", budget=budget, seed=0)
    assert 0.95 * budget < r.runs <= budget, r.runs
    assert r.design[0]["levels"] >= 2, r.design  # P <= 1e-3: at least two levels at p0 = 0.1


@pytest.mark.parametrize("method", ["subset", "cross-entropy"])
@pytest.mark.parametrize("name, make, p", [
    ("linear", lambda: Linear(ONE, {0: (3.5, A)}), _phi_tail(3.5)),
    ("corner", lambda: Corner(2.0), _phi_tail(2.0) ** 2),
])
def test_standard_error_is_the_spread_over_seeds_and_its_interval_covers(method, name, make, p):
    """Over 100 seeds: the estimator's own standard error, root-mean-squared over the seeds,
    is the spread of its estimates (within 25 %: about 3 standard errors of a spread
    measured on 100 draws), and its 95 % intervals hold the true P at least 88 times (3
    binomial standard deviations below 95). The root mean square is the comparison: an
    estimate unbiased given its adapted levels or proposal has a mean squared error equal
    to the mean of its conditional variances, and where the standard error varies from seed
    to seed (the cross-entropy proposals do) its median lies below that (cross-entropy on
    the linear case: median 0.037, root mean square 0.042, spread 0.046)."""
    runs = [R.estimate(make(), method=method, budget=3000, seed=s) for s in range(100)]
    est = np.array([r.estimate for r in runs])
    spread = est.std(ddof=1) / p
    own = np.sqrt(np.mean([(r.rel_std_error * r.estimate) ** 2 for r in runs])) / p
    assert 0.8 <= own / spread <= 1.25, (own, spread)
    covered = sum(r.interval[0] <= p <= r.interval[1] for r in runs)
    assert covered >= 88, covered


@pytest.mark.parametrize("method", ["subset", "cross-entropy"])
def test_no_failure_gives_an_upper_bound_not_zero(method):
    r = R.estimate(Linear(ONE, {}), method=method, budget=2_000, seed=0)
    assert r.estimate == 0 and r.n_failures == 0
    assert 0 < r.interval[1] < 0.01 and "P <" in r.message


@pytest.mark.slow  # ~18 s under load (--durations, shared 2-core VM)
def test_configurations_sum_to_one_and_the_standard_space_gives_the_distribution():
    from scipy import stats

    d = sj.ScenarioDistribution(lam_hat0_min=0.5, lam_hat0_max=1.5, v0_max=0.2)
    cs = R.configurations(d)
    assert sum(c.prob for c in cs) == pytest.approx(1.0, abs=1e-12)
    rng = np.random.default_rng(0)
    u = rng.standard_normal((2000, R.D))
    sc = R.scenarios_from_normals(u, (True, True), (True, False), d)
    ref = sj.sample_scenarios(0, 2000, sj.ScenarioDistribution(
        p_fail=(0, 0, 1), p_ramp=0.0, lam_hat0_min=0.5, lam_hat0_max=1.5, v0_max=0.2)).numpy()
    for name, x, y in (("lam", sc.fault.lam, ref.fault.lam),
                       ("t_fault", sc.fault.t_fault, ref.fault.t_fault),
                       ("amplitude", sc.reference.amplitude, ref.reference.amplitude),
                       ("omega", sc.reference.omega, ref.reference.omega),
                       ("m2", sc.robot.m2, ref.robot.m2), ("q0", sc.x0.q, ref.x0.q),
                       ("lam_hat0", sc.lam_hat0, ref.lam_hat0), ("v0", sc.v0, ref.v0)):
        for j in range(np.ndim(x)):
            xs = np.asarray(x, float).reshape(len(u), -1)[:, j if np.ndim(x) > 1 else 0]
            ys = np.asarray(y, float).reshape(len(u), -1)[:, j if np.ndim(x) > 1 else 0]
            if np.ptp(ys) == 0:
                assert np.ptp(xs) == 0, name
                continue
            assert stats.ks_2samp(xs, ys).pvalue > 1e-3, (name, j)
    assert (np.asarray(sc.fault.ramp)[:, 1] == 0).all() and (np.asarray(sc.fault.ramp)[:, 0] > 0).all()


@pytest.mark.parametrize("args, what", [
    (["--require", "torque<=3"], "unknown"),
    (["--require", "max_tau<=300", "--budget", "10"], "--budget"),
    (["--require", "max_tau<=300", "--confidence", "1.5"], "--confidence"),
    (["--require", "max_tau=<300"], "operator"),
    (["--require", "max_tau<=300", "--lam-bounds", "2,1"], "--lam-bounds"),
])
def test_reliability_cli_bad_input_is_one_line_and_exit_2(tmp_path, capsys, args, what):
    out = tmp_path / "r"
    rc = sweep_cli.main(["reliability", "--out", str(out), *args])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and what in err[0], err
    assert not out.exists()


def test_reliability_cli_takes_the_gains_files_projection_bounds(tmp_path):
    """The controller is the sweep's for the same gains file: with the bounds it was tuned
    with (its controller.lam_bounds), unless --lam-bounds says otherwise."""
    import argparse
    import json

    from spacejax.cli import reliability as rel_cli
    from spacejax.cli.sweep import _lam_bounds
    from spacejax.io import read_gains_document

    doc = read_gains_document("default")
    doc["controller"] = {**doc.get("controller", {}), "lam_bounds": [0.05, 2.0]}
    path = tmp_path / "g.json"
    path.write_text(json.dumps(doc))
    base = ["--require", "max_tau<=300", "--gains", str(path)]
    for extra, want in (([], (0.05, 2.0)), (["--lam-bounds", "0.2,1.5"], (0.2, 1.5))):
        a = rel_cli._parser().parse_args(base + ["--out", str(tmp_path / f"o{len(extra)}")]
                                         + extra)
        _, _, controller = rel_cli._check(a)
        a.lock.release()
        assert tuple(np.ravel(controller.lam_bounds)) == pytest.approx(want)
        assert _lam_bounds(argparse.Namespace(lam_bounds=a.lam_bounds, controller="smftc",
                                              gains=str(path))) == pytest.approx(want)


@pytest.mark.slow
def test_reliability_cli_on_the_simulator_writes_its_outputs(tmp_path, capsys):
    """A requirement most scenarios fail, and one none fails: both say so (exit 2); a
    moderate one gives an estimate, its interval and the figures."""
    base = ["reliability", "--t-final", "1", "--onset-min", "0.2", "--onset-max", "0.5",
            "--budget", "1000", "--quiet"]
    out = tmp_path / "a"
    assert sweep_cli.main(base + ["--require", "max_tau<=1e5", "--out", str(out)]) == 2
    assert "no scenario failed" in capsys.readouterr().err
    assert (out / "reliability.json").exists()
    out = tmp_path / "b"
    assert sweep_cli.main(base + ["--require", "rms<=1e-6", "--out", str(out)]) == 2
    assert "every one of the first" in capsys.readouterr().err
    out = tmp_path / "c"
    assert sweep_cli.main(base + ["--require", "max_tau<=40", "--out", str(out)]) == 0
    assert "P(fail) =" in capsys.readouterr().out
    for f in ("reliability.json", "convergence.png", "design_point.png"):
        assert (out / f).exists(), f
