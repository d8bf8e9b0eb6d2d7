"""Reading demonstration files for the command line: labels as success / failure, output paths.

Errors become ``SystemExit("error: ...")`` so the command prints one line, not a traceback.
Files are read and checked with numpy alone (``cflow_jax.data.demo_files``); jax is
imported only when a table's ``demos`` are first used, so a bad file or path fails in a
fraction of a second.
"""

from __future__ import annotations

import functools
import os
from pathlib import Path

import numpy as np

from cflow_jax.data.demo_files import DemoArrays, read_arrays
from cflow_jax.data.demo_files import success_labels as _success_labels

CHECKPOINT_META_FILE = "cflow_jax.json"  # storage.codec.META_FILE (a test checks they agree), without jax


class FileTable:
    """A demonstration file read and checked: demo_ids, labels, groups (numpy; ``cflow_jax.data.io.DemoTable``'s
    fields), feature_names (a CSV's header, else None) and ``demos``, built (with their ids) on first use."""

    def __init__(self, arrays: DemoArrays):
        self.arrays = arrays
        self.demo_ids, self.labels, self.groups = arrays.demo_ids, arrays.labels, arrays.groups
        self.feature_names = arrays.feature_names

    @functools.cached_property
    def demos(self):
        from cflow_jax.data.io import to_table

        return to_table(self.arrays).demos


@functools.lru_cache(maxsize=32)
def _read(path: str, stamp: tuple) -> FileTable:
    """stamp: the file's (absolute path, mtime, size), the cache key."""
    return FileTable(read_arrays(path))


def read_table(path: str) -> FileTable:
    """The table of a .npz or .csv file (read once per process while the file is unchanged)."""
    if not Path(path).exists():
        raise SystemExit(f"error: no such file: {path}")
    stat = os.stat(path)
    try:
        return _read(path, (os.path.abspath(path), stat.st_mtime_ns, stat.st_size))
    except ValueError as e:
        raise SystemExit(f"error: {e}" if str(path) in str(e) else f"error: {path}: {e}") from None


def success_labels(labels: np.ndarray, path: str) -> np.ndarray:
    """(R,) bool, True = success, from a file's labels: 1 / 0, true / false, success / failure..."""
    try:
        return _success_labels(labels, path)
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None


def is_checkpoint(path) -> bool:
    """Whether path is a cflow_jax checkpoint directory (of any kind), without importing jax."""
    p = Path(path)
    return p.is_dir() and (p / CHECKPOINT_META_FILE).is_file()


def check_checkpoint(path: str, what: str = "--model") -> None:
    """Refuses a path that holds no checkpoint, before any work (loading it imports jax)."""
    if not Path(path).exists():
        raise SystemExit(f"error: {what} {path}: no such checkpoint directory")
    if not is_checkpoint(path):
        raise SystemExit(f"error: {what} {path} is not a cflow_jax checkpoint (no {CHECKPOINT_META_FILE}): "
                         "give the directory that cflow-jax fit --out (or monitor --save) wrote")


def check_out(path: str, overwrite: bool) -> None:
    """Refuses an output path before any work: it exists (without --overwrite) or is not a checkpoint."""
    p = Path(path)
    if not p.exists():
        return
    if not overwrite:
        raise SystemExit(f"error: {path} already exists: pass --overwrite to replace it, or choose another --out")
    if not p.is_dir() or (any(p.iterdir()) and not is_checkpoint(p)):
        raise SystemExit(f"error: {path} exists and is not a cflow_jax checkpoint: refusing to replace it; choose another --out")
