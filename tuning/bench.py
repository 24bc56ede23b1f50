"""Time and peak memory of one loss evaluation: forward only vs forward- and reverse-mode
value-and-grad, each measured in a fresh subprocess.

    python -m tuning.bench [--batch 64] [--t-final 30] [--dt 1e-3] [--modes value,fwd,rev]
                           [--checkpoint K] [--sign ste] [--chunk C] [--repeats 2] [--json FILE]

Per mode the worker compiles and runs once (``first_s``, compile included), then times
``repeats`` further calls (``run_s``, the minimum). Memory is read from /proc/self/status:
``peak_total_mb`` is VmHWM over the whole process (XLA compilation included);
``peak_run_mb`` is VmHWM after resetting it (``/proc/self/clear_refs``) once compiled, i.e.
the peak of the timed calls alone (-1 where the kernel does not allow the reset).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time


def _vm(field: str) -> float:
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith(field + ":"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def _reset_hwm() -> bool:
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
        return True
    except OSError:
        return False


def worker(p: dict) -> dict:
    import jax

    jax.config.update("jax_enable_x64", True)
    from spacejax.sweep import sample_scenarios

    from .loss import LossWeights, Objective, RolloutSpec, default_checkpoint
    from .params import from_gains

    spec = RolloutSpec(t_final=p["t_final"], dt=p["dt"], checkpoint=p.get("checkpoint"),
                       sign=p["sign"], dtype=p.get("dtype", "float64"))
    mode = p["mode"]
    obj = Objective(spec, LossWeights(), (0.05, 0.07), mode="fwd" if mode == "value" else mode,
                    chunk=p.get("chunk"))
    sc = sample_scenarios(p.get("seed", 0), p["batch"])
    theta = from_gains(delta=(0.05, 0.07)).theta
    rss0 = _vm("VmRSS")
    t0 = time.perf_counter()
    ev = obj.evaluate(theta, sc, 0.02, grad=mode != "value")
    first = time.perf_counter() - t0
    peak_total = _vm("VmHWM")
    reset = _reset_hwm()
    times = []
    for _ in range(p.get("repeats", 2)):
        t0 = time.perf_counter()
        ev = obj.evaluate(theta, sc, 0.02, grad=mode != "value")
        times.append(time.perf_counter() - t0)
    return {"mode": mode, "batch": p["batch"], "t_final": p["t_final"], "dt": p["dt"],
            "sign": p["sign"], "chunk": p.get("chunk"),
            "checkpoint": (p.get("checkpoint") or default_checkpoint(spec.n_steps))
            if mode == "rev" else None,
            "first_s": first, "run_s": min(times), "runs_s": times,
            "peak_total_mb": max(peak_total, _vm("VmHWM")),
            "peak_run_mb": _vm("VmHWM") if reset else -1.0, "rss_before_mb": rss0,
            "loss": ev.loss, "grad_norm": None if ev.grad is None else float(sum(ev.grad ** 2) ** 0.5)}


def measure(mode: str, **p) -> dict:
    """Run one mode in a subprocess (fresh memory accounting); returns its dict."""
    p = {**p, "mode": mode}
    env = dict(os.environ)
    cmd = [sys.executable, "-m", "tuning.bench", "--_worker", json.dumps(p)]
    t0 = time.perf_counter()
    cp = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if cp.returncode != 0:
        return {"mode": mode, "error": cp.stderr.strip().splitlines()[-1:] or ["failed"],
                "wall_s": time.perf_counter() - t0}
    out = json.loads(cp.stdout.strip().splitlines()[-1])
    out["wall_s"] = time.perf_counter() - t0
    return out


def _worker_main(arg: str) -> int:
    print(json.dumps(worker(json.loads(arg))))
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tuning.bench", description=__doc__.split("\n\n")[0])
    ap.add_argument("--_worker", help=argparse.SUPPRESS)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--t-final", type=float, default=30.0)
    ap.add_argument("--dt", type=float, default=1e-3)
    ap.add_argument("--modes", default="value,fwd,rev")
    ap.add_argument("--checkpoint", type=int, default=None)
    ap.add_argument("--chunk", type=int, default=None)
    ap.add_argument("--sign", default="ste", choices=("tanh", "ste", "ste-step", "sat"))
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--json", default=None, help="also write the results to this file")
    a = ap.parse_args(argv)
    if a._worker:
        return _worker_main(a._worker)
    rows = []
    for mode in a.modes.split(","):
        r = measure(mode.strip(), batch=a.batch, t_final=a.t_final, dt=a.dt,
                    checkpoint=a.checkpoint, chunk=a.chunk, sign=a.sign, repeats=a.repeats)
        rows.append(r)
        print(json.dumps(r), file=sys.stderr, flush=True)
    base = next((r["run_s"] for r in rows if r.get("mode") == "value" and "run_s" in r), None)
    print(f"batch {a.batch} x {a.t_final:g} s at dt {a.dt:g} (sign {a.sign})")
    print("| mode | first call (compile) [s] | run [s] | x forward | peak RSS, run [MB] | "
          "peak RSS incl. compile [MB] |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        if "error" in r:
            print(f"| {r['mode']} | error: {r['error']} | | | | |")
            continue
        ratio = r["run_s"] / base if base else float("nan")
        print(f"| {r['mode']}{' K=' + str(r['checkpoint']) if r.get('checkpoint') else ''} | "
              f"{r['first_s']:.1f} | {r['run_s']:.2f} | {ratio:.2f} | {r['peak_run_mb']:.0f} | "
              f"{r['peak_total_mb']:.0f} |")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(rows, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
