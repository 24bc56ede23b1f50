"""examples/sweep_multihost.py with two jax.distributed processes on localhost: the union
of the per-process CSVs equals a one-process sweep of the same seed, and the metric
gathered with process_allgather is the whole sweep's."""

from __future__ import annotations

import csv
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "examples" / "sweep_multihost.py"
N, T = 6, 0.2


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _env():
    env = dict(os.environ)
    # FMA-free code: bit-for-bit equality between different chunk shapes (docs/sweeps.md)
    env["XLA_FLAGS"] = "--xla_cpu_max_isa=AVX"
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _rows(paths):
    rows = []
    for p in paths:
        with open(p, newline="") as fh:
            rows += list(csv.DictReader(fh))
    return sorted(rows, key=lambda r: int(r["index"]))


@pytest.mark.slow
def test_two_processes_equal_one(tmp_path):
    base = [sys.executable, str(SCRIPT), "--n", str(N), "--t-final", str(T)]
    port = _free_port()
    procs = [subprocess.Popen(base + ["--out", str(tmp_path / "two"), "--coordinator",
                                      f"localhost:{port}", "--num-processes", "2",
                                      "--process-id", str(i)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              env=_env())
             for i in range(2)]
    outs = [p.communicate(timeout=600) for p in procs]
    for p, (_, err) in zip(procs, outs):
        assert p.returncode == 0, err[-2000:]
    one = subprocess.run(base + ["--out", str(tmp_path / "one"), "--num-processes", "1"],
                         capture_output=True, text=True, env=_env(), timeout=600)
    assert one.returncode == 0, one.stderr[-2000:]

    two_csv = sorted((tmp_path / "two").glob("scenarios.*-of-0002.csv"))
    assert len(two_csv) == 2
    two_rows = _rows(two_csv)
    one_rows = _rows([tmp_path / "one" / "scenarios.0000-of-0001.csv"])
    assert [int(r["index"]) for r in two_rows] == list(range(N))
    assert two_rows == one_rows  # every parameter and metric, as written

    g2 = json.loads((tmp_path / "two" / "gathered.json").read_text())
    g1 = json.loads((tmp_path / "one" / "gathered.json").read_text())
    assert g2["processes"] == 2 and g1["processes"] == 1 and g2["n_finite"] == N
    worse = [max(float(r["rms_error_post_1"]), float(r["rms_error_post_2"])) for r in one_rows]
    expect = np.percentile(worse, 99)  # the gathered metric is the worse joint
    assert g2["rms_error_post_p99"] == pytest.approx(expect, rel=1e-12)
    assert g2["rms_error_post_p99"] == g1["rms_error_post_p99"]
