"""Goal-model monitoring: is an execution a success or a near-miss? (thesis 3.3, 4.4.2)

A fitted goal model (any kind: Gaussian HMM, GenHMM, C-FlowHMM) turns a demonstration into
a few features (``cflow_jax.monitoring_features``: the thesis' two, or the "predictive"
set that also localises a deviation), and a classifier (``cflow_jax.monitor_classifier``:
"1d" threshold on the thesis score, "2d" logistic regression on any number of features)
fitted on training positives (successes) vs training negatives (near-misses, or the
time-reversed positives) labels new executions. The Monitor holds the model it was fitted
for, so ``monitor.predict(demos)`` needs nothing else.

Beyond the thesis:

* **Cross-fitting** (``cross_fit=True``, ``cflow_jax.monitor_crossfit``): the classifier is
  fitted on out-of-fold features, each scored by a model refitted without that fold.
* **Predicting with the fold models** (``predict_with="folds"``, the default when
  cross-fitted): the classifier was fitted on features of fold models (trained on fewer
  demos), so the full model's features are shifted against it; the monitor keeps the fold
  models and scores a new execution with every one of them, averaging their decisions.
  ``"full"`` scores with the full model (the behaviour before), ``"calibrated"`` with the
  full model's features shifted by their mean difference to the fold models' on the
  positives both were trained on.
* **Online monitoring** (``cflow_jax.online.monitor_online``): the features of every prefix.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from cflow_jax import metrics as _metrics
from cflow_jax import monitor_crossfit
from cflow_jax._validation import as_demos, check_feature_dim
from cflow_jax.data.demos import Demos
from cflow_jax.hmm import HMM
from cflow_jax.monitor_classifier import DEFAULT_L2, KINDS, fit_rule
from cflow_jax.monitoring_features import (
    FEATURE_SETS,
    check_feature_set,
    features_of,
    fit_progress,
    needs_progress,
    numpy_features,
    prepare,
)

Array = jax.Array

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

FEATURE_NAMES = FEATURE_SETS["thesis"]
PREDICT_WITH = ("folds", "full", "calibrated")


def monitor_features(model: HMM, demos, feature_set: str = "thesis", progress=None) -> Array:
    """The monitoring features of each demo. Demos (R, T_max, D) -> (R, F).

    feature_set "thesis" (F = 2): log p(x_{1:T}) / T and the log terminal probability
    log sum_k p(s_T = k | x) end_k (log space: float32 equals float64 to 1e-3 relative
    down to -700). "predictive" (F = 5) adds the min and last predictive log-likelihood and
    the progress-aware deviation, whose per-state expectations ``progress`` (a
    ProgressModel) default to ``fit_progress(model, demos)``: pass the one fitted on the
    training positives (a Monitor does) to score new executions.
    """
    check_feature_set(feature_set)
    demos = prepare(model, demos)
    if needs_progress(feature_set) and progress is None:
        progress = fit_progress(model, demos)
    return features_of(model, progress, demos, feature_set)


@jax.jit
def features_core(model: HMM, demos: Demos) -> Array:
    """The thesis features without input checks: pure and jittable, so it vmaps over stacked
    models (e.g. every member of a sweep at once). Demos (R, T_max, D) -> (R, 2)."""
    return features_of(model, None, demos, "thesis")


def reversed_negatives(positives) -> Demos:
    """The time-reversed positives, the thesis' stand-in negatives when no NM data exist."""
    return as_demos(positives).reversed()


@struct.dataclass
class MonitorFitInfo:
    """How a monitor was fitted.

    features: (N, F) the training features the classifier saw (out-of-fold when cross-fitted),
        positives first, then negatives.
    labels: (N,) bool, True for positives.
    folds: (N,) int, the fold that scored each training sequence; -1 = no fold held it out
        (no cross-fitting, or a negative whose demo id no positive has).
    num_refits: number of models refitted for cross-fitting (0 without).
    train_macro_f1: macro-F1 of the monitor on its training features.
    """

    features: Array
    labels: Array
    folds: Array
    num_refits: int = struct.field(pytree_node=False, default=0)
    train_macro_f1: float = struct.field(pytree_node=False, default=float("nan"))


def _same_model(a: HMM, b: HMM) -> bool:
    if a is b:
        return True
    if type(a.config) is not type(b.config) or a.config != b.config:
        return False
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    return len(la) == len(lb) and all(np.shape(x) == np.shape(y) and np.array_equal(x, y) for x, y in zip(la, lb))


@struct.dataclass
class Monitor:
    """A fitted success / failure classifier on monitoring features.

    kind: "1d" (threshold on f_1 + f_2) or "2d" (logistic regression on standardised features).
    weights: (F,), bias: (), feature_mean: (F,), feature_scale: (F,):
        decision = ((f - feature_mean) / feature_scale) @ weights + bias; success iff decision >= 0.
        For "1d" weights = (1, 1), mean 0, scale 1 and bias = -threshold.
    info: MonitorFitInfo, or None.
    feature_set: the features it classifies ("thesis" or "predictive").
    model: the model it was fitted for (None from ``fit_monitor_from_features``).
    progress: ProgressModel of ``model`` (None unless the feature set needs it).
    fold_models, fold_progress: the cross-fitting fold models and their ProgressModels (or None).
    predict_with: "full" (score with ``model``), "folds" (average the fold models'
        decisions) or "calibrated" (``model``'s features minus ``calibration``).
    calibration: (F,) shift for "calibrated", or None.
    alarm_level: () level of the online deviation alarm (feature_set "predictive"), or None.
    """

    kind: str = struct.field(pytree_node=False)
    weights: Array
    bias: Array
    feature_mean: Array
    feature_scale: Array
    info: Any = None
    feature_set: str = struct.field(pytree_node=False, default="thesis")
    model: Any = None
    progress: Any = None
    fold_models: Any = None
    fold_progress: Any = None
    predict_with: str = struct.field(pytree_node=False, default="full")
    calibration: Any = None
    alarm_level: Any = None

    @property
    def threshold(self) -> float:
        """The "1d" threshold on f_1 + f_2."""
        if self.kind != "1d":
            raise ValueError(f"threshold is defined for a '1d' monitor; this one is {self.kind!r}")
        return float(-self.bias)

    def decide(self, features) -> Array:
        """Decision values from features. (..., F) -> (...); >= 0 means success."""
        f = jnp.asarray(features)
        z = (f - self.feature_mean) / self.feature_scale
        return z @ self.weights + self.bias

    def _model_and_demos(self, args):
        if len(args) == 1:
            model, demos = None, args[0]
        elif len(args) == 2:
            model, demos = args
        else:
            raise TypeError(f"pass demos, or (model, demos); got {len(args)} arguments")
        own = model is None or (self.model is not None and _same_model(model, self.model))
        if model is None:
            if self.model is None:
                raise ValueError("this monitor holds no model (fitted from features): pass (model, demos)")
            model = self.model
        elif not isinstance(model, HMM):
            raise ValueError(f"model must be a fitted HMM; got {type(model).__name__}")
        if not own and (self.predict_with != "full" or needs_progress(self.feature_set)):
            raise ValueError(
                f"this monitor (predict_with={self.predict_with!r}, feature_set={self.feature_set!r}) is "
                "bound to the model it was fitted for: call it with the demos only"
            )
        return model, demos

    def features(self, *args) -> Array:
        """Features of the model it scores with, uncalibrated: (demos) or (model, demos) -> (R, F)."""
        model, demos = self._model_and_demos(args)
        return monitor_features(model, demos, self.feature_set, self.progress)

    def scoring_features(self, *args) -> Array:
        """The features its decision is made on. -> (R, F).

        "folds": the mean of the fold models' features (decisions are linear in features,
        so deciding on the mean equals averaging the folds' decisions); "calibrated": the
        model's features minus ``calibration``; "full": the model's features.
        """
        model, demos = self._model_and_demos(args)
        if self.predict_with == "folds":
            demos = prepare(model, demos)
            per_fold = [features_of(m, p, demos, self.feature_set) for m, p in zip(self.fold_models, self.fold_progress)]
            return jnp.mean(jnp.stack(per_fold), axis=0)
        f = monitor_features(model, demos, self.feature_set, self.progress)
        return f - self.calibration if self.predict_with == "calibrated" else f

    def decision_function(self, *args) -> Array:
        """Signed score of each demo: (demos) or (model, demos) -> (R,); >= 0 means success."""
        return self.decide(self.scoring_features(*args))

    def predict(self, *args) -> Array:
        """(demos) or (model, demos) -> (R,) bool, True = success."""
        return self.decision_function(*args) >= 0


def _check_kind(kind, l2):
    if kind not in KINDS:
        raise ValueError(f"features must be '1d' or '2d'; got {kind!r}")
    if not l2 >= 0:
        raise ValueError(f"l2 must be >= 0; got {l2}")


def fit_monitor_from_features(pos_features, neg_features, features: str = "2d", l2: float = DEFAULT_L2, dtype=None, feature_set=None) -> Monitor:
    """The classifier of ``fit_monitor`` fitted on given features. (R_pos, F), (R_neg, F) -> Monitor.

    Use it with features computed elsewhere (cached, or from ``monitor_features``).
    feature_set: the set the columns come from (default: "thesis" for F = 2, else
    "predictive"); it must match F.
    """
    _check_kind(features, l2)
    pos_f = np.asarray(pos_features, np.float64)
    neg_f = np.asarray(neg_features, np.float64)
    for name, f in (("positive", pos_f), ("negative", neg_f)):
        if f.ndim != 2 or f.shape[0] == 0 or f.shape[1] != pos_f.shape[-1]:
            raise ValueError(f"{name} features must have shape (R, F) with R >= 1 and one F for both; got {f.shape}")
    if feature_set is None:
        feature_set = "thesis" if pos_f.shape[1] == 2 else "predictive"
    if len(FEATURE_SETS[check_feature_set(feature_set)]) != pos_f.shape[1]:
        raise ValueError(f"feature_set {feature_set!r} has {len(FEATURE_SETS[feature_set])} features; got {pos_f.shape[1]} columns")
    train_features = np.concatenate([pos_f, neg_f])
    labels = np.concatenate([np.ones(len(pos_f), bool), np.zeros(len(neg_f), bool)])
    if not np.all(np.isfinite(train_features)):
        bad = int(np.argwhere(~np.isfinite(train_features))[0, 0])
        raise ValueError(
            f"non-finite monitoring feature for training sequence {bad} (positives first, then "
            "negatives): check the model and the data"
        )
    dtype = jnp.zeros(()).dtype if dtype is None else dtype
    rule = fit_rule(features, train_features, labels, l2, dtype)
    mon = Monitor(kind=features, weights=rule.weights, bias=rule.bias, feature_mean=rule.mean, feature_scale=rule.scale, feature_set=feature_set)
    train_f1 = _metrics.macro_f1(labels, np.asarray(mon.decide(jnp.asarray(train_features, dtype))) >= 0)
    info = MonitorFitInfo(
        features=jnp.asarray(train_features, dtype),
        labels=jnp.asarray(labels),
        folds=jnp.full(len(labels), -1, jnp.int32),
        train_macro_f1=float(train_f1),
    )
    return mon.replace(info=info)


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
    feature_set: str = "thesis",
    predict_with: str = "folds",
    alarm_false_rate: float = 0.05,
    fold_fitter=None,
    **kfree_kwargs,
) -> Monitor:
    """Fits a success / failure monitor on a goal model's features.

    model: the goal model (any kind), normally fitted on ``positives``. A ``cj.sweep``
        result (or a {K: model} dict) gives the K-free monitor of ``cj.fit_kfree_monitor``.
    positives: Demos (or list of (T, D) arrays) of successful training executions.
    negatives: Demos of failures (near-misses), or "reversed" for ``positives.reversed()``.
    features: "1d" (threshold on the thesis score f_1 + f_2) or "2d" (logistic regression
        on every feature of ``feature_set``).
    cross_fit: score the training sequences out of fold (``cflow_jax.monitor_crossfit``).
        "auto" (default): cross-fit when ``groups`` are given and name at least two
        demonstrations, else in-sample.
    groups: (pos_ids, neg_ids), the demonstration id of every positive / negative sequence
        (required with cross_fit; neg_ids may be None when negatives="reversed").
    num_folds: folds over the distinct positive demo ids (default: one per id, i.e.
        leave-one-demo-out); ids are dealt to folds round robin in sorted order.
    key: PRNGKey of every refit (default PRNGKey(0), ``cj.fit``'s default): use the key
        the model itself was fitted with so that refits differ from it only in their data.
    refit_config: config of the refits (default ``model.config``).
    l2: L2 penalty of the "2d" classifier.
    feature_set: "thesis" (2 features) or "predictive" (5; see ``monitor_features``).
    predict_with: with cross-fitting, "folds" (default), "full" or "calibrated" (module
        docstring); ignored without cross-fitting (the model itself scores).
    alarm_false_rate: with feature_set "predictive", the online deviation alarm's level is
        this quantile of the training positives' (out-of-fold) worst progress deviation.
    fold_fitter: optional (fold index, training positives) -> model, used for the fold
        models instead of ``cj.fit(refit_config, train, key)`` (e.g. sweep members).
    Returns a Monitor bound to ``model``; ``monitor.info`` holds the training features,
    labels and folds.
    """
    if not isinstance(model, HMM):
        from cflow_jax import kfree

        if kfree.is_model_collection(model):
            return kfree.fit_kfree_monitor(model, positives, negatives, features=features, groups=groups, num_folds=num_folds,
                                           l2=l2, feature_set=feature_set, predict_with=predict_with,
                                           alarm_false_rate=alarm_false_rate, **kfree_kwargs)
        raise ValueError(f"model must be a fitted HMM (cj.fit) or a cj.sweep result; got {type(model).__name__}")
    if kfree_kwargs:
        raise TypeError(f"unexpected arguments {sorted(kfree_kwargs)} (they are for a sweep result)")
    _check_kind(features, l2)
    check_feature_set(feature_set)
    if predict_with not in PREDICT_WITH:
        raise ValueError(f"predict_with must be one of {PREDICT_WITH}; got {predict_with!r}")
    positives = as_demos(positives)
    check_feature_dim(model.num_features, positives)
    reversed_mode = isinstance(negatives, str)
    if reversed_mode:
        if negatives != "reversed":
            raise ValueError(f"negatives must be Demos, a list of arrays or 'reversed'; got {negatives!r}")
        negatives = positives.reversed()
    negatives = as_demos(negatives)
    check_feature_dim(model.num_features, negatives)

    if cross_fit == "auto":
        cross_fit = groups is not None and len(np.unique(np.asarray(groups[0]))) >= 2
    elif not isinstance(cross_fit, bool):
        raise ValueError(f"cross_fit must be True, False or 'auto'; got {cross_fit!r}")
    progress = fit_progress(model, positives) if needs_progress(feature_set) else None
    extra = {}
    if not cross_fit:
        if num_folds is not None:
            raise ValueError("num_folds is only used with cross_fit=True")
        pos_f = numpy_features(model, progress, positives, feature_set)
        neg_f = numpy_features(model, progress, negatives, feature_set)
        folds = np.full(len(positives) + len(negatives), -1)
        num_refits = 0
    else:
        pos_ids, neg_ids = monitor_crossfit.resolve_groups(groups, len(positives), len(negatives), reversed_mode)
        key = jax.random.PRNGKey(0) if key is None else key
        config = model.config if refit_config is None else refit_config
        cf = monitor_crossfit.cross_fit(positives, negatives, pos_ids, neg_ids, num_folds, key, config, feature_set, fold_fitter)
        pos_f, neg_f = cf.pos_features, cf.neg_features
        extra = dict(predict_with=predict_with, fold_models=cf.models, fold_progress=cf.progress)
        shift = None
        if predict_with == "calibrated":
            shift = monitor_crossfit.calibration_shift(model, progress, positives, cf, feature_set)
            extra["calibration"] = jnp.asarray(shift, model.shift.dtype)
        monitor_crossfit.score_unseen(neg_f, cf, negatives, model, progress, feature_set, predict_with, shift)
        folds = np.concatenate([cf.pos_fold, cf.neg_fold])
        num_refits = len(cf.models)

    if needs_progress(feature_set):
        if not 0.0 <= alarm_false_rate <= 1.0:
            raise ValueError(f"alarm_false_rate must lie in [0, 1]; got {alarm_false_rate}")
        column = FEATURE_SETS[feature_set].index("progress_deviation")
        extra["alarm_level"] = jnp.asarray(np.quantile(pos_f[:, column], alarm_false_rate), model.shift.dtype)
    mon = fit_monitor_from_features(pos_f, neg_f, features=features, l2=l2, dtype=model.shift.dtype, feature_set=feature_set)
    info = mon.info.replace(folds=jnp.asarray(folds, jnp.int32), num_refits=int(num_refits))
    return mon.replace(info=info, model=model, progress=progress, **extra)


def __getattr__(name):
    # The online monitor lives in its own module, which imports this one.
    if name in ("OnlineResult", "monitor_online"):
        from cflow_jax import online

        return getattr(online, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
