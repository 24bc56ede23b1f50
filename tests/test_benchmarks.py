"""The benchmark harness (benchmarks/) keeps working, and its NumPy baselines integrate the
same equations as spacejax.

Agreement tolerances. The baselines use the same grid (dt), zero-order hold, forward-Euler
controller memory and RK4 plant step as ``simulate``, but are written independently (the
inertia matrix from the kinetic energy in absolute angles, H qd from Christoffel symbols,
libm sin/cos instead of spacejax's polynomial sincos, different operation order). Rounding
differences of ~1e-16 per step then grow at most linearly over a few hundred steps, so CTC
and the smooth-sign SMFTC agree to ~1e-14 relative; we allow 1e-9. With the hard sign, a
rounding difference can flip sgn(S) at a sample where |S| is at rounding level, which moves
v by dt k2 and lam_hat by dt alpha Gamma |r tau| (~1e-4 relative), after which the runs
follow slightly different chattering paths: the tolerance there is 1e-3 relative for the
integral error metrics (in practice they agree to ~1e-14 over these short horizons, where S
does not sit on zero). max_momentum is zero up to rounding (~1e-14 kg m^2/s): compared in
absolute terms.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from benchmarks import baselines as bl
from benchmarks import common as cm
from spacejax import (FaultScenario, Scenarios, ctc, initial_state, paper_robot, simulate,
                      sine_reference, smftc)

ROOT = Path(__file__).resolve().parents[1]

T_AGREE = 0.3  # [s]: 300 steps, faults switch on inside the horizon


def _scenarios():
    rob0 = paper_robot()
    faults = [FaultScenario(np.array([0.05, 0.1]), np.array([0.3, 0.6]), np.zeros(2)),
              FaultScenario(np.array([0.02, 0.0]), np.array([0.5, 1.0]), np.array([0.1, 0.0])),
              FaultScenario(np.zeros(2), np.ones(2), np.zeros(2))]
    robots = [rob0, dataclasses.replace(rob0, m2=3.5, J2=1.2), dataclasses.replace(rob0, m2=2.6, J2=0.9)]
    refs = [sine_reference(), sine_reference(amplitude=(0.7, 0.9), omega=(0.5, 0.8)), sine_reference()]
    x0s = [initial_state(r, f, dq_r=d, qd_r=w) for r, f, d, w in
           zip(robots, refs, [(0, 0), (0.05, -0.08), (0.1, 0.02)], [(0, 0), (0.1, 0), (0, -0.2)])]
    return robots, faults, refs, x0s


def _stack(xs):
    return jax.tree_util.tree_map(lambda *a: np.stack([np.asarray(x) for x in a]), *xs)


@pytest.fixture(scope="module")
def scenarios():
    robots, faults, refs, x0s = _scenarios()
    batch = Scenarios(robot=_stack(robots), fault=_stack(faults), reference=_stack(refs),
                      x0=_stack(x0s))
    return (robots, faults, refs, x0s), cm.to_baseline(batch)


def _spacejax_metrics(sc, controller, t_final):
    robots, faults, refs, x0s = sc
    out = [cm.metrics_dict(simulate(r, controller, f, ref, x0=x, model=paper_robot(),
                                    t_final=t_final, metrics_only=True, dtype="float64"))
           for r, f, ref, x in zip(robots, faults, refs, x0s)]
    return {k: np.stack([o[k] for o in out]) for k in out[0]}


INTEGRAL = ("rms_error", "rms_error_post", "rms_error_last", "itae", "itae_post",
            "control_effort", "lam_error_last")
PEAK = ("max_error", "max_error_post", "max_tau", "chattering")


@pytest.mark.parametrize("name, controller, rtol", [
    ("ctc", ctc(), 1e-9),
    ("smftc-tanh", smftc(sign="tanh"), 1e-9),
    ("smftc-hard", smftc(), 1e-3),
])
@pytest.mark.slow  # ~47 s under load (--durations, shared 2-core VM)
def test_numpy_baselines_match_spacejax(scenarios, name, controller, rtol):
    sc_jax, sc_np = scenarios
    ref = _spacejax_metrics(sc_jax, controller, T_AGREE)
    cd = cm.controller_to_baseline(controller)
    model = cm.model_to_baseline()
    vec = bl.rollout_vectorised(sc_np, cd, model, t_final=T_AGREE)
    loop = bl.rollout_loop(bl.take(sc_np, [0, 1]), cd, model, t_final=T_AGREE)
    assert np.all(ref["status"] == 0)
    for label, got, idx in (("vectorised", vec, slice(None)), ("loop", loop, slice(0, 2))):
        for k in INTEGRAL + PEAK:
            np.testing.assert_allclose(got[k], ref[k][idx], rtol=rtol, atol=0,
                                       err_msg=f"{label} {name} {k}")
        np.testing.assert_array_equal(got["status"], ref["status"][idx])
        np.testing.assert_array_equal(got["lam_settling_time"], ref["lam_settling_time"][idx])
        np.testing.assert_allclose(got["max_momentum"], ref["max_momentum"][idx], atol=1e-10)


def test_baselines_model_matches_spacejax_dynamics():
    """Energy-based inertia matrix and Christoffel H qd of the baselines against
    spacejax.mass_matrix / coriolis_matrix at random states (plant of a perturbed robot)."""
    from spacejax import coriolis_matrix, mass_matrix

    rob = dataclasses.replace(paper_robot(), m2=3.7, J2=1.3, a1=1.2)
    p = {k: float(getattr(rob, k)) for k in bl.ROBOT_FIELDS}
    rng = np.random.default_rng(0)
    m = bl._Model(p)
    G = bl.link_gram(p)
    for _ in range(5):
        q, qd, u = rng.normal(size=3), rng.normal(size=3), rng.normal(size=2)
        D = np.asarray(mass_matrix(rob, q))
        Hq = np.asarray(coriolis_matrix(rob, q, qd)) @ qd
        D_np, _ = m.matrices(q)
        np.testing.assert_allclose(D_np, D, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(m.coriolis(q, qd), Hq, rtol=1e-10, atol=1e-12)
        qdd = np.linalg.solve(D, np.concatenate([[0.0], u]) - Hq)
        np.testing.assert_allclose(bl.plant_acc(G, q, qd, u), qdd, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(m.acc(q, qd, u), qdd, rtol=1e-10, atol=1e-12)


def test_solve_ivp_baseline_reports_cap_and_nfev(scenarios):
    _, sc_np = scenarios
    model = cm.model_to_baseline()
    r = bl.solve_ivp_scenario(sc_np, 2, cm.controller_to_baseline(ctc()), model, t_final=0.05,
                              time_cap=30.0)
    assert r["success"] and not r["capped"] and r["nfev"] > 0
    assert r["t_reached"] == pytest.approx(0.05)
    capped = bl.solve_ivp_scenario(sc_np, 0, cm.controller_to_baseline(smftc()), model,
                                   t_final=30.0, time_cap=0.2)
    assert capped["capped"] and not capped["success"] and capped["t_reached"] < 30.0


def _run(args, timeout=900):
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    return subprocess.run([sys.executable, "-m", "benchmarks.run", *args], cwd=str(ROOT), env=env,
                          capture_output=True, text=True, timeout=timeout)


@pytest.mark.slow  # ~80 s under load (--durations, shared 2-core VM)
def test_smoke_profile_end_to_end(tmp_path):
    """``python -m benchmarks.run --profile smoke`` (throughput, baselines): the Markdown
    table is printed, JSON + Markdown + PNG are written, nothing is overwritten without
    --force. The gradient, compile and tuning sections are in the slow test below."""
    cp = _run(["--profile", "smoke", "--out", str(tmp_path), "--name", "smoke", "--quiet",
               "--only", "throughput,baselines", "--compare-xla"])
    assert cp.returncode == 0, cp.stderr[-3000:]
    assert "# spacejax benchmarks: profile `smoke`" in cp.stdout
    for sec in ("## 1.", "## 2.", "## Targets"):
        assert sec in cp.stdout, sec
    res = json.loads((tmp_path / "smoke.json").read_text())
    assert (tmp_path / "smoke.md").read_text().startswith("# spacejax benchmarks")
    assert (tmp_path / "smoke.png").stat().st_size > 0
    assert res["errors"] == [], res["errors"]
    for key in ("date", "jax", "device", "cpu_count", "dtypes"):
        assert res["meta"][key], key
    tp = res["throughput"]
    # --compare-xla: each configuration also with XLA's default (spacejax's setting opted out)
    assert {r["xla"] for r in tp} == {"spacejax", "xla-default"}
    for r in tp:
        assert r["xla_setting"] == ("applied" if r["xla"] == "spacejax"
                                    else "SPACEJAX_XLA_DEFAULTS set: not applied"), r
    assert len(res["derived"]["xla_speedups"]) == len(tp) // 2
    assert "XLA default" in cp.stdout
    assert {r["devices"] for r in tp} == {1, 2}
    assert all(r["steps_per_s"] > 0 and r["compile_s"] >= 0 for r in tp)
    assert all(r["n_devices_used"] == r["devices"] for r in tp)
    b = res["baselines"]["controllers"]["ctc"]
    assert b["vectorised"][0]["steps_per_s"] > 0 and b["loop"]["steps_per_s"] > 0
    assert b["ivp"][0]["nfev"] > 0
    for agree in b["agreement"].values():
        assert agree["rms_error"] < 1e-9 and agree["status_equal"]
    assert any(s["baseline"] == "NumPy vectorised" for s in res["derived"]["speedups"])
    assert {t["result"] for t in res["derived"]["targets"]} <= {"pass", "miss", "n/a"}
    text = (tmp_path / "smoke.json").read_text() + (tmp_path / "smoke.md").read_text()
    assert str(ROOT) not in text  # no machine-specific absolute paths in the outputs
    again = _run(["--profile", "smoke", "--out", str(tmp_path), "--name", "smoke", "--only", "tuning"])
    assert again.returncode == 2 and "--force" in again.stderr


@pytest.mark.slow
def test_smoke_gradient_compile_and_tuning_sections(tmp_path):
    """Gradient (forward, reverse with checkpointing), compile-time and tuning sections on
    tiny sizes. Slow because XLA compiles the reverse-mode rollout (minutes of CPU at the
    time of writing, whatever the sizes). The tuning section calls the tuning package's
    comparison; a failure there is reported in the section, not a harness error."""
    cp = _run(["--profile", "smoke", "--out", str(tmp_path), "--name", "grad", "--quiet",
               "--only", "gradient,compile,tuning", "--no-figure"], timeout=3000)
    assert cp.returncode == 0, cp.stderr[-3000:]
    res = json.loads((tmp_path / "grad.json").read_text())
    tuning_errors = [e for e in res["errors"] if e.startswith("tuning")]
    assert [e for e in res["errors"] if e not in tuning_errors] == [], res["errors"]
    assert {g["mode"] for g in res["gradient"]} == {"forward", "reverse"}
    rev = [g for g in res["gradient"] if g["mode"] == "reverse"][0]
    assert rev["grad_finite"] and rev["grad_norm"] > 0 and rev["checkpoint"] == 10
    assert all(g["hwm_total_kb"] > 0 and g["median_s"] > 0 for g in res["gradient"])
    rows = res["compile"]["rows"]  # the smoke profile's entries (no value_and_grad: its
    # program is the gradient section's reverse row)
    assert [r["entry"].split(" ")[0] for r in rows] == ["simulate", "metrics-only"], rows
    assert all("compile_s" in r for r in rows), rows
    assert all(r["n_compiles_second"] == 0 for r in rows), rows
    for sec in ("## 3.", "## 4.", "## 5."):
        assert sec in cp.stdout, sec
    tu = res["tuning"]
    assert tu.get("available") is not None or tu.get("ok") is False
    if tu.get("available"):
        assert "| gradient |" in cp.stdout and "| cmaes |" in cp.stdout, cp.stdout[-3000:]
    if tuning_errors:  # reported, not silently accepted (the tuning package is separate)
        pytest.skip(f"benchmark tuning section failed: {tuning_errors}")


@pytest.mark.parametrize("argv,word", [(["--jobs", "0"], "--jobs 0"),
                                       (["--t-final", "nan"], "--t-final nan"),
                                       (["--out", "/proc/spacejax-bench/o"], "cannot write there")])
def test_bad_options_are_refused_before_any_work(argv, word, tmp_path, capsys):
    from benchmarks.run import main

    if "--out" not in argv:
        argv = argv + ["--out", str(tmp_path)]
    rc = main(["--profile", "smoke", "--name", "x", *argv])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and word in err[0], err
    assert not (tmp_path / "x.json").exists()
