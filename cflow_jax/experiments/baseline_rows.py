"""The rows of a monitoring unit beside the thesis' monitors: the library's default monitor, 1-NN DTW.

* ``default`` (``DEFAULT_VARIANT``): the monitor a user gets, ``cj.fit_monitor(model,
  train.success, negatives, groups=(success_ids, negative_ids), key=<the key the model was
  fitted with>)`` with every other argument at its default (today: cross-fitted by
  demonstration, predicting with the fold models, ``monitor.one_model.DEFAULT_CROSS_FIT_SET``
  features; whatever ``cj.fit_monitor`` does by default, this row does), scored by
  ``monitor.decision_function`` on the test sets. Its fold models are the unit's own
  (``fold_fitter``): the unit refits the same folds (one per training demonstration) with the
  same config and key as ``cj.fit_monitor`` would, hmmlearn's by hmmlearn, so nothing is fitted
  twice; a fold the unit does not hold is refitted as ``cj.fit_monitor`` refits it (a feature
  set that fits models on the negatives still fits those, per monitor and fold). Negatives
  "nm" only: the family's training near-misses, the call a user with near-misses makes.
  K-free rows as for the thesis' monitors (``monitor_eval.k_free``, on the monitor's
  decisions of its own training features). A model that failed to fit, or a monitor that
  cannot be fitted on it (a ValueError, e.g. non-finite features), is a monitor that calls
  every sequence a success.
* ``1nn-dtw`` (``KNN_VARIANT``), the model kind ``knn-dtw``: ``knn_dtw.fit_knn_dtw`` on the
  unit's training successes against the family's training near-misses ("nm") or the reversed
  training successes ("reversed"), scored on the same test sets; it has no K, so every K row
  and K-free row holds the same scores (their mean over K is that score too).

* ``kernel-ridge`` (``KERNEL_VARIANT``), the model kind ``kernel-ridge``: the random-convolution-kernel
  classifier (``kernel_classifier.fit_kernel_ridge``, MiniRocket-style features and a ridge) on the same
  training executions, like ``1nn-dtw``.

All are recorded under the features "2d" (``<family>/<negatives>/2d/<variant>/<score>``),
the column the tables read for the 2-D monitors; neither has a "1d" form.
"""

from __future__ import annotations

import time

import numpy as np

from cflow_jax.data.validation import as_key
from cflow_jax.experiments.knn_dtw import fit_knn_dtw
from cflow_jax.experiments.models import fit_hmmlearn
from cflow_jax.experiments.kernel_classifier import fit_kernel_ridge
from cflow_jax.experiments.monitor_eval import DEFAULT_VARIANT, K_FREE, KERNEL_VARIANT, KNN_VARIANT, Decisions, record_scores, score
from cflow_jax.fitting import training

__all__ = ["default_monitor_rows", "knn_dtw_rows"]


def _test_set(test) -> dict:
    """{family: (Demos of the test successes then near-misses, (R,) bool labels)}."""
    out = {}
    for family, (success, near_miss) in test.items():
        out[family] = (success.concatenate(near_miss), np.r_[np.ones(len(success), bool), np.zeros(len(near_miss), bool)])
    return out


_MODEL_FREE = {"knn-dtw": (KNN_VARIANT, fit_knn_dtw), "kernel-ridge": (KERNEL_VARIANT, fit_kernel_ridge)}


def knn_dtw_rows(train, near_miss: dict, test: dict, num_states, kind: str = "knn-dtw") -> dict:
    """The unit of a model-free kind (``knn-dtw``, ``kernel-ridge``): {row: record} for every K and K-free row.

    train: LasaKeyframes of the training successes; near_miss: {family: training near-miss
    Demos}; test: {family: (test success Demos, test near-miss Demos)}.
    """
    variant, fit = _MODEL_FREE[kind]
    t0 = time.perf_counter()
    reversed_fit = fit(train.success, train.success.reversed())
    values = {}
    for family, (batch, y) in _test_set(test).items():
        for neg, classifier in (("nm", fit(train.success, near_miss[family])), ("reversed", reversed_fit)):
            for name, value in score(y, classifier.decision_function(batch)).items():
                values[f"{family}/{neg}/2d/{variant}/{name}"] = value
    seconds = time.perf_counter() - t0
    return {row: {"failed": False, "fit_seconds": seconds / len(num_states), **values} for row in (*num_states, *K_FREE)}


def _same_demos(a, b) -> bool:
    return np.array_equal(np.asarray(a.lengths), np.asarray(b.lengths)) and np.array_equal(np.asarray(a.x), np.asarray(b.x))


def _fold_fitter(kind: str, model, k: int, folds: list, seed: int):
    """``fit_monitor``'s fold_fitter that hands back the unit's fold models: folds is a list of
    (training positives of the fold, FittedOverK of the fold)."""

    if kind == "hmmlearn":
        refit_fold = lambda fold, positives: fit_hmmlearn(positives, k, seed)
    else:  # as cj.fit_monitor refits without a fold_fitter: a capacity search's fold fits where they match, else cj.fit
        refit_fold = training.fold_fitter(model, model.config, as_key(seed)) or (lambda fold, positives: training.fit(model.config, positives, key=seed))

    def fit_fold(fold, positives):
        if fold < len(folds) and _same_demos(folds[fold][0], positives):
            refit = folds[fold][1].models[k]
        else:
            refit = refit_fold(fold, positives)
        if refit is None:
            raise ValueError(f"the {kind} model of fold {fold} failed to fit")
        return refit

    return fit_fold


def _fit_default(model, positives, negatives, groups, seed, fold_fitter):
    """``cj.fit_monitor`` at its defaults (the key: the model's own), or None where it cannot be fitted."""
    import cflow_jax as cj

    if model is None:
        return None
    try:
        return cj.fit_monitor(model, positives, negatives, groups=groups, key=seed, fold_fitter=fold_fitter)
    except ValueError:
        return None


def _decisions(mon, batch) -> Decisions:
    """The monitor's decisions on a test batch and on its own training features."""
    test = None if mon is None else np.asarray(mon.decision_function(batch), np.float64)
    if test is None or not np.all(np.isfinite(test)):
        return Decisions(np.ones(len(batch)), np.zeros(0), np.zeros(0, bool), True)
    train = np.asarray(mon.decide(mon.info.features), np.float64)
    return Decisions(test, train, np.asarray(mon.info.labels, bool), False)


def _described(mon) -> str:
    chosen = "chosen per unit" if mon.info.feature_scores is not None else repr(mon.feature_set)
    return f"features={mon.kind!r}, feature_set {chosen}, predict_with={mon.predict_with!r}, {mon.info.num_refits} fold models"


def default_monitor_rows(kind: str, fitted, folds: list, train, near_miss: dict, near_miss_ids: dict, test: dict, num_states, seed: int) -> dict:
    """The default monitor of every K of one unit: {row: {metric: value}} for every K and K-free row.

    fitted: the unit's FittedOverK (models fitted with key PRNGKey(seed)); folds: [(training
    positives of fold f, FittedOverK of fold f)]; train: LasaKeyframes of the training
    successes; near_miss / near_miss_ids: {family: training near-miss Demos / their demo ids};
    test: {family: (test success Demos, test near-miss Demos)}. Each K row also gets
    "default_monitor": how the fitted monitor is set up (its kind, predict_with), and
    "default_evidence": {family: the feature set it decided on (chosen per unit by "auto")}.
    """
    tests = _test_set(test)
    by_family: dict = {family: {} for family in tests}
    rows: dict = {k: {} for k in (*num_states, *K_FREE)}
    for k in num_states:
        model = fitted.models[k]
        fold_fitter = _fold_fitter(kind, model, k, folds, seed)
        for family, (batch, _) in tests.items():
            groups = (train.success_ids, near_miss_ids[family])
            mon = _fit_default(model, train.success, near_miss[family], groups, seed, fold_fitter)
            by_family[family][k] = _decisions(mon, batch)
            if mon is not None:
                rows[k]["default_monitor"] = _described(mon)
                rows[k].setdefault("default_evidence", {})[family] = mon.feature_set
    for family, decisions in by_family.items():
        record_scores(rows, f"{family}/nm/2d/{DEFAULT_VARIANT}", decisions, tests[family][1])
    return rows
