"""Every notebook in notebooks/ runs top to bottom without an error, in a fresh kernel and
a temporary working directory, within its time budget (issue 6: at most 3 minutes each on
2 cores; here they take well under one).

Needs the `test` extra (nbclient, nbformat, ipykernel); skipped only where those are not
installed. The kernel is the "python3" kernel of the running interpreter (ipykernel's
built-in spec), so the notebooks see the same environment as the tests.
"""

import time
from pathlib import Path

import pytest

NOTEBOOKS = sorted((Path(__file__).resolve().parents[2] / "notebooks").glob("*.ipynb"))
BUDGET_S = 180.0


def test_there_are_notebooks():
    names = [p.name for p in NOTEBOOKS]
    for stem in ("01_model_and_energies", "02_solving_with_handles",
                 "03_differentiable_pipeline", "04_benchmarks", "05_fitting_scans"):
        assert f"{stem}.ipynb" in names


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_executes(path, tmp_path, monkeypatch):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    pytest.importorskip("ipykernel")

    nb = nbformat.read(path, as_version=4)
    # The kernel inherits this environment: figures go to the notebook's inline backend
    # (headless), and JAX stays on the CPU the way the rest of the suite runs it.
    monkeypatch.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    monkeypatch.setenv("PYDEVD_DISABLE_FILE_VALIDATION", "1")
    client = nbclient.NotebookClient(
        nb,
        kernel_name="python3",
        timeout=int(BUDGET_S),  # per cell
        resources={"metadata": {"path": str(tmp_path)}},
    )
    start = time.perf_counter()
    client.execute()  # raises CellExecutionError, with the failing cell, on any error
    elapsed = time.perf_counter() - start
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
              if o.get("output_type") == "error"]
    assert not errors, errors
    assert elapsed < BUDGET_S, f"{path.name} took {elapsed:.0f} s (budget {BUDGET_S:.0f} s)"
    print(f"{path.name}: {elapsed:.1f} s")
