"""Checks of user input at the public boundary. Inside jit, data are trusted."""

from __future__ import annotations

from typing import Sequence

import numpy as np


def check_sequences(sequences: Sequence) -> list[np.ndarray]:
    """Converts a list of (T_i, D) array-likes to float64 arrays, or raises ValueError."""
    if isinstance(sequences, np.ndarray) and sequences.ndim == 3:
        sequences = list(sequences)
    if sequences is None or len(sequences) == 0:
        raise ValueError("no sequences given: pass a non-empty list of (T_i, D) arrays")
    arrays = []
    for i, s in enumerate(sequences):
        try:
            a = np.asarray(s, dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise ValueError(f"sequence {i} is not numeric: {e}") from None
        if a.ndim != 2:
            hint = " (for a single feature use x[:, None])" if a.ndim == 1 else ""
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


def as_demos(demos):
    """Accepts Demos or a list of (T_i, D) arrays; checks values are finite."""
    from cflow_jax.data.demos import Demos

    if isinstance(demos, Demos):
        x = np.asarray(demos.x)
        lengths = np.asarray(demos.lengths)
        if x.ndim != 3 or lengths.shape != (x.shape[0],):
            raise ValueError(f"Demos must hold x of shape (R, T_max, D) and lengths (R,); got {x.shape}, {lengths.shape}")
        if x.shape[0] == 0:
            raise ValueError("Demos is empty: at least one sequence is needed")
        if np.any(lengths < 1) or np.any(lengths > x.shape[1]):
            raise ValueError(f"Demos lengths must lie in 1..{x.shape[1]}; got {lengths.min()}..{lengths.max()}")
        # A finite sum proves every value finite; only then is the slower masked check skipped.
        if not np.isfinite(x.sum(dtype=np.float64)):
            valid = np.arange(x.shape[1])[None, :] < lengths[:, None]
            if not np.all(np.isfinite(x[valid])):
                raise ValueError("Demos contain NaN or inf values: remove or impute them")
        return demos
    return Demos.from_sequences(demos)


def check_num_states(num_states: int, demos=None) -> None:
    if not isinstance(num_states, (int, np.integer)) or num_states < 1:
        raise ValueError(f"num_states must be an integer >= 1; got {num_states!r}")
    if demos is not None:
        total = int(np.sum(np.asarray(demos.lengths)))
        if total < num_states:
            raise ValueError(
                f"num_states={num_states} is larger than the {total} keyframes in the training data: "
                "use fewer states or more demonstrations"
            )


def check_feature_dim(model_dim: int, demos) -> None:
    if demos.num_features != model_dim:
        raise ValueError(
            f"the demos have {demos.num_features} features but the model was fitted on {model_dim}: "
            "apply the same feature extraction / PCA as for training"
        )
