"""Equal wall clock, not equal rollouts (issue 27, part 3).

Every search method gets the same seconds of search (the default run's search time, 60 s
on 2 cores), ten seeds each, and every result is scored on one common held-out set of
1000 scenarios (true sign, float64)::

    python -m benchmarks.equal_wallclock --out benchmarks/results/tuning_methods_equal_wallclock.json

(``tuning.compare_methods("wallclock")``: for each seed the methods share the training set,
the delta estimate and the paper's reference; one untimed warm-up step per method compiles
what it calls, so compilation counts as zero for every method alike; the incumbent of every
run is scored every 10 s on the held-out scenarios for the time to CMA-ES's median final
ITAE.) Run it on an otherwise idle machine: a wall-clock budget buys what the machine
gives, and the load average during the run is written beside the result.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time


def _load() -> float | None:
    try:
        return os.getloadavg()[0]
    except OSError:
        return None


def markdown(res: dict) -> str:
    """The summary table and one row per run."""
    tr = res.get("trace") or {}
    L = [f"Search time {res['time_budget_s']:g} s per run (compilation excluded for every "
         f"method by a warm-up); seeds {res['seeds'][0]}-{res['seeds'][-1]}; every result "
         f"scored on the same {res['holdout']['n']} held-out scenarios (seed "
         f"{res['holdout']['seed']}), true sign, float64. Time to target: the first 10-s mark "
         f"at which the run's incumbent met all five goals on {tr.get('n')} of those "
         f"scenarios ({tr.get('dtype')}) with ITAE <= {tr.get('target_itae', float('nan')):.3f} "
         f"(CMA-ES's median final ratio).", "",
         "| method | feasible (all five goals) | ITAE ratio: median | max | search rollouts "
         "(median) | reached the target | median time to target [s] |",
         "|---|---|---|---|---|---|---|"]
    for m, s in res["summary"].items():
        tt = s.get("median_time_to_target_s")
        L.append(f"| {m} | {s['all_goals_met']}/{s['n']} | {s['median_itae']:.3f} | "
                 f"{s['max_itae']:.3f} | {s['median_search_rollouts']:.0f} | "
                 f"{s.get('reached_target', 0)}/{s['n']} | "
                 f"{'-' if tt is None or tt != tt else f'{tt:.0f}'} |")
    L += ["", "| method | seed | held-out ITAE | success | τ p99 | chattering | λ̂ error | all "
          "five | search rollouts | time to target [s] |", "|---|---|---|---|---|---|---|---|---|---|"]
    for m, rs in res["runs"].items():
        for r in rs:
            h = r["holdout"]
            t = r.get("time_to_target_s")
            L.append(f"| {m} | {r['seed']} | {h['itae']:.3f} | {100 * h['success']:.1f} % | "
                     f"{h['tau']:.3f} | {h['chattering']:.3f} | {h['lam']:.3f} | "
                     f"{'yes' if r['all_met'] else 'no'} | {r['search_spent']:.0f} | "
                     f"{'-' if t is None else f'{t:.0f}'} |")
    return "\n".join(L)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.equal_wallclock",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, metavar="FILE.json", help="result file")
    p.add_argument("--force", action="store_true", help="overwrite FILE")
    p.add_argument("--seconds", type=float, default=None, help="search seconds per run (60)")
    p.add_argument("--seeds", default=None, help="comma-separated seeds (0-9)")
    p.add_argument("--methods", default=None, help="comma-separated methods")
    a = p.parse_args(argv)
    if os.path.exists(a.out) and not a.force:
        print(f"{p.prog}: error: --out {a.out} exists: pass --force to overwrite it",
              file=sys.stderr)
        return 2
    try:
        seeds = None if a.seeds is None else tuple(int(x) for x in a.seeds.split(","))
    except ValueError:
        print(f"{p.prog}: error: --seeds {a.seeds!r} is invalid: must be comma-separated "
              f"integers", file=sys.stderr)
        return 2
    methods = None if a.methods is None else tuple(a.methods.split(","))
    from spacejax import xla

    # before JAX starts: the tuner CLI's XLA settings (one function per rollout loop, FMA
    # code, one host device with a thread per core), so that a second buys what it buys there
    notes = xla.configure(small_loops=True, reproducible=False)
    import jax

    jax.config.update("jax_enable_x64", True)
    import tuning
    from spacejax.io import write_json

    loads = [_load()]
    t0 = time.perf_counter()

    def log(msg):
        loads.append(_load())
        print(f"[{time.perf_counter() - t0:6.0f} s] {msg}", file=sys.stderr, flush=True)

    try:
        res = tuning.compare_methods("wallclock", seeds=seeds, methods=methods, log=log,
                                     time_budget=a.seconds, partial=a.out + ".partial")
    except ValueError as e:
        print(f"{p.prog}: error: {e}", file=sys.stderr)
        return 2
    loads = [x for x in loads if x is not None]
    res["machine"] = {"cpus": os.cpu_count(), "platform": platform.platform(),
                      "python": platform.python_version(), "jax": jax.__version__,
                      "xla": notes,
                      "load_1min": {"min": min(loads), "max": max(loads)} if loads else None}
    res["wall_s"] = time.perf_counter() - t0
    write_json(a.out, res)
    if os.path.exists(a.out + ".partial"):
        os.remove(a.out + ".partial")
    print(markdown(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
