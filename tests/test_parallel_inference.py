"""Parallel-in-time inference (associative scans) against the sequential pass: the same
results in float64 to 1e-9 on padded batches of hypothesis-drawn lengths (each sequence
scored alone by the sequential pass), masked states, float32, the public ``method=`` and the
E-step's ``HMMConfig(inference="parallel")``."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import cflow_jax as cj
from cflow_jax import inference
from cflow_jax.inference import parallel as parallel_inference
from conftest import random_hmm_arrays
from test_inference import _masked_and_reference, brute_force

TOL = 1e-9


SMOOTHER, VITERBI = jax.jit(parallel_inference.smoother), jax.jit(parallel_inference.viterbi)


@functools.partial(jax.jit, static_argnames="with_forward")
def _both(log_init, log_trans, log_likes, lengths, with_forward=True):
    """[(smoother, forward or None, Viterbi) of the parallel pass, the same of the sequential
    pass] of a padded batch: one program per shape."""
    batched = lambda fn: jax.vmap(fn, in_axes=(None, None, 0, 0))(log_init, log_trans, log_likes, lengths)
    return [(batched(m.smoother), batched(m.forward) if with_forward else None, batched(m.viterbi)) for m in (parallel_inference, inference)]


def _padded_batch(rng, k, lengths, t_max):
    log_init, log_trans, _ = random_hmm_arrays(rng, k, 1)
    log_likes = rng.normal(scale=2.0, size=(len(lengths), t_max, k))
    for r, n in enumerate(lengths):
        log_likes[r, n:] = rng.normal(scale=50.0, size=(t_max - n, k))  # padding garbage must not matter
    return log_init, log_trans, log_likes


def _assert_parallel_equals_sequential(log_init, log_trans, log_likes, lengths, with_forward=True):
    (posts, fwd, paths), (ref, ref_fwd, ref_paths) = _both(log_init, log_trans, log_likes, np.asarray(lengths), with_forward)
    np.testing.assert_allclose(posts.log_marginal, ref.log_marginal, rtol=TOL, atol=TOL)
    np.testing.assert_allclose(posts.smoothed, ref.smoothed, atol=TOL)
    np.testing.assert_allclose(posts.transition_counts, ref.transition_counts, rtol=TOL, atol=TOL)
    np.testing.assert_allclose(posts.filtered, ref.filtered, atol=TOL)
    np.testing.assert_array_equal(paths, ref_paths)
    if with_forward:
        np.testing.assert_allclose(fwd.filtered, ref_fwd.filtered, atol=TOL)
        np.testing.assert_allclose(fwd.log_normalizers, ref_fwd.log_normalizers, rtol=TOL, atol=TOL)
    for r, n in enumerate(lengths):  # what padding must leave alone
        np.testing.assert_array_equal(posts.smoothed[r, n:], 0.0)
        np.testing.assert_array_equal(posts.filtered[r, n:], np.broadcast_to(posts.filtered[r, n - 1], posts.filtered[r, n:].shape))
        np.testing.assert_array_equal(paths[r, n:], -1)
        if with_forward:
            np.testing.assert_array_equal(fwd.log_normalizers[r, n:], 0.0)
    return posts, paths


@settings(max_examples=20, deadline=None)
@given(k=st.sampled_from([1, 3]), lengths=st.lists(st.integers(1, 6), min_size=3, max_size=3), seed=st.integers(0, 10_000))
def test_short_padded_batches_equal_the_sequential_pass_and_brute_force(k, lengths, seed):
    with jax.enable_x64(True):
        arrays = _padded_batch(np.random.default_rng(seed), k, lengths, 6)
        posts, paths = _assert_parallel_equals_sequential(*arrays, lengths)
        n = lengths[0]
        marginal, smoothed, pairs, best = brute_force(arrays[0], arrays[1], arrays[2][0], n)
        np.testing.assert_allclose(posts.log_marginal[0], marginal, atol=1e-10)
        np.testing.assert_allclose(posts.smoothed[0, :n], smoothed, atol=1e-10)
        np.testing.assert_allclose(posts.transition_counts[0], pairs, atol=1e-10)
        np.testing.assert_array_equal(paths[0, :n], best)


@settings(max_examples=4, deadline=None)
@given(lengths=st.lists(st.integers(1, 5000), min_size=2, max_size=2), seed=st.integers(0, 10_000))
def test_long_padded_batches_equal_the_sequential_pass(lengths, seed):
    with jax.enable_x64(True):
        _assert_parallel_equals_sequential(*_padded_batch(np.random.default_rng(seed), 3, lengths, 5000), lengths, with_forward=False)


def test_a_padded_batch_equals_the_sequence_alone(x64, rng):
    lengths = [6, 4, 1]
    log_init, log_trans, log_likes = _padded_batch(rng, 3, lengths, 6)
    (posts, _, paths), _ = _both(log_init, log_trans, log_likes, np.asarray(lengths))
    alone = SMOOTHER(log_init, log_trans, log_likes[1, :4], 4)
    np.testing.assert_allclose(posts.log_marginal[1], alone.log_marginal, rtol=1e-12)
    np.testing.assert_allclose(posts.smoothed[1, :4], alone.smoothed, atol=1e-12)
    np.testing.assert_allclose(posts.filtered[1, :4], alone.filtered, atol=1e-12)
    np.testing.assert_allclose(posts.transition_counts[1], alone.transition_counts, atol=1e-12)
    np.testing.assert_array_equal(paths[1, :4], VITERBI(log_init, log_trans, log_likes[1, :4], 4))


def test_masked_model_equals_the_model_of_its_active_states(x64, rng):
    masked, ref = _masked_and_reference(rng)
    for length in (1, 5, 7):
        post, ref_post = SMOOTHER(*masked, length), jax.jit(inference.smoother)(*ref, length)
        np.testing.assert_allclose(post.log_marginal, ref_post.log_marginal, rtol=1e-12)
        np.testing.assert_allclose(post.smoothed[:, :2], ref_post.smoothed, atol=1e-12)
        np.testing.assert_array_equal(post.smoothed[:, 2:], 0.0)
        np.testing.assert_allclose(post.transition_counts[:2, :2], ref_post.transition_counts, atol=1e-12)
        np.testing.assert_array_equal(post.transition_counts[2:], 0.0)
        np.testing.assert_array_equal(post.transition_counts[:, 2:], 0.0)
        np.testing.assert_array_equal(VITERBI(*masked, length), jax.jit(inference.viterbi)(*ref, length))


def test_float32_matches_float64(rng):
    log_init, log_trans, log_likes = random_hmm_arrays(rng, 4, 30)
    with jax.enable_x64(True):
        ref = jax.jit(inference.smoother)(log_init, log_trans, log_likes, 25)
    got = SMOOTHER(*(a.astype(np.float32) for a in (log_init, log_trans, log_likes)), 25)
    assert got.smoothed.dtype == jnp.float32
    np.testing.assert_allclose(got.log_marginal, ref.log_marginal, rtol=1e-5)
    np.testing.assert_allclose(got.smoothed, ref.smoothed, atol=1e-5)
    np.testing.assert_allclose(got.transition_counts, ref.transition_counts, atol=1e-5)


def test_peaked_likelihoods_with_forbidden_transitions_stay_exact(rng):
    """A left-to-right chain (zero transitions backwards) with log-likelihood gaps of
    thousands of nats between states: each row is rescaled by the evidence reachable from it,
    so no state is dropped that the sequential pass keeps (float32 against float64)."""
    k, t = 4, 80
    trans = np.triu(rng.uniform(0.1, 1.0, size=(k, k)))
    with np.errstate(divide="ignore"):
        log_trans = np.log(trans / trans.sum(1, keepdims=True))
    states = np.minimum(np.arange(t) * k // t, k - 1)
    log_likes = rng.normal(size=(t, k)) * 20 - 3000.0 * (np.arange(k)[None, :] != states[:, None])
    log_init = np.log(np.r_[1.0, np.full(k - 1, 1e-3)] / (1 + 3e-3))
    with jax.enable_x64(True):
        ref = jax.jit(inference.smoother)(log_init, log_trans, log_likes, t)
    f32 = [jnp.asarray(a, jnp.float32) for a in (log_init, log_trans, log_likes)]
    got = SMOOTHER(*f32, t)
    np.testing.assert_allclose(got.log_marginal, ref.log_marginal, rtol=1e-6)
    np.testing.assert_allclose(got.smoothed, ref.smoothed, atol=1e-5)
    np.testing.assert_array_equal(VITERBI(*f32, t), states)


# ----------------------------------------------------------------------------- public API


@pytest.fixture(scope="module")
def fitted():
    rng = np.random.default_rng(3)
    seqs = [rng.normal(size=(n, 2)) + np.linspace(0, 4, n)[:, None] for n in rng.integers(3, 30, size=7)]
    with jax.enable_x64(True):
        return cj.fit(cj.GaussianHMMConfig(num_states=3, max_iters=5), seqs, key=0), seqs


def test_public_scoring_functions_take_method_parallel(fitted):
    model, seqs = fitted
    with jax.enable_x64(True):
        for fn in (cj.log_likelihood, cj.posteriors, cj.filtered_posteriors):
            np.testing.assert_allclose(fn(model, seqs, method="parallel"), fn(model, seqs), rtol=TOL, atol=TOL)
        np.testing.assert_array_equal(cj.viterbi(model, seqs, method="parallel"), cj.viterbi(model, seqs))


@pytest.mark.parametrize("fn", ["log_terminal_probability", "terminal_probability"])
def test_method_parallel_where_there_is_none_names_what_to_pass(fitted, fn):
    model, seqs = fitted
    with pytest.raises(ValueError, match=r"log_terminal_probability takes method='sequential' \(it has no parallel form\); got method='parallel'"):
        getattr(cj, fn)(model, seqs, method="parallel")
    with pytest.raises(ValueError, match=r"method='sequential' \(it has no parallel form\)"):
        cj.sample_states(model, seqs, 0, method="parallel")
    with pytest.raises(ValueError, match=r"log_likelihood takes method='sequential' or 'parallel'; got method='associative'"):
        cj.log_likelihood(model, seqs, method="associative")


def test_the_parallel_e_step_fits_the_sequential_fit(fitted):
    _, seqs = fitted
    with jax.enable_x64(True):
        config = cj.GaussianHMMConfig(num_states=3, max_iters=8, tol=0.0)
        sequential = cj.fit(config, seqs, key=1)
        parallel = cj.fit(config.replace(inference="parallel"), seqs, key=1)
        np.testing.assert_allclose(parallel.info.trace, sequential.info.trace, rtol=1e-9)
        np.testing.assert_allclose(parallel.log_transition, sequential.log_transition, rtol=1e-8, atol=1e-10)
        np.testing.assert_allclose(parallel.emission.means, sequential.emission.means, rtol=1e-8, atol=1e-10)
    with pytest.raises(ValueError, match="inference must be 'sequential' or 'parallel'"):
        cj.GaussianHMMConfig(num_states=3, inference="scan")
