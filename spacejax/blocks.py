"""Fixed-shape blocks of a batch, run on every local device: the batch executor of the sweep
and the tuner.

A batch of N independent lanes (scenarios, or candidate x scenario pairs) is cut into
blocks of ``block`` lanes, the last one padded with copies of its last lane. Every block
runs through **one** single-device program (``jax.jit`` of the caller's vmapped function),
and the blocks are spread over the devices by one host thread per device.

Why not ``shard_map`` over a mesh: measured on XLA:CPU with FMA contraction on, the SPMD
program that ``shard_map`` compiles changes the last bits of 84 % of the lanes against the
single-device program, so results depended on the device count unless FMA was switched off
(1.5x slower). The single-device program gives the same bits for every block size >= 2
tried (2-1024) and on every device (a block of one is compiled differently and is never
used), so with this executor the results do not depend on the device count, the block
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

#: smallest block: XLA compiles a batch of one differently (other last bits)
MIN_BLOCK = 2


def n_blocks(n: int, block: int) -> int:
    """Number of blocks of ``block`` lanes that cover ``n`` lanes."""
    return -(-int(n) // int(block))


def check_block(block) -> int:
    if isinstance(block, bool) or not isinstance(block, (int, np.integer)) or block < MIN_BLOCK:
        raise ValueError(f"block = {block!r} is invalid: must be an integer >= {MIN_BLOCK}")
    return int(block)


def take_block(host, k: int, block: int, n: int):
    """Lanes ``k*block .. k*block + block - 1`` of the numpy pytree ``host`` (leading axis
    n), padded with copies of the last real lane; and the number of real lanes."""
    lo, hi = k * block, min((k + 1) * block, n)
    idx = np.minimum(np.arange(lo, lo + block), hi - 1)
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
                start: int = 0, ahead: int | None = None) -> Iterator[tuple[int, int, object]]:
    """Run ``fn(*shared, lanes)`` on every block of ``host``; yield ``(k, n_real, out)`` in
    block order, ``out`` the numpy outputs with the padding dropped.

    Args:
      fn: a jitted function of ``(*shared, lanes)`` whose outputs have the lanes on their
        leading axis, or ``{device: compiled}`` from :func:`compile_for`.
      host: numpy pytree whose leaves have ``n`` lanes on the leading axis.
      block: lanes per call (>= 2); one compilation per device serves every block.
      devices: devices to run on (default ``jax.local_devices()``); each gets one host
        thread, and a free device takes the next block.
      shared: arguments common to every block (put on each device once).
      start: first block (to resume a stream).
      ahead: blocks queued beyond the one being yielded (default 2 per device).
    """
    block = check_block(block)
    devices = list(jax.local_devices() if devices is None else devices)
    if isinstance(fn, dict):
        devices = [d for d in devices if d in fn]
    total = n_blocks(n, block)
    ahead = 2 * len(devices) if ahead is None else max(1, int(ahead))
    placed = {d: jax.device_put(shared, d) for d in devices}
    free: queue.Queue = queue.Queue()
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

    pool = cf.ThreadPoolExecutor(max_workers=len(devices), thread_name_prefix="spacejax-block")
    pending: dict = {}
    try:
        nxt = start
        for k in range(start, total):
            while nxt < total and nxt <= k + ahead:
                pending[nxt] = pool.submit(work, nxt)
                nxt += 1
            out, real = pending.pop(k).result()
            yield k, real, out
    finally:  # Ctrl-C or an abandoned generator: drop what has not started, finish the rest
        for f in pending.values():
            f.cancel()
        pool.shutdown(wait=True, cancel_futures=True)


def run_blocks(fn: Callable | dict, host, n: int, *, block: int, devices=None, shared=(),
               on_block: Callable | None = None):
    """All outputs of :func:`iter_blocks`, concatenated along the lanes (numpy pytree).
    ``on_block(done_lanes, n)`` is called after every block (progress)."""
    outs, done = [], 0
    for _, real, out in iter_blocks(fn, host, n, block=block, devices=devices, shared=shared):
        outs.append(out)
        done += real
        if on_block is not None:
            on_block(done, n)
    return jax.tree_util.tree_map(lambda *xs: np.concatenate(xs), *outs)


__all__ = ["MIN_BLOCK", "n_blocks", "check_block", "take_block", "compile_for", "iter_blocks",
           "run_blocks"]
