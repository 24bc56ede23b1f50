"""The constrained tuner: the methods on a toy problem with a known constrained optimum,
the population engine against simulate, the CLI (bad options, unwritable --out, corrupt
checkpoint, resume = uninterrupted) and the shipped gains."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

import spacejax as sj
from tuning import search
from tuning.config import TuneConfig, quick_config
from tuning.engine import TERMS, RolloutSettings, population_grads, population_metrics
from tuning.params import N_THETA, from_gains, to_gains
from tuning.problem import Goals, rank_key, ratios, statistics, violation

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
I = {t: i for i, t in enumerate(TERMS)}


# --------------------------------------------------------------------------- toy problem

class ToyContext:
    """A Context whose 'rollouts' are analytic: per scenario n,

    itae_n = 1 + |theta - a|^2 + 0.1 n/N, chattering_n = 1 + theta[0], the other terms at
    the reference. With the paper reference at theta = 0 and the chattering limit
    1.5 x (1 - margin) = 1.35, the constrained optimum is theta = (0.35, a[1:]).
    """

    score = search.Context.score
    stats = search.Context.stats
    rescore = search.Context.rescore
    component_ratios = search.Context.component_ratios
    extras = search.Context.extras  # no start-transient or stress set: adds nothing
    with_extra = search.Context.with_extra
    start_ratios = search.Context.start_ratios
    stress_rates = search.Context.stress_rates
    start = stress_parts = None

    def __init__(self, a, n=8, population=8):
        self.a = np.asarray(a, float)
        self.goals = Goals()
        self.minibatch, self.population, self.parts, self.spent = n, population, [None], 0.0
        self.n = n
        self.ref = [statistics(self._terms(np.zeros(N_THETA)), self.goals)]
        self.ref_all = self.ref[0]
        self.theta0 = np.zeros(N_THETA)
        # the pooled objective; the finalists are re-scored on the one "training part"
        self.objective, self.group_min, self.masks = "mean", 1, [{}]
        self.ref_terms = [self._terms(np.zeros(N_THETA))]
        self.select_parts, self.select_ref = [None], self.ref_all
        self.select_ref_terms, self.select_masks = self.ref_terms[0], {}
        self.comp = [np.zeros(n, int)]  # one mixture component: the pooled constraints
        self.select_comp = self.comp[0]

    def _eval(self, thetas, batch):
        return np.stack([self._terms(t) for t in np.atleast_2d(thetas)])

    def _terms(self, th):
        t = np.zeros((self.n, len(TERMS)))
        t[:, I["itae"]] = 1 + np.sum((th - self.a) ** 2) + 0.1 * np.arange(self.n) / self.n
        t[:, I["chattering"]] = 1 + th[0]
        t[:, I["max_tau"]] = 1.0
        t[:, I["lam_error"]] = 1.0
        return t

    def values(self, thetas, part, count=True):
        thetas = np.atleast_2d(thetas)
        self.spent += len(thetas) * self.n
        return np.stack([self._terms(t) for t in thetas])

    def grads(self, theta, part):
        self.spent += search.GRAD_COST * self.n
        jac = np.zeros((self.n, len(TERMS), N_THETA))
        jac[:, I["itae"]] = 2 * (theta - self.a)
        jac[:, I["chattering"], 0] = 1.0
        return self._terms(theta), jac


# A[2] (u_alpha) = theta0[2]: CMA-ES does not move alpha (search.FIXED)
A = np.array([1.0, -0.5, 0.0, 0.3, 0.2, -0.2, 0.1, 0.4])
OPT = np.r_[0.35, A[1:]]


@pytest.mark.parametrize("name,budget", [("cmaes", 8 * 8 * 150), ("gradient", 8 * 25 * 400),
                                         ("hybrid", 8 * 8 * 150 + 8 * 25 * 200)])
def test_methods_find_the_constrained_optimum_of_a_toy_problem(name, budget):
    ctx = ToyContext(A)
    kw = {"gradient": dict(lr=0.02, mu=20.0), "hybrid": dict(lr=0.01, mu=20.0, split=0.5)}.get(name, {})
    method = search.make_method(name, np.zeros(N_THETA), budget=budget, population=8, seed=1, **kw)
    res = search.run(method, ctx, budget)
    assert res.key[0] == 0, res.ratios  # feasible
    # the active constraint holds to within the tolerance, the free coordinates at a
    assert res.theta[0] == pytest.approx(0.35, abs=0.02)
    assert np.max(np.abs(res.theta[1:] - A[1:])) < 0.05, res.theta
    assert res.ratios["chattering"] <= 1.35 + 1e-9
    if name == "cmaes":
        assert res.theta[2] == 0.0  # alpha is not searched


def test_random_search_is_feasible_but_a_floor():
    ctx = ToyContext(A)
    res = search.run(search.make_method("random", np.zeros(N_THETA), budget=8 * 8 * 20,
                                        population=8, seed=0), ctx, 8 * 8 * 20)
    assert res.key[0] == 0
    assert np.linalg.norm(res.theta - OPT) > 0.05  # far from the optimum on this budget


class _SlowToy(ToyContext):
    """The toy problem whose every value call takes ``dt`` seconds of wall time."""

    def __init__(self, *a, dt=0.02, **kw):
        super().__init__(*a, **kw)
        self.dt = dt

    def values(self, thetas, part, count=True):
        import time

        time.sleep(self.dt)
        return super().values(thetas, part, count)


@pytest.mark.parametrize("name", ["cmaes", "hybrid", "random", "gradient"])
def test_a_time_budget_stops_the_search_and_stamps_every_candidate(name):
    budget = 10 ** 8  # never reached: the clock stops the search
    ctx = _SlowToy(A)
    method = search.make_method(name, np.zeros(N_THETA), budget=budget, population=8, seed=1)
    res = search.run(method, ctx, budget, time_budget=0.5)
    walls = [h["wall_s"] for h in res.history]  # a step's candidates share its end time
    steps = sorted(set(walls))
    assert steps[-1] >= 0.5 and all(w < 0.5 for w in steps[:-1])  # the crossing step ends it
    assert steps[0] > 0 and walls == sorted(walls)
    assert res.search_spent < budget
    if name == "cmaes":  # the epsilon schedule follows the rollouts the time buys
        assert method.budget == pytest.approx(res.search_spent, rel=0.3)
    if name == "hybrid":  # it switched to the gradient at about split (0.6) of the time
        cma = [h["wall_s"] for h in res.history if h["method"] == "cmaes"]
        assert method.grad is not None and 0.15 < max(cma) < 0.5, max(cma)


def test_incumbents_and_time_to_target_follow_the_search_order():
    from tuning.compare import incumbents, time_to_target

    h = [{"wall_s": 1.0, "feasible": False, "score": 3.0},
         {"wall_s": 1.0, "feasible": False, "score": 2.0},
         {"wall_s": 2.5, "feasible": True, "score": 0.5},   # feasible beats any violation
         {"wall_s": 4.0, "feasible": False, "score": 0.1},
         {"wall_s": 5.0, "feasible": True, "score": 0.3}]
    assert incumbents(h, [0.5, 1.0, 2.0, 3.0, 4.5, 6.0]) == [None, 1, 1, 2, 2, 4]
    rat = lambda x: {"itae": x}
    trace = [(10.0, rat(0.2), True), (20.0, rat(0.08), False), (30.0, rat(0.09), True)]
    assert time_to_target(trace, 0.1) == 30.0  # met all goals *and* the target
    assert time_to_target(trace, 0.05) is None


def test_the_search_starts_where_asked_and_the_ratios_stay_against_the_paper():
    from tuning import Tuner, load_gains

    tuner = Tuner(quick_config(start="default", delta=[0.05, 0.2], holdout=0))
    tuner.setup()
    paper = from_gains(sj.paper_gains(), tuner.delta).theta
    start = from_gains(load_gains("default"), tuner.delta).theta
    np.testing.assert_array_equal(tuner.ctx.theta0, paper)  # the reference of every ratio
    np.testing.assert_allclose(tuner.method.center(), start)
    assert not np.allclose(start, paper)
    with pytest.raises(ValueError, match="start = 'nope.json' is invalid"):
        quick_config(start="nope.json")


def test_feasibility_first_order():
    g = Goals()
    ok = {"itae": 0.5, "success": 1.0, "tau": 1.0, "chattering": 1.0, "lam": 1.0}
    bad = dict(ok, itae=0.01, tau=1.2)  # better objective, violates tau (limit 1.08)
    assert violation(ok, g) == 0 and violation(bad, g) > 0
    assert rank_key(ok, g) < rank_key(bad, g)
    worse_bad = dict(bad, tau=1.5)
    assert rank_key(bad, g) < rank_key(worse_bad, g)
    assert violation(dict(ok, success=0.99), g) > 0


# --------------------------------------------------------------------------- engine

T, DT = 2.0, 2e-3


def _batch(n=4):
    from spacejax.sweep import ScenarioDistribution, sample_scenarios

    return sample_scenarios(5, n, ScenarioDistribution(
        onset_min=0.5, onset_max=1.5, ramp_max=0.5, lam_hat0_min=0.5, lam_hat0_max=1.5,
        v0_max=0.2)).numpy()


@pytest.mark.slow  # ~30 s under load (--durations, shared 2-core VM)
def test_population_metrics_equal_simulate_with_each_scenarios_initial_state():
    b = _batch()
    delta = np.array([0.05, 0.08])
    th = np.stack([from_gains(sj.paper_gains(), delta).theta, np.full(N_THETA, 0.1)])
    settings = RolloutSettings(t_final=T, dt=DT, dtype="float64")
    out = population_metrics(th, b, delta, settings, devices=1)
    for p in range(2):
        g = to_gains(th[p], delta)
        for i in range(len(b)):
            one = b.get(i)
            m = sj.simulate(one["robot"], sj.smftc(g, lam_hat0=b.lam_hat0[i], v0=b.v0[i]),
                            one["fault"], one["reference"], x0=one["x0"], model=sj.paper_robot(), t_final=T, dt=DT,
                            metrics_only=True, dtype="float64")
            want = [np.sum(m.itae_post), np.sum(m.chattering), np.max(m.max_tau),
                    np.mean(m.lam_error_last), np.max(m.rms_error_last), float(m.status != 0)]
            # vmapped vs one-by-one code: rounding only (no divergence on 2 s)
            np.testing.assert_allclose(out[p, i], want, rtol=1e-7, atol=1e-12)
    # the initial state matters: the same scenarios with lam_hat0 = 1.5 differ
    b2 = dataclasses.replace(b, lam_hat0=np.full_like(b.lam_hat0, 1.5))
    assert not np.allclose(population_metrics(th, b2, delta, settings, devices=1), out)


@pytest.mark.slow  # ~48 s under load (--durations, shared 2-core VM)
def test_tanh_jacobian_matches_central_differences_of_the_tanh_rollout():
    b = _batch(2)
    delta = np.array([0.05, 0.08])
    th = from_gains(sj.paper_gains(), delta).theta
    settings = RolloutSettings(t_final=T, dt=DT, dtype="float64", width=0.05)
    _, jac = population_grads(th, b, delta, settings, devices=1)
    h = 1e-5

    def tanh_terms(t):
        g = to_gains(t, delta)
        rows = []
        for i in range(len(b)):
            one = b.get(i)
            m = sj.simulate(one["robot"], sj.smftc(g, lam_hat0=b.lam_hat0[i], v0=b.v0[i],
                                                   sign="tanh", sign_width=0.05),
                            one["fault"], one["reference"], x0=one["x0"], model=sj.paper_robot(), t_final=T, dt=DT,
                            metrics_only=True, dtype="float64")
            rows.append([np.sum(m.itae_post), np.sum(m.chattering), np.mean(m.lam_error_last)])
        return np.array(rows)

    for k in (0, 1, 5):  # k11, k12, eps
        e = np.zeros(N_THETA)
        e[k] = h
        fd = (tanh_terms(th + e) - tanh_terms(th - e)) / (2 * h)
        got = jac[0][:, [I["itae"], I["chattering"], I["lam_error"]], k]
        np.testing.assert_allclose(got, fd, rtol=2e-4, atol=1e-8)


# --------------------------------------------------------------------------- CLI

CLI = [sys.executable, "-m", "tuning.optimize", "--quick", "--quiet", "--holdout", "8",
       "--delta", "0.05,0.08"]


def _cli(args, **kw):
    return subprocess.run(CLI + args, capture_output=True, text=True, cwd=ROOT, **kw)


_BAD_OPTIONS = [["--budget", "0"], ["--time-budget", "0"], ["--time-budget", "inf"],
                ["--method", "adam"], ["--start", "no-such-gains.json"], ["--lam-hat0", "1,x"],
                ["--max-tau", "-1"], ["--minibatch", "7"], ["--cpu-devices", "999"],
                ["--t-final", "nan"], ["--lam-bounds", "0.5,0.1"], ["--lam-bounds", "0.1"]]


@pytest.mark.parametrize("extra", _BAD_OPTIONS)
def test_bad_options_exit_2_with_one_line(tmp_path, capsys, extra):
    """In this process (tuning.cli.main, as ``python -m tuning.optimize`` runs it): each
    started interpreter costs ~2 s of CPU importing JAX; the next test runs the real
    command line once. A warning would be a second stderr line there, so none may be
    issued here either."""
    import signal
    import warnings

    from spacejax import _interrupt
    from tuning import cli

    handler, state = signal.getsignal(signal.SIGINT), dict(_interrupt._state)
    try:
        with warnings.catch_warnings(record=True) as w:
            warnings.simplefilter("always")
            rc = cli.main(CLI[3:] + ["--out", str(tmp_path / "o")] + extra)
    finally:  # main() installs the Ctrl-C flag handler; give pytest its own back
        signal.signal(signal.SIGINT, handler)
        _interrupt._state.update(state)
    err = capsys.readouterr().err
    assert rc == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("python -m tuning.optimize: error:"), err
    assert [str(x.message) for x in w] == []
    assert not (tmp_path / "o" / "config.json").exists()


def test_bad_option_exits_2_with_one_line_from_the_command_line(tmp_path):
    r = _cli(["--out", str(tmp_path / "o")] + _BAD_OPTIONS[0])
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("python -m tuning.optimize: error:"), r.stderr
    assert not (tmp_path / "o" / "config.json").exists()


@pytest.mark.slow  # ~15 s under load (--durations, shared 2-core VM)
def test_unwritable_out_is_refused_before_any_work():
    r = _cli(["--out", "/proc/spacejax-no-such-dir"])
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1 and "/proc/spacejax-no-such-dir" in r.stderr


@pytest.mark.slow  # ~36 s under load (--durations, shared 2-core VM)
def test_resume_needs_a_checkpoint_and_a_corrupt_one_gets_one_line(tmp_path):
    out = tmp_path / "o"
    r = _cli(["--out", str(out), "--resume"])
    assert r.returncode == 2 and "holds no checkpoint" in r.stderr
    out.mkdir()
    (out / "config.json").write_text(json.dumps(quick_config(delta=[0.05, 0.08]).to_dict()))
    (out / "state.pkl").write_bytes(b"\x80\x04truncated")
    r = _cli(["--out", str(out), "--resume"])
    assert r.returncode == 2, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "state.pkl" in r.stderr, r.stderr
    (out / "config.json").write_text("{not json")
    r = _cli(["--out", str(out), "--resume"])
    assert r.returncode == 2 and "config.json" in r.stderr and len(r.stderr.strip().splitlines()) == 1


#: per method: (config changes, rollouts past which the run is stopped); CMA-ES runs 100
#: generations of 4 (a covariance pickled inexactly once showed only after tens of
#: generations), hybrid is stopped in its gradient phase, after the CMA-ES one
_RESUME_RUNS = {"cmaes": ({"budget": 6400}, 1600), "random": ({"budget": 6400}, 1600),
                "gradient": ({"budget": 2000}, 400),
                "hybrid": ({"budget": 2400, "split": 0.2}, 480),
                "gradient-fd": ({"budget": 2400, "grad_estimator": "fd", "lr_final": 0.01,
                                 "lr": 0.1, "mu": 3.0, "mu_final": 30.0}, 480)}


@pytest.mark.slow  # 43 s for the four on the 2-core VM
@pytest.mark.parametrize("method", sorted(_RESUME_RUNS))
def test_resumed_run_equals_an_uninterrupted_one(tmp_path, method):
    """Every method, stopped after a checkpointed step (its state pickled to DIR, as the
    CLI's Ctrl-C leaves it) and resumed from DIR, ends with the gains, ratios and rollouts
    of the uninterrupted run, bit for bit (the CLI's SIGINT and --resume: the test below)."""
    from tuning.tuner import Tuner

    over, past = _RESUME_RUNS[method]
    cfg = quick_config(delta=[0.05, 0.08], holdout=0, method=method.split("-")[0], **over)
    full = Tuner(cfg, None)
    full.setup()
    want = full.run()
    # the report's step cost (tuning.report.step_cost_text) is what the last step spent
    from tuning.report import step_cost_text

    last = want["spent"]["search"] - want["spent"]["last_step_from"]
    assert f"costs {last / cfg.minibatch:g} x {cfg.minibatch} rollouts" in step_cost_text(cfg)

    class Stop(Exception):
        pass

    out = str(tmp_path)
    first = Tuner(cfg, out)
    first.setup()

    def stop_past(spent, *a):
        if spent > past:
            raise Stop

    with pytest.raises(Stop):
        first.run(progress=stop_past)
    again = Tuner(cfg, out)
    again.setup()
    again.load()
    assert past < again.ctx.spent < cfg.budget
    got = again.run()
    assert np.array_equal(got["theta"], want["theta"])
    assert got["ratios"] == want["ratios"]
    assert got["spent"] == want["spent"]


@pytest.mark.slow
def test_cli_quick_run_writes_gains_that_load_and_reproduce(cli_run):
    out, r = cli_run
    assert r.returncode == 0, r.stderr[-2000:]  # gradient/hybrid: no pickling error any more
    doc = json.loads((out / "tuned_gains.json").read_text())
    assert {"gains", "constraint", "validation", "training", "config", "robustness"} <= set(doc)
    # the file and the summary say whether the goals were met (a --quick run misses some)
    missed = {k: [g for g, ok in v["goal_met"].items() if not ok]
              for k, v in [("held-out", doc["validation"])] + list(doc["robustness"]["distributions"].items())}
    missed = {k: v for k, v in missed.items() if v}
    assert doc["goals_met"] is (not missed) and doc["goals_missed"] == missed
    line = [ln for ln in r.stdout.splitlines() if ln.startswith("goals: ")]
    assert len(line) == 1 and (("MISSED" in line[0]) == bool(missed)), r.stdout
    assert set(doc["robustness"]["distributions"]) == {"reference", "faults", "timing", "payload",
                                                       "initial"}
    report = (out / "report.md").read_text()
    assert "tau (tail mean / paper tail mean)" in report and "## Robustness" in report
    sp = doc["training"]["spent"]
    assert sp["total"] == sp["search"] + sp["selection"] and sp["search"] >= sp["budget"]
    assert f"Search budget {sp['budget']:.0f} rollouts, {sp['search']:.0f} spent by the search" in report
    assert doc["controller"]["lam_bounds"] == [0.05, 2.0]  # what the sweep's --gains applies
    c = doc["constraint"]
    for i, k in enumerate(("k21", "k22")):  # eq. (32) in the written file
        assert doc["gains"][k] == pytest.approx(c["alpha_over_beta"] + c["rho"][i], rel=1e-12)
        assert 0 < c["rho"][i] <= 2 * c["delta"][i]
    for f in ("report.md", "config.json", "history.json", "state.pkl"):
        assert (out / f).exists(), f
    import tuning

    import contextlib
    import warnings

    with (pytest.warns(UserWarning, match="missed its goals") if missed
          else contextlib.nullcontext()):
        warnings.simplefilter("always")
        g = tuning.load_gains(str(out / "tuned_gains.json"))
    assert all(getattr(g, k) == doc["gains"][k] for k in doc["gains"])
    # the same again without --force is refused; with --force only its outputs are replaced
    (out / "mine.txt").write_text("keep")
    r = _cli(["--out", str(out)])
    assert r.returncode == 2 and "--force" in r.stderr


# --------------------------------------------------------------------------- shipped gains

def test_shipped_default_gains_load_and_carry_their_held_out_table():
    import tuning
    from tuning.gainsfile import load_document

    g = tuning.load_gains("default")
    assert isinstance(g, sj.SMFTCGains)
    doc = load_document("default")
    v = doc["validation"]
    assert v["n"] >= 1000 and v["sign"] == "hard"
    assert set(v["goal_met"]) == {"itae", "success", "tau", "chattering", "lam"}
    c = doc["constraint"]
    for i, k in enumerate(("k21", "k22")):
        assert getattr(g, k) == pytest.approx(c["alpha_over_beta"] + c["rho"][i], rel=1e-12)
    ctrl = tuning.load_controller("default")
    assert ctrl.sign == "hard" and tuple(np.asarray(ctrl.lam_bounds)) == tuple(doc["controller"]["lam_bounds"])


# --------------------------------------------------------------------------- hard sign

@pytest.mark.slow  # tracing only (the warning is raised while JAX traces a derivative): ~20 s
def test_differentiating_a_hard_sign_controller_warns_and_names_the_alternatives():
    import warnings

    def loss(sign):
        def f(k1):
            g = sj.SMFTCGains(k11=k1, k12=0.8, k21=0.1, k22=0.2, alpha=4.5, Gamma=0.1, eps=3.0)
            m = sj.simulate(sj.paper_robot(), sj.smftc(g, sign=sign), sj.paper_fault(),
                            t_final=0.2, dt=2e-3, metrics_only=True)
            return m.itae[0] + m.chattering[1]
        return f

    # make_jaxpr traces what jax.grad / jax.jacfwd would compile, without compiling it
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        jax.make_jaxpr(jax.grad(loss("hard")))(0.15)
        jax.make_jaxpr(jax.jacfwd(loss("hard")))(0.15)
    hits = [x for x in w if issubclass(x.category, sj.HardSignGradientWarning)]
    assert len(hits) >= 2 and "'tanh'" in str(hits[0].message) and "'ste'" in str(hits[0].message)
    with warnings.catch_warnings(record=True) as w:  # plain simulation and smooth signs: none
        warnings.simplefilter("always")
        jax.make_jaxpr(loss("hard"))(0.15)
        jax.make_jaxpr(jax.grad(loss("tanh")))(0.15)
        jax.make_jaxpr(jax.grad(loss("ste")))(0.15)
    assert not [x for x in w if issubclass(x.category, sj.HardSignGradientWarning)]


# --------------------------------------------------------------------------- every method: run, Ctrl-C, resume

#: per method: extra flags (budgets that give the search a few seconds, so that a Ctrl-C
#: sent after a checkpoint lands mid-search) and the rollouts a checkpoint must have spent
#: before the Ctrl-C (hybrid: past its switch to the gradient part, so that the Adam state
#: goes through the checkpoint)
#: the CLI test's run: (flags, rollouts past which it is interrupted: after the CMA-ES phase)
_CLI_RUN = (["--method", "hybrid", "--budget", "2400", "--split", "0.2", "--lam-bounds",
             "0.05,2"], 480)


@pytest.fixture(scope="module")
def compile_cache(tmp_path_factory):
    return str(tmp_path_factory.mktemp("compile-cache"))


@pytest.fixture(scope="module")
def cli_run(tmp_path_factory, compile_cache):
    """One uninterrupted ``--quick`` command-line run (hybrid: CMA-ES, then gradient steps,
    so both kinds of state go through its checkpoint): its outputs are checked by
    test_cli_quick_run_..., and it is the reference of the Ctrl-C / --resume test."""
    out = tmp_path_factory.mktemp("cli-run") / "o"
    r = _cli(["--out", str(out), "--compile-cache", compile_cache] + _CLI_RUN[0], timeout=900)
    return out, r


def _checkpoint_spent(out) -> float:
    import pickle

    try:
        with open(os.path.join(out, "state.pkl"), "rb") as fh:
            return float(pickle.load(fh)["spent"])
    except (OSError, EOFError, pickle.UnpicklingError, KeyError):
        return -1.0


def test_a_pickled_cmaes_state_resumes_bit_for_bit():
    """A CMA-ES state pickled mid-search (as the checkpoint does) and loaded again goes on
    exactly as the uninterrupted one: the cmaes package stores the covariance as its upper
    triangle and mirrors it on loading, while in memory it is symmetric only to rounding
    (before the fix the resumed mean differed by 6.5e-15 after 40 generations)."""
    import pickle

    def run(split=None):
        ctx = ToyContext(A)
        m = search.CMAES(np.zeros(N_THETA), sigma0=0.3, population=8, seed=0, budget=8 * 8 * 40)
        for g in range(40):
            if g == split:
                m = pickle.loads(pickle.dumps(m))
            m.step(ctx)
        return m.center(), m.opt._C

    (a, ca), (b, cb) = run(), run(split=17)
    assert np.array_equal(a, b) and np.array_equal(ca, cb)


@pytest.mark.slow
def test_cli_run_ctrl_c_and_resume_to_the_same_result(tmp_path, compile_cache, cli_run):
    """The command line: SIGINT mid-search exits 130 in one line naming --resume, and
    --resume ends with the uninterrupted run's gains. One method, hybrid, whose checkpoint
    holds both kinds of state (CMA-ES, then gradient steps); every method's resume is
    checked in process above, through the same checkpoint file."""
    import signal
    import time

    extra, past = _CLI_RUN
    # the reference's flags, without its held-out scoring (it comes after the search)
    args = CLI + ["--compile-cache", compile_cache] + extra + ["--holdout", "0"]
    cut = tmp_path / "cut"
    full, r = cli_run
    assert r.returncode == 0, r.stderr[-3000:]
    want = json.loads((full / "tuned_gains.json").read_text())

    p = subprocess.Popen(args + ["--quiet", "--out", str(cut)], cwd=ROOT, text=True,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    t0 = time.time()
    while _checkpoint_spent(cut) <= past and p.poll() is None and time.time() - t0 < 300:
        time.sleep(0.02)
    assert p.poll() is None, "the run ended before it could be interrupted"
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=300)
    assert p.returncode == 130, err[-3000:]
    assert len(err.strip().splitlines()) == 1 and "--resume" in err, err
    assert not (cut / "tuned_gains.json").exists()

    r = subprocess.run(CLI[:3] + ["--out", str(cut), "--resume", "--compile-cache", compile_cache],
                       capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    at = [ln for ln in r.stderr.splitlines() if ln.startswith("resuming at ")]
    assert at, r.stderr[-2000:]
    spent, budget = (float(x) for x in at[0].split()[2].split("/"))
    assert past < spent < budget  # it really stopped mid-search
    got = json.loads((cut / "tuned_gains.json").read_text())
    assert got["theta"] == want["theta"]
    assert got["training"]["ratios"] == want["training"]["ratios"]
    assert got["training"]["spent_rollouts"] == want["training"]["spent_rollouts"]


# --------------------------------------------------------------------------- tail statistic

#: the tail sizes at the sample sizes in use, by hand: ceil(0.02 n), at least 3 (quick
#: minibatch 16 and training set 32, gradcheck 64, minibatch 128, an odd 150 where 0.02 n
#: is an integer only up to rounding, training / validation set 512, held-out 1000)
_TAIL = {16: 3, 32: 3, 64: 3, 128: 3, 150: 3, 256: 6, 512: 11, 1000: 20, 1024: 21}


@pytest.mark.parametrize("n", sorted(_TAIL))
def test_tail_statistic_at_the_sizes_in_use(n):
    from tuning.problem import tail_count, tail_mean

    g = Goals()
    assert g.tau_tail == 0.02
    k = _TAIL[n]
    assert tail_count(n, g.tau_tail) == k
    x = np.random.default_rng(n).permutation(n).astype(float)  # values 0 .. n-1, shuffled
    assert tail_mean(x, g.tau_tail) == pytest.approx(n - (k + 1) / 2, rel=0, abs=1e-12)
    # the statistic the constraint uses, and the rows its gradient averages
    terms = np.zeros((n, len(TERMS)))
    terms[:, I["max_tau"]] = x
    terms[:, I["itae"]] = 1.0
    assert statistics(terms, g)["tau_tail"] == tail_mean(x, g.tau_tail)
    jac = np.zeros((n, len(TERMS), N_THETA))
    jac[:, I["max_tau"], 0] = x  # d tau / d theta_0 = tau: the mean over the tail rows is the tail mean
    ref = dict(statistics(terms, g), lam=1.0, chattering=1.0)
    grads = search.batch_gradients(terms, jac, ref, g)
    lim = g.limits()["tau"]
    assert grads["tau"][1][0] == pytest.approx((n - (k + 1) / 2) / ref["tau_tail"] / lim, rel=1e-12)


def test_gradient_method_with_smoothed_constraint_slopes_finds_the_toy_optimum():
    """--grad-estimator mixed: the ITAE slope pathwise, the constraint slopes by antithetic
    Gaussian smoothing of the values (8 direction pairs per step)."""
    ctx = ToyContext(A)
    budget = 8 * (16 + 25) * 400
    method = search.make_method("gradient", np.zeros(N_THETA), budget=budget, population=8,
                                seed=1, lr=0.02, mu=20.0, estimator="mixed")
    res = search.run(method, ctx, budget)
    assert res.key[0] == 0, res.ratios
    assert res.theta[0] == pytest.approx(0.35, abs=0.02)
    assert np.max(np.abs(res.theta[1:] - A[1:])) < 0.05, res.theta
    with pytest.raises(ValueError, match="estimator = 'adam' is invalid"):
        search.make_method("gradient", np.zeros(N_THETA), budget=1, population=8, seed=0,
                           estimator="adam")


def test_gradient_method_with_central_difference_slopes_finds_the_toy_optimum():
    """--grad-estimator fd: central differences of the values along each searched entry
    (1 + 2 x 7 candidates per step, every one kept as a candidate), with the cosine step
    size schedule (--lr-final)."""
    ctx = ToyContext(A)
    budget = 8 * 15 * 300
    method = search.make_method("gradient", np.zeros(N_THETA), budget=budget, population=8,
                                seed=1, lr=0.05, lr_final=0.005, mu=20.0, estimator="fd",
                                sigma=0.05)
    res = search.run(method, ctx, budget)
    assert len(res.history) == 15 * method.it  # the center and its 14 neighbours per step
    assert res.key[0] == 0, res.ratios
    assert res.theta[0] == pytest.approx(0.35, abs=0.02)
    assert np.max(np.abs(res.theta[1:] - A[1:])) < 0.05, res.theta
    assert res.theta[2] == 0.0  # alpha is not searched


def test_method_gradient_takes_its_preset_under_the_flags_given():
    """``--method gradient`` runs with GRADIENT_PRESET (central differences, Adam 0.1 ->
    0.01, population 15, twice the budget) unless a flag says otherwise; other methods and
    --quick's sizes keep theirs."""
    from tuning.cli import build_config, parser
    from tuning.config import GRADIENT_PRESET

    def cfg(*flags):
        return build_config(parser().parse_args(["--out", "x", *flags]))

    c = cfg("--method", "gradient")
    assert {k: getattr(c, k) for k in GRADIENT_PRESET} == GRADIENT_PRESET
    assert c == TuneConfig.for_method("gradient")
    c = cfg("--method", "gradient", "--lr", "0.2", "--grad-estimator", "tanh")
    assert (c.lr, c.grad_estimator, c.population, c.lr_final) == (0.2, "tanh", 15, 0.01)
    c = cfg("--method", "gradient", "--quick")
    assert (c.grad_estimator, c.lr_final, c.mu, c.mu_final) == ("fd", 0.01, 3.0, 30.0)
    assert (c.budget, c.population) == (quick_config().budget, quick_config().population)
    for flags in ((), ("--method", "hybrid"), ("--method", "cmaes")):
        c = cfg(*flags)
        assert (c.grad_estimator, c.lr, c.lr_final, c.budget) == ("tanh", 0.05, None, 64000)
        assert (c.mu, c.mu_final) == (10.0, None)


def test_comparisons_give_the_gradient_its_own_defaults_at_the_common_budget():
    from tuning.compare import method_config

    c = method_config(TuneConfig(budget=5000), "gradient")
    assert (c.grad_estimator, c.lr, c.lr_final, c.population, c.budget) == ("fd", 0.1, 0.01, 15, 5000)
    c = method_config(TuneConfig(grad_estimator="mixed", population=4), "gradient")
    assert (c.grad_estimator, c.population, c.lr) == ("mixed", 4, 0.1)  # what was set stays
    assert method_config(TuneConfig(), "hybrid") == TuneConfig(method="hybrid")


def test_step_size_and_penalty_schedules_follow_the_budget():
    m = search.GradientAL(np.zeros(N_THETA), lr=0.1, lr_final=0.01, budget=1000.0)
    r = [m.rate(s) for s in np.linspace(0, 1200, 13)]
    assert r[0] == pytest.approx(0.1) and r[5] == pytest.approx(0.055)
    assert r[10] == pytest.approx(0.01) and r[12] == pytest.approx(0.01)  # past the budget
    assert all(a >= b for a, b in zip(r, r[1:]))
    assert search.GradientAL(np.zeros(N_THETA), lr=0.1, budget=1000.0).rate(500) == 0.1
    m.rescale(2000.0)  # a time budget's estimate: the schedule stretches
    assert m.rate(1000) == pytest.approx(0.055)
    p = search.GradientAL(np.zeros(N_THETA), mu=3.0, mu_final=30.0, budget=1000.0)
    assert [p.penalty(s) for s in (0, 500, 700, 850, 1000, 2000)] == pytest.approx(
        [3.0, 3.0, 3.0, 3.0 * 10 ** 0.5, 30.0, 30.0])  # a ramp over the last 30 %
    assert search.GradientAL(np.zeros(N_THETA), mu=3.0, budget=1000.0).penalty(500) == 3.0
    with pytest.raises(ValueError, match="lr_final = 0 is invalid"):
        TuneConfig(lr_final=0)


@pytest.mark.slow  # ~30 s: two methods, one seed, 2 s of search each (smoke settings)
def test_equal_wallclock_comparison_runs_and_traces_the_incumbents():
    from tuning import compare_methods

    jax.config.update("jax_enable_x64", True)
    r = compare_methods("smoke", methods=("cmaes", "gradient"), time_budget=2.0, trace_n=4,
                        trace_every=1.0)
    assert r["time_budget_s"] == 2.0 and r["budget"] is None
    for m in ("cmaes", "gradient"):
        (run,) = r["runs"][m]
        assert 0 < run["search_spent"] < 10 ** 8  # the clock, not the rollouts, stopped it
        assert run["wall_s"] >= 2.0
        assert [t for t, _, _ in run["trace"]] == [1.0, 2.0][-len(run["trace"]):]
        assert "time_to_target_s" in run and "reached_target" in r["summary"][m]
    assert r["trace"]["target_itae"] == r["summary"]["cmaes"]["median_itae"]


def test_equal_wallclock_benchmark_refuses_bad_input_in_one_line(tmp_path, capsys):
    from benchmarks import equal_wallclock

    out = tmp_path / "r.json"
    assert equal_wallclock.main(["--out", str(out), "--seeds", "0,x"]) == 2
    out.write_text("{}")
    assert equal_wallclock.main(["--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all("error:" in e for e in err), err
    assert "--seeds '0,x' is invalid" in err[0] and "--force" in err[1]
    assert out.read_text() == "{}"  # never written over without --force
