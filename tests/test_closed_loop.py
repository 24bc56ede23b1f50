"""Closed-loop checks of the rollout against independent references and the paper's claims.

* CTC (eq. 37) against a SciPy DOP853 integration of the same equations written here in
  NumPy (continuous-time control, energy-derived D and H), cases 5.1 and 5.2.
* dt convergence of the SMFTC metrics (case 5.2).
* Section 5's claims as they reproduce (tracking in 5.1, CTC vs SMFTC in 5.2, lam_hat
  accuracy, divergence of the literal adaptation law).
* Invariants along closed-loop runs: phi = Cbar - Hbar qd_r = 0 and zero angular momentum.
* Batching: vmap over mixed faults equals single runs, no recompilation for new values,
  a diverging batch member leaves the others intact.
* Gradients w.r.t. the SMFTC gains against central finite differences (smoothed sign),
  finite at S = 0 and with the lam_hat projection active.

Scenario runs over the paper's 30 s horizon at dt = 1e-3 are computed once per session
(``_run``) and shared by the tests that need them.
"""

import dataclasses
import functools

import jax
import jax.monitoring
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import spacejax as sj
from spacejax import rollout
from spacejax.controllers import safe_sqrt_abs
from spacejax.reference import evaluate

ROBOT = sj.paper_robot()
T_PAPER = 30.0
DT = 1e-3
OMEGA = 0.2 * np.pi  # Section 5: theta1d = sin(0.2 pi t), theta2d = cos(0.2 pi t)
GAIN_NAMES = ("k11", "k12", "k21", "k22", "alpha", "Gamma", "eps")

# name -> (controller factory, fault factory); Section 5 settings.
SCENARIOS = {
    "smftc_5.1": (lambda: sj.smftc(lam_hat0=(1.5, 1.5)), sj.no_fault),
    "ctc_5.1": (lambda: sj.ctc(kp=10.0, kv=6.0), sj.no_fault),
    "smftc_5.2": (lambda: sj.smftc(lam_hat0=(0.5, 0.8)), sj.paper_fault),
    "ctc_5.2": (lambda: sj.ctc(kp=10.0, kv=6.0), sj.paper_fault),
    "literal_5.2": (lambda: sj.smftc(lam_hat0=(0.5, 0.8), lam_bounds=None), sj.paper_fault),
}


@functools.lru_cache(maxsize=None)
def _run(name):
    """Trajectory (NumPy leaves) of a Section 5 scenario over 30 s at dt = 1e-3."""
    make_controller, make_fault = SCENARIOS[name]
    tr = sj.simulate(ROBOT, make_controller(), make_fault(), t_final=T_PAPER, dt=DT)
    return jax.device_get(tr)


def _last(tr, seconds=5.0):
    return np.asarray(tr.t) >= T_PAPER - seconds - 1e-9


# ----------------------------------------------------------------------------------------
# 1. CTC against an independent SciPy integration
# ----------------------------------------------------------------------------------------

@jax.jit
def _mass_and_coriolis_vector(q, qd):
    """D(q) and H(q, qd) qd from the kinetic-energy definition (method="energy")."""
    D = sj.mass_matrix(ROBOT, q, method="energy")
    return D, sj.coriolis_matrix(ROBOT, q, qd, method="energy") @ qd


def _paper_reference_np(t):
    s, c = np.sin(OMEGA * t), np.cos(OMEGA * t)
    return (np.array([s, c]), OMEGA * np.array([c, -s]), -OMEGA**2 * np.array([s, c]))


def _ctc_closed_loop_rhs(t, x, lam, kp=10.0, kv=6.0):
    """Plant D qdd + H qd = [0, Lambda tau] under continuous-time CTC (eq. 37), in NumPy.

    The controller uses the nominal model and is blind to Lambda.
    """
    q, qd = x[:3], x[3:]
    D, hqd = (np.asarray(a) for a in _mass_and_coriolis_vector(q, qd))
    # eq. (12): Dbar = D22 - D21 D11^-1 D12, Cbar = (H2. - D21 D11^-1 H1.) qd
    Dbar = D[1:, 1:] - np.outer(D[1:, 0], D[0, 1:]) / D[0, 0]
    Cbar = hqd[1:] - D[1:, 0] * hqd[0] / D[0, 0]
    q_d, qd_d, qdd_d = _paper_reference_np(t)
    e, ed = q[1:] - q_d, qd[1:] - qd_d
    tau = Dbar @ (qdd_d - kv * ed - kp * e) + Cbar
    qdd = np.linalg.solve(D, np.concatenate([[0.0], lam * tau]) - hqd)
    return np.concatenate([qd, qdd])


# Lambda is piecewise constant: integrate each piece separately (no step across a jump).
FAULT_PIECES = {
    "5.1": [(0.0, T_PAPER, (1.0, 1.0))],
    "5.2": [(0.0, 10.0, (1.0, 1.0)), (10.0, 15.0, (0.3, 1.0)), (15.0, T_PAPER, (0.3, 0.6))],
}


def _scipy_ctc(pieces, t_eval):
    # Paper initial state: q_r = q_rd(0) = (0, 1), joint rates 0, so zero momentum needs a
    # resting base.
    x = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
    out = []
    for a, b, lam in pieces:
        sol = solve_ivp(_ctc_closed_loop_rhs, (a, b), x, method="DOP853", rtol=1e-10,
                        atol=1e-12, dense_output=True, args=(np.asarray(lam),))
        assert sol.success, sol.message
        out.append(sol.sol(t_eval[(t_eval >= a) & (t_eval < b)]).T)
        x = sol.y[:, -1]
    return np.concatenate(out)


@pytest.mark.parametrize("case", ["5.1", "5.2"])
@pytest.mark.slow  # ~25 s under load (--durations, shared 2-core VM)
def test_ctc_matches_scipy_reference(case):
    x0 = sj.initial_state(ROBOT)
    np.testing.assert_allclose(np.asarray(x0.q), [0.0, 0.0, 1.0], atol=1e-15)
    np.testing.assert_allclose(np.asarray(x0.qd), 0.0, atol=1e-15)
    tr = _run(f"ctc_{case}")
    assert int(tr.status) == 0
    t = np.asarray(tr.t)
    ref = _scipy_ctc(FAULT_PIECES[case], t)
    assert ref.shape == (t.size, 6)
    err_q = np.max(np.abs(np.asarray(tr.q) - ref[:, :3]), axis=0)
    # ZOH at dt = 1e-3 vs continuous-time control: measured ~2e-4 rad.
    assert np.all(err_q[1:] < 1e-3), f"joint angle mismatch {err_q[1:]} rad"
    assert err_q[0] < 1e-3, f"base angle mismatch {err_q[0]} rad"
    if case == "5.2":
        # the comparison is sensitive: the fault changes the trajectory by far more than 1e-3
        assert np.max(np.abs(np.asarray(tr.q) - np.asarray(_run("ctc_5.1").q))) > 0.1


# ----------------------------------------------------------------------------------------
# 2. dt convergence of SMFTC (case 5.2, projected law)
# ----------------------------------------------------------------------------------------

@functools.lru_cache(maxsize=None)
def _smftc_52_fine_metrics():
    make_controller, make_fault = SCENARIOS["smftc_5.2"]
    m = sj.simulate(ROBOT, make_controller(), make_fault(), t_final=T_PAPER, dt=2.5e-4,
                    metrics_only=True)
    return jax.device_get(m)


def _dt_ratio(name):
    coarse = np.asarray(getattr(_run("smftc_5.2").metrics, name))
    fine = np.asarray(getattr(_smftc_52_fine_metrics(), name))
    return coarse / fine


@pytest.mark.slow
@pytest.mark.parametrize("name", ["rms_error", "rms_error_post", "max_error_post", "max_tau",
                                  "control_effort"])
def test_smftc_metrics_converge_in_dt(name):
    assert int(_run("smftc_5.2").status) == 0 and int(_smftc_52_fine_metrics().status) == 0
    ratio = _dt_ratio(name)
    assert np.all(np.abs(ratio - 1.0) <= 0.10), f"{name}: dt=1e-3 / dt=2.5e-4 = {ratio}"


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason=(
    "lam_hat under the hard-sign SMFTC is not dt-converged at dt = 1e-3: lam_error_last at "
    "dt = 1e-3 / dt = 2.5e-4 measured ~(0.6, 0.7), i.e. (0.021/0.034, 0.022/0.032)"))
def test_smftc_lam_error_converges_in_dt():
    ratio = _dt_ratio("lam_error_last")
    assert np.all(np.abs(ratio - 1.0) <= 0.10), f"lam_error_last: dt=1e-3 / dt=2.5e-4 = {ratio}"


# ----------------------------------------------------------------------------------------
# 3. The paper's claims (Section 5)
# ----------------------------------------------------------------------------------------

# Thresholds sit ~10x from the measured values (dt = 1e-3, float64). The hard-sign SMFTC
# values move with rounding: the spread quoted is over perturbations of q_r(0) by
# +-1e-15 .. 1e-14 rad (6 runs each); CTC's do not move.
@pytest.mark.parametrize("name, bound", [
    # measured (8.0e-7, 1.22e-6) rad, spread < 1e-7 relative
    ("smftc_5.1", 1.5e-5),
    # measured (9.45e-6, 6.23e-6) rad
    ("ctc_5.1", 1e-4),
])
def test_case_51_both_controllers_track(name, bound):
    m = _run(name).metrics
    assert int(m.status) == 0
    assert np.all(np.asarray(m.rms_error_last) < bound), m.rms_error_last


def test_case_52_ctc_error_over_100x_smftc():
    sm, ct = _run("smftc_5.2").metrics, _run("ctc_5.2").metrics
    assert int(sm.status) == 0 and int(ct.status) == 0
    # SMFTC last-5-s RMS: measured (7.0e-5, 7.2e-5) rad; with rounding (hard sign) it
    # moves over (6.0e-5 .. 8.4e-5, 6.9e-5 .. 9.6e-5)
    assert np.all(np.asarray(sm.rms_error_last) < 1e-3), sm.rms_error_last
    # CTC: measured (0.122, 0.187) rad, rounding-insensitive
    assert np.all(np.asarray(ct.rms_error_last) > 0.012), ct.rms_error_last
    # ratio measured (1733, 2592); spread with rounding (1445 .. 2029, 1950 .. 2700)
    ratio = np.asarray(ct.rms_error_last) / np.asarray(sm.rms_error_last)
    assert np.all(ratio >= 150.0), f"CTC / SMFTC last-5-s RMS = {ratio}"


def test_case_52_projected_lam_hat_tracks_true_lambda():
    tr = _run("smftc_5.2")
    last = _last(tr)
    np.testing.assert_allclose(np.asarray(tr.lam)[last], [[0.3, 0.6]] * int(last.sum()))
    dev = np.max(np.abs(np.asarray(tr.lam_hat)[last] - np.asarray(tr.lam)[last]), axis=0)
    # measured (0.086, 0.062) (hard sign: moves with rounding)
    assert np.all(dev <= 0.15), f"max |lam_hat - lam| over the last 5 s = {dev}"


@pytest.mark.slow  # ~25 s under load (--durations, shared 2-core VM)
def test_case_52_literal_law_diverges_after_lam_hat_crosses_zero():
    tr = _run("literal_5.2")
    assert int(tr.status) != 0
    assert 10.0 < float(tr.t_fail) < T_PAPER
    t, lam_hat1 = np.asarray(tr.t), np.asarray(tr.lam_hat)[:, 0]
    assert np.all(lam_hat1[t < 10.0] > 0)
    crossed = np.nonzero((t > 10.0) & (lam_hat1 <= 0))[0]
    assert crossed.size, "lam_hat_1 never crosses zero"
    t_cross = t[crossed[0]]
    assert 10.0 < t_cross <= 12.0, f"lam_hat_1 crosses zero at {t_cross} s"
    assert float(tr.t_fail) >= t_cross


# ----------------------------------------------------------------------------------------
# 4-5. Invariants along closed-loop runs: phi = 0, angular momentum = 0
# ----------------------------------------------------------------------------------------

_joint_models = jax.jit(jax.vmap(lambda q, qd: sj.joint_model(ROBOT, q, qd)))
_momenta = jax.jit(jax.vmap(lambda q, qd: jnp.stack([
    sj.angular_momentum(ROBOT, q, qd), sj.angular_momentum(ROBOT, q, qd, method="energy")])))

OK_RUNS = ["smftc_5.1", "ctc_5.1", "smftc_5.2", "ctc_5.2"]


@pytest.mark.parametrize("name", ["smftc_5.1", "smftc_5.2", "ctc_5.2"])
def test_phi_vanishes_along_zero_momentum_runs(name):
    tr = _run(name)
    jm = _joint_models(tr.q, tr.qd)
    cbar_scale = float(np.max(np.abs(jm.Cbar)))
    assert cbar_scale > 0.1  # the runs exercise the Coriolis terms
    phi = float(np.max(np.abs(jm.phi)))
    assert phi <= 1e-9 * cbar_scale, f"max |phi| = {phi}, max |Cbar| = {cbar_scale}"


def test_phi_nonzero_with_momentum():
    """Control for the test above: phi is not identically zero."""
    q = jnp.array([0.1, 0.4, 0.9])
    qd_r = jnp.array([-0.5, 0.7])
    zero = jnp.concatenate([sj.base_rate(ROBOT, q, qd_r)[None], qd_r])
    spun = zero.at[0].add(0.3)
    assert float(jnp.max(jnp.abs(sj.joint_model(ROBOT, q, zero).phi))) < 1e-12
    assert abs(float(sj.angular_momentum(ROBOT, q, spun))) > 1.0
    assert float(jnp.max(jnp.abs(sj.joint_model(ROBOT, q, spun).phi))) > 1e-2


@pytest.mark.parametrize("name", OK_RUNS)
def test_angular_momentum_stays_zero(name):
    tr = _run(name)
    assert int(tr.status) == 0
    L = np.asarray(_momenta(tr.q, tr.qd))
    # scale of the individual terms D[0, j] qd_j: tens of kg m^2/s
    D0 = np.asarray(jax.vmap(lambda q: sj.mass_matrix(ROBOT, q)[0])(tr.q))
    scale = float(np.max(np.sum(np.abs(D0 * np.asarray(tr.qd)), axis=1)))
    assert scale > 1.0
    assert float(np.max(np.abs(L))) < 1e-9, np.max(np.abs(L), axis=0)
    assert float(tr.metrics.max_momentum) < 1e-9


@pytest.mark.slow  # ~12 s under load (--durations, shared 2-core VM)
def test_momentum_metric_and_conservation_with_spinning_base():
    """Control for the test above: a non-zero initial momentum is reported and conserved."""
    x0 = sj.initial_state(ROBOT)
    x0 = sj.PlantState(q=x0.q, qd=x0.qd.at[0].set(0.05))
    L0 = float(sj.angular_momentum(ROBOT, x0.q, x0.qd))
    assert abs(L0) > 1.0
    tr = sj.simulate(ROBOT, _tanh_smftc(), sj.paper_fault(), t_final=T_BATCH, dt=DT,
                     decimate=10, x0=x0)
    assert int(tr.status) == 0
    L = np.asarray(_momenta(tr.q, tr.qd))
    np.testing.assert_allclose(L, L0, rtol=1e-9)
    assert float(tr.metrics.max_momentum) == pytest.approx(abs(L0), rel=1e-9)


# ----------------------------------------------------------------------------------------
# 6. Batching, compilation cache, isolation of diverging batch members
# ----------------------------------------------------------------------------------------

T_BATCH = 4.0
BATCH_FAULTS = dict(  # mixed onsets, residual gains and ramps (one healthy scenario)
    t_fault=np.array([[1.0, 2.0], [0.5, 3.0], [0.0, 0.0], [2.5, 1.0]]),
    lam=np.array([[0.3, 0.6], [0.5, 0.9], [1.0, 1.0], [0.7, 0.4]]),
    ramp=np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 0.0], [0.0, 1.5]]),
)


def _tanh_smftc(gains=None, **kw):
    # smooth sign: no chattering, so rounding differences between batched and single runs
    # stay at rounding level
    kw.setdefault("lam_hat0", (0.5, 0.8))
    return sj.smftc(gains, sign="tanh", sign_width=0.05, **kw)


def _batch_sim(controller, fault):
    return sj.simulate(ROBOT, controller, fault, t_final=T_BATCH, dt=DT, decimate=10)


def _index(tree, i):
    return jax.tree_util.tree_map(lambda a: a[i], tree)


def _assert_same_run(batched, single, label):
    for field in ("q", "qd", "tau", "S", "lam", "lam_hat", "e"):
        np.testing.assert_allclose(np.asarray(getattr(batched, field)),
                                   np.asarray(getattr(single, field)), rtol=1e-9, atol=1e-11,
                                   err_msg=f"{label}: {field}")
    for field in rollout.Metrics._fields:
        b, s = np.asarray(getattr(batched.metrics, field)), np.asarray(getattr(single.metrics, field))
        atol = 1e-11 if field == "max_momentum" else 1e-12  # rounding-level quantity
        np.testing.assert_allclose(b, s, rtol=1e-9, atol=atol, err_msg=f"{label}: {field}")


@pytest.mark.slow  # ~14 s under load (--durations, shared 2-core VM)
def test_vmap_over_mixed_faults_equals_single_runs():
    faults = sj.FaultScenario(**BATCH_FAULTS)
    ctrl = _tanh_smftc()
    batched = jax.vmap(lambda f: _batch_sim(ctrl, f))(faults)
    assert batched.q.shape == (4, 400, 3)
    for i in range(4):
        single = _batch_sim(ctrl, sj.FaultScenario(**{k: v[i] for k, v in BATCH_FAULTS.items()}))
        assert int(single.status) == 0
        _assert_same_run(_index(batched, i), single, f"scenario {i}")
    # the scenarios really differ
    assert np.ptp(np.asarray(batched.metrics.rms_error_post)[:, 0]) > 1e-3


class _CompileCounter:
    EVENT = "/jax/core/compile/backend_compile_duration"

    def __init__(self):
        self.n = 0

    def __call__(self, event, duration, **kw):
        if event == self.EVENT:
            self.n += 1

    def __enter__(self):
        jax.monitoring.register_event_duration_secs_listener(self)
        return self

    def __exit__(self, *exc):
        jax.monitoring.unregister_event_duration_listener(self)


@pytest.mark.slow  # ~19 s under load (--durations, shared 2-core VM)
def test_no_recompile_for_new_values():
    def run_single(g, lam_hat0, v0, width, bounds, fault, dq):
        c = sj.smftc(g, lam_hat0=lam_hat0, v0=v0, sign="tanh", sign_width=width,
                     lam_bounds=bounds)
        return _batch_sim(c, fault) if dq is None else sj.simulate(
            ROBOT, c, fault, t_final=T_BATCH, dt=DT, decimate=10,
            x0=sj.initial_state(ROBOT, dq_r=dq))

    # positive controls: the counter sees a compilation of a fresh function and of the
    # rollout for a new static configuration (a renamed JAX event would fail here)
    with _CompileCounter() as counter:
        jax.jit(lambda x: 2.0 * x + 1.0)(np.arange(3.0))
    assert counter.n >= 1, "the compile counter missed a fresh jit compilation"
    with _CompileCounter() as counter:
        sj.simulate(ROBOT, _tanh_smftc(), sj.paper_fault(), t_final=0.012, dt=DT,
                    metrics_only=True)
    assert counter.n >= 1, "the compile counter missed a rollout compilation"

    g2 = sj.SMFTCGains(k11=0.2, k12=0.7, k21=0.15, k22=0.25, alpha=4.0, Gamma=0.2, eps=2.5)
    cache_size = rollout._rollout_jit._cache_size
    run_single(sj.paper_gains(), (0.5, 0.8), (0.1, 0.1), 0.05, (0.1, 2.0),
               sj.paper_fault(), None)
    run_single(g2, (0.6, 0.7), (0.0, 0.2), 0.1, (0.2, 1.5),
               sj.step_fault((0.5, 1.0), (0.4, 0.7), (0.3, 0.0)), (0.01, -0.02))
    n0 = cache_size()
    with _CompileCounter() as counter:
        tr = run_single(g2, (0.7, 0.9), (0.05, 0.0), 0.2, (0.3, 1.2),
                        sj.step_fault((1.5, 0.2), (0.6, 0.5), (0.0, 2.0)), (0.03, 0.01))
    assert int(tr.status) == 0
    assert counter.n == 0, f"{counter.n} compilations for a run with new values"
    assert cache_size() == n0

    # batched: jit(vmap) and eager vmap, second call with a new batch of values
    ctrl = _tanh_smftc()
    batched = jax.vmap(lambda f: _batch_sim(ctrl, f))
    batched_jit = jax.jit(batched)
    faults = sj.FaultScenario(**BATCH_FAULTS)
    faults2 = sj.FaultScenario(t_fault=BATCH_FAULTS["t_fault"] * 0.5 + 0.1,
                               lam=BATCH_FAULTS["lam"] ** 2, ramp=BATCH_FAULTS["ramp"] + 0.2)
    batched_jit(faults)
    batched(faults)
    with _CompileCounter() as counter:
        a = batched_jit(faults2)
        b = batched(faults2)
    assert counter.n == 0, f"{counter.n} compilations for a new batch"
    assert batched_jit._cache_size() == 1
    np.testing.assert_allclose(np.asarray(a.metrics.rms_error), np.asarray(b.metrics.rms_error),
                               rtol=1e-9)


def _stack(trees):
    return jax.tree_util.tree_map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *trees)


@pytest.mark.slow  # ~16 s under load (--durations, shared 2-core VM)
def test_diverging_batch_member_leaves_others_intact():
    absurd = dataclasses.replace(sj.paper_gains(), k21=1e6, k22=1e6)
    controllers = [_tanh_smftc(), _tanh_smftc(absurd), _tanh_smftc(lam_hat0=(1.0, 1.0)),
                   _tanh_smftc(dataclasses.replace(sj.paper_gains(), eps=2.0))]
    faults = [sj.FaultScenario(**{k: v[i] for k, v in BATCH_FAULTS.items()}) for i in range(4)]
    batched = jax.vmap(_batch_sim)(_stack(controllers), _stack(faults))
    status = np.asarray(batched.status)
    assert status[1] == rollout.BOUND, status
    assert np.isfinite(float(batched.t_fail[1])) and float(batched.t_fail[1]) < 0.1
    for i in (0, 2, 3):
        single = _batch_sim(controllers[i], faults[i])
        assert int(single.status) == 0
        m = _index(batched.metrics, i)
        for field in rollout.Metrics._fields:
            if field not in ("lam_settling_time", "t_fail"):  # inf where it never settles
                assert np.all(np.isfinite(np.asarray(getattr(m, field)))), (i, field)
        _assert_same_run(_index(batched, i), single, f"scenario {i}")
    # the diverged member is frozen at its last finite state
    assert np.all(np.isfinite(np.asarray(batched.q[1])))


# ----------------------------------------------------------------------------------------
# 7. Gradients w.r.t. the SMFTC gains
# ----------------------------------------------------------------------------------------

T_GRAD = 1.0
GRAD_FAULT = sj.step_fault((0.3, 0.6), (0.3, 0.6))


def _grad_loss(gains, x0, lam_bounds):
    c = sj.smftc(gains, lam_hat0=(0.5, 0.8), sign="tanh", sign_width=0.05,
                 lam_bounds=lam_bounds)
    m = sj.simulate(ROBOT, c, GRAD_FAULT, t_final=T_GRAD, dt=DT, x0=x0, metrics_only=True)
    return 100.0 * jnp.sum(m.itae) + 1e-3 * jnp.sum(m.control_effort)


_loss_jit = jax.jit(_grad_loss)
_value_and_grad_jit = jax.jit(jax.value_and_grad(_grad_loss))


def _exact_sliding_state():
    """S(0) = 0 exactly on both joints: e(0) = 0 and qd_r(0) = qd_rd(0)."""
    _, qd_d0, _ = evaluate(sj.paper_reference(), 0.0)
    return sj.initial_state(ROBOT, qd_r=tuple(float(v) for v in qd_d0))


GRAD_CASES = {
    # paper initial state: S = (-0.2 pi, ~0); projection (0.1, 2) inactive
    "paper_state": (lambda: sj.initial_state(ROBOT), (0.1, 2.0)),
    # S(0) = 0 exactly, where d sqrt|S| / dS is infinite
    "S_zero": (_exact_sliding_state, (0.1, 2.0)),
    # lam_hat_1 is clipped at 0.48 and lam_hat_2 at 0.8 during the run
    "projection_active": (lambda: sj.initial_state(ROBOT), (0.48, 0.8)),
}


def test_safe_sqrt_abs_gradient_finite_at_zero():
    g0 = jax.grad(safe_sqrt_abs)(0.0)
    assert np.isfinite(float(g0)) and float(g0) == 0.0
    for w in (0.05, 1.0):
        g = jax.grad(lambda s: safe_sqrt_abs(s) * jnp.tanh(s / w))(0.0)
        assert np.isfinite(float(g))
    for s in (1e-6, 0.3, -2.0):
        assert float(safe_sqrt_abs(s)) == pytest.approx(np.sqrt(abs(s)), rel=1e-15)
        assert float(jax.grad(safe_sqrt_abs)(s)) == pytest.approx(
            np.sign(s) / (2 * np.sqrt(abs(s))), rel=1e-12)


@pytest.mark.slow
@pytest.mark.parametrize("case", list(GRAD_CASES))
def test_gain_gradients_match_finite_differences(case):
    make_x0, bounds = GRAD_CASES[case]
    x0 = make_x0()
    lam_bounds = jnp.asarray(bounds)
    gains = sj.paper_gains()
    if case == "S_zero":
        e0 = np.asarray(x0.q[1:] - evaluate(sj.paper_reference(), 0.0)[0])
        ed0 = np.asarray(x0.qd[1:] - evaluate(sj.paper_reference(), 0.0)[1])
        assert np.all(e0 == 0.0) and np.all(ed0 == 0.0)
    if case == "projection_active":
        tr = sj.simulate(ROBOT, sj.smftc(gains, lam_hat0=(0.5, 0.8), sign="tanh",
                                         sign_width=0.05, lam_bounds=bounds),
                         GRAD_FAULT, t_final=T_GRAD, dt=DT, x0=x0)
        lh = np.asarray(tr.lam_hat)
        assert np.sum(lh[:, 0] <= bounds[0]) > 10 and np.sum(lh[1:, 1] >= bounds[1]) > 0
    value, grad = _value_and_grad_jit(gains, x0, lam_bounds)
    assert np.isfinite(float(value))
    assert float(value) == pytest.approx(float(_loss_jit(gains, x0, lam_bounds)), rel=1e-12)
    for name in GAIN_NAMES:
        g = float(getattr(grad, name))
        assert np.isfinite(g), f"d loss / d {name} = {g}"
        x = float(getattr(gains, name))
        h = 1e-5 * x
        up = float(_loss_jit(dataclasses.replace(gains, **{name: x + h}), x0, lam_bounds))
        down = float(_loss_jit(dataclasses.replace(gains, **{name: x - h}), x0, lam_bounds))
        fd = (up - down) / (2 * h)
        assert g == pytest.approx(fd, rel=1e-5, abs=1e-8), f"{name}: grad {g}, FD {fd}"
    # the loss depends on every gain
    assert all(abs(float(getattr(grad, n))) > 1e-4 for n in GAIN_NAMES)


# ------------------------------------------------------------------ dtypes and shapes

@pytest.mark.parametrize("dtype", ["float16", "bfloat16", "int32", "complex64", "nonsense"])
def test_only_float32_and_float64_rollouts(dtype):
    with pytest.raises(ValueError, match=r"dtype = .* must be one of float32, float64"):
        sj.simulate(sj.paper_robot(), sj.smftc(), t_final=0.01, dtype=dtype, metrics_only=True)
    with pytest.raises(ValueError, match=r"dtype"):
        sj.run_sweep(sj.sample_scenarios(0, 2), t_final=0.01, dtype=dtype)


@pytest.mark.parametrize("q,qd,field,shape", [((0.0, 0.0), (0.0, 0.0, 0.0), "x0.q", r"\(2,\)"),
                                              ((0.0, 0.0, 0.0), np.zeros((4, 3)), "x0.qd", r"\(4, 3\)")])
def test_initial_state_shape_is_checked(q, qd, field, shape):
    x0 = sj.PlantState(q=np.asarray(q), qd=np.asarray(qd))
    with pytest.raises(ValueError, match=rf"{field} has shape {shape}: must be \(3,\)"):
        sj.simulate(sj.paper_robot(), sj.smftc(), t_final=0.01, x0=x0, metrics_only=True)


@pytest.mark.parametrize("kw,field", [(dict(t_fault=(1.0, 2.0, 3.0), lam=(0.5, 0.5, 0.5)), "t_fault"),
                                      (dict(lam=0.5), "lam"), (dict(ramp=np.zeros((2, 2, 2))), "ramp")])
def test_fault_and_reference_shapes_are_checked_at_construction(kw, field):
    with pytest.raises(ValueError, match=rf"FaultScenario\.{field} has shape .*must be \(2,\) per joint"):
        sj.step_fault(**kw)
    with pytest.raises(ValueError, match=r"SineReference\.omega has shape \(3,\)"):
        sj.sine_reference(omega=(1.0, 1.0, 1.0))
    # a batch axis first is accepted
    assert np.shape(sj.step_fault(t_fault=np.ones((5, 2)), lam=np.full((5, 2), 0.5),
                                  ramp=np.zeros((5, 2))).t_fault) == (5, 2)
