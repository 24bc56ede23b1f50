"""Monte-Carlo fault sweeps: scenario distributions, chunked and sharded batch rollouts,
fault-tolerance envelopes, worst cases and the ``python -m spacejax.sweep`` CLI.

* :class:`ScenarioDistribution` describes random faults (how many joints, which, onset,
  residual gain, step or ramp), initial joint-angle perturbations (zero momentum),
  reference amplitude and frequency and payload/parameter uncertainty; every range is
  validated on construction.
* :func:`sample_scenarios` draws a batched :class:`Scenarios` pytree with ``jax.random``;
  scenario ``i`` depends only on ``(key, i)`` (``fold_in``), so any slice of indices can be
  drawn on its own (multi-host sweeps, resampling one scenario).
* :func:`run_sweep` evaluates the scenarios in fixed-shape chunks with
  ``jit(shard_map(vmap(simulate(..., metrics_only=True))))`` over all local devices; it
  compiles once per chunk shape and device memory does not grow with N or the horizon.
* :func:`envelope_grid` maps success over (lam1, lam2) or (lam, onset) for SMFTC
  (projected and literal) and CTC.

See docs/sweeps.md.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import os
import platform
import re
import sys
import time
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from . import xla
from ._pytree import check_field, is_concrete, pytree_dataclass
from .controllers import SMFTCGains, ctc, smftc
from .faults import FaultScenario
from .params import RobotParams, paper_robot
from .reference import SineReference
from .metrics import OK, STATUS_NAMES, SUCCESS_TOL, Metrics
from .rollout import PlantState, initial_state, n_steps_for, simulate

try:  # JAX >= 0.6 exports shard_map at the top level
    _shard_map = jax.shard_map
    _SHARD_MAP_CHECK = {"check_vma": False}
except AttributeError:  # pragma: no cover - older JAX
    from jax.experimental.shard_map import shard_map as _shard_map

    _SHARD_MAP_CHECK = {"check_rep": False}

__all__ = [
    "ScenarioDistribution", "Scenarios", "sample_scenarios", "make_controller", "CONTROLLERS",
    "run_sweep", "SweepResult", "envelope_grid", "EnvelopeGrid", "resimulate", "load_gains",
    "SUCCESS_TOL", "main",
]

CONTROLLERS = ("smftc", "smftc-literal", "ctc")
_ROBOT_FIELDS = ("m0", "m1", "m2", "J0", "J1", "J2", "l0", "l1", "l2", "a1", "a2")
_PERCENTILES = (50, 90, 95, 99)
#: scalar keys (max over the two joints) used by summary(), worst() and the figures
SUMMARY_KEYS = ("rms_error_post", "max_tau", "lam_error_last")


# --------------------------------------------------------------------------------------
# scenario distributions
# --------------------------------------------------------------------------------------

def _concrete(*xs):
    return all(is_concrete(x) for x in xs)


def _fmt(v):
    a = np.asarray(v, dtype=float)
    if a.ndim == 0:
        return repr(float(a))
    return "(" + ", ".join(repr(float(x)) for x in a.ravel()) + ")"


def _bad(name, value, rule):
    raise ValueError(f"ScenarioDistribution.{name} = {_fmt(value)} is invalid: must be {rule}")


@pytree_dataclass
class ScenarioDistribution:
    """Distribution of fault scenarios for Monte-Carlo sweeps. All fields are leaves.

    Faults: with probabilities ``p_fail = (p0, p1, p2)`` no joint, one joint or both joints
    fail; a single failure hits joint 1 with probability ``p_joint1`` (else joint 2). Each
    failing joint gets an onset ``t_fault ~ U[onset_min, onset_max]`` [s], a residual gain
    ``lam ~ U[lam_min, lam_max]`` in (0, 1] and, with probability ``p_ramp``, an incipient
    (linear ramp) fault of duration ``U[ramp_min, ramp_max]`` [s] instead of a step. Healthy
    joints have lam = 1, t_fault = 0, ramp = 0.

    Initial state: joint angles q_r(0) = q_rd(0) + U[-dq0_max, dq0_max] [rad] and rates
    U[-dqd0_max, dqd0_max] [rad/s] per joint, base rate from zero angular momentum.

    Reference: per joint q_rd,i = amplitude_i sin(omega_i t + phase_i) with
    amplitude ~ U[amp_min, amp_max] [rad], omega ~ U[omega_min, omega_max] [rad/s] and the
    paper's phases (0, pi/2) (theta1d a sine, theta2d a cosine).

    Parameter uncertainty: the plant's masses (m0, m1, m2) are the nominal ones times
    1 + U[-m_rel_i, m_rel_i], inertias (J0, J1, J2) likewise with ``J_rel``; the controller
    keeps the nominal model. Default: +-20 % on the payload-carrying link 2 (m2, J2).
    """

    p_fail: object = (0.1, 0.4, 0.5)
    p_joint1: object = 0.5
    onset_min: object = 5.0
    onset_max: object = 20.0
    lam_min: object = 0.1
    lam_max: object = 0.9
    p_ramp: object = 0.25
    ramp_min: object = 0.5
    ramp_max: object = 5.0
    dq0_max: object = 0.1
    dqd0_max: object = 0.0
    amp_min: object = 0.5
    amp_max: object = 1.0
    omega_min: object = 0.1 * math.pi
    omega_max: object = 0.3 * math.pi
    m_rel: object = (0.0, 0.0, 0.2)
    J_rel: object = (0.0, 0.0, 0.2)

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, (list, tuple, int, float)):
                object.__setattr__(self, f.name, np.asarray(v, dtype=float))
        shapes = {"p_fail": (3,), "m_rel": (3,), "J_rel": (3,)}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            want = shapes.get(f.name, ())
            if np.shape(v) != want:
                raise ValueError(f"ScenarioDistribution.{f.name} has shape {np.shape(v)}: "
                                 f"must have shape {want}")
            check_field("ScenarioDistribution", f.name, v, "a finite number", np.isfinite)
        unit = lambda a: (a >= 0) & (a <= 1)
        for name in ("p_fail", "p_joint1", "p_ramp"):
            check_field("ScenarioDistribution", name, getattr(self, name),
                        "a probability in [0, 1]", unit)
        if _concrete(self.p_fail) and abs(float(np.sum(self.p_fail)) - 1.0) > 1e-9:
            _bad("p_fail", self.p_fail, f"probabilities of 0, 1, 2 failing joints summing to 1 "
                 f"(they sum to {float(np.sum(self.p_fail))!r})")
        check_field("ScenarioDistribution", "onset_min", self.onset_min, ">= 0 [s]",
                    lambda a: a >= 0)
        for name in ("lam_min", "lam_max"):
            check_field("ScenarioDistribution", name, getattr(self, name),
                        "a residual gain in (0, 1]", lambda a: (a > 0) & (a <= 1))
        for name in ("ramp_min", "dq0_max", "dqd0_max", "amp_min", "omega_min"):
            check_field("ScenarioDistribution", name, getattr(self, name), ">= 0",
                        lambda a: a >= 0)
        check_field("ScenarioDistribution", "dq0_max", self.dq0_max,
                    "<= pi/2 [rad] (perturbations beyond that are not small)",
                    lambda a: a <= math.pi / 2)
        check_field("ScenarioDistribution", "amp_max", self.amp_max,
                    "<= pi [rad] (joint angles are taken in (-pi, pi])", lambda a: a <= math.pi)
        for name in ("m_rel", "J_rel"):
            check_field("ScenarioDistribution", name, getattr(self, name),
                        "relative spreads in [0, 1) (masses and inertias stay > 0)",
                        lambda a: (a >= 0) & (a < 1))
        for lo, hi in (("onset_min", "onset_max"), ("lam_min", "lam_max"),
                       ("ramp_min", "ramp_max"), ("amp_min", "amp_max"),
                       ("omega_min", "omega_max")):
            a, b = getattr(self, lo), getattr(self, hi)
            if _concrete(a, b) and not float(a) <= float(b):
                _bad(lo, a, f"<= {hi} = {float(b)!r}")

    def __repr__(self):
        show = lambda v: _fmt(v) if _concrete(v) else "<traced>"
        parts = [f"{f.name}={show(getattr(self, f.name))}" for f in dataclasses.fields(self)]
        return "ScenarioDistribution(" + ", ".join(parts) + ")"

    def to_dict(self) -> dict:
        """Plain JSON-able dict of the fields."""
        out = {}
        for f in dataclasses.fields(self):
            a = np.asarray(getattr(self, f.name), dtype=float)
            out[f.name] = float(a) if a.ndim == 0 else [float(x) for x in a]
        return out


def _check_batch(owner, tree, n=None):
    leaves = [x for x in jax.tree_util.tree_leaves(tree)]
    for x in leaves:
        if not np.ndim(x):
            raise ValueError(f"Scenarios.{owner} has a scalar leaf: every leaf needs a leading "
                             f"batch axis")
        if n is None:
            n = np.shape(x)[0]
        elif np.shape(x)[0] != n:
            raise ValueError(f"Scenarios.{owner} has batch size {np.shape(x)[0]}: must match "
                             f"the other fields ({n})")
    return n


@pytree_dataclass
class Scenarios:
    """A batch of N closed-loop scenarios; every leaf has a leading axis of length N.

    Attributes:
      robot: plant :class:`RobotParams` (leaves (N,)); the controller uses the nominal model.
      fault: :class:`FaultScenario` (leaves (N, 2)).
      reference: :class:`SineReference` (leaves (N, 2)).
      x0: initial :class:`PlantState` (q, qd of shape (N, 3)).
      index: (N,) int scenario numbers (the ``i`` of ``fold_in(key, i)``); default 0..N-1.
    """

    robot: RobotParams
    fault: FaultScenario
    reference: SineReference
    x0: PlantState
    index: object = None

    def __post_init__(self):
        if not isinstance(self.robot, RobotParams):
            raise ValueError(f"Scenarios.robot = {self.robot!r} is invalid: must be RobotParams")
        if not isinstance(self.fault, FaultScenario):
            raise ValueError(f"Scenarios.fault = {self.fault!r} is invalid: must be FaultScenario")
        if not isinstance(self.reference, SineReference):
            raise ValueError(f"Scenarios.reference = {self.reference!r} is invalid: must be "
                             f"SineReference")
        if not isinstance(self.x0, PlantState):
            object.__setattr__(self, "x0", PlantState(*self.x0))
        if not _concrete(*jax.tree_util.tree_leaves((self.robot, self.fault, self.x0))):
            return
        n = None
        for name in ("robot", "fault", "reference", "x0"):
            n = _check_batch(name, getattr(self, name), n)
        if self.index is None:
            object.__setattr__(self, "index", np.arange(n))
        elif np.shape(self.index) != (n,):
            raise ValueError(f"Scenarios.index has shape {np.shape(self.index)}: must be ({n},)")

    def __len__(self):
        return int(np.shape(self.fault.lam)[0])

    def __repr__(self):
        return f"Scenarios(n={len(self)})"

    def numpy(self) -> "Scenarios":
        """The same scenarios with numpy leaves (host memory)."""
        return jax.tree_util.tree_map(np.asarray, self)

    def take(self, idx) -> "Scenarios":
        """Sub-batch at positions ``idx`` (array of ints or a slice), numpy leaves."""
        idx = np.arange(len(self))[idx] if isinstance(idx, slice) else np.asarray(idx)
        return jax.tree_util.tree_map(lambda a: np.asarray(a)[idx], self)

    def get(self, i: int) -> dict:
        """Scenario at position ``i`` as simulate() keyword arguments (robot, fault,
        reference, x0), unbatched."""
        one = jax.tree_util.tree_map(lambda a: np.asarray(a)[i], self)
        return dict(robot=one.robot, fault=one.fault, reference=one.reference, x0=one.x0)

    def columns(self) -> dict:
        """Scenario parameters as flat named columns (joints numbered 1, 2)."""
        s = self.numpy()
        lam = s.fault.lam
        cols = {"index": s.index.astype(np.int64), "n_fail": np.sum(lam < 1, axis=1)}
        for name, arr in (("lam", lam), ("t_fault", s.fault.t_fault), ("ramp", s.fault.ramp),
                          ("amplitude", s.reference.amplitude), ("omega", s.reference.omega),
                          ("phase", s.reference.phase), ("offset", s.reference.offset)):
            for j in range(2):
                cols[f"{name}_{j + 1}"] = arr[:, j]
        r = s.reference
        q_d0 = r.offset + r.amplitude * np.sin(r.phase)
        for j in range(2):
            cols[f"dq0_{j + 1}"] = s.x0.q[:, j + 1] - q_d0[:, j]
        for j in range(3):
            cols[f"q0_{j}"] = s.x0.q[:, j]
        for j in range(3):
            cols[f"qd0_{j}"] = s.x0.qd[:, j]
        for name in _ROBOT_FIELDS:
            cols[name] = np.broadcast_to(np.asarray(getattr(s.robot, name)), (len(self),))
        return cols


def _sample_one(key, dist: ScenarioDistribution, nominal: RobotParams):
    dtype = jnp.result_type(float)
    ks = jax.random.split(key, 12)
    u = lambda k, lo, hi, shape=(2,): jax.random.uniform(k, shape, dtype, 0.0, 1.0) * (hi - lo) + lo
    n_fail = jax.random.choice(ks[0], 3, p=jnp.asarray(dist.p_fail, dtype))
    joint1 = jax.random.uniform(ks[1], (), dtype) < dist.p_joint1
    failing = jnp.where(n_fail == 2, jnp.array([True, True]),
                        jnp.where(n_fail == 1, jnp.stack([joint1, ~joint1]),
                                  jnp.array([False, False])))
    lam = jnp.where(failing, u(ks[2], dist.lam_min, dist.lam_max), 1.0)
    t_fault = jnp.where(failing, u(ks[3], dist.onset_min, dist.onset_max), 0.0)
    is_ramp = failing & (jax.random.uniform(ks[4], (2,), dtype) < dist.p_ramp)
    ramp = jnp.where(is_ramp, u(ks[5], dist.ramp_min, dist.ramp_max), 0.0)
    # clamp: U[lo, hi] * scale + lo can round a hair outside [lo, hi]
    lam = jnp.clip(lam, jnp.minimum(dist.lam_min, 1.0), 1.0)
    fault = FaultScenario(t_fault=t_fault, lam=lam, ramp=ramp)
    reference = SineReference(amplitude=u(ks[6], dist.amp_min, dist.amp_max),
                              omega=u(ks[7], dist.omega_min, dist.omega_max),
                              phase=jnp.array([0.0, 0.5 * math.pi], dtype),
                              offset=jnp.zeros(2, dtype))
    m = jnp.asarray(dist.m_rel, dtype)
    J = jnp.asarray(dist.J_rel, dtype)
    fm = 1.0 + u(ks[8], -m, m, (3,))
    fJ = 1.0 + u(ks[9], -J, J, (3,))
    robot = dataclasses.replace(
        nominal, m0=nominal.m0 * fm[0], m1=nominal.m1 * fm[1], m2=nominal.m2 * fm[2],
        J0=nominal.J0 * fJ[0], J1=nominal.J1 * fJ[1], J2=nominal.J2 * fJ[2])
    robot = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), robot)
    dq = u(ks[10], -dist.dq0_max, dist.dq0_max)
    dqd = u(ks[11], -dist.dqd0_max, dist.dqd0_max)
    x0 = initial_state(robot, reference, dq_r=dq, qd_r=dqd)
    return robot, fault, reference, x0


_SAMPLE_BLOCK = 512


@jax.jit
def _sample_batch(key, idx, dist, nominal):
    keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(idx)
    return jax.vmap(_sample_one, in_axes=(0, None, None))(keys, dist, nominal)


def _as_key(key):
    if isinstance(key, (int, np.integer)):
        return jax.random.key(int(key))
    return key


def sample_scenarios(key, n: int, dist: ScenarioDistribution | None = None, *, start: int = 0,
                     nominal: RobotParams | None = None) -> Scenarios:
    """Draw scenarios ``start .. start + n - 1`` of ``dist`` (default
    :class:`ScenarioDistribution`) around the ``nominal`` robot (default paper_robot()).

    ``key`` is a JAX PRNG key or an int seed. Scenario ``i`` uses ``fold_in(key, i)``: the
    same key gives the same scenarios, and ``sample_scenarios(key, n)`` equals the
    concatenation of any split into ``start`` ranges (e.g. one per host). Values are drawn in
    JAX's default float dtype (float64 with x64 enabled).
    """
    dist = ScenarioDistribution() if dist is None else dist
    if not isinstance(dist, ScenarioDistribution):
        raise ValueError(f"dist = {dist!r} is invalid: must be a ScenarioDistribution")
    if not (isinstance(n, (int, np.integer)) and n >= 1):
        raise ValueError(f"n = {n!r} is invalid: must be an integer >= 1")
    if not (isinstance(start, (int, np.integer)) and start >= 0):
        raise ValueError(f"start = {start!r} is invalid: must be an integer >= 0")
    nominal = paper_robot() if nominal is None else nominal
    key = _as_key(key)
    dtype = jnp.result_type(float)
    dist_a = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), dist)
    nom_a = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), nominal)
    idx = np.arange(start, start + n)
    parts = []
    for lo in range(0, n, _SAMPLE_BLOCK):  # fixed block shape: one compilation for any n
        blk = np.arange(start + lo, start + lo + _SAMPLE_BLOCK)
        out = jax.tree_util.tree_map(np.asarray, _sample_batch(key, jnp.asarray(blk, jnp.uint32),
                                                                dist_a, nom_a))
        parts.append(jax.tree_util.tree_map(lambda a: a[:min(_SAMPLE_BLOCK, n - lo)], out))
    robot, fault, reference, x0 = jax.tree_util.tree_map(lambda *a: np.concatenate(a), *parts)
    return Scenarios(robot=robot, fault=fault, reference=reference, x0=PlantState(*x0), index=idx)


# --------------------------------------------------------------------------------------
# controllers
# --------------------------------------------------------------------------------------

def make_controller(name: str, gains: SMFTCGains | None = None):
    """``"smftc"`` (projected lam_hat, the default), ``"smftc-literal"`` (eq. (20) as
    printed, lam_bounds=None) or ``"ctc"`` (computed torque, eq. (37))."""
    if name == "smftc":
        return smftc(gains)
    if name == "smftc-literal":
        return smftc(gains, lam_bounds=None)
    if name == "ctc":
        if gains is not None:
            raise ValueError("gains apply only to the smftc controllers, not to ctc")
        return ctc()
    raise ValueError(f"controller = {name!r} is invalid: must be one of {', '.join(CONTROLLERS)}")


def load_gains(path) -> SMFTCGains:
    """SMFTCGains from a JSON file: the fields at the top level or under a "gains" key
    (other keys, e.g. a tuner's loss history, are ignored)."""
    try:
        with open(path) as fh:
            data = json.load(fh)
    except OSError as e:
        raise ValueError(f"gains file {path!s}: cannot read ({e.strerror})") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"gains file {path!s}: not valid JSON ({e.msg} at line "
                         f"{e.lineno})") from None
    if isinstance(data, dict) and isinstance(data.get("gains"), dict):
        data = data["gains"]
    names = [f.name for f in dataclasses.fields(SMFTCGains)]
    if not isinstance(data, dict):
        raise ValueError(f"gains file {path!s}: must hold a JSON object with {', '.join(names)}")
    missing = [n for n in names if n not in data]
    if missing:
        raise ValueError(f"gains file {path!s}: missing {', '.join(missing)} (expected the "
                         f"SMFTCGains fields at the top level or under \"gains\")")
    vals = {}
    for n in names:
        v = data[n]
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ValueError(f"gains file {path!s}: {n} = {v!r} is invalid: must be a number")
        vals[n] = float(v)
    return SMFTCGains(**vals)


def _controller_name(controller) -> str:
    from .controllers import CTC, SMFTC

    if isinstance(controller, SMFTC):
        return "smftc" if controller.lam_bounds is not None else "smftc-literal"
    if isinstance(controller, CTC):
        return "ctc"
    return type(controller).__name__


# --------------------------------------------------------------------------------------
# sweeps
# --------------------------------------------------------------------------------------

_COMPILED: dict = {}


def _compiled_sweep(mesh, args, *, n_steps, dt, window, lam_band, bounds):
    """AOT-compiled jit(shard_map(vmap(simulate))) for these argument shapes (cached)."""
    leaves, treedef = jax.tree_util.tree_flatten(args)
    key = (tuple(d.id for d in mesh.devices.flat), treedef,
           tuple((np.shape(x), str(x.dtype)) for x in leaves), n_steps, dt, window, lam_band,
           bounds)
    hit = _COMPILED.get(key)
    if hit is not None:
        return hit, False
    t_final = n_steps * dt
    dtype = args[0].x0.q.dtype

    def one(sc, controller, nominal):
        return simulate(sc.robot, controller, sc.fault, sc.reference, t_final=t_final, dt=dt,
                        x0=sc.x0, model=nominal, metrics_only=True, window=window,
                        lam_band=lam_band, bounds=bounds, dtype=dtype)

    def local(sc, controller, nominal):
        return jax.vmap(one, in_axes=(0, None, None))(sc, controller, nominal)

    f = _shard_map(local, mesh=mesh, in_specs=(P("batch"), P(), P()), out_specs=P("batch"),
                   **_SHARD_MAP_CHECK)
    compiled = jax.jit(f).lower(*args).compile()
    _COMPILED[key] = compiled
    return compiled, True


def _cast_float(tree, dtype):
    def c(a):
        a = np.asarray(a)
        numeric = np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)
        return a.astype(dtype) if numeric else a

    return jax.tree_util.tree_map(c, tree)


class _Bar:
    """Plain-text progress line on stderr: done/total, percent, scenarios/s, ETA."""

    def __init__(self, stream=None, width=30):
        self.stream = sys.stderr if stream is None else stream
        self.width = width

    def __call__(self, done, total, elapsed):
        frac = done / total if total else 1.0
        fill = int(round(self.width * frac))
        rate = done / elapsed if elapsed > 0 else float("nan")
        eta = (total - done) / rate if rate and rate == rate and rate > 0 else float("nan")
        eta_s = f"{eta:5.0f}s" if eta == eta else "    ?"
        self.stream.write(f"\r[{'#' * fill}{'.' * (self.width - fill)}] {done}/{total} "
                          f"{100 * frac:5.1f}%  {rate:8.1f} scenarios/s  ETA {eta_s}")
        if done >= total:
            self.stream.write("\n")
        self.stream.flush()


def run_sweep(scenarios: Scenarios, controller="smftc", *, t_final: float = 30.0,
              dt: float = 1e-3, chunk_size: int = 256, nominal: RobotParams | None = None,
              progress: bool | Callable = False, devices=None, dtype=None,
              window: float | None = None, lam_band: float = 0.1,
              bounds=(math.pi, 100.0, 1e6), success_tol: float = SUCCESS_TOL) -> "SweepResult":
    """Closed-loop metrics of every scenario.

    Args:
      scenarios: :class:`Scenarios` (e.g. from :func:`sample_scenarios`).
      controller: an :func:`~spacejax.smftc` / :func:`~spacejax.ctc` object or a name in
        ``CONTROLLERS``.
      t_final, dt: horizon and step [s] (as in :func:`~spacejax.simulate`).
      chunk_size: scenarios per compiled call; capped at N, then rounded up to a multiple of
        the device count with at least 2 per device. The last chunk is padded (with copies
        of the last scenario) and the padding dropped, so one compilation serves all chunks.
      nominal: the model the controller believes (default paper_robot()); the plant is each
        scenario's robot.
      progress: True for a progress line on stderr, or ``callback(done, total, elapsed_s)``.
      devices: devices to shard each chunk over (default ``jax.local_devices()``).
      dtype: float dtype of the rollouts (default: float64 with x64, else float32).
      window, lam_band, bounds: passed to simulate().
      success_tol: success = status ok and max over joints of rms_error_last < success_tol.

    Results do not depend on ``chunk_size`` or on the number of devices: bit for bit with
    FMA-free code (:data:`REPRODUCIBLE_XLA_FLAG`, the CLI's default on x86); with XLA's
    default code generation, to rounding (XLA and LLVM contract a * b + c into FMAs
    differently for other shapes: about 1e-16 relative in float64 and 1e-7 in float32 at
    first, which the hard-sign sliding mode can amplify over long runs, see docs/sweeps.md).
    """
    if not isinstance(scenarios, Scenarios):
        raise ValueError(f"scenarios = {scenarios!r} is invalid: must be Scenarios")
    if isinstance(controller, str):
        controller = make_controller(controller)
    n_steps = n_steps_for(t_final, dt)
    window = min(5.0, float(t_final)) if window is None else float(window)
    if not (isinstance(chunk_size, (int, np.integer)) and chunk_size >= 1):
        raise ValueError(f"chunk_size = {chunk_size!r} is invalid: must be an integer >= 1")
    nominal = paper_robot() if nominal is None else nominal
    dtype = np.dtype(jnp.result_type(float) if dtype is None else jnp.dtype(dtype))
    if not np.issubdtype(dtype, np.floating):
        raise ValueError(f"dtype = {dtype!r} is invalid: must be a float dtype")
    devices = list(jax.local_devices() if devices is None else devices)
    n_dev = len(devices)
    mesh = Mesh(np.array(devices), ("batch",))
    n = len(scenarios)
    # at least 2 per device: XLA compiles a batch of one differently (last-bit changes)
    per_dev = max(2, -(-min(int(chunk_size), n) // n_dev))
    chunk = per_dev * n_dev
    n_chunks = -(-n // chunk)

    host = _cast_float(scenarios.numpy(), dtype)
    sim_tree = (host.robot, host.fault, host.reference, host.x0)
    rep = NamedSharding(mesh, P())
    bat = NamedSharding(mesh, P("batch"))
    ctrl_d = jax.device_put(_cast_float(controller, dtype), rep)
    nom_d = jax.device_put(_cast_float(nominal, dtype), rep)

    def chunk_args(c):
        lo, hi = c * chunk, min((c + 1) * chunk, n)
        idx = np.arange(lo, lo + chunk)
        idx = np.minimum(idx, hi - 1)  # pad with the last real scenario
        sub = jax.tree_util.tree_map(lambda a: a[idx], sim_tree)
        sc = _SimBatch(*sub)
        return jax.device_put(sc, bat), hi - lo

    bar = _Bar() if progress is True else (progress if callable(progress) else None)
    t0 = time.perf_counter()
    first = chunk_args(0)
    compiled, fresh = _compiled_sweep(mesh, (first[0], ctrl_d, nom_d), n_steps=n_steps,
                                      dt=float(dt), window=window, lam_band=float(lam_band),
                                      bounds=tuple(float(b) for b in bounds))
    t_compiled = time.perf_counter()
    outs = []
    done = 0
    pending = None
    args = first
    for c in range(n_chunks):
        out = compiled(args[0], ctrl_d, nom_d)
        nxt = chunk_args(c + 1) if c + 1 < n_chunks else None  # prepared while it runs
        if pending is not None:
            outs.append(_collect(*pending))
            done += pending[1]
            if bar:
                bar(done, n, time.perf_counter() - t_compiled)
        pending = (out, args[1])
        args = nxt
    outs.append(_collect(*pending))
    done += pending[1]
    if bar:
        bar(done, n, time.perf_counter() - t_compiled)
    t_end = time.perf_counter()
    metrics = Metrics(*[np.concatenate([o[i] for o in outs]) for i in range(len(Metrics._fields))])
    run_s = max(t_end - t_compiled, 1e-12)
    timing = dict(compile_s=t_compiled - t0, run_s=run_s, total_s=t_end - t0, n_compiles=int(fresh),
                  n_steps=n_steps, scenarios_per_s=n / run_s,
                  scenario_steps_per_s=n * n_steps / run_s)
    config = dict(controller=_controller_name(controller), t_final=float(t_final), dt=float(dt),
                  dtype=dtype.name, chunk_size=chunk, n_chunks=n_chunks, n_devices=n_dev,
                  devices=[str(d) for d in devices], window=window, lam_band=float(lam_band),
                  bounds=[float(b) for b in bounds], success_tol=float(success_tol))
    return SweepResult(scenarios=scenarios.numpy(), metrics=metrics, timing=timing, config=config)


class _SimBatch(NamedTuple):
    robot: RobotParams
    fault: FaultScenario
    reference: SineReference
    x0: PlantState


def _collect(out, n_real):
    return [np.asarray(a)[:n_real] for a in out]


def _scalar(a):
    """Worse joint of a per-scenario (N,) or (N, 2) metric. NaN means "not applicable"
    (e.g. lam_settling_time of a healthy joint): ignored unless both joints are NaN."""
    a = np.asarray(a, dtype=float)
    if a.ndim == 2:
        a = np.fmax.reduce(a, axis=1)
    return a


def _stats(v):
    v = np.asarray(v, dtype=float)
    fin = v[np.isfinite(v)]
    d = {"n": int(fin.size), "n_nonfinite": int(v.size - fin.size)}
    if fin.size:
        for p, x in zip(_PERCENTILES, np.percentile(fin, _PERCENTILES)):
            d[f"p{p}"] = float(x)
        d["mean"] = float(fin.mean())
        d["max"] = float(fin.max())
    else:
        for p in _PERCENTILES:
            d[f"p{p}"] = None
        d["mean"] = d["max"] = None
    return d


@dataclasses.dataclass
class SweepResult:
    """Per-scenario metrics of a sweep (numpy), its scenarios, timing and configuration.

    Attributes:
      scenarios: :class:`Scenarios` with numpy leaves.
      metrics: :class:`~spacejax.Metrics` of numpy arrays with a leading axis N.
      timing: compile_s, run_s (excluding compilation), total_s, n_compiles, n_steps,
        scenarios_per_s and scenario_steps_per_s (both over run_s).
      config: controller, t_final, dt, dtype, chunk_size, n_devices, ... of the run.
    """

    scenarios: Scenarios
    metrics: Metrics
    timing: dict
    config: dict

    def __len__(self):
        return len(self.scenarios)

    @property
    def status(self) -> np.ndarray:
        return np.asarray(self.metrics.status)

    @property
    def diverged(self) -> np.ndarray:
        return self.status != OK

    @property
    def success(self) -> np.ndarray:
        """Status ok and max over joints of the last-window RMS error < success_tol [rad]."""
        last = _scalar(self.metrics.rms_error_last)
        return (~self.diverged) & (last < self.config.get("success_tol", SUCCESS_TOL))

    def scalar(self, key: str) -> np.ndarray:
        """Metric ``key`` per scenario, the worse joint for per-joint metrics (NaN, "not
        applicable", only where both joints are NaN)."""
        if key not in Metrics._fields:
            raise ValueError(f"key = {key!r} is invalid: must be one of "
                             f"{', '.join(Metrics._fields)}")
        return _scalar(getattr(self.metrics, key))

    def columns(self) -> dict:
        """Scenario parameters, then metrics (per joint ``name_1``, ``name_2``), status,
        status_name, success and max-over-joints ``name_max`` of the summary keys."""
        cols = self.scenarios.columns()
        for name in Metrics._fields:
            a = np.asarray(getattr(self.metrics, name))
            if a.ndim == 2:
                for j in range(a.shape[1]):
                    cols[f"{name}_{j + 1}"] = a[:, j]
            else:
                cols[name] = a
        cols["status_name"] = np.array([STATUS_NAMES.get(int(s), str(int(s))) for s in self.status])
        cols["success"] = self.success
        for k in SUMMARY_KEYS:
            cols[f"{k}_max"] = self.scalar(k)
        return cols

    def to_rows(self, idx=None) -> list[dict]:
        """One dict per scenario (Python scalars) with the keys of :meth:`columns`; all
        scenarios, or those at positions ``idx`` in that order."""
        cols = self.columns()
        idx = range(len(self)) if idx is None else [int(i) for i in np.atleast_1d(idx)]
        conv = lambda v: v.item() if hasattr(v, "item") else v
        return [{k: conv(v[i]) for k, v in cols.items()} for i in idx]

    def write_csv(self, path) -> None:
        """Write :meth:`to_rows` as CSV (floats with full precision, inf as 'inf')."""
        rows = self.to_rows()
        with open(path, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(rows[0]) if rows else [])
            w.writeheader()
            for r in rows:
                w.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in r.items()})

    def worst(self, k: int = 5, key: str = "rms_error_post") -> np.ndarray:
        """Positions of the ``k`` worst scenarios, worst first: diverged ones (earliest
        ``t_fail`` first), then by ``key`` (worse joint) descending, NaN last; ties keep
        their order."""
        v = self.scalar(key)
        rank = np.where(np.isnan(v), -np.inf, v)
        t_fail = np.asarray(self.metrics.t_fail, dtype=float)
        order = np.lexsort((np.arange(len(v)), -rank, t_fail, ~self.diverged))
        return order[:max(0, int(k))]

    def summary(self) -> dict:
        """Success rate, counts by status and percentiles of the summary keys.

        Percentiles (p50, p90, p95, p99, mean, max) are over scenarios with status ok and a
        finite value; ``n`` counts those and ``n_nonfinite`` the rest (diverged scenarios
        have inf errors).
        """
        ok = ~self.diverged
        succ = self.success
        counts = {name: int(np.sum(self.status == code)) for code, name in STATUS_NAMES.items()}
        out = {"n": len(self), "n_success": int(succ.sum()),
               "success_rate": float(succ.mean()) if len(self) else float("nan"),
               "status_counts": counts, "n_diverged": int(self.diverged.sum())}
        for k in SUMMARY_KEYS:
            v = self.scalar(k)
            out[k] = _stats(np.where(ok, v, np.inf))
        return out


def resimulate(scenarios: Scenarios, idx, controller, *, t_final=30.0, dt=1e-3, nominal=None,
               decimate=10, dtype=None, **kw) -> list:
    """Full (decimated) :class:`~spacejax.Trajectory` of the scenarios at positions ``idx``,
    run one by one with simulate() (compiled once for all of them)."""
    if isinstance(controller, str):
        controller = make_controller(controller)
    nominal = paper_robot() if nominal is None else nominal
    out = []
    for i in np.atleast_1d(idx):
        out.append(simulate(controller=controller, t_final=t_final, dt=dt, model=nominal,
                            decimate=decimate, dtype=dtype, **scenarios.get(int(i)), **kw))
    return out


# --------------------------------------------------------------------------------------
# envelopes
# --------------------------------------------------------------------------------------

@dataclasses.dataclass
class EnvelopeGrid:
    """Outcome per grid cell: ``results[name]`` is a :class:`SweepResult` of the
    ``len(y) * len(x)`` cells (row-major, y slow); :meth:`grid` reshapes a metric."""

    kind: str
    x: np.ndarray
    y: np.ndarray
    x_name: str
    y_name: str
    results: dict
    info: dict = dataclasses.field(default_factory=dict)

    def grid(self, controller: str, key: str = "success") -> np.ndarray:
        """(len(y), len(x)) array of ``key`` ("success", "status" or a metric, max over
        joints) for ``controller``."""
        r = self.results[controller]
        if key == "success":
            v = r.success
        elif key == "status":
            v = r.status
        else:
            v = r.scalar(key)
        return np.asarray(v).reshape(len(self.y), len(self.x))

    def success_rate(self) -> dict:
        return {name: float(r.success.mean()) for name, r in self.results.items()}

    def to_dict(self) -> dict:
        return {"kind": self.kind, **_jsonable(self.info), "x_name": self.x_name,
                "y_name": self.y_name,
                "x": [float(v) for v in self.x], "y": [float(v) for v in self.y],
                "success_rate": self.success_rate(),
                "success": {n: self.grid(n).astype(int).tolist() for n in self.results}}


def envelope_grid(kind: str = "lam", x=None, y=None, *, t_fault=(10.0, 15.0), joint: int = 1,
                  ramp: float = 0.0, controllers=CONTROLLERS, gains: SMFTCGains | None = None,
                  reference: SineReference | None = None, nominal: RobotParams | None = None,
                  t_final: float = 30.0, dt: float = 1e-3, chunk_size: int = 256,
                  progress=False, devices=None, dtype=None) -> EnvelopeGrid:
    """Fault-tolerance envelope on a grid, for each controller.

    * ``kind="lam"``: x = lam1, y = lam2 (default linspace(0.1, 1, 10) each); both joints
      fail at ``t_fault`` = (t1, t2) [s] (ramp ``ramp`` s).
    * ``kind="onset"``: x = lam (default linspace(0.1, 1, 10)), y = onset time [s] (default
      linspace(2, t_final - 10, 10)) of a fault on ``joint`` (1 or 2); the other stays healthy.

    The plant is ``nominal`` (default paper_robot()) and so is the controller's model; the
    initial state is on the reference (default paper_reference()) with zero momentum.
    Success per cell: not diverged and RMS error over the last min(5, t_final) s < 1e-2 rad.
    """
    from .reference import paper_reference

    nominal = paper_robot() if nominal is None else nominal
    reference = paper_reference() if reference is None else reference
    if kind == "lam":
        x = np.linspace(0.1, 1.0, 10) if x is None else np.asarray(x, float)
        y = np.linspace(0.1, 1.0, 10) if y is None else np.asarray(y, float)
        X, Y = np.meshgrid(x, y)
        lam = np.stack([X.ravel(), Y.ravel()], axis=1)
        tf = np.broadcast_to(np.asarray(t_fault, float), lam.shape)
        names = ("lam1", "lam2")
        info = {"t_fault": [float(v) for v in np.broadcast_to(np.asarray(t_fault, float), (2,))],
                "ramp": float(ramp)}
    elif kind == "onset":
        if joint not in (1, 2):
            raise ValueError(f"joint = {joint!r} is invalid: must be 1 or 2")
        x = np.linspace(0.1, 1.0, 10) if x is None else np.asarray(x, float)
        y = (np.linspace(2.0, max(2.0, t_final - 10.0), 10) if y is None
             else np.asarray(y, float))
        X, Y = np.meshgrid(x, y)
        lam = np.ones((X.size, 2))
        tf = np.zeros((X.size, 2))
        lam[:, joint - 1] = X.ravel()
        tf[:, joint - 1] = Y.ravel()
        names = (f"lam{joint}", f"t_fault{joint} [s]")
        info = {"joint": int(joint), "ramp": float(ramp)}
    else:
        raise ValueError(f"kind = {kind!r} is invalid: must be 'lam' or 'onset'")
    if x.ndim != 1 or y.ndim != 1 or not x.size or not y.size:
        raise ValueError("x and y must be non-empty 1-D arrays")
    n = lam.shape[0]
    fault = FaultScenario(t_fault=np.array(tf), lam=lam, ramp=np.where(lam < 1, float(ramp), 0.0))
    bcast = lambda t: jax.tree_util.tree_map(
        lambda a: np.broadcast_to(np.asarray(a, float), (n,) + np.shape(a)).copy(), t)
    x0 = initial_state(nominal, reference)
    sc = Scenarios(robot=bcast(nominal), fault=fault, reference=bcast(reference),
                   x0=PlantState(*bcast(tuple(x0))))
    results = {}
    for name in controllers:
        ctrl = make_controller(name, gains if name.startswith("smftc") else None)
        results[name] = run_sweep(sc, ctrl, t_final=t_final, dt=dt, chunk_size=chunk_size,
                                  nominal=nominal, progress=progress, devices=devices, dtype=dtype)
    return EnvelopeGrid(kind=kind, x=x, y=y, x_name=names[0], y_name=names[1], results=results,
                        info=info)


# --------------------------------------------------------------------------------------
# figures (drawn with spacejax.plots)
# --------------------------------------------------------------------------------------

_HIST_LABELS = {"rms_error_post": "post-fault RMS error, worse joint [rad]",
                "max_tau": "max |\u03c4|, worse joint [N m]",
                "lam_error_last": "|\u03bb\u0302 - \u03bb|, last window, worse joint [-]"}


def figure_histograms(result: SweepResult):
    """Histograms of post-fault RMS error, max torque and lam_hat error (diverged scenarios
    are left out and counted in the legends)."""
    from matplotlib.figure import Figure

    from . import plots

    fig = Figure(figsize=(5.0 * len(SUMMARY_KEYS), 4.0), layout="constrained")
    axes = fig.subplots(1, len(SUMMARY_KEYS), squeeze=False)[0]
    name = result.config.get("controller", "sweep")
    for ax, k in zip(axes, SUMMARY_KEYS):
        v = np.where(result.diverged, np.inf, result.scalar(k))
        fin = v[np.isfinite(v) & (v > 0)]
        log_x = bool(fin.size) and fin.max() > 20 * fin.min()
        plots.plot_histograms({name: v}, ax=ax, bins=40, log_x=log_x, xlabel=_HIST_LABELS[k],
                              ylabel="scenarios")
    fig.suptitle(f"{name}: {len(result)} scenarios, {int(result.diverged.sum())} diverged, "
                 f"success {100 * float(result.success.mean()):.1f} %")
    return fig


def figure_envelope(env: EnvelopeGrid, key: str = "rms_error_last"):
    """One heatmap per controller of ``key`` over the grid; failed cells marked x."""
    from matplotlib.figure import Figure

    from . import plots

    names = list(env.results)
    fig = Figure(figsize=(5.2 * len(names), 4.8), layout="constrained")
    axes = fig.subplots(1, len(names), squeeze=False)[0]
    for ax, name in zip(axes, names):
        Z = env.grid(name, key)
        S = env.grid(name, "success")
        plots.plot_heatmap(env.x, env.y, Z, ax=ax, log=True, vmin=1e-5, vmax=1.0,
                           xlabel=env.x_name, ylabel=env.y_name,
                           zlabel=f"{key} [rad] (worse joint)",
                           title=f"{name}: success {100 * S.mean():.0f} % (x: failed)")
        iy, ix = np.nonzero(~S)
        ax.plot(env.x[ix], env.y[iy], "x", color="r", ms=6, ls="none")
    what = (f"both joints fail at t = {tuple(env.info['t_fault'])} s" if "t_fault" in env.info
            else f"joint {env.info.get('joint')} fails")
    fig.suptitle(f"fault-tolerance envelope ({what}, ramp {env.info.get('ramp', 0.0):g} s); "
                 f"success: no divergence and last-window RMS < {SUCCESS_TOL:g} rad")
    return fig


def figure_worst(traj, scenario: dict, title: str):
    """Full trajectory of one (worst-case) scenario."""
    from . import plots

    return plots.plot_trajectory(traj, fault=scenario["fault"], title=title)


# --------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------

#: FMA-free code on x86 (see spacejax.xla); kept under its old name
REPRODUCIBLE_XLA_FLAG = xla.REPRODUCIBLE_FLAG


def _request_cpu_devices(n: int) -> str:
    """Deprecated (kept for tuning/): ``xla.configure(cpu_devices=n)['cpu_devices']``."""
    return xla.configure(small_loops=False, reproducible=False, cpu_devices=n)["cpu_devices"]


class _UsageError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise _UsageError(message)


#: ScenarioDistribution field -> CLI option
_DIST_FLAGS = {"p_fail": "--p-fail", "p_joint1": "--p-joint1", "onset_min": "--onset-min",
               "onset_max": "--onset-max", "lam_min": "--lam-min", "lam_max": "--lam-max",
               "p_ramp": "--p-ramp", "ramp_min": "--ramp-min", "ramp_max": "--ramp-max",
               "dq0_max": "--dq0", "dqd0_max": "--dqd0", "amp_min": "--amp-min",
               "amp_max": "--amp-max", "omega_min": "--omega-min", "omega_max": "--omega-max",
               "m_rel": "--payload", "J_rel": "--payload"}


def _parser():
    p = _Parser(prog="python -m spacejax.sweep",
                description="Monte-Carlo fault sweep of a controller: scenarios.csv, "
                            "summary.json and figures in --out.")
    p.add_argument("--n", type=int, default=1000, help="number of scenarios (default 1000)")
    p.add_argument("--controller", default="smftc", choices=CONTROLLERS)
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--force", action="store_true", help="write into a non-empty --out")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--chunk-size", type=int, default=256)
    p.add_argument("--dtype", default="float32", choices=("float32", "float64"))
    p.add_argument("--t-final", type=float, default=30.0, help="horizon [s]")
    p.add_argument("--dt", type=float, default=1e-3, help="step [s]")
    p.add_argument("--gains", help="JSON file with SMFTCGains fields (top level or under "
                                   "\"gains\"), e.g. written by a tuner")
    p.add_argument("--worst", type=int, default=5, help="worst cases to re-simulate (default 5)")
    p.add_argument("--worst-key", default="rms_error_post",
                   help="metric ranking the worst cases (default rms_error_post)")
    p.add_argument("--grid", action="store_true",
                   help="also compute the (lam1, lam2) envelope of smftc, smftc-literal, ctc")
    p.add_argument("--grid-size", type=int, default=10, help="grid cells per axis (default 10)")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.add_argument("--cpu-devices", type=int, default=None,
                   help="host devices to shard each chunk over on CPU (default: the number "
                        "of cores this process may use; 1 turns sharding off)")
    p.add_argument("--allow-fma", action="store_true",
                   help=f"do not add {REPRODUCIBLE_XLA_FLAG} to XLA_FLAGS (1.4-1.6x faster on "
                        f"CPU, but results then change in the last bits, amplified by the "
                        f"sliding mode, with chunking and device count)")
    d = ScenarioDistribution()
    g = p.add_argument_group("scenario distribution")
    g.add_argument("--p-fail", help=f"P(0, 1, 2 joints fail), e.g. 0.1,0.4,0.5 (default "
                                    f"{','.join(str(float(v)) for v in d.p_fail)})")
    for field, flag in _DIST_FLAGS.items():
        if field in ("p_fail", "m_rel", "J_rel"):
            continue
        g.add_argument(flag, dest=field, type=float, default=None,
                       help=f"ScenarioDistribution.{field} "
                            f"(default {float(getattr(d, field)):.4g})")
    g.add_argument("--payload", type=float, default=None,
                   help="relative +- uncertainty of m2 and J2 (default 0.2)")
    return p


def _distribution(a) -> ScenarioDistribution:
    kw = {}
    for f in dataclasses.fields(ScenarioDistribution):
        v = getattr(a, f.name, None)
        if v is not None and f.name != "p_fail":
            kw[f.name] = v
    if a.p_fail is not None:
        try:
            kw["p_fail"] = tuple(float(s) for s in a.p_fail.split(","))
        except ValueError:
            raise ValueError(f"--p-fail {a.p_fail!r} is invalid: must be three numbers "
                             f"p0,p1,p2") from None
        if len(kw["p_fail"]) != 3:
            raise ValueError(f"--p-fail {a.p_fail!r} is invalid: must be three numbers p0,p1,p2")
    if a.payload is not None:
        d = ScenarioDistribution()
        m, J = np.array(d.m_rel), np.array(d.J_rel)
        m[2] = J[2] = a.payload
        kw["m_rel"], kw["J_rel"] = tuple(m), tuple(J)
    return ScenarioDistribution(**kw)


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.generic,)):
        return _jsonable(x.item())
    if isinstance(x, float) and not math.isfinite(x):
        return str(x)  # JSON has no inf/nan
    return x


def _print_summary(res: SweepResult, worst, key, out=None):
    out = sys.stdout if out is None else out
    s = res.summary()
    t = res.timing
    print(f"{res.config['controller']}: {s['n']} scenarios, success {s['n_success']}/{s['n']} "
          f"({100 * s['success_rate']:.1f} %), status {s['status_counts']}", file=out)
    for k in SUMMARY_KEYS:
        st = s[k]
        if st["n"]:
            print(f"  {k:16s} p50 {st['p50']:.3g}  p90 {st['p90']:.3g}  p95 {st['p95']:.3g}  "
                  f"p99 {st['p99']:.3g}  max {st['max']:.3g}  (n = {st['n']}, "
                  f"{st['n_nonfinite']} non-finite excluded)", file=out)
    print(f"  {t['scenarios_per_s']:.1f} scenarios/s, {t['scenario_steps_per_s']:.3g} "
          f"scenario-steps/s on {res.config['n_devices']} device(s) ({res.config['dtype']}); "
          f"compile {t['compile_s']:.1f} s, run {t['run_s']:.1f} s", file=out)
    if len(worst):
        v = res.scalar(key)
        print(f"worst {len(worst)} by {key} (worse joint):", file=out)
        for i, r in zip(worst, res.to_rows(worst)):
            print(f"  #{r['index']}: {key} {v[i]:.3g}  status {r['status_name']}"
                  + (f" at {r['t_fail']:.2f} s" if math.isfinite(r["t_fail"]) else "")
                  + f"  lam ({r['lam_1']:.2f}, {r['lam_2']:.2f})  "
                  f"t_fault ({r['t_fault_1']:.1f}, {r['t_fault_2']:.1f})  ramp ({r['ramp_1']:.1f}, "
                  f"{r['ramp_2']:.1f})  m2 {r['m2']:.2f}  J2 {r['J2']:.2f}", file=out)


def main(argv=None) -> int:
    """CLI entry point; returns the exit status (2 for bad options)."""
    try:
        a = _parser().parse_args(argv)
        if a.n < 1:
            raise ValueError(f"--n {a.n} is invalid: must be >= 1")
        if a.chunk_size < 1:
            raise ValueError(f"--chunk-size {a.chunk_size} is invalid: must be >= 1")
        if a.worst < 0:
            raise ValueError(f"--worst {a.worst} is invalid: must be >= 0")
        if a.grid_size < 1:
            raise ValueError(f"--grid-size {a.grid_size} is invalid: must be >= 1")
        if a.cpu_devices is not None and a.cpu_devices < 1:
            raise ValueError(f"--cpu-devices {a.cpu_devices} is invalid: must be >= 1")
        if a.worst_key not in Metrics._fields:
            raise ValueError(f"--worst-key {a.worst_key!r} is invalid: must be one of "
                             f"{', '.join(Metrics._fields)}")
        try:
            n_steps_for(a.t_final, a.dt)
        except ValueError as e:
            msg = str(e).replace("t_final =", "--t-final").replace("dt =", "--dt")
            raise ValueError(msg) from None
        try:
            dist = _distribution(a)
        except ValueError as e:  # name the option, keep the field and rule
            msg = str(e)
            for field, flag in _DIST_FLAGS.items():
                msg = re.sub(rf"\bScenarioDistribution\.{field}\b",
                             f"{flag} (ScenarioDistribution.{field})", msg, count=1)
            raise ValueError(msg) from None
        gains = load_gains(a.gains) if a.gains is not None else None
        if gains is not None and a.controller == "ctc":
            raise ValueError("--gains applies only to --controller smftc or smftc-literal")
        controller = make_controller(a.controller, gains)
        out = a.out
        if os.path.exists(out) and not os.path.isdir(out):
            raise ValueError(f"--out {out}: exists and is not a directory")
        if os.path.isdir(out) and os.listdir(out) and not a.force:
            raise ValueError(f"--out {out}: directory exists and is not empty (use --force)")
    except _UsageError as e:
        print(f"spacejax.sweep: error: {e}", file=sys.stderr)
        return 2
    except ValueError as e:
        print(f"spacejax.sweep: error: {e}", file=sys.stderr)
        return 2
    except SystemExit as e:  # --help
        return int(e.code or 0)

    notes = xla.configure(small_loops=True, reproducible=not a.allow_fma,
                          cpu_devices=a.cpu_devices or xla.cpu_count())
    cpu_mode = "fma allowed" if a.allow_fma else notes["reproducible"]
    cpu_devices = notes["cpu_devices"]
    jax.config.update("jax_enable_x64", True)  # sample in float64; the rollout uses --dtype
    if float(dist.onset_max) >= a.t_final:
        print(f"spacejax.sweep: note: fault onsets up to {float(dist.onset_max):g} s reach past "
              f"--t-final {a.t_final:g} s; those faults never start", file=sys.stderr)
    os.makedirs(out, exist_ok=True)
    t0 = time.perf_counter()
    scenarios = sample_scenarios(a.seed, a.n, dist)
    res = run_sweep(scenarios, controller, t_final=a.t_final, dt=a.dt, chunk_size=a.chunk_size,
                    progress=not a.quiet, dtype=a.dtype)
    res.write_csv(os.path.join(out, "scenarios.csv"))
    from .plots import save_figure

    figures = {}
    save_figure(figure_histograms(res), os.path.join(out, "histograms.png"))
    figures["histograms"] = "histograms.png"

    worst = res.worst(a.worst, a.worst_key)
    worst_rows = res.to_rows(worst)
    worst_info = []
    if len(worst):
        n_steps = n_steps_for(a.t_final, a.dt)
        dec = max(d for d in range(1, 21) if n_steps % d == 0)
        trajs = resimulate(res.scenarios, worst, controller, t_final=a.t_final, dt=a.dt,
                           decimate=dec, dtype=a.dtype)
        npz = {}
        for rank, (i, r, tr) in enumerate(zip(worst, worst_rows, trajs)):
            for f in ("t", "q", "qd", "tau", "S", "lam", "lam_hat", "e"):
                npz[f"{rank}_{f}"] = np.asarray(getattr(tr, f))
            npz[f"{rank}_index"] = np.asarray(r["index"])
            worst_info.append({"rank": rank, "position": int(i), **r,
                               "resim_status": STATUS_NAMES[int(tr.status)],
                               "resim_t_fail": float(tr.t_fail)})
        np.savez_compressed(os.path.join(out, "worst_trajectories.npz"), **npz)
        r0 = worst_rows[0]
        title = (f"worst by {a.worst_key}: scenario #{r0['index']} ({r0['status_name']}), "
                 f"lam ({r0['lam_1']:.2f}, {r0['lam_2']:.2f}), t_fault ({r0['t_fault_1']:.1f}, "
                 f"{r0['t_fault_2']:.1f}) s, ramp ({r0['ramp_1']:.1f}, {r0['ramp_2']:.1f}) s, "
                 f"m2 {r0['m2']:.2f} kg")
        save_figure(figure_worst(trajs[0], res.scenarios.get(int(worst[0])), title),
                    os.path.join(out, "worst.png"))
        figures["worst"] = "worst.png"

    grid = None
    if a.grid:
        lam_axis = np.linspace(0.1, 1.0, a.grid_size)
        t1, t2 = min(10.0, a.t_final / 3), min(15.0, a.t_final / 2)
        env = envelope_grid("lam", lam_axis, lam_axis, t_fault=(t1, t2), gains=gains,
                            t_final=a.t_final, dt=a.dt, chunk_size=a.chunk_size,
                            progress=not a.quiet, dtype=a.dtype)
        grid = env.to_dict()
        np.savez_compressed(os.path.join(out, "envelope.npz"), x=env.x, y=env.y,
                            **{f"{n}_success": env.grid(n) for n in env.results},
                            **{f"{n}_rms_error_last": env.grid(n, "rms_error_last")
                               for n in env.results})
        save_figure(figure_envelope(env), os.path.join(out, "envelope.png"))
        figures["envelope"] = "envelope.png"

    gains_used = None
    if hasattr(controller, "gains"):
        gains_used = {f.name: float(getattr(controller.gains, f.name))
                      for f in dataclasses.fields(SMFTCGains)}
    config = {**res.config, "n": a.n, "seed": a.seed, "cpu_codegen": cpu_mode,
              "cpu_devices": cpu_devices, "xla_small_loop_kernels": notes["small_loops"],
              "xla_flags": os.environ.get("XLA_FLAGS", ""), "gains": gains_used,
              "distribution": dist.to_dict()}
    summary = {"config": config, "summary": res.summary(),
               "timing": {**res.timing, "wall_s": time.perf_counter() - t0},
               "worst": {"key": a.worst_key, "cases": worst_info}, "figures": figures}
    if grid is not None:
        summary["envelope"] = grid
    with open(os.path.join(out, "summary.json"), "w") as fh:
        json.dump(_jsonable(summary), fh, indent=2)
    _print_summary(res, worst, a.worst_key)
    print(f"wrote {out}/scenarios.csv, summary.json, " + ", ".join(figures.values())
          + (", worst_trajectories.npz" if len(worst) else "") + (", envelope.npz" if grid else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
