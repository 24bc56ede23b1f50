"""Tuned gains beyond the training distribution: a named family of shifted scenario
distributions, each with a fixed seed, and the five judged ratios on every one of them.

Each member of :data:`FAMILY` starts from the tuner's training distribution
(``tuning.config.TRAIN_DIST`` with the dispersed controller initial state) and shifts what
a user's mission would (docs/tuning.md, "Robustness"):

* ``reference``: reference amplitudes and frequencies beyond the training ranges;
* ``faults``: more joints fail, and the residual gain goes deeper (still above the lam_hat
  projection bound 0.1);
* ``timing``: earlier and later onsets, more and longer ramps (incipient faults);
* ``payload``: the payload link's mass and inertia +-50 % (training: +-30 %), link 1 +-10 %;
* ``initial``: the controller's initial state (lam_hat(0), v(0)) and the plant's initial
  errors beyond the training ranges.

Every member has its own seed (:data:`SEEDS`, far from any seed a tuning run trains,
selects or validates on), so ``python -m tuning.robustness --gains FILE`` and the table a
tuning run writes score the same scenarios. The tuned gains and the paper's run on the
same scenarios (true sign, float64); the ratios and goals are those of the held-out table.

:func:`group_masks` splits a batch into scenario groups (fault count, reference size,
onset); :func:`group_ratios` gives the ITAE ratio per group, the statistic of the
distributionally robust objective of :mod:`tuning.search` (``robust``).
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import time

import numpy as np

from spacejax.cli.common import UsageError, check_out_file, command

PROG = "python -m tuning.robustness"
#: scenarios per shifted distribution in the standing check
DEFAULT_N = 1000


@dataclasses.dataclass(frozen=True)
class Shift:
    """One shifted distribution: ``name``, a one-line ``what``, the
    ``ScenarioDistribution`` fields it changes from the training distribution, and its seed."""

    name: str
    what: str
    changes: dict
    seed: int

    def fields(self, base: dict | None = None, t_final: float = 30.0) -> dict:
        """All ScenarioDistribution fields: ``base`` (default: the tuner's training
        distribution with its controller initial state, :func:`base_fields`), then the
        changes; for a horizon other than 30 s the changed onset and ramp times scale with
        it (``--quick`` runs 6 s)."""
        base = base_fields() if base is None else dict(base)
        ch = dict(self.changes)
        if t_final != 30.0:
            for k in ("onset_min", "onset_max", "ramp_min", "ramp_max"):
                if k in ch:
                    ch[k] = ch[k] * t_final / 30.0
        return {**base, **ch}

    def distribution(self, base: dict | None = None, t_final: float = 30.0):
        from spacejax import ScenarioDistribution

        return ScenarioDistribution(**self.fields(base, t_final))

    def sample(self, n: int, *, start: int = 0, base: dict | None = None, t_final: float = 30.0,
               seed: int | None = None):
        """Scenarios ``start .. start + n - 1`` of this distribution (its own seed unless
        ``seed`` is given: the tuner's training and validation mixtures draw other seeds)."""
        from spacejax.sweep import sample_scenarios

        return sample_scenarios(self.seed if seed is None else seed, n,
                                self.distribution(base, t_final), start=start).numpy()


def base_fields(config=None) -> dict:
    """ScenarioDistribution fields of a tuning config's training distribution (default: the
    default config's), controller initial state included."""
    if config is None:
        from .config import LAM_HAT0_RANGE, TRAIN_DIST, V0_MAX

        return dict(TRAIN_DIST, lam_hat0_min=LAM_HAT0_RANGE[0], lam_hat0_max=LAM_HAT0_RANGE[1],
                    v0_max=V0_MAX)
    lo, hi = config.lam_hat0_range
    return {**config.dist, "lam_hat0_min": lo, "lam_hat0_max": hi, "v0_max": config.v0_max}


_PI = math.pi
FAMILY = (
    Shift("reference", "reference amplitudes 0.6-1.3 rad and frequencies 0.15-0.4 pi rad/s "
          "(training: 0.5-1.0 rad, 0.1-0.3 pi rad/s)",
          {"amp_min": 0.6, "amp_max": 1.3, "omega_min": 0.15 * _PI, "omega_max": 0.4 * _PI},
          910001),
    Shift("faults", "90 % of the scenarios with both joints failed, residual gain 0.1-0.5 "
          "(training: 50 %, 0.1-0.9)",
          {"p_fail": [0.0, 0.1, 0.9], "lam_max": 0.5}, 910002),
    Shift("timing", "onsets 0.5-25 s, 80 % ramps of 0.2-12 s (training: 2-22 s, 50 % of "
          "0.5-8 s)",
          {"onset_min": 0.5, "onset_max": 25.0, "p_ramp": 0.8, "ramp_min": 0.2,
           "ramp_max": 12.0}, 910003),
    Shift("payload", "payload link m2, J2 +-50 %, link 1 m1, J1 +-10 % (training: +-30 %, 0)",
          {"m_rel": [0.0, 0.1, 0.5], "J_rel": [0.0, 0.1, 0.5]}, 910004),
    Shift("initial", "controller lam_hat(0) ~ U[0.25, 2], v(0) up to 0.4; joint errors up to "
          "0.2 rad and 0.1 rad/s (training: U[0.5, 1.5], 0.2; 0.1 rad, 0.05 rad/s)",
          {"lam_hat0_min": 0.25, "lam_hat0_max": 2.0, "v0_max": 0.4, "dq0_max": 0.2,
           "dqd0_max": 0.1}, 910005),
)
NAMES = tuple(s.name for s in FAMILY)
#: the tuner's stress set (``TuneConfig.stress_set``; training only, never a check): deep
#: faults under large, fast references, where the success rate of tuned gains breaks first
#: (docs/tuning.md section 9); its seeds come from the tuning run's own
STRESS = Shift("stress", "residual gain 0.1-0.2 (70 % of the scenarios on both joints) under "
               "references of 1.0-1.3 rad at 0.33-0.4 pi rad/s",
               {"amp_min": 1.0, "amp_max": 1.3, "omega_min": 0.33 * _PI, "omega_max": 0.4 * _PI,
                "p_fail": [0.0, 0.3, 0.7], "lam_max": 0.2}, 0)
SEEDS = {s.name: s.seed for s in FAMILY}


def family(names=None) -> list[Shift]:
    """The members of :data:`FAMILY` named by ``names`` (all when None), in family order."""
    if names is None:
        return list(FAMILY)
    names = [names] if isinstance(names, str) else list(names)
    bad = [n for n in names if n not in NAMES]
    if bad or not names:
        raise ValueError(f"distribution names {', '.join(map(repr, bad)) or '(none)'} are "
                         f"invalid: must be among {', '.join(NAMES)}")
    return [s for s in FAMILY if s.name in set(names)]


def check_size(n, flag="n") -> int:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        sep = " " if flag.startswith("--") else " = "
        raise ValueError(f"{flag}{sep}{n!r} is invalid: must be an integer >= 1 (scenarios per "
                         f"distribution)")
    return int(n)


# ------------------------------------------------------------------------------- groups

def group_masks(scen) -> dict:
    """Boolean masks (N,) of the scenario groups of a batch: by fault count
    (``faults=0/1/2``), reference size (``amp<0.75`` / ``amp>=0.75`` on the larger joint
    amplitude) and onset of the first failing joint (``onset<8``, ``onset 8-16``,
    ``onset>=16``; no fault counts as late)."""
    lam = np.asarray(scen.fault.lam, float)
    nf = np.sum(lam < 1.0, axis=1)
    amp = np.max(np.abs(np.asarray(scen.reference.amplitude, float)), axis=1)
    tf = np.where(lam < 1.0, np.asarray(scen.fault.t_fault, float), np.inf).min(axis=1)
    return {"faults=0": nf == 0, "faults=1": nf == 1, "faults=2": nf == 2,
            "amp<0.75": amp < 0.75, "amp>=0.75": amp >= 0.75,
            "onset<8": tf < 8.0, "onset 8-16": (tf >= 8.0) & (tf < 16.0), "onset>=16": tf >= 16.0}


def group_ratios(itae, itae_ref, ok, ok_ref, masks: dict, *, min_count: int = 1) -> dict:
    """Per group: mean ITAE of the candidate over its non-diverged runs in the group, over
    the same for the reference (inf if the candidate diverged on every run of the group;
    groups with fewer than ``min_count`` scenarios are left out)."""
    out = {}
    for g, m in masks.items():
        m = np.asarray(m, bool)
        if m.sum() < min_count:
            continue
        a, b = m & ok, m & ok_ref
        if not b.any() or not np.mean(itae_ref[b]) > 0:
            continue
        out[g] = float(np.mean(itae[a]) / np.mean(itae_ref[b])) if a.any() else math.inf
    return out


# ------------------------------------------------------------------------------- scoring

def evaluate(theta, delta, *, lam_bounds=(0.1, 2.0), t_final=30.0, dt=1e-3, n=DEFAULT_N,
             names=None, goals=None, devices=None, log=None, paper_theta=None,
             base: dict | None = None) -> dict:
    """The five judged ratios of ``theta`` against the paper's gains on ``n`` scenarios of
    each named shifted distribution (true sign, float64). Returns ``{"n", "t_final", "dt",
    "lam_bounds", "distributions": {name: {"seed", "what", "ratios", "goal_met",
    "all_met", "paper_success", "groups"}}, "all_met", "time_s"}``."""
    import spacejax as sj

    from .engine import RolloutSettings, population_metrics
    from .params import from_gains
    from .problem import Goals, goal_met, statistics
    from .engine import TERMS
    from .report import holdout_ratios

    n = check_size(n)
    log = log or (lambda m: None)
    goals = Goals() if goals is None else goals
    delta = np.asarray(delta, float)
    paper = from_gains(sj.paper_gains(), delta).theta if paper_theta is None else paper_theta
    settings = RolloutSettings(t_final=float(t_final), dt=float(dt), dtype="float64",
                               lam_bounds=tuple(float(x) for x in lam_bounds))
    t0 = time.perf_counter()
    table = {}
    ii, idv = TERMS.index("itae"), TERMS.index("diverged")
    for s in family(names):
        log(f"robustness: {n} scenarios of '{s.name}' (seed {s.seed}) ...")
        sc = s.sample(n, base=base, t_final=float(t_final))
        terms = population_metrics(np.stack([np.asarray(theta, float), paper]), sc, delta,
                                   settings, devices=devices)
        st = [statistics(t, goals) for t in terms]
        rat = holdout_ratios(st[0], st[1])
        met = goal_met(rat, goals)
        ok = [t[:, idv] == 0 for t in terms]
        grp = group_ratios(terms[0][:, ii], terms[1][:, ii], ok[0], ok[1], group_masks(sc))
        table[s.name] = {"seed": s.seed, "what": s.what, "ratios": rat,
                         "goal_met": met, "all_met": all(met.values()),
                         "paper_success": st[1]["success"], "groups": grp}
    return {"n": n, "t_final": float(t_final), "dt": float(dt),
            "lam_bounds": [float(x) for x in lam_bounds], "distributions": table,
            "all_met": all(v["all_met"] for v in table.values()),
            "time_s": time.perf_counter() - t0}


def markdown(rob: dict, goals=None) -> str:
    """The robustness table: one row per distribution, the five ratios, goals met."""
    from .problem import Goals

    goals = Goals() if goals is None else goals
    s = ("| distribution (seed) | ITAE | success (paper's) | τ p99 | chattering | λ̂ error | "
         "goals |\n|---|---|---|---|---|---|---|\n")
    for name, v in rob["distributions"].items():
        r = v["ratios"]
        miss = [k for k, ok in v["goal_met"].items() if not ok]
        s += (f"| {name} ({v['seed']}) | {r['itae']:.3f} | {100 * r['success']:.1f} % "
              f"({100 * v['paper_success']:.1f} %) | {r['tau']:.3f} | {r['chattering']:.3f} | "
              f"{r['lam']:.3f} | {'all met' if not miss else 'missed: ' + ', '.join(miss)} |\n")
    return s


def describe() -> str:
    return "\n".join(f"* `{s.name}` (seed {s.seed}): {s.what}" for s in FAMILY)


# ------------------------------------------------------------------------------- CLI

def _theta_of(doc: dict, path) -> tuple:
    from .params import THETA_NAMES

    try:
        theta = np.array([float(doc["theta"][k]) for k in THETA_NAMES])
        delta = np.array([float(x) for x in doc["constraint"]["delta"]])
    except (KeyError, TypeError, ValueError):
        theta = None
    if theta is None or delta.shape != (2,) or not np.all(np.isfinite(theta)) or \
            not np.all(np.isfinite(delta)) or not np.all(delta > 0):
        raise ValueError(f"--gains {path}: not a tuned-gains file (needs 'theta' with "
                         f"{', '.join(THETA_NAMES)} and 'constraint.delta', as "
                         f"tuned_gains.json has)")
    return theta, delta


def parser():
    from spacejax.cli.common import Parser

    p = Parser(prog=PROG, description="Score a gains file against the paper's gains on the "
               "named shifted scenario distributions (five ratios and goals per distribution).")
    p.add_argument("--gains", default=None, metavar="FILE",
                   help="a tuned_gains.json, or 'default' (the shipped gains); required "
                   "unless --list")
    p.add_argument("--distributions", default=None, metavar="A,B",
                   help=f"names among {', '.join(NAMES)} (default: all)")
    p.add_argument("--robustness", "--n", dest="n", type=int, default=DEFAULT_N,
                   help=f"scenarios per distribution (default {DEFAULT_N})")
    p.add_argument("--lam-bounds", default=None, metavar="LO,HI",
                   help="lam_hat projection (default: the gains file's)")
    p.add_argument("--out", default=None, metavar="FILE.json", help="also write the table as JSON")
    p.add_argument("--list", action="store_true", help="list the distributions and exit")
    p.add_argument("--quiet", action="store_true")
    return p


def _run(argv) -> int:
    a = parser().parse_args(argv)
    if a.list:
        print(describe())
        return 0
    if a.gains is None:
        raise UsageError("--gains FILE is required (a tuned_gains.json or 'default'), "
                         "unless --list")
    check_size(a.n, "--robustness")
    names = None if a.distributions is None else [x.strip() for x in a.distributions.split(",")]
    family(names)
    from .gainsfile import load_document

    try:
        doc = load_document(a.gains)
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"--gains {a.gains}: cannot read it as JSON "
                         f"({' '.join(str(e).split())})") from None
    theta, delta = _theta_of(doc, a.gains)
    if a.lam_bounds is not None:
        try:
            lb = tuple(float(x) for x in a.lam_bounds.split(","))
        except ValueError:
            lb = ()
        if len(lb) != 2 or not all(math.isfinite(x) for x in lb) or not 0 < lb[0] < lb[1]:
            raise ValueError(f"--lam-bounds {a.lam_bounds!r} is invalid: must be LO,HI "
                             f"with 0 < LO < HI")
    else:
        c = doc.get("controller", {})
        lb = tuple(c.get("lam_bounds", (0.1, 2.0))) if isinstance(c, dict) else (0.1, 2.0)
    cfg = doc.get("config", {}) if isinstance(doc.get("config"), dict) else {}
    t_final, dt = float(cfg.get("t_final", 30.0)), float(cfg.get("dt", 1e-3))
    check_out_file(a.out)
    from spacejax import xla

    if not xla.backends_started():
        xla.configure(small_loops=True, reproducible=False)  # the tuner CLI's code generation
    import jax

    jax.config.update("jax_enable_x64", True)
    from .problem import Goals

    goals = Goals(**{k: v for k, v in cfg.get("goals", {}).items()}) if cfg.get("goals") else Goals()
    log = (lambda m: None) if a.quiet else (lambda m: print(m, file=sys.stderr, flush=True))
    rob = evaluate(theta, delta, lam_bounds=lb, t_final=t_final, dt=dt, n=a.n, names=names,
                   goals=goals, log=log)
    rob["gains"] = str(a.gains)
    print(markdown(rob, goals), end="")
    print("all goals met on every distribution" if rob["all_met"] else
          "goals missed on: " + ", ".join(k for k, v in rob["distributions"].items()
                                          if not v["all_met"]))
    if a.out is not None:
        from spacejax.io import write_json

        write_json(a.out, rob)
    return 0


__all__ = ["Shift", "FAMILY", "NAMES", "SEEDS", "family", "evaluate", "markdown",
           "group_masks", "group_ratios", "check_size", "main", "describe"]

main = command(PROG, _run)

if __name__ == "__main__":
    sys.exit(main())


# ------------------------------------------------------------------------------- mixtures

def concat(batches):
    """One Scenarios batch of several (numpy leaves, in order)."""
    import jax

    batches = [b.numpy() for b in batches]
    return jax.tree_util.tree_map(lambda *xs: np.concatenate(xs, axis=0), *batches)


def mixture_counts(minibatch: int, share: float, members: int) -> tuple[int, int]:
    """(base, per member) scenarios of one minibatch of the mixture: each of ``members``
    shifted distributions gets floor(share x minibatch / members), the base distribution
    the rest."""
    per = int(math.floor(share * minibatch / members)) if members else 0
    return minibatch - per * members, per


def mixture(base_dist, seeds: list, n: int, minibatch: int, share: float, *,
            base: dict | None = None, t_final: float = 30.0):
    """``n`` scenarios (a multiple of ``minibatch``) in minibatches of equal composition:
    each minibatch holds ``mixture_counts(...)[0]`` scenarios of ``base_dist`` and as many of
    every member of :data:`FAMILY` as ``share`` gives; ``seeds`` = (base seed, one seed per
    member). Returns (scenarios, component index (n,): 0 base, 1.. the members)."""
    from spacejax.sweep import sample_scenarios

    parts = n // minibatch
    nb, per = mixture_counts(minibatch, share, len(FAMILY))
    own = sample_scenarios(seeds[0], nb * parts, base_dist).numpy()
    mem = [s.distribution(base, t_final) for s in FAMILY]
    comps = [sample_scenarios(sd, per * parts, d).numpy() for sd, d in zip(seeds[1:], mem)] \
        if per else []
    chunks, label = [], []
    for k in range(parts):
        chunks.append(own.take(np.arange(k * nb, (k + 1) * nb)))
        label += [0] * nb
        for i, c in enumerate(comps):
            chunks.append(c.take(np.arange(k * per, (k + 1) * per)))
            label += [i + 1] * per
    return concat(chunks), np.asarray(label)
