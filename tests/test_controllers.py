"""Controllers, faults, references and simulate(): validation, building blocks and one
SMFTC/CTC step checked against a NumPy hand computation of the paper's equations."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import spacejax as sj
from spacejax.controllers import Observation, RefSample, SMFTCState
from spacejax.reference import evaluate

ROBOT = sj.paper_robot()
GAIN_NAMES = ("k11", "k12", "k21", "k22", "alpha", "Gamma", "eps")
PAPER_GAINS = dict(k11=0.15, k12=0.8, k21=0.1, k22=0.2, alpha=4.5, Gamma=0.1, eps=3.0)
BAD_POSITIVE = [0.0, -1.0, math.nan, math.inf, -math.inf]


# ----------------------------------------------------------------------------------------
# Validation
# ----------------------------------------------------------------------------------------

def test_paper_gains_values():
    g = sj.paper_gains()
    assert {n: float(getattr(g, n)) for n in GAIN_NAMES} == PAPER_GAINS


@pytest.mark.parametrize("name", GAIN_NAMES)
@pytest.mark.parametrize("bad", BAD_POSITIVE)
def test_smftc_gains_reject_non_positive_or_non_finite(name, bad):
    with pytest.raises(ValueError, match=rf"SMFTCGains\.{name}\b"):
        sj.SMFTCGains(**{**PAPER_GAINS, name: bad})


def test_smftc_gains_reject_bad_element_of_batched_gain():
    with pytest.raises(ValueError, match=r"SMFTCGains\.Gamma\b"):
        sj.SMFTCGains(**{**PAPER_GAINS, "Gamma": np.array([0.1, 0.2, -0.3])})
    g = sj.SMFTCGains(**{**PAPER_GAINS, "Gamma": np.array([0.1, 0.2, 0.3])})
    np.testing.assert_array_equal(np.asarray(g.Gamma), [0.1, 0.2, 0.3])


@pytest.mark.parametrize("sign", ["sgn", "Hard", "", None, "smooth"])
def test_smftc_rejects_bad_sign(sign):
    with pytest.raises(ValueError, match=r"sign"):
        sj.smftc(sign=sign)


@pytest.mark.parametrize("bounds", [(0.5, 0.2), (0.5, 0.5), (0.0, 1.0), (-0.1, 1.0),
                                    (0.1, math.inf), (math.nan, 1.0), (0.1, math.nan),
                                    (0.1,), (0.1, 0.5, 1.0)])
def test_smftc_rejects_bad_lam_bounds(bounds):
    with pytest.raises(ValueError, match=r"lam_bounds"):
        sj.smftc(lam_bounds=bounds)


@pytest.mark.parametrize("sign", ["tanh", "sat"])
@pytest.mark.parametrize("width", BAD_POSITIVE)
def test_smftc_rejects_bad_sign_width(sign, width):
    with pytest.raises(ValueError, match=r"sign_width"):
        sj.smftc(sign=sign, sign_width=width)


def test_smftc_accepts_valid_options():
    for sign in ("hard", "tanh", "sat"):
        c = sj.smftc(sign=sign, sign_width=0.1, lam_bounds=(0.2, 1.5))
        assert c.sign == sign
    assert sj.smftc(lam_bounds=None).lam_bounds is None


@pytest.mark.parametrize("field, kw", [("lam_hat0", dict(lam_hat0=(0.0, 1.0))),
                                       ("lam_hat0", dict(lam_hat0=(math.nan, 1.0))),
                                       ("v0", dict(v0=(math.inf, 0.0))),
                                       ("gains", dict(gains=dict(PAPER_GAINS)))])
def test_smftc_rejects_bad_initial_values_and_gain_type(field, kw):
    with pytest.raises(ValueError, match=field):
        sj.smftc(**kw)


@pytest.mark.parametrize("name", ["kp", "kv"])
@pytest.mark.parametrize("bad", BAD_POSITIVE)
def test_ctc_rejects_bad_gains(name, bad):
    with pytest.raises(ValueError, match=rf"ctc\.{name}\b"):
        sj.ctc(**{name: bad})


FAULT_OK = dict(t_fault=np.array([10.0, 15.0]), lam=np.array([0.3, 0.6]), ramp=np.zeros(2))


@pytest.mark.parametrize("field, bad", [
    ("lam", 0.0), ("lam", -0.1), ("lam", 1.0 + 1e-12), ("lam", 1.5), ("lam", math.nan),
    ("t_fault", -1.0), ("t_fault", math.nan), ("t_fault", math.inf),
    ("ramp", -0.5), ("ramp", math.nan), ("ramp", math.inf),
])
def test_fault_scenario_rejects_bad_fields(field, bad):
    value = FAULT_OK[field].copy()
    value[1] = bad
    with pytest.raises(ValueError, match=rf"FaultScenario\.{field}\b"):
        sj.FaultScenario(**{**FAULT_OK, field: value})
    with pytest.raises(ValueError, match=rf"FaultScenario\.{field}\b"):
        sj.step_fault(**{**FAULT_OK, field: tuple(value)})
    batched = np.tile(FAULT_OK[field], (3, 1))
    batched[2, 0] = bad
    with pytest.raises(ValueError, match=rf"FaultScenario\.{field}\b"):
        sj.FaultScenario(**{**{k: np.tile(v, (3, 1)) for k, v in FAULT_OK.items()},
                            field: batched})


def test_fault_scenario_accepts_edges():
    f = sj.step_fault(t_fault=(0.0, 0.0), lam=(1.0, 1e-6), ramp=(0.0, 0.0))
    np.testing.assert_array_equal(np.asarray(f.lam), [1.0, 1e-6])
    # onset at t = 0 acts from the first sample; lam = 1 is healthy
    # 1 - (1 - lam): exact to ~1e-16 absolute
    np.testing.assert_allclose(np.asarray(sj.fault_gains(f, 0.0)), [1.0, 1e-6], rtol=0, atol=1e-15)


@pytest.mark.parametrize("kw, field", [
    (dict(dt=0.0), "dt"), (dict(dt=-1e-3), "dt"), (dict(dt=math.nan), "dt"),
    (dict(dt=math.inf), "dt"), (dict(dt="0.001"), "dt"),
    (dict(t_final=1.0005), "t_final"), (dict(t_final=0.0005), "t_final"),
    (dict(t_final=0.0), "t_final"), (dict(t_final=-1.0), "t_final"),
    (dict(t_final=math.nan), "t_final"), (dict(t_final=1.0, dt=0.3), "t_final"),
    (dict(decimate=0), "decimate"), (dict(decimate=-2), "decimate"),
    (dict(decimate=3), "decimate"), (dict(decimate=2.0), "decimate"),
    (dict(window=0.0), "window"), (dict(window=-1.0), "window"), (dict(window=1.5), "window"),
    (dict(window=math.nan), "window"),
    (dict(dtype=jnp.int32), "dtype"), (dict(dtype=bool), "dtype"),
    (dict(dtype=jnp.complex64), "dtype"),
])
def test_simulate_rejects_bad_arguments(kw, field):
    args = dict(t_final=1.0, dt=1e-3)
    args.update(kw)
    with pytest.raises(ValueError, match=rf"\b{field} = "):
        sj.simulate(ROBOT, sj.ctc(), **args)


# ----------------------------------------------------------------------------------------
# Faults and references
# ----------------------------------------------------------------------------------------

def test_fault_gains_ramp_is_linear_decline():
    f = sj.step_fault(t_fault=(1.0, 2.0), lam=(0.3, 0.6), ramp=(2.0, 0.0))
    t = np.linspace(0.0, 5.0, 501)
    lam = np.asarray(jax.vmap(lambda tt: sj.fault_gains(f, tt))(jnp.asarray(t)))
    assert lam.shape == (501, 2)
    assert sj.fault_gains(f, 0.5).shape == (2,)
    expected1 = np.where(t <= 1.0, 1.0, np.where(t >= 3.0, 0.3, 1.0 - 0.7 * (t - 1.0) / 2.0))
    expected2 = np.where(t >= 2.0, 0.6, 1.0)
    np.testing.assert_allclose(lam[:, 0], expected1, atol=1e-14)
    np.testing.assert_allclose(lam[:, 1], expected2, atol=1e-15)
    # piecewise linear: zero second differences inside the ramp, slope -(1 - lam) / ramp
    inside = (t > 1.0 + 1e-9) & (t < 3.0 - 1e-9)
    slope = np.diff(lam[:, 0]) / np.diff(t)
    np.testing.assert_allclose(slope[inside[:-1] & inside[1:]], -0.35, rtol=1e-9)
    assert np.all(np.diff(lam[:, 0]) <= 1e-15)  # monotone non-increasing


def test_paper_and_no_fault_gains():
    f = sj.paper_fault()
    for t, expected in [(0.0, (1, 1)), (9.999, (1, 1)), (10.0, (0.3, 1)), (14.999, (0.3, 1)),
                        (15.0, (0.3, 0.6)), (30.0, (0.3, 0.6))]:
        np.testing.assert_allclose(np.asarray(sj.fault_gains(f, t)), expected, atol=1e-15)
    for t in (0.0, 10.0, 30.0):
        np.testing.assert_array_equal(np.asarray(sj.fault_gains(sj.no_fault(), t)), [1.0, 1.0])


@pytest.mark.parametrize("ref", [
    sj.paper_reference(),
    sj.sine_reference(amplitude=(0.7, 1.3), omega=(0.5, 1.7), phase=(0.3, -1.1),
                      offset=(0.2, -0.4)),
], ids=["paper", "general"])
def test_reference_derivatives_match_finite_differences(ref):
    h = 1e-5
    for t in (0.0, 0.37, 2.5, 11.0, 29.9):
        q, qd, qdd = (np.asarray(a) for a in evaluate(ref, t))
        qp, qdp, _ = (np.asarray(a) for a in evaluate(ref, t + h))
        qm, qdm, _ = (np.asarray(a) for a in evaluate(ref, t - h))
        np.testing.assert_allclose(qd, (qp - qm) / (2 * h), rtol=1e-8, atol=1e-9)
        np.testing.assert_allclose(qdd, (qdp - qdm) / (2 * h), rtol=1e-8, atol=1e-9)
        A, w = np.asarray(ref.amplitude), np.asarray(ref.omega)
        np.testing.assert_allclose(q, np.asarray(ref.offset) + A * np.sin(w * t + np.asarray(ref.phase)),
                                   atol=1e-14)


def test_paper_reference_values():
    for t in (0.0, 1.3, 7.7):
        q, _, _ = evaluate(sj.paper_reference(), t)
        np.testing.assert_allclose(np.asarray(q), [np.sin(0.2 * np.pi * t), np.cos(0.2 * np.pi * t)],
                                   atol=1e-14)


# ----------------------------------------------------------------------------------------
# One controller step against a hand computation
# ----------------------------------------------------------------------------------------

MODEL = sj.RobotParams(m0=42.0, m1=3.3, m2=2.8, J0=38.0, J1=1.1, J2=0.9,
                       l0=1.05, l1=3.0, l2=3.0, a1=1.4, a2=1.6)  # differs from the plant
OBS = Observation(t=jnp.asarray(1.234), q=jnp.array([0.2, 0.45, 1.1]),
                  qd=jnp.array([0.07, -0.3, 0.25]))  # non-zero momentum: phi != 0
REF = RefSample(q=jnp.array([0.38, 1.25]), qd=jnp.array([-0.1, 0.6]),
                qdd=jnp.array([0.4, -0.2]))
# S = ed + eps e = (-0.2 + 3 * 0.07, -0.35 + 3 * -0.15) = (0.01, -0.8)


def _np_sign(S, kind, w):
    return {"hard": np.sign(S), "tanh": np.tanh(S / w), "sat": np.clip(S / w, -1, 1)}[kind]


def _hand_smftc(gains, v, lam_hat, sign, width, bounds, dt):
    """Eqs. (16), (18), (19), (20) with NumPy, Dbar and Hbar from sj.joint_model."""
    g = {n: float(getattr(gains, n)) for n in GAIN_NAMES}
    q, qd = np.asarray(OBS.q), np.asarray(OBS.qd)
    qd_r = qd[1:]
    e = q[1:] - np.asarray(REF.q)
    ed = qd_r - np.asarray(REF.qd)
    S = ed + g["eps"] * e  # (16)
    sg = _np_sign(S, sign, width)
    jm = sj.joint_model(MODEL, q, qd)
    Dbar, Hbar = np.asarray(jm.Dbar), np.asarray(jm.Hbar)
    k1 = np.array([g["k11"], g["k12"]])
    k2 = np.array([g["k21"], g["k22"]])
    inner = (-k1 * np.sqrt(np.abs(S)) * sg + v
             + np.linalg.solve(Dbar, Hbar @ qd_r) + np.asarray(REF.qdd) - g["eps"] * ed)
    tau = np.linalg.inv(np.diag(lam_hat)) @ Dbar @ inner  # (18)
    v_new = v - dt * 0.5 * k2 * sg  # (19), forward Euler
    lam_dot = g["alpha"] * g["Gamma"] * np.linalg.inv(Dbar).T @ np.outer(sg, tau)  # (20)
    lam_new = lam_hat + dt * np.diag(lam_dot)  # Lambda_hat is diagonal
    if bounds is not None:
        lam_new = np.clip(lam_new, *bounds)
    return S, tau, v_new, lam_new


@pytest.mark.parametrize("sign", ["hard", "tanh", "sat"])
@pytest.mark.parametrize("bounds, lam_hat", [(None, (0.7, 0.9)), ((0.1, 2.0), (0.7, 0.9)),
                                             ((0.79, 0.81), (0.8, 0.8))],
                         ids=["literal", "projected", "clipped"])
def test_smftc_step_matches_hand_computation(sign, bounds, lam_hat):
    gains = sj.SMFTCGains(k11=0.15, k12=0.8, k21=0.1, k22=0.2, alpha=4.5, Gamma=0.1, eps=3.0)
    v, lam_hat, width, dt = np.array([0.05, -0.02]), np.array(lam_hat), 0.5, 1e-2
    c = sj.smftc(gains, v0=tuple(v), lam_hat0=tuple(lam_hat), sign=sign, sign_width=width,
                 lam_bounds=bounds)
    state = c.init(jnp.float64)
    np.testing.assert_array_equal(np.asarray(state.v), v)
    np.testing.assert_array_equal(np.asarray(state.lam_hat), lam_hat)
    tau, new, info = c.step(state, OBS, REF, MODEL, dt)
    S, tau_h, v_h, lam_h = _hand_smftc(gains, v, lam_hat, sign, width, bounds, dt)
    np.testing.assert_allclose(np.asarray(info.S), S, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(np.asarray(info.lam_hat), lam_hat, rtol=0)  # pre-update
    np.testing.assert_allclose(np.asarray(tau), tau_h, rtol=1e-11)
    np.testing.assert_allclose(np.asarray(new.v), v_h, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(new.lam_hat), lam_h, rtol=1e-11)
    assert isinstance(new, SMFTCState)
    if bounds == (0.79, 0.81):
        # both ends of the projection act: joint 1's estimate rises past the upper bound and
        # joint 2's falls below the lower one (unclipped 0.814-0.829 and 0.767-0.778)
        assert lam_h[0] == 0.81 and lam_h[1] == 0.79
        np.testing.assert_array_equal(np.asarray(new.lam_hat), [0.81, 0.79])


def test_smftc_step_handles_s_zero():
    """S = 0 exactly: sgn(0) = 0, sqrt|0| = 0; tau reduces to the equivalent control."""
    ref = RefSample(q=OBS.q[1:], qd=OBS.qd[1:], qdd=REF.qdd)
    c = sj.smftc(v0=(0.0, 0.0), lam_hat0=(1.0, 1.0))
    tau, new, info = c.step(c.init(jnp.float64), OBS, ref, MODEL, 1e-3)
    np.testing.assert_array_equal(np.asarray(info.S), 0.0)
    jm = sj.joint_model(MODEL, OBS.q, OBS.qd)
    np.testing.assert_allclose(np.asarray(tau),
                               np.asarray(jm.Dbar @ REF.qdd + jm.Hbar @ OBS.qd[1:]), rtol=1e-12)
    np.testing.assert_array_equal(np.asarray(new.v), 0.0)
    np.testing.assert_array_equal(np.asarray(new.lam_hat), 1.0)


@jax.jit
def _energy_terms(q, qd):
    """D and H of MODEL from the kinetic-energy definition (jit: eager is slow)."""
    return (sj.mass_matrix(MODEL, q, method="energy"),
            sj.coriolis_matrix(MODEL, q, qd, method="energy"))


def test_joint_model_dbar_is_schur_complement_of_energy_mass_matrix():
    D = np.asarray(_energy_terms(OBS.q, OBS.qd)[0])
    jm = sj.joint_model(MODEL, OBS.q, OBS.qd)
    np.testing.assert_allclose(np.asarray(jm.Dbar),
                               D[1:, 1:] - np.outer(D[1:, 0], D[0, 1:]) / D[0, 0], rtol=1e-12)


def test_ctc_step_matches_hand_computation():
    kp, kv = 10.0, 6.0
    c = sj.ctc(kp=kp, kv=kv)
    tau, state, info = c.step(c.init(jnp.float64), OBS, REF, MODEL, 1e-3)
    q, qd = np.asarray(OBS.q), np.asarray(OBS.qd)
    D, H = (np.asarray(a) for a in _energy_terms(OBS.q, OBS.qd))
    hqd = H @ qd
    Dbar = D[1:, 1:] - np.outer(D[1:, 0], D[0, 1:]) / D[0, 0]
    Cbar = hqd[1:] - D[1:, 0] * hqd[0] / D[0, 0]  # eq. (12)
    e, ed = q[1:] - np.asarray(REF.q), qd[1:] - np.asarray(REF.qd)
    expected = Dbar @ (np.asarray(REF.qdd) - kv * ed - kp * e) + Cbar  # eq. (37)
    np.testing.assert_allclose(np.asarray(tau), expected, rtol=1e-10)
    np.testing.assert_array_equal(np.asarray(info.lam_hat), 1.0)  # blind to Lambda


# ----------------------------------------------------------------------------------------
# float32 rollout
# ----------------------------------------------------------------------------------------

@pytest.mark.slow
def test_float32_rollout_runs_and_returns_float32():
    c = sj.smftc(lam_hat0=(0.5, 0.8))
    f = sj.step_fault((1.0, 2.0), (0.4, 0.7), (0.5, 0.0))
    tr32 = sj.simulate(ROBOT, c, f, t_final=2.0, dt=1e-3, dtype=jnp.float32)
    tr64 = sj.simulate(ROBOT, c, f, t_final=2.0, dt=1e-3)
    for name in ("t", "q", "qd", "tau", "S", "lam", "lam_hat", "e", "t_fail"):
        assert getattr(tr32, name).dtype == jnp.float32, name
        assert getattr(tr64, name).dtype == jnp.float64, name
    for name in sj.Metrics._fields:
        expected = jnp.int32 if name == "status" else jnp.float32
        assert getattr(tr32.metrics, name).dtype == expected, name
    assert int(tr32.status) == 0
    for name in ("q", "qd", "tau", "lam_hat"):
        assert np.all(np.isfinite(np.asarray(getattr(tr32, name)))), name
    assert np.max(np.abs(np.asarray(tr32.q, np.float64) - np.asarray(tr64.q))) < 5e-3
    # hard-sign chattering decorrelates the two runs at the 1e-3 rad level
    np.testing.assert_allclose(np.asarray(tr32.metrics.rms_error, np.float64),
                               np.asarray(tr64.metrics.rms_error), rtol=0.05, atol=3e-3)
    m32 = sj.simulate(ROBOT, c, f, t_final=2.0, dt=1e-3, dtype=jnp.float32, metrics_only=True)
    assert m32.rms_error.dtype == jnp.float32
