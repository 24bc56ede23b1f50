"""Benchmarks of spacejax: ``python -m benchmarks.run [--profile smoke|quick|full] [--out DIR]``.

Sections (each measured in fresh subprocesses, see ``benchmarks._worker``):

1. throughput: metrics-only closed-loop rollouts, scenario-steps/s vs batch size, devices
   (1, 2: XLA host devices, set before JAX is imported), dtype and controller;
2. baselines: NumPy vectorised over the batch, a per-scenario NumPy loop and scipy's
   solve_ivp (``benchmarks.baselines``), on the same scenarios, with speed-ups and the
   agreement of their metrics with spacejax's;
3. gradient: value-and-grad of a tuning-like loss (reverse mode with checkpointing,
   forward mode) vs the forward rollout: time and peak RSS (VmHWM) per configuration;
4. compile: compile time of each public entry point and a no-recompilation check;
5. tuning: CMA-ES vs gradient descent, when the tuning package offers a comparison.

Each figure is the median of ``repeats`` calls after a warm-up call (compile time is
reported apart); results are printed as Markdown and written (JSON + Markdown + PNG) to a
timestamped file in --out (default benchmarks/results/).
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import datetime as _dt
import json
import math
import os
import platform
import re
import subprocess
import sys
import time
from pathlib import Path

from spacejax.io import from_jsonable, to_jsonable

from ._worker import MARK

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
GIB = 1024**3

# --------------------------------------------------------------------------------------
# profiles
# --------------------------------------------------------------------------------------

_IVP = dict(method="RK45", rtol=1e-6, atol=1e-8)

PROFILES = {
    # tiny sizes: exercises every code path (tests/test_benchmarks.py); numbers meaningless
    "smoke": dict(
        controllers=["ctc"], dtypes=["float64"], devices=[1, 2], dt=1e-3, seed=0, jobs=2,
        timeout_s=600,
        throughput=dict(batches=[2], t_final=0.02, repeats=1, budget_s=60),
        baselines=dict(controllers=["ctc"], vectorised=dict(batches=[2], t_final=0.01, repeats=1),
                       loop=dict(n=2), agree_n=2, ivp=dict(n=1, t_final=0.01, time_cap=2.0, **_IVP)),
        gradient=dict(batch=2, t_final=0.02, checkpoints=[10], repeats=1,
                      modes=["forward", "reverse"]),
        compile=dict(t_final=0.02, batch=2, grad_batch=2, checkpoint=10),
        tuning=dict(kwargs={"profile": "smoke"}),
    ),
    # minutes on a quiet 2-core machine
    "quick": dict(
        controllers=["smftc", "ctc"], dtypes=["float64", "float32"], devices=[1, 2], dt=1e-3,
        seed=0, jobs=1, timeout_s=3600,
        throughput=dict(batches=[1, 64, 1024], t_final=2.0, repeats=3, budget_s=120),
        baselines=dict(controllers=["smftc", "ctc"],
                       vectorised=dict(batches=[64, 1024], t_final=0.5, repeats=2),
                       loop=dict(n=2), agree_n=16,
                       ivp=dict(n=2, t_final=5.0, time_cap=10.0, **_IVP)),
        gradient=dict(batch=16, t_final=5.0, checkpoints=[100], repeats=3,
                      modes=["forward", "reverse", "forward_mode"]),
        compile=dict(t_final=30.0, batch=64, grad_batch=4, checkpoint=100),
        tuning=dict(kwargs={"profile": "quick"}),
    ),
    # the reference measurement (tens of minutes on a quiet 2-core machine)
    "full": dict(
        controllers=["smftc", "ctc"], dtypes=["float64", "float32"], devices=[1, 2], dt=1e-3,
        seed=0, jobs=1, timeout_s=4 * 3600,
        throughput=dict(batches=[1, 8, 64, 256, 1024, 4096, 8192], t_final=30.0, repeats=3,
                        budget_s=900),
        baselines=dict(controllers=["smftc", "ctc"],
                       vectorised=dict(batches=[1, 64, 1024, 8192], t_final=2.0, repeats=3),
                       loop=dict(n=4), agree_n=64,
                       ivp=dict(n=4, t_final=30.0, time_cap=20.0, **_IVP)),
        gradient=dict(batch=64, t_final=30.0, checkpoints=[100, 1000], repeats=3,
                      modes=["forward", "reverse", "forward_mode"]),
        compile=dict(t_final=30.0, batch=256, grad_batch=64, checkpoint=100),
        tuning=dict(kwargs={"profile": "full"}),
    ),
}

SECTIONS = ("throughput", "baselines", "gradient", "compile", "tuning")

TARGETS = dict(f64_rate=8e6, f32_factor=2.0, grad_factor=8.0, grad_mem_bytes=1 * GIB,
               compile_s=10.0, vs_vectorised=10.0, vs_loop=1000.0, target_batch=1024,
               target_devices=2)


# --------------------------------------------------------------------------------------
# subprocess plumbing
# --------------------------------------------------------------------------------------

#: throughput rows: "spacejax" (its XLA setting, spacejax._xla) or "xla-default" (opted out)
XLA_MODES = ("spacejax", "xla-default")


def _env(devices: int, xla: str = "spacejax") -> dict:
    env = dict(os.environ)
    env.pop("SPACEJAX_XLA_DEFAULTS", None)
    if xla == "xla-default":
        env["SPACEJAX_XLA_DEFAULTS"] = "1"
    flags = re.sub(r"--xla_force_host_platform_device_count=\S+", "", env.get("XLA_FLAGS", "")).split()
    env["XLA_FLAGS"] = " ".join(flags + [f"--xla_force_host_platform_device_count={int(devices)}"])
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    env.setdefault("JAX_PLATFORMS", "cpu")
    return env


def run_task(task: dict, *, devices=1, timeout_s=3600, log=None) -> dict:
    """Run one worker task in a fresh interpreter; returns its result dict (with "ok")."""
    t0 = time.perf_counter()
    try:
        cp = subprocess.run([sys.executable, "-m", "benchmarks._worker", json.dumps(task)],
                            cwd=str(ROOT), env=_env(devices, task.get("xla", "spacejax")),
                            capture_output=True, text=True,
                            timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return {"ok": False, "error": f"timed out after {timeout_s} s", "wall_s": timeout_s}
    wall = time.perf_counter() - t0
    lines = [l for l in cp.stdout.splitlines() if l.startswith(MARK)]
    if not lines:
        tail = (cp.stderr or cp.stdout or "").strip().splitlines()[-15:]
        return {"ok": False, "error": f"worker exited with {cp.returncode} and no result",
                "stderr_tail": "\n".join(tail), "wall_s": wall}
    res = json.loads(lines[-1][len(MARK):])
    res["wall_s"] = wall
    if log:
        log(f"  {task['task']} ({devices} device(s)) done in {wall:.1f} s"
            + ("" if res.get("ok") else f": {res.get('error')}"))
    return res


# --------------------------------------------------------------------------------------
# plan
# --------------------------------------------------------------------------------------

def _divisor_near(n, k):
    """Divisor of n closest to k (checkpoint lengths must divide the number of steps)."""
    divs = [d for d in range(1, n + 1) if n % d == 0]
    return min(divs, key=lambda d: (abs(math.log(d / k)), d))


def build_tasks(cfg: dict, sections) -> list:
    """[(section, devices, task dict)] for the configured sections."""
    out = []
    dt, seed, eng = cfg["dt"], cfg["seed"], cfg.get("engine", "auto")
    if "throughput" in sections:
        tp = cfg["throughput"]
        for xla in cfg.get("xla_modes", XLA_MODES[:1]):
            for d in cfg["devices"]:
                out.append(("throughput", d, dict(task="throughput", devices=d, controllers=cfg["controllers"],
                                                  dtypes=cfg["dtypes"], batches=tp["batches"],
                                                  t_final=tp["t_final"], dt=dt, repeats=tp["repeats"],
                                                  seed=seed, engine=eng, budget_s=tp.get("budget_s"),
                                                  xla=xla)))
    if "baselines" in sections:
        b = cfg["baselines"]
        out.append(("baselines", 1, dict(task="baselines", controllers=b["controllers"], dt=dt,
                                         seed=seed, engine=eng, vectorised=b["vectorised"],
                                         loop=b["loop"], ivp=b["ivp"], agree_n=b.get("agree_n", 16))))
    if "gradient" in sections:
        g = cfg["gradient"]
        n_steps = int(round(g["t_final"] / dt))
        for mode in g["modes"]:
            cks = [_divisor_near(n_steps, k) for k in g["checkpoints"]] if mode == "reverse" else [None]
            for ck in dict.fromkeys(cks):
                out.append(("gradient", 1, dict(task="grad", mode=mode, batch=g["batch"],
                                                t_final=g["t_final"], dt=dt, checkpoint=ck,
                                                repeats=g["repeats"], seed=seed,
                                                loss=cfg.get("loss", "auto"))))
    if "compile" in sections:
        c = cfg["compile"]
        n_steps = int(round(c["t_final"] / dt))
        for entry in ("trajectory", "chunk", "value_and_grad"):
            out.append(("compile", 1, dict(task="compile", entry=entry, t_final=c["t_final"], dt=dt,
                                           batch=c["batch"], grad_batch=c["grad_batch"], seed=seed,
                                           engine=eng, checkpoint=_divisor_near(n_steps, c["checkpoint"]),
                                           loss=cfg.get("loss", "auto"))))
    if "tuning" in sections:
        out.append(("tuning", 1, dict(task="tuning", kwargs=cfg["tuning"].get("kwargs", {}))))
    return out


# --------------------------------------------------------------------------------------
# environment
# --------------------------------------------------------------------------------------

def environment(dtypes) -> dict:
    import numpy as np

    info = {"date": _dt.datetime.now().astimezone().isoformat(timespec="seconds"),
            "python": platform.python_version(), "machine": platform.machine(),
            "cpu_count": os.cpu_count(), "numpy": np.__version__, "dtypes": list(dtypes)}
    try:
        info["cpus_usable"] = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        info["cpus_usable"] = os.cpu_count()
    try:
        with open("/proc/cpuinfo") as fh:
            names = [l.split(":", 1)[1].strip() for l in fh if l.startswith("model name")]
        info["cpu_model"] = names[0] if names else platform.processor()
    except OSError:
        info["cpu_model"] = platform.processor()
    try:
        import scipy

        info["scipy"] = scipy.__version__
    except ImportError:
        info["scipy"] = None
    try:
        import jax
        import jaxlib

        info["jax"] = jax.__version__
        info["jaxlib"] = getattr(jaxlib, "__version__", "?")
        d = jax.local_devices()[0]
        info["device"] = f"{d.platform} ({d.device_kind})"
    except Exception as e:  # pragma: no cover
        info["jax"] = f"unavailable: {e}"
    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=str(ROOT),
                             capture_output=True, text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               cwd=str(ROOT), capture_output=True, text=True, timeout=10).stdout.strip()
        info["git"] = (rev + ("+uncommitted changes" if dirty else "")) if rev else None
    except (OSError, subprocess.SubprocessError):
        info["git"] = None
    info["load_avg_start"] = _load()
    return info


def _load():
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:  # pragma: no cover
        return None


# --------------------------------------------------------------------------------------
# targets and derived figures
# --------------------------------------------------------------------------------------

def _rows_ok(rows, xla="spacejax"):
    """Measured rows of one XLA mode (targets and speed-ups use spacejax's own setting)."""
    return [r for r in rows if "median_s" in r and r.get("xla", "spacejax") == xla]


def xla_speedups(rows) -> list:
    """spacejax's XLA setting against XLA's default, for each configuration measured both ways."""
    old = {(r["controller"], r["dtype"], r["devices"], r["batch"]): r
           for r in _rows_ok(rows, "xla-default")}
    out = []
    for r in _rows_ok(rows):
        o = old.get((r["controller"], r["dtype"], r["devices"], r["batch"]))
        if o:
            out.append({"controller": r["controller"], "dtype": r["dtype"], "devices": r["devices"],
                        "batch": r["batch"], "xla_default_steps_per_s": o["steps_per_s"],
                        "spacejax_steps_per_s": r["steps_per_s"],
                        "speedup": r["steps_per_s"] / o["steps_per_s"],
                        "compile_s": r.get("compile_s"), "xla_default_compile_s": o.get("compile_s")})
    return out


def _best(rows, ctrl, dtype, devices, min_batch=0, exact=None):
    cand = [r for r in _rows_ok(rows) if r["controller"] == ctrl and r["dtype"] == dtype
            and r["devices"] == devices and r["batch"] >= min_batch
            and (exact is None or r["batch"] == exact)]
    return max(cand, key=lambda r: r["steps_per_s"]) if cand else None


def _at_batch(rows, ctrl, dtype, devices, batch):
    """Row at ``batch`` or, failing that, the largest batch measured below it."""
    r = _best(rows, ctrl, dtype, devices, exact=batch)
    if r is not None:
        return r
    cand = [x for x in _rows_ok(rows) if x["controller"] == ctrl and x["dtype"] == dtype
            and x["devices"] == devices and x["batch"] <= batch]
    return max(cand, key=lambda x: x["batch"]) if cand else None


def derive(results: dict) -> dict:
    """Speed-ups and target checks from the raw results."""
    T = TARGETS
    tp = results.get("throughput", [])
    targets, speedups = [], []

    def add(name, measured, ok, note=""):
        targets.append({"target": name, "measured": measured,
                        "result": "n/a" if ok is None else ("pass" if ok else "miss"), "note": note})

    ctrls = sorted({r["controller"] for r in tp}) or []
    for c in ctrls:
        r64 = _best(tp, c, "float64", T["target_devices"], T["target_batch"])
        r32 = _best(tp, c, "float32", T["target_devices"], T["target_batch"])
        nb = f"no batch >= {T['target_batch']} on {T['target_devices']} devices measured"
        add(f"{c}: float64 >= {T['f64_rate']:.0e} scenario-steps/s (batch >= {T['target_batch']}, "
            f"{T['target_devices']} devices)",
            f"{r64['steps_per_s']:.3g} (batch {r64['batch']})" if r64 else "-",
            (r64["steps_per_s"] >= T["f64_rate"]) if r64 else None, "" if r64 else nb)
        ratio = (r32["steps_per_s"] / r64["steps_per_s"]) if (r32 and r64) else None
        add(f"{c}: float32 >= {T['f32_factor']:g} x {T['f64_rate']:.0e} = "
            f"{T['f32_factor'] * T['f64_rate']:.1e} scenario-steps/s",
            (f"{r32['steps_per_s']:.3g} (batch {r32['batch']}; f32/f64 = {ratio:.2f})" if ratio
             else f"{r32['steps_per_s']:.3g}") if r32 else "-",
            (r32["steps_per_s"] >= T["f32_factor"] * T["f64_rate"]) if r32 else None,
            "" if r32 else nb)

    bl = results.get("baselines") or {}
    for c, res in (bl.get("controllers") or {}).items():
        for v in res.get("vectorised", []):
            for dev in sorted({r["devices"] for r in tp}):
                sj = _at_batch(tp, c, "float64", dev, v["batch"])
                if sj:
                    speedups.append({"controller": c, "baseline": "NumPy vectorised", "batch": v["batch"],
                                     "baseline_steps_per_s": v["steps_per_s"], "spacejax_batch": sj["batch"],
                                     "devices": dev, "spacejax_steps_per_s": sj["steps_per_s"],
                                     "speedup": sj["steps_per_s"] / v["steps_per_s"]})
        lp = res.get("loop")
        ivp = [r for r in res.get("ivp", []) if r.get("equiv_steps", 0) > 0]
        ivp_rate = (sum(r["equiv_steps"] for r in ivp) / sum(r["wall_s"] for r in ivp)) if ivp else None
        for dev in sorted({r["devices"] for r in tp}):
            sj = _at_batch(tp, c, "float64", dev, T["target_batch"])
            if not sj:
                continue
            if lp:
                speedups.append({"controller": c, "baseline": "per-scenario NumPy loop", "batch": 1,
                                 "baseline_steps_per_s": lp["steps_per_s"], "spacejax_batch": sj["batch"],
                                 "devices": dev, "spacejax_steps_per_s": sj["steps_per_s"],
                                 "speedup": sj["steps_per_s"] / lp["steps_per_s"]})
            if ivp_rate:
                speedups.append({"controller": c, "baseline": f"solve_ivp {ivp[0]['method']} (per 1 ms of "
                                 "simulated time)", "batch": 1, "baseline_steps_per_s": ivp_rate,
                                 "spacejax_batch": sj["batch"], "devices": dev,
                                 "spacejax_steps_per_s": sj["steps_per_s"],
                                 "speedup": sj["steps_per_s"] / ivp_rate})
    for c in sorted({s["controller"] for s in speedups}):
        for base, goal in (("NumPy vectorised", T["vs_vectorised"]), ("per-scenario NumPy loop", T["vs_loop"])):
            rows = [s for s in speedups if s["controller"] == c and s["baseline"] == base]
            if base == "NumPy vectorised" and rows:
                below = [x["batch"] for x in rows if x["batch"] <= T["target_batch"]]
                pick = max(below) if below else min(x["batch"] for x in rows)
                rows = [s for s in rows if s["batch"] == pick]
            one = [s for s in rows if s["devices"] == 1]
            two = [s for s in rows if s["devices"] == 2]
            if not one:
                continue
            s1 = one[0]
            meas = f"{s1['speedup']:.3g}x on 1 device" + (f" ({two[0]['speedup']:.3g}x on 2)" if two else "")
            note = (f"NumPy batch {s1['batch']}, spacejax batch {s1['spacejax_batch']}"
                    if base == "NumPy vectorised" else f"spacejax batch {s1['spacejax_batch']}")
            if s1["spacejax_batch"] != T["target_batch"] or (base == "NumPy vectorised" and s1["batch"] != T["target_batch"]):
                note += f" (the target is stated at batch {T['target_batch']})"
            add(f"{c}: spacejax >= {goal:g}x {base} (float64)", meas, s1["speedup"] >= goal, note)

    gr = results.get("gradient", [])
    fwd = [g for g in gr if g.get("mode") == "forward" and "median_s" in g]
    for g in gr:
        if "median_s" not in g:
            continue
        if fwd and g["mode"] != "forward":
            g["ratio_to_forward"] = g["median_s"] / fwd[0]["median_s"]
            lab = ("reverse, checkpoint %s" % g["checkpoint"] if g["mode"] == "reverse"
                   else f"forward mode, {g.get('n_params', '?')} JVPs")
            add(f"gradient ({lab}) <= {T['grad_factor']:g}x forward", f"{g['ratio_to_forward']:.2f}x",
                g["ratio_to_forward"] <= T["grad_factor"])
        if g["mode"] != "forward" and g.get("hwm_total_kb"):
            lab = ("reverse, checkpoint %s" % g["checkpoint"] if g["mode"] == "reverse"
                   else f"forward mode, {g.get('n_params', '?')} JVPs")
            add(f"gradient ({lab}) peak RSS < {T['grad_mem_bytes'] / GIB:g} GiB",
                f"{g['hwm_total_kb'] / 1024:.0f} MiB", g["hwm_total_kb"] * 1024 < T["grad_mem_bytes"],
                "whole process (JAX runtime and compilation included)")
    for r in (results.get("compile") or {}).get("rows", []):
        if "compile_s" in r:
            add(f"compile {r['entry']} < {T['compile_s']:g} s", f"{r['compile_s']:.2f} s",
                r["compile_s"] < T["compile_s"])
            add(f"no recompilation: {r['entry']}, 2nd call with new values",
                f"{r['n_compiles_second']} compilations", r["n_compiles_second"] == 0,
                ", ".join(r.get("recompiled", [])))
    return {"targets": targets, "speedups": speedups, "xla_speedups": xla_speedups(tp)}


# --------------------------------------------------------------------------------------
# rendering
# --------------------------------------------------------------------------------------

def _g(x, nd=3):
    if x is None:
        return "-"
    if isinstance(x, bool):
        return str(x)
    if isinstance(x, int):
        return str(x)
    if isinstance(x, float):
        if math.isnan(x):
            return "nan"
        if math.isinf(x):
            return "inf"
        return f"{x:.{nd}g}"
    return str(x)


def _table(header, rows):
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    for r in rows:
        out.append("| " + " | ".join(_g(v) if not isinstance(v, str) else v for v in r) + " |")
    return out


def render(res: dict) -> str:
    m = res["meta"]
    L = [f"# spacejax benchmarks: profile `{res['profile']}`", ""]
    L += [f"- date: {m['date']}",
          f"- device: {m.get('device', '?')}; JAX {m.get('jax')} (jaxlib {m.get('jaxlib')}); "
          f"NumPy {m['numpy']}; SciPy {m.get('scipy')}; Python {m['python']}",
          f"- CPUs: {m['cpu_count']} ({m.get('cpus_usable')} usable), {m.get('cpu_model')}",
          f"- dtypes: {', '.join(m['dtypes'])}; git: {m.get('git')}",
          f"- load average (1, 5, 15 min) at start {m.get('load_avg_start')}, at end {m.get('load_avg_end')}"
          # only the load at the start says whether others used the machine: the end value
          # includes this run's own workers
          + ("  **machine was loaded: timings are pessimistic**"
             if m.get("load_avg_start") and m["load_avg_start"][0] > 0.5 * (m.get("cpus_usable") or 1)
             else ""),
          f"- wall time {res.get('wall_s', 0):.0f} s; figures: median of repeats after a warm-up call; "
          "compile time apart", ""]
    tp = res.get("throughput")
    if tp is not None:
        L += ["## 1. Rollout throughput (metrics only)", ""]
        rows = []
        for r in tp:
            state = r.get("error") or r.get("skipped") or ""
            rows.append([r["controller"] + (" (XLA default)" if r.get("xla") == "xla-default" else ""),
                         r["dtype"], r["devices"], r["batch"],
                         f"{r['t_final']:g} s / {r['n_steps']}", r.get("compile_s"), r.get("median_s"),
                         f"{r['steps_per_s']:.3g}" if "steps_per_s" in r else "-",
                         r.get("engine", "-"), state])
        L += _table(["controller", "dtype", "devices", "batch", "horizon / steps", "compile [s]",
                     "median [s]", "scenario-steps/s", "engine", "note"], rows) + [""]
        xs = res.get("derived", {}).get("xla_speedups", [])
        if xs:
            L += ["spacejax's XLA setting (one compiled function per rollout loop, see "
                  "`spacejax/_xla.py`) against XLA's default (`SPACEJAX_XLA_DEFAULTS=1`), same run:", ""]
            L += _table(["controller", "dtype", "devices", "batch", "XLA default steps/s",
                         "spacejax steps/s", "speed-up", "compile [s] default / spacejax"],
                        [[x["controller"], x["dtype"], x["devices"], x["batch"],
                          f"{x['xla_default_steps_per_s']:.3g}", f"{x['spacejax_steps_per_s']:.3g}",
                          f"{x['speedup']:.2f}x", f"{_g(x['xla_default_compile_s'])} / {_g(x['compile_s'])}"]
                         for x in xs]) + [""]
        if res.get("figure"):
            L += [f"![throughput vs batch]({res['figure']})", ""]
    bl = res.get("baselines")
    if bl is not None:
        L += ["## 2. Baselines (same equations and scenarios, float64)", ""]
        if bl.get("onset_scale", 1.0) < 1.0:
            L += [f"Fault onsets and ramps of the sampled scenarios scaled by {bl['onset_scale']:.3g} "
                  "(horizon / 30 s) so that the short baseline horizons contain the faults; "
                  "rates are per 1 ms scenario-step.", ""]
        if not bl.get("ok", True):
            L += [f"failed: {bl.get('error')}", ""]
        rows = []
        for c, r in (bl.get("controllers") or {}).items():
            for v in r["vectorised"]:
                rows.append([c, "NumPy vectorised (a)", v["batch"], f"{v['t_final']:g} s", v["median_s"],
                             f"{v['steps_per_s']:.3g}", "-"])
            lp = r["loop"]
            rows.append([c, "per-scenario NumPy loop (b)", f"{lp['n']} x 1", f"{lp['t_final']:g} s",
                         lp["wall_s"], f"{lp['steps_per_s']:.3g}", "-"])
            for i, v in enumerate(r["ivp"]):
                rows.append([c, f"solve_ivp {v['method']} (c), scenario {i}", 1,
                             f"{v['t_reached']:.3g} of {res['config']['baselines']['ivp']['t_final']:g} s",
                             v["wall_s"], f"{v['equiv_steps'] / v['wall_s']:.3g}" if v["wall_s"] > 0 else "-",
                             f"nfev {v['nfev']}" + (", capped" if v["capped"] else "")
                             + ("" if v["success"] or v["capped"] else f", {v['message']}")])
        L += _table(["controller", "implementation", "batch", "horizon", "wall [s]",
                     "scenario-steps/s (1 ms steps)", "note"], rows) + [""]
        sp = res.get("derived", {}).get("speedups", [])
        if sp:
            L += ["Speed-up of spacejax (float64) over each baseline:", ""]
            L += _table(["controller", "baseline", "baseline batch", "baseline steps/s", "spacejax batch",
                         "devices", "spacejax steps/s", "speed-up"],
                        [[s["controller"], s["baseline"], s["batch"], f"{s['baseline_steps_per_s']:.3g}",
                          s["spacejax_batch"], s["devices"], f"{s['spacejax_steps_per_s']:.3g}",
                          f"{s['speedup']:.3g}x"] for s in sp]) + [""]
        rows = []
        for c, r in (bl.get("controllers") or {}).items():
            for lab, a in r.get("agreement", {}).items():
                keys = [k for k in a if k not in ("n", "t_final", "max_momentum_abs", "status_equal")]
                worst = max(keys, key=lambda k: a[k])
                rows.append([c, lab, a["n"], f"{a['t_final']:g} s", a["rms_error"], a["itae_post"],
                             a["chattering"], f"{worst} {_g(a[worst])}", a["max_momentum_abs"],
                             str(a["status_equal"])])
        if rows:
            L += ["Agreement with spacejax (max relative difference over scenarios and joints):", ""]
            L += _table(["controller", "baseline", "scenarios", "horizon", "rms_error", "itae_post",
                         "chattering", "worst metric", "max_momentum abs diff", "status equal"], rows) + [""]
    gr = res.get("gradient")
    if gr is not None:
        L += ["## 3. Gradient of the tuning loss vs the forward rollout (float64, 1 device)", ""]
        desc = sorted({g["loss_description"] for g in gr if g.get("loss_description")})
        if desc:
            L += [f"Loss: {'; '.join(desc)}. Fault onsets scaled into the horizon when it is "
                  "shorter than 30 s. Peak RSS is the process high-water mark (VmHWM: JAX "
                  "runtime, compilation and buffers); 'during runs' resets it after compiling.", ""]
        rows = []
        for g in gr:
            if "median_s" not in g:
                rows.append([g.get("mode", "?"), "-", "-", "-", "-", "-", "-", "-", "-", "-",
                             g.get("error", "failed")])
                continue
            lab = {"forward": "forward rollout only", "reverse": "reverse (value_and_grad)",
                   "forward_mode": "forward mode (jvp per gain, = jacfwd)"}[g["mode"]]
            rows.append([lab, g["batch"], f"{g['t_final']:g} s", g["checkpoint"] or "-", g["compile_s"],
                         g["median_s"], f"{g['ratio_to_forward']:.2f}x" if "ratio_to_forward" in g
                         else ("1x" if g["mode"] == "forward" else "-"),
                         f"{g['rss_exec_start_kb'] / 1024:.0f}" if g.get("rss_exec_start_kb") else "-",
                         f"{g['hwm_total_kb'] / 1024:.0f}" if g.get("hwm_total_kb") else "-",
                         f"{g['hwm_exec_kb'] / 1024:.0f}" if g.get("hwm_exec_kb") else "-",
                         f"value {g['value']:.4g}" + (f", |grad| {g['grad_norm']:.3g}"
                                                      + ("" if g["grad_finite"] else " NON-FINITE")
                                                      if g.get("grad_norm") is not None else "")])
        L += _table(["mode", "batch", "horizon", "checkpoint", "compile [s]", "median [s]", "vs forward",
                     "RSS after compile [MiB]", "peak RSS [MiB]", "peak RSS during runs [MiB]", "note"],
                    rows) + [""]
        gv = [g for g in gr if g.get("grad") and g["mode"] in ("reverse", "forward_mode")]
        if len({g["mode"] for g in gv}) == 2:
            import numpy as np

            a = np.asarray([g for g in gv if g["mode"] == "forward_mode"][0]["grad"])
            for g in gv:
                if g["mode"] == "reverse" and len(g["grad"]) == a.size:
                    d = float(np.max(np.abs(np.asarray(g["grad"]) - a)) / max(np.max(np.abs(a)), 1e-300))
                    L += [f"Reverse (checkpoint {g['checkpoint']}) vs forward-mode gradient: max |difference| "
                          f"/ max |gradient| = {d:.2e}.", ""]
    cp = res.get("compile")
    if cp is not None:
        L += ["## 4. Compile time per entry point (fresh process) and recompilation check", ""]
        rows = []
        for r in cp.get("rows", []):
            if "compile_s" not in r:
                rows.append([r["entry"], "-", "-", "-", "-", r.get("error", "failed")])
                continue
            rows.append([r["entry"], r["compile_s"], r["first_call_s"], r["second_call_s"],
                         f"{r['n_compiles_first']} / {r['n_compiles_second']}",
                         ", ".join(r.get("recompiled", [])) or "-"])
        L += _table(["entry point", "compile [s] (trace + lower + XLA)", "1st call [s]",
                     "2nd call, new values [s]", "XLA compilations 1st / 2nd", "recompiled"], rows)
        L += [f"(horizon {cp.get('t_final', '?')} s at dt {cp.get('dt', '?')} s)", ""]
    tu = res.get("tuning")
    if tu is not None:
        L += ["## 5. Tuning: CMA-ES vs gradient descent", ""]
        if tu.get("available"):
            L += [f"{tu['function']}({', '.join(f'{k}={v!r}' for k, v in tu['kwargs'].items())}) in "
                  f"{tu['wall_s']:.1f} s (compilation included):", ""]
            r = tu.get("result") if isinstance(tu.get("result"), dict) else {}
            rows = []
            for meth in ("gradient", "cmaes"):
                m_ = r.get(meth)
                if isinstance(m_, dict) and m_.get("heldout_loss"):
                    last = lambda k: (m_.get(k) or [None])[-1] if isinstance(m_.get(k), list) else m_.get(k)
                    rows.append([meth, last("rollouts"), last("wall_s"), m_["heldout_loss"][0],
                                 last("heldout_loss"), last("heldout_loss_smooth"),
                                 ", ".join(f"{k} {m_[k]}" for k in ("batch", "popsize", "generations", "mode")
                                           if k in m_)])
            if rows:
                L += _table(["method", "rollouts", "wall [s] (as reported)", "held-out loss, start",
                             "held-out loss, end", "held-out loss (smooth sign), end", "settings"], rows)
                L += ["", f"(budget {r.get('budget_rollouts')} rollouts, {r.get('heldout_n')} held-out "
                      "scenarios; full result in the JSON file)", ""]
            else:
                L += ["```", json.dumps(tu.get("result"), indent=1)[:3000], "```", ""]
        elif tu.get("ok") is False:
            L += [f"failed: {tu.get('error')}", ""]
        else:
            L += [f"not available: {tu.get('reason')}", ""]
    d = res.get("derived", {})
    if d.get("targets"):
        L += ["## Targets (2-core CPU)", ""]
        L += _table(["target", "measured", "result", "note"],
                    [[t["target"], t["measured"], t["result"], t["note"]] for t in d["targets"]]) + [""]
    if res.get("errors"):
        L += ["## Errors", ""] + [f"- {e}" for e in res["errors"]] + [""]
    return "\n".join(L)


def figure(res: dict, path: Path):
    """Scenario-steps/s vs batch size (log-log), spacejax lines and NumPy baselines."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    tp = _rows_ok(res.get("throughput") or [])
    if not tp:
        return None
    ctrls = sorted({r["controller"] for r in tp})
    fig = Figure(figsize=(5.5 * len(ctrls), 4.2), layout="constrained")
    axes = fig.subplots(1, len(ctrls), squeeze=False)[0]
    bl = (res.get("baselines") or {}).get("controllers") or {}
    for ax, c in zip(axes, ctrls):
        keys = sorted({(r["dtype"], r["devices"]) for r in tp if r["controller"] == c})
        for i, (dt_, dev) in enumerate(keys):
            rr = sorted([r for r in tp if r["controller"] == c and r["dtype"] == dt_ and r["devices"] == dev],
                        key=lambda r: r["batch"])
            ax.plot([r["batch"] for r in rr], [r["steps_per_s"] for r in rr], "o-" if dt_ == "float64" else "s--",
                    color=f"C{dev - 1}", alpha=1.0 if dt_ == "float64" else 0.7,
                    label=f"spacejax {dt_}, {dev} device{'s' if dev > 1 else ''}")
        old = _rows_ok(res.get("throughput") or [], "xla-default")
        for dt_, dev in sorted({(r["dtype"], r["devices"]) for r in old if r["controller"] == c}):
            rr = sorted([r for r in old if r["controller"] == c and r["dtype"] == dt_ and r["devices"] == dev],
                        key=lambda r: r["batch"])
            ax.plot([r["batch"] for r in rr], [r["steps_per_s"] for r in rr], "x:", color=f"C{dev - 1}",
                    alpha=0.45, lw=1, label=f"XLA default {dt_}, {dev} device{'s' if dev > 1 else ''}")
        b = bl.get(c)
        if b:
            v = sorted(b["vectorised"], key=lambda x: x["batch"])
            ax.plot([x["batch"] for x in v], [x["steps_per_s"] for x in v], "^:", color="C3",
                    label="NumPy vectorised (float64)")
            if b.get("loop"):
                ax.axhline(b["loop"]["steps_per_s"], color="C4", ls="-.", lw=1, label="per-scenario NumPy loop")
            ivp = [r for r in b.get("ivp", []) if r.get("wall_s", 0) > 0 and r.get("equiv_steps", 0) > 0]
            if ivp:
                rate = sum(r["equiv_steps"] for r in ivp) / sum(r["wall_s"] for r in ivp)
                ax.axhline(rate, color="C5", ls=":", lw=1, label=f"solve_ivp {ivp[0]['method']}")
        ax.axhline(TARGETS["f64_rate"], color="k", lw=0.6, ls="--", label="target f64, 2 devices")
        ax.set_xscale("log", base=2)
        ax.set_yscale("log")
        ax.set_xlabel("batch size [scenarios]")
        ax.set_ylabel("scenario-steps / s")
        ax.set_title(f"{c}: metrics-only rollout, dt = {res['config']['dt'] * 1e3:g} ms", fontsize=10)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    fig.savefig(path, dpi=120)
    return path.name


def _scrub(s: str) -> str:
    """Drop machine-specific absolute paths (tracebacks) from text written to files."""
    for prefix, rep in ((str(ROOT), "."), (sys.prefix, "<python>"), (os.path.expanduser("~"), "~")):
        if prefix and len(prefix) > 1:
            s = s.replace(prefix, rep)
    return s


def _jsonable(x):
    """spacejax.io's JSON convention, with machine paths scrubbed from strings."""
    if isinstance(x, str):
        return _scrub(x)
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    return to_jsonable(x)


# --------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------

def _csv(type_):
    return lambda s: [type_(x) for x in s.split(",") if x.strip()]


def parser():
    p = argparse.ArgumentParser(prog="python -m benchmarks.run", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--profile", choices=sorted(PROFILES), default="quick",
                   help="sizes (smoke: tiny, for tests; quick: minutes; full: the reference run)")
    p.add_argument("--out", default=None, help="output directory (default benchmarks/results/)")
    p.add_argument("--name", default=None, help="file stem (default benchmark_<profile>_<timestamp>)")
    p.add_argument("--force", action="store_true", help="overwrite existing output files")
    p.add_argument("--dtype", nargs="+", choices=("float32", "float64"), default=None,
                   help="rollout dtypes of the throughput section (default: both)")
    p.add_argument("--controllers", type=_csv(str), default=None, help="e.g. smftc,ctc")
    p.add_argument("--devices", type=_csv(int), default=None, help="host device counts, e.g. 1,2")
    p.add_argument("--batches", type=_csv(int), default=None, help="throughput batch sizes, e.g. 1,64,1024")
    p.add_argument("--t-final", type=float, default=None, help="throughput horizon [s]")
    p.add_argument("--repeats", type=int, default=None, help="timed repeats after the warm-up")
    p.add_argument("--only", type=_csv(str), default=None,
                   help=f"comma-separated sections among {', '.join(SECTIONS)}")
    p.add_argument("--engine", choices=("auto", "sweep", "vmap"), default="auto",
                   help="batched rollout: spacejax.sweep.run_sweep or jit(vmap(simulate))")
    p.add_argument("--modes", type=_csv(str), default=None,
                   help="gradient modes among forward, reverse, forward_mode (default: the profile's)")
    p.add_argument("--loss", choices=("auto", "tuning", "local"), default="auto",
                   help="gradient-section loss: the tuning package's (auto: when importable) or a "
                        "local mean post-fault ITAE")
    p.add_argument("--compare-xla", action="store_true",
                   help="also measure throughput with XLA's default CPU runtime "
                        "(SPACEJAX_XLA_DEFAULTS=1), for the speed-up of spacejax's XLA setting")
    p.add_argument("--jobs", type=int, default=None,
                   help="worker processes at once (default 1; >1 only for smoke runs: they share CPUs)")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--merge", nargs="+", metavar="JSON", default=None,
                   help="combine result files of earlier runs (e.g. one per section) into one "
                        "report instead of measuring")
    p.add_argument("--no-figure", action="store_true")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    return p


def configure(a) -> dict:
    cfg = json.loads(json.dumps(PROFILES[a.profile]))
    if a.dtype:
        cfg["dtypes"] = list(dict.fromkeys(a.dtype))
    if a.controllers:
        bad = [c for c in a.controllers if c not in ("smftc", "ctc")]
        if bad:
            raise ValueError(f"--controllers {','.join(bad)}: must be smftc and/or ctc")
        cfg["controllers"] = a.controllers
        cfg["baselines"]["controllers"] = a.controllers
    if a.devices:
        if any(d < 1 for d in a.devices):
            raise ValueError("--devices must be >= 1")
        cfg["devices"] = a.devices
    if a.batches:
        if any(b < 1 for b in a.batches):
            raise ValueError("--batches must be >= 1")
        cfg["throughput"]["batches"] = a.batches
    if a.t_final is not None:
        cfg["throughput"]["t_final"] = a.t_final
    if a.repeats is not None:
        if a.repeats < 1:
            raise ValueError("--repeats must be >= 1")
        for s in ("throughput", "gradient"):
            cfg[s]["repeats"] = a.repeats
        cfg["baselines"]["vectorised"]["repeats"] = a.repeats
    if a.modes:
        bad = [m for m in a.modes if m not in ("forward", "reverse", "forward_mode")]
        if bad:
            raise ValueError(f"--modes {','.join(bad)}: must be forward, reverse, forward_mode")
        cfg["gradient"]["modes"] = a.modes
    if a.seed is not None:
        cfg["seed"] = a.seed
    if a.jobs is not None:
        cfg["jobs"] = max(1, a.jobs)
    cfg["engine"] = a.engine
    cfg["xla_modes"] = list(XLA_MODES if a.compare_xla else XLA_MODES[:1])
    cfg["loss"] = a.loss
    n = cfg["throughput"]["t_final"] / cfg["dt"]
    if abs(n - round(n)) > 1e-9 or round(n) < 1:
        raise ValueError(f"--t-final {cfg['throughput']['t_final']!r} must be a whole multiple of dt = {cfg['dt']}")
    return cfg


def merge(paths) -> dict:
    """One result dict from several result JSON files (rows concatenated in order;
    single-valued sections from the last file that has them)."""
    parts = [from_jsonable(json.loads(Path(p).read_text())) for p in paths]
    res = {"profile": "+".join(dict.fromkeys(r["profile"] for r in parts)), "config": parts[0]["config"],
           "sections": [], "meta": dict(parts[0]["meta"]), "errors": [], "throughput": [],
           "gradient": [], "merged_from": [Path(p).name for p in paths]}
    for r in parts:
        res["sections"] += [s for s in r.get("sections", []) if s not in res["sections"]]
        res["errors"] += r.get("errors", [])
        res["throughput"] += r.get("throughput", [])
        res["gradient"] += r.get("gradient", [])
        for sec in ("baselines", "tuning"):
            if sec in r:
                res[sec] = r[sec]
                res["config"][sec] = r["config"][sec]
        if "compile" in r:
            res.setdefault("compile", {"rows": []})
            res["compile"]["rows"] += r["compile"].get("rows", [])
            res["compile"].update({k: v for k, v in r["compile"].items() if k != "rows"})
        if "throughput" in r.get("sections", []):
            res["config"]["throughput"] = r["config"]["throughput"]
    dates = [r["meta"]["date"] for r in parts]
    res["meta"]["date"] = f"{min(dates)} .. {max(dates)}" if len(set(dates)) > 1 else dates[0]
    res["meta"]["dtypes"] = list(dict.fromkeys(d for r in parts for d in r["meta"]["dtypes"]))
    starts = [r["meta"].get("load_avg_start") for r in parts if r["meta"].get("load_avg_start")]
    ends = [r["meta"].get("load_avg_end") for r in parts if r["meta"].get("load_avg_end")]
    res["meta"]["load_avg_start"] = max(starts, key=lambda x: x[0]) if starts else None
    res["meta"]["load_avg_end"] = max(ends, key=lambda x: x[0]) if ends else None
    res["wall_s"] = sum(r.get("wall_s", 0) for r in parts)
    for g in res["gradient"]:
        g.pop("ratio_to_forward", None)
    return res


def _write(results, files, a, log):
    files["json"].parent.mkdir(parents=True, exist_ok=True)
    results["derived"] = derive(results)
    results.pop("figure", None)
    if not a.no_figure:
        try:
            results["figure"] = figure(results, files["png"])
        except Exception as e:  # the figure is a convenience
            results["errors"].append(f"figure: {type(e).__name__}: {e}")
    md = _scrub(render(results))
    results["files"] = {k: p.name for k, p in files.items() if k != "png" or results.get("figure")}
    files["json"].write_text(json.dumps(_jsonable(results), indent=1) + "\n")
    files["md"].write_text(md + "\n")
    print(md)
    log(f"wrote {', '.join(str(files[k]) for k in results['files'])}")


def main(argv=None) -> int:
    a = parser().parse_args(argv)
    try:
        cfg = configure(a)
        sections = a.only or list(SECTIONS)
        bad = [s for s in sections if s not in SECTIONS]
        if bad:
            raise ValueError(f"--only {','.join(bad)}: sections are {', '.join(SECTIONS)}")
        out = Path(a.out) if a.out else HERE / "results"
        if out.exists() and not out.is_dir():
            raise ValueError(f"--out {out}: exists and is not a directory")
        stem = a.name or (f"benchmark_{'merged' if a.merge else a.profile}_"
                          f"{_dt.datetime.now().strftime('%Y%m%d-%H%M%S')}")
        if not re.fullmatch(r"[A-Za-z0-9_.\-]+", stem):
            raise ValueError(f"--name {stem!r}: use letters, digits, '_', '-', '.'")
        files = {ext: out / f"{stem}.{ext}" for ext in ("json", "md", "png")}
        clash = [str(p) for p in files.values() if p.exists()]
        if clash and not a.force:
            raise ValueError(f"{', '.join(clash)} exist (use --force to overwrite or --name)")
    except ValueError as e:
        print(f"benchmarks.run: error: {e}", file=sys.stderr)
        return 2

    log = (lambda s: None) if a.quiet else (lambda s: print(s, file=sys.stderr, flush=True))
    if a.merge:
        try:
            results = merge(a.merge)
        except (OSError, ValueError, KeyError) as e:
            print(f"benchmarks.run: error: --merge: {type(e).__name__}: {e}", file=sys.stderr)
            return 2
        _write(results, files, a, log)
        return 0
    t0 = time.perf_counter()
    meta = environment(cfg["dtypes"])
    tasks = build_tasks(cfg, sections)
    log(f"benchmarks.run: profile {a.profile}, {len(tasks)} worker task(s), jobs {cfg['jobs']}")
    results = {"profile": a.profile, "config": cfg, "sections": sections, "meta": meta, "errors": []}
    timeout = cfg["timeout_s"]
    with cf.ThreadPoolExecutor(max_workers=cfg["jobs"]) as ex:
        futs = [(sec, dev, task, ex.submit(run_task, task, devices=dev, timeout_s=timeout, log=log))
                for sec, dev, task in tasks]
        outs = [(sec, dev, task, f.result()) for sec, dev, task, f in futs]
    for sec, dev, task, r in outs:
        if not r.get("ok"):
            results["errors"].append(f"{sec} ({task.get('task')}, {dev} device(s)"
                                     + (f", mode {task['mode']}" if "mode" in task else "")
                                     + f"): {r.get('error')}" + (f"\n{r['stderr_tail']}" if r.get("stderr_tail") else ""))
        if sec == "throughput":
            for row in r.get("rows", []):
                row.update(xla=task["xla"], xla_setting=r.get("xla_setting"))
            results.setdefault("throughput", []).extend(r.get("rows", []))
            for row in r.get("rows", []):
                if row.get("n_devices_used") not in (None, dev):
                    results["errors"].append(f"throughput asked for {dev} devices, used {row['n_devices_used']}")
        elif sec == "gradient":
            results.setdefault("gradient", []).append({**task, **r} if r.get("ok") else
                                                      {"mode": task["mode"], "error": r.get("error")})
        elif sec == "compile":
            cp = results.setdefault("compile", {"rows": [], "t_final": task["t_final"], "dt": task["dt"]})
            cp["rows"].append(r["row"] if r.get("ok") else
                              {"entry": task["entry"], "error": r.get("error")})
        else:
            results[sec] = r
    for sec in sections:
        if sec == "throughput":
            results.setdefault("throughput", [])
        elif sec == "gradient":
            results.setdefault("gradient", [])
        elif sec == "compile":
            results.setdefault("compile", {"rows": []})
    meta["load_avg_end"] = _load()
    results["wall_s"] = time.perf_counter() - t0
    _write(results, files, a, log)
    return 0


if __name__ == "__main__":
    sys.exit(main())
