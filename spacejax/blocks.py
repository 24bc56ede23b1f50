"""Fixed-shape blocks of a batch, run on every local device: the batch executor of the sweep
and the tuner.

A batch of N independent lanes (scenarios, or candidate x scenario pairs) is cut into
blocks of ``block`` lanes. Every call gets a multiple of :data:`LANES` lanes: a block is
padded with copies of its last real lane (and the padding dropped). Every block runs
through **one** single-device program (``jax.jit`` of the caller's vmapped function), and
the blocks are spread over the devices by ``threads`` host threads per device (XLA:CPU
runs calls on one device concurrently, so one CPU device with a thread per core needs
one compilation where a device per core needs one each).

Why not ``shard_map`` over a mesh: measured on XLA:CPU with FMA contraction on, the SPMD
program that ``shard_map`` compiles changes the last bits of 84 % of the lanes against the
single-device program, so results depended on the device count unless FMA was switched off
(1.5x slower). The single-device program gives a lane the same bits whatever its position
and the block size, *provided the lane count is a multiple of the vector width*: XLA/LLVM
vectorise the batch loop, and lanes left over for a scalar remainder loop are contracted
differently (measured: with blocks of 9, lane 9 of every block differed; with 12 lanes in
float32, lanes 9-12; blocks of 2 differed in every lane's max_momentum; every multiple of 8
from 8 to 256 agreed, float32 and float64). :data:`LANES` = 16 also covers 512-bit float32
vectors. So with this executor the results do not depend on the device count, the block
size or the chunking, with XLA's default (FMA) code generation. See docs/performance.md.

:func:`iter_blocks` yields the blocks' outputs in order while later blocks run (bounded
look-ahead, so memory does not grow with N); :func:`run_blocks` concatenates them.
"""

from __future__ import annotations

import concurrent.futures as cf
import queue
from typing import Callable, Iterator

import jax
import numpy as np

from . import _interrupt

#: every call's lane count is a multiple of this (the widest vector: 16 float32 in 512 bits)
LANES = 16
#: smallest block (kept for old imports: blocks are padded to LANES lanes anyway)
MIN_BLOCK = 1


def padded_lanes(block: int) -> int:
    """Lanes per call for blocks of ``block`` real lanes: the next multiple of LANES."""
    return -(-int(block) // LANES) * LANES


def n_blocks(n: int, block: int) -> int:
    """Number of blocks of ``block`` lanes that cover ``n`` lanes."""
    return -(-int(n) // int(block))


def check_block(block) -> int:
    if isinstance(block, bool) or not isinstance(block, (int, np.integer)) or block < 1:
        raise ValueError(f"block = {block!r} is invalid: must be an integer >= {MIN_BLOCK}")
    return int(block)


def check_threads(threads) -> int:
    if isinstance(threads, bool) or not isinstance(threads, (int, np.integer)) or threads < 1:
        raise ValueError(f"threads = {threads!r} is invalid: must be an integer >= 1")
    return int(threads)


def default_threads(devices) -> int:
    """Threads per device: on CPU the cores this process may use divided among the
    devices (at least 1); on other platforms 1."""
    devices = list(devices)
    if devices and all(d.platform == "cpu" for d in devices):
        from .xla import cpu_count

        return max(1, cpu_count() // len(devices))
    return 1


def take_block(host, k: int, block: int, n: int, width: int | None = None):
    """Lanes ``k*block .. k*block + block - 1`` of the numpy pytree ``host`` (leading axis
    n), padded with copies of the last real lane to ``width`` lanes (default
    :func:`padded_lanes` of ``block``); and the number of real lanes."""
    width = padded_lanes(block) if width is None else int(width)
    lo, hi = k * block, min((k + 1) * block, n)
    idx = np.minimum(np.arange(lo, lo + width), hi - 1)
    return jax.tree_util.tree_map(lambda a: np.asarray(a)[idx], host), hi - lo


def compile_for(fn: Callable, example, devices) -> dict:
    """``{device: fn.lower(*example on that device).compile()}``: one ahead-of-time
    compilation per device of the same program (compiled in parallel threads)."""
    devices = list(devices)

    def one(d):
        return fn.lower(*jax.device_put(example, d)).compile()

    with cf.ThreadPoolExecutor(max_workers=len(devices)) as pool:
        return dict(zip(devices, pool.map(one, devices)))


def iter_blocks(fn: Callable | dict, host, n: int, *, block: int, devices=None, shared=(),
                start: int = 0, ahead: int | None = None, threads: int = 1,
                which=None) -> Iterator[tuple[int, int, object]]:
    """Run ``fn(*shared, lanes)`` on every block of ``host``; yield ``(k, n_real, out)`` in
    block order, ``out`` the numpy outputs with the padding dropped.

    Args:
      fn: a jitted function of ``(*shared, lanes)`` whose outputs have the lanes on their
        leading axis, or ``{device: compiled}`` from :func:`compile_for`.
      host: numpy pytree whose leaves have ``n`` lanes on the leading axis.
      block: real lanes per call (>= 1), padded to :func:`padded_lanes`; one compilation
        per device serves every block.
      devices: devices to run on (default ``jax.local_devices()``); each gets ``threads``
        host threads, and a free thread takes the next block.
      threads: concurrent calls per device (default 1). XLA:CPU runs calls on one device
        concurrently, so one CPU device with a thread per core is as fast as a device per
        core, with one compilation instead of one per device (docs/performance.md).
      shared: arguments common to every block (put on each device once).
      start: first block (to resume a stream).
      which: the blocks to run, in this order (default ``start .. last``; e.g. the blocks
        a resumed store lacks).
      ahead: blocks queued beyond the one being yielded (default 2 per thread).

    Between blocks it polls Ctrl-C (:func:`spacejax._interrupt.check`, a no-op unless a
    command line installed the handler) and raises ``Interrupted`` there.
    """
    block = check_block(block)
    threads = check_threads(threads)
    devices = list(jax.local_devices() if devices is None else devices)
    if isinstance(fn, dict):
        devices = [d for d in devices if d in fn]
    total = n_blocks(n, block)
    order = list(range(start, total)) if which is None else [int(k) for k in which]
    if any(not 0 <= k < total for k in order):
        raise ValueError(f"which = {order[:5]}... is invalid: blocks must be in [0, {total})")
    workers = len(devices) * threads
    ahead = 2 * workers if ahead is None else max(1, int(ahead))
    placed = {d: jax.device_put(shared, d) for d in devices}
    free: queue.Queue = queue.Queue()
    for _ in range(threads):
        for d in devices:
            free.put(d)

    def work(k):
        lanes, real = take_block(host, k, block, n)
        dev = free.get()
        try:
            call = fn[dev] if isinstance(fn, dict) else fn
            out = call(*placed[dev], jax.device_put(lanes, dev))
            return jax.tree_util.tree_map(lambda a: np.asarray(a)[:real], out), real
        finally:
            free.put(dev)

    pool = cf.ThreadPoolExecutor(max_workers=workers, thread_name_prefix="spacejax-block")
    pending: dict = {}
    try:
        nxt = 0
        for pos, k in enumerate(order):
            _interrupt.check("between blocks")
            while nxt < len(order) and nxt <= pos + ahead:
                pending[nxt] = pool.submit(work, order[nxt])
                nxt += 1
            out, real = pending.pop(pos).result()
            yield k, real, out
    finally:  # Ctrl-C or an abandoned generator: drop what has not started, finish the rest
        for f in pending.values():
            f.cancel()
        pool.shutdown(wait=True, cancel_futures=True)


def run_blocks(fn: Callable | dict, host, n: int, *, block: int, devices=None, shared=(),
               on_block: Callable | None = None, threads: int = 1):
    """All outputs of :func:`iter_blocks`, concatenated along the lanes (numpy pytree).
    ``on_block(done_lanes, n)`` is called after every block (progress)."""
    outs, done = [], 0
    for _, real, out in iter_blocks(fn, host, n, block=block, devices=devices, shared=shared,
                                    threads=threads):
        outs.append(out)
        done += real
        if on_block is not None:
            on_block(done, n)
    return jax.tree_util.tree_map(lambda *xs: np.concatenate(xs), *outs)


__all__ = ["LANES", "MIN_BLOCK", "padded_lanes", "n_blocks", "check_block", "check_threads",
           "default_threads", "take_block",
           "compile_for", "iter_blocks", "run_blocks"]
