"""Report side of ``python -m benchmarks.run``: targets and speed-ups derived from the raw
results (:func:`derive`), the Markdown report (:func:`render`), the throughput figure
(:func:`figure`) and the path-scrubbed JSON form of the results (:func:`jsonable`).

Nothing here measures or starts processes; ``benchmarks.run`` orchestrates.
"""

from __future__ import annotations

import json
import math
import os
import sys
from pathlib import Path

from spacejax.io import to_jsonable

ROOT = Path(__file__).resolve().parent.parent
GIB = 1024**3

TARGETS = dict(f64_rate=8e6, f32_factor=2.0, grad_factor=8.0, grad_mem_bytes=1 * GIB,
               compile_s=10.0, vs_vectorised=10.0, vs_loop=1000.0, target_batch=1024,
               target_devices=2)


# --------------------------------------------------------------------------------------
# row selection
# --------------------------------------------------------------------------------------

def rows_ok(rows, xla="spacejax"):
    """Measured rows of one XLA mode (targets and speed-ups use spacejax's own setting)."""
    return [r for r in rows if "median_s" in r and r.get("xla", "spacejax") == xla]


def xla_speedups(rows) -> list:
    """spacejax's XLA setting against XLA's default, for each configuration measured both ways."""
    old = {(r["controller"], r["dtype"], r["devices"], r["batch"]): r
           for r in rows_ok(rows, "xla-default")}
    out = []
    for r in rows_ok(rows):
        o = old.get((r["controller"], r["dtype"], r["devices"], r["batch"]))
        if o:
            out.append({"controller": r["controller"], "dtype": r["dtype"], "devices": r["devices"],
                        "batch": r["batch"], "xla_default_steps_per_s": o["steps_per_s"],
                        "spacejax_steps_per_s": r["steps_per_s"],
                        "speedup": r["steps_per_s"] / o["steps_per_s"],
                        "compile_s": r.get("compile_s"), "xla_default_compile_s": o.get("compile_s")})
    return out


def _best(rows, ctrl, dtype, devices, min_batch=0, exact=None):
    cand = [r for r in rows_ok(rows) if r["controller"] == ctrl and r["dtype"] == dtype
            and r["devices"] == devices and r["batch"] >= min_batch
            and (exact is None or r["batch"] == exact)]
    return max(cand, key=lambda r: r["steps_per_s"]) if cand else None


def _at_batch(rows, ctrl, dtype, devices, batch):
    """Row at ``batch`` or, failing that, the largest batch measured below it."""
    r = _best(rows, ctrl, dtype, devices, exact=batch)
    if r is not None:
        return r
    cand = [x for x in rows_ok(rows) if x["controller"] == ctrl and x["dtype"] == dtype
            and x["devices"] == devices and x["batch"] <= batch]
    return max(cand, key=lambda x: x["batch"]) if cand else None


# --------------------------------------------------------------------------------------
# targets and derived figures
# --------------------------------------------------------------------------------------

def _target(name, measured, ok, note=""):
    return {"target": name, "measured": measured,
            "result": "n/a" if ok is None else ("pass" if ok else "miss"), "note": note}


def _throughput_targets(tp) -> list:
    """float64 rate and float32 rate per controller at the target batch and devices."""
    T = TARGETS
    out = []
    for c in sorted({r["controller"] for r in tp}):
        r64 = _best(tp, c, "float64", T["target_devices"], T["target_batch"])
        r32 = _best(tp, c, "float32", T["target_devices"], T["target_batch"])
        nb = f"no batch >= {T['target_batch']} on {T['target_devices']} devices measured"
        out.append(_target(
            f"{c}: float64 >= {T['f64_rate']:.0e} scenario-steps/s (batch >= {T['target_batch']}, "
            f"{T['target_devices']} devices)",
            f"{r64['steps_per_s']:.3g} (batch {r64['batch']})" if r64 else "-",
            (r64["steps_per_s"] >= T["f64_rate"]) if r64 else None, "" if r64 else nb))
        ratio = (r32["steps_per_s"] / r64["steps_per_s"]) if (r32 and r64) else None
        out.append(_target(
            f"{c}: float32 >= {T['f32_factor']:g} x {T['f64_rate']:.0e} = "
            f"{T['f32_factor'] * T['f64_rate']:.1e} scenario-steps/s",
            (f"{r32['steps_per_s']:.3g} (batch {r32['batch']}; f32/f64 = {ratio:.2f})" if ratio
             else f"{r32['steps_per_s']:.3g}") if r32 else "-",
            (r32["steps_per_s"] >= T["f32_factor"] * T["f64_rate"]) if r32 else None,
            "" if r32 else nb))
    return out


def _speedup(c, baseline, batch, rate, sj, dev) -> dict:
    return {"controller": c, "baseline": baseline, "batch": batch, "baseline_steps_per_s": rate,
            "spacejax_batch": sj["batch"], "devices": dev, "spacejax_steps_per_s": sj["steps_per_s"],
            "speedup": sj["steps_per_s"] / rate}


def baseline_speedups(baselines: dict, tp) -> list:
    """spacejax (float64) over each baseline: the vectorised NumPy rollout at its own batch
    sizes, the per-scenario loop and solve_ivp at the target batch."""
    out = []
    devices = sorted({r["devices"] for r in tp})
    for c, res in (baselines.get("controllers") or {}).items():
        for v in res.get("vectorised", []):
            for dev in devices:
                sj = _at_batch(tp, c, "float64", dev, v["batch"])
                if sj:
                    out.append(_speedup(c, "NumPy vectorised", v["batch"], v["steps_per_s"], sj, dev))
        for v in res.get("native", []):
            if v["dtype"] != "float64":
                continue
            for dev in devices:
                sj = _at_batch(tp, c, "float64", dev, v["batch"])
                if sj and v["threads"] == dev:
                    out.append(_speedup(c, f"native C {v.get('kernel', 'scalar')} "
                                           f"({v['threads']} thread(s))", v["batch"],
                                        v["steps_per_s"], sj, dev))
        lp = res.get("loop")
        ivp = [r for r in res.get("ivp", []) if r.get("equiv_steps", 0) > 0]
        ivp_rate = (sum(r["equiv_steps"] for r in ivp) / sum(r["wall_s"] for r in ivp)) if ivp else None
        for dev in devices:
            sj = _at_batch(tp, c, "float64", dev, TARGETS["target_batch"])
            if not sj:
                continue
            if lp:
                out.append(_speedup(c, "per-scenario NumPy loop", 1, lp["steps_per_s"], sj, dev))
            if ivp_rate:
                out.append(_speedup(c, f"solve_ivp {ivp[0]['method']} (per 1 ms of simulated time)",
                                    1, ivp_rate, sj, dev))
    return out


def _speedup_targets(speedups) -> list:
    """Speed-up over the vectorised NumPy rollout and the per-scenario loop, per controller."""
    T = TARGETS
    out = []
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
            out.append(_target(f"{c}: spacejax >= {goal:g}x {base} (float64)", meas, s1["speedup"] >= goal, note))
    return out


def _gradient_label(g) -> str:
    return ("reverse, checkpoint %s" % g["checkpoint"] if g["mode"] == "reverse"
            else f"forward mode, {g.get('n_params', '?')} JVPs")


def _gradient_targets(gr) -> list:
    """Gradient time against the forward rollout and peak RSS; sets each measured gradient
    row's ``ratio_to_forward``."""
    T = TARGETS
    out = []
    fwd = [g for g in gr if g.get("mode") == "forward" and "median_s" in g]
    for g in gr:
        if "median_s" not in g:
            continue
        if fwd and g["mode"] != "forward":
            g["ratio_to_forward"] = g["median_s"] / fwd[0]["median_s"]
            out.append(_target(f"gradient ({_gradient_label(g)}) <= {T['grad_factor']:g}x forward",
                               f"{g['ratio_to_forward']:.2f}x", g["ratio_to_forward"] <= T["grad_factor"]))
        if g["mode"] != "forward" and g.get("hwm_total_kb"):
            out.append(_target(f"gradient ({_gradient_label(g)}) peak RSS < {T['grad_mem_bytes'] / GIB:g} GiB",
                               f"{g['hwm_total_kb'] / 1024:.0f} MiB",
                               g["hwm_total_kb"] * 1024 < T["grad_mem_bytes"],
                               "whole process (JAX runtime and compilation included)"))
    return out


def _compile_targets(rows) -> list:
    out = []
    for r in rows:
        if "compile_s" in r:
            out.append(_target(f"compile {r['entry']} < {TARGETS['compile_s']:g} s", f"{r['compile_s']:.2f} s",
                               r["compile_s"] < TARGETS["compile_s"]))
            out.append(_target(f"no recompilation: {r['entry']}, 2nd call with new values",
                               f"{r['n_compiles_second']} compilations", r["n_compiles_second"] == 0,
                               ", ".join(r.get("recompiled", []))))
    return out


def derive(results: dict) -> dict:
    """Speed-ups and target checks from the raw results."""
    tp = results.get("throughput", [])
    speedups = baseline_speedups(results.get("baselines") or {}, tp)
    targets = (_throughput_targets(tp) + _speedup_targets(speedups)
               + _gradient_targets(results.get("gradient", []))
               + _compile_targets((results.get("compile") or {}).get("rows", [])))
    return {"targets": targets, "speedups": speedups, "xla_speedups": xla_speedups(tp)}


# --------------------------------------------------------------------------------------
# rendering: one function per section, each returns its Markdown lines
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


def markdown_table(header, rows) -> list:
    """A Markdown table's lines: ``header`` (names) and ``rows`` (strings kept as they are,
    numbers to 3 significant digits)."""
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    for r in rows:
        out.append("| " + " | ".join(_g(v) if not isinstance(v, str) else v for v in r) + " |")
    return out


def _render_header(res) -> list:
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
    return L


def fma_table(res) -> list:
    """Per (controller, dtype, devices, batch): FMA-free and FMA throughput, and the native C
    references (scalar and batch kernels) at the same batch and dtype with one thread per
    device, with the ratios."""
    tp = res.get("throughput") or []
    free = {(r["controller"], r["dtype"], r["devices"], r["batch"]): r for r in rows_ok(tp, "fma-free")}
    f256 = {(r["controller"], r["dtype"], r["devices"], r["batch"]): r for r in rows_ok(tp, "fma-256")}
    native = {}
    for c, b in ((res.get("baselines") or {}).get("controllers") or {}).items():
        for v in b.get("native", []):
            native[(c, v["dtype"], v["threads"], v["batch"], v.get("kernel", "scalar"))] = v["steps_per_s"]
    ratio = lambda a, b: a / b if a and b else None
    out = []
    for r in rows_ok(tp):
        key = (r["controller"], r["dtype"], r["devices"], r["batch"])
        f = free.get(key)
        if not f:
            continue
        nat, bat = native.get(key + ("scalar",)), native.get(key + ("batch",))
        w256 = f256.get(key, {}).get("steps_per_s")
        out.append({"controller": r["controller"], "dtype": r["dtype"], "devices": r["devices"],
                    "batch": r["batch"], "fma_free": f["steps_per_s"], "fma": r["steps_per_s"],
                    "fma_over_free": r["steps_per_s"] / f["steps_per_s"], "native": nat,
                    "fma_256": w256,
                    "free_over_native": ratio(f["steps_per_s"], nat),
                    "fma_over_native": ratio(r["steps_per_s"], nat),
                    "native_batch": bat, "fma_over_native_batch": ratio(r["steps_per_s"], bat)})
    return out


def _render_throughput(res, tp) -> list:
    L = ["## 1. Rollout throughput (metrics only)", ""]
    rows = []
    for r in tp:
        state = r.get("error") or r.get("skipped") or ""
        tag = {"xla-default": " (XLA default)", "fma-free": " (FMA-free)",
               "fma-256": " (FMA, 256-bit)"}.get(r.get("xla"), "")
        rows.append([r["controller"] + tag,
                     r["dtype"], r["devices"], r["batch"],
                     f"{r['t_final']:g} s / {r['n_steps']}", r.get("compile_s"), r.get("median_s"),
                     f"{r['steps_per_s']:.3g}" if "steps_per_s" in r else "-",
                     r.get("engine", "-"), state])
    L += markdown_table(["controller", "dtype", "devices", "batch", "horizon / steps", "compile [s]",
                 "median [s]", "scenario-steps/s", "engine", "note"], rows) + [""]
    ft = fma_table(res)
    if ft:
        fmt = lambda v, f: f.format(v) if v else "-"
        L += ["The sweep CLI's default (FMA code, 512-bit vectors on AVX-512 CPUs; reproducible "
              "across chunk sizes, devices, threads and `resimulate` through the padded blocks "
              "of `spacejax.blocks`) against FMA code in XLA's 256-bit vectors, FMA-free code "
              "(`--xla_cpu_max_isa=AVX`, `--fma-free`, the default before issue 15) and the "
              "native C references (`benchmarks/native.py`, one thread per device: the scalar "
              "port, and the batch kernel with SIMD lanes and polynomial trig), same run:", ""]
        L += markdown_table(["controller", "dtype", "devices", "batch", "FMA-free steps/s",
                     "FMA 256-bit steps/s", "default steps/s", "default / FMA-free",
                     "native scalar steps/s", "default / native scalar",
                     "native batch steps/s", "default / native batch"],
                    [[x["controller"], x["dtype"], x["devices"], x["batch"], f"{x['fma_free']:.3g}",
                      fmt(x.get("fma_256"), "{:.3g}"),
                      f"{x['fma']:.3g}", f"{x['fma_over_free']:.2f}x",
                      fmt(x["native"], "{:.3g}"), fmt(x["fma_over_native"], "{:.2f}x"),
                      fmt(x.get("native_batch"), "{:.3g}"),
                      fmt(x.get("fma_over_native_batch"), "{:.2f}x")] for x in ft]) + [""]
    xs = res.get("derived", {}).get("xla_speedups", [])
    if xs:
        L += ["spacejax's XLA setting (one compiled function per rollout loop, see "
              "`spacejax/xla.py`) against XLA's default (`SPACEJAX_XLA_DEFAULTS=1`), same run:", ""]
        L += markdown_table(["controller", "dtype", "devices", "batch", "XLA default steps/s",
                     "spacejax steps/s", "speed-up", "compile [s] default / spacejax"],
                    [[x["controller"], x["dtype"], x["devices"], x["batch"],
                      f"{x['xla_default_steps_per_s']:.3g}", f"{x['spacejax_steps_per_s']:.3g}",
                      f"{x['speedup']:.2f}x", f"{_g(x['xla_default_compile_s'])} / {_g(x['compile_s'])}"]
                     for x in xs]) + [""]
    if res.get("figure"):
        L += [f"![throughput vs batch]({res['figure']})", ""]
    return L


def _baseline_rows(res, bl) -> list:
    rows = []
    for c, r in (bl.get("controllers") or {}).items():
        for v in r["vectorised"]:
            rows.append([c, "NumPy vectorised (a)", v["batch"], f"{v['t_final']:g} s", v["median_s"],
                         f"{v['steps_per_s']:.3g}", "-"])
        for v in r.get("native", []):
            kernel = v.get("kernel", "scalar")
            rows.append([c, f"native C {kernel}, {v['dtype']}, {v['threads']} thread(s) (d)",
                         v["batch"], f"{v['t_final']:g} s",
                         v["batch"] * v["n_steps"] / v["steps_per_s"], f"{v['steps_per_s']:.3g}",
                         "-O3, no FMA, libm trig" if kernel == "scalar" else
                         "-O3 -march=native, FMA, SIMD lanes, polynomial trig"])
        for k, label in (("native_unavailable", "native C (d)"),
                         ("native_batch_unavailable", "native C batch (d)")):
            if r.get(k):
                rows.append([c, label, "-", "-", "-", "-", r[k]])
        lp = r["loop"]
        rows.append([c, "per-scenario NumPy loop (b)", f"{lp['n']} x 1", f"{lp['t_final']:g} s",
                     lp["wall_s"], f"{lp['steps_per_s']:.3g}", "-"])
        for i, v in enumerate(r["ivp"]):
            rows.append([c, f"solve_ivp {v['method']} (c), scenario {i}", 1,
                         f"{v['t_reached']:.3g} of {res['config']['baselines']['ivp']['t_final']:g} s",
                         v["wall_s"], f"{v['equiv_steps'] / v['wall_s']:.3g}" if v["wall_s"] > 0 else "-",
                         f"nfev {v['nfev']}" + (", capped" if v["capped"] else "")
                         + ("" if v["success"] or v["capped"] else f", {v['message']}")])
    return markdown_table(["controller", "implementation", "batch", "horizon", "wall [s]",
                   "scenario-steps/s (1 ms steps)", "note"], rows) + [""]


def _render_speedups(sp) -> list:
    if not sp:
        return []
    L = ["Speed-up of spacejax (float64) over each baseline:", ""]
    L += markdown_table(["controller", "baseline", "baseline batch", "baseline steps/s", "spacejax batch",
                 "devices", "spacejax steps/s", "speed-up"],
                [[s["controller"], s["baseline"], s["batch"], f"{s['baseline_steps_per_s']:.3g}",
                  s["spacejax_batch"], s["devices"], f"{s['spacejax_steps_per_s']:.3g}",
                  f"{s['speedup']:.3g}x"] for s in sp]) + [""]
    return L


def _render_agreement(bl) -> list:
    rows = []
    for c, r in (bl.get("controllers") or {}).items():
        for lab, a in r.get("agreement", {}).items():
            keys = [k for k in a if k not in ("n", "t_final", "max_momentum_abs", "status_equal")]
            worst = max(keys, key=lambda k: a[k])
            rows.append([c, lab, a["n"], f"{a['t_final']:g} s", a["rms_error"], a["itae_post"],
                         a["chattering"], f"{worst} {_g(a[worst])}", a["max_momentum_abs"],
                         str(a["status_equal"])])
    if not rows:
        return []
    L = ["Agreement with spacejax (max relative difference over scenarios and joints):", ""]
    L += markdown_table(["controller", "baseline", "scenarios", "horizon", "rms_error", "itae_post",
                 "chattering", "worst metric", "max_momentum abs diff", "status equal"], rows) + [""]
    return L


def _render_baselines(res, bl) -> list:
    L = ["## 2. Baselines (same equations and scenarios, float64)", ""]
    if bl.get("onset_scale", 1.0) < 1.0:
        L += [f"Fault onsets and ramps of the sampled scenarios scaled by {bl['onset_scale']:.3g} "
              "(horizon / 30 s) so that the short baseline horizons contain the faults; "
              "rates are per 1 ms scenario-step.", ""]
    if not bl.get("ok", True):
        L += [f"failed: {bl.get('error')}", ""]
    L += _baseline_rows(res, bl)
    L += _render_speedups(res.get("derived", {}).get("speedups", []))
    L += _render_agreement(bl)
    return L


def _gradient_row(g) -> list:
    if "median_s" not in g:
        return [g.get("mode", "?"), "-", "-", "-", "-", "-", "-", "-", "-", "-", g.get("error", "failed")]
    lab = {"forward": "forward rollout only", "reverse": "reverse (value_and_grad)",
           "forward_mode": "forward mode (jvp per gain, = jacfwd)"}[g["mode"]]
    return [lab, g["batch"], f"{g['t_final']:g} s", g["checkpoint"] or "-", g["compile_s"],
            g["median_s"], f"{g['ratio_to_forward']:.2f}x" if "ratio_to_forward" in g
            else ("1x" if g["mode"] == "forward" else "-"),
            f"{g['rss_exec_start_kb'] / 1024:.0f}" if g.get("rss_exec_start_kb") else "-",
            f"{g['hwm_total_kb'] / 1024:.0f}" if g.get("hwm_total_kb") else "-",
            f"{g['hwm_exec_kb'] / 1024:.0f}" if g.get("hwm_exec_kb") else "-",
            f"value {g['value']:.4g}" + (f", |grad| {g['grad_norm']:.3g}"
                                         + ("" if g["grad_finite"] else " NON-FINITE")
                                         if g.get("grad_norm") is not None else "")]


def _gradient_agreement(gr) -> list:
    """Reverse-mode gradients against the forward-mode one, when both were measured."""
    gv = [g for g in gr if g.get("grad") and g["mode"] in ("reverse", "forward_mode")]
    if len({g["mode"] for g in gv}) != 2:
        return []
    import numpy as np

    L = []
    a = np.asarray([g for g in gv if g["mode"] == "forward_mode"][0]["grad"])
    for g in gv:
        if g["mode"] == "reverse" and len(g["grad"]) == a.size:
            d = float(np.max(np.abs(np.asarray(g["grad"]) - a)) / max(np.max(np.abs(a)), 1e-300))
            L += [f"Reverse (checkpoint {g['checkpoint']}) vs forward-mode gradient: max |difference| "
                  f"/ max |gradient| = {d:.2e}.", ""]
    return L


def _render_gradient(gr) -> list:
    L = ["## 3. Gradient of the tuning loss vs the forward rollout (float64, 1 device)", ""]
    desc = sorted({g["loss_description"] for g in gr if g.get("loss_description")})
    if desc:
        L += [f"Loss: {'; '.join(desc)}. Fault onsets scaled into the horizon when it is "
              "shorter than 30 s. Peak RSS is the process high-water mark (VmHWM: JAX "
              "runtime, compilation and buffers); 'during runs' resets it after compiling.", ""]
    if any(g.get("xla") == "xla-default" for g in gr):
        L += ["XLA setting: XLA's default while-loop code (SPACEJAX_XLA_DEFAULTS=1), not "
              "spacejax's small_loops setting (docs/performance.md).", ""]
    L += markdown_table(["mode", "batch", "horizon", "checkpoint", "compile [s]", "median [s]", "vs forward",
                 "RSS after compile [MiB]", "peak RSS [MiB]", "peak RSS during runs [MiB]", "note"],
                [_gradient_row(g) for g in gr]) + [""]
    return L + _gradient_agreement(gr)


def _render_compile(cp) -> list:
    L = ["## 4. Compile time per entry point (fresh process) and recompilation check", ""]
    rows = []
    for r in cp.get("rows", []):
        if "compile_s" not in r:
            rows.append([r["entry"], "-", "-", "-", "-", r.get("error", "failed")])
            continue
        rows.append([r["entry"], r["compile_s"], r["first_call_s"], r["second_call_s"],
                     f"{r['n_compiles_first']} / {r['n_compiles_second']}",
                     ", ".join(r.get("recompiled", [])) or "-"])
    L += markdown_table(["entry point", "compile [s] (trace + lower + XLA)", "1st call [s]",
                 "2nd call, new values [s]", "XLA compilations 1st / 2nd", "recompiled"], rows)
    L += [f"(horizon {cp.get('t_final', '?')} s at dt {cp.get('dt', '?')} s)", ""]
    return L


def _tuning_rows(r) -> list:
    """One row per method of ``tuning.compare_methods``' summary."""
    return [[m, f"{x['median_itae']:.3g}", f"{x['min_itae']:.3g}", f"{x['max_itae']:.3g}",
             f"{x['all_goals_met']}/{x['n']}", f"{x['median_wall_s']:.1f}"]
            for m, x in (r.get("summary") or {}).items()]


def _render_tuning(tu) -> list:
    L = ["## 5. Tuning: the search methods on equal budgets", ""]
    if tu.get("ok") is False and not tu.get("available"):
        return L + [f"failed: {tu.get('error')}", ""]
    if not tu.get("available"):
        return L + [f"not available: {tu.get('reason')}", ""]
    L += [f"{tu['function']}({', '.join(f'{k}={v!r}' for k, v in tu['kwargs'].items())}) in "
          f"{tu['wall_s']:.1f} s (compilation included):", ""]
    r = tu.get("result") if isinstance(tu.get("result"), dict) else {}
    rows = _tuning_rows(r)
    if not rows:
        return L + ["```", json.dumps(tu.get("result"), indent=1)[:3000], "```", ""]
    L += markdown_table(["method", "held-out ITAE ratio, median", "min", "max", "runs meeting all goals",
                 "median search wall [s]"], rows)
    L += ["", f"(budget {r.get('budget')} rollouts per run, seeds {r.get('seeds')}, "
          f"{(r.get('holdout') or {}).get('n')} held-out scenarios; full result in the JSON file)", ""]
    return L


def _render_targets(res) -> list:
    L = []
    d = res.get("derived", {})
    if d.get("targets"):
        L += ["## Targets (2-core CPU)", ""]
        L += markdown_table(["target", "measured", "result", "note"],
                    [[t["target"], t["measured"], t["result"], t["note"]] for t in d["targets"]]) + [""]
    if res.get("errors"):
        L += ["## Errors", ""] + [f"- {e}" for e in res["errors"]] + [""]
    return L


def render(res: dict) -> str:
    """The Markdown report of a result dict (after :func:`derive`)."""
    L = _render_header(res)
    if res.get("throughput") is not None:
        L += _render_throughput(res, res["throughput"])
    if res.get("baselines") is not None:
        L += _render_baselines(res, res["baselines"])
    if res.get("gradient") is not None:
        L += _render_gradient(res["gradient"])
    if res.get("compile") is not None:
        L += _render_compile(res["compile"])
    if res.get("tuning") is not None:
        L += _render_tuning(res["tuning"])
    return "\n".join(L + _render_targets(res))


# --------------------------------------------------------------------------------------
# figure
# --------------------------------------------------------------------------------------

def _series(rows, c, dt_, dev):
    rr = sorted([r for r in rows if r["controller"] == c and r["dtype"] == dt_ and r["devices"] == dev],
                key=lambda r: r["batch"])
    return [r["batch"] for r in rr], [r["steps_per_s"] for r in rr]


def _plot_spacejax(ax, res, tp, c):
    for dt_, dev in sorted({(r["dtype"], r["devices"]) for r in tp if r["controller"] == c}):
        ax.plot(*_series(tp, c, dt_, dev), "o-" if dt_ == "float64" else "s--",
                color=f"C{dev - 1}", alpha=1.0 if dt_ == "float64" else 0.7,
                label=f"spacejax {dt_}, {dev} device{'s' if dev > 1 else ''}")
    old = rows_ok(res.get("throughput") or [], "xla-default")
    for dt_, dev in sorted({(r["dtype"], r["devices"]) for r in old if r["controller"] == c}):
        ax.plot(*_series(old, c, dt_, dev), "x:", color=f"C{dev - 1}",
                alpha=0.45, lw=1, label=f"XLA default {dt_}, {dev} device{'s' if dev > 1 else ''}")


def _plot_baselines(ax, b):
    v = sorted(b["vectorised"], key=lambda x: x["batch"])
    ax.plot([x["batch"] for x in v], [x["steps_per_s"] for x in v], "^:", color="C3",
            label="NumPy vectorised (float64)")
    if b.get("loop"):
        ax.axhline(b["loop"]["steps_per_s"], color="C4", ls="-.", lw=1, label="per-scenario NumPy loop")
    ivp = [r for r in b.get("ivp", []) if r.get("wall_s", 0) > 0 and r.get("equiv_steps", 0) > 0]
    if ivp:
        rate = sum(r["equiv_steps"] for r in ivp) / sum(r["wall_s"] for r in ivp)
        ax.axhline(rate, color="C5", ls=":", lw=1, label=f"solve_ivp {ivp[0]['method']}")


def figure(res: dict, path: Path):
    """Scenario-steps/s vs batch size (log-log), spacejax lines and NumPy baselines."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    tp = rows_ok(res.get("throughput") or [])
    if not tp:
        return None
    ctrls = sorted({r["controller"] for r in tp})
    fig = Figure(figsize=(5.5 * len(ctrls), 4.2), layout="constrained")
    axes = fig.subplots(1, len(ctrls), squeeze=False)[0]
    bl = (res.get("baselines") or {}).get("controllers") or {}
    for ax, c in zip(axes, ctrls):
        _plot_spacejax(ax, res, tp, c)
        if bl.get(c):
            _plot_baselines(ax, bl[c])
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


# --------------------------------------------------------------------------------------
# files
# --------------------------------------------------------------------------------------

def scrub(s: str) -> str:
    """Drop machine-specific absolute paths (tracebacks) from text written to files."""
    for prefix, rep in ((str(ROOT), "."), (sys.prefix, "<python>"), (os.path.expanduser("~"), "~")):
        if prefix and len(prefix) > 1:
            s = s.replace(prefix, rep)
    return s


def jsonable(x):
    """spacejax.io's JSON convention, with machine paths scrubbed from strings."""
    if isinstance(x, str):
        return scrub(x)
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    return to_jsonable(x)
