"""Checks of demonstration input that the Demos container itself needs (numpy only, no package imports)."""

from __future__ import annotations

import numbers
from typing import Sequence

import numpy as np


def _is_array(obj) -> bool:
    """An array object (numpy, jax, ...) rather than a list or tuple of sequences."""
    return not isinstance(obj, (list, tuple)) and hasattr(obj, "ndim") and hasattr(obj, "shape")


def check_sequences(sequences: Sequence) -> list[np.ndarray]:
    """Converts sequences to a list of float64 (T_i, D) arrays, or raises ValueError.

    sequences: a list of (T_i, D) array-likes, an (R, T, D) array (R sequences of equal
    length), or one (T, D) array (one sequence).
    """
    if _is_array(sequences) and sequences.ndim == 2:
        sequences = [sequences]
    elif _is_array(sequences) and (sequences.ndim == 3 or (sequences.ndim == 1 and sequences.dtype == object)):
        sequences = list(sequences)  # equal-length sequences, or a ragged object array of them
    elif _is_array(sequences):
        hint = " (for a single feature use x[:, None])" if sequences.ndim == 1 else ""
        raise ValueError(
            f"demonstrations must be one (T, D) array, an (R, T, D) array or a list of (T_i, D) arrays; "
            f"got an array of shape {tuple(sequences.shape)}{hint}"
        )
    if sequences is None or len(sequences) == 0:
        raise ValueError("no sequences given: pass a non-empty list of (T_i, D) arrays")
    arrays = []
    for i, s in enumerate(sequences):
        try:
            a = np.asarray(s, dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise ValueError(f"sequence {i} is not numeric: {e}") from None
        if a.ndim != 2:
            hint = (
                " (for a single feature use x[:, None]; if the list is one sequence of keyframes, "
                "pass np.asarray(list) or [np.asarray(list)])"
                if a.ndim == 1
                else ""
            )
            raise ValueError(f"sequence {i} must have shape (T, D); got rank {a.ndim}, shape {a.shape}{hint}")
        if a.shape[0] == 0:
            raise ValueError(f"sequence {i} has length 0: every sequence needs at least one keyframe")
        if a.shape[1] == 0:
            raise ValueError(f"sequence {i} has 0 features: D must be at least 1")
        if not np.all(np.isfinite(a)):
            bad = np.argwhere(~np.isfinite(a))[0]
            raise ValueError(
                f"sequence {i} has a NaN or inf value at keyframe {bad[0]}, feature {bad[1]}: "
                "remove or impute it before fitting"
            )
        arrays.append(a)
    dims = {a.shape[1] for a in arrays}
    if len(dims) > 1:
        raise ValueError(f"sequences have different feature dimensions {sorted(dims)}: all must share D")
    return arrays


def is_integer(value) -> bool:
    """Python or numpy integer (not bool)."""
    return isinstance(value, numbers.Integral) and not isinstance(value, (bool, np.bool_))
