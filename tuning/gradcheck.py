"""Which gradient estimates the true-sign objective? Central differences against pathwise
derivatives.

For batch means of the per-scenario terms (post-fault ITAE, chattering, max|tau|, lam
error) this compares, per entry of theta (log-gains, so d/dtheta = gain x d/dgain):

* ``fd``: central finite differences of the *true-sign* batch mean, step ``h`` in theta
  (h = 0.1 is a 10 % change of the gain), with common scenarios;
* ``tanh``: the mean of the per-scenario Jacobians of the tanh-sign rollout (what
  :class:`tuning.search.GradientAL` uses);
* ``ste``: the same with the straight-through sign (true sign forward, tanh derivative).

``python -m tuning.gradcheck`` prints the table (docs/tuning.md quotes it).
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from .engine import TERMS, RolloutSettings, population_grads, population_metrics
from .params import THETA_NAMES

CHECKED = ("itae", "chattering", "max_tau", "lam_error")


def _means(terms) -> np.ndarray:
    ok = terms[..., TERMS.index("diverged")] == 0
    w = ok / np.maximum(ok.sum(axis=-1, keepdims=True), 1)
    return np.einsum("...n,...nk->...k", w, np.where(ok[..., None], terms, 0.0))


def gradient_check(theta, batch, delta, settings: RolloutSettings, *, h=0.1,
                   params=("k11", "k12", "eps"), signs=("tanh", "ste"), devices=None) -> dict:
    """{param: {term: {"fd": float, sign: float, ...}}} at ``theta`` on ``batch``."""
    theta = np.asarray(theta, float)
    idx = [THETA_NAMES.index(p) for p in params]
    pts = []
    for i in idx:
        for s in (+1, -1):
            t = theta.copy()
            t[i] += s * h
            pts.append(t)
    vals = _means(population_metrics(np.stack(pts), batch, delta, settings, devices=devices))
    fd = (vals[0::2] - vals[1::2]) / (2 * h)  # (len(params), 6)
    path = {}
    for sg in signs:
        val, jac = population_grads(theta, batch, delta, settings, devices=devices, sign=sg)
        ok = (val[0][:, TERMS.index("diverged")] == 0) & np.all(
            np.isfinite(jac[0].reshape(len(batch), -1)), axis=1)
        path[sg] = jac[0][ok].mean(axis=0)  # (6, 8)
    out = {}
    for p, i, row in zip(params, idx, fd):
        out[p] = {t: {"fd": float(row[TERMS.index(t)]),
                      **{sg: float(path[sg][TERMS.index(t), i]) for sg in signs}}
                  for t in CHECKED}
    return out


def markdown(check: dict, signs=("tanh", "ste")) -> str:
    s = "| d(batch mean) / d(theta) | finite difference, true sign | " + " | ".join(signs) + " |\n"
    s += "|---" * (2 + len(signs)) + "|\n"
    for p, terms in check.items():
        for t, v in terms.items():
            s += f"| {t} / log {p} | {v['fd']:.4g} | " + " | ".join(f"{v[sg]:.4g}" for sg in signs) + " |\n"
    return s


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m tuning.gradcheck",
                                description="finite differences of the true-sign metrics "
                                            "against tanh and straight-through gradients")
    p.add_argument("--gains", default=None, help="gains file or 'default' (default: paper gains)")
    p.add_argument("--n", type=int, default=64, help="scenarios (default 64)")
    p.add_argument("--h", type=float, default=0.1, help="step in log-gain (default 0.1)")
    p.add_argument("--t-final", type=float, default=30.0)
    a = p.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    import spacejax as sj

    from .config import TuneConfig
    from .gainsfile import load_gains
    from .params import DELTA_FLOOR, from_gains
    from .tuner import sample_batch

    cfg = TuneConfig(t_final=a.t_final)
    delta = np.array([DELTA_FLOOR, 0.0927])
    g = sj.paper_gains() if a.gains is None else load_gains(a.gains)
    theta = from_gains(g, delta).theta
    batch = sample_batch(cfg, 4242, a.n)
    res = gradient_check(theta, batch, delta, RolloutSettings(t_final=a.t_final, dtype="float64"),
                         h=a.h)
    print(markdown(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
