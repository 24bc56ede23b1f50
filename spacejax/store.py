"""Streamed sweep results: one verified file per finished block, a manifest, resume.

A :class:`ChunkStore` is a folder (``<out>/chunks``) that :func:`spacejax.run_sweep` fills
as the blocks finish:

* ``chunk_000000.npz`` ... : the :class:`~spacejax.Metrics` of one block (its real
  scenarios only), each written atomically (a reader or a resumed run never sees half a
  file). Beside the metrics every chunk holds ``_index`` (the scenario indices of its
  rows), ``_sweep`` (the id of the sweep it belongs to: a hash of the manifest) and
  ``_digest`` (SHA-256 of all its arrays' names, dtypes, shapes and bytes);
* ``manifest.json``: what the chunks are the results *of* (the sweep's settings: scenario
  count, chunk size, horizon, step, dtype, controller and distribution as given by the
  caller), written before the first chunk;
* ``.spacejax.lock``: held (``flock``) while a process writes the store: a second writer
  is refused at once, naming the first (:class:`spacejax.io.DirLock`).

Opening a store with ``resume=True`` checks that the manifest describes the same sweep and
verifies every chunk on disk: its digest, its sweep id, its row count and its scenario
indices (when the store knows them: ``index`` and ``block``). A chunk that fails is
refused by name (:class:`DamagedChunks`, with the list of damaged blocks): remove those
files and resume, and only they are computed again. Missing blocks (any subset) are
computed on resume. Because every block runs through the same single-device program
(:mod:`spacejax.blocks`), the merged result of an interrupted and resumed sweep equals that
of an uninterrupted one, bit for bit.
"""

from __future__ import annotations

import hashlib
import json
import os
import re

import numpy as np

from .io import DirLock, LockedError, atomic_write, to_jsonable, write_json
from .metrics import Metrics

MANIFEST = "manifest.json"
#: version of the chunk file layout (part of the manifest: older stores are not resumed)
STORE_FORMAT = 2
_CHUNK = re.compile(r"^chunk_(\d{6})\.npz$")
_TMP = re.compile(r"^chunk_\d{6}\.npz\..*\.tmp\.npz$")
_META = ("_index", "_sweep", "_digest")


class StoreError(ValueError):
    """A store that cannot be used (names the file and says what to do)."""


class DamagedChunks(StoreError):
    """Chunks that fail verification; ``blocks`` lists their numbers, ``reasons`` why."""

    def __init__(self, directory, reasons: dict):
        self.dir, self.reasons = directory, dict(sorted(reasons.items()))
        self.blocks = list(self.reasons)
        what = "; ".join(f"chunk_{k:06d}.npz {r}" for k, r in list(self.reasons.items())[:5])
        more = f" (and {len(self.blocks) - 5} more)" if len(self.blocks) > 5 else ""
        super().__init__(f"{directory}: {len(self.blocks)} damaged chunk file(s): {what}{more}: "
                         f"remove them and resume; only they are computed again")


def sweep_id(manifest: dict) -> str:
    """Short id of a sweep: SHA-256 of its canonical manifest JSON (16 hex digits)."""
    text = json.dumps(to_jsonable(manifest), sort_keys=True, allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _digest(arrays: dict) -> str:
    h = hashlib.sha256()
    for name in sorted(arrays):
        if name == "_digest":
            continue
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


class ChunkStore:
    """Per-block result files of one sweep in ``directory``.

    Args:
      directory: the folder (created if missing).
      manifest: JSON-able description of the sweep; a resumed store must have the same.
      resume: continue the chunks on disk (else the folder must hold no chunks).
      index: the sweep's scenario indices, in order (optional): block ``k`` then must hold
        ``index[k * block:(k + 1) * block]``, checked on resume.
      block: scenarios per chunk (with ``index``).
      lock: hold the folder's lock while the store is open (default True).
    """

    def __init__(self, directory, manifest: dict, *, resume: bool = False, index=None,
                 block: int | None = None, lock: bool = True):
        self.dir = str(directory)
        self.manifest = to_jsonable({**manifest, "store_format": STORE_FORMAT})
        self.id = sweep_id(self.manifest)
        self.index = None if index is None else np.asarray(index)
        self.block = None if block is None else int(block)
        os.makedirs(self.dir, exist_ok=True)
        self._lock = None
        if lock:
            try:
                self._lock = DirLock(self.dir, "a spacejax sweep").acquire()
            except LockedError as e:
                raise StoreError(f"{self.dir}: {e}") from None
        try:
            self._open(resume)
        except BaseException:
            self.close()
            raise

    def _open(self, resume: bool) -> None:
        path = os.path.join(self.dir, MANIFEST)
        for f in os.listdir(self.dir):  # temporary files of a write that was cut short
            if _TMP.match(f):
                os.remove(os.path.join(self.dir, f))
        found = self._chunk_ids()
        if resume:
            try:
                with open(path) as fh:
                    old = json.load(fh)
            except FileNotFoundError:
                raise StoreError(f"{path} is missing: nothing to resume (run without "
                                 f"--resume)") from None
            except (OSError, ValueError) as e:
                raise StoreError(f"{path} is unreadable ({e}): remove {self.dir} and run "
                                 f"again without --resume") from None
            if old != self.manifest:
                diff = sorted(k for k in set(old) | set(self.manifest)
                              if old.get(k) != self.manifest.get(k)) if isinstance(old, dict) \
                    else ["all"]
                raise StoreError(f"{path} describes another sweep (differs in: "
                                 f"{', '.join(diff)}): resume with the same options, or run "
                                 f"without --resume")
        elif found:
            raise StoreError(f"{self.dir} already holds {len(found)} chunk files: use "
                             f"--resume to continue them or --force to start again")
        else:
            write_json(path, self.manifest)
        bad = {}
        for k in found:
            reason = self._problem(k)
            if reason:
                bad[k] = reason
        if bad:
            raise DamagedChunks(self.dir, bad)
        self.have = set(found)

    # -- bookkeeping ----------------------------------------------------------------------
    def _chunk_ids(self) -> list[int]:
        ids = [int(m.group(1)) for f in os.listdir(self.dir) if (m := _CHUNK.match(f))]
        return sorted(ids)

    @property
    def done(self) -> int:
        """Number of blocks on disk (not necessarily a prefix: see :meth:`missing`)."""
        return len(self.have)

    def missing(self, n_blocks: int) -> list[int]:
        """Blocks 0 .. n_blocks - 1 that are not on disk, in order."""
        return [k for k in range(n_blocks) if k not in self.have]

    def path(self, k: int) -> str:
        return os.path.join(self.dir, f"chunk_{k:06d}.npz")

    def expected_index(self, k: int):
        if self.index is None or self.block is None:
            return None
        return self.index[k * self.block:(k + 1) * self.block]

    # -- files ----------------------------------------------------------------------------
    def write(self, k: int, metrics: Metrics, index=None) -> None:
        """Block ``k``'s metrics (and its scenario indices), atomically, with the sweep id
        and a digest."""
        arrays = {name: np.asarray(v) for name, v in metrics._asdict().items()}
        if index is None:
            index = self.expected_index(k)
        if index is None:
            index = np.full(len(arrays["status"]), -1, np.int64)
        arrays["_index"] = np.asarray(index, np.int64)
        arrays["_sweep"] = np.asarray(self.id)
        arrays["_digest"] = np.asarray(_digest(arrays))
        atomic_write(self.path(k), lambda tmp: np.savez(tmp, **arrays), suffix=".npz")
        self.have.add(int(k))

    def _load(self, k: int) -> dict:
        with np.load(self.path(k), allow_pickle=False) as z:
            return {name: z[name] for name in z.files}

    def _problem(self, k: int) -> str | None:
        """Why block ``k``'s file cannot be used, or None."""
        try:
            arrays = self._load(k)
        except Exception as e:  # noqa: BLE001 - any unreadable file
            return f"is unreadable ({type(e).__name__})"
        missing = [f for f in (*Metrics._fields, *_META) if f not in arrays]
        if missing:
            return f"lacks {', '.join(missing[:3])}{'...' if len(missing) > 3 else ''}"
        if str(arrays["_digest"]) != _digest(arrays):
            return "fails its checksum (its content was changed after it was written)"
        if str(arrays["_sweep"]) != self.id:
            return f"belongs to another sweep (id {arrays['_sweep']}, this one {self.id})"
        rows = {len(arrays[f]) for f in (*Metrics._fields, "_index")}
        if len(rows) != 1:
            return f"has fields of different lengths {sorted(rows)}"
        want = self.expected_index(k)
        if want is not None:
            if len(want) == 0:
                return "is beyond the sweep's last block"
            if len(arrays["_index"]) != len(want):
                return f"has {len(arrays['_index'])} rows, expected {len(want)}"
            if not np.array_equal(arrays["_index"], want):
                return (f"holds scenarios {int(arrays['_index'][0])}.. where "
                        f"{int(want[0])}.. were expected")
        return None

    def read(self, k: int) -> Metrics:
        """Block ``k``'s metrics (verified: :class:`DamagedChunks` if it fails)."""
        reason = self._problem(k)
        if reason:
            raise DamagedChunks(self.dir, {k: reason})
        arrays = self._load(k)
        return Metrics(**{name: arrays[name] for name in Metrics._fields})

    def read_index(self, k: int) -> np.ndarray:
        return self._load(k)["_index"]

    def files(self) -> list[str]:
        """Paths of the manifest and every chunk written so far."""
        return [os.path.join(self.dir, MANIFEST)] + [self.path(k) for k in sorted(self.have)]

    def close(self) -> None:
        """Release the folder's lock (also released when the process ends)."""
        if self._lock is not None:
            self._lock.release()
            self._lock = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


__all__ = ["ChunkStore", "StoreError", "DamagedChunks", "MANIFEST", "STORE_FORMAT", "sweep_id"]
