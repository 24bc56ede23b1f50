"""--shard I/N and merge (issue 24): the shards of a sweep, merged, give the tables (Parquet,
CSV, NPZ bytes) and the summary of one run; merge refuses missing, duplicated, foreign and
corrupt shards in one line."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from spacejax.cli import sweep as sw  # main(argv): the command line

ROOT = Path(__file__).resolve().parents[1]
BASE = ["--n", "64", "--t-final", "6", "--chunk-size", "16", "--worst", "0", "--quiet",
        "--onset-min", "1", "--onset-max", "3", "--require", "max_tau<=60",
        "--require", "rms_post<=0.05", "--no-figures"]  # no claim here is about figures
TABLES = ("scenarios.parquet", "scenarios.csv", "scenarios.npz")


def _one_line(rc, capsys, *words):
    cap = capsys.readouterr()
    lines = cap.err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and "error" in lines[0], cap.err
    for w in words:
        assert w in lines[0], (w, lines[0])
    return lines[0]


def _same_sweep(a: Path, b: Path):
    for f in TABLES:
        assert (a / f).read_bytes() == (b / f).read_bytes(), f
    sa, sb = (json.loads((d / "summary.json").read_text()) for d in (a, b))
    assert sa["summary"] == sb["summary"]
    assert sa["signoff"] == sb["signoff"]
    for f in ("failures.csv", "report.md"):
        assert (a / f).read_bytes() == (b / f).read_bytes(), f


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    root = tmp_path_factory.mktemp("shards")
    whole = [a if a != "0" else "2" for a in BASE]  # --worst 2
    assert sw.main(whole + ["--out", str(root / "whole")]) == 0
    for i in range(3):
        assert sw.main(BASE + ["--out", str(root / f"s{i}"), "--shard", f"{i}/3"]) == 0
    return root


@pytest.mark.slow  # ~71 s under load (--durations, shared 2-core VM)
def test_shards_merged_equal_one_run(shards, capsys):
    capsys.readouterr()
    s1 = json.loads((shards / "s1" / "summary.json").read_text())
    assert s1["shard"] == {"index": 1, "count": 3, "start": 21, "stop": 42}
    assert not (shards / "s1" / "scenarios.csv").exists()  # a shard writes its table only
    out = shards / "merged"
    rc = sw.main(["merge", str(out), "--worst", "2", "--no-figures"]
                 + [str(shards / f"s{i}") for i in (2, 0, 1)])  # any order
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    assert "merged 3 shards: 64 scenarios" in cap.out
    _same_sweep(shards / "whole", out)
    w, m = (json.loads((d / "summary.json").read_text())["worst"] for d in (shards / "whole", out))
    assert w == m and len(m["cases"]) == 2 and all(c["resim_metrics_equal"] for c in m["cases"])
    assert (out / "worst_trajectories.npz").read_bytes() == \
        (shards / "whole" / "worst_trajectories.npz").read_bytes()
    for d in (shards / "whole", out):  # --no-figures: the tables and the report, no PNG
        doc = json.loads((d / "summary.json").read_text())
        assert doc["figures"] == {} and not list(d.glob("*.png")), d
        assert not [f for f in doc["outputs"] if f.endswith(".png")], doc["outputs"]
        assert ".png" not in (d / "report.md").read_text()


@pytest.mark.slow  # ~26 s under load (--durations, shared 2-core VM)
def test_a_shard_smaller_than_the_chunk_size_has_the_whole_runs_rows(shards, tmp_path):
    from spacejax.table import read_table

    out = tmp_path / "big_chunks"
    argv = [a if a != "16" else "256" for a in BASE]  # --chunk-size 256 > the shard's 21 rows
    assert sw.main(argv + ["--out", str(out), "--shard", "1/3"]) == 0
    cols, meta = read_table(out / "scenarios.parquet")
    whole, wmeta = read_table(shards / "whole" / "scenarios.parquet")
    assert meta["sweep"] == wmeta["sweep"] and meta["shard"]["start"] == 21
    for k, v in cols.items():
        assert v.dtype == whole[k].dtype and v.tobytes() == whole[k][21:42].tobytes(), k


@pytest.mark.slow  # ~67 s under load (--durations, shared 2-core VM)
def test_merge_refuses_missing_duplicated_foreign_and_corrupt_shards(shards, tmp_path, capsys):
    s = [str(shards / f"s{i}") for i in range(3)]
    out = tmp_path / "m"
    _one_line(sw.main(["merge", str(out), s[0], s[2]]), capsys, "missing shard(s) 1/3")
    _one_line(sw.main(["merge", str(out), s[0], s[1], s[1], s[2]]), capsys,
              "shard 1/3 is given twice", s[1])
    foreign = tmp_path / "foreign"
    assert sw.main(BASE[:1] + ["64"] + BASE[2:] + ["--seed", "1", "--out", str(foreign),
                                                    "--shard", "1/3"]) == 0
    capsys.readouterr()
    _one_line(sw.main(["merge", str(out), s[0], str(foreign), s[2]]), capsys,
              f"shard {foreign} is from another sweep", "seed")
    bad = tmp_path / "bad"
    shutil.copytree(s[1], bad)
    p = bad / "scenarios.parquet"
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    _one_line(sw.main(["merge", str(out), s[0], str(bad), s[2]]), capsys,
              str(p), "not a readable Parquet file")
    _one_line(sw.main(["merge", str(out), s[0], str(shards / "whole"), s[2]]), capsys,
              "whole sweep, not a shard")
    assert not out.exists()


def _proc(out, *extra, wait=True):
    cmd = [sys.executable, "-m", "spacejax.sweep", "--n", "600", "--t-final", "2", "--dt",
           "4e-3", "--chunk-size", "8", "--worst", "0", "--quiet", "--onset-min", "0.5",
           "--onset-max", "1.5", "--require", "rms_post<=0.05", "--no-figures", "--out", str(out),
           *extra]
    if wait:
        return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=900)
    return subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


@pytest.mark.slow
def test_three_shards_one_interrupted_and_resumed_merge_to_one_run_byte_for_byte(tmp_path):
    whole = _proc(tmp_path / "whole")
    assert whole.returncode == 0, whole.stderr[-2000:]
    for i in (0, 2):
        r = _proc(tmp_path / f"s{i}", "--shard", f"{i}/3")
        assert r.returncode == 0, r.stderr[-2000:]
    cut = tmp_path / "s1"
    p = _proc(cut, "--shard", "1/3", wait=False)
    chunks = cut / "chunks"
    t0 = time.monotonic()
    while time.monotonic() - t0 < 600:
        if chunks.is_dir() and sum(f.startswith("chunk_") for f in os.listdir(chunks)) >= 2:
            break
        time.sleep(0.005)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=600)
    if p.returncode == 0:
        pytest.skip("the shard ended before SIGINT arrived")
    assert p.returncode == 130, err[-2000:]
    assert not (cut / "scenarios.parquet").exists()
    m = subprocess.run([sys.executable, "-m", "spacejax.sweep", "merge", str(tmp_path / "m"),
                        "--no-figures", *(str(tmp_path / f"s{i}") for i in range(3))], cwd=ROOT,
                       capture_output=True, text=True, timeout=600)
    assert m.returncode == 2 and "not finished" in m.stderr and "--resume" in m.stderr, m.stderr
    r = _proc(cut, "--shard", "1/3", "--resume")
    assert r.returncode == 0, r.stderr[-2000:]
    m = subprocess.run([sys.executable, "-m", "spacejax.sweep", "merge", str(tmp_path / "m"),
                        "--no-figures", *(str(tmp_path / f"s{i}") for i in range(3))], cwd=ROOT,
                       capture_output=True, text=True, timeout=600)
    assert m.returncode == 0, m.stderr[-2000:]
    _same_sweep(tmp_path / "whole", tmp_path / "m")
    # a fresh process re-simulates from the merged folder alone, bit for bit
    r = subprocess.run([sys.executable, "-m", "spacejax.sweep", "rerun", str(tmp_path / "m"),
                        "--idx", "0,199,200,599"], cwd=ROOT, capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.count("bit for bit: yes") == 4, r.stdout
