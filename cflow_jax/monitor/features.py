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
from cflow_jax._utils.host_arrays import to_device
from cflow_jax.data.demos import Demos
from cflow_jax.data.validation import as_demos, check_feature_dim
from cflow_jax.model.hmm import HMM, emission_log_likes, score_batched, scoring_model
from cflow_jax.monitor import steps as monitoring_steps
from cflow_jax.monitor.dtw import SequenceBank, fit_bank, standardisation
from cflow_jax.monitor.feature_sets import (  # noqa: F401 (re-exported: the sets' names live with the features)
    FEATURE_SETS,
    GOAL_DIMENSIONS,
    check_feature_set,
    feature_names,
    fixed_columns,
    needs_failures,
    needs_goal,
    needs_goal_dims,
    needs_negative,
    needs_progress,
    needs_reference,
    needs_successes,
    num_columns,
    uses_negatives,
)
from cflow_jax.monitor.goal import GOAL_PRIOR_COUNT, GoalModel, fit_goal_standardised, goal_dimension_log_likelihoods, goal_log_likelihood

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
    "needs_negative",
    "step_function",
    "monitor_features",
    "prefix_features_of",
]

PRIOR_COUNT = 1.0
"""Pseudo-observations that shrink each state's expectation toward the pooled one (states a
training positive barely visits borrow the pooled mean and spread)."""

MIN_SPREAD = 1e-2
"""Floor of sigma_k (nats): a state whose training keyframes all score alike still has a spread."""


@struct.dataclass
class ProgressModel:
    """Expected predictive log-likelihood of a keyframe per hidden state of one model.

    mean: (K,) mu_k; spread: (K,) sigma_k (nats, data units).
    """

    mean: Array
    spread: Array


@struct.dataclass
class Reference:
    """What a feature set fits on the training data of one model (None parts unused).

    progress: per-state expectations (positives); goal: the goal Gaussian (positives);
    negative: the negative model, an HMM of the goal model's kind fitted on the negatives;
    successes, failures: the positives and negatives as DTW references (``monitor.dtw``).
    """

    progress: ProgressModel | None = None
    goal: GoalModel | None = None
    negative: HMM | None = None
    successes: SequenceBank | None = None
    failures: SequenceBank | None = None


def prepare(model: HMM, demos) -> Demos:
    """Checked demos in the model's dtype."""
    demos = as_demos(demos)
    check_feature_dim(model.num_features, demos)
    return Demos(x=jnp.asarray(demos.x, model.shift.dtype), lengths=jnp.asarray(demos.lengths))


def padded_positives(model: HMM, demos) -> Demos:
    """``prepare``'d demos with rows of length 0 appended up to 16, then the next power of two, so
    that the positives of every fold (a few rows fewer or more) fit a reference in one compiled
    program; a row of length 0 counts for nothing in ``fit_progress`` and ``fit_goal``."""
    demos = prepare(model, demos)
    r, t, d = demos.x.shape
    extra = max(16, 1 << (r - 1).bit_length()) - r
    x = np.pad(np.asarray(demos.x), ((0, extra), (0, 0), (0, 0)))
    lengths = np.pad(np.asarray(demos.lengths, np.int32), (0, extra))
    return Demos(x=to_device(x, model.shift.dtype), lengths=to_device(lengths))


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
    return _fit_progress(scoring_model(model), padded_positives(model, positives))


def fit_goal(model: HMM, positives) -> GoalModel:
    """The goal Gaussian of the positives' last keyframes (R, D), standardised by the model:
    mean and covariance (S + GOAL_PRIOR_COUNT I) / (R + GOAL_PRIOR_COUNT), S the scatter
    about the mean. positives: Demos (R, T_max, D) or a list of (T_i, D) arrays. -> GoalModel."""
    scored = scoring_model(model)
    return fit_goal_standardised(scored.shift, scored.scale, padded_positives(model, positives))


def fit_reference(model: HMM, positives, feature_set: str, negative_model: HMM | None = None, negatives=None) -> Reference | None:
    """The Reference a feature set needs, fitted on positives (None for "thesis").

    negative_model: the set's negative model (required by "contrast"; fitted by the caller on
    the negatives, ``cflow_jax.monitor.crossfit.fit_negative_models``). negatives: Demos of
    the training failures (required by the sets with "dtw_to_failures")."""
    if not needs_reference(check_feature_set(feature_set)):
        return None
    successes = failures = None
    if needs_successes(feature_set) or needs_failures(feature_set):
        positives = prepare(model, positives)
        shift, scale = standardisation(positives)
        dtype = model.shift.dtype
        successes = fit_bank(positives, shift, scale, dtype) if needs_successes(feature_set) else None
        if needs_failures(feature_set):
            if negatives is None:
                raise ValueError(f"feature set {feature_set!r} measures the distance to the training failures: pass negatives")
            failures = fit_bank(prepare(model, negatives), shift, scale, dtype)
    if needs_negative(feature_set):
        if not isinstance(negative_model, HMM):
            raise ValueError(f"feature set {feature_set!r} contrasts the goal model with a negative model: pass negative_model, "
                             "a model of the same kind fitted on the negatives")
        if negative_model.num_features != model.num_features:
            raise ValueError(f"the negative model has {negative_model.num_features} features, the goal model {model.num_features}: fit both on the same data")
    return Reference(
        progress=fit_progress(model, positives) if needs_progress(feature_set) else None,
        goal=fit_goal(model, positives) if needs_goal(feature_set) else None,
        negative=scoring_model(negative_model) if needs_negative(feature_set) else None,
        successes=successes,
        failures=failures,
    )


def _goal_columns(model: HMM, reference: Reference | None, feature_set: str):
    """x (D,) -> {goal column: value} for the set's goal Gaussian columns, or None."""
    names = FEATURE_SETS[feature_set]
    whole, dims = "goal_log_likelihood" in names, needs_goal_dims(feature_set)
    if not (whole or dims):
        return None

    def columns(x):
        out = {}
        if whole:
            out["goal_log_likelihood"] = goal_log_likelihood(model.shift, model.scale, reference.goal, x[None, None])[0, 0]
        if dims:
            g = goal_dimension_log_likelihoods(model.shift, model.scale, reference.goal, x)
            out.update({f"goal_log_likelihood_{d}": g[d] for d in range(x.shape[-1])})
        return out

    return columns


def step_function(model: HMM, reference: Reference | None, feature_set: str):
    """(carry, x (D,), log_like (K,), negative log_like (K',) or None) -> (carry, (F,), (K,) log belief):
    one keyframe of the set's features (``monitor.steps.feature_step``)."""
    names = feature_names(feature_set, model.num_features)
    goal = _goal_columns(model, reference, feature_set)
    return partial(monitoring_steps.feature_step, model, reference, names, goal)


def negative_log_likes(reference: Reference | None, x: Array):
    """The negative model's emission log-likelihoods (..., D) -> (..., K'), or None without one."""
    if reference is None or reference.negative is None:
        return None
    return emission_log_likes(reference.negative, x)


@partial(jax.jit, static_argnames="feature_set")
def prefix_features_of(model: HMM, reference: Reference | None, demos: Demos, feature_set: str = "thesis") -> Array:
    """The features of every prefix x_{1:t}. Demos (R, T_max, D) -> (R, T_max, F).

    Row t (0-based) equals ``features_of`` of the demo truncated to t + 1 keyframes; rows
    past a length repeat the last valid one. Pure and jittable (no input checks), so it
    vmaps over stacked models. ``reference`` may be None for "thesis". The emissions of every
    keyframe are evaluated at once; the recurrence (``monitor.steps``) is scanned over time.
    """
    step = step_function(model, reference, feature_set)
    log_likes = emission_log_likes(model, demos.x)  # (R, T, K)
    negative = negative_log_likes(reference, demos.x)
    start = monitoring_steps.init_carry(model, reference)
    width = len(feature_names(feature_set, model.num_features))

    def one(x, ll, nll, valid):
        def body(state, inputs):
            carry, last = state
            x_t, ll_t, nll_t, valid_t = inputs
            new, f, _ = step(carry, x_t, ll_t, nll_t)
            keep = lambda a, b: jnp.where(valid_t, a, b)  # noqa: E731 (padding changes nothing)
            carry = jax.tree_util.tree_map(keep, new, carry)
            f = keep(f, last)
            return (carry, f), f

        _, rows = jax.lax.scan(body, (start, jnp.zeros(width, ll.dtype)), (x, ll, nll, valid))
        return rows

    return jax.vmap(one)(demos.x, log_likes, negative, demos.mask)


@partial(jax.jit, static_argnames="feature_set")
def features_of(model: HMM, reference: Reference | None, demos: Demos, feature_set: str = "thesis") -> Array:
    """The features of each whole demo. Demos (R, T_max, D) -> (R, F); pure and jittable."""
    prefix = prefix_features_of(model, reference, demos, feature_set)
    return jnp.take_along_axis(prefix, (demos.lengths - 1)[:, None, None], axis=1)[:, 0]


def bucketed_features(model: HMM, reference, demos, feature_set: str) -> Array:
    """features_of through ``model.hmm.score_batched`` (checked, padded to bucket shapes, cut back). -> (R, F)."""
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
