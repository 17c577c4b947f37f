"""The notebooks run from top to bottom on their tiny settings (a real Jupyter kernel)."""

from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOKS = sorted((Path(__file__).parents[1] / "notebooks").glob("*.ipynb"))


def test_there_are_notebooks():
    assert NOTEBOOKS


@pytest.mark.slow  # ~27 s on 2 cores: CI runs it (.ci/run), make test does not
@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_executes(path, tmp_path, monkeypatch):
    monkeypatch.setenv("SAFEPRED_NOTEBOOK_DIR", str(tmp_path))
    monkeypatch.delenv("MPLBACKEND", raising=False)  # the kernel's inline backend shows figures
    nb = nbformat.read(path, as_version=4)
    NotebookClient(nb, timeout=600, kernel_name="python3",
                   resources={"metadata": {"path": str(tmp_path)}}).execute()
    outputs = [o for cell in nb.cells if cell.cell_type == "code" for o in cell.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    # the monitor replay drew its figure and the pyfunc model answered with a table
    assert any("image/png" in o.get("data", {}) for o in outputs)
    assert any("p_safe" in o.get("data", {}).get("text/plain", "") for o in outputs)
    assert list(tmp_path.glob("mlruns/mlflow.db"))
