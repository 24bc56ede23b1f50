"""Validation of spacejax.reliability against brute-force Monte Carlo (docs/reliability.md).

    python -m benchmarks.reliability_validation --brute runs/brute6 --out benchmarks/results/reliability_validation.json

``--brute`` is the folder of a plain sweep of the same distribution and horizon, e.g.

    python -m spacejax.sweep --out runs/brute6 --n 1000000 --t-final 6 --onset-min 1 \\
        --onset-max 3 --worst 0 --chunk-size 4096

(its chunks are read, so an interrupted sweep counts what it finished). For every case
(requirement) and method, the estimator runs ``--seeds`` times with ``--budget`` rollouts;
the JSON holds the brute-force count with its exact 95 % interval, every estimate with its
interval, the spread and the coverage of the estimator's own intervals, and plain Monte
Carlo at the default method's median runs (the brute force cut into disjoint batches).
``--methods cross-entropy --keep OLD.json`` re-runs the default only and keeps the other methods'
runs from an earlier output. ``--brute-c FOLDER`` adds case C (the shipped gains' success
rule on the sweep's default distribution, 30 s), whose brute force is a sweep of
``--gains default``; ``--cases C`` runs it alone.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import sys
import time

import numpy as np

CASES = ("max_tau<=560", "rms_post<=0.45")
DIST = dict(onset_min=1.0, onset_max=3.0)
T_FINAL = 6.0
#: case C: the shipped gains' success rule on the sweep's default distribution (both
#: requirements, failing when either fails), the brute force of ``--brute-c``
CASE_C = "status==ok; rms_last<0.01"
SETUPS = {case: {"dist": DIST, "t_final": T_FINAL, "gains": None} for case in CASES}
SETUPS[CASE_C] = {"dist": {}, "t_final": 30.0, "gains": "default"}


def brute_force(folder: str, cases, indicators: dict | None = None) -> dict:
    """Per case: n, failures, P and the exact 95 % Clopper-Pearson interval of the sweep's
    chunks in ``folder`` (several sweeps of other ``--seed``: folders joined by commas);
    ``indicators`` (if given) gets each case's failure flags, in the sweeps' scenario
    order."""
    from spacejax.metrics import Metrics
    from spacejax.requirements import margin_of_metrics, parse_requirement
    from spacejax.signoff import clopper_pearson_upper

    out = {}
    parts = []
    for one in folder.split(","):
        files = sorted(glob.glob(os.path.join(one, "chunks", "chunk_*.npz")))
        if not files:
            raise SystemExit(f"--brute {one}: no chunks/chunk_*.npz there")
        for f in files:
            with np.load(f) as z:
                parts.append(Metrics(**{k: z[k] for k in Metrics._fields}))
    m = Metrics(*[np.concatenate([getattr(p, k) for p in parts]) for k in Metrics._fields])
    n = len(m.status)
    for text in cases:
        fails = np.zeros(n, bool)
        for part in text.split(";"):  # several requirements: failing when any fails
            r = parse_requirement(part.strip())
            margin = margin_of_metrics(r, m, np)
            fails |= np.asarray(margin < 0 if r.op in ("<=", ">=") else margin <= 0)
        if indicators is not None:
            indicators[text] = fails
        k = int(np.sum(fails))
        lo = 0.0 if k == 0 else 1 - clopper_pearson_upper(n - k, n, 0.975)
        out[text] = {"n": n, "failures": k, "p": k / n, "interval": [lo, clopper_pearson_upper(
            k, n, 0.975)]}
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.reliability_validation")
    p.add_argument("--brute", required=True,
                   help="folder of a plain sweep (several, of other --seed: joined by commas)")
    p.add_argument("--brute-c", metavar="FOLDER",
                   help="the brute force of case C (a sweep of --gains default on the "
                        "default distribution, 30 s): runs case C too")
    p.add_argument("--cases", default=None,
                   help="which cases to run, by letter: A, B, C (default: A,B, and C with "
                        "--brute-c)")
    p.add_argument("--out", required=True)
    p.add_argument("--budget", type=int, default=10_000)
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--methods", default="cross-entropy,subset,form-is")
    p.add_argument("--seeds-other", type=int, default=3,
                   help="seeds for the methods after the first")
    p.add_argument("--first-seed", type=int, default=0,
                   help="the seeds are first-seed, first-seed + 1, ...")
    p.add_argument("--summary-only", action="store_true",
                   help="re-read --brute and re-summarise the runs already in --out")
    p.add_argument("--keep", metavar="JSON",
                   help="keep the runs of this earlier output that are not re-run (other "
                        "methods, other seeds): e.g. the importance-sampling methods, or "
                        "seeds 0-9 when adding 10-19")
    a = p.parse_args(argv)
    bad = None
    if a.budget < 1:
        bad = f"--budget {a.budget} is invalid: must be a positive number of rollouts"
    elif a.seeds < 1:
        bad = f"--seeds {a.seeds} is invalid: at least 1 seed for the first method"
    elif a.first_seed < 0:
        bad = f"--first-seed {a.first_seed} is invalid: must be >= 0"
    elif a.seeds_other < 0:
        bad = f"--seeds-other {a.seeds_other} is invalid: 0 or more seeds"
    elif a.keep and not os.path.isfile(a.keep):
        bad = f"--keep {a.keep} is invalid: no such file (an earlier --out of this script)"
    letters = (a.cases or ("A,B,C" if a.brute_c else "A,B")).split(",")
    if bad is None and not set(letters) <= {"A", "B", "C"}:
        bad = f"--cases {a.cases} is invalid: letters among A, B, C joined by commas"
    elif bad is None and "C" in letters and not a.brute_c:
        bad = "--cases C needs --brute-c FOLDER (its brute force)"
    if bad:
        print(f"{p.prog}: {bad}", file=sys.stderr)
        return 2
    flags: dict = {}
    if a.summary_only:
        with open(a.out) as fh:
            doc = json.load(fh)
        doc["brute_force"] = brute_force(a.brute, CASES, flags)
        if a.brute_c:
            doc["brute_force"].update(brute_force(a.brute_c, [CASE_C], flags))
        doc = summarise(doc, flags)
        with open(a.out, "w") as fh:
            json.dump(doc, fh, indent=1)
        for row in doc["table"]:
            print(json.dumps(row))
        for row in doc["table_seeds_0_9"]:
            print("seeds 0-9:", json.dumps(row))
        print(json.dumps(doc["plain_mc_equal_runs"]))
        return 0
    import jax

    jax.config.update("jax_enable_x64", True)
    import spacejax as sj
    from spacejax.io import load_gains, read_gains_document
    from spacejax.reliability import failure_probability
    from spacejax.sweep import make_controller

    cases = [{"A": CASES[0], "B": CASES[1], "C": CASE_C}[x] for x in letters]
    methods = a.methods.split(",")
    planned = {(c, m, a.first_seed + s) for c in cases for i, m in enumerate(methods)
               for s in range(a.seeds if i == 0 else a.seeds_other)}
    kept = []
    if a.keep:
        with open(a.keep) as fh:
            kept = [r for r in json.load(fh)["runs"]
                    if (r["case"], r["method"], r["seed"]) not in planned]
    doc = {"t_final": T_FINAL, "distribution": DIST, "budget": a.budget,
           "setups": SETUPS, "brute_force": brute_force(a.brute, CASES, flags),
           "runs": list(kept)}
    if a.brute_c:
        doc["brute_force"].update(brute_force(a.brute_c, [CASE_C], flags))
    for case in cases:
        setup = SETUPS[case]
        dist = sj.ScenarioDistribution(**setup["dist"])
        if setup["gains"] is None:
            ctrl = "smftc"
        else:  # the gains file's projection bounds, as the sweep's --gains applies them
            lb = (read_gains_document(setup["gains"]).get("controller") or {}).get("lam_bounds")
            ctrl = make_controller("smftc", load_gains(setup["gains"]), lam_bounds=lb)
        reqs = [x.strip() for x in case.split(";")]
        for mi, method in enumerate(methods):
            for seed in range(a.first_seed, a.first_seed + (a.seeds if mi == 0
                                                             else a.seeds_other)):
                t0 = time.perf_counter()
                r = failure_probability(reqs, dist, ctrl, method=method, budget=a.budget,
                                        t_final=setup["t_final"], seed=seed)
                row = {"case": case, "method": method, "seed": seed, "estimate": r.estimate,
                       "interval": list(r.interval), "rel_std_error": r.rel_std_error,
                       "runs": r.runs, "n_failures": r.n_failures, "wall_s":
                       time.perf_counter() - t0, "message": r.message}
                row["method_used"] = r.method  # "cross-entropy, then subset" where it switched
                if r.method == "cross-entropy":
                    d = r.design[0]
                    row.update(levels=len(d["levels"]), reached=d["reached"],
                               n_eff=d["n_eff"], q=d["q"])
                if r.method == "cross-entropy, then subset":
                    row["cross_entropy_levels"] = r.design[0]["cross_entropy_levels"]
                if r.method in ("subset", "cross-entropy, then subset"):
                    d = r.design[0]
                    row.update(levels=d["levels"], samples_per_level=d["samples_per_level"],
                               ancestors=d["ancestors"], rel_std_error_au_beck=(
                                   d["std_error_au_beck"] / r.estimate if r.estimate > 0
                                   else None))
                doc["runs"].append(row)
                print(json.dumps(row), file=sys.stderr, flush=True)
                with open(a.out, "w") as fh:
                    json.dump(summarise(doc, flags), fh, indent=1)
    return 0


def plain_mc_at(flags: dict, runs: int) -> dict:
    """Plain Monte Carlo at ``runs`` runs, measured: the brute-force scenarios cut into
    disjoint batches of ``runs`` (in the sweep's order); per case the relative spread
    (std / P over the batches) and the share of batches that saw no failure."""
    out = {}
    for case, f in flags.items():
        nb = len(f) // runs
        est = f[:nb * runs].reshape(nb, runs).mean(axis=1)
        p = f.mean()
        out[case] = {"runs": int(runs), "batches": int(nb),
                     "rel_spread": float(est.std(ddof=1) / p) if p > 0 else None,
                     "no_failure_share": float(np.mean(est == 0))}
    return out


def summarise(doc: dict, flags: dict | None = None) -> dict:
    """Per case and method: median, (min, max), spread (sample std / P_brute), median
    relative SE, coverage of the brute-force probability by the estimator's intervals, and
    the share of estimates inside the brute-force interval; ``table`` over every seed run,
    ``table_seeds_0_9`` over seeds 0-9 only (the issue's ten)."""
    doc = {**doc, "table": _table(doc, doc["runs"]),
           "table_seeds_0_9": _table(doc, [r for r in doc["runs"] if r["seed"] < 10])}
    from spacejax.reliability import DEFAULT_METHOD

    first = [r for r in doc["runs"] if r["method"] == DEFAULT_METHOD]
    if flags and first:
        doc["plain_mc_equal_runs"] = plain_mc_at(flags, int(np.median([r["runs"] for r in first])))
    return doc


def _table(doc: dict, runs: list) -> list:
    table = []
    keys = sorted({(r["case"], r["method"]) for r in runs})
    for case, method in keys:
        rows = [r for r in runs if r["case"] == case and r["method"] == method]
        est = np.array([r["estimate"] for r in rows])
        bf = doc["brute_force"][case]
        cover = np.mean([r["interval"][0] <= bf["p"] <= r["interval"][1] for r in rows])
        inside = np.mean([bf["interval"][0] <= r["estimate"] <= bf["interval"][1] for r in rows])
        table.append({"case": case, "method": method, "seeds": len(rows),
                      "median": float(np.median(est)), "min": float(est.min()),
                      "max": float(est.max()),
                      "median_rel_se": float(np.median([r["rel_std_error"] for r in rows])),
                      "spread": float(est.std(ddof=1) / bf["p"]) if len(rows) > 1 else None,
                      "median_runs": float(np.median([r["runs"] for r in rows])),
                      "coverage": float(cover), "inside_brute_interval": float(inside),
                      "median_wall_s": float(np.median([r["wall_s"] for r in rows]))})
        ab = [r for r in rows if r.get("rel_std_error_au_beck") is not None]
        if ab:  # the same runs with the former interval: est +- 1.96 se, Au & Beck's se
            table[-1].update(
                median_rel_se_au_beck=float(np.median([r["rel_std_error_au_beck"] for r in ab])),
                coverage_au_beck_normal=float(np.mean([
                    abs(r["estimate"] - bf["p"]) <= 1.959963984540054 * r[
                        "rel_std_error_au_beck"] * r["estimate"] for r in ab])),
                median_ancestors=float(np.median([r["ancestors"] for r in ab])))
    return table


if __name__ == "__main__":
    sys.exit(main())
