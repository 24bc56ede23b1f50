"""Every field of ``sj.Metrics`` against a NumPy hand computation from the per-sample
trajectory (``simulate(..., decimate=1)`` records t, e, tau, lam, lam_hat at every sample).

The definitions written out below (docs: Metrics docstring, docs/model.md):

* samples t_k = k dt, k = 0 .. n-1, t_final = n dt; each sample carries weight dt;
* ``post`` = samples with t_k >= t_post, t_post = earliest onset among failing joints
  (0 when nothing fails); ``last`` = the final ``window`` seconds, i.e. the last
  window / dt samples (found here by index, not by comparing times);
* RMS = sqrt(sum dt e^2 / length of the window); ITAE = sum dt t |e|;
  ITAE post = sum dt (t - t_post) |e| over post; chattering = sum |tau_k - tau_{k-1}| / t_final;
* lam_settling_time: (index of the last sample with |lam_hat - lam| > band at or after
  the joint's onset) + 1, times dt, minus the onset; 0 if never out of the band, inf if
  out at the final sample, NaN for a joint that does not fail;
* divergence: the first sample whose error (or new state / torque) leaves ``bounds`` sets
  status and t_fail; that sample still counts, later ones do not; the error metrics and
  lam metrics become inf, max_tau / effort / chattering / momentum keep the alive part.

Horizons are longer than the window (7 s vs 5 s) so that "last window" differs from
"whole run". dt = 5 ms keeps each run to ~1400 steps.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import spacejax as sj

ROBOT = sj.paper_robot()
DT = 5e-3
T_FINAL = 7.0
N = 1400
WINDOW = 5.0
BAND = 0.1

_momentum = jax.jit(jax.vmap(lambda q, qd: sj.angular_momentum(ROBOT, q, qd)))


def _tanh_smftc(**kw):
    kw.setdefault("lam_hat0", (0.5, 0.8))
    return sj.smftc(sign="tanh", sign_width=0.05, **kw)


def hand_metrics(tr, fault, *, dt=DT, window=WINDOW, band=BAND, bounds=None):
    """The metrics of ``tr`` computed from its samples with NumPy (see module docstring)."""
    t = np.asarray(tr.t)
    e, tau = np.asarray(tr.e), np.asarray(tr.tau)
    lam, lam_hat = np.asarray(tr.lam), np.asarray(tr.lam_hat)
    n = t.size
    t_final = n * dt
    k = np.arange(n)
    np.testing.assert_allclose(t, k * dt, rtol=0, atol=1e-12)

    # divergence: first sample whose error leaves the bound (the runs here only use the
    # error bound; the rate and torque bounds stay at their defaults)
    if bounds is not None:
        over = np.any(np.abs(e) > bounds[0], axis=1)
        k_fail = int(np.argmax(over)) if over.any() else None
    else:
        k_fail = None
    alive = k <= k_fail if k_fail is not None else np.ones(n, bool)

    onset = np.asarray(fault.t_fault, float)
    lam_f = np.asarray(fault.lam, float)
    faulty = lam_f < 1
    t_post = onset[faulty].min() if faulty.any() else 0.0
    k_post = int(np.ceil(t_post / dt - 1e-9))  # first sample at or after t_post
    post = (k >= k_post) & alive
    n_last = int(round(window / dt))
    last = (k >= n - n_last) & alive

    a = alive[:, None]
    ae = np.abs(e)
    h = {}
    h["rms_error"] = np.sqrt(np.sum(dt * e**2 * a, 0) / t_final)
    h["rms_error_post"] = np.sqrt(np.sum(dt * e[post] ** 2, 0) / max(t_final - t_post, dt))
    h["rms_error_last"] = np.sqrt(np.sum(dt * e[last] ** 2, 0) / window)
    h["max_error"] = np.max(ae[alive], 0)
    h["max_error_post"] = np.max(ae[post], 0) if post.any() else np.zeros(2)
    h["itae"] = np.sum(dt * t[alive, None] * ae[alive], 0)
    h["itae_post"] = np.sum(dt * (t[post, None] - t_post) * ae[post], 0)
    h["max_tau"] = np.max(np.abs(tau[alive]), 0)
    h["control_effort"] = np.sum(dt * tau[alive] ** 2, 0)
    ta = tau[alive]
    h["chattering"] = np.sum(np.abs(np.diff(ta, axis=0)), 0) / t_final
    h["lam_error_last"] = np.sum(dt * np.abs(lam_hat - lam)[last], 0) / window
    settle = np.full(2, np.nan)
    for j in range(2):
        if not faulty[j]:
            continue
        out = (np.abs(lam_hat[:, j] - lam[:, j]) > band) & (t >= onset[j]) & alive
        if not out.any():
            settle[j] = 0.0
        elif out[n - 1]:
            settle[j] = np.inf
        else:
            k_out = int(np.nonzero(out)[0][-1])
            settle[j] = max((k_out + 1) * dt - onset[j], 0.0)
    h["lam_settling_time"] = settle
    L = np.asarray(_momentum(tr.q, tr.qd))
    h["max_momentum"] = np.max(np.abs(L[alive]))
    h["status"] = 0 if k_fail is None else 2
    h["t_fail"] = np.inf if k_fail is None else t[k_fail]
    if k_fail is not None:
        for f in ("rms_error", "rms_error_post", "rms_error_last", "max_error",
                  "max_error_post", "itae", "itae_post", "lam_error_last", "lam_settling_time"):
            h[f] = np.full(2, np.inf)
    assert set(h) == set(sj.Metrics._fields)
    return h, dict(alive=alive, post=post, last=last, k_fail=k_fail, k_post=k_post)


def assert_metrics_match(m, h, momentum_rtol=1e-9, label=""):
    for f in sj.Metrics._fields:
        got, want = np.asarray(getattr(m, f)), np.asarray(h[f])
        if f == "status":
            assert int(got) == int(want), (label, f, got, want)
            continue
        rtol = momentum_rtol if f == "max_momentum" else 1e-10
        # max |D[0,:] qd| is rounding-level (~1e-10, formulas differ at ~1e-15) unless the
        # base spins
        atol = 1e-13 if f == "max_momentum" else 1e-12
        np.testing.assert_allclose(got, want, rtol=rtol, atol=atol, err_msg=f"{label} {f}")
        # NaN / inf in the same places (assert_allclose treats equal inf / nan as equal)
        np.testing.assert_array_equal(np.isnan(got), np.isnan(want), err_msg=f"{label} {f}")
        np.testing.assert_array_equal(np.isinf(got), np.isinf(want), err_msg=f"{label} {f}")


def _sim(controller, fault, **kw):
    args = dict(t_final=T_FINAL, dt=DT, decimate=1)
    args.update(kw)
    return jax.device_get(sj.simulate(ROBOT, controller, fault, **args))


# name -> (controller, fault, simulate kwargs). All share one compiled rollout per
# controller type (same horizon, dt, window, bounds).
CASES = {
    # joint 1 fails exactly at a sample (t = 1.0 = 200 dt), joint 2 between samples with a
    # ramp; lam_hat settles inside the horizon on both joints (measured 5.045 s, 5.7 s)
    "at_sample": (_tanh_smftc(), sj.step_fault((1.0, 1.0025), (0.3, 0.6), (0.0, 0.5)), {}),
    # the first onset falls between samples (1.0025 s: first post sample is 1.005 s);
    # joint 2 does not fail: NaN settling time, and its t_fault = 0 does not move t_post
    "between_samples": (_tanh_smftc(), sj.step_fault((1.0025, 0.0), (0.4, 1.0)), {}),
    # no fault: post = whole run, settling NaN on both joints; a spinning base makes the
    # momentum metric O(1) rather than rounding-level
    "no_fault_spinning": (_tanh_smftc(), sj.no_fault(), dict(
        x0=sj.PlantState(q=sj.initial_state(ROBOT).q,
                         qd=sj.initial_state(ROBOT).qd.at[0].set(0.05)))),
    # CTC is blind to Lambda (lam_hat = 1): joint 1 (lam 0.3) is out of the band up to the
    # end -> inf; joint 2 (lam 0.95) is never out -> 0
    "ctc_never_and_always": (sj.ctc(), sj.step_fault((1.0, 2.0), (0.3, 0.95)), {}),
}


@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.slow  # ~14 s under load (--durations, shared 2-core VM)
def test_every_metric_matches_hand_computation(case):
    controller, fault, kw = CASES[case]
    tr = _sim(controller, fault, **kw)
    h, masks = hand_metrics(tr, fault)
    assert_metrics_match(tr.metrics, h, label=case)
    # the windows really differ: the last window is 5 s of a 7 s run (1000 of 1400 samples)
    assert masks["last"].sum() == 1000
    assert not np.allclose(h["rms_error_last"], h["rms_error"], rtol=1e-3)
    settle = np.asarray(tr.metrics.lam_settling_time)
    if case == "at_sample":
        assert masks["k_post"] == 200 and float(tr.t[200]) == 1.0
        # finite settling times, compared as numbers above; here their measured size
        assert np.all(np.isfinite(settle)) and np.all(settle > 1.0), settle
    if case == "between_samples":
        assert masks["k_post"] == 201  # t_post = 1.0025 s, first sample 1.005 s
        assert not np.isnan(settle[0]) and np.isnan(settle[1])  # joint 1: inf (measured)
        # itae_post weights by t - t_post with t_post between samples (not the sample time)
        assert float(np.asarray(tr.metrics.itae_post)[0]) > 0
    if case == "no_fault_spinning":
        assert np.all(np.isnan(settle))
        np.testing.assert_allclose(tr.metrics.rms_error_post, tr.metrics.rms_error, rtol=1e-12)
        assert float(tr.metrics.max_momentum) > 1.0
    if case == "ctc_never_and_always":
        assert np.isinf(settle[0]) and settle[1] == 0.0


@pytest.mark.slow  # ~35 s under load (--durations, shared 2-core VM)
def test_custom_window_and_metrics_only_agree_with_hand_computation():
    """window = 2.5 s (500 samples); metrics_only returns the same metrics."""
    controller, fault, _ = CASES["at_sample"]
    tr = _sim(controller, fault, window=2.5)
    h, masks = hand_metrics(tr, fault, window=2.5)
    assert masks["last"].sum() == 500
    assert_metrics_match(tr.metrics, h, label="window 2.5")
    m = sj.simulate(ROBOT, controller, fault, t_final=T_FINAL, dt=DT, window=2.5,
                    metrics_only=True)
    assert_metrics_match(m, h, label="window 2.5, metrics_only")
    # with a different window only the *_last metrics change
    full = _sim(controller, fault)
    for f in sj.Metrics._fields:
        a, b = np.asarray(getattr(full.metrics, f)), np.asarray(getattr(tr.metrics, f))
        if f in ("rms_error_last", "lam_error_last"):
            assert not np.allclose(a, b, rtol=1e-3), f
        else:
            np.testing.assert_array_equal(a, b, err_msg=f)


@pytest.mark.slow  # ~19 s under load (--durations, shared 2-core VM)
def test_lam_band_moves_the_settling_time():
    """A wider band settles earlier; both compared with the hand computation."""
    controller, fault, _ = CASES["at_sample"]
    tr = _sim(controller, fault, lam_band=0.2)
    h, _ = hand_metrics(tr, fault, band=0.2)
    assert_metrics_match(tr.metrics, h, label="band 0.2")
    narrow = np.asarray(_sim(controller, fault).metrics.lam_settling_time)
    assert np.all(np.asarray(tr.metrics.lam_settling_time) < narrow)


@pytest.mark.slow  # ~24 s under load (--durations, shared 2-core VM)
def test_divergence_freezes_the_run_and_later_samples_do_not_count():
    """An error bound of 0.04 rad (the unbounded run peaks at 0.059 rad on joint 1) stops
    the run: status 'bound exceeded', t_fail at the first sample over the bound, the state
    frozen from there on, and only the samples up to t_fail enter the metrics."""
    controller, fault, _ = CASES["at_sample"]
    bounds = (0.04, 100.0, 1e6)
    tr = _sim(controller, fault, bounds=bounds)
    h, masks = hand_metrics(tr, fault, bounds=bounds)
    k_fail = masks["k_fail"]
    assert k_fail is not None and 0 < k_fail < N - 100, k_fail
    assert int(tr.status) == 2 and int(tr.metrics.status) == 2
    assert float(tr.t_fail) == float(tr.t[k_fail])
    assert_metrics_match(tr.metrics, h, momentum_rtol=1e-6, label="diverged")
    # frozen: the state after t_fail stays at the state of the failing sample
    q, qd = np.asarray(tr.q), np.asarray(tr.qd)
    np.testing.assert_array_equal(q[k_fail + 1:], np.broadcast_to(q[k_fail], q[k_fail + 1:].shape))
    np.testing.assert_array_equal(qd[k_fail + 1:], np.broadcast_to(qd[k_fail], qd[k_fail + 1:].shape))
    assert not np.array_equal(q[k_fail], q[k_fail - 1])
    # positive control: counting the later samples would change these metrics
    tau = np.asarray(tr.tau)
    effort_all = np.sum(DT * tau**2, 0)
    assert np.all(np.abs(effort_all - h["control_effort"]) > 1e-3 * h["control_effort"])
    assert np.all(np.isfinite(np.asarray(tr.metrics.control_effort)))


# ---------------------------------------------------------------------------------------
# The independent NumPy baseline (benchmarks/baselines.py) on a horizon longer than the
# window, with lam_hat settling inside it
# ---------------------------------------------------------------------------------------

@pytest.mark.slow  # ~21 s under load (--durations, shared 2-core VM)
def test_numpy_baseline_agrees_beyond_the_window():
    from benchmarks import baselines as bl
    from benchmarks import common as cm

    controller, fault, _ = CASES["at_sample"]
    x0 = sj.initial_state(ROBOT)
    one = lambda tree: jax.tree_util.tree_map(lambda a: np.asarray(a)[None], tree)
    batch = sj.Scenarios(robot=one(ROBOT), fault=one(fault), reference=one(sj.paper_reference()),
                         x0=sj.PlantState(*one(tuple(x0))))
    sc_np = cm.to_baseline(batch)
    got = bl.rollout_vectorised(sc_np, cm.controller_to_baseline(controller),
                                cm.model_to_baseline(), t_final=T_FINAL, dt=DT)
    m = sj.simulate(ROBOT, controller, fault, t_final=T_FINAL, dt=DT, metrics_only=True)
    settle = np.asarray(m.lam_settling_time)
    assert np.all(np.isfinite(settle)) and np.all(settle > 1.0)
    assert not np.allclose(np.asarray(m.rms_error_last), np.asarray(m.rms_error), rtol=1e-3)
    for f in sj.Metrics._fields:
        a, b = np.asarray(got[f])[0], np.asarray(getattr(m, f))
        if f == "max_momentum":
            np.testing.assert_allclose(a, b, atol=1e-8, err_msg=f)  # rounding level
        elif f == "lam_settling_time":
            # a settling time is a sample time: equal unless a rounding difference moves
            # |lam_hat - lam| across the band at one sample
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-9, err_msg=f)
        else:
            np.testing.assert_allclose(a, b, rtol=1e-9, atol=0, err_msg=f)
