"""Monte-Carlo sweeps: scenario sampling, chunked/sharded run_sweep, CLI.

Horizons are short (2 s) and batches tiny; compiled sweeps are cached per chunk shape, so
the tests reuse one shape (4 scenarios per chunk) wherever they can.
"""

import dataclasses
import json
import os
import platform
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import numpy as np
import pytest

import spacejax as sj
from spacejax import sweep as sw
from spacejax.cli import sweep as sweep_cli
from spacejax.rollout import BOUND, NONFINITE, OK

T, DT = 2.0, 4e-3  # 500 steps
GAIN_FIELDS = ("k11", "k12", "k21", "k22", "alpha", "Gamma", "eps")
# faults inside the short horizon
DIST = dict(onset_min=0.2, onset_max=1.5, ramp_min=0.1, ramp_max=0.5)
ROOT = Path(__file__).resolve().parents[1]


def _metrics_equal(a, b, idx_a=slice(None), idx_b=slice(None), rtol=0.0, atol=0.0,
                   momentum_atol=0.0):
    for name, x, y in zip(sj.Metrics._fields, a, b):
        x, y = np.asarray(x)[idx_a], np.asarray(y)[idx_b]
        if name == "max_momentum" and momentum_atol:
            np.testing.assert_allclose(x, y, rtol=0, atol=momentum_atol, err_msg=name)
        elif rtol == 0 and atol == 0:
            np.testing.assert_array_equal(x, y, err_msg=name)
        else:
            np.testing.assert_allclose(x, y, rtol=rtol, atol=atol, err_msg=name)


@pytest.fixture(scope="module")
def scenarios():
    return sw.sample_scenarios(7, 6, sw.ScenarioDistribution(**DIST))


@pytest.fixture(scope="module")
def result(scenarios):
    # 6 scenarios in chunks of 4: two chunks, the second padded with 2 copies
    return sw.run_sweep(scenarios, "smftc", t_final=T, dt=DT, chunk_size=4)


# ---------------------------------------------------------------------------- sampling


def test_same_seed_same_scenarios_different_seed_differ():
    a = sw.sample_scenarios(0, 5)
    b = sw.sample_scenarios(jax.random.key(0), 5)
    c = sw.sample_scenarios(1, 5)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a.reference.amplitude, c.reference.amplitude)
    assert not np.array_equal(a.x0.q, c.x0.q)
    # scenario i depends on (key, i) only: a slice can be drawn on its own (one per host)
    d = sw.sample_scenarios(0, 3, start=2)
    for x, y in zip(jax.tree_util.tree_leaves(a.take(slice(2, 5))), jax.tree_util.tree_leaves(d)):
        np.testing.assert_array_equal(x, y)


def test_samples_follow_the_distribution():
    dist = sw.ScenarioDistribution(p_fail=(0.2, 0.3, 0.5), lam_min=0.2, lam_max=0.7,
                                   onset_min=3.0, onset_max=4.0, p_ramp=0.5, ramp_min=1.0,
                                   ramp_max=2.0, dq0_max=0.05)
    s = sw.sample_scenarios(3, 400, dist)
    lam, tf, ramp = s.fault.lam, s.fault.t_fault, s.fault.ramp
    failing = lam < 1
    n_fail = failing.sum(axis=1)
    freq = np.bincount(n_fail, minlength=3) / len(s)
    np.testing.assert_allclose(freq, [0.2, 0.3, 0.5], atol=0.08)
    assert np.all((lam[failing] >= 0.2) & (lam[failing] <= 0.7))
    assert np.all((tf[failing] >= 3.0) & (tf[failing] <= 4.0)) and np.all(tf[~failing] == 0)
    ramped = ramp[failing] > 0
    assert 0.35 < ramped.mean() < 0.65
    assert np.all((ramp[failing][ramped] >= 1.0) & (ramp[failing][ramped] <= 2.0))
    assert np.all(ramp[~failing] == 0)
    nom = sj.paper_robot()
    assert np.all(np.abs(s.robot.m2 / nom.m2 - 1) <= 0.2) and np.std(s.robot.m2) > 0
    assert np.all(np.abs(s.robot.J2 / nom.J2 - 1) <= 0.2)
    np.testing.assert_array_equal(s.robot.m1, nom.m1)
    cols = s.columns()
    assert np.all(np.abs(cols["dq0_1"]) <= 0.05) and np.all(np.abs(cols["dq0_2"]) <= 0.05)
    # zero angular momentum at t = 0 for the perturbed plant
    h = jax.vmap(sj.angular_momentum)(s.robot, s.x0.q, s.x0.qd)
    np.testing.assert_allclose(h, 0.0, atol=1e-12)


@pytest.mark.parametrize("kw, field, text", [
    (dict(lam_min=0.0), "lam_min", "(0, 1]"),
    (dict(lam_max=1.5), "lam_max", "(0, 1]"),
    (dict(lam_min=0.8, lam_max=0.5), "lam_min", "<= lam_max"),
    (dict(onset_min=12.0, onset_max=3.0), "onset_min", "<= onset_max"),
    (dict(onset_min=-1.0), "onset_min", ">= 0"),
    (dict(p_ramp=1.5), "p_ramp", "[0, 1]"),
    (dict(p_fail=(0.5, 0.5, 0.5)), "p_fail", "sum"),
    (dict(p_fail=(0.5, 0.5)), "p_fail", "shape"),
    (dict(m_rel=(0.0, 0.0, 1.0)), "m_rel", "[0, 1)"),
    (dict(amp_max=4.0), "amp_max", "pi"),
    (dict(dq0_max=2.0), "dq0_max", "pi/2"),
    (dict(omega_min=float("nan")), "omega_min", "finite"),
    (dict(ramp_min=3.0, ramp_max=1.0), "ramp_min", "<= ramp_max"),
])
def test_distribution_validation_names_the_field(kw, field, text):
    with pytest.raises(ValueError) as e:
        sw.ScenarioDistribution(**kw)
    msg = str(e.value)
    assert f"ScenarioDistribution.{field}" in msg and text in msg, msg
    if field not in ("p_fail",) and "nan" not in str(kw):
        assert repr(float(kw[field]) if np.ndim(kw[field]) == 0 else kw[field][2]) in msg, msg


# ---------------------------------------------------------------------------- run_sweep


def test_sweep_rows_equal_one_by_one_simulate(scenarios, result):
    assert result.timing["n_compiles"] <= 1 and result.config["n_chunks"] == 2
    ctrl = sw.make_controller("smftc")
    nominal = sj.paper_robot()
    singles = [sj.simulate(controller=ctrl, t_final=T, dt=DT, model=nominal, metrics_only=True,
                           **scenarios.get(i)) for i in range(len(scenarios))]
    # whole outputs: one row per scenario, no padding rows left from the padded last chunk
    for name, *cols in zip(sj.Metrics._fields, result.metrics, *singles):
        got, want = np.asarray(cols[0]), np.stack([np.asarray(c) for c in cols[1:]])
        assert got.shape == want.shape, (name, got.shape, want.shape)
        np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-12, err_msg=name)
    rows = result.to_rows()
    assert len(rows) == len(scenarios) == len(result)
    assert [r["index"] for r in rows] == list(range(len(scenarios)))
    assert rows[3]["index"] == 3 and rows[3]["status_name"] == "ok"
    assert rows[3]["rms_error_post_2"] == float(result.metrics.rms_error_post[3, 1])
    assert rows[3]["lam_1"] == float(scenarios.fault.lam[3, 0])


def test_chunk_size_does_not_change_results(scenarios, result):
    sw._COMPILED.clear()  # positive control for the n_compiles == 0 below
    small = sw.run_sweep(scenarios, "smftc", t_final=T, dt=DT, chunk_size=1)
    assert small.timing["n_compiles"] == 1
    assert small.metrics.rms_error.shape == result.metrics.rms_error.shape == (6, 2)
    assert small.config["chunk_size"] == 1 and small.config["n_chunks"] == 6
    # bit for bit, max_momentum included (zero up to rounding, ~1e-14 kg m^2/s, the most
    # sensitive sum): every call runs a multiple of blocks.LANES lanes
    _metrics_equal(result.metrics, small.metrics)
    calls = []
    again = sw.run_sweep(scenarios, "smftc", t_final=T, dt=DT, chunk_size=4,
                         progress=lambda done, total, s: calls.append((done, total)))
    assert again.timing["n_compiles"] == 0  # same padded shape (16 lanes): compiled once
    assert calls == [(4, 6), (6, 6)]
    _metrics_equal(result.metrics, again.metrics)


_TWO_DEVICES = textwrap.dedent("""
    import sys, jax, numpy as np
    jax.config.update("jax_enable_x64", True)
    from spacejax import sweep as sw
    devs = jax.local_devices()
    assert len(devs) == 2, devs
    dist = sw.ScenarioDistribution(onset_min=0.2, onset_max=1.5, ramp_min=0.1, ramp_max=0.5)
    sc = sw.sample_scenarios(7, 6, dist)
    two = sw.run_sweep(sc, "smftc", t_final=2.0, dt=4e-3, chunk_size=4)
    one = sw.run_sweep(sc, "smftc", t_final=2.0, dt=4e-3, chunk_size=4, devices=devs[:1])
    small = sw.run_sweep(sc, "smftc", t_final=2.0, dt=4e-3, chunk_size=1)
    assert two.config["n_devices"] == 2 and one.config["n_devices"] == 1
    np.savez(sys.argv[1], **{"two_" + k: v for k, v in two.metrics._asdict().items()},
             **{"one_" + k: v for k, v in one.metrics._asdict().items()},
             **{"small_" + k: v for k, v in small.metrics._asdict().items()})
""")


@pytest.mark.slow  # ~36 s under load (--durations, shared 2-core VM)
def test_device_count_does_not_change_results(result, tmp_path):
    out = tmp_path / "two.npz"
    # XLA's default code generation (FMA on): every block runs through the same
    # single-device program, so the results are bit-for-bit the same (spacejax.blocks)
    flags = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
    env = {**os.environ, "XLA_FLAGS": flags.strip(), "JAX_PLATFORMS": "cpu"}
    p = subprocess.run([sys.executable, "-c", _TWO_DEVICES, str(out)], env=env, cwd=ROOT,
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    r = np.load(out)
    for name in sj.Metrics._fields:
        np.testing.assert_array_equal(r["two_" + name], r["one_" + name], err_msg=name)
        np.testing.assert_array_equal(r["two_" + name], r["small_" + name], err_msg=name)
        # and against this process (1 device, its own XLA flags)
        np.testing.assert_allclose(r["two_" + name], np.asarray(getattr(result.metrics, name)),
                                   rtol=1e-12, atol=1e-12, err_msg=name)


def test_diverging_scenarios_are_flagged_and_do_not_poison_others(scenarios, result):
    sub = scenarios.take([0, 1, 2, 3])
    q, qd = np.array(sub.x0.q), np.array(sub.x0.qd)
    qd[1, 1] = 500.0  # above the 100 rad/s bound
    q[2, 2] = np.nan  # non-finite state
    bad = sw.Scenarios(robot=sub.robot, fault=sub.fault, reference=sub.reference,
                       x0=sj.PlantState(q=q, qd=qd), index=sub.index)
    r = sw.run_sweep(bad, "smftc", t_final=T, dt=DT, chunk_size=4)
    np.testing.assert_array_equal(r.status, [OK, BOUND, NONFINITE, OK])
    assert np.isinf(r.metrics.rms_error_post[1:3]).all()
    assert np.isfinite(r.metrics.t_fail[1:3]).all() and np.isinf(r.metrics.t_fail[[0, 3]]).all()
    # the healthy scenarios keep exactly the metrics they have in the clean sweep
    _metrics_equal(r.metrics, result.metrics, [0, 3], [0, 3])
    s = r.summary()
    assert s["status_counts"] == {"ok": 2, "non-finite": 1, "bound exceeded": 1}
    ok_last = np.max(np.asarray(r.metrics.rms_error_last)[[0, 3]], axis=1)
    n_ok = int(np.sum(ok_last < r.config["success_tol"]))
    assert s["n_diverged"] == 2 and s["n_success"] == n_ok == int(r.success.sum())
    # on this 2 s horizon no scenario meets the 0.01 rad tolerance (measured last-window
    # RMS 0.21 and 0.10 rad for the healthy two), so n_success is 0; with a loose tolerance exactly the two healthy
    # scenarios succeed and the diverged ones never do
    loose = dataclasses.replace(r, config={**r.config, "success_tol": 10.0})
    assert loose.summary()["n_success"] == 2
    np.testing.assert_array_equal(loose.success, [True, False, False, True])
    for k in sw.SUMMARY_KEYS:
        # the two diverged runs are counted as such, not as "non-finite" (issue 22)
        assert s[k]["n"] == 2 and s[k]["n_diverged"] == 2 and s[k]["n_nonfinite"] == 0
        assert all(np.isfinite(s[k][f"p{p}"]) for p in (50, 90, 95, 99))
    assert s["rms_error_post"]["max"] == pytest.approx(r.scalar("rms_error_post")[[0, 3]].max())
    assert list(r.worst(2)) == [1, 2]  # diverged rank worst
    assert not r.success[1:3].any()


def test_summary_worst_and_csv(result, tmp_path):
    s = result.summary()
    assert s["n"] == 6 and sum(s["status_counts"].values()) == 6
    v = result.scalar("rms_error_post")
    assert s["rms_error_post"]["p50"] == pytest.approx(np.percentile(v, 50))
    w = result.worst(3, key="max_tau")
    assert list(w) == list(np.argsort(-result.scalar("max_tau"), kind="stable")[:3])
    path = tmp_path / "s.csv"
    result.write_csv(path)
    import csv

    rows = list(csv.DictReader(open(path)))
    assert len(rows) == 6 and {"status", "status_name", "success", "lam_1", "m2",
                                "rms_error_post_1"} <= set(rows[0])
    assert float(rows[2]["max_tau_2"]) == float(result.metrics.max_tau[2, 1])


def test_nan_means_not_applicable(result):
    # lam_settling_time is NaN for a joint that does not fail
    lst = np.array([[np.nan, 1.0], [np.nan, np.nan], [2.0, np.nan], [0.5, 0.2], [np.inf, 0.1],
                    [3.0, 4.0]])
    r = dataclasses.replace(result, metrics=result.metrics._replace(lam_settling_time=lst))
    np.testing.assert_array_equal(r.scalar("lam_settling_time"),
                                  [1.0, np.nan, 2.0, 0.5, np.inf, 4.0])
    assert list(r.worst(6, "lam_settling_time")) == [4, 5, 2, 0, 3, 1]


@pytest.mark.slow  # ~18 s under load (--durations, shared 2-core VM)
def test_resimulate_worst_gives_full_trajectories_with_the_sweep_metrics(result):
    w = result.worst(1)
    (traj,) = sw.resimulate(result.scenarios, w, "smftc", t_final=T, dt=DT, decimate=20)
    assert traj.t.shape == (int(round(T / DT)) // 20,) and traj.q.shape == (traj.t.size, 3)
    # bit for bit, with this process's (FMA) code: the same blocks as the sweep
    _metrics_equal(traj.metrics, result.metrics, idx_a=(), idx_b=w[0])
    with pytest.raises(ValueError, match="decimate"):
        sw.resimulate(result.scenarios, w, "smftc", t_final=T, dt=DT, decimate=7)
    with pytest.raises(ValueError, match="idx"):
        sw.resimulate(result.scenarios, [len(result)], "smftc", t_final=T, dt=DT)
    assert sw.resimulate(result.scenarios, [], "smftc", t_final=T, dt=DT) == []


def test_envelope_onset_grid():
    env = sj.envelope_grid("onset", x=[0.3, 1.0], y=[0.5, 1.0], joint=2, controllers=("smftc",),
                           t_final=T, dt=DT, chunk_size=4)
    assert env.grid("smftc").shape == (2, 2)
    lam = env.results["smftc"].scenarios.fault.lam.reshape(2, 2, 2)
    np.testing.assert_array_equal(lam[..., 1], [[0.3, 1.0], [0.3, 1.0]])
    np.testing.assert_array_equal(lam[..., 0], 1.0)
    assert set(env.to_dict()) >= {"x", "y", "success", "success_rate"}


def test_load_gains(tmp_path):
    g = sj.paper_gains()
    fields = {k: float(getattr(g, k)) for k in GAIN_FIELDS}
    (tmp_path / "a.json").write_text(json.dumps({**fields, "loss": 0.1}))
    (tmp_path / "b.json").write_text(json.dumps({"gains": {**fields, "k11": 0.3}, "history": []}))
    assert float(sw.load_gains(tmp_path / "a.json").k12) == 0.8
    assert float(sw.load_gains(tmp_path / "b.json").k11) == 0.3
    (tmp_path / "c.json").write_text(json.dumps({"k11": 1.0}))
    with pytest.raises(ValueError, match="missing k12"):
        sw.load_gains(tmp_path / "c.json")


# ---------------------------------------------------------------------------- CLI


@pytest.mark.slow  # ~43 s under load (--durations, shared 2-core VM)
def test_cli_small_run_writes_csv_json_figures(tmp_path, capsys):
    g = sj.paper_gains()
    gains = tmp_path / "gains.json"
    gains.write_text(json.dumps({"gains": {k: float(getattr(g, k)) for k in GAIN_FIELDS},
                                 "loss": 1.0}))
    out = tmp_path / "out"
    rc = sweep_cli.main(["--n", "4", "--t-final", str(T), "--dt", str(DT), "--chunk-size", "4",
                  "--dtype", "float64", "--seed", "7", "--out", str(out), "--gains", str(gains),
                  "--worst", "2", "--grid", "--grid-size", "2", "--payload", "0.1",
                  "--onset-min", "0.2", "--onset-max", "1.5", "--ramp-min", "0.1",
                  "--ramp-max", "0.5"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    assert "4/4" in cap.err and "scenarios/s" in cap.err  # progress line
    assert "worst 2" in cap.out
    for f in ("scenarios.csv", "summary.json", "histograms.png", "worst.png", "envelope.png",
              "worst_trajectories.npz", "envelope.npz"):
        assert (out / f).stat().st_size > 0, f
    lines = (out / "scenarios.csv").read_text().splitlines()
    assert len(lines) == 5 and "status" in lines[0].split(",")
    s = json.loads((out / "summary.json").read_text())
    assert s["summary"]["n"] == 4 and len(s["worst"]["cases"]) == 2
    assert s["config"]["distribution"]["m_rel"][2] == 0.1
    assert s["config"]["gains"]["k12"] == 0.8
    assert set(s["envelope"]["success"]) == set(sw.CONTROLLERS)
    assert s["timing"]["scenario_steps_per_s"] > 0
    assert s["config"]["cpu_codegen"]  # whether the FMA-free flag could be applied
    w = np.load(out / "worst_trajectories.npz")
    assert w["0_t"].ndim == 1 and w["0_q"].shape == (w["0_t"].size, 3)
    worst = s["worst"]["cases"][0]
    assert worst["resim_status"] == worst["status_name"]
    assert int(w["0_index"]) == worst["index"]


@pytest.mark.parametrize("argv", [
    ["--controller", "foo"],
    ["--n", "0"],
    ["--n", "abc"],
    ["--lam-min", "1.5"],
    ["--lam-min", "0.8", "--lam-max", "0.5"],
    ["--p-fail", "0.5,0.5,0.5"],
    ["--p-fail", "0.5,x,0.5"],
    ["--dtype", "float16"],
    ["--t-final", "2.0005"],
    ["--dt", "-1"],
    ["--payload", "1.5"],
    ["--gains", "does-not-exist.json"],
    ["--controller", "ctc", "--gains", "GAINS"],
    ["--bogus"],
    ["--cpu-devices", "0"],
    [],  # no --out
])
def test_cli_bad_options_exit_2_with_one_line(argv, tmp_path, capsys):
    g = tmp_path / "g.json"
    g.write_text(json.dumps({k: 1.0 for k in GAIN_FIELDS}))
    argv = [str(g) if a == "GAINS" else a for a in argv]
    if argv:
        argv = argv + ["--out", str(tmp_path / "o")]
    rc = sweep_cli.main(argv)
    cap = capsys.readouterr()
    assert rc == 2
    lines = cap.err.strip().splitlines()
    assert len(lines) == 1 and "error" in lines[0] and "Traceback" not in cap.err, cap.err
    assert not (tmp_path / "o").exists()


@pytest.mark.slow  # ~62 s under load (--durations, shared 2-core VM)
def test_cli_shards_over_requested_cpu_devices(tmp_path):
    # a fresh process: the host-device count must be set before JAX starts
    out = tmp_path / "o"
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    r = subprocess.run([sys.executable, "-m", "spacejax.sweep", "--n", "4", "--t-final", "0.2",
                        "--worst", "0", "--cpu-devices", "2", "--quiet", "--no-figures",
                        "--out", str(out)],
                       capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 0, r.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["config"]["n_devices"] == 2 and s["config"]["cpu_devices"] == "2 host devices"
    # the CLI applies spacejax's XLA setting itself (import spacejax does not)
    assert s["config"]["xla_small_loop_kernels"] == "applied"
    assert sj.xla.SMALL_LOOP_FLAG in s["config"]["xla_flags"].split()


@pytest.mark.slow  # ~173 s under load (--durations, shared 2-core VM)
def test_cli_default_csv_is_byte_identical_across_chunks_devices_and_resimulates_exactly(tmp_path):
    """The sweep CLI's default (FMA code, 512-bit vectors where the CPU has them): the CSV
    is byte for byte the same for chunk sizes 5, 16, 37 on 1 and 2 host devices, and the
    worst cases, re-simulated in full, have exactly the sweep's metrics."""
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    base = ["--n", "40", "--t-final", "1", "--dt", "2e-3", "--worst", "3", "--quiet",
            "--onset-min", "0.2", "--onset-max", "0.8", "--seed", "3", "--no-figures"]
    csvs = {}
    for chunk, dev in (("5", "1"), ("16", "2"), ("37", "1")):
        out = tmp_path / f"c{chunk}_d{dev}"
        r = subprocess.run([sys.executable, "-m", "spacejax.sweep", *base, "--chunk-size", chunk,
                            "--cpu-devices", dev, "--out", str(out)],
                           capture_output=True, text=True, env=env, timeout=600)
        assert r.returncode == 0, r.stderr[-2000:]
        s = json.loads((out / "summary.json").read_text())
        assert s["config"]["cpu_codegen"] == "fma allowed"
        assert [w["resim_metrics_equal"] for w in s["worst"]["cases"]] == [True] * 3
        csvs[(chunk, dev)] = (out / "scenarios.csv").read_bytes()
    first = next(iter(csvs.values()))
    assert first.count(b"\n") == 41
    assert all(v == first for v in csvs.values()), [k for k, v in csvs.items() if v != first]


@pytest.mark.slow  # ~86 s under load (--durations, shared 2-core VM)
def test_cli_compile_cache_is_filled_and_changes_no_result(tmp_path):
    # without XLA_FLAGS and without the session's compilation cache (tests/conftest.py)
    env = {k: v for k, v in os.environ.items() if k not in (
        "XLA_FLAGS", "JAX_COMPILATION_CACHE_DIR", "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS")}
    cache = tmp_path / "cache"
    base = [sys.executable, "-m", "spacejax.sweep", "--n", "6", "--t-final", "0.4", "--worst",
            "0", "--quiet", "--no-figures"]
    runs = []
    for k, extra in enumerate((["--compile-cache", str(cache)], ["--compile-cache", str(cache)],
                               [])):
        out = tmp_path / f"o{k}"
        r = subprocess.run(base + ["--out", str(out)] + extra, capture_output=True, text=True,
                           env=env, timeout=600)
        assert r.returncode == 0, r.stderr[-2000:]
        runs.append(out)
        if k == 0:
            assert any(cache.iterdir())  # the sweep's program was stored
    s = json.loads((runs[1] / "summary.json").read_text())
    assert s["config"]["compile_cache"] == str(cache)
    assert json.loads((runs[2] / "summary.json").read_text())["config"]["compile_cache"] is None
    csv = [(o / "scenarios.csv").read_bytes() for o in runs]
    assert csv[0] == csv[1] == csv[2]


@pytest.mark.slow  # ~12 s under load (--durations, shared 2-core VM)
def test_cli_lam_bounds_come_from_the_gains_file_unless_given(tmp_path, capsys):
    g = sj.paper_gains()
    gains = tmp_path / "g.json"
    gains.write_text(json.dumps({"gains": {k: float(getattr(g, k)) for k in GAIN_FIELDS},
                                 "controller": {"lam_bounds": [0.02, 2.0]}}))
    base = ["--n", "2", "--t-final", "0.2", "--worst", "0", "--quiet", "--gains", str(gains)]
    for extra, want in (([], [0.02, 2.0]), (["--lam-bounds", "0.05,1.5"], [0.05, 1.5])):
        out = tmp_path / f"o{len(extra)}"
        assert sweep_cli.main(base + extra + ["--out", str(out)]) == 0
        assert json.loads((out / "summary.json").read_text())["config"]["lam_bounds"] == want
    out = tmp_path / "plain"
    assert sweep_cli.main(["--n", "2", "--t-final", "0.2", "--worst", "0", "--quiet", "--out", str(out)]) == 0
    assert json.loads((out / "summary.json").read_text())["config"]["lam_bounds"] == [0.1, 2.0]
    capsys.readouterr()
    for bad in (["--lam-bounds", "0.3,0.1"], ["--lam-bounds", "x"],
                ["--controller", "smftc-literal", "--lam-bounds", "0.02,2"]):
        rc = sweep_cli.main(["--n", "2", "--t-final", "0.2", "--out", str(tmp_path / "bad")] + bad)
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and len(err) == 1 and "--lam-bounds" in err[0], err
    assert not (tmp_path / "bad").exists()


def test_cli_existing_out_dir_needs_force(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("precious")
    rc = sweep_cli.main(["--n", "2", "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "--force" in err[0]
    assert sorted(os.listdir(out)) == ["keep.txt"]


def test_cli_module_entry_point(tmp_path):
    p = subprocess.run([sys.executable, "-m", "spacejax.sweep", "--n", "0", "--out",
                        str(tmp_path / "o")], cwd=ROOT, capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1, p.stderr


# ---------------------------------------------------------------- per-scenario initial state

_INITIAL_STATE = textwrap.dedent("""
    import sys, jax, numpy as np
    jax.config.update("jax_enable_x64", True)
    import spacejax as sj
    dist = sj.ScenarioDistribution(onset_min=0.2, onset_max=1.5, lam_hat0_min=0.4,
                                   lam_hat0_max=1.6, v0_max=0.2)
    sc = sj.sample_scenarios(5, 4, dist)
    r = sj.run_sweep(sc, "smftc", t_final=2.0, dt=4e-3, chunk_size=4)
    for i in range(len(sc)):
        ctrl = sj.smftc(lam_hat0=sc.lam_hat0[i], v0=sc.v0[i])
        m = sj.simulate(controller=ctrl, t_final=2.0, dt=4e-3, model=sj.paper_robot(),
                        metrics_only=True, **sc.get(i))
        for name, a, b in zip(sj.Metrics._fields, m, r.metrics):
            assert np.array_equal(np.asarray(a), np.asarray(b)[i], equal_nan=True), (i, name)
    print("same bits")
""")


@pytest.mark.skipif(platform.machine().lower() not in ("x86_64", "amd64"),
                    reason="FMA-free code generation (--xla_cpu_max_isa=AVX) is x86 only")
@pytest.mark.slow  # ~29 s under load (--durations, shared 2-core VM)
def test_per_scenario_initial_state_is_simulate_with_that_controller():
    """Scenarios.lam_hat0 / v0 give, bit for bit, simulate(..., smftc(lam_hat0=..., v0=...))
    of that scenario (FMA-free code, so that batch shape cannot change the rounding)."""
    env = {**os.environ, "XLA_FLAGS": sj.xla.REPRODUCIBLE_FLAG, "JAX_PLATFORMS": "cpu"}
    p = subprocess.run([sys.executable, "-c", _INITIAL_STATE], env=env, cwd=ROOT,
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    assert "same bits" in p.stdout


def test_initial_state_sampling_keeps_the_other_draws():
    base = sw.sample_scenarios(11, 5)
    dist = sw.ScenarioDistribution(lam_hat0_min=0.5, lam_hat0_max=0.8, v0_max=0.3)
    with_init = sw.sample_scenarios(11, 5, dist)
    assert base.lam_hat0 is None and base.v0 is None
    for a, b in zip(jax.tree_util.tree_leaves(base), jax.tree_util.tree_leaves(
            dataclasses.replace(with_init, lam_hat0=None, v0=None))):
        np.testing.assert_array_equal(a, b)
    assert with_init.lam_hat0.shape == (5, 2) and with_init.v0.shape == (5, 2)
    assert ((with_init.lam_hat0 >= 0.5) & (with_init.lam_hat0 <= 0.8)).all()
    assert (np.abs(with_init.v0) <= 0.3).all()
    cols = with_init.columns()
    assert {"lam_hat0_1", "lam_hat0_2", "v0_1", "v0_2"} <= set(cols)
    assert "lam_hat0_1" not in base.columns()
    # CTC ignores them
    ctc = sj.ctc()
    assert sj.with_initial_state(ctc, lam_hat0=with_init.lam_hat0[0]) is ctc


@pytest.mark.parametrize("kw, msg", [
    (dict(lam_hat0_min=0.5), "lam_hat0_max"),
    (dict(lam_hat0_min=0.0, lam_hat0_max=1.0), "lam_hat0_min = 0.0 is invalid"),
    (dict(lam_hat0_min=1.2, lam_hat0_max=1.0), "lam_hat0_min = 1.2 is invalid: must be <="),
    (dict(v0_max=-1.0), "v0_max = -1.0 is invalid"),
    (dict(v0_max=float("inf")), "v0_max = inf is invalid"),
])
def test_initial_state_distribution_is_validated(kw, msg):
    with pytest.raises(ValueError, match=msg):
        sw.ScenarioDistribution(**kw)


def test_cli_lam_hat0_flag_is_validated(tmp_path, capsys):
    rc = sweep_cli.main(["--lam-hat0", "1.0", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "--lam-hat0" in err[0]


# ------------------------------------------------------------ streamed, resumable sweeps

_STREAM = ["--n", "160", "--t-final", "20", "--chunk-size", "8", "--worst", "0",
           "--onset-min", "0.5", "--onset-max", "2", "--cpu-devices", "1", "--no-figures"]


def _sweep_proc(out, *extra, wait=True):
    cmd = [sys.executable, "-m", "spacejax.sweep", *_STREAM, "--out", str(out), *extra]
    if wait:
        return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=900)
    return subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


@pytest.mark.slow
def test_interrupted_and_resumed_sweep_equals_an_uninterrupted_one(tmp_path):
    """SIGINT mid-run: exit 130, one line, partial summary with counts, the finished chunks
    kept; --resume then gives scenarios.csv and scenarios.npz byte for byte equal to an
    uninterrupted sweep."""
    import signal
    import time as _time

    whole = _sweep_proc(tmp_path / "whole", "--quiet")
    assert whole.returncode == 0, whole.stderr[-2000:]
    cut = tmp_path / "cut"
    p = _sweep_proc(cut, "--quiet", wait=False)
    chunks = cut / "chunks"
    t0 = _time.monotonic()
    while _time.monotonic() - t0 < 600:
        if chunks.is_dir() and sum(f.startswith("chunk_") for f in os.listdir(chunks)) >= 1:
            break
        _time.sleep(0.01)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=600)
    if p.returncode == 0:  # finished before the signal landed: nothing to test on this run
        pytest.skip("the sweep ended before SIGINT arrived")
    assert p.returncode == 130, err[-2000:]
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "interrupted" in lines[0] and "--resume" in lines[0], err
    s = json.loads((cut / "summary.json").read_text())
    assert s["partial"] is True and 0 < s["done"] < s["n"] == 160
    assert not (cut / "scenarios.csv").exists()
    r = _sweep_proc(cut, "--quiet", "--resume")
    assert r.returncode == 0, r.stderr[-2000:]
    for f in ("scenarios.csv", "scenarios.npz"):
        assert (cut / f).read_bytes() == (tmp_path / "whole" / f).read_bytes(), f
    s = json.loads((cut / "summary.json").read_text())
    assert s["partial"] is False and s["resumed_chunks"] >= 1


@pytest.mark.slow  # ~21 s under load (--durations, shared 2-core VM)
def test_resume_refuses_a_missing_other_or_corrupt_store(tmp_path, capsys):
    base = ["--n", "6", "--t-final", "0.2", "--chunk-size", "2", "--worst", "0", "--quiet",
            "--onset-min", "0.05", "--onset-max", "0.1"]
    out = tmp_path / "o"
    assert sweep_cli.main(base + ["--out", str(tmp_path / "none"), "--resume"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "holds no interrupted sweep" in err[0]
    assert sweep_cli.main(base + ["--out", str(out)]) == 0
    capsys.readouterr()
    rc = sweep_cli.main(base[:1] + ["7"] + base[2:] + ["--out", str(out), "--resume"])  # other --n
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "another sweep" in err[0] and "n" in err[0]
    (out / "chunks" / "chunk_000001.npz").write_bytes(b"broken")
    rc = sweep_cli.main(base + ["--out", str(out), "--resume"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "chunk_000001.npz is unreadable" in err[0]


@pytest.mark.slow  # ~23 s under load (--durations, shared 2-core VM)
def test_force_removes_only_this_commands_outputs(tmp_path, capsys):
    out = tmp_path / "o"
    base = ["--n", "4", "--t-final", "0.2", "--chunk-size", "2", "--quiet", "--out", str(out)]
    assert sweep_cli.main(base + ["--worst", "1"]) == 0
    assert (out / "worst.png").exists() and (out / "worst_trajectories.npz").exists()
    (out / "mine.txt").write_text("keep")
    assert sweep_cli.main(base + ["--worst", "0", "--force"]) == 0
    capsys.readouterr()
    left = set(os.listdir(out))
    assert "mine.txt" in left and "worst.png" not in left and "worst_trajectories.npz" not in left
    s = json.loads((out / "summary.json").read_text())
    assert "scenarios.csv" in s["outputs"] and "worst.png" not in s["outputs"]


@pytest.mark.parametrize("argv", [["--out", "/proc/spacejax-test/o"], ["--cpu-devices", "4096"],
                                  ["--compile-cache", "/proc/spacejax-test/cache"],
                                  ["--resume", "--force"]])
def test_unusable_out_or_devices_get_one_line_before_any_work(argv, tmp_path, capsys):
    if "--out" not in argv:
        argv = argv + ["--out", str(tmp_path / "o")]
    rc = sweep_cli.main(["--n", "2", "--t-final", "0.2"] + argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "Traceback" not in err[0], err


@pytest.mark.slow  # ~14 s under load (--durations, shared 2-core VM)
def test_run_sweep_stops_when_asked_and_the_store_holds_what_is_done(tmp_path):
    from spacejax.store import ChunkStore

    sc = sw.sample_scenarios(3, 7, sw.ScenarioDistribution(onset_min=0.1, onset_max=0.3))
    store = ChunkStore(tmp_path / "c", {"what": "test"})
    calls = []
    with pytest.raises(sw.SweepInterrupted) as e:
        sw.run_sweep(sc, t_final=0.4, dt=4e-3, chunk_size=2, store=store,
                     should_stop=lambda: calls.append(1) or len(calls) >= 2)
    assert e.value.done == 4 and e.value.n == 7 and store.done == 2
    again = ChunkStore(tmp_path / "c", {"what": "test"}, resume=True)
    assert again.done == 2
    resumed = sw.run_sweep(sc, t_final=0.4, dt=4e-3, chunk_size=2, store=again)
    whole = sw.run_sweep(sc, t_final=0.4, dt=4e-3, chunk_size=2)
    for a, b in zip(resumed.metrics, whole.metrics):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(ValueError, match="another sweep"):
        ChunkStore(tmp_path / "c", {"what": "other"}, resume=True)
    with pytest.raises(ValueError, match="--resume"):
        ChunkStore(tmp_path / "c", {"what": "test"})


@pytest.mark.slow  # ~17 s under load (--durations, shared 2-core VM)
def test_short_sweep_warns_that_faults_fall_beyond_the_horizon():
    sc = sw.sample_scenarios(0, 8)  # onsets 5-20 s
    with pytest.warns(sw.ShortSweepWarning, match="t_final = 1 s"):
        sw.run_sweep(sc, t_final=1.0, dt=4e-3, chunk_size=8)


_ONE_ANSWER = textwrap.dedent("""
    import numpy as np, jax
    jax.config.update("jax_enable_x64", True)
    import spacejax as sj
    assert sj.xla.configure(reproducible=True, small_loops=False)["reproducible"] == "fma-free"
    dist = sj.ScenarioDistribution(onset_min=0.3, onset_max=1.5, p_ramp=0.5, ramp_max=1.0,
                                   lam_hat0_min=0.5, lam_hat0_max=1.5, v0_max=0.2)
    sc = sj.sample_scenarios(9, 6, dist)
    for name in ("smftc", "smftc-literal"):
        r = sj.run_sweep(sc, name, t_final=3.0, dt=2e-3, chunk_size=4)
        ctrl = sj.make_controller(name)
        trajs = sj.resimulate(sc, np.arange(6), ctrl, t_final=3.0, dt=2e-3, decimate=5)
        for i, tr in enumerate(trajs):
            direct = sj.simulate(controller=sc.controller_for(i, ctrl), t_final=3.0, dt=2e-3,
                                 decimate=1, model=sj.paper_robot(), **sc.get(i))
            for f, a, b, c in zip(sj.Metrics._fields, tr.metrics, direct.metrics, r.metrics):
                assert np.array_equal(np.asarray(a), np.asarray(c)[i], equal_nan=True), (name, i, f)
                assert np.array_equal(np.asarray(b), np.asarray(c)[i], equal_nan=True), (name, i, f)
    print("one answer")
""")


@pytest.mark.skipif(platform.machine().lower() not in ("x86_64", "amd64"),
                    reason="FMA-free code generation (--xla_cpu_max_isa=AVX) is x86 only")
@pytest.mark.slow  # ~99 s under load (--durations, shared 2-core VM)
def test_resimulate_and_trajectory_mode_reproduce_the_sweep_with_reproducible_code():
    """spacejax.xla.configure(reproducible=True), the documented easy path: a scenario's
    resimulated trajectory and simulate() in trajectory mode have the sweep's metrics, bit
    for bit (the projected and the literal law)."""
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["JAX_PLATFORMS"] = "cpu"
    p = subprocess.run([sys.executable, "-c", _ONE_ANSWER], env=env, cwd=ROOT,
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    assert "one answer" in p.stdout


def test_block_csv_writer_writes_the_text_of_a_row_by_row_dictwriter(result, tmp_path):
    """The CSV (several blocks of rows) against the standard library's DictWriter fed one
    row at a time, floats as repr; and write_csv of rows writes the same text."""
    import csv as _csv

    from spacejax.io import write_csv, write_csv_columns

    rows = result.to_rows()
    with open(tmp_path / "ref.csv", "w", newline="") as fh:
        w = _csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        for r in rows:
            w.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in r.items()})
    write_csv_columns(tmp_path / "cols.csv", result.columns(), block=3)
    write_csv(tmp_path / "rows.csv", rows)
    ref = (tmp_path / "ref.csv").read_bytes()
    assert ref == (tmp_path / "cols.csv").read_bytes() == (tmp_path / "rows.csv").read_bytes()
    assert ref.count(b"\n") == len(result) + 1


@pytest.mark.slow  # ~28 s under load (--durations, shared 2-core VM)
def test_float64_without_x64_is_refused_not_run_in_float32():
    """Without jax_enable_x64 a float64 rollout would silently run in float32."""
    code = textwrap.dedent("""
        import spacejax as sj
        try:
            sj.run_sweep(sj.sample_scenarios(0, 2), t_final=0.1, dt=1e-2, dtype="float64")
        except ValueError as e:
            print("refused:", e)
        sj.run_sweep(sj.sample_scenarios(0, 2), t_final=0.1, dt=1e-2, dtype="float32")
        print("float32 ok")
    """)
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    p = subprocess.run([sys.executable, "-c", code], env=env, cwd=ROOT, capture_output=True,
                       text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "refused: dtype = 'float64' is invalid without 64-bit JAX" in p.stdout
    assert "float32 ok" in p.stdout
