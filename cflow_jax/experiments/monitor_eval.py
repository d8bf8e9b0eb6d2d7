"""Scoring monitors of one experiment unit: every variant, every K, and the K-free rows.

Given the two monitoring features (``features_core``) of the training and test sequences,
each monitor is fitted with ``fit_monitor_from_features`` and scored on the test
successes against the test near-misses by its decision values d (d >= 0: success):

* ``f1``       macro-F1 of d >= 0 (the fitted monitor);
* ``auc``      ROC AUC of d (success = positive class);
* ``best_f1``  the best macro-F1 of d >= c over every threshold c: an oracle that reads the
               test labels, so ``best_f1 - f1`` is what the fitted threshold loses.

Variants (how the classifier's training features and the test decisions are made):

* ``in-sample``        the thesis: trained on the full model's features of its own training
                       demos, tested with the full model;
* ``cross-fit``        trained on out-of-fold features (fold models refitted without each
                       training demo), tested with the full model;
* ``cross-fit-folds``  the same classifier, every test sequence scored by every fold model
                       and the decisions averaged, so that training and test features come
                       from the same kind of model (fitted on the same number of demos).

Beside them (``cflow_jax.experiments.baseline_rows``): ``default``, the library's default
monitor (``cj.fit_monitor`` with its defaults) on the same models, and ``1nn-dtw``, the
1-NN DTW baseline of the model kind ``knn-dtw``.

K-free rows over the K of a sweep: ``ensemble`` averages the K monitors' test decisions and
thresholds the mean at 0, ``cj.fit_kfree_monitor``'s ``combine="ensemble"`` (earlier runs divided
each K's decisions by the standard deviation of its training decisions first, a rule the
library never had); ``select`` (``combine="select"``, whose ties go to the smaller K without
the AUC step) takes the K
whose monitor scores best on its own training features (macro-F1, then ROC AUC, then the
smaller K): out-of-fold for the cross-fitted variants, in-sample for the thesis'.

A model that failed to fit (features None or not finite) is a monitor that calls every
sequence a success (constant decisions 1).

With ``feature_set="auto"`` the features hold every column of "all"; each 2-D
monitor keeps the columns of the set ``choose_feature_set`` picks on the out-of-fold
training features (one choice per K and negatives, used by all three variants), and the
metric ``.../set_<name>`` is 1 for the chosen set (its mean: how often it was chosen).
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import numpy as np

from cflow_jax import metrics
from cflow_jax.monitor.classifier import DEFAULT_L2
from cflow_jax.monitor.feature_choice import AUTO, TABLE_CANDIDATES, choose_feature_set, columns, dim_of
from cflow_jax.monitor.fit import fit_monitor_from_features

VARIANTS = ("in-sample", "cross-fit", "cross-fit-folds")
DEFAULT_VARIANT = "default"  # cj.fit_monitor at its defaults (experiments.baseline_rows)
KNN_VARIANT = "1nn-dtw"  # the knn-dtw kind's 1-NN DTW classifier (experiments.baseline_rows)
KERNEL_VARIANT = "kernel-ridge"  # the kernel-ridge kind's random-kernel classifier (experiments.kernel_classifier)
MODEL_FREE_VARIANTS = (KNN_VARIANT, KERNEL_VARIANT)
ROW_VARIANTS = (*VARIANTS, DEFAULT_VARIANT, *MODEL_FREE_VARIANTS)  # every monitor a table may show
THESIS_COLUMNS = [0, 1]  # the thesis' two features come first in every set, "all" included
NEGATIVES = ("nm", "reversed")
FEATURES = ("2d", "1d")
SCORES = ("f1", "auc", "best_f1")
K_FREE = ("ensemble", "select")


class Decisions(NamedTuple):
    """One fitted monitor's decision values. test: (R_test,); train: (R_train,) on the
    features it was fitted on; train_labels: (R_train,) bool; failed: a fit failed."""

    test: np.ndarray
    train: np.ndarray
    train_labels: np.ndarray
    failed: bool


def _usable(*arrays) -> bool:
    return all(a is not None and np.all(np.isfinite(a)) for a in arrays)


def monitor_decisions(train_pos, train_neg, test_features: Sequence, kind: str, num_test: int, feature_set: str = "thesis") -> Decisions:
    """Fits a ``kind`` ("1d" / "2d") monitor on (R_pos, F) and (R_neg, F) training features of
    ``feature_set`` and returns its decisions on the mean of ``test_features`` (a list of
    (num_test, F) arrays, e.g. one per fold model, as ``Monitor.scoring_features`` averages
    them; one array for the full model)."""
    if not _usable(train_pos, train_neg, *test_features):
        return Decisions(np.ones(num_test), np.zeros(0), np.zeros(0, bool), True)
    if kind == "1d":  # the thesis score: the first two features, whatever the set
        cut = THESIS_COLUMNS
        train_pos, train_neg, test_features = train_pos[:, cut], train_neg[:, cut], [f[:, cut] for f in test_features]
        feature_set = "thesis"
    mon = fit_monitor_from_features(train_pos, train_neg, features=kind, feature_set=feature_set)
    test = np.asarray(mon.decide(np.mean(test_features, axis=0)), np.float64)
    train = np.asarray(mon.decide(np.concatenate([train_pos, train_neg])), np.float64)
    labels = np.r_[np.ones(len(train_pos), bool), np.zeros(len(train_neg), bool)]
    return Decisions(test, train, labels, False)


def score(y_true: np.ndarray, decisions: np.ndarray) -> dict:
    """{"f1", "auc", "best_f1"} of test decision values (R,) against labels (R,) bool."""
    return {
        "f1": metrics.macro_f1(y_true, decisions >= 0),
        "auc": metrics.roc_auc(y_true, decisions),
        "best_f1": metrics.best_threshold_macro_f1(y_true, decisions),
    }


def _train_quality(d: Decisions) -> tuple[float, float]:
    if d.failed or d.train_labels.all() or not d.train_labels.any():
        return (-np.inf, -np.inf)
    return (metrics.macro_f1(d.train_labels, d.train >= 0), metrics.roc_auc(d.train_labels, d.train))


def k_free(by_k: dict, y_true: np.ndarray) -> dict:
    """The K-free rows of one (variant, negatives, features) over {K: Decisions}.

    -> {"ensemble": scores, "select": scores + {"chosen_K": K}}.
    """
    usable = {k: d for k, d in by_k.items() if not d.failed}
    if usable:
        ensemble = np.mean([d.test for d in usable.values()], axis=0)
    else:
        ensemble = np.ones(len(y_true))
    ks = sorted(by_k)
    chosen = max(ks, key=lambda k: (*_train_quality(by_k[k]), -k))
    return {
        "ensemble": score(y_true, ensemble),
        "select": {**score(y_true, by_k[chosen].test), "chosen_K": int(chosen)},
    }


def _chosen_columns(oof: dict | None, folds: list, neg_name: str, k) -> tuple[str, list[int]]:
    """The set "auto" picks for one (negatives, K) from its out-of-fold training features
    ("thesis" when the features are unusable or no two folds hold both classes)."""
    pos, neg = (None, None) if oof is None else (oof["pos"][k], oof[neg_name][k])
    if not _usable(pos, neg):
        return "thesis", THESIS_COLUMNS
    fold_ids = np.concatenate([np.full(len(f[name][k]), i) for name in ("pos", neg_name) for i, f in enumerate(folds)])
    labels = np.r_[np.ones(len(pos), bool), np.zeros(len(neg), bool)]
    chosen = choose_feature_set(np.concatenate([pos, neg]), labels, fold_ids, l2=DEFAULT_L2, dtype=None, fallback="thesis",
                                candidates=TABLE_CANDIDATES, computed="all", margin=None).chosen
    return chosen, columns(chosen, dim_of(pos.shape[1], "all"), "all")


def _select(source: dict, k, cols) -> dict:
    """{name: {k: K's features cut to ``cols``}} of source (cols None: uncut)."""
    def cut(f):
        return f if f is None or cols is None else f[:, cols]

    return {name: {k: cut(by_k[k])} for name, by_k in source.items()}


def evaluate_family(family: str, full: dict, oof: dict | None, folds: list, num_states: Sequence[int], num_test: tuple[int, int],
                    feature_set: str = "thesis") -> dict:
    """Every monitor of one near-miss family: {row: {metric name: value}}, rows = each K and K_FREE.

    full / oof: {name: {K: (R, F) features or None}} with names "pos", "reversed",
    "nm/<family>" (training sets; oof = out-of-fold, None without cross-fitting) and, in
    ``full`` and in each of ``folds`` (the fold models' features), "test/pos" and
    "test/nm/<family>". num_test: (test successes, test near-misses). feature_set: the set
    the features hold, or "auto" (they hold "all"; each 2-D monitor chooses its set).
    Metric names: "<family>/<negatives>/<features>/<variant>/<score>".
    """
    y_true = np.r_[np.ones(num_test[0], bool), np.zeros(num_test[1], bool)]
    n = int(y_true.size)
    rows: dict = {k: {} for k in (*num_states, *K_FREE)}

    def test_set(source, k):
        a, b = source["test/pos"][k], source[f"test/nm/{family}"][k]
        return None if a is None or b is None else np.concatenate([a, b])

    for neg in NEGATIVES:
        neg_name = f"nm/{family}" if neg == "nm" else "reversed"
        for feat in FEATURES:
            by_variant: dict = {v: {} for v in VARIANTS}
            for k in num_states:
                full_k, oof_k, folds_k, chosen = full, oof, folds, feature_set
                if feature_set == AUTO:
                    chosen, cols = _chosen_columns(oof, folds, neg_name, k) if feat == "2d" else ("thesis", THESIS_COLUMNS)
                    full_k, folds_k = _select(full, k, cols), [_select(f, k, cols) for f in folds]
                    oof_k = None if oof is None else _select(oof, k, cols)
                    for name in TABLE_CANDIDATES:
                        rows[k][f"{family}/{neg}/{feat}/set_{name}"] = float(name == chosen)
                full_test = [test_set(full_k, k)]
                by_variant["in-sample"][k] = monitor_decisions(full_k["pos"][k], full_k[neg_name][k], full_test, feat, n, chosen)
                if oof_k is not None:
                    by_variant["cross-fit"][k] = monitor_decisions(oof_k["pos"][k], oof_k[neg_name][k], full_test, feat, n, chosen)
                    fold_tests = [test_set(f, k) for f in folds_k]
                    by_variant["cross-fit-folds"][k] = monitor_decisions(oof_k["pos"][k], oof_k[neg_name][k], fold_tests, feat, n, chosen)
            for variant, by_k in by_variant.items():
                if by_k:
                    record_scores(rows, f"{family}/{neg}/{feat}/{variant}", by_k, y_true)
    return rows


def record_scores(rows: dict, prefix: str, by_k: dict, y_true: np.ndarray) -> None:
    """Writes the scores of {K: Decisions} into rows[K] and their K-free rows into rows["ensemble"]
    and rows["select"], as "<prefix>/<score>" (in place)."""
    for k, d in by_k.items():
        for name, value in score(y_true, d.test).items():
            rows[k][f"{prefix}/{name}"] = value
    for row, values in k_free(by_k, y_true).items():
        for name, value in values.items():
            rows[row][f"{prefix}/{name}"] = value
