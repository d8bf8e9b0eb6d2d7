"""Choosing a monitor's evidence from its own training data (``feature_set="auto"``, the default).

Beyond the thesis. No one source of evidence wins on every task: the log-likelihood ratio
against a model of the failures where successes and near-misses share their way, the goal
model's own density where the goal is not a point (a C-FlowHMM's flow holds an arc that a
Gaussian cannot), the time-warped distance to the training executions where the way itself
differs. So "auto" cross-fits the monitor once on every column ("every": fold models, negative
models, DTW references) and scores each candidate set's verdict on out-of-fold features it was
not fitted on: for every fold f, the candidate's classifier (with its anchor) is fitted on the
other folds' rows and decides fold f's (nested cross-validation: the fold models of the
cross-fit serve every candidate, nothing is refitted).

The rule: the first candidate, "contrast", is kept unless another's nested macro-F1 exceeds it
by more than ``AUTO_MARGIN`` (the best by macro-F1, then ROC AUC, then order). Nested scores
on a dozen executions of two demonstrations differ by a few hundredths by chance; measured on
held-out LASA units, picking the best score outright cost 0.03-0.05 macro-F1 against
"contrast" at five training demonstrations, and the margin kept it while it still picked the
goal model's density ("path") on arc goals (docs/evidence/verdicts.md).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from cflow_jax import metrics
from cflow_jax.monitor.classifier import nested_decisions
from cflow_jax.monitor.features import feature_names, fixed_columns

__all__ = ["AUTO", "AUTO_MARGIN", "CANDIDATES", "COMPUTED", "TABLE_CANDIDATES", "FeatureChoice", "choose_feature_set", "columns", "dim_of"]

AUTO = "auto"
CANDIDATES: tuple[str, ...] = ("contrast", "goal_dims", "path", "dtw", "thesis")
"""The sets "auto" chooses among: the first is kept unless another is clearly better (module docstring)."""
AUTO_MARGIN = 0.05
"""How much higher another candidate's nested macro-F1 must be to replace the first candidate."""
COMPUTED = "every"
"""The set "auto" computes: every column of every candidate."""
TABLE_CANDIDATES: tuple[str, ...] = ("thesis", "goal", "goal_dims", "predictive", "all")
"""The candidates of the experiments' feature tables (one model per K, no model of the failures:
``cflow_jax.experiments.monitor_eval``), chosen among the columns of "all" by the best nested score."""


class FeatureChoice(NamedTuple):
    """chosen: the set the monitor decides on; scores: {candidate: (nested macro-F1, nested ROC AUC)},
    or None (named by the caller, or too few folds to choose); named: the caller named the set;
    default: the candidate kept unless another beats it by ``margin``."""

    chosen: str
    scores: dict | None
    named: bool = False
    default: str = CANDIDATES[0]
    margin: float = AUTO_MARGIN

    def __str__(self) -> str:
        if self.scores is None:
            return f"{self.chosen} ({'named' if self.named else 'too few folds to choose'})"
        parts = ", ".join(f"{name} {f1:.2f}/{auc:.2f}" for name, (f1, auc) in self.scores.items())
        why = "kept" if self.chosen == self.default else f"beat {self.default} by more than {self.margin:g}"
        return f"{self.chosen} ({why}; nested macro-F1/ROC AUC: {parts})"


def columns(name: str, dim: int, computed: str = COMPUTED) -> list[int]:
    """The positions of a set's columns among the columns of ``computed`` (data of dimension ``dim``)."""
    every = feature_names(computed, dim)
    return [every.index(c) for c in feature_names(name, dim)]


def dim_of(num_columns: int, computed: str = COMPUTED) -> int:
    """The data dimension D of features holding every column of ``computed``."""
    fixed = fixed_columns(computed)
    if num_columns <= fixed:
        raise ValueError(f"the features of {computed!r} have {fixed} + D columns (D >= 1, the data dimension); got {num_columns}")
    return num_columns - fixed


def choose_feature_set(features: np.ndarray, labels: np.ndarray, folds: np.ndarray, l2: float, dtype,
                       fallback: str | None = None, anchor_alpha: float | None = None,
                       candidates: tuple = CANDIDATES, computed: str = COMPUTED, margin: float | None = AUTO_MARGIN) -> FeatureChoice:
    """The candidate set whose verdict scores best on folds it was not fitted on (module docstring).

    features: (N, F) out-of-fold features of every column of ``computed``; labels: (N,) bool
    (True = success); folds: (N,) int fold of each row (-1: held by no fold, always used for
    fitting); anchor_alpha: the monitor's anchor (each nested verdict has its own). margin: the
    first candidate is kept unless another's nested macro-F1 is higher by more; None: the best
    (macro-F1, then ROC AUC, then order) outright. Needs rows of both classes in at least two
    folds; where they are missing, ``fallback`` (a set name) is returned with scores None, or a
    ValueError without one.
    """
    features = np.asarray(features, np.float64)
    labels = np.asarray(labels, bool)
    folds = np.asarray(folds)
    dim = dim_of(features.shape[1], computed)
    scores = {}
    for name in candidates:
        # Columns outside the set are zeroed, not dropped: a zero column gets weight 0 and
        # changes nothing else, and one width compiles one classifier program per fold size.
        mask = np.zeros(features.shape[1])
        mask[columns(name, dim, computed)] = 1.0
        d = nested_decisions(features * mask, labels, folds, l2, dtype, anchor_alpha=anchor_alpha)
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
    best = max(candidates, key=lambda n: (*scores[n], -candidates.index(n)))
    if margin is None:
        return FeatureChoice(best, scores, default=best, margin=0.0)
    chosen = best if scores[best][0] > scores[candidates[0]][0] + margin else candidates[0]
    return FeatureChoice(chosen, scores, default=candidates[0], margin=margin)
