"""Sign-off parts of ``python -m spacejax.sweep`` (issue 24), kept out of cli/sweep.py:

* the sweep options ``--require``, ``--confidence``, ``--shard I/N``, ``--no-csv``,
  ``--no-npz``, ``--no-figures`` (:func:`add_arguments`, :func:`check_args`) and what the
  sweep writes with them: ``scenarios.parquet``, the requirements / percentile bounds /
  failure drivers in summary.json, ``report.md``, ``failures.csv``, ``drivers.png``
  (:func:`write_signoff`);
* a shard's outputs (:func:`finish_shard`);
* the subcommands ``plan``, ``rerun`` and ``merge`` (:func:`subcommand`).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

import numpy as np

from .common import Parser, UsageError, check_out, error_line, remove_outputs

PROG = "python -m spacejax.sweep"
SUBCOMMANDS = ("plan", "rerun", "merge")
#: files the sign-off adds to --out (cli.sweep's --force removes them too)
OUTPUTS = ("scenarios.parquet", "report.md", "failures.csv", "drivers.png", "rerun")
#: sweep settings kept in the Parquet metadata: those that determine every result bit
TABLE_SETTINGS = ("n", "seed", "controller", "t_final", "dt", "dtype", "cpu_codegen",
                  "cpu_vectors", "gains", "lam_bounds", "distribution")
_RESULT_SETTINGS = ("window", "lam_band", "bounds", "success_tol")


# --------------------------------------------------------------------------- sweep options


class _AppendOver(argparse.Action):
    """append, but the first use replaces the default (e.g. the saved options of a
    --resume) instead of extending it."""

    def __call__(self, parser, namespace, values, option_string=None):
        items = getattr(namespace, self.dest, None)
        items = [] if items is None or items is self.default else list(items)
        setattr(namespace, self.dest, items + [values])


def add_arguments(p) -> None:
    """The sign-off options of the sweep parser."""
    g = p.add_argument_group("sign-off (docs/sweeps.md, Sign-off)")
    g.add_argument("--require", action=_AppendOver, default=None, metavar="EXPR",
                   help="requirement METRIC OP VALUE over the per-scenario metrics, e.g. "
                        "max_tau<=300, rms_post<=0.05, status==ok (repeatable; default: "
                        "the success rule status==ok and rms_last<0.01)")
    g.add_argument("--confidence", default="0.95",
                   help="confidence of the one-sided Clopper-Pearson lower bounds and the "
                        "percentile bounds, in (0, 1) (default 0.95)")
    g.add_argument("--shard", default=None, metavar="I/N",
                   help="compute only task I of N (0 <= I < N) of this sweep: its "
                        "deterministic slice of the same scenarios, in its own --out; "
                        "combine with 'merge'")
    same = "(scenarios.parquet has the same columns)"
    for flag, text in (("--no-csv", f"do not write scenarios.csv {same}"),
                       ("--no-npz", f"do not write scenarios.npz {same}"),
                       ("--no-figures", "do not draw the PNG figures (histograms, drivers, "
                                        "worst case, envelope), e.g. for batch runs; the "
                                        "tables, trajectories, summary and report are "
                                        "written as usual")):
        g.add_argument(flag, action="store_true", help=text)


def parse_shard(text) -> tuple[int, int] | None:
    """``"I/N"`` -> (I, N) with 0 <= I < N; UsageError naming --shard otherwise."""
    if text is None:
        return None
    parts = str(text).split("/")
    try:
        i, n = (int(s) for s in parts)
        if len(parts) != 2:
            raise ValueError
    except ValueError:
        raise UsageError(f"--shard {text!r} is invalid: must be I/N with integers "
                         f"0 <= I < N, e.g. 0/4") from None
    if n < 1 or not 0 <= i < n:
        raise UsageError(f"--shard {text!r} is invalid: must be I/N with 0 <= I < N "
                         f"(N >= 1), e.g. 0/4")
    return i, n


def shard_range(i: int, count: int, n: int) -> tuple[int, int]:
    """Scenarios [start, stop) of shard i of count over n scenarios."""
    return i * n // count, (i + 1) * n // count


def check_args(a) -> None:
    """Validate the sign-off options (before anything is written): sets a.requirements,
    a.confidence (float) and a.shard_spec."""
    from ..metrics import SUCCESS_TOL
    from ..requirements import default_requirements, parse_requirements
    from ..signoff import check_confidence

    try:
        a.confidence = check_confidence(a.confidence, "--confidence")
    except ValueError as e:
        raise UsageError(str(e)) from None
    try:  # kept as canonical texts: the options stay JSON (the sweep saves them for --resume)
        a.requirements = [r.text for r in (parse_requirements(a.require) if a.require
                                           else default_requirements(SUCCESS_TOL))]
    except ValueError as e:
        raise UsageError(f"--require: {e}") from None
    a.shard_spec = parse_shard(a.shard)
    if a.shard_spec is not None:
        i, count = a.shard_spec
        if count > a.n:
            raise UsageError(f"--shard {a.shard} is invalid: N = {count} is more than the "
                             f"--n {a.n} scenarios")
        if getattr(a, "grid", False):
            raise UsageError("--grid does not apply to a --shard run (give it to a whole "
                             "sweep)")


def sample(a, dist):
    """The scenarios this run computes: all of them, or the shard's slice (scenario i is
    drawn from fold_in(seed, i) either way)."""
    from ..scenarios import sample_scenarios

    if a.shard_spec is None:
        return sample_scenarios(a.seed, a.n, dist)
    lo, hi = shard_range(*a.shard_spec, a.n)
    return sample_scenarios(a.seed, hi - lo, dist, start=lo)


def shard_info(a) -> dict | None:
    if a.shard_spec is None:
        return None
    i, count = a.shard_spec
    lo, hi = shard_range(i, count, a.n)
    return {"index": i, "count": count, "start": lo, "stop": hi}


def manifest(a, m: dict) -> dict:
    """The chunk store's manifest, with the shard for a shard run."""
    info = shard_info(a)
    return m if info is None else {**m, "shard": info}


def table_settings(config: dict, res_config: dict) -> dict:
    """The settings kept in scenarios.parquet (equal for a whole run and its shards)."""
    from .. import __version__
    import jax

    s = {k: config.get(k) for k in TABLE_SETTINGS}
    s.update({k: res_config[k] for k in _RESULT_SETTINGS if k in res_config})
    s["spacejax"] = config.get("spacejax", __version__)  # a merge keeps the shards'
    s["jax"] = config.get("jax", jax.__version__)
    return s


# --------------------------------------------------------------------------- sign-off


def _fmt(x, unit=""):
    if x is None:
        return "n/a"
    if isinstance(x, float) and math.isinf(x):
        return "inf"
    return f"{x:.4g}" + (f" {unit}" if unit and unit not in ("-", "1") else "")


def signoff(res, requirements, confidence) -> tuple[dict, dict]:
    """(JSON-able sign-off section, arrays): requirements with bounds, percentile bounds and
    failure drivers of a SweepResult."""
    from ..drivers import failure_drivers
    from ..signoff import requirement_table

    cols = res.columns()
    t = requirement_table(cols, requirements, confidence)
    arrays = t.pop("arrays")
    passed = {"all": arrays["passed_all"], **{k: v[0] for k, v in arrays.items()
                                               if k != "passed_all"}}
    margins = {k: v[1] for k, v in arrays.items() if k != "passed_all"}
    drivers = failure_drivers(cols, requirements, passed, margins)
    t["drivers"] = drivers
    return t, {"cols": cols, "passed": passed, "margins": margins}


def _plot_requirement(requirements, arrays):
    """The requirement whose margin the drivers figure shows: the numeric one failing most
    (the first numeric one if none fails; the first if all are status)."""
    numeric = [r for r in requirements if r.metric != "status"]
    if not numeric:
        return requirements[0]
    return max(numeric, key=lambda r: (int((~arrays["passed"][r.text]).sum()),
                                       -numeric.index(r)))


def write_signoff(out, res, config, requirements, confidence, *, csv_written=True,
                  figures=True) -> dict:
    """scenarios.parquet, report.md, failures.csv and (with ``figures``) drivers.png in
    ``out``; returns {"signoff": section, "files": [...], "lines": printed lines}."""
    from ..drivers import dispersed_inputs, figure_drivers
    from ..plots import save_figure
    from ..table import write_failures, write_table

    from ..requirements import parse_requirements

    requirements = parse_requirements([str(r) for r in requirements])
    settings = table_settings(config, res.config)
    section, arrays = signoff(res, requirements, confidence)
    cols = arrays["cols"]
    write_table(os.path.join(out, "scenarios.parquet"), cols, settings)
    failed_by = {r.text: ~arrays["passed"][r.text] for r in requirements}
    n_fail = write_failures(os.path.join(out, "failures.csv"), cols, failed_by,
                            dispersed_inputs(cols))
    files = ["scenarios.parquet", "failures.csv", "report.md"]
    if figures and section["drivers"]["ranking"]:
        req = _plot_requirement(requirements, arrays)
        fig = figure_drivers(cols, section["drivers"], req, arrays["margins"][req.text],
                             arrays["passed"]["all"])
        save_figure(fig, os.path.join(out, "drivers.png"))
        section["drivers"]["figure"] = {"file": "drivers.png", "margin_of": req.text}
        files.append("drivers.png")
    section["failures"] = {"file": "failures.csv", "n": n_fail}
    with open(os.path.join(out, "report.md"), "w") as fh:
        fh.write(report_md(section, settings, res.summary()))
    return {"signoff": section, "files": files, "lines": summary_lines(section)}


def outputs(a, outputs: list, so: dict) -> list:
    """The sweep's list of written files with the sign-off's (and without the tables that
    --no-csv / --no-npz skipped)."""
    skip = {"scenarios.csv"} if a.no_csv else set()
    skip |= {"scenarios.npz"} if a.no_npz else set()
    return [f for f in outputs if f not in skip] + so["files"]


def print_lines(so: dict, out=None) -> None:
    for line in so["lines"]:
        print(line, file=sys.stdout if out is None else out)


def summary_lines(s: dict) -> list[str]:
    c = s["confidence"]
    pc = f"{100 * c:g} %"
    lines = [f"requirements (one-sided Clopper-Pearson lower bound at {pc} confidence):"]
    for r in s["requirements"] + [dict(s["all"], unit="-")]:
        name = r["requirement"] if r is not s["all"] else f"all ({r['requirement']})"
        lines.append(f"  {name}: {r['n_pass']}/{r['n']} pass ({100 * r['rate']:.2f} %), "
                     f">= {100 * r['lower_bound']:.3f} % at {pc}")
    lines.append(f"percentiles with order-statistic bounds at {pc} (diverged = inf):")
    for key, d in s["percentiles"].items():
        parts = []
        for p in (50, 90, 95, 99):
            b = d.get(f"p{p}")
            if b:
                parts.append(f"p{p} {_fmt(b['estimate'])} [{_fmt(b['lower'])}, {_fmt(b['upper'])}]")
        lines.append(f"  {key} [{d['unit']}]: " + "  ".join(parts))
    lines.append(s["drivers"]["sentence"])
    return lines


def report_md(s: dict, settings: dict, summary: dict) -> str:
    """The Markdown report of a sweep's sign-off section."""
    c = s["confidence"]
    pc = f"{100 * c:g} %"
    L = ["# Monte-Carlo sign-off report", "",
         f"{settings.get('n')} scenarios, seed {settings.get('seed')}, controller "
         f"{settings.get('controller')}, horizon {settings.get('t_final')} s at dt "
         f"{settings.get('dt')} s, {settings.get('dtype')}; spacejax {settings.get('spacejax')}, "
         f"JAX {settings.get('jax')}. The settings, distribution and gains are in "
         f"`summary.json` and in the metadata of `scenarios.parquet`.", "",
         f"Status counts: {summary.get('status_counts')}.", "",
         "## Requirements", "",
         f"Pass rate and its one-sided Clopper-Pearson (exact binomial) lower bound at "
         f"{pc} confidence: the requirement is met in at least that share of the "
         f"distribution's cases, at that confidence.", "",
         "| requirement | unit | pass | fail | rate | lower bound |", "|---|---|---|---|---|---|"]
    for r in s["requirements"]:
        L.append(f"| `{r['requirement']}` | {r['unit']} | {r['n_pass']} | {r['n_fail']} | "
                 f"{100 * r['rate']:.3f} % | {100 * r['lower_bound']:.3f} % |")
    a = s["all"]
    L.append(f"| **all together** | | {a['n_pass']} | {a['n_fail']} | {100 * a['rate']:.3f} % | "
             f"{100 * a['lower_bound']:.3f} % |")
    from ..signoff import runs_needed

    L += ["", "Runs needed to show a reliability at this confidence with 0 failures: "
          + ", ".join(f"{p} -> {runs_needed(p, c, 0)}" for p in (0.99, 0.9973, 0.999))
          + f" (`{PROG} plan --reliability P --confidence {c:g} [--failures K]`).", "",
          "## Percentiles", "",
          f"Sample percentile x_(ceil(q n)) and distribution-free (order-statistic) bounds: "
          f"the true percentile is >= `lower` with probability >= {pc}, and <= `upper` "
          f"likewise (each one-sided). A diverged scenario counts as +inf; n/a: too few runs "
          f"for that bound.", "",
          "| metric | unit | percentile | estimate | lower | upper | ranks (of n) |",
          "|---|---|---|---|---|---|---|"]
    for key, dd in s["percentiles"].items():
        for p in (50, 90, 95, 99):
            b = dd.get(f"p{p}")
            if not b:
                continue
            L.append(f"| {key} | {dd['unit']} | p{p} | {_fmt(b['estimate'])} | {_fmt(b['lower'])} | "
                     f"{_fmt(b['upper'])} | {b['lower_rank']}, {b['upper_rank']} ({b['n']}) |")
    dr = s["drivers"]
    L += ["", "## Failure drivers", "", dr["sentence"], ""]
    if dr["ranking"]:
        reqs = [r["requirement"] for r in s["requirements"]]
        L += ["Spearman rank correlation of each dispersed input with failing (any "
              "requirement) and with each requirement's margin (> 0 passes); failure rate in "
              "the input's lowest and highest decile.", "",
              "| input | unit | rho failing | " + " | ".join(f"rho margin `{r}`" for r in reqs)
              + " | fail rate lowest decile | highest decile |",
              "|---|---|---|" + "---|" * len(reqs) + "---|---|"]
        for name in dr["ranking"]:
            x = dr["inputs"][name]
            rf = x["rho_failed"]
            rates = x["deciles"]["rate"]
            L.append(f"| {name} | {x['unit']} | {'n/a' if rf is None else f'{rf:+.3f}'} | "
                     + " | ".join(_rho(x["rho_margin"][r]) for r in reqs)
                     + f" | {100 * rates[0]:.1f} % | {100 * rates[-1]:.1f} % |")
        if "figure" in dr:
            L += ["", f"![drivers](drivers.png)", "",
                  f"`drivers.png`: each input against the margin of "
                  f"`{dr['figure']['margin_of']}`, failures in red."]
    f = s.get("failures", {})
    L += ["", "## Failures", "",
          f"{f.get('n', 0)} scenarios fail at least one requirement: `failures.csv` (index, "
          f"inputs, the requirements failed). Re-run any of them from this folder alone: "
          f"`{PROG} rerun OUT --idx I,J [--trajectory]`.", ""]
    return "\n".join(L)


def _rho(v):
    return "n/a" if v is None or v != v else f"{v:+.3f}"


# --------------------------------------------------------------------------- shards


def finish_shard(a, res, config, t0, store) -> int:
    """A shard's outputs: scenarios.parquet (its rows, the shard in the metadata) and
    summary.json; the sweep's other outputs come from 'merge'."""
    from ..io import write_json
    from ..table import write_table

    out = a.out
    info = shard_info(a)
    write_table(os.path.join(out, "scenarios.parquet"), res.columns(),
                table_settings(config, res.config), shard=info)
    write_json(os.path.join(out, "summary.json"), {
        "partial": False, "shard": info, "config": config,
        "requirements": list(a.requirements), "confidence": a.confidence,
        "outputs": ["scenarios.parquet", "summary.json"]
        + [os.path.relpath(f, out) for f in store.files()],
        "timing": {**res.timing, "wall_s": time.perf_counter() - t0}})
    print(f"shard {info['index']}/{info['count']}: scenarios {info['start']} .. "
          f"{info['stop'] - 1} done ({res.timing['scenarios_per_s']:.1f} scenarios/s); wrote "
          f"{out}/scenarios.parquet, summary.json; combine the shards with: {PROG} merge OUT "
          f"SHARD_DIR...")
    return 0


# --------------------------------------------------------------------------- subcommands


def subcommand(argv) -> int:
    """``plan``, ``rerun`` or ``merge``: exit status (2 with one line for bad input)."""
    name, rest = argv[0], list(argv[1:])
    try:
        return {"plan": _plan, "rerun": _rerun, "merge": _merge}[name](rest)
    except ValueError as e:  # UsageError, TableError included
        print(error_line(f"{PROG} {name}", e), file=sys.stderr)
        return 2
    except SystemExit as e:  # --help
        return int(e.code or 0) if not isinstance(e.code, str) else 2


def _plan(argv) -> int:
    from ..signoff import check_confidence, clopper_pearson_lower, runs_needed

    p = Parser(prog=f"{PROG} plan", description="Runs needed to show a reliability at a "
               "confidence (one-sided Clopper-Pearson) with at most K failures.")
    p.add_argument("--reliability", required=True, help="pass rate to show, in (0, 1)")
    p.add_argument("--confidence", default="0.95", help="in (0, 1) (default 0.95)")
    p.add_argument("--failures", type=int, default=0, help="failures allowed (default 0)")
    a = p.parse_args(argv)
    r = check_confidence(a.reliability, "--reliability")
    c = check_confidence(a.confidence, "--confidence")
    if a.failures < 0:
        raise UsageError(f"--failures {a.failures} is invalid: must be >= 0")
    n = runs_needed(r, c, a.failures)
    lb = clopper_pearson_lower(n - a.failures, n, c)
    print(f"{n} runs: with at most {a.failures} failure(s) among {n} runs the pass rate is "
          f">= {r:g} at {100 * c:g} % confidence (one-sided Clopper-Pearson; lower bound "
          f"{lb:.7f} with {a.failures} failure(s); {n - 1} runs would give "
          f"{clopper_pearson_lower(n - 1 - a.failures, n - 1, c):.7f})")
    print(n)
    return 0


def parse_indices(text: str) -> list[int]:
    """``"17,203,10-12"`` -> [17, 203, 10, 11, 12]; UsageError naming --idx otherwise."""
    out = []
    for part in str(text).split(","):
        part = part.strip()
        try:
            if "-" in part[1:]:
                lo, hi = (int(x) for x in part.split("-", 1))
                if hi < lo:
                    raise ValueError
                out.extend(range(lo, hi + 1))
            else:
                out.append(int(part))
        except ValueError:
            raise UsageError(f"--idx {text!r} is invalid: must be scenario indices I,J or "
                             f"ranges I-J, e.g. 17,203") from None
    if any(i < 0 for i in out):
        raise UsageError(f"--idx {text!r} is invalid: indices are >= 0")
    return out


def _controller_of(settings):
    from ..controllers import SMFTCGains
    from ..sweep import make_controller

    g = settings.get("gains")
    gains = None if g is None else SMFTCGains(**{k: float(v) for k, v in g.items()})
    lb = settings.get("lam_bounds")
    name = settings["controller"]
    return make_controller(name, gains if name != "ctc" else None,
                           lam_bounds=None if (lb is None or name != "smftc") else tuple(lb))


def _rerun(argv) -> int:
    from ..table import read_table, scenarios_from_columns

    p = Parser(prog=f"{PROG} rerun", description="Re-simulate scenarios of a sweep by index "
               "from its output folder alone (scenarios.parquet); their metrics equal the "
               "sweep's bit for bit.")
    p.add_argument("out", help="the sweep's --out (or a shard's)")
    p.add_argument("--idx", required=True, help="scenario indices, e.g. 17,203 or 10-12")
    p.add_argument("--trajectory", action="store_true",
                   help="also write each full trajectory (npz) and a figure")
    p.add_argument("--to", default=None, help="where to write (default OUT/rerun)")
    p.add_argument("--force", action="store_true", help="overwrite an earlier rerun there")
    a = p.parse_args(argv)
    idx = parse_indices(a.idx)
    cols, meta = read_table(os.path.join(a.out, "scenarios.parquet"))
    settings = meta["sweep"]
    index = np.asarray(cols["index"])
    pos = {int(v): k for k, v in enumerate(index)}
    n = int(settings["n"])
    beyond = [i for i in idx if i >= n]
    if beyond:
        raise UsageError(f"--idx {a.idx!r}: {', '.join(map(str, beyond[:5]))} beyond the "
                         f"sweep's {n} scenarios (0 .. {n - 1})")
    absent = [i for i in idx if i not in pos]
    if absent:
        raise UsageError(f"--idx {a.idx!r}: {', '.join(map(str, absent[:5]))} not in "
                         f"{a.out}/scenarios.parquet (a shard holding {index.min()} .. "
                         f"{index.max()})")
    dest = a.to or os.path.join(a.out, "rerun")
    check_out(dest, force=a.force, resume=False)
    from .. import xla

    notes = xla.configure(small_loops=True, reproducible=settings["cpu_codegen"] != "fma allowed",
                          wide_vectors=True)
    import jax

    jax.config.update("jax_enable_x64", True)
    from ..io import write_json, write_npz
    from ..metrics import STATUS_NAMES, Metrics
    from ..rollout import n_steps_for
    from ..sweep import resimulate

    rows = [pos[i] for i in idx]
    sc = scenarios_from_columns({k: np.asarray(v)[rows] for k, v in cols.items()})
    n_steps = n_steps_for(settings["t_final"], settings["dt"])
    dec = max(d for d in range(1, 21) if n_steps % d == 0)
    trajs = resimulate(sc, np.arange(len(rows)), _controller_of(settings),
                       t_final=settings["t_final"], dt=settings["dt"], decimate=dec,
                       dtype=settings["dtype"], window=settings.get("window"),
                       lam_band=settings.get("lam_band", 0.1),
                       bounds=tuple(settings.get("bounds", (math.pi, 100.0, 1e6))))
    from ..requirements import PER_JOINT

    report, npz, all_equal = [], {}, True
    for i, r, tr in zip(idx, rows, trajs):
        diff = []
        for f, v in zip(Metrics._fields, tr.metrics):
            stored = (np.stack([cols[f"{f}_1"][r], cols[f"{f}_2"][r]]) if f in PER_JOINT
                      else np.asarray(cols[f][r]))
            v = np.asarray(v)
            if v.dtype != stored.dtype or not np.array_equal(v, stored, equal_nan=True):
                diff.append(f)
        all_equal &= not diff
        entry = {"index": i, "status": STATUS_NAMES[int(tr.status)],
                 "t_fail": float(tr.t_fail), "metrics_equal": not diff, "differs_in": diff,
                 "metrics": {f: np.asarray(v) for f, v in zip(Metrics._fields, tr.metrics)}}
        report.append(entry)
        rms = np.max(np.asarray(tr.metrics.rms_error_post))
        tau = np.max(np.asarray(tr.metrics.max_tau))
        print(f"#{i}: status {entry['status']}, rms_post {rms:.4g} rad, max_tau {tau:.4g} N m; "
              f"metrics equal to the sweep's bit for bit: "
              f"{'yes' if not diff else 'NO (' + ', '.join(diff) + ')'}")
        if a.trajectory:
            for f in ("t", "q", "qd", "tau", "S", "lam", "lam_hat", "e"):
                npz[f"{i}_{f}"] = np.asarray(getattr(tr, f))
    write_json(os.path.join(dest, "rerun.json"),
               {"from": os.path.abspath(a.out), "settings": settings, "cpu": notes,
                "cases": report, "all_equal": bool(all_equal)})
    written = ["rerun.json"]
    if a.trajectory:
        from ..plots import figure_worst, save_figure

        write_npz(os.path.join(dest, "trajectories.npz"), npz)
        written.append("trajectories.npz")
        for i, r, tr in zip(idx, rows, trajs):
            fig = figure_worst(tr, sc.get(rows.index(r)), f"scenario #{i} re-simulated")
            save_figure(fig, os.path.join(dest, f"scenario_{i}.png"))
            written.append(f"scenario_{i}.png")
    if notes.get("wide_vectors") != settings.get("cpu_vectors"):
        print(f"{PROG} rerun: note: this CPU's vector setting ({notes.get('wide_vectors')}) "
              f"differs from the sweep's ({settings.get('cpu_vectors')})", file=sys.stderr)
    print(f"wrote {dest}/" + ", ".join(written))
    return 0 if all_equal else 1


def _read_shard(d):
    from ..table import TableError, read_table

    path = os.path.join(d, "scenarios.parquet")
    if not os.path.isfile(path):
        if os.path.isdir(os.path.join(d, "chunks")):
            raise UsageError(f"shard {d} is not finished (no scenarios.parquet): continue it "
                             f"with --resume")
        raise UsageError(f"{d} is not a shard's output folder (no scenarios.parquet)")
    try:
        cols, meta = read_table(path)
    except TableError as e:
        raise UsageError(str(e)) from None
    if meta.get("shard") is None:
        raise UsageError(f"{path} is a whole sweep, not a shard")
    doc = {}
    try:
        with open(os.path.join(d, "summary.json")) as fh:
            doc = json.load(fh)
    except (OSError, ValueError):
        pass
    return cols, meta, doc


def _merge(argv) -> int:
    from ..metrics import SUCCESS_TOL
    from ..requirements import default_requirements, parse_requirements
    from ..signoff import check_confidence
    from ..table import result_from_table

    p = Parser(prog=f"{PROG} merge", description="Combine the shards of one sweep (--shard "
               "I/N runs) into the outputs of one uninterrupted run.")
    p.add_argument("out", help="output directory")
    p.add_argument("shards", nargs="+", help="the shards' --out folders")
    p.add_argument("--require", action="append", default=None, metavar="EXPR",
                   help="requirements (default: those the shards were run with)")
    p.add_argument("--confidence", default=None, help="default: the shards'")
    p.add_argument("--force", action="store_true")
    p.add_argument("--no-csv", action="store_true")
    p.add_argument("--no-npz", action="store_true")
    p.add_argument("--no-figures", action="store_true", help="as the sweep's --no-figures")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--worst", type=int, default=0,
                   help="worst cases to re-simulate, as the sweep's --worst (default 0)")
    p.add_argument("--worst-key", default="rms_error_post",
                   help="metric ranking the worst cases (default rms_error_post)")
    a = p.parse_args(argv)
    from ..metrics import Metrics

    if a.worst < 0:
        raise UsageError(f"--worst {a.worst} is invalid: must be >= 0")
    if a.worst_key not in Metrics._fields:
        raise UsageError(f"--worst-key {a.worst_key!r} is invalid: must be one of "
                         f"{', '.join(Metrics._fields)}")
    t0 = time.perf_counter()
    parts = {}
    first = None
    for d in a.shards:
        cols, meta, doc = _read_shard(d)
        sh = meta["shard"]
        if first is None:
            first = (d, meta, doc)
        elif meta["sweep"] != first[1]["sweep"] or sh["count"] != first[1]["shard"]["count"]:
            s0, s1 = first[1]["sweep"], meta["sweep"]
            diff = sorted(k for k in set(s0) | set(s1) if s0.get(k) != s1.get(k))
            if sh["count"] != first[1]["shard"]["count"]:
                diff.append("shard count")
            raise UsageError(f"shard {d} is from another sweep than {first[0]} (differs in: "
                             f"{', '.join(diff)})")
        k = sh["index"]
        if k in parts:
            raise UsageError(f"shard {k}/{sh['count']} is given twice: {parts[k][0]} and {d}")
        index = np.asarray(cols["index"])
        if not np.array_equal(index, np.arange(sh["start"], sh["stop"])):
            raise UsageError(f"shard {d} does not hold scenarios {sh['start']} .. "
                             f"{sh['stop'] - 1} in order")
        parts[k] = (d, cols, meta, doc)
    count = first[1]["shard"]["count"]
    missing = [k for k in range(count) if k not in parts]
    if missing:
        raise UsageError(f"missing shard(s) {', '.join(f'{k}/{count}' for k in missing)} of "
                         f"the sweep in {first[0]}")
    doc = first[2]
    reqs_text = a.require or doc.get("requirements")
    try:
        reqs = (parse_requirements(reqs_text) if reqs_text
                else default_requirements(SUCCESS_TOL))
    except ValueError as e:
        raise UsageError(f"--require: {e}") from None
    conf = check_confidence(a.confidence if a.confidence is not None
                            else doc.get("confidence", 0.95), "--confidence")
    check_out(a.out, force=a.force, resume=False)
    if a.force:
        from .sweep import OUTPUTS as SWEEP_OUTPUTS

        remove_outputs(a.out, SWEEP_OUTPUTS)
    names = list(parts[0][1])
    cols = {k: np.concatenate([parts[i][1][k] for i in range(count)]) for k in names}
    meta = dict(first[1], shard=None)
    res = result_from_table(cols, meta)
    return _write_merged(a, res, meta, doc, reqs, conf, t0, [parts[i][0] for i in range(count)])


def _write_merged(a, res, meta, doc, reqs, conf, t0, shard_dirs) -> int:
    import matplotlib

    matplotlib.use("Agg")
    from ..io import write_npz, write_json
    from ..plots import figure_histograms, save_figure

    out = a.out
    t_w = time.perf_counter()
    files = []
    if not a.no_csv:
        res.write_csv(os.path.join(out, "scenarios.csv"))
        files.append("scenarios.csv")
    if not a.no_npz:
        write_npz(os.path.join(out, "scenarios.npz"), res.columns(), compressed=False)
        files.append("scenarios.npz")
    config = {k: v for k, v in (doc.get("config") or {}).items()}
    config.update(meta["sweep"])
    so = write_signoff(out, res, config, reqs, conf, figures=not a.no_figures)
    t_written = time.perf_counter()
    files += so["files"]
    figures = {"drivers": "drivers.png"} if "drivers.png" in so["files"] else {}
    if not a.no_figures:
        save_figure(figure_histograms(res), os.path.join(out, "histograms.png"))
        files.append("histograms.png")
        figures = {"histograms": "histograms.png", **figures}
    files.append("summary.json")
    worst = res.worst(a.worst, a.worst_key)
    worst_info = []
    if len(worst):  # as the sweep does (cli.sweep._worst_cases), with the sweep's CPU code
        from types import SimpleNamespace

        from .. import xla
        from .sweep import _worst_cases

        s = meta["sweep"]
        xla.configure(small_loops=True, reproducible=s["cpu_codegen"] != "fma allowed",
                      wide_vectors=True)
        import jax

        jax.config.update("jax_enable_x64", True)
        ns = SimpleNamespace(t_final=s["t_final"], dt=s["dt"], dtype=s["dtype"], out=out,
                             worst_key=a.worst_key)
        worst_info, fig = _worst_cases(ns, res, _controller_of(s), worst,
                                       figure=not a.no_figures)
        if fig is not None:
            save_figure(fig, os.path.join(out, "worst.png"))
            figures["worst"] = "worst.png"
            files.append("worst.png")
        files.append("worst_trajectories.npz")
    write_json(os.path.join(out, "summary.json"), {
        "partial": False, "merged_from": [os.path.abspath(d) for d in shard_dirs],
        "config": {k: v for k, v in config.items() if k not in ("chunk_size",)},
        "summary": res.summary(), "signoff": so["signoff"], "outputs": files,
        "worst": {"key": a.worst_key, "cases": worst_info}, "figures": figures,
        "timing": {"wall_s": time.perf_counter() - t0, "write_s": t_written - t_w}})
    s = res.summary()
    print(f"merged {len(shard_dirs)} shards: {s['n']} scenarios, success {s['n_success']}/"
          f"{s['n']} ({100 * s['success_rate']:.1f} %), status {s['status_counts']}")
    for line in so["lines"]:
        print(line)
    print(f"wrote {out}/" + ", ".join(files))
    return 0
