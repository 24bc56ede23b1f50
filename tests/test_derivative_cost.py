"""benchmarks.derivative_cost (issue 27 part 4): a tiny run has every estimator with
positive finite figures (no timing is asserted), and bad input gets one line and exit 2."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from benchmarks import derivative_cost as DC

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PROG = "python -m benchmarks.derivative_cost"


def _run(*args, timeout=1800, env=None):
    return subprocess.run([sys.executable, "-m", "benchmarks.derivative_cost", *args],
                          capture_output=True, text=True, cwd=ROOT, timeout=timeout, env=env)


def _positive(x):
    return isinstance(x, (int, float)) and math.isfinite(x) and x > 0


#: the estimators of the tiny run: each worker branch once. Left out: plain "reverse", the
#: "reverse-checkpoint" worker with checkpoint=None (the reverse-mode gradient without
#: checkpointing is tested against central differences in tests/test_tuning.py), whose cold
#: compile alone took 90 of the test's 307 s on the 2-core VM; and "smooth" and "fd", the
#: same branch as "mixed" (all call tuning.gradcheck._estimate, tested in
#: tests/test_gradcheck.py)
TINY = [e for e in DC.ESTIMATORS if e not in ("reverse", "smooth", "fd")]
#: the tiny run's workers compile with XLA's default setting: reverse mode compiled ~3x
#: faster so (benchmarks/results/derivative_cost_reverse_*.json); the figures are not checked
TINY_ENV = {**os.environ, "SPACEJAX_XLA_DEFAULTS": "1"}
#: measured again with the filled cache (--warm): one of the four (the cache hit is what is checked)
WARM = ("value",)


@pytest.mark.slow  # 6 fresh processes, each compiling
def test_tiny_run_has_every_estimator(tmp_path):
    out = tmp_path / "cost.json"
    r = _run("--out", str(out), "--n", "2", "--t-final", "0.1", "--checkpoint", "10",
             "--repeats", "1", "--compile-cache", str(tmp_path / "cache"),
             "--estimators", ",".join(TINY), "--warm", ",".join(WARM), env=TINY_ENV)
    assert r.returncode == 0, r.stderr[-3000:]
    doc = json.loads(out.read_text())
    assert doc["settings"]["n"] == 2 and doc["environment"]["cpu_count"] >= 1
    summary = {s["estimator"]: s for s in doc["summary"]}
    assert sorted(summary) == sorted(TINY)
    for name, s in summary.items():
        assert "error" not in s, s
        for k in ("steady_s", "compile_s_cold", "first_call_s_cold",
                  "rollouts_per_scenario_measured", "peak_rss_mb"):
            assert _positive(s[k]), (name, k, s[k])
        for k in ("compile_s_warm", "first_call_s_warm"):  # --warm: one of the four
            assert _positive(s[k]) if name in WARM else s[k] is None, (name, k, s[k])
    assert summary["value"]["rollouts_per_scenario_measured"] == 1.0
    assert summary["mixed"]["rollouts_per_scenario_nominal"] == \
        summary["tanh"]["rollouts_per_scenario_nominal"] + 2 * 16  # 16 antithetic pairs
    rows = doc["rows"]
    assert [(r["estimator"], r["cache"]) for r in rows] == [
        (e, c) for e in TINY for c in (("cold", "warm") if e in WARM else ("cold",))]
    for row in rows:  # a cold process found an empty cache folder, a warm one its entries
        if row["cache"] == "cold":
            assert row["cache_dir_entries_before"] == 0
            assert row["events_total"]["cache_hits"] == 0
        else:
            assert row["cache_dir_entries_before"] > 0
            assert row["events_total"]["cache_hits"] > 0
    # reverse mode's VJP is the batch-mean ITAE row of the tanh Jacobian (float32)
    tanh = np.array(next(r["itae_gradient"] for r in rows if r["estimator"] == "tanh"))
    g = np.array(next(r["itae_gradient"] for r in rows if r["estimator"] == "reverse-checkpoint"))
    np.testing.assert_allclose(g, tanh, rtol=1e-3, atol=1e-6 * np.abs(tanh).max())


@pytest.mark.parametrize("args, words", [
    (["--n", "0"], "--n 0 is invalid: must be an integer >= 1"),
    (["--estimators", "value,adjoint"], "--estimators 'value,adjoint' is invalid"),
    (["--checkpoint", "7", "--t-final", "0.1"], "--checkpoint 7 is invalid: must divide"),
    (["--estimators", "value", "--warm", "tanh"], "--warm 'tanh' is invalid"),
    ([], "--out FILE.json is required"),
])
def test_bad_input_one_line_exit_2(tmp_path, args, words):
    full = (["--out", str(tmp_path / "x.json")] if args else []) + args
    r = _run(*full, timeout=300)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert lines[0].startswith(f"{PROG}: error:") and words in lines[0], lines[0]
    assert not (tmp_path / "x.json").exists()


def test_non_empty_compile_cache_is_refused(tmp_path):
    (tmp_path / "cache").mkdir()
    (tmp_path / "cache" / "old").write_text("x")
    r = _run("--out", str(tmp_path / "x.json"), "--compile-cache", str(tmp_path / "cache"),
             timeout=300)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and "must be a new or empty folder" in lines[0], \
        r.stderr
