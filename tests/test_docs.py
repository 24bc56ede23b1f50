"""The documentation runs: docs/api.md's ```python blocks, docs/scaling.md's ```python
runnable blocks (in a subprocess with fake CPU devices) and ``python -m spacejax``."""

import os
import re
import subprocess
import sys
from pathlib import Path

import jax
import pytest

import spacejax
from spacejax import plots, sweep

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
_FENCE = re.compile(r"^```(.*)$")


def code_blocks(path: Path):
    """[(info words, source, first line number)] of the fenced blocks of a Markdown file."""
    blocks, info, start, buf = [], None, 0, []
    for i, line in enumerate(path.read_text().splitlines(), 1):
        m = _FENCE.match(line.strip()) if line.startswith("```") else None
        if info is None and m:
            info, start, buf = m.group(1).split(), i + 1, []
        elif info is not None and line.strip() == "```":
            blocks.append((info, "\n".join(buf) + "\n", start))
            info = None
        elif info is not None:
            buf.append(line)
    assert info is None, f"{path.name}: unclosed code block from line {start - 1}"
    return blocks


def python_blocks(path: Path, marker=None):
    return [(src, n) for info, src, n in code_blocks(path)
            if info[:1] == ["python"] and (marker is None or marker in info[1:])
            and (marker is not None or len(info) == 1)]


def as_script(path: Path, blocks) -> str:
    """One source text, each block at its own line numbers, so tracebacks point into the doc."""
    out, line = [], 1
    for src, start in blocks:
        out.append("\n" * (start - line) + src)
        line = start + src.count("\n")
    return "".join(out)


def _documented(text: str, name: str) -> bool:
    return re.search(r"`[^`\n]*\b" + re.escape(name) + r"\b[^`\n]*`", text) is not None


# --------------------------------------------------------------------------- api.md


def test_api_md_documents_every_public_name():
    text = (DOCS / "api.md").read_text()
    names = list(spacejax.__all__) + list(plots.__all__) + list(sweep.__all__)
    missing = [n for n in names if not _documented(text, n)]
    assert not missing, f"docs/api.md does not mention: {missing}"


def test_block_extraction():
    blocks = python_blocks(DOCS / "api.md")
    assert len(blocks) >= 10 and blocks[0][0].lstrip().startswith("import")
    assert any("bash" in info for info, _, _ in code_blocks(DOCS / "api.md"))  # not run
    runnable = python_blocks(DOCS / "scaling.md", "runnable")
    assert len(runnable) == 2 and "xla_force_host_platform_device_count" in runnable[0][0]
    assert len(python_blocks(DOCS / "scaling.md")) >= 2  # the multi-host ones, not run


@pytest.mark.slow  # ~30-60 s: three rollout compilations (SMFTC, CTC, the sharded sweep)
def test_api_md_examples_run(monkeypatch):
    monkeypatch.setenv("MPLBACKEND", "Agg")
    jax.config.update("jax_enable_x64", True)
    path = DOCS / "api.md"
    code = compile(as_script(path, python_blocks(path)), str(path), "exec")
    exec(code, {"__name__": "docs_api"})


# --------------------------------------------------------------------------- scaling.md


@pytest.mark.slow  # ~30 s: two compilations of a 2-device sharded rollout
def test_scaling_md_fake_devices_run(tmp_path):
    path = DOCS / "scaling.md"
    script = tmp_path / "scaling_example.py"
    script.write_text(as_script(path, python_blocks(path, "runnable")))
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env.update(MPLBACKEND="Agg", JAX_PLATFORMS="cpu")
    r = subprocess.run([sys.executable, str(script)], cwd=tmp_path, env=env,
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-6000:]
    assert "2 devices:" in r.stdout and "run_sweep on 2 devices" in r.stdout, r.stdout


# --------------------------------------------------------------------------- python -m spacejax


def _run_main(*args):
    return subprocess.run([sys.executable, "-m", "spacejax", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)


def test_python_m_spacejax_lists_commands():
    r = _run_main()
    assert r.returncode == 0, r.stderr
    out = r.stdout
    for cmd in ("python -m spacejax.paper", "python -m spacejax.sweep",
                "python -m tuning.optimize"):
        line = next((ln for ln in out.splitlines() if cmd in ln), None)
        assert line is not None, f"{cmd!r} not listed:\n{out}"
    assert "docs/api.md" in out and "examples/quickstart.ipynb" in out
    assert _run_main("--help").stdout == out


def test_python_m_spacejax_bad_argument():
    r = _run_main("--bogus")
    assert r.returncode == 2 and "spacejax: error:" in r.stderr and r.stdout == ""
