"""Streamed sweep results: one file per finished block, a manifest, resume.

A :class:`ChunkStore` is a folder (``<out>/chunks``) that :func:`spacejax.run_sweep` fills
as the blocks finish, in order:

* ``chunk_000000.npz`` ... : the :class:`~spacejax.Metrics` of one block (its real
  scenarios only), each written atomically (a reader or a resumed run never sees half a
  file);
* ``manifest.json``: what the chunks are the results *of* (the sweep's settings: scenario
  count, chunk size, horizon, step, dtype, controller and distribution as given by the
  caller), written before the first chunk.

Opening a store with ``resume=True`` checks that the manifest describes the same sweep and
that the chunks on disk are a readable prefix 0 .. k-1, and the sweep goes on from block k.
Because every block runs through the same single-device program (:mod:`spacejax.blocks`),
the merged result of an interrupted and resumed sweep equals that of an uninterrupted one,
bit for bit.
"""

from __future__ import annotations

import json
import os
import re

import numpy as np

from .io import atomic_write, to_jsonable, write_json
from .metrics import Metrics

MANIFEST = "manifest.json"
_CHUNK = re.compile(r"^chunk_(\d{6})\.npz$")


class StoreError(ValueError):
    """A store that cannot be used (names the file and says what to do)."""


class ChunkStore:
    """Per-block result files of one sweep in ``directory``.

    Args:
      directory: the folder (created if missing).
      manifest: JSON-able description of the sweep; a resumed store must have the same.
      resume: continue the chunks on disk (else the folder must hold no chunks).
    """

    def __init__(self, directory, manifest: dict, *, resume: bool = False):
        self.dir = str(directory)
        self.manifest = to_jsonable(manifest)
        os.makedirs(self.dir, exist_ok=True)
        path = os.path.join(self.dir, MANIFEST)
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
                              if old.get(k) != self.manifest.get(k))
                raise StoreError(f"{path} describes another sweep (differs in: "
                                 f"{', '.join(diff)}): resume with the same options, or run "
                                 f"without --resume")
        elif found:
            raise StoreError(f"{self.dir} already holds {len(found)} chunk files: use "
                             f"--resume to continue them or --force to start again")
        else:
            write_json(path, self.manifest)
        if found != list(range(len(found))):
            raise StoreError(f"{self.dir}: the chunk files are not 0 .. {len(found) - 1} "
                             f"(found {found[:5]}...): remove the folder and run again")
        self.done = len(found)
        for k in range(self.done):  # a chunk that cannot be read is not done
            try:
                self.read(k)
            except Exception as e:  # noqa: BLE001 - any unreadable file
                raise StoreError(f"{self.path(k)} is unreadable ({type(e).__name__}): remove "
                                 f"it and the chunks after it, then --resume") from None

    def _chunk_ids(self) -> list[int]:
        ids = [int(m.group(1)) for f in os.listdir(self.dir) if (m := _CHUNK.match(f))]
        return sorted(ids)

    def path(self, k: int) -> str:
        return os.path.join(self.dir, f"chunk_{k:06d}.npz")

    def write(self, k: int, metrics: Metrics) -> None:
        """Block ``k``'s metrics, atomically."""
        arrays = {name: np.asarray(v) for name, v in metrics._asdict().items()}
        atomic_write(self.path(k), lambda tmp: np.savez(tmp, **arrays), suffix=".npz")
        self.done = max(self.done, k + 1)

    def read(self, k: int) -> Metrics:
        with np.load(self.path(k)) as z:
            return Metrics(**{name: z[name] for name in Metrics._fields})

    def files(self) -> list[str]:
        """Paths of the manifest and every chunk written so far."""
        return [os.path.join(self.dir, MANIFEST)] + [self.path(k) for k in range(self.done)]


__all__ = ["ChunkStore", "StoreError", "MANIFEST"]
