"""The baseline a user would pick instead of a goal model: 1-nearest-neighbour with dynamic time warping.

Given labelled training executions (successes and failures, e.g. near-misses), a test
sequence is called a success when its nearest training success is at least as close as its
nearest training failure:

    decision(x) = min_n DTW(x, failure_n) - min_p DTW(x, success_p),   success iff >= 0,

so its decision values are scored like a monitor's (ROC AUC, best-threshold macro-F1).
Every keyframe is first standardised by the training successes' per-dimension mean and
standard deviation over all their keyframes (a constant dimension keeps scale 1).

DTW: the local cost of matching keyframes a_i and b_j is their squared Euclidean distance;
the distance is the square root of the smallest summed local cost over warping paths from
(1, 1) to (T_a, T_b) with steps (1, 0), (0, 1), (1, 1), no window, no length normalisation
(the convention of tslearn's ``dtw``). Sequences here are short (3 to 12 keyframes), so
every pair of a test batch and a training set is computed at once: numpy over the (A, B)
pair axes, a Python loop over the T_a x T_b cells of the recursion.

It needs no model, no K and no cross-fitting; ``cflow_jax.experiments.monitoring`` gives it
the rows of the model kind ``knn-dtw`` (thesis-style tables beside the goal models).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from cflow_jax.data.validation import as_demos

__all__ = ["KnnDtw", "dtw_distances", "fit_knn_dtw"]


def _padded(demos) -> tuple[np.ndarray, np.ndarray]:
    demos = as_demos(demos)
    return np.asarray(demos.x, np.float64), np.asarray(demos.lengths, np.int64)


def dtw_distances(x, x_lengths, y, y_lengths) -> np.ndarray:
    """DTW distance of every pair: x (A, T_a, D), x_lengths (A,), y (B, T_b, D), y_lengths (B,)
    (zero padded past each length; module docstring for the cost) -> (A, B) float64."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    x_lengths, y_lengths = np.asarray(x_lengths, np.int64), np.asarray(y_lengths, np.int64)
    if x.ndim != 3 or y.ndim != 3 or x.shape[-1] != y.shape[-1]:
        raise ValueError(f"pass x (A, T_a, D) and y (B, T_b, D) with one D; got shapes {x.shape} and {y.shape}")
    if x_lengths.shape != x.shape[:1] or y_lengths.shape != y.shape[:1]:
        raise ValueError(f"pass one length per sequence: x_lengths ({x.shape[0]},), y_lengths ({y.shape[0]},); "
                         f"got {x_lengths.shape} and {y_lengths.shape}")
    if np.any(x_lengths < 1) or np.any(x_lengths > x.shape[1]) or np.any(y_lengths < 1) or np.any(y_lengths > y.shape[1]):
        raise ValueError("every length must lie in 1..T_max of its batch")
    # (A, B, T_a, T_b) local costs
    cost = np.sum((x[:, None, :, None, :] - y[None, :, None, :, :]) ** 2, axis=-1)
    t_a, t_b = x.shape[1], y.shape[1]
    acc = np.full((t_a + 1, t_b + 1, x.shape[0], y.shape[0]), np.inf)
    acc[0, 0] = 0.0
    # Cells past a sequence's length are computed too but never reach (T_a, T_b) of that pair.
    for i in range(1, t_a + 1):
        for j in range(1, t_b + 1):
            best = np.minimum(np.minimum(acc[i - 1, j], acc[i, j - 1]), acc[i - 1, j - 1])
            acc[i, j] = cost[:, :, i - 1, j - 1] + best
    ends = acc[x_lengths[:, None], y_lengths[None, :], np.arange(x.shape[0])[:, None], np.arange(y.shape[0])[None, :]]
    return np.sqrt(ends)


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
    keyframes = pos_x[np.arange(pos_x.shape[1])[None, :] < pos_len[:, None]]
    mean = keyframes.mean(axis=0)
    std = keyframes.std(axis=0)
    scale = np.where(std > 0, std, 1.0)
    knn = KnnDtw(mean, scale, (), ())
    return knn._replace(positives=knn._standardised(positives), negatives=knn._standardised(negatives))
