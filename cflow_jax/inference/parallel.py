"""Parallel-in-time HMM inference: the forward filter, the smoother and Viterbi as associative scans.

The same functions, inputs and outputs as ``inference.forward``, ``inference.smoother`` and
``inference.viterbi`` (one sequence: ``(K,)``, ``(K, K)``, ``(T, K)`` log-likelihoods and a
length; batch with ``jax.vmap``), equal to them up to rounding, computed with
``lax.associative_scan`` in O(log T) sequential depth instead of T steps (Hassan, Särkkä and
García-Fernández 2021, "Temporal parallelization of inference in hidden Markov models").

The scan's element for step t is the step as a ``(K, K)`` conditional
``p(s_t = k | s_{t-1} = j, x_t)`` (rows summing to one) with a log evidence
``log p(x_t | s_{t-1} = j)`` per row, known up to a constant (its maximum is kept at zero,
so that long spans do not lose precision to large sums). Two elements combine into the
span they cover: a ``(K, K)`` matrix product plus ``K^2`` exponentials, where the
sequential pass needs a ``(K,)`` by ``(K, K)`` product per step. The scan does about
``2 T`` combines, so it does ``O(T K^3)`` work against ``O(T K^2)``: ~2K times the work in
exchange for ``log2 T`` depth. It pays where the steps can run side by side (an
accelerator); on a CPU the sequential pass was faster at every size measured, 100 to
100,000 steps, K = 3 and 9, and compiles in a fraction of the time (the scan's levels are
unrolled into the program): docs/inference_speed.md.

Each row is rescaled by the largest evidence *reachable from it* before exponentiating, so
a state is dropped only where its mass relative to its own row's best falls below the
dtype's smallest number, as in the sequential pass. Padded steps (``t >= length``) are
identity elements and change nothing. Viterbi is the same scan in the max-plus semiring
(no exponentials), with the backtracking done as a second scan that composes the
per-step back-pointer maps (exact integer work). Its path equals the sequential one
wherever the best path is unique beyond rounding.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from cflow_jax.inference.sequential import (
    ForwardResult,
    Posteriors,
    _as_arrays,
    _log_normalize,
    _safe_log,
    _step_mask,
    transition_counts,
)

Array = jax.Array


def _finite_or_zero(v: Array) -> Array:
    return jnp.where(jnp.isfinite(v), v, 0.0)


def _shift_to_zero(log_v: Array) -> Array:
    """log_v (..., K) minus its maximum over the last axis (unchanged where all -inf)."""
    return log_v - _finite_or_zero(jnp.max(log_v, axis=-1, keepdims=True))


class Span(NamedTuple):
    """The steps (a, b] of a sequence as one scan element (leading axes: any batch).

    probs: (..., K, K) p(s_b = k | s_a = j, x_{a+1:b}) at [j, k]; rows sum to one, or are
        zero where the span is impossible from state j.
    log_evidence: (..., K) log p(x_{a+1:b} | s_a = j) minus a constant; maximum 0.
    """

    probs: Array
    log_evidence: Array


def _combine(earlier: Span, later: Span) -> Span:
    """The span (a, c] from (a, b] and (b, c]."""
    reachable = earlier.probs > 0
    scores = jnp.where(reachable, later.log_evidence[..., None, :], -jnp.inf)  # (..., K, K)
    shift = _finite_or_zero(jnp.max(scores, axis=-1))  # the best evidence reachable from each row
    weights = earlier.probs * jnp.exp(scores - shift[..., None])
    norm = jnp.sum(weights, axis=-1)
    probs = (weights @ later.probs) / jnp.where(norm > 0, norm, 1.0)[..., None]
    return Span(probs, _shift_to_zero(earlier.log_evidence + _safe_log(norm) + shift))


def _combine_reversed(later: Span, earlier: Span) -> Span:
    # lax.associative_scan(..., reverse=True) passes the later element first.
    return _combine(earlier, later)


def _spans(log_initial, log_transition, log_likes, valid) -> Span:
    """(T, K, K) elements: step 0 as the initial distribution in every row, steps t >= 1 as
    the transition conditioned on x_t, identity past the length."""
    num_states = log_likes.shape[1]
    first, _ = _log_normalize(log_initial + log_likes[0])
    joint = log_transition[None] + log_likes[1:, None, :]  # (T - 1, K, K) log p(s_t = k, x_t | s_{t-1} = j)
    row_max = _finite_or_zero(jnp.max(joint, axis=-1, keepdims=True))
    weights = jnp.exp(joint - row_max)
    norm = jnp.sum(weights, axis=-1)
    probs = weights / jnp.where(norm > 0, norm, 1.0)[..., None]
    log_evidence = _shift_to_zero(_safe_log(norm) + row_max[..., 0])
    eye = jnp.eye(num_states, dtype=log_likes.dtype)
    probs = jnp.where(valid[1:, None, None], probs, eye)
    log_evidence = jnp.where(valid[1:, None], log_evidence, 0.0)
    probs = jnp.concatenate([jnp.broadcast_to(first, (1, num_states, num_states)), probs])
    log_evidence = jnp.concatenate([jnp.zeros((1, num_states), log_likes.dtype), log_evidence])
    return Span(probs, log_evidence)


def _filter(log_initial, log_transition, log_likes, length):
    log_initial, log_transition, log_likes = _as_arrays(log_initial, log_transition, log_likes)
    valid = _step_mask(length, log_likes.shape[0])
    spans = _spans(log_initial, log_transition, log_likes, valid)
    filtered = lax.associative_scan(_combine, spans).probs[:, 0, :]  # every row of a prefix is the same
    filtered = jnp.where(valid[:, None], filtered, filtered[length - 1])
    # log p(x_t | x_{1:t-1}) from the filtered distribution of t - 1, every step at once.
    transition = jnp.exp(log_transition)
    _, c0 = _log_normalize(log_initial + log_likes[0])
    _, cs = jax.vmap(_log_normalize)(_safe_log(filtered[:-1] @ transition) + log_likes[1:])
    log_normalizers = jnp.concatenate([c0[None], jnp.where(valid[1:], cs, 0.0)])
    return ForwardResult(jnp.sum(log_normalizers), filtered, log_normalizers), spans, valid


def forward(log_initial: Array, log_transition: Array, log_likes: Array, length: Array) -> ForwardResult:
    """Forward filter as an associative scan. Shapes: (K,), (K, K), (T, K), () -> ForwardResult
    (as ``inference.forward``)."""
    return _filter(log_initial, log_transition, log_likes, length)[0]


def log_marginal(log_initial: Array, log_transition: Array, log_likes: Array, length: Array) -> Array:
    """log p(x_{1:length}) by the parallel filter. Shapes: (K,), (K, K), (T, K), () -> ()."""
    return forward(log_initial, log_transition, log_likes, length).log_marginal


def smoother(log_initial: Array, log_transition: Array, log_likes: Array, length: Array) -> Posteriors:
    """Forward-backward as two associative scans. Shapes: (K,), (K, K), (T, K), () -> Posteriors
    (as ``inference.smoother``).

    The backward messages are the suffix spans' evidences: log beta_t(j) =
    log p(x_{t+1:L} | s_t = j) up to a constant is the log evidence of the span (t, T],
    so smoothed_t is filtered_t * beta_t, normalised in log space.
    """
    log_initial, log_transition, log_likes = _as_arrays(log_initial, log_transition, log_likes)
    fwd, spans, valid = _filter(log_initial, log_transition, log_likes, length)
    suffixes = lax.associative_scan(_combine_reversed, Span(spans.probs[1:], spans.log_evidence[1:]), reverse=True)
    log_beta = jnp.concatenate([suffixes.log_evidence, jnp.zeros((1,) + suffixes.log_evidence.shape[1:], spans.log_evidence.dtype)])
    smoothed, _ = jax.vmap(_log_normalize)(_safe_log(fwd.filtered) + log_beta)
    smoothed = jnp.where(valid[:, None], smoothed, 0.0)
    counts = transition_counts(jnp.exp(log_transition), fwd.filtered, smoothed)
    return Posteriors(fwd.log_marginal, smoothed, counts, fwd.filtered)


def _max_plus(earlier: Array, later: Array) -> Array:
    """max_j earlier[..., i, j] + later[..., j, k], shifted to maximum 0."""
    out = jnp.max(earlier[..., :, :, None] + later[..., None, :, :], axis=-2)
    return out - _finite_or_zero(jnp.max(out, axis=(-2, -1), keepdims=True))


def _compose_reversed(later: Array, earlier: Array) -> Array:
    """(earlier o later)[k] = earlier[later[k]] for index maps (..., K).

    A select over the K candidates rather than a gather, whose index arrays XLA folds as
    constants (compilation time growing with T)."""
    picks = later[..., :, None] == jnp.arange(later.shape[-1], dtype=later.dtype)
    return jnp.sum(jnp.where(picks, earlier[..., None, :], 0), axis=-1, dtype=earlier.dtype)


def viterbi(log_initial: Array, log_transition: Array, log_likes: Array, length: Array) -> Array:
    """Most likely state path by associative scans. Shapes: (K,), (K, K), (T, K), () -> (T,)
    int32, -1 past the length (as ``inference.viterbi``)."""
    log_initial, log_transition, log_likes = _as_arrays(log_initial, log_transition, log_likes)
    num_steps, num_states = log_likes.shape
    valid = _step_mask(length, num_steps)
    steps = log_transition[None] + log_likes[1:, None, :]  # (T - 1, K, K)
    identity = jnp.where(jnp.eye(num_states, dtype=bool), 0.0, -jnp.inf).astype(log_likes.dtype)
    steps = jnp.where(valid[1:, None, None], steps, identity)
    first = jnp.broadcast_to(log_initial + log_likes[0], (1, num_states, num_states))
    # delta_t(k) = max over paths ending in k of the log joint, up to a constant per t.
    delta = lax.associative_scan(_max_plus, jnp.concatenate([first, steps]))[:, 0, :]
    scores = delta[:-1, :, None] + log_transition[None]  # (T - 1, K, K): from state j at t - 1 to k at t
    pointers = jnp.argmax(scores, axis=1).astype(jnp.int32)  # (T - 1, K) the best j for each k
    stay = jnp.broadcast_to(jnp.arange(num_states, dtype=jnp.int32), pointers.shape)
    pointers = jnp.where(valid[1:, None], pointers, stay)  # past the length the path stays put
    # back[t][k]: the state at t on the best path that is in state k at T - 1.
    back = lax.associative_scan(_compose_reversed, pointers, reverse=True)
    last_state = jnp.argmax(delta[length - 1]).astype(jnp.int32)
    path = jnp.concatenate([back[:, last_state], last_state[None]])
    return jnp.where(valid, path, -1)
