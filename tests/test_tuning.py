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
from tuning.delta import xi_series
from tuning.report import GAIN_FIELDS
from tuning.loss import LossWeights, Objective, RolloutSpec, width_schedule
from tuning.params import (LOG_BOUND, LOGIT_BOUND, N_THETA, constrain, constraint_residual,
                           from_gains, to_gains, unconstrain)

T, DT = 0.4, 4e-3
DIST = ScenarioDistribution(onset_min=0.05, onset_max=0.2, ramp_min=0.05, ramp_max=0.1)
DELTA = (0.05, 0.08)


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
            sj.SMFTCGains(**{k: float(getattr(c, k)) for k in GAIN_FIELDS})  # validates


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


@pytest.mark.slow  # ~31 s under load (--durations, shared 2-core VM)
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


@pytest.mark.slow  # ~71 s under load (--durations, shared 2-core VM)
def test_batched_delta_estimate_is_the_max_of_xi_along_one_by_one_trajectories():
    """estimate_delta (batched trajectories, padded last batch) against xi_series on the
    trajectories of resimulate, scenario by scenario; and the floor."""
    import tuning.delta as td
    from spacejax.sweep import resimulate

    dist = ScenarioDistribution(onset_min=0.3, onset_max=1.0, m_rel=(0.0, 0.0, 0.3),
                                J_rel=(0.0, 0.0, 0.3), lam_hat0_min=0.5, lam_hat0_max=1.5,
                                v0_max=0.2)
    sc = sample_scenarios(4, 5, dist)
    ctrl = sj.smftc(sj.paper_gains())
    old = td.BATCH
    td.BATCH = 2  # 3 calls, the last one padded
    try:
        est = td.estimate_delta(sc, ctrl, t_final=2.0, dt=2e-3, decimate=5, floor=0.0)
        # the floor (the same program: one padded call)
        floored = td.estimate_delta(sc.take([0]), ctrl, t_final=2.0, dt=2e-3, decimate=5,
                                    floor=10.0)
    finally:
        td.BATCH = old
    mx = np.zeros(2)
    for i, tr in enumerate(resimulate(sc, np.arange(5), ctrl, t_final=2.0, dt=2e-3, decimate=5)):
        plant = jax.tree_util.tree_map(lambda a: np.asarray(a)[i], sc.robot)
        xi = np.asarray(xi_series(plant, sj.paper_robot(), tr.q, tr.qd,
                                  np.asarray(tr.lam) * np.asarray(tr.tau)))
        mx = np.maximum(mx, np.abs(xi).max(axis=0))
    assert est.n_scenarios == 5 and est.n_samples == 5 * 200
    np.testing.assert_allclose(est.max_abs_xi, mx, rtol=1e-6)
    assert (mx > 1e-3).all()  # payload mismatch: xi is not zero
    np.testing.assert_array_equal(floored.delta, [10.0, 10.0])


# --------------------------------------------------------------------------- loss and gradients

@pytest.mark.parametrize("mode", ["fwd", "rev"])
@pytest.mark.slow  # ~48 s under load (--durations, shared 2-core VM)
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


@pytest.mark.slow  # ~42 s under load (--durations, shared 2-core VM)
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
@pytest.mark.slow  # ~45 s under load (--durations, shared 2-core VM)
def test_straight_through_sign_runs_the_true_sign_and_has_finite_gradients(scen, sign):
    g = to_gains(jnp.asarray(theta0()), jnp.asarray(DELTA))
    g = sj.SMFTCGains(**{k: float(getattr(g, k)) for k in GAIN_FIELDS})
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


