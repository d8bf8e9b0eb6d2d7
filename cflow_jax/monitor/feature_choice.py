"""Choosing a monitor's feature set from its own training data (``feature_set="auto"``).

Beyond the thesis. A feature that does not separate a kind of failure still gets a weight
in the classifier, fitted on a few demonstrations, and costs F1 (on held-out LASA shapes the
goal column lifted truncations and cost detours: README, Monitoring). So "auto" cross-fits
the monitor once on every column ("all") and scores each candidate set's classifier on
out-of-fold features it was not fitted on: for every fold f, the candidate's classifier is
fitted on the features of the other folds' sequences and decides fold f's (nested
cross-validation: the fold models of the cross-fit serve every candidate, nothing is
refitted). The candidate with the best pooled macro-F1, then ROC AUC, wins; a tie keeps the
earlier set in the order of ``CANDIDATES``.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from cflow_jax import metrics
from cflow_jax.monitor.classifier import nested_decisions
from cflow_jax.monitor.features import Reference, feature_names, fixed_columns, needs_goal, needs_progress

__all__ = ["AUTO", "CANDIDATES", "FeatureChoice", "choose_feature_set", "columns", "dim_of", "restrict_reference"]

AUTO = "auto"
CANDIDATES: tuple[str, ...] = ("thesis", "goal", "goal_dims", "predictive", "all")
"""The sets "auto" chooses among, in this order (a tie keeps the earlier): the thesis' two, then
the goal in one column, by coordinate, the predictive set, all. Not by width: "goal_dims" has
2 + D columns, more than "predictive" for D > 3."""
_FIXED = fixed_columns("all")


class FeatureChoice(NamedTuple):
    """chosen: the winning set; scores: {set: (nested macro-F1, nested ROC AUC)}, None for a fallback."""

    chosen: str
    scores: dict


def columns(name: str, dim: int) -> list[int]:
    """The positions of a set's columns among the columns of "all" (data of dimension ``dim``)."""
    every = feature_names("all", dim)
    return [every.index(c) for c in feature_names(name, dim)]


def dim_of(num_all_columns: int) -> int:
    """The data dimension D of features holding every column of "all" (6 + D)."""
    if num_all_columns <= _FIXED:
        raise ValueError(f"the features of 'all' have {_FIXED} + D columns (D >= 1, the data dimension); got {num_all_columns}")
    return num_all_columns - _FIXED


def choose_feature_set(features: np.ndarray, labels: np.ndarray, folds: np.ndarray, l2: float, dtype,
                       fallback: str | None = None) -> FeatureChoice:
    """The candidate set whose classifier scores best on folds it was not fitted on.

    features: (N, 6 + D) out-of-fold features of every column of "all"; labels: (N,) bool
    (True = success); folds: (N,) int fold of each row (-1: held by no fold, always used for
    fitting). Needs rows of both classes in at least two folds; where they are missing,
    ``fallback`` (a set name) is returned with scores None, or a ValueError without one.
    """
    features = np.asarray(features, np.float64)
    labels = np.asarray(labels, bool)
    folds = np.asarray(folds)
    dim = dim_of(features.shape[1])
    scores = {}
    for name in CANDIDATES:
        # Columns outside the set are zeroed, not dropped: a zero column gets weight 0 and
        # changes nothing else, and one width compiles one classifier program per fold size.
        mask = np.zeros(features.shape[1])
        mask[columns(name, dim)] = 1.0
        d = nested_decisions(features * mask, labels, folds, l2, dtype)
        judged = np.isfinite(d)
        y = labels[judged]
        if not (y.any() and not y.all()):
            if fallback is not None:
                return FeatureChoice(fallback, None)
            raise ValueError(
                "feature_set='auto' needs successes and failures in at least two demonstration folds: "
                "pass groups that give both classes to two or more demonstrations, or name a feature set"
            )
        scores[name] = (metrics.macro_f1(y, d[judged] >= 0), metrics.roc_auc(y, d[judged]))
    chosen = max(CANDIDATES, key=lambda n: (*scores[n], -CANDIDATES.index(n)))
    return FeatureChoice(chosen, scores)


def restrict_reference(reference: Reference | None, name: str) -> Reference | None:
    """The parts of a Reference fitted for "all" that set ``name`` uses (None for "thesis")."""
    if reference is None or not (needs_progress(name) or needs_goal(name)):
        return None
    return Reference(
        progress=reference.progress if needs_progress(name) else None,
        goal=reference.goal if needs_goal(name) else None,
    )
