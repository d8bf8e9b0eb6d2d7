"""Demonstrations from a LeRobot dataset directory, read with pyarrow (no torch, no lerobot).

The layout (LeRobot v2.x)::

    root/meta/info.json       data_path template, chunks_size, fps, features {name: dtype, shape}
    root/meta/episodes.jsonl  one {"episode_index": i, "length": n, ...} per line
    root/data/chunk-000/episode_000000.parquet   one row per frame: the features, episode_index,
                                                 frame_index, timestamp

``data_path`` is filled in with ``episode_chunk = episode_index // chunks_size``. A template
without ``{episode_index}`` (v3: several episodes per file) is read file by file and split by
the ``episode_index`` column. One episode is one demonstration, id its episode_index; frames in
frame_index order. ``pip install 'cflow_jax[lerobot]'`` installs pyarrow.
"""

from __future__ import annotations

import glob
import json
import os
import re
from pathlib import Path

import numpy as np

from cflow_jax.data.robot_files import finish, require

__all__ = ["load_lerobot"]

NOT_NUMERIC = ("video", "image", "string")


def _info(root: Path) -> dict:
    path = root / "meta" / "info.json"
    if not path.is_file():
        raise ValueError(f"{root} is not a LeRobot dataset: {path} is missing")
    with open(path) as f:
        info = json.load(f)
    if "data_path" not in info:
        raise ValueError(f"{path} has no data_path template")
    return info


def _episode_list(root: Path, info: dict) -> list[int] | None:
    path = root / "meta" / "episodes.jsonl"
    if path.is_file():
        with open(path) as f:
            return [int(json.loads(line)["episode_index"]) for line in f if line.strip()]
    if "total_episodes" in info and "{episode_index" in info["data_path"]:
        return list(range(int(info["total_episodes"])))
    return None


def _check_features(features, info: dict, root: Path) -> tuple[str, ...]:
    features = (features,) if isinstance(features, str) else tuple(features)
    known = info.get("features", {})
    listing = ", ".join(f"{n} ({d.get('dtype')}, shape {d.get('shape')})" for n, d in known.items())
    for name in features:
        if name not in known:
            raise ValueError(f"{root}: no feature {name!r}; the dataset has: {listing}")
        if known[name].get("dtype") in NOT_NUMERIC:
            raise ValueError(f"{root}: feature {name!r} is a {known[name]['dtype']}, not numeric; numeric features: "
                             + ", ".join(n for n, d in known.items() if d.get("dtype") not in NOT_NUMERIC))
    if not features:
        raise ValueError(f"{root}: features is empty; the dataset has: {listing}")
    return features


def _column(table, name: str) -> np.ndarray:
    """(N, d) float64 of a parquet column: list columns flattened (equal lengths), scalars one feature."""
    pa = require("pyarrow", "lerobot", "pyarrow")
    compute = require("pyarrow.compute", "lerobot", "pyarrow")
    column = table.column(name).combine_chunks()
    width = 1
    while pa.types.is_list(column.type) or pa.types.is_large_list(column.type) or pa.types.is_fixed_size_list(column.type):
        lengths = compute.list_value_length(column).to_numpy(zero_copy_only=False)
        if len(lengths) and np.any(lengths != lengths[0]):
            raise ValueError(f"column {name!r} holds lists of different lengths {sorted(set(lengths.tolist()))[:5]}")
        width *= int(lengths[0]) if len(lengths) else 0
        column = column.flatten()
    values = np.asarray(column.to_numpy(zero_copy_only=False), dtype=np.float64)
    return values.reshape(len(table), width)


def _files(root: Path, info: dict, episodes) -> list[tuple[Path, int | None]]:
    """[(parquet file, the one episode it holds or None)] to read."""
    template = info["data_path"]
    if "{episode_index" in template:
        size = int(info.get("chunks_size", 1000))
        return [(root / template.format(episode_chunk=e // size, episode_index=e), e) for e in episodes]
    pattern = re.sub(r"\{[^}]*\}", "*", template)
    found = sorted(glob.glob(os.path.join(os.fspath(root), pattern)))
    if not found:
        raise ValueError(f"{root}: no data file matches {template}")
    return [(Path(p), None) for p in found]


def load_lerobot(root, features=("observation.state",), keyframes=None, labels=None, episodes=None,
                 labelled: bool = False):
    """Demonstrations from a LeRobot dataset (module docstring), as ``cj.load_csv`` returns them.

    root: the dataset directory (holding meta/info.json). features: the columns that become
        the D features, in order (list columns such as "observation.state" or "action" give
        one feature per entry, scalar columns one). keyframes: None keeps every frame; a
        method name or a dict of ``cj.keyframes`` arguments keyframes each episode in its
        timestamps (seconds). labels: None, a dict {episode_index: label}, a CSV file
        (demo_id,label) or the name of a column (e.g. "next.success": an episode is a success
        when the column is true on any of its frames). episodes: the episode indices to read
        (default all). labelled: return ``cj.load_labelled``'s LasaKeyframes instead.
    Returns (Demos with ids, demo_ids (R,) int episode indices, labels (R,) int or None).
    """
    pq = require("pyarrow.parquet", "lerobot", "pyarrow")
    root = Path(root)
    info = _info(root)
    features = _check_features(features, info, root)
    listed = _episode_list(root, info)
    if episodes is not None:
        episodes = [int(e) for e in np.atleast_1d(episodes)]
        unknown = sorted(set(episodes) - set(listed)) if listed is not None else []
        if unknown:
            raise ValueError(f"{root}: no episodes {unknown[:10]}; it has episodes {min(listed)}..{max(listed)}")
    elif listed is not None:
        episodes = listed
    label_column = labels if isinstance(labels, str) and labels in info.get("features", {}) else None
    wanted = [*features, *([label_column] if label_column else [])]
    by_episode: dict[int, list] = {}
    for path, episode in _files(root, info, episodes or []):
        if not path.is_file():
            raise ValueError(f"{root}: episode {episode}'s data file {path} is missing")
        names = set(pq.read_schema(path).names)
        missing = [n for n in (*wanted, "episode_index") if n not in names]
        if missing:
            raise ValueError(f"{path} lacks the columns {missing}; it has {sorted(names)}")
        extra = [c for c in ("frame_index", "timestamp") if c in names]
        table = pq.read_table(path, columns=list(dict.fromkeys([*wanted, "episode_index", *extra])))
        index = np.asarray(table.column("episode_index").to_numpy(), dtype=np.int64)
        order = np.asarray(table.column("frame_index").to_numpy()) if "frame_index" in extra else np.arange(len(index))
        stamps = (np.asarray(table.column("timestamp").to_numpy(), np.float64) if "timestamp" in extra
                  else order / float(info.get("fps", 1)))
        values = np.concatenate([_column(table, n) for n in features], axis=1)
        flags = _column(table, label_column)[:, 0] if label_column else np.zeros(len(index))
        for e in np.unique(index):
            if episodes is None or e in episodes:
                rows = np.flatnonzero(index == e)
                by_episode.setdefault(int(e), []).append((order[rows], values[rows], stamps[rows], flags[rows]))
    ids = [e for e in (episodes if episodes is not None else sorted(by_episode)) if e in by_episode]
    sequences, times, flags = [], [], []
    for e in ids:
        order, values, stamps, flag = (np.concatenate(parts) for parts in zip(*by_episode[e]))
        sort = np.argsort(order, kind="stable")
        sequences.append(values[sort])
        times.append(stamps[sort] - stamps[sort][0])
        flags.append(int(np.any(flag != 0)))
    if label_column:
        labels = flags
    return finish(sequences, ids, times, keyframes, labels, source=str(root), labelled=labelled,
                  dataset_name=root.name)
