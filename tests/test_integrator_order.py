"""Order of accuracy of the rollout's time stepping.

* The plant step alone (RK4, eq. 7 with Lambda(t) tau) under a FIXED torque: the zero-order
  hold of a constant is exact, so the only error is RK4's, and halving dt divides it by
  ~16 (fourth order). Lambda ramps linearly over the horizon, so the stage times at which
  Lambda is evaluated matter too. Reference: SciPy DOP853 at rtol 1e-13 on the same
  equations (inertia and Coriolis from the kinetic energy, ``method="energy"``).
* The sampled closed loop (CTC, torque held over each step, eq. 37) against continuous-time
  CTC: the zero-order hold makes it first order (ratio ~2 on halving dt).
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import spacejax as sj

ROBOT = sj.paper_robot()
T = 2.0
TAU = (3.0, -2.0)  # [N m]
# Lambda: joint 1 declines linearly from 1 to 0.5 over 4 s (from t = 0), joint 2 is a
# constant 0.7 (onset at t = 0)
FAULT = sj.step_fault((0.0, 0.0), (0.5, 0.7), (4.0, 0.0))


class ConstantTorque(NamedTuple):
    """A controller (pytree: the torque is a leaf) that always commands ``tau``."""

    tau: object

    def init(self, dtype=None):
        return ()

    def step(self, state, obs, ref, model, dt):
        tau = jnp.asarray(self.tau, obs.q.dtype)
        return tau, state, sj.ControlInfo(S=jnp.zeros(2, obs.q.dtype), lam_hat=jnp.ones(2, obs.q.dtype))


@jax.jit
def _energy_terms(q, qd):
    return (sj.mass_matrix(ROBOT, q, method="energy"),
            sj.coriolis_matrix(ROBOT, q, qd, method="energy") @ qd)


def _lam_np(t):
    return np.array([1.0 - 0.5 * min(t / 4.0, 1.0), 0.7])


def _open_loop_rhs(t, x):
    q, qd = x[:3], x[3:]
    D, hqd = (np.asarray(a) for a in _energy_terms(q, qd))
    u = _lam_np(t) * np.asarray(TAU)
    return np.concatenate([qd, np.linalg.solve(D, np.concatenate([[0.0], u]) - hqd)])


def _x0():
    x0 = sj.initial_state(ROBOT, qd_r=(0.3, -0.4))
    return np.concatenate([np.asarray(x0.q), np.asarray(x0.qd)]), x0


def _scipy(rhs, t_eval):
    x0, _ = _x0()
    sol = solve_ivp(rhs, (0.0, T), x0, method="DOP853", rtol=1e-13, atol=1e-13,
                    dense_output=True)
    assert sol.success, sol.message
    return sol.sol(t_eval).T


T_CHECK = np.arange(1, 10) * 0.2  # common sample times of every dt below [s]


def _states_at(controller, fault, dt):
    _, x0 = _x0()
    tr = sj.simulate(ROBOT, controller, fault, t_final=T, dt=dt, x0=x0)
    assert int(tr.status) == 0
    idx = np.rint(T_CHECK / dt).astype(int)
    t = np.asarray(tr.t)[idx]
    np.testing.assert_allclose(t, T_CHECK, atol=1e-12)
    return np.concatenate([np.asarray(tr.q)[idx], np.asarray(tr.qd)[idx]], axis=1)


def _errors(controller, fault, dts, reference):
    return np.array([np.max(np.abs(_states_at(controller, fault, dt) - reference))
                     for dt in dts])


@pytest.mark.slow  # ~29 s under load (--durations, shared 2-core VM)
def test_plant_step_is_fourth_order_under_fixed_torque():
    ref = _scipy(_open_loop_rhs, T_CHECK)
    # the torque really moves the robot (far more than the errors measured below)
    _, x0 = _x0()
    assert np.max(np.abs(ref[:, :3] - np.asarray(x0.q))) > 0.3
    dts = (0.04, 0.02, 0.01)
    err = _errors(ConstantTorque(tau=np.asarray(TAU)), FAULT, dts, ref)
    ratios = err[:-1] / err[1:]
    # measured: errors 3.1e-6, 2.1e-7, 1.4e-8 [rad, rad/s]; ratios 14.7, 15.3
    assert np.all((ratios > 12) & (ratios < 20)), (err, ratios)
    assert err[-1] < 1e-7, err  # and small in absolute terms (measured 1.4e-8 at dt = 0.01)


def _ctc_rhs(t, x, kp=10.0, kv=6.0):
    """Continuous-time CTC (eq. 37) on the paper reference, no fault."""
    q, qd = x[:3], x[3:]
    D, hqd = (np.asarray(a) for a in _energy_terms(q, qd))
    Dbar = D[1:, 1:] - np.outer(D[1:, 0], D[0, 1:]) / D[0, 0]
    Cbar = hqd[1:] - D[1:, 0] * hqd[0] / D[0, 0]
    w = 0.2 * np.pi
    s, c = np.sin(w * t), np.cos(w * t)
    q_d, qd_d, qdd_d = np.array([s, c]), w * np.array([c, -s]), -w**2 * np.array([s, c])
    tau = Dbar @ (qdd_d - kv * (qd[1:] - qd_d) - kp * (q[1:] - q_d)) + Cbar
    return np.concatenate([qd, np.linalg.solve(D, np.concatenate([[0.0], tau]) - hqd)])


@pytest.mark.slow  # ~28 s under load (--durations, shared 2-core VM)
def test_sampled_closed_loop_is_first_order():
    """The zero-order hold of the controller output dominates: error ~ dt."""
    ref = _scipy(_ctc_rhs, T_CHECK)
    dts = (0.02, 0.01, 0.005)
    err = _errors(sj.ctc(kp=10.0, kv=6.0), sj.no_fault(), dts, ref)
    ratios = err[:-1] / err[1:]
    # measured: errors 6.9e-3, 3.4e-3, 1.7e-3 [rad, rad/s]; ratios 2.05, 2.02 (first order)
    assert np.all((ratios > 1.7) & (ratios < 2.3)), (err, ratios)
