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


# --------------------------------------------------------------------------- sweeps.md


@pytest.mark.slow  # ~1 min: a small sweep CLI run and one re-simulation
def test_sweeps_md_pandas_block_runs(tmp_path):
    """The pandas block of docs/sweeps.md on a real (small) sweep: reads the CSV and the
    summary, filters the failures and re-simulates the worst one bit for bit."""
    pytest.importorskip("pandas")
    blocks = python_blocks(DOCS / "sweeps.md", "pandas")
    assert len(blocks) == 1 and "read_csv" in blocks[0][0]
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env.update(MPLBACKEND="Agg", JAX_PLATFORMS="cpu")
    sweep = subprocess.run(
        [sys.executable, "-m", "spacejax.sweep", "--out", "out/sweep", "--n", "24",
         "--t-final", "20", "--onset-min", "2", "--onset-max", "8", "--lam-min", "0.02",
         "--worst", "0", "--quiet", "--no-figures"], cwd=tmp_path, env=env,
        capture_output=True, text=True, timeout=900)
    assert sweep.returncode == 0, sweep.stderr[-3000:]
    script = tmp_path / "pandas_example.py"
    script.write_text(as_script(DOCS / "sweeps.md", blocks))
    r = subprocess.run([sys.executable, str(script)], cwd=tmp_path, env=env,
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-6000:]
    n_failed = int(r.stdout.split(" failures:")[0].split()[-1])
    assert 0 < n_failed < 24, r.stdout  # the block ran on failures and successes


# --------------------------------------------------------------------------- python -m spacejax


def _run_main(*args):
    return subprocess.run([sys.executable, "-m", "spacejax", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def main_run():
    """One ``python -m spacejax`` in a subprocess (the real entry point)."""
    return _run_main()


def test_python_m_spacejax_lists_commands(main_run, capsys):
    from spacejax.__main__ import main

    r = main_run
    assert r.returncode == 0, r.stderr
    out = r.stdout
    for cmd in ("python -m spacejax.paper", "python -m spacejax.sweep",
                "python -m tuning.optimize"):
        line = next((ln for ln in out.splitlines() if cmd in ln), None)
        assert line is not None, f"{cmd!r} not listed:\n{out}"
    assert "docs/api.md" in out and "examples/quickstart.ipynb" in out
    assert main(["--help"]) == 0 and capsys.readouterr().out == out


def test_python_m_spacejax_bad_argument(capsys):
    from spacejax.__main__ import main

    assert main(["--bogus"]) == 2
    captured = capsys.readouterr()
    assert "spacejax: error:" in captured.err and captured.out == ""


def _entry_points():
    """Every ``python -m X`` of the repository: the modules with a ``__main__`` guard in
    spacejax/, tuning/ and benchmarks/ (private ``_x`` modules and the implementations in
    spacejax/cli/, which run as spacejax.sweep and spacejax.paper, left out)."""
    found = []
    for pkg in ("spacejax", "tuning", "benchmarks"):
        for path in sorted((ROOT / pkg).rglob("*.py")):
            rel = path.relative_to(ROOT).with_suffix("")
            if (path.name.startswith("_") or rel.parts[:2] == ("spacejax", "cli")
                    or 'if __name__ == "__main__"' not in path.read_text()):
                continue
            found.append(".".join(rel.parts))
    return found


def test_python_m_spacejax_lists_every_command(main_run):
    from spacejax.__main__ import COMMANDS

    listed = {module for _, module, _ in COMMANDS}
    entry = _entry_points()
    assert {"spacejax.sweep", "spacejax.paper", "tuning.optimize", "tuning.gradcheck",
            "benchmarks.run"} <= set(entry), entry
    assert set(entry) <= listed, f"not listed by python -m spacejax: {set(entry) - listed}"
    out = main_run.stdout
    for cmd, module, _ in COMMANDS:
        assert cmd.startswith(f"python -m {module}") and cmd in out, cmd


# --------------------------------------------------------------------------- imports


def _import_graph():
    """{module: modules it imports} over spacejax/, from the source (function-level imports
    included, ``if __name__ == "__main__":`` blocks left out: they run only as a script)."""
    import ast

    mods = {}
    for path in sorted((ROOT / "spacejax").rglob("*.py")):
        parts = list(path.relative_to(ROOT).with_suffix("").parts)
        mods[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    graph = {}
    for mod, path in mods.items():
        tree = ast.parse(path.read_text())
        script = {id(n) for top in tree.body if isinstance(top, ast.If)
                  and "__name__" in ast.unparse(top.test) for n in ast.walk(top)}
        pkg = mod.split(".") if path.name == "__init__.py" else mod.split(".")[:-1]
        deps = set()
        for node in ast.walk(tree):
            if id(node) in script:
                continue
            if isinstance(node, ast.Import):
                deps |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom):
                base = (pkg[:len(pkg) - node.level + 1] if node.level else [])
                src = ".".join(base + ([node.module] if node.module else []))
                subs = {f"{src}.{a.name}" for a in node.names} & set(mods)
                deps |= subs if len(subs) == len(node.names) else subs | {src}
        graph[mod] = (deps & set(mods)) - {mod}
    return graph


def _cycles(graph):
    """The strongly connected components of more than one module (Tarjan)."""
    index, low, stack, out = {}, {}, [], []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while not comp or comp[-1] != v:
                comp.append(stack.pop())
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_import_graph_finds_a_planted_cycle():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert _cycles(graph) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_library_modules_never_import_the_command_line():
    graph = _import_graph()
    assert "spacejax.cli.sweep" in graph and "spacejax.sweep" in graph
    # spacejax.paper is nothing but the entry point of its CLI (python -m spacejax.paper)
    shims = {"spacejax.paper", "spacejax.__main__"}
    bad = {m: sorted(d for d in deps if d.startswith("spacejax.cli"))
           for m, deps in graph.items() if not m.startswith("spacejax.cli") and m not in shims}
    assert not {m: d for m, d in bad.items() if d}, bad


def test_no_import_cycles_in_the_library():
    """No two library modules import each other, directly or around a circle (the command
    line, spacejax/cli/, sits on top of the library and is not part of this check)."""
    graph = {m: {d for d in deps if not d.startswith("spacejax.cli")}
             for m, deps in _import_graph().items() if not m.startswith("spacejax.cli")}
    cycles = _cycles(graph)
    assert not cycles, f"modules that import each other (directly or around a circle): {cycles}"


# --------------------------------------------------------------------------- links, indexes


_LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")


def _markdown_files():
    files = [ROOT / "README.md", *sorted(DOCS.glob("*.md")),
             *sorted((ROOT / "benchmarks").rglob("*.md")), *sorted((ROOT / "examples").glob("*.md"))]
    return [f for f in files + [ROOT / "CONTRIBUTING.md"] if f.is_file()]


def _slug(heading: str) -> str:
    """GitHub's anchor of a Markdown heading."""
    text = re.sub(r"[`*_]|<[^>]+>", "", heading.strip().lower())
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def _anchors(path: Path):
    text = re.sub(r"^```.*?^```", "", path.read_text(), flags=re.S | re.M)
    return {_slug(m.group(1)) for m in re.finditer(r"^#{1,6} (.+)$", text, flags=re.M)}


def _links(path: Path):
    text = re.sub(r"^```.*?^```", "", path.read_text(), flags=re.S | re.M)
    return [m.group(1) for m in _LINK.finditer(text)]


def test_markdown_links_resolve():
    assert _slug("How a sweep runs") == "how-a-sweep-runs"
    assert _slug("Scale: 10^4 to 10^6 scenarios") == "scale-104-to-106-scenarios"
    broken = []
    for md in _markdown_files():
        for link in _links(md):
            if re.match(r"[a-z]+:", link):  # http:, https:, mailto:
                continue
            target, _, anchor = link.partition("#")
            dest = (md.parent / target).resolve() if target else md
            if not dest.exists():
                broken.append(f"{md.relative_to(ROOT)}: {link} (no such file)")
            elif anchor and dest.suffix == ".md" and anchor not in _anchors(dest):
                broken.append(f"{md.relative_to(ROOT)}: {link} (no such heading)")
    assert not broken, "\n".join(broken)


def test_readme_is_short_and_opens_with_the_two_commands():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 120, "README.md: at most 120 lines (details go to docs/)"
    info, first, _ = code_blocks(ROOT / "README.md")[0]
    assert info == ["bash"]
    assert "pip install -e . && .venv/bin/python -m spacejax.paper --out out/paper" in first
    assert "pip install -e '.[test]' && .venv/bin/python -m pytest -q\n" in first
    for guide in ("docs/README.md", "docs/sweeps.md", "docs/tuning.md",
                  "docs/paper_reproduction.md", "examples/quickstart.ipynb"):
        assert f"]({guide}" in text, guide
    assert "## Speed" not in text, "the speed history lives in docs/performance.md"


def test_docs_are_guides_and_results_are_indexed():
    """docs/ holds guides (one line each in docs/README.md); generated reports live in
    benchmarks/results/, each listed in its README.md with the documents citing it."""
    index = (DOCS / "README.md").read_text()
    guides = sorted(p.name for p in DOCS.glob("*.md") if p.name != "README.md")
    assert len(guides) >= 8
    for g in guides:
        lines = [ln for ln in index.splitlines() if f"]({g})" in ln]
        assert len(lines) == 1, f"docs/README.md should list {g} on one line, found {lines}"
    generated = [p.name for p in DOCS.iterdir() if re.search(r"_20\d{6}|\.json$", p.name)]
    assert not generated, f"dated or generated files in docs/: {generated}"

    results = ROOT / "benchmarks" / "results"
    rows = {}
    for line in (results / "README.md").read_text().splitlines():
        m = re.match(r"\| \[([^\]]+)\]\(", line)
        if m:
            rows[m.group(1)] = line.rsplit("|", 2)[-2]
    # fresh `python -m benchmarks.run` outputs (benchmark_*, git-ignored) are not stored ones
    stored = sorted({p.name.split(".")[0] for p in results.iterdir()
                     if p.is_file() and not p.name.startswith((".", "README", "benchmark_"))})
    assert sorted(Path(r).stem for r in rows) == stored, (sorted(rows), stored)
    for md in _markdown_files():
        if md == results / "README.md":
            continue
        if md.parent == results:
            cited = [ln for ln in _links(md)]
        else:
            cited = [ln for ln in _links(md) if "benchmarks/results/" in ln]
        for link in cited:
            name = Path(link.partition("#")[0]).name
            if name in rows:
                assert md.name in rows[name], f"{name}: cited by {md.relative_to(ROOT)}, " \
                                              f"which its row in the index does not name"
