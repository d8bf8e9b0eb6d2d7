"""Executes every tutorial notebook in notebooks/ end to end (nbclient, kernel "python3"), and
checks that every notebook has its paired jupytext source (percent-format ``.py`` beside it)
with the same cells.

Edit either side and sync with ``jupytext --sync notebooks/NAME.ipynb`` (the pairing is in the
notebooks' metadata). A notebook fails the test on any cell error. Each run's wall time is printed (see it with
``pytest -s`` or in the report of a failure) and recorded as a ``user_properties`` entry.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest

NOTEBOOK_DIR = Path(__file__).resolve().parent.parent / "notebooks"
NOTEBOOKS = sorted(NOTEBOOK_DIR.glob("*.ipynb"))
CELL_TIMEOUT_S = 300


@pytest.mark.notebook
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_runs(path: Path, record_property, monkeypatch):
    # nbformat, nbclient and ipykernel are dev dependencies (pyproject): missing ones fail the test.
    import ipykernel  # noqa: F401  (provides the "python3" kernel)
    import nbclient
    import nbclient.exceptions
    import nbformat

    # The kernel inherits this process' environment: CPU JAX (as in conftest), and the
    # notebooks do not rewrite the README images (only notebooks/_make_notebooks.py --execute does).
    monkeypatch.setenv("JAX_PLATFORMS", os.environ.get("JAX_PLATFORMS", "cpu"))
    monkeypatch.delenv("CFLOW_JAX_WRITE_IMAGES", raising=False)
    # Kernel "python3" = the kernel spec of this environment (whose "python" jupyter_client maps to
    # sys.executable), not one a user-level Jupyter directory may hold for another interpreter.
    monkeypatch.setenv("JUPYTER_PREFER_ENV_PATH", "1")

    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(
        nb,
        timeout=CELL_TIMEOUT_S,
        kernel_name="python3",
        resources={"metadata": {"path": str(NOTEBOOK_DIR)}},
    )
    start = time.perf_counter()
    try:
        client.execute()
    except nbclient.exceptions.CellExecutionError as e:
        pytest.fail(f"{path.name} failed after {time.perf_counter() - start:.1f} s:\n{e}", pytrace=False)
    seconds = time.perf_counter() - start
    record_property("notebook_seconds", round(seconds, 1))
    print(f"\n{path.name}: {seconds:.1f} s")


def test_notebooks_found():
    assert NOTEBOOKS, f"no notebooks in {NOTEBOOK_DIR}"
    assert not list(NOTEBOOK_DIR.glob("_make*.py")), "the notebooks are their own sources (jupytext pairs), not generated"


def _cells(notebook) -> list[tuple[str, str]]:
    return [(c.cell_type, c.source.strip()) for c in notebook.cells]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_and_its_text_source_are_in_sync(path: Path):
    import jupytext

    source = path.with_suffix(".py")
    assert source.is_file(), f"{path.name} has no paired source {source.name}: run jupytext --set-formats ipynb,py:percent {path}"
    from_ipynb, from_py = jupytext.read(path), jupytext.read(source)
    assert from_ipynb.metadata.get("jupytext", {}).get("formats") == "ipynb,py:percent"
    assert _cells(from_py) == _cells(from_ipynb), f"{path.name} and {source.name} differ: run jupytext --sync {path}"
