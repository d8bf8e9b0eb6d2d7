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
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cflow_jax import metrics as _metrics

Array = jax.Array

DEFAULT_L2 = 1e-2
"""L2 penalty of the "2d" logistic regression (on the standardised-feature weights, not the bias)."""

MIN_FEATURE_SCALE = 0.1
"""Floor of the "2d" rule's feature scale (nats, or a standardised deviation): a column that
barely varies over the training rows (e.g. a goal coordinate every success of a fold reaches
exactly) is not blown up into a large standardised signal, so differences below ~0.1 nat
(a likelihood ratio of 1.1) between executions do not swing the decision."""

KINDS = ("1d", "2d")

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


@jax.jit
def fit_logistic(z: Array, y: Array, l2: Array) -> Array:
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
        return LinearRule(jnp.ones(2, dtype), jnp.asarray(-threshold, dtype), jnp.zeros(2, dtype), jnp.ones(2, dtype))
    mean, scale, low, high = feature_scaling(features)
    z = jnp.asarray((features - mean) / scale, dtype)
    theta = fit_logistic(z, jnp.asarray(labels), jnp.asarray(l2, dtype))
    return LinearRule(theta[:num_features], theta[num_features], *(jnp.asarray(a, dtype) for a in (mean, scale, low, high)))


def feature_scaling(features: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The "2d" rule's standardisation of (N, F) training features: mean, scale (the std
    floored at MIN_FEATURE_SCALE), and the low / high of the clip, each (F,)."""
    return features.mean(axis=0), np.maximum(features.std(axis=0), MIN_FEATURE_SCALE), features.min(axis=0), features.max(axis=0)
