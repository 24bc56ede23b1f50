"""Files: the one JSON convention, atomic writers and SMFTC gains files.

JSON convention (:func:`to_jsonable`): numpy scalars and arrays become numbers and lists,
tuples become lists, and the non-finite floats, which JSON has no literal for, become the
strings ``"inf"``, ``"-inf"`` and ``"nan"`` (so that "never" (inf) and "not applicable"
(nan) stay apart); :func:`from_jsonable` turns those strings back into floats. Files are
strict JSON (``allow_nan=False``).

Writers replace their target atomically (a temporary file in the same directory, then
``os.replace``): a reader never sees half a file, and an interrupted run leaves the old one.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import json
import math
import os
import tempfile
import time

import numpy as np

from .controllers import SMFTCGains

__all__ = ["to_jsonable", "from_jsonable", "write_json", "write_csv", "write_csv_columns",
           "write_npz", "sha256_file", "DirLock", "LockedError",
           "atomic_write", "load_gains", "gains_dict"]

_NONFINITE = {"inf": math.inf, "-inf": -math.inf, "nan": math.nan}


def to_jsonable(x):
    """A copy of ``x`` that ``json.dump(..., allow_nan=False)`` accepts (see module doc)."""
    if isinstance(x, dict):
        return {str(k): to_jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return to_jsonable(x.tolist())
    if isinstance(x, np.generic):
        return to_jsonable(x.item())
    if isinstance(x, float) and not math.isfinite(x):
        return "nan" if math.isnan(x) else ("inf" if x > 0 else "-inf")
    return x


def from_jsonable(x):
    """Inverse of :func:`to_jsonable` for the non-finite floats."""
    if isinstance(x, dict):
        return {k: from_jsonable(v) for k, v in x.items()}
    if isinstance(x, list):
        return [from_jsonable(v) for v in x]
    if isinstance(x, str) and x in _NONFINITE:
        return _NONFINITE[x]
    return x


def atomic_write(path, write, *, suffix: str = "") -> None:
    """Call ``write(tmp_path)`` on a temporary file next to ``path``, then move it onto
    ``path`` (``suffix``: the temporary name's ending, e.g. ".npz" for numpy)."""
    path = os.fspath(path)
    fd, tmp = tempfile.mkstemp(prefix=os.path.basename(path) + ".", suffix=".tmp" + suffix,
                               dir=os.path.dirname(path) or ".")
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600: give the user's umask
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def sha256_file(path, *, block: int = 1 << 20) -> str:
    """Hex SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(block):
            h.update(chunk)
    return h.hexdigest()


class LockedError(RuntimeError):
    """Another live process holds the folder's lock."""


class DirLock:
    """One writer per folder: an exclusive ``flock`` on ``DIR/.spacejax.lock``, which holds
    the owner's pid, command and start time. The kernel drops the lock when its process
    ends, however it ends, so a stale file never blocks a new run (it is simply taken
    over). :meth:`acquire` raises :class:`LockedError` naming the holder."""

    NAME = ".spacejax.lock"
    #: locks this process holds: realpath -> [fd, holders] (re-entrant within a process: a
    #: library user may open a folder's store twice; two processes never share one)
    _held: dict = {}

    def __init__(self, directory, what: str = ""):
        self.dir = os.fspath(directory)
        self.path = os.path.join(self.dir, self.NAME)
        self.what = what
        self._fd = None

    def acquire(self) -> "DirLock":
        import fcntl

        os.makedirs(self.dir, exist_ok=True)
        key = os.path.realpath(self.path)
        if key in DirLock._held:
            DirLock._held[key][1] += 1
            self._fd, self._key = DirLock._held[key][0], key
            return self
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            try:
                with open(self.path) as fh:
                    holder = fh.read().strip() or "unknown"
            except OSError:
                holder = "unknown"
            raise LockedError(f"in use by another run ({holder}); wait for it to end or "
                              f"choose another folder") from None
        os.ftruncate(fd, 0)
        os.write(fd, f"pid {os.getpid()}, {self.what or 'spacejax'}, started "
                     f"{time.strftime('%Y-%m-%d %H:%M:%S')}".encode())
        self._fd, self._key = fd, key
        DirLock._held[key] = [fd, 1]
        return self

    def release(self) -> None:
        if self._fd is not None:
            entry = DirLock._held.get(self._key)
            if entry is not None:
                entry[1] -= 1
                if entry[1] <= 0:
                    del DirLock._held[self._key]
                    os.close(self._fd)  # closing drops the flock; the file may stay
            self._fd = None

    def __enter__(self):
        return self.acquire()

    def __exit__(self, *exc):
        self.release()
        return False


def write_json(path, obj, *, indent: int = 2) -> None:
    """``obj`` as strict JSON (:func:`to_jsonable`), written atomically."""
    text = json.dumps(to_jsonable(obj), indent=indent, allow_nan=False) + "\n"

    def write(tmp):
        with open(tmp, "w") as fh:
            fh.write(text)

    atomic_write(path, write)


def write_csv(path, rows: list[dict]) -> None:
    """Rows of dicts (the keys of the first row) as CSV with a header: the text of
    :func:`write_csv_columns` of their columns, written atomically."""
    names = list(rows[0]) if rows else []
    write_csv_columns(path, {k: [r[k] for r in rows] for k in names})


def write_csv_columns(path, columns: dict, *, block: int = 20000) -> None:
    """Columns (equal-length arrays or lists) as CSV with a header, floats with full
    precision (``repr``: 'inf', 'nan'), written ``block`` rows at a time (memory ~ block,
    not the row count), atomically."""
    names = list(columns)
    n = len(next(iter(columns.values()))) if names else 0

    def cell(v):
        return repr(v) if isinstance(v, float) else v

    def write(tmp):
        with open(tmp, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(names)
            for lo in range(0, n, block):
                cols = [np.asarray(columns[k][lo:lo + block]).tolist() for k in names]
                w.writerows([cell(v) for v in row] for row in zip(*cols))

    atomic_write(path, write)


def write_npz(path, arrays: dict, *, compressed: bool = True) -> None:
    """A dict of arrays as .npz, written atomically."""
    save = np.savez_compressed if compressed else np.savez
    atomic_write(path, lambda tmp: save(tmp, **arrays), suffix=".npz")


def gains_dict(gains: SMFTCGains) -> dict:
    """The SMFTCGains fields as plain floats (the "gains" object of a gains file)."""
    return {f.name: float(np.asarray(getattr(gains, f.name)))
            for f in dataclasses.fields(SMFTCGains)}


#: gains shipped with the tuner (``tuning/shipped/NAME.json``), loadable by name
SHIPPED_GAINS = ("default",)


def resolve_gains(path) -> str:
    """The file of a shipped name (``"default"``: the tuner's documented default run, in
    the ``tuning`` package installed with spacejax) unless a file of that name exists
    here; otherwise the path itself."""
    if path is None or not isinstance(path, (str, os.PathLike)):
        raise ValueError(f"gains = {path!r} is invalid: must be a file path or one of "
                         f"{', '.join(SHIPPED_GAINS)}")
    if isinstance(path, str) and path in SHIPPED_GAINS and not os.path.exists(path):
        try:
            from importlib.resources import files

            return str(files("tuning") / "shipped" / f"{path}.json")
        except ModuleNotFoundError:
            raise ValueError(f"gains {path!r}: the shipped gains come with the tuning "
                             f"package, which is not installed") from None
    return os.fspath(path)


def read_gains_document(path):
    """The parsed JSON of a gains file or shipped name; ValueError naming the file if it
    cannot be read or parsed."""
    path = resolve_gains(path)
    try:
        with open(path) as fh:
            return json.load(fh)
    except OSError as e:
        raise ValueError(f"gains file {path!s}: cannot read ({e.strerror})") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"gains file {path!s}: not valid JSON ({e.msg} at line "
                         f"{e.lineno})") from None


def load_gains(path) -> SMFTCGains:
    """SMFTCGains from a JSON file (the fields at the top level or under a "gains" key;
    other keys, e.g. a tuner's history, are ignored), or from a shipped name ("default",
    see :func:`resolve_gains`)."""
    path = resolve_gains(path)
    data = read_gains_document(path)
    if isinstance(data, dict) and data.get("goals_met") is False:  # a tuner's file (tuning.report)
        import warnings

        missed = data.get("goals_missed")
        where = "; ".join(f"{k}: {', '.join(map(str, v))}" for k, v in missed.items()) \
            if isinstance(missed, dict) and missed else "see its report"
        warnings.warn(f"gains file {path!s}: the tuning run that wrote it missed its goals "
                      f"({where}); goals_met is false", UserWarning, stacklevel=2)
    if isinstance(data, dict) and isinstance(data.get("gains"), dict):
        data = data["gains"]
    names = [f.name for f in dataclasses.fields(SMFTCGains)]
    if not isinstance(data, dict):
        raise ValueError(f"gains file {path!s}: must hold a JSON object with {', '.join(names)}")
    missing = [n for n in names if n not in data]
    if missing:
        raise ValueError(f"gains file {path!s}: missing {', '.join(missing)} (expected the "
                         f"SMFTCGains fields at the top level or under \"gains\")")
    vals = {}
    for n in names:
        v = data[n]
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ValueError(f"gains file {path!s}: {n} = {v!r} is invalid: must be a number")
        vals[n] = float(v)
    try:
        return SMFTCGains(**vals)
    except ValueError as e:  # name the file, keep the field and the rule
        raise ValueError(f"gains file {path!s}: {e}") from None
