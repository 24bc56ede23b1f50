"""Monte-Carlo sweep over several hosts with ``jax.distributed``: each process sweeps its
slice of one seeded draw on its local devices and writes its own CSV; one metric is then
gathered on every process with ``multihost_utils.process_allgather``.

On a cluster, start the same command once per host (the launcher tells JAX who is who)::

    srun python examples/sweep_multihost.py --n 100000 --out out/mh

On one machine, two processes talking over localhost (this is what the tests run)::

    python examples/sweep_multihost.py --n 8 --t-final 0.2 --out out/mh \\
        --coordinator localhost:23456 --num-processes 2 --process-id 0 &
    python examples/sweep_multihost.py --n 8 --t-final 0.2 --out out/mh \\
        --coordinator localhost:23456 --num-processes 2 --process-id 1

Scenario ``i`` is drawn from ``fold_in(key, i)``, so the union of the per-process CSVs is
the same table as a one-process sweep of the same seed (``--num-processes 1``). Files are
written into ``--out`` (created if needed; existing per-process files are replaced).
See docs/scaling.md.
"""

from __future__ import annotations

import argparse
import json
import os
import sys


def _args(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n", type=int, default=10_000, help="scenarios in all (default 10000)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--t-final", type=float, default=30.0, help="horizon [s]")
    p.add_argument("--controller", default="smftc", choices=("smftc", "smftc-literal", "ctc"))
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--coordinator", default=None, help="host:port of process 0 (default: "
                   "let jax.distributed discover it, e.g. under SLURM or Open MPI)")
    p.add_argument("--num-processes", type=int, default=None)
    p.add_argument("--process-id", type=int, default=None)
    a = p.parse_args(argv)
    if a.n < 1:
        p.error(f"--n {a.n} is invalid: must be >= 1")
    return a


def main(argv=None) -> int:
    a = _args(argv)
    import jax

    if a.num_processes != 1:  # one process needs no coordinator
        jax.distributed.initialize(coordinator_address=a.coordinator,
                                   num_processes=a.num_processes, process_id=a.process_id)
    jax.config.update("jax_enable_x64", True)
    import numpy as np
    from jax.experimental import multihost_utils

    from spacejax import sweep as sw

    pid, nproc = jax.process_index(), jax.process_count()
    per = -(-a.n // nproc)  # scenarios per process (ceil)
    start, stop = pid * per, min(a.n, (pid + 1) * per)
    os.makedirs(a.out, exist_ok=True)
    res = None
    if stop > start:
        sc = sw.sample_scenarios(a.seed, stop - start, start=start)
        res = sw.run_sweep(sc, a.controller, t_final=a.t_final, devices=jax.local_devices(),
                           progress=(pid == 0))
        res.write_csv(os.path.join(a.out, f"scenarios.{pid:04d}-of-{nproc:04d}.csv"))

    # process_allgather needs equal shapes on every process: pad to `per`
    v = np.full(per, np.nan)
    if res is not None:
        v[:len(res)] = res.scalar("rms_error_post")
    everything = np.asarray(multihost_utils.process_allgather(v, tiled=True)).reshape(-1)[:a.n]
    if pid == 0:
        ok = everything[np.isfinite(everything)]
        summary = {"n": a.n, "processes": nproc, "n_finite": int(ok.size),
                   "rms_error_post_p99": float(np.percentile(ok, 99)) if ok.size else None}
        with open(os.path.join(a.out, "gathered.json"), "w") as fh:
            json.dump(summary, fh, indent=1)
        print(f"{a.n} scenarios on {nproc} process(es): p99 post-fault RMS error "
              f"{summary['rms_error_post_p99']:.3g} rad")
    return 0


if __name__ == "__main__":
    sys.exit(main())
