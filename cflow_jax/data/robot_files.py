"""What the robot-format loaders share (``rosbag``, ``lerobot``, ``robomimic``).

Optional readers with an ImportError that names the extra to install; labels from a dict, a
CSV file or the demonstrations' names; keyframes of each recorded trajectory; and the
loaders' return values: ``(demos, demo_ids, labels)`` as ``cj.load_csv`` gives, or with
``labelled=True`` the ``LasaKeyframes`` that ``cj.load_labelled`` gives.
"""

from __future__ import annotations

import csv
import importlib
import os
import re
from typing import Mapping

import numpy as np

from cflow_jax.data.demo_files import success_labels

LABELS_FROM_NAMES = "names"
FAILURE_NAME_WORDS = ("fail", "unsuccess", "near_miss", "near-miss", "nearmiss")
SUCCESS_NAME_WORDS = ("success", "succ")


def require(module: str, extra: str, package: str):
    """Imports an optional reader, or raises ImportError saying which extra installs it."""
    try:
        return importlib.import_module(module)
    except ImportError as e:
        raise ImportError(f"this loader needs {package}: pip install 'cflow_jax[{extra}]' "
                          f"(or pip install {package}); importing {module} failed: {e}") from None


def label_from_name(name: str) -> int:
    """1 for a name holding "success" / "succ", 0 for one holding "fail", "unsuccess" or
    "near_miss" (checked first); any other name raises ValueError."""
    lowered = str(name).lower()
    if any(w in lowered for w in FAILURE_NAME_WORDS):
        return 0
    if any(w in lowered for w in SUCCESS_NAME_WORDS):
        return 1
    raise ValueError(f"cannot tell a label from the name {name!r}: name successes with 'success' and failures "
                     "with 'fail' (or 'near_miss'), or pass labels as a dict or a CSV file (demo_id,label)")


def read_label_csv(path) -> dict:
    """{demo_id: label} from a CSV file with columns demo_id and label (any case, plural s)."""
    with open(path, newline="") as f:
        rows = [row for row in csv.reader(f) if any(cell.strip() for cell in row)]
    if not rows:
        raise ValueError(f"{path} is empty: expected the header demo_id,label")
    header = [re.sub(r"[-\s]", "_", h.strip().lower()).removesuffix("s") for h in rows[0]]
    if "demo_id" not in header or "label" not in header:
        raise ValueError(f"{path}: a label file needs the columns demo_id and label; the header is {rows[0]}")
    i, j = header.index("demo_id"), header.index("label")
    return {row[i].strip(): row[j].strip() for row in rows[1:]}


def _lookup(mapping: Mapping, keys) -> object:
    for key in keys:
        for candidate in (key, str(key)):
            if candidate in mapping:
                return mapping[candidate]
    raise KeyError(keys[0])


def resolve_labels(labels, ids, names=None, source: str = "the data") -> np.ndarray | None:
    """(R,) int labels (1 success, 0 failure) of the sequences ``ids`` (R,), or None.

    labels: None; a dict {id or name: label}; a path to a CSV file (demo_id,label); "names"
        (``label_from_name`` of each name); or R labels in order. Labels may be 1 / 0, true /
        false, success / failure, ... (``demo_files.success_labels``). names: (R,) the name
        behind each id (a bag's name for its episodes; default the ids), also tried as keys.
    """
    if labels is None:
        return None
    names = list(ids) if names is None else list(names)
    if isinstance(labels, str) and labels == LABELS_FROM_NAMES:
        return np.array([label_from_name(n) for n in names], dtype=np.int64)
    if isinstance(labels, (str, os.PathLike)):
        if not os.path.isfile(labels):
            raise ValueError(f"labels {str(labels)!r} is neither a file (a CSV of demo_id,label) nor {LABELS_FROM_NAMES!r}")
        source, labels = os.fspath(labels), read_label_csv(labels)
    if isinstance(labels, Mapping):
        values, missing = [], []
        for key, name in zip(ids, names):
            try:
                values.append(_lookup(labels, [key, name]))
            except KeyError:
                missing.append(str(key))
        if missing:
            raise ValueError(f"{source}: no label for {missing[:10]}{' ...' if len(missing) > 10 else ''}; "
                             f"labels are given for {sorted(map(str, labels))[:10]}")
        labels = values
    labels = np.asarray(labels)
    if labels.shape != (len(ids),):
        raise ValueError(f"labels must give one label per sequence ({len(ids)}); got shape {labels.shape}")
    return success_labels(labels, source).astype(np.int64)


def keyframe_options(spec) -> dict | None:
    """``keyframes()`` arguments from a loader's keyframes argument: None, a method name or a dict."""
    if spec is None:
        return None
    if isinstance(spec, str):
        return {"method": spec}
    if isinstance(spec, Mapping):
        return dict(spec)
    raise ValueError(f"keyframes must be None, a method name or a dict of keyframes() arguments; got {spec!r}")


def finish(sequences, ids, times, keyframes_spec, labels, names=None, source: str = "", labelled: bool = False,
           dataset_name: str = "demos"):
    """The loaders' return value from R recorded (T_i, D) trajectories with (T_i,) times.

    Keyframes each trajectory when asked; returns (Demos with ids, demo_ids (R,), labels (R,)
    int or None), or with labelled the LasaKeyframes split by label."""
    from cflow_jax.data.demos import Demos
    from cflow_jax.data.keyframes import keyframes

    if not sequences:
        raise ValueError(f"{source}: no demonstration to load")
    options = keyframe_options(keyframes_spec)
    if options is not None:
        picked = []
        for seq, t, demo_id in zip(sequences, times, ids):
            if t is not None:  # repeated timestamps (one receive time for two messages): keep the first
                keep = np.concatenate([[True], np.diff(t) > 0])
                seq, t = seq[keep], t[keep]
            try:
                picked.append(keyframes(seq, timestamps=t, **options))
            except (TypeError, ValueError) as e:
                raise ValueError(f"{source}: demonstration {demo_id!r}: {e}") from None
        sequences = picked
    demo_ids = np.asarray(list(ids))
    label_values = resolve_labels(labels, demo_ids.tolist(), names, source)
    demos = Demos.from_sequences(sequences, ids=demo_ids)
    if not labelled:
        return demos, demo_ids, label_values
    return as_labelled(demos, label_values, dataset_name, source)


def as_labelled(demos, labels, name: str, source: str = ""):
    """LasaKeyframes(success, near_miss, success_ids, near_miss_ids, shape=name) of labelled Demos."""
    from cflow_jax.data.lasa import LasaKeyframes

    if labels is None:
        raise ValueError(f"{source}: labelled=True needs labels (a dict, a CSV file or 'names')")
    success = np.asarray(labels) == 1
    for wanted, what in ((True, "success (label 1)"), (False, "failure (label 0)")):
        if not np.any(success == wanted):
            raise ValueError(f"{source} has no {what} demonstration: labelled=True needs both kinds")
    pos, neg = demos[np.flatnonzero(success)], demos[np.flatnonzero(~success)]
    return LasaKeyframes(success=pos, near_miss=neg, success_ids=pos.ids, near_miss_ids=neg.ids, shape=name)
