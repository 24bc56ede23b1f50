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

The batch kernel (``kernel="batch"``, benchmarks/native/closed_loop_batch.c) integrates the
same model with the same discretisation, but with FMA contraction, polynomial sin/cos/tanh
(<= 2 ulp), angle addition for theta1 + theta2 and reciprocals of D_00 and det(Dbar): every
step differs from the scalar kernel in the last bits. Those differences stay at rounding
level over these horizons for CTC and the smooth (tanh / sat) SMFTC, which agree to ~1e-13
relative: RTOL (1e-9) again. The hard sign amplifies them: where |S| is at rounding level a
last-bit difference can flip sgn(S), moving v by dt k2 and lam_hat by dt alpha Gamma |r tau|
(~1e-4 relative), after which the two runs follow slightly different chattering paths, so
(as tests/test_benchmarks.py does for the NumPy baselines against spacejax) the hard sign
is compared with HARD_RTOL = 1e-3 on the metrics, exactly on status and t_fail, and on the
settling times to one sample (2 dt). Within the batch kernel, every lane executes the same
instructions on its own data, so a scenario's metrics are bitwise independent of its lane,
of the batch size (padding) and of the thread count: those tests are exact.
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
HARD_RTOL = 1e-3  # hard-sign SMFTC, batch kernel against the scalar one / NumPy (see above)

HAVE_BATCH = native.available("float64", "batch")
needs_batch = pytest.mark.skipif(not HAVE_BATCH, reason="batch kernel unavailable: "
                                 + native.unavailable_reason("float64", "batch"))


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


def _assert_agree(got, ref, label, rtol=RTOL, mom_rtol=0.0):
    assert set(got) == set(bl.METRIC_FIELDS)
    for k in bl.METRIC_FIELDS:
        assert got[k].shape == ref[k].shape, (label, k)
        if k == "max_momentum":
            np.testing.assert_allclose(got[k], ref[k], rtol=mom_rtol, atol=1e-10,
                                       err_msg=f"{label} {k}")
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


# --------------------------------------------------------------------------------------
# batch (SIMD) kernel
# --------------------------------------------------------------------------------------

BATCH_CONTROLLERS = CONTROLLERS + [("smftc-sat", smftc(sign="sat"))]


def _assert_close_hard(got, ref, label):
    """Hard-sign comparison (module docstring): metrics to HARD_RTOL, status and t_fail
    exact, settling times to 2 dt, same NaN / inf pattern."""
    for k in bl.METRIC_FIELDS:
        if k in ("status", "t_fail"):
            np.testing.assert_array_equal(got[k], ref[k], err_msg=f"{label} {k}")
        elif k == "max_momentum":  # ~0, or huge for a diverging run
            np.testing.assert_allclose(got[k], ref[k], rtol=RTOL, atol=1e-10, err_msg=f"{label} {k}")
        elif k == "lam_settling_time":
            np.testing.assert_array_equal(np.isfinite(got[k]), np.isfinite(ref[k]), err_msg=k)
            fin = np.isfinite(ref[k])
            np.testing.assert_allclose(got[k][fin], ref[k][fin], rtol=0, atol=2 * DT,
                                       err_msg=f"{label} {k}")
        else:
            np.testing.assert_allclose(got[k], ref[k], rtol=HARD_RTOL, atol=0,
                                       err_msg=f"{label} {k}")


def _assert_batch_agrees(got, ref, name, label):
    if name == "smftc-hard":
        _assert_close_hard(got, ref, label)
    else:  # max_momentum: ~0 (absolute), or huge for a diverging run (relative)
        _assert_agree(got, ref, label, mom_rtol=RTOL)


def _bitwise(got, ref, label):
    for k in bl.METRIC_FIELDS:  # NaN == NaN
        np.testing.assert_array_equal(got[k], ref[k], err_msg=f"{label} {k}")


def _concat(*scs):
    """One scenario dict from several (rows in order)."""
    cat = lambda k: np.concatenate([s[k] for s in scs])
    return bl.scenario_arrays({k: np.concatenate([s["robot"][k] for s in scs]) for k in bl.ROBOT_FIELDS},
                              [cat(k) for k in ("t_fault", "lam", "ramp")],
                              [cat(k) for k in ("amplitude", "omega", "phase", "offset")],
                              cat("q0"), cat("qd0"))


@needs_batch
@pytest.mark.parametrize("name, controller", BATCH_CONTROLLERS, ids=[c[0] for c in BATCH_CONTROLLERS])
def test_batch_kernel_matches_scalar_and_numpy(scenarios, name, controller):
    cd = cm.controller_to_baseline(controller)
    model = cm.model_to_baseline()
    ref = _numpy(scenarios, cd)
    scalar = native.rollout_native(scenarios, cd, model, t_final=T, dt=DT)
    got = native.rollout_native(scenarios, cd, model, t_final=T, dt=DT, kernel="batch")
    assert np.all(ref["status"] == 0)
    assert got["rms_error"].dtype == np.float64 and got["status"].dtype == np.int64
    _assert_batch_agrees(got, ref, name, f"{name} batch vs numpy")
    _assert_batch_agrees(got, scalar, name, f"{name} batch vs scalar")


@needs_batch
@pytest.mark.parametrize("name, controller", CONTROLLERS[:2], ids=[c[0] for c in CONTROLLERS[:2]])
def test_batch_kernel_flags_divergence_like_numpy(diverging, name, controller):
    cd = cm.controller_to_baseline(controller)
    ref = _numpy(diverging, cd)
    got = native.rollout_native(diverging, cd, cm.model_to_baseline(), t_final=T, dt=DT,
                                kernel="batch")
    assert list(ref["status"][1:]) == [bl.NONFINITE, bl.BOUND, bl.OK]
    _assert_batch_agrees(got, ref, name, f"{name} batch vs numpy")


@needs_batch
@pytest.mark.filterwarnings("ignore:overflow encountered in cast")  # 1e200 rad/s in float32
@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_batch_padding_and_threads_are_bitwise_neutral(scenarios, diverging, dtype):
    """A scenario's metrics do not depend on its lane, the batch size (padding lanes of the
    last group) or the thread count: bitwise, by construction (module docstring)."""
    if not native.available(dtype, "batch"):
        pytest.skip(native.unavailable_reason(dtype, "batch"))
    w = native.lanes(dtype)
    # 2 w + 11 (or more) rows: whole groups and a partly padded one
    big = _concat(*[scenarios, diverging] * (w // 4 + 1), bl.take(scenarios, [0, 1, 2]))
    n = big["q0"].shape[0]
    assert n % w != 0 and n > 2 * w
    model = cm.model_to_baseline()
    kw = dict(t_final=0.2, dt=DT, dtype=dtype, kernel="batch")
    for name, controller in (CONTROLLERS[1], CONTROLLERS[2]):  # hard sign and tanh
        cd = cm.controller_to_baseline(controller)
        full = native.rollout_native(big, cd, model, **kw)
        assert set(full["status"].tolist()) == {bl.OK, bl.NONFINITE, bl.BOUND}
        for threads in (2, 3, 64):
            _bitwise(native.rollout_native(big, cd, model, threads=threads, **kw), full,
                     f"{name} threads={threads}")
        rev = np.arange(n)[::-1].copy()  # every scenario in another lane and group
        _bitwise(native.rollout_native(bl.take(big, rev), cd, model, **kw),
                 {k: v[rev] for k, v in full.items()}, f"{name} reversed")
        for idx in ([0], [5], [n - 1], list(range(w - 1)), list(range(3, w + 4))):
            _bitwise(native.rollout_native(bl.take(big, idx), cd, model, **kw),
                     {k: v[idx] for k, v in full.items()}, f"{name} rows {idx}")
    empty = native.rollout_native(bl.take(big, np.arange(0)), cd, model, **kw)
    assert set(empty) == set(bl.METRIC_FIELDS)
    assert all(v.shape[0] == 0 for v in empty.values())


@needs_batch
def test_batch_float32_close_to_float64(scenarios):
    if not native.available("float32", "batch"):
        pytest.skip(native.unavailable_reason("float32", "batch"))
    cd = cm.controller_to_baseline(smftc(sign="tanh"))
    model = cm.model_to_baseline()
    kw = dict(t_final=T, dt=DT, dtype="float32")
    f64 = native.rollout_native(scenarios, cd, model, t_final=T, dt=DT, kernel="batch")
    f32 = native.rollout_native(scenarios, cd, model, kernel="batch", **kw)
    f32_scalar = native.rollout_native(scenarios, cd, model, **kw)
    assert f32["rms_error"].dtype == np.float32
    np.testing.assert_array_equal(f32["status"], f64["status"])
    for k in ("rms_error", "itae", "control_effort", "max_tau"):
        np.testing.assert_allclose(f32[k], f64[k], rtol=1e-3, err_msg=k)
        np.testing.assert_allclose(f32[k], f32_scalar[k], rtol=1e-3, err_msg=k)


@needs_batch
@pytest.mark.parametrize("dtype, tol", [("float64", 2.5e-16), ("float32", 1.5e-7)])
def test_batch_polynomial_trig_accuracy(dtype, tol):
    """The batch kernel's sin / cos (absolute error) and tanh (relative error) against
    NumPy's float64 functions, over the angles a rollout meets and beyond; NaN / inf in,
    NaN out (tanh: +-1 at +-inf)."""
    if not native.available(dtype, "batch"):
        pytest.skip(native.unavailable_reason(dtype, "batch"))
    rng = np.random.default_rng(0)
    x = np.concatenate([np.linspace(-60, 60, 200_001), rng.uniform(-2e3, 2e3, 100_000),
                        np.arange(-300, 300) * (np.pi / 4)]).astype(dtype)
    xd = x.astype(np.float64)
    for which, ref in (("sin", np.sin), ("cos", np.cos)):
        got = native.batch_math(which, x, dtype).astype(np.float64)
        assert np.max(np.abs(got - ref(xd))) <= tol, which
    xt = np.concatenate([np.linspace(-25, 25, 200_001), np.logspace(-30, 1.5, 10_000)]).astype(dtype)
    xt = np.concatenate([xt, -xt])
    got = native.batch_math("tanh", xt, dtype).astype(np.float64)
    ref = np.tanh(xt.astype(np.float64))
    nz = ref != 0
    assert np.all(got[~nz] == 0)
    assert np.max(np.abs(got[nz] - ref[nz]) / np.abs(ref[nz])) <= 2 * tol
    special = np.array([np.nan, np.inf, -np.inf], dtype=dtype)
    assert np.all(np.isnan(native.batch_math("sin", special, dtype)))
    assert np.all(np.isnan(native.batch_math("cos", special, dtype)))
    np.testing.assert_array_equal(native.batch_math("tanh", special, dtype), [np.nan, 1.0, -1.0])


@needs_batch
def test_batch_time_and_bad_inputs(scenarios):
    cd = cm.controller_to_baseline(ctc())
    model = cm.model_to_baseline()
    kw = dict(t_final=0.05, dt=DT, kernel="batch")
    rate = native.time_native(scenarios, cd, model, threads=2, repeats=1, **kw)
    assert np.isfinite(rate) and rate > 0
    assert native.lanes("float64") >= 1 and native.lanes("float32") >= 1
    with pytest.raises(ValueError, match="kernel"):
        native.rollout_native(scenarios, cd, model, t_final=0.05, dt=DT, kernel="simd")
    with pytest.raises(ValueError, match="kernel"):
        native.time_native(scenarios, cd, model, t_final=0.05, dt=DT, kernel=None)
    assert not native.available("float64", "simd")
    assert "kernel" in native.unavailable_reason("float64", "simd")
    with pytest.raises(ValueError, match="threads"):
        native.rollout_native(scenarios, cd, model, threads=0, **kw)
    with pytest.raises(ValueError, match="dtype"):
        native.rollout_native(scenarios, cd, model, dtype="float16", **kw)
    with pytest.raises(ValueError, match="multiple of dt"):
        native.rollout_native(scenarios, cd, model, t_final=0.0505, dt=DT, kernel="batch")
    with pytest.raises(ValueError, match="sign"):
        native.rollout_native(scenarios, {**cm.controller_to_baseline(smftc()), "sign": "soft"},
                              model, **kw)
    with pytest.raises(ValueError, match="sign_width"):
        native.rollout_native(scenarios, cm.controller_to_baseline(smftc(sign="tanh")) | {"sign_width": 0.0},
                              model, **kw)
    with pytest.raises(ValueError, match="qd0"):
        native.rollout_native({k: v for k, v in scenarios.items() if k != "qd0"}, cd, model, **kw)
    with pytest.raises(ValueError, match="repeats"):
        native.time_native(scenarios, cd, model, repeats=0, **kw)
    with pytest.raises(ValueError, match="which"):
        native.batch_math("exp", [1.0])
