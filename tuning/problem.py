"""The judged goal as a constrained problem.

Given the per-scenario terms of :mod:`tuning.engine` for a candidate and for the paper's
gains on the *same* scenarios (common random numbers), the problem is::

    minimise    f(theta) = mean ITAE_post(theta) / mean ITAE_post(paper)
    subject to  success(theta)                      >= success_min      (default 0.995)
                tau_stat(theta) / tau_stat(paper)   <= tau_max          (default 1.2)
                chattering(theta) / chattering(paper) <= chattering_max (default 1.5)
                lam_error(theta) / lam_error(paper) <= lam_max          (default 1.5)

with the statistics of the held-out table (``tuning.report``: ITAE and lam error over the runs that
did not diverge, chattering over all runs, success = not diverged and last-window RMS error
below 1e-2 rad). The 99th percentile of max|tau| has no useful gradient and jumps from one
scenario to another; the constraint uses its conditional value at risk instead,
``tau_stat`` = mean of the top ``tau_tail`` share (default 2 %) of max|tau| (at least
3 scenarios), for the candidate and for the paper's gains alike (so the paper's gains sit
at exactly 1), which moves smoothly with the tail.

The training limits are the goals tightened by a margin per constraint (``tau_margin``,
``chattering_margin``, ``lam_margin``; each defaults to ``margin``), and training counts a
success only below ``(1 - success_margin)`` of the success tolerance, so that a candidate
that is feasible on the training scenarios keeps some slack on scenarios it never saw. :func:`violation` sums the relative violations; :func:`rank_key`
orders candidates feasibility-first (a feasible candidate beats every infeasible one; among
feasible ones the lower f wins, among infeasible ones the lower violation wins).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .engine import TERMS

SUCCESS_TOL = 1e-2  # rad, the success criterion of spacejax.sweep
_I = {t: i for i, t in enumerate(TERMS)}


@dataclasses.dataclass(frozen=True)
class Goals:
    """The judged limits, relative to the paper's gains on the same scenarios.

    Attributes:
      itae: target of the objective (mean post-fault ITAE ratio); reported, not enforced.
      success: minimum success rate. tau: max p99 max|tau| ratio. chattering: max
        chattering ratio. lam: max lam_hat error ratio.
      margin: relative tightening of the ratio limits used in training (0: none);
        ``tau_margin``, ``chattering_margin``, ``lam_margin`` override it per constraint.
      success_margin: training counts a success when the last-window RMS error is below
        ``(1 - success_margin) * SUCCESS_TOL`` (the judged table uses SUCCESS_TOL).
      tau_tail: share of the scenarios in the tail mean that stands in for the p99.
    """

    itae: float = 0.1
    success: float = 0.995
    tau: float = 1.2
    chattering: float = 1.5
    lam: float = 1.5
    margin: float = 0.1
    tau_tail: float = 0.02
    tau_margin: float | None = None
    chattering_margin: float | None = None
    lam_margin: float | None = None
    success_margin: float = 0.0

    def __post_init__(self):
        for name in ("itae", "tau", "chattering", "lam"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
                raise ValueError(f"Goals.{name} = {v!r} is invalid: must be a finite ratio > 0")
        if not (isinstance(self.success, (int, float)) and 0 <= self.success <= 1):
            raise ValueError(f"Goals.success = {self.success!r} is invalid: must be in [0, 1]")
        for name in ("margin", "tau_margin", "chattering_margin", "lam_margin", "success_margin"):
            v = getattr(self, name)
            if v is None and name != "margin" and name != "success_margin":
                continue
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and 0 <= v < 1):
                raise ValueError(f"Goals.{name} = {v!r} is invalid: must be in [0, 1)")
        if not (isinstance(self.tau_tail, (int, float)) and 0 < self.tau_tail <= 0.5):
            raise ValueError(f"Goals.tau_tail = {self.tau_tail!r} is invalid: must be in (0, 0.5]")

    def margins(self) -> dict:
        """The margin of each ratio constraint (its own, else ``margin``)."""
        own = {"tau": self.tau_margin, "chattering": self.chattering_margin,
               "lam": self.lam_margin}
        return {k: self.margin if v is None else float(v) for k, v in own.items()}

    def limits(self) -> dict:
        """Training limits of the three ratio constraints (tightened by their margins)."""
        m = self.margins()
        return {k: getattr(self, k) * (1.0 - m[k]) for k in ("tau", "chattering", "lam")}

    def train_success_tol(self) -> float:
        """Last-window RMS error [rad] below which training counts a success."""
        return SUCCESS_TOL * (1.0 - self.success_margin)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


#: the smallest tail the torque statistic averages over
TAIL_MIN = 3


def tail_count(n: int, share: float) -> int:
    """Scenarios in the tail of ``n``: ceil(share * n), at least :data:`TAIL_MIN`, at most n
    (rounded up, so the tail never holds less than its share; a product that is an integer
    up to rounding, e.g. 0.02 x 150, is not pushed to the next one)."""
    return int(min(n, max(TAIL_MIN, math.ceil(share * n - 1e-9))))


def tail_mean(x, share: float) -> float:
    """Mean of the largest :func:`tail_count` values of x."""
    x = np.sort(np.asarray(x, float))
    return float(np.mean(x[-tail_count(len(x), share):]))


def statistics(terms, goals: Goals, *, success_tol: float = SUCCESS_TOL) -> dict:
    """Batch statistics of one candidate's terms (N, 6); success counts the runs that did
    not diverge with a last-window RMS error below ``success_tol``."""
    t = np.asarray(terms, float)
    div = t[:, _I["diverged"]] > 0
    ok = ~div
    itae = t[:, _I["itae"]]
    lam = t[:, _I["lam_error"]]
    tau = np.where(np.isfinite(t[:, _I["max_tau"]]), t[:, _I["max_tau"]], np.inf)
    return {
        "itae": float(itae[ok].mean()) if ok.any() else math.inf,
        "success": float(np.mean(ok & (t[:, _I["rms_last"]] < success_tol))),
        "tau_p99": float(np.percentile(tau, 99)),
        "tau_tail": tail_mean(tau, goals.tau_tail),
        "chattering": float(np.mean(t[:, _I["chattering"]])),
        "lam": float(lam[ok].mean()) if ok.any() else math.inf,
        "n_diverged": int(div.sum()),
    }


def ratios(stats: dict, ref: dict, *, tau: str = "tau_tail") -> dict:
    """Objective and constraint ratios of a candidate's statistics against the paper's on
    the same scenarios; the torque ratio compares the same statistic of both (``"tau_tail"``
    in training, ``"tau_p99"`` for the judged held-out table)."""
    r = lambda a, b: a / b if b > 0 and math.isfinite(b) else math.inf
    return {"itae": r(stats["itae"], ref["itae"]), "success": stats["success"],
            "tau": r(stats[tau], ref[tau]),
            "chattering": r(stats["chattering"], ref["chattering"]),
            "lam": r(stats["lam"], ref["lam"])}


def violation(rat: dict, goals: Goals) -> float:
    """Sum of the relative constraint violations (0 when feasible; inf if non-finite)."""
    lim = goals.limits()
    v = max(0.0, goals.success - rat["success"]) / max(1.0 - goals.success, 1e-3)
    if "stress_success" in rat:  # the tuner's stress set (tuning.search.Context.extras)
        req = rat["stress_limit"]
        v += max(0.0, req - rat["stress_success"]) / max(1.0 - req, 1e-3)
    for k in ("tau", "chattering", "lam"):
        if not math.isfinite(rat[k]):
            return math.inf
        v += max(0.0, rat[k] / lim[k] - 1.0)
    return float(v)


def rank_key(rat: dict, goals: Goals) -> tuple:
    """Feasibility-first order: (infeasible?, violation or objective)."""
    v = violation(rat, goals)
    f = rat.get("objective", rat["itae"])  # the search objective (tuning.search.OBJECTIVES)
    f = f if math.isfinite(f) else math.inf
    return (1, v) if v > 0 else (0, f)


def goal_met(rat_holdout: dict, goals: Goals) -> dict:
    """Which of the five judged goals (no margin) a held-out ratio table meets."""
    return {"itae": rat_holdout["itae"] <= goals.itae,
            "success": rat_holdout["success"] >= goals.success,
            "tau": rat_holdout["tau"] <= goals.tau,
            "chattering": rat_holdout["chattering"] <= goals.chattering,
            "lam": rat_holdout["lam"] <= goals.lam}


__all__ = ["Goals", "statistics", "ratios", "violation", "rank_key", "goal_met", "tail_mean",
           "tail_count", "SUCCESS_TOL", "TAIL_MIN"]
