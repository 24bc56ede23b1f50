"""The sweep's sign-off outputs (issue 24): --require / --confidence, summary.json, report.md,
the printed summary, scenarios.parquet, failures.csv, the drivers, and the plan and rerun
subcommands. Short sweeps (6 s, chunks of 16: one compilation for the whole module)."""

import json
import math
import shutil

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
import scipy.stats as st

from spacejax.cli import sweep as sw
from spacejax.drivers import failure_drivers, rankdata, spearman
from spacejax.requirements import evaluate, parse_requirements

BASE = ["--n", "64", "--t-final", "6", "--chunk-size", "16", "--worst", "0", "--quiet",
        "--onset-min", "1", "--onset-max", "3", "--no-figures"]  # drivers.png: its own test
REQS = ["max_tau<=60", "rms_post<=0.05"]


def _one_line_exit_2(rc, capsys, what=""):
    cap = capsys.readouterr()
    lines = cap.err.strip().splitlines()
    assert rc == 2, cap.err
    assert len(lines) == 1 and "error" in lines[0] and "Traceback" not in cap.err, cap.err
    if what:
        assert what in lines[0], lines[0]
    return lines[0]


@pytest.fixture(scope="module")
def swept(tmp_path_factory):
    out = tmp_path_factory.mktemp("signoff") / "out"
    argv = BASE + ["--out", str(out), "--confidence", "0.9"]
    for r in REQS:
        argv += ["--require", r]
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = sw.main(argv)
    assert rc == 0
    return out, buf.getvalue()


def test_requirements_counts_and_bounds_agree_with_the_csv_and_scipy(swept):
    out, printed = swept
    csv = pd.read_csv(out / "scenarios.csv")
    s = json.loads((out / "summary.json").read_text())["signoff"]
    assert s["confidence"] == 0.9
    tau = np.fmax(csv["max_tau_1"], csv["max_tau_2"]) <= 60
    rms = np.fmax(csv["rms_error_post_1"], csv["rms_error_post_2"]) <= 0.05
    for r, ok in zip(s["requirements"], (tau, rms)):
        k = int(ok.sum())
        assert (r["n_pass"], r["n_fail"], r["n"]) == (k, 64 - k, 64)
        ref = st.binomtest(k, 64, alternative="greater").proportion_ci(0.9).low if k else 0.0
        assert r["lower_bound"] == pytest.approx(ref, rel=1e-9)
        assert f"{r['requirement']}: {k}/64 pass" in printed
    both = int((tau & rms).sum())
    assert 0 < both < 64  # the test needs passes and failures
    assert s["all"]["n_pass"] == both
    assert f"{' and '.join(REQS)}: {both}/64 pass" in printed
    report = (out / "report.md").read_text()
    for r in s["requirements"]:
        assert f"| `{r['requirement']}` | {r['unit']} | {r['n_pass']} | {r['n_fail']} |" in report
    assert f"| **all together** | | {both} | {64 - both} |" in report


def test_percentile_bounds_are_order_statistics_of_the_worse_joint(swept):
    out, printed = swept
    csv = pd.read_csv(out / "scenarios.csv")
    p = json.loads((out / "summary.json").read_text())["signoff"]["percentiles"]["max_tau"]
    v = np.sort(np.where(csv["status"] == 0, np.fmax(csv["max_tau_1"], csv["max_tau_2"]), np.inf))
    b = p["p90"]
    assert b["estimate"] == v[math.ceil(0.9 * 64) - 1]
    assert b["upper"] == v[b["upper_rank"] - 1] and b["lower"] == v[b["lower_rank"] - 1]
    r = b["upper_rank"]
    assert st.binom.cdf(r - 1, 64, 0.9) >= 0.9 > st.binom.cdf(r - 2, 64, 0.9)
    assert p["p99"]["upper"] is None and p["p99"]["n_min_upper"] == 230  # 64 runs too few
    assert "max_tau [N m]: p50" in printed


def test_parquet_has_the_csv_columns_units_and_settings(swept):
    out, _ = swept
    csv = pd.read_csv(out / "scenarios.csv")
    df = pd.read_parquet(out / "scenarios.parquet")
    assert list(df.columns) == list(csv.columns) and len(df) == 64
    for c in csv.columns:
        if df[c].dtype.kind in "fi":
            np.testing.assert_array_equal(df[c].to_numpy(float), csv[c].to_numpy(float), err_msg=c)
        else:
            assert df[c].astype(str).tolist() == csv[c].astype(str).tolist(), c
    assert df["max_tau_1"].dtype == np.float32 and df["lam_1"].dtype == np.float64
    schema = pq.read_schema(out / "scenarios.parquet")
    assert schema.field("max_tau_1").metadata[b"unit"] == b"N m"
    assert schema.field("rms_error_post_2").metadata[b"unit"] == b"rad"
    assert schema.field("t_fault_1").metadata[b"unit"] == b"s"
    meta = json.loads(schema.metadata[b"spacejax"])
    summary = json.loads((out / "summary.json").read_text())
    assert meta["sweep"]["n"] == 64 and meta["sweep"]["t_final"] == 6.0
    assert meta["sweep"]["distribution"] == summary["config"]["distribution"]
    assert meta["sweep"]["gains"] == summary["config"]["gains"]
    assert meta["units"]["omega_1"] == "rad/s" and meta["shard"] is None
    pl = pytest.importorskip("polars")  # the other reader the issue names (not a dependency)
    d = pl.read_parquet(out / "scenarios.parquet")
    assert d.columns == list(csv.columns) and d["max_tau_1"].dtype == pl.Float32


def test_failures_csv_lists_each_failing_scenario_and_its_requirements(swept):
    out, _ = swept
    csv = pd.read_csv(out / "scenarios.csv")
    f = pd.read_csv(out / "failures.csv")
    reqs = parse_requirements(REQS)
    failed = {r.text: ~evaluate(r, {k: csv[k].to_numpy() for k in csv.columns})[0] for r in reqs}
    any_fail = failed[REQS[0]] | failed[REQS[1]]
    assert f["index"].tolist() == csv["index"][any_fail].tolist()
    for _, row in f.iterrows():
        want = [r for r in REQS if failed[r][int(row["index"])]]
        assert row["failed"].split(";") == want
    assert {"lam_1", "t_fault_2", "m2", "omega_1"} <= set(f.columns)


@pytest.mark.slow  # ~19 s under load (--durations, shared 2-core VM)
def test_default_requirements_are_the_success_rule(tmp_path, capsys):
    out = tmp_path / "o"
    assert sw.main(BASE + ["--out", str(out)]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert [r["requirement"] for r in s["signoff"]["requirements"]] == ["status==ok",
                                                                        "rms_last<0.01"]
    assert s["signoff"]["all"]["n_pass"] == s["summary"]["n_success"]


@pytest.mark.parametrize("argv, what", [
    (["--require", "max_torque<=300"], "max_torque"),
    (["--require", "max_tau=300"], "'='"),
    (["--require", "max_tau<=nan"], "nan"),
    (["--require", "status<ok"], "status"),
    (["--confidence", "0"], "--confidence"),
    (["--confidence", "1"], "--confidence"),
    (["--confidence", "1.5"], "--confidence"),
    (["--confidence", "nan"], "--confidence"),
    (["--shard", "3/2"], "--shard"),
    (["--shard", "0/0"], "--shard"),
    (["--shard", "a/b"], "--shard"),
    (["--shard", "1/2/3"], "--shard"),
])
def test_bad_signoff_options_one_line_exit_2_nothing_written(argv, what, tmp_path, capsys):
    out = tmp_path / "o"
    rc = sw.main(BASE + argv + ["--out", str(out)])
    _one_line_exit_2(rc, capsys, what)
    assert not out.exists()


def _smallest_n_by_scipy(p, c, k):
    ok = lambda n: st.binomtest(n - k, n, alternative="greater").proportion_ci(c).low >= p
    lo, hi = k + 1, k + 1
    while not ok(hi):
        lo, hi = hi, 2 * hi
    while lo < hi:
        mid = (lo + hi) // 2
        lo, hi = (lo, mid) if ok(mid) else (mid + 1, hi)
    return lo


@pytest.mark.parametrize("rel, conf, k", [("0.999", "0.95", 0), ("0.9973", "0.95", 0),
                                          ("0.999", "0.95", 2)])
def test_plan(rel, conf, k, capsys):
    argv = ["plan", "--reliability", rel, "--confidence", conf] + (["--failures", str(k)] if k else [])
    assert sw.main(argv) == 0
    n = int(capsys.readouterr().out.strip().splitlines()[-1])
    assert n == _smallest_n_by_scipy(float(rel), float(conf), k)
    assert n == {("0.999", 0): 2995, ("0.9973", 0): 1109}.get((rel, k), n)


@pytest.mark.parametrize("argv", [["plan", "--reliability", "1"], ["plan", "--reliability", "x"],
                                  ["plan", "--reliability", "0.9", "--confidence", "0"],
                                  ["plan", "--reliability", "0.9", "--failures", "-1"], ["plan"]])
def test_plan_bad_input(argv, capsys):
    _one_line_exit_2(sw.main(argv), capsys)


@pytest.mark.slow  # ~18 s under load (--durations, shared 2-core VM)
def test_rerun_from_the_parquet_alone_reproduces_the_sweep_bit_for_bit(swept, tmp_path, capsys):
    out, _ = swept
    alone = tmp_path / "alone"
    alone.mkdir()
    shutil.copy(out / "scenarios.parquet", alone / "scenarios.parquet")  # nothing else
    f = pd.read_csv(out / "failures.csv")
    idx = [int(f["index"].iloc[0]), 0, 63]
    rc = sw.main(["rerun", str(alone), "--idx", ",".join(map(str, idx)), "--trajectory"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    assert cap.out.count("bit for bit: yes") == 3
    doc = json.loads((alone / "rerun" / "rerun.json").read_text())
    assert doc["all_equal"] and [c["index"] for c in doc["cases"]] == idx
    csv = pd.read_csv(out / "scenarios.csv")
    for c in doc["cases"]:  # the stored metrics, independently of the comparison in rerun
        assert float(np.float32(c["metrics"]["max_tau"][1])) == csv["max_tau_2"][c["index"]]
    z = np.load(alone / "rerun" / "trajectories.npz")
    assert z[f"{idx[0]}_q"].shape[1] == 3 and (alone / "rerun" / f"scenario_{idx[0]}.png").exists()


def test_rerun_refuses_an_index_beyond_n(swept, tmp_path, capsys):
    out, _ = swept
    dest = tmp_path / "r"
    line = _one_line_exit_2(sw.main(["rerun", str(out), "--idx", "3,64", "--to", str(dest)]),
                            capsys, "64")
    assert "64 scenarios" in line and not dest.exists()
    _one_line_exit_2(sw.main(["rerun", str(out), "--idx", "x", "--to", str(dest)]), capsys, "--idx")
    _one_line_exit_2(sw.main(["rerun", str(tmp_path), "--idx", "1"]), capsys, "missing")
    assert not dest.exists()


# ------------------------------------------------------------------------- drivers


def test_rank_helpers_are_scipys():
    rng = np.random.default_rng(3)
    x = np.round(rng.normal(size=300), 1)  # ties
    y = x ** 2 + rng.normal(size=300)
    np.testing.assert_array_equal(rankdata(x), st.rankdata(x))
    assert spearman(x, y) == pytest.approx(st.spearmanr(x, y).statistic, rel=1e-12)
    y[::7] = np.nan  # NaN pairs are dropped
    keep = ~np.isnan(y)
    assert spearman(x, y) == pytest.approx(st.spearmanr(x[keep], y[keep]).statistic, rel=1e-12)


def test_planted_driver_is_ranked_first_synthetic():
    rng = np.random.default_rng(5)
    n = 2000
    cols = {"index": np.arange(n), "status": np.zeros(n, np.int32),
            **{k: rng.uniform(size=n) for k in ("lam_1", "lam_2", "t_fault_1", "omega_1",
                                                "omega_2", "m2", "dq0_1")},
            "J2": np.full(n, 1.0)}  # not dispersed: not ranked
    cols["max_tau_1"] = 50 + 10 * rng.uniform(size=n) + 100 * (cols["omega_2"] > 0.85)
    cols["max_tau_2"] = 40 + 10 * rng.uniform(size=n)
    (r,) = parse_requirements(["max_tau<=100"])
    p, m = evaluate(r, cols)
    d = failure_drivers(cols, [r], {"all": p, r.text: p}, {r.text: m}, metrics=("max_tau",))
    assert d["ranking"][0] == "omega_2" and "J2" not in d["ranking"]
    for k in d["ranking"]:  # each array ranked once inside: the same numbers as scipy
        assert d["inputs"][k]["rho_failed"] == pytest.approx(
            st.spearmanr(cols[k], ~p).statistic, rel=1e-12)
        assert d["inputs"][k]["rho_margin"][r.text] == pytest.approx(
            st.spearmanr(cols[k], m).statistic, rel=1e-12)
    assert d["sentence"].startswith(f"The strongest driver of the {int((~p).sum())} failures "
                                    f"in {n} scenarios is omega_2")
    dec = d["inputs"]["omega_2"]["deciles"]
    assert dec["rate"][:8] == [0.0] * 8 and dec["rate"][-1] == 1.0
    rho = {k: d["inputs"][k]["rho_margin"][r.text] for k in d["ranking"]}
    assert rho["omega_2"] < 0 and max(rho, key=lambda k: abs(rho[k])) == "omega_2"


def test_planted_low_lam_on_joint_2_is_named_first(tmp_path, capsys):
    """Only joint 2 fails, with residual gains down to 0.01: chattering above 30 N m/s comes
    from very low lam_2 (joint 1 stays below 25 in these runs); the drivers must say so."""
    out = tmp_path / "o"
    argv = ["--n", "128", "--t-final", "6", "--chunk-size", "16", "--worst", "0", "--quiet",
            "--onset-min", "1", "--onset-max", "3", "--p-fail", "0,1,0", "--p-joint1", "0",
            "--lam-min", "0.01", "--lam-max", "1", "--require", "chattering<=30",
            "--out", str(out)]
    assert sw.main(argv) == 0
    cap = capsys.readouterr()
    s = json.loads((out / "summary.json").read_text())["signoff"]
    d = s["drivers"]
    assert 0 < d["n_fail"] < 128
    assert "lam_1" not in d["ranking"]  # joint 1 never fails: its lam is constant
    assert d["ranking"][0] == "lam_2", d["ranking"][:3]
    assert d["inputs"]["lam_2"]["rho_failed"] < 0  # lower lam, more failures
    assert "strongest driver" in cap.out and "is lam_2" in cap.out
    assert (out / "drivers.png").stat().st_size > 0


@pytest.mark.slow  # ~14 s under load (--durations, shared 2-core VM)
def test_every_recorded_dispersion_reaches_the_simulation(swept):
    """Basilisk's issue 1164 (dispersions generated but never applied): rebuilt from the
    table, changing any dispersed input column of one scenario changes its metrics."""
    from spacejax import sweep as lib
    from spacejax.table import read_table, scenarios_from_columns

    out, _ = swept
    cols, meta = read_table(out / "scenarios.parquet")
    applied = [k for k in ("lam_1", "lam_2", "t_fault_1", "t_fault_2", "ramp_1", "ramp_2",
                           "amplitude_1", "amplitude_2", "omega_1", "omega_2", "q0_1", "q0_2",
                           "qd0_1", "qd0_2", "m0", "m1", "m2", "J0", "J1", "J2")
               if np.ptp(cols[k]) > 0]
    assert {"lam_2", "t_fault_1", "ramp_2", "omega_1", "q0_2", "m2", "J2"} <= set(applied)
    row = int(np.flatnonzero(cols["n_fail"] == 2)[0])  # both joints faulty: onsets matter
    change = {"lam": lambda v: 0.5 * v, "t_fault": lambda v: v + 0.5, "ramp": lambda v: v + 1.0,
              "amplitude": lambda v: 1.2 * v, "omega": lambda v: 1.2 * v, "q0": lambda v: v + 0.02}
    batch = {k: np.repeat(np.asarray(v)[[row]], len(applied) + 1) for k, v in cols.items()}
    for lane, k in enumerate(applied, 1):
        f = change.get(k.rsplit("_", 1)[0], lambda v: 1.1 * v)
        batch[k][lane] = f(batch[k][lane])
    s = meta["sweep"]
    ctrl = lib.make_controller(s["controller"], None, lam_bounds=tuple(s["lam_bounds"]))
    trajs = lib.resimulate(scenarios_from_columns(batch), np.arange(len(applied) + 1), ctrl,
                           t_final=s["t_final"], dt=s["dt"], dtype=s["dtype"], decimate=100)
    base = trajs[0].metrics
    assert np.array_equal(np.asarray(base.max_tau), [cols["max_tau_1"][row], cols["max_tau_2"][row]])
    same = [k for k, tr in zip(applied, trajs[1:])
            if all(np.array_equal(np.asarray(a), np.asarray(b), equal_nan=True)
                   for a, b in zip(tr.metrics, base))]
    assert not same, f"changing {same} changed nothing"


def test_drivers_without_failures_rank_by_the_tightest_margin():
    rng = np.random.default_rng(2)
    n = 500
    cols = {"index": np.arange(n), "status": np.zeros(n, np.int32),
            **{k: rng.uniform(size=n) for k in ("lam_1", "m2", "omega_1")}}
    cols["max_tau_1"] = 10 + 50 * cols["m2"] + rng.uniform(size=n)
    cols["max_tau_2"] = np.zeros(n)
    reqs = parse_requirements(["max_tau<=100", "status==ok"])
    ev = {r.text: evaluate(r, cols) for r in reqs}
    passed = {"all": ev[reqs[0].text][0] & ev[reqs[1].text][0],
              **{k: v[0] for k, v in ev.items()}}
    d = failure_drivers(cols, reqs, passed, {k: v[1] for k, v in ev.items()},
                        metrics=("max_tau",))
    assert d["n_fail"] == 0 and d["basis"] == "margin of max_tau<=100"
    assert d["ranking"][0] == "m2"
    assert d["sentence"].startswith("No scenario failed (500 scenarios); the input most "
                                    "correlated with the margin of max_tau<=100 is m2")
    (st_only,) = parse_requirements(["status==ok"])  # a constant margin: nothing correlates
    p, m = evaluate(st_only, cols)
    d = failure_drivers(cols, [st_only], {"all": p, st_only.text: p}, {st_only.text: m},
                        metrics=())
    assert d["sentence"] == "No scenario failed (500 scenarios); no input correlates with " \
                            "the margin of status==ok."
