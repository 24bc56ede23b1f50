"""Shipped tuned gains against the paper's beyond the training distribution.

    python examples/robustness_check.py [--gains default] [--n 1000] [--seed 777] [--lam-bounds LO,HI]

Scores the gains (a tuner's tuned_gains.json, or "default" for the shipped result) and the
paper's gains on the same scenarios of three distributions (the tuner's training one, the
sweep's default, and a broader one), true sign, float64, with the held-out table's ratios and
goals; then splits the broader set's success rate by residual gain, initial estimate and
payload. The table in docs/tuning.md ("Robustness check") is its output.
"""

from __future__ import annotations

import argparse

from spacejax import xla


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--gains", default="default")
    p.add_argument("--n", type=int, default=1000)
    p.add_argument("--seed", type=int, default=777)
    p.add_argument("--lam-bounds", default=None, metavar="LO,HI",
                   help="lam_hat projection for both gain sets (default: the gains file's)")
    a = p.parse_args(argv)
    xla.configure(reproducible=False, cpu_devices=xla.cpu_count())  # the tuner's setting
    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np

    import spacejax as sj
    from tuning.config import LAM_HAT0_RANGE, TRAIN_DIST, V0_MAX
    from tuning.engine import RolloutSettings, population_metrics
    from tuning.gainsfile import load_document
    from tuning.params import THETA_NAMES, from_gains
    from tuning.problem import SUCCESS_TOL, Goals, goal_met, statistics
    from tuning.report import holdout_ratios

    doc = load_document(a.gains)
    theta = np.array([doc["theta"][n] for n in THETA_NAMES])
    delta = np.asarray(doc["constraint"]["delta"])
    paper = from_gains(sj.paper_gains(), delta).theta
    bounds = (tuple(float(x) for x in a.lam_bounds.split(",")) if a.lam_bounds else
              tuple(doc.get("controller", {}).get("lam_bounds", (0.1, 2.0))))
    settings = RolloutSettings(t_final=30.0, dt=1e-3, dtype="float64", lam_bounds=bounds)
    print(f"lam_hat projection {bounds}")
    train = dict(TRAIN_DIST, lam_hat0_min=LAM_HAT0_RANGE[0], lam_hat0_max=LAM_HAT0_RANGE[1],
                 v0_max=V0_MAX)
    broad = dict(onset_min=1.0, onset_max=24.0, p_ramp=0.7, ramp_max=10.0, dqd0_max=0.1,
                 m_rel=(0, 0, 0.4), J_rel=(0, 0, 0.4), lam_hat0_min=0.3, lam_hat0_max=1.7,
                 v0_max=0.3, lam_min=0.05)
    goals = Goals()
    for name, kw in (("training distribution", train), ("sweep default", {}), ("broader", broad)):
        sc = sj.sample_scenarios(a.seed, a.n, sj.ScenarioDistribution(**kw))
        terms = population_metrics(np.stack([theta, paper]), sc, delta, settings)
        st = [statistics(t, goals) for t in terms]
        rat = holdout_ratios(*st)
        met = goal_met(rat, goals)
        print(f"{name}: " + ", ".join(f"{k} {v:.3f}" for k, v in rat.items())
              + f" (paper success {st[1]['success']:.3f}); "
              + ("all goals met" if all(met.values()) else
                 "missed: " + ", ".join(k for k, v in met.items() if not v)))
        if kw is broad:
            ok = (terms[0][:, 5] == 0) & (terms[0][:, 4] < SUCCESS_TOL)
            lam = np.where(np.asarray(sc.fault.lam) < 1, np.asarray(sc.fault.lam), 1.0).min(axis=1)
            lh0 = np.asarray(sc.lam_hat0).min(axis=1)
            m2 = np.asarray(sc.robot.m2) / float(sj.paper_robot().m2) - 1
            for lab, mask in (("min lam < 0.1", lam < 0.1), ("min lam >= 0.1", lam >= 0.1),
                              ("lam_hat0 < 0.5", lh0 < 0.5), ("|payload| > 0.3", np.abs(m2) > 0.3)):
                print(f"  {lab}: n {int(mask.sum())}, success {np.mean(ok[mask]):.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
