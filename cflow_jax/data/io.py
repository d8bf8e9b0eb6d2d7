"""Saving and loading keyframe demonstrations: ``.npz`` (exact, compact) and CSV (long format).

The layouts are ``cflow_jax.data.demo_files``'s. Every loader returns Demos that carry
their demonstration ids (``Demos.ids``): the file's ``group`` column, or without one its
``demo_id`` (every sequence its own demonstration); the savers write ``Demos.ids`` as the
group column unless ``groups`` are given, so a round trip keeps them.

* ``load_npz`` / ``load_csv``: Demos and the per-sequence labels (and, for CSV, demo_ids).
* ``read_demos(path)``: either format into a ``DemoTable`` (demos, demo_ids, labels, groups).
* ``load_labelled(path)``: a file of labelled executions as the ``LasaKeyframes`` that
  ``cj.datasets.lasa_keyframes`` returns (successes, failures, their ids), ready for
  ``cj.datasets.train_test_split``, ``cj.fit`` and ``cj.fit_monitor``.
"""

from __future__ import annotations

import os
from typing import NamedTuple, Sequence

import jax.numpy as jnp
import numpy as np

from cflow_jax.data.demo_files import DemoArrays, read_arrays, success_labels, write_csv, write_npz
from cflow_jax.data.demos import Demos, as_demos, default_float_dtype
from cflow_jax.data.lasa import LasaKeyframes

__all__ = ["save_npz", "load_npz", "save_csv", "load_csv", "read_demos", "load_labelled", "to_table", "DemoTable"]


class DemoTable(NamedTuple):
    """A demonstration file's contents. demos: R sequences (with ids); demo_ids: (R,); labels, groups: (R,) or None."""

    demos: Demos
    demo_ids: np.ndarray
    labels: np.ndarray | None
    groups: np.ndarray | None


def _padded_numpy(demos: Demos, groups) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Padded x with padding set to zero, int32 lengths, and groups (default: the Demos' ids), as numpy arrays."""
    demos = as_demos(demos)
    x = np.array(demos.x)
    lengths = np.asarray(demos.lengths).astype(np.int32)
    x[np.arange(x.shape[1])[None, :] >= lengths[:, None]] = 0
    return x, lengths, demos.ids if groups is None else groups


def to_table(arrays: DemoArrays) -> DemoTable:
    """The DemoTable of a file read by ``demo_files.read_arrays``: Demos in the default float dtype, with ids."""
    x = np.asarray(arrays.x).astype(default_float_dtype(), copy=False)
    demos = Demos(x=jnp.asarray(x), lengths=jnp.asarray(arrays.lengths.astype(np.int32)), ids=arrays.ids)
    return DemoTable(as_demos(demos), arrays.demo_ids, arrays.labels, arrays.groups)


def read_demos(path, kind: str | None = None) -> DemoTable:
    """Reads a ``.npz`` or ``.csv`` demonstration file (layouts: ``cflow_jax.data.demo_files``;
    kind "npz" or "csv", default by the suffix)."""
    return to_table(read_arrays(path, kind))


def save_npz(demos: Demos, path, labels=None, demo_ids=None, groups=None) -> None:
    """Writes padded ``x`` (R, T_max, D), ``lengths`` (R,) and optional per-sequence ``labels``,
    ``demo_ids`` and ``groups`` (R,) to ``path`` (groups default: ``demos.ids``)."""
    x, lengths, groups = _padded_numpy(demos, groups)
    write_npz(path, x, lengths, labels=labels, demo_ids=demo_ids, groups=groups)


def load_npz(path) -> tuple[Demos, np.ndarray, np.ndarray | None]:
    """Reads a file written by :func:`save_npz`: returns (Demos with ids, demo_ids (R,), labels (R,) or None),
    the tuple :func:`load_csv` returns (demo_ids default 0..R-1 where the file has none)."""
    table = read_demos(path, "npz")
    return table.demos, table.demo_ids, table.labels


def save_csv(demos: Demos, path, labels=None, demo_ids=None, feature_names: Sequence[str] | None = None, groups=None) -> None:
    """Writes one row per valid keyframe: ``demo_id, keyframe, features... [, label] [, group]``.

    demos: R sequences of D features; labels: optional (R,) per-sequence labels;
    demo_ids: optional (R,) distinct ids (default 0..R-1); feature_names: optional D column
    names (default ``f0..f{D-1}``); groups: optional (R,) demonstration of each sequence
    (default ``demos.ids``; sequences of one group are held out together).
    """
    x, lengths, groups = _padded_numpy(demos, groups)
    write_csv(path, x, lengths, labels=labels, demo_ids=demo_ids, feature_names=feature_names, groups=groups)


def load_csv(path) -> tuple[Demos, np.ndarray, np.ndarray | None]:
    """Reads a long-format CSV: returns (Demos with ids, demo_ids (R,), labels (R,) or None).

    Every column other than ``demo_id``, ``keyframe``, ``label`` and ``group`` (in any of
    their spellings, see ``cflow_jax.data.demo_files``) is a feature, in header order.
    demo_ids and labels are int arrays when all values are integers, else float (labels
    only) or str. ``demos.ids`` is the group column, else the demo_ids.
    """
    table = read_demos(path, "csv")
    return table.demos, table.demo_ids, table.labels


def load_labelled(path) -> LasaKeyframes:
    """A ``.csv`` or ``.npz`` file of labelled executions as ``cj.datasets.lasa_keyframes`` gives LASA.

    The file needs a label column (1 / 0, true / false, success / failure, ...) with at least
    one success and one failure. Returns LasaKeyframes(success, near_miss, success_ids,
    near_miss_ids, shape): the label-1 and the label-0 sequences as Demos that carry their
    demonstration ids (the group column, else each sequence's demo_id), those ids, and the
    file's name without its suffix as ``shape``.
    """
    table = read_demos(path)
    if table.labels is None:
        raise ValueError(f"{path} has no label column: label every sequence 1 (success) or 0 (failure), "
                         "or read unlabelled demos with cj.load_csv / cj.load_npz")
    success = success_labels(table.labels, path)
    for wanted, name in ((True, "success (label 1)"), (False, "failure (label 0)")):
        if not np.any(success == wanted):
            raise ValueError(f"{path} has no {name} sequence: a labelled file needs both kinds")
    pos, neg = table.demos[np.flatnonzero(success)], table.demos[np.flatnonzero(~success)]
    name = os.path.splitext(os.path.basename(os.fspath(path)))[0]
    return LasaKeyframes(success=pos, near_miss=neg, success_ids=pos.ids, near_miss_ids=neg.ids, shape=name)
