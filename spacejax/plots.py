"""Figures for spacejax: the one plotting module of the project.

Every function builds a :class:`matplotlib.figure.Figure` directly (no pyplot state, so it
is safe under the Agg backend, in threads and in batch jobs) and returns it. Pass ``ax`` to
draw into existing axes instead; the figure owning them is returned. Save with
:func:`save_figure`. In a notebook the returned figure displays itself.

Trajectory plots take either one :class:`~spacejax.rollout.Trajectory` or a dict
``{label: Trajectory}``; curves keep one colour per label across panels (override with
``styles={label: {matplotlib line kwargs}}``). Samples after a run's divergence time
``t_fail`` are hidden (the rollout freezes the state there) and the last valid sample is
marked with an ``x``. Fault onsets are drawn as vertical dashed lines, taken from ``fault``
(a :class:`~spacejax.faults.FaultScenario`) when given, otherwise read off the true gains
recorded in the first trajectory.

Units: time [s], joint angles and errors [rad], sliding variable S [rad/s], torque [N m],
gains lambda [-].
"""

from __future__ import annotations

import math
import sys
from collections.abc import Mapping
from pathlib import Path
from types import SimpleNamespace

import matplotlib
import numpy as np
from matplotlib import colors as mcolors
from matplotlib.figure import Figure
from matplotlib.transforms import blended_transform_factory

__all__ = [
    "plot_tracking", "plot_sliding", "plot_fault_estimate", "plot_torque", "plot_trajectory",
    "plot_histograms", "plot_heatmap", "plot_loss_curve", "save_figure", "fault_onsets",
    "figure_histograms", "figure_envelope", "figure_worst",
]

JOINT_NAMES = ("joint 1", "joint 2")
_SYM = ("\u03b8\u2081", "\u03b8\u2082")  # theta_1, theta_2
_LAM = "\u03bb"
_LAM_HAT = "\u03bb\u0302"
_FAULT_STYLE = dict(color="0.35", ls="--", lw=1.0, zorder=0.8)
_REF_STYLE = dict(color="0.55", lw=3.2, alpha=0.55, zorder=1.0, solid_capstyle="butt")
_SCALES = ("linear", "symlog", "log")


# --------------------------------------------------------------------------- helpers


def _as_dict(trajs, label="run") -> dict:
    """One Trajectory or a mapping label -> Trajectory, as a non-empty dict."""
    if hasattr(trajs, "lam_hat") and hasattr(trajs, "t"):
        return {label: trajs}
    if isinstance(trajs, Mapping):
        if not trajs:
            raise ValueError("trajs is empty: pass a Trajectory or a non-empty dict of them")
        for k, v in trajs.items():
            if not (hasattr(v, "lam_hat") and hasattr(v, "t")):
                raise ValueError(f"trajs[{k!r}] is not a Trajectory (got {type(v).__name__})")
        return dict(trajs)
    raise ValueError(f"trajs must be a Trajectory or a dict of them, got {type(trajs).__name__}")


def _series(traj) -> SimpleNamespace:
    """numpy views of a Trajectory; samples after t_fail are NaN (state frozen there)."""
    t = np.asarray(traj.t, dtype=float)
    if t.ndim != 1:
        raise ValueError(f"trajectory has t of shape {t.shape}: a batched trajectory; index one "
                         "run first (e.g. jax.tree_util.tree_map(lambda a: a[i], traj))")
    t_fail = float(np.asarray(traj.t_fail))
    valid = t <= t_fail

    def masked(a):
        a = np.array(a, dtype=float)
        a[~valid] = np.nan
        return a

    q, e = np.asarray(traj.q, float), np.asarray(traj.e, float)
    return SimpleNamespace(
        t=t, valid=valid, t_fail=t_fail, diverged=int(np.asarray(traj.status)) != 0,
        q=masked(q), qd=masked(traj.qd), tau=masked(traj.tau), S=masked(traj.S),
        lam_hat=masked(traj.lam_hat), e=masked(e), lam=np.asarray(traj.lam, float),
        ref=q[:, 1:] - e,  # q_rd, valid for all t (the reference does not freeze)
    )


def fault_onsets(fault=None, trajs=None) -> list[tuple[float, int]]:
    """Fault onset times as ``[(t [s], joint index), ...]``, sorted by time.

    From ``fault`` (a FaultScenario: joints with lam < 1) when given, otherwise from the
    recorded true gains of the first trajectory in ``trajs`` (first sample with lam < 1,
    accurate to the decimation interval).
    """
    out = []
    if fault is not None:
        t_fault = np.asarray(fault.t_fault, float)
        lam = np.asarray(fault.lam, float)
        if t_fault.shape != (2,) or lam.shape != (2,):
            raise ValueError("fault must be a single (unbatched) FaultScenario")
        out = [(float(t_fault[j]), j) for j in range(2) if lam[j] < 1]
    elif trajs is not None:
        s = _series(next(iter(_as_dict(trajs).values())))
        for j in range(s.lam.shape[1]):
            idx = np.nonzero(s.lam[:, j] < 1)[0]
            if idx.size:
                out.append((float(s.t[idx[0]]), j))
    return sorted(out)


def _mark_faults(ax, onsets, *, text=True, label=True):
    """Vertical dashed line at each onset, with a small 'J1 fault' tag at the top."""
    tr = blended_transform_factory(ax.transData, ax.transAxes)
    for i, (t, j) in enumerate(onsets):
        ax.axvline(t, label="fault onset" if (label and i == 0) else None, **_FAULT_STYLE)
        if text:
            ax.text(t, 0.985, f" J{j + 1} fault", transform=tr, ha="left", va="top",
                    fontsize=7.5, color="0.3", clip_on=True,
                    bbox=dict(fc="white", ec="none", alpha=0.75, pad=0.6))


def _styles(labels, styles) -> dict:
    styles = dict(styles or {})
    out = {}
    for i, lab in enumerate(labels):
        st = dict(color=f"C{i % 10}", lw=1.4)
        st.update(styles.get(lab, {}))
        out[lab] = st
    return out


def _label(lab, s):
    if not s.diverged:
        return lab
    return f"{lab} (diverged at {s.t_fail:.2f} s)" if lab else f"diverged at {s.t_fail:.2f} s"


def _mark_divergence(ax, s, y, st):
    """An 'x' at the last valid sample of a diverged run."""
    if not s.diverged or not s.valid.any():
        return
    i = np.nonzero(s.valid)[0][-1]
    if np.isfinite(y[i]):
        ax.plot([s.t[i]], [y[i]], marker="x", ms=8, mew=2, ls="none", color=st.get("color"),
                zorder=5)


def _axes_grid(ax, nrows, ncols, figsize, sharex=True):
    """(fig, axes[nrows, ncols], own): a new constrained-layout figure (own=True), or the
    caller's axes."""
    if ax is None:
        fig = Figure(figsize=figsize, layout="constrained")
        axes = fig.subplots(nrows, ncols, sharex=sharex, squeeze=False)
        return fig, axes, True
    axes = np.asarray(ax, dtype=object).reshape(-1)
    if axes.size != nrows * ncols:
        raise ValueError(f"ax must hold {nrows * ncols} Axes ({nrows} x {ncols}), got {axes.size}")
    return axes[0].figure, axes.reshape(nrows, ncols), False


def _finish(fig, axes, title, xlim, legend_ax=None, own=True):
    """Grid, time window, title; one legend below the panels (own figure) or in legend_ax."""
    for a in np.ravel(axes):
        a.grid(True, alpha=0.3)
        if xlim is not None:
            a.set_xlim(*xlim)
    if title and own:
        fig.suptitle(title)
    elif title:
        np.ravel(axes)[0].set_title(title, fontsize="medium")
    if legend_ax is not None:
        handles, labels = legend_ax.get_legend_handles_labels()
        if own and handles:
            fig.legend(handles, labels, loc="outside lower center", ncol=min(len(handles), 4),
                       fontsize=8.5, frameon=False)
        elif handles:
            legend_ax.legend(fontsize=8, loc="best", framealpha=0.85)
    return fig


def _set_scale(ax, scale, linthresh):
    if scale not in _SCALES:
        raise ValueError(f"scale = {scale!r} is invalid: must be one of {_SCALES}")
    if scale == "symlog":
        ax.set_yscale("symlog", linthresh=linthresh)
    elif scale == "log":
        ax.set_yscale("log")


def _set_ylim(ax, ylim, focus, any_diverged, ok_values, scale="linear"):
    """Explicit ylim; else, with ``focus`` and a diverged run, fit the runs that stayed ok
    (the diverged curve is clipped, its divergence noted in the legend)."""
    if ylim is not None:
        ax.set_ylim(*ylim)
        return
    if not (focus and any_diverged and ok_values):
        return
    v = np.concatenate([np.ravel(np.asarray(x, float)) for x in ok_values])
    v = v[np.isfinite(v)]
    if scale == "log":
        v = v[v > 0]
        if v.size:
            ax.set_ylim(v.min() / 2, v.max() * 2)
        return
    if not v.size:
        return
    lo, hi = float(v.min()), float(v.max())
    pad = 0.08 * (hi - lo) if hi > lo else max(abs(hi), 1e-12) * 0.1
    ax.set_ylim(lo - pad, hi + pad)


def _xlabel_bottom(axes):
    for a in axes[-1]:
        a.set_xlabel("time t [s]")


def _per_joint(trajs, fault, ax, field, ylabel, panel_title, *, scale="linear",
               linthresh=1e-3, styles=None, title=None, xlim=None, ylim=None, focus=True,
               figsize=(11, 4.2), transform=None):
    """Shared body of the one-row, one-panel-per-joint plots (S, torque)."""
    p = _runs_figure(trajs, fault, ax, styles, 1, figsize)

    def value(s, j):
        y = getattr(s, field)[:, j] if transform is None else transform(s)[:, j]
        return np.abs(y) if scale == "log" else y

    for j in range(2):
        a = p.axes[0, j]
        ok_vals = _plot_runs(a, p, lambda s: value(s, j))
        _mark_faults(a, p.onsets, label=(j == 0))
        _set_scale(a, scale, linthresh)
        _set_ylim(a, ylim, focus, p.any_div, ok_vals, scale)
        a.set_title(panel_title(j))
        a.set_ylabel(ylabel(j))
    _xlabel_bottom(p.axes)
    return _finish(p.fig, p.axes, title, xlim, legend_ax=p.axes[0, 0], own=p.own)


def _runs_figure(trajs, fault, ax, styles, nrows, figsize):
    """What the per-joint plots of several runs share: the figure (``nrows`` x 2 Axes),
    line styles, fault onsets, each run's series and whether any diverged."""
    d = _as_dict(trajs)
    fig, axes, own = _axes_grid(ax, nrows, 2, figsize)
    series = {lab: _series(tr) for lab, tr in d.items()}
    return SimpleNamespace(fig=fig, axes=axes, own=own, st=_styles(d, styles),
                           onsets=fault_onsets(fault, d), series=series,
                           any_div=any(s.diverged for s in series.values()),
                           first=next(iter(series.values())))


def _plot_runs(a, p, value, label=None):
    """One line per run of ``p`` (:func:`_runs_figure`) on ``a``: ``value(series)``
    against time, its divergence marked; returns the values of the runs that did not
    diverge (for :func:`_set_ylim`)."""
    ok_vals = []
    for lab, s in p.series.items():
        y = value(s)
        a.plot(s.t, y, label=_label(lab, s) if label is None else label(lab, s), **p.st[lab])
        _mark_divergence(a, s, y, p.st[lab])
        if not s.diverged:
            ok_vals.append(y)
    return ok_vals


# --------------------------------------------------------------------------- trajectory plots

def plot_tracking(trajs, fault=None, ax=None, *, errors=True, error_scale="linear",
                  linthresh=1e-3, styles=None, title=None, xlim=None, angle_ylim=None,
                  error_ylim=None, focus=True):
    """Joint angles q_r against the reference q_rd = q_r - e, and the errors e, per joint.

    Args:
      trajs: a Trajectory or ``{label: Trajectory}`` (same reference for all).
      fault: FaultScenario whose onsets are marked (default: read from the trajectories).
      ax: optional 4 Axes (2 x 2: angles on top, errors below; 2 Axes if ``errors=False``).
      errors: draw the error row.
      error_scale: ``"linear"``, ``"symlog"`` (linear within ``linthresh`` rad) or ``"log"``
        (of |e|) for the error row.
      styles: ``{label: line kwargs}``. title: figure title. xlim: time window [s].
      angle_ylim, error_ylim: y limits of the two rows.
      focus: when some (not all) runs diverged and no ylim is given, fit the y axes
        to the runs that did not (the diverged curve is clipped; its divergence time is
        in the legend and its last valid sample is marked).
    Returns:
      the Figure.
    """
    p = _runs_figure(trajs, fault, ax, styles, 2 if errors else 1,
                     (11, 7.0 if errors else 4.2))
    axes, first = p.axes, p.first
    for j in range(2):
        a = axes[0, j]
        a.plot(first.t, first.ref[:, j], label="reference $q_{rd}$", **_REF_STYLE)
        ok_vals = [first.ref[:, j]] + _plot_runs(a, p, lambda s: s.q[:, 1 + j])
        _mark_faults(a, p.onsets, label=(j == 0))
        _set_ylim(a, angle_ylim, focus, p.any_div, ok_vals)
        a.set_title(f"{JOINT_NAMES[j]}: angle {_SYM[j]}")
        a.set_ylabel(f"{_SYM[j]} [rad]")
        if errors:
            b = axes[1, j]
            ok_vals = _plot_runs(b, p, lambda s: np.abs(s.e[:, j]) if error_scale == "log"
                                 else s.e[:, j])
            _mark_faults(b, p.onsets, text=False, label=False)
            _set_scale(b, error_scale, linthresh)
            _set_ylim(b, error_ylim, focus, p.any_div, ok_vals, error_scale)
            b.set_title(f"{JOINT_NAMES[j]}: tracking error")
            b.set_ylabel(f"|e{j + 1}| = |{_SYM[j]} \u2212 {_SYM[j]}d| [rad]" if error_scale == "log"
                         else f"e{j + 1} = {_SYM[j]} \u2212 {_SYM[j]}d [rad]")
    _xlabel_bottom(axes)
    return _finish(p.fig, axes, title, xlim, legend_ax=axes[0, 0], own=p.own)


def plot_sliding(trajs, fault=None, ax=None, *, scale="linear", linthresh=1e-2, styles=None,
                 title=None, xlim=None, ylim=None, focus=True):
    """Sliding variable S = e_dot + eps e per joint [rad/s] (CTC logs the same S with its
    ``s_eps``). ``scale``: "linear", "symlog" (linear within ``linthresh``) or "log" (of
    |S|). ``ax``: 2 Axes. ``focus``: see
    :func:`plot_tracking`."""
    return _per_joint(trajs, fault, ax, "S",
                      lambda j: (f"|S{j + 1}|" if scale == "log" else f"S{j + 1}") + " [rad/s]",
                      lambda j: f"{JOINT_NAMES[j]}: sliding variable S{j + 1}",
                      scale=scale, linthresh=linthresh, styles=styles, title=title, xlim=xlim,
                      ylim=ylim, focus=focus)


def plot_torque(trajs, fault=None, ax=None, *, applied=False, scale="linear", linthresh=1.0,
                styles=None, title=None, xlim=None, ylim=None, focus=True):
    """Joint torque per joint [N m]: commanded tau, or the applied lam tau if ``applied``.
    ``scale``: "linear", "symlog" or "log" (of |tau|). ``ax``: 2 Axes. ``focus``: see
    :func:`plot_tracking`."""
    what = "applied torque \u03bb\u03c4" if applied else "commanded torque \u03c4"
    sym = "\u03bb\u03c4" if applied else "\u03c4"
    return _per_joint(trajs, fault, ax, "tau",
                      lambda j: (f"|{sym}{j + 1}|" if scale == "log" else f"{sym}{j + 1}")
                      + " [N m]",
                      lambda j: f"{JOINT_NAMES[j]}: {what}{j + 1}",
                      scale=scale, linthresh=linthresh, styles=styles, title=title, xlim=xlim,
                      ylim=ylim, focus=focus,
                      transform=(lambda s: s.lam * s.tau) if applied else None)


def plot_fault_estimate(trajs, fault=None, ax=None, *, bounds=None, styles=None, title=None,
                        xlim=None, ylim=None, focus=True):
    """True actuator gain lam (black step) against the estimate lam_hat, per joint.

    Pass only runs that estimate the fault (CTC logs lam_hat = 1). ``bounds``: (lo, hi) of
    a projection, drawn as dotted lines. ``ylim``: y limits. ``ax``: 2 Axes. ``focus``: see
    :func:`plot_tracking`.
    """
    p = _runs_figure(trajs, fault, ax, styles, 1, (11, 4.2))
    axes, first = p.axes, p.first
    for j in range(2):
        a = axes[0, j]
        a.plot(first.t, first.lam[:, j], color="k", lw=2.0, drawstyle="steps-post",
               label=f"true {_LAM}", zorder=3)
        ok_vals = [first.lam[:, j]]
        for lab, s in p.series.items():  # other scenarios' true gains, if they differ
            if s.lam.shape != first.lam.shape or not np.array_equal(s.lam[:, j], first.lam[:, j]):
                a.plot(s.t, s.lam[:, j], color=p.st[lab].get("color"), lw=1.0, ls=":",
                       drawstyle="steps-post", label=f"true {_LAM} ({lab})")
                ok_vals.append(s.lam[:, j])
        ok_vals += _plot_runs(a, p, lambda s: s.lam_hat[:, j],
                              label=lambda lab, s: f"{_LAM_HAT} " + _label(lab, s))
        if bounds is not None:
            for i, b in enumerate(np.ravel(np.asarray(bounds, float))):
                a.axhline(b, color="0.5", ls=":", lw=1.0,
                          label="projection bounds" if (i == 0 and j == 0) else None)
        a.axhline(0.0, color="0.75", lw=0.8, zorder=0.5)
        _mark_faults(a, p.onsets, label=(j == 0))
        _set_ylim(a, ylim, focus, p.any_div, ok_vals)
        a.set_title(f"{JOINT_NAMES[j]}: actuator gain {_LAM}{j + 1} and estimate")
        a.set_ylabel(f"{_LAM}{j + 1}, {_LAM_HAT}{j + 1} [-]")
    _xlabel_bottom(axes)
    return _finish(p.fig, axes, title, xlim, legend_ax=axes[0, 0], own=p.own)


def plot_trajectory(traj, *, fault=None, label=None, title=None, xlim=None, ax=None):
    """2 x 2 summary of one run: joint angles vs reference, S, commanded torque, lam and
    lam_hat (both joints in each panel; joint 1 blue, joint 2 orange). Called by
    ``Trajectory.plot(**kw)``. ``ax``: optional 4 Axes."""
    s = _series(traj)
    fig, axes, own = _axes_grid(ax, 2, 2, (11, 6.6))
    onsets = fault_onsets(fault, {"": traj})
    cols = ("C0", "C1")
    a = axes[0, 0]
    for j in range(2):
        a.plot(s.t, s.ref[:, j], **{**_REF_STYLE, "color": cols[j], "alpha": 0.3},
               label=f"{_SYM[j]}d (reference)")
        a.plot(s.t, s.q[:, 1 + j], color=cols[j], lw=1.3, label=_SYM[j])
        _mark_divergence(a, s, s.q[:, 1 + j], {"color": cols[j]})
    a.set_title("joint angles vs reference")
    a.set_ylabel("angle [rad]")
    panels = ((axes[0, 1], s.S, "S", "sliding variable S", "S [rad/s]"),
              (axes[1, 0], s.tau, "\u03c4", "commanded torque \u03c4", "\u03c4 [N m]"))
    for b, arr, sym, ttl, yl in panels:
        for j in range(2):
            b.plot(s.t, arr[:, j], color=cols[j], lw=1.2, label=f"{sym}{j + 1}")
            _mark_divergence(b, s, arr[:, j], {"color": cols[j]})
        b.set_title(ttl)
        b.set_ylabel(yl)
    c = axes[1, 1]
    for j in range(2):
        c.plot(s.t, s.lam[:, j], color=cols[j], lw=2.0, ls="--", drawstyle="steps-post",
               label=f"{_LAM}{j + 1} (true)")
        c.plot(s.t, s.lam_hat[:, j], color=cols[j], lw=1.2, label=f"{_LAM_HAT}{j + 1}")
        _mark_divergence(c, s, s.lam_hat[:, j], {"color": cols[j]})
    c.set_title(f"actuator gain {_LAM} and estimate {_LAM_HAT}")
    c.set_ylabel(f"{_LAM} [-]")
    for i, b in enumerate(np.ravel(axes)):
        _mark_faults(b, onsets, label=(i == 0))
        b.legend(fontsize=7.5, loc="best", framealpha=0.85)
    _xlabel_bottom(axes)
    if title is None:
        m = traj.metrics
        status = "ok" if not s.diverged else f"diverged at {s.t_fail:.2f} s"
        rms = np.asarray(m.rms_error, float)
        title = (f"{label + ': ' if label else ''}status {status}; "
                 f"RMS e = ({_g(rms[0])}, {_g(rms[1])}) rad")
    return _finish(fig, axes, title, xlim, own=own)


def _g(x):
    return f"{x:.3g}" if math.isfinite(x) else str(x)


# --------------------------------------------------------------------------- generic plots


def _finite(a):
    a = np.asarray(a, dtype=float).ravel()
    return a[np.isfinite(a)], int((~np.isfinite(a)).sum())


def plot_histograms(values, *, bins=30, ax=None, xlabel="value", ylabel=None, title=None,
                    density=False, log_x=False, log_y=False, styles=None):
    """Overlaid step histograms of ``{name: array}`` on shared bins.

    Non-finite entries (e.g. metrics of diverged runs) are left out and counted in the
    legend. ``log_x`` uses log-spaced bins over the positive finite values (non-positive
    ones are counted as left out too). Returns the Figure.
    """
    if isinstance(values, Mapping):
        values = dict(values)
    else:
        values = {"values": values}
    if not values:
        raise ValueError("values is empty")
    fig, axes, _ = _axes_grid(ax, 1, 1, (6.5, 4.2))
    a = axes[0, 0]
    st = _styles(values, styles)
    data = {}
    for k, v in values.items():
        f, nbad = _finite(v)
        if log_x:
            nbad += int((f <= 0).sum())
            f = f[f > 0]
        data[k] = (f, nbad)
    allv = np.concatenate([f for f, _ in data.values()]) if data else np.zeros(0)
    if allv.size == 0:
        edges = bins if np.ndim(bins) else 1
    elif np.ndim(bins):
        edges = np.asarray(bins, float)
    else:
        lo, hi = float(allv.min()), float(allv.max())
        if hi <= lo:
            lo, hi = (lo * 0.9, lo * 1.1) if lo > 0 else (lo - 0.5, hi + 0.5)
        edges = np.geomspace(lo, hi, int(bins) + 1) if log_x else np.linspace(lo, hi, int(bins) + 1)
    for k, (f, nbad) in data.items():
        lab = f"{k} (n={f.size}" + (f", {nbad} left out)" if nbad else ")")
        kw = {key: val for key, val in st[k].items() if key in ("color", "ls", "lw")}
        if f.size:
            a.hist(f, bins=edges, density=density, histtype="step", label=lab, **kw)
            a.hist(f, bins=edges, density=density, histtype="stepfilled", alpha=0.15,
                   color=kw.get("color"))
        else:
            a.plot([], [], label=lab, **kw)
    if log_x:
        a.set_xscale("log")
    if log_y:
        a.set_yscale("log")
    a.set_xlabel(xlabel)
    a.set_ylabel(ylabel or ("density" if density else "count"))
    if title:
        a.set_title(title)
    a.grid(True, alpha=0.3)
    a.legend(fontsize=8)
    return fig


def plot_heatmap(x, y, Z, *, ax=None, xlabel="x", ylabel="y", zlabel="value", title=None,
                 log=False, cmap="viridis", vmin=None, vmax=None, xscale="linear",
                 yscale="linear", mark=None, annotate=False, fmt="{:.2g}"):
    """Colour map of ``Z[i, j]`` at ``(x[j], y[i])`` (Z has shape (len(y), len(x))).

    x and y increase; grids may be non-uniform (cells are centred on the points, in log
    space on a log axis). Non-finite cells are grey.
    ``log``: logarithmic colour scale (non-positive cells grey). ``mark``: a point
    ``(x0, y0)`` or ``{label: (x0, y0)}`` drawn as stars (e.g. the paper's gains).
    ``annotate``: write each value in its cell with ``fmt``. Returns the Figure.
    """
    x = np.asarray(x, float).ravel()
    y = np.asarray(y, float).ravel()
    Z = np.asarray(Z, float)
    if Z.shape != (y.size, x.size):
        raise ValueError(f"Z has shape {Z.shape}; expected (len(y), len(x)) = ({y.size}, {x.size})")
    fig, axes, _ = _axes_grid(ax, 1, 1, (6.5, 5.0))
    a = axes[0, 0]
    bad = ~np.isfinite(Z) | ((Z <= 0) if log else False)
    Zm = np.ma.masked_where(bad, Z)
    cm = (matplotlib.colormaps[cmap] if isinstance(cmap, str) else cmap).with_extremes(bad="0.8")
    good = Z[~bad]
    if log and good.size:
        norm = mcolors.LogNorm(vmin=vmin if vmin is not None else good.min(),
                               vmax=vmax if vmax is not None else good.max())
    else:
        lo = vmin if vmin is not None else (good.min() if good.size else 0.0)
        hi = vmax if vmax is not None else (good.max() if good.size else 1.0)
        norm = mcolors.Normalize(vmin=lo, vmax=hi)
    mesh = a.pcolormesh(_cell_edges(x, xscale), _cell_edges(y, yscale), Zm, shading="flat",
                        cmap=cm, norm=norm)
    fig.colorbar(mesh, ax=a, label=zlabel)
    a.set_xscale(xscale)
    a.set_yscale(yscale)
    if annotate:
        for i in range(y.size):
            for j in range(x.size):
                txt = fmt.format(Z[i, j]) if np.isfinite(Z[i, j]) else "\u2014"
                a.text(x[j], y[i], txt, ha="center", va="center", fontsize=7,
                       color="w" if (not bad[i, j] and norm(Z[i, j]) < 0.5) else "k")
    if mark is not None:
        marks = mark if isinstance(mark, Mapping) else {None: mark}
        for lab, (mx, my) in marks.items():
            a.plot([mx], [my], marker="*", ms=14, color="r", mec="k", ls="none",
                   label=lab if lab is not None else "_nolegend_")
    if bad.any():
        a.plot([], [], marker="s", ms=8, ls="none", color="0.8",
               label="non-finite" + (" or \u2264 0" if log else ""))
    if a.get_legend_handles_labels()[0]:  # below the axes, clear of the cells
        a.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=3,
                 frameon=False)
    a.set_xlabel(xlabel)
    a.set_ylabel(ylabel)
    if title:
        a.set_title(title)
    return fig


def _cell_edges(c, scale):
    """Cell edges around sorted-or-not centres c: midpoints (geometric on a log axis)."""
    log = scale == "log" and c.size and (c > 0).all()
    u = np.log(c) if log else c.astype(float)
    if u.size == 1:
        e = np.array([u[0] - 0.5, u[0] + 0.5]) if not log else np.array([u[0] - 0.4, u[0] + 0.4])
    else:
        mid = 0.5 * (u[1:] + u[:-1])
        e = np.concatenate([[u[0] - (mid[0] - u[0])], mid, [u[-1] + (u[-1] - mid[-1])]])
    return np.exp(e) if log else e


_STEP_KEYS = ("step", "iteration", "iter", "epoch", "generation")


def _history_curves(history):
    """{name: (x, y)} from a sequence of numbers, a mapping name -> sequence, or a list of
    records (dicts) whose numeric fields are curves against an optional step field."""
    if isinstance(history, Mapping):
        return {str(k): (np.arange(len(np.ravel(v))), np.asarray(v, float).ravel())
                for k, v in history.items()}
    seq = list(history)
    if seq and all(isinstance(r, Mapping) for r in seq):
        keys = [k for k in seq[0] if k not in _STEP_KEYS
                and np.ndim(seq[0][k]) == 0 and isinstance(seq[0][k], (int, float, np.number))]
        xk = next((k for k in _STEP_KEYS if k in seq[0]), None)
        x = np.asarray([r[xk] for r in seq], float) if xk else np.arange(len(seq))
        return {k: (x, np.asarray([r.get(k, np.nan) for r in seq], float)) for k in keys}
    y = np.asarray(seq, float).ravel()
    return {"loss": (np.arange(y.size), y)}


def plot_loss_curve(history, *, ax=None, log=None, best=True, xlabel="iteration",
                    ylabel="loss", title=None, styles=None):
    """Loss against iteration.

    ``history``: a sequence of losses, ``{name: sequence}`` (several curves, e.g. train and
    validation) or a list of records ``[{"step": 0, "loss": ..., ...}, ...]``.
    ``log``: log y axis (default: when all finite values are positive). ``best``: also draw
    the running minimum (dashed). Non-finite losses leave gaps. Returns the Figure.
    """
    curves = _history_curves(history)
    if not curves:
        raise ValueError("history is empty")
    fig, axes, _ = _axes_grid(ax, 1, 1, (6.5, 4.2))
    a = axes[0, 0]
    st = _styles(curves, styles)
    allv = np.concatenate([y[np.isfinite(y)] for _, y in curves.values()])
    if log is None:
        log = bool(allv.size) and bool((allv > 0).all())
    for k, (x, y) in curves.items():
        a.plot(x, y, label=k if len(curves) > 1 or k != "loss" else "loss", **st[k])
        if best and y.size:
            yb = np.where(np.isfinite(y), y, np.inf)
            run = np.minimum.accumulate(yb)
            run = np.where(np.isfinite(run), run, np.nan)
            a.plot(x, run, ls="--", lw=1.0, color=st[k].get("color"), alpha=0.8,
                   label=f"best so far ({k})" if len(curves) > 1 else "best so far")
    if log:
        a.set_yscale("log")
    a.set_xlabel(xlabel)
    a.set_ylabel(ylabel)
    if title:
        a.set_title(title)
    a.grid(True, alpha=0.3, which="both" if log else "major")
    a.legend(fontsize=8)
    return fig


# --------------------------------------------------------------------------- saving


# ------------------------------------------------------------------ sweep figures

_HIST_LABELS = {"rms_error_post": "post-fault RMS error, worse joint [rad]",
                "max_tau": "max |\u03c4|, worse joint [N m]",
                "lam_error_last": "|\u03bb\u0302 - \u03bb|, last window, worse joint [-]"}


def figure_histograms(result):
    """Histograms of post-fault RMS error, max torque and lam_hat error of a
    :class:`~spacejax.sweep.SweepResult` (diverged scenarios are left out and counted in the
    legends)."""
    from .metrics import SUMMARY_KEYS

    fig = Figure(figsize=(5.0 * len(SUMMARY_KEYS), 4.0), layout="constrained")
    axes = fig.subplots(1, len(SUMMARY_KEYS), squeeze=False)[0]
    name = result.config.get("controller", "sweep")
    for ax, k in zip(axes, SUMMARY_KEYS):
        v = np.where(result.diverged, np.inf, result.scalar(k))
        fin = v[np.isfinite(v) & (v > 0)]
        log_x = bool(fin.size) and fin.max() > 20 * fin.min()
        plot_histograms({name: v}, ax=ax, bins=40, log_x=log_x, xlabel=_HIST_LABELS[k],
                              ylabel="scenarios")
    fig.suptitle(f"{name}: {len(result)} scenarios, {int(result.diverged.sum())} diverged, "
                 f"success {100 * float(result.success.mean()):.1f} %")
    return fig


def figure_envelope(env, key: str = "rms_error_last"):
    """One heatmap per controller of ``key`` over an :class:`~spacejax.envelope.EnvelopeGrid`;
    failed cells marked x."""
    from .metrics import SUCCESS_TOL

    names = list(env.results)
    fig = Figure(figsize=(5.2 * len(names), 4.8), layout="constrained")
    axes = fig.subplots(1, len(names), squeeze=False)[0]
    for ax, name in zip(axes, names):
        Z = env.grid(name, key)
        S = env.grid(name, "success")
        plot_heatmap(env.x, env.y, Z, ax=ax, log=True, vmin=1e-5, vmax=1.0,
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
    return plot_trajectory(traj, fault=scenario["fault"], title=title)


def save_figure(fig, path, *, dpi=150, close=True) -> Path:
    """Write ``fig`` to ``path`` (format from the suffix; parent folders are created) and
    return the path. ``close``: release it from pyplot if pyplot manages it (figures made
    here are not managed and need no closing)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    while getattr(fig, "figure", fig) is not fig:  # a SubFigure: save its root figure
        fig = fig.figure
    fig.savefig(path, dpi=dpi)
    if close:
        plt = sys.modules.get("matplotlib.pyplot")  # only if the caller imported pyplot
        num = getattr(fig, "number", None)
        if plt is not None and num is not None and plt.fignum_exists(num):
            plt.close(fig)
    return path
