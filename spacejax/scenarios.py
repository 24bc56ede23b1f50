"""Scenario batches: :class:`ScenarioDistribution` (random faults, initial states,
references, parameter uncertainty and, optionally, the controller's initial state),
:class:`Scenarios` (the one batch type of the sweeps, the envelopes, the benchmarks and the
tuner) and :func:`sample_scenarios`.

Scenario ``i`` depends only on ``(key, i)`` (``fold_in``), so any slice of indices can be
drawn on its own (multi-host sweeps, resampling one scenario). See docs/sweeps.md.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from . import _interrupt
from ._pytree import check_field, is_concrete, pytree_dataclass
from .controllers import with_initial_state
from .faults import FaultScenario
from .params import RobotParams, paper_robot
from .reference import SineReference
from .rollout import PlantState, initial_state

__all__ = ["ScenarioDistribution", "Scenarios", "sample_scenarios"]

_ROBOT_FIELDS = ("m0", "m1", "m2", "J0", "J1", "J2", "l0", "l1", "l2", "a1", "a2")
#: ScenarioDistribution fields that may be None (not sampled)
_OPTIONAL = ("lam_hat0_min", "lam_hat0_max", "v0_max")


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

    Controller initial state (optional; None, the default, means not sampled: the scenarios
    carry None and the controller's own value is used): with ``lam_hat0_min`` and
    ``lam_hat0_max`` set, SMFTC's initial estimate lam_hat0 ~ U[lam_hat0_min, lam_hat0_max]
    per joint (0 < min <= max); with ``v0_max`` set, its v0 ~ U[-v0_max, v0_max] per joint.
    These are drawn from keys of their own, so every other field is the same draw as
    without them.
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
    lam_hat0_min: object = None
    lam_hat0_max: object = None
    v0_max: object = None

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, (list, tuple, int, float)) and not isinstance(v, bool):
                object.__setattr__(self, f.name, np.asarray(v, dtype=float))
        shapes = {"p_fail": (3,), "m_rel": (3,), "J_rel": (3,)}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if v is None and f.name in _OPTIONAL:
                continue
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
        self._check_initial_state()
        for lo, hi in (("onset_min", "onset_max"), ("lam_min", "lam_max"),
                       ("ramp_min", "ramp_max"), ("amp_min", "amp_max"),
                       ("omega_min", "omega_max")):
            a, b = getattr(self, lo), getattr(self, hi)
            if _concrete(a, b) and not float(a) <= float(b):
                _bad(lo, a, f"<= {hi} = {float(b)!r}")

    def _check_initial_state(self):
        lo, hi = self.lam_hat0_min, self.lam_hat0_max
        if (lo is None) != (hi is None):
            _bad("lam_hat0_min" if lo is None else "lam_hat0_max", np.nan if lo is None else lo,
                 "set together with lam_hat0_max / lam_hat0_min (both or neither)")
        if lo is not None:
            for name in ("lam_hat0_min", "lam_hat0_max"):
                check_field("ScenarioDistribution", name, getattr(self, name),
                            "a finite initial estimate > 0", lambda a: np.isfinite(a) & (a > 0))
            if _concrete(lo, hi) and not float(lo) <= float(hi):
                _bad("lam_hat0_min", lo, f"<= lam_hat0_max = {float(hi)!r}")
        if self.v0_max is not None:
            check_field("ScenarioDistribution", "v0_max", self.v0_max, "finite and >= 0",
                        lambda a: np.isfinite(a) & (a >= 0))

    def __repr__(self):
        show = lambda v: "None" if v is None else (_fmt(v) if _concrete(v) else "<traced>")
        parts = [f"{f.name}={show(getattr(self, f.name))}" for f in dataclasses.fields(self)]
        return "ScenarioDistribution(" + ", ".join(parts) + ")"

    def to_dict(self) -> dict:
        """Plain JSON-able dict of the fields."""
        out = {}
        for f in dataclasses.fields(self):
            if getattr(self, f.name) is None:
                out[f.name] = None
                continue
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
      lam_hat0, v0: None (the controller's own initial state) or (N, 2) per-scenario initial
        fault estimate and v of an SMFTC (ignored for CTC); see :func:`with_initial_state`.
    """

    robot: RobotParams
    fault: FaultScenario
    reference: SineReference
    x0: PlantState
    index: object = None
    lam_hat0: object = None
    v0: object = None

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
        for name, rule, ok in (("lam_hat0", "finite and non-zero", lambda a: np.isfinite(a) & (a != 0)),
                               ("v0", "finite", np.isfinite)):
            v = getattr(self, name)
            if v is None:
                continue
            if np.shape(v) != (n, 2):
                raise ValueError(f"Scenarios.{name} has shape {np.shape(v)}: must be ({n}, 2) "
                                 f"or None")
            check_field("Scenarios", name, v, rule, ok)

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
        reference, x0), unbatched; a per-scenario controller initial state is applied with
        :meth:`controller_for`."""
        one = jax.tree_util.tree_map(lambda a: np.asarray(a)[i], self)
        return dict(robot=one.robot, fault=one.fault, reference=one.reference, x0=one.x0)

    def controller_for(self, i: int, controller):
        """``controller`` with scenario ``i``'s lam_hat0 / v0 where they are set."""
        pick = lambda a: None if a is None else np.asarray(a)[i]
        return with_initial_state(controller, pick(self.lam_hat0), pick(self.v0))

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
        for name in ("lam_hat0", "v0"):
            if getattr(s, name) is not None:
                for j in range(2):
                    cols[f"{name}_{j + 1}"] = getattr(s, name)[:, j]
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
    return robot, fault, reference, x0, _sample_initial_state(key, dist, dtype)


def _sample_initial_state(key, dist, dtype):
    """(lam_hat0, v0), each (2,) or None when not sampled; from keys of their own (folded
    in, so the 12 keys of the other fields are untouched)."""
    lam_hat0 = v0 = None
    if dist.lam_hat0_min is not None:
        u = jax.random.uniform(jax.random.fold_in(key, _KEY_LAM_HAT0), (2,), dtype)
        lam_hat0 = u * (dist.lam_hat0_max - dist.lam_hat0_min) + dist.lam_hat0_min
        lam_hat0 = jnp.clip(lam_hat0, dist.lam_hat0_min, dist.lam_hat0_max)
    if dist.v0_max is not None:
        u = jax.random.uniform(jax.random.fold_in(key, _KEY_V0), (2,), dtype)
        v0 = (2.0 * u - 1.0) * dist.v0_max
    return lam_hat0, v0


_KEY_LAM_HAT0, _KEY_V0 = 1_000_003, 1_000_033  # fold_in data of the initial-state keys


_SAMPLE_BLOCK = 512


@jax.jit
def _sample_batch(key, idx, dist, nominal):
    keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(idx)
    return jax.vmap(_sample_one, in_axes=(0, None, None))(keys, dist, nominal)


def _as_key(key):
    if isinstance(key, (int, np.integer)) and not isinstance(key, bool):
        if not 0 <= int(key) < 2 ** 63:
            raise ValueError(f"key = {int(key)} is invalid: an int seed must be in [0, 2**63)")
        return jax.random.key(int(key))
    if isinstance(key, jax.Array) and (jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key)
                                       or (key.dtype == jnp.uint32 and key.shape == (2,))):
        return key
    raise ValueError(f"key = {key!r} is invalid: must be an int seed in [0, 2**63) or a JAX "
                     f"PRNG key")


def _x64():
    """Context in which JAX computes in float64 (the sampler's precision, whatever the
    caller's jax_enable_x64)."""
    if hasattr(jax, "enable_x64"):
        return jax.enable_x64(True)
    from jax.experimental import enable_x64  # pragma: no cover - older JAX

    return enable_x64()


def sample_scenarios(key, n: int, dist: ScenarioDistribution | None = None, *, start: int = 0,
                     nominal: RobotParams | None = None) -> Scenarios:
    """Draw scenarios ``start .. start + n - 1`` of ``dist`` (default
    :class:`ScenarioDistribution`) around the ``nominal`` robot (default paper_robot()).

    ``key`` is a JAX PRNG key or an int seed. Scenario ``i`` uses ``fold_in(key, i)``: the
    same key gives the same scenarios, and ``sample_scenarios(key, n)`` equals the
    concatenation of any split into ``start`` ranges (e.g. one per host). Values are drawn in
    float64 whatever ``jax_enable_x64`` says (the sampler switches x64 on for itself): the
    same seed gives the same scenarios in every process, and the rollouts cast them to
    their own dtype.
    """
    dist = ScenarioDistribution() if dist is None else dist
    if not isinstance(dist, ScenarioDistribution):
        raise ValueError(f"dist = {dist!r} is invalid: must be a ScenarioDistribution")
    if not (isinstance(n, (int, np.integer)) and n >= 1):
        raise ValueError(f"n = {n!r} is invalid: must be an integer >= 1")
    if not (isinstance(start, (int, np.integer)) and start >= 0):
        raise ValueError(f"start = {start!r} is invalid: must be an integer >= 0")
    if start + n > 2 ** 32:
        raise ValueError(f"start + n = {start + n} is invalid: scenario indices must be below "
                         f"2**32")
    nominal = paper_robot() if nominal is None else nominal
    parts = []
    with _x64():
        key = _as_key(key)
        dtype = jnp.float64
        dist_a = jax.tree_util.tree_map(lambda a: jnp.asarray(np.asarray(a, float), dtype), dist)
        nom_a = jax.tree_util.tree_map(lambda a: jnp.asarray(np.asarray(a, float), dtype),
                                       nominal)
        for lo in range(0, n, _SAMPLE_BLOCK):  # fixed block shape: one compilation for any n
            blk = np.arange(start + lo, start + lo + _SAMPLE_BLOCK)
            out = jax.tree_util.tree_map(np.asarray, _sample_batch(
                key, jnp.asarray(blk, jnp.uint32), dist_a, nom_a))
            parts.append(jax.tree_util.tree_map(lambda a: a[:min(_SAMPLE_BLOCK, n - lo)], out))
            _interrupt.check("while sampling the scenarios")
    idx = np.arange(start, start + n)
    robot, fault, reference, x0, (lam_hat0, v0) = jax.tree_util.tree_map(
        lambda *a: np.concatenate(a), *parts)
    return Scenarios(robot=robot, fault=fault, reference=reference, x0=PlantState(*x0), index=idx,
                     lam_hat0=lam_hat0, v0=v0)
