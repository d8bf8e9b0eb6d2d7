"""Monitoring features as a recurrence over keyframes: one step per keyframe, offline and streamed.

Every monitoring feature of a prefix x_{1:t} is a function of a small state carried from
keyframe to keyframe: the forward filter of the goal model (and of the negative model, when
the feature set contrasts the two), running sums, minima and the CUSUM of the log-likelihood
ratio. ``feature_step`` advances that state by one keyframe and returns the features of the
prefix that ends there. ``cflow_jax.monitor.features.prefix_features_of`` scans it over
whole demos (emissions evaluated for all keyframes at once); a stream
(``cflow_jax.monitor.stream``) calls it once per keyframe as the robot moves. Both run the
same arithmetic, so a streamed execution's features equal the offline ones.

The forward step is the one of ``inference.log_forward`` (``log_filter_step`` and
``log_predict_step``: a log-sum-exp over the previous state, so the log terminal probability
stays exact in float32 down to any magnitude).

Columns (names of ``monitor.features.FEATURE_SETS``), with c_t = log p(x_t | x_{1:t-1})
the predictive log-likelihood under the goal model and c'_t the same under the negative model:

    log_likelihood_per_keyframe         mean_t c_t
    log_terminal_probability            log sum_k p(s_t = k | x_{1:t}) end_k
    min_predictive_log_likelihood       min_t c_t
    last_predictive_log_likelihood      c_t of the last keyframe
    progress_deviation                  min_t z_t, z_t = (c_t - E_t) / S_t aligned to the belief
                                        p(s_t | x_{1:t-1}) (Park et al., ICRA 2016)
    worst_stretch_deviation             min_t (z_{t-1} + z_t) / 2, the worst two keyframes in a row
                                        (z_1 alone for the first): a stretch off the path, where
                                        one unlucky keyframe is not
    goal_log_likelihood(_d)             the goal Gaussian of the last keyframe (and its marginals)
    goal_model_log_likelihood           log sum_k w_k p(x_t | k), w = the normalised end
                                        probabilities: the goal under the model's OWN emission
                                        (a C-FlowHMM scores the goal with its flow)
    log_likelihood_ratio_per_keyframe   mean_t (c_t - c'_t): the whole execution's
                                        log p(x | goal model) - log p(x | negative model) per keyframe
    min_log_likelihood_ratio            min_t (c_t - c'_t), the keyframe most like a failure
    log_likelihood_ratio_cusum          -max_t G_t, G_t = max(0, G_{t-1} + c'_t - c_t): the
                                        sequential test's (CUSUM's) evidence for a failure
                                        at its highest, negated so that higher = more like success
    dtw_to_successes, dtw_to_failures,  time-warped distances to the training executions
    dtw_open_end                        (``monitor.dtw``: one row of the DTW recursion per
                                        reference and keyframe)
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from cflow_jax.inference.sequential import log_filter_step, log_predict_step
from cflow_jax.monitor.dtw import bank_columns, bank_start, bank_step

Array = jax.Array

__all__ = ["FeatureCarry", "NegativeCarry", "feature_step", "init_carry", "step_columns"]


@struct.dataclass
class NegativeCarry:
    """The negative model's share of the state: its forward filter and the ratio's running values."""

    log_predicted: Array  # (K',) log p(s'_t | x_{1:t-1}) under the negative model
    sum_ratio: Array  # () sum of c_t - c'_t
    min_ratio: Array  # ()
    cusum: Array  # () G_t
    max_cusum: Array  # ()


@struct.dataclass
class FeatureCarry:
    """What the features of the next prefix need from the keyframes seen so far (leaves are scalars
    or (K,) vectors; batch with vmap).

    log_predicted: (K,) log p(s_t | x_{1:t-1}) of the keyframe to come (log_initial at first).
    count: () keyframes seen. sum_c, min_c: () running sum and minimum of c_t.
    min_z, last_z, min_stretch: () the progress deviation's running minimum, last value and
        the worst two-keyframe stretch. negative: NegativeCarry or None. dtw_successes,
        dtw_failures: (P, T + 1) the DTW rows against the reference successes / failures, or None.
    """

    log_predicted: Array
    count: Array
    sum_c: Array
    min_c: Array
    min_z: Array
    last_z: Array
    min_stretch: Array
    negative: Any = None
    dtw_successes: Any = None
    dtw_failures: Any = None


def init_carry(model, reference) -> FeatureCarry:
    """The state before the first keyframe, for the goal model ``model`` and its Reference (or None)."""
    dtype = model.log_initial.dtype
    zero = jnp.zeros((), dtype)
    inf = jnp.asarray(jnp.inf, dtype)
    negative = None
    if reference is not None and getattr(reference, "negative", None) is not None:
        negative = NegativeCarry(log_predicted=reference.negative.log_initial, sum_ratio=zero, min_ratio=inf, cusum=zero, max_cusum=zero)
    banks = [None if reference is None else getattr(reference, name, None) for name in ("successes", "failures")]
    rows = [None if b is None else bank_start(b) for b in banks]
    return FeatureCarry(log_predicted=model.log_initial, count=zero, sum_c=zero, min_c=inf, min_z=inf, last_z=zero,
                        min_stretch=inf, negative=negative, dtw_successes=rows[0], dtw_failures=rows[1])


def step_columns(model, reference, carry: FeatureCarry, x: Array, log_like: Array, negative_log_like) -> tuple[FeatureCarry, dict, Array]:
    """One keyframe. x: (D,) in data units; log_like: (K,) log p(x | k) under ``model``;
    negative_log_like: (K',) under the negative model, or None.

    Returns (the next carry, {column name: value} for every column this reference allows,
    (K,) the filtered belief log p(s_t | x_{1:t})). Goal columns are left to the caller (they
    need only x)."""
    log_filtered, c = log_filter_step(carry.log_predicted, log_like)
    count = carry.count + 1
    columns = {
        "log_likelihood_per_keyframe": (carry.sum_c + c) / count,
        "log_terminal_probability": jax.nn.logsumexp(log_filtered + model.log_end),
        "min_predictive_log_likelihood": jnp.minimum(carry.min_c, c),
        "last_predictive_log_likelihood": c,
        "goal_model_log_likelihood": jax.nn.logsumexp(log_like + model.log_end - jax.nn.logsumexp(model.log_end)),
    }
    min_z, last_z, min_stretch = carry.min_z, carry.last_z, carry.min_stretch
    if reference is not None and reference.progress is not None:
        belief = jnp.exp(carry.log_predicted)  # before x_t: a keyframe off the path cannot move the belief that judges it
        z = (c - belief @ reference.progress.mean) / jnp.sqrt(belief @ reference.progress.spread**2)
        stretch = jnp.where(carry.count > 0, 0.5 * (carry.last_z + z), z)
        min_z, last_z, min_stretch = jnp.minimum(min_z, z), z, jnp.minimum(min_stretch, stretch)
        columns["progress_deviation"] = min_z
        columns["worst_stretch_deviation"] = min_stretch
    negative = carry.negative
    if negative is not None:
        neg_filtered, c_neg = log_filter_step(negative.log_predicted, negative_log_like)
        ratio = c - c_neg
        cusum = jnp.maximum(0.0, negative.cusum - ratio)
        negative = NegativeCarry(
            log_predicted=log_predict_step(neg_filtered, reference.negative.log_transition),
            sum_ratio=negative.sum_ratio + ratio,
            min_ratio=jnp.minimum(negative.min_ratio, ratio),
            cusum=cusum,
            max_cusum=jnp.maximum(negative.max_cusum, cusum),
        )
        columns["log_likelihood_ratio_per_keyframe"] = negative.sum_ratio / count
        columns["min_log_likelihood_ratio"] = negative.min_ratio
        columns["log_likelihood_ratio_cusum"] = -negative.max_cusum
    dtw_successes, dtw_failures = carry.dtw_successes, carry.dtw_failures
    if dtw_successes is not None:
        dtw_successes = bank_step(reference.successes, dtw_successes, x)
    if dtw_failures is not None:
        dtw_failures = bank_step(reference.failures, dtw_failures, x)
    if dtw_successes is not None or dtw_failures is not None:
        columns.update(bank_columns(reference.successes if dtw_successes is not None else None,
                                    reference.failures if dtw_failures is not None else None, dtw_successes, dtw_failures))
    new = FeatureCarry(
        log_predicted=log_predict_step(log_filtered, model.log_transition), count=count, sum_c=carry.sum_c + c,
        min_c=columns["min_predictive_log_likelihood"], min_z=min_z, last_z=last_z, min_stretch=min_stretch, negative=negative,
        dtw_successes=dtw_successes, dtw_failures=dtw_failures,
    )
    return new, columns, log_filtered


def feature_step(model, reference, names: tuple, goal_columns, carry: FeatureCarry, x: Array, log_like: Array,
                 negative_log_like=None) -> tuple[FeatureCarry, Array, Array]:
    """``step_columns`` with the columns of ``names`` stacked: -> (carry, (F,) features, (K,) log belief).

    goal_columns: x (D,) -> {column name: value} of the goal Gaussian's columns (or None)."""
    carry, columns, log_filtered = step_columns(model, reference, carry, x, log_like, negative_log_like)
    if goal_columns is not None:
        columns.update(goal_columns(x))
    missing = [n for n in names if n not in columns]
    if missing:
        raise ValueError(f"the reference lacks what columns {missing} need (a progress model, goal Gaussian or negative model)")
    return carry, jnp.stack([columns[n] for n in names]), log_filtered
