"""examples/quickstart.ipynb is stored executed, with its figures, and its outputs are fresh.

* ``test_notebook_is_stored_executed`` (fast): every code cell has outputs, in execution
  order, with no error, the figures are there as PNG, and nothing of this machine (absolute
  paths) is in them.
* ``test_stored_outputs_are_fresh`` (slow): re-executes a copy top to bottom in a kernel of
  *this* interpreter and compares it with the stored notebook, cell by cell: the same kinds
  of output (text, figure, ...) in the same order, and every number printed with the same
  digits (:func:`stale_outputs`). Cells tagged ``environment`` (versions, devices, XLA
  flags) are compared by kind only.

After a change to the notebook or to anything it prints, store it re-executed:
``python tests/test_notebook.py --store``.

The kernel is the ``python3`` kernelspec when it resolves to ``sys.executable`` (jupyter_client
replaces a bare ``python`` in a spec's argv by the running interpreter); otherwise a private
kernelspec for ``sys.executable`` is written to a temporary JUPYTER_PATH, so a fresh
``pip install -e '.[test]'`` venv never runs the notebook in some other Python.
"""

import os
import re
import shutil
import sys
import tempfile
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

NOTEBOOK = Path(__file__).resolve().parents[1] / "examples" / "quickstart.ipynb"
CELL_TIMEOUT_S = 900  # per cell; compilation on a shared 2-core CPU is the slow part
ENV_TAG = "environment"
_BARE_PYTHON = {"python", f"python{sys.version_info[0]}",
                f"python{sys.version_info[0]}.{sys.version_info[1]}"}
# a number as printed: sign, digits, decimals, exponent (also inside names like "5_2")
_NUMBER = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?|\b(?:nan|inf)\b")
_ABSOLUTE_PATH = re.compile(r"(?<![\w.])/(?:home|root|tmp|work|Users|usr|opt|private|var)/")


def _resolves_to_this_python(argv0: str) -> bool:
    if argv0 in _BARE_PYTHON:  # jupyter_client substitutes sys.executable for these
        return True
    return os.path.realpath(argv0) == os.path.realpath(sys.executable)


def kernel_for_this_python(tmp_dir: Path) -> tuple[str, dict]:
    """(kernel name, environment changes) for a kernel that runs ``sys.executable``."""
    from jupyter_client.kernelspec import KernelSpecManager, NoSuchKernel

    try:
        spec = KernelSpecManager().get_kernel_spec("python3")
        if spec.argv and _resolves_to_this_python(spec.argv[0]):
            return "python3", {}
    except NoSuchKernel:
        pass
    from ipykernel.kernelspec import write_kernel_spec

    name = "spacejax-test"
    write_kernel_spec(path=str(tmp_dir / "jupyter" / "kernels" / name))  # argv: sys.executable
    return name, {"JUPYTER_PATH": str(tmp_dir / "jupyter")}


def execute(nb, kernel_name: str, cwd: Path):
    """Run ``nb`` in place (raises CellExecutionError on the first failing cell)."""
    client = nbclient.NotebookClient(nb, kernel_name=kernel_name, timeout=CELL_TIMEOUT_S,
                                     record_timing=False,
                                     resources={"metadata": {"path": str(cwd)}})
    client.execute()
    return nb


def _code_cells(nb):
    return [c for c in nb.cells if c.cell_type == "code"]


def _kinds(cell):
    """The kinds of a cell's outputs, in order: ("stream", name) or (type, mime types).
    Consecutive writes to one stream count as one output, as a notebook shows them (how a
    kernel splits them into messages depends on timing: two prints around a slow import
    arrive as one message or two)."""
    out = []
    for o in cell.outputs:
        if o.output_type == "stream":
            if out and out[-1] == ("stream", o.name):
                continue
            out.append(("stream", o.name))
        else:
            out.append((o.output_type, tuple(sorted(o.get("data", {})))))
    return out


def _printed(cell) -> str:
    """Everything a cell printed as text (streams, text/plain of results), images left out."""
    parts = []
    for o in cell.outputs:
        if o.output_type == "stream":
            parts.append(o.text)
        elif "text/plain" in o.get("data", {}):
            parts.append(o.data["text/plain"])
    return "".join(parts)


def stale_outputs(stored, fresh) -> list[str]:
    """Why ``stored`` is not what ``fresh`` (the same notebook re-executed) shows, per cell:
    other kinds of output, or a printed number whose shown digits differ ([] if fresh)."""
    a, b = _code_cells(stored), _code_cells(fresh)
    if [c.source for c in a] != [c.source for c in b]:
        return ["the code cells differ: not the same notebook"]
    problems = []
    for i, (s, f) in enumerate(zip(a, b), 1):
        where = f"code cell {i} ({s.source.strip().splitlines()[0][:50]!r})"
        if _kinds(s) != _kinds(f):
            problems.append(f"{where}: stored outputs {_kinds(s)}, re-executed {_kinds(f)}")
            continue
        if ENV_TAG in s.metadata.get("tags", []):
            continue
        ns, nf = _NUMBER.findall(_printed(s)), _NUMBER.findall(_printed(f))
        if ns != nf:
            diff = [(x, y) for x, y in zip(ns, nf) if x != y][:5]
            problems.append(f"{where}: printed numbers changed (stored, now): "
                            f"{diff or (len(ns), len(nf))}")
    return problems


# --------------------------------------------------------------------------- tests


def test_notebook_is_stored_executed():
    nb = nbformat.read(NOTEBOOK, as_version=4)
    nbformat.validate(nb)
    assert nb.metadata.kernelspec.name == "python3"
    code = _code_cells(nb)
    assert len(code) >= 8, "the notebook has lost its code cells"
    assert [c.execution_count for c in code] == list(range(1, len(code) + 1)), \
        "not stored from one top-to-bottom run"
    for c in code:
        assert c.outputs, f"no stored output: {c.source[:60]!r}"
        assert not [o for o in c.outputs if o.output_type == "error"], c.source[:60]
    images = [o for c in code for o in c.outputs if "image/png" in o.get("data", {})]
    assert len(images) >= 5, f"expected the figures stored as PNG, found {len(images)}"
    text = "".join(_printed(c) for c in code)
    assert "dITAE/deps" in text and "SMFTC (tuned)" in text and "nan" not in text.lower()
    assert not _ABSOLUTE_PATH.search(text), _ABSOLUTE_PATH.search(text).group(0)
    assert not [c for c in code if c.metadata.get("execution")], "timing metadata stored"


def test_staleness_check_sees_a_changed_number_and_a_removed_output():
    stored = nbformat.read(NOTEBOOK, as_version=4)
    assert stale_outputs(stored, nbformat.read(NOTEBOOK, as_version=4)) == []
    cells = [c for c in _code_cells(stored) if ENV_TAG not in c.metadata.get("tags", [])
             and any(o.output_type == "stream" for o in c.outputs)]
    target = next(o for o in cells[0].outputs if o.output_type == "stream")
    digits = [m for m in _NUMBER.finditer(target.text) if re.search(r"[1-9]", m.group(0))]
    assert digits, target.text
    m = digits[-1]
    last = m.group(0)[-1]
    changed = nbformat.read(NOTEBOOK, as_version=4)
    out = next(o for o in [c for c in _code_cells(changed) if c.source == cells[0].source][0]
               .outputs if o.output_type == "stream")
    out.text = (target.text[:m.end() - 1] + ("1" if last != "1" else "2")
                + target.text[m.end():])  # the last shown digit of one number
    assert stale_outputs(changed, stored) and "printed numbers changed" in \
        stale_outputs(changed, stored)[0]
    removed = nbformat.read(NOTEBOOK, as_version=4)
    with_figure = [c for c in _code_cells(removed)
                   if any("image/png" in o.get("data", {}) for o in c.outputs)]
    with_figure[0].outputs = []
    assert "stored outputs []" in stale_outputs(removed, stored)[0]


@pytest.mark.slow  # ~2 min: five rollout compilations (two controllers, vmap, JVP, tuned)
def test_stored_outputs_are_fresh(tmp_path, monkeypatch):
    monkeypatch.setenv("MPLBACKEND", "Agg")
    monkeypatch.delenv("SPACEJAX_TUNED_GAINS", raising=False)
    name, env = kernel_for_this_python(tmp_path)
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    work = tmp_path / "run"
    work.mkdir()  # no tuned_gains.json here: the notebook uses the shipped gains, as stored
    stored = nbformat.read(NOTEBOOK, as_version=4)
    fresh = nbformat.read(NOTEBOOK, as_version=4)
    fresh.cells.append(nbformat.v4.new_code_cell("import sys; print(sys.executable)"))
    execute(fresh, name, work)
    exe = fresh.cells.pop().outputs[0].text.strip()
    assert os.path.realpath(exe) == os.path.realpath(sys.executable), exe
    problems = stale_outputs(stored, fresh)
    assert not problems, ("examples/quickstart.ipynb is stale; store it re-executed with "
                          "`python tests/test_notebook.py --store`:\n" + "\n".join(problems))


def store_executed(path: Path = NOTEBOOK) -> None:
    """Re-execute the notebook top to bottom (working directory: its folder) and store it
    with its outputs."""
    os.environ.setdefault("MPLBACKEND", "Agg")
    os.environ.pop("SPACEJAX_TUNED_GAINS", None)
    if (path.parent / "tuned_gains.json").exists():
        raise SystemExit(f"{path.parent / 'tuned_gains.json'} exists: the stored notebook "
                         f"shows the shipped gains; move it away first")
    with tempfile.TemporaryDirectory() as tmp:
        name, env = kernel_for_this_python(Path(tmp))
        os.environ.update(env)
        nb = nbformat.read(path, as_version=4)
        for c in _code_cells(nb):
            c.outputs, c.execution_count = [], None
        execute(nb, name, path.parent)
    nb.metadata.kernelspec = {"display_name": "Python 3", "language": "python", "name": "python3"}
    nbformat.validate(nb)
    tmp_file = path.with_suffix(".ipynb.tmp")
    nbformat.write(nb, tmp_file)
    shutil.move(tmp_file, path)
    print(f"stored {path.name} executed ({len(_code_cells(nb))} code cells)")


if __name__ == "__main__":
    if sys.argv[1:] != ["--store"]:
        raise SystemExit("usage: python tests/test_notebook.py --store")
    store_executed()
