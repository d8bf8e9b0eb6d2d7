"""The baseline a user would pick instead of a goal model: 1-nearest-neighbour with dynamic time warping.

Given labelled training executions (successes and failures, e.g. near-misses), a test
sequence is called a success when its nearest training success is at least as close as its
nearest training failure:

    decision(x) = min_n DTW(x, failure_n) - min_p DTW(x, success_p),   success iff >= 0,

so its decision values are scored like a monitor's (ROC AUC, best-threshold macro-F1).
Every keyframe is first standardised by the training successes' per-dimension mean and
standard deviation over all their keyframes (a constant dimension keeps scale 1).

DTW (``cflow_jax.monitor.dtw.dtw_distances``): the local cost of matching keyframes a_i and
b_j is their squared Euclidean distance; the distance is the square root of the smallest summed
local cost over warping paths from (1, 1) to (T_a, T_b) with steps (1, 0), (0, 1), (1, 1), no
window, no length normalisation (the convention of tslearn's ``dtw``). A monitor's "dtw" columns
are the same distances (``feature_set="dtw"``).

It needs no model, no K and no cross-fitting; ``cflow_jax.experiments.monitoring`` gives it
the rows of the model kind ``knn-dtw`` (thesis-style tables beside the goal models).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from cflow_jax.data.validation import as_demos
from cflow_jax.monitor.dtw import dtw_distances, standardisation

__all__ = ["KnnDtw", "dtw_distances", "fit_knn_dtw"]


def _padded(demos) -> tuple[np.ndarray, np.ndarray]:
    demos = as_demos(demos)
    return np.asarray(demos.x, np.float64), np.asarray(demos.lengths, np.int64)


class KnnDtw(NamedTuple):
    """A fitted 1-NN DTW classifier.

    mean, scale: (D,) the standardisation (training successes' keyframes).
    positives, negatives: (x (R, T_max, D) standardised, lengths (R,)) training successes / failures.
    """

    mean: np.ndarray
    scale: np.ndarray
    positives: tuple
    negatives: tuple

    def _standardised(self, demos) -> tuple[np.ndarray, np.ndarray]:
        x, lengths = _padded(demos)
        if x.shape[-1] != self.mean.shape[0]:
            raise ValueError(f"demos have {x.shape[-1]} features; the classifier was fitted on {self.mean.shape[0]}")
        mask = np.arange(x.shape[1])[None, :] < lengths[:, None]
        return np.where(mask[..., None], (x - self.mean) / self.scale, 0.0), lengths

    def distances(self, demos) -> tuple[np.ndarray, np.ndarray]:
        """DTW distances of every sequence to every training (success, failure): (R, R_pos), (R, R_neg)."""
        x, lengths = self._standardised(demos)
        return dtw_distances(x, lengths, *self.positives), dtw_distances(x, lengths, *self.negatives)

    def decision_function(self, demos) -> np.ndarray:
        """(R,) nearest failure's distance - nearest success's; >= 0 means success."""
        to_pos, to_neg = self.distances(demos)
        return to_neg.min(axis=1) - to_pos.min(axis=1)

    def predict(self, demos) -> np.ndarray:
        """(R,) bool, True = success."""
        return self.decision_function(demos) >= 0


def fit_knn_dtw(positives, negatives) -> KnnDtw:
    """The 1-NN DTW classifier of training successes ``positives`` against failures ``negatives``
    (Demos or lists of (T_i, D) arrays, one D)."""
    pos_x, pos_len = _padded(positives)
    neg_x, neg_len = _padded(negatives)
    if pos_x.shape[-1] != neg_x.shape[-1]:
        raise ValueError(f"positives have {pos_x.shape[-1]} features and negatives {neg_x.shape[-1]}: pass one D for both")
    mean, scale = standardisation(as_demos(positives))
    knn = KnnDtw(mean, scale, (), ())
    return knn._replace(positives=knn._standardised(positives), negatives=knn._standardised(negatives))
