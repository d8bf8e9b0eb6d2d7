"""The tutorial notebooks in notebooks/: committed executed, reproducible, paired with their sources.

Every notebook is committed with its outputs (so a code host and the docs site show its
results and figures). The test re-executes each one (nbclient, kernel "python3") and checks
that the fresh outputs match the committed ones in substance: the same outputs cell by cell,
of the same kinds, every figure still drawn, and every printed number within a tolerance
(timings such as ``12.3 s`` and version strings excepted). Every notebook has its paired
jupytext source (percent-format ``.py`` beside it) with the same cells.

Edit either side and sync with ``jupytext --sync notebooks/NAME.ipynb``; then write the outputs
with ``python tests/test_notebooks.py notebooks/NAME.ipynb`` (from the repository root, on CPU),
which executes the notebook, stores its outputs and, with ``CFLOW_JAX_WRITE_IMAGES=1``, rewrites
its image in notebooks/images/.
"""

from __future__ import annotations

import os
import re
import sys
import time
from pathlib import Path

import pytest

NOTEBOOK_DIR = Path(__file__).resolve().parent.parent / "notebooks"
NOTEBOOKS = sorted(NOTEBOOK_DIR.glob("*.ipynb"))
CELL_TIMEOUT_S = 300
RTOL, ATOL = 0.05, 0.02  # printed numbers: relative and absolute tolerance

# A timing ("12.3 s", "0.5 ms") or a version ("0.10.2") is not a result: masked before comparing.
# Its padding goes too: a format such as {:5.1f} pads 7.3 and 39.6 differently.
_IGNORED = re.compile(r" *\d+(?:\.\d+)?\s*m?s\b|\d+\.\d+\.\d+\S*")
_NUMBER = re.compile(r"[-+]?(?:\d+\.\d*|\.\d+|\d+)(?:[eE][-+]?\d+)?|\bnan\b|\binf\b")


def execute(nb, path: Path) -> float:
    """Executes the notebook in place (kernel "python3", working directory notebooks/); returns seconds."""
    # nbformat, nbclient and ipykernel are dev dependencies (pyproject): missing ones fail the test.
    import ipykernel  # noqa: F401  (provides the "python3" kernel)
    import nbclient

    # Kernel "python3" = the kernel spec of this environment (whose "python" jupyter_client maps to
    # sys.executable), not one a user-level Jupyter directory may hold for another interpreter.
    os.environ["JUPYTER_PREFER_ENV_PATH"] = "1"
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    # The kernel imports the package of this checkout, not whichever one an editable install names.
    root = str(NOTEBOOK_DIR.parent)
    os.environ["PYTHONPATH"] = os.pathsep.join([root, *filter(None, os.environ.get("PYTHONPATH", "").split(os.pathsep))])
    client = nbclient.NotebookClient(nb, timeout=CELL_TIMEOUT_S, kernel_name="python3", record_timing=False,
                                     resources={"metadata": {"path": str(path.parent)}})
    start = time.perf_counter()
    client.execute()
    return time.perf_counter() - start


def output_summary(output) -> tuple[str, str, list[str]]:
    """(kind, text with numbers masked, numbers) of one cell output; kind names the output type and,
    for streams, the stream, for rich outputs, the richest MIME type ("image/png" for a figure)."""
    if output["output_type"] == "stream":
        kind, text = f"stream:{output['name']}", output["text"]
    elif output["output_type"] == "error":
        kind, text = "error", output.get("ename", "")
    else:
        data = output.get("data", {})
        mime = next((m for m in ("image/png", "text/markdown", "text/html", "text/plain") if m in data), "")
        kind, text = mime, "" if mime == "image/png" else "".join(data.get(mime, ""))
    if kind == "stream:stderr":  # warnings name file paths and line numbers of this machine
        text = " ".join(re.findall(r"\b\w+(?:Warning|Error)\b", text))
    text = _IGNORED.sub("<ignored>", text)
    return kind, _NUMBER.sub("<n>", text), _NUMBER.findall(text)


def merged_streams(outputs) -> list:
    """The outputs with consecutive writes to one stream joined: how a kernel splits a cell's prints
    into stream messages depends on timing, not on what was printed."""
    merged = []
    for o in outputs:
        if o["output_type"] == "stream" and merged and merged[-1]["output_type"] == "stream" and merged[-1]["name"] == o["name"]:
            merged[-1] = {**merged[-1], "text": merged[-1]["text"] + o["text"]}
        else:
            merged.append(o)
    return merged


def differences(committed, fresh) -> list[str]:
    """What differs in substance between two executions of one notebook (empty when they match)."""
    problems = []
    code = [(i, a, b) for i, (a, b) in enumerate(zip(committed.cells, fresh.cells)) if a.cell_type == "code"]
    for i, a, b in code:
        old = [output_summary(o) for o in merged_streams(a.outputs)]
        new = [output_summary(o) for o in merged_streams(b.outputs)]
        if [k for k, _, _ in old] != [k for k, _, _ in new]:
            problems.append(f"cell {i}: outputs {[k for k, _, _ in old]} committed, {[k for k, _, _ in new]} now")
            continue
        for (kind, old_text, old_nums), (_, new_text, new_nums) in zip(old, new):
            if old_text != new_text or len(old_nums) != len(new_nums):
                problems.append(f"cell {i} ({kind}): text differs:\n  committed: {old_text[:300]!r}\n  now:       {new_text[:300]!r}")
                continue
            for x, y in zip(old_nums, new_nums):
                x, y = float(x), float(y)
                if not (x == y or abs(x - y) <= ATOL + RTOL * abs(x)):
                    problems.append(f"cell {i} ({kind}): {x} committed, {y} now")
    return problems


@pytest.mark.notebook
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_reproduces_its_committed_outputs(path: Path, record_property, monkeypatch):
    import nbclient.exceptions
    import nbformat

    # The kernel inherits this process' environment: CPU JAX (as in conftest), and the notebooks do
    # not rewrite their images (only the writer below does, when asked).
    monkeypatch.setenv("JAX_PLATFORMS", os.environ.get("JAX_PLATFORMS", "cpu"))
    monkeypatch.delenv("CFLOW_JAX_WRITE_IMAGES", raising=False)
    from conftest import users_env  # here: running this file as a script must not import conftest

    monkeypatch.setenv("XLA_FLAGS", users_env()["XLA_FLAGS"])  # a notebook runs as a user runs it
    for name in ("JUPYTER_PREFER_ENV_PATH", "PYTHONPATH"):  # execute() sets them for the kernel
        monkeypatch.setenv(name, os.environ.get(name, ""))
    committed = nbformat.read(path, as_version=4)
    fresh = nbformat.read(path, as_version=4)
    try:
        seconds = execute(fresh, path)
    except nbclient.exceptions.CellExecutionError as e:
        pytest.fail(f"{path.name} failed:\n{e}", pytrace=False)
    record_property("notebook_seconds", round(seconds, 1))
    print(f"\n{path.name}: {seconds:.1f} s")
    problems = differences(committed, fresh)
    assert not problems, f"{path.name} no longer gives its committed outputs (rewrite them: see this module's docstring):\n" + "\n".join(problems)


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_is_committed_with_its_outputs_and_a_figure(path: Path):
    import nbformat

    nb = nbformat.read(path, as_version=4)
    code = [c for c in nb.cells if c.cell_type == "code"]
    with_outputs = [c for c in code if c.outputs]
    assert len(with_outputs) >= 0.8 * len(code), f"{path.name}: {len(with_outputs)} of {len(code)} code cells have outputs"
    kinds = [output_summary(o)[0] for c in code for o in c.outputs]
    assert "image/png" in kinds, f"{path.name} shows no figure"
    assert "error" not in kinds, f"{path.name} is committed with an error output"


def test_notebooks_found():
    assert NOTEBOOKS, f"no notebooks in {NOTEBOOK_DIR}"
    assert (NOTEBOOK_DIR / "00_your_data.ipynb") in NOTEBOOKS, "the first notebook starts from the user's own files"
    assert not list(NOTEBOOK_DIR.glob("_make*.py")), "the notebooks are their own sources (jupytext pairs), not generated"


def test_a_changed_number_or_a_lost_figure_is_a_difference():
    import nbformat

    def notebook(text, figure=True):
        outputs = [nbformat.v4.new_output("stream", name="stdout", text=text)]
        if figure:
            outputs.append(nbformat.v4.new_output("display_data", data={"image/png": "iVBOR", "text/plain": "<Figure>"}))
        nb = nbformat.v4.new_notebook()
        nb.cells = [nbformat.v4.new_code_cell("print()", outputs=outputs)]
        return nb

    base = notebook("macro-F1 0.847, fitted in 12.3 s with jax 0.10.2\n")
    assert differences(base, notebook("macro-F1 0.850, fitted in 95.0 s with jax 0.11.0\n")) == []
    assert differences(base, notebook("macro-F1 0.747, fitted in 12.3 s with jax 0.10.2\n"))
    assert differences(base, notebook("macro-F1 0.847 0.1, fitted in 12.3 s with jax 0.10.2\n"))
    assert differences(base, notebook("macro-F1 0.847, fitted in 12.3 s with jax 0.10.2\n", figure=False))
    # Padding around a timing, and one print split into two stream messages, are no difference.
    assert differences(base, notebook("macro-F1 0.847, fitted in  2.3 s with jax 0.10.2\n")) == []
    split = notebook("macro-F1 0.847, fitted in ")
    split.cells[0].outputs.insert(1, nbformat.v4.new_output("stream", name="stdout", text="12.3 s with jax 0.10.2\n"))
    assert differences(base, split) == []
    assert differences(base, notebook("macro-F1 0.847, fitted in 12.3 s with jax 0.10.2\ninference\n"))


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


def drop_image_notes(nb) -> None:
    """Removes the "wrote images/NAME.png" lines a run with CFLOW_JAX_WRITE_IMAGES=1 prints (the test's
    runs do not write images, so the committed outputs must not hold the note)."""
    for cell in nb.cells:
        if cell.cell_type == "code":
            for output in cell.outputs:
                if output["output_type"] == "stream":
                    output["text"] = re.sub(r"^wrote images/\S+\n", "", output["text"], flags=re.M)
            cell.outputs = [o for o in cell.outputs if o["output_type"] != "stream" or o["text"]]


def write_outputs(path: Path) -> None:
    """Executes the notebook at path and stores its outputs in it (the committed form)."""
    import nbformat

    nb = nbformat.read(path, as_version=4)
    seconds = execute(nb, path)
    drop_image_notes(nb)
    nbformat.write(nb, path)
    print(f"{path.name}: executed in {seconds:.1f} s, outputs written")


if __name__ == "__main__":
    for name in sys.argv[1:] or NOTEBOOKS:
        write_outputs(Path(name).resolve())
