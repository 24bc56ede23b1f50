"""spacejax.blocks: fixed-shape blocks on every device; the same bits for any device count,
block size and chunking, and in resimulate, with XLA's default (FMA) code generation."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from spacejax import blocks

ROOT = Path(__file__).resolve().parents[1]


@jax.jit
def _f(scale, lanes):
    x, y = lanes
    return {"a": scale * x + jnp.sin(y), "b": jnp.stack([x, y], axis=-1)}


def test_run_blocks_equals_one_call_and_drops_the_padding():
    x = np.arange(11.0)
    y = np.linspace(0, 1, 11)
    whole = _f(2.0, (x, y))
    for block in (2, 3, 4, 11, 16):
        out = blocks.run_blocks(_f, (x, y), 11, block=block, shared=(2.0,))
        assert out["a"].shape == (11,) and out["b"].shape == (11, 2)
        np.testing.assert_array_equal(out["a"], np.asarray(whole["a"]))
        np.testing.assert_array_equal(out["b"], np.asarray(whole["b"]))


def test_iter_blocks_yields_in_order_from_start_and_can_be_abandoned():
    x = np.arange(10.0)
    got = [(k, real, out["a"]) for k, real, out in
           blocks.iter_blocks(_f, (x, x), 10, block=4, shared=(1.0,), start=1)]
    assert [(k, real) for k, real, _ in got] == [(1, 4), (2, 2)]
    np.testing.assert_array_equal(got[1][2], x[8:] + np.sin(x[8:]))
    it = blocks.iter_blocks(_f, (x, x), 10, block=2, shared=(1.0,))
    next(it)
    it.close()  # the pool shuts down; nothing hangs


def test_take_block_pads_with_the_last_real_lane():
    lanes, real = blocks.take_block({"v": np.arange(5)}, 1, 3, 5, width=4)
    assert real == 2 and lanes["v"].tolist() == [3, 4, 4, 4]
    lanes, real = blocks.take_block({"v": np.arange(5)}, 1, 3, 5)  # default: LANES lanes
    assert real == 2 and lanes["v"].tolist() == [3, 4] + [4] * (blocks.LANES - 2)


def test_every_call_gets_a_multiple_of_lanes():
    """Lanes left for a scalar remainder loop get other last bits with FMA code, so every
    call is padded to a multiple of LANES lanes, whatever the block size."""
    seen = []

    def f(scale, x):
        seen.append(np.shape(x))
        return scale * np.asarray(x)

    x = np.arange(37.0)
    for block in (1, 5, 16, 17, 37):
        out = blocks.run_blocks(f, x, 37, block=block, shared=(3.0,), devices=jax.devices()[:1])
        np.testing.assert_array_equal(out, 3.0 * x)
        assert all(sh[0] % blocks.LANES == 0 and sh[0] >= block for sh in seen), (block, seen)
        seen.clear()
    assert [blocks.padded_lanes(b) for b in (1, 16, 17, 128)] == [16, 16, 32, 128]


@pytest.mark.parametrize("bad", [0, -3, 2.5, True, "8"])
def test_bad_block_is_refused_with_its_name(bad):
    with pytest.raises(ValueError, match="block"):
        blocks.check_block(bad)


#: float32, the sweep CLI's and the tuner's default, 8 lanes a 256-bit vector (16 at 512
#: bits). float64 FMA code (4 lanes at 256 bits) is checked bit for bit across chunk sizes
#: in process and across device counts in a fresh one in tests/test_sweep.py
#: (test_chunk_size_does_not_change_results, test_device_count_does_not_change_results)
DTYPES = ("float32",)

_TWO = r"""
import sys
import numpy as np, jax
jax.config.update("jax_enable_x64", True)
import spacejax as sj
from tuning.engine import RolloutSettings, population_metrics
from tuning.params import from_gains
assert len(jax.local_devices()) == 2
dist = sj.ScenarioDistribution(onset_min=0.3, onset_max=1.5, p_ramp=0.5, ramp_max=1.0,
                               lam_hat0_min=0.5, lam_hat0_max=1.5, v0_max=0.2, dqd0_max=0.05)
sc = sj.sample_scenarios(5, 37, dist)
th0 = from_gains(sj.paper_gains(), np.array([0.05, 0.07])).theta
th = th0 + 0.3 * np.random.default_rng(1).standard_normal((3, 8))
out = {}
for dtype in DTYPES:
    st = RolloutSettings(t_final=2.5, dt=2e-3, dtype=dtype)
    if sys.argv[2] == "default":  # the tuner never asks for wide vectors (tuning.cli)
        out[dtype + "_d1"] = population_metrics(th, sc.take(np.arange(7)), [0.05, 0.07], st,
                                                devices=1)
        out[dtype + "_d2"] = population_metrics(th, sc.take(np.arange(7)), [0.05, 0.07], st,
                                                devices=2)
    # chunk sizes whose blocks used to leave lanes to a scalar remainder loop (9, 13)
    for cs in (1, 9, 13, 37):
        for nd in (1, 2):
            r = sj.run_sweep(sc, t_final=2.5, dt=2e-3, chunk_size=cs, dtype=dtype,
                             devices=jax.local_devices()[:nd])
            for k, v in r.metrics._asdict().items():
                out[f"sweep_{dtype}_{cs}_{nd}_{k}"] = np.asarray(v)
    idx = np.array([36, 8, 12, 0, 25, 21, 17, 9, 1, 2, 3, 4, 5, 6, 7, 10, 11, 13, 14])
    for nd in (1, 2):  # 19 trajectories: two blocks
        trs = sj.resimulate(sc, idx, "smftc", t_final=2.5, dt=2e-3, decimate=5, dtype=dtype,
                            devices=jax.local_devices()[:nd])
        for k in sj.Metrics._fields:
            out[f"resim_{dtype}_{nd}_{k}"] = np.stack([np.asarray(getattr(t.metrics, k)) for t in trs])
    out["idx"] = idx
np.savez(sys.argv[1], **out)
""".replace("DTYPES", repr(DTYPES))


@pytest.mark.slow
@pytest.mark.parametrize("vectors", ["default", "wide"])
def test_same_bits_for_any_device_count_and_block_size_with_fma(tmp_path, vectors):
    """XLA's default code generation (FMA on, no FMA-free flag), two host devices, XLA's
    256-bit vectors and the sweep CLI's 512-bit ones (spacejax.xla, on AVX-512 CPUs): the
    tuner's population terms are bit-identical on 1 and 2 devices (256-bit only: the tuner
    CLI never sets wide vectors); the sweep's metrics for every chunk size and device
    count; and resimulate's trajectories have the sweep's metrics (the dtypes of DTYPES)."""
    from spacejax import xla

    if vectors == "wide" and not xla.has_avx512():
        pytest.skip("no AVX-512 on this CPU")
    flags = "--xla_force_host_platform_device_count=2"
    flags += " " + xla.WIDE_VECTOR_FLAG if vectors == "wide" else ""
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "XLA_FLAGS": flags,
           "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    out = tmp_path / "r.npz"
    p = subprocess.run([sys.executable, "-c", _TWO, str(out), vectors], env=env, cwd=ROOT,
                       capture_output=True, text=True, timeout=900)
    assert p.returncode == 0, p.stderr[-3000:]
    r = np.load(out)
    import spacejax as sj

    for dtype in DTYPES:
        if vectors == "default":
            assert np.isfinite(r[dtype + "_d1"]).any()
            np.testing.assert_array_equal(r[dtype + "_d1"], r[dtype + "_d2"], err_msg=dtype)
        for name in sj.Metrics._fields:
            base = r[f"sweep_{dtype}_37_1_{name}"]
            for cs in (1, 9, 13, 37):
                for nd in (1, 2):
                    np.testing.assert_array_equal(r[f"sweep_{dtype}_{cs}_{nd}_{name}"], base,
                                                  err_msg=f"{dtype} {name} chunk {cs} devices {nd}")
            for nd in (1, 2):
                np.testing.assert_array_equal(r[f"resim_{dtype}_{nd}_{name}"], base[r["idx"]],
                                              err_msg=f"resimulate {dtype} {name} devices {nd}")
