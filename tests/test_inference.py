"""Inference against brute-force enumeration over all state paths, and its numerics."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.special import logsumexp

from cflow_jax import inference
from conftest import random_hmm_arrays


def brute_force(log_init, log_trans, log_likes, length):
    """Marginal, smoothed posteriors, summed pairwise posteriors and best path by enumeration."""
    k = log_init.shape[0]
    paths = np.array(list(itertools.product(range(k), repeat=length)))
    scores = log_init[paths[:, 0]] + log_likes[np.arange(length), paths].sum(1)
    for t in range(1, length):
        scores = scores + log_trans[paths[:, t - 1], paths[:, t]]
    marginal = logsumexp(scores)
    weights = np.exp(scores - marginal)
    smoothed = np.zeros((length, k))
    pairs = np.zeros((k, k))
    for w, p in zip(weights, paths):
        smoothed[np.arange(length), p] += w
        for t in range(length - 1):
            pairs[p[t], p[t + 1]] += w
    return marginal, smoothed, pairs, paths[np.argmax(scores)]


@settings(max_examples=25, deadline=None)
@given(k=st.integers(1, 4), t=st.integers(1, 6), pad=st.integers(0, 2), seed=st.integers(0, 10_000))
def test_matches_brute_force(k, t, pad, seed):
    with jax.enable_x64(True):
        rng = np.random.default_rng(seed)
        log_init, log_trans, log_likes = random_hmm_arrays(rng, k, t + pad)
        log_likes[t:] = rng.normal(scale=50.0, size=(pad, k))  # padding garbage must not matter
        marginal, smoothed, pairs, best = brute_force(log_init, log_trans, log_likes, t)
        post = jax.jit(inference.smoother)(log_init, log_trans, log_likes, t)
        np.testing.assert_allclose(post.log_marginal, marginal, rtol=0, atol=1e-10)
        np.testing.assert_allclose(post.smoothed[:t], smoothed, atol=1e-10)
        np.testing.assert_array_equal(post.smoothed[t:], 0.0)
        np.testing.assert_allclose(post.transition_counts, pairs, atol=1e-10)
        path = jax.jit(inference.viterbi)(log_init, log_trans, log_likes, t)
        np.testing.assert_array_equal(path[:t], best)
        np.testing.assert_array_equal(path[t:], -1)


def test_filtered_matches_brute_force(x64, rng):
    log_init, log_trans, log_likes = random_hmm_arrays(rng, 3, 5)
    fwd = inference.forward(log_init, log_trans, log_likes, 5)
    for t in range(1, 6):
        _, smoothed, _, _ = brute_force(log_init, log_trans, log_likes, t)
        np.testing.assert_allclose(fwd.filtered[t - 1], smoothed[-1], atol=1e-10)


def test_posterior_samples_follow_the_posterior(x64, rng):
    log_init, log_trans, log_likes = random_hmm_arrays(rng, 2, 4)
    _, smoothed, _, _ = brute_force(log_init, log_trans, log_likes, 3)
    keys = jax.random.split(jax.random.PRNGKey(0), 4000)
    paths = jax.vmap(inference.sample_posterior, in_axes=(0, None, None, None, None))(keys, log_init, log_trans, log_likes, 3)
    assert np.all(np.asarray(paths[:, 3]) == -1)
    freq = np.stack([(np.asarray(paths[:, :3]) == k).mean(0) for k in range(2)], axis=1)
    np.testing.assert_allclose(freq, smoothed, atol=0.04)


def _masked_and_reference(rng):
    """A 4-state model whose states 2, 3 are masked as in a sweep (-inf initial, incoming and
    emission log-probabilities; probabilities normalised over the active states), and the
    2-state model of its active states."""
    log_init, log_trans, log_likes = random_hmm_arrays(rng, 4, 7)
    active = np.array([True, True, False, False])
    ref_init = log_init[:2] - logsumexp(log_init[:2])
    ref_trans = log_trans[:2, :2] - logsumexp(log_trans[:2, :2], 1, keepdims=True)
    masked_init = np.where(active, np.r_[ref_init, 0.0, 0.0], -np.inf)
    masked_trans = np.full((4, 4), -np.inf)
    masked_trans[:2, :2] = ref_trans
    masked_trans[2:, :2] = np.log(0.5)  # rows of inactive states are never used
    masked_likes = np.where(active, log_likes, -np.inf)
    return (masked_init, masked_trans, masked_likes), (ref_init, ref_trans, log_likes[:, :2])


def test_masked_model_equals_the_model_of_its_active_states(x64, rng):
    masked, ref = _masked_and_reference(rng)
    post, ref_post = inference.smoother(*masked, 5), inference.smoother(*ref, 5)
    np.testing.assert_allclose(post.log_marginal, ref_post.log_marginal, rtol=1e-12)
    np.testing.assert_allclose(post.smoothed[:, :2], ref_post.smoothed, rtol=1e-10, atol=1e-14)
    np.testing.assert_array_equal(post.smoothed[:, 2:], 0.0)
    np.testing.assert_allclose(post.transition_counts[:2, :2], ref_post.transition_counts, rtol=1e-10, atol=1e-14)
    np.testing.assert_array_equal(post.transition_counts[2:], 0.0)
    np.testing.assert_array_equal(post.transition_counts[:, 2:], 0.0)
    np.testing.assert_allclose(inference.log_marginal(*masked, 5), inference.log_marginal(*ref, 5), rtol=1e-12)
    path, ref_path = np.asarray(inference.viterbi(*masked, 5)), np.asarray(inference.viterbi(*ref, 5))
    np.testing.assert_array_equal(path, ref_path)
    assert np.all(path[:5] < 2) and np.all(path[5:] == -1)


def test_masked_states_give_finite_gradients(x64, rng):
    """-inf entries of masked states must not turn gradients into NaN (the M-step differentiates the
    smoother's inputs through the flows)."""
    masked, ref = _masked_and_reference(rng)

    def loss(a, b, c):
        p = inference.smoother(a, b, c, 5)
        return p.log_marginal + jnp.sum(p.smoothed ** 2) + jnp.sum(p.transition_counts ** 2)

    grads = jax.grad(loss, argnums=(0, 1, 2))(*(jnp.asarray(a) for a in masked))
    ref_grads = jax.grad(loss, argnums=(0, 1, 2))(*(jnp.asarray(a) for a in ref))
    for g in grads:
        assert np.all(np.isfinite(np.asarray(g)))
    # The active block's gradient is the 2-state model's; the emission gradient of masked states is zero.
    np.testing.assert_allclose(np.asarray(grads[0])[:2], np.asarray(ref_grads[0]), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(np.asarray(grads[1])[:2, :2], np.asarray(ref_grads[1]), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(np.asarray(grads[2])[:, :2], np.asarray(ref_grads[2]), rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(np.asarray(grads[2])[:, 2:], 0.0)


def test_long_sequences_and_large_magnitudes_are_stable(rng):
    t, k = 100_000, 3
    log_init, log_trans, log_likes = random_hmm_arrays(rng, k, t)
    log_likes = (log_likes * 5e3 - 1e4).astype(np.float32)
    post = jax.jit(inference.smoother)(log_init.astype(np.float32), log_trans.astype(np.float32), log_likes, t)
    assert np.isfinite(post.log_marginal)
    assert np.all(np.isfinite(post.smoothed))
    np.testing.assert_allclose(np.asarray(post.smoothed).sum(1), 1.0, atol=1e-5)
    with jax.enable_x64(True):
        ref = jax.jit(inference.log_marginal)(log_init, log_trans, log_likes.astype(np.float64), t)
    np.testing.assert_allclose(post.log_marginal, ref, rtol=1e-5)
    path = jax.jit(inference.viterbi)(log_init.astype(np.float32), log_trans.astype(np.float32), log_likes, t)
    assert np.all((np.asarray(path) >= 0) & (np.asarray(path) < k))
    # Path scores near 1e8 in float32: the running maximum is shifted to zero at each step,
    # so the path is float64's (unshifted, 18 of its 100,000 states differed).
    with jax.enable_x64(True):
        ref_path = jax.jit(inference.viterbi)(log_init, log_trans, log_likes.astype(np.float64), t)
    np.testing.assert_array_equal(path, ref_path)


def test_float32_matches_float64(rng):
    log_init, log_trans, log_likes = random_hmm_arrays(rng, 4, 30)
    with jax.enable_x64(True):
        ref = inference.smoother(log_init, log_trans, log_likes, 25)
    got = inference.smoother(*(a.astype(np.float32) for a in (log_init, log_trans, log_likes)), 25)
    assert got.smoothed.dtype == jnp.float32
    np.testing.assert_allclose(got.log_marginal, ref.log_marginal, rtol=1e-5)
    np.testing.assert_allclose(got.smoothed, ref.smoothed, atol=1e-4)
    np.testing.assert_allclose(got.transition_counts, ref.transition_counts, atol=1e-4)


def test_vmap_over_padded_batch_equals_each_alone(x64, rng):
    lengths = np.array([6, 2, 4, 1])
    log_init, log_trans, _ = random_hmm_arrays(rng, 3, 6)
    log_likes = rng.normal(size=(4, 6, 3))
    batch = jax.vmap(inference.smoother, in_axes=(None, None, 0, 0))(log_init, log_trans, log_likes, lengths)
    for r, n in enumerate(lengths):
        alone = inference.smoother(log_init, log_trans, log_likes[r, :n], n)
        np.testing.assert_allclose(batch.log_marginal[r], alone.log_marginal, atol=1e-12)
        np.testing.assert_allclose(batch.smoothed[r, :n], alone.smoothed, atol=1e-12)
        np.testing.assert_allclose(batch.transition_counts[r], alone.transition_counts, atol=1e-12)


def test_matches_distrax_hmm(x64):
    """distrax.HMM as an independent reference: a Gaussian-emission HMM on a padded sequence."""
    from cflow_jax.emissions._distrax import distrax as load_distrax

    distrax = load_distrax()
    rng = np.random.default_rng(5)
    k, t, length, d = 3, 9, 6, 2
    log_init, log_trans, _ = random_hmm_arrays(rng, k, t)
    means, scales = jnp.asarray(rng.normal(size=(k, d)) * 2), jnp.asarray(rng.uniform(0.5, 1.5, size=(k, d)))
    x = jnp.asarray(rng.normal(size=(t, d)) * 2)
    obs = distrax.MultivariateNormalDiag(means, scales)  # batch (K,), event (D,)
    hmm = distrax.HMM(distrax.Categorical(logits=log_init), distrax.Categorical(logits=log_trans), obs)
    log_likes = obs.log_prob(x[:, None, :])  # (T, K)

    # distrax normalises its messages in probability space, cflow_jax works in log space (1e-8 relative, 1e-6 absolute on posteriors).
    # Its forward pass truncates at a length; its backward pass does not (so smoothing is compared unpadded).
    lm = inference.log_marginal(jnp.asarray(log_init), jnp.asarray(log_trans), log_likes, length)
    np.testing.assert_allclose(lm, hmm.forward(x, length)[0], rtol=1e-8)
    _, _, marginals, log_prob = hmm.forward_backward(x)
    post = inference.smoother(jnp.asarray(log_init), jnp.asarray(log_trans), log_likes, t)
    np.testing.assert_allclose(post.log_marginal, log_prob, rtol=1e-8)
    np.testing.assert_allclose(post.smoothed, marginals, atol=1e-6)
    np.testing.assert_array_equal(inference.viterbi(jnp.asarray(log_init), jnp.asarray(log_trans), log_likes, t), hmm.viterbi(x))
