"""Rare failure probabilities (1e-3 .. 1e-6) of a requirement over a scenario distribution,
by importance sampling from a proposal fitted by the cross-entropy method (the default),
subset simulation, or around design points found with the simulator's gradients.

**The standard space.** Every continuous input of :class:`~spacejax.ScenarioDistribution`
(residual gains, onsets, ramp durations, reference amplitudes and frequencies, masses and
inertias, initial errors, the controller's initial state: :data:`INPUTS`) is a uniform
``lo + Phi(u) (hi - lo)`` of one independent standard normal ``u`` (its inverse CDF). The
discrete inputs (how many joints fail, which one fails alone, which faults are ramps) have
at most nine :func:`configurations` with known probabilities,

    P(fail) = sum_c P(c) P(fail | c),

each with its own 24-dimensional standard space. Failures on either joint are two
configurations, so a proposal (or design point) per set of failing joints finds both
failure regions.

**The limit state** ``g(u)`` is the requirement's margin (:mod:`spacejax.requirements`,
the same syntax as the sweep's ``--require``) divided by its threshold's scale: failure
where ``g < 0``; with several requirements, the smallest. Values always come from the
controller as given (hard sign) through the sweep's executor, so a failure here is a
failure of the sweep.

**Methods** (``method=``):

* ``"cross-entropy"`` (the default; no gradients): the cross-entropy method (Rubinstein;
  Kurtz & Song 2013) fits a proposal over the whole input in levels: a probability per
  configuration and, per set of failing joints, a mixture of up to two Gaussians
  ``N(mu, Sigma)`` in the standard space, moved and shaped only in the coordinates that
  stand out of their noise. A tenth of the budget per level (elite fraction 0.1) until 0.1
  of a level fails; the rest is importance sampling from ``0.9 proposal + 0.1
  distribution`` (weights at most 10; a quarter of each failing-joint set's share spread
  over its configurations by their probabilities), with the normal interval of its
  standard error.
  Measured the most accurate of the four at 10^4 runs on tails that deepen gradually. On
  a margin that jumps its levels come down too slowly (case C of docs/reliability.md):
  when P(g <= level) at the third level is above ``0.1 x 0.4^2`` (about 1e-3 where the
  proposal follows the tail), the rest of the budget goes to subset simulation, and the
  result's ``method`` ("cross-entropy, then subset") and message say so.
* ``"subset"`` (no gradients): subset simulation (Au & Beck 2001) in the full standard
  space, the discrete inputs included as four more normals: nested levels of conditional
  failure, each sampled by chains of preconditioned Crank-Nicolson moves; the levels are
  planned to spend the whole budget, the standard error is the genealogical one (over the
  first-level ancestors of the failing samples) and the interval log-normal.
* ``"form-is"`` (uses gradients): FORM's design point ``u* = argmin |u|`` on
  ``g(u) = 0`` per configuration. Directions come from the gradient of a smoothed
  (tanh-sign) rollout's margin, forward mode (one ``jacfwd`` = 24 tangents), the distance
  from the true rollouts along that ray (a batched search on ``g``), iterated as in
  Hasofer-Lind / Rackwitz-Fiessler; the smoothed gradient only steers, it is never the
  answer. Then importance sampling from the defensive mixture
  ``0.9 N(u*, I) + 0.1 N(0, I)`` (weights bounded by 10).
* ``"mc"``: plain Monte Carlo from :func:`~spacejax.sample_scenarios` (the reference).

The estimate comes with an interval: for subset simulation log-normal around its
genealogical standard error, for the importance sampling methods the normal approximation
(the standard error from the weighted samples); with no failure at all,
the estimate is 0 and the interval's upper end is the exact Clopper-Pearson bound of the
runs drawn from the distribution itself (the defensive share), never 0. See
docs/reliability.md for the validation against brute force.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from .controllers import SMFTC, with_initial_state
from .faults import FaultScenario
from .params import RobotParams, paper_robot
from .reference import SineReference
from .rollout import PlantState, initial_state, n_steps_for, simulate
from .scenarios import ScenarioDistribution, Scenarios

__all__ = ["INPUTS", "METHODS", "Configuration", "configurations", "failure_probability",
           "ReliabilityResult", "scenarios_from_normals", "LimitState", "estimate",
           "MIN_BUDGET", "DEFAULT_METHOD"]

#: the continuous inputs, in the order of the standard-space coordinates
INPUTS = ("lam_1", "lam_2", "t_fault_1", "t_fault_2", "ramp_1", "ramp_2", "amplitude_1",
          "amplitude_2", "omega_1", "omega_2", "m0", "m1", "m2", "J0", "J1", "J2", "dq0_1",
          "dq0_2", "dqd0_1", "dqd0_2", "lam_hat0_1", "lam_hat0_2", "v0_1", "v0_2")
D = len(INPUTS)
METHODS = ("cross-entropy", "subset", "form-is", "mc")
#: the method :func:`failure_probability` and the command use unless told (measured the most
#: accurate at 10^4 runs, docs/reliability.md)
DEFAULT_METHOD = "cross-entropy"
#: smallest budget per method (rollouts): the searches need a few hundred
MIN_BUDGET = {"subset": 1000, "form-is": 1500, "cross-entropy": 1000, "mc": 100}
_DEFENSIVE = 0.1  # share of the importance samples drawn from N(0, I)
_RADII = np.linspace(0.5, 7.5, 15)  # the ray search's distances in the standard space
_Z = {0.9: 1.6448536269514722, 0.95: 1.959963984540054, 0.99: 2.5758293035489004}


# -- configurations and the standard space ---------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Configuration:
    """One value of the discrete inputs: which joints fail, which of those are ramps, and
    its probability under the distribution."""

    failing: tuple
    ramp: tuple
    prob: float

    @property
    def name(self) -> str:
        if not any(self.failing):
            return "no fault"
        parts = [f"joint {j + 1} {'ramp' if self.ramp[j] else 'step'}"
                 for j in range(2) if self.failing[j]]
        return " + ".join(parts)


def configurations(dist: ScenarioDistribution) -> list[Configuration]:
    """Every configuration of the discrete inputs with a probability > 0 (they sum to 1)."""
    p0, p1, p2 = (float(x) for x in np.asarray(dist.p_fail, float))
    pj1, pr = float(dist.p_joint1), float(dist.p_ramp)
    sets = [((False, False), p0), ((True, False), p1 * pj1), ((False, True), p1 * (1 - pj1)),
            ((True, True), p2)]
    out = []
    for failing, pf in sets:
        for ramp in itertools.product((False, True), repeat=2):
            if any(r and not f for r, f in zip(ramp, failing)):
                continue
            p = pf
            for f, r in zip(failing, ramp):
                if f:
                    p *= pr if r else 1 - pr
            if p > 0:
                out.append(Configuration(failing, ramp, p))
    return out


def _ranges(dist: ScenarioDistribution, nominal: RobotParams):
    """(lo, hi) of every input of INPUTS (equal where the input is not dispersed)."""
    f = lambda x: float(np.asarray(x, float))
    lo, hi = [], []

    def add(a, b, n=2):
        lo.extend([a] * n if np.ndim(a) == 0 else list(a))
        hi.extend([b] * n if np.ndim(b) == 0 else list(b))

    add(f(dist.lam_min), f(dist.lam_max))
    add(f(dist.onset_min), f(dist.onset_max))
    add(f(dist.ramp_min), f(dist.ramp_max))
    add(f(dist.amp_min), f(dist.amp_max))
    add(f(dist.omega_min), f(dist.omega_max))
    m, J = np.asarray(dist.m_rel, float), np.asarray(dist.J_rel, float)
    for names, rel in ((("m0", "m1", "m2"), m), (("J0", "J1", "J2"), J)):
        nom = np.array([f(getattr(nominal, n)) for n in names])
        add(nom * (1 - rel), nom * (1 + rel), 3)
    add(-f(dist.dq0_max), f(dist.dq0_max))
    add(-f(dist.dqd0_max), f(dist.dqd0_max))
    if dist.lam_hat0_min is not None:
        add(f(dist.lam_hat0_min), f(dist.lam_hat0_max))
    else:
        add(0.0, 0.0)
    v = 0.0 if dist.v0_max is None else f(dist.v0_max)
    add(-v, v)
    return np.array(lo), np.array(hi)


def _physical(u, failing, ramping, lo, hi, nominal):
    """One scenario's (robot, fault, reference, x0, lam_hat0, v0) from its standard normals
    ``u`` (D,) and configuration (jnp; differentiable in u)."""
    x = lo + jax.scipy.stats.norm.cdf(u) * (hi - lo)
    lam = jnp.where(failing, x[0:2], 1.0)
    t_fault = jnp.where(failing, x[2:4], 0.0)
    ramp = jnp.where(failing & ramping, x[4:6], 0.0)
    reference = SineReference(amplitude=x[6:8], omega=x[8:10],
                              phase=jnp.array([0.0, 0.5 * math.pi], x.dtype),
                              offset=jnp.zeros(2, x.dtype))
    robot = dataclasses.replace(
        jax.tree_util.tree_map(lambda a: jnp.asarray(a, x.dtype), nominal),
        m0=x[10], m1=x[11], m2=x[12], J0=x[13], J1=x[14], J2=x[15])
    x0 = initial_state(robot, reference, dq_r=x[16:18], qd_r=x[18:20])
    return robot, FaultScenario(t_fault=t_fault, lam=lam, ramp=ramp), reference, x0, \
        x[20:22], x[22:24]


@jax.jit
def _physical_batch(u, failing, ramping, lo, hi, nominal):
    return jax.vmap(_physical, in_axes=(0, 0, 0, None, None, None))(u, failing, ramping, lo,
                                                                     hi, nominal)


def _x64():
    if hasattr(jax, "enable_x64"):
        return jax.enable_x64(True)
    from jax.experimental import enable_x64  # pragma: no cover - older JAX

    return enable_x64()


def scenarios_from_normals(u, failing, ramping, dist: ScenarioDistribution,
                           nominal: RobotParams | None = None) -> Scenarios:
    """:class:`~spacejax.Scenarios` (numpy, float64) of the standard-space points ``u``
    (N, D) with their configurations (``failing``, ``ramping``: (N, 2) booleans): the
    physical scenarios, e.g. of design points, to simulate or sweep."""
    nominal = paper_robot() if nominal is None else nominal
    u = np.atleast_2d(np.asarray(u, float))
    if u.shape[1] != D:
        raise ValueError(f"u has shape {u.shape}: must be (N, {D}) (one coordinate per "
                         f"input of spacejax.reliability.INPUTS)")
    n = len(u)
    failing = np.broadcast_to(np.asarray(failing, bool), (n, 2))
    ramping = np.broadcast_to(np.asarray(ramping, bool), (n, 2))
    lo, hi = _ranges(dist, nominal)
    with _x64():
        nom = jax.tree_util.tree_map(lambda a: jnp.asarray(np.asarray(a, float)), nominal)
        out = jax.tree_util.tree_map(np.asarray, _physical_batch(
            jnp.asarray(u), jnp.asarray(failing), jnp.asarray(ramping), jnp.asarray(lo),
            jnp.asarray(hi), nom))
    robot, fault, reference, x0, lam_hat0, v0 = out
    return Scenarios(robot=robot, fault=fault, reference=reference, x0=PlantState(*x0),
                     index=np.arange(n), lam_hat0=None if dist.lam_hat0_min is None else lam_hat0,
                     v0=None if dist.v0_max is None else v0)


# -- the limit state -------------------------------------------------------------------------------

class LimitState:
    """``g(u)`` of requirements over a distribution through the simulator.

    ``value(u, cfg)`` (true sign, the sweep's executor) and ``gradient(u, cfg)`` (a
    smoothed rollout's margin and its gradient in u) take (N, D) points and (N,)
    configuration indices into ``configs``; ``runs`` counts the rollouts spent (a gradient
    costs D + 1).
    """

    def __init__(self, requirements, dist, controller, *, t_final, dt, dtype="float32",
                 nominal=None, chunk_size=64, sign_width=0.05):
        from .requirements import parse_requirement

        self.reqs = [parse_requirement(r) if isinstance(r, str) else r for r in requirements]
        self.dist, self.controller = dist, controller
        self.t_final, self.dt, self.dtype = float(t_final), float(dt), dtype
        self.nominal = paper_robot() if nominal is None else nominal
        self.chunk_size = chunk_size
        self.configs = configurations(dist)
        self.runs = 0
        self.scale = np.array([1.0 if r.metric == "status" else max(abs(r.threshold), 1e-12)
                               for r in self.reqs])
        self.sign_width = sign_width
        self._grad_fn = None

    def _cfg_arrays(self, cfg):
        cfg = np.asarray(cfg, int)
        failing = np.array([self.configs[c].failing for c in cfg], bool).reshape(-1, 2)
        ramping = np.array([self.configs[c].ramp for c in cfg], bool).reshape(-1, 2)
        return failing, ramping

    def margins(self, u, cfg):
        """(N, R) normalised margins of every requirement (NaN, "not applicable", as +inf)
        and the SweepResult."""
        from .requirements import evaluate
        from .sweep import ShortSweepWarning, run_sweep

        failing, ramping = self._cfg_arrays(cfg)
        n = len(u)
        pad = -n % self.chunk_size  # one block shape for every call: one compilation
        idx = np.minimum(np.arange(n + pad), n - 1)
        sc = scenarios_from_normals(np.asarray(u)[idx], failing[idx], ramping[idx], self.dist,
                                    self.nominal)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ShortSweepWarning)
            res = run_sweep(sc, self.controller, t_final=self.t_final, dt=self.dt,
                            chunk_size=self.chunk_size, dtype=self.dtype, nominal=self.nominal)
        res = dataclasses.replace(res, scenarios=sc.take(np.arange(n)), metrics=type(
            res.metrics)(*[np.asarray(a)[:n] for a in res.metrics]))
        self.runs += n
        m = np.column_stack([evaluate(r, res)[1] for r in self.reqs]) / self.scale
        return np.where(np.isnan(m), np.inf, m), res

    def value(self, u, cfg) -> np.ndarray:
        """g per point: the smallest normalised margin (failure where < 0)."""
        if len(u) == 0:
            return np.zeros(0)
        return self.margins(u, cfg)[0].min(axis=1)

    def _smooth(self):
        """jit of (u, failing, ramping, req index) -> (g, dg/du) with the tanh sign."""
        if self._grad_fn is not None:
            return self._grad_fn
        from .requirements import margin_of_metrics
        from .rollout import check_dtype

        c = self.controller
        if isinstance(c, SMFTC):
            c = dataclasses.replace(c, sign="tanh", sign_width=np.asarray(self.sign_width))
        lo, hi = (jnp.asarray(a) for a in _ranges(self.dist, self.nominal))
        dtype = np.dtype(check_dtype(self.dtype))
        reqs, scale = self.reqs, self.scale
        nominal = self.nominal
        sample_lh, sample_v0 = self.dist.lam_hat0_min is not None, self.dist.v0_max is not None
        t_final, dt = self.t_final, self.dt

        def g(u, failing, ramping, k):
            robot, fault, ref, x0, lh0, v0 = _physical(u, failing, ramping, lo.astype(u.dtype),
                                                       hi.astype(u.dtype), nominal)
            ctrl = with_initial_state(c, lh0 if sample_lh else None, v0 if sample_v0 else None)
            m = simulate(robot, ctrl, fault, ref, t_final=t_final, dt=dt, x0=x0, model=nominal,
                         metrics_only=True, dtype=dtype)
            outs = [jnp.asarray(margin_of_metrics(r, m, jnp), u.dtype) / s
                    for r, s in zip(reqs, scale)]
            return jnp.stack(outs)[k]

        def vg(u, failing, ramping, k):
            return g(u, failing, ramping, k), jax.jacfwd(g)(u, failing, ramping, k)

        self._grad_fn = jax.jit(jax.vmap(vg))
        return self._grad_fn

    def gradient(self, u, cfg, binding=None):
        """(g_smooth, grad) per point, of requirement ``binding`` (N,) (default the first
        numeric one)."""
        if all(r.metric == "status" for r in self.reqs):
            raise ValueError("method 'form-is' needs a numeric requirement (status has no "
                             "gradient): add one, or use method='cross-entropy'")
        numeric = [i for i, r in enumerate(self.reqs) if r.metric != "status"]
        k = np.full(len(u), numeric[0]) if binding is None else np.asarray(binding)
        k = np.where(np.isin(k, numeric), k, numeric[0])
        failing, ramping = self._cfg_arrays(cfg)
        fn = self._smooth()
        dtype = np.dtype(self.dtype)
        gs, grad = fn(jnp.asarray(u, dtype), jnp.asarray(failing), jnp.asarray(ramping),
                      jnp.asarray(k))
        self.runs += len(u) * (D + 1)
        return np.asarray(gs, float), np.asarray(grad, float)


# -- the estimators -------------------------------------------------------------------------------

@dataclasses.dataclass
class ReliabilityResult:
    """A failure-probability estimate.

    Attributes:
      estimate: P(fail).
      interval: (low, high) at ``confidence`` (``subset``: log-normal,
        ``estimate * exp(+-z sqrt(log(1 + rel_std_error^2)))``; the importance sampling
        methods: normal approximation; exact Clopper-Pearson for ``mc`` and when nothing
        failed).
      std_error, rel_std_error: of the estimate (rel: std_error / estimate, inf at 0).
      runs: rollouts spent (a forward-mode gradient counts D + 1).
      n_failures: failing samples seen in the estimation stage.
      design_points: :class:`~spacejax.Scenarios` of the design points (the most likely way
        to fail per configuration, physical units), or None; ``design`` describes them
        (configuration, probability, reliability index beta, FORM's Phi(-beta)).
      history: [(runs, estimate)] as the estimation stage went on.
      message: what the method could not do, if anything (e.g. no failure found).
    """

    estimate: float
    interval: tuple
    confidence: float
    std_error: float
    rel_std_error: float
    runs: int
    method: str
    n_failures: int
    design_points: Scenarios | None = None
    design: list = dataclasses.field(default_factory=list)
    history: list = dataclasses.field(default_factory=list)
    message: str = ""

    def to_dict(self) -> dict:
        return {"estimate": self.estimate, "interval": list(self.interval),
                "confidence": self.confidence, "std_error": self.std_error,
                "rel_std_error": self.rel_std_error, "runs": self.runs, "method": self.method,
                "n_failures": self.n_failures, "design": self.design,
                "history": [list(h) for h in self.history], "message": self.message}


def _z(confidence: float) -> float:
    if confidence in _Z:
        return _Z[confidence]
    from statistics import NormalDist

    return NormalDist().inv_cdf(0.5 + confidence / 2)


def _ray_search(ls: LimitState, cfg_idx, directions, radii=None):
    """Per configuration: the smallest radius r on ``radii`` (C, K) (default _RADII) along
    ``directions`` (C, D) with g(r d) < 0, refined by linear interpolation of g; (points
    (C, D), radius or inf, binding requirement index)."""
    C = len(cfg_idx)
    radii = np.broadcast_to(_RADII if radii is None else radii, (C, len(_RADII)))
    pts = (directions[:, None, :] * radii[:, :, None]).reshape(-1, D)
    cfg = np.repeat(cfg_idx, radii.shape[1])
    m, _ = ls.margins(pts, cfg)
    g = m.min(axis=1).reshape(C, radii.shape[1])
    bind = m.argmin(axis=1).reshape(C, radii.shape[1])
    out, rad, which = np.zeros((C, D)), np.full(C, np.inf), np.zeros(C, int)
    for c in range(C):
        neg = np.nonzero(g[c] < 0)[0]
        if not len(neg):
            continue
        i = neg[0]
        if i == 0:
            r = radii[c, 0]
        else:
            g0, g1 = g[c, i - 1], g[c, i]
            frac = g0 / (g0 - g1) if np.isfinite(g1) and g0 > g1 else 1.0
            r = radii[c, i - 1] + frac * (radii[c, i] - radii[c, i - 1])
            # the interpolated point is tried by the importance sampling, not trusted:
            # stay at the first radius that failed if g is not finite there
        out[c], rad[c], which[c] = r * directions[c], r, bind[c, i]
    return out, rad, which


def _design_points(ls: LimitState, rng, iterations: int = 3, per_level: int = 48,
                   levels: int = 6):
    """FORM design points per configuration: (points (C, D), radii, inf where none found).

    The failure region is located without gradients: a few cross-entropy levels
    (:func:`_cross_entropy`) give, per configuration, the failing sample nearest the
    origin. (Measured: starting instead from a pilot sample and descending along the
    smoothed gradient did not reach the torque-tail region of max_tau<=560 in 6 steps: the
    gradient of a maximum over time is informative only near its argmax.) The boundary on
    the ray from the origin through that sample is found on the true rollouts; then, as in
    HL-RF, the smoothed gradient at the boundary point gives the next direction, accepted
    only where a true-sign finite difference along it agrees in sign (the gradient check,
    per point), and kept when its boundary point lies nearer the origin. Inputs the
    requirement does not depend on get a zero gradient, so the design point is exactly 0
    there (the cross-entropy mean only approximately).
    """
    C = len(ls.configs)
    _, _, start, g_start, b_start = _cross_entropy(ls, rng, per_level, levels)
    best, best_r, binding = np.zeros((C, D)), np.full(C, np.inf), b_start.copy()
    fail = np.nonzero(g_start < 0)[0]
    if len(fail):
        rs = np.linalg.norm(start[fail], axis=1)
        dirs = start[fail] / rs[:, None]
        radii = np.linspace(1.0 / len(_RADII), 1.0, len(_RADII))[None, :] * rs[:, None]
        pts, r, b = _ray_search(ls, fail, dirs, radii)
        best[fail], best_r[fail], binding[fail] = pts, r, b
    for _ in range(iterations):
        active = np.nonzero(np.isfinite(best_r))[0]
        if not len(active):
            break
        g_s, grad = ls.gradient(best[active], active, binding[active])
        norm = np.linalg.norm(grad, axis=1)
        ok = norm > 0
        new_dirs = -grad / np.where(ok, norm, 1.0)[:, None]
        # gradient check along the new direction: true-sign central difference at the
        # boundary point; the smoothed slope must have its sign
        h = 0.25
        pair = np.concatenate([best[active] + h * new_dirs, best[active] - h * new_dirs])
        gv = ls.value(pair, np.concatenate([active, active]))
        fd = (gv[:len(active)] - gv[len(active):]) / (2 * h)
        ok &= fd < 0  # the smoothed slope along -grad/|grad| is -|grad| < 0
        if not ok.any():
            break
        pts, r, b = _ray_search(ls, active[ok], new_dirs[ok])
        improved = False
        for j, c in enumerate(active[ok]):
            if r[j] < best_r[c] - 1e-3:
                best[c], best_r[c], binding[c] = pts[j], r[j], b[j]
                improved = True
        if not improved:
            break
    return best, best_r


def _cross_entropy(ls: LimitState, rng, per_level: int, levels: int = 8, rho: float = 0.1):
    """Cross-entropy levels per configuration: (proposal means (C, D), reached,
    the failing sample nearest the origin (C, D), its g (inf where none failed) and its
    binding requirement)."""
    C = len(ls.configs)
    mu = np.zeros((C, D))
    reached = np.zeros(C, bool)
    near, g_near, b_near = np.zeros((C, D)), np.full(C, np.inf), np.zeros(C, int)
    for _ in range(levels):
        active = np.nonzero(~reached)[0]
        if not len(active):
            break
        cfg = np.repeat(active, per_level)
        u = mu[cfg] + rng.standard_normal((len(cfg), D))
        m, _ = ls.margins(u, cfg)
        g, b = m.min(axis=1), m.argmin(axis=1)
        for j, c in enumerate(active):
            sl = slice(j * per_level, (j + 1) * per_level)
            uc, gc = u[sl], g[sl]
            fails = np.nonzero(gc < 0)[0]
            if len(fails):
                k = fails[np.argmin(np.linalg.norm(uc[fails], axis=1))]
                if not np.isfinite(g_near[c]) or np.linalg.norm(uc[k]) < np.linalg.norm(near[c]):
                    near[c], g_near[c], b_near[c] = uc[k], gc[k], b[sl][k]
            level = max(np.quantile(gc, rho), 0.0)
            elite = gc <= level
            if not elite.any():
                continue
            # likelihood ratio N(0, I) / N(mu, I) of the elites
            lw = -uc[elite] @ mu[c] + 0.5 * mu[c] @ mu[c]
            w = np.exp(lw - lw.max())
            new = (w[:, None] * uc[elite]).sum(axis=0) / w.sum()
            # an input the failures do not depend on has a weighted elite mean of 0 up to
            # noise ~ 1/sqrt(n_eff): keep the coordinates that stand out of it (else the
            # proposal drifts in two dozen irrelevant directions and the weights degenerate)
            n_eff = w.sum() ** 2 / (w ** 2).sum()
            mu[c] = np.where(np.abs(new) > 3.0 / math.sqrt(n_eff), new, 0.0)
            reached[c] = level <= 0.0
    return mu, reached, near, g_near, b_near


def _too_slow(levels, rho, check_level=3, drop=0.4) -> bool:
    """Whether the cross-entropy levels come down too slowly to reach the failure region:
    at level ``check_level`` (not yet at 0) the estimated P(g <= level) is above
    ``rho drop^(check_level - 1)``, i.e. it came down by less than ``drop`` per level
    after the first, where a proposal that follows the tail gives about ``rho``. Measured
    (docs/reliability.md): at level 3, P(g <= level) was 0.0031-0.0042 on case A and
    0.0062-0.013 on B (seeds 0-4), 0.021-0.051 on case C (seeds 0-9), whose margin jumps
    and whose levels never reached."""
    if len(levels) < check_level:
        return False
    lv = levels[check_level - 1]
    return lv["level"] > 0.0 and lv["p_level"] > rho * drop ** (check_level - 1)


def _log_phi(u):
    return -0.5 * np.einsum("ij,ij->i", u, u) - 0.5 * u.shape[1] * math.log(2 * math.pi)


def _log_normal(u, mu, chol):
    """log N(u; mu, L L^T) per row, L lower triangular (D, D)."""
    z = np.linalg.solve(chol, (u - mu).T).T
    return (-0.5 * np.einsum("ij,ij->i", z, z) - np.log(np.diag(chol)).sum()
            - 0.5 * u.shape[1] * math.log(2 * math.pi))


def _fit_gaussian(u, w, sigma_min: float, full: bool):
    """The weighted mean and covariance of the elites ``u`` (weights ``w``), kept at
    N(0, I) in every coordinate that does not stand out of its noise: a mean beyond
    ``3 / sqrt(n_eff)`` or a standard deviation beyond ``1 +- 3 / sqrt(2 n_eff)``. The
    covariance is fitted on those coordinates only (``full``: with their correlations, else
    diagonal), its eigenvalues at least ``sigma_min^2``. None when n_eff < 5."""
    n_eff = w.sum() ** 2 / (w ** 2).sum()
    if n_eff < 5:
        return None
    m = (w[:, None] * u).sum(axis=0) / w.sum()
    dev = u - m
    s = np.sqrt((w[:, None] * dev ** 2).sum(axis=0) / w.sum())
    moved = (np.abs(m) > 3.0 / math.sqrt(n_eff)) | (np.abs(s - 1.0) > 3.0 / math.sqrt(2 * n_eff))
    mu, cov = np.where(moved, m, 0.0), np.eye(u.shape[1])
    k = np.nonzero(moved)[0]
    if len(k):
        block = (w[:, None] * dev[:, k]).T @ dev[:, k] / w.sum()
        if not full:
            block = np.diag(np.diag(block))
        lam, vec = np.linalg.eigh(block)
        cov[np.ix_(k, k)] = (vec * np.maximum(lam, sigma_min ** 2)) @ vec.T
    return mu, cov


def _weighted_gaussian(X, w, sigma_min, full):
    m = (w[:, None] * X).sum(axis=0) / w.sum()
    dev = X - m
    block = (w[:, None] * dev).T @ dev / w.sum()
    if not full:
        block = np.diag(np.diag(block))
    lam, vec = np.linalg.eigh(block)
    return m, (vec * np.maximum(lam, sigma_min ** 2)) @ vec.T


def _log_normal_full(X, m, cov):
    return _log_normal(X, m, np.linalg.cholesky(cov))


def _fit_mixture(u, w, sigma_min: float, full: bool, components: int):
    """:func:`_fit_gaussian` with up to ``components`` Gaussians (EM on the weighted
    elites, in the coordinates that stand out; the rest N(0, 1)): a list of (weight, mean,
    covariance). A second component is kept only where it raises the weighted
    log-likelihood by more than BIC's penalty for its parameters (at n_eff samples) and
    holds at least 5 % of the weight; else one Gaussian."""
    one = _fit_gaussian(u, w, sigma_min, full)
    if one is None:
        return None
    mu1, cov1 = one
    k = np.nonzero((mu1 != 0.0) | (np.abs(np.diag(cov1) - 1.0) > 1e-12))[0]
    n_eff = w.sum() ** 2 / (w ** 2).sum()
    if components < 2 or len(k) == 0 or n_eff < 40:
        return [(1.0, mu1, cov1)]
    X, wn = u[:, k], w / w.sum()
    m = wn @ X
    lam, vec = np.linalg.eigh((wn[:, None] * (X - m)).T @ (X - m))
    side = (X - m) @ vec[:, -1] >= 0
    resp = np.stack([~side, side], axis=1).astype(float)
    dim = len(k)
    for _ in range(30):
        nk = wn @ resp
        if nk.min() < 0.05:
            return [(1.0, mu1, cov1)]
        comps = [(nk[c],) + _weighted_gaussian(X, wn * resp[:, c], sigma_min, full)
                 for c in range(2)]
        logp = np.stack([math.log(pc) + _log_normal_full(X, mc, cc) for pc, mc, cc in comps],
                        axis=1)
        top = logp.max(axis=1, keepdims=True)
        resp = np.exp(logp - top)
        resp /= resp.sum(axis=1, keepdims=True)
    ll2 = float(wn @ (top[:, 0] + np.log(np.exp(logp - top).sum(axis=1))))
    ll1 = float(wn @ _log_normal_full(X, mu1[k], cov1[np.ix_(k, k)]))
    extra = dim + (dim * (dim + 1) // 2 if full else dim) + 1
    if n_eff * (ll2 - ll1) <= 0.5 * extra * math.log(n_eff):
        return [(1.0, mu1, cov1)]
    out = []
    for pc, mc, cc in comps:
        mu, cov = np.zeros(u.shape[1]), np.eye(u.shape[1])
        mu[k], cov[np.ix_(k, k)] = mc, cc
        out.append((float(pc), mu, cov))
    return out


def _adaptive_cross_entropy(ls: LimitState, rng, budget: int, rho: float = 0.1,
                            max_levels: int = 6, smooth: float = 0.7, sigma_min: float = 0.5,
                            full: bool = True, components: int = 2, check_level: int = 3,
                            within: float = 0.25):
    """The cross-entropy method (Rubinstein; Kurtz & Song 2013) over the whole input:
    the proposal is a categorical ``q`` over the configurations times, per set of failing
    joints, a mixture of up to ``components`` Gaussians ``N(mu, Sigma)`` in the standard
    space. Each level draws ``budget / 10`` scenarios, takes the ``rho`` quantile of g as
    its level (0 once that many fail) and refits ``q`` and the Gaussians to the elites
    weighted by their likelihood ratio p / q (:func:`_fit_mixture`: only the coordinates
    that stand out of their noise move, else the proposal drifts in the two dozen inputs a
    failure does not depend on and the weights degenerate; a single Gaussian is smoothed,
    ``smooth`` new and the rest old, as is ``q``). The levels stop when the level stalls
    (not lower twice in a row) or after ``max_levels``. The rest of the budget is
    importance sampling from the defensive mixture ``0.9 q N(mu, Sigma) + 0.1 p N(0, I)``
    (p the configurations' probabilities), whose weight p phi / mixture is at most 10;
    before it, a share ``within`` of q's probability of each set of failing joints is
    spread over that set's configurations in proportion to p (measured: on case B of
    docs/reliability.md the intervals then held P on 19/20 seeds, 15/20 without).
    Where the levels come down too slowly (:func:`_too_slow` at level ``check_level``),
    it stops there and returns only levels, reached, ``slow=True`` and the runs spent.

    Returns a dict: estimate, se, failures, history, levels, reached, slow, the fitted proposal,
    the most likely failing sample per set of failing joints (highest p(c) phi(u); the
    most likely first) and the
    number of samples drawn from the distribution itself (the first level and the
    defensive share: the zero-failure bound)."""
    probs = np.array([c.prob for c in ls.configs])
    C = len(probs)
    groups = sorted({c.failing for c in ls.configs})
    grp = np.array([groups.index(c.failing) for c in ls.configs])
    G = len(groups)
    q = probs.copy()
    # per group: a mixture of (weight, mean, covariance, its Cholesky factor)
    mix = [[(1.0, np.zeros(D), np.eye(D), np.eye(D))] for _ in range(G)]
    per = max(100, budget // 10)
    start = ls.runs
    best = {}  # group -> (log density, u, configuration)

    def draw(cfg, z, pick):
        u = np.empty_like(z)
        for j in range(G):
            cum = np.cumsum([c[0] for c in mix[j]])
            comp = np.minimum(np.searchsorted(cum / cum[-1], pick), len(cum) - 1)
            for c, (_, m, _, L) in enumerate(mix[j]):
                sel = (grp[cfg] == j) & (comp == c)
                u[sel] = m + z[sel] @ L.T
        return u

    def log_q(u, cfg):
        out = np.zeros(len(u))
        for j in range(G):
            sel = grp[cfg] == j
            if sel.any():
                parts = [math.log(pc) + _log_normal(u[sel], m, L) for pc, m, _, L in mix[j]]
                out[sel] = np.logaddexp.reduce(np.stack(parts), axis=0)
        return np.log(np.maximum(q[cfg], 1e-300)) + out

    def note_failures(u, cfg, g):
        lp = np.log(probs[cfg]) + _log_phi(u)
        for i in np.nonzero(g < 0)[0]:
            j = grp[cfg[i]]
            if j not in best or lp[i] > best[j][0]:
                best[j] = (lp[i], u[i].copy(), int(cfg[i]))

    levels, reached, plain, slow = [], False, 0, False
    for _ in range(max_levels):
        if budget - (ls.runs - start) < 2 * per:
            break
        cfg = rng.choice(C, per, p=q)
        u = draw(cfg, rng.standard_normal((per, D)), rng.random(per))
        g = ls.value(u, cfg)
        plain += per if not levels else 0
        note_failures(u, cfg, g)
        logw = np.log(probs[cfg]) + _log_phi(u) - log_q(u, cfg)
        level = max(float(np.quantile(g, rho)), 0.0)
        elite = g <= level
        # P(g <= level) under the distribution, from this level's weighted samples: about
        # rho^k at level k when the proposal follows the tail
        p_level = float(np.mean(np.exp(logw) * elite))
        levels.append({"level": level, "failures": int((g < 0).sum()), "p_level": p_level})
        slow = _too_slow(levels, rho, check_level)
        if slow:
            break
        # stalled: the level did not come down twice in a row (once can be noise); the rest
        # of the budget goes to the sampling
        stalled = len(levels) >= 3 and level >= levels[-2]["level"] >= levels[-3]["level"]
        if not elite.any() or not np.isfinite(level) or stalled:
            break
        w = np.where(elite, np.exp(logw - logw[elite].max()), 0.0)
        q = smooth * np.bincount(cfg, weights=w, minlength=C) / w.sum() + (1 - smooth) * q
        for j in range(G):
            sel = (grp[cfg] == j) & elite
            fit = _fit_mixture(u[sel], w[sel], sigma_min, full, components) \
                if sel.sum() > 1 else None
            if fit is None:
                continue
            if len(fit) == 1 and len(mix[j]) == 1:  # one Gaussian: smoothed
                _, m0, c0, _ = mix[j][0]
                fit = [(1.0, smooth * fit[0][1] + (1 - smooth) * m0,
                        smooth * fit[0][2] + (1 - smooth) * c0)]
            mix[j] = [(pc, m, c, np.linalg.cholesky(c)) for pc, m, c in fit]
        if level <= 0.0:
            reached = True
            break
    spent = ls.runs - start
    if slow:
        return {"levels": levels, "reached": False, "slow": True, "spent": spent}
    n = budget - spent
    if within > 0:  # a share of each group's mass spread over its configurations by prior
        mass = np.bincount(grp, weights=q, minlength=G)
        prior = np.bincount(grp, weights=probs, minlength=G)
        q = (1 - within) * q + within * probs * mass[grp] / np.maximum(prior[grp], 1e-300)
        q = q / q.sum()
    defensive = rng.random(n) < _DEFENSIVE
    cfg = np.where(defensive, rng.choice(C, n, p=probs), rng.choice(C, n, p=q))
    z = rng.standard_normal((n, D))
    u = np.where(defensive[:, None], z, draw(cfg, z, rng.random(n)))
    g = ls.value(u, cfg)
    note_failures(u, cfg, g)
    lp = np.log(probs[cfg]) + _log_phi(u)
    lq = np.logaddexp(math.log(1 - _DEFENSIVE) + log_q(u, cfg), math.log(_DEFENSIVE) + lp)
    w = np.where(g < 0, np.exp(lp - lq), 0.0)
    est = float(w.mean())
    se = float(w.std(ddof=1) / math.sqrt(n)) if n > 1 else math.inf
    hist = [(spent + m, float(w[:m].mean())) for m in np.linspace(n / 10, n, 10).astype(int)
            if m > 0]
    proposal = [{"failing": list(groups[j]), "components": [
        {"weight": pc, "mu": m.tolist(), "sigma": np.sqrt(np.diag(c)).tolist()}
        for pc, m, c, _ in mix[j]]} for j in range(G)]
    return {"estimate": est, "se": se, "failures": int((g < 0).sum()), "history": hist,
            "levels": levels, "reached": reached, "slow": False, "q": q.tolist(),
            "proposal": proposal,
            "best": sorted(best.values(), key=lambda b: -b[0]),
            "plain": plain + int(defensive.sum()),
            "n_eff": float(w.sum() ** 2 / (w ** 2).sum()) if w.sum() > 0 else 0.0,
            "samples": n, "per": per}


def _importance_sampling(ls: LimitState, rng, centers, n_per, confidence):
    """Stratified defensive importance sampling; (estimate, SE, failures, history,
    zero-failure upper bound)."""
    from .signoff import clopper_pearson_upper

    probs = np.array([c.prob for c in ls.configs])
    C = len(probs)
    # draw all samples at once (one sweep), in a fixed order: configuration by configuration
    cfg = np.repeat(np.arange(C), n_per)
    defensive = rng.random(len(cfg)) < _DEFENSIVE
    z = rng.standard_normal((len(cfg), D))
    u = np.where(defensive[:, None], z, centers[cfg] + z)
    g = ls.value(u, cfg)
    c2 = np.einsum("ij,ij->i", centers[cfg], centers[cfg])
    # q(u) / phi(u) = (1 - d) exp(u.c - |c|^2 / 2) + d
    ratio = (1 - _DEFENSIVE) * np.exp(np.einsum("ij,ij->i", u, centers[cfg]) - 0.5 * c2) \
        + _DEFENSIVE
    w = (g < 0) / ratio
    est, var, hist, upper = 0.0, 0.0, [], 0.0
    done = 0
    for c in range(C):
        wc = w[cfg == c]
        est += probs[c] * wc.mean()
        var += probs[c] ** 2 * wc.var(ddof=1) / len(wc) if len(wc) > 1 else 0.0
        k = int((defensive & (cfg == c)).sum())
        upper += probs[c] * clopper_pearson_upper(0, max(k, 1), confidence)
        done += len(wc)
    # running estimate in sample order within strata (for the convergence plot)
    for frac in np.linspace(0.1, 1.0, 10):
        e = 0.0
        for c in range(C):
            wc = w[cfg == c]
            e += probs[c] * wc[:max(1, int(frac * len(wc)))].mean()
        hist.append((int(frac * len(w)), float(e)))
    return est, math.sqrt(var), int((g < 0).sum()), hist, upper


def estimate(ls: LimitState, *, method: str = DEFAULT_METHOD, budget: int = 10_000,
             confidence: float = 0.95, seed: int = 0) -> ReliabilityResult:
    """P(g < 0) for a :class:`LimitState` (or any object with its ``configs``, ``value``,
    ``gradient``, ``runs``); see :func:`failure_probability`."""
    if method not in METHODS:
        raise ValueError(f"method = {method!r} is invalid: must be one of {', '.join(METHODS)}")
    if isinstance(budget, bool) or not isinstance(budget, (int, np.integer)) \
            or budget < MIN_BUDGET[method]:
        raise ValueError(f"budget = {budget!r} is invalid: method {method!r} needs at least "
                         f"{MIN_BUDGET[method]} rollouts")
    if not (isinstance(confidence, float) and 0 < confidence < 1):
        raise ValueError(f"confidence = {confidence!r} is invalid: must be in (0, 1)")
    rng = np.random.default_rng(seed)
    start = ls.runs
    C = len(ls.configs)
    if method == "subset":
        return _subset_result(ls, rng, budget, confidence, start)
    if method == "cross-entropy":
        return _cross_entropy_result(ls, rng, budget, confidence, start)
    design, centers, message = [], np.zeros((C, D)), ""
    if method == "form-is":
        centers, radius = _design_points(ls, rng)
        design = [{"configuration": c.name, "prob": c.prob, "beta": float(r),
                   "form": float(0.5 * math.erfc(r / math.sqrt(2))) if np.isfinite(r) else 0.0,
                   "u": centers[i].tolist()} for i, (c, r) in enumerate(zip(ls.configs, radius))]
        found = np.isfinite(radius)
    elif method == "cross-entropy":
        per = max(64, (budget // 3) // max(1, C * 8))
        centers, found = _cross_entropy(ls, rng, per)[:2]
        design = [{"configuration": c.name, "prob": c.prob,
                   "beta": float(np.linalg.norm(centers[i])), "reached": bool(found[i]),
                   "u": centers[i].tolist()} for i, c in enumerate(ls.configs)]
    else:
        found = np.zeros(C, bool)
    if method != "mc" and not found.any():
        message = "no failure region found by the search: the importance sampling is plain"
    left = budget - (ls.runs - start)
    if left < 16 * C:
        raise ValueError(f"budget = {budget} is invalid: the search spent {ls.runs - start} "
                         f"rollouts, leaving {left} for {C} configurations (at least "
                         f"{16 * C} needed)")
    if method == "mc":
        probs = np.array([c.prob for c in ls.configs])
        counts = rng.multinomial(left, probs)
        n_per = counts
        centers = np.zeros((C, D))
    else:
        probs = np.array([c.prob for c in ls.configs])
        form = np.array([d.get("form", 0.0) if found[i] else 0.0 for i, d in enumerate(design)])
        form = np.where(found & (form == 0.0), 1e-6, form)
        share = probs * np.sqrt(np.maximum(form, 1e-12))
        share = share / share.sum() if share.sum() > 0 else probs
        n_per = np.maximum(16, np.floor(share * (left - 16 * C))).astype(int)
        n_per[np.argmax(share)] += left - n_per.sum() if left > n_per.sum() else 0
    if method == "mc":
        est_parts = _plain(ls, rng, n_per, confidence)
        est, se, nf, hist, lo, hi = est_parts
    elif method == "subset":
        raise AssertionError("unreachable")  # handled above
    else:
        est, se, nf, hist, upper = _importance_sampling(ls, rng, centers, n_per, confidence)
        lo, hi, message = _sampling_interval(est, se, nf, upper, confidence, message)
    dps = None
    if method != "mc" and found.any() and hasattr(ls, "nominal"):
        idx = np.nonzero(found)[0]
        failing = np.array([ls.configs[i].failing for i in idx])
        ramping = np.array([ls.configs[i].ramp for i in idx])
        dps = scenarios_from_normals(centers[idx], failing, ramping, ls.dist, ls.nominal)
    rel = se / est if est > 0 else math.inf
    return ReliabilityResult(estimate=float(est), interval=(float(lo), float(hi)),
                             confidence=confidence, std_error=float(se), rel_std_error=float(rel),
                             runs=int(ls.runs - start), method=method, n_failures=int(nf),
                             design_points=dps, design=design, history=hist, message=message)


def _sampling_interval(est, se, nf, upper, confidence, message):
    """(low, high, message) of an importance-sampling estimate: ``est +- z se``, or with no
    failure (0, ``upper``: the exact bound of the runs drawn from the distribution itself),
    said in the message."""
    if nf == 0:
        message = (message + "; " if message else "") + \
            f"no scenario failed: P < {upper:.3g} at confidence {confidence:g}"
        return 0.0, float(upper), message
    zc = _z(confidence)
    return max(0.0, est - zc * se), est + zc * se, message


def _subset_result(ls, rng, budget, confidence, start, method="subset", note="",
                   extra=None) -> ReliabilityResult:
    """:func:`estimate` by subset simulation with the budget left since ``start``
    (``method``, ``note`` and ``extra`` design entries: as the cross-entropy method's
    fallback reports them)."""
    offset = ls.runs - start
    out = _subset(ls, rng, budget - offset)
    est, se, nf, hist, levels, nearest = (out[k] for k in (
        "estimate", "se", "failures", "history", "levels", "nearest"))
    hist = [(offset + n, p) for n, p in hist]
    n_first = out["n_first"]
    zc = _z(confidence)
    msg = note
    if out["flat"]:
        msg = (f"{msg}; " if msg else "") + (
            f"the margin is flat (most samples share one value, as a status margin's +-1 "
            f"does): subset simulation made {levels} levels" +
            (f", so the estimate is plain sampling of {n_first} runs" if levels == 0 else
             ", and the last level's chains went on with the rest of the budget"))
    if nf == 0:
        from .signoff import clopper_pearson_upper

        up = clopper_pearson_upper(0, n_first, confidence)
        msg = (f"{msg}; " if msg else "") + (
               f"no scenario failed within the budget after {levels} levels: P < "
               f"{up:.3g} (the first level is plain sampling, at confidence "
               f"{confidence:g})")
        lo, hi = 0.0, up
    else:
        # log-normal: the estimate is a product of the levels' fractions, skewed to the
        # right; measured, this interval covers better than est +- z se, whose misses
        # are nearly all low estimates (docs/reliability.md)
        s_log = math.sqrt(math.log1p((se / est) ** 2))
        lo, hi = est * math.exp(-zc * s_log), est * math.exp(zc * s_log)
        if levels == 0:  # plain sampling: the exact interval
            from .signoff import clopper_pearson_lower, clopper_pearson_upper

            tail = 1 - (1 - confidence) / 2
            lo, hi = (clopper_pearson_lower(nf, n_first, tail),
                      clopper_pearson_upper(nf, n_first, tail))
    design, dps = [{"levels": levels, "samples_per_level": out["samples_per_level"],
                    "ancestors": out["ancestors"],
                    "std_error_au_beck": float(out["se_au_beck"]), **(extra or {})}], None
    if nearest is not None:
        c = int(_discrete(ls, nearest[None, D:])[0])
        design[0].update(configuration=ls.configs[c].name, beta=float(np.linalg.norm(
            nearest)), u=nearest[:D].tolist())
        if hasattr(ls, "nominal"):
            dps = scenarios_from_normals(nearest[None, :D], ls.configs[c].failing,
                                         ls.configs[c].ramp, ls.dist, ls.nominal)
    if est >= 1.0 - 1e-12 and levels == 0 and nf == n_first:
        msg = f"every one of the first {n_first} scenarios failed: P ~ 1"
    return ReliabilityResult(estimate=float(est), interval=(float(lo), float(hi)),
                             confidence=confidence, std_error=float(se),
                             rel_std_error=float(se / est) if est > 0 else math.inf,
                             runs=int(ls.runs - start), method=method, n_failures=nf,
                             design_points=dps, design=design, history=hist, message=msg)


def _cross_entropy_result(ls, rng, budget, confidence, start) -> ReliabilityResult:
    """:func:`estimate` for ``method="cross-entropy"``."""
    from .signoff import clopper_pearson_upper

    out = _adaptive_cross_entropy(ls, rng, budget)
    if out["slow"]:
        lv = out["levels"]
        note = (f"the cross-entropy levels came down too slowly to reach the failure region "
                f"(P(g <= level {len(lv)}) ~ {lv[-1]['p_level']:.2g}; a margin that jumps, "
                f"docs/reliability.md): the other {budget - out['spent']} runs went to "
                f"subset simulation")
        return _subset_result(ls, rng, budget, confidence, start,
                              method="cross-entropy, then subset", note=note,
                              extra={"cross_entropy_levels": lv,
                                     "cross_entropy_runs": out["spent"]})
    est, se, nf = out["estimate"], out["se"], out["failures"]
    message = ""
    if not out["reached"]:
        last = out["levels"][-1]["level"] if out["levels"] else math.nan
        message = (f"the cross-entropy levels did not reach the failure region in "
                   f"{len(out['levels'])} levels (last level g <= {last:.3g}):"
                   f" the estimate may be far off (measured: 0.5-3x on a margin that jumps, "
                   f"docs/reliability.md); method 'subset' does not depend on reaching it"
                   if out["levels"] else "the budget left no cross-entropy level")
    up = clopper_pearson_upper(0, max(out["plain"], 1), confidence)
    lo, hi, message = _sampling_interval(est, se, nf, up, confidence, message)
    design = [{"levels": out["levels"], "reached": out["reached"], "q": out["q"],
               "configurations": [c.name for c in ls.configs], "proposal": out["proposal"],
               "n_eff": out["n_eff"], "samples": out["samples"]}]
    dps = None
    if out["best"]:
        u = np.array([b[1] for b in out["best"]])
        cfgs = [ls.configs[b[2]] for b in out["best"]]
        for b, c in zip(out["best"], cfgs):
            design.append({"configuration": c.name, "prob": c.prob,
                           "beta": float(np.linalg.norm(b[1])), "u": b[1].tolist()})
        if hasattr(ls, "nominal"):
            dps = scenarios_from_normals(u, np.array([c.failing for c in cfgs]),
                                         np.array([c.ramp for c in cfgs]), ls.dist, ls.nominal)
    if nf == out["samples"] and out["levels"] and out["levels"][0]["failures"] == out["per"]:
        # every scenario failed, those drawn from the distribution itself included: the
        # plain-sampling answer (the weights of an all-failing sample only add noise)
        n_all = out["per"] + out["samples"]
        est, se = 1.0, 0.0
        lo, hi = 1.0 - clopper_pearson_upper(0, n_all, 1 - (1 - confidence) / 2), 1.0
        message = (f"every one of the first {out['per']} scenarios and of the "
                   f"{out['samples']} after them failed: P ~ 1")
    return ReliabilityResult(estimate=est, interval=(float(lo), float(hi)),
                             confidence=confidence, std_error=se,
                             rel_std_error=se / est if est > 0 else math.inf,
                             runs=int(ls.runs - start), method="cross-entropy", n_failures=nf,
                             design_points=dps, design=design, history=out["history"],
                             message=message)


def _discrete(ls, v):
    """Configuration index per point from its 4 discrete coordinates v (N, 4) (standard
    normals: how many joints fail, which one alone, ramp of each joint)."""
    from statistics import NormalDist

    U = np.vectorize(NormalDist().cdf)(v) if len(v) else np.zeros((0, 4))
    p0, p1, _ = (float(x) for x in np.asarray(ls.dist.p_fail, float))
    n_fail = np.where(U[:, 0] < p0, 0, np.where(U[:, 0] < p0 + p1, 1, 2))
    j1 = U[:, 1] < float(ls.dist.p_joint1)
    failing = np.stack([(n_fail == 2) | ((n_fail == 1) & j1),
                        (n_fail == 2) | ((n_fail == 1) & ~j1)], axis=1)
    ramping = failing & (U[:, 2:4] < float(ls.dist.p_ramp))
    lookup = {(c.failing, c.ramp): i for i, c in enumerate(ls.configs)}
    return np.array([lookup[(tuple(f), tuple(r))] for f, r in zip(failing.tolist(),
                                                                  ramping.tolist())], int)


def _subset(ls: LimitState, rng, budget: int, p0: float = 0.1, rho: float = 0.6,
            p_plan: float = 1e-4):
    """Subset simulation (Au & Beck 2001) in the full standard space (the 24 continuous
    inputs and 4 discrete ones): nested levels g <= b_1 > b_2 > ... > 0, each level's
    conditional samples from chains of preconditioned Crank-Nicolson moves
    (u' = rho u + sqrt(1 - rho^2) xi, which leave N(0, I) invariant, accepted when
    g(u') <= b; rho adapted step by step to an acceptance near 0.44).

    **The whole budget is spent**: the first level draws ``budget / (1 + (m0 - 1)(1 - p0))``
    samples, m0 the levels a probability of ``p_plan`` would need; after every level the
    levels still needed are re-planned from the tail of that level's margins (the p0 and
    p0^2 quantiles, extrapolated log-linearly to g = 0) and the budget left is shared
    among them; the final level gets all that is left.

    **The standard error** is the genealogical (ancestral) one: every sample carries the
    index of the first-level sample its chain descends from, and the estimate is a sum of
    those N_1 ancestors' shares; the variance of that sum, as if the ancestors were
    independent (Chan & Lai 2013; Du & Guyader 2021), counts both the chains' correlation
    within a level and the correlation between levels (Au & Beck's gamma counts only the
    first; measured, it underestimated the spread by 20 % and more, docs/reliability.md).
    Au & Beck's coefficient of variation is returned too, as a diagnostic.

    Returns a dict: estimate, se, se_au_beck, failures, history, runs, levels, nearest,
    n_first, samples_per_level, ancestors (distinct first-level ancestors of the failures).
    """
    W = D + 4
    m0 = max(1, math.ceil(math.log(p_plan) / math.log(p0) - 1e-9))
    n_first = max(20, int(budget / (1 + (m0 - 1) * (1 - p0))))
    u = rng.standard_normal((n_first, W))
    g = ls.value(u[:, :D], _discrete(ls, u[:, D:]))
    eve = np.arange(n_first)
    spent = n_first
    chains = None  # (n_seeds, steps) margins of the current level's chains; None: independent
    prob, cov2, hist, levels, sizes = 1.0, 0.0, [], 0, [n_first]

    def level_cov2(mask_of, p_level, n):
        gamma = 0.0 if chains is None else _chain_gamma(mask_of(chains), p_level)
        return (1 - p_level) / (p_level * n) * (1 + gamma)

    state = {"rho": rho}

    def run_chains(cu, cg, b, steps):
        """(steps, chains) margins and points of chains started at cu (the seeds kept)."""
        us, gs = [cu.copy()], [cg.copy()]
        rho = state["rho"]
        for _ in range(steps - 1):
            prop = rho * cu + math.sqrt(1 - rho ** 2) * rng.standard_normal(cu.shape)
            pg = ls.value(prop[:, :D], _discrete(ls, prop[:, D:]))
            acc = pg <= b
            cu = np.where(acc[:, None], prop, cu)
            cg = np.where(acc, pg, cg)
            us.append(cu.copy())
            gs.append(cg.copy())
            # adapt the move to an acceptance near 0.44 (Papaioannou et al. 2015): the
            # correlation rho of the pCN move, in the spread sqrt(1 - rho^2)
            spread = math.sqrt(1 - rho ** 2) * math.exp(0.5 * (acc.mean() - 0.44))
            rho = math.sqrt(1 - min(max(spread, 0.05), 0.99) ** 2)
        state["rho"] = rho
        return np.stack(us), np.stack(gs)

    b_prev, flat = None, False
    while True:
        n = len(g)
        n_seeds = max(1, int(round(p0 * n)))
        order = np.argsort(g, kind="stable")
        b = g[order[n_seeds - 1]]
        below = np.nonzero(g <= b)[0]
        # ties: where more than half the samples share the level (a status margin, +-1,
        # or a saturated one), the levels cannot come down; this level is the last
        flat = b > 0 and len(below) > n / 2
        steps = _plan_steps(g[order], n_seeds, budget - spent, p0) if b > 0 and not flat else 0
        if b <= 0 or steps < 2:
            left = budget - spent
            if flat and chains is None and left > 0:
                # the first level is plain sampling: it goes on with what is left
                xu = rng.standard_normal((left, W))
                u = np.concatenate([u, xu])
                g = np.concatenate([g, ls.value(xu[:, :D], _discrete(ls, xu[:, D:]))])
                eve = np.concatenate([eve, n_first + np.arange(left)])
                n_first += left
                spent += left
                sizes[-1] = len(g)
            elif (b <= 0 or flat) and chains is not None and left >= len(chains):
                # the last level came sooner than planned: its chains go on with what is left
                more = left // len(chains) + 1
                xu, xg = run_chains(u_last, chains[:, -1], b_prev, more)
                spent += len(chains) * (more - 1)
                chains = np.concatenate([chains, xg[1:].T], axis=1)
                u = np.concatenate([u, xu[1:].reshape(-1, W)])
                g = np.concatenate([g, xg[1:].reshape(-1)])
                eve = np.concatenate([eve, np.tile(eve_seeds, more - 1)])
                sizes[-1] = len(g)
            frac = float(np.mean(g < 0))
            prob *= frac
            if frac > 0:
                cov2 += level_cov2(lambda c: c < 0, frac, len(g))
            hist.append((spent, prob))
            break
        if len(below) > n_seeds:  # ties at b: the seeds are drawn among all of g <= b
            sel = np.sort(rng.choice(below, n_seeds, replace=False))
        else:
            sel = order[:n_seeds]
        p_level = len(below) / n
        prob *= p_level
        cov2 += level_cov2(lambda c, b=b: c <= b, p_level, n)
        hist.append((spent, prob))
        levels += 1
        eve_seeds, b_prev = eve[sel], b
        us, gs = run_chains(u[sel], g[sel], b, steps)
        spent += n_seeds * (steps - 1)
        u, g = us.reshape(-1, W), gs.reshape(-1)
        eve = np.tile(eve_seeds, steps)
        u_last = us[-1]
        chains = gs.T
        sizes.append(len(g))
    fail = g < 0
    se_ab = prob * math.sqrt(cov2) if prob > 0 else 0.0
    se = 0.0
    if fail.any() and n_first > 1:
        share = np.bincount(eve[fail], minlength=n_first) / fail.sum()
        se = prob * math.sqrt(max(0.0, n_first / (n_first - 1) * (share @ share - 1 / n_first)))
    nearest = None  # the most likely failing sample seen (the smallest |u|)
    fails = np.nonzero(fail)[0]
    if len(fails):
        nearest = u[fails[np.argmin(np.linalg.norm(u[fails], axis=1))]]
    return {"estimate": prob, "se": se, "se_au_beck": se_ab, "failures": int(fail.sum()),
            "history": hist, "runs": spent, "levels": levels, "nearest": nearest,
            "n_first": n_first, "samples_per_level": sizes, "flat": bool(flat),
            "ancestors": int(len(np.unique(eve[fail])))}


def _plan_steps(g_sorted, n_seeds: int, left: int, p0: float, max_levels: int = 6) -> int:
    """Chain length (samples per chain, the seed included) of the next level, so that the
    levels still needed share the ``left`` budget: their number from the current level's
    sorted margins, the p0 quantile and the p0^2 one extrapolated log-linearly to g = 0
    (at least 2 while no sample of this level fails, at most ``max_levels``); the last
    level gets all that is left. Below 2 there is no budget for another level."""
    n = len(g_sorted)
    k = max(5, int(round(p0 * p0 * n)))
    b, t2 = g_sorted[n_seeds - 1], g_sorted[min(k, n) - 1]
    if t2 <= 0:  # at least a p0^2 share of this level fails: the next level is the last
        m_rem = 1
    else:
        if b > t2:
            slope = (math.log(n_seeds / n) - math.log(k / n)) / (b - t2)
            log_f0 = math.log(k / n) - slope * t2  # log P(g < 0 | this level)
            m_rem = math.ceil((log_f0 - math.log(p0)) / math.log(p0) - 1e-9)
        else:  # no spread in the tail to extrapolate from
            m_rem = max_levels
        m_rem = min(max(m_rem, 1 if (g_sorted < 0).any() else 2), max_levels)
    n_next = (left + n_seeds) / (1 + (m_rem - 1) * (1 - p0))
    return int((left + n_seeds) // n_seeds) if m_rem == 1 else int(n_next // n_seeds)


def _chain_gamma(ind, p):
    """Au & Beck's gamma: the correlation factor of a level's indicator over its chains
    (ind: (chains, length) booleans)."""
    nc, ns = ind.shape
    if ns < 2 or p <= 0 or p >= 1:
        return 0.0
    x = ind.astype(float)
    r0 = p * (1 - p)
    gamma = 0.0
    for k in range(1, ns):
        rk = (x[:, :ns - k] * x[:, k:]).mean() - p ** 2
        gamma += 2 * (1 - k / ns) * rk / r0
    return max(gamma, 0.0)


def _plain(ls, rng, n_per, confidence):
    """Plain Monte Carlo, stratified by configuration with multinomial counts (= plain
    sampling); exact Clopper-Pearson interval."""
    from .signoff import clopper_pearson_upper

    C = len(ls.configs)
    cfg = np.repeat(np.arange(C), n_per)
    u = rng.standard_normal((len(cfg), D))
    g = ls.value(u, cfg)
    fail = g < 0
    n, k = len(fail), int(fail.sum())
    est = k / n
    alpha = (1 - confidence) / 2
    lo = 0.0 if k == 0 else 1 - clopper_pearson_upper(n - k, n, 1 - alpha)
    hi = clopper_pearson_upper(k, n, 1 - alpha)
    order = rng.permutation(n)
    hist = [(int(m), float(fail[order[:m]].mean())) for m in np.linspace(n / 10, n, 10).astype(int)]
    return est, math.sqrt(est * (1 - est) / n), k, hist, lo, hi


def failure_probability(requirement, distribution: ScenarioDistribution | None = None,
                        controller="smftc", *, method: str = DEFAULT_METHOD,
                        budget: int = 10_000,
                        confidence: float = 0.95, t_final: float = 30.0, dt: float = 1e-3,
                        dtype="float32", seed: int = 0, nominal: RobotParams | None = None,
                        chunk_size: int = 256) -> ReliabilityResult:
    """P(a scenario of ``distribution`` fails ``requirement``) under ``controller``.

    Args:
      requirement: an expression (``"rms_post<=0.05"``), a
        :class:`~spacejax.requirements.Requirement`, or a list of them (failure: any fails).
      distribution: a :class:`~spacejax.ScenarioDistribution` (default: the sweep's).
      controller: a controller object or a name of ``spacejax.sweep.CONTROLLERS``.
      method: ``"cross-entropy"`` (the default), ``"subset"`` (subset simulation),
        ``"form-is"`` (gradients) or ``"mc"`` (see the module).
      budget: rollouts to spend, searches included (a gradient costs 25).
      confidence: of the interval.
      t_final, dt, dtype, nominal, chunk_size: as in :func:`spacejax.sweep.run_sweep`.
      seed: of the estimator's random numbers (same seed, same bits).

    Returns a :class:`ReliabilityResult` (estimate, interval, runs, design points, ...).
    """
    from .sweep import make_controller

    dist = ScenarioDistribution() if distribution is None else distribution
    if not isinstance(dist, ScenarioDistribution):
        raise ValueError(f"distribution = {dist!r} is invalid: must be a ScenarioDistribution")
    reqs = list(requirement) if isinstance(requirement, (list, tuple)) else [requirement]
    if not reqs:
        raise ValueError("requirement is empty: give at least one, e.g. 'rms_post<=0.05'")
    if isinstance(controller, str):
        controller = make_controller(controller)
    n_steps_for(t_final, dt)
    ls = LimitState(reqs, dist, controller, t_final=t_final, dt=dt, dtype=dtype, nominal=nominal,
                    chunk_size=chunk_size)
    return estimate(ls, method=method, budget=budget, confidence=confidence, seed=seed)
