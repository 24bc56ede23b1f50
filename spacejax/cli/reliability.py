"""``python -m spacejax.sweep reliability``: the probability that a scenario of the sweep's
distribution fails a requirement, estimated with far fewer runs than plain Monte Carlo
(:mod:`spacejax.reliability`). Writes reliability.json, convergence.png (the estimate
against runs spent, beside plain Monte Carlo's 95 % band at the same probability) and
design_point.png (the most likely failing scenario, re-simulated) to --out.
"""

from __future__ import annotations

import math
import os
import sys

import numpy as np

from .. import _interrupt
from ..io import write_json
from .common import Parser, UsageError, check_out, error_line

PROG = "python -m spacejax.sweep reliability"
OUTPUTS = ("reliability.json", "convergence.png", "design_point.png")


def _parser():
    from ..reliability import DEFAULT_METHOD, METHODS
    from ..sweep import CONTROLLERS
    from .sweep import add_distribution_arguments

    p = Parser(prog=PROG, description="Failure probability of --require over the scenario "
                                      "distribution, by the cross-entropy method with "
                                      "importance sampling (default), subset simulation, "
                                      "gradient-refined importance sampling or plain Monte "
                                      "Carlo.")
    p.add_argument("--require", action="append", required=True, metavar="EXPR",
                   help="requirement, e.g. max_tau<=560 (repeatable: failure if any fails)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--force", action="store_true", help="overwrite this command's outputs")
    p.add_argument("--method", choices=METHODS, default=DEFAULT_METHOD,
                   help=f"estimator (default {DEFAULT_METHOD})")
    p.add_argument("--budget", type=int, default=10_000, help="rollouts to spend (default 10000)")
    p.add_argument("--confidence", type=float, default=0.95)
    p.add_argument("--seed", type=int, default=0, help="the estimator's random numbers")
    p.add_argument("--controller", default="smftc", choices=CONTROLLERS)
    p.add_argument("--gains", help="gains file (or 'default': the tuner's shipped gains)")
    p.add_argument("--lam-bounds", default=None, metavar="LO,HI",
                   help="projection bounds of lam_hat, as the sweep's (default: the --gains "
                        "file's, as tuned, else 0.1,2)")
    p.add_argument("--t-final", type=float, default=30.0, help="horizon [s]")
    p.add_argument("--dt", type=float, default=1e-3, help="step [s]")
    p.add_argument("--dtype", default="float32", choices=("float32", "float64"))
    p.add_argument("--quiet", action="store_true")
    add_distribution_arguments(p)
    return p


def _check(a):
    from ..io import load_gains
    from ..reliability import MIN_BUDGET
    from ..requirements import parse_requirements
    from ..rollout import n_steps_for
    from ..sweep import make_controller
    from .sweep import _distribution, _lam_bounds

    reqs = parse_requirements(a.require)
    if a.budget < MIN_BUDGET[a.method]:
        raise UsageError(f"--budget {a.budget} is invalid: --method {a.method} needs at least "
                         f"{MIN_BUDGET[a.method]} rollouts")
    if not (math.isfinite(a.confidence) and 0 < a.confidence < 1):
        raise UsageError(f"--confidence {a.confidence!r} is invalid: must be in (0, 1)")
    try:
        n_steps_for(a.t_final, a.dt)
    except ValueError as e:
        raise UsageError(str(e).replace("t_final =", "--t-final").replace("dt =", "--dt")) \
            from None
    dist = _distribution(a)
    gains = load_gains(a.gains) if a.gains is not None else None
    # the bounds the gains were tuned with, as the sweep uses them (else the same gains
    # file would give the sweep and this estimate two different controllers)
    controller = make_controller(a.controller, gains, lam_bounds=_lam_bounds(a))
    a.lock = check_out(a.out, force=a.force, resume=False, lock=PROG)
    return reqs, dist, controller


def _convergence_figure(res, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..plots import save_figure

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    runs = np.array([h[0] for h in res.history], float)
    est = np.array([h[1] for h in res.history], float)
    ax.plot(runs, est, "o-", label=f"{res.method}")
    p = res.estimate
    if p > 0:
        n = np.geomspace(max(runs.min(), 10), max(runs.max(), 10) * 10, 50)
        z = 1.959963984540054
        half = z * np.sqrt(p * (1 - p) / n)
        ax.fill_between(n, np.maximum(p - half, p * 1e-2), p + half, alpha=0.2,
                        label="plain Monte Carlo, 95 % band at this P")
        ax.axhline(p, color="k", lw=0.8)
    ax.set_xscale("log")
    if (est > 0).any():  # else nothing failed: a log axis would have nothing to show
        ax.set_yscale("log")
    ax.set_xlabel("runs spent")
    ax.set_ylabel("P(fail)")
    ax.set_title(f"estimate {p:.3g}, {res.confidence:g} interval "
                 f"[{res.interval[0]:.3g}, {res.interval[1]:.3g}], {res.runs} runs")
    ax.legend(loc="best", fontsize=8)
    save_figure(fig, path)


def _design_figure(res, controller, a, path):
    from ..plots import figure_worst, save_figure
    from ..sweep import resimulate

    sc = res.design_points
    tr = resimulate(sc, [0], controller, t_final=a.t_final, dt=a.dt, decimate=1,
                    dtype=a.dtype)[0]
    d = next((x for x in res.design if "u" in x), {})
    title = (f"most likely failure found: {d.get('configuration', '')}, |u| = "
             f"{d.get('beta', float('nan')):.2f}; lam ({sc.fault.lam[0][0]:.2f}, "
             f"{sc.fault.lam[0][1]:.2f}), t_fault ({sc.fault.t_fault[0][0]:.1f}, "
             f"{sc.fault.t_fault[0][1]:.1f}) s")
    save_figure(figure_worst(tr, sc.get(0), title), path)


def main(argv=None) -> int:
    _interrupt.install()
    try:
        a = _parser().parse_args(argv)
        reqs, dist, controller = _check(a)
    except ValueError as e:
        print(error_line(PROG, e), file=sys.stderr)
        return 2
    except SystemExit as e:
        return int(e.code or 0) if not isinstance(e.code, str) else 2
    try:
        import jax

        jax.config.update("jax_enable_x64", True)
        from ..reliability import failure_probability

        if not a.quiet:
            print(f"{PROG}: {', '.join(r.text for r in reqs)} by {a.method}, budget {a.budget} "
                  f"runs of {a.t_final:g} s ...", file=sys.stderr, flush=True)
        res = failure_probability(reqs, dist, controller, method=a.method, budget=a.budget,
                                  confidence=a.confidence, t_final=a.t_final, dt=a.dt,
                                  dtype=a.dtype, seed=a.seed)
        doc = {"requirements": [r.to_dict() for r in reqs], "distribution": dist.to_dict(),
               "controller": a.controller, "gains": a.gains, "t_final": a.t_final, "dt": a.dt,
               "dtype": a.dtype, "seed": a.seed, **res.to_dict()}
        write_json(os.path.join(a.out, "reliability.json"), doc)
        _convergence_figure(res, os.path.join(a.out, "convergence.png"))
        if res.design_points is not None:
            _design_figure(res, controller, a, os.path.join(a.out, "design_point.png"))
        if res.n_failures == 0:
            print(error_line(PROG, f"{res.message}; wrote {a.out}/reliability.json"),
                  file=sys.stderr)
            return 2
        if res.estimate >= 1.0:
            print(error_line(PROG, f"{res.message or 'every scenario failed'}; wrote "
                                   f"{a.out}/reliability.json"), file=sys.stderr)
            return 2
        lo, hi = res.interval
        if res.message:  # e.g. the levels stopped short of the failure region
            print(f"{PROG}: note: {res.message}", file=sys.stderr)
        print(f"P(fail) = {res.estimate:.3g}, {a.confidence:g} interval [{lo:.3g}, {hi:.3g}], "
              f"relative standard error {100 * res.rel_std_error:.0f} %, {res.runs} runs "
              f"({res.method})")
        print(f"wrote {a.out}/reliability.json, convergence.png"
              + (", design_point.png" if res.design_points is not None else ""))
        return 0
    except ValueError as e:
        print(error_line(PROG, e), file=sys.stderr)
        return 2
    except _interrupt.Interrupted as e:
        print(f"{PROG}: {e}", file=sys.stderr)
        return 130
    finally:
        a.lock.release()
