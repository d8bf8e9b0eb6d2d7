"""Goal-model monitoring: is an execution a success or a near-miss? (thesis 3.3, 4.4.2)

A fitted goal model (any kind: Gaussian HMM, GenHMM, C-FlowHMM) turns a demonstration
into two features,

    f_1 = log p(x_{1:T}) / T                      forward log-likelihood per keyframe
    f_2 = log sum_k p(s_T = k | x_{1:T}) end_k     log terminal probability

and a classifier fitted on training positives (successes) vs training negatives
(near-misses, or the time-reversed positives) labels new executions:

``"1d"``  the score f_1 + f_2 against a threshold, picked to maximise the training
          macro-F1 among the midpoints between sorted unique training scores;
``"2d"``  a linear classifier on the standardised features: L2-penalised, class-balanced
          logistic regression fitted by damped Newton steps in jax.

Both are stored in one linear form, decision = ((f - mean) / scale) . w + b, with
decision >= 0 meaning success.

Beyond the thesis:

* **Cross-fitting** (``cross_fit=True``): features of the very demonstrations a flexible
  model was trained on are over-confident. The training demos are split into folds by
  demonstration id; every fold's positives and negatives are scored by a model refitted
  (same config, same key) on the positives of the other folds, and the classifier is
  fitted on those out-of-fold features. The monitor then predicts with the original model.
* **Online monitoring** (``monitor_online``): one forward pass gives the features of every
  prefix x_{1:t}; the classifier is applied at every t and the first alarm is reported.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from cflow_jax import em, inference
from cflow_jax import hmm as hmm_lib
from cflow_jax import metrics as _metrics
from cflow_jax._validation import as_demos, check_feature_dim
from cflow_jax.data.demos import Demos
from cflow_jax.hmm import HMM, emission_log_likes

Array = jax.Array

__all__ = [
    "FEATURE_NAMES",
    "Monitor",
    "MonitorFitInfo",
    "OnlineResult",
    "fit_monitor",
    "fit_monitor_from_features",
    "monitor_features",
    "monitor_online",
    "reversed_negatives",
]

FEATURE_NAMES = ("log_likelihood_per_keyframe", "log_terminal_probability")

DEFAULT_L2 = 1e-2
"""L2 penalty of the "2d" logistic regression (on the standardised-feature weights, not the bias)."""

_NEWTON_ITERS = 50
_STEP_SIZES = 2.0 ** -np.arange(16)


# --------------------------------------------------------------------------- features


def _prepare(model: HMM, demos) -> Demos:
    demos = as_demos(demos)
    check_feature_dim(model.num_features, demos)
    return Demos(x=jnp.asarray(demos.x, model.shift.dtype), lengths=jnp.asarray(demos.lengths))


def _log_floor(p: Array) -> Array:
    """log p with p floored at the dtype's smallest normal number (so log 0 is finite)."""
    return jnp.log(jnp.maximum(p, jnp.finfo(p.dtype).tiny))


def monitor_features(model: HMM, demos) -> Array:
    """The two monitoring features of each demo. Demos (R, T_max, D) -> (R, 2).

    Column 0: log p(x_{1:T}) / T (per keyframe); column 1: log terminal probability
    log sum_k p(s_T = k | x) end_k (floored at log of the dtype's ``tiny``).
    """
    return features_core(model, _prepare(model, demos))


@jax.jit
def features_core(model: HMM, demos: Demos) -> Array:
    """monitor_features without input checks: pure and jittable, so it vmaps over stacked
    models (e.g. every member of a sweep at once). Demos (R, T_max, D) -> (R, 2)."""
    fwd = hmm_lib._batched(inference.forward, model, demos)  # one pass gives both features
    ll = fwd.log_marginal / demos.lengths.astype(model.shift.dtype)
    log_term = _log_floor(hmm_lib.terminal_from_forward(model, fwd, demos.lengths))
    return jnp.stack([ll, log_term], axis=-1)


def reversed_negatives(positives) -> Demos:
    """The time-reversed positives, the thesis' stand-in negatives when no NM data exist."""
    return as_demos(positives).reversed()


# --------------------------------------------------------------------------- the monitor


@struct.dataclass
class MonitorFitInfo:
    """How a monitor was fitted.

    features: (N, 2) the training features the classifier saw (out-of-fold when cross-fitted),
        positives first, then negatives.
    labels: (N,) bool, True for positives.
    folds: (N,) int, the fold that scored each training sequence; -1 = scored by the
        original model (no cross-fitting, or a negative whose demo id no positive has).
    num_refits: number of models refitted for cross-fitting (0 without).
    train_macro_f1: macro-F1 of the monitor on its training features.
    """

    features: Array
    labels: Array
    folds: Array
    num_refits: int = struct.field(pytree_node=False, default=0)
    train_macro_f1: float = struct.field(pytree_node=False, default=float("nan"))


@struct.dataclass
class Monitor:
    """A fitted success / failure classifier on the monitoring features.

    kind: "1d" (threshold on f_1 + f_2) or "2d" (logistic regression on standardised features).
    weights: (2,), bias: (), feature_mean: (2,), feature_scale: (2,):
        decision = ((f - feature_mean) / feature_scale) @ weights + bias; success iff decision >= 0.
        For "1d" weights = (1, 1), mean 0, scale 1 and bias = -threshold.
    info: MonitorFitInfo, or None.
    """

    kind: str = struct.field(pytree_node=False)
    weights: Array
    bias: Array
    feature_mean: Array
    feature_scale: Array
    info: Any = None

    @property
    def threshold(self) -> float:
        """The "1d" threshold on f_1 + f_2."""
        if self.kind != "1d":
            raise ValueError(f"threshold is defined for a '1d' monitor; this one is {self.kind!r}")
        return float(-self.bias)

    def decide(self, features) -> Array:
        """Decision values from features. (..., 2) -> (...); >= 0 means success."""
        f = jnp.asarray(features)
        z = (f - self.feature_mean) / self.feature_scale
        return z @ self.weights + self.bias

    def features(self, model: HMM, demos) -> Array:
        """monitor_features(model, demos): (R, 2)."""
        return monitor_features(model, demos)

    def decision_function(self, model: HMM, demos) -> Array:
        """Signed score of each demo. -> (R,); >= 0 means success."""
        return self.decide(monitor_features(model, demos))

    def predict(self, model: HMM, demos) -> Array:
        """-> (R,) bool, True = success."""
        return self.decision_function(model, demos) >= 0


# --------------------------------------------------------------------------- classifiers


def _fit_threshold(scores: np.ndarray, labels: np.ndarray) -> float:
    """The threshold maximising macro-F1 of ``scores >= threshold`` (True = success).

    Candidates: the midpoints between consecutive sorted unique scores, and one value below
    the smallest and one above the largest score. Ties: the median of the tied candidates.
    """
    u = np.unique(scores)
    gap = max(1.0, float(u[-1] - u[0]))
    candidates = np.concatenate([[u[0] - gap], 0.5 * (u[:-1] + u[1:]), [u[-1] + gap]])
    values = np.array([_metrics.macro_f1(labels, scores >= c) for c in candidates])
    best = np.flatnonzero(values >= values.max() - 1e-12)
    return float(candidates[best[len(best) // 2]])


@jax.jit
def _fit_logistic(z: Array, y: Array, l2: Array) -> Array:
    """Class-balanced, L2-penalised logistic regression by damped Newton steps.

    z: (N, F) standardised features; y: (N,) bool. Returns theta (F + 1,): weights, then bias.
    Loss: sum_i w_i softplus(-y_i' theta.x_i) / sum_i w_i + l2/2 |weights|^2, y' = +-1 and
    w_i = 1 / (number of sequences of i's class). Strictly convex, so the optimum is
    finite even on separable data; each Newton step takes the best of 16 halvings.
    """
    n, f = z.shape
    x = jnp.concatenate([z, jnp.ones((n, 1), z.dtype)], axis=1)
    sign = jnp.where(y, 1.0, -1.0).astype(z.dtype)
    count_pos = jnp.sum(y)
    w = jnp.where(y, 1.0 / count_pos, 1.0 / (n - count_pos)).astype(z.dtype)
    w = w / jnp.sum(w)
    penalty = jnp.concatenate([jnp.ones(f, z.dtype), jnp.zeros(1, z.dtype)]) * l2

    def loss(theta):
        return jnp.sum(w * jax.nn.softplus(-sign * (x @ theta))) + 0.5 * jnp.sum(penalty * theta**2)

    steps = jnp.asarray(_STEP_SIZES, z.dtype)

    def newton(_, theta):
        g = jax.grad(loss)(theta)
        h = jax.hessian(loss)(theta) + 1e-9 * jnp.eye(f + 1, dtype=z.dtype)
        direction = jnp.linalg.solve(h, g)
        trials = theta[None] - steps[:, None] * direction[None]
        values = jax.vmap(loss)(trials)
        best = jnp.argmin(values)
        return jnp.where(values[best] < loss(theta), trials[best], theta)

    return jax.lax.fori_loop(0, _NEWTON_ITERS, newton, jnp.zeros(f + 1, z.dtype))


def _fit_classifier(kind: str, features: np.ndarray, labels: np.ndarray, l2: float, dtype) -> Monitor:
    if kind == "1d":
        threshold = _fit_threshold(features.sum(axis=1), labels)
        return Monitor(
            kind="1d",
            weights=jnp.ones(2, dtype),
            bias=jnp.asarray(-threshold, dtype),
            feature_mean=jnp.zeros(2, dtype),
            feature_scale=jnp.ones(2, dtype),
        )
    mean = features.mean(axis=0)
    std = features.std(axis=0)
    scale = np.where(std > 1e-8 * (1.0 + np.abs(mean)), std, 1.0)
    z = jnp.asarray((features - mean) / scale, dtype)
    theta = _fit_logistic(z, jnp.asarray(labels), jnp.asarray(l2, dtype))
    return Monitor(
        kind="2d",
        weights=theta[:2],
        bias=theta[2],
        feature_mean=jnp.asarray(mean, dtype),
        feature_scale=jnp.asarray(scale, dtype),
    )


# --------------------------------------------------------------------------- cross-fitting


def _fold_assignment(pos_ids: np.ndarray, num_folds: int | None) -> tuple[np.ndarray, dict]:
    """Unique positive demo ids -> fold index (round robin over the sorted ids)."""
    unique = np.unique(pos_ids)
    if unique.size < 2:
        raise ValueError(
            f"cross_fit=True needs positives from at least 2 distinct demonstration ids; got only "
            f"{unique.tolist()}: refitting without that demo would leave no training data "
            "(use cross_fit=False)"
        )
    if num_folds is None:
        num_folds = int(unique.size)
    if not isinstance(num_folds, (int, np.integer)) or not (2 <= num_folds <= unique.size):
        raise ValueError(f"num_folds must be an integer in 2..{unique.size} (the number of positive demo ids); got {num_folds!r}")
    fold_of_id = {u.item(): i % int(num_folds) for i, u in enumerate(unique)}
    return unique, fold_of_id


def _check_ids(ids, num: int, name: str) -> np.ndarray:
    ids = np.asarray(ids)
    if ids.shape != (num,):
        raise ValueError(f"{name} must give one demonstration id per sequence, shape ({num},); got shape {ids.shape}")
    return ids


def _cross_fit_features(model, positives, negatives, pos_ids, neg_ids, num_folds, key, config):
    _, fold_of_id = _fold_assignment(pos_ids, num_folds)
    num_folds = max(fold_of_id.values()) + 1
    pos_fold = np.array([fold_of_id[i.item()] for i in pos_ids])
    neg_fold = np.array([fold_of_id.get(i.item(), -1) for i in neg_ids])
    pos_f = np.full((len(positives), 2), np.nan)
    neg_f = np.full((len(negatives), 2), np.nan)
    if np.any(neg_fold < 0):
        # No positive of these demos was trained on: the original model's scores are out of sample.
        outside = np.flatnonzero(neg_fold < 0)
        neg_f[outside] = np.asarray(monitor_features(model, negatives[outside]), np.float64)
    for fold in range(num_folds):
        held_pos = np.flatnonzero(pos_fold == fold)
        held_neg = np.flatnonzero(neg_fold == fold)
        train = positives[np.flatnonzero(pos_fold != fold)]
        try:
            refit = em.fit(config, train, key)
        except ValueError as e:
            raise ValueError(f"cross-fitting: refitting without fold {fold} failed: {e}") from e
        pos_f[held_pos] = np.asarray(monitor_features(refit, positives[held_pos]), np.float64)
        if held_neg.size:
            neg_f[held_neg] = np.asarray(monitor_features(refit, negatives[held_neg]), np.float64)
    return pos_f, neg_f, pos_fold, neg_fold, num_folds


# --------------------------------------------------------------------------- fit_monitor


def fit_monitor(
    model: HMM,
    positives,
    negatives="reversed",
    features: str = "2d",
    cross_fit: bool | str = "auto",
    groups=None,
    num_folds: int | None = None,
    key=None,
    refit_config=None,
    l2: float = DEFAULT_L2,
) -> Monitor:
    """Fits a success / failure monitor on a goal model's features.

    model: the goal model (any kind), normally fitted on ``positives``.
    positives: Demos (or list of (T, D) arrays) of successful training executions.
    negatives: Demos of failures (near-misses), or "reversed" for ``positives.reversed()``.
    features: "1d" (threshold on f_1 + f_2) or "2d" (logistic regression on (f_1, f_2)).
    cross_fit: score the training sequences out of fold (see the module docstring).
        "auto" (default): cross-fit when ``groups`` are given and name at least two
        demonstrations, else in-sample. Measured on LASA (README, Monitoring), out-of-fold
        features lift the 2-D near-miss monitor from 0.51 to 0.86 mean macro-F1 for the
        C-FlowHMM and from 0.69 to 0.76 for the Gaussian HMM.
    groups: (pos_ids, neg_ids), the demonstration id of every positive / negative sequence
        (required with cross_fit; neg_ids may be None when negatives="reversed").
    num_folds: folds over the distinct positive demo ids (default: one per id, i.e.
        leave-one-demo-out); ids are dealt to folds round robin in sorted order.
    key: PRNGKey of every refit (default PRNGKey(0), ``cj.fit``'s default): use the key
        the model itself was fitted with so that refits differ from it only in their data.
    refit_config: config of the refits (default ``model.config``).
    l2: L2 penalty of the "2d" classifier.
    Returns a Monitor; ``monitor.info`` holds the training features, labels and folds.
    """
    if features not in ("1d", "2d"):
        raise ValueError(f"features must be '1d' or '2d'; got {features!r}")
    if not isinstance(model, HMM):
        raise ValueError(f"model must be a fitted HMM (cj.fit); got {type(model).__name__}")
    positives = as_demos(positives)
    check_feature_dim(model.num_features, positives)
    reversed_mode = isinstance(negatives, str)
    if reversed_mode:
        if negatives != "reversed":
            raise ValueError(f"negatives must be Demos, a list of arrays or 'reversed'; got {negatives!r}")
        negatives = positives.reversed()
    negatives = as_demos(negatives)
    check_feature_dim(model.num_features, negatives)
    if not l2 >= 0:
        raise ValueError(f"l2 must be >= 0; got {l2}")

    if cross_fit == "auto":
        cross_fit = groups is not None and len(np.unique(np.asarray(groups[0]))) >= 2
    elif not isinstance(cross_fit, bool):
        raise ValueError(f"cross_fit must be True, False or 'auto'; got {cross_fit!r}")
    num_refits = 0
    if cross_fit:
        if groups is None:
            raise ValueError(
                "cross_fit=True needs groups=(pos_ids, neg_ids): the demonstration id of every positive "
                "and every negative sequence, so that folds never split a demonstration"
            )
        if not isinstance(groups, (tuple, list)) or len(groups) != 2:
            raise ValueError("groups must be a pair (pos_ids, neg_ids)")
        pos_ids = _check_ids(groups[0], len(positives), "groups[0] (pos_ids)")
        neg_raw = groups[1]
        if neg_raw is None:
            if not reversed_mode:
                raise ValueError("groups[1] (neg_ids) may be None only with negatives='reversed'")
            neg_raw = pos_ids
        neg_ids = _check_ids(neg_raw, len(negatives), "groups[1] (neg_ids)")
        key = jax.random.PRNGKey(0) if key is None else key
        config = model.config if refit_config is None else refit_config
        pos_f, neg_f, pos_fold, neg_fold, num_refits = _cross_fit_features(
            model, positives, negatives, pos_ids, neg_ids, num_folds, key, config
        )
        folds = np.concatenate([pos_fold, neg_fold])
    else:
        if num_folds is not None:
            raise ValueError("num_folds is only used with cross_fit=True")
        pos_f = np.asarray(monitor_features(model, positives), np.float64)
        neg_f = np.asarray(monitor_features(model, negatives), np.float64)
        folds = np.full(len(positives) + len(negatives), -1)

    mon = fit_monitor_from_features(pos_f, neg_f, features=features, l2=l2, dtype=model.shift.dtype)
    info = mon.info.replace(folds=jnp.asarray(folds, jnp.int32), num_refits=int(num_refits))
    return mon.replace(info=info)


def fit_monitor_from_features(pos_features, neg_features, features: str = "2d", l2: float = DEFAULT_L2, dtype=None) -> Monitor:
    """The classifier of ``fit_monitor`` fitted on given features. (R_pos, 2), (R_neg, 2) -> Monitor.

    Use it with features computed elsewhere (cached, or from ``monitor_features``).
    """
    if features not in ("1d", "2d"):
        raise ValueError(f"features must be '1d' or '2d'; got {features!r}")
    if not l2 >= 0:
        raise ValueError(f"l2 must be >= 0; got {l2}")
    pos_f = np.asarray(pos_features, np.float64)
    neg_f = np.asarray(neg_features, np.float64)
    for name, f in (("positive", pos_f), ("negative", neg_f)):
        if f.ndim != 2 or f.shape[1] != 2 or f.shape[0] == 0:
            raise ValueError(f"{name} features must have shape (R, 2) with R >= 1; got {f.shape}")
    train_features = np.concatenate([pos_f, neg_f])
    labels = np.concatenate([np.ones(len(pos_f), bool), np.zeros(len(neg_f), bool)])
    if not np.all(np.isfinite(train_features)):
        bad = int(np.argwhere(~np.isfinite(train_features))[0, 0])
        raise ValueError(
            f"non-finite monitoring feature for training sequence {bad} (positives first, then "
            "negatives): check the model and the data"
        )
    dtype = jnp.zeros(()).dtype if dtype is None else dtype
    mon = _fit_classifier(features, train_features, labels, l2, dtype)
    train_f1 = _metrics.macro_f1(labels, np.asarray(mon.decide(jnp.asarray(train_features, dtype))) >= 0)
    info = MonitorFitInfo(
        features=jnp.asarray(train_features, dtype),
        labels=jnp.asarray(labels),
        folds=jnp.full(len(labels), -1, jnp.int32),
        num_refits=0,
        train_macro_f1=float(train_f1),
    )
    return mon.replace(info=info)


# --------------------------------------------------------------------------- online monitoring


class OnlineResult(NamedTuple):
    """Keyframe-by-keyframe monitoring of executions (leading R axis dropped for one demo).

    features: (R, T_max, 2) the features of each prefix x_{1:t} (t = index + 1):
        log p(x_{1:t}) / t and log sum_k p(s_t = k | x_{1:t}) end_k; NaN past each length.
    decision: (R, T_max) the monitor's decision value of each prefix; NaN past each length.
    success: (R, T_max) bool, decision >= 0 ("success if it ended here"); False past each length.
    mask: (R, T_max) bool, True on real keyframes.
    first_alarm: (R,) int32, the first keyframe index (0-based) whose prefix is classified
        as failure, or -1 if none is.
    final_success: (R,) bool, the verdict on the whole execution (= monitor.predict).
    """

    features: Array
    decision: Array
    success: Array
    mask: Array
    first_alarm: Array
    final_success: Array


@jax.jit
def _prefix_features(model: HMM, demos: Demos) -> Array:
    log_likes = emission_log_likes(model, demos.x)
    fwd = jax.vmap(inference.forward, in_axes=(None, None, 0, 0))(
        model.log_initial, model.log_transition, log_likes, demos.lengths
    )
    t = jnp.arange(1, demos.x.shape[1] + 1, dtype=log_likes.dtype)
    ll = jnp.cumsum(fwd.log_normalizers, axis=1) / t
    log_term = _log_floor(fwd.filtered @ model.end_probs)
    return jnp.stack([ll, log_term], axis=-1)


@jax.jit
def _online(monitor: Monitor, features: Array, lengths: Array) -> OnlineResult:
    mask = jnp.arange(features.shape[1])[None, :] < lengths[:, None]
    decision = monitor.decide(features)
    success = mask & (decision >= 0)
    alarm = mask & (decision < 0)
    first = jnp.where(jnp.any(alarm, axis=1), jnp.argmax(alarm, axis=1), -1).astype(jnp.int32)
    final = jnp.take_along_axis(success, (lengths - 1)[:, None], axis=1)[:, 0]
    nan = jnp.asarray(jnp.nan, features.dtype)
    return OnlineResult(
        features=jnp.where(mask[..., None], features, nan),
        decision=jnp.where(mask, decision, nan),
        success=success,
        mask=mask,
        first_alarm=first,
        final_success=final,
    )


def monitor_online(model: HMM, monitor: Monitor, demo_or_demos) -> OnlineResult:
    """Scores executions keyframe by keyframe with the forward filter (one pass, all prefixes).

    demo_or_demos: one (T, D) array, or Demos / a list of (T_i, D) arrays. For a single
    array the result has no leading R axis. The features at each prefix equal
    ``monitor_features`` of the truncated demo, and at the last keyframe those of the whole
    demo. Note that a prefix is judged as if the execution ended there: the terminal
    probability is low until the model reaches an end state, so early alarms are expected
    on successes too; read ``first_alarm`` together with where in the task it fires.
    """
    if not isinstance(monitor, Monitor):
        raise ValueError(f"monitor must be a Monitor (cj.fit_monitor); got {type(monitor).__name__}")
    single = not isinstance(demo_or_demos, (Demos, list, tuple)) and np.ndim(demo_or_demos) == 2
    demos = _prepare(model, [demo_or_demos] if single else demo_or_demos)
    features = _prefix_features(model, demos)
    # info carries static floats (NaN != NaN would defeat jit's cache): leave it out.
    result = _online(monitor.replace(info=None), features.astype(monitor.weights.dtype), demos.lengths)
    if single:
        result = OnlineResult(*(a[0] for a in result))
    return result
