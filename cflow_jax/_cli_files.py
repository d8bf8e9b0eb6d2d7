"""Reading demonstration files for the command line: labels as success / failure, output paths.

Errors become ``SystemExit("error: ...")`` so the command prints one line, not a traceback.
Nothing here imports jax until a file is actually read.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

SUCCESS_WORDS = ("1", "true", "success", "successful", "positive", "pos", "yes")
FAILURE_WORDS = ("0", "false", "failure", "fail", "failed", "negative", "neg", "no", "near-miss", "near_miss", "nm")


def read_table(path: str):
    """The DemoTable (demos, demo_ids, labels, groups) of a .npz or .csv file."""
    from cflow_jax.data.io import read_demos

    if not Path(path).exists():
        raise SystemExit(f"error: no such file: {path}")
    try:
        return read_demos(path)
    except ValueError as e:
        raise SystemExit(f"error: {e}" if str(path) in str(e) else f"error: {path}: {e}") from None


def success_labels(labels: np.ndarray, path: str) -> np.ndarray:
    """(R,) bool, True = success, from a file's labels: 1 / 0, true / false, success / failure..."""
    words = [str(v).strip().lower() for v in np.asarray(labels).tolist()]
    words = [w[:-2] if w.endswith(".0") else w for w in words]  # 1.0 / 0.0 from float columns
    unknown = sorted({w for w in words if w not in SUCCESS_WORDS + FAILURE_WORDS})
    if unknown:
        raise SystemExit(
            f"error: {path}: labels {unknown} are neither success nor failure: use 1 (success) and 0 (failure)"
        )
    return np.array([w in SUCCESS_WORDS for w in words], bool)


def check_out(path: str, overwrite: bool) -> None:
    """Refuses an output path before any work: it exists (without --overwrite) or is not a checkpoint."""
    from cflow_jax.checkpoint import exists

    p = Path(path)
    if not p.exists():
        return
    if not overwrite:
        raise SystemExit(f"error: {path} already exists: pass --overwrite to replace it, or choose another --out")
    if not p.is_dir() or (any(p.iterdir()) and not exists(p)):
        raise SystemExit(f"error: {path} exists and is not a cflow_jax checkpoint: refusing to replace it; choose another --out")
