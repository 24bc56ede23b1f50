"""Reproduce Section 5 of Lei & Chen: cases 5.1 (no fault) and 5.2 (faults of eq. (38)).

Usage::

    python -m spacejax.paper --out DIR [--force] [--dt 1e-3] [--t-final 30] [--dtype float64]

Each case runs SMFTC with the projected adaptive law (default ``lam_bounds``), SMFTC with
the literal eq. (20) (``lam_bounds=None``) and CTC (kp = 10, kv = 6). DIR receives PNG
analogues of the paper's Figures 2-7, two extra torque figures, ``metrics.md`` and
``metrics.json``. See docs/paper_reproduction.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from .. import _interrupt
from .common import Parser, UsageError, check_out, check_resources, error_line, run_main
from ..controllers import DEFAULT_LAM_BOUNDS, DEFAULT_LAM_HAT0, DEFAULT_V0

CASES = (
    # key, title, fault factory name, lam_hat0, figure numbers (tracking, sliding, estimate)
    ("5.1", "case 5.1 (no fault)", "no_fault", DEFAULT_LAM_HAT0, (2, 3, 4)),
    ("5.2", "case 5.2 (faults of eq. (38))", "paper_fault", (0.5, 0.8), (5, 6, 7)),
)
V0 = DEFAULT_V0  # Section 5
CTC_GAINS = dict(kp=10.0, kv=6.0)
DECIMATE = 10
CONTROLLERS = (
    # key, label, line style
    ("smftc_projected", "SMFTC (projected)", dict(color="C0", lw=1.6)),
    ("smftc_literal", "SMFTC (literal eq. 20)", dict(color="C3", lw=1.2, ls="-.")),
    ("ctc", "CTC", dict(color="C1", lw=1.4, ls="--")),
)
STYLES = {label: st for _, label, st in CONTROLLERS}
PROG = "spacejax.paper"
JSON_NOTES = [
    "Per-joint fields are [joint 1, joint 2]; units as in spacejax.rollout.Metrics.",
    "null: not applicable or not reached. t_fail null: no divergence. Error metrics of a "
    "diverged run are null. lam_error_last / lam_settling_time are null for CTC (no "
    "estimate); lam_settling_time is null in the fault-free case and, per joint, when the "
    "estimate never settles.",
    "post-fault windows start at the first fault onset (the whole run without faults).",
    "lam_hat_* fields come from the decimated trajectory up to t_fail.",
]


def _parser() -> argparse.ArgumentParser:
    p = Parser(prog=f"python -m {PROG}",
                description="Reproduce Section 5 (cases 5.1 and 5.2, Figures 2-7) of Lei & Chen.")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument("--force", action="store_true",
                   help="write into DIR even if it is not empty (files are overwritten)")
    p.add_argument("--dt", type=float, default=1e-3, help="step and sample time [s] (default 1e-3)")
    p.add_argument("--t-final", type=float, default=30.0,
                   help="horizon [s], a whole multiple of dt (default 30, as in the paper)")
    p.add_argument("--dtype", default="float64", choices=("float64", "float32"),
                   help="float type of the rollouts (default float64)")
    return p


def _err(msg) -> int:
    print(error_line(PROG, msg), file=sys.stderr)
    return 2


# --------------------------------------------------------------------------- metrics


def _num(x):
    """JSON-safe float: None for inf / nan."""
    x = float(x)
    return x if math.isfinite(x) else None


def _pair(a):
    return [_num(v) for v in np.asarray(a, float).ravel()]


def _row(case, ckey, label, traj, runtime, has_estimate, faulty):
    from ..rollout import STATUS_NAMES

    m = traj.metrics
    t = np.asarray(traj.t, float)
    lam_hat = np.asarray(traj.lam_hat, float)
    ok = t <= float(m.t_fail)
    t_end = float(t[-1]) + (t[1] - t[0] if t.size > 1 else 0.0)
    last = ok & (t >= t_end - min(5.0, t_end))
    row = dict(
        case=case, controller=ckey, label=label,
        status=STATUS_NAMES.get(int(m.status), str(int(m.status))),
        t_fail=_num(m.t_fail),
        rms_error=_pair(m.rms_error), rms_error_post=_pair(m.rms_error_post),
        rms_error_last=_pair(m.rms_error_last), max_error=_pair(m.max_error),
        max_error_post=_pair(m.max_error_post), itae_post=_pair(m.itae_post),
        max_tau=_pair(m.max_tau), control_effort=_pair(m.control_effort),
        chattering=_pair(m.chattering), max_momentum=_num(m.max_momentum),
        has_estimate=has_estimate,
        lam_error_last=_pair(m.lam_error_last) if has_estimate else None,
        lam_settling_time=_pair(m.lam_settling_time) if (has_estimate and faulty) else None,
        runtime_s=round(runtime, 3),
    )
    if has_estimate:
        ok_hat = lam_hat[ok]
        nonpos = [t[ok][np.nonzero(ok_hat[:, j] <= 0)[0][0]] if (ok_hat[:, j] <= 0).any() else None
                  for j in range(2)]
        row.update(
            lam_hat_final=_pair(ok_hat[-1]),
            lam_hat_mean_last=_pair(lam_hat[last].mean(axis=0)) if last.any() else [None, None],
            lam_hat_min=_pair(ok_hat.min(axis=0)), lam_hat_max=_pair(ok_hat.max(axis=0)),
            t_lam_hat_nonpositive=[_num(v) if v is not None else None for v in nonpos],
        )
    return row


def _f(x):
    if x is None:
        return "\u2014"
    a = abs(x)
    if a == 0:
        return "0"
    return f"{x:.3g}" if 1e-3 <= a < 1e4 else f"{x:.2e}"


def _fp(pair, none="\u2014"):
    if pair is None:
        return none
    return " / ".join(_f(v) for v in pair)


def metrics_markdown(rows, config) -> str:
    win = config["window_s"]
    head = ["case", "controller", "status", "t_fail [s]", "RMS e, whole run [rad]",
            "RMS e, post-fault [rad]", f"RMS e, last {win:g} s [rad]", "max \\|e\\| [rad]",
            "ITAE post-fault [rad s²]", "max \\|τ\\| [N m]", "chattering [N m/s]",
            f"\\|λ̂ − λ\\|, last {win:g} s", "λ̂ settling time [s]"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        diverged = r["status"] != "ok"
        dv = "diverged" if diverged else None
        if not r["has_estimate"]:
            lam_err, settle = "n/a", "n/a"
        else:
            lam_err = dv or _fp(r["lam_error_last"])
            if r["lam_settling_time"] is None:
                settle = "n/a (no fault)"
            else:
                settle = dv or " / ".join("never" if v is None else _f(v)
                                          for v in r["lam_settling_time"])
        cells = [r["case"], r["label"], r["status"], _f(r["t_fail"]),
                 dv or _fp(r["rms_error"]), dv or _fp(r["rms_error_post"]),
                 dv or _fp(r["rms_error_last"]), dv or _fp(r["max_error"]),
                 dv or _fp(r["itae_post"]), _fp(r["max_tau"]), _fp(r["chattering"]), lam_err,
                 settle]
        lines.append("| " + " | ".join(cells) + " |")
    est = ["| case | controller | mean λ̂ last " + f"{win:g} s | final λ̂ | min λ̂ | max λ̂ | "
           "first t with λ̂ ≤ 0 [s] |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        if not r["has_estimate"]:
            continue
        tz = " / ".join("never" if v is None else _f(v) for v in r["t_lam_hat_nonpositive"])
        est.append(f"| {r['case']} | {r['label']} | {_fp(r['lam_hat_mean_last'])} | "
                   f"{_fp(r['lam_hat_final'])} | {_fp(r['lam_hat_min'])} | "
                   f"{_fp(r['lam_hat_max'])} | {tz} |")
    c = config
    notes = [
        f"dt = {c['dt']:g} s, t_final = {c['t_final']:g} s, dtype {c['dtype']}; metrics at the "
        "full sample rate (figures use every "
        f"{c['decimate']}th sample).",
        "Pairs are joint 1 / joint 2. 'post-fault' starts at the first fault onset (10 s in "
        "case 5.2); in case 5.1 it is the whole run. ITAE post-fault = ∫ (t − t_fault) |e| dt.",
        "chattering = total variation of the commanded τ per second. λ̂ settling time: time "
        f"after the joint's fault until |λ̂ − λ| stays below {c['lam_band']:g}; 'never' if it does "
        "not. CTC has no fault estimate (n/a).",
        "A run that leaves |e| ≤ π, |q̇| ≤ 100 rad/s, |τ| ≤ 1e6 N m or turns non-finite is "
        "flagged 'bound exceeded' / 'non-finite' at t_fail and its error metrics are void "
        "('diverged'); max |τ| and chattering are up to t_fail.",
    ]
    return ("# Section 5 reproduction: metrics\n\n" + "\n".join(lines) + "\n\n"
            + "\n".join(f"- {n}" for n in notes) + "\n\n## Fault estimate λ̂ (SMFTC runs)\n\n"
            + "\n".join(est) + "\n")


# --------------------------------------------------------------------------- main


def _validate(args):
    from ..rollout import n_steps_for

    if not (math.isfinite(args.dt) and args.dt > 0):
        raise ValueError(f"--dt {args.dt!r} is invalid: must be a finite number > 0 [s]")
    if not (math.isfinite(args.t_final) and args.t_final > 0):
        raise ValueError(f"--t-final {args.t_final!r} is invalid: must be a finite number > 0 [s]")
    try:
        n = n_steps_for(args.t_final, args.dt)
    except ValueError as exc:
        raise ValueError(str(exc).replace("t_final =", "--t-final").replace("dt =", "--dt")) \
            from None
    # six trajectories (3 controllers x 2 cases) of 17 floats per kept sample, with copies
    samples = n // math.gcd(n, DECIMATE) + 1
    check_resources(f"--t-final {args.t_final:g} --dt {args.dt:g}",
                    memory=0.5e9 + 6 * samples * 17 * 8 * 3, disk=6 * samples * 17 * 8 / 4,
                    out=args.out, hint=" (a shorter --t-final or a larger --dt)")
    return n


def _check_out(out: Path, force: bool):
    """--out: a usable, writable folder (never "" or a file), not in use by another run;
    its lock is held until the process ends."""
    return check_out(str(out), force=force, resume=False, lock=PROG)


def _simulate_case(case, case_title, fault, lam_hat0, robot, gains, sim_kw, counter):
    """(metrics rows, {label: Trajectory}) of the three controllers on one case, with a
    progress line each; ``counter`` is [runs done, total]. The library's ValueErrors
    propagate (after ending the progress line)."""
    import jax

    from ..controllers import ctc, smftc
    from ..rollout import simulate

    controllers = {
        "smftc_projected": smftc(gains, v0=V0, lam_hat0=lam_hat0),
        "smftc_literal": smftc(gains, v0=V0, lam_hat0=lam_hat0, lam_bounds=None),
        "ctc": ctc(**CTC_GAINS),
    }
    rows, trajs = [], {}
    for ckey, label, _ in CONTROLLERS:
        counter[0] += 1
        print(f"[{counter[0]}/{counter[1]}] {case_title}: {label} ...", end=" ", flush=True)
        t0 = time.perf_counter()
        try:
            traj = simulate(robot, controllers[ckey], fault, **sim_kw)
        except ValueError:
            print(flush=True)  # end the progress line
            raise
        traj = jax.tree_util.tree_map(np.asarray, jax.block_until_ready(traj))
        dt_run = time.perf_counter() - t0
        row = _row(case, ckey, label, traj, dt_run, ckey != "ctc",
                   bool((np.asarray(fault.lam) < 1).any()))
        lb = getattr(controllers[ckey], "lam_bounds", None)
        row["lam_bounds"] = None if lb is None else [float(b) for b in np.ravel(lb)]
        rows.append(row)
        trajs[label] = traj
        tf = f" at t = {row['t_fail']:.2f} s" if row["t_fail"] is not None else ""
        print(f"{dt_run:.1f} s, status {row['status']}{tf}", flush=True)
    return rows, trajs


def _case_figures(case, case_title, fig_numbers, fault, trajs, bounds):
    """[(file name, figure)] of one case: tracking, sliding manifold, fault estimate and
    torque, each the analogue of the paper's figure number in ``fig_numbers``."""
    from ..plots import plot_fault_estimate, plot_sliding, plot_torque, plot_tracking

    nt, ns, ne = fig_numbers
    proj, lit, ctc_lab = (lab for _, lab, _ in CONTROLLERS)
    same = np.array_equal(trajs[proj].lam_hat, trajs[lit].lam_hat)
    shown, styles = dict(trajs), dict(STYLES)
    if same:  # the projection never acted: the literal law is the same run
        both = f"{proj.split(' (')[0]} (projected = literal: bounds never active)"
        shown = {both if k == proj else k: v for k, v in trajs.items() if k != lit}
        styles[both] = STYLES[proj]
        print(f"{PROG}: {case_title}: the literal law gives the same run as the "
              "projected one (the bounds never act); figures show it once", flush=True)
    estimators = {k: v for k, v in shown.items() if k != ctc_lab}
    lit_diverged = lit in shown and trajs[lit].metrics.status != 0
    tag = case.replace(".", "_")
    return [
        (f"fig{nt}_tracking_{tag}.png",
         plot_tracking(shown, fault, styles=styles,
                       title=f"Fig. {nt} analogue: joint tracking, {case_title}")),
        (f"fig{ns}_sliding_{tag}.png",
         plot_sliding(shown, fault, styles=styles,
                      title=f"Fig. {ns} analogue: sliding manifold S, {case_title}")),
        (f"fig{ne}_fault_estimate_{tag}.png",
         plot_fault_estimate(estimators, fault, styles=styles, bounds=bounds,
                             ylim=(-0.6, 2.6) if lit_diverged else None,
                             title=f"Fig. {ne} analogue: gain fault and its estimate, "
                                   f"{case_title}")),
        (f"fig_torque_{tag}.png",
         plot_torque(shown, fault, styles=styles,
                     title=f"Commanded joint torques, {case_title}")),
    ]


_LOCKS: list = []  # the --out lock of the running main(), released when it returns


def main(argv=None) -> int:
    """Entry point; returns the exit status (0 ok, 2 bad usage, 1 failure while writing)."""
    try:
        return _main(argv)
    finally:
        while _LOCKS:
            _LOCKS.pop().release()


def _main(argv=None) -> int:
    # stays long: one linear script (validate, set XLA before JAX starts, simulate, draw,
    # write) whose steps share the exit-status handling; the work is in the helpers above
    try:
        args = _parser().parse_args(argv)
    except UsageError as exc:
        return _err(exc)
    except SystemExit as exc:  # --help
        return int(exc.code or 0)
    try:
        n_steps = _validate(args)
        _LOCKS.append(_check_out(args.out, args.force))  # held until main returns
        out = Path(args.out)
    except ValueError as exc:
        return _err(exc)

    from .. import xla

    xla_notes = xla.configure(small_loops=True, reproducible=False)  # before JAX starts
    import jax

    if args.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    from .. import faults as F
    from ..controllers import paper_gains
    from ..params import paper_robot
    from ..plots import save_figure

    dtype = jnp.float64 if args.dtype == "float64" else jnp.float32
    decimate = math.gcd(n_steps, DECIMATE)
    window = min(5.0, args.t_final)
    robot = paper_robot()
    gains = paper_gains()
    default_bounds = tuple(float(b) for b in DEFAULT_LAM_BOUNDS)
    config = dict(dt=args.dt, t_final=args.t_final, dtype=args.dtype, n_steps=n_steps,
                  decimate=decimate, window_s=window, lam_band=0.1, v0=list(V0),
                  lam_bounds_projected=list(default_bounds), ctc=CTC_GAINS, xla=xla_notes,
                  smftc_gains={f.name: float(np.asarray(getattr(gains, f.name)))
                               for f in dataclasses.fields(gains)})
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(f"{PROG}: error: cannot create {str(out)!r}: {exc}", file=sys.stderr)
        return 1
    print(f"{PROG}: dt = {args.dt:g} s, t_final = {args.t_final:g} s ({n_steps} steps), "
          f"dtype {args.dtype}; output -> {out}", flush=True)
    if args.t_final <= 15.0:
        also = " nor the joint-1 fault at 10 s" if args.t_final <= 10 else ""
        print(f"{PROG}: note: t_final <= 15 s, so case 5.2 does not reach the joint-2 fault "
              f"at 15 s{also}", flush=True)

    t_start = time.perf_counter()
    rows, written, trajs_by_case = [], [], {}
    counter = [0, len(CASES) * len(CONTROLLERS)]
    sim_kw = dict(t_final=args.t_final, dt=args.dt, decimate=decimate, window=window, dtype=dtype)
    try:
        for case, case_title, fault_name, lam_hat0, _ in CASES:
            fault = getattr(F, fault_name)()
            case_rows, trajs = _simulate_case(case, case_title, fault, lam_hat0, robot, gains,
                                              sim_kw, counter)
            rows += case_rows
            trajs_by_case[case] = (fault, trajs)
            _interrupt.check(f"after case {case}; nothing was written")
    except ValueError as exc:  # the library's argument checks
        return _err(exc)

    print(f"{PROG}: simulations done in {time.perf_counter() - t_start:.1f} s; drawing figures",
          flush=True)
    try:
        for case, case_title, _, _, fig_numbers in CASES:
            fault, trajs = trajs_by_case[case]
            for name, fig in _case_figures(case, case_title, fig_numbers, fault, trajs,
                                           default_bounds):
                written.append(save_figure(fig, out / name))
        config["runtime_s"] = round(time.perf_counter() - t_start, 2)
        (out / "metrics.json").write_text(json.dumps(
            dict(config=config, notes=JSON_NOTES, rows=rows), indent=2, allow_nan=False) + "\n")
        (out / "metrics.md").write_text(metrics_markdown(rows, config))
        written += [out / "metrics.json", out / "metrics.md"]
    except OSError as exc:
        print(f"{PROG}: error: cannot write to {str(out)!r}: {exc}", file=sys.stderr)
        return 1
    print(f"{PROG}: wrote {len(written)} files to {out} in {time.perf_counter() - t_start:.1f} s:")
    for p in written:
        print(f"  {p}")
    return 0


if __name__ == "__main__":
    sys.exit(run_main(PROG, main))
