"""``python -m tuning.optimize``: the tuning CLI (:mod:`tuning.cli`).

Kept as the documented entry point; the pieces live in :mod:`tuning.config` (settings),
:mod:`tuning.tuner` (the run), :mod:`tuning.search` (methods), :mod:`tuning.report`
(validation and outputs) and :mod:`tuning.gains` (gains files).
"""

import sys

from .cli import main

if __name__ == "__main__":
    sys.exit(main())
