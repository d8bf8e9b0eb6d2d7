"""Gaussian HMM: agreement with hmmlearn, EM behaviour, batching and the public scoring functions."""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import cflow_jax as cj
from cflow_jax.em import segment_responsibilities


def random_gaussian_hmm(rng, k=3, d=2, sep=4.0):
    init = rng.dirichlet(np.ones(k))
    trans = rng.dirichlet(np.ones(k) * 2, size=k) + 3 * np.eye(k)
    trans /= trans.sum(1, keepdims=True)
    means = rng.normal(scale=sep, size=(k, d))
    a = rng.normal(size=(k, d, d)) * 0.4
    covs = a @ np.swapaxes(a, 1, 2) + 0.3 * np.eye(d)
    return init, trans, means, covs


def hmmlearn_model(init, trans, means, covs):
    from hmmlearn.hmm import GaussianHMM

    m = GaussianHMM(n_components=len(init), covariance_type="full")
    m.startprob_, m.transmat_, m.means_, m.covars_ = init, trans, means, covs
    return m


def test_log_likelihood_matches_hmmlearn(x64, rng):
    params = random_gaussian_hmm(rng, k=4, d=3)
    model = cj.gaussian_hmm(*params)
    ref = hmmlearn_model(*params)
    seqs = [rng.normal(scale=3, size=(n, 3)) for n in (7, 3, 12, 1)]
    got = np.asarray(cj.log_likelihood(model, seqs))
    want = np.array([ref.score(s) for s in seqs])
    np.testing.assert_allclose(got, want, rtol=1e-5)
    post = np.asarray(cj.posteriors(model, seqs))
    np.testing.assert_allclose(post[0, :7], ref.predict_proba(seqs[0]), atol=1e-8)
    np.testing.assert_array_equal(np.asarray(cj.viterbi(model, seqs))[2, :12], ref.predict(seqs[2]))


def test_padded_batch_equals_each_sequence_alone(x64, rng):
    model = cj.gaussian_hmm(*random_gaussian_hmm(rng))
    seqs = [rng.normal(scale=3, size=(n, 2)) for n in (5, 9, 2)]
    batch = cj.Demos.from_sequences(seqs)
    ll, post, term, path = (f(model, batch) for f in (cj.log_likelihood, cj.posteriors, cj.terminal_probability, cj.viterbi))
    for r, s in enumerate(seqs):
        alone = cj.Demos.from_sequences([s])
        np.testing.assert_allclose(ll[r], cj.log_likelihood(model, alone)[0], atol=1e-10)
        np.testing.assert_allclose(post[r, : len(s)], cj.posteriors(model, alone)[0], atol=1e-10)
        np.testing.assert_array_equal(post[r, len(s):], 0.0)
        np.testing.assert_allclose(term[r], cj.terminal_probability(model, alone)[0], atol=1e-10)
        np.testing.assert_array_equal(path[r, : len(s)], cj.viterbi(model, alone)[0])
        np.testing.assert_array_equal(path[r, len(s):], -1)


def test_terminal_probability_is_last_posterior_times_end_probs(x64, rng):
    init, trans, means, covs = random_gaussian_hmm(rng)
    end = np.array([0.1, 0.2, 0.7])
    model = cj.gaussian_hmm(init, trans, means, covs, end_probs=end)
    seqs = [rng.normal(scale=3, size=(n, 2)) for n in (4, 6)]
    post = cj.posteriors(model, seqs)
    want = [post[0, 3] @ end, post[1, 5] @ end]
    np.testing.assert_allclose(cj.terminal_probability(model, seqs), want, atol=1e-12)


def test_em_never_decreases_the_log_likelihood(x64, rng):
    model = cj.gaussian_hmm(*random_gaussian_hmm(rng))
    demos, _ = cj.sample(model, jax.random.PRNGKey(1), 30, 12)
    cfg = cj.GaussianHMMConfig(num_states=3, max_iters=40, tol=0.0, covariance_prior=0.0, pseudo_count=0.0, min_covar=1e-8, init="kmeans")
    fitted = cj.fit(cfg, demos, key=jax.random.PRNGKey(2))
    trace = np.asarray(fitted.info.trace)
    assert int(fitted.info.iterations) == 40 and not bool(fitted.info.converged)
    assert np.all(np.diff(trace) >= -1e-8), np.diff(trace).min()
    assert trace[-1] > trace[0]


def test_em_recovers_a_known_hmm(x64, rng):
    init, trans, means, covs = random_gaussian_hmm(rng, k=3, d=2, sep=5.0)
    truth = cj.gaussian_hmm(init, trans, means, covs)
    demos, _ = cj.sample(truth, jax.random.PRNGKey(3), 200, 30)
    fitted = cj.fit(cj.GaussianHMMConfig(num_states=3, init="kmeans", max_iters=200, tol=1e-7), demos, key=jax.random.PRNGKey(0))
    got_means = np.asarray(fitted.emission.means) * np.asarray(fitted.scale) + np.asarray(fitted.shift)
    perm = [int(np.argmin(((got_means - m) ** 2).sum(1))) for m in means]
    assert sorted(perm) == [0, 1, 2]
    np.testing.assert_allclose(got_means[perm], means, atol=0.15)
    np.testing.assert_allclose(np.asarray(fitted.transition_matrix)[np.ix_(perm, perm)], trans, atol=0.03)
    scale = np.asarray(fitted.scale)
    got_covs = np.asarray(fitted.emission.covariances) * scale[:, None] * scale[None, :]
    np.testing.assert_allclose(got_covs[perm], covs, atol=0.1)
    assert bool(fitted.info.converged)


def test_fit_agrees_with_hmmlearn_em(x64, rng):
    """Same start, every prior off on both sides: 30 EM iterations reach the same parameters
    and log-likelihood as hmmlearn's (exact maximum-likelihood M-steps, float64)."""
    from hmmlearn.hmm import GaussianHMM

    truth = cj.gaussian_hmm(*random_gaussian_hmm(rng, k=3, d=2, sep=4.0))
    demos, _ = cj.sample(truth, jax.random.PRNGKey(4), 40, 15)
    cfg = cj.GaussianHMMConfig(num_states=3, max_iters=30, tol=0.0, covariance_prior=0.0, pseudo_count=0.0, min_covar=0.0, init="kmeans")
    ours = cj.fit(cfg, demos, key=jax.random.PRNGKey(0))
    assert int(ours.info.iterations) == 30
    # hmmlearn from our standardised starting point: run both on standardised data.
    z = (np.asarray(demos.x) - np.asarray(ours.shift)) / np.asarray(ours.scale)
    from cflow_jax.em import initial_model
    m0 = initial_model(cfg, jax.random.split(jax.random.PRNGKey(0))[0], jnp.asarray(z), demos.lengths, ours.shift, ours.scale)
    # hmmlearn's priors off: covars_prior 0 (its default 1e-2 is a prior), start / transition Dirichlet 1 (= none).
    ref = GaussianHMM(n_components=3, covariance_type="full", n_iter=30, tol=-np.inf, init_params="", params="stmc",
                      covars_prior=0.0, covars_weight=0.0, startprob_prior=1.0, transmat_prior=1.0, means_weight=0.0)
    ref.startprob_ = np.exp(np.asarray(m0.log_initial))
    ref.transmat_ = np.exp(np.asarray(m0.log_transition))
    ref.means_ = np.asarray(m0.emission.means)
    ref.covars_ = np.asarray(m0.emission.covariances)
    lengths = np.full(40, 15)
    ref.fit(z.reshape(-1, 2), lengths=lengths)
    assert ref.monitor_.iter == 30
    np.testing.assert_allclose(np.asarray(ours.emission.means), ref.means_, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(np.asarray(ours.emission.covariances), ref.covars_, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(np.asarray(ours.transition_matrix), ref.transmat_, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(np.asarray(ours.initial_probs), ref.startprob_, rtol=1e-8, atol=1e-12)
    ref_ll = ref.score(z.reshape(-1, 2), lengths=lengths) / 40
    our_ll = float(np.mean(cj.log_likelihood(ours, demos))) + 15 * np.sum(np.log(np.asarray(ours.scale)))
    np.testing.assert_allclose(our_ll, ref_ll, rtol=1e-10)
    # The trace's last entry is the log-likelihood before the last M-step: hmmlearn's last history value.
    last = float(ours.info.trace[29]) + 15 * np.sum(np.log(np.asarray(ours.scale)))
    np.testing.assert_allclose(last, ref.monitor_.history[-1] / 40, rtol=1e-10)


def test_float32_fit_matches_float64(rng):
    seqs = [rng.normal(size=(8, 3)) + np.linspace(0, 3, 8)[:, None] for _ in range(15)]
    cfg = cj.GaussianHMMConfig(num_states=3, max_iters=15, tol=0.0)
    m32 = cj.fit(cfg, seqs, key=jax.random.PRNGKey(0))
    assert m32.log_transition.dtype == jnp.float32
    with jax.enable_x64(True):
        m64 = cj.fit(cfg, seqs, key=jax.random.PRNGKey(0))
        ll64 = np.asarray(cj.log_likelihood(m64, seqs))
    np.testing.assert_allclose(np.asarray(cj.log_likelihood(m32, seqs)), ll64, rtol=1e-4)


def test_tiny_data_with_many_states_stays_finite(rng):
    """A state that no data reaches keeps finite parameters (hmmlearn fails here)."""
    seqs = [rng.normal(size=(4, 3)) for _ in range(3)]
    model = cj.fit(cj.GaussianHMMConfig(num_states=9, max_iters=30), seqs, key=jax.random.PRNGKey(0))
    for leaf in jax.tree_util.tree_leaves(model):
        if jnp.issubdtype(jnp.asarray(leaf).dtype, jnp.floating) and leaf.ndim > 0 and leaf.shape != model.info.trace.shape:
            assert np.all(np.isfinite(np.asarray(leaf)))
    assert np.all(np.isfinite(np.asarray(cj.log_likelihood(model, seqs))))
    np.testing.assert_allclose(np.asarray(model.transition_matrix).sum(1), 1.0, atol=1e-5)


def test_badly_scaled_and_constant_features_stay_finite(rng):
    seqs = []
    for _ in range(10):
        x = rng.normal(size=(6, 3))
        x[:, 0] = x[:, 0] * 1e4 + 1e4
        x[:, 2] = 5.0
        seqs.append(x)
    model = cj.fit(cj.GaussianHMMConfig(num_states=3), seqs, key=jax.random.PRNGKey(0))
    assert np.all(np.isfinite(np.asarray(cj.log_likelihood(model, seqs))))


def test_segment_initialisation_uses_every_state():
    resp = segment_responsibilities(jnp.array([5, 3]), 9, 5)
    states = np.asarray(jnp.argmax(resp, -1))
    assert list(states[0]) == [round(t * 8 / 4) for t in range(5)] == [0, 2, 4, 6, 8]
    assert list(states[1][:3]) == [0, 4, 8]
    np.testing.assert_array_equal(np.asarray(resp)[1, 3:], 0.0)


def test_sample_shapes_and_states(rng):
    model = cj.gaussian_hmm(*random_gaussian_hmm(rng))
    demos, states = cj.sample(model, jax.random.PRNGKey(0), 5, 7)
    assert demos.x.shape == (5, 7, 2) and states.shape == (5, 7)
    assert np.all(np.asarray(demos.lengths) == 7)
    assert np.all((np.asarray(states) >= 0) & (np.asarray(states) < 3))


@pytest.mark.parametrize(
    "bad, message",
    [
        ([], "no sequences"),
        ([np.zeros((0, 2))], "length 0"),
        ([np.zeros(4)], "shape \\(T, D\\)"),
        ([np.zeros((2, 2, 2))], "rank 3"),
        ([np.array([[0.0, np.nan], [1.0, 2.0]])], "NaN or inf"),
        ([np.array([[0.0, np.inf]])], "NaN or inf"),
        ([np.zeros((3, 2)), np.zeros((3, 3))], "different feature dimensions"),
    ],
)
def test_bad_sequences_raise_value_error(bad, message):
    with pytest.raises(ValueError, match=message):
        cj.Demos.from_sequences(bad)


def test_bad_model_input_raises_value_error(rng):
    seqs = [rng.normal(size=(3, 2)) for _ in range(2)]
    with pytest.raises(ValueError, match="num_states"):
        cj.GaussianHMMConfig(num_states=0)
    with pytest.raises(ValueError, match="larger than the 6 keyframes"):
        cj.fit(cj.GaussianHMMConfig(num_states=7), seqs)
    model = cj.fit(cj.GaussianHMMConfig(num_states=2, max_iters=3), seqs)
    with pytest.raises(ValueError, match="3 features but the model was fitted on 2"):
        cj.log_likelihood(model, [rng.normal(size=(3, 3))])
    with pytest.raises(ValueError, match="NaN"):
        cj.posteriors(model, [np.full((3, 2), np.nan)])
    with pytest.raises(ValueError, match="freeze"):
        cj.fit(cj.GaussianHMMConfig(num_states=2), seqs, freeze=("everything",))
    with pytest.raises(ValueError, match="positive-definite"):
        cj.gaussian_hmm([1.0], [[1.0]], [[0.0]], [[[-1.0]]])
