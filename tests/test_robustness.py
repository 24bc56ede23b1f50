"""The shifted scenario family of tuning.robustness, the robust search objective, the
training / validation mixtures, and the robustness CLI's bad input."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from tuning import robustness as R
from tuning.engine import TERMS

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
I = {t: i for i, t in enumerate(TERMS)}


def _leaves(sc):
    import jax

    return [np.asarray(x) for x in jax.tree_util.tree_leaves(sc)]


def test_the_family_is_named_seeded_and_deterministic():
    assert len(R.FAMILY) >= 4
    assert len(set(R.NAMES)) == len(R.NAMES) and len(set(R.SEEDS.values())) == len(R.NAMES)
    import dataclasses

    from spacejax import ScenarioDistribution

    base = ScenarioDistribution(**R.base_fields())
    for s in R.FAMILY:
        d = s.distribution()
        changed = {f.name for f in dataclasses.fields(d)
                   if not np.array_equal(np.asarray(getattr(d, f.name), float),
                                         np.asarray(getattr(base, f.name), float))}
        assert changed == set(s.changes), (s.name, changed)  # shifts exactly what it says
        a, b = s.sample(6), s.sample(6)
        for x, y in zip(_leaves(a), _leaves(b)):
            assert np.array_equal(x, y)  # same seed, same scenarios, every time
        # a slice is the same draw (scenario i depends on (seed, i) only)
        for x, y in zip(_leaves(s.sample(3, start=3)), _leaves(a.take(np.arange(3, 6)))):
            assert np.array_equal(x, y)
    # the members differ from each other (their own seeds and fields)
    lam = [np.asarray(s.sample(6).fault.lam) for s in R.FAMILY]
    assert all(not np.array_equal(lam[0], x) for x in lam[1:])


def test_family_shifts_lie_where_they_say():
    sc = {s.name: s.sample(200) for s in R.FAMILY}
    amp = np.asarray(sc["reference"].reference.amplitude)
    assert amp.max() > 1.0 and amp.min() >= 0.6  # beyond the training range 0.5-1.0
    lam = np.asarray(sc["faults"].fault.lam)
    both = np.mean(np.all(lam < 1, axis=1))
    assert both > 0.8 and lam[lam < 1].max() <= 0.5 and lam.min() >= 0.1
    lh0 = np.asarray(sc["initial"].lam_hat0)
    assert lh0.min() < 0.5 and lh0.max() > 1.5


def test_family_names_are_checked():
    assert [s.name for s in R.family(["faults", "reference"])] == ["reference", "faults"]
    with pytest.raises(ValueError, match="'nope'.*must be among"):
        R.family(["faults", "nope"])
    with pytest.raises(ValueError, match="robustness = 0 is invalid"):
        R.check_size(0, "robustness")


def _group_case():
    """Scenarios in three groups (20 with no fault, 20 with one, 20 with two failing joints),
    the paper's ITAE 1 everywhere; candidate ``uniform`` has ratio 0.05 in every group,
    ``uneven`` 0.01 in two groups and 0.12 in the third: a better pooled mean (0.0467 <
    0.05), but one group more than twice as bad."""
    from spacejax import FaultScenario, Scenarios, SineReference, paper_robot
    import jax

    n = 60
    nf = np.repeat([0, 1, 2], 20)
    lam = np.ones((n, 2))
    lam[nf >= 1, 0] = 0.5
    lam[nf == 2, 1] = 0.5
    rob = jax.tree_util.tree_map(lambda a: np.full(n, float(a)), paper_robot())
    from spacejax.rollout import PlantState

    sc = Scenarios(robot=rob, fault=FaultScenario(t_fault=np.full((n, 2), 10.0), lam=lam,
                                                  ramp=np.zeros((n, 2))),
                   reference=SineReference(amplitude=np.full((n, 2), 0.7), omega=np.ones((n, 2)),
                                           phase=np.zeros((n, 2)), offset=np.zeros((n, 2))),
                   x0=PlantState(np.zeros((n, 3)), np.zeros((n, 3))))

    def terms(itae):
        t = np.zeros((n, len(TERMS)))
        t[:, I["itae"]] = itae
        return t

    ref = terms(np.ones(n))
    uniform = terms(np.full(n, 0.05))
    uneven = terms(np.where(nf == 2, 0.12, 0.01))
    return sc, ref, uniform, uneven


def test_robust_objective_ranks_uniformly_good_above_good_on_average():
    from tuning.search import objective_value

    sc, ref, uniform, uneven = _group_case()
    masks = R.group_masks(sc)
    assert [int(masks[f"faults={k}"].sum()) for k in range(3)] == [20, 20, 20]
    pooled = {k: float(t[:, I["itae"]].mean() / ref[:, I["itae"]].mean())
              for k, t in (("uniform", uniform), ("uneven", uneven))}
    assert pooled["uneven"] < pooled["uniform"]  # the pooled mean prefers the uneven one
    f = lambda obj, t, k: objective_value(obj, t, ref, masks, pooled[k], group_min=10)
    assert f("mean", uneven, "uneven") < f("mean", uniform, "uniform")
    for obj in ("worst-group", "cvar-groups"):
        assert f(obj, uniform, "uniform") < f(obj, uneven, "uneven"), obj
    assert f("worst-group", uneven, "uneven") == pytest.approx(0.12)
    assert f("worst-group", uniform, "uniform") == pytest.approx(0.05)
    # and through the search's order: feasibility-first, then the objective
    from tuning.problem import Goals, rank_key

    base = {"success": 1.0, "tau": 1.0, "chattering": 1.0, "lam": 1.0}
    k_uni = rank_key({**base, "itae": pooled["uniform"],
                      "objective": f("worst-group", uniform, "uniform")}, Goals())
    k_une = rank_key({**base, "itae": pooled["uneven"],
                      "objective": f("worst-group", uneven, "uneven")}, Goals())
    assert k_uni < k_une


def test_group_ratio_is_inf_where_the_candidate_diverged_on_a_whole_group():
    sc, ref, uniform, _ = _group_case()
    masks = R.group_masks(sc)
    ok = np.ones(len(ref), bool)
    bad = ok.copy()
    bad[masks["faults=2"]] = False
    g = R.group_ratios(uniform[:, 0], ref[:, 0], bad, ok, masks)
    assert g["faults=2"] == math.inf and g["faults=1"] == pytest.approx(0.05)


def test_training_and_validation_mixtures_have_equal_minibatches_and_unseen_seeds():
    from tuning.config import quick_config
    from tuning.tuner import training_set

    c = quick_config(delta=[0.05, 0.08], mixture=0.5, select_set=32)
    nb, per = R.mixture_counts(c.minibatch, c.mixture, len(R.FAMILY))
    assert nb + per * len(R.FAMILY) == c.minibatch and per == 1
    sc, label = R.mixture(c.distribution(), c.mixture_seeds("train"), c.train_set, c.minibatch,
                          c.mixture, base=R.base_fields(c), t_final=c.t_final)
    assert len(sc) == c.train_set
    for k in range(c.train_set // c.minibatch):  # the same composition in every minibatch
        part = label[k * c.minibatch:(k + 1) * c.minibatch]
        assert np.bincount(part, minlength=len(R.FAMILY) + 1).tolist() == [nb] + [per] * len(R.FAMILY)
    (tr, comp), (sel, _) = training_set(c), training_set(c, "select")
    assert np.array_equal(comp, label)
    assert not np.array_equal(np.asarray(tr.fault.lam), np.asarray(sel.fault.lam[:32]))
    seeds = set(c.derived_seeds().values())
    assert len(seeds) == len(c.derived_seeds()) and not seeds & set(R.SEEDS.values())
    # mixture 0: the training distribution alone, the same draw as before mixtures existed
    from tuning.tuner import sample_batch

    c0 = quick_config(delta=[0.05, 0.08])
    for x, y in zip(_leaves(training_set(c0)[0]), _leaves(sample_batch(c0, c0.seed, c0.train_set))):
        assert np.array_equal(x, y)


def test_a_seed_that_would_draw_a_family_seed_is_refused():
    from tuning.config import HOLDOUT_SEED_OFFSET, TuneConfig

    bad = R.SEEDS["faults"] - HOLDOUT_SEED_OFFSET
    with pytest.raises(ValueError, match="robustness distribution 'faults'"):
        TuneConfig(seed=bad)


def test_a_gains_file_without_the_robustness_table_still_loads(tmp_path):
    import tuning
    from tuning.gainsfile import load_document
    from tuning.report import goals_line

    doc = load_document("default")
    old = {k: v for k, v in doc.items() if k not in ("robustness", "goals_met", "goals_missed")}
    p = tmp_path / "old.json"
    p.write_text(json.dumps(old))
    g = tuning.load_gains(str(p))
    assert g == tuning.load_gains("default")
    assert tuning.load_controller(str(p)).sign == "hard"
    assert goals_line(old).startswith("goals: not checked")
    theta, delta = R._theta_of(old, p)  # what the robustness CLI scores
    assert theta.shape == (8,) and delta.shape == (2,)


def _cli(args):
    return subprocess.run([sys.executable, "-m", "tuning.robustness"] + args,
                          capture_output=True, text=True, cwd=ROOT, timeout=300)


@pytest.mark.parametrize("args,words", [
    (["--gains", "default", "--distributions", "faults,nope"], "'nope'"),
    (["--gains", "default", "--robustness", "0"], "--robustness 0 is invalid"),
    (["--gains", "default", "--robustness", "-5"], "--robustness -5 is invalid"),
    (["--gains", "NOFILE.json"], "NOFILE.json"),
    (["--gains", "BADJSON"], "BADJSON"),
    (["--gains", "NOTHETA"], "not a tuned-gains file"),
    (["--gains", "default", "--lam-bounds", "2,1"], "--lam-bounds"),
    ([], "--gains FILE is required"),
])
def test_robustness_cli_bad_input_gets_one_line_and_exit_2(tmp_path, capsys, args, words):
    (tmp_path / "BADJSON").write_text("{not json")
    (tmp_path / "NOTHETA").write_text(json.dumps({"gains": {"k11": 1.0}}))
    args = [str(tmp_path / a) if a in ("BADJSON", "NOTHETA", "NOFILE.json") else a for a in args]
    assert R.main(args) == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("python -m tuning.robustness: error:"), err
    assert words in lines[0], lines[0]


def test_robustness_list_needs_no_gains_file(capsys):
    assert R.main(["--list"]) == 0
    out = capsys.readouterr().out
    assert all(f"`{name}`" in out for name in R.NAMES), out


def test_robustness_command_line_refuses_an_unknown_name_in_one_line():
    r = _cli(["--gains", "default", "--distributions", "nope"])
    assert r.returncode == 2, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "'nope'" in r.stderr, r.stderr


def test_optimize_refuses_robustness_0_and_names_the_flag(tmp_path):
    r = subprocess.run([sys.executable, "-m", "tuning.optimize", "--quick", "--out",
                        str(tmp_path / "o"), "--robustness", "0"], capture_output=True, text=True,
                       cwd=ROOT, timeout=300)
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [
        "python -m tuning.optimize: error: --robustness 0 is invalid: must be an integer >= 1"]


def test_ratio_constraints_hold_on_every_mixture_component():
    """A torque tail pooled over a mixture is set by its harshest component: a candidate
    that doubles the torque on the mild component passes the pooled tail, not the
    per-component one."""
    from tuning import search
    from tuning.problem import Goals

    class C:
        stats = search.Context.stats
        component_ratios = search.Context.component_ratios
        goals = Goals()

    n = 100
    comp = np.repeat([0, 1], 50)
    ref = np.zeros((n, len(TERMS)))
    ref[:, I["itae"]] = 1.0
    ref[:, I["chattering"]] = 1.0
    ref[:, I["lam_error"]] = 0.1
    ref[:, I["max_tau"]] = np.where(comp == 0, 100.0, 400.0)  # component 1 is the harsh one
    cand = ref.copy()
    cand[comp == 0, I["max_tau"]] = 200.0  # twice the paper's on the mild component
    from tuning.problem import ratios

    pooled = ratios(C().stats(cand), C().stats(ref))
    assert pooled["tau"] == pytest.approx(1.0)  # the pooled tail sees only component 1
    robust = C().component_ratios(dict(pooled), cand, ref, comp)
    assert robust["tau"] == pytest.approx(2.0) and robust["pooled"]["tau"] == pytest.approx(1.0)
    assert C().component_ratios(dict(pooled), cand, ref, np.zeros(n, int)) == pooled


def test_a_gains_file_that_missed_its_goals_warns_when_loaded(tmp_path):
    import warnings

    import spacejax as sj
    from tuning.gainsfile import load_document

    doc = dict(load_document("default"), goals_met=False,
               goals_missed={"held-out": ["success"], "faults": ["itae", "tau"]})
    p = tmp_path / "missed.json"
    p.write_text(json.dumps(doc))
    with pytest.warns(UserWarning, match=r"missed its goals \(held-out: success; faults: itae, tau\)"):
        g = sj.load_gains(str(p))
    assert g == sj.load_gains("default")
    doc["goals_met"] = True
    p.write_text(json.dumps(doc))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sj.load_gains(str(p))  # met: no warning


@pytest.mark.slow
def test_start_transient_check_bounds_the_full_horizon_torque_and_counts_its_cost():
    """The start-transient check (TuneConfig.start_set) runs its scenarios over the first
    start_horizon seconds: a candidate's max|tau| there is a lower bound of its full-horizon
    one, scenario by scenario; its cost is counted as that share of a full rollout; the
    paper's own start ratio is at most 1; and a candidate's torque ratio becomes the larger
    of the minibatch's and the start's (rescaled to the start margin)."""
    from tuning.config import quick_config
    from tuning.engine import population_metrics
    from tuning.tuner import Tuner

    c = quick_config(delta=[0.05, 0.08], start_set=16, start_horizon=1.0)
    tu = Tuner(c)
    tu.setup()
    ctx = tu.ctx
    assert len(ctx.start) == 16 and ctx.start_comp.tolist() == [0] * 8 + [1] * 8
    lam0 = np.asarray(ctx.start.lam_hat0)
    assert c.lam_hat0_range[0] <= lam0[:8].min() and lam0[:8].max() <= c.lam_hat0_range[1]
    assert 0.25 <= lam0[8:].min() < c.lam_hat0_range[0]  # the initial member's range
    theta = ctx.theta0.copy()
    theta[0] += 1.0  # k11 x e: a larger start transient
    thetas = np.stack([ctx.theta0, theta])
    s0 = ctx.spent
    r = ctx.start_ratios(thetas)
    assert ctx.spent - s0 == pytest.approx(2 * 16 * 1.0 / c.t_final)
    assert r[0] <= 1 + 1e-12
    short = population_metrics(thetas, ctx.start, ctx.delta, ctx.start_settings)
    full = population_metrics(thetas, ctx.start, ctx.delta, ctx.settings)
    it = I["max_tau"]
    assert np.all(short[..., it] <= full[..., it] * (1 + 1e-6))
    assert np.any(short[..., it] < full[..., it])  # the horizon is really shorter
    terms = ctx.values(thetas, 0, count=False)
    rat, _ = ctx.score(terms[1], 0)
    with_start, _ = ctx.score(terms[1], 0, {"start_tau": r[1]})
    assert with_start["tau"] == pytest.approx(max(rat["tau"], r[1] * ctx.start_scale))
    assert with_start["start_tau"] == pytest.approx(r[1])
    assert ctx.score(terms[1], 0, None)[0] == rat


@pytest.mark.parametrize("over, words", [
    (dict(start_set=25), "start_set = 25 is invalid: must be 0 or an even number >= 16"),
    (dict(start_set=8), "start_set = 8 is invalid: must be 0 or an even number >= 16"),
    (dict(start_set=16, start_horizon=60.0), "start_horizon = 60.0 is invalid: must be in"),
    (dict(start_set=16, start_margin=1.0), "start_margin = 1.0 is invalid: must be in [0, 1)"),
])
def test_start_set_settings_are_checked(over, words):
    from tuning.config import quick_config

    with pytest.raises(ValueError) as e:
        quick_config(delta=[0.05, 0.08], **over)
    assert words in str(e.value)


def test_optimize_refuses_a_start_horizon_beyond_the_run_in_one_line(tmp_path):
    r = subprocess.run([sys.executable, "-m", "tuning.optimize", "--quick", "--out",
                        str(tmp_path / "o"), "--start-set", "16", "--start-horizon", "60"],
                       capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "--start-horizon 60" in lines[0] and "[0.004, 6] s" in lines[0]


def test_stress_set_is_deep_faults_under_fast_references_and_counts_in_the_violation():
    """The stress check (TuneConfig.stress_set): its scenarios come from R.STRESS with the
    run's own seeds (never a family seed), the same ones every time, stress_set per
    minibatch; a candidate below the stress success rate is infeasible, by how far."""
    from tuning.config import quick_config
    from tuning.problem import Goals, violation
    from tuning.tuner import stress_set

    c = quick_config(delta=[0.05, 0.08], stress_set=4, select_set=32)
    a, b = stress_set(c), stress_set(c)
    assert len(a) == 4 * c.train_set // c.minibatch
    for x, y in zip(_leaves(a), _leaves(b)):
        assert np.array_equal(x, y)
    cols = a.columns()
    lam = np.where(cols["n_fail"] > 0, np.minimum(cols["lam_1"], cols["lam_2"]), np.nan)
    assert np.nanmax(lam) <= 0.2 and np.all(cols["amplitude_1"] >= 1.0)
    sel = stress_set(c, "select")
    assert not np.array_equal(np.asarray(sel.fault.lam), np.asarray(a.fault.lam))
    assert stress_set(quick_config(delta=[0.05, 0.08])) is None
    seeds = c.derived_seeds()
    assert "stress set" in seeds and not set(seeds.values()) & set(R.SEEDS.values())
    g = Goals()
    ok = {"itae": 0.5, "success": 1.0, "tau": 1.0, "chattering": 1.0, "lam": 1.0}
    assert violation(dict(ok, stress_success=0.9, stress_limit=0.85), g) == 0
    v1 = violation(dict(ok, stress_success=0.8, stress_limit=0.85), g)
    v2 = violation(dict(ok, stress_success=0.5, stress_limit=0.85), g)
    assert 0 < v1 < v2


@pytest.mark.parametrize("over, words", [
    (dict(stress_set=-1), "stress_set = -1 is invalid"),
    (dict(stress_success=0.0), "stress_success = 0.0 is invalid: must be in (0, 1]"),
    (dict(stress_success=1.5), "stress_success = 1.5 is invalid: must be in (0, 1]"),
])
def test_stress_settings_are_checked(over, words):
    from tuning.config import quick_config

    with pytest.raises(ValueError) as e:
        quick_config(delta=[0.05, 0.08], **over)
    assert words in str(e.value)


def test_goals_selection_rule_prefers_itae_among_finalists_within_half_the_margins():
    """With no finalist feasible at the training margins, "margins" takes the least
    violation (here the worst ITAE), "goals" the best objective among those within half
    the margins; a finalist feasible at the full margins wins under both rules."""
    from tuning import search
    from tuning.problem import Goals, rank_key

    g = Goals(margin=0.15, chattering_margin=0.05, lam_margin=0.1)  # tau limit 1.02
    base = {"success": 0.998, "chattering": 1.0, "lam": 1.0}
    a = dict(base, itae=0.13, tau=1.03, objective=0.13)   # least violation
    b = dict(base, itae=0.09, tau=1.07, objective=0.09)   # within half the margin (1.11)
    c = dict(base, itae=0.05, tau=1.16, objective=0.05)   # beyond it
    pick = lambda rule, rs: min(range(len(rs)), key=lambda i: search.selection_key(
        rs[i], rank_key(rs[i], g), g, rule))
    assert pick("margins", [a, b, c]) == 0
    assert pick("goals", [a, b, c]) == 1
    ok = dict(base, itae=0.2, tau=1.0, objective=0.2)
    assert pick("margins", [a, b, c, ok]) == 3 and pick("goals", [a, b, c, ok]) == 3
    # the start check counts at the same tightened limit, unscaled
    assert search.goal_violation(dict(b, start_tau=1.15, tau_main=1.07), g) > 0
    assert search.goal_violation(dict(b, start_tau=1.05, tau_main=1.07), g) == 0
    from tuning.config import quick_config

    with pytest.raises(ValueError, match="select_rule = 'best' is invalid: must be one of margins, goals"):
        quick_config(select_rule="best")


def test_faults_member_on_its_own_and_components_as_objective_groups():
    """``components="base-faults-shifted"`` holds the ``faults`` member apart (group 2) from
    the other members (1) and the training distribution (0); with ``component_groups`` the
    worst-group objective also sees each component, so a candidate bad only on the faults
    member's scenarios (which the scenario groups mix with others) is ranked below a
    uniformly good one."""
    from tuning.config import TuneConfig
    from tuning.search import objective_value, with_components
    from tuning.tuner import constraint_groups

    comp = np.array([0, 1, 2, 3, 4, 5, 0, 2])
    c = TuneConfig(components="base-faults-shifted")
    faults = R.NAMES.index("faults") + 1
    assert faults == 2
    assert constraint_groups(c, comp).tolist() == [0, 1, 2, 1, 1, 1, 0, 2]
    with pytest.raises(ValueError, match="component_groups = 1 is invalid"):
        TuneConfig(component_groups=1)
    with pytest.raises(ValueError, match="needs a group objective"):  # would do nothing
        TuneConfig(component_groups=True, mixture=0.5)
    with pytest.raises(ValueError, match="needs a group objective"):
        TuneConfig(component_groups=True, objective="worst-group")
    assert TuneConfig(component_groups=True, objective="worst-group", mixture=0.5).component_groups

    sc, ref, uniform, _ = _group_case()
    groups = np.tile([0, 1, 2], 20)  # every scenario group holds each component equally
    bad = uniform.copy()
    bad[groups == 2, I["itae"]] = 0.11  # worse on component 2 only
    masks = R.group_masks(sc)
    pooled = lambda t: float(t[:, I["itae"]].mean())
    plain = objective_value("worst-group", bad, ref, masks, pooled(bad), group_min=10)
    # diluted in every scenario group: at most 7 of the 20 of faults=1 are component 2
    assert plain == pytest.approx((0.05 * 13 + 0.11 * 7) / 20)
    both = with_components(masks, groups)
    assert sorted(k for k in both if k.startswith("component=")) == \
        ["component=0", "component=1", "component=2"]
    assert objective_value("worst-group", bad, ref, both, pooled(bad), group_min=10) == \
        pytest.approx(0.11)
    assert objective_value("worst-group", uniform, ref, both, pooled(uniform), group_min=10) == \
        pytest.approx(0.05)
    assert with_components(masks, np.zeros(60, int)) is masks
