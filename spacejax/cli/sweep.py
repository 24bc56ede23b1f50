"""``python -m spacejax.sweep``: a Monte-Carlo fault sweep of a controller; writes
scenarios.csv, summary.json, figures and, optionally, worst-case trajectories and an
envelope to --out. See docs/sweeps.md."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import sys
import time
import warnings

import numpy as np

from .. import _interrupt, xla
from ..io import (gains_dict, load_gains, read_gains_document, resolve_gains, sha256_file,
                  write_json, write_npz)
from ..metrics import STATUS_NAMES, SUMMARY_KEYS, Metrics
from ..rollout import n_steps_for
from ..scenarios import ScenarioDistribution
from ..sweep import CONTROLLERS, REPRODUCIBLE_XLA_FLAG, SweepResult, make_controller
from ..store import MANIFEST
from .common import (Interrupted, Parser, check_cpu_devices, check_out, check_resources,
                     error_line, is_disk_full, remove_outputs, run_main)
from . import sweep_tools  # --require, --confidence, --shard; plan, rerun, merge (issue 24)

PROG = "python -m spacejax.sweep"
#: the folder of per-chunk results (spacejax.store) inside --out
CHUNKS = "chunks"
#: every file or folder this command may write in --out (what --force removes)
OUTPUTS = ("scenarios.csv", "scenarios.npz", "summary.json", "histograms.png", "worst.png",
           "worst_trajectories.npz", "envelope.png", "envelope.npz", CHUNKS) + sweep_tools.OUTPUTS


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
                   help="continue the interrupted sweep in --out: its options are read from "
                        "the folder (options given again must agree)")
    p.add_argument("--redo-chunks", metavar="K,K,...", default=None,
                   help="with --resume: remove these chunk files (e.g. damaged ones named by "
                        "an earlier --resume) and compute only them again")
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
    add_distribution_arguments(p)
    sweep_tools.add_arguments(p)
    return p


def add_distribution_arguments(p) -> None:
    """The scenario-distribution options (read back by :func:`_distribution`)."""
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
            excl = ", ".join(f"{c} {what}" for c, what in (
                (st.get("n_diverged", 0), "diverged"), (st["n_nonfinite"], "non-finite")) if c)
            print(f"  {k:16s} p50 {st['p50']:.3g}  p90 {st['p90']:.3g}  p95 {st['p95']:.3g}  "
                  f"p99 {st['p99']:.3g}  max {st['max']:.3g}  (n = {st['n']}"
                  + (f"; excluded: {excl}" if excl else "") + ")", file=out)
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
    a.redo = _redo_chunks(a)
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
    sweep_tools.check_args(a)
    _check_resources(a)
    # creates --out; one writer per folder: its lock is held until the sweep ends
    a.lock = check_out(a.out, force=a.force, resume=a.resume, lock=PROG)
    return dist, gains, controller


#: estimated peak memory and disk per scenario [bytes] (scenarios, metrics, the CSV's and
#: the NPZ's columns; measured about 1.6 KB and 1.9 KB at 10^5 scenarios, with headroom)
_MEM_PER_SCENARIO, _DISK_PER_SCENARIO = 3_000, 2_500
#: floats per trajectory sample of a re-simulated worst case (t, q, qd, tau, S, lam, lam_hat, e)
_TRAJ_FLOATS = 17


def _check_resources(a) -> None:
    """Refuse a sweep this machine cannot hold, before anything is written."""
    n_steps = n_steps_for(a.t_final, a.dt)
    traj = min(a.worst, a.n) * (n_steps + 1) * _TRAJ_FLOATS * 8 * 2  # jax + numpy copies
    memory = 0.5e9 + a.n * _MEM_PER_SCENARIO + traj
    disk = a.n * _DISK_PER_SCENARIO + traj / 4
    check_resources(f"--n {a.n} --t-final {a.t_final:g} --worst {a.worst}", memory=memory,
                    disk=disk, out=a.out,
                    hint=" (fewer scenarios per run: split it with --seed or --shard; a "
                         "shorter --t-final; or --worst 0)")


def _redo_chunks(a) -> list[int]:
    if a.redo_chunks is None:
        return []
    if not a.resume:
        raise ValueError("--redo-chunks applies only with --resume")
    try:
        ks = sorted({int(x) for x in a.redo_chunks.split(",") if x.strip()})
    except ValueError:
        ks = None
    if not ks or ks[0] < 0:
        raise ValueError(f"--redo-chunks {a.redo_chunks!r} is invalid: must be chunk numbers "
                         f">= 0, e.g. 3 or 3,7")
    return ks


def _worst_cases(a, res, controller, worst, *, figure=True):
    """Re-simulate the worst scenarios: (summary entries, figure or None); writes the npz."""
    from ..plots import figure_worst
    from ..sweep import resimulate

    worst_rows = res.to_rows(worst)
    n_steps = n_steps_for(a.t_final, a.dt)
    dec = max(d for d in range(1, 21) if n_steps % d == 0)
    # every step (the figure shows the true peaks, e.g. max |tau| of the CSV); the npz keeps
    # every dec-th sample
    trajs = resimulate(res.scenarios, worst, controller, t_final=a.t_final, dt=a.dt,
                       decimate=1, dtype=a.dtype)
    npz, info = {"decimate": np.asarray(dec)}, []
    for rank, (i, r, tr) in enumerate(zip(worst, worst_rows, trajs)):
        for f in ("t", "q", "qd", "tau", "S", "lam", "lam_hat", "e"):
            npz[f"{rank}_{f}"] = np.asarray(getattr(tr, f))[::dec]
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
    if not figure:
        return info, None
    return info, figure_worst(trajs[0], res.scenarios.get(int(worst[0])), title)


def _envelope(a, gains):
    """The (lam1, lam2) envelope of all controllers: (summary entry, figure or None, with
    --no-figures); writes the npz."""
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
    return env.to_dict(), None if a.no_figures else figure_envelope(env)


def main(argv=None) -> int:
    """CLI entry point; returns the exit status (2 for bad options, one line on stderr)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] in sweep_tools.SUBCOMMANDS:  # plan, rerun, merge
        return sweep_tools.subcommand(argv)
    if argv and argv[0] == "reliability":  # rare failure probabilities (issue 26)
        from .reliability import main as reliability_main

        return reliability_main(argv[1:])
    _interrupt.install()  # Ctrl-C is a flag from here on (spacejax/_interrupt.py)
    try:
        a = _parse(argv)
        dist, gains, controller = _check_args(a)
    except ValueError as e:  # UsageError included
        print(error_line(PROG, e), file=sys.stderr)
        return 2
    except SystemExit as e:  # --help
        return int(e.code or 0)
    if _interrupt.requested():
        print(f"{PROG}: interrupted during start-up; nothing was written", file=sys.stderr)
        return 130
    # before JAX starts: one function per rollout loop; one host device with a thread per
    # core unless --cpu-devices (spacejax.blocks, compiled once); XLA's default
    # (FMA) code unless --fma-free: the blocks of spacejax.blocks give every scenario the
    # same bits in the sweep and in resimulate whatever the chunking and the devices
    notes = xla.configure(small_loops=True, reproducible=a.fma_free, wide_vectors=True,
                          cpu_devices=a.cpu_devices if (a.cpu_devices or 1) > 1 else None)
    try:
        return _run(a, dist, gains, controller, notes)
    except Interrupted as e:  # outside the block loop (sampling; after the sweep)
        print(f"{PROG}: {e}" + ("" if getattr(a, "store", None) else
                                "; no scenario was computed"), file=sys.stderr)
        return 130
    except OSError as e:
        if not is_disk_full(e):
            raise
        store = getattr(a, "store", None)
        kept = (f"{store.done} finished chunk(s) are kept in {a.out}/{CHUNKS}" if store
                else "nothing was kept")
        print(f"{PROG}: error: disk full writing {e.filename or a.out} ({e.strerror}): {kept}; "
              f"free space, then continue with: {PROG} --out {a.out} --resume", file=sys.stderr)
        return 1
    finally:
        if getattr(a, "store", None) is not None:
            a.store.close()
        if getattr(a, "lock", None) is not None:
            a.lock.release()


#: saved in --out/chunks at the start of a sweep: what --resume alone reads back
OPTIONS_FILE = "options.json"
#: options that are not the sweep's (never saved, never compared)
_OWN_OPTIONS = ("out", "force", "resume", "redo_chunks", "quiet", "cpu_devices", "compile_cache")


def _parse(argv):
    """The options; with --resume, the interrupted sweep's saved options are the defaults
    (so ``--out DIR --resume`` alone continues it; options given again override them, and
    the manifest check refuses any that change a result)."""
    p = _parser()
    a = p.parse_args(argv)
    if a.resume:
        path = os.path.join(a.out, CHUNKS, OPTIONS_FILE)
        try:
            with open(path) as fh:
                saved = json.load(fh)
        except FileNotFoundError:
            return a  # an older sweep: its options must be given again
        except (OSError, ValueError) as e:
            raise ValueError(f"--resume: {path} is unreadable ({e}): give the sweep's options "
                             f"again") from None
        known = {act.dest for act in p._actions}
        p.set_defaults(**{k: v for k, v in saved.items() if k in known and k not in _OWN_OPTIONS})
        a = p.parse_args(argv)
    return a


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
            "gains_file": _gains_file(a.gains), "distribution": dist.to_dict()}


def _gains_file(name):
    """Which gains file the sweep ran (as given, resolved path, SHA-256, and the goals the
    file says it met), or None for the paper's gains."""
    if name is None:
        return None
    path = resolve_gains(name)
    doc = read_gains_document(name)
    met = doc.get("goals_met") if isinstance(doc, dict) else None
    return {"given": name, "path": os.path.abspath(path) if name != path else name,
            "sha256": sha256_file(path), "goals_met": met}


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
    from ..store import ChunkStore, DamagedChunks, StoreError
    from ..sweep import ShortSweepWarning, SweepInterrupted, run_sweep

    jax.config.update("jax_enable_x64", True)  # float64 for the host-side casts; the rollout uses --dtype
    out = a.out
    if a.force:
        remove_outputs(out, OUTPUTS)
    t0 = time.perf_counter()
    scenarios = sweep_tools.sample(a, dist)  # all, or the --shard's slice
    config = _config(a, dist, controller, notes)
    chunks = os.path.join(out, CHUNKS)
    for k in a.redo:  # --resume --redo-chunks: only these are computed again
        path = os.path.join(chunks, f"chunk_{k:06d}.npz")
        if os.path.lexists(path):
            os.remove(path)
    try:
        store = a.store = ChunkStore(chunks, sweep_tools.manifest(a, _manifest(config)), resume=a.resume,
                                     index=scenarios.index, block=min(a.chunk_size, len(scenarios)))
    except DamagedChunks as e:
        ks = ",".join(str(k) for k in e.blocks)
        print(error_line(PROG, e).replace("remove them and resume; only they are computed "
                                          "again", "")
              + f"recompute only them with: {PROG} --out {out} --resume --redo-chunks {ks}",
              file=sys.stderr)
        return 2
    except StoreError as e:
        print(error_line(PROG, e), file=sys.stderr)
        return 2
    if not a.resume:  # what --resume alone reads back
        write_json(os.path.join(chunks, OPTIONS_FILE),
                   {k: v for k, v in vars(a).items()
                    if k not in _OWN_OPTIONS and k not in ("redo", "lock", "store")})
    resumed = store.done
    if float(dist.onset_max) >= a.t_final:
        print(f"{PROG}: note: fault onsets up to {float(dist.onset_max):g} s reach past "
              f"--t-final {a.t_final:g} s; those faults never start", file=sys.stderr)
    if a.t_final <= 5.0:
        print(f"{PROG}: note: --t-final {a.t_final:g} s is not longer than the 5 s window of "
              f"the 'last' metrics (rms_error_last, lam_error_last, success): they cover the "
              f"whole run, transient included", file=sys.stderr)
    gf = _gains_file(a.gains)
    if gf is not None and gf["goals_met"] is False:
        print(f"{PROG}: warning: gains file {a.gains} says its tuning did not meet its goals "
              f"(goals_met false)", file=sys.stderr)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ShortSweepWarning)  # the note above says it
            _interrupt.check("while sampling the scenarios")
            res = run_sweep(scenarios, controller, t_final=a.t_final, dt=a.dt,
                            chunk_size=a.chunk_size, progress=not a.quiet, dtype=a.dtype,
                            store=store, should_stop=_interrupt.requested)
    except (SweepInterrupted, Interrupted) as e:
        n_done = sum(len(store.read_index(k)) for k in store.have)
        e = SweepInterrupted(n_done, a.n) if isinstance(e, Interrupted) else e
        write_json(os.path.join(out, "summary.json"),
                   {"partial": True, "done": e.done, "n": e.n, "chunks_done": store.done,
                    "config": config, "outputs": [os.path.relpath(f, out) for f in store.files()],
                    "timing": {"wall_s": time.perf_counter() - t0}})
        print(("" if a.quiet else "\n") + f"{PROG}: interrupted: {e.done} of {e.n} scenarios "
              f"done and kept in {out}/{CHUNKS}; continue with: {PROG} --out {out} --resume",
              file=sys.stderr)
        return 130
    t_swept = time.perf_counter()
    _interrupt.check(f"after the sweep (its {a.n} scenarios are in {out}/{CHUNKS}; --resume "
                     f"writes the tables)")
    if a.shard_spec is not None:  # a shard: its table; 'merge' writes the sweep's outputs
        return sweep_tools.finish_shard(a, res, config, t0, store)
    if not a.no_csv:
        res.write_csv(os.path.join(out, "scenarios.csv"))
    if not a.no_npz:
        write_npz(os.path.join(out, "scenarios.npz"), res.columns(), compressed=False)
    t_written = time.perf_counter()
    signoff = sweep_tools.write_signoff(out, res, config, a.requirements, a.confidence,
                                        figures=not a.no_figures)
    figures = {}
    if not a.no_figures:
        save_figure(figure_histograms(res), os.path.join(out, "histograms.png"))
        figures["histograms"] = "histograms.png"
    _interrupt.check(f"after writing scenarios.csv (--resume writes the rest)")
    worst = res.worst(a.worst, a.worst_key)
    worst_info = []
    if len(worst):
        worst_info, fig = _worst_cases(a, res, controller, worst, figure=not a.no_figures)
        if fig is not None:
            save_figure(fig, os.path.join(out, "worst.png"))
            figures["worst"] = "worst.png"
    grid = None
    if a.grid:
        grid, fig = _envelope(a, gains)
        if fig is not None:
            save_figure(fig, os.path.join(out, "envelope.png"))
            figures["envelope"] = "envelope.png"
    config = {**res.config, **{k: v for k, v in config.items() if k != "chunk_size"}}
    outputs = ["scenarios.csv", "scenarios.npz", "summary.json", *figures.values()] + \
        (["worst_trajectories.npz"] if len(worst) else []) + (["envelope.npz"] if grid else []) + \
        [os.path.relpath(f, out) for f in store.files()]
    outputs = sweep_tools.outputs(a, outputs, signoff)
    summary = {"partial": False, "config": config, "summary": res.summary(),
               "resumed_chunks": resumed, "outputs": outputs,
               "timing": {**res.timing, "wall_s": time.perf_counter() - t0,
                          "write_s": t_written - t_swept},
               "worst": {"key": a.worst_key, "cases": worst_info}, "figures": figures}
    if grid is not None:
        summary["envelope"] = grid
    summary["signoff"] = signoff["signoff"]
    write_json(os.path.join(out, "summary.json"), summary)
    _print_summary(res, worst, a.worst_key)
    sweep_tools.print_lines(signoff)
    print(f"wrote {out}/" + ", ".join(f for f in outputs if not f.startswith(CHUNKS)))
    return 0


if __name__ == "__main__":
    sys.exit(run_main(PROG, main))
