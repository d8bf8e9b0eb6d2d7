"""Fitting a monitor for one goal model: its features, optional cross-fitting, the classifier.

``fit_model_monitor`` is ``cj.fit_monitor`` for one fitted HMM (``cflow_jax.monitor``
documents every argument); ``fit_monitor_from_features`` fits the classifier alone on
features computed elsewhere. A sweep result's K-free monitor (``cflow_jax.monitor.kfree``) fits one
of these per K.
"""


from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np

from cflow_jax import metrics as _metrics
from cflow_jax.data.demos import Demos
from cflow_jax.data.validation import as_demos, as_key, check_feature_dim, fit_key
from cflow_jax.fitting import training
from cflow_jax.monitor import crossfit
from cflow_jax.monitor.alarm import fit_alarm_levels
from cflow_jax.monitor.anchor import ANCHOR_ALPHA, fit_anchor
from cflow_jax.monitor.classifier import DEFAULT_L2, KINDS, PROBA_INTERCEPT, fit_platt, fit_rule, nested_decisions
from cflow_jax.monitor.defaults import DEFAULT_CROSS_FIT_SET, IN_SAMPLE_SET
from cflow_jax.monitor.feature_choice import AUTO, COMPUTED, choose_feature_set, columns
from cflow_jax.monitor.features import (
    FEATURE_SETS,
    check_feature_set,
    feature_names,
    features_core,
    fixed_columns,
    fit_reference,
    monitor_features,
    needs_goal_dims,
    needs_negative,
    numpy_features,
    uses_negatives,
)
from cflow_jax.monitor.fitted import Monitor, MonitorFitInfo

Array = jax.Array

__all__ = ["DEFAULT_CROSS_FIT_SET", "DEFAULT_L2", "FEATURE_NAMES", "PREDICT_WITH", "fit_model_monitor", "fit_monitor_from_features", "reversed_negatives"]

FEATURE_NAMES = FEATURE_SETS[IN_SAMPLE_SET]
REVERSED_WARNING = (
    "negatives='reversed': the monitor is trained on the successes run backwards, so it knows no failure that runs "
    "forwards (a stop short of the goal, an end beside it, a detour, a wrong speed); those are judged only by how "
    "unlike the training successes they are. Pass recorded failures or near-misses as negatives to train on them."
)
PREDICT_WITH = ("folds", "full", "calibrated")


def reversed_negatives(positives) -> Demos:
    """The time-reversed positives, the thesis' stand-in negatives when no NM data exist."""
    return as_demos(positives).reversed()


def _check_kind(kind, l2):
    if kind not in KINDS:
        raise ValueError(f"features must be '1d' or '2d'; got {kind!r}")
    if not l2 >= 0:
        raise ValueError(f"l2 must be >= 0; got {l2}")


def calibrate(kind: str, features: np.ndarray, labels: np.ndarray, folds, l2: float, dtype, rule, anchor_alpha=None) -> tuple[float, float]:
    """(slope, intercept) of ``predict_proba``: Platt's scaling of the decisions of rules fitted
    without each row's fold (``nested_decisions``, each shifted by its own anchor as the verdict
    is), or of ``rule``'s own in-sample decisions where the folds give no held-out decisions of
    both classes (an in-sample monitor: over-confident, as its features are)."""
    d = np.full(len(labels), np.nan)
    if folds is not None and len(np.unique(folds[folds >= 0])) >= 2:
        d = nested_decisions(features, labels, folds, l2, dtype, kind, anchor_alpha=anchor_alpha)
    judged = np.isfinite(d)
    if not (labels[judged].any() and not labels[judged].all()):
        d, judged = rule.decide(features), np.ones(len(labels), bool)
    return fit_platt(d[judged], labels[judged], intercept=PROBA_INTERCEPT)


def fit_monitor_from_features(pos_features, neg_features, features: str = "2d", l2: float = DEFAULT_L2, dtype=None, feature_set=None,
                              folds=None, anchor_alpha: float | None = ANCHOR_ALPHA) -> Monitor:
    """The classifier of ``fit_monitor`` fitted on given features. (R_pos, F), (R_neg, F) -> Monitor.

    Use it with features computed elsewhere (cached, or from ``monitor_features``).
    feature_set: the set the columns come from (default: the one set of fixed width with F
    columns: "thesis" 2, "goal" 3, "predictive" 5; name the sets whose width depends on D);
    it must match F.
    folds: (R_pos + R_neg,) int fold of each row (-1: none), for the probability's calibration
    on decisions of rules fitted without each fold (default: in-sample decisions) and the anchor.
    anchor_alpha: the false-rejection rate of the verdict's anchor on the successes
    (``cflow_jax.monitor.anchor``; needs folds holding successes of two or more demonstrations);
    None: the classifier's boundary alone.
    """
    _check_kind(features, l2)
    pos_f = np.asarray(pos_features, np.float64)
    neg_f = np.asarray(neg_features, np.float64)
    for name, f in (("positive", pos_f), ("negative", neg_f)):
        if f.ndim != 2 or f.shape[0] == 0 or f.shape[1] != pos_f.shape[-1]:
            raise ValueError(f"{name} features must have shape (R, F) with R >= 1 and one F for both; got {f.shape}")
    if feature_set is None:
        sized = [name for name, columns in FEATURE_SETS.items() if not needs_goal_dims(name) and len(columns) == pos_f.shape[1]]
        if len(sized) != 1:
            raise ValueError(
                f"no feature set of fixed width has {pos_f.shape[1]} columns (thesis 2, goal 3, predictive 5): "
                "name the set, feature_set='goal_dims' (2 + D columns) or 'all' (6 + D)"
            )
        feature_set = sized[0]
    fixed = fixed_columns(check_feature_set(feature_set))
    if not (pos_f.shape[1] > fixed if needs_goal_dims(feature_set) else pos_f.shape[1] == fixed):
        width = f"{fixed} + D" if needs_goal_dims(feature_set) else str(fixed)
        raise ValueError(f"feature_set {feature_set!r} has {width} features; got {pos_f.shape[1]} columns")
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
    folds = None if folds is None else np.asarray(folds)
    anchor = None if folds is None else fit_anchor(rule.decide(train_features), labels, folds, anchor_alpha, dtype)
    if anchor is not None:  # the boundary moved up to the successes' lower edge: decision >= 0 still means success
        rule = rule._replace(bias=rule.bias - anchor.shift)
    slope, intercept = calibrate(features, train_features, labels, folds, l2, dtype, rule, anchor_alpha)
    mon = Monitor(kind=features, weights=rule.weights, bias=rule.bias, feature_mean=rule.mean, feature_scale=rule.scale,
                  feature_low=rule.low, feature_high=rule.high, feature_set=feature_set, anchor=anchor,
                  proba_slope=jnp.asarray(slope, dtype), proba_intercept=jnp.asarray(intercept, dtype))
    train_f1 = _metrics.macro_f1(labels, np.asarray(mon.decide(jnp.asarray(train_features, dtype))) >= 0)
    info = MonitorFitInfo(
        features=jnp.asarray(train_features, dtype),
        labels=jnp.asarray(labels),
        folds=jnp.asarray(np.full(len(labels), -1) if folds is None else folds, jnp.int32),
        train_macro_f1=float(train_f1),
    )
    return mon.replace(info=info)


def _argument(demos, name: str, model) -> Demos:
    """Checked Demos of one argument of ``fit_monitor``; a ValueError names the argument."""
    try:
        demos = as_demos(demos)
        check_feature_dim(model.num_features, demos)
    except ValueError as e:
        raise ValueError(f"{name}: {e}") from None
    return demos


def _auto_cross_fit(groups) -> bool:
    if groups is None:
        return False
    if not isinstance(groups, (tuple, list)) or len(groups) != 2:
        raise ValueError("groups must be a pair (pos_ids, neg_ids)")
    if len(np.unique(np.asarray(groups[0]))) >= 2:
        return True
    warnings.warn(
        "the demonstration ids (groups, or the Demos' ids) name a single positive demonstration: cross-fitting "
        "needs two, so the monitor is fitted on in-sample features (over-confident for flexible models)", stacklevel=3
    )
    return False


def fit_model_monitor(model, positives, negatives, *, features: str, cross_fit, groups, num_folds, key, refit_config,
                      l2: float, feature_set: str, predict_with: str, alarm_margin: float, fold_fitter,
                      anchor_alpha: float | None = ANCHOR_ALPHA, progress: bool = False) -> Monitor:
    """``cj.fit_monitor`` for one fitted HMM ``model`` (the arguments: ``cflow_jax.monitor.fit_monitor``)."""
    _check_kind(features, l2)
    if feature_set not in (None, AUTO):
        check_feature_set(feature_set)
    if predict_with not in PREDICT_WITH:
        raise ValueError(f"predict_with must be one of {PREDICT_WITH}; got {predict_with!r}")
    positives = _argument(positives, "positives", model)
    if groups is None:
        groups = crossfit.groups_from_ids(positives, negatives)
    reversed_mode = isinstance(negatives, str)
    if reversed_mode:
        if negatives != "reversed":
            raise ValueError(f"negatives must be Demos, a list of arrays or 'reversed'; got {negatives!r}")
        negatives = positives.reversed()
        warnings.warn(REVERSED_WARNING, stacklevel=3)
    negatives = _argument(negatives, "negatives", model)

    if cross_fit == "auto":
        cross_fit = _auto_cross_fit(groups)
    elif not isinstance(cross_fit, bool):
        raise ValueError(f"cross_fit must be True, False or 'auto'; got {cross_fit!r}")
    if feature_set is None:
        feature_set = DEFAULT_CROSS_FIT_SET if cross_fit and features == "2d" else IN_SAMPLE_SET
    auto = feature_set == AUTO
    if auto and features != "2d":
        raise ValueError("feature_set='auto' chooses among the features of the '2d' classifier: use features='2d'")
    if auto and not cross_fit:
        raise ValueError(
            "feature_set='auto' chooses the features on cross-fitted folds: pass groups=(pos_ids, neg_ids) "
            "naming two or more training demonstrations (and keep cross_fit on), or name a feature set"
        )
    computed = COMPUTED if auto else feature_set
    key = as_key(fit_key(model) if key is None else key)
    config = model.config if refit_config is None else refit_config
    if not cross_fit and num_folds is not None:
        raise ValueError("num_folds is only used with cross_fit=True")
    pos_fold = neg_fold = None
    if cross_fit:  # a negative model is trained on negatives: every one is held out by a fold
        pos_ids, neg_ids = crossfit.resolve_groups(groups, len(positives), len(negatives), reversed_mode)
        pos_fold, neg_fold = crossfit.assign_folds(pos_ids, neg_ids, num_folds, fold_unmatched=uses_negatives(computed))
    negative_model = fold_negatives = None
    if needs_negative(computed):
        negative_model, fold_negatives = crossfit.fit_negative_models(config, negatives, pos_fold, neg_fold, key,
                                                                      pad_to=positives.x.shape[:2])
    reference = fit_reference(model, positives, computed, negative_model=negative_model, negatives=negatives)
    extra = {}
    if not cross_fit:
        pos_f = numpy_features(model, reference, positives, computed)
        neg_f = numpy_features(model, reference, negatives, computed)
        folds = np.full(len(positives) + len(negatives), -1)
        num_refits = 0
    else:
        if fold_fitter is None:  # a capacity search's fold models of the same folds, config and key
            fold_fitter = training.fold_fitter(model, config, key)
        cf = crossfit.cross_fit(positives, negatives, pos_fold, neg_fold, key, config, computed, fold_fitter, fold_negatives, progress)
        pos_f, neg_f = cf.pos_features, cf.neg_features
        extra = dict(predict_with=predict_with, fold_models=cf.models, fold_reference=cf.reference)
        shift = None
        if predict_with == "calibrated":
            shift = crossfit.calibration_shift(model, reference, positives, cf, computed)
            extra["calibration"] = jnp.asarray(shift, model.shift.dtype)
        crossfit.score_unseen(neg_f, cf, negatives, model, reference, computed, predict_with, shift)
        folds = np.concatenate([cf.pos_fold, cf.neg_fold])
        num_refits = len(cf.models)

    choice = None
    if auto:
        labels = np.r_[np.ones(len(pos_f), bool), np.zeros(len(neg_f), bool)]
        choice = choose_feature_set(np.concatenate([pos_f, neg_f]), labels, folds, l2, model.shift.dtype, anchor_alpha=anchor_alpha)
        feature_set = choice.chosen
        kept = columns(feature_set, model.num_features)
        pos_f, neg_f = pos_f[:, kept], neg_f[:, kept]
        extra["computed"] = computed  # the models keep every column's reference: one scoring program, whichever set won
        if "calibration" in extra:
            extra["calibration"] = extra["calibration"][jnp.asarray(kept)]

    alarm_columns, levels = fit_alarm_levels(pos_f, feature_names(feature_set, model.num_features), alarm_margin)
    if alarm_columns:
        extra.update(alarm_columns=alarm_columns, alarm_level=jnp.asarray(levels, model.shift.dtype))
    mon = fit_monitor_from_features(pos_f, neg_f, features=features, l2=l2, dtype=model.shift.dtype, feature_set=feature_set, folds=folds,
                                    anchor_alpha=anchor_alpha)
    info = mon.info.replace(folds=jnp.asarray(folds, jnp.int32), num_refits=int(num_refits),
                            feature_scores=None if choice is None else choice.scores)
    return mon.replace(info=info, model=model, reference=reference, **extra)
