"""Train / test splits by demonstration: every sequence of a demonstration lands on one side."""

from __future__ import annotations

import jax
import numpy as np

__all__ = ["num_train_demos", "split_by_demo", "train_demo_ids"]


def num_train_demos(train_fraction: float, num_demos: int) -> int:
    """round(train_fraction * num_demos), halves up: how many of a group's demos train."""
    return int(np.floor(float(train_fraction) * num_demos + 0.5))


def train_demo_ids(ids, key, train_fraction: float, groups=None) -> np.ndarray:
    """The demo ids picked for training: round(train_fraction * n) of the n demos of each group."""
    ids = np.asarray(ids)
    if ids.ndim != 1 or ids.size == 0:
        raise ValueError(f"ids must be a non-empty (R,) array; got shape {ids.shape}")
    if not (0.0 < float(train_fraction) < 1.0):
        raise ValueError(f"train_fraction must lie in (0, 1); got {train_fraction!r}")
    unique_ids = np.unique(ids)
    if groups is None:
        demo_groups = np.zeros(unique_ids.shape, dtype=np.int64)
    else:
        groups = np.asarray(groups)
        if groups.shape != ids.shape:
            raise ValueError(f"groups must have the shape of ids {ids.shape}; got {groups.shape}")
        demo_groups = []
        for u in unique_ids:
            g = np.unique(groups[ids == u])
            if g.size != 1:
                raise ValueError(f"demo id {u} belongs to several groups {g.tolist()}")
            demo_groups.append(g[0])
        demo_groups = np.asarray(demo_groups)
    chosen = []
    for g_index, g in enumerate(np.unique(demo_groups)):
        members = unique_ids[demo_groups == g]
        num_train = num_train_demos(train_fraction, members.size)
        if not (1 <= num_train < members.size):
            raise ValueError(
                f"train_fraction={train_fraction} gives {num_train} of {members.size} demos for training "
                f"in group {g!r}: both sides need at least one demonstration"
            )
        perm = np.asarray(jax.random.permutation(jax.random.fold_in(key, g_index), members.size))
        chosen.append(members[perm[:num_train]])
    return np.sort(np.concatenate(chosen))


def split_by_demo(ids, key, train_fraction: float = 0.3, groups=None) -> tuple[np.ndarray, np.ndarray]:
    """Boolean (R,) train and test masks that split by demonstration, never by sequence.

    ids: (R,) demo id of every sequence. Of the n distinct demos (of each group, when
    ``groups`` (R,) is given, e.g. the shape of each sequence) round(train_fraction * n) go
    to training; all sequences of a demo land on the same side. Deterministic under key.
    """
    ids = np.asarray(ids)
    train = np.isin(ids, train_demo_ids(ids, key, train_fraction, groups))
    return train, ~train
