"""Classification metrics of monitors (pure numpy, on host).

Labels are booleans: ``True`` = success, ``False`` = failure (near-miss or reversed).
Integer 0/1 labels are accepted and read as booleans.

Convention (the one of scikit-learn with ``zero_division=0``): the F1 of a class that has
no true and no predicted members is 0, not undefined, so ``macro_f1`` of a batch that
holds only one class is at most 0.5.
"""

from __future__ import annotations

import numpy as np

__all__ = ["confusion", "f1", "macro_f1", "accuracy"]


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
