"""``python -m tuning.optimize``: tune the SMFTC gains on the constrained goal.

A bad option prints one ``python -m tuning.optimize: error: ...`` line and exits 2 before
anything is written; Ctrl-C exits 130 after the last checkpointed step (``--resume``
continues it).
"""

from __future__ import annotations

import json
import math
import os
import sys
import time

from spacejax.cli.common import (Interrupted, check_cpu_devices, check_out, error_line,
                                 is_disk_full)

PROG = "python -m tuning.optimize"
CONFIG_FILE = "config.json"
HISTORY_FILE = "history.json"
#: options that may differ from the checkpointed run when resuming
_RESUME_FREE = {"holdout", "robustness", "quiet", "cpu_devices"}

_DIST_FLAGS = [("--p-joint1", "p_joint1"), ("--onset-min", "onset_min"),
               ("--onset-max", "onset_max"), ("--lam-min", "lam_min"), ("--lam-max", "lam_max"),
               ("--p-ramp", "p_ramp"), ("--ramp-min", "ramp_min"), ("--ramp-max", "ramp_max"),
               ("--dq0", "dq0_max"), ("--dqd0", "dqd0_max"), ("--amp-min", "amp_min"),
               ("--amp-max", "amp_max"), ("--omega-min", "omega_min"),
               ("--omega-max", "omega_max")]
_GOAL_FLAGS = [("--goal-itae", "itae"), ("--min-success", "success"), ("--max-tau", "tau"),
               ("--max-chattering", "chattering"), ("--max-lam", "lam"), ("--margin", "margin"),
               ("--margin-chattering", "chattering_margin"), ("--margin-lam", "lam_margin"),
               ("--success-margin", "success_margin")]
_CONFIG_FLAGS = ("method", "budget", "time_budget", "population", "minibatch", "train_set", "sigma0", "lr",
                 "lr_final", "mu", "mu_final", "split", "t_final", "dt", "dtype", "seed", "holdout", "holdout_seed",
                 "delta_scenarios", "v0_max", "objective", "group_min", "mixture", "select_set",
                 "member_margin", "components", "component_groups", "grad_estimator",
                 "directions", "smooth_sigma", "robustness", "start_set", "start_horizon",
                 "start_margin",
                 "stress_set", "stress_success", "select_rule", "start")


def parser():
    from .config import TuneConfig
    from .search import METHODS

    d = TuneConfig()
    from spacejax.cli.common import Parser

    p = Parser(prog=PROG, description="Tune the SMFTC gains (k1i, k2i = alpha/beta + rho_i, "
                "alpha, Gamma, eps) on the constrained goal; writes tuned_gains.json, "
                "report.md and figures.")
    a = p.add_argument
    a("--out", required=True, metavar="DIR", help="output directory")
    a("--force", action="store_true", help="overwrite the outputs of a run in a non-empty DIR")
    a("--resume", action="store_true", help="continue the run checkpointed in DIR")
    a("--quick", action="store_true", help="smoke run (6 s horizons, 32 scenarios)")
    a("--method", choices=METHODS, default=None, help=f"search method (default {d.method})")
    from .config import GRADIENT_PRESET as G

    a("--budget", type=int, default=None,
      help=f"rollouts to spend (default {d.budget}; --method gradient: {G['budget']})")
    a("--time-budget", type=float, default=None, metavar="SECONDS",
      help="also stop the search after this many seconds (compilation included; default: "
           "none). The result then depends on the machine and its load")
    a("--population", type=int, default=None,
      help=f"candidates per generation or value call (default {d.population}; --method "
           f"gradient: {G['population']})")
    a("--minibatch", type=int, default=None, help=f"scenarios per generation (default {d.minibatch})")
    a("--train-set", type=int, default=None, help=f"training scenarios (default {d.train_set})")
    a("--sigma0", type=float, default=None, help=f"CMA-ES initial step (default {d.sigma0:g})")
    a("--lr", type=float, default=None,
      help=f"gradient methods: Adam rate (default {d.lr:g}; --method gradient: {G['lr']:g})")
    a("--lr-final", type=float, default=None,
      help=f"gradient methods: the rate a cosine schedule takes --lr to by the end of the "
           f"budget (default: a constant rate; --method gradient: {G['lr_final']:g})")
    a("--mu", type=float, default=None,
      help=f"gradient methods: penalty (default {d.mu:g}; --method gradient: {G['mu']:g})")
    a("--mu-final", type=float, default=None,
      help=f"gradient methods: the penalty a geometric ramp over the last 30 %% of the "
           f"budget takes --mu to (default: a constant penalty; --method gradient: "
           f"{G['mu_final']:g})")
    a("--split", type=float, default=None, help=f"hybrid: CMA-ES share of the budget (default {d.split:g})")
    a("--t-final", type=float, default=None, help=f"horizon [s] (default {d.t_final:g})")
    a("--dt", type=float, default=None, help=f"step [s] (default {d.dt:g})")
    a("--dtype", choices=("float32", "float64"), default=None,
      help=f"training rollouts (default {d.dtype}; validation is float64)")
    a("--seed", type=int, default=None, help="training seed (default 0)")
    a("--holdout", type=int, default=None, help=f"held-out scenarios (default {d.holdout}; 0: none)")
    a("--holdout-seed", type=int, default=None, help="held-out seed (default seed + 10007)")
    a("--delta", default=None, help="bounds 'd1,d2' of eq. (26) (default: estimated)")
    a("--delta-scenarios", type=int, default=None,
      help=f"rollouts for the delta estimate (default {d.delta_scenarios})")
    a("--lam-hat0", default=None, metavar="LO,HI",
      help=f"per-scenario lam_hat(0) range (default {','.join(f'{x:g}' for x in d.lam_hat0_range)})")
    a("--lam-bounds", default=None, metavar="LO,HI",
      help=f"projection of lam_hat in the tuned controller (default "
           f"{','.join(f'{x:g}' for x in d.lam_bounds)}; kept in tuned_gains.json, which the "
           f"sweep CLI's --gains applies)")
    a("--v0", dest="v0_max", type=float, default=None,
      help=f"per-scenario v(0) in [-V0, V0] (default {d.v0_max:g})")
    a("--cpu-devices", type=int, default=None,
      help="host devices to run the rollouts on (default 1: one device with a thread per "
           "usable core, compiled once); the result does not depend on it")
    a("--compile-cache", metavar="DIR", default=None,
      help="keep compiled programs in DIR (JAX's persistent cache): a later run with the "
           "same settings skips most compilation; the result does not depend on it")
    a("--start", default=None, metavar="paper|NAME|FILE",
      help="where the search starts: the paper's gains (default), a shipped gains name "
           "(default) or a gains file; the ratios are always against the paper's gains")
    a("--quiet", action="store_true", help="no progress line")
    a("--grad-estimator", choices=("tanh", "mixed", "smooth", "fd"), default=None,
      help=f"gradient methods: slopes from the tanh rollout, tanh for ITAE and antithetic "
           f"smoothing of the true-sign values for the constraints, smoothing for all, or "
           f"central differences of the true-sign values (default {d.grad_estimator}; "
           f"--method gradient: {G['grad_estimator']})")
    a("--directions", type=int, default=None,
      help=f"smoothing: direction pairs per step (default {d.directions})")
    a("--smooth-sigma", type=float, default=None,
      help=f"smoothing: scale in theta units; fd: the step (default {d.smooth_sigma:g})")
    from .search import OBJECTIVES

    from .config import COMPONENTS
    from .search import SELECT_RULES

    r = p.add_argument_group("robustness (tuning.robustness; docs/tuning.md)")
    for flag, kind, text in [
            ("--objective", OBJECTIVES, f"what the search minimises: the pooled mean ITAE ratio, "
             f"the worst scenario group's, or the mean of the worse half (default {d.objective})"),
            ("--group-min", int, f"smallest scenario group the objective counts (default "
             f"{d.group_min})"),
            ("--mixture", float, f"share of every training minibatch from the shifted family "
             f"(default {d.mixture:g}; 0: the training distribution alone)"),
            ("--select-set", int, f"validation-mixture scenarios the finalists are re-scored on "
             f"(default {d.select_set}; 0: the training set)"),
            ("--member-margin", float, f"with --mixture: margin of the ratio constraints on each "
             f"shifted member (default {d.member_margin:g}: the goals themselves)"),
            ("--components", COMPONENTS, f"with --mixture: where the ratio constraints hold "
             f"(default {d.components})"),
            ("--start-set", int, f"scenarios of the start-transient torque check, run over the "
             f"first --start-horizon seconds only (default {d.start_set}; 0: none)"),
            ("--start-horizon", float, f"horizon of the start-transient check [s] (default "
             f"{d.start_horizon:g})"),
            ("--start-margin", float, f"margin of the start-transient torque limit (default "
             f"{d.start_margin:g})"),
            ("--stress-set", int, f"stress scenarios (deep faults, fast references) per "
             f"minibatch, counted for success only (default {d.stress_set}; 0: none)"),
            ("--stress-success", float, f"success rate the stress scenarios must reach "
             f"(default {d.stress_success:g})"),
            ("--select-rule", SELECT_RULES, f"how the finalists are chosen: feasible at the "
             f"training margins, then least violation; or then feasible at the goals by "
             f"objective (default {d.select_rule})"),
            ("--robustness", int, f"scenarios per shifted distribution in the report (default "
             f"{d.robustness}; >= 1)")]:
        if isinstance(kind, tuple):
            r.add_argument(flag, choices=kind, default=None, help=text)
        else:
            r.add_argument(flag, type=kind, default=None, help=text)
    r.add_argument("--component-groups", action="store_const", const=True, default=None,
                   help="with a group objective and --mixture: each --components component "
                        "is also a group of the objective")
    g = p.add_argument_group("goals (ratios to the paper's gains on the same scenarios)")
    gd = d.goals
    for flag, field in _GOAL_FLAGS:
        what = {"margin": "training margin of the torque limit (and of any limit without "
                          "its own)", "chattering_margin": "training margin of the chattering "
                          "limit", "lam_margin": "training margin of the lam_hat error limit",
                "success_margin": "training counts a success below (1 - this) x 1e-2 rad"}
        g.add_argument(flag, dest="g_" + field, type=float, default=None,
                       help=f"{what.get(field, field)} (default {gd[field]:g})")
    g = p.add_argument_group("scenario distribution (spacejax.sweep.ScenarioDistribution)")
    g.add_argument("--p-fail", default=None, help="P(0, 1, 2 joints fail), e.g. 0.1,0.4,0.5")
    for flag, field in _DIST_FLAGS:
        g.add_argument(flag, dest="d_" + field, type=float, default=None, help=field)
    g.add_argument("--payload", type=float, default=None,
                   help=f"relative +- uncertainty of m2 and J2 (default {d.dist['m_rel'][2]:g})")
    return p


def _numbers(text, flag, n):
    try:
        vals = [float(s) for s in text.split(",")]
    except ValueError:
        vals = []
    if len(vals) != n or not all(math.isfinite(v) for v in vals):
        raise ValueError(f"{flag} {text!r} is invalid: must be {n} comma-separated numbers")
    return vals


def explicit(a) -> dict:
    """The config fields given on the command line."""
    kw = {k: getattr(a, k) for k in _CONFIG_FLAGS if getattr(a, k) is not None}
    if a.delta is not None:
        kw["delta"] = _numbers(a.delta, "--delta", 2)
    if a.lam_hat0 is not None:
        kw["lam_hat0_range"] = tuple(_numbers(a.lam_hat0, "--lam-hat0", 2))
    if a.lam_bounds is not None:
        kw["lam_bounds"] = tuple(_numbers(a.lam_bounds, "--lam-bounds", 2))
    goals = {f: getattr(a, "g_" + f) for _, f in _GOAL_FLAGS if getattr(a, "g_" + f) is not None}
    if goals:
        kw["goals"] = goals
    dist = {f: getattr(a, "d_" + f) for _, f in _DIST_FLAGS if getattr(a, "d_" + f) is not None}
    if a.p_fail is not None:
        dist["p_fail"] = _numbers(a.p_fail, "--p-fail", 3)
    if a.payload is not None:
        dist["m_rel"] = dist["J_rel"] = [0.0, 0.0, a.payload]
    if dist:
        kw["dist"] = dist
    return kw


def _flag_names() -> dict:
    """Config, goal and distribution field names (as TuneConfig, Goals and
    ScenarioDistribution name them in their errors) -> the flag that sets them."""
    m = {f: "--" + f.replace("_", "-") for f in _CONFIG_FLAGS}
    m.update(lam_hat0_range="--lam-hat0", lam_bounds="--lam-bounds", v0_max="--v0",
             delta="--delta", robustness="--robustness")
    m.update({"Goals." + f: flag for flag, f in _GOAL_FLAGS})
    m.update({"ScenarioDistribution." + f: flag for flag, f in _DIST_FLAGS})
    m.update({"ScenarioDistribution.p_fail": "--p-fail", "ScenarioDistribution.m_rel": "--payload",
              "ScenarioDistribution.J_rel": "--payload"})
    return m


def flag_error(e: ValueError) -> ValueError:
    """The config's ``field = value is invalid: ...`` as ``--flag value is invalid: ...``
    (the command line's words); other messages unchanged."""
    import re

    msg = " ".join(str(e).split())
    hit = re.match(r"^([A-Za-z_][\w.]*) = (.*)$", msg)
    flag = _flag_names().get(hit.group(1)) if hit else None
    return ValueError(f"{flag} {hit.group(2)}") if flag else ValueError(msg)


def build_config(a):
    try:
        return _build_config(a)
    except ValueError as e:
        raise flag_error(e) from None


def _build_config(a):
    from .config import TuneConfig, quick_config

    kw = explicit(a)
    d = (quick_config() if a.quick else TuneConfig()).to_dict()
    for k in ("goals", "dist"):
        if k in kw:
            d[k] = {**d[k], **kw.pop(k)}
    if "seed" in kw and "holdout_seed" not in kw:
        d["holdout_seed"] = None
    if kw.get("method") == "gradient":  # its own defaults, under the flags given
        from .config import GRADIENT_PRESET, PRESET_QUICK

        d.update({k: v for k, v in GRADIENT_PRESET.items()
                  if k not in kw and (not a.quick or k in PRESET_QUICK)})
    d.update(kw)
    return TuneConfig.from_dict(d)


def resume_config(a):
    from .config import TuneConfig
    from .tuner import Tuner

    path = os.path.join(a.out, CONFIG_FILE)
    state = os.path.join(a.out, Tuner.STATE)
    if not os.path.exists(path) or not os.path.exists(state):
        raise ValueError(f"--resume: {a.out} holds no checkpoint ({CONFIG_FILE}, {Tuner.STATE})")
    try:
        with open(path) as fh:
            saved = json.load(fh)
        if not isinstance(saved, dict):
            raise ValueError("not a JSON object")
        base = TuneConfig.from_dict(saved)
    except (ValueError, TypeError) as e:
        raise ValueError(f"--resume: {path} is not a valid config ({' '.join(str(e).split())}): "
                         f"start again with --force") from None
    kw = explicit(a)
    cur = base.to_dict()
    for k, v in kw.items():
        if k in _RESUME_FREE:
            continue
        old = cur.get(k)
        same = ({**old, **v} == old) if isinstance(old, dict) else (
            list(old) == list(v) if isinstance(old, (list, tuple)) else old == v)
        if not same:
            raise ValueError(f"--resume: --{k.replace('_', '-')} differs from the checkpointed "
                             f"run ({old!r}); only --holdout and --robustness may change")
    for k in ("holdout", "robustness"):  # they act after the search
        if k in kw:
            cur[k] = kw[k]
    try:
        return TuneConfig.from_dict(cur)
    except ValueError as e:
        raise flag_error(e) from None


class Progress:
    """One line per step on stderr: budget bar, best candidate so far, time and ETA."""

    def __init__(self, stream=None, time_budget=None):
        self.stream = stream or sys.stderr
        self.time_budget = time_budget

    def __call__(self, spent, budget, best, elapsed):
        frac = min(spent / budget, 1.0)
        if self.time_budget:
            frac = max(frac, min(elapsed / self.time_budget, 1.0))
        bar = "#" * int(round(20 * frac)) + "." * (20 - int(round(20 * frac)))
        if best is None:
            what = "no candidate yet"
        elif best.key[0] == 0:
            what = f"best feasible ITAE {best.ratios['itae']:.3f}x"
        else:
            what = f"none feasible yet (least violation {best.key[1]:.3g})"
        eta = elapsed * (1 - frac) / frac if frac > 0 else float("nan")
        self.stream.write(f"[{bar}] {spent:.0f}/{budget} rollouts  {what}  {elapsed:.0f} s"
                          f"  ETA {eta:.0f} s\n")
        self.stream.flush()


def _outputs():
    from .report import FIGURES, GAINS_FILE, REPORT_FILE
    from .tuner import Tuner

    return (CONFIG_FILE, HISTORY_FILE, Tuner.STATE, GAINS_FILE, REPORT_FILE, *FIGURES.values())


def main(argv=None) -> int:
    """CLI entry point; returns the exit status (2 for bad options, 130 on Ctrl-C at any
    phase, 1 for a full disk)."""
    from spacejax import _interrupt

    _interrupt.install()  # Ctrl-C is a flag from here on (spacejax/_interrupt.py)
    try:
        a = parser().parse_args(argv)
        if a.resume and a.force:
            raise ValueError("--resume and --force exclude each other")
        config = resume_config(a) if a.resume else build_config(a)
        from spacejax import xla

        cores = xla.cpu_count()
        check_cpu_devices(a.cpu_devices, cores)
        if a.compile_cache is not None:  # a JAX option (not an XLA flag): may be set now
            a.compile_cache = xla.use_compile_cache(a.compile_cache)
        lock = check_out(a.out, force=a.force, resume=a.resume, lock=PROG)  # held to the end
    except ValueError as e:  # spacejax.cli.common.UsageError included
        print(error_line(PROG, e), file=sys.stderr)
        return 2
    except SystemExit as e:  # --help
        return int(e.code or 0)
    if _interrupt.requested():
        lock.release()
        print(f"{PROG}: interrupted during start-up; nothing was written", file=sys.stderr)
        return 130
    try:
        return _configure_and_run(a, config)
    except Interrupted as e:
        print(f"{PROG}: {e}; " + (f"the checkpoint in {a.out} continues with: {PROG} --out "
                                  f"{a.out} --resume" if os.path.exists(os.path.join(
                                      a.out, "state.pkl")) else "no checkpoint was written yet"),
              file=sys.stderr)
        return 130
    except OSError as e:
        if not is_disk_full(e):
            raise
        print(f"{PROG}: error: disk full writing {e.filename or a.out} ({e.strerror}): the "
              f"last checkpoint in {a.out} is kept; free space, then continue with: {PROG} "
              f"--out {a.out} --resume", file=sys.stderr)
        return 1
    finally:
        lock.release()


def _configure_and_run(a, config) -> int:
    from spacejax import xla

    n_dev = a.cpu_devices or 1
    # before JAX starts: one function per rollout loop; one host device with a thread per
    # core unless --cpu-devices (spacejax.blocks); XLA's default (FMA) code: the
    # fixed-shape blocks make the result independent of the device count and threads
    notes = xla.configure(small_loops=True, reproducible=False,
                          cpu_devices=n_dev if n_dev > 1 else None)
    notes["compile_cache"] = a.compile_cache
    return _run(a, config, notes)


def _run(a, config, notes) -> int:
    import jax

    from spacejax.io import write_json

    from .report import GAINS_FILE, REPORT_FILE, postprocess
    from .tuner import CheckpointError, Tuner

    jax.config.update("jax_enable_x64", True)
    out = a.out
    if not a.resume:
        for f in _outputs():
            if os.path.exists(os.path.join(out, f)):
                os.remove(os.path.join(out, f))
    log = (lambda m: None) if a.quiet else (lambda m: print(m, file=sys.stderr, flush=True))
    t0 = time.perf_counter()
    tuner = Tuner(config, out, log=log)
    tuner.setup()
    if a.resume:
        try:
            tuner.load()
        except CheckpointError as e:
            print(error_line(PROG, e), file=sys.stderr)
            return 2
        log(f"resuming at {tuner.ctx.spent:.0f}/{config.budget} rollouts")
    else:
        write_json(os.path.join(out, CONFIG_FILE), config.to_dict())
    log(f"  {len(jax.local_devices())} device(s); XLA: {notes}")
    try:
        tuner.run(None if a.quiet else Progress(time_budget=config.time_budget))
    except (KeyboardInterrupt, Interrupted):
        print(f"{PROG}: interrupted at {tuner.ctx.spent:.0f}/{config.budget} rollouts; the "
              f"checkpoint in {out} continues with --resume", file=sys.stderr)
        return 130
    write_json(os.path.join(out, HISTORY_FILE), tuner.history())
    doc = postprocess(tuner, out, log=log, extra={"xla": notes})
    g = doc["gains"]
    print("tuned gains: " + ", ".join(f"{k} {g[k]:.4g}" for k in g))
    from .report import goals_line

    print(goals_line(doc))
    v = doc.get("validation")
    if v:
        from .report import markdown_goals, markdown_rows
        from .problem import Goals

        print(markdown_rows(v["rows"]))
        print(markdown_goals(v, Goals(**config.goals)))
    print(f"wrote {out}/{GAINS_FILE}, {REPORT_FILE}, " + ", ".join(doc["figures"].values())
          + f" in {time.perf_counter() - t0:.0f} s")
    return 0


__all__ = ["main", "parser", "build_config", "resume_config", "check_out", "Progress", "PROG"]
