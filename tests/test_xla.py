"""spacejax's XLA:CPU options (spacejax/xla.py): ``import spacejax`` changes nothing, when
``xla.configure()`` adds the flags to XLA_FLAGS, when it leaves the user's flags alone, that
the CLIs apply them, and that the loop setting does not change results.

Each case runs in a fresh interpreter, since XLA_FLAGS only count before JAX starts."""

import json
import os
import platform
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from spacejax import xla

ROOT = Path(__file__).resolve().parents[1]

_REPORT = """
import json, os, sys, warnings
with warnings.catch_warnings(record=True) as w:
    warnings.simplefilter("always")
    {before}
    import spacejax
    from spacejax import xla
    notes = xla.configure({kw})
print(json.dumps({{"state": notes["small_loops"], "notes": notes,
                  "flags": os.environ.get("XLA_FLAGS", ""),
                  "warnings": [str(x.message) for x in w]}}))
"""


def _clean_env(**changes):
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", xla.OPT_OUT_ENV)}
    env.update(JAX_PLATFORMS="cpu", **changes)
    return env


def _report(before="pass", kw="reproducible=False", **env_changes):
    env = _clean_env(**env_changes)
    p = subprocess.run([sys.executable, "-c", _REPORT.format(before=before, kw=kw)], env=env, cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    return json.loads(p.stdout.strip().splitlines()[-1])


_IMPORT_ONLY = """
import json, os
before = dict(os.environ)
import spacejax, spacejax.sweep, spacejax.controllers, spacejax.xla
from jax._src import xla_bridge
print(json.dumps({"same": dict(os.environ) == before, "state": spacejax.xla.state(),
                  "started": xla_bridge.backends_are_initialized()}))
"""


@pytest.mark.slow  # ~20 s under load (--durations, shared 2-core VM)
def test_import_spacejax_leaves_the_environment_unchanged():
    for env in (_clean_env(), _clean_env(XLA_FLAGS="--xla_cpu_max_isa=AVX")):
        p = subprocess.run([sys.executable, "-c", _IMPORT_ONLY], env=env, cwd=ROOT,
                           capture_output=True, text=True, timeout=120)
        assert p.returncode == 0, p.stderr[-2000:]
        r = json.loads(p.stdout.strip().splitlines()[-1])
        # nothing written, nothing started: configure() can still take effect afterwards
        assert r == {"same": True, "state": {}, "started": False}


def test_configure_adds_the_flag_to_a_clean_environment():
    r = _report()
    assert r["state"] == "applied"
    assert r["flags"].split() == [xla.SMALL_LOOP_FLAG]
    assert r["notes"] == {"small_loops": "applied", "reproducible": "off", "cpu_devices": "off",
                          "wide_vectors": "off"}
    assert r["warnings"] == []


@pytest.mark.skipif(platform.machine().lower() not in ("x86_64", "amd64"),
                    reason="FMA-free code generation (--xla_cpu_max_isa=AVX) is x86 only")
def test_configure_all_settings_and_respects_user_flags():
    r = _report(kw="cpu_devices=3")
    assert r["notes"] == {"small_loops": "applied", "reproducible": "fma-free",
                          "cpu_devices": "3 host devices", "wide_vectors": "off"}
    assert r["flags"].split() == [xla.SMALL_LOOP_FLAG, xla.REPRODUCIBLE_FLAG,
                                  "--xla_force_host_platform_device_count=3"]
    mine = "--xla_cpu_max_isa=AVX2 --xla_force_host_platform_device_count=1"
    r = _report(kw="cpu_devices=3", XLA_FLAGS=mine)
    assert r["notes"]["reproducible"] == r["notes"]["cpu_devices"] == "user XLA_FLAGS: not applied"
    assert r["flags"].split() == mine.split() + [xla.SMALL_LOOP_FLAG]


@pytest.mark.slow  # ~22 s under load (--durations, shared 2-core VM)
def test_wide_vectors_only_with_avx512_and_never_with_fma_free_code():
    r = _report(kw="reproducible=False, wide_vectors=True")
    if xla.has_avx512():
        assert r["notes"]["wide_vectors"] == "512-bit"
        assert xla.WIDE_VECTOR_FLAG in r["flags"].split()
    else:
        assert r["notes"]["wide_vectors"] == "no AVX-512: not applied"
        assert xla.WIDE_VECTOR_FLAG not in r["flags"].split()
    r = _report(kw="reproducible=True, wide_vectors=True")
    assert r["notes"]["wide_vectors"] == "fma-free code: not applied"
    assert xla.WIDE_VECTOR_FLAG not in r["flags"].split()
    r = _report(kw="reproducible=False, wide_vectors=True",
                XLA_FLAGS="--xla_cpu_prefer_vector_width=256")
    if xla.has_avx512():
        assert r["notes"]["wide_vectors"] == "user XLA_FLAGS: not applied"


def test_configure_rejects_a_bad_device_count():
    with pytest.raises(ValueError, match="cpu_devices = 0 is invalid"):
        xla.configure(cpu_devices=0)


def test_cpu_count():
    assert isinstance(xla.cpu_count(), int) and xla.cpu_count() >= 1


def test_flag_is_kept_next_to_other_user_flags():
    r = _report(XLA_FLAGS="--xla_cpu_max_isa=AVX")
    assert r["state"] == "applied"
    assert r["flags"].split() == ["--xla_cpu_max_isa=AVX", xla.SMALL_LOOP_FLAG]


def test_opt_out_leaves_xla_flags_alone_and_drops_an_inherited_flag():
    r = _report(SPACEJAX_XLA_DEFAULTS="1")
    assert r["state"] == "SPACEJAX_XLA_DEFAULTS set: not applied" and r["flags"] == ""
    # a child of a spacejax process inherits the flag in XLA_FLAGS: the opt-out removes it
    r = _report(SPACEJAX_XLA_DEFAULTS="1", XLA_FLAGS=f"--xla_cpu_max_isa=AVX {xla.SMALL_LOOP_FLAG}")
    assert r["flags"] == "--xla_cpu_max_isa=AVX"


def test_user_extra_options_are_not_touched():
    mine = "--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=5000"
    r = _report(XLA_FLAGS=mine)
    assert r["state"].startswith("user XLA_FLAGS set xla_backend_extra_options")
    assert r["flags"] == mine


def test_jax_started_first_gives_a_warning_and_no_flag():
    r = _report(before="import jax; jax.devices()")
    assert r["state"] == "JAX already initialised: not applied"
    assert xla.SMALL_LOOP_FLAG not in r["flags"]
    assert len(r["warnings"]) == 1 and "called after JAX started" in r["warnings"][0]


_SWEEP = """
import sys, numpy as np, jax
jax.config.update("jax_enable_x64", True)  # as the sweep CLI: float32 runs by its dtype
from spacejax import sweep as sw, xla
state = xla.configure(reproducible=False)["small_loops"]
assert state == sys.argv[2], state
sc = sw.sample_scenarios(3, 16)
out = {}
for dtype in ("float64", "float32"):
    r = sw.run_sweep(sc, "smftc", t_final=2.0, dt=2e-3, chunk_size=16, progress=False,
                     dtype=dtype)
    out.update({f"{dtype}_{k}": v for k, v in r.metrics._asdict().items()})
np.savez(sys.argv[1], **out)
"""


@pytest.mark.skipif(platform.machine().lower() not in ("x86_64", "amd64"),
                    reason="FMA-free code generation (--xla_cpu_max_isa=AVX) is x86 only")
@pytest.mark.slow  # ~48 s under load (--durations, shared 2-core VM)
def test_setting_does_not_change_results(tmp_path):
    """With FMA-free code (the sweep CLI's default) the one-function-per-loop code gives the
    same bits as XLA's default runtime, float64 and float32; with FMA the two differ only in
    contraction."""
    out = {}
    for mode, opt_out, state in (("on", "0", "applied"),
                                 ("off", "1", "SPACEJAX_XLA_DEFAULTS set: not applied")):
        env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
        env.update(JAX_PLATFORMS="cpu", XLA_FLAGS="--xla_cpu_max_isa=AVX",
                   SPACEJAX_XLA_DEFAULTS=opt_out)
        path = tmp_path / f"{mode}.npz"
        p = subprocess.run([sys.executable, "-c", _SWEEP, str(path), state], env=env,
                           cwd=ROOT, capture_output=True, text=True, timeout=300)
        assert p.returncode == 0, p.stderr[-3000:]
        out[mode] = np.load(path)
    for name in out["on"].files:
        np.testing.assert_array_equal(out["on"][name], out["off"][name], err_msg=name)
    for dtype in ("float64", "float32"):
        assert np.isfinite(out["on"][f"{dtype}_rms_error"]).all()
        assert out["on"][f"{dtype}_rms_error"].dtype == np.dtype(dtype)


@pytest.mark.slow  # ~26 s under load (--durations, shared 2-core VM)
def test_paper_cli_applies_its_setting(tmp_path):
    """python -m spacejax.paper calls xla.configure() itself (import spacejax does not)."""
    out = tmp_path / "p"
    p = subprocess.run([sys.executable, "-m", "spacejax.paper", "--out", str(out), "--t-final",
                        "0.1", "--dt", "0.01", "--dtype", "float32"], env=_clean_env(MPLBACKEND="Agg"),
                       cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    cfg = json.loads((out / "metrics.json").read_text())["config"]
    assert cfg["xla"] == {"small_loops": "applied", "reproducible": "off", "cpu_devices": "off",
                          "wide_vectors": "off"}
