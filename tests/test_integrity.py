"""Issue 22: nothing silently wrong. One writer per folder, verified chunks on resume, the
same scenarios whatever the float setting, honest figures and counts, a clean stop at
every phase, sizes refused before any work, a full disk in one line, and the library's
missing checks. Each test here failed on the code before the fix (see docs/integrity.md).
"""

import errno
import json
import os
import signal
import stat
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import jax
import numpy as np
import pytest

import spacejax as sj
from spacejax import sweep as sw
from spacejax.cli import sweep as sweep_cli

ROOT = Path(__file__).resolve().parents[1]
# one tiny sweep shape for the in-process CLI runs (compiled once per test session)
BASE = ["--n", "6", "--t-final", "0.2", "--chunk-size", "2", "--worst", "0", "--quiet",
        "--onset-min", "0.05", "--onset-max", "0.1", "--no-figures"]  # figures: below


def _run(out, *extra):
    return sweep_cli.main(BASE + ["--out", str(out), *extra])


def _err_lines(capsys):
    return capsys.readouterr().err.strip().splitlines()


def _errors(lines):
    return [ln for ln in lines if ": note:" not in ln]


# -- one writer per folder ----------------------------------------------------------------

@pytest.mark.slow  # ~26 s under load (--durations, shared 2-core VM)
def test_a_second_writer_is_refused_naming_the_first(tmp_path, capsys):
    out = tmp_path / "o"
    holder = subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(f"""
            import sys, time
            from spacejax.io import DirLock
            DirLock({str(out)!r}, "python -m spacejax.sweep").acquire()
            print("locked", flush=True)
            time.sleep(60)
        """)], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        rc = _run(out)
        err = _err_lines(capsys)
        assert rc == 2 and len(err) == 1, err
        assert "in use by another run" in err[0] and f"pid {holder.pid}" in err[0], err
        assert not (out / "chunks").exists() and not (out / "summary.json").exists()
    finally:
        holder.kill()
        holder.wait()
    # the kernel dropped the dead holder's lock: the folder is usable again (stale file)
    assert _run(out, "--force") == 0


# -- verified chunks ----------------------------------------------------------------------

@pytest.fixture(scope="module")
def whole(tmp_path_factory):
    out = tmp_path_factory.mktemp("whole") / "o"
    assert _run(out) == 0
    return out


def _chunk(path):
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def _damage(kind, chunk_path, other_chunk_path):
    a = _chunk(chunk_path)
    if kind == "short":  # arrays cut to 1 of 2 rows, re-saved without a new checksum
        a = {k: (v[:1] if v.ndim and k not in ("_sweep", "_digest") else v) for k, v in a.items()}
    elif kind == "nan":
        a = {k: (np.full_like(v, np.nan) if v.dtype.kind == "f" else v) for k, v in a.items()}
    elif kind == "foreign":  # a whole, valid chunk of another sweep (other seed)
        a = _chunk(other_chunk_path)
    np.savez(chunk_path, **a)


@pytest.mark.parametrize("kind", ["short", "nan", "foreign"])
@pytest.mark.slow  # ~17 s under load (--durations, shared 2-core VM)
def test_a_damaged_chunk_is_refused_by_name_and_recomputed_alone(tmp_path, capsys, whole, kind):
    other = tmp_path / "other"
    if kind == "foreign":
        assert _run(other, "--seed", "1") == 0
    out = tmp_path / "o"
    assert _run(out) == 0
    capsys.readouterr()
    target = out / "chunks" / "chunk_000001.npz"
    _damage(kind, target, other / "chunks" / "chunk_000001.npz")
    (out / "scenarios.csv").unlink()
    rc = _run(out, "--resume")
    err = _errors(_err_lines(capsys))
    assert rc == 2 and len(err) == 1, err
    assert "chunk_000001.npz" in err[0] and "--redo-chunks 1" in err[0], err
    assert "remove the folder" not in err[0]
    before = {k: (out / "chunks" / f"chunk_{k:06d}.npz").stat().st_mtime_ns for k in (0, 2)}
    # the command it names recomputes only that chunk, and the tables equal an
    # uninterrupted sweep's byte for byte
    assert sweep_cli.main(["--out", str(out), "--resume", "--redo-chunks", "1", "--quiet"]) == 0
    for k in (0, 2):
        assert (out / "chunks" / f"chunk_{k:06d}.npz").stat().st_mtime_ns == before[k]
    for f in ("scenarios.csv", "scenarios.npz"):
        assert (out / f).read_bytes() == (whole / f).read_bytes(), f
    assert json.loads((out / "summary.json").read_text())["resumed_chunks"] == 2


@pytest.mark.slow  # ~13 s under load (--durations, shared 2-core VM)
def test_resume_alone_reads_the_sweeps_options(tmp_path, capsys):
    out = tmp_path / "o"
    assert _run(out, "--seed", "3") == 0
    ref = (out / "scenarios.csv").read_bytes()
    (out / "chunks" / "chunk_000002.npz").unlink()
    (out / "scenarios.csv").unlink()
    assert sweep_cli.main(["--out", str(out), "--resume", "--quiet"]) == 0
    assert (out / "scenarios.csv").read_bytes() == ref
    # an option given again that changes a result is still refused
    capsys.readouterr()
    assert sweep_cli.main(["--out", str(out), "--resume", "--seed", "4", "--quiet"]) == 2
    err = _errors(_err_lines(capsys))
    assert len(err) == 1 and "differs in: seed" in err[0]


#: the options that change a result bit, one change each (a manifest that drops one of its
#: fields lets that change through: this catches it)
CHANGES = {"n": ["--n", "7"], "seed": ["--seed", "9"], "controller": ["--controller", "smftc-literal"],
           "t_final": ["--t-final", "0.24"], "dt": ["--dt", "2e-3"], "dtype": ["--dtype", "float64"],
           "chunk_size": ["--chunk-size", "3"], "cpu_codegen": ["--fma-free"],
           "gains": ["--gains", "default"], "lam_bounds": ["--lam-bounds", "0.05,2"],
           "distribution": ["--p-ramp", "0.9"]}


@pytest.mark.slow  # ~44 s under load (--durations, shared 2-core VM)
def test_every_manifest_field_is_checked_on_resume(tmp_path, capsys):
    out = tmp_path / "o"
    assert _run(out) == 0
    manifest = json.loads((out / "chunks" / "manifest.json").read_text())
    assert set(manifest) == set(CHANGES) | {"cpu_vectors", "store_format"}
    for field, flags in CHANGES.items():
        capsys.readouterr()
        rc = _run(out, "--resume", *flags)
        err = _errors(_err_lines(capsys))
        assert rc == 2 and len(err) == 1 and f"differs in: {field}" in err[0], (field, err)
    # a manifest edited on disk, field by field, is refused by name as well
    for field in manifest:
        edited = dict(manifest, **{field: "edited"})
        (out / "chunks" / "manifest.json").write_text(json.dumps(edited))
        capsys.readouterr()
        assert _run(out, "--resume") == 2
        err = _errors(_err_lines(capsys))
        assert len(err) == 1 and field in err[0], (field, err)


# -- same scenarios whatever the float setting ---------------------------------------------

@pytest.mark.slow  # ~30 s under load (--durations, shared 2-core VM)
def test_the_same_seed_gives_the_same_scenarios_with_and_without_x64(tmp_path):
    code = textwrap.dedent("""
        import sys, jax, numpy as np
        if sys.argv[1] == "x64":
            jax.config.update("jax_enable_x64", True)
        import spacejax as sj
        sc = sj.sample_scenarios(0, 200, sj.ScenarioDistribution(lam_hat0_min=0.5,
                                                                 lam_hat0_max=1.5, v0_max=0.2))
        np.savez(sys.argv[2], *[np.asarray(x) for x in jax.tree_util.tree_leaves(sc)])
    """)
    for mode in ("x32", "x64"):
        subprocess.run([sys.executable, "-c", code, mode, str(tmp_path / f"{mode}.npz")],
                       cwd=ROOT, check=True)
    a, b = np.load(tmp_path / "x32.npz"), np.load(tmp_path / "x64.npz")
    assert len(a.files) == len(b.files) > 10
    for f in a.files:
        assert a[f].dtype == b[f].dtype
        np.testing.assert_array_equal(a[f], b[f], err_msg=f)
    assert not np.array_equal(a["arr_0"], np.zeros_like(a["arr_0"]))


# -- honest figures and counts ------------------------------------------------------------

@pytest.mark.slow  # ~33 s under load (--durations, shared 2-core VM)
def test_worst_figure_is_drawn_from_every_step_and_diverged_runs_are_counted_as_such(
        tmp_path, capsys, monkeypatch):
    from spacejax import plots

    drawn = []
    real = plots.figure_worst
    monkeypatch.setattr(plots, "figure_worst",
                        lambda tr, *a, **k: (drawn.append(tr), real(tr, *a, **k))[1])
    out = tmp_path / "o"
    args = ["--n", "32", "--t-final", "1", "--dt", "1e-3", "--chunk-size", "16", "--worst", "1",
            "--quiet", "--onset-min", "0.1", "--onset-max", "0.5", "--out", str(out)]
    assert sweep_cli.main(args) == 0
    printed = capsys.readouterr().out
    import csv

    rows = list(csv.DictReader((out / "scenarios.csv").open()))
    worst = json.loads((out / "summary.json").read_text())["worst"]["cases"][0]
    row = rows[worst["position"]]
    assert len(drawn) == 1 and drawn[0].t.shape == (1000,)  # every step, not every 10th
    for j in (1, 2):
        assert float(np.max(np.abs(drawn[0].tau[:, j - 1]))) == float(row[f"max_tau_{j}"])
    s = json.loads((out / "summary.json").read_text())["summary"]
    for k in sw.SUMMARY_KEYS:
        assert s[k]["n_diverged"] == s["n_diverged"]
        assert s[k]["n"] + s[k]["n_diverged"] + s[k]["n_nonfinite"] == s["n"]
    assert "non-finite excluded" not in printed


@pytest.mark.slow  # ~23 s under load (--durations, shared 2-core VM)
def test_lam_settling_time_tells_healthy_never_settled_and_never_started_apart():
    fault = sj.FaultScenario(t_fault=np.array([0.05, 5.0]), lam=np.array([0.3, 0.5]),
                             ramp=np.zeros(2))
    m = sj.simulate(sj.paper_robot(), sj.smftc(), fault, t_final=0.2, dt=1e-3,
                    metrics_only=True)
    settle = np.asarray(m.lam_settling_time)
    assert settle[1] == -np.inf  # the onset at 5 s is past the 0.2 s run: it never acted
    assert settle[0] == np.inf   # lam_hat starts at 1.5, cannot settle to 0.3 in 0.15 s
    healthy = sj.simulate(sj.paper_robot(), sj.smftc(), sj.no_fault(), t_final=0.2, dt=1e-3,
                          metrics_only=True)
    assert np.isnan(np.asarray(healthy.lam_settling_time)).all()


@pytest.mark.slow  # ~17 s under load (--durations, shared 2-core VM)
def test_short_horizon_says_the_last_window_is_the_whole_run(tmp_path, capsys):
    assert _run(tmp_path / "o") == 0
    err = capsys.readouterr().err
    assert "not longer than the 5 s window" in err


@pytest.mark.slow  # ~37 s under load (--durations, shared 2-core VM)
def test_summary_records_which_gains_file_ran(tmp_path, capsys):
    out = tmp_path / "o"
    assert _run(out, "--gains", "default") == 0
    g = json.loads((out / "summary.json").read_text())["config"]["gains_file"]
    from spacejax.io import resolve_gains, sha256_file

    assert g["given"] == "default" and g["sha256"] == sha256_file(resolve_gains("default"))


# -- permissions ----------------------------------------------------------------------------

@pytest.mark.slow  # ~14 s under load (--durations, shared 2-core VM)
def test_outputs_follow_the_users_umask(tmp_path):
    old = os.umask(0o022)
    try:
        out = tmp_path / "o"
        assert _run(out) == 0
    finally:
        os.umask(old)
    for f in ("scenarios.csv", "scenarios.npz", "summary.json", "chunks/manifest.json",
              "chunks/chunk_000000.npz"):
        assert stat.S_IMODE((out / f).stat().st_mode) == 0o644, f


# -- sizes, disk, --out ---------------------------------------------------------------------

@pytest.mark.parametrize("flags, what", [
    (["--n", "1000000000"], "of memory"),
    (["--t-final", "1e9"], "at most"),
    (["--t-final", "1e6", "--worst", "5"], "of memory"),
])
def test_sizes_nothing_can_hold_are_refused_before_any_work(tmp_path, capsys, flags, what):
    out = tmp_path / "o"
    rc = sweep_cli.main(["--out", str(out), "--quiet", *flags])
    err = _err_lines(capsys)
    assert rc == 2 and len(err) == 1 and what in err[0], err
    assert not out.exists()


def test_paper_refuses_empty_out_unwritable_out_and_huge_horizons(tmp_path, capsys):
    from spacejax.cli import paper

    for args in (["--out", ""], ["--out", "/proc/x"], ["--out", str(tmp_path / "p"),
                                                        "--t-final", "1e9"]):
        rc = paper.main(args)
        err = _err_lines(capsys)
        assert rc == 2 and len(err) == 1, (args, err)
    assert not (tmp_path / "p").exists()


@pytest.mark.slow  # ~15 s on 2 quiet cores, 16.5 s under load, with the `whole` sweep it alone
# needs in the fast subset (10.5 s setup + 4.1 s call, --durations, shared 2-core VM)
def test_a_full_disk_is_one_line_and_resume_completes(tmp_path, capsys, monkeypatch, whole):
    import spacejax.store as store

    calls = {"n": 0}
    real = store.np.savez

    def savez(path, **arrays):
        calls["n"] += 1
        if calls["n"] == 2:
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return real(path, **arrays)

    monkeypatch.setattr(store.np, "savez", savez)
    out = tmp_path / "o"
    rc = _run(out)
    err = _errors(_err_lines(capsys))
    assert rc == 1 and len(err) == 1, err
    assert "disk full" in err[0] and "1 finished chunk(s) are kept" in err[0]
    assert f"--out {out} --resume" in err[0]
    monkeypatch.setattr(store.np, "savez", real)
    assert sweep_cli.main(["--out", str(out), "--resume", "--quiet"]) == 0
    assert (out / "scenarios.csv").read_bytes() == (whole / "scenarios.csv").read_bytes()


# -- a clean stop at every phase --------------------------------------------------------------

def _interrupt_at(cmd, delay, cwd):
    # without the session's compilation cache (tests/conftest.py): the delays are meant to
    # land in start-up, sampling, compilation and the run of a cold process
    env = {k: v for k, v in os.environ.items()
           if k not in ("JAX_COMPILATION_CACHE_DIR", "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS")}
    p = subprocess.Popen(cmd, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env=env)
    time.sleep(delay)
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=300)
    return p.returncode, err


@pytest.mark.slow
@pytest.mark.parametrize("tool", ["sweep", "tuner"])
def test_ctrl_c_at_any_phase_exits_130_in_one_line(tmp_path, tool):
    """SIGINT at 1, 3 and 6 s: start-up (imports), sampling and compilation. Before the fix:
    a 55-line KeyboardInterrupt traceback, then a segfault (139). A SIGINT during the run
    itself (exit 130, one line) is sent, and resumed from, by the streamed-resume test of
    test_sweep.py and the command-line resume test of test_tuner.py."""
    for delay in (1, 3, 6):
        out = tmp_path / f"{tool}{delay}"
        cmd = ([sys.executable, "-m", "spacejax.sweep", "--n", "4000", "--quiet", "--worst", "0",
                "--out", str(out)] if tool == "sweep" else
               [sys.executable, "-m", "tuning.optimize", "--quiet", "--out", str(out)])
        rc, err = _interrupt_at(cmd, delay, ROOT)
        lines = [ln for ln in err.strip().splitlines() if ": note:" not in ln]
        assert rc == 130, (delay, rc, err[-3000:])
        assert len(lines) == 1 and "interrupted" in lines[0], (delay, err[-3000:])
        assert "Traceback" not in err


# -- the library's checks -----------------------------------------------------------------------

@pytest.mark.slow  # ~13 s under load (--durations, shared 2-core VM)
def test_library_refuses_what_it_used_to_accept(tmp_path):
    with pytest.raises(ValueError, match="lam_hat0"):
        sj.smftc(lam_hat0=(-1.0, 1.0))
    with pytest.raises(ValueError, match="lam_hat0"):
        sj.smftc(lam_hat0=(5.0, 5.0))
    sj.smftc(lam_hat0=(5.0, 5.0), lam_bounds=None)  # the literal law has no projection
    for b in ((-1.0, 100.0, 1e6), (float("nan"), 100.0, 1e6)):
        with pytest.raises(ValueError, match="bounds"):
            sj.simulate(sj.paper_robot(), sj.ctc(), t_final=0.01, bounds=b)
    with pytest.raises(ValueError, match="lam_band"):
        sj.simulate(sj.paper_robot(), sj.ctc(), t_final=0.01, lam_band=-0.1)
    sc = sj.sample_scenarios(0, 4)
    with pytest.raises(ValueError, match=r"\[0, 4\)"):
        sw.resimulate(sc, [-1], "ctc", t_final=0.01)
    res = sw.run_sweep(sc, "ctc", t_final=0.02, dt=1e-3)
    with pytest.raises(ValueError, match="k = -1"):
        res.worst(-1)
    with pytest.raises(ValueError, match="empty"):
        sw.run_sweep(sc.take(np.arange(0)), "ctc", t_final=0.02, dt=1e-3)
    with pytest.raises(ValueError, match="devices"):
        sw.run_sweep(sc, "ctc", t_final=0.02, dt=1e-3, devices=[])
    for key in ("abc", 2 ** 70, 1.5, -1, True):
        with pytest.raises(ValueError, match="key"):
            sj.sample_scenarios(key, 4)
    with pytest.raises(ValueError, match="gains"):
        sj.load_gains(None)
    bad = tmp_path / "g.json"
    bad.write_text(json.dumps({"gains": {**sj.io.gains_dict(sj.paper_gains()), "k11": -1.0}}))
    with pytest.raises(ValueError, match=f"gains file {bad}.*k11"):
        sj.load_gains(str(bad))


def test_benchmarks_refuse_more_devices_than_cores():
    r = subprocess.run([sys.executable, "-m", "benchmarks.run", "--devices", "99", "--out",
                        "unused"], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "--devices 99" in r.stderr


# -- the sampler: every field against its distribution, and independent ----------------------

@pytest.mark.slow  # ~16 s under load (--durations, shared 2-core VM)
def test_every_sampled_field_has_its_distribution_and_the_fields_are_independent():
    """Two fields drawn from one random key (the same uniforms) would be perfectly rank
    correlated; a field drawn on the wrong range fails its Kolmogorov-Smirnov test."""
    from scipy import stats

    d = sj.ScenarioDistribution(p_fail=(0.0, 0.0, 1.0), p_ramp=0.5, dq0_max=0.1, dqd0_max=0.05,
                                m_rel=(0.1, 0.2, 0.3), J_rel=(0.15, 0.25, 0.35),
                                lam_hat0_min=0.5, lam_hat0_max=1.5, v0_max=0.2)
    n = 3000
    sc = sj.sample_scenarios(11, n, d).numpy()
    nom = sj.paper_robot()
    f = sc.fault
    ramp = np.asarray(f.ramp)
    amp = np.asarray(sc.reference.amplitude)
    q0 = np.asarray(sc.x0.q)
    unit = {}  # each field mapped to what should be U[0, 1]
    for j in range(2):
        unit[f"lam_{j}"] = (f.lam[:, j] - d.lam_min) / (d.lam_max - d.lam_min)
        unit[f"onset_{j}"] = (f.t_fault[:, j] - d.onset_min) / (d.onset_max - d.onset_min)
        unit[f"amp_{j}"] = (amp[:, j] - d.amp_min) / (d.amp_max - d.amp_min)
        unit[f"omega_{j}"] = ((sc.reference.omega[:, j] - d.omega_min)
                              / (d.omega_max - d.omega_min))
        q_d0 = amp[:, j] * np.sin([0.0, 0.5 * np.pi][j])
        unit[f"dq0_{j}"] = (q0[:, j + 1] - q_d0 + d.dq0_max) / (2 * d.dq0_max)
        unit[f"dqd0_{j}"] = (sc.x0.qd[:, j + 1] + d.dqd0_max) / (2 * d.dqd0_max)
        unit[f"lam_hat0_{j}"] = (sc.lam_hat0[:, j] - 0.5) / 1.0
        unit[f"v0_{j}"] = (sc.v0[:, j] + 0.2) / 0.4
    for i, (m, J) in enumerate(zip(("m0", "m1", "m2"), ("J0", "J1", "J2"))):
        unit[m] = ((getattr(sc.robot, m) / getattr(nom, m) - 1) + d.m_rel[i]) / (2 * d.m_rel[i])
        unit[J] = ((getattr(sc.robot, J) / getattr(nom, J) - 1) + d.J_rel[i]) / (2 * d.J_rel[i])
    for name, u in unit.items():
        assert stats.kstest(np.asarray(u, float), "uniform").pvalue > 1e-3, name
    # the ramps: a Bernoulli(p_ramp) and, where on, U[ramp_min, ramp_max]
    for j in range(2):
        on = ramp[:, j] > 0
        assert stats.binomtest(int(on.sum()), n, d.p_ramp).pvalue > 1e-3
        r = (ramp[on, j] - d.ramp_min) / (d.ramp_max - d.ramp_min)
        assert stats.kstest(r, "uniform").pvalue > 1e-3
        unit[f"ramp_on_{j}"] = on.astype(float)
    names = list(unit)
    rho = stats.spearmanr(np.column_stack([np.asarray(unit[k], float) for k in names])).statistic
    off = np.abs(rho - np.eye(len(names)))
    worst = np.unravel_index(np.argmax(off), off.shape)
    assert off.max() < 0.1, (names[worst[0]], names[worst[1]], off.max())

    # how many joints fail, and which one fails alone: the categorical draws
    dd = sj.ScenarioDistribution(p_fail=(0.2, 0.3, 0.5), p_joint1=0.7)
    s2 = sj.sample_scenarios(12, n, dd).numpy()
    failing = np.asarray(s2.fault.lam) < 1
    counts = np.bincount(failing.sum(axis=1), minlength=3)
    assert stats.chisquare(counts, np.array(dd.p_fail) * n).pvalue > 1e-3
    one = failing.sum(axis=1) == 1
    assert stats.binomtest(int(failing[one, 0].sum()), int(one.sum()), 0.7).pvalue > 1e-3


@pytest.mark.slow
def test_a_full_disk_in_the_tuner_is_one_line(tmp_path, capsys, monkeypatch):
    import tuning.tuner as tuner_mod
    from tuning import cli as tuner_cli

    def full(path, write, **kw):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(tuner_mod, "atomic_write", full)
    out = tmp_path / "t"
    rc = tuner_cli.main(["--quick", "--quiet", "--out", str(out)])
    err = [ln for ln in capsys.readouterr().err.strip().splitlines() if ln.strip()]
    assert rc == 1 and len(err) == 1, err
    assert "disk full" in err[0] and "--resume" in err[0]
