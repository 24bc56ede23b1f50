"""``python -m spacejax``: list the command-line tools and where the documentation is."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

from . import __version__

PROG = "spacejax"

COMMANDS = (
    ("python -m spacejax.paper --out DIR", "spacejax.paper",
     "reproduce Section 5 (cases 5.1, 5.2): Figures 2-7 analogues and a metrics table"),
    ("python -m spacejax.sweep --out DIR", "spacejax.sweep",
     "Monte-Carlo fault sweep of a controller: scenarios.csv, summary.json, figures"),
    ("python -m spacejax.sweep reliability --require EXPR --out DIR", "spacejax.sweep",
     "rare failure probabilities (cross-entropy importance sampling, subset simulation, FORM)"),
    ("python -m tuning.optimize --out DIR", "tuning.optimize",
     "constrained SMFTC gain tuning (CMA-ES): tuned_gains.json, report.md, figures"),
    ("python -m tuning.robustness --gains FILE", "tuning.robustness",
     "re-check tuned gains on scenario distributions the tuner never saw"),
    ("python -m tuning.gradcheck --at paper", "tuning.gradcheck",
     "gradient estimators of the true-sign objective against finite differences"),
    ("python -m benchmarks.run --profile quick", "benchmarks.run",
     "throughput, NumPy / C baselines, gradient and compile benchmarks (source checkout)"),
    ("python -m benchmarks.scale --out DIR", "benchmarks.scale",
     "wall time and peak memory of the sweep CLI at 10^4 .. 10^6 scenarios (source checkout)"),
    ("python -m benchmarks.table_formats SWEEP_DIR", "benchmarks.table_formats",
     "CSV against Parquet for a sweep's per-scenario table: size, write and load times"),
    ("python -m benchmarks.reliability_validation --brute DIR", "benchmarks.reliability_validation",
     "rare-failure probability estimators against a brute-force Monte-Carlo sweep"),
    ("python -m benchmarks.derivative_cost --out FILE", "benchmarks.derivative_cost",
     "cost of one gradient per estimator (tanh, smoothing, reverse): compile, run, memory"),
    ("python -m benchmarks.equal_wallclock --out FILE", "benchmarks.equal_wallclock",
     "the tuner's search methods on equal wall-clock time, ten seeds, one held-out set"),
)

DOCS = (
    ("README.md", "overview and set-up"),
    ("docs/README.md", "index of the guides"),
    ("examples/quickstart.ipynb", "a guided tour: simulate, plot, vmap, gradients"),
    ("docs/api.md", "every public name, with shapes, units and examples"),
    ("docs/model.md", "the dynamics, assumptions and the paper's misprints"),
    ("docs/controllers.md", "SMFTC and CTC, projection, smoothing, discretisation"),
    ("docs/paper_reproduction.md", "python -m spacejax.paper and its results"),
    ("docs/sweeps.md", "python -m spacejax.sweep and spacejax.sweep"),
    ("docs/scaling.md", "several devices and hosts"),
    ("docs/tuning.md", "python -m tuning.optimize and the tuning package"),
    ("docs/reliability.md", "python -m spacejax.sweep reliability: rare failure probabilities"),
    ("docs/integrity.md", "what the tools guarantee about their outputs, and the tests"),
    ("docs/performance.md", "throughput, the XLA setting and how the rollout got there"),
    ("benchmarks/results/README.md", "the stored benchmark reports and which document cites each"),
)
_CHECKOUT = Path(__file__).resolve().parent.parent  # the repository, for an editable install


def _available(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except ImportError:  # the parent package is missing
        return False


def _docs():
    """The documentation files; in a source checkout only those that exist."""
    if not (_CHECKOUT / "docs").is_dir():
        return DOCS
    return tuple(d for d in DOCS if (_CHECKOUT / d[0]).exists())


def usage() -> str:
    width = max(len(c) for c, _, _ in COMMANDS)
    lines = [f"spacejax {__version__}: free-floating space robot with actuator faults, SMFTC "
             "and CTC, in JAX.", "", "commands (each takes --help):"]
    for cmd, module, what in COMMANDS:
        note = "" if _available(module) else " [not in this installation]"
        lines.append(f"  {cmd:<{width}}  {what}{note}")
    docs = _docs()
    dwidth = max(len(p) for p, _ in docs)
    lines += ["", "documentation (paths in the source repository):"]
    lines += [f"  {path:<{dwidth}}  {what}" for path, what in docs]
    lines += ["", "Python: import spacejax as sj; help(sj.simulate)"]
    return "\n".join(lines)


def main(argv=None) -> int:
    """Print the commands and documentation; returns the exit status (2 for unknown arguments)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] not in ("-h", "--help"):
        print(f"{PROG}: error: unknown argument {argv[0]!r} (python -m {PROG} takes none; "
              f"the commands are listed by python -m {PROG})", file=sys.stderr)
        return 2
    print(usage())
    return 0


if __name__ == "__main__":
    sys.exit(main())
