"""Exact HMM inference in log space on a ``(T, K)`` log-likelihood array.

Every function here sees a single sequence: ``log_likes`` of shape ``(T, K)`` with
``log_likes[t, k] = log p(x_t | s_t = k)``, a scalar ``length`` (steps ``t >= length``
are padding and change nothing), ``log_initial`` ``(K,)`` and ``log_transition``
``(K, K)`` with ``log_transition[j, k] = log p(s_{t+1} = k | s_t = j)``. Batch with
``jax.vmap``. Nothing here knows about emissions.

Masked (inactive) states carry ``-inf`` initial and incoming-transition
log-probabilities (and may carry ``-inf`` log-likelihoods); no function returns NaN
for them, and neither do their gradients.

Numerics: the forward pass keeps the filtered distribution ``p(s_t | x_{1:t})`` as
probabilities that sum to one and multiplies by the transition matrix (a ``(K, K)``
matrix-vector product, no ``K^2`` exponentials); the emission term enters in log space
and is normalised with a log-sum-exp, so log-likelihoods of magnitude 1e4 and
sequences of 100,000 steps are handled exactly. The backward pass does the same with
a per-step maximum.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

Array = jax.Array


def _safe_log(p: Array) -> Array:
    """log(p) with log(0) = -inf and a zero (not NaN) gradient at p = 0."""
    positive = p > 0
    return jnp.where(positive, jnp.log(jnp.where(positive, p, 1.0)), -jnp.inf)


def _log_normalize(log_v: Array) -> tuple[Array, Array]:
    """Returns (probabilities summing to one, log normaliser) for a log vector."""
    m = jnp.max(log_v)
    m = jnp.where(jnp.isfinite(m), m, 0.0)
    w = jnp.exp(log_v - m)
    total = jnp.sum(w)
    return w / total, jnp.log(total) + m


def _as_arrays(*arrays):
    dtype = jnp.result_type(*arrays)
    return tuple(jnp.asarray(a, dtype) for a in arrays)


def _step_mask(length: Array, num_steps: int) -> Array:
    return jnp.arange(num_steps) < length


class ForwardResult(NamedTuple):
    """Forward (filtering) pass of one sequence.

    log_marginal: () log p(x_{1:length}).
    filtered: (T, K) p(s_t | x_{1:t}); rows past the length repeat the last valid row.
    log_normalizers: (T,) log p(x_t | x_{1:t-1}); zero past the length.
    """

    log_marginal: Array
    filtered: Array
    log_normalizers: Array


def forward(log_initial: Array, log_transition: Array, log_likes: Array, length: Array) -> ForwardResult:
    """Forward filter. Shapes: (K,), (K, K), (T, K), () -> ForwardResult."""
    log_initial, log_transition, log_likes = _as_arrays(log_initial, log_transition, log_likes)
    num_steps = log_likes.shape[0]
    transition = jnp.exp(log_transition)
    valid = _step_mask(length, num_steps)

    first, c0 = _log_normalize(log_initial + log_likes[0])

    def step(filtered_prev, inputs):
        log_like_t, valid_t = inputs
        predicted = filtered_prev @ transition
        filtered_t, c_t = _log_normalize(_safe_log(predicted) + log_like_t)
        filtered_t = jnp.where(valid_t, filtered_t, filtered_prev)
        c_t = jnp.where(valid_t, c_t, 0.0)
        return filtered_t, (filtered_t, c_t)

    _, (rest, cs) = lax.scan(step, first, (log_likes[1:], valid[1:]))
    filtered = jnp.concatenate([first[None], rest], axis=0)
    log_normalizers = jnp.concatenate([c0[None], cs])
    return ForwardResult(jnp.sum(log_normalizers), filtered, log_normalizers)


class LogForwardResult(NamedTuple):
    """Forward pass of one sequence with every distribution kept in log space.

    log_marginal: () log p(x_{1:length}).
    log_predicted: (T, K) log p(s_t | x_{1:t-1}) (row 0: log_initial).
    log_filtered: (T, K) log p(s_t | x_{1:t}).
    log_normalizers: (T,) log p(x_t | x_{1:t-1}), the predictive log-likelihood; zero past the length.
    Rows past the length repeat the last valid row.
    """

    log_marginal: Array
    log_predicted: Array
    log_filtered: Array
    log_normalizers: Array


def log_filter_step(log_predicted: Array, log_like: Array) -> tuple[Array, Array]:
    """One log-space filter update. (K,) log p(s_t | x_{1:t-1}), (K,) log p(x_t | s_t) ->
    ((K,) log p(s_t | x_{1:t}), () log p(x_t | x_{1:t-1})); an impossible keyframe (normaliser
    -inf) leaves the vector unnormalised instead of NaN."""
    v = log_predicted + log_like
    c = jax.nn.logsumexp(v)
    return v - jnp.where(jnp.isfinite(c), c, 0.0), c


def log_predict_step(log_filtered: Array, log_transition: Array) -> Array:
    """(K,) log p(s_t | x_{1:t}), (K, K) log transition -> (K,) log p(s_{t+1} | x_{1:t})."""
    return jax.nn.logsumexp(log_filtered[:, None] + log_transition, axis=0)


def log_forward(log_initial: Array, log_transition: Array, log_likes: Array, length: Array) -> LogForwardResult:
    """Forward filter in log space. Shapes: (K,), (K, K), (T, K), () -> LogForwardResult.

    ``forward`` keeps probabilities, so a state's filtered mass below the dtype's smallest
    number is 0 there (float32: below about e^-103). Here the recursion is a log-sum-exp
    over the previous state (K^2 exponentials per step), so log p(s_t = k | x_{1:t}) stays
    exact down to any magnitude: what the log terminal probability of a monitor needs.
    """
    log_initial, log_transition, log_likes = _as_arrays(log_initial, log_transition, log_likes)
    num_steps = log_likes.shape[0]
    valid = _step_mask(length, num_steps)

    first, c0 = log_filter_step(log_initial, log_likes[0])

    def step(carry, inputs):
        log_pred_prev, log_filtered_prev = carry
        log_like_t, valid_t = inputs
        log_pred = log_predict_step(log_filtered_prev, log_transition)
        log_filtered_t, c_t = log_filter_step(log_pred, log_like_t)
        log_pred = jnp.where(valid_t, log_pred, log_pred_prev)
        log_filtered_t = jnp.where(valid_t, log_filtered_t, log_filtered_prev)
        c_t = jnp.where(valid_t, c_t, 0.0)
        return (log_pred, log_filtered_t), (log_pred, log_filtered_t, c_t)

    _, (preds, rest, cs) = lax.scan(step, (log_initial, first), (log_likes[1:], valid[1:]))
    log_predicted = jnp.concatenate([log_initial[None], preds], axis=0)
    log_filtered = jnp.concatenate([first[None], rest], axis=0)
    log_normalizers = jnp.concatenate([c0[None], cs])
    return LogForwardResult(jnp.sum(log_normalizers), log_predicted, log_filtered, log_normalizers)


def log_marginal(log_initial: Array, log_transition: Array, log_likes: Array, length: Array) -> Array:
    """log p(x_{1:length}). Shapes: (K,), (K, K), (T, K), () -> ()."""
    return forward(log_initial, log_transition, log_likes, length).log_marginal


def backward(log_transition: Array, log_likes: Array, log_normalizers: Array, length: Array) -> Array:
    """Scaled backward messages, in log space.

    Returns (T, K) log beta_hat_t(k) = log p(x_{t+1:L} | s_t = k) - log p(x_{t+1:L} | x_{1:t}),
    so that p(s_t = k | x) = filtered_t(k) * exp(log beta_hat_t(k)). Zero at and past the
    last valid step.
    """
    log_transition, log_likes, log_normalizers = _as_arrays(log_transition, log_likes, log_normalizers)
    num_steps = log_likes.shape[0]
    transition = jnp.exp(log_transition)
    # next_valid[t] says whether step t + 1 is a real observation.
    next_valid = _step_mask(length, num_steps)[1:]

    def step(log_beta_next, inputs):
        log_like_next, c_next, valid_next = inputs
        v = log_like_next + log_beta_next
        m = jnp.max(v)
        m = jnp.where(jnp.isfinite(m), m, 0.0)
        log_beta = _safe_log(transition @ jnp.exp(v - m)) + m - c_next
        log_beta = jnp.where(valid_next, log_beta, 0.0)
        return log_beta, log_beta

    last = jnp.zeros(log_likes.shape[1], log_likes.dtype)
    _, rest = lax.scan(step, last, (log_likes[1:], log_normalizers[1:], next_valid), reverse=True)
    return jnp.concatenate([rest, last[None]], axis=0)


class Posteriors(NamedTuple):
    """Smoothed posteriors of one sequence.

    log_marginal: () log p(x_{1:length}).
    smoothed: (T, K) p(s_t = k | x); zero rows past the length.
    transition_counts: (K, K) sum_t p(s_t = j, s_{t+1} = k | x) over valid t.
    filtered: (T, K) p(s_t = k | x_{1:t}).
    """

    log_marginal: Array
    smoothed: Array
    transition_counts: Array
    filtered: Array


def smoother(log_initial: Array, log_transition: Array, log_likes: Array, length: Array) -> Posteriors:
    """Forward-backward. Shapes: (K,), (K, K), (T, K), () -> Posteriors.

    The backward pass works on the smoothed distributions themselves (the
    Rauch-Tung-Striebel form of the HMM smoother):
    ``gamma_t = filtered_t * (A @ (gamma_{t+1} / predicted_{t+1}))`` with
    ``predicted_{t+1} = filtered_t @ A``, renormalised at every step. It needs only the
    forward pass's probabilities, no exponential or logarithm per step, so it is exactly
    as stable as the forward pass (the emission magnitudes never enter it). The
    expected transition counts are one matrix product over time,
    ``A * (filtered[:-1]^T @ (gamma / predicted)[1:])``: every term of it is a
    ``p(s_t = j, s_{t+1} = k | x) <= 1``, so nothing overflows.
    """
    log_initial, log_transition, log_likes = _as_arrays(log_initial, log_transition, log_likes)
    num_steps = log_likes.shape[0]
    fwd = forward(log_initial, log_transition, log_likes, length)
    transition = jnp.exp(log_transition)
    valid = _step_mask(length, num_steps)
    filtered = fwd.filtered
    predicted = filtered[:-1] @ transition  # (T - 1, K) p(s_{t+1} | x_{1:t})
    reached = predicted > 0  # a state the filter cannot reach has zero filtered and smoothed mass

    def step(gamma_next, inputs):
        filtered_t, predicted_next, reached_next, valid_t, valid_next = inputs
        gamma = filtered_t * (transition @ _ratio(gamma_next, predicted_next, reached_next))
        gamma = gamma / jnp.where(valid_next, jnp.sum(gamma), 1.0)
        # At the last valid step the smoothed distribution is the filtered one; zero past it.
        gamma = jnp.where(valid_next, gamma, jnp.where(valid_t, filtered_t, 0.0))
        return gamma, gamma

    last = jnp.where(valid[-1], filtered[-1], 0.0)
    _, rest = lax.scan(step, last, (filtered[:-1], predicted, reached, valid[:-1], valid[1:]), reverse=True)
    smoothed = jnp.concatenate([rest, last[None]], axis=0)
    return Posteriors(fwd.log_marginal, smoothed, transition_counts(transition, filtered, smoothed), filtered)


def _ratio(gamma_next: Array, predicted_next: Array, reached_next: Array) -> Array:
    return jnp.where(reached_next, gamma_next / jnp.where(reached_next, predicted_next, 1.0), 0.0)


def transition_counts(transition: Array, filtered: Array, smoothed: Array) -> Array:
    """sum_t p(s_t = j, s_{t+1} = k | x) over valid t from the filtered and smoothed distributions.

    Shapes: (K, K) probabilities, (T, K), (T, K) with zero smoothed rows past the length -> (K, K).
    sum_t xi_t(j, k) = A_jk sum_t filtered_t(j) gamma_{t+1}(k) / predicted_{t+1}(k): one matrix
    product over time, every term a probability (nothing overflows).
    """
    predicted = filtered[:-1] @ transition
    return transition * (filtered[:-1].T @ _ratio(smoothed[1:], predicted, predicted > 0))


def viterbi(log_initial: Array, log_transition: Array, log_likes: Array, length: Array) -> Array:
    """Most likely state path. Shapes: (K,), (K, K), (T, K), () -> (T,) int32, -1 past the length."""
    log_initial, log_transition, log_likes = _as_arrays(log_initial, log_transition, log_likes)
    num_steps = log_likes.shape[0]
    valid = _step_mask(length, num_steps)
    delta0 = log_initial + log_likes[0]

    def step(delta_prev, inputs):
        log_like_t, valid_t = inputs
        scores = delta_prev[:, None] + log_transition
        best_prev = jnp.argmax(scores, axis=0).astype(jnp.int32)
        delta_t = jnp.max(scores, axis=0) + log_like_t
        # Shifted to maximum 0: the path scores grow with t, and in float32 their rounding at
        # 1e8 (T = 1e5 steps of magnitude 1e3) would exceed the differences between paths.
        delta_t = delta_t - jnp.where(jnp.isfinite(jnp.max(delta_t)), jnp.max(delta_t), 0.0)
        delta_t = jnp.where(valid_t, delta_t, delta_prev)
        return delta_t, best_prev

    delta_last, back_pointers = lax.scan(step, delta0, (log_likes[1:], valid[1:]))
    last_state = jnp.argmax(delta_last).astype(jnp.int32)

    def trace(state_next, inputs):
        pointers_next, t = inputs  # pointers from step t + 1 back to step t
        # Past the length the path is not followed: keep the last state until t + 1 < length.
        state_t = jnp.where(t + 1 < length, pointers_next[state_next], state_next)
        return state_t, state_t

    _, states = lax.scan(trace, last_state, (back_pointers, jnp.arange(num_steps - 1)), reverse=True)
    path = jnp.concatenate([states, last_state[None]])
    return jnp.where(valid, path, -1)


def sample_posterior(key: Array, log_initial: Array, log_transition: Array, log_likes: Array, length: Array) -> Array:
    """One state path drawn from p(s_{1:T} | x) by forward filtering, backward sampling.

    Shapes: key, (K,), (K, K), (T, K), () -> (T,) int32, -1 past the length.
    """
    log_initial, log_transition, log_likes = _as_arrays(log_initial, log_transition, log_likes)
    num_steps = log_likes.shape[0]
    valid = _step_mask(length, num_steps)
    fwd = forward(log_initial, log_transition, log_likes, length)
    log_filtered = _safe_log(fwd.filtered)
    keys = jax.random.split(key, num_steps)
    last_index = length - 1
    last_state = jax.random.categorical(keys[-1], log_filtered[last_index]).astype(jnp.int32)

    def step(state_next, inputs):
        log_filtered_t, key_t, t = inputs
        draw = jax.random.categorical(key_t, log_filtered_t + log_transition[:, state_next]).astype(jnp.int32)
        state_t = jnp.where(t < last_index, draw, state_next)
        return state_t, state_t

    _, states = lax.scan(step, last_state, (log_filtered[:-1], keys[:-1], jnp.arange(num_steps - 1)), reverse=True)
    path = jnp.concatenate([states, last_state[None]])
    return jnp.where(valid, path, -1)
