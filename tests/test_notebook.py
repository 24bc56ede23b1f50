"""examples/quickstart.ipynb runs top to bottom in a kernel of *this* interpreter.

The kernel is the ``python3`` kernelspec when it resolves to ``sys.executable`` (jupyter_client
replaces a bare ``python`` in a spec's argv by the running interpreter); otherwise a private
kernelspec for ``sys.executable`` is written to a temporary JUPYTER_PATH, so a fresh
``pip install -e '.[test]'`` venv never runs the notebook in some other Python.
"""

import json
import os
import shutil
import sys
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

NOTEBOOK = Path(__file__).resolve().parents[1] / "examples" / "quickstart.ipynb"
CELL_TIMEOUT_S = 900  # per cell; compilation on a shared 2-core CPU is the slow part
_BARE_PYTHON = {"python", f"python{sys.version_info[0]}",
                f"python{sys.version_info[0]}.{sys.version_info[1]}"}


def _resolves_to_this_python(argv0: str) -> bool:
    if argv0 in _BARE_PYTHON:  # jupyter_client substitutes sys.executable for these
        return True
    return os.path.realpath(argv0) == os.path.realpath(sys.executable)


@pytest.fixture
def kernel_name(tmp_path, monkeypatch):
    from jupyter_client.kernelspec import KernelSpecManager, NoSuchKernel

    try:
        spec = KernelSpecManager().get_kernel_spec("python3")
        if spec.argv and _resolves_to_this_python(spec.argv[0]):
            return "python3"
    except NoSuchKernel:
        pass
    from ipykernel.kernelspec import write_kernel_spec

    name = "spacejax-test"
    write_kernel_spec(path=str(tmp_path / "jupyter" / "kernels" / name))  # argv: sys.executable
    monkeypatch.setenv("JUPYTER_PATH", str(tmp_path / "jupyter"))
    assert KernelSpecManager().get_kernel_spec(name).argv[0] == sys.executable
    return name


def test_notebook_is_stored_without_outputs():
    nb = nbformat.read(NOTEBOOK, as_version=4)
    nbformat.validate(nb)
    assert nb.metadata.kernelspec.name == "python3"
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code, "the notebook has no code cells"
    for c in code:
        assert c.outputs == [] and c.execution_count is None, c.source[:60]


@pytest.mark.slow  # ~1-2 min: four rollout compilations (two controllers, vmap, JVP)
def test_quickstart_executes(kernel_name, tmp_path, monkeypatch):
    monkeypatch.setenv("MPLBACKEND", "Agg")
    monkeypatch.delenv("SPACEJAX_TUNED_GAINS", raising=False)
    work = tmp_path / "run"
    work.mkdir()
    shutil.copy(NOTEBOOK, work / NOTEBOOK.name)
    # a tuned_gains.json in the working directory exercises the loading branch; its gains
    # are the paper's, so that run reuses the compiled SMFTC rollout
    (work / "tuned_gains.json").write_text(json.dumps({"gains": dict(
        k11=0.15, k12=0.8, k21=0.1, k22=0.2, alpha=4.5, Gamma=0.1, eps=3.0), "loss": [1.0]}))

    nb = nbformat.read(work / NOTEBOOK.name, as_version=4)
    nb.cells.append(nbformat.v4.new_code_cell("import sys; print(sys.executable)"))
    client = nbclient.NotebookClient(nb, kernel_name=kernel_name, timeout=CELL_TIMEOUT_S,
                                     resources={"metadata": {"path": str(work)}})
    client.execute()  # raises CellExecutionError on the first failing cell

    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    exe = nb.cells[-1].outputs[0].text.strip()
    assert os.path.realpath(exe) == os.path.realpath(sys.executable), exe
    images = [o for o in outputs if "image/png" in o.get("data", {})]
    assert len(images) >= 5, f"expected the figures to render, got {len(images)} images"
    text = "".join(o.get("text", "") for o in outputs)
    assert "dITAE/deps" in text and "SMFTC (tuned)" in text and "nan" not in text.lower()
