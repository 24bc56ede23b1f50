"""CSV against Parquet for the sweep's per-scenario table (a benchmark, not a test): file
size, write time, peak memory of the write, and load time with pandas.

    python -m benchmarks.table_formats SWEEP_DIR [--repeat 2]

``SWEEP_DIR`` is a sweep's --out (its scenarios.npz holds the columns; e.g. a 10^6-scenario
``python -m spacejax.sweep --n 1000000 --t-final 0.5 --worst 0 --quiet``). Each measurement
runs in a fresh process, formats alternating: it loads the columns, notes its peak RSS,
writes the table with the sweep's own writer (spacejax.io.write_csv_columns,
spacejax.table.write_table) and notes the peak again; a second fresh process loads the
written file with pandas. Markdown on stdout, JSON in SWEEP_DIR/table_formats.json.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

_CHILD = r"""
import json, os, resource, sys, time
import numpy as np
fmt, src, dst, what = sys.argv[1:5]
rss = lambda: resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
if what == "write":
    with np.load(src) as z:
        cols = {k: z[k] for k in z.files}
    before = rss()
    t0 = time.perf_counter()
    if fmt == "csv":
        from spacejax.io import write_csv_columns
        write_csv_columns(dst, cols)
    else:
        from spacejax.table import write_table
        write_table(dst, cols, {"n": len(cols["index"])})
    dt = time.perf_counter() - t0
    print(json.dumps({"write_s": dt, "rss_before_mb": before, "rss_peak_mb": rss(),
                      "size_mb": os.path.getsize(dst) / 2**20}))
else:
    import pandas as pd
    t0 = time.perf_counter()
    df = pd.read_csv(dst) if fmt == "csv" else pd.read_parquet(dst)
    print(json.dumps({"load_s": time.perf_counter() - t0, "load_rss_peak_mb": rss(),
                      "rows": len(df), "columns": df.shape[1]}))
"""


def measure(fmt: str, src: str, dst: str) -> dict:
    out = {}
    for what in ("write", "load"):
        p = subprocess.run([sys.executable, "-c", _CHILD, fmt, src, dst, what],
                           capture_output=True, text=True, check=True)
        out.update(json.loads(p.stdout.strip().splitlines()[-1]))
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.table_formats")
    p.add_argument("sweep_dir")
    p.add_argument("--repeat", type=int, default=2)
    a = p.parse_args(argv)
    src = os.path.join(a.sweep_dir, "scenarios.npz")
    rows = []
    for r in range(a.repeat):
        for fmt in ("csv", "parquet"):  # alternating
            dst = os.path.join(a.sweep_dir, f"bench_table.{fmt}")
            rows.append({"format": fmt, "repeat": r, **measure(fmt, src, dst)})
            os.remove(dst)
    with open(os.path.join(a.sweep_dir, "table_formats.json"), "w") as fh:
        json.dump(rows, fh, indent=2)
    cols = ("format", "rows", "size [MB]", "write [s]", "peak RSS before / during write [MB]",
            "pandas load [s]", "load peak RSS [MB]")
    print("\n".join(markdown_table(cols, [
        (x["format"], str(x["rows"]), f"{x['size_mb']:.0f}", f"{x['write_s']:.1f}",
         f"{x['rss_before_mb']:.0f} / {x['rss_peak_mb']:.0f}", f"{x['load_s']:.1f}",
         f"{x['load_rss_peak_mb']:.0f}") for x in rows])))
    return 0


if __name__ == "__main__":
    sys.exit(main())
