"""Gradient-based tuning of the SMFTC gains and the ``python -m tuning.optimize`` CLI.

Pipeline (:func:`tune`):

1. delta: given, or estimated from a few scenarios of the distribution
   (:func:`tuning.delta.estimate_delta`, floored at 0.05);
2. theta0 from the paper gains under eq. (32) (:func:`tuning.params.from_gains`);
3. loss scales from the first training batch at theta0 (:meth:`tuning.loss.Objective.calibrate`);
4. ``iters`` Adam steps (gradient clipping by global norm) on batches of ``batch``
   scenarios cycled through a fixed training set of ``train_set`` (default 4 x batch)
   scenarios of the training seed (``train_set=0``: fresh scenarios i*batch ..
   (i+1)*batch-1 at iteration i),
   with the tanh boundary-layer width shrinking geometrically from ``width0`` to ``width1``;
   a non-finite loss or gradient is logged and the update skipped. After every iteration
   theta, the optax state and the history are checkpointed in the output directory, so
   ``--resume`` continues exactly where the run stopped;
5. validation with the true sign on a held-out seed (:mod:`tuning.validate`), figures and
   ``report.md``; ``tuned_gains.json`` holds the gains (:func:`load_gains` reads them back).

See docs/tuning.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import sys
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax

import spacejax as sj

from .loss import LossScales, LossWeights, Objective, RolloutSpec, TERMS, width_schedule
from .params import (DELTA_FLOOR, THETA_NAMES, check_delta, constrain, describe,
                     from_gains)

PROG = "python -m tuning.optimize"
#: training signs: straight-through (sign-level, step-level) or smoothed
SIGNS = ("ste", "ste-step", "tanh", "sat")
GAIN_FIELDS = ("k11", "k12", "k21", "k22", "alpha", "Gamma", "eps")
STATE_FILE, HISTORY_FILE, CONFIG_FILE = "state.npz", "history.json", "config.json"
GAINS_FILE, REPORT_FILE = "tuned_gains.json", "report.md"
FIGURES = {"loss": "loss_curve.png", "case52": "case52_before_after.png",
           "holdout": "holdout_itae_hist.png"}


# --------------------------------------------------------------------------------------
# configuration
# --------------------------------------------------------------------------------------

#: default training set: this many batches, cycled (measured: a fixed set lowers the
#: gradient noise that made fresh-batch runs wander; docs/tuning.md section 5)
TRAIN_SET_BATCHES = 4


@dataclasses.dataclass
class TuneConfig:
    """Everything that defines a tuning run (JSON-able; saved as config.json).

    Attributes:
      iters, batch: Adam iterations and scenarios per iteration.
      t_final, dt: rollout horizon and step [s]. dtype: rollout dtype.
      lr, clip: Adam learning rate (on log-gains / logits) and global-norm gradient clip.
      seed: training seed; held-out scenarios use ``holdout_seed`` (default seed + 10007),
        the delta estimate ``seed + 20011``.
      mode: "fwd" (jacfwd) or "rev" (reverse mode with checkpointing). chunk: scenarios
        per vmap (None: the whole batch). checkpoint: reverse-mode chunk K (None: ~sqrt n).
      width0, width1: tanh boundary-layer width at the first and last iteration [rad/s].
      weights: :class:`tuning.loss.LossWeights` fields.
      dist: ``spacejax.sweep.ScenarioDistribution`` fields (None: its defaults).
      delta: (2,) or None to estimate it from ``delta_scenarios`` rollouts (floor
        ``delta_floor``).
      holdout: held-out scenarios for the final validation (0: skip).
      train_set: size of the fixed training set cycled through in batches (a multiple of
        ``batch``: the same scenarios every ``train_set / batch`` iterations); None (the
        default) means 4 x batch; 0 draws fresh scenarios at every iteration.
      select: validation scenarios (seed ``seed + 30011``, true sign) on which the initial
        gains and every ``select_every``-th iterate are scored with the training loss; the
        lowest-scoring one is the result. 0 (the default): the last iterate. Neither
        training nor held-out scenarios are used for this choice.
      v0, lam_hat0, lam_bounds: SMFTC initial state and projection (spacejax defaults).
    """

    iters: int = 40
    batch: int = 16
    t_final: float = 30.0
    dt: float = 1e-3
    dtype: str = "float64"
    lr: float = 0.1
    lr_decay: bool = True
    clip: float = 1.0
    seed: int = 0
    holdout_seed: int | None = None
    mode: str = "fwd"
    chunk: int | None = None
    checkpoint: int | None = None
    sign: str = "ste"
    robust: float | None = 3.0
    explode: float | None = 100.0
    width0: float = 0.05
    width1: float = 0.02
    weights: dict = dataclasses.field(default_factory=lambda: LossWeights().to_dict())
    dist: dict | None = None
    delta: list | None = None
    delta_floor: float = DELTA_FLOOR
    delta_scenarios: int = 4
    holdout: int = 1000
    train_set: int | None = None
    select: int = 0
    select_every: int = 4
    v0: tuple = (0.1, 0.1)
    lam_hat0: tuple = (1.5, 1.5)
    lam_bounds: tuple | None = (0.1, 2.0)

    def __post_init__(self):
        if self.holdout_seed is None:
            self.holdout_seed = int(self.seed) + 10007
        self.validate()

    def training_set_size(self) -> int:
        """Scenarios in the cycled training set (0: fresh scenarios every iteration)."""
        return TRAIN_SET_BATCHES * self.batch if self.train_set is None else int(self.train_set)

    # -- validation ---------------------------------------------------------------------
    def validate(self):
        def pos_int(name, lo=1):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
                raise ValueError(f"{name} = {v!r} is invalid: must be an integer >= {lo}")

        def pos_float(name):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} = {v!r} is invalid: must be a finite number > 0")

        pos_int("iters", 0)
        pos_int("batch")
        pos_int("holdout", 0)
        if self.train_set is not None:
            pos_int("train_set", 0)
            if self.train_set % self.batch:
                raise ValueError(f"train_set = {self.train_set!r} is invalid: must be 0 or a "
                                 f"multiple of batch ({self.batch})")
        pos_int("delta_scenarios", 1)
        pos_int("select", 0)
        pos_int("select_every", 1)
        for n in ("t_final", "dt", "lr", "clip", "width0", "width1", "delta_floor"):
            pos_float(n)
        from spacejax.rollout import n_steps_for

        n = n_steps_for(self.t_final, self.dt)
        if self.mode not in ("fwd", "rev"):
            raise ValueError(f"mode = {self.mode!r} is invalid: must be 'fwd' or 'rev'")
        if self.sign not in SIGNS:
            raise ValueError(f"sign = {self.sign!r} is invalid: must be one of {', '.join(SIGNS)}")
        if self.dtype not in ("float64", "float32"):
            raise ValueError(f"dtype = {self.dtype!r} is invalid: must be float64 or float32")
        if self.chunk is not None:
            pos_int("chunk")
        if self.robust is not None:
            pos_float("robust")
        if self.explode is not None:
            pos_float("explode")
        if self.checkpoint is not None:
            pos_int("checkpoint")
            if n % self.checkpoint:
                raise ValueError(f"checkpoint = {self.checkpoint} is invalid: must divide the "
                                 f"number of steps ({n})")
        if self.width1 > self.width0:
            raise ValueError(f"width1 = {self.width1!r} is invalid: must be <= width0 = "
                             f"{self.width0!r} (the boundary layer shrinks)")
        self.loss_weights()  # validates
        self.distribution()
        if self.delta is not None:
            self.delta = [float(x) for x in check_delta(self.delta)]
        for name in ("seed", "holdout_seed"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
                raise ValueError(f"{name} = {v!r} is invalid: must be an integer >= 0")

    def loss_weights(self) -> LossWeights:
        return LossWeights(**self.weights)

    def distribution(self):
        from spacejax.sweep import ScenarioDistribution

        return ScenarioDistribution(**(self.dist or {}))

    def spec(self, sign="tanh") -> RolloutSpec:
        return RolloutSpec(t_final=float(self.t_final), dt=float(self.dt),
                           checkpoint=self.checkpoint, v0=tuple(self.v0),
                           lam_hat0=tuple(self.lam_hat0),
                           lam_bounds=None if self.lam_bounds is None else tuple(self.lam_bounds),
                           sign=sign, dtype=self.dtype)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        for k in ("v0", "lam_hat0", "lam_bounds"):
            if d[k] is not None:
                d[k] = [float(x) for x in d[k]]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "TuneConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown config keys: {', '.join(sorted(unknown))}")
        d = dict(d)
        for k in ("v0", "lam_hat0", "lam_bounds"):
            if d.get(k) is not None:
                d[k] = tuple(d[k])
        return cls(**d)


def quick_config(**over) -> TuneConfig:
    """The ``--quick`` settings: 10 s horizon at 2 ms, faults between 2 and 6 s, 4 x 4
    scenarios, 64 held out; under a minute on 2 cores once compiled."""
    kw = dict(iters=4, batch=4, t_final=10.0, dt=2e-3, holdout=64, delta_scenarios=2,
              dist={"onset_min": 2.0, "onset_max": 6.0, "ramp_max": 2.0})
    kw.update(over)
    return TuneConfig(**kw)


# --------------------------------------------------------------------------------------
# optimizer
# --------------------------------------------------------------------------------------

def make_optimizer(lr: float, clip: float, iters: int | None = None,
                   final_lr_fraction: float = 0.1) -> optax.GradientTransformation:
    """Adam after clipping the gradient to global norm ``clip``; with ``iters`` the learning
    rate follows a cosine decay from ``lr`` to ``final_lr_fraction * lr``."""
    sched = lr if not iters else optax.cosine_decay_schedule(lr, max(int(iters), 1),
                                                             alpha=final_lr_fraction)
    return optax.chain(optax.clip_by_global_norm(clip), optax.adam(sched))


def apply_update(tx, theta, opt_state, grad):
    """(theta, opt_state, applied, reason): the optax update, or the inputs unchanged when
    ``grad`` (or the result) is not finite."""
    g = np.asarray(grad, dtype=float)
    if g.shape != np.shape(theta) or not np.all(np.isfinite(g)):
        return theta, opt_state, False, "non-finite gradient"
    updates, new_state = tx.update(jnp.asarray(g, jnp.asarray(theta).dtype), opt_state, theta)
    new_theta = optax.apply_updates(theta, updates)
    if not np.all(np.isfinite(np.asarray(new_theta))):
        return theta, opt_state, False, "non-finite update"
    return new_theta, new_state, True, ""


def _tree_leaves_np(tree):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]


def _restore_tree(template, leaves):
    treedef = jax.tree_util.tree_structure(template)
    ref = jax.tree_util.tree_leaves(template)
    if len(ref) != len(leaves):
        raise ValueError("checkpoint does not match the optimizer state layout")
    return jax.tree_util.tree_unflatten(
        treedef, [jnp.asarray(v, dtype=jnp.asarray(r).dtype) for v, r in zip(leaves, ref)])


# --------------------------------------------------------------------------------------
# the tuner
# --------------------------------------------------------------------------------------

def _versions() -> dict:
    import importlib.metadata as md

    out = {"python": platform.python_version()}
    for p in ("jax", "jaxlib", "optax", "numpy", "spacejax", "cmaes"):
        try:
            out[p] = md.version(p)
        except md.PackageNotFoundError:
            pass
    return out


class Tuner:
    """Stateful gradient tuner (see the module docstring). ``out``: checkpoint directory
    (None: nothing is written)."""

    def __init__(self, config: TuneConfig, out: str | None = None, *, log: Callable | None = None):
        self.config = config
        self.out = out
        self.log = log or (lambda msg: None)
        self.tx = make_optimizer(config.lr, config.clip, config.iters if config.lr_decay else None)
        self.history: list[dict] = []
        self.iteration = 0
        self.theta = None
        self.opt_state = None
        self.delta_info = None
        self.init_note = ""
        self.objective = None
        self.timing = {"setup_s": 0.0, "iterations_s": 0.0, "first_iteration_s": None,
                       "selection_s": 0.0}
        self.selection: list[dict] = []  # {"iteration", "loss"} per scored iterate
        self.best: dict | None = None  # {"iteration", "loss", "theta"} of the lowest score
        self._select_set = None

    # -- data ---------------------------------------------------------------------------
    def batch(self, it: int):
        from spacejax.sweep import sample_scenarios

        c = self.config
        n = c.training_set_size()
        start = it * c.batch if n == 0 else (it * c.batch) % n
        return sample_scenarios(c.seed, c.batch, c.distribution(), start=start)

    def width(self, it: int) -> float:
        c = self.config
        return width_schedule(it, c.iters, c.width0, c.width1)

    # -- setup --------------------------------------------------------------------------
    def setup(self):
        """delta, theta0, the optimizer state and the loss scales (fresh run)."""
        from spacejax.sweep import sample_scenarios

        c = self.config
        t0 = time.perf_counter()
        if c.delta is None:
            from .delta import estimate_delta

            self.log(f"estimating delta from {c.delta_scenarios} rollouts ...")
            sc = sample_scenarios(c.seed + 20011, c.delta_scenarios, c.distribution())
            ctrl = c.spec("hard").controller(sj.paper_gains())
            est = estimate_delta(sc, ctrl, t_final=c.t_final, dt=c.dt, floor=c.delta_floor,
                                 dtype=c.dtype)
            delta = est.delta
            self.delta_info = est.to_dict()
        else:
            delta = check_delta(c.delta)
            self.delta_info = {"delta": [float(x) for x in delta], "method": "given"}
        init = from_gains(sj.paper_gains(), delta)
        self.init_note = init.note
        self.theta = jnp.asarray(init.theta, c.dtype)
        self.opt_state = self.tx.init(self.theta)
        self.objective = Objective(c.spec(c.sign), c.loss_weights(), delta, mode=c.mode,
                                   chunk=c.chunk, robust=c.robust)
        self.log("calibrating loss scales on the first batch ...")
        self.objective.calibrate(self.theta, self.batch(0), self.width(0))
        self.timing["setup_s"] = time.perf_counter() - t0
        self.score()
        self.save()

    # -- best-iterate selection -----------------------------------------------------------
    def score(self):
        """Score the current iterate on the validation set (``select`` scenarios, true sign)
        and keep it if it is the best so far; no-op when ``select`` is 0."""
        c = self.config
        if c.select == 0:
            return None
        from spacejax.sweep import sample_scenarios

        t0 = time.perf_counter()
        if self._select_set is None:
            self._select_set = sample_scenarios(c.seed + 30011, c.select, c.distribution())
        L = float(self.objective.evaluate(self.theta, self._select_set, self.width(self.iteration),
                                          grad=False, sign="hard").loss)
        self.selection.append({"iteration": self.iteration, "loss": L})
        if math.isfinite(L) and (self.best is None or L < self.best["loss"]):
            self.best = {"iteration": self.iteration, "loss": L,
                         "theta": [float(x) for x in np.asarray(self.theta)]}
        self.timing["selection_s"] += time.perf_counter() - t0
        self.log(f"  validation loss after {self.iteration} iterations: {L:.4g} (best: "
                 f"{self.best['loss']:.4g} after {self.best['iteration']})" if self.best else
                 f"  validation loss after {self.iteration} iterations: {L:.4g}")
        return L

    @property
    def selected_theta(self):
        """The result: the best-scoring iterate with ``select`` > 0, else the last one."""
        if self.config.select > 0 and self.best is not None:
            return jnp.asarray(self.best["theta"], self.config.dtype)
        return self.theta

    @property
    def delta(self) -> np.ndarray:
        return np.asarray(self.objective.delta)

    # -- one iteration ------------------------------------------------------------------
    def step(self) -> dict:
        it = self.iteration
        t0 = time.perf_counter()
        w = self.width(it)
        ev = self.objective.evaluate(self.theta, self.batch(it), w)
        gnorm = float(np.linalg.norm(ev.grad)) if ev.grad is not None and np.all(np.isfinite(ev.grad)) else float("nan")
        reason = ""
        if not math.isfinite(ev.loss):
            applied, reason = False, "non-finite loss"
        elif ev.grad_dropped * 2 > len(ev.L):
            applied, reason = False, f"{ev.grad_dropped}/{len(ev.L)} scenario gradients non-finite"
        elif self._exploded(gnorm):
            applied, reason = False, (f"gradient norm {gnorm:.3g} > {self.config.explode:g} x "
                                      f"the median of the accepted ones")
        else:
            self.theta, self.opt_state, applied, reason = apply_update(
                self.tx, self.theta, self.opt_state, ev.grad)
        if not applied:
            self.log(f"iteration {it}: update skipped ({reason})")
        dt_s = time.perf_counter() - t0
        con = constrain(self.theta, self.delta)
        rec = {"iteration": it, "loss": ev.loss, "grad_norm": gnorm, "width": w,
               "n_diverged": ev.n_diverged, "grad_dropped": ev.grad_dropped,
               "grad_clipped": ev.grad_clipped,
               "skipped": not applied, "reason": reason, "time_s": dt_s,
               "terms": {k: float(v) for k, v in zip(TERMS, np.mean(
                   np.where(np.isfinite(ev.terms), ev.terms, np.nan), axis=0))},
               "gains_after": {k: float(getattr(con, k)) for k in GAIN_FIELDS + ("beta",)},
               "theta": [float(x) for x in np.asarray(self.theta)]}
        self.history.append(rec)
        self.iteration += 1
        self.timing["iterations_s"] += dt_s
        if self.timing["first_iteration_s"] is None:
            self.timing["first_iteration_s"] = dt_s
        self.save()
        return rec

    def _exploded(self, gnorm: float) -> bool:
        """True when ``gnorm`` exceeds ``explode`` x the median norm of the accepted steps
        so far (needs 3 of them): the tangents blew up, the direction is not trustworthy."""
        if self.config.explode is None or not math.isfinite(gnorm):
            return False
        past = [r["grad_norm"] for r in self.history if not r["skipped"]
                and r["grad_norm"] is not None and math.isfinite(r["grad_norm"])]
        return len(past) >= 3 and gnorm > self.config.explode * float(np.median(past))

    def run(self, progress: Callable | None = None):
        c = self.config
        while self.iteration < c.iters:
            rec = self.step()
            if progress:
                progress(rec, c.iters)
            if c.select and (self.iteration % c.select_every == 0 or self.iteration == c.iters):
                self.score()
                self.save()
        return self

    # -- results ------------------------------------------------------------------------
    def constrained(self):
        """The selected gains (see ``selected_theta``) in constrained form."""
        return constrain(self.selected_theta, self.delta)

    def gains(self) -> sj.SMFTCGains:
        c = self.constrained()
        return sj.SMFTCGains(**{k: float(getattr(c, k)) for k in GAIN_FIELDS})

    def initial_constrained(self):
        return from_gains(sj.paper_gains(), self.delta).constrained

    # -- checkpoints --------------------------------------------------------------------
    def save(self):
        if self.out is None:
            return
        os.makedirs(self.out, exist_ok=True)
        _atomic(os.path.join(self.out, CONFIG_FILE), lambda p: _write_json(p, self.config.to_dict()))
        arrays = {"theta": np.asarray(self.theta), "iteration": np.asarray(self.iteration),
                  "delta": self.delta, "scales": np.asarray(self.objective.scales.values),
                  "n_opt": np.asarray(len(jax.tree_util.tree_leaves(self.opt_state)))}
        for i, leaf in enumerate(_tree_leaves_np(self.opt_state)):
            arrays[f"opt_{i}"] = leaf
        _atomic(os.path.join(self.out, STATE_FILE), lambda p: np.savez(p, **arrays), ".npz")
        meta = {"iteration": self.iteration, "history": self.history,
                "delta_info": self.delta_info, "init_note": self.init_note,
                "timing": self.timing, "selection": self.selection, "best": self.best}
        _atomic(os.path.join(self.out, HISTORY_FILE),
                lambda p: _write_json(p, meta))

    @classmethod
    def load(cls, out: str, config: TuneConfig, *, log=None) -> "Tuner":
        """Rebuild a tuner from the checkpoint in ``out`` (``config`` as saved, possibly
        with more iterations)."""
        t = cls(config, out, log=log)
        with np.load(os.path.join(out, STATE_FILE)) as z:
            theta = np.asarray(z["theta"])
            it = int(z["iteration"])
            delta = np.asarray(z["delta"])
            scales = np.asarray(z["scales"])
            n_opt = int(z["n_opt"])
            leaves = [np.asarray(z[f"opt_{i}"]) for i in range(n_opt)]
        with open(os.path.join(out, HISTORY_FILE)) as fh:
            meta = json.load(fh)
        t.theta = jnp.asarray(theta, config.dtype)
        t.opt_state = _restore_tree(t.tx.init(t.theta), leaves)
        t.iteration = it
        t.history = meta["history"][:it]
        t.delta_info = meta.get("delta_info")
        t.init_note = meta.get("init_note", "")
        t.timing.update(meta.get("timing", {}))
        t.selection = [r for r in meta.get("selection", []) if r["iteration"] <= it]
        best = meta.get("best")
        t.best = best if best is not None and best["iteration"] <= it else None
        t.objective = Objective(config.spec(config.sign), config.loss_weights(), delta,
                                scales=LossScales(scales), mode=config.mode, chunk=config.chunk,
                                robust=config.robust)
        return t


def _write_json(path, obj):
    with open(path, "w") as fh:
        json.dump(_jsonable(obj), fh, indent=1, allow_nan=False)


def _atomic(path, write, suffix=""):
    tmp = path + ".tmp" + suffix
    write(tmp)
    os.replace(tmp, path)


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, np.generic):
        return _jsonable(x.item())
    if isinstance(x, float) and not math.isfinite(x):
        return None if math.isnan(x) else ("inf" if x > 0 else "-inf")
    return x


# --------------------------------------------------------------------------------------
# gains files
# --------------------------------------------------------------------------------------

def load_gains(path) -> sj.SMFTCGains:
    """SMFTCGains from a tuned_gains.json (fields under "gains" or at the top level)."""
    try:
        with open(path) as fh:
            data = json.load(fh)
    except OSError as e:
        raise ValueError(f"gains file {path!s}: cannot read ({e.strerror})") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"gains file {path!s}: not valid JSON ({e.msg})") from None
    g = data.get("gains", data) if isinstance(data, dict) else None
    if not isinstance(g, dict) or any(k not in g for k in GAIN_FIELDS):
        raise ValueError(f"gains file {path!s}: needs {', '.join(GAIN_FIELDS)} under \"gains\"")
    vals = {}
    for k in GAIN_FIELDS:
        v = g[k]
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ValueError(f"gains file {path!s}: {k} = {v!r} is invalid: must be a number")
        vals[k] = float(v)
    return sj.SMFTCGains(**vals)


def load_controller(path, *, sign="hard", **kw) -> sj.SMFTC:
    """The SMFTC of a tuned_gains.json with the initial state and projection it was tuned
    with (``controller`` section) and the true sign by default; ``kw`` override."""
    gains = load_gains(path)
    with open(path) as fh:
        data = json.load(fh)
    c = data.get("controller", {}) if isinstance(data, dict) else {}
    opts = {"v0": tuple(c.get("v0", (0.1, 0.1))), "lam_hat0": tuple(c.get("lam_hat0", (1.5, 1.5))),
            "lam_bounds": None if c.get("lam_bounds", (0.1, 2.0)) is None else tuple(c.get("lam_bounds", (0.1, 2.0)))}
    if sign != "hard":
        opts["sign_width"] = float(c.get("final_width", 0.05))
    opts.update(kw)
    return sj.smftc(gains, sign=sign, **opts)


def gains_document(tuner: Tuner, *, validation=None, extra=None) -> dict:
    c = tuner.config
    con = tuner.constrained()
    init = tuner.initial_constrained()
    doc = {
        "gains": {k: float(getattr(con, k)) for k in GAIN_FIELDS},
        "constraint": {"equation": "k2i = alpha / beta + rho_i, 0 < rho_i <= 2 delta_i (eq. 32)",
                       "alpha": float(con.alpha), "beta": float(con.beta),
                       "alpha_over_beta": float(con.alpha) / float(con.beta),
                       "rho": [float(x) for x in np.asarray(con.rho)],
                       "delta": [float(x) for x in tuner.delta],
                       "k2": [float(con.k21), float(con.k22)]},
        "initial": {"gains": {k: float(getattr(init, k)) for k in GAIN_FIELDS},
                    "beta": float(init.beta), "rho": [float(x) for x in np.asarray(init.rho)],
                    "note": tuner.init_note},
        "theta": {n: float(v) for n, v in zip(THETA_NAMES, np.asarray(tuner.selected_theta))},
        "selection": {"n": c.select, "every": c.select_every, "seed": c.seed + 30011,
                      "sign": "hard", "scores": tuner.selection,
                      "selected_iteration": (tuner.best or {}).get("iteration",
                                                                   tuner.iteration)},
        "controller": {"v0": list(c.v0), "lam_hat0": list(c.lam_hat0),
                       "lam_bounds": None if c.lam_bounds is None else list(c.lam_bounds),
                       "sign": "hard", "train_sign": c.sign,
                       "final_width": tuner.width(max(c.iters - 1, 0))},
        "delta_estimate": tuner.delta_info,
        "loss_scales": tuner.objective.scales.to_dict(),
        "loss_history": [{k: r[k] for k in ("iteration", "loss", "grad_norm", "width",
                                            "n_diverged", "skipped")} for r in tuner.history],
        "seeds": {"train": c.seed, "holdout": c.holdout_seed, "delta": c.seed + 20011,
                  "select": c.seed + 30011},
        "versions": _versions(),
        "config": c.to_dict(),
    }
    if validation is not None:
        doc["validation"] = validation
    if extra:
        doc.update(extra)
    return doc


# --------------------------------------------------------------------------------------
# post-processing: validation, figures, report
# --------------------------------------------------------------------------------------

def case52(gains_by_name: dict, config: TuneConfig, *, decimate=None):
    """Trajectories of the paper's case 5.2 (faults of eq. (38), lam_hat0 = (0.5, 0.8)) with
    the true sign, for each ``{name: SMFTCGains}``, plus CTC."""
    T = max(config.t_final, 1.0)
    n = round(T / config.dt)
    dec = decimate or max(d for d in range(1, 21) if n % d == 0)
    fault = sj.paper_fault()
    out = {}
    for name, g in gains_by_name.items():
        ctrl = sj.smftc(g, v0=config.v0, lam_hat0=(0.5, 0.8), sign="hard",
                        lam_bounds=None if config.lam_bounds is None else tuple(config.lam_bounds))
        out[name] = sj.simulate(sj.paper_robot(), ctrl, fault, t_final=T, dt=config.dt,
                                decimate=dec, dtype=config.dtype)
    out["CTC"] = sj.simulate(sj.paper_robot(), sj.ctc(), fault, t_final=T, dt=config.dt,
                             decimate=dec, dtype=config.dtype)
    return out


def _figures(out, tuner, trajs, values):
    from spacejax import plots

    made = {}
    try:
        fig = plots.plot_loss_curve({"train loss": [r["loss"] if r["loss"] is not None else np.nan
                                                     for r in tuner.history]},
                                    title="training loss per iteration (its batch of the training set)")
        plots.save_figure(fig, os.path.join(out, FIGURES["loss"]))
        made["loss"] = FIGURES["loss"]
    except ValueError:
        pass
    if trajs:
        fig = plots.plot_tracking(trajs, sj.paper_fault(), error_scale="symlog",
                                  title="case 5.2 (faults of eq. (38)), true sign: before / after tuning")
        plots.save_figure(fig, os.path.join(out, FIGURES["case52"]))
        made["case52"] = FIGURES["case52"]
    if values:
        fig = plots.plot_histograms({k: v["itae"] for k, v in values.items()}, log_x=True,
                                    xlabel="post-fault ITAE, sum over joints [rad s²]",
                                    title="held-out scenarios, true sign")
        plots.save_figure(fig, os.path.join(out, FIGURES["holdout"]))
        made["holdout"] = FIGURES["holdout"]
    return made


def _traj_row(tr) -> dict:
    m = tr.metrics
    return {"status": int(m.status), "itae_post": [float(x) for x in np.asarray(m.itae_post)],
            "rms_error_last": [float(x) for x in np.asarray(m.rms_error_last)],
            "max_tau": [float(x) for x in np.asarray(m.max_tau)],
            "chattering": [float(x) for x in np.asarray(m.chattering)],
            "lam_error_last": [float(x) for x in np.asarray(m.lam_error_last)]}


def postprocess(tuner: Tuner, out: str, *, progress=False, log=print, extra_sections=None):
    """Validation, figures, tuned_gains.json and report.md in ``out``."""
    from spacejax.sweep import sample_scenarios

    c = tuner.config
    tuned, paper = tuner.gains(), sj.paper_gains()
    spec_hard = c.spec("hard")
    validation, values, rows, checks = None, None, None, None
    t0 = time.perf_counter()
    if c.holdout > 0:
        log(f"validating on {c.holdout} held-out scenarios (seed {c.holdout_seed}, true sign) ...")
        sc = sample_scenarios(c.holdout_seed, c.holdout, c.distribution())
        from .validate import goal_check, holdout_table

        rows, values = holdout_table(
            sc, {"tuned": spec_hard.controller(tuned), "paper": spec_hard.controller(paper),
                 "CTC": sj.ctc()}, t_final=c.t_final, dt=c.dt, dtype=c.dtype, progress=progress)
        checks = goal_check(rows["tuned"], rows["paper"])
        validation = {"n": c.holdout, "seed": c.holdout_seed, "sign": "hard", "rows": rows,
                      "goal": checks, "goal_met": all(ch["pass"] for ch in checks
                                                      if ch["pass"] is not None)}
    t_val = time.perf_counter() - t0
    trajs = case52({"paper gains": paper, "tuned gains": tuned}, c)
    c52 = {k: _traj_row(v) for k, v in trajs.items()}
    figs = _figures(out, tuner, trajs, values)
    doc = gains_document(tuner, validation=validation,
                         extra={"case52": c52, "figures": figs,
                                "timing": {**tuner.timing, "validation_s": t_val}})
    _write_json(os.path.join(out, GAINS_FILE), doc)
    report = render_report(tuner, doc, rows, checks, figs, extra_sections)
    with open(os.path.join(out, REPORT_FILE), "w") as fh:
        fh.write(report)
    return doc


def render_report(tuner, doc, rows, checks, figs, extra_sections=None) -> str:
    from .validate import markdown_goal, markdown_table

    c = tuner.config
    con, init = tuner.constrained(), tuner.initial_constrained()
    h = tuner.history
    L = [r["loss"] for r in h if r["loss"] is not None]
    s = ["# SMFTC gain tuning report", ""]
    n_set = c.training_set_size()
    data = (f"{c.batch} fresh scenarios each" if n_set == 0 else
            f"{c.batch} scenarios each, cycled through a fixed training set of {n_set}")
    s += [f"Run: {c.iters} Adam iterations (lr {c.lr:g}, clip {c.clip:g}) of {data}, "
          f"{c.t_final:g} s at dt = {c.dt:g} s ({c.dtype}), gradient mode "
          f"`{c.mode}`, training sign `{c.sign}` with boundary-layer width {c.width0:g} -> "
          f"{c.width1:g} rad/s; seeds train {c.seed}, "
          f"held-out {c.holdout_seed}.", ""]
    s += ["## Constraint (eq. 32)", "",
          f"delta = ({tuner.delta[0]:.4g}, {tuner.delta[1]:.4g}) "
          f"({(tuner.delta_info or {}).get('method', '')}; floor {c.delta_floor:g}"
          + (f"; raw max |xi| = ({tuner.delta_info['max_abs_xi'][0]:.3g}, "
             f"{tuner.delta_info['max_abs_xi'][1]:.3g})" if tuner.delta_info and
             "max_abs_xi" in tuner.delta_info else "") + ").", "",
          f"Initialisation: {tuner.init_note}.", "",
          "| | k11 | k12 | alpha | beta | alpha/beta | rho1 | rho2 | k21 | k22 | Gamma | eps | alpha·Gamma |",
          "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, g in (("paper (initial)", init), ("tuned", con)):
        rho = np.asarray(g.rho, float)
        s.append(f"| {name} | {float(g.k11):.4g} | {float(g.k12):.4g} | {float(g.alpha):.4g} | "
                 f"{float(g.beta):.4g} | {float(g.alpha) / float(g.beta):.4g} | {rho[0]:.4g} | "
                 f"{rho[1]:.4g} | {float(g.k21):.4g} | {float(g.k22):.4g} | {float(g.Gamma):.4g} | "
                 f"{float(g.eps):.4g} | {float(g.alpha) * float(g.Gamma):.4g} |")
    s += ["", "alpha enters twice: through k2i = alpha/beta + rho_i and as the factor of the "
          "adaptation rate alpha·Gamma of eq. (20).", ""]
    s += ["## Training", ""]
    if L:
        s.append(f"Loss {L[0]:.4g} -> {L[-1]:.4g} (min {min(L):.4g}); "
                 f"{sum(r['skipped'] for r in h)} skipped updates, "
                 f"{sum(r['n_diverged'] for r in h)} diverged training rollouts, "
                 f"{sum(r['grad_dropped'] for r in h)} dropped scenario gradients. "
                 f"Scales (initial batch means): "
                 + ", ".join(f"{k} {v:.3g}" for k, v in tuner.objective.scales.to_dict().items())
                 + f". Weights: {c.weights}.")
    if c.select > 0 and tuner.best is not None:
        s += ["", f"Selection: validation loss (true sign, {c.select} scenarios of seed "
              f"{c.seed + 30011}) of the initial gains and every {c.select_every} iterations: "
              + ", ".join(f"{r['iteration']}: {r['loss']:.4g}" for r in tuner.selection)
              + f". Result: the iterate after **{tuner.best['iteration']}** iterations."]
    tm = tuner.timing
    s += ["", f"Time: setup {tm['setup_s']:.1f} s, iterations {tm['iterations_s']:.1f} s "
          f"(first, with compilation, {tm['first_iteration_s'] or 0:.1f} s), selection "
          f"{tm.get('selection_s', 0.0):.1f} s.", ""]
    if rows is not None:
        s += [f"## Held-out validation ({c.holdout} scenarios, true sign)", "",
              markdown_table(rows), "", markdown_goal(checks), ""]
        if not all(ch["pass"] for ch in checks if ch["pass"] is not None):
            s += ["**The Pareto goal is not met by this run** (see the rows marked NO).", ""]
    s += ["## Case 5.2 (true sign)", "", "| controller | status | post-fault ITAE | max abs tau | "
          "chattering | lam error |", "|---|---|---|---|---|---|"]
    for k, r in doc.get("case52", {}).items():
        s.append(f"| {k} | {sj.rollout.STATUS_NAMES.get(r['status'], r['status'])} | "
                 + " / ".join(f"{x:.3g}" for x in r["itae_post"]) + " | "
                 + " / ".join(f"{x:.3g}" for x in r["max_tau"]) + " | "
                 + " / ".join(f"{x:.3g}" for x in r["chattering"]) + " | "
                 + (" / ".join(f"{x:.3g}" for x in r["lam_error_last"]) if k != "CTC" else "n/a")
                 + " |")
    s.append("")
    if extra_sections:
        s += extra_sections
    if figs:
        s += ["## Figures", ""] + [f"![{k}]({v})" for k, v in figs.items()] + [""]
    return "\n".join(s)


# --------------------------------------------------------------------------------------
# top level
# --------------------------------------------------------------------------------------

def tune(config: TuneConfig, out: str | None = None, *, resume=False, progress=None,
         log=None, validate=True) -> Tuner:
    """Run (or, with ``resume``, continue) a tuning job; post-process into ``out``."""
    log = log or (lambda m: None)
    if resume:
        tuner = Tuner.load(out, config, log=log)
    else:
        tuner = Tuner(config, out, log=log)
        tuner.setup()
    tuner.run(progress)
    if out is not None and validate:
        postprocess(tuner, out, log=log)
    return tuner


class _UsageError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise _UsageError(message)


_DIST_FLAGS = [("--p-joint1", "p_joint1"), ("--onset-min", "onset_min"),
               ("--onset-max", "onset_max"), ("--lam-min", "lam_min"), ("--lam-max", "lam_max"),
               ("--p-ramp", "p_ramp"), ("--ramp-min", "ramp_min"), ("--ramp-max", "ramp_max"),
               ("--dq0", "dq0_max"), ("--dqd0", "dqd0_max"), ("--amp-min", "amp_min"),
               ("--amp-max", "amp_max"), ("--omega-min", "omega_min"),
               ("--omega-max", "omega_max")]
_WEIGHT_FLAGS = [("--w-itae", "itae"), ("--w-lam", "lam"), ("--w-effort", "effort"),
                 ("--w-chat", "chattering"), ("--w-last", "last"), ("--w-tau", "tau"),
                 ("--w-diverged", "diverged")]
#: options that may differ from the checkpointed run when resuming
_RESUME_FREE = {"iters", "holdout", "quiet", "cmaes", "worst_case"}


def _parser():
    p = _Parser(prog=PROG, description="Tune the SMFTC gains by gradient descent through the "
                                       "simulator; writes tuned_gains.json, report.md and figures.")
    d = TuneConfig()
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument("--force", action="store_true", help="overwrite a non-empty DIR")
    p.add_argument("--resume", action="store_true", help="continue the run checkpointed in DIR")
    p.add_argument("--quick", action="store_true",
                   help="small smoke run (10 s horizon at 2 ms, 4 x 4 scenarios, 64 held out)")
    p.add_argument("--iters", type=int, default=None, help=f"Adam iterations (default {d.iters})")
    p.add_argument("--batch", type=int, default=None, help=f"scenarios per iteration (default {d.batch})")
    p.add_argument("--train-set", type=int, default=None,
                   help="cycle through a fixed training set of this many scenarios (a multiple "
                        "of --batch; default 4 x --batch; 0: fresh scenarios at every iteration)")
    p.add_argument("--select", type=int, default=None,
                   help="score the initial gains and every --select-every-th iterate on this "
                        "many validation scenarios (true sign) and return the best (default "
                        "0: the last iterate)")
    p.add_argument("--select-every", type=int, default=None,
                   help=f"iterations between validation scores (default {d.select_every})")
    p.add_argument("--t-final", type=float, default=None, help=f"horizon [s] (default {d.t_final:g})")
    p.add_argument("--dt", type=float, default=None, help=f"step [s] (default {d.dt:g})")
    p.add_argument("--lr", type=float, default=None, help=f"Adam learning rate (default {d.lr:g})")
    p.add_argument("--clip", type=float, default=None, help=f"gradient global-norm clip (default {d.clip:g})")
    p.add_argument("--seed", type=int, default=None, help="training seed (default 0)")
    p.add_argument("--holdout", type=int, default=None,
                   help=f"held-out scenarios for validation (default {d.holdout}; 0: skip)")
    p.add_argument("--holdout-seed", type=int, default=None, help="held-out seed (default seed + 10007)")
    p.add_argument("--mode", choices=("fwd", "rev"), default=None,
                   help="gradient mode: fwd (jacfwd, default) or rev (reverse + checkpointing)")
    p.add_argument("--checkpoint", type=int, default=None,
                   help="reverse-mode checkpoint chunk in steps (default ~sqrt(steps))")
    p.add_argument("--chunk", type=int, default=None, help="scenarios per vmap (default: whole batch)")
    p.add_argument("--dtype", choices=("float64", "float32"), default=None)
    p.add_argument("--sign", choices=SIGNS, default=None,
                   help=f"sign used in training: ste (true sign forward, tanh derivative), "
                        f"ste-step (true-sign step, tanh-step derivative), tanh or sat "
                        f"(smoothed) (default {d.sign})")
    p.add_argument("--robust", type=float, default=None,
                   help=f"cap per-scenario gradient norms at ROBUST x median (default {d.robust:g})")
    p.add_argument("--explode", type=float, default=None,
                   help=f"skip steps whose gradient norm exceeds EXPLODE x the median of the "
                        f"accepted ones (default {d.explode:g})")
    p.add_argument("--width0", type=float, default=None, help=f"initial tanh width [rad/s] (default {d.width0:g})")
    p.add_argument("--width1", type=float, default=None, help=f"final tanh width [rad/s] (default {d.width1:g})")
    p.add_argument("--delta", default=None,
                   help="disturbance bounds 'd1,d2' of eq. (26) (default: estimated)")
    p.add_argument("--delta-scenarios", type=int, default=None,
                   help=f"rollouts for the delta estimate (default {d.delta_scenarios})")
    p.add_argument("--cmaes", action="store_true",
                   help="also run the CMA-ES baseline with the same rollout budget")
    p.add_argument("--worst-case", action="store_true",
                   help="also search the worst fault for paper and tuned gains")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.add_argument("--cpu-devices", type=int, default=None,
                   help="XLA host devices to split each training batch and validation sweep "
                        "over, e.g. the number of cores (default 1: about 2x slower on 2 "
                        "cores, but see docs/tuning.md: the result moves with the rounding)")
    w = LossWeights()
    g = p.add_argument_group("loss weights")
    for flag, field in _WEIGHT_FLAGS:
        g.add_argument(flag, dest="w_" + field, type=float, default=None,
                       help=f"weight of {field} (default {getattr(w, field):g})")
    g.add_argument("--tau-limit", type=float, default=None,
                   help=f"torque limit [N m] above which max |tau| is penalised (default "
                        f"{w.tau_limit:g}; 0: off)")
    from spacejax.sweep import ScenarioDistribution

    dd = ScenarioDistribution()
    g = p.add_argument_group("scenario distribution (spacejax.sweep.ScenarioDistribution)")
    g.add_argument("--p-fail", default=None, help="P(0, 1, 2 joints fail), e.g. 0.1,0.4,0.5")
    for flag, field in _DIST_FLAGS:
        g.add_argument(flag, dest="d_" + field, type=float, default=None,
                       help=f"{field} (default {float(getattr(dd, field)):.4g})")
    g.add_argument("--payload", type=float, default=None,
                   help="relative +- uncertainty of m2 and J2 (default 0.2)")
    return p


def _pairs(text, flag, n):
    try:
        vals = [float(s) for s in text.split(",")]
    except ValueError:
        raise ValueError(f"{flag} {text!r} is invalid: must be {n} comma-separated numbers") from None
    if len(vals) != n:
        raise ValueError(f"{flag} {text!r} is invalid: must be {n} comma-separated numbers")
    return vals


def _explicit(a) -> dict:
    """Config overrides given on the command line (None = not given)."""
    kw = {}
    for name in ("iters", "batch", "t_final", "dt", "lr", "clip", "seed", "holdout",
                 "holdout_seed", "mode", "checkpoint", "chunk", "dtype", "sign", "robust",
                 "explode",
                 "width0", "width1", "delta_scenarios", "train_set", "select",
                 "select_every"):
        v = getattr(a, name)
        if v is not None:
            kw[name] = v
    if a.delta is not None:
        kw["delta"] = _pairs(a.delta, "--delta", 2)
    weights = {f: getattr(a, "w_" + f) for _, f in _WEIGHT_FLAGS if getattr(a, "w_" + f) is not None}
    if a.tau_limit is not None:
        if not (math.isfinite(a.tau_limit) and a.tau_limit >= 0):
            raise ValueError(f"--tau-limit {a.tau_limit!r} is invalid: must be >= 0 [N m] "
                             f"(0: no torque penalty)")
        weights["tau_limit"] = a.tau_limit if a.tau_limit > 0 else None
    if weights:
        kw["weights"] = weights
    dist = {f: getattr(a, "d_" + f) for _, f in _DIST_FLAGS if getattr(a, "d_" + f) is not None}
    if a.p_fail is not None:
        dist["p_fail"] = _pairs(a.p_fail, "--p-fail", 3)
    if a.payload is not None:
        if not (0 <= a.payload < 1):
            raise ValueError(f"--payload {a.payload!r} is invalid: must be in [0, 1)")
        dist["m_rel"] = [0.0, 0.0, a.payload]
        dist["J_rel"] = [0.0, 0.0, a.payload]
    if dist:
        kw["dist"] = dist
    return kw


_FLAG_OF = {"t_final": "--t-final", "holdout_seed": "--holdout-seed", "width0": "--width0",
            "delta_scenarios": "--delta-scenarios"}


def _build_config(a) -> TuneConfig:
    kw = _explicit(a)
    base = quick_config() if a.quick else TuneConfig()
    d = base.to_dict()
    if "weights" in kw:
        d["weights"] = {**d["weights"], **kw.pop("weights")}
    if "dist" in kw:
        d["dist"] = {**(d["dist"] or {}), **kw.pop("dist")}
    if "seed" in kw and "holdout_seed" not in kw:
        d["holdout_seed"] = None
    d.update(kw)
    return TuneConfig.from_dict(d)


def _resume_config(a) -> TuneConfig:
    path = os.path.join(a.out, CONFIG_FILE)
    if not os.path.exists(path) or not os.path.exists(os.path.join(a.out, STATE_FILE)):
        raise ValueError(f"--resume: {a.out} holds no checkpoint ({CONFIG_FILE}, {STATE_FILE})")
    with open(path) as fh:
        saved = json.load(fh)
    kw = _explicit(a)
    for k, v in kw.items():
        if k in _RESUME_FREE:
            continue
        cur = saved.get(k)
        if k in ("weights", "dist"):
            cur = cur or {}
            diff = any(cur.get(kk) != vv for kk, vv in v.items())
        else:
            diff = cur != v
        if diff:
            raise ValueError(f"--resume: {_FLAG_OF.get(k, '--' + k.replace('_', '-'))} differs "
                             f"from the checkpointed run ({cur!r}); only --iters and --holdout "
                             f"may change")
    saved.update({k: kw[k] for k in ("iters", "holdout") if k in kw})
    return TuneConfig.from_dict(saved)


class _Progress:
    def __init__(self, stream=None):
        self.stream = stream or sys.stderr
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.t0 = time.perf_counter()

    def __call__(self, rec, total):
        it = rec["iteration"] + 1
        el = time.perf_counter() - self.t0
        frac = it / total
        bar = "#" * int(round(20 * frac)) + "." * (20 - int(round(20 * frac)))
        loss = rec["loss"]
        msg = (f"[{bar}] iter {it}/{total}  loss {loss:.4g}  |grad| {rec['grad_norm']:.3g}  "
               f"width {rec['width']:.3g}  diverged {rec['n_diverged']}"
               + ("  SKIPPED" if rec["skipped"] else "") + f"  {rec['time_s']:.1f} s/it")
        if self.tty:
            self.stream.write("\r" + msg + ("\n" if it >= total else ""))
        else:
            self.stream.write(msg + "\n")
        self.stream.flush()


def main(argv=None) -> int:
    """CLI entry point; returns the exit status (2 for bad options)."""
    try:
        a = _parser().parse_args(argv)
        if a.resume and a.force:
            raise ValueError("--resume and --force exclude each other")
        out = a.out
        if os.path.exists(out) and not os.path.isdir(out):
            raise ValueError(f"--out {out}: exists and is not a directory")
        if a.resume:
            config = _resume_config(a)
        else:
            config = _build_config(a)
            if os.path.isdir(out) and os.listdir(out) and not a.force:
                raise ValueError(f"--out {out}: directory exists and is not empty (use --force "
                                 f"to overwrite or --resume to continue)")
        if a.cpu_devices is not None and a.cpu_devices < 1:
            raise ValueError(f"--cpu-devices {a.cpu_devices} is invalid: must be >= 1")
        if a.cmaes:
            import importlib.util

            if importlib.util.find_spec("cmaes") is None:
                raise ValueError("--cmaes needs the optional 'cmaes' package (pip install "
                                 "'spacejax[cma]')")
    except (_UsageError, ValueError) as e:
        print(f"{PROG}: error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    except SystemExit as e:  # --help
        return int(e.code or 0)

    from spacejax.sweep import _request_cpu_devices

    # before JAX starts; each rollout loop is one single-threaded function, so several host
    # devices are what uses several cores (opt-in: the tuned result moves with the rounding)
    cpu_devices = _request_cpu_devices(a.cpu_devices) if (a.cpu_devices or 1) > 1 else "1 device"
    jax.config.update("jax_enable_x64", True)
    os.makedirs(out, exist_ok=True)
    if not a.resume:
        for f in (STATE_FILE, HISTORY_FILE, GAINS_FILE, REPORT_FILE, *FIGURES.values()):
            if os.path.exists(os.path.join(out, f)):
                os.remove(os.path.join(out, f))
    _write_json(os.path.join(out, CONFIG_FILE), config.to_dict())
    log = (lambda m: None) if a.quiet else (lambda m: print(m, file=sys.stderr, flush=True))
    progress = None if a.quiet else _Progress()
    t0 = time.perf_counter()
    if a.resume:
        tuner = Tuner.load(out, config, log=log)
        log(f"resuming at iteration {tuner.iteration}/{config.iters}")
    else:
        tuner = Tuner(config, out, log=log)
        tuner.setup()
    log(f"  {len(jax.local_devices())} device(s) ({cpu_devices})")
    log("  " + describe(tuner.constrained()) + "  (initial)")
    try:
        tuner.run(progress)
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted after iteration {tuner.iteration}/{config.iters}; the "
              f"checkpoint in {out} continues with --resume", file=sys.stderr)
        return 130
    log("  " + describe(tuner.constrained()) + "  (tuned)")
    extra = []
    if a.cmaes:
        from .cmaes_baseline import compare_on_tuner

        log("CMA-ES baseline with the same rollout budget ...")
        cmp = compare_on_tuner(tuner, log=log)
        extra += cmp["report_lines"]
    if a.worst_case:
        from .worst_case import worst_case_report

        log("worst-case fault search ...")
        extra += worst_case_report(tuner, log=log)["report_lines"]
    doc = postprocess(tuner, out, progress=not a.quiet, log=log, extra_sections=extra)
    v = doc.get("validation")
    print(f"tuned gains: " + ", ".join(f"{k} {doc['gains'][k]:.4g}" for k in GAIN_FIELDS))
    print("constraint: " + describe(tuner.constrained()))
    if v:
        from .validate import markdown_goal, markdown_table

        print(markdown_table(v["rows"]))
        print(markdown_goal(v["goal"]))
    print(f"wrote {out}/{GAINS_FILE}, {REPORT_FILE}, " + ", ".join(doc["figures"].values())
          + f" in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
