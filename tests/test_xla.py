"""spacejax's XLA:CPU setting (spacejax/_xla.py): when importing spacejax adds it to
XLA_FLAGS, when it leaves the user's flags alone, and that it does not change results.

Each case runs in a fresh interpreter, since XLA_FLAGS only count before JAX starts."""

import json
import os
import platform
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from spacejax import _xla

ROOT = Path(__file__).resolve().parents[1]

_REPORT = """
import json, os, sys, warnings
with warnings.catch_warnings(record=True) as w:
    warnings.simplefilter("always")
    {before}
    import spacejax
    from spacejax import _xla
print(json.dumps({{"state": _xla.state, "flags": os.environ.get("XLA_FLAGS", ""),
                  "warnings": [str(x.message) for x in w]}}))
"""


def _report(before="pass", **env_changes):
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", _xla.OPT_OUT_ENV)}
    env.update(JAX_PLATFORMS="cpu", **env_changes)
    p = subprocess.run([sys.executable, "-c", _REPORT.format(before=before)], env=env, cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    return json.loads(p.stdout.strip().splitlines()[-1])


def test_import_adds_the_flag_to_a_clean_environment():
    r = _report()
    assert r["state"] == "applied"
    assert r["flags"].split() == [_xla.SMALL_LOOP_FLAG]
    assert r["warnings"] == []


def test_flag_is_kept_next_to_other_user_flags():
    r = _report(XLA_FLAGS="--xla_cpu_max_isa=AVX")
    assert r["state"] == "applied"
    assert r["flags"].split() == ["--xla_cpu_max_isa=AVX", _xla.SMALL_LOOP_FLAG]


def test_opt_out_leaves_xla_flags_alone_and_drops_an_inherited_flag():
    r = _report(SPACEJAX_XLA_DEFAULTS="1")
    assert r["state"] == "SPACEJAX_XLA_DEFAULTS set: not applied" and r["flags"] == ""
    # a child of a spacejax process inherits the flag in XLA_FLAGS: the opt-out removes it
    r = _report(SPACEJAX_XLA_DEFAULTS="1", XLA_FLAGS=f"--xla_cpu_max_isa=AVX {_xla.SMALL_LOOP_FLAG}")
    assert r["flags"] == "--xla_cpu_max_isa=AVX"


def test_user_extra_options_are_not_touched():
    mine = "--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=5000"
    r = _report(XLA_FLAGS=mine)
    assert r["state"].startswith("user XLA_FLAGS set xla_backend_extra_options")
    assert r["flags"] == mine


def test_jax_started_first_gives_a_warning_and_no_flag():
    r = _report(before="import jax; jax.devices()")
    assert r["state"] == "JAX already initialised: not applied"
    assert _xla.SMALL_LOOP_FLAG not in r["flags"]
    assert len(r["warnings"]) == 1 and "import spacejax before" in r["warnings"][0]


_SWEEP = """
import sys, numpy as np, jax
jax.config.update("jax_enable_x64", sys.argv[2] == "float64")
from spacejax import sweep as sw, _xla
assert _xla.state == sys.argv[3], _xla.state
sc = sw.sample_scenarios(3, 16)
r = sw.run_sweep(sc, "smftc", t_final=2.0, dt=2e-3, chunk_size=16, progress=False)
np.savez(sys.argv[1], **r.metrics._asdict())
"""


@pytest.mark.skipif(platform.machine().lower() not in ("x86_64", "amd64"),
                    reason="FMA-free code generation (--xla_cpu_max_isa=AVX) is x86 only")
@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_setting_does_not_change_results(tmp_path, dtype):
    """With FMA-free code (the sweep CLI's default) the one-function-per-loop code gives the
    same bits as XLA's default runtime; with FMA the two differ only in contraction."""
    out = {}
    for mode, opt_out, state in (("on", "0", "applied"),
                                 ("off", "1", "SPACEJAX_XLA_DEFAULTS set: not applied")):
        env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
        env.update(JAX_PLATFORMS="cpu", XLA_FLAGS="--xla_cpu_max_isa=AVX",
                   SPACEJAX_XLA_DEFAULTS=opt_out)
        path = tmp_path / f"{mode}.npz"
        p = subprocess.run([sys.executable, "-c", _SWEEP, str(path), dtype, state], env=env,
                           cwd=ROOT, capture_output=True, text=True, timeout=300)
        assert p.returncode == 0, p.stderr[-3000:]
        out[mode] = np.load(path)
    for name in out["on"].files:
        np.testing.assert_array_equal(out["on"][name], out["off"][name], err_msg=name)
    assert np.isfinite(out["on"]["rms_error"]).all()
