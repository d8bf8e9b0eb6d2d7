"""A scikit-learn estimator of a skill monitor: ``cj.fit`` and ``cj.fit_monitor`` behind ``fit`` / ``predict``.

``SkillMonitor`` fits a goal model on the successes (``cj.fit``) and a monitor on successes
against failures (``cj.fit_monitor``), and answers with scikit-learn's conventions, so that
``cross_val_score``, ``GridSearchCV``, ``clone`` and pipelines work::

    from sklearn.model_selection import GridSearchCV, GroupKFold, cross_val_score
    from cflow_jax.sklearn import SkillMonitor

    X = successes + failures            # a list of (T_i, D) arrays (or a cj.Demos)
    y = [1] * len(successes) + [0] * len(failures)
    cross_val_score(SkillMonitor(num_states=4), X, y, groups=ids, cv=GroupKFold(2))
    GridSearchCV(SkillMonitor(), {"num_states": [3, 5], "model": ["hmm", "cflow"]},
                 cv=GroupKFold(3)).fit(X, y, groups=ids)

A sample is one execution, a (T_i, D) keyframe sequence; X is a list of them (scikit-learn
indexes it with integer arrays), a 1-D numpy object array of them, an (R, T, D) array or a
``cj.Demos`` (its ids are kept through scikit-learn's indexing). y: 1 = success, 0 = failure.

**Demonstration ids.** ``fit(X, y, groups=ids)`` passes ``ids`` on as the demonstration of
every sequence (cross-fitting holds out a demonstration's sequences together; a failure drawn
from a success's demonstration shares its id). ``GridSearchCV.fit(X, y, groups=ids)`` and
``cross_val_score(..., groups=ids)`` give ``groups`` to the splitter only, not to ``fit``
(unless routed: ``sklearn.set_config(enable_metadata_routing=True)`` and
``SkillMonitor().set_fit_request(groups=True)``). Without groups, ``fit`` takes the ids a
``cj.Demos`` X carries, and otherwise counts every sequence as its own demonstration (as
``cj.fit`` does): near-misses then are not held out with the successes they were drawn from.
Pass X as a Demos with ids (``demos.with_ids(ids)``) to keep them under any splitter.

Needs scikit-learn (``pip install 'cflow_jax[sklearn]'``); nothing else in cflow_jax imports it.
"""

from __future__ import annotations

import numpy as np

try:
    from sklearn.base import BaseEstimator, ClassifierMixin
    from sklearn.utils.validation import check_is_fitted
except ModuleNotFoundError as e:  # pragma: no cover - the extra is missing
    if e.name != "sklearn":
        raise
    raise ModuleNotFoundError("cflow_jax.sklearn needs scikit-learn: pip install 'cflow_jax[sklearn]'", name="sklearn") from e

from cflow_jax.data.demos import Demos
from cflow_jax.experiments.models import MODEL_KINDS, model_config
from cflow_jax.fitting.training import fit as fit_model
from cflow_jax.monitor.anchor import ANCHOR_ALPHA
from cflow_jax.monitor.classifier import DEFAULT_L2
from cflow_jax.monitor.fit import fit_monitor

__all__ = ["SkillMonitor", "as_demos_with_ids"]


def as_demos_with_ids(X) -> Demos:
    """X as Demos: a list (or 1-D object array) of (T_i, D) arrays, an (R, T, D) array, a Demos,
    or a list of Demos (what scikit-learn's indexing makes of a Demos, kept with their ids).
    -> Demos of R sequences (ids: the Demos' own, else None). Raises ValueError on other input."""
    if isinstance(X, Demos):
        return X
    if isinstance(X, np.ndarray) and X.ndim == 2 and X.dtype != object:
        raise ValueError(f"X must be a list of (T_i, D) arrays, one per execution; got one array of shape {X.shape} "
                         "(one execution: pass [x])")
    if X is None or len(X) == 0:
        raise ValueError("X holds no execution: pass a non-empty list of (T_i, D) arrays")
    if all(isinstance(x, Demos) for x in X):
        parts = list(X)
        ids = None if any(p.ids is None for p in parts) else np.concatenate([p.ids for p in parts])
        return Demos.from_sequences([s for p in parts for s in p.to_sequences()], ids=ids)
    if any(isinstance(x, Demos) for x in X):
        raise ValueError("X mixes Demos and arrays: pass a list of (T_i, D) arrays or one Demos")
    return Demos.from_sequences(X)


def _labels(y, num: int) -> np.ndarray:
    """(R,) 0/1 labels -> (R,) bool; a ValueError says what is wrong."""
    y = np.asarray(y)
    if y.ndim != 1:
        raise ValueError(f"y must be a 1-D array of 0/1 labels (1 = success); got shape {y.shape}")
    if len(y) != num:
        raise ValueError(f"X holds {num} executions but y has {len(y)} labels: give one label per execution")
    values = set(np.unique(y).tolist())
    if not values <= {0, 1}:
        raise ValueError(f"y must hold 0 (failure) and 1 (success); got the values {sorted(values, key=str)}")
    if len(values) < 2:
        raise ValueError(f"y holds one class only ({'success' if 1 in values else 'failure'}): the monitor needs "
                         "successes (1) to fit the goal model on and failures (0) to tell them from")
    return y.astype(bool)


class SkillMonitor(ClassifierMixin, BaseEstimator):
    """A goal model and its success / failure monitor as a scikit-learn classifier.

    model: a model kind of the command line (``cflow-jax fit --model``): "hmm" (Gaussian HMM,
        the default), "cflow", "cflow-fixed", "cflow-thesis", "cflow-mix", "genhmm-2", "genhmm-5"
        (``cflow_jax.experiments.models.MODEL_KINDS``). num_states: K, the hidden states.
    feature_set: the monitor's evidence (``cj.fit_monitor``'s ``feature_set``); None, the
        library's default: "auto" for a cross-fitted "2d" monitor, else "thesis".
    seed: the key of ``cj.fit`` (int), which the monitor's refits reuse.
    features, cross_fit, num_folds, l2, predict_with, anchor_alpha: as in ``cj.fit_monitor``.
    max_iters: a cap on EM iterations (default None: the kind's own).
    Every argument is stored as given (scikit-learn's rule: ``get_params``, ``set_params`` and
    ``clone`` see them); they are checked at ``fit``.

    Fitted attributes: ``model_`` (the goal model, an HMM), ``monitor_`` (the ``cj.Monitor``),
    ``classes_`` = array([0, 1]), ``n_features_in_`` (D). ``score`` is scikit-learn's accuracy;
    the library's experiments report macro-F1 (``scoring="f1_macro"`` in scikit-learn's
    functions), which does not reward calling every execution a success on unbalanced data.
    """

    def __init__(self, model: str = "hmm", num_states: int = 5, feature_set: str | None = None, seed: int = 0, *,
                 features: str = "2d", cross_fit="auto", num_folds: int | None = None, l2: float = DEFAULT_L2,
                 predict_with: str = "folds", anchor_alpha: float | None = ANCHOR_ALPHA, max_iters: int | None = None):
        self.model = model
        self.num_states = num_states
        self.feature_set = feature_set
        self.seed = seed
        self.features = features
        self.cross_fit = cross_fit
        self.num_folds = num_folds
        self.l2 = l2
        self.predict_with = predict_with
        self.anchor_alpha = anchor_alpha
        self.max_iters = max_iters

    def config(self):
        """The goal model's config: the kind ``model`` with ``num_states`` states (and ``max_iters``)."""
        if self.model not in MODEL_KINDS:
            raise ValueError(f"unknown model kind {self.model!r}; choose from {list(MODEL_KINDS)}")
        config = model_config(self.model, int(self.num_states))
        return config if self.max_iters is None else config.replace(max_iters=int(self.max_iters))

    def fit(self, X, y, groups=None) -> "SkillMonitor":
        """Fits the goal model on the successes and the monitor on successes against failures.

        X: R executions, a list of (T_i, D) arrays or a Demos (module docstring). y: (R,) 0/1,
            1 = success; both classes needed.
        groups: (R,) demonstration id of every execution (default: the ids of a Demos X, else
            every execution its own demonstration: module docstring).
        The same as ``model = cj.fit(config, successes, key=seed)`` and
        ``cj.fit_monitor(model, successes, failures, groups=(pos_ids, neg_ids), ...)``, where
        ``successes = cj.Demos.from_sequences(the label-1 sequences of X in order, ids=pos_ids)``
        and likewise the failures. Returns self.
        """
        config = self.config()
        demos = as_demos_with_ids(X)
        labels = _labels(y, len(demos))
        if groups is None:
            groups = demos.ids if demos.ids is not None else np.arange(len(demos))
        groups = np.asarray(groups)
        if groups.shape != (len(demos),):
            raise ValueError(f"groups must have shape ({len(demos)},), one demonstration id per execution; got {groups.shape}")
        # each class padded to its own longest sequence, as Demos.from_sequences of its sequences pads it
        seqs, pos, neg = demos.to_sequences(), np.flatnonzero(labels), np.flatnonzero(~labels)
        successes = Demos.from_sequences([seqs[i] for i in pos], ids=groups[pos])
        failures = Demos.from_sequences([seqs[i] for i in neg], ids=groups[neg])
        self.model_ = fit_model(config, successes, key=int(self.seed))
        self.monitor_ = fit_monitor(self.model_, successes, failures, features=self.features, cross_fit=self.cross_fit,
                                    groups=(successes.ids, failures.ids), num_folds=self.num_folds, l2=self.l2,
                                    feature_set=self.feature_set, predict_with=self.predict_with, anchor_alpha=self.anchor_alpha)
        self.classes_ = np.array([0, 1])
        self.n_features_in_ = demos.num_features
        return self

    def _demos(self, X) -> Demos:
        check_is_fitted(self, ("monitor_", "n_features_in_"))
        demos = as_demos_with_ids(X)
        if demos.num_features != self.n_features_in_:
            raise ValueError(f"X has {demos.num_features} features per keyframe but SkillMonitor was fitted "
                             f"on {self.n_features_in_}")
        return demos

    def decision_function(self, X) -> np.ndarray:
        """(R,) float64 signed score of each execution; >= 0 means success (``Monitor.decision_function``)."""
        demos = self._demos(X)
        return self.monitor_.decision_function(demos)

    def predict_proba(self, X) -> np.ndarray:
        """(R, 2) float64 [p(failure), p(success)] of each execution, rows summing to 1
        (``Monitor.predict_proba``, Platt-calibrated on held-out decisions)."""
        demos = self._demos(X)
        p = self.monitor_.predict_proba(demos)
        return np.stack([1.0 - p, p], axis=1)

    def predict(self, X) -> np.ndarray:
        """(R,) int 0/1 verdict of each execution, 1 = success (``Monitor.predict``: p(success) >= 1/2)."""
        demos = self._demos(X)
        return self.monitor_.predict(demos).astype(np.int64)
