"""The fidelity gate: does a gradient estimator agree with finite differences of the
*true-sign* batch statistics the tuner uses?

For every term the gradient tuner uses (batch statistics of the true-sign rollout: mean
post-fault ITAE, the torque tail mean, mean chattering, mean lam_hat error, the success
hinge of :func:`tuning.search.batch_gradients`) and every searched theta entry (log-gains
and the rho logits; alpha is not searched), on ``draws`` independent draws of ``n``
training scenarios each:

* ``fd``: central finite differences of the true-sign statistic, steps ``h`` (0.05 and 0.1
  in theta units: 5 % and 10 % of a gain), common scenarios within a draw; mean and
  standard error over the draws;
* the estimator's mean and standard error over the same draws, and its cost in rollouts
  per gradient (one rollout: one scenario simulated once);

Estimators (:data:`ESTIMATORS`):

* ``tanh``: pathwise derivatives of the tanh-sign rollout (forward mode, 8 tangents; the
  values stay true-sign); ``ste``: the straight-through sign;
* ``smooth``: antithetic Gaussian smoothing of the true-sign statistics (Suh et al. 2022):
  ``sum_m (f(theta + s u_m) - f(theta - s u_m)) u_m / (2 s M)`` over ``M`` Gaussian
  directions in the searched entries, common scenarios; unbiased for the smoothed
  true-sign objective;
* ``mixed``: ``tanh`` for the ITAE term, ``smooth`` for the others;
* ``fd``: central differences of the true-sign statistics along each searched entry, step
  ``sigma``, on a minibatch (the gradient tuner's ``--grad-estimator fd``). Since the gate's
  own reference is a finite difference too, ``fd`` is measured on draws of its own (seeds
  ``seed + FD_DRAW_OFFSET + d``), never on the gate's scenarios: the check is then whether
  a slope measured on 64 scenarios holds on 64 others.

**Pass rule**: every significant FD slope (|FD| > 2 SE at step 0.1) is matched in sign by
the estimator's mean, and the cosine between the estimator's gradient of the objective the
gradient tuner minimises (its augmented Lagrangian with zero multipliers:
``log ITAE ratio + sum_c mu/2 max(0, g_c)^2``, :class:`tuning.search.GradientAL`) and its
FD is >= 0.9.

``python -m tuning.gradcheck --estimator NAME --at paper|default|between|FILE`` prints the
table and the verdict (exit 0 either way; exit 2 for bad input). docs/tuning.md section 5.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time

import numpy as np

from spacejax.cli.common import check_out_file, command

from .engine import TERMS, RolloutSettings, population_grads, population_metrics
from .params import THETA_NAMES

PROG = "python -m tuning.gradcheck"
ESTIMATORS = ("tanh", "ste", "smooth", "mixed", "fd")
#: the ``fd`` estimator's draws: seeds of their own (see the module docstring)
FD_DRAW_OFFSET = 1000
#: the batch statistics the gradient tuner uses (tuning.search.batch_gradients)
STATS = ("itae", "tau", "chattering", "lam", "success")
#: searched theta entries (alpha is not: tuning.search.FIXED)
SEARCHED = tuple(i for i in range(len(THETA_NAMES)) if i != 2)
#: the penalty of the gradient tuner's augmented Lagrangian (TuneConfig.mu)
MU = 10.0
_I = {t: i for i, t in enumerate(TERMS)}
#: cost of one tanh / ste Jacobian rollout in value rollouts (tuning.search.GRAD_COST)
from .search import GRAD_COST, axis_points  # noqa: E402

# kept for the earlier API (tests, benchmarks): the batch means of four terms
CHECKED = ("itae", "chattering", "max_tau", "lam_error")


def _means(terms) -> np.ndarray:
    ok = terms[..., TERMS.index("diverged")] == 0
    w = ok / np.maximum(ok.sum(axis=-1, keepdims=True), 1)
    return np.einsum("...n,...nk->...k", w, np.where(ok[..., None], terms, 0.0))


# ----------------------------------------------------------------------------- statistics

def batch_stats(terms, goals) -> np.ndarray:
    """(len(STATS),) true-sign batch statistics of one candidate's terms (N, 6)."""
    from .problem import SUCCESS_TOL, tail_mean

    t = np.asarray(terms, float)
    ok = (t[:, _I["diverged"]] == 0) & np.all(np.isfinite(t), axis=1)
    if ok.sum() < 2:
        return np.full(len(STATS), np.nan)
    v = t[ok]
    r = v[:, _I["rms_last"]] / SUCCESS_TOL
    return np.array([v[:, _I["itae"]].mean(), tail_mean(v[:, _I["max_tau"]], goals.tau_tail),
                     v[:, _I["chattering"]].mean(), v[:, _I["lam_error"]].mean(),
                     float(np.mean(np.maximum(r - 0.5, 0.0)))])


def pathwise_grads(val, jac, goals) -> np.ndarray:
    """(len(STATS), 8) derivatives of :func:`batch_stats` from per-scenario Jacobians
    (N, 6, 8) (the rows of :func:`tuning.search.batch_gradients`, unnormalised)."""
    from .problem import SUCCESS_TOL, tail_count

    ok = (val[:, _I["diverged"]] == 0) & np.all(np.isfinite(val), axis=1) & \
        np.all(np.isfinite(jac.reshape(len(val), -1)), axis=1)
    v, J = val[ok], jac[ok]
    tau = v[:, _I["max_tau"]]
    top = np.argsort(tau)[-tail_count(len(tau), goals.tau_tail):]
    r = v[:, _I["rms_last"]] / SUCCESS_TOL
    act = r > 0.5
    return np.stack([J[:, _I["itae"]].mean(axis=0), J[top, _I["max_tau"]].mean(axis=0),
                     J[:, _I["chattering"]].mean(axis=0), J[:, _I["lam_error"]].mean(axis=0),
                     J[act, _I["rms_last"]].sum(axis=0) / SUCCESS_TOL / len(r)])


def objective(stats, ref_stats, goals, mu=MU) -> float:
    """The gradient tuner's objective with zero multipliers: log ITAE ratio + sum over the
    constraints of mu/2 max(0, g)^2 (g <= 0 feasible, relative to the training limits)."""
    g = constraint_values(stats, ref_stats, goals)
    return float(math.log(max(stats[0], 1e-300) / ref_stats[0])
                 + sum(mu / 2 * max(0.0, x) ** 2 for x in g))


def constraint_values(stats, ref_stats, goals) -> list:
    lim = goals.limits()
    return [stats[1] / ref_stats[1] / lim["tau"] - 1.0,
            stats[2] / ref_stats[2] / lim["chattering"] - 1.0,
            stats[3] / ref_stats[3] / lim["lam"] - 1.0, stats[4]]


def objective_grad(stats, dstats, ref_stats, goals, mu=MU) -> np.ndarray:
    """Chain rule of :func:`objective` from the statistics' gradients (len(STATS), 8)."""
    lim = goals.limits()
    g = constraint_values(stats, ref_stats, goals)
    scale = [1 / ref_stats[1] / lim["tau"], 1 / ref_stats[2] / lim["chattering"],
             1 / ref_stats[3] / lim["lam"], 1.0]
    out = dstats[0] / max(stats[0], 1e-300)
    for k in range(4):
        out = out + mu * max(0.0, g[k]) * scale[k] * dstats[k + 1]
    return out


# ----------------------------------------------------------------------------- the gate

@dataclasses.dataclass
class GateSettings:
    """What the gradient gate measures (``python -m tuning.gradcheck``; each field is the flag
    of the same name)."""

    estimator: str = "mixed"
    """the slope estimator(s) under test, comma-separated (:data:`ESTIMATORS`)"""
    n: int = 64
    """training scenarios per draw"""
    draws: int = 4
    """independent scenario draws (the finite difference's standard error needs >= 4)"""
    sigma: float = 0.1
    """the smoothing scale of the "smooth" and "mixed" estimators"""
    directions: int = 16
    """antithetic direction pairs of the smoothing estimators"""
    steps: tuple = (0.05, 0.1)
    """central-difference steps in theta units (0.1 is 10 % of a gain)"""
    t_final: float = 30.0
    """rollout horizon [s]"""
    dt: float = 1e-3
    """integration step [s]"""
    dtype: str = "float32"
    """rollout precision (the tuner's: float32)"""
    seed: int = 4242
    """the first draw's scenario seed"""

    def validate(self):
        names = [x.strip() for x in str(self.estimator).split(",")]
        if not all(x in ESTIMATORS for x in names) or len(set(names)) != len(names):
            raise ValueError(f"--estimator {self.estimator!r} is invalid: must be one of "
                             f"{', '.join(ESTIMATORS)} (or several, comma-separated)")
        for name, v, lo in (("--n", self.n, 4), ("--draws", self.draws, 4),
                            ("--directions", self.directions, 1)):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
                raise ValueError(f"{name} {v!r} is invalid: must be an integer >= {lo}"
                                 + (" (the FD's standard error needs >= 4 independent draws)"
                                    if name == "--draws" else ""))
        if not self.steps or not all(isinstance(h, (int, float)) and math.isfinite(h) and 0 < h <= 1
                                     for h in self.steps):
            raise ValueError(f"--h {','.join(map(str, self.steps))} is invalid: steps must be "
                             f"finite numbers in (0, 1] (theta units: 0.1 is 10 % of a gain)")
        if not (isinstance(self.sigma, (int, float)) and math.isfinite(self.sigma) and 0 < self.sigma <= 1):
            raise ValueError(f"--sigma {self.sigma!r} is invalid: must be a finite number in (0, 1]")
        from spacejax.rollout import n_steps_for

        for name, v in (("--t-final", self.t_final), ("--dt", self.dt)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} {v!r} is invalid: must be a finite number > 0")
        try:
            n_steps_for(self.t_final, self.dt)
        except ValueError as e:
            raise ValueError(f"--t-final {self.t_final!r} / --dt {self.dt!r}: "
                             f"{' '.join(str(e).split())}") from None
        if self.t_final > 120:
            raise ValueError(f"--t-final {self.t_final!r} is invalid: at most 120 s here (the "
                             f"gate runs (2 x entries x steps + directions) x n x draws rollouts)")
        if self.dtype not in ("float32", "float64"):
            raise ValueError(f"--dtype {self.dtype!r} is invalid: must be float32 or float64")
        if self.estimator in ("smooth", "mixed") and 2 * self.directions < 2:
            raise ValueError("--directions must be >= 1")
        return self

    def cost(self) -> float:
        """Rollouts per scenario of one gradient estimate (one estimator)."""
        smooth = 2 * self.directions
        return {"tanh": GRAD_COST, "ste": GRAD_COST, "smooth": smooth,
                "mixed": GRAD_COST + smooth, "fd": 2 * len(SEARCHED)}[self.estimator]


def _estimate(est, theta, batch, delta, settings, goals, gs, rng, devices):
    """(stats (5,), gradient (5, 8)) of one estimator on one draw."""
    dst = np.zeros((len(STATS), len(THETA_NAMES)))
    path = None
    if est in ("tanh", "ste", "mixed"):
        val, jac = population_grads(theta, batch, delta, settings, devices=devices,
                                    sign="ste" if est == "ste" else "tanh")
        path = pathwise_grads(val[0], jac[0], goals)
    if est in ("smooth", "mixed"):
        free = np.array(SEARCHED)
        u = rng.standard_normal((gs.directions, len(free)))
        pts = []
        for d in u:
            for sgn in (+1, -1):
                t = np.asarray(theta, float).copy()
                t[free] += sgn * gs.sigma * d
                pts.append(t)
        terms = population_metrics(np.stack(pts), batch, delta, settings, devices=devices)
        f = np.stack([batch_stats(t, goals) for t in terms])  # (2M, 5)
        diff = (f[0::2] - f[1::2]) / (2 * gs.sigma)  # (M, 5)
        sm = np.zeros((len(STATS), len(THETA_NAMES)))
        sm[:, free] = diff.T @ u / gs.directions
        dst = sm
    if est == "fd":
        terms = population_metrics(axis_points(theta, SEARCHED, gs.sigma), batch, delta,
                                   settings, devices=devices)
        f = np.stack([batch_stats(t, goals) for t in terms])  # (2 x entries, 5)
        dst[:, list(SEARCHED)] = ((f[0::2] - f[1::2]) / (2 * gs.sigma)).T
    if est in ("tanh", "ste"):
        dst = path
    elif est == "mixed":
        dst[0] = path[0]  # ITAE: the pathwise tanh slope
    return dst


def scaled_dist(t_final: float) -> dict:
    """The training distribution, its onset and ramp times scaled to a horizon other than
    30 s (so that a short check still sees post-fault tracking)."""
    from .config import TRAIN_DIST

    d = dict(TRAIN_DIST)
    if t_final != 30.0:
        for k in ("onset_min", "onset_max", "ramp_max"):
            d[k] = d[k] * t_final / 30.0
        d["ramp_min"] = 0.5 * t_final / 30.0
    return d


def run_gate(theta, delta, gs: GateSettings, *, goals=None, devices=None, log=None) -> dict:
    """The table of the gate at ``theta`` (see the module docstring)."""
    import spacejax as sj

    from .config import TuneConfig
    from .params import from_gains
    from .problem import Goals
    from .tuner import sample_batch

    gs.validate()
    log = log or (lambda m: None)
    goals = goals or TuneConfig().goals_()
    theta = np.asarray(theta, float)
    delta = np.asarray(delta, float)
    settings = RolloutSettings(t_final=float(gs.t_final), dt=float(gs.dt), dtype=gs.dtype)
    cfg = TuneConfig(t_final=float(gs.t_final), dt=float(gs.dt), dist=scaled_dist(gs.t_final))
    paper = from_gains(sj.paper_gains(), delta).theta
    fd = {h: [] for h in gs.steps}
    fd_obj = {h: [] for h in gs.steps}
    names = [x.strip() for x in gs.estimator.split(",")]
    est = {e: [] for e in names}
    est_obj = {e: [] for e in names}
    t_est = {e: 0.0 for e in names}
    rngs = {e: np.random.default_rng(gs.seed) for e in names}  # the same directions for each
    for d in range(gs.draws):
        log(f"draw {d + 1}/{gs.draws}: {gs.n} scenarios (seed {gs.seed + d}) ...")
        batch = sample_batch(cfg, gs.seed + d, gs.n)
        pts = np.concatenate([np.stack([theta, paper])]
                             + [axis_points(theta, SEARCHED, h) for h in gs.steps])
        terms = population_metrics(pts, batch, delta, settings, devices=devices)
        st = np.stack([batch_stats(t, goals) for t in terms])
        s0, ref = st[0], st[1]
        k = 2
        for h in gs.steps:
            g = np.zeros((len(STATS), len(THETA_NAMES)))
            go = np.zeros(len(THETA_NAMES))
            for i in SEARCHED:
                g[:, i] = (st[k] - st[k + 1]) / (2 * h)
                go[i] = (objective(st[k], ref, goals) - objective(st[k + 1], ref, goals)) / (2 * h)
                k += 2
            fd[h].append(g)
            fd_obj[h].append(go)
        for name in names:
            own = batch if name != "fd" else sample_batch(cfg, gs.seed + FD_DRAW_OFFSET + d, gs.n)
            t0 = time.perf_counter()
            e = _estimate(name, theta, own, delta, settings, goals, gs, rngs[name], devices)
            t_est[name] += time.perf_counter() - t0
            est[name].append(e)
            est_obj[name].append(objective_grad(s0, e, ref, goals))
    mean_se = lambda xs: (np.mean(xs, axis=0), np.std(xs, axis=0, ddof=1) / math.sqrt(len(xs)))
    fdm = {h: mean_se(fd[h]) for h in gs.steps}
    fdo = {h: np.mean(fd_obj[h], axis=0) for h in gs.steps}
    gates = [_verdict(name, dataclasses.replace(gs, estimator=name), fdm, fdo,
                      mean_se(est[name]), np.mean(est_obj[name], axis=0), t_est[name] / gs.draws)
             for name in names]
    return gates[0] if len(gates) == 1 else gates


def _verdict(name, gs, fdm, fdo, est_mse, eo, wall) -> dict:
    em, es = est_mse
    h_ref = max(gs.steps)
    rows, mismatches = [], []
    for a, stat in enumerate(STATS):
        for i in SEARCHED:
            f, se = fdm[h_ref][0][a, i], fdm[h_ref][1][a, i]
            sig = bool(abs(f) > 2 * se and se >= 0 and math.isfinite(f))
            ok = (not sig) or (np.sign(em[a, i]) == np.sign(f))
            if not ok:
                mismatches.append(f"{stat}/{THETA_NAMES[i]}")
            rows.append({"stat": stat, "entry": THETA_NAMES[i],
                         **{f"fd_{h:g}": float(fdm[h][0][a, i]) for h in gs.steps},
                         **{f"fd_se_{h:g}": float(fdm[h][1][a, i]) for h in gs.steps},
                         "est": float(em[a, i]), "est_se": float(es[a, i]),
                         "significant": sig, "sign_ok": bool(ok)})
    free = list(SEARCHED)
    a, b = eo[free], fdo[h_ref][free]
    cos = float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b))) if np.linalg.norm(a) * np.linalg.norm(b) > 0 else float("nan")
    passed = (not mismatches) and math.isfinite(cos) and cos >= 0.9
    return {"estimator": name, "settings": dataclasses.asdict(gs), "rows": rows,
            "objective": {"estimator": [float(x) for x in eo],
                          "fd": {f"{h:g}": [float(x) for x in fdo[h]] for h in gs.steps},
                          "cosine": cos},
            "mismatches": mismatches, "passed": bool(passed),
            "cost_rollouts_per_scenario": gs.cost(),
            "cost_rollouts": gs.cost() * gs.n, "estimator_wall_s": wall}


def markdown(gate: dict) -> str:
    gs = gate["settings"]
    hs = [f"{h:g}" for h in gs["steps"]]
    s = ("| d stat / d theta | " + " | ".join(f"FD h={h} (SE)" for h in hs)
         + f" | {gate['estimator']} (SE) | significant | sign |\n")
    s += "|---" * (4 + len(hs)) + "|\n"
    for r in gate["rows"]:
        s += (f"| {r['stat']} / {r['entry']} | "
              + " | ".join(f"{r['fd_' + h]:.4g} ({r['fd_se_' + h]:.2g})" for h in hs)
              + f" | {r['est']:.4g} ({r['est_se']:.2g}) | {'yes' if r['significant'] else 'no'} | "
              f"{'ok' if r['sign_ok'] else '**wrong**'} |\n")
    o = gate["objective"]
    s += (f"\nobjective (log ITAE ratio + mu/2 sum max(0, g)^2, mu = {MU:g}): cosine(estimator, "
          f"FD h={max(gs['steps']):g}) = {o['cosine']:.3f}; cost {gate['cost_rollouts_per_scenario']:g} "
          f"rollouts per scenario ({gate['cost_rollouts']:g} per gradient on {gs['n']}), "
          f"{gate['estimator_wall_s']:.1f} s per gradient; "
          + ("**PASS**" if gate["passed"] else
             "**FAIL** (" + (", ".join(gate["mismatches"]) + " wrong in sign; " if gate["mismatches"] else "")
             + f"cosine {'>=' if o['cosine'] >= 0.9 else '<'} 0.9)") + "\n")
    return s


# ----------------------------------------------------------------------------- the older check

def gradient_check(theta, batch, delta, settings: RolloutSettings, *, h=0.1,
                   params=("k11", "k12", "eps"), signs=("tanh", "ste"), devices=None) -> dict:
    """{param: {term: {"fd": float, sign: float, ...}}} at ``theta`` on ``batch``: central
    differences of the true-sign batch means against the mean pathwise derivatives (the
    single-draw check of the earlier docs)."""
    theta = np.asarray(theta, float)
    idx = [THETA_NAMES.index(p) for p in params]
    pts = []
    for i in idx:
        for s in (+1, -1):
            t = theta.copy()
            t[i] += s * h
            pts.append(t)
    vals = _means(population_metrics(np.stack(pts), batch, delta, settings, devices=devices))
    fd = (vals[0::2] - vals[1::2]) / (2 * h)
    path = {}
    for sg in signs:
        val, jac = population_grads(theta, batch, delta, settings, devices=devices, sign=sg)
        ok = (val[0][:, TERMS.index("diverged")] == 0) & np.all(
            np.isfinite(jac[0].reshape(len(batch), -1)), axis=1)
        path[sg] = jac[0][ok].mean(axis=0)
    out = {}
    for p, i, row in zip(params, idx, fd):
        out[p] = {t: {"fd": float(row[TERMS.index(t)]),
                      **{sg: float(path[sg][TERMS.index(t), i]) for sg in signs}}
                  for t in CHECKED}
    return out


# ----------------------------------------------------------------------------- CLI

def point(at: str):
    """(theta, delta, label) of ``--at``: "paper", "default" (the shipped gains), "between"
    (halfway in theta), or a tuned_gains.json."""
    import spacejax as sj

    from .gainsfile import load_document
    from .params import DELTA_FLOOR, from_gains

    def of_doc(doc, name):
        try:
            th = np.array([float(doc["theta"][k]) for k in THETA_NAMES])
            de = np.array([float(x) for x in doc["constraint"]["delta"]])
        except (KeyError, TypeError, ValueError):
            raise ValueError(f"--at {name}: not a tuned-gains file (needs 'theta' with "
                             f"{', '.join(THETA_NAMES)} and 'constraint.delta', as "
                             f"tuned_gains.json has)") from None
        if not (np.all(np.isfinite(th)) and de.shape == (2,) and np.all(de > 0)):
            raise ValueError(f"--at {name}: its theta or delta is not finite and positive")
        return th, de

    if at == "paper":
        delta = np.array([DELTA_FLOOR, 0.0927])
        return from_gains(sj.paper_gains(), delta).theta, delta, "paper"
    if at in ("default", "between"):
        th, de = of_doc(load_document("default"), "default")
        if at == "default":
            return th, de, "default"
        return 0.5 * (th + from_gains(sj.paper_gains(), de).theta), de, "between"
    try:
        doc = load_document(at)
    except (OSError, ValueError) as e:
        raise ValueError(f"--at {at}: cannot read it as a gains file "
                         f"({' '.join(str(e).split())})") from None
    th, de = of_doc(doc, at)
    return th, de, at


def parser():
    from spacejax.cli.common import Parser

    p = Parser(prog=PROG, description="the fidelity gate: a gradient estimator against "
               "finite differences of the true-sign batch statistics the tuner uses")
    p.add_argument("--estimator", default="mixed", help=f"one of {', '.join(ESTIMATORS)} (default mixed)")
    p.add_argument("--at", default="paper", help="paper, default, between, or a tuned_gains.json")
    p.add_argument("--gains", default=None, help=argparse_suppress())
    p.add_argument("--n", type=int, default=64, help="scenarios per draw (default 64, >= 4)")
    p.add_argument("--draws", type=int, default=4, help="independent draws (default 4, >= 4)")
    p.add_argument("--h", default="0.05,0.1", help="FD steps in theta units (default 0.05,0.1)")
    p.add_argument("--sigma", type=float, default=0.1,
                   help="smoothing scale, and the fd estimator's step (default 0.1)")
    p.add_argument("--directions", type=int, default=16,
                   help="Gaussian directions of the smoothing estimator (default 16)")
    p.add_argument("--t-final", type=float, default=30.0)
    p.add_argument("--dt", type=float, default=1e-3)
    p.add_argument("--dtype", default="float32", help="rollouts (default float32, the tuner's)")
    p.add_argument("--out", default=None, metavar="FILE.json")
    p.add_argument("--quiet", action="store_true")
    return p


def argparse_suppress():
    import argparse

    return argparse.SUPPRESS


def _steps(text) -> tuple:
    try:
        hs = tuple(float(x) for x in str(text).split(","))
    except ValueError:
        hs = ()
    if not hs or not all(math.isfinite(h) and 0 < h <= 1 for h in hs):
        raise ValueError(f"--h {text!r} is invalid: steps must be finite numbers in (0, 1] "
                         f"(theta units: 0.1 is 10 % of a gain), comma-separated")
    return hs


def _run(argv) -> int:
    a = parser().parse_args(argv)
    gs = GateSettings(estimator=a.estimator, n=a.n, draws=a.draws, steps=_steps(a.h),
                      sigma=a.sigma, directions=a.directions, t_final=a.t_final, dt=a.dt,
                      dtype=a.dtype).validate()
    at = a.gains if a.gains is not None else a.at  # --gains: the earlier flag
    from spacejax import xla

    if not xla.backends_started():  # before point() starts JAX: the tuner CLI's code
        xla.configure(small_loops=True, reproducible=False)
    theta, delta, label = point(at)
    check_out_file(a.out)
    import jax

    jax.config.update("jax_enable_x64", True)
    log = (lambda m: None) if a.quiet else (lambda m: print(m, file=sys.stderr, flush=True))
    gates = run_gate(theta, delta, gs, log=log)
    gates = gates if isinstance(gates, list) else [gates]
    for gate in gates:
        gate["at"] = label
        print(f"fidelity gate at {label}: estimator {gate['estimator']}, {gs.draws} draws of "
              f"{gs.n} scenarios, {gs.t_final:g} s ({gs.dtype})")
        print(markdown(gate))
    if a.out is not None:
        from spacejax.io import write_json

        write_json(a.out, gates if len(gates) > 1 else gates[0])
    return 0


__all__ = ["ESTIMATORS", "STATS", "GateSettings", "run_gate", "markdown", "batch_stats",
           "pathwise_grads", "objective", "objective_grad", "gradient_check", "point", "main"]

main = command(PROG, _run)

if __name__ == "__main__":
    sys.exit(main())
