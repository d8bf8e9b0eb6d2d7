"""Goal-model monitoring: is an execution a success or a near-miss? (thesis 3.3, 4.4.2)

A fitted goal model (any kind: Gaussian HMM, GenHMM, C-FlowHMM) turns a demonstration into
a few features (``cflow_jax.monitor.features``: the thesis' two, the "predictive"
set that also localises a deviation, the "goal" set that also scores where it ends, "goal_dims"
that scores each coordinate of the end, or "all"), and a classifier (``cflow_jax.monitor.classifier``:
"1d" threshold on the thesis score, "2d" logistic regression on any number of features)
fitted on training positives (successes) vs training negatives (near-misses, or the
time-reversed positives) labels new executions. The Monitor holds the model it was fitted
for, so ``monitor.predict(demos)`` needs nothing else.

Beyond the thesis:

* **Cross-fitting** (``cross_fit=True``, ``cflow_jax.monitor.crossfit``): the classifier is
  fitted on out-of-fold features, each scored by a model refitted without that fold.
* **Predicting with the fold models** (``predict_with="folds"``, the default when
  cross-fitted): the classifier was fitted on features of fold models (trained on fewer
  demos), so the full model's features are shifted against it; the monitor keeps the fold
  models and scores a new execution with every one of them, deciding on their mean features.
  ``"full"`` scores with the full model (the behaviour before), ``"calibrated"`` with the
  full model's features shifted by their mean difference to the fold models' on the
  positives both were trained on. Measured on held-out LASA near-misses
  (``benchmarks/monitor_heldout.py --part shift``, 3 shapes x 3 families x 2 repeats, K=5,
  thesis features): the gap between the fitted and the best test threshold's macro-F1 is
  0.145 / 0.109 / 0.065 (full / calibrated / folds) for the Gaussian HMM, 0.133 / 0.139 /
  0.136 for the C-FlowHMM; fitted macro-F1 0.59 / 0.63 / 0.67 and 0.57 / 0.57 / 0.58.
* **Online monitoring** (``cflow_jax.monitor.online.monitor_online``): the features of every prefix.
"""

from __future__ import annotations

from cflow_jax.model.hmm import HMM
from cflow_jax.monitor import kfree
from cflow_jax.monitor.alarm import ALARM_MARGIN
from cflow_jax.monitor.anchor import ANCHOR_ALPHA
from cflow_jax.monitor.classifier import DEFAULT_L2
from cflow_jax.monitor.features import FEATURE_SETS, features_core, monitor_features  # noqa: F401 (re-exported)
from cflow_jax.monitor.fitted import Monitor, MonitorFitInfo  # noqa: F401 (re-exported)
from cflow_jax.monitor.one_model import (  # noqa: F401 (re-exported)
    FEATURE_NAMES,
    PREDICT_WITH,
    _auto_cross_fit,
    fit_model_monitor,
    fit_monitor_from_features,
    reversed_negatives,
)

__all__ = [
    "DEFAULT_L2",
    "FEATURE_NAMES",
    "FEATURE_SETS",
    "PREDICT_WITH",
    "Monitor",
    "MonitorFitInfo",
    "OnlineResult",
    "fit_monitor",
    "fit_monitor_from_features",
    "monitor_features",
    "monitor_online",
    "reversed_negatives",
]


def fit_monitor(
    model,
    positives,
    negatives="reversed",
    features: str = "2d",
    cross_fit: bool | str = "auto",
    groups=None,
    num_folds: int | None = None,
    key=None,
    refit_config=None,
    l2: float = DEFAULT_L2,
    feature_set: str | None = None,
    predict_with: str = "folds",
    alarm_margin: float = ALARM_MARGIN,
    fold_fitter=None,
    anchor_alpha: float | None = ANCHOR_ALPHA,
    progress: bool = False,
    **kfree_kwargs,
) -> Monitor:
    """Fits a success / failure monitor on a goal model's features.

    model: the goal model (any kind), normally fitted on ``positives``. A ``cj.sweep``
        result (or a {K: model} dict) gives the K-free monitor of ``cj.fit_kfree_monitor``.
    positives: Demos (or list of (T, D) arrays) of successful training executions.
    negatives: Demos of failures (near-misses), or "reversed" for ``positives.reversed()``.
    features: "1d" (threshold on the thesis score f_1 + f_2) or "2d" (logistic regression
        on every feature of ``feature_set``).
    cross_fit: score the training sequences out of fold (``cflow_jax.monitor.crossfit``).
        "auto" (default): cross-fit when the demonstration ids (``groups``, or the Demos'
        own) name at least two positive demonstrations, else in-sample.
    groups: (pos_ids, neg_ids), the demonstration id of every positive / negative sequence
        (neg_ids may be None when negatives="reversed"). Default: the Demos' own ids
        (``Demos.ids``, set by every loader and by ``cj.datasets.lasa_keyframes``); a
        negative whose id a positive has is held out with it (LASA's near-misses are drawn
        from the same demonstrations as its successes), negatives without ids are held out
        with none. Without any ids, cross-fitting needs ``groups``.
    num_folds: folds over the distinct positive demo ids (default: one per id, i.e.
        leave-one-demo-out); ids are dealt to folds round robin in sorted order.
    key: PRNGKey (or int seed) of every refit; default: the key the model was fitted with
        (``model.info.key``, recorded by ``cj.fit``; PRNGKey(0) for a model without one), so
        that refits differ from it only in their data.
    refit_config: config of the refits (default ``model.config``).
    l2: L2 penalty of the "2d" classifier.
    feature_set: "thesis" (2 features), "predictive" (5), "goal" (3), "goal_dims" (2 + D),
        "all" (6 + D; D the data dimension), "path" (5 + D), "contrast" (5 + D; with a negative
        model fitted on ``negatives``; see
        ``monitor_features``) or "auto": the set whose classifier scores best on cross-fitted
        folds it was not fitted on (``cflow_jax.monitor.feature_choice``; needs cross-fitting
        and features="2d"; ``monitor.feature_set`` is the chosen one, ``monitor.info.feature_scores``
        the scores). Default None: ``monitor.defaults.DEFAULT_CROSS_FIT_SET`` ("auto") for a
        cross-fitted "2d" monitor, else "thesis" (an in-sample goal Gaussian has seen every
        training end point).
    predict_with: with cross-fitting, "folds" (default), "full" or "calibrated" (module
        docstring); ignored without cross-fitting (the model itself scores).
    alarm_margin: the alarm's levels lie this many spreads below the worst out-of-fold training
        success of each alarm column (progress deviation, worst stretch, the ratio's CUSUM, those
        the feature set has; ``cflow_jax.monitor.alarm``).
    fold_fitter: optional (fold index, training positives) -> model, used for the fold
        models instead of ``cj.fit(refit_config, train, key)`` (e.g. sweep members).
    anchor_alpha: with cross-fitting, the verdict also needs the decision typical of the
        out-of-fold training successes: at most this share of new successful demonstrations is
        rejected by that test (``cflow_jax.monitor.anchor``; ``monitor.p_value(demos)``); None
        turns it off (the classifier's boundary alone).
    progress: show a bar over the cross-fit's folds (one refit each).
    Returns a Monitor bound to ``model``; ``monitor.info`` holds the training features,
    labels and folds.
    """
    if not isinstance(model, HMM):
        if kfree.is_model_collection(model):
            if key is not None or refit_config is not None or fold_fitter is not None:
                raise ValueError("key, refit_config and fold_fitter are for one model: a sweep's fold models use each member's own config and seed")
            return kfree.fit_kfree_monitor(model, positives, negatives, features=features, groups=groups, num_folds=num_folds, cross_fit=cross_fit,
                                           l2=l2, feature_set=feature_set, predict_with=predict_with,
                                           alarm_margin=alarm_margin, anchor_alpha=anchor_alpha, progress=progress, **kfree_kwargs)
        raise ValueError(f"model must be a fitted HMM (cj.fit) or a cj.sweep result; got {type(model).__name__}")
    if kfree_kwargs:
        raise TypeError(f"unexpected arguments {sorted(kfree_kwargs)} (they are for a sweep result)")
    return fit_model_monitor(
        model, positives, negatives, features=features, cross_fit=cross_fit, groups=groups, num_folds=num_folds, key=key,
        refit_config=refit_config, l2=l2, feature_set=feature_set, predict_with=predict_with,
        alarm_margin=alarm_margin, fold_fitter=fold_fitter, anchor_alpha=anchor_alpha, progress=progress,
    )


def __getattr__(name):
    # The online monitor lives in its own module, which builds on this one.
    if name in ("OnlineResult", "monitor_online"):
        from cflow_jax.monitor import online

        return getattr(online, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
