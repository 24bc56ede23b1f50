"""Gradients through the rollout and the dynamics against central finite differences.

The existing gradient checks w.r.t. the SMFTC gains (test_closed_loop, slow) are extended
here to the other differentiable inputs of ``simulate``: the plant parameters, the fault
(residual gain, ramp), the reference and the initial state. The loss uses the smooth sign
(``sign="tanh"``) and only squared quantities (RMS, control effort), so it is smooth and
the finite differences are meaningful. Forward mode (``jax.jacfwd``) keeps the compilation
short (reverse mode is checked against FD in test_closed_loop's slow gain-gradient test).
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import spacejax as sj

ROBOT = sj.paper_robot()
T, DT = 0.6, 2e-3  # 300 steps; the faults below switch on inside the horizon
# ramp_1 = 0.2137 s: the end of the ramp (0.3137 s) is no RK4 stage time, where the clip
# in Lambda(t) has a kink (at 0.2 s, ending on a sample, the gradient picks one side of it
# and differs from the central difference by 5e-4 relative)
P0 = np.array([2.5, 0.4, 0.2137, 0.9, 0.05])
P_NAMES = ("plant m2", "lam_1", "ramp_1", "amplitude_1", "dq_r1(0)")


def _loss(p):
    robot = dataclasses.replace(ROBOT, m2=p[0])
    fault = sj.step_fault(jnp.array([0.1, 0.3]), jnp.stack([p[1], jnp.asarray(0.6, p.dtype)]),
                          jnp.stack([p[2], jnp.asarray(0.0, p.dtype)]))
    ref = sj.sine_reference(amplitude=jnp.stack([p[3], jnp.asarray(1.0, p.dtype)]))
    x0 = sj.initial_state(robot, ref, dq_r=jnp.stack([p[4], jnp.asarray(0.0, p.dtype)]))
    c = sj.smftc(lam_hat0=(0.5, 0.8), sign="tanh", sign_width=0.05)
    m = sj.simulate(robot, c, fault, ref, t_final=T, dt=DT, x0=x0, model=ROBOT,
                    metrics_only=True)
    return (100.0 * jnp.sum(m.rms_error**2) + 100.0 * jnp.sum(m.rms_error_post**2)
            + 1e-3 * jnp.sum(m.control_effort))


_loss_jit = jax.jit(_loss)


@pytest.mark.slow  # ~50 s under load (--durations, shared 2-core VM)
def test_rollout_gradient_matches_central_differences():
    p = jnp.asarray(P0)
    # the plant differs from the model (m2 = 2.5 vs the nominal), the fault ramps
    assert float(P0[0]) != float(ROBOT.m2)
    g = np.asarray(jax.jit(jax.jacfwd(_loss))(p))
    assert np.all(np.isfinite(g)), g
    for i, name in enumerate(P_NAMES):
        h = 1e-5 * max(abs(float(P0[i])), 1e-2)
        e = np.zeros_like(P0)
        e[i] = h
        fd = (float(_loss_jit(jnp.asarray(P0 + e))) - float(_loss_jit(jnp.asarray(P0 - e)))) / (2 * h)
        assert g[i] == pytest.approx(fd, rel=1e-5, abs=1e-9), (name, g[i], fd)
        # every input matters (a gradient that is identically zero would pass the above
        # only if the FD were zero too)
        assert abs(fd) > 1e-6, (name, fd)


def test_forward_dynamics_gradient_wrt_robot_matches_central_differences():
    """d qdd / d (every RobotParams field) of the closed form against central FD of the
    energy-derived dynamics (an independent formula)."""
    q, qd, tau = jnp.array([0.1, 0.2, 0.3]), jnp.array([0.3, -0.2, 0.1]), jnp.array([1.0, 2.0])
    # joint-2 acceleration (depends on every parameter)
    f = lambda r: sj.forward_dynamics(r, q, qd, tau)[2]
    f_energy = jax.jit(lambda r: sj.forward_dynamics(r, q, qd, tau, method="energy")[2])
    g = jax.grad(f)(ROBOT)
    for field in dataclasses.fields(ROBOT):
        x = float(getattr(ROBOT, field.name))
        h = 1e-6 * abs(x)
        up = float(f_energy(dataclasses.replace(ROBOT, **{field.name: x + h})))
        down = float(f_energy(dataclasses.replace(ROBOT, **{field.name: x - h})))
        fd = (up - down) / (2 * h)
        gi = float(getattr(g, field.name))
        assert gi == pytest.approx(fd, rel=1e-6, abs=1e-10), (field.name, gi, fd)
