"""sign="ste": trajectories of the true sign, gradients of the tanh boundary layer."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import spacejax as sj
from spacejax.controllers import ste_sign


def test_ste_sign_values_and_derivative():
    S = jnp.array([-0.3, -1e-3, 0.0, 2e-3, 0.5])
    np.testing.assert_array_equal(ste_sign(S, 0.05), jnp.sign(S))
    d = jax.vmap(jax.grad(lambda s: ste_sign(s, 0.05)))(S)
    np.testing.assert_allclose(d, (1 - jnp.tanh(S / 0.05) ** 2) / 0.05, rtol=1e-12)


@pytest.mark.slow
def test_ste_rollout_equals_hard_sign_and_has_gradient():
    robot = sj.paper_robot()
    run = lambda sign: sj.simulate(robot, sj.smftc(lam_hat0=(0.5, 0.8), sign=sign, sign_width=0.05),
                                   sj.step_fault((0.5, 0.8), (0.4, 0.7)), t_final=1.5, dt=2e-3,
                                   decimate=5)
    a, b = run("ste"), run("hard")
    np.testing.assert_array_equal(a.q, b.q)
    np.testing.assert_array_equal(a.lam_hat, b.lam_hat)

    def itae(eps):
        g = sj.SMFTCGains(k11=0.15, k12=0.8, k21=0.1, k22=0.2, alpha=4.5, Gamma=0.1, eps=eps)
        return sj.simulate(robot, sj.smftc(g, sign="ste"), t_final=1.0, dt=2e-3,
                           metrics_only=True).itae.sum()

    # forward mode, as the tuner takes it (tuning.engine.population_grads, sign="ste"); a
    # reverse-mode compile of this rollout took ~60 s more on the 2-core VM
    g = jax.jacfwd(itae)(3.0)
    assert np.isfinite(g) and g != 0.0
