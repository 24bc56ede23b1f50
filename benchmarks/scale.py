"""Scale benchmark of the sweep CLI: wall time, peak RSS and write time at 10^4 .. 10^6
scenarios (a benchmark, not a test).

    python -m benchmarks.scale --out DIR [--n 10000,100000,1000000] [--t-final 2]

Each size runs ``python -m spacejax.sweep --worst 0 --quiet`` in a fresh process (so the
peak RSS, from ``os.wait4``, is that run's alone), writing into ``DIR/n<N>``; the table
(markdown on stdout, JSON in ``DIR/scale.json``) has the sweep's own timing split
(compile, run, CSV + NPZ write) from its summary.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time

from .report import markdown_table


def run_one(n: int, out: str, t_final: float, dtype: str, extra: list) -> dict:
    cmd = [sys.executable, "-m", "spacejax.sweep", "--n", str(n), "--t-final", str(t_final),
           "--dtype", dtype, "--worst", "0", "--quiet", "--force", "--out", out, *extra]
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    _, status, usage = os.wait4(p.pid, 0)
    wall = time.perf_counter() - t0
    err = p.stderr.read()
    if os.waitstatus_to_exitcode(status) != 0:
        raise RuntimeError(f"sweep of {n} failed: {err[-2000:]}")
    s = json.load(open(os.path.join(out, "summary.json")))
    t = s["timing"]
    sizes = {f: os.path.getsize(os.path.join(out, f)) for f in ("scenarios.csv", "scenarios.npz")}
    return {"n": n, "t_final": t_final, "dtype": dtype, "wall_s": wall,
            "peak_rss_mb": usage.ru_maxrss / 1024, "compile_s": t["compile_s"],
            "run_s": t["run_s"], "write_s": t["write_s"],
            "scenario_steps_per_s": t["scenario_steps_per_s"],
            "csv_mb": sizes["scenarios.csv"] / 2**20, "npz_mb": sizes["scenarios.npz"] / 2**20,
            "n_devices": s["config"]["n_devices"], "cpu_codegen": s["config"]["cpu_codegen"]}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.scale", description=__doc__.split("\n")[0])
    p.add_argument("--out", required=True)
    p.add_argument("--n", default="10000,100000,1000000")
    p.add_argument("--t-final", type=float, default=2.0)
    p.add_argument("--dtype", default="float32", choices=("float32", "float64"))
    p.add_argument("--chunk-size", type=int, default=4096)
    a = p.parse_args(argv)
    try:
        sizes = [int(x) for x in a.n.split(",")]
        assert all(x >= 1 for x in sizes)
    except (ValueError, AssertionError):
        print(f"python -m benchmarks.scale: error: --n {a.n!r}: comma-separated integers >= 1",
              file=sys.stderr)
        return 2
    os.makedirs(a.out, exist_ok=True)
    rows = []
    for n in sizes:
        r = run_one(n, os.path.join(a.out, f"n{n}"), a.t_final, a.dtype,
                    ["--chunk-size", str(a.chunk_size)])
        rows.append(r)
        print(f"n {n}: wall {r['wall_s']:.1f} s, peak RSS {r['peak_rss_mb']:.0f} MB, "
              f"write {r['write_s']:.1f} s", file=sys.stderr, flush=True)
    doc = {"machine": f"{platform.machine()}, {os.cpu_count()} cores", "rows": rows}
    with open(os.path.join(a.out, "scale.json"), "w") as fh:
        json.dump(doc, fh, indent=1)
    cols = ("N", "T [s]", "wall [s]", "compile [s]", "run [s]", "write CSV+NPZ [s]",
            "peak RSS [MB]", "scenario-steps/s", "CSV [MB]", "NPZ [MB]")
    print("\n".join(markdown_table(cols, [
        (str(r["n"]), f"{r['t_final']:g}", f"{r['wall_s']:.1f}", f"{r['compile_s']:.1f}",
         f"{r['run_s']:.1f}", f"{r['write_s']:.1f}", f"{r['peak_rss_mb']:.0f}",
         f"{r['scenario_steps_per_s']:.3g}", f"{r['csv_mb']:.0f}", f"{r['npz_mb']:.0f}")
        for r in rows])))
    return 0


if __name__ == "__main__":
    sys.exit(main())
