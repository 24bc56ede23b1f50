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

from spacejax.io import from_jsonable

from ._worker import MARK
from .report import derive, figure, jsonable, render, scrub

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent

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
        # XLA's default while-loop code ("xla-default", SPACEJAX_XLA_DEFAULTS=1): reverse
        # mode compiles ~3x faster so (benchmarks/results/derivative_cost_reverse_*.json);
        # the smoke run checks the harness, not the figures
        gradient=dict(batch=2, t_final=0.02, checkpoints=[10], repeats=1,
                      modes=["forward", "reverse"], xla="xla-default"),
        # no value_and_grad row: the gradient section's reverse rows compile the same
        # program (tuning.loss through benchmarks.common.LossProgram), ~50 s cold each
        compile=dict(t_final=0.02, batch=2, grad_batch=2, checkpoint=10,
                     entries=["trajectory", "chunk"]),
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
#: the compile section's entry points (benchmarks._worker.task_compile; a profile's
#: ``compile["entries"]`` may name fewer)
COMPILE_ENTRIES = ("trajectory", "chunk", "value_and_grad")

# --------------------------------------------------------------------------------------
# subprocess plumbing
# --------------------------------------------------------------------------------------

#: throughput rows: "spacejax" (its XLA setting, spacejax.xla) or "xla-default" (opted out)
XLA_MODES = ("spacejax", "xla-default")
#: throughput rows measured with --compare-fma: FMA-free code (--fma-free, the sweep CLI's
#: default before issue 15), and FMA code with XLA's 256-bit vectors (without the sweep
#: CLI's 512-bit setting, spacejax.xla wide_vectors)
FMA_FREE = "fma-free"
FMA_256 = "fma-256"


def _env(devices: int, xla: str = "spacejax") -> dict:
    env = dict(os.environ)
    env.pop("SPACEJAX_XLA_DEFAULTS", None)
    if xla == "xla-default":
        env["SPACEJAX_XLA_DEFAULTS"] = "1"
    flags = re.sub(r"--xla_force_host_platform_device_count=\S+", "", env.get("XLA_FLAGS", "")).split()
    if xla == FMA_FREE:
        from spacejax.xla import REPRODUCIBLE_FLAG

        flags = [f for f in flags if "xla_cpu_max_isa" not in f] + [REPRODUCIBLE_FLAG]
    if xla == "spacejax":  # the sweep CLI's setting: 512-bit vectors where the CPU has them
        from spacejax.xla import WIDE_VECTOR_FLAG, has_avx512

        if has_avx512() and not any("xla_cpu_prefer_vector_width" in f for f in flags):
            flags.append(WIDE_VECTOR_FLAG)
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
                                                loss=cfg.get("loss", "auto"),
                                                xla=g.get("xla", "spacejax"))))
    if "compile" in sections:
        c = cfg["compile"]
        n_steps = int(round(c["t_final"] / dt))
        for entry in c.get("entries", COMPILE_ENTRIES):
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
    p.add_argument("--compare-fma", action="store_true",
                   help="also measure throughput with FMA-free code (--xla_cpu_max_isa=AVX, the "
                        "sweep CLI's --fma-free) and with FMA code in XLA's 256-bit vectors, "
                        "beside the default rows and the native C references")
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
        from spacejax.xla import cpu_count

        cores = cpu_count()
        bad = [d for d in a.devices if not 1 <= d <= cores]
        if bad:
            raise ValueError(f"--devices {','.join(map(str, a.devices))} is invalid: each count "
                             f"must be in 1 .. {cores} (the cores this process may use; more "
                             f"host devices than cores measure only overhead)")
        cfg["devices"] = a.devices
    if a.batches:
        if any(b < 1 for b in a.batches):
            raise ValueError("--batches must be >= 1")
        cfg["throughput"]["batches"] = a.batches
    if a.t_final is not None:
        if not (math.isfinite(a.t_final) and a.t_final > 0):
            raise ValueError(f"--t-final {a.t_final!r} is invalid: must be a finite number > 0 [s]")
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
        if a.jobs < 1:
            raise ValueError(f"--jobs {a.jobs} is invalid: must be >= 1")
        cfg["jobs"] = a.jobs
    cfg["engine"] = a.engine
    cfg["xla_modes"] = list(XLA_MODES if a.compare_xla else XLA_MODES[:1]) + \
        ([FMA_FREE, FMA_256] if a.compare_fma else [])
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
    md = scrub(render(results))
    results["files"] = {k: p.name for k, p in files.items()
                        if k != "partial" and (k != "png" or results.get("figure"))}
    files["json"].write_text(json.dumps(jsonable(results), indent=1) + "\n")
    files["md"].write_text(md + "\n")
    print(md)
    log(f"wrote {', '.join(str(files[k]) for k in results['files'])}")


def _plan(a):
    """(cfg, sections, output files) from the parsed options; ValueError on bad ones."""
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
    try:  # before any work: an --out that cannot be created or written is refused now
        out.mkdir(parents=True, exist_ok=True)
        probe = out / f".write-test-{os.getpid()}"
        probe.write_text("")
        probe.unlink()
    except OSError as e:
        raise ValueError(f"--out {out}: cannot write there ({e.strerror})") from None
    files["partial"] = out / f"{stem}.partial.jsonl"
    return cfg, sections, files


def _collect(results, sec, dev, task, r):
    """File one worker result ``r`` of ``task`` (section ``sec``) into ``results``."""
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


def measure(cfg, sections, profile, log, partial=None) -> dict:
    """Run the worker tasks of ``sections`` (``cfg["jobs"]`` at once); the result dict.
    ``partial``: a JSON-lines file that gets each task's result as it completes (so an
    interrupted or failed run keeps what it measured)."""
    t0 = time.perf_counter()
    meta = environment(cfg["dtypes"])
    tasks = build_tasks(cfg, sections)
    log(f"benchmarks.run: profile {profile}, {len(tasks)} worker task(s), jobs {cfg['jobs']}")
    results = {"profile": profile, "config": cfg, "sections": sections, "meta": meta, "errors": []}
    timeout = cfg["timeout_s"]
    with cf.ThreadPoolExecutor(max_workers=cfg["jobs"]) as ex:
        futs = [(sec, dev, task, ex.submit(run_task, task, devices=dev, timeout_s=timeout, log=log))
                for sec, dev, task in tasks]
        outs = []
        for sec, dev, task, f in futs:
            outs.append((sec, dev, task, f.result()))
            if partial is not None:  # each result on disk as soon as it is in
                with open(partial, "a") as fh:
                    fh.write(json.dumps(jsonable({"section": sec, "devices": dev, "task": task,
                                                  "result": outs[-1][3]})) + "\n")
    for sec, dev, task, r in outs:
        _collect(results, sec, dev, task, r)
    for sec in sections:
        if sec == "throughput":
            results.setdefault("throughput", [])
        elif sec == "gradient":
            results.setdefault("gradient", [])
        elif sec == "compile":
            results.setdefault("compile", {"rows": []})
    meta["load_avg_end"] = _load()
    results["wall_s"] = time.perf_counter() - t0
    return results


def main(argv=None) -> int:
    a = parser().parse_args(argv)
    try:
        cfg, sections, files = _plan(a)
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
    else:
        results = measure(cfg, sections, a.profile, log, partial=files["partial"])
    _write(results, files, a, log)
    files["partial"].unlink(missing_ok=True)  # the full result is written
    return 0


if __name__ == "__main__":
    sys.exit(main())
