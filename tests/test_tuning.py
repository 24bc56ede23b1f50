"""The tuning package: parametrisation with eq. (32), delta estimate, loss gradients,
optimizer safety, the CLI (bad options, --resume) and the tuned_gains.json round trip.

Short horizons (0.4 s at 4 ms) keep the rollouts cheap; most of the time is compilation,
shared between tests through one rollout spec and batch size."""

from __future__ import annotations

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import spacejax as sj
from spacejax.sweep import ScenarioDistribution, sample_scenarios
from tuning import optimize
from tuning.delta import xi_series
from tuning.loss import LossWeights, Objective, RolloutSpec, width_schedule
from tuning.params import (LOG_BOUND, LOGIT_BOUND, N_THETA, constrain, constraint_residual,
                           from_gains, to_gains, unconstrain)

T, DT = 0.4, 4e-3
DIST = ScenarioDistribution(onset_min=0.05, onset_max=0.2, ramp_min=0.05, ramp_max=0.1)
DELTA = (0.05, 0.08)
# the CLI runs in tests: tiny horizon, faults inside it, few scenarios
CLI = ["--t-final", str(T), "--dt", str(DT), "--batch", "2", "--holdout", "4",
       "--delta", "0.05,0.08", "--onset-min", "0.05", "--onset-max", "0.2", "--ramp-min",
       "0.05", "--ramp-max", "0.1", "--select", "2", "--select-every", "2", "--quiet"]


@pytest.fixture(scope="module")
def scen():
    return sample_scenarios(3, 2, DIST)


def objective(mode="fwd", **kw):
    return Objective(RolloutSpec(t_final=T, dt=DT, checkpoint=10, **kw), LossWeights(), DELTA,
                     mode=mode)


def theta0():
    return from_gains(sj.paper_gains(), DELTA).theta


# --------------------------------------------------------------------------- parametrisation

def test_constraint_holds_and_params_in_range_for_random_theta():
    rng = np.random.default_rng(0)
    thetas = np.concatenate([rng.normal(0, 3, (200, N_THETA)), rng.normal(0, 200, (50, N_THETA)),
                             np.full((1, N_THETA), 1e6), np.full((1, N_THETA), -1e6)])
    for delta in ((0.05, 0.05), (0.3, 2.0)):
        d = np.asarray(delta)
        for th in thetas:
            c = constrain(jnp.asarray(th), jnp.asarray(d))
            k2 = np.array([float(c.k21), float(c.k22)])
            rho = np.asarray(c.rho)
            a, b = float(c.alpha), float(c.beta)
            assert np.allclose(k2, a / b + rho, rtol=1e-12, atol=0), th  # eq. (32)
            assert np.all(constraint_residual(c) <= 1e-12 * np.maximum(k2, 1e-300))
            assert np.all(rho > 0) and np.all(rho <= 2 * d)  # eq. (26)
            for name in ("k11", "k12", "alpha", "beta", "Gamma", "eps"):
                v = float(getattr(c, name))
                assert math.isfinite(v) and v > 0, (name, th)
                assert math.exp(-LOG_BOUND) * 0.999 <= v <= math.exp(LOG_BOUND) * 1.001
            sj.SMFTCGains(**{k: float(getattr(c, k)) for k in optimize.GAIN_FIELDS})  # validates


def test_unconstrain_inverts_constrain():
    rng = np.random.default_rng(1)
    for _ in range(20):
        th = rng.uniform(-5, 5, N_THETA)
        c = constrain(jnp.asarray(th), jnp.asarray(DELTA))
        back = unconstrain(float(c.k11), float(c.k12), float(c.alpha), float(c.beta),
                           float(c.Gamma), float(c.eps), np.asarray(c.rho), DELTA)
        assert np.allclose(back, th, atol=1e-9)
    assert abs(LOGIT_BOUND) > 5


def test_from_paper_gains_reproduces_k2_when_feasible():
    init = from_gains(sj.paper_gains(), (0.05, 0.08))
    assert init.exact, init.note
    c = init.constrained
    for k, v in dict(k11=0.15, k12=0.8, k21=0.1, k22=0.2, alpha=4.5, Gamma=0.1, eps=3.0).items():
        assert float(getattr(c, k)) == pytest.approx(v, rel=1e-9), k
    # k22 = 0.2 needs rho_2 >= 0.2 - alpha/beta with alpha/beta < k21 = 0.1: 2 delta_2 > 0.1
    bad = from_gains(sj.paper_gains(), (0.05, 0.04))
    assert not bad.exact and "infeasible" in bad.note
    assert np.all(constraint_residual(bad.constrained) < 1e-12)


# --------------------------------------------------------------------------- delta / xi

def test_phi_vanishes_for_the_nominal_model_at_zero_momentum():
    robot = sj.paper_robot()
    rng = np.random.default_rng(2)
    for _ in range(20):
        q = rng.uniform(-np.pi, np.pi, 3)
        qd_r = rng.uniform(-2, 2, 2)
        qd = np.concatenate([[float(sj.base_rate(robot, q, qd_r))], qd_r])
        m = sj.joint_model(robot, q, qd)
        assert np.max(np.abs(np.asarray(m.phi))) < 1e-12 * (1 + np.max(np.abs(np.asarray(m.Cbar))))
        # with momentum it does not vanish
        qd2 = qd + np.array([0.3, 0.0, 0.0])
        assert np.max(np.abs(np.asarray(sj.joint_model(robot, q, qd2).phi))) > 1e-4


def test_xi_comes_only_from_model_mismatch():
    nominal = sj.paper_robot()
    plant = sj.RobotParams(**{**{f: getattr(nominal, f) for f in
                                 ("m0", "m1", "J0", "J1", "l0", "l1", "l2", "a1", "a2")},
                              "m2": 3.6, "J2": 1.2})
    rng = np.random.default_rng(3)
    n = 16
    q = rng.uniform(-np.pi, np.pi, (n, 3))
    qd_r = rng.uniform(-1, 1, (n, 2))
    tau = rng.uniform(-5, 5, (n, 2))

    def states(robot):
        w0 = jax.vmap(lambda qq, ww: sj.base_rate(robot, qq, ww))(q, qd_r)
        return jnp.concatenate([w0[:, None], qd_r], axis=1)

    xi_exact = np.asarray(xi_series(nominal, nominal, q, states(nominal), tau))
    assert np.max(np.abs(xi_exact)) < 1e-10
    xi_mis = np.asarray(xi_series(plant, nominal, q, states(plant), tau))
    assert np.max(np.abs(xi_mis)) > 1e-3 and np.all(np.isfinite(xi_mis))


# --------------------------------------------------------------------------- loss and gradients

@pytest.mark.parametrize("mode", ["fwd", "rev"])
def test_loss_gradient_matches_central_differences(scen, mode):
    obj = objective(mode)
    obj.calibrate(theta0(), scen, 0.05)
    th = theta0() + np.array([0.1, -0.2, 0.05, 0.1, 0.2, -0.1, 0.3, -0.2])
    ev = obj.evaluate(th, scen, 0.05)
    assert ev.grad_dropped == 0 and np.all(np.isfinite(ev.grad))
    h = 1e-5
    fd = np.empty(N_THETA)
    for i in range(N_THETA):
        e = np.zeros(N_THETA)
        e[i] = h
        fd[i] = (obj.evaluate(th + e, scen, 0.05, grad=False).loss
                 - obj.evaluate(th - e, scen, 0.05, grad=False).loss) / (2 * h)
    assert np.allclose(ev.grad, fd, rtol=1e-4, atol=1e-7 * np.max(np.abs(fd))), (ev.grad, fd)


def _single(robot, fault, ref, x0):
    one = lambda t: jax.tree_util.tree_map(lambda a: np.asarray(a)[None], t)
    from tuning.worst_case import _Batch

    return _Batch(one(robot), one(fault), one(ref), sj.PlantState(*one(tuple(x0))))


def test_gradient_finite_at_S_zero_and_with_active_projection():
    robot, ref = sj.paper_robot(), sj.paper_reference()
    _, qd_d0, _ = sj.reference.evaluate(ref, 0.0)
    # on the reference with matching rates: e = ed = 0, so S(0) = 0 exactly
    x0 = sj.initial_state(robot, ref, qd_r=tuple(np.asarray(qd_d0)))
    fault = sj.step_fault((0.1, 0.15), (0.2, 0.5), (0.05, 0.05))
    batch = _single(robot, fault, ref, x0)
    obj = objective()
    ev = obj.evaluate(theta0(), batch, 0.05)
    assert math.isfinite(ev.loss) and np.all(np.isfinite(ev.grad)) and ev.grad_dropped == 0
    assert np.any(ev.grad != 0)
    # lam_hat starts on the lower projection bound and the fault pushes it against it
    obj_p = objective(lam_hat0=(0.1, 0.1))
    ctrl = obj_p.spec.controller(to_gains(jnp.asarray(theta0()), jnp.asarray(DELTA)), 0.05)
    tr = sj.simulate(robot, ctrl, fault, ref, t_final=T, dt=DT, x0=x0)
    assert np.any(np.asarray(tr.lam_hat) <= 0.1 + 1e-12)  # the clip is active
    ev = obj_p.evaluate(theta0(), batch, 0.05)
    assert math.isfinite(ev.loss) and np.all(np.isfinite(ev.grad)) and ev.grad_dropped == 0


@pytest.mark.parametrize("sign", ["ste", "ste-step"])
def test_straight_through_sign_runs_the_true_sign_and_has_finite_gradients(scen, sign):
    g = to_gains(jnp.asarray(theta0()), jnp.asarray(DELTA))
    g = sj.SMFTCGains(**{k: float(getattr(g, k)) for k in optimize.GAIN_FIELDS})
    spec = RolloutSpec(t_final=T, dt=DT, sign=sign)
    kw = dict(t_final=T, dt=DT, metrics_only=True)
    m_ste = sj.simulate(sj.paper_robot(), spec.controller(g, 0.05), sj.paper_fault(), **kw)
    m_hard = sj.simulate(sj.paper_robot(), sj.smftc(g), sj.paper_fault(), **kw)
    for f in m_hard._fields:  # same trajectory, bit for bit
        assert np.array_equal(np.asarray(getattr(m_ste, f)), np.asarray(getattr(m_hard, f)),
                              equal_nan=True), f
    ev = objective(sign=sign).evaluate(theta0(), scen, 0.05)
    assert math.isfinite(ev.loss) and np.all(np.isfinite(ev.grad)) and np.any(ev.grad != 0)


def test_width_schedule_shrinks_geometrically():
    ws = [width_schedule(i, 5, 0.05, 0.005) for i in range(5)]
    assert ws[0] == pytest.approx(0.05) and ws[-1] == pytest.approx(0.005)
    assert all(a > b for a, b in zip(ws, ws[1:]))
    assert np.allclose(np.diff(np.log(ws)), np.log(0.1) / 4)


# --------------------------------------------------------------------------- optimizer

def test_a_few_adam_steps_lower_the_loss(scen):
    obj = objective()
    obj.calibrate(theta0(), scen, 0.05)
    tx = optimize.make_optimizer(0.05, 1.0)
    th = jnp.asarray(theta0())
    st = tx.init(th)
    losses = []
    for _ in range(4):
        ev = obj.evaluate(th, scen, 0.05)
        losses.append(ev.loss)
        th, st, ok, _ = optimize.apply_update(tx, th, st, ev.grad)
        assert ok
    losses.append(obj.evaluate(th, scen, 0.05, grad=False).loss)
    assert losses[-1] < losses[0] - 1e-3, losses


def test_non_finite_gradient_is_skipped_not_applied(scen):
    tx = optimize.make_optimizer(0.05, 1.0)
    th = jnp.asarray(theta0())
    st = tx.init(th)
    for g in (np.full(N_THETA, np.nan), np.r_[np.ones(N_THETA - 1), np.inf]):
        th2, st2, ok, reason = optimize.apply_update(tx, th, st, g)
        assert not ok and "non-finite" in reason
        assert np.array_equal(np.asarray(th2), np.asarray(th))
        assert all(np.array_equal(a, b) for a, b in zip(jax.tree_util.tree_leaves(st2),
                                                        jax.tree_util.tree_leaves(st)))
    # inside the tuner: the iteration is logged as skipped and theta does not move
    cfg = optimize.TuneConfig(iters=2, batch=2, t_final=T, dt=DT, delta=list(DELTA), holdout=0,
                              dist={"onset_min": 0.05, "onset_max": 0.2, "ramp_min": 0.05,
                                    "ramp_max": 0.1})
    logs = []
    tuner = optimize.Tuner(cfg, None, log=logs.append)
    tuner.setup()
    real = tuner.objective.evaluate

    def poisoned(*a, **k):
        ev = real(*a, **k)
        return ev._replace(grad=np.full(N_THETA, np.nan)) if k.get("grad", True) else ev

    tuner.objective.evaluate = poisoned
    before = np.asarray(tuner.theta).copy()
    rec = tuner.step()
    assert rec["skipped"] and "non-finite" in rec["reason"]
    assert np.array_equal(np.asarray(tuner.theta), before)
    assert any("skipped" in m for m in logs)


def test_train_set_cycles_through_fixed_scenarios():
    def lams(cfg, it):
        return np.asarray(optimize.Tuner(cfg, None).batch(it).fault.lam)

    fixed = optimize.TuneConfig(batch=2, train_set=4, holdout=0)
    assert np.array_equal(lams(fixed, 0), lams(fixed, 2))  # period train_set / batch
    assert not np.array_equal(lams(fixed, 0), lams(fixed, 1))
    assert optimize.TuneConfig(batch=2, holdout=0).training_set_size() == 8  # default 4 batches
    fresh = optimize.TuneConfig(batch=2, train_set=0, holdout=0)
    assert np.array_equal(lams(fresh, 0), lams(fixed, 0))  # same seed, same first batch
    assert not np.array_equal(lams(fresh, 2), lams(fixed, 2))


def _tiny_config(**kw):
    return optimize.TuneConfig(iters=3, batch=2, t_final=T, dt=DT, delta=list(DELTA), holdout=0,
                               dist={"onset_min": 0.05, "onset_max": 0.2, "ramp_min": 0.05,
                                     "ramp_max": 0.1}, **kw)


def test_selection_returns_the_lowest_scoring_iterate():
    tuner = optimize.Tuner(_tiny_config(select=2, select_every=1), None)
    tuner.setup()
    real = tuner.objective.evaluate
    scores = iter([1.0, 0.25, 0.5])  # after iterations 1, 2, 3 (iteration 0 scored in setup)

    def fake(theta, scenarios, width, grad=True, sign=None):
        ev = real(theta, scenarios, width, grad=grad, sign=sign)
        return ev._replace(loss=next(scores)) if (not grad and sign == "hard") else ev

    first = tuner.selection[0]
    assert first["iteration"] == 0 and np.isfinite(first["loss"])
    tuner.objective.evaluate = fake
    tuner.run()
    assert [r["iteration"] for r in tuner.selection] == [0, 1, 2, 3]
    if first["loss"] > 0.25:  # the paper gains score higher than the faked 0.25
        assert tuner.best["iteration"] == 2
        # the iterate after 2 iterations is the theta recorded by iteration index 1
        np.testing.assert_array_equal(np.asarray(tuner.selected_theta),
                                      np.asarray(tuner.history[1]["theta"]))
        assert not np.array_equal(np.asarray(tuner.selected_theta), np.asarray(tuner.theta))
    g = tuner.gains()
    c = optimize.constrain(tuner.selected_theta, tuner.delta)
    assert g.k11 == pytest.approx(float(c.k11), rel=1e-15)


def test_selection_scores_are_the_true_sign_loss_and_zero_turns_it_off():
    tuner = optimize.Tuner(_tiny_config(select=2, select_every=3), None)
    tuner.setup()
    tuner.run()
    assert [r["iteration"] for r in tuner.selection] == [0, 3]
    best = tuner.best
    assert best["loss"] == min(r["loss"] for r in tuner.selection)
    again = tuner.objective.evaluate(tuner.selected_theta, tuner._select_set, 0.02, grad=False,
                                     sign="hard").loss
    assert float(again) == pytest.approx(best["loss"], rel=1e-12)
    off = optimize.Tuner(_tiny_config(select=0), None)
    off.setup()
    off.run()
    assert off.selection == [] and off.best is None
    np.testing.assert_array_equal(np.asarray(off.selected_theta), np.asarray(off.theta))


# --------------------------------------------------------------------------- CLI

def _err_line(capsys):
    return capsys.readouterr().err.strip()


@pytest.mark.parametrize("extra", [
    ["--iters", "-1"], ["--batch", "0"], ["--t-final", "0.41"], ["--dt", "-1"],
    ["--delta", "0.1"], ["--delta", "a,b"], ["--lr", "nan"], ["--mode", "sideways"],
    ["--lam-min", "0"], ["--onset-min", "5", "--onset-max", "1"], ["--w-itae", "-1"],
    ["--width0", "0.001", "--width1", "0.01"], ["--bogus"], ["--p-fail", "1,2"],
    ["--checkpoint", "7"], ["--train-set", "3"], ["--train-set", "-1"], ["--select", "-1"],
    ["--select-every", "0"], ["--cpu-devices", "0"],
])
def test_bad_options_exit_2_with_one_line(tmp_path, capsys, extra):
    rc = optimize.main(["--out", str(tmp_path / "o"), *CLI, *extra])
    err = _err_line(capsys)
    assert rc == 2
    assert len(err.splitlines()) == 1 and err.startswith("python -m tuning.optimize: error:"), err
    assert not (tmp_path / "o").exists()


def test_existing_output_dir_needs_force_and_resume_needs_checkpoint(tmp_path, capsys):
    out = tmp_path / "o"
    out.mkdir()
    (out / "something").write_text("x")
    assert optimize.main(["--out", str(out), *CLI]) == 2
    assert "--force" in _err_line(capsys)
    assert optimize.main(["--out", str(out), "--resume", *CLI]) == 2
    assert "no checkpoint" in _err_line(capsys)
    assert (out / "something").read_text() == "x"


@pytest.fixture(scope="module")
def cli_run(tmp_path_factory):
    """A 3-iteration run interrupted after 2 iterations and resumed, and the same run
    uninterrupted."""
    base = tmp_path_factory.mktemp("tune")
    a, b = base / "a", base / "b"
    real_step = optimize.Tuner.step

    def interrupting(self):
        if self.iteration == 2:
            raise KeyboardInterrupt
        return real_step(self)

    optimize.Tuner.step = interrupting
    try:
        rc1 = optimize.main(["--out", str(a), "--iters", "3", *CLI])
    finally:
        optimize.Tuner.step = real_step
    hist1 = json.loads((a / optimize.HISTORY_FILE).read_text())
    rc2 = optimize.main(["--out", str(a), "--resume", *CLI])
    rc3 = optimize.main(["--out", str(b), "--iters", "3", *CLI])
    return dict(rc=(rc1, rc2, rc3), a=a, b=b, hist1=hist1)


def test_resume_continues_where_it_stopped(cli_run):
    assert cli_run["rc"] == (130, 0, 0)
    a, b = cli_run["a"], cli_run["b"]
    assert cli_run["hist1"]["iteration"] == 2 and len(cli_run["hist1"]["history"]) == 2
    ha = json.loads((a / optimize.HISTORY_FILE).read_text())
    hb = json.loads((b / optimize.HISTORY_FILE).read_text())
    assert ha["iteration"] == 3 and [r["iteration"] for r in ha["history"]] == [0, 1, 2]
    assert ha["history"][:2] == [{**r, "time_s": ha["history"][i]["time_s"]}
                                 for i, r in enumerate(cli_run["hist1"]["history"])]
    # same result as the uninterrupted run (same batches, same optimizer state)
    la = [r["loss"] for r in ha["history"]]
    lb = [r["loss"] for r in hb["history"]]
    assert np.allclose(la, lb, rtol=1e-12)
    ga = json.loads((a / optimize.GAINS_FILE).read_text())
    gb = json.loads((b / optimize.GAINS_FILE).read_text())
    for k in optimize.GAIN_FIELDS:
        assert ga["gains"][k] == pytest.approx(gb["gains"][k], rel=1e-12)
    assert len(ga["loss_history"]) == 3
    # resuming with a changed setting is refused
    assert optimize.main(["--out", str(a), "--resume", *CLI, "--lr", "0.5"]) == 2


def test_outputs_and_gains_round_trip_through_simulate(cli_run):
    a = cli_run["a"]
    doc = json.loads((a / optimize.GAINS_FILE).read_text())
    for k in ("gains", "constraint", "loss_history", "seeds", "versions", "validation"):
        assert k in doc, k
    con = doc["constraint"]
    for i, k in enumerate(("k21", "k22")):
        assert doc["gains"][k] == pytest.approx(con["alpha"] / con["beta"] + con["rho"][i], rel=1e-12)
        assert 0 < con["rho"][i] <= 2 * con["delta"][i]
    assert set(doc["validation"]["rows"]) == {"tuned", "paper", "CTC"}
    report = (a / optimize.REPORT_FILE).read_text()
    assert "Held-out validation" in report and "alpha/beta" in report
    for f in doc["figures"].values():
        assert (a / f).read_bytes()[:4] == b"\x89PNG"
    # load -> smftc -> simulate gives the metrics of the in-memory gains
    g = optimize.load_gains(a / optimize.GAINS_FILE)
    tuner = optimize.Tuner.load(str(a), optimize.TuneConfig.from_dict(
        json.loads((a / optimize.CONFIG_FILE).read_text())))
    mem = tuner.gains()
    kw = dict(t_final=T, dt=DT, metrics_only=True)
    m1 = sj.simulate(sj.paper_robot(), sj.smftc(g), sj.paper_fault(), **kw)
    m2 = sj.simulate(sj.paper_robot(), sj.smftc(mem), sj.paper_fault(), **kw)
    m3 = sj.simulate(sj.paper_robot(), optimize.load_controller(a / optimize.GAINS_FILE),
                     sj.paper_fault(), **kw)
    for f in m1._fields:
        assert np.array_equal(np.asarray(getattr(m1, f)), np.asarray(getattr(m2, f)),
                              equal_nan=True), f
        assert np.array_equal(np.asarray(getattr(m1, f)), np.asarray(getattr(m3, f)),
                              equal_nan=True), f
    # the sweep CLI's loader reads the same file
    from spacejax.sweep import load_gains as sweep_load

    g2 = sweep_load(a / optimize.GAINS_FILE)
    assert all(float(getattr(g2, k)) == float(getattr(g, k)) for k in optimize.GAIN_FIELDS)


# --------------------------------------------------------------------------- devices

_TWO_DEVICES = """
import sys, jax, numpy as np
jax.config.update("jax_enable_x64", True)
assert len(jax.local_devices()) == 2
sys.path.insert(0, "tests")
from test_tuning import DIST, objective, theta0
from spacejax.sweep import sample_scenarios
obj = objective()
ev4 = obj.evaluate(theta0(), sample_scenarios(3, 4, DIST), 0.05)   # sharded, 2 per device
ev3 = obj.evaluate(theta0(), sample_scenarios(3, 3, DIST), 0.05)   # 3: runs unsharded
np.savez(sys.argv[1], L4=ev4.L, g4=ev4.grad, L3=ev3.L, g3=ev3.grad)
"""


def test_training_batch_is_split_over_host_devices(tmp_path):
    """With two host devices a batch is split between them (as the CLI asks by default);
    losses and gradients equal the one-device ones to rounding."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    flags = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
    env = {**os.environ, "XLA_FLAGS": flags.strip(), "JAX_PLATFORMS": "cpu"}
    out = tmp_path / "two.npz"
    p = subprocess.run([sys.executable, "-c", _TWO_DEVICES, str(out)], env=env, cwd=root,
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    r = np.load(out)
    obj = objective()
    for n in (4, 3):
        ev = obj.evaluate(theta0(), sample_scenarios(3, n, DIST), 0.05)
        np.testing.assert_allclose(r[f"L{n}"], ev.L, rtol=1e-10, atol=0)
        np.testing.assert_allclose(r[f"g{n}"], ev.grad, rtol=1e-8, atol=1e-12)
