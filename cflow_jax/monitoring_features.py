"""Monitoring features: what a goal model says about an execution, as a few numbers per demo.

One log-space forward pass (``inference.log_forward``) of a demo x_{1:T} gives every
feature, and the same features of every prefix x_{1:t}. Feature sets:

``"thesis"`` (thesis 3.3), two columns:
    log p(x_{1:T}) / T                              log-likelihood per keyframe
    log sum_k p(s_T = k | x_{1:T}) end_k             log terminal probability (log space: exact
                                                     in float32 down to any magnitude)
``"predictive"``, the thesis' two and three that localise a deviation, from the predictive
log-likelihood c_t = log p(x_t | x_{1:t-1}) of each keyframe (its mean over t is the first
thesis column):
    min_t c_t                                        the worst keyframe
    c_T                                              the last keyframe (the goal itself)
    min_t (c_t - E_t) / S_t                          progress-aware deviation

The progress-aware deviation follows Park et al. (ICRA 2016, "Multimodal execution
monitoring for anomaly detection during robot manipulation"): how likely a keyframe should
be depends on where in the task the execution is. Each hidden state k gets an expected
predictive log-likelihood mu_k and a spread sigma_k, fitted on the training positives
(``fit_progress``); keyframe t is judged against E_t = sum_k b_t(k) mu_k and
S_t^2 = sum_k b_t(k) sigma_k^2, with b_t = p(s_t | x_{1:t-1}) the belief before x_t is seen
(so a keyframe that leaves the path cannot move the belief that judges it).
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from cflow_jax import inference
from cflow_jax._validation import as_demos, check_feature_dim
from cflow_jax.data.demos import Demos
from cflow_jax.hmm import HMM, emission_log_likes, score_batched, scoring_model

Array = jax.Array

__all__ = [
    "FEATURE_SETS",
    "ProgressModel",
    "check_feature_set",
    "feature_names",
    "features_of",
    "features_core",
    "fit_progress",
    "log_forward_batch",
    "monitor_features",
    "prefix_features_of",
]

_THESIS = ("log_likelihood_per_keyframe", "log_terminal_probability")
FEATURE_SETS: dict[str, tuple[str, ...]] = {
    "thesis": _THESIS,
    "predictive": _THESIS + ("min_predictive_log_likelihood", "last_predictive_log_likelihood", "progress_deviation"),
}
"""Column names of every feature set."""

PRIOR_COUNT = 1.0
"""Pseudo-observations that shrink each state's expectation toward the pooled one (states a
training positive barely visits borrow the pooled mean and spread)."""

MIN_SPREAD = 1e-2
"""Floor of sigma_k (nats): a state whose training keyframes all score alike still has a spread."""


def check_feature_set(feature_set) -> str:
    if feature_set not in FEATURE_SETS:
        raise ValueError(f"feature_set must be one of {sorted(FEATURE_SETS)}; got {feature_set!r}")
    return feature_set


def feature_names(feature_set: str) -> tuple[str, ...]:
    """The column names of a feature set."""
    return FEATURE_SETS[check_feature_set(feature_set)]


def needs_progress(feature_set: str) -> bool:
    return "progress_deviation" in FEATURE_SETS[feature_set]


@struct.dataclass
class ProgressModel:
    """Expected predictive log-likelihood of a keyframe per hidden state of one model.

    mean: (K,) mu_k; spread: (K,) sigma_k (nats, data units).
    """

    mean: Array
    spread: Array


def prepare(model: HMM, demos) -> Demos:
    """Checked demos in the model's dtype."""
    demos = as_demos(demos)
    check_feature_dim(model.num_features, demos)
    return Demos(x=jnp.asarray(demos.x, model.shift.dtype), lengths=jnp.asarray(demos.lengths))


def log_forward_batch(model: HMM, demos: Demos) -> inference.LogForwardResult:
    """inference.log_forward over a batch: leaves (R,), (R, T, K), (R, T, K), (R, T)."""
    log_likes = emission_log_likes(model, demos.x)
    return jax.vmap(inference.log_forward, in_axes=(None, None, 0, 0))(
        model.log_initial, model.log_transition, log_likes, demos.lengths
    )


def _mask(demos: Demos) -> Array:
    return jnp.arange(demos.x.shape[1])[None, :] < demos.lengths[:, None]


@jax.jit
def _fit_progress(model: HMM, demos: Demos) -> ProgressModel:
    fwd = log_forward_batch(model, demos)
    c = fwd.log_normalizers  # (R, T)
    w = jnp.exp(fwd.log_predicted) * _mask(demos)[..., None]  # (R, T, K)
    valid = _mask(demos)
    n = jnp.sum(valid)
    pooled_mean = jnp.sum(jnp.where(valid, c, 0.0)) / n
    pooled_var = jnp.sum(jnp.where(valid, (c - pooled_mean) ** 2, 0.0)) / n
    weight = jnp.sum(w, axis=(0, 1)) + PRIOR_COUNT  # (K,)
    mean = (jnp.einsum("rtk,rt->k", w, c) + PRIOR_COUNT * pooled_mean) / weight
    dev2 = (c[..., None] - mean) ** 2  # (R, T, K)
    var = (jnp.sum(w * dev2, axis=(0, 1)) + PRIOR_COUNT * pooled_var) / weight
    return ProgressModel(mean=mean, spread=jnp.maximum(jnp.sqrt(var), MIN_SPREAD))


def fit_progress(model: HMM, positives) -> ProgressModel:
    """Fits the per-state expectations of the predictive log-likelihood on successes.

    positives: Demos (R, T_max, D) or a list of (T_i, D) arrays, normally the model's own
    training demos. Each keyframe t of each positive adds its c_t = log p(x_t | x_{1:t-1}) to
    every state k with weight p(s_t = k | x_{1:t-1}); mean and variance per state are the
    weighted ones, shrunk toward the pooled values with ``PRIOR_COUNT`` pseudo-observations;
    spreads are floored at ``MIN_SPREAD``. -> ProgressModel with (K,) leaves.
    """
    return _fit_progress(scoring_model(model), prepare(model, positives))


def _cummin(a: Array) -> Array:
    return jax.lax.cummin(a, axis=1)


@partial(jax.jit, static_argnames="feature_set")
def prefix_features_of(model: HMM, progress: ProgressModel | None, demos: Demos, feature_set: str = "thesis") -> Array:
    """The features of every prefix x_{1:t}. Demos (R, T_max, D) -> (R, T_max, F).

    Row t (0-based) equals ``features_of`` of the demo truncated to t + 1 keyframes; rows
    past a length repeat the last valid one. Pure and jittable (no input checks), so it
    vmaps over stacked models. ``progress`` may be None for a set without the
    progress-aware deviation.
    """
    fwd = log_forward_batch(model, demos)
    c = fwd.log_normalizers
    valid = _mask(demos)
    steps = jnp.minimum(jnp.arange(1, demos.x.shape[1] + 1), demos.lengths[:, None]).astype(c.dtype)
    columns = [
        jnp.cumsum(c, axis=1) / steps,
        jax.nn.logsumexp(fwd.log_filtered + model.log_end, axis=-1),
    ]
    if feature_set == "predictive":
        big = jnp.asarray(jnp.inf, c.dtype)
        last = jnp.take_along_axis(c, (demos.lengths - 1)[:, None], axis=1)
        belief = jnp.exp(fwd.log_predicted)
        expected = belief @ progress.mean
        spread = jnp.sqrt(belief @ progress.spread**2)
        z = (c - expected) / spread
        columns += [
            _cummin(jnp.where(valid, c, big)),
            jnp.where(valid, c, last),
            _cummin(jnp.where(valid, z, big)),
        ]
    return jnp.stack(columns, axis=-1)


@partial(jax.jit, static_argnames="feature_set")
def features_of(model: HMM, progress: ProgressModel | None, demos: Demos, feature_set: str = "thesis") -> Array:
    """The features of each whole demo. Demos (R, T_max, D) -> (R, F); pure and jittable."""
    prefix = prefix_features_of(model, progress, demos, feature_set)
    return jnp.take_along_axis(prefix, (demos.lengths - 1)[:, None, None], axis=1)[:, 0]


def bucketed_features(model: HMM, progress, demos, feature_set: str) -> Array:
    """features_of through ``hmm.score_batched`` (checked, padded to bucket shapes, cut back). -> (R, F)."""
    return score_batched(lambda m, d: features_of(m, progress, d, feature_set), model, demos)


def numpy_features(model: HMM, progress, demos, feature_set: str) -> np.ndarray:
    """features_of on checked input, as float64 numpy. -> (R, F)."""
    return np.asarray(bucketed_features(model, progress, demos, feature_set), np.float64)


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
    if needs_progress(feature_set) and progress is None:
        progress = fit_progress(model, demos)
    return bucketed_features(model, progress, demos, feature_set)


@jax.jit
def features_core(model: HMM, demos: Demos) -> Array:
    """The thesis features without input checks: pure and jittable, so it vmaps over stacked
    models (e.g. every member of a sweep at once). Demos (R, T_max, D) -> (R, 2)."""
    return features_of(model, None, demos, "thesis")
