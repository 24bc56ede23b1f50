"""``python -m spacejax.paper``: reproduce Section 5 of Lei & Chen (the tool lives in
:mod:`spacejax.cli.paper`; its names stay importable from here)."""

import sys

from .cli.paper import *  # noqa: F401,F403
from .cli.paper import PROG, main
from .cli.common import run_main

if __name__ == "__main__":
    sys.exit(run_main(PROG, main))
