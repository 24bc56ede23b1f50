"""The optional native (C) closed loop, benchmarks/native.py + benchmarks/native/closed_loop.c,
agrees with the independent NumPy reference benchmarks.baselines.rollout_vectorised.

Both integrate the same model with the same discretisation (ZOH controller every dt,
forward-Euler memory, one RK4 plant step with Lambda at the stage times, left-point
metrics) and the C code transcribes the NumPy operation order, compiled without FMA
contraction; the only remaining differences are libm's vs NumPy's sin/cos/tanh (an ulp
here and there). Over these short horizons the float64 metrics agree to ~1e-15 (often
bitwise); we allow rtol 1e-9, as tests/test_benchmarks.py does between the baselines and
spacejax. max_momentum is zero up to rounding (~1e-14 kg m^2/s): compared in absolute
terms. Skipped when no C compiler is available.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest

from benchmarks import baselines as bl
from benchmarks import common as cm
from benchmarks import native
from spacejax import (FaultScenario, Scenarios, ctc, initial_state, paper_robot, sine_reference,
                      smftc)

if not native.available():
    pytest.skip(f"native closed loop unavailable: {native.unavailable_reason()}",
                allow_module_level=True)

T = 0.6  # [s]: 600 steps at dt = 1e-3, faults switch on inside the horizon
DT = 1e-3
RTOL = 1e-9


def _stack(xs):
    return jax.tree_util.tree_map(lambda *a: np.stack([np.asarray(x) for x in a]), *xs)


@pytest.fixture(scope="module")
def scenarios():
    """Four scenarios (plant robot, fault, reference, initial state) as spacejax objects,
    converted to the baselines' NumPy dict the way benchmarks.run does."""
    rob0 = paper_robot()
    faults = [FaultScenario(np.array([0.05, 0.1]), np.array([0.3, 0.6]), np.zeros(2)),
              FaultScenario(np.array([0.02, 0.0]), np.array([0.5, 1.0]), np.array([0.1, 0.0])),
              FaultScenario(np.zeros(2), np.ones(2), np.zeros(2)),
              FaultScenario(np.array([0.2, 0.3]), np.array([0.7, 0.4]), np.array([0.0, 0.2]))]
    robots = [rob0, dataclasses.replace(rob0, m2=3.5, J2=1.2), dataclasses.replace(rob0, m2=2.6, J2=0.9),
              dataclasses.replace(rob0, a1=1.2)]
    refs = [sine_reference(), sine_reference(amplitude=(0.7, 0.9), omega=(0.5, 0.8)), sine_reference(),
            sine_reference(amplitude=(0.4, 0.6), omega=(1.5, 1.1))]
    x0s = [initial_state(r, f, dq_r=d, qd_r=w) for r, f, d, w in
           zip(robots, refs, [(0, 0), (0.05, -0.08), (0.1, 0.02), (-0.1, 0.05)],
               [(0, 0), (0.1, 0), (0, -0.2), (0.3, 0.1)])]
    batch = Scenarios(robot=_stack(robots), fault=_stack(faults), reference=_stack(refs),
                      x0=_stack(x0s))
    return cm.to_baseline(batch)


@pytest.fixture(scope="module")
def diverging(scenarios):
    """Scenarios 0-2 with huge initial joint rates: 60 rad/s (CTC leaves the error bound
    mid-run), 1e200 rad/s (non-finite at once), 500 rad/s (rate bound at once); plus an
    untouched scenario 3."""
    sc = {k: (v.copy() if isinstance(v, np.ndarray) else dict(v)) for k, v in scenarios.items()}
    sc["qd0"][0, 1] = 60.0
    sc["qd0"][1, 2] = 1e200
    sc["qd0"][2, 1] = 500.0
    return sc


def _numpy(sc, cd, t_final=T):
    with np.errstate(all="ignore"):
        return bl.rollout_vectorised(sc, cd, cm.model_to_baseline(), t_final=t_final, dt=DT)


def _assert_agree(got, ref, label, rtol=RTOL):
    assert set(got) == set(bl.METRIC_FIELDS)
    for k in bl.METRIC_FIELDS:
        assert got[k].shape == ref[k].shape, (label, k)
        if k == "max_momentum":
            np.testing.assert_allclose(got[k], ref[k], rtol=0, atol=1e-10, err_msg=f"{label} {k}")
        elif k == "status":
            np.testing.assert_array_equal(got[k], ref[k], err_msg=f"{label} {k}")
        else:  # NaN / inf patterns must match too (assert_allclose treats NaN == NaN)
            np.testing.assert_allclose(got[k], ref[k], rtol=rtol, atol=0, err_msg=f"{label} {k}")


CONTROLLERS = [("ctc", ctc()), ("smftc-hard", smftc()), ("smftc-tanh", smftc(sign="tanh"))]


@pytest.mark.parametrize("name, controller", CONTROLLERS, ids=[c[0] for c in CONTROLLERS])
def test_native_matches_numpy_baseline(scenarios, name, controller):
    cd = cm.controller_to_baseline(controller)
    ref = _numpy(scenarios, cd)
    got = native.rollout_native(scenarios, cd, cm.model_to_baseline(), t_final=T, dt=DT)
    assert np.all(ref["status"] == 0)
    _assert_agree(got, ref, name)
    assert got["rms_error"].dtype == np.float64 and got["status"].dtype == np.int64


@pytest.mark.parametrize("name, controller", CONTROLLERS[:2], ids=[c[0] for c in CONTROLLERS[:2]])
def test_native_flags_divergence_like_numpy(diverging, name, controller):
    cd = cm.controller_to_baseline(controller)
    ref = _numpy(diverging, cd)
    got = native.rollout_native(diverging, cd, cm.model_to_baseline(), t_final=T, dt=DT)
    assert ref["status"][1] == bl.NONFINITE and ref["status"][2] == bl.BOUND
    assert ref["status"][3] == bl.OK
    if name == "ctc":
        assert ref["status"][0] == bl.BOUND and 0 < ref["t_fail"][0] < T
    _assert_agree(got, ref, name)


def test_threads_do_not_change_results(diverging, scenarios):
    sc = bl.scenario_arrays(
        {k: np.concatenate([scenarios["robot"][k], diverging["robot"][k]]) for k in bl.ROBOT_FIELDS},
        *[[np.concatenate([scenarios[k], diverging[k]]) for k in ks]
          for ks in (("t_fault", "lam", "ramp"), ("amplitude", "omega", "phase", "offset"))],
        np.concatenate([scenarios["q0"], diverging["q0"]]),
        np.concatenate([scenarios["qd0"], diverging["qd0"]]))
    cd = cm.controller_to_baseline(smftc())
    model = cm.model_to_baseline()
    one = native.rollout_native(sc, cd, model, t_final=T, dt=DT, threads=1)
    for threads in (2, 3, 64):
        many = native.rollout_native(sc, cd, model, t_final=T, dt=DT, threads=threads)
        for k in bl.METRIC_FIELDS:  # bitwise (NaN == NaN)
            np.testing.assert_array_equal(many[k], one[k], err_msg=f"threads={threads} {k}")
    assert set(one["status"].tolist()) == {bl.OK, bl.NONFINITE, bl.BOUND}


def test_float32_variant_close_to_float64(scenarios):
    cd = cm.controller_to_baseline(smftc(sign="tanh"))
    model = cm.model_to_baseline()
    if not native.available("float32"):
        pytest.skip(native.unavailable_reason("float32"))
    f64 = native.rollout_native(scenarios, cd, model, t_final=T, dt=DT)
    f32 = native.rollout_native(scenarios, cd, model, t_final=T, dt=DT, dtype="float32")
    assert f32["rms_error"].dtype == np.float32
    np.testing.assert_array_equal(f32["status"], f64["status"])
    for k in ("rms_error", "itae", "control_effort", "max_tau"):
        np.testing.assert_allclose(f32[k], f64[k], rtol=1e-3, err_msg=k)


def test_time_native_and_bad_inputs(scenarios):
    cd = cm.controller_to_baseline(ctc())
    model = cm.model_to_baseline()
    rate = native.time_native(scenarios, cd, model, t_final=0.05, dt=DT, threads=2, repeats=1)
    assert np.isfinite(rate) and rate > 0
    kw = dict(t_final=0.05, dt=DT)
    with pytest.raises(ValueError, match="multiple of dt"):
        native.rollout_native(scenarios, cd, model, t_final=0.0505, dt=DT)
    with pytest.raises(ValueError, match="threads"):
        native.rollout_native(scenarios, cd, model, threads=0, **kw)
    with pytest.raises(ValueError, match="dtype"):
        native.rollout_native(scenarios, cd, model, dtype="float16", **kw)
    with pytest.raises(ValueError, match="kind"):
        native.rollout_native(scenarios, {"kind": "pid"}, model, **kw)
    with pytest.raises(ValueError, match="sign"):
        native.rollout_native(scenarios, {**cm.controller_to_baseline(smftc()), "sign": "soft"},
                              model, **kw)
    with pytest.raises(ValueError, match="lam"):
        native.rollout_native({k: v for k, v in scenarios.items() if k != "lam"}, cd, model, **kw)
    with pytest.raises(ValueError, match="shape"):
        native.rollout_native({**scenarios, "omega": scenarios["omega"][:, :1]}, cd, model, **kw)
    with pytest.raises(ValueError, match="model lacks"):
        native.rollout_native(scenarios, cd, {"m0": 1.0}, **kw)
