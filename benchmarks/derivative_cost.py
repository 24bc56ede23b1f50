"""Cost of one derivative of the tuner's objective, per estimator (issue 27, part 4).

    python -m benchmarks.derivative_cost --out FILE.json [--n 64] [--compile-cache DIR]

For one gradient on ``--n`` training scenarios (``tuning.config`` defaults: the training
distribution, 30 s at dt 1e-3, float32 rollouts; theta = the paper's gains, as
``python -m tuning.gradcheck --at paper``), every estimator is measured in a fresh process
(no compilation shared with another estimator), twice: once with an empty JAX persistent
compile cache folder ("cold") and once more, in another fresh process, with the same
folder ("warm"). Per process: the first call (tracing + compilation + one run), then
steady-state calls of the same gradient (up to ``--repeats``, stopping once they add up
to ``--steady-s`` seconds; at least one); compile seconds = first call - median
steady-state call; peak RSS = ``VmHWM`` of the process at the end.

Estimators (:data:`ESTIMATORS`):

* ``value``: the true-sign batch values only (``tuning.engine.population_metrics``, one
  rollout per scenario): the baseline of "rollouts per scenario";
* ``tanh``: the true-sign values and the forward-mode Jacobian of the tanh-sign rollout
  over the 8 theta entries (``tuning.engine.population_grads``), reduced to the slopes of
  the tuner's batch statistics as ``tuning.gradcheck`` does (nominal cost
  ``tuning.search.GRAD_COST`` rollouts);
* ``smooth``: antithetic Gaussian smoothing of the true-sign statistics, ``--directions``
  pairs (default 16: 32 value rollouts per scenario), as ``tuning.gradcheck``;
* ``mixed``: ``tanh`` for the ITAE slope, ``smooth`` for the others (GRAD_COST + 32);
* ``fd``: central differences of the true-sign statistics along the 7 searched entries
  (14 value rollouts per scenario; the gradient tuner's ``--grad-estimator fd``);
* ``reverse``: true-sign values plus one ``jax.vjp`` of the tanh-sign rollout's
  per-scenario terms through ``spacejax.simulate``, pulled back with the cotangent of the
  batch-mean ITAE (a scalar objective; any other cotangent, e.g. the tuner's augmented
  Lagrangian weights, costs the same VJP), no rematerialisation: every step's residuals
  are kept for the backward pass;
* ``reverse-checkpoint``: the same with ``simulate(checkpoint=K)`` (``jax.checkpoint`` on
  blocks of ``--checkpoint`` K steps of the scan: memory ~ n_steps / K carries, each block
  recomputed once in the backward pass).

"Rollouts per scenario" is reported two ways: the nominal count the tuner's budget uses
and the measured wall-clock ratio of the estimator's steady-state call to ``value``'s
(both on the same ``--n`` scenarios, in the same run). The JSON also holds the
jax.monitoring compile events (tracing, lowering, XLA compile seconds, persistent-cache
hits and misses) of every process and the load average before and after it: on a shared
machine the ratios are only as good as the load was steady.

Bad input (``--n`` < 1, an unknown estimator, a --checkpoint that does not divide the
number of steps, a non-empty --compile-cache folder, ...) gets one line and exit 2.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from spacejax.cli.common import command

from ._worker import _status_kb  # /proc/self/status fields, as the benchmark workers read them

PROG = "python -m benchmarks.derivative_cost"
ESTIMATORS = ("value", "tanh", "smooth", "mixed", "fd", "reverse", "reverse-checkpoint")
MARK = "@@RESULT@@"
ROOT = Path(__file__).resolve().parent.parent
#: theta's paper point and the gate's first draw seed (tuning.gradcheck.GateSettings.seed)
SEED = 4242
_CACHE_ENV = ("JAX_COMPILATION_CACHE_DIR", "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS")


# --------------------------------------------------------------------------------------
# worker: one estimator, one process
# --------------------------------------------------------------------------------------

class _Events:
    """jax.monitoring compile durations and persistent-cache events while the worker runs."""

    DURATIONS = {"/jax/core/compile/jaxpr_trace_duration": "trace_s",
                 "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower_s",
                 "/jax/core/compile/backend_compile_duration": "xla_compile_s"}
    COUNTS = {"/jax/compilation_cache/cache_hits": "cache_hits",
              "/jax/compilation_cache/cache_misses": "cache_misses"}

    def __init__(self, jax):
        self.d = {v: 0.0 for v in self.DURATIONS.values()}
        self.d.update({v: 0 for v in self.COUNTS.values()})
        self.d["n_xla_compiles"] = 0
        jax.monitoring.register_event_duration_secs_listener(self._dur)
        jax.monitoring.register_event_listener(self._count)

    def _dur(self, event, duration, **kw):
        k = self.DURATIONS.get(event)
        if k:
            self.d[k] += float(duration)
            if k == "xla_compile_s":
                self.d["n_xla_compiles"] += 1

    def _count(self, event, **kw):
        k = self.COUNTS.get(event)
        if k:
            self.d[k] += 1

    def snapshot(self):
        return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in self.d.items()}


def tune_config(t_final, dt):
    """tuning.config defaults at this horizon (the gate's scaled training distribution; the
    start check's horizon cut to t_final when shorter)."""
    from tuning.config import TuneConfig
    from tuning.gradcheck import scaled_dist

    t_final, dt = float(t_final), float(dt)
    c = TuneConfig(t_final=t_final, dt=dt, dist=scaled_dist(t_final),
                   start_horizon=min(TuneConfig.start_horizon, t_final))
    c.validate()
    return c


def _reverse_program(settings, checkpoint):
    """jit(values, terms, d<cotangent, terms>/d theta): true-sign terms (N, 6) and one VJP
    of the tanh-sign rollout's terms (N, 6) with respect to theta (8,)."""
    import jax
    import jax.numpy as jnp

    import spacejax as sj
    from tuning.engine import _terms
    from tuning.params import to_gains

    nominal = jax.tree_util.tree_map(lambda a: jnp.asarray(a, settings.dtype), sj.paper_robot())

    def terms(sign, ck):
        def run(theta, delta, robot, fault, reference, x0, lam_hat0, v0):
            ctrl = sj.smftc(to_gains(theta, delta), lam_hat0=lam_hat0, v0=v0, sign=sign,
                            sign_width=settings.width, lam_bounds=settings.lam_bounds)
            m = sj.simulate(robot, ctrl, fault, reference, t_final=settings.t_final,
                            dt=settings.dt, x0=x0, model=nominal, metrics_only=True,
                            dtype=settings.dtype, checkpoint=ck)
            return _terms(m)

        return jax.vmap(run, in_axes=(None, None, 0, 0, 0, 0, 0, 0))

    hard, soft = terms("hard", None), terms("tanh", checkpoint)

    def fn(theta, delta, ct, *sc):
        val = hard(theta, delta, *sc)
        out, pull = jax.vjp(lambda th: soft(th, delta, *sc), theta)
        (g,) = pull(ct)
        return val, out, g

    return jax.jit(fn)


def worker(p: dict) -> dict:
    """Measure one estimator in this (fresh) process; ``p``: the task (see :func:`_task`)."""
    t_start = time.perf_counter()
    from spacejax import xla

    xla.configure(small_loops=True, reproducible=False)  # the tuner CLI's setting
    cache = xla.use_compile_cache(p["cache_dir"])
    import jax

    jax.config.update("jax_enable_x64", True)  # as the tuner CLI; rollouts are float32
    import jax.numpy as jnp
    import numpy as np

    from tuning import gradcheck as gc
    from tuning.engine import RolloutSettings, _flat_args, population_grads, population_metrics
    from tuning.search import GRAD_COST
    from tuning.tuner import sample_batch

    ev = _Events(jax)
    est = p["estimator"]
    theta, delta, _ = gc.point("paper")
    settings = RolloutSettings(t_final=float(p["t_final"]), dt=float(p["dt"]), dtype=p["dtype"])
    cfg = tune_config(p["t_final"], p["dt"])
    goals = cfg.goals_()
    batch = sample_batch(cfg, p["seed"], p["n"])
    gs = gc.GateSettings(estimator=est if est in ("smooth", "fd") else "mixed", n=max(p["n"], 4),
                         directions=p["directions"], sigma=p["sigma"], t_final=p["t_final"],
                         dt=p["dt"], dtype=p["dtype"])
    rng = np.random.default_rng(p["seed"])
    jnp.zeros(()).block_until_ready()  # the backend starts before the clock
    info = {"itae_gradient": None}

    if est == "value":
        nominal = 1.0

        def call():
            population_metrics(theta[None], batch, delta, settings)
    elif est in ("tanh", "smooth", "mixed", "fd"):
        nominal = {"tanh": GRAD_COST, "smooth": 2 * p["directions"],
                   "mixed": GRAD_COST + 2 * p["directions"], "fd": 2 * len(gc.SEARCHED)}[est]

        def call():
            gc._estimate(est, theta, batch, delta, settings, goals, gs, rng, None)

        if est == "tanh":  # the batch-mean ITAE slope of the same Jacobians, to check reverse
            def call():
                val, jac = population_grads(theta[None], batch, delta, settings)
                gc.pathwise_grads(val[0], jac[0], goals)
                info["itae_gradient"] = [float(x) for x in jac[0][:, 0].mean(axis=0)]
    else:
        nominal = None
        ck = p["checkpoint"] if est == "reverse-checkpoint" else None
        fn = _reverse_program(settings, ck)
        dt_ = np.dtype(p["dtype"])
        th, sc = _flat_args(theta[None], batch, dt_)
        ct = np.zeros((p["n"], 6), dt_)
        ct[:, 0] = 1.0 / p["n"]  # d(batch-mean ITAE)

        def call():
            val, out, g = fn(th[0], np.asarray(delta, dt_), ct, *sc)
            g = np.asarray(jax.block_until_ready(g), float)
            info["itae_gradient"] = [float(x) for x in g]

    rss_before = _status_kb("VmRSS")
    t0 = time.perf_counter()
    call()
    first = time.perf_counter() - t0
    events_first = ev.snapshot()
    steady = []
    while len(steady) < p["repeats"] and (not steady or sum(steady) < p["steady_s"]):
        t0 = time.perf_counter()
        call()
        steady.append(time.perf_counter() - t0)
    med = statistics.median(steady)
    return {"estimator": est, "cache_dir_entries_before": p["cache_entries_before"],
            "compile_cache": cache, "first_call_s": first, "steady_s": steady,
            "steady_median_s": med, "compile_s": first - med,
            "nominal_rollouts_per_scenario": nominal,
            "checkpoint": p["checkpoint"] if est == "reverse-checkpoint" else None,
            "rss_before_first_call_mb": (rss_before or 0) / 1024,
            "peak_rss_mb": (_status_kb("VmHWM") or 0) / 1024,
            "events_first_call": events_first, "events_total": ev.snapshot(),
            "itae_gradient": info["itae_gradient"],
            "process_wall_s": time.perf_counter() - t_start,
            "devices": [str(d) for d in jax.local_devices()]}


# --------------------------------------------------------------------------------------
# parent: one fresh process per (estimator, cache state)
# --------------------------------------------------------------------------------------

def _load():
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:  # pragma: no cover
        return None


def environment() -> dict:
    """benchmarks.run's record of the machine and versions (no dtypes), plus the niceness."""
    from .run import environment as machine

    info = machine(dtypes=())
    del info["dtypes"], info["load_avg_start"]  # the run records its own load at the start
    info["niceness"] = os.nice(0)
    return info


def _entries(folder) -> int:
    n = 0
    for _, _, files in os.walk(folder):
        n += len(files)
    return n


def _rss_kb(pid):
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        pass
    return 0


def _spawn(task: dict, timeout: float, max_rss_gb: float) -> dict:
    """Run one worker; it is killed past ``timeout`` seconds or ``max_rss_gb`` GB of RSS
    (the machine is shared: a reverse pass without rematerialisation keeps every step)."""
    env = {k: v for k, v in os.environ.items() if k not in _CACHE_ENV}
    cmd = [sys.executable, "-m", "benchmarks.derivative_cost", "--worker", json.dumps(task)]
    load0 = _load()
    t0 = time.perf_counter()
    fail = lambda msg: {"estimator": task["estimator"], "error": msg, "load_avg_before": load0,
                        "load_avg_after": _load()}
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        proc = subprocess.Popen(cmd, cwd=str(ROOT), env=env, stdout=out, stderr=err, text=True)
        peak, why = 0, None
        while proc.poll() is None:
            peak = max(peak, _rss_kb(proc.pid))
            if peak > max_rss_gb * 2 ** 20:
                why = f"killed: RSS above --max-rss-gb {max_rss_gb:g} GB"
            elif time.perf_counter() - t0 > timeout:
                why = f"killed: timed out after {timeout:g} s"
            if why:
                proc.kill()
                proc.wait()
                return fail(f"{why} ({time.perf_counter() - t0:.0f} s, RSS seen "
                            f"{peak / 2 ** 20:.2f} GB)")
            time.sleep(0.2)
        wall = time.perf_counter() - t0
        out.seek(0)
        err.seek(0)
        stdout, stderr = out.read(), err.read()
    lines = [ln for ln in stdout.splitlines() if ln.startswith(MARK)]
    if proc.returncode != 0 or not lines:
        tail = " | ".join((stderr or stdout).strip().splitlines()[-3:])
        return fail(f"exit {proc.returncode}: {tail}")
    res = json.loads(lines[-1][len(MARK):])
    res.update(load_avg_before=load0, load_avg_after=_load(), subprocess_wall_s=wall)
    return res


def summarise(rows: list) -> list:
    """Per estimator: compile seconds cold and warm, steady-state seconds (median over the
    steady calls of both processes), rollouts per scenario (wall-clock ratio to value's
    steady state and nominal), peak RSS."""
    ok = [r for r in rows if "error" not in r]
    by = {}
    for r in ok:
        by.setdefault(r["estimator"], {})[r["cache"]] = r
    base = None
    if "value" in by:
        base = statistics.median([s for r in by["value"].values() for s in r["steady_s"]])
    out = []
    for est in ESTIMATORS:
        if est not in by:
            if any(r["estimator"] == est for r in rows):
                out.append({"estimator": est, "error": "; ".join(
                    f"{r.get('cache', '?')}: {r['error']}" for r in rows
                    if r["estimator"] == est and "error" in r)})
            continue
        rs = by[est]
        steady = statistics.median([s for r in rs.values() for s in r["steady_s"]])
        any_r = next(iter(rs.values()))
        out.append({
            "estimator": est,
            "steady_s": steady,
            "compile_s_cold": rs["cold"]["compile_s"] if "cold" in rs else None,
            "compile_s_warm": rs["warm"]["compile_s"] if "warm" in rs else None,
            "first_call_s_cold": rs["cold"]["first_call_s"] if "cold" in rs else None,
            "first_call_s_warm": rs["warm"]["first_call_s"] if "warm" in rs else None,
            "xla_compile_s_cold": rs["cold"]["events_total"]["xla_compile_s"] if "cold" in rs else None,
            "xla_compile_s_warm": rs["warm"]["events_total"]["xla_compile_s"] if "warm" in rs else None,
            "cache_hits_warm": rs["warm"]["events_total"]["cache_hits"] if "warm" in rs else None,
            "rollouts_per_scenario_measured": (steady / base) if base else None,
            "rollouts_per_scenario_nominal": any_r["nominal_rollouts_per_scenario"],
            "peak_rss_mb": max(r["peak_rss_mb"] for r in rs.values()),
            "checkpoint": any_r.get("checkpoint"),
        })
    return out


def markdown(doc: dict) -> str:
    s = doc["settings"]
    t = (f"{s['n']} scenarios, {s['t_final']:g} s at dt {s['dt']:g}, {s['dtype']}, the "
         f"paper's gains; load average {doc['load_avg_start']} -> {doc['load_avg_end']}\n\n")
    t += ("| estimator | rollouts / scenario: nominal | measured (wall / value) | steady s per "
          "gradient | compile s, empty cache | compile s, warm cache | peak RSS MB |\n")
    t += "|---" * 7 + "|\n"
    f = lambda x, d=3: "-" if x is None else f"{x:.{d}g}"
    for r in doc["summary"]:
        if "error" in r:
            t += f"| {r['estimator']} | {r['error']} |||||\n"
            continue
        name = r["estimator"] + (f" (K = {r['checkpoint']})" if r.get("checkpoint") else "")
        t += (f"| {name} | {f(r['rollouts_per_scenario_nominal'])} | "
              f"{f(r['rollouts_per_scenario_measured'])} | {f(r['steady_s'])} | "
              f"{f(r['compile_s_cold'])} | {f(r['compile_s_warm'])} | {f(r['peak_rss_mb'], 4)} |\n")
    return t


def _csv(text):
    return [x.strip() for x in str(text).split(",") if x.strip()]


def parser():
    import argparse

    from spacejax.cli.common import Parser

    p = Parser(prog=PROG, description="cost of one derivative of the tuner's objective per "
               "estimator: rollouts per gradient, compile time (empty and warm compile cache), "
               "peak RSS")
    p.add_argument("--out", metavar="FILE.json", help="where the JSON goes (required)")
    p.add_argument("--n", type=int, default=64, help="training scenarios (default 64)")
    p.add_argument("--compile-cache", metavar="DIR", default=None,
                   help="an empty (or new) folder for the compile caches, one subfolder per "
                        "estimator, kept afterwards (default: a temporary folder, removed)")
    p.add_argument("--estimators", default=",".join(ESTIMATORS),
                   help=f"comma-separated among {', '.join(ESTIMATORS)} (default all)")
    p.add_argument("--warm", default=None, metavar="LIST",
                   help="the estimators also measured in a second process with the filled "
                        "cache, comma-separated among --estimators, or 'none' (default: all)")
    p.add_argument("--t-final", type=float, default=30.0, help="horizon [s] (default 30)")
    p.add_argument("--dt", type=float, default=1e-3, help="step [s] (default 1e-3)")
    p.add_argument("--dtype", default="float32", help="rollouts (default float32, the tuner's)")
    p.add_argument("--directions", type=int, default=16,
                   help="smoothing direction pairs (default 16, as tuning.gradcheck)")
    p.add_argument("--sigma", type=float, default=0.1, help="smoothing scale (default 0.1)")
    p.add_argument("--checkpoint", type=int, default=100,
                   help="steps per rematerialised block of reverse-checkpoint (default 100)")
    p.add_argument("--repeats", type=int, default=3,
                   help="at most this many steady-state calls per process (default 3)")
    p.add_argument("--steady-s", type=float, default=20.0,
                   help="stop the steady-state calls once they add up to this (default 20 s)")
    p.add_argument("--timeout", type=float, default=1200.0,
                   help="seconds per worker process (default 1200)")
    p.add_argument("--max-rss-gb", type=float, default=10.0,
                   help="kill a worker whose RSS passes this (default 10 GB; shared machine)")
    p.add_argument("--seed", type=int, default=SEED, help=f"scenario seed (default {SEED})")
    p.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    return p


def _validate(a) -> list:
    from spacejax.cli.common import check_out_file
    from spacejax.rollout import n_steps_for

    if a.out is None:
        raise ValueError("--out FILE.json is required")
    check_out_file(a.out)
    names = _csv(a.estimators)
    bad = [x for x in names if x not in ESTIMATORS]
    if bad or not names or len(set(names)) != len(names):
        raise ValueError(f"--estimators {a.estimators!r} is invalid: must be among "
                         f"{', '.join(ESTIMATORS)}, comma-separated, each once")
    if a.warm is not None and a.warm != "none":
        warm = _csv(a.warm)
        if not warm or any(x not in names for x in warm) or len(set(warm)) != len(warm):
            raise ValueError(f"--warm {a.warm!r} is invalid: must be 'none' or among the "
                             f"--estimators ({', '.join(names)}), comma-separated, each once")
    for flag, v, lo in (("--n", a.n, 1), ("--directions", a.directions, 1),
                        ("--checkpoint", a.checkpoint, 1), ("--repeats", a.repeats, 1)):
        if v < lo:
            raise ValueError(f"{flag} {v} is invalid: must be an integer >= {lo}")
    for flag, v in (("--t-final", a.t_final), ("--dt", a.dt), ("--steady-s", a.steady_s),
                    ("--timeout", a.timeout), ("--sigma", a.sigma),
                    ("--max-rss-gb", a.max_rss_gb)):
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"{flag} {v!r} is invalid: must be a finite number > 0")
    try:
        n_steps = n_steps_for(a.t_final, a.dt)
    except ValueError as e:
        raise ValueError(f"--t-final {a.t_final!r} / --dt {a.dt!r}: {e}") from None
    if a.dtype not in ("float32", "float64"):
        raise ValueError(f"--dtype {a.dtype!r} is invalid: must be float32 or float64")
    if "reverse-checkpoint" in names and n_steps % a.checkpoint:
        raise ValueError(f"--checkpoint {a.checkpoint} is invalid: must divide the number of "
                         f"steps ({n_steps})")
    try:
        tune_config(a.t_final, a.dt)
    except ValueError as e:
        raise ValueError(f"--t-final {a.t_final!r} / --dt {a.dt!r}: {e}") from None
    if a.compile_cache is not None:
        d = os.path.abspath(a.compile_cache)
        if os.path.exists(d) and (not os.path.isdir(d) or os.listdir(d)):
            raise ValueError(f"--compile-cache {a.compile_cache}: must be a new or empty folder "
                             f"(the first process of each estimator must find no cache)")
    return names


def _run(argv) -> int:
    a = parser().parse_args(argv)
    if a.worker is not None:
        res = worker(json.loads(a.worker))
        print(MARK + json.dumps(res), flush=True)
        return 0
    names = _validate(a)
    warm = names if a.warm is None else [] if a.warm == "none" else _csv(a.warm)
    tmp = None
    if a.compile_cache is None:
        tmp = root = tempfile.mkdtemp(prefix="derivative-cost-cache-")
    else:
        root = os.path.abspath(a.compile_cache)
        os.makedirs(root, exist_ok=True)
    log = lambda m: print(m, file=sys.stderr, flush=True)
    t_all = time.perf_counter()
    env = environment()
    load_start = _load()
    settings = {"n": a.n, "t_final": a.t_final, "dt": a.dt, "dtype": a.dtype,
                "directions": a.directions, "sigma": a.sigma, "checkpoint": a.checkpoint,
                "repeats": a.repeats, "steady_s": a.steady_s, "seed": a.seed, "theta": "paper",
                "estimators": names, "warm": warm}
    rows = []
    try:
        for est in names:
            cache = os.path.join(root, est)
            os.makedirs(cache, exist_ok=True)
            for state in ("cold", "warm") if est in warm else ("cold",):
                task = dict(estimator=est, cache_dir=cache, cache_entries_before=_entries(cache),
                            **{k: v for k, v in settings.items()
                               if k not in ("theta", "estimators", "warm")})
                log(f"{est} ({state} cache, {task['cache_entries_before']} entries) ...")
                r = _spawn(task, a.timeout, a.max_rss_gb)
                r["cache"] = state
                rows.append(r)
                if "error" in r:
                    log(f"  {r['error']}")
                else:
                    log(f"  first call {r['first_call_s']:.2f} s, steady "
                        f"{r['steady_median_s']:.3f} s ({len(r['steady_s'])} calls), compile "
                        f"{r['compile_s']:.2f} s, peak RSS {r['peak_rss_mb']:.0f} MB, load "
                        f"{r['load_avg_before']} -> {r['load_avg_after']}")
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    doc = {"benchmark": "derivative_cost",
           "command": "python -m benchmarks.derivative_cost " + " ".join(
               sys.argv[1:] if argv is None else argv),
           "environment": env, "settings": settings, "load_avg_start": load_start,
           "load_avg_end": _load(), "total_wall_s": time.perf_counter() - t_all,
           "summary": summarise(rows), "rows": rows}
    doc["markdown"] = markdown(doc)
    with open(a.out, "w") as fh:
        json.dump(doc, fh, indent=1)
    print(doc["markdown"])
    failed = [r["estimator"] for r in doc["summary"] if "error" in r]
    if failed:
        log(f"{PROG}: not measured: {', '.join(failed)} (see the JSON's rows)")
        return 1
    return 0


main = command(PROG, _run)

if __name__ == "__main__":
    sys.exit(main())
