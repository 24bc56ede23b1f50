"""The fidelity gate of tuning.gradcheck: its table on a small case, the pass rule, and bad
input (one line, exit 2)."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from tuning import gradcheck as G

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.mark.slow  # ~30 s under load (--durations, shared 2-core VM)
def test_gate_table_on_a_small_case():
    import jax

    jax.config.update("jax_enable_x64", True)
    theta, delta, label = G.point("paper")
    # 8 directions x 2 x 8 scenarios: 128 lanes, the block size of the FD calls (one compilation)
    gs = G.GateSettings(estimator="smooth", n=8, draws=4, steps=(0.05, 0.1), sigma=0.1,
                        directions=8, t_final=1.5, dt=2e-3, dtype="float64", seed=7)
    gate = G.run_gate(theta, delta, gs)
    assert len(gate["rows"]) == len(G.STATS) * len(G.SEARCHED)
    assert {r["entry"] for r in gate["rows"]} == {G.THETA_NAMES[i] for i in G.SEARCHED}
    assert "alpha" not in {r["entry"] for r in gate["rows"]}  # alpha is not searched
    assert gate["cost_rollouts_per_scenario"] == 2 * gs.directions
    for r in gate["rows"]:
        assert all(np.isfinite(r[k]) for k in ("fd_0.05", "fd_0.1", "est")), r
        assert r["fd_se_0.1"] >= 0 and r["est_se"] >= 0
        # the rule, row by row: a significant FD slope must be matched in sign
        assert r["significant"] == (abs(r["fd_0.1"]) > 2 * r["fd_se_0.1"])
        assert r["sign_ok"] == (not r["significant"] or np.sign(r["est"]) == np.sign(r["fd_0.1"]))
    bad = [f"{r['stat']}/{r['entry']}" for r in gate["rows"] if not r["sign_ok"]]
    assert gate["mismatches"] == bad
    assert gate["passed"] == (not bad and gate["objective"]["cosine"] >= 0.9)
    md = G.markdown(gate)
    assert md.count("\n| ") == len(gate["rows"]) and ("PASS" in md) == gate["passed"]
    # the FD of one draw is the central difference of the true-sign statistic (by hand)
    from tuning.config import TuneConfig
    from tuning.engine import RolloutSettings, population_metrics
    from tuning.tuner import sample_batch

    cfg = TuneConfig(t_final=1.5, dt=2e-3, dist=G.scaled_dist(1.5))
    st = RolloutSettings(t_final=1.5, dt=2e-3, dtype="float64")
    goals = cfg.goals_()
    fds = []
    for d in range(gs.draws):
        b = sample_batch(cfg, gs.seed + d, gs.n)
        e = np.zeros(8)
        e[0] = 0.1
        t = population_metrics(np.stack([theta + e, theta - e] * 8), b, delta, st)
        fds.append((G.batch_stats(t[0], goals)[0] - G.batch_stats(t[1], goals)[0]) / 0.2)
    row = next(r for r in gate["rows"] if r["stat"] == "itae" and r["entry"] == "k11")
    assert row["fd_0.1"] == pytest.approx(np.mean(fds), rel=1e-9)
    assert row["fd_se_0.1"] == pytest.approx(np.std(fds, ddof=1) / 2, rel=1e-9)


@pytest.mark.slow  # ~15 s
def test_fd_estimator_is_measured_on_draws_of_its_own():
    """The gate's reference is a finite difference too: the ``fd`` estimator (the gradient
    tuner's central differences on a minibatch) is measured on scenarios the gate's FD never
    uses, so the check is whether a slope from one draw holds on others (by hand here)."""
    import jax

    jax.config.update("jax_enable_x64", True)
    from tuning.config import TuneConfig
    from tuning.engine import RolloutSettings, population_metrics
    from tuning.tuner import sample_batch

    theta, delta, _ = G.point("paper")
    gs = G.GateSettings(estimator="fd", n=8, draws=4, steps=(0.1,), sigma=0.05,
                        t_final=1.5, dt=2e-3, dtype="float64", seed=7)
    gate = G.run_gate(theta, delta, gs)
    assert gate["cost_rollouts_per_scenario"] == 2 * len(G.SEARCHED) == 14
    cfg = TuneConfig(t_final=1.5, dt=2e-3, dist=G.scaled_dist(1.5))
    st = RolloutSettings(t_final=1.5, dt=2e-3, dtype="float64")
    goals = cfg.goals_()
    e = np.zeros(8)
    e[0] = gs.sigma
    own, gates = [], []
    for d in range(gs.draws):
        for seed, acc in ((gs.seed + G.FD_DRAW_OFFSET + d, own), (gs.seed + d, gates)):
            t = population_metrics(np.stack([theta + e, theta - e]), sample_batch(cfg, seed, gs.n),
                                   delta, st)
            acc.append((G.batch_stats(t[0], goals)[0] - G.batch_stats(t[1], goals)[0]) / (2 * gs.sigma))
    row = next(r for r in gate["rows"] if r["stat"] == "itae" and r["entry"] == "k11")
    assert row["est"] == pytest.approx(np.mean(own), rel=1e-9)
    assert row["est_se"] == pytest.approx(np.std(own, ddof=1) / 2, rel=1e-9)
    assert row["est"] != pytest.approx(np.mean(gates), rel=1e-6)  # not the gate's scenarios


def test_objective_gradient_is_the_chain_rule_of_the_objective():
    goals = G.GateSettings and __import__("tuning.config", fromlist=["TuneConfig"]).TuneConfig().goals_()
    ref = np.array([1.0, 200.0, 100.0, 0.1, 0.0])
    rng = np.random.default_rng(0)
    s = ref * np.array([0.1, 1.1, 1.3, 1.5, 0.0]) + np.array([0, 0, 0, 0, 0.2])
    ds = rng.standard_normal((len(G.STATS), 8))
    g = G.objective_grad(s, ds, ref, goals)
    eps = 1e-6
    for i in range(8):
        num = (G.objective(s + eps * ds[:, i], ref, goals) - G.objective(s - eps * ds[:, i], ref, goals)) / (2 * eps)
        assert g[i] == pytest.approx(num, rel=1e-6, abs=1e-9)


@pytest.mark.parametrize("args,words", [
    (["--n", "0"], "--n 0 is invalid"), (["--n", "-3"], "--n -3 is invalid"),
    (["--t-final", "nan"], "--t-final nan"), (["--t-final", "-1"], "--t-final -1"),
    (["--h", "0"], "--h '0' is invalid"), (["--h", "nan"], "--h 'nan' is invalid"),
    (["--h", "0.1,-0.05"], "--h"), (["--draws", "3"], "--draws 3 is invalid"),
    (["--estimator", "adam"], "--estimator 'adam'"), (["--at", "README.md"], "--at README.md"),
    (["--at", "NOTHETA"], "not a tuned-gains file"), (["--gains", "no-such.json"], "no-such.json"),
])
def test_gradcheck_bad_input_gets_one_line_and_exit_2(tmp_path, capsys, args, words):
    (tmp_path / "NOTHETA").write_text('{"gains": {"k11": 1}}')
    args = [str(tmp_path / a) if a == "NOTHETA" else a for a in args]
    cwd = os.getcwd()
    os.chdir(ROOT)  # README.md
    try:
        assert G.main(args) == 2
    finally:
        os.chdir(cwd)
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("python -m tuning.gradcheck: error:"), err
    assert words in lines[0], lines[0]


def test_gradcheck_command_line_refuses_n_0_in_one_line():
    r = subprocess.run([sys.executable, "-m", "tuning.gradcheck", "--n", "0"],
                       capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert r.returncode == 2 and r.stderr.strip().splitlines() == [
        "python -m tuning.gradcheck: error: --n 0 is invalid: must be an integer >= 4"], r.stderr
