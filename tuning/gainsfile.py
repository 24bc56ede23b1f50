"""Gains files: ``tuned_gains.json`` written by the tuner, and the shipped ones.

``load_gains("default")`` is the result of the documented default run, shipped in the
package (``tuning/shipped/default.json``, with its held-out table inside); any other argument
is a path.
"""

from __future__ import annotations

import spacejax as sj

from spacejax.io import SHIPPED_GAINS as SHIPPED
from spacejax.io import read_gains_document
from spacejax.io import resolve_gains as gains_path


def load_document(name_or_path) -> dict:
    """The whole JSON object of a gains file or shipped name."""
    data = read_gains_document(name_or_path)
    if not isinstance(data, dict):
        raise ValueError(f"gains file {gains_path(name_or_path)!s}: must hold a JSON object")
    return data


def load_gains(name_or_path) -> sj.SMFTCGains:
    """SMFTCGains of a shipped name ("default") or of a gains file (fields under "gains" or
    at the top level)."""
    return sj.load_gains(gains_path(name_or_path))


def load_controller(name_or_path, *, sign="hard", **kw) -> sj.SMFTC:
    """The SMFTC of a gains file with the lam_hat projection it was tuned with and the true
    sign by default; ``kw`` (v0, lam_hat0, ...) are passed to :func:`spacejax.smftc`."""
    gains = load_gains(name_or_path)
    c = load_document(name_or_path).get("controller", {})
    lb = c.get("lam_bounds", (0.1, 2.0)) if isinstance(c, dict) else (0.1, 2.0)
    opts = {"lam_bounds": None if lb is None else tuple(lb)}
    opts.update(kw)
    return sj.smftc(gains, sign=sign, **opts)


__all__ = ["load_gains", "load_controller", "load_document", "gains_path", "SHIPPED"]
