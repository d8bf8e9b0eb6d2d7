"""The two halves of one EM iteration, for every model kind.

E-step: forward-backward on the emission log-likelihoods (``inference.smoother``, or
``inference.parallel.smoother`` with ``config.inference="parallel"``), giving
the expected sufficient statistics; its posteriors are constants to the M-step. M-step:
initial, transition and end probabilities in closed form (with a Dirichlet pseudo-count),
the emission handed to its family's own ``m_step``. Pure and jittable.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from cflow_jax import inference
from cflow_jax.emissions import family_of
from cflow_jax.emissions.base import HMMConfig
from cflow_jax.inference import parallel as parallel_inference
from cflow_jax.model.hmm import HMM

Array = jax.Array

FREEZABLE = ("initial", "transition", "end", "emission")


class Statistics(NamedTuple):
    """Expected sufficient statistics of a batch.

    mean_log_likelihood: () mean per-demo log p(x) (standardised units).
    smoothed: (R, T, K) p(s_t | x), zero on padding.
    transition_counts: (K, K) summed over demos and time.
    """

    mean_log_likelihood: Array
    smoothed: Array
    transition_counts: Array


def e_step(model: HMM, z: Array, lengths: Array, seq_weights: Array | None = None) -> Statistics:
    """Posteriors of standardised data z (R, T, D).

    seq_weights: optional (R,) weight of each sequence in the statistics (0 leaves a
    sequence out, as if it were not in the batch: how folds share one padded batch)."""
    family = family_of(model.config)
    log_likes = family.log_prob(model.config, model.emission, z)
    log_likes = jnp.where(model.state_mask, log_likes, -jnp.inf)
    smoother = parallel_inference.smoother if model.config.inference == "parallel" else inference.smoother
    posts = jax.vmap(smoother, in_axes=(None, None, 0, 0))(model.log_initial, model.log_transition, log_likes, lengths)
    if seq_weights is None:
        return Statistics(jnp.mean(posts.log_marginal), posts.smoothed, jnp.sum(posts.transition_counts, axis=0))
    w = seq_weights.astype(z.dtype)
    mean_ll = jnp.sum(jnp.where(w > 0, w * posts.log_marginal, 0.0)) / jnp.maximum(jnp.sum(w), 1e-12)
    return Statistics(mean_ll, posts.smoothed * w[:, None, None], jnp.einsum("r,rjk->jk", w, posts.transition_counts))


def _normalized_log(counts: Array, allowed: Array) -> Array:
    """log of counts normalised along the last axis, -inf where not allowed."""
    counts = jnp.where(allowed, counts, 0.0)
    total = jnp.sum(counts, axis=-1, keepdims=True)
    probs = counts / jnp.where(total > 0, total, 1.0)
    return inference._safe_log(probs)


def closed_form_probabilities(config: HMMConfig, stats: Statistics, lengths: Array, state_mask: Array):
    """Initial, transition and end log-probabilities from expected counts (+ pseudo-count)."""
    c = config.pseudo_count
    first = stats.smoothed[:, 0].sum(0)
    last = jnp.take_along_axis(stats.smoothed, (lengths - 1)[:, None, None], axis=1)[:, 0].sum(0)
    pair_mask = state_mask[:, None] & state_mask[None, :]
    log_initial = _normalized_log(first + c, state_mask)
    log_end = _normalized_log(last + c, state_mask)
    log_transition = _normalized_log(stats.transition_counts + c, pair_mask)
    # Rows of inactive states are never used; give them a valid distribution over active states.
    uniform = _normalized_log(jnp.ones_like(stats.transition_counts), pair_mask | ~state_mask[:, None] & state_mask[None, :])
    log_transition = jnp.where(state_mask[:, None], log_transition, uniform)
    return log_initial, log_transition, log_end


def point_keys(key, num_sequences: int, max_length: int, seq_weights: Array | None = None) -> Array:
    """(R * T_max, ...) the PRNG key of every keyframe, in the order of ``z.reshape(-1, D)``:
    keyframe t of the sequence of rank r gets fold_in(fold_in(key, r), t), r counting only the
    sequences of weight > 0 (all of them without ``seq_weights``). A keyframe's key therefore
    depends neither on padding nor on left-out sequences: a fit with weights 0 draws for every
    kept keyframe what the fit of the kept sequences alone draws."""
    if seq_weights is None:
        rank = jnp.arange(num_sequences)
    else:
        rank = jnp.cumsum(seq_weights > 0) - 1
    steps = jnp.arange(max_length)
    per_sequence = jax.vmap(lambda r: jax.random.fold_in(key, r))(rank)
    keys = jax.vmap(lambda k: jax.vmap(lambda t: jax.random.fold_in(k, t))(steps))(per_sequence)
    return keys.reshape((-1,) + keys.shape[2:])


def m_step(model: HMM, opt_state, stats: Statistics, z: Array, lengths: Array, key, freeze: tuple = (), seq_weights: Array | None = None):
    """One M-step. key: this iteration's key (split into ``point_keys``); seq_weights: as in
    ``e_step``. Returns (model, opt_state)."""
    family = family_of(model.config)
    log_initial, log_transition, log_end = closed_form_probabilities(model.config, stats, lengths, model.state_mask)
    points = z.reshape(-1, z.shape[-1])
    weights = lax.stop_gradient(stats.smoothed.reshape(-1, stats.smoothed.shape[-1]))
    keys = point_keys(key, z.shape[0], z.shape[1], seq_weights)
    emission, opt_state_new = family.m_step(model.config, model.emission, opt_state, points, weights, keys)
    keep = lambda name, new, old: old if name in freeze else new
    model = model.replace(
        log_initial=keep("initial", log_initial, model.log_initial),
        log_transition=keep("transition", log_transition, model.log_transition),
        log_end=keep("end", log_end, model.log_end),
        emission=keep("emission", emission, model.emission),
    )
    return model, keep("emission", opt_state_new, opt_state)
