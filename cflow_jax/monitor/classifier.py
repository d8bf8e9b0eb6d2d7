"""The classifiers of a monitor: a threshold on the thesis score, or logistic regression.

Both end in one linear form on F features, decision = ((f - mean) / scale) . w + b, with
decision >= 0 meaning success:

``"1d"``  the thesis score f_1 + f_2 (log-likelihood per keyframe + log terminal probability)
          against a threshold, picked to maximise the training macro-F1 among the midpoints
          between sorted unique training scores; w = (1, 1), mean 0, scale 1, b = -threshold.
``"2d"``  L2-penalised, class-balanced logistic regression on the standardised features
          (any F, not only two), fitted by damped Newton steps in jax. It decides on each
          feature clipped to the range of its training rows: a linear rule fitted on a few
          demonstrations should not extrapolate. A column whose spread the training
          demonstrations understate (on LASA the end velocity's log-likelihood under the
          goal, two demonstrations against five new ones) can otherwise reach tens of
          standardised units at test time and outvote the columns that separate; clipped,
          it counts at most as much as on the rows the weights were fitted on.

Probabilities (``fit_platt``): p(success) = sigmoid(a * decision + b), Platt's scaling fitted
on decisions the rule did not see while it was fitted (nested folds, ``nested_decisions``).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cflow_jax import metrics as _metrics
from cflow_jax._utils.host_arrays import to_device
from cflow_jax.monitor.anchor import anchor_statistics

Array = jax.Array

DEFAULT_L2 = 1e-2
"""L2 penalty of the "2d" logistic regression (on the standardised-feature weights, not the bias)."""

MIN_FEATURE_SCALE = 0.1
"""Floor of the "2d" rule's feature scale (nats, or a standardised deviation): a column that
barely varies over the training rows (e.g. a goal coordinate every success of a fold reaches
exactly) is not blown up into a large standardised signal, so differences below ~0.1 nat
(a likelihood ratio of 1.1) between executions do not swing the decision."""

KINDS = ("1d", "2d")

PROBA_INTERCEPT = False
"""Whether ``predict_proba``'s Platt scaling has an intercept. Without one it is a temperature
on the decision (p = sigmoid(a d)): p >= 1/2 exactly where the rule says success, so the
probability and the verdict never disagree (docs: the calibration measurement)."""

_NEWTON_ITERS = 50
_STEP_SIZES = 2.0 ** -np.arange(16)


def linear_decision(features, weights, bias, mean, scale, low=None, high=None, xp=jnp):
    """((clip(f, low, high) - mean) / scale) @ weights + bias, the decision of every rule, in
    ``xp`` (jax.numpy, jittable; or numpy on float64 host arrays). (..., F) -> (...); low and
    high None: no clip."""
    if low is not None:
        features = xp.clip(features, low, high)
    return ((features - mean) / scale) @ weights + bias


class LinearRule(NamedTuple):
    """decision = ((clip(f, low, high) - mean) / scale) @ weights + bias. Shapes (F,), (), (F,),
    (F,), and low / high (F,) the training range of each feature ("2d"; None for "1d": no clip)."""

    weights: Array
    bias: Array
    mean: Array
    scale: Array
    low: Array | None = None
    high: Array | None = None

    def decide(self, features) -> np.ndarray:
        """Decision values of (N, F) features, in float64 numpy. -> (N,)."""
        def as64(a):
            return None if a is None else np.asarray(a, np.float64)

        return linear_decision(as64(features), as64(self.weights), float(self.bias), as64(self.mean), as64(self.scale),
                               as64(self.low), as64(self.high), xp=np)


def fit_threshold(scores: np.ndarray, labels: np.ndarray) -> float:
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


def padded_rows(n: int) -> int:
    """The number of rows ``fit_logistic`` is compiled for when fitting n: 16, then the next power
    of two. A monitor fits one rule per fold and per nested fold, each with its own number of
    rows; padded, they share a few programs (about a second of compilation each)."""
    return max(16, 1 << (int(n) - 1).bit_length())


def padded_columns(f: int) -> int:
    """The number of feature columns ``fit_logistic`` is compiled for when fitting f: 32, then the
    next power of two. The default monitor fits rules on every candidate set and on the chosen one
    (2 to 14 + D columns); padded with zero columns (which get weight 0), they share one program."""
    return max(32, 1 << (int(f) - 1).bit_length())


def fit_logistic(z: Array, y: Array, l2: Array) -> np.ndarray:
    """Class-balanced, L2-penalised logistic regression by damped Newton steps.

    z: (N, F) standardised features; y: (N,) bool. Returns theta (F + 1,) numpy: weights, then bias.
    Loss: sum_i w_i softplus(-y_i' theta.x_i) / sum_i w_i + l2/2 |weights|^2, y' = +-1 and
    w_i = 1 / (number of sequences of i's class). Strictly convex, so the optimum is
    finite even on separable data; each Newton step takes the best of 16 halvings.
    The rows are padded to ``padded_rows(N)`` with weight 0 (they add exact zeros), the columns to
    ``padded_columns(F)`` with zeros (their weights are 0: no gradient, and the L2 term).
    """
    z, y = np.asarray(z), np.asarray(y, bool)
    n, f = z.shape
    extra, wide = padded_rows(n) - n, padded_columns(f) - f  # padded on the host: no program per shape
    theta = np.asarray(_fit_logistic(np.pad(z, ((0, extra), (0, wide))), np.pad(y, (0, extra)), np.arange(n + extra) < n, l2))
    return np.concatenate([theta[:f], theta[-1:]])


@jax.jit
def _fit_logistic(z: Array, y: Array, valid: Array, l2: Array) -> Array:
    """fit_logistic on rows padded to (N', F); valid (N',) bool marks the real rows."""
    n, f = z.shape
    x = jnp.concatenate([z, jnp.ones((n, 1), z.dtype)], axis=1)
    sign = jnp.where(y, 1.0, -1.0).astype(z.dtype)
    count_pos = jnp.sum(y & valid)
    count_neg = jnp.sum(~y & valid)
    w = jnp.where(valid, jnp.where(y, 1.0 / count_pos, 1.0 / count_neg), 0.0).astype(z.dtype)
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


def fit_rule(kind: str, features: np.ndarray, labels: np.ndarray, l2: float, dtype) -> LinearRule:
    """Fits a "1d" or "2d" rule on (N, F) features and (N,) bool labels (True = success)."""
    num_features = features.shape[1]
    if kind == "1d":
        if num_features != 2:
            raise ValueError(
                f"the '1d' monitor thresholds the thesis score f_1 + f_2 and needs the 2 thesis features; "
                f"got {num_features}: use features='2d' for a richer feature set"
            )
        threshold = fit_threshold(features.sum(axis=1), labels)
        return LinearRule(*(to_device(a, dtype) for a in (np.ones(2), -threshold, np.zeros(2), np.ones(2))))
    mean, scale, low, high = feature_scaling(features)
    z = np.asarray((features - mean) / scale, dtype)
    theta = fit_logistic(z, labels, to_device(l2, dtype))  # sliced on the host: no program per F
    return LinearRule(*(to_device(a, dtype) for a in (theta[:num_features], theta[num_features], mean, scale, low, high)))


def feature_scaling(features: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The "2d" rule's standardisation of (N, F) training features: mean, scale (the std
    floored at MIN_FEATURE_SCALE), and the low / high of the clip, each (F,)."""
    return features.mean(axis=0), np.maximum(features.std(axis=0), MIN_FEATURE_SCALE), features.min(axis=0), features.max(axis=0)


def nested_decisions(features: np.ndarray, labels: np.ndarray, folds: np.ndarray, l2: float, dtype, kind: str = "2d",
                     anchor_alpha: float | None = None) -> np.ndarray:
    """(N,) decision of each held-out row by a rule fitted without its fold (NaN: not held out).

    features (N, F), labels (N,) bool, folds (N,) int (-1: held by no fold, always used for
    fitting). A fold whose other folds lack a class is not judged (NaN rows). anchor_alpha: each
    rule's decisions shifted by its own anchor (``monitor.anchor``, fitted on its training rows),
    as the monitor's verdict is; None: the rules' own decisions."""
    out = np.full(len(labels), np.nan)
    for fold in np.unique(folds[folds >= 0]):
        held = folds == fold
        train = ~held
        if labels[train].all() or not labels[train].any():
            continue
        rule = fit_rule(kind, features[train], labels[train], l2, dtype)
        out[held] = rule.decide(features[held])
        anchor = anchor_statistics(rule.decide(features[train]), labels[train], folds[train], anchor_alpha)
        if anchor is not None:
            out[held] -= anchor[0]
    return out


def platt_targets(labels: np.ndarray) -> np.ndarray:
    """Platt's (1999) smoothed targets: (N+ + 1) / (N+ + 2) for successes, 1 / (N- + 2) for failures,
    which keep the fitted slope finite on separable decisions."""
    num_pos, num_neg = int(labels.sum()), int((~labels).sum())
    return np.where(labels, (num_pos + 1.0) / (num_pos + 2.0), 1.0 / (num_neg + 2.0))


# The smallest calibration slope: positive, so that p >= 1/2 keeps the sign of the rule's decision,
# in float32 too for |decision| > 1e-4 (decisions are clipped to the training range, a few tens at
# most: p stays within about 0.01 of 1/2).
MIN_SLOPE = 1e-3


def fit_platt(decisions: np.ndarray, labels: np.ndarray, intercept: bool = False) -> tuple[float, float]:
    """(a, b) of p = sigmoid(a d + b) minimising the class-balanced cross-entropy against Platt's
    targets (each class weighs the same, as in the rule's own fit), by Newton steps in float64.

    intercept False fixes b = 0 (a temperature: the decision's sign, hence the verdict, is kept).
    a >= MIN_SLOPE: held-out decisions that rank the wrong way get the floor, p = 1/2 to within
    about 0.01 (no confidence) while p >= 1/2 stays the rule's own verdict; a slope of 0 would
    turn every verdict into "success"."""
    d = np.asarray(decisions, np.float64)
    y = np.asarray(labels, bool)
    if d.size == 0 or y.all() or not y.any():
        raise ValueError("calibration needs held-out decisions of both classes")
    t = platt_targets(y)
    w = np.where(y, 0.5 / y.sum(), 0.5 / (~y).sum())
    x = np.stack([d, np.ones_like(d)], axis=1) if intercept else d[:, None]
    theta = np.zeros(x.shape[1])

    def loss(th):
        z = x @ th
        return float(np.sum(w * (np.logaddexp(0.0, z) - t * z)))

    for _ in range(100):
        p = 1.0 / (1.0 + np.exp(-(x @ theta)))
        grad = x.T @ (w * (p - t))
        hess = (x * (w * p * (1 - p))[:, None]).T @ x + 1e-12 * np.eye(x.shape[1])
        step = np.linalg.solve(hess, grad)
        current, scale = loss(theta), 1.0
        while scale > 1e-8 and loss(theta - scale * step) > current:
            scale *= 0.5
        theta = theta - scale * step
        if np.max(np.abs(scale * step)) < 1e-10:
            break
    a = max(float(theta[0]), MIN_SLOPE)
    return a, float(theta[1]) if intercept else 0.0
