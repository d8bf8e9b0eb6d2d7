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
``"goal"``, the thesis' two and the goal log-likelihood (beyond the thesis):
    log N(x_T; goal)                                 how likely the last keyframe is as the end
                                                     of a success
``"goal_dims"``, the thesis' two and the goal log-likelihood split by dimension (D columns):
    log N(x_T,d; goal_d)                             how likely each coordinate of the end is
``"all"``, every column: the five predictive ones, the goal log-likelihood and its D parts.

The progress-aware deviation follows Park et al. (ICRA 2016, "Multimodal execution
monitoring for anomaly detection during robot manipulation"): how likely a keyframe should
be depends on where in the task the execution is. Each hidden state k gets an expected
predictive log-likelihood mu_k and a spread sigma_k, fitted on the training positives
(``fit_progress``); keyframe t is judged against E_t = sum_k b_t(k) mu_k and
S_t^2 = sum_k b_t(k) sigma_k^2, with b_t = p(s_t | x_{1:t-1}) the belief before x_t is seen
(so a keyframe that leaves the path cannot move the belief that judges it).

The goal log-likelihood scores where an execution ends: the training positives' last
keyframes get one full-covariance Gaussian in the model's standardised units (``fit_goal``;
shrunk toward the identity with ``GOAL_PRIOR_COUNT`` pseudo-observations, as the Gaussian
HMM's covariance prior is), and every keyframe is scored under it, so a prefix's column is
its own last keyframe's. The HMM's end states spread over the last stretch of the path; this
density sees only the ends. Its parts by dimension, log N(z_d; m_d, C_dd) (the goal's
marginals; their sum is the log-density of the diagonal Gaussian), let the classifier learn
which coordinates define the goal: a fold model's goal is fitted on few demonstrations whose
ends may agree in every coordinate, so one joint density weighs a coordinate that varies
between demonstrations (e.g. the end velocity) like one that does not (the end position);
the out-of-fold features the classifier is fitted on show the difference. Sets with these
columns have 2 + D or 6 + D of them (``feature_names(set, dim)``). A ``Reference`` holds what
a feature set fits on positives.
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
from cflow_jax.monitoring_goal import GOAL_PRIOR_COUNT, GoalModel, fit_goal_standardised, goal_dimension_log_likelihoods, goal_log_likelihood

Array = jax.Array

__all__ = [
    "FEATURE_SETS",
    "GOAL_DIMENSIONS",
    "GOAL_PRIOR_COUNT",
    "GoalModel",
    "ProgressModel",
    "Reference",
    "check_feature_set",
    "feature_names",
    "num_columns",
    "features_of",
    "features_core",
    "fit_goal",
    "fit_progress",
    "fit_reference",
    "log_forward_batch",
    "monitor_features",
    "prefix_features_of",
]

_THESIS = ("log_likelihood_per_keyframe", "log_terminal_probability")
_PREDICTIVE = _THESIS + ("min_predictive_log_likelihood", "last_predictive_log_likelihood", "progress_deviation")
GOAL_DIMENSIONS = "goal_log_likelihood_by_dimension"
"""Stands for D columns in ``FEATURE_SETS``, "goal_log_likelihood_0" .. "_{D-1}"."""
FEATURE_SETS: dict[str, tuple[str, ...]] = {
    "thesis": _THESIS,
    "predictive": _PREDICTIVE,
    "goal": _THESIS + ("goal_log_likelihood",),
    "goal_dims": _THESIS + (GOAL_DIMENSIONS,),
    "all": _PREDICTIVE + ("goal_log_likelihood", GOAL_DIMENSIONS),
}
"""Column names of every feature set (``GOAL_DIMENSIONS``: one column per data dimension)."""

PRIOR_COUNT = 1.0
"""Pseudo-observations that shrink each state's expectation toward the pooled one (states a
training positive barely visits borrow the pooled mean and spread)."""

MIN_SPREAD = 1e-2
"""Floor of sigma_k (nats): a state whose training keyframes all score alike still has a spread."""


def check_feature_set(feature_set) -> str:
    if feature_set not in FEATURE_SETS:
        raise ValueError(f"feature_set must be one of {sorted(FEATURE_SETS)}; got {feature_set!r}")
    return feature_set


def feature_names(feature_set: str, dim: int | None = None) -> tuple[str, ...]:
    """The column names of a feature set for data of dimension ``dim`` (needed by the sets
    with ``GOAL_DIMENSIONS``, whose D columns are "goal_log_likelihood_0" .. "_{D-1}")."""
    names = FEATURE_SETS[check_feature_set(feature_set)]
    if GOAL_DIMENSIONS not in names:
        return names
    if dim is None or dim < 1:
        raise ValueError(f"feature set {feature_set!r} has one column per data dimension: give dim >= 1; got {dim!r}")
    i = names.index(GOAL_DIMENSIONS)
    return names[:i] + tuple(f"goal_log_likelihood_{d}" for d in range(dim)) + names[i + 1:]


def num_columns(feature_set: str, dim: int) -> int:
    """How many columns a feature set has for data of dimension ``dim``."""
    return len(feature_names(feature_set, dim))


def fixed_columns(feature_set: str) -> int:
    """The columns of a set that do not come one per data dimension (all of a fixed-width set)."""
    return len(FEATURE_SETS[feature_set]) - needs_goal_dims(feature_set)


def needs_goal_dims(feature_set: str) -> bool:
    return GOAL_DIMENSIONS in FEATURE_SETS[feature_set]


def needs_progress(feature_set: str) -> bool:
    return "progress_deviation" in FEATURE_SETS[feature_set]


def needs_goal(feature_set: str) -> bool:
    """Whether the set has a column of the goal Gaussian (whole or by dimension)."""
    return "goal_log_likelihood" in FEATURE_SETS[feature_set] or needs_goal_dims(feature_set)


def needs_reference(feature_set: str) -> bool:
    """Whether the set has columns fitted on training positives (a Reference)."""
    return needs_progress(feature_set) or needs_goal(feature_set)


@struct.dataclass
class ProgressModel:
    """Expected predictive log-likelihood of a keyframe per hidden state of one model.

    mean: (K,) mu_k; spread: (K,) sigma_k (nats, data units).
    """

    mean: Array
    spread: Array


@struct.dataclass
class Reference:
    """What a feature set fits on the training positives of one model (None parts unused)."""

    progress: ProgressModel | None = None
    goal: GoalModel | None = None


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


@jax.jit
def _fit_progress(model: HMM, demos: Demos) -> ProgressModel:
    fwd = log_forward_batch(model, demos)
    c = fwd.log_normalizers  # (R, T)
    w = jnp.exp(fwd.log_predicted) * demos.mask[..., None]  # (R, T, K)
    valid = demos.mask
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


def fit_goal(model: HMM, positives) -> GoalModel:
    """The goal Gaussian of the positives' last keyframes (R, D), standardised by the model:
    mean and covariance (S + GOAL_PRIOR_COUNT I) / (R + GOAL_PRIOR_COUNT), S the scatter
    about the mean. positives: Demos (R, T_max, D) or a list of (T_i, D) arrays. -> GoalModel."""
    scored = scoring_model(model)
    return fit_goal_standardised(scored.shift, scored.scale, prepare(model, positives))


def fit_reference(model: HMM, positives, feature_set: str) -> Reference | None:
    """The Reference a feature set needs, fitted on positives (None for "thesis")."""
    if not needs_reference(check_feature_set(feature_set)):
        return None
    return Reference(
        progress=fit_progress(model, positives) if needs_progress(feature_set) else None,
        goal=fit_goal(model, positives) if needs_goal(feature_set) else None,
    )


def _cummin(a: Array) -> Array:
    return jax.lax.cummin(a, axis=1)


def _hold_last(a: Array, valid: Array, last_index: Array) -> Array:
    """a (R, T, ...) with the rows past each demo's length set to its last valid one."""
    extra = (None,) * (a.ndim - 2)
    return jnp.where(valid[(...,) + extra], a, jnp.take_along_axis(a, last_index[(...,) + extra], axis=1))


@partial(jax.jit, static_argnames="feature_set")
def prefix_features_of(model: HMM, reference: Reference | None, demos: Demos, feature_set: str = "thesis") -> Array:
    """The features of every prefix x_{1:t}. Demos (R, T_max, D) -> (R, T_max, F).

    Row t (0-based) equals ``features_of`` of the demo truncated to t + 1 keyframes; rows
    past a length repeat the last valid one. Pure and jittable (no input checks), so it
    vmaps over stacked models. ``reference`` may be None for "thesis".
    """
    fwd = log_forward_batch(model, demos)
    c = fwd.log_normalizers
    valid = demos.mask
    steps = jnp.minimum(jnp.arange(1, demos.x.shape[1] + 1), demos.lengths[:, None]).astype(c.dtype)
    columns = [
        jnp.cumsum(c, axis=1) / steps,
        jax.nn.logsumexp(fwd.log_filtered + model.log_end, axis=-1),
    ]
    last_index = (demos.lengths - 1)[:, None]
    if needs_progress(feature_set):
        progress = reference.progress
        big = jnp.asarray(jnp.inf, c.dtype)
        belief = jnp.exp(fwd.log_predicted)
        expected = belief @ progress.mean
        spread = jnp.sqrt(belief @ progress.spread**2)
        z = (c - expected) / spread
        columns += [
            _cummin(jnp.where(valid, c, big)),
            _hold_last(c, valid, last_index),
            _cummin(jnp.where(valid, z, big)),
        ]
    if "goal_log_likelihood" in FEATURE_SETS[feature_set]:
        g = goal_log_likelihood(model.shift, model.scale, reference.goal, demos.x)
        columns.append(_hold_last(g, valid, last_index))
    if needs_goal_dims(feature_set):
        g = goal_dimension_log_likelihoods(model.shift, model.scale, reference.goal, demos.x)
        columns += list(jnp.moveaxis(_hold_last(g, valid, last_index), -1, 0))
    return jnp.stack(columns, axis=-1)


@partial(jax.jit, static_argnames="feature_set")
def features_of(model: HMM, reference: Reference | None, demos: Demos, feature_set: str = "thesis") -> Array:
    """The features of each whole demo. Demos (R, T_max, D) -> (R, F); pure and jittable."""
    prefix = prefix_features_of(model, reference, demos, feature_set)
    return jnp.take_along_axis(prefix, (demos.lengths - 1)[:, None, None], axis=1)[:, 0]


def bucketed_features(model: HMM, reference, demos, feature_set: str) -> Array:
    """features_of through ``hmm.score_batched`` (checked, padded to bucket shapes, cut back). -> (R, F)."""
    return score_batched(lambda m, d: features_of(m, reference, d, feature_set), model, demos)


def numpy_features(model: HMM, reference, demos, feature_set: str) -> np.ndarray:
    """features_of on checked input, as float64 numpy. -> (R, F)."""
    return np.asarray(bucketed_features(model, reference, demos, feature_set), np.float64)


def monitor_features(model: HMM, demos, feature_set: str = "thesis", reference=None) -> Array:
    """The monitoring features of each demo. Demos (R, T_max, D) -> (R, F).

    feature_set "thesis" (F = 2): log p(x_{1:T}) / T and the log terminal probability
    log sum_k p(s_T = k | x) end_k (log space: float32 equals float64 to 1e-3 relative
    down to -700). "predictive" (F = 5) adds the min and last predictive log-likelihood and
    the progress-aware deviation; "goal" (F = 3) adds the goal log-likelihood of the last
    keyframe to the thesis' two; "goal_dims" (F = 2 + D) the goal log-likelihood of each
    coordinate of the last keyframe instead; "all" (F = 6 + D) every column. What those fit
    on positives (a ``Reference``: per-state expectations, the goal Gaussian) defaults to
    ``fit_reference(model, demos, feature_set)``: pass the one fitted on the training
    positives (a Monitor does) to score new executions.
    """
    check_feature_set(feature_set)
    if needs_reference(feature_set) and reference is None:
        reference = fit_reference(model, demos, feature_set)
    return bucketed_features(model, reference, demos, feature_set)


@jax.jit
def features_core(model: HMM, demos: Demos) -> Array:
    """The thesis features without input checks: pure and jittable, so it vmaps over stacked
    models (e.g. every member of a sweep at once). Demos (R, T_max, D) -> (R, 2)."""
    return features_of(model, None, demos, "thesis")
