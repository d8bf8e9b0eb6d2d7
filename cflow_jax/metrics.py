"""Classification metrics of monitors (pure numpy, on host).

Labels are booleans: ``True`` = success, ``False`` = failure (near-miss or reversed).
Integer 0/1 labels are accepted and read as booleans.

Convention (the one of scikit-learn with ``zero_division=0``): the F1 of a class that has
no true and no predicted members is 0, not undefined, so ``macro_f1`` of a batch that
holds only one class is at most 0.5.
"""

from __future__ import annotations

import numpy as np

__all__ = ["confusion", "f1", "macro_f1", "accuracy", "roc_auc", "best_threshold_macro_f1"]


def _labels(y_true, y_pred) -> tuple[np.ndarray, np.ndarray]:
    y_true = np.asarray(y_true)
    y_pred = np.asarray(y_pred)
    if y_true.ndim != 1 or y_pred.ndim != 1:
        raise ValueError(f"labels must be 1-D (R,) arrays; got shapes {y_true.shape} and {y_pred.shape}")
    if y_true.shape != y_pred.shape:
        raise ValueError(f"y_true and y_pred must have the same length; got {y_true.shape[0]} and {y_pred.shape[0]}")
    if y_true.size == 0:
        raise ValueError("no labels given: y_true and y_pred are empty")
    for name, y in (("y_true", y_true), ("y_pred", y_pred)):
        if y.dtype != bool and not np.all(np.isin(y, (0, 1))):
            raise ValueError(f"{name} must be boolean (True = success) or 0/1; got values {np.unique(y)[:5]}")
    return y_true.astype(bool), y_pred.astype(bool)


def confusion(y_true, y_pred) -> np.ndarray:
    """The 2x2 confusion matrix, scikit-learn's layout with labels (False, True).

    C[i, j] = number of sequences with true label i predicted as j, so
    C = [[TN, FP], [FN, TP]] with success (True) as the positive class. (R,), (R,) -> (2, 2) int.
    """
    y_true, y_pred = _labels(y_true, y_pred)
    c = np.zeros((2, 2), dtype=np.int64)
    np.add.at(c, (y_true.astype(int), y_pred.astype(int)), 1)
    return c


def f1(y_true, y_pred, positive: bool = True) -> float:
    """F1 = 2 TP / (2 TP + FP + FN) of the class ``positive`` (True = success, False = failure).

    0.0 when the class has no true and no predicted member (zero_division=0).
    """
    y_true, y_pred = _labels(y_true, y_pred)
    positive = bool(positive)
    t = y_true == positive
    p = y_pred == positive
    tp = int(np.sum(t & p))
    fp = int(np.sum(~t & p))
    fn = int(np.sum(t & ~p))
    denom = 2 * tp + fp + fn
    return 0.0 if denom == 0 else 2.0 * tp / denom


def macro_f1(y_true, y_pred) -> float:
    """Mean of the F1 of the success class and the F1 of the failure class."""
    return 0.5 * (f1(y_true, y_pred, True) + f1(y_true, y_pred, False))


def accuracy(y_true, y_pred) -> float:
    """Fraction of correct predictions."""
    y_true, y_pred = _labels(y_true, y_pred)
    return float(np.mean(y_true == y_pred))


def _scores(y_true, scores) -> tuple[np.ndarray, np.ndarray]:
    scores = np.asarray(scores, np.float64)
    y_true, _ = _labels(y_true, y_true)
    if scores.shape != y_true.shape:
        raise ValueError(f"scores must have one value per label, shape {y_true.shape}; got {scores.shape}")
    if not np.all(np.isfinite(scores)):
        raise ValueError("scores must be finite (no NaN or inf)")
    return y_true, scores


def roc_auc(y_true, scores) -> float:
    """Area under the ROC curve of ``scores`` for the class True (success): the probability
    that a random success scores above a random failure, ties counting one half
    (the Mann-Whitney statistic; equals scikit-learn's ``roc_auc_score``). (R,), (R,) -> float.
    """
    y_true, scores = _scores(y_true, scores)
    num_pos = int(y_true.sum())
    num_neg = y_true.size - num_pos
    if num_pos == 0 or num_neg == 0:
        raise ValueError("roc_auc needs both classes in y_true (at least one success and one failure)")
    order = np.argsort(scores, kind="stable")
    sorted_scores = scores[order]
    ranks = np.empty(scores.size, np.float64)
    # average 1-based rank over each run of tied scores
    starts = np.r_[0, np.flatnonzero(np.diff(sorted_scores)) + 1]
    ends = np.r_[starts[1:], scores.size]
    for a, b in zip(starts, ends):
        ranks[order[a:b]] = 0.5 * (a + b + 1)
    return float((ranks[y_true].sum() - num_pos * (num_pos + 1) / 2) / (num_pos * num_neg))


def best_threshold_macro_f1(y_true, scores) -> float:
    """The best macro-F1 of ``scores >= c`` over every threshold c (an oracle that looks at
    the labels: the ceiling a fitted threshold could reach on these scores). (R,), (R,) -> float.
    """
    y_true, scores = _scores(y_true, scores)
    cuts = np.r_[np.unique(scores), np.inf]
    return float(max(macro_f1(y_true, scores >= c) for c in cuts))
