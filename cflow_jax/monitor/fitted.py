"""A fitted monitor: its linear rule on monitoring features and the models it scores with.

``cflow_jax.monitor.fit_monitor`` builds one; this module holds the object and how it turns
demonstrations into decisions (with its own model, its fold models, or calibrated features).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from cflow_jax.data.validation import as_demos
from cflow_jax.model.hmm import HMM
from cflow_jax.monitor.alarm import alarm_flags
from cflow_jax.monitor.anchor import anchor_p_values
from cflow_jax.monitor.classifier import linear_decision
from cflow_jax.monitor.features import bucketed_features, feature_names, monitor_features, needs_reference

Array = jax.Array

__all__ = ["Monitor", "MonitorFitInfo"]

# One program per feature shape, where the eager clip, subtract, divide, matmul and add would
# compile one each.
_linear_decision = jax.jit(linear_decision, static_argnames="xp")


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
    feature_scores: with feature_set="auto", {candidate set: (nested macro-F1, nested ROC
        AUC)} the choice was made on (``cflow_jax.monitor.feature_choice``); else None.
    """

    features: Array
    labels: Array
    folds: Array
    num_refits: int = struct.field(pytree_node=False, default=0)
    train_macro_f1: float = struct.field(pytree_node=False, default=float("nan"))
    feature_scores: Any = struct.field(pytree_node=False, default=None)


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
    weights: (F,), bias: (), feature_mean: (F,), feature_scale: (F,), feature_low / feature_high:
        (F,) the training range of each feature, or None (no clip; "1d"):
        decision = ((clip(f, low, high) - feature_mean) / feature_scale) @ weights + bias;
        success iff decision >= 0. For "1d" weights = (1, 1), mean 0, scale 1 and bias = -threshold.
    info: MonitorFitInfo, or None.
    feature_set: the features it classifies (a name of ``FEATURE_SETS``).
    computed: the set its models compute, of which ``feature_set``'s columns are taken (``scoring_set``;
        "every" for the default "auto", so that whichever set is chosen, one compiled program scores
        it), or None: ``feature_set`` itself.
    model: the model it was fitted for (None from ``fit_monitor_from_features``).
    reference: the Reference of ``model`` (what its feature set fitted on the training
        positives; None for "thesis").
    fold_models, fold_reference: the cross-fitting fold models and their References (or None).
    predict_with: "full" (score with ``model``), "folds" (decide on the fold models' mean
        features) or "calibrated" (``model``'s features minus ``calibration``).
    calibration: (F,) shift for "calibrated", or None.
    alarm_level: (A,) levels of the alarm columns ``alarm_columns`` (``cflow_jax.monitor.alarm``),
        fitted on out-of-fold successes; None or (0,) when the set has no alarm column.
    alarm_columns: the names of the A alarm columns (static).
    proba_slope, proba_intercept: () p(success) = sigmoid(slope * decision + intercept)
        (``predict_proba``), fitted on held-out decisions; None: uncalibrated (slope 1).
    anchor: the verdict's anchor on the training successes (``cflow_jax.monitor.anchor``; the
        bias already holds its shift), or None.
    """

    kind: str = struct.field(pytree_node=False)
    weights: Array
    bias: Array
    feature_mean: Array
    feature_scale: Array
    info: Any = None
    feature_set: str = struct.field(pytree_node=False, default="thesis")
    computed: Any = struct.field(pytree_node=False, default=None)
    model: Any = None
    reference: Any = None
    fold_models: Any = None
    fold_reference: Any = None
    predict_with: str = struct.field(pytree_node=False, default="full")
    calibration: Any = None
    alarm_level: Any = None
    feature_low: Any = None
    feature_high: Any = None
    alarm_columns: tuple = struct.field(pytree_node=False, default=())
    proba_slope: Any = None
    proba_intercept: Any = None
    anchor: Any = None

    @property
    def feature_choice(self):
        """The evidence the verdict is made on and how it was chosen: a ``FeatureChoice`` (chosen set,
        the candidates' nested macro-F1 and ROC AUC with feature_set="auto", ``str()`` says it in a line)."""
        from cflow_jax.monitor.feature_choice import FeatureChoice

        scores = None if self.info is None else self.info.feature_scores
        return FeatureChoice(self.feature_set, scores, named=scores is None)

    @property
    def threshold(self) -> float:
        """The "1d" threshold on f_1 + f_2."""
        if self.kind != "1d":
            raise ValueError(f"threshold is defined for a '1d' monitor; this one is {self.kind!r}")
        return float(-self.bias)

    def decide(self, features) -> Array:
        """Decision values from features. (..., F) -> (...); >= 0 means success."""
        features = features if isinstance(features, jax.Array) else np.asarray(features)  # jit takes numpy as is
        return _linear_decision(features, self.weights, self.bias, self.feature_mean, self.feature_scale,
                                self.feature_low, self.feature_high)

    def rule_only(self) -> "Monitor":
        """The monitor's linear rule, probability scaling and alarm levels alone (no models, no
        info): what a jitted function takes as an argument (info carries static floats, and NaN !=
        NaN would defeat jit's cache)."""
        return Monitor(kind=self.kind, weights=self.weights, bias=self.bias, feature_mean=self.feature_mean,
                       feature_scale=self.feature_scale, feature_low=self.feature_low, feature_high=self.feature_high,
                       feature_set=self.feature_set, alarm_level=self.alarm_level, alarm_columns=self.alarm_columns,
                       proba_slope=self.proba_slope, proba_intercept=self.proba_intercept, anchor=self.anchor)

    @property
    def scoring_set(self) -> str:
        """The feature set the monitor's models compute (``computed``, else ``feature_set``)."""
        return self.computed or self.feature_set

    def chosen_columns(self, features: Array, num_features: int) -> Array:
        """(..., F of ``scoring_set``) -> (..., F of ``feature_set``): the columns the rule decides on."""
        if self.computed is None or self.computed == self.feature_set:
            return features
        every = feature_names(self.computed, num_features)
        return features[..., np.asarray([every.index(c) for c in feature_names(self.feature_set, num_features)])]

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
        if not own and (self.predict_with != "full" or needs_reference(self.scoring_set)):
            raise ValueError(
                f"this monitor (predict_with={self.predict_with!r}, feature_set={self.feature_set!r}) is "
                "bound to the model it was fitted for: call it with the demos only"
            )
        return model, demos

    def features(self, *args) -> Array:
        """Features of the model it scores with, uncalibrated: (demos) or (model, demos) -> (R, F)."""
        model, demos = self._model_and_demos(args)
        return self.chosen_columns(monitor_features(model, demos, self.scoring_set, self.reference), model.num_features)

    def scoring_features(self, *args) -> Array:
        """The features its decision is made on. -> (R, F).

        "folds": the mean of the fold models' features (for a rule that does not clip, its
        decision is the mean of the folds' decisions); "calibrated": the
        model's features minus ``calibration``; "full": the model's features.
        """
        model, demos = self._model_and_demos(args)
        if self.predict_with == "folds":
            demos = as_demos(demos)  # checked once for every fold model
            per_fold = [bucketed_features(m, p, demos, self.scoring_set) for m, p in zip(self.fold_models, self.fold_reference)]
            return self.chosen_columns(jnp.mean(jnp.stack(per_fold), axis=0), model.num_features)
        f = self.chosen_columns(monitor_features(model, demos, self.scoring_set, self.reference), model.num_features)
        return f - self.calibration if self.predict_with == "calibrated" else f

    def decision_function(self, *args) -> np.ndarray:
        """Signed score of each demo: (demos) or (model, demos) -> (R,) float64 numpy; >= 0 means success."""
        return np.asarray(self.decide(self.scoring_features(*args)), np.float64)

    def log_odds(self, decisions) -> Array:
        """Calibrated log-odds of success of decision values: proba_slope * d + proba_intercept
        (slope 1 and intercept 0 where none was fitted). (...) -> (...)."""
        slope = 1.0 if self.proba_slope is None else self.proba_slope
        intercept = 0.0 if self.proba_intercept is None else self.proba_intercept
        return slope * jnp.asarray(decisions) + intercept

    def probability(self, decisions) -> Array:
        """p(success) of decision values: sigmoid(proba_slope * d + proba_intercept). (...) -> (...)."""
        return jax.nn.sigmoid(self.log_odds(decisions))

    def predict_proba(self, *args) -> np.ndarray:
        """Calibrated p(success) of each demo: (demos) or (model, demos) -> (R,) float64 numpy.

        Platt's scaling of the decision values, fitted on decisions of training executions
        the rule was not fitted on (``monitor.classifier.fit_platt``; module
        ``cflow_jax.monitor``)."""
        return np.asarray(self.probability(self.decision_function(*args)), np.float64)

    def p_value(self, *args) -> np.ndarray:
        """(demos) or (model, demos) -> (R,) float64: how typical each execution is of the training
        successes, P(a new successful demonstration's worst execution decides at most this), under
        the anchor's t model (``cflow_jax.monitor.anchor``). The anchor rejects where it is below
        ``anchor.alpha``. Needs an anchor (a cross-fitted monitor with two or more folds)."""
        if self.anchor is None:
            raise ValueError("this monitor has no anchor on its successes (fitted in-sample, with one fold, or with "
                             "anchor_alpha=None): fit it cross-fitted on two or more demonstrations")
        return anchor_p_values(self.anchor, self.decision_function(*args))

    def predict(self, *args) -> np.ndarray:
        """(demos) or (model, demos) -> (R,) bool numpy, True = success: ``predict_proba >= 0.5``."""
        return self.predict_proba(*args) >= 0.5

    def alarm_positions(self, num_features: int) -> tuple[int, ...]:
        """Where the alarm columns sit among the feature columns (data dimension ``num_features``)."""
        names = feature_names(self.feature_set, num_features)
        return tuple(names.index(c) for c in self.alarm_columns)

    def alarm(self, features, num_features: int) -> Array:
        """(..., F) scoring features -> (...) bool: has the execution left the success path
        (some alarm column below its level)? False everywhere without alarm columns."""
        levels = jnp.zeros(0) if self.alarm_level is None else self.alarm_level
        return alarm_flags(jnp.asarray(features), self.alarm_positions(num_features), levels)

    def stream(self, state=None):
        """A stream over one execution at a time, keyframe by keyframe (``cflow_jax.monitor.stream``):
        ``out = stream.step(x_t)`` gives ``out.p_success``, ``out.alarm``, ``out.belief``; ``stream.reset()``
        starts the next execution. state: a ``stream.state()`` snapshot to continue from."""
        from cflow_jax.monitor.stream import MonitorStream

        return MonitorStream(self, state=state)
