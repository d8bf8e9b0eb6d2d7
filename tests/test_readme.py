"""The README's ten-line example runs as written, twice in the same directory, and prints its F1."""

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"


def _example() -> str:
    text = README.read_text()
    section = text[text.index("## Ten lines of the public API") :]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


@pytest.mark.slow
def test_readme_example_runs_twice_and_prints_its_f1(tmp_path):
    script = tmp_path / "example.py"
    script.write_text(_example())
    # The compilation cache on, as a user has it by default (own directory): the second run loads its programs.
    env = {**os.environ, "PYTHONPATH": str(README.parent), "CFLOW_JAX_CACHE_DIR": str(tmp_path / "xla")}
    printed = []
    for _ in range(2):  # the second run finds runs/ already there
        proc = subprocess.run([sys.executable, str(script)], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=900)
        assert proc.returncode == 0, proc.stderr[-2000:]
        f1 = float(re.search(r"test macro-F1 ([0-9.]+)", proc.stdout).group(1))
        assert 0.0 <= f1 <= 1.0
        assert re.search(r"capacity level \d of \[", proc.stdout)
        printed.append(proc.stdout)
    assert printed[0] == printed[1]  # the same figures from a fresh process (keys fix everything)
    assert (tmp_path / "runs" / "angle_k5").is_dir()
    assert any((tmp_path / "xla").iterdir())
