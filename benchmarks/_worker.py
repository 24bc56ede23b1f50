"""Subprocess side of ``python -m benchmarks.run``: one measurement task per process.

Invoked as ``python -m benchmarks._worker '<json task>'``; the parent sets XLA_FLAGS
(host device count) in the environment before JAX is imported here, and reads the last
stdout line, ``@@RESULT@@ <json>``. A fresh process per task also gives clean compile
caches (compile-time rows) and a clean peak-RSS high-water mark (gradient rows).
"""

from __future__ import annotations

import json
import math
import os
import statistics
import sys
import time
import traceback

MARK = "@@RESULT@@"


def _status_kb(field):
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith(field + ":"):
                    return int(line.split()[1])
    except OSError:
        pass
    return None


def _reset_hwm() -> bool:
    """Reset VmHWM to the current RSS (Linux: write 5 to /proc/self/clear_refs)."""
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
        return True
    except OSError:
        return False


def _setup():
    # before JAX starts: spacejax's loop setting, as the CLIs use it (the parent sets the
    # host device count and, for "xla-default" rows, SPACEJAX_XLA_DEFAULTS=1)
    from spacejax import xla

    xla.configure(small_loops=True, reproducible=False)
    import jax

    jax.config.update("jax_enable_x64", True)  # float64 rows; float32 rows pass dtype
    return jax


def _device_info(jax):
    d = jax.local_devices()
    from spacejax import xla

    return {"n_devices": len(d), "platform": d[0].platform, "device_kind": d[0].device_kind,
            "xla_setting": xla.state().get("small_loops", "?")}


# --------------------------------------------------------------------------------------
# tasks
# --------------------------------------------------------------------------------------

def task_throughput(p):
    """Metrics-only rollout throughput for every (controller, dtype, batch)."""
    jax = _setup()
    from . import common as cm

    n_steps = int(round(p["t_final"] / p["dt"]))
    batches = sorted(p["batches"])
    sc_all = cm.sample(p["seed"], max(batches))
    rows = []
    for ctrl_name in p["controllers"]:
        for dtype in p["dtypes"]:
            rate_prev = None
            for n in batches:
                row = {"controller": ctrl_name, "dtype": dtype, "batch": n, "n_steps": n_steps,
                       "t_final": p["t_final"], "dt": p["dt"], "devices": p["devices"]}
                if rate_prev is not None and p.get("budget_s"):
                    pred = n * n_steps / rate_prev * (1 + p["repeats"])
                    if pred > p["budget_s"]:
                        row["skipped"] = (f"predicted {pred:.0f} s for warm-up + {p['repeats']} "
                                          f"repeats > budget {p['budget_s']:g} s")
                        rows.append(row)
                        continue
                try:
                    eng = cm.Engine(cm.head(sc_all, n), cm.make_controller(ctrl_name),
                                    t_final=p["t_final"], dt=p["dt"], dtype=dtype,
                                    devices=p["devices"], kind=p.get("engine", "auto"))
                    m = eng.warm_up()
                    times = cm.time_repeats(eng, p["repeats"])
                    med = statistics.median(times)
                    rate = n * n_steps / med
                    rate_prev = rate
                    st = getattr(m, "status")
                    row.update(engine=eng.kind, compile_s=eng.compile_s,
                               first_call_s=eng.first_call_s, times_s=times, median_s=med,
                               steps_per_s=rate, n_diverged=int((st != 0).sum()),
                               n_devices_used=len(eng.devices))
                except Exception as e:  # keep the other rows
                    row["error"] = f"{type(e).__name__}: {e}"
                rows.append(row)
    return {"rows": rows, **_device_info(jax)}


def task_baselines(p):
    """NumPy baselines (vectorised, per-scenario loop, solve_ivp) on the sampled scenarios,
    and spacejax's metrics for the same scenarios and horizon (agreement)."""
    jax = _setup()
    import numpy as np

    from . import baselines as bl
    from . import common as cm

    dt = p["dt"]
    vb = p["vectorised"]
    n_max = max(max(vb["batches"]), p["loop"]["n"], p["ivp"]["n"], p.get("agree_n", 16))
    T = vb["t_final"]
    # fault onsets and ramps scaled by T / 30 s so that the short baseline horizon sees them
    sc_all = cm.scale_onsets(cm.sample(p["seed"], n_max), T)
    model = cm.model_to_baseline()
    out = {"controllers": {}, "onset_scale": min(1.0, T / 30.0)}
    for ctrl_name in p["controllers"]:
        c = cm.make_controller(ctrl_name)
        cd = cm.controller_to_baseline(c)
        res = {"vectorised": [], "loop": None, "ivp": [], "agreement": {}}
        n_steps = int(round(T / dt))
        # (a) vectorised NumPy
        vec_metrics = None
        for n in sorted(vb["batches"]):
            sc = cm.to_baseline(cm.head(sc_all, n))
            bl.rollout_vectorised(bl.take(sc, np.arange(min(n, 2))), cd, model, t_final=10 * dt, dt=dt)
            times, m = [], None
            for _ in range(max(1, vb["repeats"])):
                t0 = time.perf_counter()
                m = bl.rollout_vectorised(sc, cd, model, t_final=T, dt=dt)
                times.append(time.perf_counter() - t0)
            med = statistics.median(times)
            res["vectorised"].append({"batch": n, "t_final": T, "n_steps": n_steps, "times_s": times,
                                      "median_s": med, "steps_per_s": n * n_steps / med})
            vec_metrics = (n, m)
        # (d) native C reference (benchmarks/native.py), same batches, 1 thread and one per
        # core, float64 and float32, the scalar kernel and (when it builds) the SIMD batch
        # kernel; skipped with the reason when no C compiler is found
        from . import native

        res["native"] = []
        if not native.available("float64"):
            res["native_unavailable"] = native.unavailable_reason("float64")
        kernels = ["scalar"]
        if native.available("float64", "batch"):
            kernels.append("batch")
        elif native.available("float64"):
            res["native_batch_unavailable"] = native.unavailable_reason("float64", "batch")
        for n in sorted(vb["batches"]) if native.available("float64") else []:
            sc = cm.to_baseline(cm.head(sc_all, n))
            for kernel in kernels:
                for dtype in ("float64", "float32"):
                    for threads in sorted({1, os.cpu_count() or 1}):
                        rate = native.time_native(sc, cd, model, t_final=T, dt=dt,
                                                  threads=threads, dtype=dtype,
                                                  repeats=max(1, vb["repeats"]), kernel=kernel)
                        res["native"].append({"batch": n, "t_final": T, "n_steps": n_steps,
                                              "dtype": dtype, "threads": threads,
                                              "kernel": kernel, "steps_per_s": rate})
            native_m = native.rollout_native(sc, cd, model, t_final=T, dt=dt)
            if "batch" in kernels:
                native_b = native.rollout_native(sc, cd, model, t_final=T, dt=dt, kernel="batch")
        # (b) per-scenario loop: the first scenarios, same horizon
        n_loop = p["loop"]["n"]
        sc = cm.to_baseline(cm.head(sc_all, n_loop))
        bl.rollout_loop(bl.take(sc, [0]), cd, model, t_final=5 * dt, dt=dt)
        times = []
        for _ in range(max(1, p["loop"].get("repeats", vb["repeats"]))):
            t0 = time.perf_counter()
            loop_m = bl.rollout_loop(sc, cd, model, t_final=T, dt=dt)
            times.append(time.perf_counter() - t0)
        wall = statistics.median(times)
        res["loop"] = {"n": n_loop, "t_final": T, "n_steps": n_steps, "wall_s": wall, "times_s": times,
                       "s_per_scenario_step": wall / (n_loop * n_steps),
                       "steps_per_s": n_loop * n_steps / wall}
        # spacejax (float64, same engine as the throughput rows) on the first scenarios
        n_vec, vec_m = vec_metrics
        n_ag = max(1, min(p.get("agree_n", 16), n_vec))
        n_ref = max(n_ag, n_loop)
        eng = cm.Engine(cm.head(sc_all, n_ref), c, t_final=T, dt=dt, dtype="float64", devices=1,
                        kind=p.get("engine", "auto"))
        ref_all = cm.metrics_dict(eng.warm_up())
        checks = [("vectorised", vec_m, n_ag), ("loop", loop_m, n_loop)]
        if res["native"]:
            checks.append(("native", native_m, min(n_ag, len(native_m["status"]))))
            if any(v.get("kernel") == "batch" for v in res["native"]):
                checks.append(("native batch", native_b, min(n_ag, len(native_b["status"]))))
        for label, m_np, n in checks:
            ref = {k: v[:n] for k, v in ref_all.items()}
            got = {k: np.asarray(v)[:n] for k, v in m_np.items()}
            agree = {k: cm.rel_diff(got[k], ref[k]) for k in bl.METRIC_FIELDS
                     if k not in ("max_momentum", "status", "t_fail")}
            agree["max_momentum_abs"] = float(np.max(np.abs(got["max_momentum"] - ref["max_momentum"])))
            agree["status_equal"] = bool(np.array_equal(got["status"], ref["status"]))
            agree["n"], agree["t_final"] = n, T
            res["agreement"][label] = agree
        # (c) solve_ivp per scenario
        ip = p["ivp"]
        sc = cm.to_baseline(cm.head(sc_all, ip["n"]))
        for i in range(ip["n"]):
            r = bl.solve_ivp_scenario(sc, i, cd, model, t_final=ip["t_final"], method=ip["method"],
                                      rtol=ip["rtol"], atol=ip["atol"], time_cap=ip["time_cap"],
                                      dt_metrics=dt)
            eq_steps = r["t_reached"] / dt
            r["equiv_steps"] = eq_steps
            r["s_per_scenario_step"] = r["wall_s"] / eq_steps if eq_steps > 0 else math.inf
            r["rms_error"] = [float(x) for x in r["rms_error"]]
            res["ivp"].append(r)
        out["controllers"][ctrl_name] = res
    return {**out, **_device_info(jax)}


def task_grad(p):
    """Time and peak RSS of one loss evaluation mode at one size."""
    rss_start = _status_kb("VmRSS")
    jax = _setup()
    import jax.numpy as jnp
    import numpy as np

    from . import common as cm

    dtype = jnp.dtype(p.get("dtype", "float64"))
    scen = cm.scale_onsets(cm.sample(p["seed"], p["batch"]), p["t_final"])
    mode = p["mode"]
    ck = p.get("checkpoint") if mode == "reverse" else None
    prog = cm.LossProgram(scen, mode=mode, t_final=p["t_final"], dt=p["dt"], checkpoint=ck,
                          dtype=dtype, source=p.get("loss", "auto"))
    args0 = prog.args(0.0)
    rss_ready = _status_kb("VmRSS")
    t0 = time.perf_counter()
    compiled = prog.fn.lower(*args0).compile()
    compile_s = time.perf_counter() - t0
    hwm_compile = _status_kb("VmHWM")
    reset = _reset_hwm()
    rss_exec0 = _status_kb("VmRSS")
    out = jax.block_until_ready(compiled(*args0))  # warm-up
    times = []
    inputs = [jax.block_until_ready(prog.args(0.01 * (r + 1))) for r in range(max(1, p["repeats"]))]
    for a in inputs:
        t0 = time.perf_counter()
        out = jax.block_until_ready(compiled(*a))
        times.append(time.perf_counter() - t0)
    hwm_exec = _status_kb("VmHWM")
    hwm_total = max(x for x in (hwm_compile, hwm_exec) if x is not None) if hwm_exec else hwm_compile
    value, grad = prog.summary(out)
    return {"mode": mode, "batch": p["batch"], "t_final": p["t_final"], "dt": p["dt"],
            "n_steps": int(round(p["t_final"] / p["dt"])), "checkpoint": ck, "dtype": dtype.name,
            "compile_s": compile_s, "times_s": times, "median_s": statistics.median(times),
            "value": value, "grad": None if grad is None else [float(x) for x in grad],
            "grad_norm": None if grad is None else float(np.linalg.norm(grad)),
            "grad_finite": None if grad is None else bool(np.all(np.isfinite(grad))),
            "loss": prog.source, "loss_description": prog.description, "n_params": prog.n_params,
            "rss_start_kb": rss_start, "rss_ready_kb": rss_ready, "rss_exec_start_kb": rss_exec0,
            "hwm_compile_kb": hwm_compile, "hwm_exec_kb": hwm_exec if reset else None,
            "hwm_total_kb": hwm_total, "hwm_reset": reset, **_device_info(jax)}


def task_compile(p):
    """Compile time of one public entry point (``p["entry"]``) in this fresh process, and
    the XLA compilations a second call with new values (same shapes) triggers."""
    jax = _setup()
    import dataclasses

    from spacejax import paper_fault, paper_robot, simulate, smftc, step_fault

    from . import common as cm

    T, dt, entry = p["t_final"], p["dt"], p["entry"]
    robot = paper_robot()
    kind = p.get("engine", "auto")
    if entry == "trajectory":
        dec = next(d for d in (10, 5, 4, 2, 1) if int(round(T / dt)) % d == 0)
        name = f"simulate (trajectory, decimate {dec})"
        first = lambda: simulate(robot, smftc(), paper_fault(), t_final=T, dt=dt, decimate=dec)
        second = lambda: simulate(dataclasses.replace(robot, m2=3.3), smftc(lam_hat0=(0.5, 0.8)),
                                  step_fault((8.0, 12.0), (0.4, 0.7)), t_final=T, dt=dt, decimate=dec)
    elif entry == "chunk":
        n = p["batch"]
        s1 = cm.sample(p["seed"], n)
        s2 = cm.sample(p["seed"] + 1, n)
        ctrl = cm.make_controller("smftc")
        eng = lambda s: cm.Engine(s, ctrl, t_final=T, dt=dt, dtype="float64", devices=1, kind=kind)()
        uses_sweep = kind != "vmap"
        name = f"metrics-only chunk ({'run_sweep' if uses_sweep else 'jit(vmap(simulate))'}, batch {n})"
        first, second = (lambda: eng(s1)), (lambda: eng(s2))
    elif entry == "value_and_grad":
        ng = p["grad_batch"]
        sg = cm.scale_onsets(cm.sample(p["seed"], ng), T)
        prog = cm.LossProgram(sg, mode="reverse", t_final=T, dt=dt, checkpoint=p.get("checkpoint"),
                              source=p.get("loss", "auto"))
        a0, a1 = prog.args(0.0), jax.block_until_ready(prog.args(0.05))  # new values, made
        name = (f"value_and_grad step ({prog.source}, batch {ng}, "  # outside the counted calls
                f"checkpoint {p.get('checkpoint')})")
        first, second = (lambda: prog.fn(*a0)), (lambda: prog.fn(*a1))
    else:
        raise ValueError(f"entry {entry!r}")
    row = {"entry": name}
    with cm.CompileCounter() as c1:
        t0 = time.perf_counter()
        jax.block_until_ready(first())
        row["first_call_s"] = time.perf_counter() - t0
    with cm.CompileCounter() as c2:
        t0 = time.perf_counter()
        jax.block_until_ready(second())
        row["second_call_s"] = time.perf_counter() - t0
    row.update(compile_s=c1.seconds, n_compiles_first=c1.n_backend,
               n_compiles_second=c2.n_backend, recompiled=sorted(set(c2.names)))
    return {"row": row, "t_final": T, "dt": dt, **_device_info(jax)}


def task_tuning(p):
    """CMA-ES vs gradient descent: ``tuning.compare_methods`` with the task's "kwargs"."""
    import tuning

    _setup()
    kw = dict(p.get("kwargs", {}))
    t0 = time.perf_counter()
    res = tuning.compare_methods(**kw)
    return {"available": True, "function": "tuning.compare_methods", "kwargs": kw,
            "wall_s": time.perf_counter() - t0, "result": _plain(res)}


def _plain(x, depth=0):
    """JSON-able copy of a result (dicts, sequences, numbers, dataclasses, NamedTuples)."""
    import dataclasses

    if depth > 6:
        return str(x)
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        x = {f.name: getattr(x, f.name) for f in dataclasses.fields(x)}
    elif hasattr(x, "_asdict"):
        x = x._asdict()
    if isinstance(x, dict):
        return {str(k): _plain(v, depth + 1) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v, depth + 1) for v in x][:1000]
    try:
        import numpy as np

        a = np.asarray(x)
        if a.dtype.kind in "biuf":
            return a.item() if a.ndim == 0 else a.ravel()[:1000].tolist()
    except Exception:
        pass
    return x if isinstance(x, (str, int, float, bool, type(None))) else str(x)


TASKS = {"throughput": task_throughput, "tuning": task_tuning, "baselines": task_baselines, "grad": task_grad,
         "compile": task_compile}


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    task = json.loads(argv[0])
    try:
        result = {"ok": True, **TASKS[task["task"]](task)}
    except Exception as e:
        result = {"ok": False, "error": f"{type(e).__name__}: {e}",
                  "traceback": traceback.format_exc(limit=8)}
    sys.stdout.flush()
    print(MARK + " " + json.dumps(result, default=_json_default), flush=True)
    return 0


def _json_default(x):
    try:
        import numpy as np

        if isinstance(x, np.generic):
            return x.item()
        if isinstance(x, np.ndarray):
            return x.tolist()
    except ImportError:
        pass
    return str(x)


if __name__ == "__main__":
    sys.exit(main())
