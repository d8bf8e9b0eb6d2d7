"""GenHMM: mixture-of-flows emissions, the Gaussian limit, closed-form weights, EM, public functions."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import cflow_jax as cj
from conftest import SMALL_FLOW as SMALL, badly_scaled_sequences, shapes_hmm
from cflow_jax.emissions import genhmm


def random_genhmm(seed, dim=2, num_states=3, num_components=2):
    cfg = cj.GenHMMConfig(num_states=num_states, num_components=num_components, hidden_width=8)
    params = genhmm.init_params(cfg, jax.random.PRNGKey(seed), jnp.zeros((num_states, dim)), jnp.eye(num_states))
    rng = np.random.default_rng(seed)
    flows = jax.tree_util.tree_map(lambda a: jnp.asarray(0.4 * rng.normal(size=a.shape), a.dtype), params.flows)
    log_w = jnp.log(jnp.asarray(rng.dirichlet(np.ones(num_components), size=num_states)))
    return cfg, genhmm.GenHMMParams(flows=flows, log_weights=log_w)


@pytest.fixture(scope="module")
def fitted():
    rng = np.random.default_rng(1)
    train = shapes_hmm(rng, 30)
    model = cj.fit(cj.GenHMMConfig(num_states=3, num_components=2, **SMALL), train, key=jax.random.PRNGKey(0))
    return train, model


def test_state_density_integrates_to_one_and_sampling_agrees(x64):
    cfg, params = random_genhmm(3)
    g = np.linspace(-12, 12, 481)
    grid = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    dens = np.exp(np.asarray(jax.jit(lambda v: genhmm.log_prob(cfg, params, v))(jnp.asarray(grid))))
    cell = (g[1] - g[0]) ** 2
    np.testing.assert_allclose(dens.sum(0) * cell, 1.0, atol=5e-3)
    grid_means = (dens * cell).T @ grid
    states = jnp.repeat(jnp.arange(3), 20000)
    draws = np.asarray(jax.jit(lambda k, s: genhmm.sample(cfg, params, k, s))(jax.random.PRNGKey(1), states))
    np.testing.assert_allclose(draws.reshape(3, 20000, 2).mean(1), grid_means, atol=0.08)


def test_one_component_identity_flow_is_a_unit_covariance_gaussian_hmm(x64, rng):
    k, d = 3, 2
    init = rng.dirichlet(np.ones(k))
    trans = rng.dirichlet(np.ones(k), size=k)
    means = rng.normal(scale=2.0, size=(k, d))
    gauss = cj.gaussian_hmm(init, trans, means, np.broadcast_to(np.eye(d), (k, d, d)))
    cfg = cj.GenHMMConfig(num_states=k, num_components=1, num_layers=3)
    flows = genhmm.make_flows(cfg, jax.random.PRNGKey(0), d, k)
    raw = lambda log_prec: genhmm._raw_log_precision(cfg, jnp.asarray(log_prec))
    params = genhmm.GenHMMParams(flows, jnp.zeros((k, 1)), shifts=jnp.asarray(means)[:, None], log_precisions=raw(jnp.zeros((k, 1, d))))
    model = gauss.replace(config=cfg, emission=params)
    seqs = [rng.normal(scale=2, size=(n, d)) for n in (6, 1, 4)]
    for fn in (cj.log_likelihood, cj.posteriors, cj.terminal_probability):
        np.testing.assert_allclose(fn(model, seqs), fn(gauss, seqs), rtol=1e-9, atol=1e-12)
    # With a per-dimension scale the start is a diagonal Gaussian.
    std = np.array([[0.5, 2.0], [1.0, 0.8], [1.5, 0.6]])
    model = gauss.replace(config=cfg, emission=params.replace(log_precisions=raw(-jnp.log(jnp.asarray(std))[:, None])))
    diag = cj.gaussian_hmm(init, trans, means, np.stack([np.diag(s**2) for s in std]))
    np.testing.assert_allclose(cj.log_likelihood(model, seqs), cj.log_likelihood(diag, seqs), rtol=1e-9)


def test_m_step_mixture_weights_are_the_closed_form_update(x64):
    cfg, params = random_genhmm(5, num_components=3)
    cfg = cfg.replace(pseudo_count=0.0)
    x = jax.random.normal(jax.random.PRNGKey(0), (40, 2)) * 2
    w = jax.nn.softmax(jax.random.normal(jax.random.PRNGKey(1), (40, 3)), axis=-1)
    opt = genhmm.init_optimizer(cfg, params)
    new, _ = jax.jit(lambda p, o: genhmm.m_step(cfg, p, o, x, w, jax.random.split(jax.random.PRNGKey(2), 40)))(params, opt)
    comp = np.asarray(jax.jit(lambda p: genhmm.component_log_probs(cfg, p, x))(params)) + np.asarray(params.log_weights)
    resp = np.asarray(w)[..., None] * np.asarray(jax.nn.softmax(comp, axis=-1))
    want = resp.sum(0) / np.asarray(w).sum(0)[:, None]
    np.testing.assert_allclose(np.exp(np.asarray(new.log_weights)), want, rtol=1e-8)
    np.testing.assert_allclose(np.exp(np.asarray(new.log_weights)).sum(-1), 1.0, atol=1e-12)


def test_em_improves_and_weights_sum_to_one(fitted):
    train, model = fitted
    trace = np.asarray(model.info.trace)
    n = int(model.info.iterations)
    assert np.all(np.isfinite(trace[:n]))
    assert trace[n - 1] > trace[0] + 3.0
    np.testing.assert_allclose(np.exp(np.asarray(model.emission.log_weights)).sum(-1), 1.0, atol=1e-5)
    gauss = cj.fit(cj.GaussianHMMConfig(num_states=3), train, key=jax.random.PRNGKey(0))
    assert np.mean(np.asarray(cj.log_likelihood(model, train))) > np.mean(np.asarray(cj.log_likelihood(gauss, train)))


def test_public_functions_work_for_genhmm(fitted):
    train, model = fitted
    demos = cj.Demos.from_sequences(train[:5])
    ll = np.asarray(cj.log_likelihood(model, demos))
    post = np.asarray(cj.posteriors(model, demos))
    path = np.asarray(cj.viterbi(model, demos))
    term = np.asarray(cj.terminal_probability(model, demos))
    assert ll.shape == (5,) and np.all(np.isfinite(ll))
    for r, n in enumerate(np.asarray(demos.lengths)):
        np.testing.assert_allclose(post[r, :n].sum(-1), 1.0, atol=1e-5)
        assert np.all(path[r, :n] >= 0) and np.all(path[r, n:] == -1)
    assert np.all((term >= 0) & (term <= 1 + 1e-6))
    sampled, states = cj.sample(model, jax.random.PRNGKey(1), 4, 6)
    assert sampled.x.shape == (4, 6, 2) and states.shape == (4, 6)
    assert np.all(np.isfinite(np.asarray(sampled.x))) and np.all(np.abs(np.asarray(sampled.x)) < 20)


def _finite(model) -> bool:
    return all(np.all(np.isfinite(np.asarray(a))) for a in jax.tree_util.tree_leaves(model.emission))


def test_tiny_data_with_many_states_and_five_components_stays_finite(rng):
    seqs = [rng.normal(size=(4, 3)) for _ in range(3)]
    model = cj.fit(cj.GenHMMConfig(num_states=9, num_components=5, **SMALL), seqs, key=jax.random.PRNGKey(0))
    assert _finite(model)
    assert np.all(np.isfinite(np.asarray(cj.log_likelihood(model, seqs))))
    np.testing.assert_allclose(np.exp(np.asarray(model.emission.log_weights)).sum(-1), 1.0, atol=1e-5)


def test_badly_scaled_constant_and_coinciding_features_stay_finite(rng):
    seqs = badly_scaled_sequences(rng)
    model = cj.fit(cj.GenHMMConfig(num_states=3, num_components=2, input_noise=0.0, **SMALL), seqs, key=jax.random.PRNGKey(0))
    assert _finite(model)
    assert np.all(np.isfinite(np.asarray(cj.log_likelihood(model, seqs))))


def test_bad_config_raises_value_error():
    with pytest.raises(ValueError, match="num_components"):
        cj.GenHMMConfig(num_states=3, num_components=0)
    with pytest.raises(ValueError, match="weight_decay"):
        cj.GenHMMConfig(num_states=3, weight_decay=-1.0)
