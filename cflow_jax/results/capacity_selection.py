"""What a capacity search (``fitting.capacity``) returns: the levels tried, their held-out
scores, the choice, and the chosen level's fold models.

It lies below ``storage/`` (a checkpoint stores a selection) and ``fitting/`` (which makes one),
so both import it and neither imports the other's folder for it.
"""

from __future__ import annotations

import hashlib

import jax
import numpy as np
from flax import struct

from cflow_jax.data.demos import Demos
from cflow_jax.data.validation import key_data
from cflow_jax.emissions.base import HMMConfig
from cflow_jax.emissions.flow_capacity import describe_level
from cflow_jax.model.hmm import HMM

Array = jax.Array

__all__ = ["CapacitySelection", "FoldFits", "data_fingerprint", "fold_fit_key", "without_fold_fits"]


@struct.dataclass
class FoldFits:
    """The chosen level's fold models of a capacity search.

    models: tuple of F HMMs, model f fitted (``cj.fit`` of the chosen level, same key) on the
        sequences outside fold f.
    keys: tuple of F ``fold_fit_key`` strings: config, training data and key of each model.
    """

    models: tuple
    keys: tuple = struct.field(pytree_node=False, default=())

    def lookup(self, config: HMMConfig, demos: Demos, key):
        """The fold model fitted with this config on exactly these demos with this key, or None."""
        wanted = fold_fit_key(config, demos, key)
        return next((m for m, k in zip(self.models, self.keys) if k == wanted), None)


@struct.dataclass
class CapacitySelection:
    """How a capacity was chosen.

    levels: (L, 4) the candidate (gate, input_noise, scale_bound, weight_decay).
    held_out: (L,) held-out log-likelihood per keyframe of each level (data units); NaN for
        the levels the search stopped before and for those raced out.
    chosen: () int32 index of the chosen level.
    num_folds: the number of folds (demonstration groups) used.
    fold_fits: the chosen level's fold models (``FoldFits``), or None (one demonstration, a
        start that draws over the batch (``fold_members_are_fits``), a sweep member, a loaded
        checkpoint: checkpoints do not store them).
    raced: ((level, folds fitted, held-out log-likelihood per keyframe on them), ...) of the
        levels whose first folds already showed them clearly worse than the best, so their other
        folds were not fitted (``fitting.capacity_stop.raced_out``; checkpoints keep it, sweep
        members drop it).
    """

    levels: Array
    held_out: Array
    chosen: Array
    num_folds: int = struct.field(pytree_node=False, default=0)
    fold_fits: FoldFits | None = None
    raced: tuple = struct.field(pytree_node=False, default=())

    @property
    def gaussian(self) -> bool:
        """Whether the chosen level holds the flow at the identity: the model is a Gaussian HMM."""
        return float(np.asarray(self.levels)[int(self.chosen), 0]) == 0.0

    def describe(self) -> str:
        """The choice in words: the chosen level, what it means, the held-out score of every level tried."""
        levels, held = np.asarray(self.levels), np.asarray(self.held_out, np.float64)
        chosen = int(self.chosen)
        scores = ", ".join(f"{i}: {v:.2f}" for i, v in enumerate(held) if np.isfinite(v))
        raced = "".join(f"; level {i} clearly worse on its first {n} folds ({v:.2f}), its others not fitted" for i, n, v in self.raced)
        return (f"capacity level {chosen} of {len(levels)}, {describe_level(levels[chosen])}; chosen on {self.num_folds} folds "
                f"of held-out demonstrations (log-likelihood per keyframe by level {scores}{raced})")

    def __repr__(self) -> str:
        return f"CapacitySelection({self.describe()})"


def data_fingerprint(demos: Demos, *extra) -> str:
    """A hash of the valid keyframes, the lengths and ``extra`` (to tell fits on other data apart)."""
    x = np.asarray(demos.x, np.float64)[np.asarray(demos.mask)]
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(np.asarray(demos.lengths, np.int64)).tobytes())
    h.update(np.ascontiguousarray(x).tobytes())
    h.update(repr(extra).encode())
    return h.hexdigest()


def fold_fit_key(config: HMMConfig, demos: Demos, key) -> str:
    """What makes ``cj.fit(config, demos, key)`` the fit it is: the config, the data and the key."""
    return data_fingerprint(demos, repr(config), np.asarray(key_data(key)).tolist())


def without_fold_fits(model: HMM) -> HMM:
    """The model without its capacity search's fold models (what a checkpoint stores)."""
    selection = getattr(model.info, "capacity", None)
    if selection is None or selection.fold_fits is None:
        return model
    return model.replace(info=model.info.replace(capacity=selection.replace(fold_fits=None)))
