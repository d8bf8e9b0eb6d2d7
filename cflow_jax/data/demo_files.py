"""Demonstration files as numpy arrays: ``.npz`` (exact, compact) and CSV (long format).

This module imports numpy alone (no jax), so that the command line checks its input files
before it loads jax. ``cflow_jax.data.io`` turns what it reads into ``Demos``.

NPZ layout: ``x`` (R, T_max, D) padded keyframes (padding zero), ``lengths`` (R,) int32 and,
when given, ``labels``, ``demo_ids`` and ``groups`` (R,) per-sequence values (numbers or
strings; no pickled objects).

CSV layout: one row per keyframe with the columns ``demo_id, keyframe, <D feature columns>``
and optional ``label`` and ``group`` columns (one value per sequence, repeated on its rows).
Header names of these columns are recognised whatever their case and with a plural s
(``Label``, ``labels``, ``LABEL``, ``Demo_ID``, ``groups``...); every other column is a
feature. The rows of one ``demo_id`` form one sequence, ordered by ``keyframe`` (gaps are
allowed, repeats are not); sequences come back in the order in which their ``demo_id``
first appears in the file. Floats are written with ``repr`` so a round trip preserves every
bit of float32 and float64 values.

``demo_id`` names a sequence (distinct within a file); ``group`` names the demonstration it
was drawn from (several keyframe sequences of one recorded demonstration share it). Without
a group column every sequence is its own demonstration: ``DemoArrays.ids``.
"""

from __future__ import annotations

import csv
import os
from typing import NamedTuple, Sequence

import numpy as np

__all__ = ["DemoArrays", "read_arrays", "success_labels", "write_csv", "write_npz"]

_ID_COLUMN = "demo_id"
_KEYFRAME_COLUMN = "keyframe"
_LABEL_COLUMN = "label"
_GROUP_COLUMN = "group"
_RESERVED = (_ID_COLUMN, _KEYFRAME_COLUMN, _LABEL_COLUMN, _GROUP_COLUMN)

SUCCESS_WORDS = ("1", "true", "success", "successful", "positive", "pos", "yes")
FAILURE_WORDS = ("0", "false", "failure", "fail", "failed", "negative", "neg", "no", "near-miss", "near_miss", "nm")


class DemoArrays(NamedTuple):
    """A demonstration file's contents as numpy arrays.

    x: (R, T_max, D) float64, zero padded; lengths: (R,) int32; demo_ids: (R,) distinct
    sequence ids; labels, groups: (R,) or None; feature_names: the D feature columns' names
    (a CSV's header; None for an .npz).
    """

    x: np.ndarray
    lengths: np.ndarray
    demo_ids: np.ndarray
    labels: np.ndarray | None
    groups: np.ndarray | None
    feature_names: tuple[str, ...] | None = None

    @property
    def ids(self) -> np.ndarray:
        """(R,) demonstration of every sequence: the group column, else the demo_id."""
        return self.demo_ids if self.groups is None else self.groups


def _role(name: str) -> str | None:
    """The reserved column a header name spells (case, plural s, '-' or ' ' for '_'), or None."""
    key = name.strip().lower().replace("-", "_").replace(" ", "_")
    for role in _RESERVED:
        if key in (role, role + "s"):
            return role
    return None


def per_sequence(values, num_sequences: int, what: str, entry: str = "entry") -> np.ndarray | None:
    """(R,) numpy array of per-sequence values (numbers or str), or None."""
    if values is None:
        return None
    arr = np.asarray(values)
    if arr.dtype == object:
        arr = arr.astype(str)
    if arr.shape != (num_sequences,):
        raise ValueError(f"{what} must have one {entry} per sequence, shape ({num_sequences},); got shape {arr.shape}")
    if arr.dtype.kind not in "biufU":
        raise ValueError(f"{what} must be numbers or strings; got dtype {arr.dtype}")
    return arr


def success_labels(labels, path="the labels") -> np.ndarray:
    """(R,) bool, True = success, from labels 1 / 0, true / false, success / failure, ...

    Raises ValueError naming ``path`` for a label that is neither."""
    words = [str(v).strip().lower() for v in np.asarray(labels).tolist()]
    words = [w[:-2] if w.endswith(".0") else w for w in words]  # 1.0 / 0.0 from float columns
    unknown = sorted({w for w in words if w not in SUCCESS_WORDS + FAILURE_WORDS})
    if unknown:
        raise ValueError(f"{path}: labels {unknown} are neither success nor failure: use 1 (success) and 0 (failure)")
    return np.array([w in SUCCESS_WORDS for w in words], bool)


def _parse_column(values: list[str], name: str, kinds=(int, float, str)):
    """Parses string cells to an int, float or str numpy array (the first kind that fits all)."""
    for kind in kinds:
        try:
            if kind is int:
                return np.array([int(v) for v in values], dtype=np.int64)
            if kind is float:
                return np.array([float(v) for v in values], dtype=np.float64)
            return np.array(values, dtype=str)
        except ValueError:
            continue
    raise ValueError(f"column {name!r} has values that are not {' or '.join(k.__name__ for k in kinds)}")


def read_arrays(path, kind: str | None = None) -> DemoArrays:
    """Reads a demonstration file (see the module docstring): kind "npz" or "csv", default by
    the file's suffix (``.npz`` or ``.csv``).

    Raises FileNotFoundError for a missing file and ValueError, naming the file (and line),
    for one that is not a demonstration file."""
    if kind is None:
        kind = os.path.splitext(os.fspath(path))[1].lower().lstrip(".")
        if kind not in ("npz", "csv"):
            raise ValueError(f"{path}: demonstrations must be in a .npz or .csv file")
    if not os.path.exists(path):
        raise FileNotFoundError(f"no such demonstration file: {path}")
    return _read_npz(path) if kind == "npz" else _read_csv(path)


# ----------------------------------------------------------------------------- NPZ


def write_npz(path, x: np.ndarray, lengths: np.ndarray, labels=None, demo_ids=None, groups=None) -> None:
    """Writes padded x (R, T_max, D), lengths (R,) and the optional per-sequence arrays (R,)."""
    arrays = {"x": x, "lengths": lengths}
    for name, values in (("labels", labels), ("demo_ids", demo_ids), ("groups", groups)):
        values = per_sequence(values, x.shape[0], name)
        if values is not None:
            arrays[name] = values
    with open(path, "wb") as f:  # an open file keeps numpy from appending '.npz'
        np.savez(f, **arrays)


def _read_npz(path) -> DemoArrays:
    try:
        with np.load(path, allow_pickle=False) as data:
            contents = {k: data[k] for k in data.files}
    except (OSError, ValueError) as e:
        raise ValueError(f"{path} is not a readable .npz file: {e}") from None
    missing = [k for k in ("x", "lengths") if k not in contents]
    if missing:
        raise ValueError(f"{path} lacks the arrays {missing}; found {sorted(contents)}")
    x, lengths = contents["x"], contents["lengths"]
    if x.ndim != 3 or lengths.shape != (x.shape[0],):
        raise ValueError(f"{path}: x must be (R, T_max, D) and lengths (R,); got {x.shape} and {lengths.shape}")
    if x.dtype.kind not in "iuf" or lengths.dtype.kind not in "iu":
        raise ValueError(f"{path}: x must be numeric and lengths integer; got {x.dtype} and {lengths.dtype}")
    if x.shape[0] == 0 or np.any(lengths < 1) or np.any(lengths > x.shape[1]):
        raise ValueError(f"{path}: needs at least one sequence, with lengths in 1..{x.shape[1]}")
    x = np.array(x, dtype=np.float64)
    valid = np.arange(x.shape[1])[None, :] < lengths[:, None]
    if not np.all(np.isfinite(x[valid])):
        raise ValueError(f"{path}: x holds NaN or inf values: remove or impute them")
    x[~valid] = 0
    extra = {name: per_sequence(contents.get(name), x.shape[0], f"{path}: {name}") for name in ("labels", "demo_ids", "groups")}
    ids = extra["demo_ids"] if extra["demo_ids"] is not None else np.arange(x.shape[0])
    return DemoArrays(x, lengths.astype(np.int32), ids, extra["labels"], extra["groups"])


# ----------------------------------------------------------------------------- CSV


def write_csv(path, x: np.ndarray, lengths: np.ndarray, labels=None, demo_ids=None,
              feature_names: Sequence[str] | None = None, groups=None) -> None:
    """Writes one row per valid keyframe of padded x (R, T_max, D): ``demo_id, keyframe, features... [, label] [, group]``."""
    num_sequences, _, num_features = x.shape
    if feature_names is None:
        feature_names = [f"f{d}" for d in range(num_features)]
    feature_names = [str(n) for n in feature_names]
    if len(feature_names) != num_features:
        raise ValueError(f"feature_names must give {num_features} names; got {len(feature_names)}")
    clash = [n for n in feature_names if _role(n) is not None]
    if clash or len(set(feature_names)) != len(feature_names):
        raise ValueError(f"feature_names must be distinct and not in {_RESERVED}; got {feature_names}")
    if demo_ids is None:
        demo_ids = np.arange(num_sequences)
    demo_ids = per_sequence(demo_ids, num_sequences, "demo_ids")
    if len(set(demo_ids.tolist())) != num_sequences:
        raise ValueError("demo_ids must be distinct: each sequence needs its own id (sequences of one demonstration share a group)")
    labels = per_sequence(labels, num_sequences, "labels")
    groups = per_sequence(groups, num_sequences, "groups")
    extra = [(n, v) for n, v in ((_LABEL_COLUMN, labels), (_GROUP_COLUMN, groups)) if v is not None]

    header = [_ID_COLUMN, _KEYFRAME_COLUMN, *feature_names, *(n for n, _ in extra)]
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(header)
        for r in range(num_sequences):
            for t in range(int(lengths[r])):
                row = [str(demo_ids[r].item()), str(t)] + [repr(float(v)) for v in x[r, t]]
                writer.writerow(row + [str(v[r].item()) for _, v in extra])


def _header_roles(path, header: list[str]) -> dict:
    """{role: column index} of the reserved columns; raises on a role given twice."""
    roles: dict = {}
    for i, name in enumerate(header):
        role = _role(name)
        if role is None:
            continue
        if role in roles:
            raise ValueError(f"{path}: columns {header[roles[role]]!r} and {name!r} both name the {role} column")
        roles[role] = i
    missing = [c for c in (_ID_COLUMN, _KEYFRAME_COLUMN) if c not in roles]
    if missing:
        raise ValueError(f"{path}: missing column(s) {missing}; the header is {header}")
    return roles


def _per_demo_column(path, cells: list[str], row_group: np.ndarray, unique_ids: list, what: str) -> np.ndarray:
    """One value per demo from a column repeated on its rows (all rows of a demo must agree)."""
    per_demo = []
    for g, demo_id in enumerate(unique_ids):
        seen = {cells[i] for i in np.flatnonzero(row_group == g)}
        if len(seen) != 1:
            raise ValueError(f"{path}: demo_id {demo_id!r} has different {what}s {sorted(seen)} on its rows")
        per_demo.append(seen.pop())
    return _parse_column(per_demo, what)


def _read_csv(path) -> DemoArrays:
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    rows = [row for row in rows if any(cell.strip() for cell in row)]
    if not rows:
        raise ValueError(f"{path} is empty: expected a header row {_ID_COLUMN},{_KEYFRAME_COLUMN},f0,...")
    header = [h.strip() for h in rows[0]]
    if len(set(header)) != len(header):
        raise ValueError(f"{path}: the header repeats a column name: {header}")
    roles = _header_roles(path, header)
    feature_columns = [i for i in range(len(header)) if i not in roles.values()]
    if not feature_columns:
        raise ValueError(f"{path}: no feature columns besides {_RESERVED}; the header is {header}")
    body = rows[1:]
    if not body:
        raise ValueError(f"{path} has a header but no keyframe rows")
    for line, row in enumerate(body, start=2):
        if len(row) != len(header):
            raise ValueError(f"{path}, line {line}: {len(row)} fields, but the header has {len(header)}")

    ids = [row[roles[_ID_COLUMN]].strip() for row in body]
    ids_parsed = _parse_column(ids, _ID_COLUMN, kinds=(int, str))
    keyframe_col = roles[_KEYFRAME_COLUMN]
    keyframes = np.empty(len(body), dtype=np.int64)
    values = np.empty((len(body), len(feature_columns)), dtype=np.float64)
    for k, (line, row) in enumerate(zip(range(2, len(body) + 2), body)):
        try:
            keyframes[k] = int(row[keyframe_col])
        except ValueError:
            raise ValueError(f"{path}, line {line}: keyframe {row[keyframe_col]!r} is not an integer") from None
        for j, c in enumerate(feature_columns):
            try:
                values[k, j] = float(row[c])
            except ValueError:
                raise ValueError(f"{path}, line {line}: column {header[c]!r} value {row[c]!r} is not numeric") from None
            if not np.isfinite(values[k, j]):
                raise ValueError(
                    f"{path}, line {line}: column {header[c]!r} is {row[c]!r} (NaN or inf): remove or impute it"
                )

    # group rows by demo id, in order of first appearance
    unique_ids, first = np.unique(ids_parsed, return_index=True)
    unique_ids = unique_ids[np.argsort(first)]
    group = {v: g for g, v in enumerate(unique_ids.tolist())}
    row_group = np.array([group[v] for v in ids_parsed.tolist()])
    sequences = []
    for g, demo_id in enumerate(unique_ids.tolist()):
        rows_g = np.flatnonzero(row_group == g)
        kf = keyframes[rows_g]
        uniq, counts = np.unique(kf, return_counts=True)
        if np.any(counts > 1):
            raise ValueError(f"{path}: demo_id {demo_id!r} repeats keyframe index {int(uniq[counts > 1][0])}")
        sequences.append(values[rows_g[np.argsort(kf)]])

    per_demo = {}
    for role in (_LABEL_COLUMN, _GROUP_COLUMN):
        if role in roles:
            cells = [row[roles[role]].strip() for row in body]
            per_demo[role] = _per_demo_column(path, cells, row_group, unique_ids.tolist(), role)

    lengths = np.array([len(s) for s in sequences], dtype=np.int32)
    x = np.zeros((len(sequences), int(lengths.max()), len(feature_columns)), dtype=np.float64)
    for r, s in enumerate(sequences):
        x[r, : len(s)] = s
    names = tuple(header[c] for c in feature_columns)
    return DemoArrays(x, lengths, unique_ids, per_demo.get(_LABEL_COLUMN), per_demo.get(_GROUP_COLUMN), names)
