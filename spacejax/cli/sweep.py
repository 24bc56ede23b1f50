"""``python -m spacejax.sweep``: a Monte-Carlo fault sweep of a controller; writes
scenarios.csv, summary.json, figures and, optionally, worst-case trajectories and an
envelope to --out. See docs/sweeps.md."""

from __future__ import annotations

import dataclasses
import math
import os
import re
import sys
import time
import warnings

import numpy as np

from .. import xla
from ..io import gains_dict, load_gains, read_gains_document, write_json, write_npz
from ..metrics import STATUS_NAMES, SUMMARY_KEYS, Metrics
from ..rollout import n_steps_for
from ..scenarios import ScenarioDistribution
from ..sweep import CONTROLLERS, REPRODUCIBLE_XLA_FLAG, SweepResult, make_controller
from ..store import MANIFEST
from .common import (Parser, StopFlag, check_cpu_devices, check_out, error_line,
                     remove_outputs, run_main)

PROG = "python -m spacejax.sweep"
#: the folder of per-chunk results (spacejax.store) inside --out
CHUNKS = "chunks"
#: every file or folder this command may write in --out (what --force removes)
OUTPUTS = ("scenarios.csv", "scenarios.npz", "summary.json", "histograms.png", "worst.png",
           "worst_trajectories.npz", "envelope.png", "envelope.npz", CHUNKS)


DIST_FLAGS = {"p_fail": "--p-fail", "p_joint1": "--p-joint1", "onset_min": "--onset-min",
               "onset_max": "--onset-max", "lam_min": "--lam-min", "lam_max": "--lam-max",
               "p_ramp": "--p-ramp", "ramp_min": "--ramp-min", "ramp_max": "--ramp-max",
               "dq0_max": "--dq0", "dqd0_max": "--dqd0", "amp_min": "--amp-min",
               "amp_max": "--amp-max", "omega_min": "--omega-min", "omega_max": "--omega-max",
               "m_rel": "--payload", "J_rel": "--payload", "lam_hat0_min": "--lam-hat0",
               "lam_hat0_max": "--lam-hat0", "v0_max": "--v0"}


def _parser():
    p = Parser(prog=PROG,
                description="Monte-Carlo fault sweep of a controller: scenarios.csv, "
                            "summary.json and figures in --out.")
    p.add_argument("--n", type=int, default=1000, help="number of scenarios (default 1000)")
    p.add_argument("--controller", default="smftc", choices=CONTROLLERS)
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--force", action="store_true",
                   help="write into a non-empty --out (removes this command's earlier outputs "
                        "there, and nothing else)")
    p.add_argument("--resume", action="store_true",
                   help="continue the interrupted sweep in --out (same options)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--chunk-size", type=int, default=256)
    p.add_argument("--dtype", default="float32", choices=("float32", "float64"))
    p.add_argument("--t-final", type=float, default=30.0, help="horizon [s]")
    p.add_argument("--dt", type=float, default=1e-3, help="step [s]")
    p.add_argument("--gains", help="JSON file with SMFTCGains fields (top level or under "
                                   "\"gains\"), e.g. written by a tuner, or 'default' for "
                                   "the tuner's shipped result")
    p.add_argument("--lam-bounds", default=None, metavar="LO,HI",
                   help="projection of lam_hat in --controller smftc (default: the --gains "
                        "file's, as tuned, else 0.1,2); e.g. 0.02,2 for residual gains "
                        "below 0.1 (docs/tuning.md); the --grid envelope keeps 0.1,2")
    p.add_argument("--worst", type=int, default=5, help="worst cases to re-simulate (default 5)")
    p.add_argument("--worst-key", default="rms_error_post",
                   help="metric ranking the worst cases (default rms_error_post)")
    p.add_argument("--grid", action="store_true",
                   help="also compute the (lam1, lam2) envelope of smftc, smftc-literal, ctc")
    p.add_argument("--grid-size", type=int, default=10, help="grid cells per axis (default 10)")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.add_argument("--cpu-devices", type=int, default=None,
                   help="host devices to run the chunks on (CPU; default 1: one device "
                        "with a thread per usable core, compiled once; N: N devices, "
                        "cores/N threads each); the results do not depend on it")
    p.add_argument("--fma-free", action="store_true",
                   help=f"add {REPRODUCIBLE_XLA_FLAG} to XLA_FLAGS: FMA-free code, 1.2-1.6x "
                        f"slower on CPU; results then also equal one-by-one simulate() "
                        f"calls (without it they already do not depend on chunking or "
                        f"device count, and resimulated worst cases equal the sweep)")
    p.add_argument("--compile-cache", metavar="DIR", default=None,
                   help="keep compiled programs in DIR (JAX's persistent cache): a later run "
                        "with the same shapes and flags skips most of the ~3 s compile")
    p.add_argument("--allow-fma", action="store_true",
                   help="FMA code: the default now (kept for old scripts)")
    d = ScenarioDistribution()
    g = p.add_argument_group("scenario distribution")
    g.add_argument("--p-fail", help=f"P(0, 1, 2 joints fail), e.g. 0.1,0.4,0.5 (default "
                                    f"{','.join(str(float(v)) for v in d.p_fail)})")
    for field, flag in DIST_FLAGS.items():
        if field in ("p_fail", "m_rel", "J_rel", "lam_hat0_min", "lam_hat0_max", "v0_max"):
            continue
        g.add_argument(flag, dest=field, type=float, default=None,
                       help=f"ScenarioDistribution.{field} "
                            f"(default {float(getattr(d, field)):.4g})")
    g.add_argument("--payload", type=float, default=None,
                   help="relative +- uncertainty of m2 and J2 (default 0.2)")
    g.add_argument("--lam-hat0", metavar="LO,HI", default=None,
                   help="sample SMFTC's initial estimate lam_hat0 ~ U[LO, HI] per joint and "
                        "scenario (default: the controller's (1.5, 1.5) for all)")
    g.add_argument("--v0", dest="v0_max", metavar="MAX", type=float, default=None,
                   help="sample SMFTC's initial v0 ~ U[-MAX, MAX] per joint and scenario "
                        "(default: the controller's (0.1, 0.1) for all)")
    return p


def _distribution(a) -> ScenarioDistribution:
    kw = {}
    for f in dataclasses.fields(ScenarioDistribution):
        v = getattr(a, f.name, None)
        if v is not None and f.name != "p_fail":
            kw[f.name] = v
    if a.lam_hat0 is not None:
        try:
            lo, hi = (float(s) for s in a.lam_hat0.split(","))
        except ValueError:
            raise ValueError(f"--lam-hat0 {a.lam_hat0!r} is invalid: must be two numbers "
                             f"LO,HI") from None
        kw["lam_hat0_min"], kw["lam_hat0_max"] = lo, hi
    if a.p_fail is not None:
        try:
            kw["p_fail"] = tuple(float(s) for s in a.p_fail.split(","))
        except ValueError:
            raise ValueError(f"--p-fail {a.p_fail!r} is invalid: must be three numbers "
                             f"p0,p1,p2") from None
        if len(kw["p_fail"]) != 3:
            raise ValueError(f"--p-fail {a.p_fail!r} is invalid: must be three numbers p0,p1,p2")
    if a.payload is not None:
        d = ScenarioDistribution()
        m, J = np.array(d.m_rel), np.array(d.J_rel)
        m[2] = J[2] = a.payload
        kw["m_rel"], kw["J_rel"] = tuple(m), tuple(J)
    return ScenarioDistribution(**kw)


def _print_summary(res: SweepResult, worst, key, out=None):
    out = sys.stdout if out is None else out
    s = res.summary()
    t = res.timing
    print(f"{res.config['controller']}: {s['n']} scenarios, success {s['n_success']}/{s['n']} "
          f"({100 * s['success_rate']:.1f} %), status {s['status_counts']}", file=out)
    for k in SUMMARY_KEYS:
        st = s[k]
        if st["n"]:
            print(f"  {k:16s} p50 {st['p50']:.3g}  p90 {st['p90']:.3g}  p95 {st['p95']:.3g}  "
                  f"p99 {st['p99']:.3g}  max {st['max']:.3g}  (n = {st['n']}, "
                  f"{st['n_nonfinite']} non-finite excluded)", file=out)
    print(f"  {t['scenarios_per_s']:.1f} scenarios/s, {t['scenario_steps_per_s']:.3g} "
          f"scenario-steps/s on {res.config['n_devices']} device(s) ({res.config['dtype']}); "
          f"compile {t['compile_s']:.1f} s, run {t['run_s']:.1f} s", file=out)
    if len(worst):
        v = res.scalar(key)
        print(f"worst {len(worst)} by {key} (worse joint):", file=out)
        for i, r in zip(worst, res.to_rows(worst)):
            print(f"  #{r['index']}: {key} {v[i]:.3g}  status {r['status_name']}"
                  + (f" at {r['t_fail']:.2f} s" if math.isfinite(r["t_fail"]) else "")
                  + f"  lam ({r['lam_1']:.2f}, {r['lam_2']:.2f})  "
                  f"t_fault ({r['t_fault_1']:.1f}, {r['t_fault_2']:.1f})  ramp ({r['ramp_1']:.1f}, "
                  f"{r['ramp_2']:.1f})  m2 {r['m2']:.2f}  J2 {r['J2']:.2f}", file=out)


def _lam_bounds(a):
    """--lam-bounds, else the --gains file's controller.lam_bounds (smftc only), else None
    (the library default)."""
    if a.lam_bounds is not None:
        if a.controller != "smftc":
            raise ValueError(f"--lam-bounds applies only to --controller smftc, not "
                             f"{a.controller}")
        try:
            lo, hi = (float(x) for x in a.lam_bounds.split(","))
        except ValueError:
            raise ValueError(f"--lam-bounds {a.lam_bounds!r} is invalid: must be LO,HI") from None
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo < hi):
            raise ValueError(f"--lam-bounds {a.lam_bounds!r} is invalid: must have 0 < LO < HI")
        return (lo, hi)
    if a.gains is not None and a.controller == "smftc":
        doc = read_gains_document(a.gains)
        c = doc.get("controller") if isinstance(doc, dict) else None
        lb = c.get("lam_bounds") if isinstance(c, dict) else None
        if lb is not None:
            return tuple(float(x) for x in lb)
    return None


def _check_args(a):
    """Validate the options; (distribution, gains or None, controller) or ValueError."""
    for name, v, lo in (("--n", a.n, 1), ("--chunk-size", a.chunk_size, 1), ("--worst", a.worst, 0),
                        ("--grid-size", a.grid_size, 1)):
        if v < lo:
            raise ValueError(f"{name} {v} is invalid: must be >= {lo}")
    check_cpu_devices(a.cpu_devices, xla.cpu_count())
    if a.resume and a.force:
        raise ValueError("--resume and --force exclude each other")
    if a.fma_free and a.allow_fma:
        raise ValueError("--fma-free and --allow-fma exclude each other")
    if a.worst_key not in Metrics._fields:
        raise ValueError(f"--worst-key {a.worst_key!r} is invalid: must be one of "
                         f"{', '.join(Metrics._fields)}")
    try:
        n_steps_for(a.t_final, a.dt)
    except ValueError as e:
        raise ValueError(str(e).replace("t_final =", "--t-final").replace("dt =", "--dt")) from None
    try:
        dist = _distribution(a)
    except ValueError as e:  # name the option, keep the field and rule
        msg = str(e)
        for field, flag in DIST_FLAGS.items():
            msg = re.sub(rf"\bScenarioDistribution\.{field}\b",
                         f"{flag} (ScenarioDistribution.{field})", msg, count=1)
        raise ValueError(msg) from None
    gains = load_gains(a.gains) if a.gains is not None else None
    if gains is not None and a.controller == "ctc":
        raise ValueError("--gains applies only to --controller smftc or smftc-literal")
    lam_bounds = _lam_bounds(a)
    controller = make_controller(a.controller, gains, lam_bounds=lam_bounds)
    if a.resume and not os.path.isfile(os.path.join(a.out, CHUNKS, MANIFEST)):
        raise ValueError(f"--resume: {a.out} holds no interrupted sweep "
                         f"({CHUNKS}/{MANIFEST} is missing)")
    if a.compile_cache is not None:  # a JAX option (not an XLA flag): may be set now
        a.compile_cache = xla.use_compile_cache(a.compile_cache)
    check_out(a.out, force=a.force, resume=a.resume)  # last: creates --out
    return dist, gains, controller


def _worst_cases(a, res, controller, worst):
    """Re-simulate the worst scenarios: (summary entries, figure or None); writes the npz."""
    from ..plots import figure_worst
    from ..sweep import resimulate

    worst_rows = res.to_rows(worst)
    n_steps = n_steps_for(a.t_final, a.dt)
    dec = max(d for d in range(1, 21) if n_steps % d == 0)
    trajs = resimulate(res.scenarios, worst, controller, t_final=a.t_final, dt=a.dt,
                       decimate=dec, dtype=a.dtype)
    npz, info = {}, []
    for rank, (i, r, tr) in enumerate(zip(worst, worst_rows, trajs)):
        for f in ("t", "q", "qd", "tau", "S", "lam", "lam_hat", "e"):
            npz[f"{rank}_{f}"] = np.asarray(getattr(tr, f))
        npz[f"{rank}_index"] = np.asarray(r["index"])
        same = all(np.array_equal(np.asarray(a), np.asarray(b)[int(i)], equal_nan=True)
                   for a, b in zip(tr.metrics, res.metrics))
        info.append({"rank": rank, "position": int(i), **r,
                     "resim_status": STATUS_NAMES[int(tr.status)],
                     "resim_t_fail": float(tr.t_fail), "resim_metrics_equal": bool(same)})
    write_npz(os.path.join(a.out, "worst_trajectories.npz"), npz)
    r0 = worst_rows[0]
    title = (f"worst by {a.worst_key}: scenario #{r0['index']} ({r0['status_name']}), "
             f"lam ({r0['lam_1']:.2f}, {r0['lam_2']:.2f}), t_fault ({r0['t_fault_1']:.1f}, "
             f"{r0['t_fault_2']:.1f}) s, ramp ({r0['ramp_1']:.1f}, {r0['ramp_2']:.1f}) s, "
             f"m2 {r0['m2']:.2f} kg")
    return info, figure_worst(trajs[0], res.scenarios.get(int(worst[0])), title)


def _envelope(a, gains):
    """The (lam1, lam2) envelope of all controllers: (summary entry, figure); writes the npz."""
    from ..envelope import envelope_grid
    from ..plots import figure_envelope

    lam_axis = np.linspace(0.1, 1.0, a.grid_size)
    t1, t2 = min(10.0, a.t_final / 3), min(15.0, a.t_final / 2)
    env = envelope_grid("lam", lam_axis, lam_axis, t_fault=(t1, t2), gains=gains,
                        t_final=a.t_final, dt=a.dt, chunk_size=a.chunk_size,
                        progress=not a.quiet, dtype=a.dtype)
    write_npz(os.path.join(a.out, "envelope.npz"),
              dict(x=env.x, y=env.y, **{f"{n}_success": env.grid(n) for n in env.results},
                   **{f"{n}_rms_error_last": env.grid(n, "rms_error_last") for n in env.results}))
    return env.to_dict(), figure_envelope(env)


def main(argv=None) -> int:
    """CLI entry point; returns the exit status (2 for bad options, one line on stderr)."""
    try:
        a = _parser().parse_args(argv)
        dist, gains, controller = _check_args(a)
    except ValueError as e:  # UsageError included
        print(error_line(PROG, e), file=sys.stderr)
        return 2
    except SystemExit as e:  # --help
        return int(e.code or 0)
    # before JAX starts: one function per rollout loop; one host device with a thread per
    # core unless --cpu-devices (spacejax.blocks, compiled once); XLA's default
    # (FMA) code unless --fma-free: the blocks of spacejax.blocks give every scenario the
    # same bits in the sweep and in resimulate whatever the chunking and the devices
    notes = xla.configure(small_loops=True, reproducible=a.fma_free, wide_vectors=True,
                          cpu_devices=a.cpu_devices if (a.cpu_devices or 1) > 1 else None)
    return _run(a, dist, gains, controller, notes)


def _config(a, dist, controller, notes) -> dict:
    return {"n": a.n, "seed": a.seed, "controller": a.controller, "t_final": a.t_final,
            "dt": a.dt, "dtype": a.dtype, "chunk_size": a.chunk_size,
            "cpu_codegen": notes["reproducible"] if a.fma_free else "fma allowed",
            "cpu_devices": notes["cpu_devices"], "xla_small_loop_kernels": notes["small_loops"],
            "cpu_vectors": notes["wide_vectors"], "compile_cache": a.compile_cache,
            "xla_flags": os.environ.get("XLA_FLAGS", ""),
            "gains": gains_dict(controller.gains) if hasattr(controller, "gains") else None,
            "lam_bounds": (None if getattr(controller, "lam_bounds", None) is None
                           else [float(x) for x in np.ravel(controller.lam_bounds)]),
            "distribution": dist.to_dict()}


def _manifest(config: dict) -> dict:
    """What the chunks are the results of: the options that change any result bit (not the
    device count, which does not)."""
    keep = ("n", "seed", "controller", "t_final", "dt", "dtype", "chunk_size", "cpu_codegen",
            "cpu_vectors", "gains", "lam_bounds", "distribution")
    return {k: config[k] for k in keep}


def _run(a, dist, gains, controller, notes) -> int:
    import jax

    from ..plots import figure_histograms, save_figure
    from ..scenarios import sample_scenarios
    from ..store import ChunkStore, StoreError
    from ..sweep import ShortSweepWarning, SweepInterrupted, run_sweep

    jax.config.update("jax_enable_x64", True)  # sample in float64; the rollout uses --dtype
    if float(dist.onset_max) >= a.t_final:
        print(f"{PROG}: note: fault onsets up to {float(dist.onset_max):g} s reach past "
              f"--t-final {a.t_final:g} s; those faults never start", file=sys.stderr)
    out = a.out
    if a.force:
        remove_outputs(out, OUTPUTS)
    t0 = time.perf_counter()
    scenarios = sample_scenarios(a.seed, a.n, dist)
    config = _config(a, dist, controller, notes)
    try:
        store = ChunkStore(os.path.join(out, CHUNKS), _manifest(config), resume=a.resume)
    except StoreError as e:
        print(error_line(PROG, e), file=sys.stderr)
        return 2
    resumed = store.done
    try:
        with StopFlag() as stop, warnings.catch_warnings():
            warnings.simplefilter("ignore", ShortSweepWarning)  # the note above says it
            res = run_sweep(scenarios, controller, t_final=a.t_final, dt=a.dt,
                            chunk_size=a.chunk_size, progress=not a.quiet, dtype=a.dtype,
                            store=store, should_stop=stop)
    except SweepInterrupted as e:
        write_json(os.path.join(out, "summary.json"),
                   {"partial": True, "done": e.done, "n": e.n, "chunks_done": store.done,
                    "config": config, "outputs": [os.path.relpath(f, out) for f in store.files()],
                    "timing": {"wall_s": time.perf_counter() - t0}})
        print(("" if a.quiet else "\n") + f"{PROG}: interrupted: {e.done} of {e.n} scenarios done and kept in "
              f"{out}/{CHUNKS}; continue with --resume", file=sys.stderr)
        return 130
    t_swept = time.perf_counter()
    res.write_csv(os.path.join(out, "scenarios.csv"))
    write_npz(os.path.join(out, "scenarios.npz"), res.columns(), compressed=False)
    t_written = time.perf_counter()
    figures = {"histograms": "histograms.png"}
    save_figure(figure_histograms(res), os.path.join(out, "histograms.png"))
    worst = res.worst(a.worst, a.worst_key)
    worst_info = []
    if len(worst):
        worst_info, fig = _worst_cases(a, res, controller, worst)
        save_figure(fig, os.path.join(out, "worst.png"))
        figures["worst"] = "worst.png"
    grid = None
    if a.grid:
        grid, fig = _envelope(a, gains)
        save_figure(fig, os.path.join(out, "envelope.png"))
        figures["envelope"] = "envelope.png"
    config = {**res.config, **{k: v for k, v in config.items() if k != "chunk_size"}}
    outputs = ["scenarios.csv", "scenarios.npz", "summary.json", *figures.values()] + \
        (["worst_trajectories.npz"] if len(worst) else []) + (["envelope.npz"] if grid else []) + \
        [os.path.relpath(f, out) for f in store.files()]
    summary = {"partial": False, "config": config, "summary": res.summary(),
               "resumed_chunks": resumed, "outputs": outputs,
               "timing": {**res.timing, "wall_s": time.perf_counter() - t0,
                          "write_s": t_written - t_swept},
               "worst": {"key": a.worst_key, "cases": worst_info}, "figures": figures}
    if grid is not None:
        summary["envelope"] = grid
    write_json(os.path.join(out, "summary.json"), summary)
    _print_summary(res, worst, a.worst_key)
    print(f"wrote {out}/scenarios.csv, scenarios.npz, summary.json, " + ", ".join(figures.values())
          + (", worst_trajectories.npz" if len(worst) else "") + (", envelope.npz" if grid else ""))
    return 0


if __name__ == "__main__":
    sys.exit(run_main(PROG, main))
