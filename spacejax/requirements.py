"""Requirements on the per-scenario metrics of a sweep: ``max_tau<=300``, ``rms_post<=0.05``,
``status==ok``.

A requirement is ``METRIC OP THRESHOLD``:

* ``METRIC`` is a name of :data:`METRICS` (one table: the name, the sweep columns it is
  read from, its unit), e.g. ``max_tau`` (the worse joint's ``max_tau_1``, ``max_tau_2``)
  or, for a per-joint metric, one joint: ``max_tau_2``;
* ``OP`` is ``<=``, ``<``, ``>=`` or ``>`` for a numeric metric, ``==`` or ``!=`` for
  ``status``;
* ``THRESHOLD`` is a finite number in the metric's unit, or for ``status`` a status name
  (``ok``, ``non-finite``, ``bound``).

:func:`evaluate` gives each scenario's verdict and *margin*: the signed distance to the
threshold in the metric's unit, positive where it passes (``THRESHOLD - value`` for ``<=``
and ``<``, ``value - THRESHOLD`` for ``>=`` and ``>``; at margin 0 a strict ``<`` / ``>``
fails). A diverged scenario's error metrics are +inf, so its margin is -inf. A metric that
is NaN ("not applicable", e.g. ``lam_settling_time`` with no faulty joint) passes, with a
NaN margin. ``status`` requirements have the margin +1 (pass) or -1 (fail): no distance.

The same syntax serves the sweep's ``--require`` and a reliability estimate (the margin is
the limit-state function g: failure where g < 0, or g <= 0 for a strict operator).
"""

from __future__ import annotations

import dataclasses
import math
import re

import numpy as np

from .metrics import STATUS_NAMES, SUCCESS_TOL

__all__ = ["METRICS", "Requirement", "parse_requirement", "parse_requirements", "evaluate",
           "default_requirements", "metric_values", "margin_of_metrics", "OPERATORS"]

#: name -> (Metrics field, unit, description); per-joint fields are read from the sweep
#: columns ``field_1``, ``field_2`` (the worse joint: the larger, NaN only where both are)
#: unless the name ends in ``_1`` / ``_2``; scalar fields from the column ``field``.
METRICS = {
    "rms": ("rms_error", "rad", "RMS joint error over the whole run"),
    "rms_post": ("rms_error_post", "rad", "RMS joint error after the first fault onset"),
    "rms_last": ("rms_error_last", "rad", "RMS joint error over the last window"),
    "max_error": ("max_error", "rad", "largest |joint error|"),
    "max_error_post": ("max_error_post", "rad", "largest |joint error| after the first fault"),
    "itae": ("itae", "rad s^2", "integral of t |e| dt"),
    "itae_post": ("itae_post", "rad s^2", "integral of (t - t_post) |e| dt after the fault"),
    "max_tau": ("max_tau", "N m", "largest |commanded torque|"),
    "control_effort": ("control_effort", "N^2 m^2 s", "integral of tau^2 dt"),
    "chattering": ("chattering", "N m / s", "total variation of tau per second"),
    "lam_error_last": ("lam_error_last", "1", "mean |lam_hat - lam| over the last window"),
    "lam_settling_time": ("lam_settling_time", "s",
                          "time after the joint's onset until |lam_hat - lam| stays in band"),
    "max_momentum": ("max_momentum", "kg m^2 / s", "largest |base angular momentum|"),
    "t_fail": ("t_fail", "s", "time of divergence (inf: none)"),
    "status": ("status", "-", "ok, non-finite or bound (bound exceeded)"),
}
#: Metrics fields with one value per joint
PER_JOINT = ("rms_error", "rms_error_post", "rms_error_last", "max_error", "max_error_post",
             "itae", "itae_post", "max_tau", "control_effort", "chattering", "lam_error_last",
             "lam_settling_time")
OPERATORS = ("<=", ">=", "==", "!=", "<", ">")  # two-character ones first for the parser
_NUMERIC_OPS = ("<=", "<", ">=", ">")
_STATUS_OPS = ("==", "!=")
_STATUS_ALIASES = {"ok": 0, "non-finite": 1, "nonfinite": 1, "bound": 2, "bound-exceeded": 2}
_STATUS_CODES = {v: k for k, v in STATUS_NAMES.items()}
_EXPR = re.compile(r"^\s*([A-Za-z_][A-Za-z0-9_]*)\s*(<=|>=|==|!=|=<|=>|<|>|=)\s*(.+?)\s*$")


def _accepted_metrics() -> str:
    per = ", ".join(f"{k} [{u}]" for k, (f, u, _) in METRICS.items())
    return f"{per} (per-joint ones also as NAME_1, NAME_2)"


@dataclasses.dataclass(frozen=True)
class Requirement:
    """One parsed requirement (see the module doc). ``text`` is its canonical spelling."""

    metric: str  # a name of METRICS, possibly with _1 / _2
    op: str
    threshold: float  # a status code for status
    field: str
    joint: int | None  # 1, 2, or None: the worse joint (per-joint fields)
    unit: str

    @property
    def text(self) -> str:
        if self.metric == "status":
            return f"status{self.op}{STATUS_NAMES[int(self.threshold)].split()[0]}"
        return f"{self.metric}{self.op}{self.threshold:g}"

    def __str__(self):
        return self.text

    def describe(self) -> str:
        if self.metric == "status":
            return self.text
        return f"{self.text} [{self.unit}]"

    def columns(self) -> list[str]:
        """The sweep columns this requirement reads."""
        if self.field not in PER_JOINT:
            return [self.field]
        if self.joint is not None:
            return [f"{self.field}_{self.joint}"]
        return [f"{self.field}_1", f"{self.field}_2"]

    def to_dict(self) -> dict:
        return {"expr": self.text, "metric": self.metric, "op": self.op,
                "threshold": (STATUS_NAMES[int(self.threshold)] if self.metric == "status"
                              else self.threshold),
                "unit": self.unit, "columns": self.columns()}


def parse_requirement(text: str) -> Requirement:
    """``"max_tau<=300"`` -> :class:`Requirement`; ValueError naming the expression and what
    is accepted for an unknown metric, a bad operator or a threshold that is not a finite
    number (or, for status, not a status name)."""
    if not isinstance(text, str):
        raise ValueError(f"requirement {text!r} is invalid: must be a string METRIC OP VALUE")
    m = _EXPR.match(text)
    if not m:
        raise ValueError(f"requirement {text!r} is invalid: must be METRIC OP VALUE with OP "
                         f"one of {' '.join(OPERATORS)}, e.g. max_tau<=300")
    name, op, value = m.groups()
    if op in ("=", "=<", "=>"):
        raise ValueError(f"requirement {text!r}: operator {op!r} is invalid: must be one of "
                         f"{' '.join(OPERATORS)}")
    joint = None
    base = name
    if name not in METRICS and re.fullmatch(r".+_[12]", name) and name[:-2] in METRICS \
            and METRICS[name[:-2]][0] in PER_JOINT:
        base, joint = name[:-2], int(name[-1])
    if base not in METRICS:
        raise ValueError(f"requirement {text!r}: metric {name!r} is unknown: must be one of "
                         f"{_accepted_metrics()}")
    field, unit, _ = METRICS[base]
    if base == "status":
        if op not in _STATUS_OPS:
            raise ValueError(f"requirement {text!r}: operator {op!r} is invalid for status: "
                             f"must be == or !=")
        key = value.strip().lower().replace("_", "-").replace(" ", "-")
        if key not in _STATUS_ALIASES:
            raise ValueError(f"requirement {text!r}: status {value!r} is invalid: must be one "
                             f"of ok, non-finite, bound")
        return Requirement(name, op, float(_STATUS_ALIASES[key]), field, None, unit)
    if op not in _NUMERIC_OPS:
        raise ValueError(f"requirement {text!r}: operator {op!r} is invalid for {name}: must "
                         f"be one of <= < >= >")
    try:
        thr = float(value)
    except ValueError:
        raise ValueError(f"requirement {text!r}: threshold {value!r} is invalid: must be a "
                         f"finite number in {unit}") from None
    if not math.isfinite(thr):
        raise ValueError(f"requirement {text!r}: threshold {value!r} is invalid: must be a "
                         f"finite number in {unit}")
    return Requirement(name, op, thr, field, joint, unit)


def parse_requirements(texts) -> list[Requirement]:
    """Each of ``texts`` parsed; a duplicate (same canonical text) is refused."""
    reqs = [parse_requirement(t) for t in texts]
    seen = set()
    for r in reqs:
        if r.text in seen:
            raise ValueError(f"requirement {r.text!r} is given twice")
        seen.add(r.text)
    return reqs


def default_requirements(success_tol: float = SUCCESS_TOL) -> list[Requirement]:
    """The sweep's success rule as requirements: ``status==ok`` and ``rms_last<TOL``
    (together: the ``success`` column)."""
    return [parse_requirement("status==ok"), parse_requirement(f"rms_last<{success_tol!r}")]


def _columns_of(table) -> dict:
    return table.columns() if hasattr(table, "columns") and callable(table.columns) else table


def metric_values(req: Requirement, table) -> np.ndarray:
    """The metric ``req`` reads, per scenario (float; the worse joint for a per-joint metric
    without a joint: the larger value, NaN only where both are NaN)."""
    cols = _columns_of(table)
    names = req.columns()
    missing = [c for c in names if c not in cols]
    if missing:
        raise ValueError(f"requirement {req.text!r}: the table has no column "
                         f"{', '.join(missing)}")
    vals = [np.asarray(cols[c], dtype=float) for c in names]
    return vals[0] if len(vals) == 1 else np.fmax(vals[0], vals[1])


def evaluate(req: Requirement, table) -> tuple[np.ndarray, np.ndarray]:
    """``(passed, margin)`` per scenario of a :class:`~spacejax.sweep.SweepResult` or a dict
    of its columns (e.g. read from scenarios.parquet); see the module doc for the margin."""
    v = metric_values(req, table)
    if req.metric == "status":
        eq = v == req.threshold
        passed = eq if req.op == "==" else ~eq
        return passed, np.where(passed, 1.0, -1.0)
    with np.errstate(invalid="ignore"):
        margin = (req.threshold - v) if req.op in ("<=", "<") else (v - req.threshold)
        strict = req.op in ("<", ">")
        passed = (margin > 0) if strict else (margin >= 0)
    na = np.isnan(v)
    return passed | na, np.where(na, np.nan, margin)


def margin_of_metrics(req: Requirement, metrics, xp=None):
    """The margin of ``req`` from a :class:`~spacejax.Metrics` (one run, or batched with a
    leading axis), in numpy or, with ``xp=jax.numpy`` (the default for JAX arrays), traceable
    and differentiable where the metric is (e.g. for a design-point search: the limit state
    g = margin, failure where g < 0). Equals :func:`evaluate`'s margin on the sweep's
    columns; a NaN metric gives NaN, a ``status`` requirement +1 / -1."""
    v = getattr(metrics, req.field)
    if xp is None:
        if isinstance(v, (np.ndarray, np.generic, float, int)):
            xp = np
        else:
            import jax.numpy as xp
    if req.field in PER_JOINT:
        v = v[..., req.joint - 1] if req.joint is not None else xp.fmax(v[..., 0], v[..., 1])
    if req.metric == "status":
        eq = v == req.threshold
        return xp.where(eq if req.op == "==" else ~eq, 1.0, -1.0)
    return (req.threshold - v) if req.op in ("<=", "<") else (v - req.threshold)
