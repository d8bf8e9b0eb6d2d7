"""The README is a short guide whose own-data example runs as written, twice in a fresh directory
with the same output each time (the second run loads its compiled programs from the cache and
finds the first run's files), and the API tour of the docs runs as written."""

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import users_env

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
TOUR = ROOT / "docs" / "tour.md"
OWN_DATA = "## Your own data in ten lines"


def _section(text: str, heading: str) -> str:
    start = text.index(heading)
    end = text.find("\n## ", start + len(heading))
    return text[start:] if end < 0 else text[start:end]


def _python_blocks(section: str) -> list[str]:
    return re.findall(r"```python\n(.*?)```", section, re.S)


def _run(script: str, tmp_path: Path, times: int) -> list[str]:
    """Runs the script ``times`` times in tmp_path (a later run finds the earlier one's files); returns the stdouts."""
    path = tmp_path / "example.py"
    path.write_text(script)
    # The compilation cache on, as a user has it by default (own directory): the second run loads its programs.
    env = users_env(PYTHONPATH=str(ROOT), CFLOW_JAX_CACHE_DIR=str(tmp_path / "xla"))
    printed = []
    for _ in range(times):
        proc = subprocess.run([sys.executable, str(path)], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=900)
        assert proc.returncode == 0, proc.stderr[-2000:]
        printed.append(proc.stdout)
    assert all(p == printed[0] for p in printed)  # the same figures from a fresh process (keys fix everything)
    assert any((tmp_path / "xla").iterdir())
    return printed


def test_readme_is_a_short_guide_with_the_own_data_example_early():
    lines = README.read_text().splitlines()
    assert len(lines) <= 300, f"README.md has {len(lines)} lines; the guide keeps to 300 (details go to docs/)"
    start = next(i for i, line in enumerate(lines) if line.startswith(OWN_DATA))
    assert start < 120, f"the own-data workflow starts at line {start + 1}; it belongs in the first 120"
    data_block, example = _python_blocks(_section(README.read_text(), OWN_DATA))
    code = [line for line in example.splitlines() if line.strip() and not line.lstrip().startswith("#")]
    assert len(code) <= 10, f"the own-data example has {len(code)} lines of code"


@pytest.mark.slow
def test_readme_own_data_example_runs_twice_and_judges_the_new_executions(tmp_path):
    import cflow_jax as cj

    data_block, example = _python_blocks(_section(README.read_text(), OWN_DATA))
    printed = _run(data_block + "\n" + example, tmp_path, times=2)
    _, _, labels = cj.load_csv(tmp_path / "new.csv")
    verdicts = np.array(re.search(r"verdicts \[([01 ]+)\]", printed[0]).group(1).split(), int)
    p_values = np.array(re.search(r"p-values \[([^\]]+)\]", printed[0]).group(1).split(), float)
    # every failure caught; a success passes unless it is less typical of the training successes
    # than the anchor's rate (the text: the second new success, p = 0.05)
    np.testing.assert_array_equal(verdicts[labels == 0], 0)
    np.testing.assert_array_equal(verdicts[labels == 1] == 1, p_values[labels == 1] > 0.05)
    assert np.flatnonzero((labels == 1) & (verdicts == 0)).tolist() == [1]
    assert np.all(p_values[labels == 0] < 0.01)
    proba = np.array(re.search(r"p\(success\) \[([^\]]+)\]", printed[0]).group(1).split(), float)
    assert np.all(proba[verdicts == 1] >= 0.5) and np.all(proba[verdicts == 0] <= 0.5)  # printed to 2 decimals
    streamed = re.findall(r"\(([0-9.]+), (True|False)\)", re.search(r"streamed \[(.*)\]", printed[0]).group(1))
    assert float(streamed[-1][0]) == pytest.approx(proba[-1], abs=0.011)  # the stream ends where predict_proba does
    assert float(streamed[-1][0]) < 0.5  # the last new execution is a failure
    restored = cj.load(tmp_path / "runs" / "my_monitor")
    new, _, _ = cj.load_csv(tmp_path / "new.csv")
    np.testing.assert_array_equal(np.asarray(restored.predict(new)).astype(int), verdicts)


@pytest.mark.slow
def test_api_tour_runs_and_prints_its_f1(tmp_path):
    (example,) = _python_blocks(TOUR.read_text())
    printed = _run(example, tmp_path, times=1)
    f1 = float(re.search(r"test macro-F1 ([0-9.]+)", printed[0]).group(1))
    assert 0.0 <= f1 <= 1.0
    assert re.search(r"capacity level \d of \[", printed[0])
    assert (tmp_path / "runs" / "angle_k5").is_dir()
